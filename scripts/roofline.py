"""The roofline of this machine and where each stage of ASAS sits on it.

Measures, in one run:

1. the ceilings: dense float32 GEMM FLOP/s (``torch.mm``, all threads) and
   memory bandwidth (numpy copy and triad over arrays far larger than the
   caches, STREAM style);
2. each stage's rate on this machine: reading a 500x500 PNG and a
   1024x1024 16-bit PDS product, preprocessing (crop + tile), HOG, GIST,
   MR8 Textons, k-NN (k = 25, 32-d, 10,000 and 100,000 library cells), and
   classifying an archive end to end (from ``scripts/bench_classify.py``'s
   last full run, ``docs/results/bench/classify.json``);
3. each stage's FLOPs and bytes per cell as run (the cost model and the
   ceilings are ``scripts/ceiling.py``, shared with the benchmarks),

and writes ``docs/performance.md`` (the table: achieved GFLOP/s and GB/s,
the fraction of the ceiling that bounds the stage, where the rest of the
time goes) and ``docs/images/roofline.png`` (the plot).

Usage:
    python scripts/roofline.py            # about 2 minutes on 2 cores
    python scripts/roofline.py --quick    # smaller sizes, under a minute
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ceiling import best_rate, descriptor_cost, knn_cost, measure_ceilings, roof_fraction, roof_peak  # noqa: E402


# ------------------------------------------------------------------ stages
def stage_rates(quick: bool, pds_root: Path) -> dict:
    import torch

    from asas_torch.classify.knn import KNNClassifier
    from asas_torch.config import PreprocessConfig
    from asas_torch.data.preprocess import preprocess_image
    from asas_torch.data.readers import read_image
    from asas_torch.data.synthetic import generate_scene, save_image_png
    from asas_torch.descriptors import GIST, HOG, Textons

    rng = np.random.default_rng(0)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        image, _ = generate_scene(seed=1, height=500, width=500)
        png = Path(tmp) / "frame.png"
        save_image_png(png, image)
        n_png = 30 if quick else 100
        out["read_png"] = {"per_s": best_rate(lambda: [read_image(png) for _ in range(n_png)], n_png),
                           "cells_per_item": 60, "file_bytes": png.stat().st_size, "pixels": 500 * 500}
    pds = pds_root / "NRB_701384494RAD_F0933408NCAM00200M1.IMG"
    if pds.is_file():
        n_pds = 10 if quick else 30
        out["read_pds"] = {"per_s": best_rate(lambda: [read_image(pds) for _ in range(n_pds)], n_pds),
                           "cells_per_item": 240, "file_bytes": pds.stat().st_size, "pixels": 1024 * 1024}
    img = read_image(pds) if pds.is_file() else image
    pre = PreprocessConfig()
    out["preprocess"] = {"per_s": best_rate(lambda: preprocess_image(img, pre), 1.0, 10),
                         "cells_per_item": len(preprocess_image(img, pre))}

    def cells(n):
        return torch.from_numpy(rng.random((n, 1, 50, 50), dtype=np.float32))

    sizes = {"hog": 20_000 if quick else 60_000, "gist": 1_000 if quick else 3_000, "textons": 500 if quick else 1_500}
    train = cells(200)
    for name, mod in (("hog", HOG()), ("gist", GIST()), ("textons", Textons())):
        if name == "textons":
            mod.fit(train)
        x = cells(sizes[name])
        with torch.no_grad():
            mod(x[:256])
            out[name] = {"cells_per_s": best_rate(lambda: mod(x), sizes[name], 2), "module": mod}

    for n_lib in (10_000, 100_000):
        lib = torch.from_numpy(rng.standard_normal((n_lib, 32), dtype=np.float32))
        y = torch.from_numpy(rng.integers(0, 3, n_lib))
        q = torch.from_numpy(rng.standard_normal((20_000 if quick else 50_000, 32), dtype=np.float32))
        knn = KNNClassifier(25).fit(lib, y, 3)
        out[f"knn_{n_lib}"] = {"cells_per_s": best_rate(lambda: knn.predict(q), len(q), 2), "n_lib": n_lib,
                               "n_queries": len(q)}
    return out


def stage_costs(rates: dict) -> list[dict]:
    """FLOPs and bytes per cell as run, and what they achieve."""
    rows = []
    f4 = 4  # bytes per float32
    cell_bytes = 50 * 50 * f4
    for key, what in (("read_png", "read a 500x500 PNG (decode, grey float32)"),
                      ("read_pds", "read a 1024x1024 16-bit PDS product (label, array, stretch)")):
        if key in rates:
            r = rates[key]
            # compressed file in, the decoded array and its float32 copy out
            moved = r["file_bytes"] + r["pixels"] * (2 + 2 * f4)
            rows.append({"stage": key, "what": what, "flops": None,
                         "bytes": moved / r["cells_per_item"], "cells_per_s": r["per_s"] * r["cells_per_item"],
                         "bytes_note": "file + decoded array + float32 image, per cell"})
    r = rates["preprocess"]
    rows.append({"stage": "preprocess", "what": "crop the far field, tile into 50x50 cells", "flops": None,
                 "bytes": 2 * cell_bytes, "cells_per_s": r["per_s"] * r["cells_per_item"],
                 "bytes_note": "each cell read once and written once"})
    for name, what in (
        ("hog", f"HOG: {len(rates['hog']['module'].scales)} scales (banded row and column passes of the resize, "
                "gradients, binning, mirror symmetry in the fused kernel)"),
        ("gist", f"GIST: {rates['gist']['module'].out_dim} Gabor filters (separable, each kernel's taps only, "
                 "and mean magnitudes in the fused kernel)"),
        ("textons", "MR8 as the filters' parity parts (cosine / sine transforms by GEMM), maxima over "
                    "orientations, nearest texton, histogram (fused kernel)"),
    ):
        cost = descriptor_cost(rates[name]["module"])
        rows.append({"stage": name, "what": what, "flops": cost["flops"], "bytes": cost["bytes"],
                     "cells_per_s": rates[name]["cells_per_s"], "bytes_note": cost["note"]})
    for n_lib in (10_000, 100_000):
        cost = knn_cost(n_lib, n_queries=rates[f"knn_{n_lib}"]["n_queries"])
        rows.append({"stage": f"knn_{n_lib}", "what": f"k-NN, k = 25, 32-d, {n_lib:,}-cell library (exact, "
                                                     f"{cost['path']} product)",
                     "flops": cost["flops"], "bytes": cost["bytes"], "cells_per_s": rates[f"knn_{n_lib}"]["cells_per_s"],
                     "bytes_note": cost["note"], "peak_key": cost["peak_key"]})
    return rows


def end_to_end(classify_json: Path, rows: list[dict]) -> dict | None:
    if not classify_json.is_file():
        return None
    d = json.loads(classify_json.read_text())
    path = classify_json.resolve()
    out = {"source": str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else classify_json.name}
    if "archive" in d:
        a = d["archive"]
        out["png"] = {"cells_per_s": a["classify_cells_per_s"], "images_per_s": a["classify_images_per_s"],
                      "ratio_to_decode": a["ratio_to_decode"]}
    if "pds" in d and "classify_per_s" in d["pds"]:
        p = d["pds"]
        out["pds"] = {"cells_per_s": p["classify_per_s"] * 240, "images_per_s": p["classify_per_s"],
                      "ratio_to_read": p["ratio_to_read_parallel"]}
    return out


def plot(rows: list[dict], peak: float, bw: float, path: Path, int8_peak: float | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    ai = np.logspace(-2, 3, 200)
    ax.loglog(ai, np.minimum(peak, bw * ai) / 1e9, "k-", lw=2, label=f"roof: {peak / 1e9:.0f} GFLOP/s, {bw / 1e9:.1f} GB/s")
    if int8_peak and any(r.get("peak_key") == "int8_peak" for r in rows):
        ax.loglog(ai, np.minimum(int8_peak, bw * ai) / 1e9, "k--", lw=1.5,
                  label=f"int8 roof (k-NN's int8 product, squares): {int8_peak / 1e9:.0f} G op/s")
    for r in rows:
        if r["flops"] is None:
            continue
        x = r["flops"] / r["bytes"]
        y = r["flops"] * r["cells_per_s"] / 1e9
        ax.plot(x, y, "s" if r.get("peak_key") == "int8_peak" else "o", ms=7)
        ax.annotate(r["stage"], (x, y), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.set_xlabel("arithmetic intensity (FLOP per byte, as run)")
    ax.set_ylabel("achieved GFLOP/s (int8: G operations/s)")
    ax.set_title("ASAS stages on this machine (2 cores)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def report(rows, peak, bw, e2e, env, int8_peak: float | None = None) -> str:
    lines = [
        "# Performance: the roofline",
        "",
        "Regenerated by `python scripts/roofline.py` (this page and `docs/images/roofline.png`); "
        f"measured {env['date']} on {env['cores']} cores ({env.get('cpu', 'CPU not recorded')}), torch "
        f"{env['torch']} with {env['threads']} threads.",
        "",
        "Runs on other machines, with the peers in the same runs: docs/descriptors.md (\"Measured\").",
        "",
        "## The machine's ceilings",
        "",
        f"- dense float32 GEMM (`torch.mm`, {env['gemm_n']}x{env['gemm_n']}): **{peak / 1e9:.1f} GFLOP/s**",
        *([f"- int8 GEMM (`torch._int_mm`, {env['gemm_n']}x{env['gemm_n']}, int32 sums): **{int8_peak / 1e9:.1f} "
           "G operations/s**, the roof of the k-NN's int8 product (a multiply-add counted as 2, as FLOPs are)"]
          if int8_peak else []),
        f"- memory bandwidth (numpy over {env['stream_mb']} MB arrays): copy {env['copy'] / 1e9:.1f} GB/s, "
        f"triad {env['triad'] / 1e9:.1f} GB/s; **{bw / 1e9:.1f} GB/s** used as the roof",
        f"- machine balance: {peak / bw:.1f} FLOP per byte (a stage below it is bound by memory, above it by "
        "arithmetic)",
        "",
        "## Stages",
        "",
        "Per cell (a 50x50 cell; a 500x500 PNG holds 60 below the far field, a 1024x1024 product 240). "
        "`fraction` is the achieved share of the ceiling that bounds the stage at its intensity: "
        "min(peak, bandwidth x intensity).",
        "",
        "| stage | what | FLOP/cell | bytes/cell | FLOP/byte | cells/s | GFLOP/s | GB/s | fraction of roof |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f = roof_fraction(r["flops"], r["bytes"], r["cells_per_s"], roof_peak(r.get("peak_key"), peak, int8_peak), bw)
        if r["flops"] is None:
            lines.append(f"| {r['stage']} | {r['what']} | - | {r['bytes']:,.0f} | - | {r['cells_per_s']:,.0f} | - | "
                         f"{f['gbs']:.2f} | {100 * f['fraction']:.1f} % of bandwidth |")
        else:
            lines.append(f"| {r['stage']} | {r['what']} | {r['flops']:,.0f} | {r['bytes']:,.0f} | {f['intensity']:.1f} | "
                         f"{r['cells_per_s']:,.0f} | {f['gflops']:.2f} | {f['gbs']:.2f} | {100 * f['fraction']:.1f} % |")
    lines += ["", "Bytes per cell are estimates of the arrays each pass reads and writes:"]
    for r in rows:
        lines.append(f"- {r['stage']}: {r['bytes_note']}")
    if e2e:
        lines += ["", "## Classifying an archive end to end", "",
                  f"From `scripts/bench_classify.py`'s last full run (`{e2e['source']}`), "
                  "worker processes on both cores:", ""]
        if "png" in e2e:
            p = e2e["png"]
            lines.append(f"- 500x500 PNGs: {p['images_per_s']:.1f} images/s, {p['cells_per_s']:,.0f} cells/s, "
                         f"{100 * p['ratio_to_decode']:.0f} % of the rate of merely decoding them")
        if "pds" in e2e:
            p = e2e["pds"]
            lines.append(f"- 1024x1024 16-bit PDS products: {p['images_per_s']:.1f} products/s, "
                         f"{p['cells_per_s']:,.0f} cells/s, {100 * p['ratio_to_read']:.0f} % of the parallel read rate")
        lines += ["", "Reading bounds the archive: per cell, decoding a PNG costs more than HOG and k-NN together "
                  "(the stage table above), so the end-to-end rate follows the read rate, not the descriptor's."]
    lines += [
        "",
        "## Where the rest of the time goes",
        "",
        "- **HOG**: both passes of the resize run inside the fused kernel, per cell and banded (each row's few "
        "non-zero weights: the rows of the cell, then the columns as the rows of that result transposed; no GEMM, "
        "which as a 50-deep product ran at a third of the GEMM peak) while the cell is in cache, followed by the "
        "gradients, the folded binning, constant-cell zeroing, rotation invariance and mirror symmetry (the input's "
        "NaN check rides on the output: a non-finite pixel always makes its cell's descriptor non-finite). The "
        "kernel's passes are "
        "scalar-heavy compares and sums over a cache-resident cell, so the stage sits below both roofs.",
        "- **GIST**: the fused kernel filters 8 cells at a time, the vector lanes across them (a pixel's 8 "
        "values are the 8 cells'): the mirror-padded block, per row the column pass of each unique orientation's "
        "complex kernel and the row pass into the four real products of the orientation and its conjugate partner, "
        "their magnitudes and means. It multiplies only each kernel's taps, padded with zero taps to a multiple of "
        "4 so that every pass takes four at a time (8.0 MFLOP per cell as run, 7.1 without the zero taps, where "
        "the GEMM form of the same passes multiplies the whole 50x50 band matrices, 19.4 MFLOP), and it splits "
        "the blocks over the cores. Each loop covers a whole padded row of all 8 cells; with one cell at a time, "
        "as before, the loops were a handful of vector iterations long and ran at about a third of the GEMM "
        "rate, and passes of the last one to three taps ran far below the groups of four.",
        "- **Textons**: the fused CPU path filters each cell as the filters' parity parts (even or odd in rows "
        "and in columns): the correlation of the cell's mirror extension with each part is a real cosine or sine "
        "transform of the cell's spectrum, two GEMMs of 50 deep per part, and the 38 filters are sums of 38 parts "
        "(19 MFLOP per cell). That is 3x the FLOPs of the mirror-period FFT it replaced (7 complex 98x98 inverse "
        "transforms, 7.1 MFLOP counted as 5 n log2 n), but on the Zen 3 EPYC where it was measured the GEMMs "
        "ran at 40-50 GFLOP/s per core and torch's FFT of 98 = 2 x 7 x 7 points at about 5: 438 against 1,285 us "
        "per cell for the transforms, one thread. Per cell on one thread there the transforms took about 500 us "
        "and the kernel that sums each filter's parts, takes the maxima and finds the nearest texton about 180 "
        "(docs/descriptors.md). Above 96 pixels a side the FFT is kept.",
        "- **k-NN**: per block of 256 queries (64 in a search of under 2,048 on 2 threads) and library tile of at most 5,120 rows, one 32-deep GEMM (skinny, so "
        "below peak), then a compiled merge into each query's running k smallest while the tile's distances are "
        "still in cache: memory traffic is the library once per block, and the merge's comparisons are the rest "
        "of the time. From 20,000 library rows on CPUs with int8 dot products the product runs in int8 (about "
        "a quarter of the float32 product's time): its int32 tile becomes lower bounds of the distances, each "
        "query keeps its 50 smallest, and a certificate on their direct distances keeps the search exact "
        "(docs/descriptors.md, \"An int8 distance product\"). There the product is no longer most of the time: "
        "the lower bounds and the merge of 50 candidates are.",
        "- **Reading**: PNG decoding (zlib inflate and un-filtering) and PDS label parsing (pure Python in pdr, "
        "about 8 ms of a 16 ms read) are neither FLOP- nor bandwidth-bound; they bound the archive end to end.",
    ]
    lines += ["", "![roofline](images/roofline.png)", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--pds-root", default=str(ROOT.parent / "shared" / "data" / "pds"))
    ap.add_argument("--classify-json", default=str(ROOT / "docs" / "results" / "bench" / "classify.json"))
    ap.add_argument("-o", "--out", default=str(ROOT / "docs" / "performance.md"))
    ap.add_argument("--plot", default=str(ROOT / "docs" / "images" / "roofline.png"))
    ap.add_argument("--json", help="also write the numbers here")
    args = ap.parse_args(argv)
    import torch

    ceil = measure_ceilings(args.quick)
    peak, bw, stream_mb = ceil["peak"], ceil["bandwidth"], ceil["stream_mb"]
    mem = {"copy": ceil["copy"], "triad": ceil["triad"], "best": bw}
    rates = stage_rates(args.quick, Path(args.pds_root))
    rows = stage_costs(rates)
    e2e = end_to_end(Path(args.classify_json), rows)
    from asas_torch.machine import cpu_name, usable_cores

    env = {"date": time.strftime("%Y-%m-%d"), "cores": usable_cores(), "cpu": cpu_name(),
           "torch": torch.__version__, "threads": torch.get_num_threads(), "stream_mb": stream_mb,
           "copy": mem["copy"], "triad": mem["triad"], "gemm_n": ceil["gemm_n"]}
    int8_peak = ceil.get("int8_peak")
    plot(rows, peak, bw, Path(args.plot), int8_peak)
    Path(args.out).write_text(report(rows, peak, bw, e2e, env, int8_peak))
    for r in rows:
        ach = "" if r["flops"] is None else f"{r['flops'] * r['cells_per_s'] / 1e9:7.2f} GFLOP/s"
        print(f"{r['stage']:<14} {r['cells_per_s']:>12,.0f} cells/s {ach}")
    print(f"peak {peak / 1e9:.1f} GFLOP/s, bandwidth {bw / 1e9:.1f} GB/s; wrote {args.out} and {args.plot}")
    if args.json:
        Path(args.json).write_text(json.dumps({"peak_flops": peak, "int8_peak_ops": int8_peak, "bandwidth": mem, "rows": rows, "end_to_end": e2e},
                                              indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
