"""Benchmarks of the classification hot paths, each against its peer measured
in the same run.

1. k-NN (k = 25, 32-d) on many query cells against a 10,000-cell library:
   ours (`asas_torch.classify.knn`) vs scikit-learn's
   ``KNeighborsClassifier(algorithm="brute")`` and FAISS ``IndexFlatL2`` (+ the
   same majority vote), with the share of identical predictions.
   Target: >= 1.3x scikit-learn and >= FAISS.
2. ``classify_archive`` (the engine of ``asas classify``) on a synthetic
   archive of 500x500 PNGs vs merely decoding the same images with
   ``read_image``. Target: >= 70% of the decode rate. Peak memory (max RSS of
   a fresh process) for the archive and for a quarter of it, to show it does
   not grow with the archive.

The archive has 2,000 images in both modes: that is the size the target is
set for (issue 4), and the fixed start-up of a run (forking the workers,
each loading the compiled descriptor kernels: about 0.6 s of a 3 s run at
400 images) would otherwise weigh more than the per-image work.

Usage:
    python scripts/bench_classify.py --quick      # 100k queries, 2,000 images (under a minute)
    python scripts/bench_classify.py              # 1M queries, 2,000 images
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def bench_knn(n_queries: int, n_lib: int = 10_000, dim: int = 32, k: int = 25, seed: int = 0, repeats: int = 2) -> dict:
    import torch
    from sklearn.neighbors import KNeighborsClassifier

    from asas_torch.classify.knn import KNNClassifier, vote

    rng = np.random.default_rng(seed)
    lib = rng.standard_normal((n_lib, dim)).astype(np.float32)
    y = rng.integers(0, 3, n_lib)
    q = rng.standard_normal((n_queries, dim)).astype(np.float32)
    res: dict = {"n_queries": n_queries, "n_library": n_lib, "dim": dim, "k": k,
                 "torch_threads": torch.get_num_threads()}

    try:
        import faiss
    except ImportError:
        faiss = None
    ours = KNNClassifier(k).fit(torch.from_numpy(lib), torch.from_numpy(y), 3)
    ours.predict(torch.from_numpy(q[:2000]))  # warm-up
    sk = KNeighborsClassifier(k, algorithm="brute").fit(lib, y)
    index = None
    if faiss is not None:
        index = faiss.IndexFlatL2(dim)
        index.add(lib)
        res["faiss_threads"] = faiss.omp_get_max_threads()
    best = {"ours": 0.0, "sklearn": 0.0, "faiss": 0.0}
    # Interleaved repeats, best of each: the machine's load moves between runs.
    for _ in range(repeats):
        t = time.perf_counter()
        p_ours = ours.predict(torch.from_numpy(q)).numpy()
        best["ours"] = max(best["ours"], n_queries / (time.perf_counter() - t))
        t = time.perf_counter()
        p_sk = sk.predict(q)
        best["sklearn"] = max(best["sklearn"], n_queries / (time.perf_counter() - t))
        if index is not None:
            t = time.perf_counter()
            _, idx = index.search(q, k)
            p_f = vote(torch.from_numpy(y)[torch.from_numpy(idx)], 3)[0].numpy()
            best["faiss"] = max(best["faiss"], n_queries / (time.perf_counter() - t))
    res["repeats"] = repeats
    res["ours_qps"], res["sklearn_qps"] = best["ours"], best["sklearn"]
    res["faiss_qps"] = best["faiss"] if index is not None else None
    proba = sk.predict_proba(q)
    top = np.sort(proba, 1)
    untied = top[:, -1] > top[:, -2]
    res["agree_sklearn"] = float((p_ours == p_sk).mean())
    res["agree_sklearn_untied_votes"] = float((p_ours[untied] == p_sk[untied]).mean())
    if index is not None:
        res["agree_faiss"] = float((p_ours == p_f).mean())
    res["speedup_vs_sklearn"] = res["ours_qps"] / res["sklearn_qps"]
    if res.get("faiss_qps"):
        res["speedup_vs_faiss"] = res["ours_qps"] / res["faiss_qps"]
    return res


def make_archive(root: Path, n_images: int, seed: int = 0, n_unique: int = 20) -> list[Path]:
    """``n_images`` 500x500 synthetic PNGs (``n_unique`` scenes, copied)."""
    from asas_torch.data.synthetic import make_synthetic_archive

    src = root / "src"
    pairs = make_synthetic_archive(src, min(n_unique, n_images), seed=seed, size=(500, 500))
    out = root / "images"
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n_images):
        dst = out / f"img_{i:05d}.png"
        shutil.copyfile(pairs[i % len(pairs)][0], dst)
        paths.append(dst)
    return paths


_CHILD = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])


def hwm_mb():
    # VmHWM is this process's own peak (ru_maxrss would carry the parent's
    # peak across fork + exec on Linux).
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


import torch
if int(sys.argv[7]) > 0:
    torch.set_num_threads(int(sys.argv[7]))
from asas_torch.classify.batch import classify_archive
from asas_torch.classify.library import TerrainLibrary
lib = TerrainLibrary.load(sys.argv[2])
t = time.perf_counter()
s = classify_archive(sys.argv[3], lib, sys.argv[4], resume=False, progress=False, num_workers=int(sys.argv[5]),
                     overlays=sys.argv[6] == "1")
dt = time.perf_counter() - t
print(json.dumps({"images": s.images, "cells": s.cells, "seconds": dt,
                  "stage_s": s.stage_s, "max_rss_mb": hwm_mb()}))
"""


