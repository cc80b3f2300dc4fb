"""Benchmark the batched descriptors against the per-cell Python loop a user
would write today (scikit-image / scipy), in the same run.

For each descriptor: cells per second batched (chunks of ``--chunk-size``
cells streamed through :func:`asas_torch.descriptors.describe`), the same for
a per-cell loop with scikit-image / scipy.ndimage and with
``scipy.signal.fftconvolve``, their ratios, the peak resident memory of the
batched run (each descriptor runs in its own subprocess so the figure is its
own), and the operation count per cell (thesis 3.4.2 method, and an estimate
of what we run). Optional: ``--stream N`` streams N cells through each
descriptor and reports peak RSS (memory bounded by the chunk, not the
archive); every row also gives the achieved GFLOP/s and the fraction of the
machine's ceiling that bounds the stage (GEMM peak and memory bandwidth
measured in the same run, cost model in ``scripts/ceiling.py``, as on
``docs/performance.md``); ``--conv-sweep`` times direct / FFT / separable / banded Gabor
paths per scale (the measurement behind ``conv="auto"``).

Usage:
    python scripts/bench_descriptors.py --quick            # < 1 minute
    python scripts/bench_descriptors.py                    # 100,000 cells, conv sweep
    python scripts/bench_descriptors.py --stream 1000000 --descriptors hog
    python scripts/bench_descriptors.py --quick --json out.json

Timings depend on machine load: the script prints the load average so a
reader can tell a loaded run from a clean one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from asas_torch.machine import cpu_name  # noqa: E402

from ceiling import descriptor_cost, measure_ceilings_apart, roof_fraction  # noqa: E402


def _threads(args) -> int:
    return args.threads or os.cpu_count() or 1


def synthetic_cells(n: int, size: int = 50, seed: int = 0):
    """Random oriented gratings plus noise in [0, 1], ``(n, 1, size, size)`` float32."""
    import torch

    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
    img = torch.zeros(n, size, size)
    for _ in range(3):
        a = torch.rand(n, 1, 1, generator=g) * math.pi
        f = 0.03 + 0.27 * torch.rand(n, 1, 1, generator=g)
        ph = 2 * math.pi * torch.rand(n, 1, 1, generator=g)
        amp = 0.2 + 0.8 * torch.rand(n, 1, 1, generator=g)
        img += amp * torch.sin(2 * math.pi * f * (xx * torch.cos(a) + yy * torch.sin(a)) + ph)
    img += 0.3 * torch.randn(n, size, size, generator=g)
    lo = img.amin(dim=(1, 2), keepdim=True)
    hi = img.amax(dim=(1, 2), keepdim=True)
    return ((img - lo) / (hi - lo))[:, None]


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# --------------------------------------------------------------------------
# Worker: one descriptor, batched, in its own process
# --------------------------------------------------------------------------


def run_worker(args) -> dict:
    import torch

    from asas_torch.descriptors import build_descriptor, describe

    torch.set_num_threads(_threads(args))
    rss_start = _peak_rss_mb()
    d = build_descriptor({**_overrides(args), "name": args.worker, "chunk_size": args.chunk_size})
    pool = synthetic_cells(min(args.chunk_size, args.cells), args.cell_size, seed=1)
    fit_s = None
    if args.worker == "textons":
        t0 = time.perf_counter()
        d.fit(pool[:256])
        fit_s = time.perf_counter() - t0
    with torch.no_grad():
        d(pool[: min(64, len(pool))])  # warm-up (caches, FFT plans)
    busy = cpu = 0.0
    done = 0
    n_total = args.cells

    def chunks():
        # Stream without holding the archive: the pool is rolled per chunk so
        # the inputs differ; generating them is not timed.
        nonlocal done
        k = 0
        while done < n_total:
            b = min(len(pool), n_total - done)
            yield torch.roll(pool[:b], shifts=(k % 7, k % 5), dims=(-2, -1))
            k += 1
            done += b

    out_rows = 0
    with torch.no_grad():
        for batch in chunks():
            t0, c0 = time.perf_counter(), time.process_time()
            out = describe(d, batch, chunk_size=args.chunk_size, progress=False)
            busy += time.perf_counter() - t0
            cpu += time.process_time() - c0
            out_rows += out.shape[0]
    return {
        "descriptor": args.worker,
        "cells": out_rows,
        "chunk_size": args.chunk_size,
        "cells_per_s": out_rows / busy,
        "cells_per_cpu_s": out_rows / cpu,
        "peak_rss_mb": _peak_rss_mb(),
        "rss_before_mb": rss_start,
        "fit_s": fit_s,
    }


def spawn_worker(name: str, args, cells: int) -> dict:
    cmd = [
        sys.executable, str(Path(__file__).resolve()), "--worker", name, "--cells", str(cells),
        "--chunk-size", str(args.chunk_size), "--cell-size", str(args.cell_size), "--threads", str(_threads(args)),
    ] + [a for kv in args.set for a in ("--set", kv)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=str(ROOT))
    if res.returncode != 0:
        raise RuntimeError(f"worker {name} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------
# Peer loops: one cell at a time with scikit-image / scipy
# --------------------------------------------------------------------------


def _overrides(args) -> dict:
    """The ``--set FIELD=VALUE`` descriptor fields (YAML values), for every descriptor."""
    import yaml

    out = {}
    for kv in args.set:
        field, sep, value = kv.partition("=")
        if not sep or not field:
            raise SystemExit(f"--set {kv!r}: expected FIELD=VALUE, e.g. scales=[1,2,4,6]")
        out[field.strip()] = yaml.safe_load(value)
    return out


def peer_hog(cell: np.ndarray, scales=(1, 2, 4), mirror=True) -> np.ndarray:
    """The HOG of one cell with scikit-image and NumPy; ``mirror``: each
    scale's bins averaged with their reflection (bin j with bin -j)."""
    from skimage.transform import resize

    hists = []
    for s in scales:
        m = int(cell.shape[0] / s)
        img = resize(cell, (m, m), order=1, anti_aliasing=True, mode="reflect")
        gy, gx = np.gradient(img)
        mag = np.hypot(gx, gy)
        ang = np.degrees(np.arctan2(gy, gx)) % 180.0
        ang[ang >= 168.75] -= 180.0
        h, _ = np.histogram(ang, bins=np.arange(-11.25, 180, 22.5), weights=mag)
        h = np.roll(h, -int(np.argmax(h))) / (m * m)
        hists.append((h + h[-np.arange(8) % 8]) / 2 if mirror else h)
    return np.concatenate(hists)


