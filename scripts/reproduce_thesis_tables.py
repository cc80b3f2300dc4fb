"""The thesis's descriptor sweeps and result tables, re-run on the real Mars
cells (MarsScapes / Curiosity, ``../shared/data/mars/cells``), each printed
beside the thesis's own numbers (NASA JPL Opportunity set).

Protocol: 3 classes (sand, bedrock, gravel), 5-fold cross-validation grouped
by scene (panorama), pooled per-class accuracy. The sweeps (tables 2-12) use
NN, as the thesis did while tuning; tables 14/16 use NN, k-NN, k-NN + IT and
(beyond the thesis) the SVM. Intensity normalisation, HOG normalisation, k
and the IT rule are the defaults measured by ``scripts/sweep_defaults.py``
(read from ``OUT/sweep_defaults.json`` when present).

Tables:
  2, 8      GIST scale sets (initial: lambda = 8, no RI; final: lambda = 2 sigma, local RI)
  3-7       GIST wavelength x RI (bedrock, gravel, sand, average, minimum)
  10, 12    HOG scale sets (initial: no RI, no normalisation; final: local RI + chosen normalisation)
  11        HOG RI
  14, 16    NN / k-NN / k-NN+IT (fixed, adaptive) / SVM per descriptor

Writes ``OUT/thesis_tables.md`` and ``OUT/thesis_tables.json``.

Usage:
    python scripts/reproduce_thesis_tables.py [--only 14] [--skip-textons] [--out docs/results]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLASSES = ["sand", "bedrock", "gravel"]
ORDER = ["bedrock", "gravel", "sand"]  # the thesis's row order
SCALE_SETS = {"0.5, 1, 1.5, 2": [0.5, 1.0, 1.5, 2.0], "4, 6, 8, 10": [4.0, 6.0, 8.0, 10.0],
              "1, 2, 4, 6": [1.0, 2.0, 4.0, 6.0]}

# Thesis numbers (%): bedrock, gravel, sand.
THESIS = {
    "2": {"0.5, 1, 1.5, 2": (44, 46, 72), "4, 6, 8, 10": (64, 67, 97), "1, 2, 4, 6": (63, 64, 89)},
    "8": {"0.5, 1, 1.5, 2": (64, 47, 74), "4, 6, 8, 10": (59, 64, 93), "1, 2, 4, 6": (70, 70, 91)},
    "10": {"0.5, 1, 1.5, 2": (59, 54, 91), "4, 6, 8, 10": (52, 57, 70), "1, 2, 4, 6": (67, 62, 94)},
    "12": {"0.5, 1, 1.5, 2": (56, 61, 92), "4, 6, 8, 10": (58, 54, 75), "1, 2, 4, 6": (67, 71, 90)},
    "11": {"none": (67, 63, 94), "local": (67, 71, 90), "global": (62, 65, 96)},
    # tables 3-7: [ri][wavelength] -> (bedrock, gravel, sand, average, minimum)
    "3-7": {
        "none": {"4": (64, 64, 87, 72, 64), "8": (63, 64, 84, 70, 63), "16": (59, 57, 63, 60, 57),
                 "2sigma": (70, 64, 92, 75, 64), "4sigma": (46, 31, 61, 46, 31)},
        "local": {"4": (67, 57, 80, 68, 57), "8": (70, 68, 94, 77, 68), "16": (62, 56, 64, 61, 56),
                  "2sigma": (70, 70, 91, 77, 70), "4sigma": (52, 42, 54, 49, 42)},
        "global": {"4": (70, 59, 79, 69, 59), "8": (69, 69, 96, 78, 69), "16": (63, 57, 66, 62, 57),
                   "2sigma": (68, 63, 92, 74, 63), "4sigma": (51, 40, 60, 50, 40)},
    },
    # table 14: descriptor -> method -> (bedrock, gravel, sand, average)
    "14": {"gist": {"nn": (70, 70, 91, 77), "knn": (65, 81, 92, 79), "knn_it": (73, 79, 92, 81)},
           "hog": {"nn": (67, 71, 90, 76), "knn": (50, 86, 96, 77), "knn_it": (71, 81, 96, 83)},
           "textons": {"nn": (74, 62, 92, 76), "knn": (65, 78, 93, 78), "knn_it": (80, 72, 93, 82)}},
    # table 16: held-out JPL test set, k-NN + IT: (bedrock, gravel, sand, average)
    "16": {"gist": (77, 67, 92, 78), "hog": (80, 70, 93, 81), "textons": (90, 70, 93, 84)},
}


def thesis(cfg: dict) -> dict:
    """A descriptor config on the thesis's settings where the project's
    defaults moved (issue 12: sigmas 1, 2, 4 and HOG mirror symmetry): the
    tables reproduce the thesis's experiments, so its 1, 2, 4, 6 and no
    mirror symmetry stay, unless a table varies them."""
    return {"scales": [1.0, 2.0, 4.0, 6.0], "hog_mirror": False, **cfg}


def pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}"


def ours(m: dict, method: str = "nn") -> tuple:
    r = m["methods"][method]
    return tuple(r["per_class"][c] for c in ORDER) + (r["average"], r["minimum"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "mars"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "results"))
    ap.add_argument("--only", help="comma-separated table ids: 2,8,3-7,10,11,12,14")
    ap.add_argument("--skip-textons", action="store_true", help="leave textons out of table 14 (slow)")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from asas_torch.classify.evaluate import cross_validate
    from asas_torch.data.cells import load_cell_folder

    cells_dir = Path(args.data) / "cells"
    if not cells_dir.is_dir():
        print(f"reproduce_thesis_tables: {cells_dir} not found", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # The settings are the panorama-grouped sweep's choices, read from its
    # results; no copy of them lives here to go stale.
    sweep = out / "sweep_defaults.json"
    if not sweep.is_file():
        print(f"reproduce_thesis_tables: {sweep} not found; run `python scripts/sweep_defaults.py --out {out}` "
              "first (the tables use the settings it chose)", file=sys.stderr)
        return 2
    chosen = json.loads(sweep.read_text()).get("chosen", {})
    missing = [k for k in ("intensity_normalization", "hog_normalize", "k", "it_rules", "svm_kernel", "svm_C")
               if k not in chosen]
    if missing:
        print(f"reproduce_thesis_tables: {sweep}: 'chosen' lacks {', '.join(missing)}", file=sys.stderr)
        return 2
    rules = [tuple(r.split("->")) + (None,) for r in chosen["it_rules"].split(" + ")] if chosen["it_rules"] != "none" else []
    if not rules:  # the thesis's JPL rule, so k-NN+IT stays defined
        rules = [("gravel", "bedrock", None)]
    only = set(args.only.split(",")) if args.only else {"2", "8", "3-7", "10", "11", "12", "14"}
    cells = load_cell_folder(cells_dir, classes=CLASSES)
    inorm, hnorm = chosen["intensity_normalization"], chosen["hog_normalize"]
    kw = dict(folds=args.folds, seed=args.seed, intensity_normalization=inorm)
    results: dict = {"chosen_defaults": chosen, "n_cells": len(cells), "counts": cells.counts()}
    md = ["# Thesis tables on the Mars cells", "",
          f"Ours: MarsScapes (Curiosity) cells, {len(cells)} cells "
          f"({', '.join(f'{c} {n}' for c, n in cells.counts().items())}), {args.folds}-fold CV grouped by "
          f"panorama, pooled per-class accuracy. Thesis: NASA JPL (Opportunity) validation set. "
          f"Each cell reads **ours / thesis** (%). Intensity normalisation: {inorm}; "
          f"command: `python scripts/reproduce_thesis_tables.py`.", ""]
    t_start = time.perf_counter()

    def scale_table(tid: str, title: str, base: dict):
        md.extend([f"## Table {tid}: {title}", "", "| scales | bedrock | gravel | sand | average | minimum |",
                   "|---|---|---|---|---|---|"])
        res = {}
        for label, scales in SCALE_SETS.items():
            cfg = dict(base, scales=scales)
            note = ""
            if cfg["name"] == "gist" and max(scales) * cfg.get("window", 6.0) + 1 > 50:
                # 6 sigma = 61 px at sigma 10 does not fit a 50-px cell; the
                # largest window that does is 4.8 sigma.
                cfg["window"] = 4.8
                note = " (window 4.8 sigma)"
            m = cross_validate(cells, thesis(cfg), CLASSES, methods=("nn",), **kw)
            o = ours(m)
            t = THESIS[tid][label]
            tavg = sum(t) / 3
            res[label] = o
            md.append(f"| {label}{note} | " + " | ".join(f"{pct(o[i])} / {t[i]}" for i in range(3))
                      + f" | {pct(o[3])} / {tavg:.0f} | {pct(o[4])} / {min(t)} |")
            print(f"[{tid}] {label}: {[pct(x) for x in o]}")
        results[tid] = res
        md.append("")

    if "2" in only:
        scale_table("2", "GIST scales (initial: lambda = 8, no RI), NN", {"name": "gist", "wavelength": "8", "ri": "none"})
    if "8" in only:
        scale_table("8", "GIST scales (final: lambda = 2 sigma, local RI), NN",
                    {"name": "gist", "wavelength": "2sigma", "ri": "local"})
    if "3-7" in only:
        lams = ["4", "8", "16", "2sigma", "4sigma"]
        grid = {}
        for ri in ("none", "local", "global"):
            for lam in lams:
                m = cross_validate(cells, thesis({"name": "gist", "wavelength": lam, "ri": ri}), CLASSES, methods=("nn",), **kw)
                grid[(ri, lam)] = ours(m)
                print(f"[3-7] {ri} {lam}: {[pct(x) for x in grid[(ri, lam)]]}")
        results["3-7"] = {f"{ri}/{lam}": v for (ri, lam), v in grid.items()}
        names = ["bedrock (table 3)", "gravel (table 4)", "sand (table 5)", "average (table 6)", "minimum (table 7)"]
        for i, name in enumerate(names):
            md.extend([f"## Tables 3-7: GIST {name}, NN, scales 1, 2, 4, 6", "",
                       "| RI \\ lambda | " + " | ".join(l.replace("sigma", " sigma") for l in lams) + " |",
                       "|---|" + "---|" * len(lams)])
            for ri in ("none", "local", "global"):
                md.append(f"| {ri} | " + " | ".join(f"{pct(grid[(ri, l)][i])} / {THESIS['3-7'][ri][l][i]}" for l in lams) + " |")
            md.append("")
    if "10" in only:
        scale_table("10", "HOG scales (initial: no RI, no normalisation), NN", {"name": "hog", "ri": "none", "normalize": "none"})
    if "11" in only:
        md.extend(["## Table 11: HOG rotational invariance, NN, scales 1, 2, 4, 6", "",
                   "| RI | bedrock | gravel | sand | average | minimum |", "|---|---|---|---|---|---|"])
        res = {}
        for ri in ("none", "local", "global"):
            m = cross_validate(cells, thesis({"name": "hog", "ri": ri, "normalize": hnorm}), CLASSES, methods=("nn",), **kw)
            o = ours(m)
            t = THESIS["11"][ri]
            res[ri] = o
            md.append(f"| {ri} | " + " | ".join(f"{pct(o[i])} / {t[i]}" for i in range(3))
                      + f" | {pct(o[3])} / {sum(t) / 3:.1f} | {pct(o[4])} / {min(t)} |")
            print(f"[11] {ri}: {[pct(x) for x in o]}")
        results["11"] = res
        md.append("")
    if "12" in only:
        scale_table("12", f"HOG scales (final: local RI, normalisation {hnorm}), NN",
                    {"name": "hog", "ri": "local", "normalize": hnorm})
    if "14" in only:
        descs = [("hog", {"name": "hog", "normalize": hnorm}), ("gist", {"name": "gist"})]
        if not args.skip_textons:
            descs.append(("textons", {"name": "textons"}))
        methods = ("nn", "knn", "knn_it_fixed", "knn_it_adaptive", "svm", "knn_cv", "svm_it_adaptive")
        md.extend([f"## Tables 14 and 16: classifiers per descriptor (k = {chosen['k']}, IT {chosen['it_rules']})", "",
                   "Thesis table 14 (JPL validation) gives NN / k-NN / k-NN & IT; table 16 (JPL held-out test) "
                   "k-NN & IT. Our k-NN+IT columns show the thesis's table-14 k-NN & IT value, then its table-16 "
                   "value. SVM, k chosen by inner grouped CV (knn_cv) and SVM + adaptive IT go beyond the thesis.", ""])
        res = {}
        for dname, cfg in descs:
            t0 = time.perf_counter()
            m = cross_validate(cells, thesis(cfg), CLASSES, methods=methods, k=int(chosen["k"]), it_rules=rules,
                               adaptive_rule="loo", svm_kernel=chosen["svm_kernel"], svm_C=float(chosen["svm_C"]), **kw)
            res[dname] = m
            th14, th16 = THESIS["14"][dname], THESIS["16"][dname]
            md.extend([f"### {dname.upper()} ({time.perf_counter() - t0:.0f} s)", "",
                       "| terrain | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)])
            for i, c in enumerate(ORDER + ["average", "minimum"]):
                cells_md = []
                for meth in methods:
                    r = m["methods"][meth]
                    v = r["per_class"][c] if c in CLASSES else r[c]
                    th = ""
                    if c != "minimum" and meth == "nn":
                        th = f" / {th14['nn'][i]}"
                    elif c != "minimum" and meth == "knn":
                        th = f" / {th14['knn'][i]}"
                    elif c != "minimum" and meth.startswith("knn_it"):
                        th = f" / {th14['knn_it'][i]}, {th16[i]}"
                    cells_md.append(pct(v) + th)
                md.append(f"| {c} | " + " | ".join(cells_md) + " |")
            md.append("| cells/s (classifier) | " + " | ".join(
                f"{m['methods'][x]['cells_per_s']:,.0f}" if m["methods"][x]["cells_per_s"] else "-" for x in methods) + " |")
            dps = m.get("descriptor_cells_per_s")
            md.extend(["", f"Descriptor: {dps:,.0f} cells/s (measured under shared load). "
                       + (f"k chosen per fold by inner grouped CV: {m.get('chosen_k')}. " if m.get("chosen_k") else "")
                       + f"Adaptive IT thresholds per fold: {m.get('it_thresholds', {}).get('knn_it_adaptive')}.", ""])
            print(f"[14] {dname}: " + ", ".join(f"{x} {pct(m['methods'][x]['average'])}" for x in methods))
        results["14"] = res
    results["seconds"] = time.perf_counter() - t_start
    md.append(f"Total time {results['seconds'] / 60:.1f} min on a shared 2-core machine.")
    name = "thesis_tables" if not args.only else "thesis_tables_" + "_".join(sorted(only))
    (out / f"{name}.md").write_text("\n".join(md) + "\n")
    (out / f"{name}.json").write_text(json.dumps(results, indent=2, default=str))
    print(f"wrote {out / (name + '.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