def bench_archive(n_images: int, workdir: Path, workers: int = 0, overlays: bool = True, threads: int = 0) -> dict:
    from asas_torch.classify.build import library_from_cells
    from asas_torch.data.cells import load_cell_folder
    from asas_torch.data.readers import read_image
    from asas_torch.data.synthetic import make_synthetic_cells

    cells_dir = make_synthetic_cells(workdir / "cells", n_per_class=100, seed=1)
    lib = library_from_cells(load_cell_folder(cells_dir, ["sand", "bedrock", "gravel"]))
    lib_path = lib.save(workdir / "lib.pt")
    paths = make_archive(workdir / "archive", n_images)
    quarter = workdir / "archive_quarter"
    quarter.mkdir()
    for p in paths[: max(1, n_images // 4)]:
        shutil.copyfile(p, quarter / p.name)

    # Decode-only peer: the same reader, same files, same process kind.
    for p in paths[:20]:
        read_image(p)
    t = time.perf_counter()
    for p in paths:
        read_image(p)
    decode_s = time.perf_counter() - t

    def child(folder: Path, out: Path) -> dict:
        r = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT), str(lib_path), str(folder), str(out),
                            str(workers), "1" if overlays else "0", str(threads)],
                           capture_output=True, text=True, check=True)
        return json.loads(r.stdout.strip().splitlines()[-1])

    small = child(quarter, workdir / "out_quarter")
    full = child(workdir / "archive" / "images", workdir / "out_full")
    return {
        "n_images": n_images,
        "workers": workers,
        "torch_threads": threads or "default",
        "overlays": overlays,
        "decode_images_per_s": n_images / decode_s,
        "classify_images_per_s": full["images"] / full["seconds"],
        "classify_cells_per_s": full["cells"] / full["seconds"],
        "ratio_to_decode": (full["images"] / full["seconds"]) / (n_images / decode_s),
        "max_rss_mb_full": full["max_rss_mb"],
        "max_rss_mb_quarter": small["max_rss_mb"],
        "quarter_images": small["images"],
        "stage_s_full": full["stage_s"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="100k k-NN queries instead of 1M (the archive stays 2,000 images)")
    ap.add_argument("--queries", type=int, help="k-NN queries (default 1,000,000; quick 100,000)")
    ap.add_argument("--images", type=int, default=2_000, help="archive images (default 2,000, also with --quick)")
    ap.add_argument("--skip-knn", action="store_true")
    ap.add_argument("--repeats", type=int, default=2, help="interleaved k-NN repeats, best of each (default 2)")
    ap.add_argument("--workers", type=int, default=None,
                    help="worker processes for classify (default: as `asas classify`, one per core up to 4)")
    ap.add_argument("--no-overlays", action="store_true", help="classify without writing overlays")
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads in the classify process (default: as `asas classify`, 1 with workers)")
    ap.add_argument("--skip-archive", action="store_true")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    from asas_torch.classify.batch import run_settings

    args.workers, args.threads = run_settings(args.workers, args.threads)
    n_q = args.queries or (100_000 if args.quick else 1_000_000)
    n_img = args.images
    results: dict = {}
    if not args.skip_knn:
        r = bench_knn(n_q, repeats=args.repeats)
        results["knn"] = r
        print(f"k-NN k=25, 32-d, {n_q:,} queries x {r['n_library']:,} library (best of {r['repeats']} interleaved runs):")
        print(f"  ours     {r['ours_qps']:>10,.0f} queries/s")
        print(f"  sklearn  {r['sklearn_qps']:>10,.0f} queries/s   ours/sklearn = {r['speedup_vs_sklearn']:.2f}x "
              f"(target >= 1.3x); same predictions {100 * r['agree_sklearn']:.3f}% "
              f"({100 * r['agree_sklearn_untied_votes']:.3f}% where the vote is not tied)")
        if r.get("faiss_qps"):
            print(f"  faiss    {r['faiss_qps']:>10,.0f} queries/s   ours/faiss = {r['speedup_vs_faiss']:.2f}x "
                  f"(target >= 1.0x); same predictions {100 * r['agree_faiss']:.3f}%")
    if not args.skip_archive:
        with tempfile.TemporaryDirectory() as tmp:
            r = bench_archive(n_img, Path(tmp), args.workers, not args.no_overlays, args.threads)
        results["archive"] = r
        print(f"classify archive of {n_img:,} 500x500 PNGs (workers {args.workers}, overlays {not args.no_overlays}, "
              f"torch threads {args.threads or 'default'}):")
        print(f"  decode only  {r['decode_images_per_s']:>8.1f} images/s")
        print(f"  classify     {r['classify_images_per_s']:>8.1f} images/s ({r['classify_cells_per_s']:,.0f} cells/s)"
              f"  = {100 * r['ratio_to_decode']:.0f}% of decode (target >= 70%)")
        print("  time by stage (s): " + ", ".join(f"{k} {v:.2f}" for k, v in r["stage_s_full"].items()))
        print(f"  peak RSS: {r['max_rss_mb_full']:.0f} MB for {n_img} images, {r['max_rss_mb_quarter']:.0f} MB for "
              f"{r['quarter_images']}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
