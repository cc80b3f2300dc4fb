"""Choose the accuracy-relevant classification defaults by grouped
cross-validation on the real Mars cells (SPEC.md section 1, issue 4 item 5).

Every number is the pooled per-class average accuracy of 5-fold
cross-validation grouped by scene (panorama), 3 classes (sand, bedrock,
gravel), on ``../shared/data/mars/cells``. Sweeps, in order (each one fixes
the winner of the previous ones):

1. intensity normalisation (per source image / none) x HOG histogram
   normalisation (none / l1 / l2), all methods;
2. k of the k-NN (1 .. 101) x its vote weighting (none / balanced);
3. IT rules (which class pairs, fixed 0.56 vs adaptive loo / youden);
4. SVM kernel x C;
5. (sol-range) the chosen defaults on the sol split, and 6. a nested check
   of section 2 (weighting and k chosen inside each outer fold).

With ``--group-by sol-range`` the same sweeps run on leave-sol-range-out
cross-validation (``--folds`` contiguous sol ranges of about equal cell
counts; :func:`asas_torch.classify.selection.sol_range_folds`), the split
that looks like use (a library from some sols, archives of others), and
also report the train-on-earlier / test-on-later sol split (cut chosen for
a 30 % test share) beside it.

Writes ``OUT/sweep_defaults.md`` / ``.json`` (panorama grouping, the
default) or ``OUT/sweep_defaults_sol_range.md`` / ``.json``.

Usage:
    python scripts/sweep_defaults.py [--data ../shared/data/mars] [--out docs/results] [--group-by scene|sol-range]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLASSES = ["sand", "bedrock", "gravel"]


def pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "mars"),
                    help="the Mars development set (default ../shared/data/mars beside the project)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results"))
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--group-by", default="scene", choices=["scene", "sol-range"],
                    help="fold grouping: panoramas (the original table) or contiguous sol ranges")
    args = ap.parse_args(argv)
    by_sol = args.group_by == "sol-range"
    stem = "sweep_defaults_sol_range" if by_sol else "sweep_defaults"

    from asas_torch.classify.evaluate import REQUIRED_METHODS, cross_validate
    from asas_torch.data.cells import load_cell_folder

    cells_dir = Path(args.data) / "cells"
    if not cells_dir.is_dir():
        print(f"sweep_defaults: {cells_dir} not found", file=sys.stderr)
        return 2
    cells = load_cell_folder(cells_dir, classes=CLASSES)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"data": "../shared/data/mars/cells", "classes": CLASSES, "folds": args.folds,
                     "group_by": args.group_by,
                     "seed": args.seed, "n_cells": len(cells), "counts": cells.counts(),
                     "n_scenes": len(set(cells.groups))}
    if by_sol:
        from asas_torch.classify.selection import sol_range_folds

        _, ranges = sol_range_folds(cells.sols, args.folds)
        results["sol_ranges"] = ranges
        grouping = (f"{args.folds}-fold leave-sol-range-out cross-validation (test ranges "
                    + ", ".join(f"sols {a}-{b}" for a, b in ranges) + ")")
        cmd = "python scripts/sweep_defaults.py --group-by sol-range"
        title = "# Defaults chosen by leave-sol-range-out cross-validation on the Mars cells"
    else:
        grouping = f"{args.folds}-fold cross-validation grouped by scene (seed {args.seed})"
        cmd = "python scripts/sweep_defaults.py"
        title = "# Defaults chosen by grouped cross-validation on the Mars cells"
    md = [title, "",
          f"{len(cells)} cells ({', '.join(f'{c} {n}' for c, n in cells.counts().items())}) from "
          f"{results['n_scenes']} panoramas; {grouping}; pooled per-class average accuracy (%), "
          f"minimum in brackets. Command: `{cmd}`.", ""]
    t_start = time.perf_counter()
    kw = dict(folds=args.folds, seed=args.seed, group_by=args.group_by)

    # 1. normalisations
    md += ["## 1. Intensity normalisation x HOG histogram normalisation (k = 25, IT gravel->bedrock)", "",
           "| intensity norm. | HOG norm. | " + " | ".join(REQUIRED_METHODS) + " |",
           "|---|---|" + "---|" * len(REQUIRED_METHODS)]
    sweep1 = []
    for inorm in ("image", "none"):
        for hnorm in ("none", "l1", "l2"):
            m = cross_validate(cells, {"name": "hog", "normalize": hnorm}, CLASSES, intensity_normalization=inorm, **kw)
            row = {"intensity_normalization": inorm, "normalize": hnorm,
                   **{k: (v["average"], v["minimum"]) for k, v in m["methods"].items()}}
            sweep1.append(row)
            md.append(f"| {inorm} | {hnorm} | " + " | ".join(
                f"{pct(m['methods'][k]['average'])} ({pct(m['methods'][k]['minimum'])})" for k in REQUIRED_METHODS) + " |")
            print(f"[1] {inorm} {hnorm}: " + ", ".join(f"{k} {pct(v['average'])}" for k, v in m["methods"].items()))
    # Winner: best mean over the k-NN family (the default classifier), SVM as tie-break.
    def score(r):
        return (r["knn_it_adaptive"][0] + r["knn"][0]) / 2
    best1 = max(sweep1, key=score)
    inorm, hnorm = best1["intensity_normalization"], best1["normalize"]
    results["sweep_normalisation"] = sweep1
    md += ["", f"Chosen: intensity normalisation **{inorm}**, HOG normalisation **{hnorm}** "
               f"(best mean of k-NN and k-NN+IT adaptive).", ""]
    hog = {"name": "hog", "normalize": hnorm}

    # 2. k x the k-NN's vote weighting
    ks = (1, 3, 5, 7, 9, 11, 15, 19, 25, 35, 51, 75, 101)
    weightings = ("none", "balanced")
    md += ["## 2. k of the k-NN x vote weighting (no IT)", "",
           "`none`: every vote 1 (the thesis); `balanced`: each class's votes divided by its share of the "
           "training cells (`classifier.knn_class_weight`).", "",
           "| votes | " + " | ".join(f"k={k}" for k in ks) + " |", "|---|" + "---|" * len(ks)]
    ks_avg, ks_min = {}, {}
    for cw in weightings:
        for k in ks:
            m = cross_validate(cells, hog, CLASSES, methods=("knn",), k=k, intensity_normalization=inorm,
                               knn_class_weight=cw, **kw)
            ks_avg[cw, k], ks_min[cw, k] = m["methods"]["knn"]["average"], m["methods"]["knn"]["minimum"]
            print(f"[2] {cw} k={k}: {pct(ks_avg[cw, k])}")
        md.append(f"| {cw} | " + " | ".join(f"{pct(ks_avg[cw, k])} ({pct(ks_min[cw, k])})" for k in ks) + " |")
    # Best average rounded to 0.1 points; ties to unweighted votes, then the smaller k.
    best_cw, best_k = max(ks_avg, key=lambda ck: (round(ks_avg[ck], 3), -weightings.index(ck[0]), -ck[1]))
    results["sweep_k"] = {"average": {f"{c} {k}": v for (c, k), v in ks_avg.items()},
                          "minimum": {f"{c} {k}": v for (c, k), v in ks_min.items()},
                          "chosen": best_k, "chosen_knn_class_weight": best_cw}
    md += ["", f"Chosen: **k = {best_k}, votes {best_cw}** (best average, rounded to 0.1 points; ties to "
               "unweighted votes, then the smaller k).", ""]
    kw["knn_class_weight"] = best_cw

    # 3. IT rules
    rule_sets = {
        "none": [],
        "gravel->bedrock": [("gravel", "bedrock", None)],
        "sand->bedrock": [("sand", "bedrock", None)],
        "gravel->sand": [("gravel", "sand", None)],
        "sand->gravel": [("sand", "gravel", None)],
        "bedrock->sand": [("bedrock", "sand", None)],
        "bedrock->gravel": [("bedrock", "gravel", None)],
        "gravel->bedrock + sand->bedrock": [("gravel", "bedrock", None), ("sand", "bedrock", None)],
    }
    md += ["## 3. Intensity-thresholding rules (k-NN, k as chosen)", "",
           "| rules | fixed (0.56) | adaptive loo | adaptive youden | thresholds learned (loo, per fold) |",
           "|---|---|---|---|---|"]
    sweep3 = {}
    for name, rules in rule_sets.items():
        row = {}
        thr = "-"
        for rule in ("loo", "youden"):
            m = cross_validate(cells, hog, CLASSES, methods=("knn_it_fixed", "knn_it_adaptive"), k=best_k,
                               it_rules=rules, intensity_normalization=inorm, adaptive_rule=rule, **kw)
            row["fixed"] = m["methods"]["knn_it_fixed"]["average"]
            row[rule] = m["methods"]["knn_it_adaptive"]["average"]
            if rule == "loo" and rules:
                thr = "; ".join(", ".join("inf" if t == float("inf") else f"{t:.3f}" for t in fold)
                                for fold in m.get("it_thresholds", {}).get("knn_it_adaptive", []))
        sweep3[name] = row
        md.append(f"| {name} | {pct(row['fixed'])} | {pct(row['loo'])} | {pct(row['youden'])} | {thr} |")
        print(f"[3] {name}: {row}")
    best_rules = max(sweep3, key=lambda n: (round(sweep3[n]["loo"], 3), -len(rule_sets[n])))
    results["sweep_it"] = {"scores": sweep3, "chosen": best_rules}
    md += ["", f"Chosen (adaptive loo): **{best_rules}**.", ""]

    # 4. SVM
    md += ["## 4. SVM kernel x C (standardised descriptors, balanced class weights)", "",
           "| kernel | C=0.3 | C=1 | C=3 | C=10 |", "|---|---|---|---|---|"]
    sweep4 = {}
    for kernel in ("rbf", "linear", "poly"):
        row = {}
        for C in (0.3, 1.0, 3.0, 10.0):
            m = cross_validate(cells, hog, CLASSES, methods=("svm",), intensity_normalization=inorm,
                               svm_kernel=kernel, svm_C=C, **kw)
            row[C] = m["methods"]["svm"]["average"]
            print(f"[4] {kernel} C={C}: {pct(row[C])}")
        sweep4[kernel] = row
        md.append(f"| {kernel} | " + " | ".join(pct(row[C]) for C in (0.3, 1.0, 3.0, 10.0)) + " |")
    best_svm = max(((k, C) for k in sweep4 for C in sweep4[k]), key=lambda kc: sweep4[kc[0]][kc[1]])
    results["sweep_svm"] = {"scores": {k: {str(C): v for C, v in r.items()} for k, r in sweep4.items()},
                            "chosen": list(best_svm)}
    md += ["", f"Chosen: **{best_svm[0]}, C = {best_svm[1]:g}**.", ""]
    results["chosen"] = {"intensity_normalization": inorm, "hog_normalize": hnorm, "k": best_k,
                         "knn_class_weight": best_cw,
                         "it_rules": best_rules, "svm_kernel": best_svm[0], "svm_C": best_svm[1]}
    results["seconds"] = time.perf_counter() - t_start
    md += [f"Total time {results['seconds'] / 60:.1f} min on a shared 2-core machine."]
    if by_sol:
        # The chosen defaults, also on the one train-earlier / test-later split.
        m = cross_validate(cells, hog, CLASSES, k=best_k, it_rules=rule_sets[best_rules],
                           intensity_normalization=inorm, svm_kernel=best_svm[0], svm_C=best_svm[1],
                           knn_class_weight=best_cw, split="sol", seed=args.seed)
        p = m["protocol"]
        results["sol_split"] = {"protocol": p, **{k: (v["average"], v["minimum"]) for k, v in m["methods"].items()}}
        md += ["## 5. The chosen defaults on the sol split", "",
               f"Train sols {p['train_sols'][0]}-{p['train_sols'][1]} "
               f"({', '.join(f'{c} {n}' for c, n in p['train_counts'].items())}), test sols "
               f"{p['test_sols'][0]}-{p['test_sols'][1]} "
               f"({', '.join(f'{c} {n}' for c, n in p['test_counts'].items())}); cut at sol {p['cut']}.", "",
               "| " + " | ".join(REQUIRED_METHODS) + " |", "|" + "---|" * len(REQUIRED_METHODS),
               "| " + " | ".join(f"{pct(m['methods'][k]['average'])} ({pct(m['methods'][k]['minimum'])})"
                                 for k in REQUIRED_METHODS) + " |", ""]
    if by_sol:
        md += nested_check(cells, args, inorm, hog, rule_sets[best_rules], ks, weightings, results)
    (out / f"{stem}.md").write_text("\n".join(md) + "\n")
    (out / f"{stem}.json").write_text(json.dumps(results, indent=2, default=str))
    print(json.dumps(results["chosen"]))
    return 0


def nested_check(cells, args, inorm, hog, rules, ks, weightings, results) -> list[str]:
    """Section 6: the k-NN's vote weighting and k chosen *inside* each outer
    sol-range fold (by a 4-fold leave-sol-range-out CV of its training part,
    the rule of section 2), then k-NN+IT scored on the outer test fold: how
    much of section 2's winner is the optimism of choosing on the folds that
    score it."""
    from asas_torch.classify.evaluate import cross_validate
    from asas_torch.classify.metrics import summarize
    from asas_torch.classify.selection import sol_range_folds

    outer, _ = sol_range_folds(cells.sols, args.folds)
    conf, chosen = 0, []
    for tr, te in outer:
        train = cells.subset(tr)
        inner = {(cw, k): cross_validate(train, hog, CLASSES, methods=("knn",), k=k, intensity_normalization=inorm,
                                         knn_class_weight=cw, folds=4, group_by="sol-range")["methods"]["knn"]["average"]
                 for cw in weightings for k in ks}
        cw, k = max(inner, key=lambda ck: (round(inner[ck], 3), -weightings.index(ck[0]), -ck[1]))
        chosen.append((cw, k))
        m = cross_validate(train, hog, CLASSES, methods=("knn_it_adaptive",), k=k, it_rules=rules,
                           intensity_normalization=inorm, knn_class_weight=cw, test=cells.subset(te))
        conf = conf + np.asarray(m["methods"]["knn_it_adaptive"]["confusion"])
        print(f"[6] outer fold {len(chosen)}: chose {cw} votes, k = {k}", flush=True)
    r = summarize(conf, CLASSES)
    results["nested"] = {"chosen": chosen, "knn_it_adaptive": (r["average"], r["minimum"])}
    return ["## 6. Nested check: the vote weighting and k chosen inside each outer fold", "",
            "Per outer sol-range fold, section 2's rule applied to a 4-fold leave-sol-range-out CV of its "
            "training cells; k-NN+IT (adaptive, the chosen rules) scored on the outer test cells, confusions "
            "summed.", "",
            "| outer fold | " + " | ".join(str(i + 1) for i in range(len(chosen))) + " |",
            "|---|" + "---|" * len(chosen),
            "| chosen | " + " | ".join(f"{cw}, k = {k}" for cw, k in chosen) + " |", "",
            f"k-NN+IT adaptive on the outer folds: **{pct(r['average'])} ({pct(r['minimum'])})**.", ""]


if __name__ == "__main__":
    sys.exit(main())