def _gabor_kernels(scales=(1.0, 2.0, 4.0)):
    from asas_torch.descriptors.filters import gabor_bank

    return [k for stack in gabor_bank(tuple(scales), 8, "2sigma") for k in stack]


def peer_gist_ndimage(cell, kernels):
    import scipy.ndimage as ndi

    out = [np.hypot(ndi.convolve(cell, k.real, mode="mirror"), ndi.convolve(cell, k.imag, mode="mirror")).mean() for k in kernels]
    return np.array(out)


def peer_gist_fft(cell, kernels):
    from scipy.signal import fftconvolve

    out = []
    for k in kernels:
        r = k.shape[0] // 2
        p = np.pad(cell, r, mode="reflect")
        out.append(np.abs(fftconvolve(p, k, mode="valid")).mean())
    return np.array(out)


def _mr8_reduce(resp):
    edge = np.abs(resp[:18]).reshape(3, 6, *resp.shape[1:]).max(1)
    bar = np.abs(resp[18:36]).reshape(3, 6, *resp.shape[1:]).max(1)
    return np.concatenate([resp[36:38], edge, bar])


def _texton_hist(mr, centres):
    x = mr.reshape(mr.shape[0], -1).T
    label = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
    return np.bincount(label, minlength=len(centres)) / label.size


def peer_mr8_ndimage(cell, bank, centres):
    import scipy.ndimage as ndi

    return _texton_hist(_mr8_reduce(np.stack([ndi.correlate(cell, k, mode="mirror") for k in bank])), centres)


