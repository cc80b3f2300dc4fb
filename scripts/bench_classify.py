"""Benchmarks of the classification hot paths, each against its peer measured
in the same run. (The k-NN itself, against FAISS and scikit-learn at 10,000
and 100,000 library cells, is ``scripts/bench_knn.py``.)

1. ``classify_archive`` (the engine of ``asas classify``) on a synthetic
   archive of 500x500 PNGs vs merely decoding the same images with
   ``read_image``. Target: >= 70% of the decode rate. Peak memory (max RSS of
   a fresh process) for the archive and for a quarter of it, to show it does
   not grow with the archive. The same archive on Dask (``--dask local:2``,
   a LocalCluster of two single-threaded workers): images/s against the
   local path (target >= 85%) and identical labels.
2. Real 1024x1024 16-bit PDS products (copies of the MSL RAD / RAS and MER
   FFL products in ``../shared/data/pds``) through ``classify_archive`` with
   the pretrained HOG library, against merely reading them (one process,
   and as many processes as classify uses). Target: >= 70%.

The archive has 2,000 images in both modes: that is the size the target is
set for (issue 4), and the fixed start-up of a run (forking the workers,
each loading the compiled descriptor kernels: about 0.6 s of a 3 s run at
400 images) would otherwise weigh more than the per-image work.

Usage:
    python scripts/bench_classify.py --quick      # 2,000 images, 120 PDS products
    python scripts/bench_classify.py              # 2,000 images, 300 PDS products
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


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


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
opts = json.loads(sys.argv[2])


def hwm_mb():
    # VmHWM is this process's own peak (ru_maxrss would carry the parent's
    # peak across fork + exec on Linux).
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


import torch
if opts["threads"] > 0:
    torch.set_num_threads(opts["threads"])
from asas_torch.archive import classify_archive
from asas_torch.classify.library import TerrainLibrary
lib = TerrainLibrary.load(opts["library"])
client = None
t_start = time.perf_counter()
if opts.get("dask"):
    from asas_torch.archive.dask_runner import make_client
    client = make_client(opts["dask"])
    client.run(lambda: None)  # workers up (make_client warmed them)
startup = time.perf_counter() - t_start
t = time.perf_counter()
s = classify_archive(opts["inputs"], lib, opts["out"], resume=False, progress=False, num_workers=opts["workers"],
                     overlays=opts["overlays"], client=client, partition_size=opts.get("partition_size"))
dt = time.perf_counter() - t
if client is not None:
    client.close()
    client.cluster.close()
print(json.dumps({"images": s.run_images, "cells": s.run_cells, "seconds": dt, "startup_s": startup,
                  "partitions": s.partitions, "stage_s": s.stage_s, "max_rss_mb": hwm_mb(),
                  "worker_peak_rss_mb": s.worker_peak_rss_mb}))
"""


def run_child(library: Path, inputs: str, out: Path, workers: int, overlays: bool, threads: int,
              dask: str | None = None, partition_size: int | None = None) -> dict:
    """``classify_archive`` in a fresh process (its own peak memory)."""
    opts = {"library": str(library), "inputs": inputs, "out": str(out), "workers": workers, "overlays": overlays,
            "threads": threads, "dask": dask, "partition_size": partition_size}
    r = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT), json.dumps(opts)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"benchmark child failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _sorted_labels(out: Path):
    from asas_torch.archive.writers import read_cells

    t = read_cells(out, ["image", "row", "col", "label"]).to_pandas()
    t["name"] = t["image"].map(lambda p: Path(p).name)
    return t.sort_values(["name", "row", "col"])[["name", "row", "col", "label"]].reset_index(drop=True)


