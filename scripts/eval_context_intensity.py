"""Two feature ideas of issue 12, measured on the sol splits beside the
panorama grouping: multi-scale cells (the 50-px cell with its 100-px
context) and intensity features that might survive a change of camera and
exposure. Writes ``OUT/context_intensity_sol_split.md`` / ``.json``.

Context. The manifest gives each cell's panorama, x, y and size; whole
panoramas exist for 10 of the 43 only (``scenes/``), so the context is taken
from ``cells100/``: the 100-px grid shares the 50-px grid's origin, so the
100-px cell at ``(x // 100 * 100, y // 100 * 100)`` of the same panorama
contains the 50-px one. ``cells100/`` keeps only pure, capped cells, so a
context exists for 1,536 of the 2,976 cells; both descriptors (HOG of the
cell, HOG of the context, concatenated with per-block standardisation) are
compared with HOG alone *on that subset*.

Intensity. Per-image normalisation (``intensity_normalization: image``) is
the harness's own row in docs/results/sweep_defaults_sol_range.md; here:
IT on the cell mean divided by its panorama's mean (relative intensity,
times the training reference), and the relative intensity or the
coefficient of variation (std / mean: exposure-invariant contrast) as an
extra standardised descriptor dimension for k-NN and SVM.

Classifiers: k-NN k = 15 and SVM rbf C = 1 on per-block standardised
descriptors (so HOG alone here differs slightly from the harness's raw-HOG
k-NN), IT gravel->bedrock adaptive (loo). Pooled per-class average accuracy
(minimum class).

Usage:
    python scripts/eval_context_intensity.py [--data ../shared/data/mars] [--out docs/results]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CLASSES = ["sand", "bedrock", "gravel"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "mars"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "results"))
    args = ap.parse_args(argv)

    from PIL import Image

    from asas_torch.classify.evaluate import describe_cells, library_loo_predictions
    from asas_torch.classify.knn import KNNClassifier
    from asas_torch.classify.metrics import confusion_matrix, summarize
    from asas_torch.classify.selection import grouped_folds, sol_range_folds, sol_split
    from asas_torch.classify.svm import SVMClassifier
    from asas_torch.classify.thresholding import IntensityThresholder
    from asas_torch.data.cells import load_cell_folder, normalize_cells_by_group
    from asas_torch.descriptors.registry import build_descriptor

    data = Path(args.data)
    cells = load_cell_folder(data / "cells", classes=CLASSES)
    hog = build_descriptor({"name": "hog"})
    t0 = time.perf_counter()
    h50 = describe_cells(hog, cells.cells)
    rate50 = len(cells) / (time.perf_counter() - t0)

    rows = list(csv.DictReader(open(data / "manifest.csv")))
    c100 = {(r["scene"], int(r["x"]), int(r["y"])): r["file"] for r in rows if r["size"] == "100"}
    pos = {r["file"]: (r["scene"], int(r["x"]), int(r["y"])) for r in rows if r["size"] == "50"}
    idx, ctx = [], []
    for i, f in enumerate(cells.files):
        sc, x, y = pos["cells/" + f]
        key = (sc, x // 100 * 100, y // 100 * 100)
        if key in c100:
            idx.append(i)
            ctx.append(np.asarray(Image.open(data / c100[key]).convert("L"), np.float32) / 255.0)
    ctx_t = torch.from_numpy(np.stack(ctx))[:, None]
    t0 = time.perf_counter()
    h100 = describe_cells(hog, ctx_t)
    rate100 = len(idx) / (time.perf_counter() - t0)

    inten = cells.intensities
    rel = normalize_cells_by_group(cells, 1.0).intensities
    cv = cells.cells.std(dim=(1, 2, 3)) / inten.clamp_min(1e-6)

    def protocols(sub):
        folds, _ = sol_range_folds(sub.sols, 5)
        tr, te, _ = sol_split(sub.sols, sub.labels, cut=401)
        return {"sol-range": folds, "sol": [(tr, te)], "scene": grouped_folds(sub.groups, sub.labels, 5, 0)}

    def run(sub, blocks, method, splits, it_intensity=None):
        y = sub.labels
        conf = np.zeros((3, 3), np.int64)
        for a, b in splits:
            a, b = torch.as_tensor(a), torch.as_tensor(b)
            tr_parts, te_parts = [], []
            for f in blocks:
                mu, sd = f[a].mean(0), f[a].std(0).clamp_min(1e-8)
                tr_parts.append((f[a] - mu) / sd / np.sqrt(f.shape[1]))
                te_parts.append((f[b] - mu) / sd / np.sqrt(f.shape[1]))
            Xa, Xb = torch.cat(tr_parts, 1), torch.cat(te_parts, 1)
            if method == "knn":
                pred = KNNClassifier(15).fit(Xa, y[a], 3).predict(Xb)
            else:
                pred = torch.as_tensor(SVMClassifier("rbf", 1.0).fit(Xa, y[a], 3).predict(Xb))
            if it_intensity is not None:
                ii = it_intensity(a)
                loo = library_loo_predictions(Xa, y[a], [sub.groups[i] for i in a.tolist()], 15, 3)
                it = IntensityThresholder([(2, 1, None)], "adaptive", "loo").fit(ii[a], y[a], loo)
                pred = it.transform(pred, ii[b])
            conf += confusion_matrix(y[b], pred, 3)
        s = summarize(conf, CLASSES)
        return [s["average"], s["minimum"]]

    results = {"cells_per_s": {"hog_50px": rate50, "hog_100px_context": rate100},
               "context_coverage": [len(idx), len(cells)]}
    sub = cells.subset(torch.tensor(idx))
    P = protocols(sub)
    ctx_rows = {"HOG 50 px": [h50[idx]], "HOG 100 px context": [h100], "HOG 50 px + HOG 100 px": [h50[idx], h100]}
    results["context"] = {name: {f"{m} {p}": run(sub, bl, m, P[p]) for m in ("knn", "svm") for p in P}
                          for name, bl in ctx_rows.items()}
    P = protocols(cells)
    int_rows = {
        "HOG": ([h50], None),
        "HOG, IT on raw intensity": ([h50], lambda a: inten),
        "HOG, IT on relative intensity": ([h50], lambda a: rel * inten[a].mean()),
        "HOG + relative intensity": ([h50, rel[:, None]], None),
        "HOG + coefficient of variation": ([h50, cv[:, None]], None),
    }
    results["intensity"] = {}
    for name, (bl, fn) in int_rows.items():
        methods = ("knn",) if fn is not None else ("knn", "svm")
        results["intensity"][name] = {f"{m} {p}": run(cells, bl, m, P[p], fn) for m in methods for p in P}
    (Path(args.out) / "context_intensity_sol_split.json").write_text(json.dumps(results, indent=1))

    def cellfmt(v):
        return "-" if v is None else f"{100 * v[0]:.1f} ({100 * v[1]:.1f})"

    cols = [f"{m} {p}" for m in ("knn", "svm") for p in ("sol-range", "sol", "scene")]
    md = ["# Multi-scale context and intensity features on the sol splits", "",
          "Command: `python scripts/eval_context_intensity.py` (method and data: the script's docstring). "
          "Pooled per-class average accuracy (%), minimum class in brackets; `sol-range`: 5-fold "
          "leave-sol-range-out CV; `sol`: train sols < 401, test sols >= 401; `scene`: 5-fold CV grouped "
          "by panorama.", "",
          f"HOG speed: {rate50:,.0f} cells/s on 50-px cells, {rate100:,.0f} cells/s on 100-px context cells "
          f"(a 50 px + 100 px descriptor costs both: about {1 / (1 / rate50 + 1 / rate100):,.0f} cells/s).", "",
          f"## Context ({len(idx)} of {len(cells)} cells have a 100-px context in cells100/: "
          f"{', '.join(f'{c} {n}' for c, n in sub.counts().items())})", "",
          "| descriptor | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, r in results["context"].items():
        md.append(f"| {name} | " + " | ".join(cellfmt(r.get(c)) for c in cols) + " |")
    md += ["", "## Intensity features (all 2,976 cells)", "",
           "| variant | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, r in results["intensity"].items():
        md.append(f"| {name} | " + " | ".join(cellfmt(r.get(c)) for c in cols) + " |")
    (Path(args.out) / "context_intensity_sol_split.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