def peer_mr8_fft(cell, bank, centres):
    from scipy.signal import fftconvolve

    r = bank.shape[-1] // 2
    p = np.pad(cell, r, mode="reflect")
    resp = np.stack([fftconvolve(p, k[::-1, ::-1], mode="valid") for k in bank])
    return _texton_hist(_mr8_reduce(resp), centres)


def time_peer(fn, cells, *extra, warm_up: bool = True) -> tuple[float, float]:
    """Cells per wall-second and per CPU-second of a per-cell loop."""
    if warm_up:
        fn(cells[0], *extra)
    t0, c0 = time.perf_counter(), time.process_time()
    for c in cells:
        fn(c, *extra)
    return len(cells) / (time.perf_counter() - t0), len(cells) / (time.process_time() - c0)


def run_peers(names, n_peer: dict, cell_size: int, overrides: dict) -> dict:
    """Per-cell loops computing the same descriptors (their sigmas and HOG's
    mirror symmetry as configured)."""
    from asas_torch.descriptors import build_descriptor
    from asas_torch.descriptors.filters import mr8_bank

    cells = synthetic_cells(max(n_peer.values()) + 1, cell_size, seed=2)[:, 0].double().numpy()
    res = {}
    def entry(name, loop, fft=None):
        out = {"loop_name": name, "loop": loop[0], "loop_cpu": loop[1]}
        if fft:
            out.update(fft_loop=fft[0], fft_loop_cpu=fft[1])
        return out

    if "hog" in names:
        d = build_descriptor({**overrides, "name": "hog"})
        res["hog"] = entry("skimage resize + np.gradient + np.histogram",
                           time_peer(peer_hog, cells[: n_peer["hog"]], d.scales, d.mirror))
    if "gist" in names:
        ks = _gabor_kernels(build_descriptor({**overrides, "name": "gist"}).scales)
        c = cells[: n_peer["gist"]]
        res["gist"] = entry(f"scipy.ndimage.convolve x {2 * len(ks)}", time_peer(peer_gist_ndimage, c, ks, warm_up=False),
                            time_peer(peer_gist_fft, c, ks))  # warm-up: scipy.fft's first call is slow
    if "textons" in names:
        bank = mr8_bank()
        centres = np.random.default_rng(0).random((32, 8)) * 0.01
        c = cells[: n_peer["textons"]]
        res["textons"] = entry("scipy.ndimage.correlate x 38", time_peer(peer_mr8_ndimage, c, bank, centres, warm_up=False),
                               time_peer(peer_mr8_fft, c, bank, centres))
    return res


# --------------------------------------------------------------------------
# The Gabor conv-path sweep
# --------------------------------------------------------------------------


def run_conv_sweep(n: int, cell_size: int) -> list[dict]:
    import torch

    from asas_torch.descriptors.filters import gabor_bank
    from asas_torch.descriptors.gist import _GaborScale, _gabor_mean_magnitude

    x = synthetic_cells(n, cell_size, seed=5)
    rows = []
    for s in (1.0, 2.0, 4.0, 6.0):
        sc = _GaborScale(gabor_bank([s], 8, "2sigma")[0])
        row = {"sigma": s, "kernel": sc.side}
        for path in ("direct", "fft", "separable", "banded"):
            _gabor_mean_magnitude(x[:8], sc, path)
            best = float("inf")
            for _ in range(2):
                t0 = time.process_time()
                with torch.no_grad():
                    _gabor_mean_magnitude(x, sc, path)
                best = min(best, time.process_time() - t0)
            row[path] = n / best
        rows.append(row)
    return rows


# --------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------


