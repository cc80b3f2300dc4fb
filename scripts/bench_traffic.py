"""Benchmark of the trafficability model: ingest, prediction and save.

Measures, in the same run, the thesis's own design as the peer: the
correlated data model kept in a text file that is read, updated and
rewritten for every sample (thesis 4.3.2, figure 4-14), and a query that
reads the trafficability-model file and fetches one line.

Targets (SPEC/issue 5): batched ingest >= 100,000 samples/s, batched
prediction >= 10,000,000 queries/s over a 1,000,000-cell risk map, a save of
the whole model under 50 ms.

Usage:
    python scripts/bench_traffic.py [--quick] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from asas_torch.traffic import TrafficabilityModel
from asas_torch.traffic.queues import N_BINS


class ThesisTextFileModel:
    """The thesis's design: every sample reads the data file into a matrix,
    updates one queue, recomputes that bin's outputs and rewrites both the
    correlated data file and the trafficability-model file."""

    def __init__(self, folder: Path, terrains=("bedrock", "gravel", "sand"), n: int = 20):
        self.data = folder / "correlated.txt"
        self.model = folder / "trafficability.txt"
        self.terrains, self.n = list(terrains), n
        self.data.write_text("\n".join("" for _ in range(len(terrains) * N_BINS * 3)) + "\n")
        self.model.write_text("\n".join("0 0 0 0 0 0 low 0" for _ in range(len(terrains) * N_BINS)) + "\n")

    def add(self, terrain: str, pitch: float, slip: float, sinkage: float, roughness: float) -> None:
        if pitch > 45 or pitch < 0:
            return
        t, b = self.terrains.index(terrain), int(math.floor(pitch))
        lines = self.data.read_text().split("\n")[:-1]
        base = (t * N_BINS + b) * 3
        rows = []
        for k, value in enumerate((slip, sinkage, roughness)):
            q = [float(v) for v in lines[base + k].split()] + [value]
            q = q[-self.n :]
            lines[base + k] = " ".join(repr(v) for v in q)
            rows.append(q)
        self.data.write_text("\n".join(lines) + "\n")
        s, k = np.array(rows[0]), np.array(rows[1])
        rf = float((s > 0.2).mean())
        es = float(s.mean())
        level = "high" if rf >= 0.65 or es > 0.5 else "medium" if rf >= 0.05 or es >= 0.2 else "low"
        out = self.model.read_text().split("\n")[:-1]
        out[t * N_BINS + b] = f"{es!r} {s.max()!r} {k.mean()!r} {k.max()!r} {rf!r} {int((s > 0.2).sum())} {level} {s.size}"
        self.model.write_text("\n".join(out) + "\n")

    def predict(self, terrain: str, slope: float) -> str:
        t, b = self.terrains.index(terrain), min(int(math.floor(slope)), 45)
        return self.model.read_text().split("\n")[t * N_BINS + b].split()[6]


def random_samples(n: int, rng) -> dict:
    return {
        "terrain": rng.choice(["bedrock", "gravel", "sand"], n),
        "pitch": rng.uniform(0, 45, n),
        "slip": np.clip(rng.normal(0.15, 0.1, n), -1, 1),
        "sinkage": rng.uniform(0, 20, n),
        "roughness": rng.uniform(0, 10, n),
    }


def rate(count: int, seconds: float) -> float:
    return count / seconds if seconds > 0 else float("inf")


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (a few seconds)")
    ap.add_argument("--out", help="also write the table (Markdown) here")
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's); 1 is steadier on a busy machine")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    n_single = 300 if args.quick else 3000
    n_batch = 200_000 if args.quick else 2_000_000
    n_thesis = 100 if args.quick else 1000
    n_cells = 1_000_000
    rows = []

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # --- ingest, one sample at a time
        s = random_samples(n_single, rng)
        m = TrafficabilityModel(queue_size=20)
        t0 = time.perf_counter()
        for i in range(n_single):
            m.add(str(s["terrain"][i]), float(s["pitch"][i]), float(s["slip"][i]), float(s["sinkage"][i]), float(s["roughness"][i]))
        single = rate(n_single, time.perf_counter() - t0)
        bound = TrafficabilityModel.open(tmp / "bound.txt", queue_size=20)
        t0 = time.perf_counter()
        for i in range(n_single):
            bound.add(str(s["terrain"][i]), float(s["pitch"][i]), float(s["slip"][i]), float(s["sinkage"][i]), float(s["roughness"][i]))
        single_journal = rate(n_single, time.perf_counter() - t0)
        bound.close()
        thesis = ThesisTextFileModel(tmp)
        t0 = time.perf_counter()
        for i in range(n_thesis):
            thesis.add(str(s["terrain"][i]), float(s["pitch"][i]), float(s["slip"][i]), float(s["sinkage"][i]), float(s["roughness"][i]))
        thesis_rate = rate(n_thesis, time.perf_counter() - t0)
        rows.append(("ingest, one sample per call (statistics refreshed before the next read)", f"{single:,.0f} samples/s", f"{thesis_rate:,.0f} samples/s", f"{single / thesis_rate:.1f}x", ""))
        m2 = TrafficabilityModel(queue_size=20)
        t0 = time.perf_counter()
        for i in range(n_single):
            m2.add(str(s["terrain"][i]), float(s["pitch"][i]), float(s["slip"][i]), float(s["sinkage"][i]), float(s["roughness"][i]))
            m2.thresholds("sand")
        replay_rate = rate(n_single, time.perf_counter() - t0)
        rows.append(("ingest + read the thresholds after every sample (a replay)", f"{replay_rate:,.0f} samples/s", f"{thesis_rate:,.0f} samples/s", f"{replay_rate / thesis_rate:.1f}x", ""))
        rows.append(("ingest, one sample per call, journaled + fsync", f"{single_journal:,.0f} samples/s", f"{thesis_rate:,.0f} samples/s", f"{single_journal / thesis_rate:.1f}x", ""))

        # --- ingest, batched
        b = random_samples(n_batch, rng)
        t_idx = np.searchsorted(np.array(["bedrock", "gravel", "sand"]), b["terrain"])
        m = TrafficabilityModel(queue_size=20)

        def batch():
            m.add_many(t_idx, b["pitch"], b["slip"], b["sinkage"], b["roughness"])

        tb = best_of(batch, 2 if args.quick else 3)
        batched = rate(n_batch, tb)
        rows.append((f"ingest, batched ({n_batch:,} samples per call)", f"{batched:,.0f} samples/s", f"{thesis_rate:,.0f} samples/s", f"{batched / thesis_rate:,.0f}x", "target >= 100,000: " + ("met" if batched >= 1e5 else "NOT met")))

        # --- prediction over a risk map
        terr = torch.from_numpy(rng.integers(0, 3, n_cells))
        slopes = torch.from_numpy(rng.uniform(0, 50, n_cells)).float()
        m.predict_many(terr[:10], slopes[:10])
        tp = best_of(lambda: m.predict_many(terr, slopes), 5)
        tl = best_of(lambda: m.predict_many(terr, slopes, fields=["risk_level", "expected_slip"]), 5)
        n_loop = 2000 if args.quick else 20000
        names = [m.terrains[int(v)] for v in terr[:n_loop]]
        sl = slopes[:n_loop].tolist()
        t0 = time.perf_counter()
        for name, x in zip(names, sl):
            m.predict(name, x)
        loop_rate = rate(n_loop, time.perf_counter() - t0)
        n_tq = 200 if args.quick else 2000
        t0 = time.perf_counter()
        for name, x in zip(names[:n_tq], sl[:n_tq]):
            thesis.predict(name, x)
        thesis_q = rate(n_tq, time.perf_counter() - t0)
        all_rate, lvl_rate = rate(n_cells, tp), rate(n_cells, tl)
        rows.append(("predict_many, 1,000,000 cells, all 9 fields", f"{all_rate:,.0f} queries/s", f"{thesis_q:,.0f} queries/s", f"{all_rate / thesis_q:,.0f}x", "target >= 10,000,000: " + ("met" if all_rate >= 1e7 else "NOT met")))
        rows.append(("predict_many, 1,000,000 cells, risk level + expected slip", f"{lvl_rate:,.0f} queries/s", f"{thesis_q:,.0f} queries/s", f"{lvl_rate / thesis_q:,.0f}x", "target >= 10,000,000: " + ("met" if lvl_rate >= 1e7 else "NOT met")))
        rows.append(("predict, one query per call (Python loop)", f"{loop_rate:,.0f} queries/s", f"{thesis_q:,.0f} queries/s", f"{loop_rate / thesis_q:.1f}x", ""))

        # --- save of the whole model (every queue full)
        for n in (20, 100):
            full = TrafficabilityModel(queue_size=n)
            k = 3 * N_BINS * n
            full.add_many(np.repeat(np.arange(3), N_BINS * n), np.tile(np.repeat(np.arange(N_BINS) + 0.0, n), 3), rng.uniform(0, 0.5, k), rng.uniform(0, 20, k), rng.uniform(0, 9, k))
            ts = best_of(lambda: full.save(tmp / f"full{n}.txt"), 3)
            full.close()
            tl_ = best_of(lambda: TrafficabilityModel.load(tmp / f"full{n}.txt", bind=False), 3)
            size = (tmp / f"full{n}.txt").stat().st_size
            rows.append((f"save, whole model, N = {n} (all {3 * N_BINS} queues full, {size / 1024:.0f} KiB)", f"{ts * 1000:.1f} ms", "", "", "target < 50 ms: " + ("met" if ts < 0.05 else "NOT met")))
            rows.append((f"load, whole model, N = {n}", f"{tl_ * 1000:.1f} ms", "", "", ""))

    head = "| measurement | ASAS-torch | thesis design (text file per sample) | ratio | target |\n|---|---|---|---|---|\n"
    table = head + "\n".join("| " + " | ".join(r) + " |" for r in rows)
    note = f"\n\n(torch {torch.__version__}, {torch.get_num_threads()} threads; {'--quick' if args.quick else 'full'} sizes)"
    print(table + note)
    if args.out:
        Path(args.out).write_text(table + note + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
