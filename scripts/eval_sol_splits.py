"""Every method and feature variant on the splits that look like use, beside
the panorama grouping (issue 12): writes ``OUT/features_sol_split.md`` and
``.json`` (accuracy and cells/s per descriptor x protocol x method) and
``OUT/calibration_sol_split.md`` (ECE raw / temperature / isotonic, 15
equal-width bins, and the unknown threshold from the coverage-accuracy curve,
for the default HOG descriptor).

Protocols: ``sol-range`` (5-fold leave-sol-range-out CV), ``sol`` (train on
sols before the cut, test on the rest; the cut leaves about 30 % of the cells
as test with every class on both sides) and ``scene`` (5-fold CV grouped by
panorama; only for the descriptors without a learned dictionary unless
``--all-scene``: Textons refit their dictionary per fold, about a minute each
on 2 cores). Classifier settings are the config defaults (k, adaptive IT
gravel->bedrock by loo, the SVM's kernel and C; the page names them).

Usage:
    python scripts/eval_sol_splits.py [--data ../shared/data/mars] [--out docs/results] [--only hog,...] [--merge]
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
METHODS = ("nn", "knn", "knn_it_fixed", "knn_it_adaptive", "svm", "svm_it_adaptive")
VARIANTS = {
    "hog": {"name": "hog"},
    # the thesis's settings, which were the defaults before issue 12 chose
    # sigmas 1, 2, 4 and HOG mirror symmetry on the sol-range split
    "hog (thesis: sigmas 1,2,4,6, no mirror)": {"name": "hog", "scales": [1.0, 2.0, 4.0, 6.0], "hog_mirror": False},
    "gist": {"name": "gist"},
    "gist (thesis: sigmas 1,2,4,6)": {"name": "gist", "scales": [1.0, 2.0, 4.0, 6.0]},
    "textons": {"name": "textons"},
    "fused hog+gist": {"name": "fused", "parts": ["hog", "gist"]},
    "fused hog+textons": {"name": "fused", "parts": ["hog", "textons"]},
    "fused hog+gist+textons": {"name": "fused", "parts": ["hog", "gist", "textons"]},
}


def pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "mars"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "results"))
    ap.add_argument("--only", help="comma-separated variant names (default: all)")
    ap.add_argument("--all-scene", action="store_true", help="also the panorama CV of the Textons variants")
    ap.add_argument("--merge", action="store_true",
                    help="with --only: keep the other variants' results from OUT/features_sol_split.json "
                         "(for variants whose config did not change) and rewrite the pages from all of them")
    ap.add_argument("--speed", action="store_true",
                    help="only measure each variant's describe rate (fitted on all cells, best of 2 passes "
                         "over the 2,976 cells, one process) -> OUT/features_speed.md")
    args = ap.parse_args(argv)
    if args.speed:
        return speed(args)

    from asas_torch.classify.evaluate import EvalSetup, evaluate
    from asas_torch.classify.thresholding import THESIS_JPL_THRESHOLD
    from asas_torch.config import ClassifierConfig
    from asas_torch.data.cells import load_cell_folder
    from asas_torch.descriptors.registry import build_descriptor

    cfg = ClassifierConfig()
    cells = load_cell_folder(Path(args.data) / "cells", classes=CLASSES)
    rules = [(r.source, r.target, THESIS_JPL_THRESHOLD if r.threshold is None else r.threshold) for r in cfg.it_rules]
    names = args.only.split(",") if args.only else list(VARIANTS)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    stored = out / "features_sol_split.json"
    if args.merge and stored.exists():
        old = json.loads(stored.read_text())
        keep = {key: m for key, m in old.items() if key.split("|")[0] in VARIANTS and key.split("|")[0] not in names}
        # in VARIANTS order, the re-run ones where they belong
        for name in VARIANTS:
            results.update({key: keep[key] for key in keep if key.split("|")[0] == name})
        print(f"kept from {stored.name}: {sorted({k.split('|')[0] for k in keep})}", flush=True)
    for name in names:
        if name not in VARIANTS:
            ap.error(f"--only: unknown variant {name!r}; expected some of {', '.join(VARIANTS)}")
        dcfg = VARIANTS[name]
        protos = ["sol-range", "sol"]
        if "textons" not in name or args.all_scene:
            protos.append("scene")
        for proto in protos:
            setup = EvalSetup(descriptor_factory=lambda d=dcfg: build_descriptor(d), classes=CLASSES, k=cfg.k,
                              it_rules=rules, svm_kernel=cfg.svm_kernel, svm_C=cfg.svm_C, methods=METHODS,
                              descriptor_name=name, adaptive_rule=cfg.adaptive_rule, knn_class_weight=cfg.knn_class_weight,
                              homogeneous=dcfg["name"] in ("hog", "gist"),
                              calibration=cfg.calibration if name == "hog" else "none")
            t0 = time.perf_counter()
            kw = {"split": "sol"} if proto == "sol" else {"group_by": proto, "folds": 5}
            m = evaluate(cells, setup, progress=False, **kw)
            m["wall_s"] = time.perf_counter() - t0
            results[f"{name}|{proto}"] = m
            print(f"{name} {proto} ({m['wall_s']:.0f} s): " + ", ".join(
                f"{k} {pct(v['average'])}" for k, v in m["methods"].items()), flush=True)
            (out / "features_sol_split.json").write_text(json.dumps(results, indent=1, default=str))
    order = {name: i for i, name in enumerate(VARIANTS)}
    results = dict(sorted(results.items(), key=lambda kv: order[kv[0].split("|")[0]]))
    md = ["# Methods x descriptors on the sol splits and the panorama grouping", "",
          f"{len(cells)} Mars cells ({', '.join(f'{c} {n}' for c, n in cells.counts().items())}). "
          "Pooled per-class average accuracy (%), minimum class in brackets; `sol-range`: 5-fold "
          "leave-sol-range-out CV; `sol`: train on the earlier sols, test on the later ones; `scene`: 5-fold CV "
          f"grouped by panorama. k = {cfg.k} ({cfg.knn_class_weight} votes), IT gravel->bedrock (fixed 0.56 / adaptive loo), SVM "
          f"{cfg.svm_kernel} C = {cfg.svm_C:g} (the defaults). cells/s: descriptor (one pass) / k-NN+IT adaptive / SVM prediction, 2 shared cores. "
          "Command: `python scripts/eval_sol_splits.py`.", "",
          "| descriptor | protocol | " + " | ".join(METHODS) + " | descriptor cells/s | k-NN+IT cells/s | SVM cells/s |",
          "|---|---|" + "---|" * (len(METHODS) + 3)]
    for key, m in results.items():
        name, proto = key.split("|")
        ms = m["methods"]
        rate = lambda x: "-" if x is None else f"{x:,.0f}"
        md.append(f"| {name} | {proto} | " + " | ".join(
            f"{pct(ms[k]['average'])} ({pct(ms[k]['minimum'])})" for k in METHODS)
            + f" | {rate(m.get('descriptor_cells_per_s'))} | {rate(ms['knn_it_adaptive']['cells_per_s'])} | "
              f"{rate(ms['svm']['cells_per_s'])} |")
    for key, m in results.items():
        if key.endswith("|sol"):
            p = m["protocol"]
            md += ["", f"Sol split: cut at sol {p['cut']}; train sols {p['train_sols'][0]}-{p['train_sols'][1]} "
                       f"({', '.join(f'{c} {n}' for c, n in p['train_counts'].items())}), test sols "
                       f"{p['test_sols'][0]}-{p['test_sols'][1]} "
                       f"({', '.join(f'{c} {n}' for c, n in p['test_counts'].items())})."]
            break
    for key, m in results.items():
        if key.endswith("|sol-range"):
            p = m["protocol"]
            md += ["", "Sol ranges (test folds): " + "; ".join(
                f"sols {a}-{b} ({', '.join(f'{c} {n}' for c, n in cnt.items())})"
                for (a, b), cnt in zip(p["sol_ranges"], p["fold_counts"])) + "."]
            break
    (out / "features_sol_split.md").write_text("\n".join(md) + "\n")
    # Calibration of the default descriptor.
    cal = ["# Calibrated confidence of every method (HOG, the default descriptor)", "",
           "ECE of the top-label confidence (confidence of the method's own prediction), **15 equal-width bins**. "
           "Calibrators are fitted on out-of-fold predictions of the training cells (4 inner folds grouped like "
           "the protocol: sol ranges under the sol protocols, panoramas under `scene`), the methods refitted on "
           "all training cells. The unknown threshold is the smallest threshold on the (isotonic-) calibrated "
           "confidence whose kept *validation* cells reach 90 % per-class average accuracy with at least half "
           "of them kept (else the best average at that coverage); test columns show what it gives on the test "
           "cells. Command: `python scripts/eval_sol_splits.py --only hog`.", "",
           "| protocol | method | ECE raw | ECE temperature | ECE isotonic | unknown threshold | val coverage / avg "
           "| test coverage / avg | rule |", "|---|---|---|---|---|---|---|---|---|"]
    for key, m in results.items():
        if not key.startswith("hog|") or "calibration" not in m:
            continue
        for meth, c in m["calibration"].items():
            t = c["unknown_threshold"]
            cal.append(f"| {key.split('|')[1]} | {meth} | {c['ece_raw']:.3f} | {c['ece_temperature']:.3f} | "
                       f"{c['ece_isotonic']:.3f} | {t['threshold']:.2f} | {pct(t['coverage'])} / {pct(t['average'])} | "
                       f"{pct(t['test_coverage'])} / {pct(t['test_average'])} | {t['rule']} |")
    (out / "calibration_sol_split.md").write_text("\n".join(cal) + "\n")
    return 0


def speed(args) -> int:
    """Describe rate of every variant, apart from the evaluation (whose
    per-fold timings share the machine with everything else)."""
    import torch

    from asas_torch.classify.evaluate import describe_cells
    from asas_torch.data.cells import load_cell_folder
    from asas_torch.descriptors.registry import build_descriptor

    cells = load_cell_folder(Path(args.data) / "cells", classes=CLASSES).cells
    names = args.only.split(",") if args.only else list(VARIANTS)
    md = ["# Describe rate of each descriptor variant", "",
          f"{len(cells)} 50-px Mars cells, after fitting (Textons' dictionary, the fusion's scaling) on all "
          f"of them, best of 2 passes, torch threads {torch.get_num_threads()}. "
          "Command: `python scripts/eval_sol_splits.py --speed`.", "",
          "| descriptor | dim | fit s | cells/s |", "|---|---|---|---|"]
    for name in names:
        d = build_descriptor(VARIANTS[name])
        t0 = time.perf_counter()
        d = d.fit(cells) or d
        fit_s = time.perf_counter() - t0
        best = float("inf")
        for _ in range(2):
            t0 = time.perf_counter()
            describe_cells(d, cells)
            best = min(best, time.perf_counter() - t0)
        md.append(f"| {name} | {d.out_dim} | {fit_s:.1f} | {len(cells) / best:,.0f} |")
        print(md[-1], flush=True)
    (Path(args.out) / "features_speed.md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
