"""Print the thesis 3.4.2 complexity comparison (operations per cell) beside
measured cells per second, as a Markdown table.

Columns: the thesis's own printed totals; the same formula (sum over filters
of M N m n) applied to the descriptors as configured here on the given cell
size, counting every filter; an estimate of the floating-point work of the
path we actually run (direct / separable / FFT); and cells per second,
measured here on ``--measure`` cells or read from a
``scripts/bench_descriptors.py --json`` file.

Usage:
    python scripts/complexity_table.py                         # measures 256 cells each
    python scripts/complexity_table.py --bench-json bench.json # use a benchmark's numbers
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _gist_sides(descs) -> str:
    """The GIST kernel sides of the configured sigmas, e.g. ``7/13/25``."""
    from asas_torch.descriptors.filters import gabor_bank

    g = descs.get("gist")
    return "/".join(str(k.shape[-1]) for k in gabor_bank(g.scales, 8, g.wavelength, g.window)) if g else "-"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cell-size", type=int, default=50)
    p.add_argument("--measure", type=int, default=256, help="cells to time per descriptor (0: do not measure)")
    p.add_argument("--bench-json", help="read cells/s from a bench_descriptors.py --json file instead")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args(argv)

    import torch

    from asas_torch.descriptors import build_descriptor, describe
    from asas_torch.descriptors.complexity import complexity_rows

    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    sys.path.insert(0, str(ROOT / "scripts"))
    from bench_descriptors import synthetic_cells

    cells = synthetic_cells(max(args.measure, 64), args.cell_size, seed=0)
    descs = {}
    for name in ("hog", "gist", "textons"):
        d = build_descriptor({"name": name})
        if name == "textons":
            d.fit(cells[:64])
        descs[name] = d
    measured, source = {}, "not measured"
    if args.bench_json:
        data = json.loads(Path(args.bench_json).read_text())
        measured = {r["descriptor"]: r["cells_per_s"] for r in data["descriptors"]}
        source = f"from {Path(args.bench_json).name} ({data['env']['threads']} threads)"
    elif args.measure:
        with torch.no_grad():
            for name, d in descs.items():
                d(cells[:16])
                t0 = time.perf_counter()
                describe(d, cells[: args.measure], progress=False)
                measured[name] = args.measure / (time.perf_counter() - t0)
        source = f"measured here on {args.measure} cells, {torch.get_num_threads()} threads, load {os.getloadavg()[0]:.2f}"
    rows = complexity_rows(descs, args.cell_size, measured)
    hog_ops = rows[0]["thesis_method_ops"]
    print(f"## Complexity per {args.cell_size}x{args.cell_size} cell (thesis 3.4.2 method) and throughput\n")
    print("| descriptor | thesis, as printed | 3.4.2 method here (every filter) | relative to HOG | as run (est. flops) | cells/s |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        cps = f"{r['cells_per_s']:,.0f}" if r["cells_per_s"] else "-"
        print(f"| {r['descriptor']} | {r['thesis_printed']:,} | {r['thesis_method_ops']:,} | "
              f"{r['thesis_method_ops'] / hog_ops:,.0f}x | {r['implemented_flops']:,} | {cps} |")
    print(f"\ncells/s {source}. The thesis's printed GIST and Textons totals count one filter per scale group "
          "(not every orientation) on a 100x100 image whose scale-1 HOG level is 50x50; the middle column counts "
          "every filter at the kernel sizes used here (GIST " + _gist_sides(descs) + " px, MR8 49 px).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
