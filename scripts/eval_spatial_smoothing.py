"""Spatial smoothing of the cell probabilities over the image grid, and why
the labelled-cell set overstates it (issue 12).

Terrain is spatially coherent, so averaging each cell's class probabilities
with its 8 grid neighbours' is the obvious next step after the ensembles.
On ``../shared/data/mars/cells`` it looks like a large gain, but the set
holds only *pure labelled* cells: 98 % of the neighbour pairs it contains
share their label, while in an image a cell's neighbours include soil,
mixed cells at class boundaries and unlabelled ground. The ten whole scenes
(``../shared/data/mars/scenes``) give the honest check: every 50 x 50 grid
cell of a scene is classified, and a labelled test cell is smoothed with
the neighbours an image would give it.

Per leave-sol-range-out fold (the 5 folds of ``asas eval --folds 5
--group-by sol-range``; ``--protocols sol``: the split of ``asas eval
--split sol``, the check with one rule fixed in advance), trained on the
fold's training cells only: SVM and
k-NN + adaptive IT on default HOG (config defaults, as
``scripts/eval_ensemble.py``) and, unless ``--cnn-seeds ""``, the default
CNN (``cell``, as ``scripts/cnn_variants.py`` trains it) with test-time
averaging, one per seed, softmax averaged. Each predicts the fold's test
cells and every grid cell of the whole scenes whose sols are in the test
fold (a grid cell at least half outside the mosaic, sky, ridge or "other"
by the mask is dropped, as the far-field crop of ``asas classify`` drops
them; the mask is read for nothing else). The test cells of those scenes
are grid cells themselves (same pixels, same probabilities).

Scored three ways, per-class average (minimum class), pooled over folds:

- ``all test cells, labelled neighbours``: each test cell smoothed with its
  labelled test neighbours (what the cell set alone can measure);
- ``scene test cells, labelled neighbours``: the same, only the test cells
  of the ten scenes;
- ``scene test cells, scene neighbours``: those cells smoothed with every
  grid neighbour of the whole scene: what an image gives.

Smoothing rules: ``plain`` (``(p + w * sum of neighbours) / (1 + w * n)``),
``low-confidence`` (only cells whose top probability is below 0.6),
``confidence-weighted`` (each neighbour weighted by ``w * 1.5 * (top - 1/3)``).

Usage:
    python scripts/eval_spatial_smoothing.py                   # about 40 min on 2 cores (three CNNs per fold)
    python scripts/eval_spatial_smoothing.py --cnn-seeds ""    # HOG methods only, under a minute
    python scripts/eval_spatial_smoothing.py --report          # the page from the cache

Writes ``runs/spatial_smoothing/<protocol>/fold<i>.npz`` (probabilities of
the test and grid cells) and ``docs/results/spatial_smoothing.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import cnn_variants  # noqa: E402
import eval_ensemble as ens  # noqa: E402
from asas_torch.classify.evaluate import method_probas  # noqa: E402
from asas_torch.classify.metrics import confusion_matrix, summarize  # noqa: E402
from asas_torch.data.cells import LabelledCells  # noqa: E402
from asas_torch.data.dataset import CellFolder  # noqa: E402
from asas_torch.data.scenes import load_scene  # noqa: E402
from asas_torch.machine import cpu_name  # noqa: E402

CLASSES = ens.CLASSES
CELL = 50
#: Mask values that are not terrain a rover classifies (sky, ridge, other,
#: no data): a grid cell at least half of them is not a cell.
NOT_TERRAIN = (6, 7, 8, 255)
N8 = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
RULES = [("none", 0.0), ("plain", 0.5), ("plain", 1.0), ("low-confidence", 1.0), ("confidence-weighted", 0.5),
         ("confidence-weighted", 1.0)]
WAYS = ("all test cells, labelled neighbours", "scene test cells, labelled neighbours",
        "scene test cells, scene neighbours")


def cell_positions(folder: CellFolder) -> list[tuple[str, int, int]]:
    """``(scene, x, y)`` of each cell of ``folder``, from its manifest's
    ``scene``, ``x`` and ``y`` columns (:attr:`CellFolder.meta`)."""
    missing = [c for c in ("scene", "x", "y") if c not in folder.meta]
    if missing:
        raise ValueError(f"{folder.root}: the manifest has no {', '.join(missing)} column(s); the grid positions "
                         "of the cells come from scene, x and y")
    return [(s, int(x), int(y)) for s, x, y in zip(folder.meta["scene"], folder.meta["x"], folder.meta["y"])]


def grid_neighbours(at: dict, positions) -> list[list]:
    """For each ``(scene, x, y)`` of ``positions``, the values of ``at`` (keyed
    by position) at its 8 grid neighbours that ``at`` holds."""
    return [[at[q] for q in ((s, x + CELL * dx, y + CELL * dy) for dx, dy in N8) if q in at] for s, x, y in positions]


def scene_grid(scenes_dir: Path, scene: str) -> tuple[list[tuple[str, int, int]], torch.Tensor]:
    """Every 50 x 50 grid cell of a whole scene that is terrain (see
    ``NOT_TERRAIN``): positions and ``(N, 1, 50, 50)`` cells
    (:func:`asas_torch.data.scenes.load_scene`; the cells of ``cells/`` are
    these crops)."""
    sc = load_scene(scenes_dir / f"{scene}_image.png", scenes_dir / f"{scene}_mask.png", cell_size=CELL)
    off = np.isin(sc.mask, NOT_TERRAIN)
    keys, keep = [], []
    for i, (r, c) in enumerate(sc.origins.tolist()):
        if off[r:r + CELL, c:c + CELL].mean() < 0.5:
            keys.append((scene, c, r))
            keep.append(i)
    return keys, sc.cells[torch.as_tensor(keep)]


def smooth(p: np.ndarray, neighbours: list[list[int]], q: np.ndarray, rule: str, w: float) -> np.ndarray:
    """``p (N, C)`` smoothed with rows ``neighbours[i]`` of ``q`` (one pass)."""
    out = p.copy()
    if rule == "none":
        return out
    for i, nb in enumerate(neighbours):
        if not nb or (rule == "low-confidence" and p[i].max() >= 0.6):
            continue
        qn = q[nb]
        wn = (w * 1.5 * (qn.max(1) - 1 / 3)) if rule == "confidence-weighted" else np.full(len(nb), w)
        out[i] = (p[i] + wn @ qn) / (1 + wn.sum())
    return out


def _predict(train: LabelledCells, cells: torch.Tensor, seeds) -> dict[str, np.ndarray]:
    """Probabilities of ``cells`` by each method trained on ``train``."""
    n = len(cells)
    target = LabelledCells(cells=cells, labels=torch.zeros(n, dtype=torch.int64), classes=list(CLASSES),
                           files=[str(i) for i in range(n)], groups=["x"] * n,
                           intensities=cells.mean(dim=(1, 2, 3)), sols=[0] * n)
    _, d_tr, d_te = ens._descriptors("hog", train, target)
    res = method_probas(ens._setup(("svm", "knn_it_adaptive")), train, d_tr, target, d_te, len(CLASSES), seed=0)
    out = {"svm_hog": res["svm"][1].numpy(), "knn_it_hog": res["knn_it_adaptive"][1].numpy()}
    if seeds:
        ps = []
        for seed in seeds:
            clf, fit_s = cnn_variants._fit(train, cnn_variants.VARIANTS["cell"], seed=seed)
            clf.tta = True
            ps.append(clf.predict_proba(cells).detach().numpy())
            print(f"  cnn seed {seed}: fit {fit_s:.0f} s", flush=True)
        out["cnn_tta"] = np.mean(ps, axis=0)
    return out


def run_fold(cells: LabelledCells, te, scenes_dir: Path, pos, path: Path, seeds) -> None:
    scenes = sorted({pos[j][0] for j in te} & {p.name[:-len("_image.png")] for p in scenes_dir.glob("*_image.png")})
    keys, crops = [], []
    for s in scenes:
        k, c = scene_grid(scenes_dir, s)
        keys += k
        crops.append(c)
    train_idx = np.setdiff1d(np.arange(len(cells)), te)
    train = cells.subset(torch.as_tensor(train_idx))
    n_te = len(te)
    both = torch.cat([cells.cells[torch.as_tensor(te)], *crops])
    probs = _predict(train, both, seeds)
    np.savez(path, labels=np.asarray(cells.labels[torch.as_tensor(te)]), test_index=np.asarray(te), seeds=np.asarray(seeds),
             machine=np.asarray(cpu_name()),
             grid_keys=np.array([f"{s}|{x}|{y}" for s, x, y in keys]),
             **{f"test_{m}": p[:n_te] for m, p in probs.items()}, **{f"grid_{m}": p[n_te:] for m, p in probs.items()})


def score(fold_files, pos, members) -> dict | None:
    """``{way: {rule label: summary}}`` for the mean of ``members``."""
    confs = {way: {} for way in WAYS}
    n_scene = 0
    for f in fold_files:
        z = np.load(f)
        if not all(f"test_{m}" in z for m in members):
            return None
        y, te = z["labels"], z["test_index"]
        p = np.mean([z[f"test_{m}"] for m in members], axis=0)
        g = np.mean([z[f"grid_{m}"] for m in members], axis=0) if len(z["grid_keys"]) else np.zeros((0, len(CLASSES)))
        grid = {}
        for i, key in enumerate(z["grid_keys"]):
            scene, x, y0 = key.split("|")
            grid[(scene, int(x), int(y0))] = i
        test_pos = [pos[j] for j in te]
        nb_lab = grid_neighbours({q: i for i, q in enumerate(test_pos)}, test_pos)
        nb_grid = grid_neighbours(grid, test_pos)
        in_scene = np.array([q in grid for q in test_pos], dtype=bool)
        n_scene += int(in_scene.sum())
        for rule, w in RULES:
            label = rule if rule == "none" else f"{rule}, w = {w:g}"
            sl = smooth(p, nb_lab, p, rule, w)
            sg = smooth(p, nb_grid, g, rule, w)
            for way, pred, keep in ((WAYS[0], sl, slice(None)), (WAYS[1], sl, in_scene), (WAYS[2], sg, in_scene)):
                c = confusion_matrix(y[keep], pred[keep].argmax(1), len(CLASSES))
                confs[way][label] = confs[way].get(label, 0) + c
    out = {way: {label: summarize(c, CLASSES) for label, c in d.items()} for way, d in confs.items()}
    out["n_scene_test_cells"] = n_scene
    return out


MEMBER_SETS = [("knn_it_hog",), ("svm_hog",), ("cnn_tta",), ("cnn_tta", "svm_hog"), ("cnn_tta", "knn_it_hog")]


def neighbour_agreement(pos, labels) -> dict:
    """How often two labelled grid neighbours share their label in the cell set."""
    labels = [int(v) for v in labels]
    nbs = grid_neighbours(dict(zip(pos, labels)), pos)
    same = sum(o == l for l, nb in zip(labels, nbs) for o in nb)
    pairs = sum(len(nb) for nb in nbs)
    return {"pairs": pairs, "same_label": same / max(pairs, 1)}


PROTOCOLS = {"sol-range": "leave-sol-range-out CV, 5 folds",
             "sol": "the sol split (train on the sols before the cut, test on the rest), one fold"}
#: The rule fixed before the sol split was scored (the check of the lead
#: the sol-range CV gave): the plain mean, weight 0.5.
PREREGISTERED = "plain, w = 0.5"


def write_report(results: dict, info: dict, md: Path) -> None:
    lines = ["# Spatial smoothing over the image grid: the cell set overstates it (issue 12)", "",
             "Regenerated by `python scripts/eval_spatial_smoothing.py` (module docstring: protocol). "
             f"CNN: the default `cell` network with TTA, seeds {info['seeds']} averaged. Per-class average % "
             "(minimum class)." + (f" Trained on: {info['machine']}." if info["machine"] else ""), "",
             f"- In the cell set, {100 * info['agreement']['same_label']:.1f} % of the "
             f"{info['agreement']['pairs']:,} (ordered) pairs of labelled 8-neighbours share their label: the set "
             "holds pure labelled cells only, so a labelled cell's labelled neighbours are almost always its class.",
             "- Test cells in the ten whole scenes are smoothed with their labelled neighbours and, separately, "
             "with every terrain grid cell around them: " + "; ".join(
                 f"{p}: {n:,} of {t:,}" for p, (n, t) in info["n_scene_test_cells"].items()) + ".",
             "- Only the last column is what an image gives; discussion and conclusion: docs/classification.md, "
             "\"Spatial smoothing over the image grid\".",
             f"- The sol split checks the lead of the sol-range CV with one rule fixed before it was scored: "
             f"**{PREREGISTERED}**.", ""]
    cnn = f"CNN x{len(info['seeds'])} seeds TTA" if len(info["seeds"]) > 1 else "CNN TTA"
    for proto, res in results.items():
        lines += [f"## {PROTOCOLS[proto][0].upper()}{PROTOCOLS[proto][1:]}", ""]
        for members in MEMBER_SETS:
            r = res.get("+".join(members))
            if r is None:
                continue
            lines += [f"### {' + '.join(cnn if m == 'cnn_tta' else ens.LABELS[m] for m in members)} ({proto})", "",
                      "| smoothing | " + " | ".join(WAYS) + " |", "|---|---|---|---|"]
            for label in r[WAYS[0]]:
                mark = " (fixed in advance)" if proto == "sol" and label == PREREGISTERED else ""
                lines.append(f"| {label}{mark} | " + " | ".join(
                    f"{100 * r[w][label]['average']:.1f} ({100 * r[w][label]['minimum']:.1f})" for w in WAYS) + " |")
            lines.append("")
    md.write_text("\n".join(lines))
    md.with_suffix(".json").write_text(json.dumps({"info": info, "results": results}, indent=1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared/data/mars"), help="folder with cells/ and scenes/")
    ap.add_argument("--protocols", default="sol-range,sol", help="comma-separated: sol-range, sol")
    ap.add_argument("--cache", default=str(ROOT / "runs/spatial_smoothing"))
    ap.add_argument("--out", default=str(ROOT / "docs/results"))
    ap.add_argument("--cnn-seeds", default="0,1,2", help='CNN seeds (softmax averaged); "" for none')
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--report", action="store_true", help="only the page from the cache")
    args = ap.parse_args(argv)
    protocols = [p for p in args.protocols.split(",") if p]
    if any(p not in PROTOCOLS for p in protocols):
        ap.error(f"--protocols: expected some of {', '.join(PROTOCOLS)}, got {args.protocols!r}")
    seeds = [int(s) for s in args.cnn_seeds.split(",") if s.strip()]
    torch.set_num_threads(args.threads)
    data, cache, out = Path(args.data), Path(args.cache), Path(args.out)
    folder = CellFolder(str(data / "cells"), classes=CLASSES)
    cells = LabelledCells.from_folder(folder)
    pos = cell_positions(folder)
    results, n_scene, first = {}, {}, None
    for proto in protocols:
        pairs, _ = ens.folds(cells, proto)
        (cache / proto).mkdir(parents=True, exist_ok=True)
        files = [cache / proto / f"fold{i}.npz" for i in range(len(pairs))]
        for i, ((_, te), f) in enumerate(zip(pairs, files)):
            if args.report or (f.exists() and (not seeds or "test_cnn_tta" in np.load(f))):
                continue
            print(f"{proto} fold {i + 1}/{len(pairs)}", flush=True)
            run_fold(cells, np.asarray(te), data / "scenes", pos, f, seeds)
        res = {"+".join(m): score(files, pos, m) for m in MEMBER_SETS}
        results[proto] = {k: v for k, v in res.items() if v is not None}
        n_scene[proto] = (next(iter(results[proto].values()))["n_scene_test_cells"], sum(len(te) for _, te in pairs))
        first = np.load(files[0]) if first is None else first
    info = {"seeds": [int(v) for v in first["seeds"]] if "seeds" in first else seeds,
            "machine": str(first["machine"]) if "machine" in first else "",
            "agreement": neighbour_agreement(pos, cells.labels.tolist()), "n_scene_test_cells": n_scene}
    out.mkdir(parents=True, exist_ok=True)
    write_report(results, info, out / "spatial_smoothing.md")
    print((out / "spatial_smoothing.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