def _fmt(v, digits=0):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:,.{digits}f}"
    return f"{v:,}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    p.add_argument("--cells", type=int, default=None, help="cells per descriptor (default 100,000; quick: 2,048)")
    p.add_argument("--chunk-size", type=int, default=2048)
    p.add_argument("--cell-size", type=int, default=50)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--descriptors", default="hog,gist,textons")
    p.add_argument("--stream", type=int, default=0, metavar="N", help="also stream N cells per descriptor and report peak RSS")
    p.add_argument("--conv-sweep", action="store_true", help="time Gabor conv paths per scale (on by default in full mode)")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a descriptor config field for every descriptor (YAML value), e.g. --set scales=[1,2,4,6] "
                        "--set hog_mirror=false for the thesis's settings; repeatable")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(run_worker(args)))
        return 0

    names = [n.strip() for n in args.descriptors.split(",") if n.strip()]
    for n in names:
        if n not in ("hog", "gist", "textons"):
            p.error(f"--descriptors: unknown descriptor {n!r}; expected hog, gist, textons")
    quick = args.quick
    n_cells = args.cells or (2048 if quick else 100_000)
    per_desc_cells = {"hog": n_cells, "gist": n_cells if not quick else 256, "textons": n_cells if not quick else 256}
    n_peer = {"hog": 20, "gist": 2, "textons": 1} if quick else {"hog": 400, "gist": 10, "textons": 4}
    threads = _threads(args)

    import torch

    torch.set_num_threads(threads)
    t_start = time.perf_counter()
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    env = {
        "python": platform.python_version(), "torch": torch.__version__, "cpu_count": os.cpu_count(),
        "threads": threads, "load_avg_1m": load[0], "machine": platform.machine(), "cpu": cpu_name(), "quick": quick,
    }

    ours = {n: spawn_worker(n, args, per_desc_cells[n]) for n in names}
    overrides = _overrides(args)
    env["descriptor_overrides"] = overrides
    peers = run_peers(names, n_peer, args.cell_size, overrides)

    from asas_torch.descriptors import build_descriptor
    from asas_torch.descriptors.complexity import thesis_ops, implemented_ops, THESIS_OPS

    rows = []
    for n in names:
        d = build_descriptor({**overrides, "name": n})
        o, pr = ours[n], peers[n]
        rows.append({
            "descriptor": n, "cells": o["cells"], "chunk_size": o["chunk_size"],
            "cells_per_s": o["cells_per_s"], "cells_per_cpu_s": o["cells_per_cpu_s"],
            "peer_loop": pr["loop_name"], "peer_cells_per_s": pr["loop"], "peer_cells_per_cpu_s": pr["loop_cpu"],
            "ratio_vs_loop": o["cells_per_s"] / pr["loop"],
            "cpu_ratio_vs_loop": o["cells_per_cpu_s"] / pr["loop_cpu"],
            "cpu_ratio_vs_fftconvolve": (o["cells_per_cpu_s"] / pr["fft_loop_cpu"]) if pr.get("fft_loop") else None,
            "fftconvolve_loop_cells_per_s": pr.get("fft_loop"),
            "ratio_vs_fftconvolve": (o["cells_per_s"] / pr["fft_loop"]) if pr.get("fft_loop") else None,
            "peak_rss_mb": o["peak_rss_mb"], "fit_s": o["fit_s"],
            "thesis_printed_ops": THESIS_OPS[n], "thesis_method_ops": thesis_ops(d, args.cell_size),
            "implemented_flops": implemented_ops(d, args.cell_size),
        })

    result = {"env": env, "descriptors": rows}
    print(f"# Descriptor benchmark ({'quick' if quick else 'full'})\n")
    print(f"{env['cpu']}; torch {env['torch']}, {threads} threads of {env['cpu_count']} cores, "
          f"load average (1 min) {load[0]:.2f}, "
          f"{args.cell_size}x{args.cell_size} cells, chunks of {args.chunk_size}, descriptor config: "
          + (", ".join(f"{k}={v}" for k, v in overrides.items()) or "the defaults") + "\n")
    print("| descriptor | cells | batched cells/s | peer loop cells/s | ratio | fftconvolve loop cells/s | ratio | peak RSS MB | ops/cell (3.4.2 method) | flops/cell (as run, est.) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['descriptor']} | {_fmt(r['cells'])} | {_fmt(r['cells_per_s'])} | {_fmt(r['peer_cells_per_s'], 1)} | "
              f"{_fmt(r['ratio_vs_loop'], 1)}x | {_fmt(r['fftconvolve_loop_cells_per_s'], 1)} | "
              f"{_fmt(r['ratio_vs_fftconvolve'], 1) + 'x' if r['ratio_vs_fftconvolve'] else '-'} | {_fmt(r['peak_rss_mb'])} | "
              f"{_fmt(r['thesis_method_ops'])} | {_fmt(r['implemented_flops'])} |")
    # CPU time is what the process itself used: far less distorted than wall
    # time when other jobs share the cores (it still counts both threads).
    print("\nSame runs in cells per CPU-second (robust to other load on the machine):\n")
    print("| descriptor | batched | peer loop | ratio | fftconvolve loop | ratio |\n|---|---:|---:|---:|---:|---:|")
    for r, n in zip(rows, names):
        pr = peers[n]
        print(f"| {r['descriptor']} | {_fmt(r['cells_per_cpu_s'])} | {_fmt(r['peer_cells_per_cpu_s'], 1)} | "
              f"{_fmt(r['cpu_ratio_vs_loop'], 1)}x | {_fmt(pr.get('fft_loop_cpu'), 1)} | "
              f"{_fmt(r['cpu_ratio_vs_fftconvolve'], 1) + 'x' if r['cpu_ratio_vs_fftconvolve'] else '-'} |")
    print("\nPeer loops: " + "; ".join(f"{r['descriptor']}: {r['peer_loop']}" for r in rows))

    if args.stream:
        stream_rows = []
        for n in names:
            s = spawn_worker(n, args, args.stream)
            stream_rows.append(s)
        result["stream"] = stream_rows
        print(f"\n## Streaming {args.stream:,} cells (chunks of {args.chunk_size})\n")
        print("| descriptor | cells | cells/s | peak RSS MB |\n|---|---:|---:|---:|")
        for s in stream_rows:
            print(f"| {s['descriptor']} | {_fmt(s['cells'])} | {_fmt(s['cells_per_s'])} | {_fmt(s['peak_rss_mb'])} |")

    if args.conv_sweep or not quick:
        sweep = run_conv_sweep(128 if quick else 1024, args.cell_size)
        result["conv_sweep"] = sweep
        print("\n## Gabor conv paths (cells per CPU-second, one scale of 8 orientations)\n")
        print("| sigma | kernel | direct | fft | separable | banded |\n|---:|---:|---:|---:|---:|---:|")
        for r in sweep:
            print(f"| {r['sigma']:g} | {r['kernel']}x{r['kernel']} | {_fmt(r['direct'])} | {_fmt(r['fft'])} "
                  f"| {_fmt(r['separable'])} | {_fmt(r.get('banded'))} |")

    ceil = measure_ceilings_apart(quick)
    env.update(peak_gflops=ceil["peak"] / 1e9, bandwidth_gbs=ceil["bandwidth"] / 1e9)
    for r in rows:
        cost = descriptor_cost(build_descriptor({**overrides, "name": r["descriptor"]}), args.cell_size)
        roof = roof_fraction(cost["flops"], cost["bytes"], r["cells_per_s"], ceil["peak"], ceil["bandwidth"])
        r.update(bytes_per_cell=cost["bytes"], gflops=roof["gflops"], roof_fraction=roof["fraction"],
                 roof_bound=roof["bound"])
    print(f"\n## The roof in this run: GEMM {env['peak_gflops']:.0f} GFLOP/s, bandwidth {env['bandwidth_gbs']:.1f} GB/s "
          "(cost model: scripts/ceiling.py)\n")
    print("| descriptor | FLOP/cell | bytes/cell | achieved GFLOP/s | fraction of roof | bound |\n|---|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['descriptor']} | {_fmt(r['implemented_flops'])} | {_fmt(r['bytes_per_cell'])} | {r['gflops']:.1f} | "
              f"{100 * r['roof_fraction']:.1f} % | {r['roof_bound']} |")

    result["wall_s"] = time.perf_counter() - t_start
    print(f"\n(total {result['wall_s']:.1f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