def bench_archive(n_images: int, workdir: Path, workers: int = 0, overlays: bool = True, threads: int = 0,
                  dask: str | None = None) -> dict:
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

    # Decode-only peer: the same reader, same files, one process.
    for p in paths[:20]:
        read_image(p)
    t = time.perf_counter()
    for p in paths:
        read_image(p)
    decode_s = time.perf_counter() - t

    images = str(workdir / "archive" / "images")
    # One partition size for both sizes (the automatic one of the full
    # archive): a worker holds a partition's rows until its part is written,
    # so the memory bound is set by the partition and the batch, and the
    # comparison shows that the archive's size adds nothing.
    psize = max(16, -(-n_images // (8 * max(1, workers))))
    small = run_child(lib_path, str(quarter), workdir / "out_quarter", workers, overlays, threads, partition_size=psize)
    full = run_child(lib_path, images, workdir / "out_full", workers, overlays, threads, partition_size=psize)
    res = {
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
        "worker_peak_rss_mb_full": full["worker_peak_rss_mb"],
        "worker_peak_rss_mb_quarter": small["worker_peak_rss_mb"],
        "quarter_images": small["images"],
        "stage_s_full": full["stage_s"],
        "partitions_full": full["partitions"],
        "partition_size": psize,
    }
    if dask:
        d = run_child(lib_path, images, workdir / "out_dask", workers, overlays, 0, dask=dask)
        same = _sorted_labels(workdir / "out_full").equals(_sorted_labels(workdir / "out_dask"))
        res["dask"] = {
            "spec": dask,
            "images_per_s": d["images"] / d["seconds"],
            "images_per_s_with_startup": d["images"] / (d["seconds"] + d["startup_s"]),
            "startup_s": d["startup_s"],
            "partitions": d["partitions"],
            "ratio_to_local": (d["images"] / d["seconds"]) / res["classify_images_per_s"],
            "ratio_to_local_with_startup": (d["images"] / (d["seconds"] + d["startup_s"])) / res["classify_images_per_s"],
            "identical_labels": bool(same),
            "client_max_rss_mb": d["max_rss_mb"],
            "worker_peak_rss_mb": d["worker_peak_rss_mb"],
        }
    return res


#: The real 16-bit products of ../shared/data/pds used for the PDS rate.
PDS_PRODUCTS = ("NRB_701384494RAD_F0933408NCAM00200M1.IMG", "RLB_701384675RAS_F0933408RHAZ00337M1.IMG",
                "1n579700548ffld2fcp1981l0m1.img")


def bench_pds(n_products: int, workdir: Path, pds_root: Path, workers: int, threads: int) -> dict:
    """Real 1024x1024 16-bit products (copies of three) through ``classify_archive``
    with the pretrained HOG library, against reading them with ``read_image``:
    in one process, and in ``workers`` processes (the machine's read rate)."""
    from concurrent.futures import ProcessPoolExecutor

    from asas_torch.data.readers import read_image

    src = [pds_root / n for n in PDS_PRODUCTS if (pds_root / n).is_file()]
    if not src:
        return {"skipped": f"no PDS products in {pds_root}"}
    folder = workdir / "pds"
    folder.mkdir()
    paths = []
    for i in range(n_products):
        p = src[i % len(src)]
        dst = folder / f"c{i:05d}_{p.name}"
        shutil.copyfile(p, dst)
        paths.append(dst)
    for p in paths[:6]:
        read_image(p)
    t = time.perf_counter()
    for p in paths:
        read_image(p)
    read_1 = n_products / (time.perf_counter() - t)
    n_par = max(1, workers)
    with ProcessPoolExecutor(n_par) as pool:
        list(pool.map(read_image, paths[: 2 * n_par]))
        t = time.perf_counter()
        for _ in pool.map(read_image, paths, chunksize=8):
            pass
        read_n = n_products / (time.perf_counter() - t)
    lib = ROOT / "checkpoints" / "hog.pt"
    r = run_child(lib, str(folder), workdir / "out_pds", workers, True, threads)
    rate = r["images"] / r["seconds"]
    return {"n_products": n_products, "shape": list(read_image(paths[0]).shape), "read_per_s_1proc": read_1,
            f"read_per_s_{n_par}proc": read_n, "classify_per_s": rate, "ratio_to_read_1proc": rate / read_1,
            "ratio_to_read_parallel": rate / read_n, "workers": workers, "cells": r["cells"],
            "max_rss_mb": r["max_rss_mb"], "stage_s": r["stage_s"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="120 PDS products instead of 300 (the archive stays 2,000 images)")
    ap.add_argument("--images", type=int, default=2_000, help="archive images (default 2,000, also with --quick)")
    ap.add_argument("--workers", type=int, default=None,
                    help="worker processes for classify (default: as `asas classify`, one per core up to 4)")
    ap.add_argument("--no-overlays", action="store_true", help="classify without writing overlays")
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads in the classify process (default: as `asas classify`, 1 with workers)")
    ap.add_argument("--skip-archive", action="store_true")
    ap.add_argument("--dask", default="local:2", help="also run the archive on this Dask spec (default local:2; "
                                                       "'none' to skip)")
    ap.add_argument("--pds", type=int, default=None,
                    help="real 16-bit PDS products to classify (copies; default 300, quick 120; 0 to skip)")
    ap.add_argument("--pds-root", default=str(ROOT.parent / "shared" / "data" / "pds"))
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    from asas_torch.archive import run_settings

    args.workers, args.threads = run_settings(args.workers, args.threads)
    n_img = args.images
    results: dict = {}
    if not args.skip_archive:
        with tempfile.TemporaryDirectory() as tmp:
            r = bench_archive(n_img, Path(tmp), args.workers, not args.no_overlays, args.threads,
                              None if args.dask == "none" else args.dask)
        results["archive"] = r
        print(f"classify archive of {n_img:,} 500x500 PNGs (workers {args.workers}, overlays {not args.no_overlays}, "
              f"torch threads {args.threads or 'default'}):")
        print(f"  decode only  {r['decode_images_per_s']:>8.1f} images/s")
        print(f"  classify     {r['classify_images_per_s']:>8.1f} images/s ({r['classify_cells_per_s']:,.0f} cells/s)"
              f"  = {100 * r['ratio_to_decode']:.0f}% of decode (target >= 70%)")
        print("  time by stage (s): " + ", ".join(f"{k} {v:.2f}" for k, v in r["stage_s_full"].items()))
        print(f"  peak RSS: {r['max_rss_mb_full']:.0f} MB for {n_img} images, {r['max_rss_mb_quarter']:.0f} MB for "
              f"{r['quarter_images']} (this process); workers {r['worker_peak_rss_mb_full']:.0f} MB / "
              f"{r['worker_peak_rss_mb_quarter']:.0f} MB")
        if "dask" in r:
            d = r["dask"]
            print(f"  dask {d['spec']:<8}{d['images_per_s']:>8.1f} images/s = {100 * d['ratio_to_local']:.0f}% of the "
                  f"local path (target >= 85%); {100 * d['ratio_to_local_with_startup']:.0f}% counting the cluster's "
                  f"{d['startup_s']:.1f}s start; {d['partitions']} partitions; identical labels: {d['identical_labels']}; "
                  f"worker peak RSS {d['worker_peak_rss_mb']:.0f} MB")
    n_pds = args.pds if args.pds is not None else (120 if args.quick else 300)
    if n_pds > 0:
        with tempfile.TemporaryDirectory() as tmp:
            r = bench_pds(n_pds, Path(tmp), Path(args.pds_root), args.workers, args.threads)
        results["pds"] = r
        if "skipped" in r:
            print(f"PDS products: skipped ({r['skipped']})")
        else:
            par = [k for k in r if k.startswith("read_per_s_") and k != "read_per_s_1proc"][0]
            print(f"classify {n_pds} real 16-bit PDS products {r['shape'][0]}x{r['shape'][1]} (workers {r['workers']}):")
            print(f"  read only    {r['read_per_s_1proc']:>8.1f} products/s in one process, {r[par]:.1f} in "
                  f"{par.rsplit('_', 1)[1]}")
            print(f"  classify     {r['classify_per_s']:>8.1f} products/s = {100 * r['ratio_to_read_1proc']:.0f}% of "
                  f"one process's read rate, {100 * r['ratio_to_read_parallel']:.0f}% of the parallel read rate "
                  f"(target >= 70%)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
