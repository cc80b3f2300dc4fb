"""Benchmark of the k-NN (k = 25, 32-d descriptors by default, ``--dim``), each way against its
peers measured in the same run, at libraries of 10,000 and 100,000 cells.

Per library size:

- ours: ``KNNClassifier.predict`` (:mod:`asas_torch.classify.knn`, the tiled
  compiled selection on the CPU);
- FAISS ``IndexFlatL2`` (exact brute force), the same ``k``, its neighbours
  voted the same way; the share of identical predictions and of identical
  neighbour lists is checked (target: ours >= 2.5x FAISS, same predictions);
- scikit-learn ``KNeighborsClassifier(algorithm="brute")`` (its vote breaks
  ties by the lower class, ours by the nearer neighbour: agreement is given
  where its vote is not tied);
- the fraction of the machine's roof each achieves: the GEMM peak and the
  memory bandwidth measured in the same run, FLOPs and bytes per query from
  the cost model in ``scripts/ceiling.py`` (shared with
  ``scripts/roofline.py``);
- the FIFO library's add/evict cycle: ``TerrainLibrary.add`` of one image's
  60 cells at a time into a library full to its per-class capacity (so
  every add evicts), in cells/s, with the library checked against a
  reference FIFO afterwards;
- the process's peak RSS after each size;
- the search's own distance product alone (a block of 256 queries, the
  block of a search this large, times a 5,120-row tile, one product per
  core at once, as the search runs them): ``torch.mm`` ``D + 1`` deep on the
  float32 path, ``torch._int_mm`` ``D`` deep on the int8 path (which large
  libraries take on CPUs with int8 dot products; the page says which path
  each size took): the rate this shape of product reaches on the machine,
  and so the most an exact search of that form could be against FAISS
  (that rate, in queries per second, over FAISS's).

Rates are queries per second of wall time (best of the interleaved
repeats) and per CPU-second (process time over all threads, which other load
on the machine disturbs less); ratios are taken in the same run.

Usage:
    python scripts/bench_knn.py --quick --json docs/results/bench/knn.json --md docs/results/bench/knn.md
    python scripts/bench_knn.py                  # full sizes (200,000 / 20,000 queries)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ceiling import knn_cost, measure_ceilings_apart, roof_fraction, roof_peak  # noqa: E402

K, N_CLASSES = 25, 3
#: Descriptor length by default: 32, the length the issue-15 targets were set
#: at (HOG before issue 12); today's HOG is 24 (`--dim 24`).
DIM = 32
TARGET_VS_FAISS = 2.5
ADD_BATCH = 60  # cells of one 500x500 image below the far field


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def bench_search(n_lib: int, n_queries: int, repeats: int, ceil: dict, seed: int = 0, dim: int = DIM) -> dict:
    import torch
    from sklearn.neighbors import KNeighborsClassifier

    from asas_torch.classify.knn import KNNClassifier, vote

    rng = np.random.default_rng(seed)
    lib = rng.standard_normal((n_lib, dim), dtype=np.float32)
    y = rng.integers(0, N_CLASSES, n_lib)
    q = rng.standard_normal((n_queries, dim), dtype=np.float32)
    q_t = torch.from_numpy(q)
    y_t = torch.from_numpy(y)

    ours = KNNClassifier(K).fit(torch.from_numpy(lib), y_t, N_CLASSES)
    ours.predict(q_t[:4096])  # compile / warm up (a large search: the int8 path where it applies)
    sk = KNeighborsClassifier(K, algorithm="brute").fit(lib, y)
    peers = {"ours": lambda: ours.predict(q_t).numpy(), "sklearn": lambda: sk.predict(q)}
    try:
        import faiss
    except ImportError:
        faiss = None
    if faiss is not None:
        index = faiss.IndexFlatL2(dim)
        index.add(lib)
        index.search(q[:256], K)

        def faiss_predict():
            _, idx = index.search(q, K)
            return vote(y_t[torch.from_numpy(idx)], N_CLASSES)[0].numpy()

        peers["faiss"] = faiss_predict
    wall = {p: float("inf") for p in peers}
    cpu = {p: float("inf") for p in peers}
    preds = {}
    for _ in range(repeats):  # interleaved: the machine's load moves between runs
        for name, fn in peers.items():
            w, c, preds[name] = _timed(fn)
            wall[name], cpu[name] = min(wall[name], w), min(cpu[name], c)
    cost = knn_cost(n_lib, dim, n_queries=n_queries)  # ours, on the path this machine takes
    peer_cost = knn_cost(n_lib, dim, int8=False)  # the peers compute in float32
    res: dict = {"n_library": n_lib, "n_queries": n_queries, "k": K, "dim": dim, "repeats": repeats,
                 "path": cost["path"], "flop_per_query": cost["flops"], "bytes_per_query": cost["bytes"], "peers": {}}
    for name in peers:
        qps = n_queries / wall[name]
        c = cost if name == "ours" else peer_cost
        roof = roof_fraction(c["flops"], c["bytes"], qps, roof_peak(c["peak_key"], ceil["peak"], ceil.get("int8_peak")),
                             ceil["bandwidth"])
        res["peers"][name] = {"queries_per_s": qps, "queries_per_cpu_s": n_queries / cpu[name],
                              "gflop_per_s": roof["gflops"], "fraction_of_roof": roof["fraction"],
                              "roof_bound": roof["bound"]}
    proba = sk.predict_proba(q)
    top = np.sort(proba, 1)
    untied = top[:, -1] > top[:, -2]
    res["agree_sklearn_untied_votes"] = float((preds["ours"][untied] == preds["sklearn"][untied]).mean())
    if faiss is not None:
        res["agree_faiss"] = float((preds["ours"] == preds["faiss"]).mean())
        m = min(n_queries, 20_000)
        _, f_idx = index.search(q[:m], K)
        o_idx = ours.kneighbors(q_t[:m], return_distance=False).numpy()
        res["same_neighbour_sets_faiss"] = float((np.sort(o_idx, 1) == np.sort(f_idx, 1)).all(1).mean())
        for name in ("queries_per_s", "queries_per_cpu_s"):
            res[f"ours_vs_faiss_{name}"] = res["peers"]["ours"][name] / res["peers"]["faiss"][name]
    for name in ("queries_per_s", "queries_per_cpu_s"):
        res[f"ours_vs_sklearn_{name}"] = res["peers"]["ours"][name] / res["peers"]["sklearn"][name]
    res["peak_rss_mb"] = peak_rss_mb()
    return res


def tile_shape(dim: int, int8: bool = False) -> tuple[int, int, int]:
    """``(rows, depth, width)`` of the search's distance product in a large
    search: a block of queries, ``dim + 1`` deep (``dim`` on the int8
    path), one library tile."""
    from asas_torch.classify import knn_tiles

    return knn_tiles._LARGE_BLOCK_ROWS, dim if int8 else dim + 1, knn_tiles._TILE_ROWS


def tile_product_rate(dim: int, seconds: float = 1.0, int8: bool = False) -> float:
    """Operations/s (FLOP/s for float32) of the search's distance product
    alone, the :func:`tile_shape` ``torch.mm`` (``torch._int_mm``) into a
    preallocated tile, one per core at once on threads of their own (torch
    on one thread each), as :func:`asas_torch.classify.knn_tiles.tiled_search`
    runs them."""
    from concurrent.futures import ThreadPoolExecutor

    import torch

    rows, depth, width = tile_shape(dim, int8)
    workers = max(1, torch.get_num_threads())
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        def run(reps: int) -> None:
            if int8:
                a = torch.randint(-127, 128, (rows, depth), dtype=torch.int8)
                b = torch.randint(-127, 128, (depth, width), dtype=torch.int8)
                out = torch.empty(rows, width, dtype=torch.int32)
                for _ in range(reps):
                    torch._int_mm(a, b, out=out)
                return
            a, b, out = torch.randn(rows, depth), torch.randn(depth, width), torch.empty(rows, width)
            for _ in range(reps):
                torch.mm(a, b, out=out)

        run(20)
        t0 = time.perf_counter()
        run(50)
        reps = max(50, int(50 * seconds / max(time.perf_counter() - t0, 1e-6)))
        best = 0.0
        for _ in range(3):
            with ThreadPoolExecutor(workers) as pool:
                t0 = time.perf_counter()
                list(pool.map(run, [reps] * workers))
                best = max(best, 2.0 * rows * depth * width * reps * workers / (time.perf_counter() - t0))
        return best
    finally:
        torch.set_num_threads(before)


def bench_fifo(n_lib: int, n_adds: int, seed: int = 1, dim: int = DIM) -> dict:
    """``TerrainLibrary.add`` of ADD_BATCH cells at a time into a full FIFO
    library (capacity n_lib / 3 per class), checked against a reference FIFO."""
    import torch

    from asas_torch.classify.library import TerrainLibrary

    rng = np.random.default_rng(seed)
    cap = n_lib // N_CLASSES
    y0 = np.repeat(np.arange(N_CLASSES), cap)
    lib = TerrainLibrary(torch.from_numpy(rng.standard_normal((len(y0), dim), dtype=np.float32)),
                         torch.from_numpy(y0), torch.from_numpy(rng.random(len(y0), dtype=np.float32)),
                         ["sand", "bedrock", "gravel"], capacity=cap)
    # Reference: per class, a deque of (id) with the oldest left; ids are the
    # first descriptor column, unique by construction.
    ref = {c: deque(lib.descriptors[lib.labels == c][:, 0].tolist(), maxlen=cap) for c in range(N_CLASSES)}
    batches = []
    for _ in range(n_adds):
        d = rng.standard_normal((ADD_BATCH, dim), dtype=np.float32)
        batches.append((torch.from_numpy(d), torch.from_numpy(rng.integers(0, N_CLASSES, ADD_BATCH)),
                        torch.from_numpy(rng.random(ADD_BATCH, dtype=np.float32))))
    lib.add(*batches[0])
    for c, v in zip(batches[0][1].tolist(), batches[0][0][:, 0].tolist()):
        ref[c].append(v)
    w, c, _ = _timed(lambda: [lib.add(*b) for b in batches[1:]])
    for d, yb, _ in batches[1:]:
        for cls, v in zip(yb.tolist(), d[:, 0].tolist()):
            ref[cls].append(v)
    exact = all(sorted(lib.descriptors[lib.labels == cl][:, 0].tolist()) == sorted(ref[cl]) for cl in ref)
    n = (n_adds - 1) * ADD_BATCH
    return {"n_library": len(lib), "capacity_per_class": cap, "batch": ADD_BATCH, "adds": n_adds - 1,
            "cells_per_s": n / w, "cells_per_cpu_s": n / c, "adds_per_s": (n_adds - 1) / w,
            "same_as_reference_fifo": bool(exact)}


def markdown(results: dict) -> str:
    m = results["machine"]
    lines = [f"# k-NN benchmark ({'quick' if results['quick'] else 'full'})", "",
             f"torch {m['torch']}, {m['torch_threads']} threads of {m['cores']} cores, FAISS "
             f"{m.get('faiss') or 'absent'} ({m.get('faiss_threads', '-')} threads), load average (1 min) "
             f"{m['load_1min']:.2f}; k = {K}, {results['dim']}-d, {N_CLASSES} classes; the roof in this run: GEMM "
             f"{results['ceiling']['peak'] / 1e9:.0f} GFLOP/s"
             + (f", int8 GEMM {results['ceiling']['int8_peak'] / 1e9:.0f} G operations/s"
                if results['ceiling'].get('int8_peak') else "")
             + f", bandwidth {results['ceiling']['bandwidth'] / 1e9:.1f} GB/s "
             "(cost model: scripts/ceiling.py)", "",
             "| library | queries | way | queries/s | queries/CPU-s | GFLOP/s | fraction of roof | "
             "ours / way (wall) | ours / way (CPU) |",
             "|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in results["search"]:
        ours = r["peers"]["ours"]
        for name, p in r["peers"].items():
            rw = ours["queries_per_s"] / p["queries_per_s"]
            rc = ours["queries_per_cpu_s"] / p["queries_per_cpu_s"]
            lines.append(f"| {r['n_library']:,} | {r['n_queries']:,} | {name} | {p['queries_per_s']:,.0f} | "
                         f"{p['queries_per_cpu_s']:,.0f} | {p['gflop_per_s']:.1f} | "
                         f"{100 * p['fraction_of_roof']:.1f} % | "
                         + ("-" if name == "ours" else f"{rw:.2f}x") + " | "
                         + ("-" if name == "ours" else f"{rc:.2f}x") + " |")
    lines += ["", f"Target: ours >= {TARGET_VS_FAISS}x FAISS IndexFlatL2 with the same predictions.", ""]
    if "tile_product_gflops" in results:
        rows, depth, width = tile_shape(results["dim"])
        text = (f"The search's distance product alone, one per core at once, in this run: float32 ({rows} x {depth} "
                f"x {width:,} `torch.mm`) **{results['tile_product_gflops']:.1f} GFLOP/s**")
        if results.get("tile_product_int8_gops"):
            text += (f", int8 ({rows} x {depth - 1} x {width:,} `torch._int_mm`) "
                     f"**{results['tile_product_int8_gops']:.1f} G operations/s**")
        lines += [text + ". An exact search of either form cannot beat its product's rate, so the rate of the "
                  "path a size takes bounds the ratio to FAISS:", "",
                  "| library | path | ours, % of the product alone | the most an exact search at that rate is "
                  "against FAISS |", "|---:|---|---:|---:|"]
        for r in results["search"]:
            if "max_exact_vs_faiss" in r:
                lines.append(f"| {r['n_library']:,} | {r.get('path', 'float32')} | "
                             f"{100 * r['ours_of_tile_product']:.0f} % | {r['max_exact_vs_faiss']:.2f}x |")
        lines += [""]
    lines += [
              "| library | same predictions as FAISS | same neighbour sets as FAISS | same predictions as "
              "scikit-learn (untied votes) | peak RSS MB |", "|---:|---:|---:|---:|---:|"]
    for r in results["search"]:
        f1 = f"{100 * r['agree_faiss']:.3f} %" if "agree_faiss" in r else "-"
        f2 = f"{100 * r['same_neighbour_sets_faiss']:.3f} %" if "same_neighbour_sets_faiss" in r else "-"
        lines.append(f"| {r['n_library']:,} | {f1} | {f2} | {100 * r['agree_sklearn_untied_votes']:.3f} % | "
                     f"{r['peak_rss_mb']:.0f} |")
    lines += ["", f"FIFO library, `TerrainLibrary.add` of {ADD_BATCH} cells at a time into a full library "
              "(every add evicts the oldest of each class over capacity):", "",
              "| library | capacity/class | adds | cells/s | cells/CPU-s | same as a reference FIFO |",
              "|---:|---:|---:|---:|---:|---|"]
    for f in results["fifo"]:
        lines.append(f"| {f['n_library']:,} | {f['capacity_per_class']:,} | {f['adds']} | {f['cells_per_s']:,.0f} | "
                     f"{f['cells_per_cpu_s']:,.0f} | {f['same_as_reference_fifo']} |")
    lines += ["", "FLOP per query: the distance product (2 N D) and the merge's comparisons (3 N); on the int8 path the "
              "product in int8 operations (its roof the int8 GEMM's) and 10 N for the lower bounds and the merge; "
              "bytes: the query and the library (int8 rows and four float32 terms on the int8 path) once per "
              f"{tile_shape(results['dim'])[0]}-query block, and on the int8 path the candidates' rows. "
              "Regenerate with the command in "
              "`scripts/bench_knn.py`'s "
              "docstring."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer queries (20,000 / 2,000), under a minute")
    ap.add_argument("--libraries", default="10000,100000", help="library sizes (default 10000,100000)")
    ap.add_argument("--queries", type=int, help="queries at 10,000 library cells (scaled down by the library "
                                                "size above it; default 200,000, quick 20,000)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats, best of each (default 3)")
    ap.add_argument("--adds", type=int, help="FIFO adds of 60 cells (default 400, quick 60)")
    ap.add_argument("--dim", type=int, default=DIM, help=f"descriptor length (default {DIM}; today's HOG: 24)")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    ap.add_argument("--md", metavar="PATH", help="also write the tables as markdown")
    args = ap.parse_args(argv)
    import torch

    sizes = [int(s) for s in args.libraries.split(",") if s.strip()]
    if not sizes or min(sizes) < 16 * K:
        ap.error(f"--libraries: sizes must be at least {16 * K}, got {args.libraries!r}")
    base_q = args.queries or (20_000 if args.quick else 200_000)
    adds = args.adds or (60 if args.quick else 400)
    ceil = measure_ceilings_apart(args.quick)
    machine = {"torch": torch.__version__, "torch_threads": torch.get_num_threads(), "cores": os.cpu_count(),
               "load_1min": os.getloadavg()[0], "python": platform.python_version()}
    try:
        import faiss

        machine["faiss"], machine["faiss_threads"] = faiss.__version__, faiss.omp_get_max_threads()
    except ImportError:
        pass
    if args.dim < 1:
        ap.error(f"--dim: expected a positive descriptor length, got {args.dim}")
    results: dict = {"quick": args.quick, "machine": machine, "ceiling": ceil, "dim": args.dim, "search": [],
                     "fifo": []}
    from asas_torch.classify import knn_tiles

    tile = {False: tile_product_rate(args.dim, 0.3 if args.quick else 1.0)}
    results["tile_product_gflops"] = tile[False] / 1e9
    print(f"the search's distance product alone ({' x '.join(f'{v:,}' for v in tile_shape(args.dim))}, one per core): "
          f"{tile[False] / 1e9:.1f} GFLOP/s")
    if any(knn_tiles.takes_int8(n, args.dim, K) for n in sizes):  # the rate of the int8 product too
        tile[True] = tile_product_rate(args.dim, 0.3 if args.quick else 1.0, int8=True)
        results["tile_product_int8_gops"] = tile[True] / 1e9
        print(f"the int8 product alone ({' x '.join(f'{v:,}' for v in tile_shape(args.dim, True))}, one per core): "
              f"{tile[True] / 1e9:.1f} G operations/s")
    for n_lib in sizes:
        n_q = max(1000, base_q * 10_000 // max(n_lib, 10_000))
        r = bench_search(n_lib, n_q, args.repeats, ceil, dim=args.dim)
        results["search"].append(r)
        print(f"k-NN k={K}, {args.dim}-d, {n_q:,} queries x {n_lib:,} library (best of {args.repeats}):")
        for name, p in r["peers"].items():
            extra = ""
            if name != "ours":
                extra = (f"   ours/{name} = {r['peers']['ours']['queries_per_s'] / p['queries_per_s']:.2f}x wall, "
                         f"{r['peers']['ours']['queries_per_cpu_s'] / p['queries_per_cpu_s']:.2f}x CPU")
            print(f"  {name:<8}{p['queries_per_s']:>10,.0f} q/s {p['queries_per_cpu_s']:>10,.0f} q/CPU-s "
                  f"{100 * p['fraction_of_roof']:5.1f} % of the roof{extra}")
        if "faiss" in r["peers"]:
            int8 = r["path"] == "int8"
            product_qps = tile[int8] / (2.0 * tile_shape(args.dim, int8)[1] * n_lib)  # queries/s of the product alone
            r["ours_of_tile_product"] = r["peers"]["ours"]["queries_per_s"] / product_qps
            r["max_exact_vs_faiss"] = product_qps / r["peers"]["faiss"]["queries_per_s"]
            print(f"  {r['path']} path, at {100 * r['ours_of_tile_product']:.0f} % of its product alone; an exact "
                  f"search at the product's rate would be {r['max_exact_vs_faiss']:.2f}x FAISS")
        if "agree_faiss" in r:
            print(f"  same predictions as FAISS {100 * r['agree_faiss']:.3f} %, same neighbour sets "
                  f"{100 * r['same_neighbour_sets_faiss']:.3f} % (target ours/faiss >= {TARGET_VS_FAISS}x)")
        print(f"  same predictions as scikit-learn where its vote is not tied "
              f"{100 * r['agree_sklearn_untied_votes']:.3f} %; peak RSS {r['peak_rss_mb']:.0f} MB")
        f = bench_fifo(n_lib, adds, dim=args.dim)
        results["fifo"].append(f)
        print(f"  FIFO add/evict, {ADD_BATCH} cells per add into {f['n_library']:,}: {f['cells_per_s']:,.0f} cells/s "
              f"({f['cells_per_cpu_s']:,.0f} per CPU-s); same as a reference FIFO: {f['same_as_reference_fifo']}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    if args.md:
        Path(args.md).write_text(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
