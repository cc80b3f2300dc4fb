"""Class priors re-estimated per sol (label shift, issue 12).

The terrain a rover sees changes from sol to sol: sol 401's scene, where the
ensembles fail (docs/classification.md), is four-fifths bedrock, while the
classifiers are trained class-balanced (balanced loss, class weights,
balanced votes), so they assume equal priors. An archive run sees all of a
sol's cells before it has to label them, so it can re-estimate that sol's
class priors from its own unlabelled cells. Method: Saerens, Latinne and
Decaestecker, "Adjusting the outputs of a classifier to new a priori
probabilities: a simple procedure", Neural Computation 14 (2002) 21-41. By
EM, the priors ``pi`` of a batch are the mean of its adjusted posteriors,
``p_pi(y|x) ~ p(y|x) pi(y) / pi_train(y)`` (here ``pi_train`` uniform),
iterated to a fixed point; each cell is then labelled by its adjusted
posterior. Variants: EM to convergence, one EM step, and the converged
priors taken halfway back to uniform. Nothing is tuned on labels.

Two ways of forming a sol's batch:

- ``cells``: the sol's test cells of the cell set (``../shared/data/mars/
  cells``), from the members' cached probabilities of
  ``scripts/eval_ensemble.py`` (``runs/ensemble/``). The cell set holds pure
  labelled cells, chosen by a labeller, so its class shares per sol need
  not be those of the images (the same caution as for spatial smoothing).
- ``scenes`` (the honest check): the priors estimated from *every* terrain
  grid cell of the sol's whole scenes (``../shared/data/mars/scenes``,
  unlabelled, as ``asas classify`` would see them), from the cache of
  ``scripts/eval_spatial_smoothing.py`` (``runs/spatial_smoothing/``:
  CNN x3 seeds TTA, SVM(hog), k-NN+IT(hog), each fold's own models), then
  applied to the labelled test cells of those scenes; beside it, the same
  cells with no adaptation and with the ``cells`` batches' priors.

Protocols: ``sol-range`` (the 5 folds of ``asas eval --folds 5 --group-by
sol-range``) and ``sol`` (``asas eval --split sol``), scored like the
ensemble page: pooled per-class average accuracy (minimum class),
confusions summed over folds.

Usage:
    python scripts/eval_ensemble.py            # first: the members' cache
    python scripts/eval_spatial_smoothing.py   # first, for the scene check (about 40 min)
    python scripts/eval_prior_shift.py         # seconds: docs/results/prior_shift.md and .json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import eval_ensemble as ens  # noqa: E402
from asas_torch.classify.metrics import confusion_matrix, summarize  # noqa: E402
from asas_torch.data.cells import LabelledCells  # noqa: E402
from asas_torch.data.dataset import CellFolder  # noqa: E402

CLASSES = ens.CLASSES
#: ``(name, EM steps, share of the estimated priors kept against uniform)``.
VARIANTS = [("none", 0, 1.0), ("EM", 200, 1.0), ("EM, 1 step", 1, 1.0), ("EM, priors halfway to uniform", 200, 0.5)]
#: Members of the ``cells`` table (cached by eval_ensemble.py); an entry of
#: several is the equal-weight mean of their probabilities.
CELL_MEMBERS = [("cnn_seeds",), ("cnn_seeds_tta",), ("svm_hog",), ("knn_it_hog",), ("cnn_seeds", "svm_hog"),
                ("cnn_seeds_tta", "svm_hog"), ("cnn_seeds_tta", "knn_it_hog")]
#: Members of the ``scenes`` table (cached by eval_spatial_smoothing.py).
SCENE_MEMBERS = [("cnn_tta",), ("svm_hog",), ("knn_it_hog",), ("cnn_tta", "svm_hog"), ("cnn_tta", "knn_it_hog")]
SCENE_LABELS = {"cnn_tta": "CNN x3 seeds TTA", "svm_hog": "SVM(hog)", "knn_it_hog": "k-NN+IT(hog)"}


def em_priors(p: np.ndarray, steps: int, tol: float = 1e-8) -> np.ndarray:
    """The class priors of a batch of posteriors ``p (N, C)`` (from
    classifiers trained with uniform priors) by the EM of Saerens et al.
    (2002), from uniform, at most ``steps`` steps."""
    n_classes = p.shape[1]
    pi = np.full(n_classes, 1.0 / n_classes)
    for _ in range(steps):
        new = adjust(p, pi).mean(0)
        if np.abs(new - pi).max() < tol:
            return new
        pi = new
    return pi


def adjust(p: np.ndarray, pi: np.ndarray) -> np.ndarray:
    """Posteriors ``p`` (uniform training priors) under the priors ``pi``."""
    q = p * pi
    return q / q.sum(1, keepdims=True)


def adapted_priors(p: np.ndarray, steps: int, keep: float) -> np.ndarray:
    """A variant's priors: EM's, taken ``1 - keep`` of the way back to uniform."""
    n_classes = p.shape[1]
    return keep * em_priors(p, steps) + (1 - keep) / n_classes if steps else np.full(n_classes, 1.0 / n_classes)


def per_batch(p: np.ndarray, batches: np.ndarray, steps: int, keep: float, source: np.ndarray | None = None,
              source_batches: np.ndarray | None = None) -> np.ndarray:
    """Each batch's rows of ``p`` adjusted to that batch's priors, estimated
    from its own rows or, if given, from the rows of ``source`` whose
    ``source_batches`` entry is the batch's."""
    out = p.copy()
    for b in np.unique(batches):
        rows = batches == b
        est = p[rows] if source is None else source[source_batches == b]
        if len(est):
            out[rows] = adjust(p[rows], adapted_priors(est, steps, keep))
    return out


def member_name(members, labels: dict | None = None) -> str:
    labels = ens.LABELS if labels is None else labels
    return " + ".join(labels.get(m, m) for m in members)


def _pooled(batches, predict) -> dict:
    """The summary of ``predict(batch)``'s labels over ``(y, batch)`` pairs, confusions summed."""
    conf = np.zeros((len(CLASSES),) * 2, dtype=np.int64)
    for y, batch in batches:
        conf += confusion_matrix(y, predict(batch).argmax(1), len(CLASSES))
    return summarize(conf, CLASSES)


def cell_table(cells: LabelledCells, cache: Path, proto: str) -> dict | None:
    """``{member: {variant: summary}}`` on the cell set's test cells, batched per test sol."""
    pairs, _ = ens.folds(cells, proto)
    sols = np.asarray(cells.sols)
    dirs = [cache / proto / f"fold{i}" for i in range(len(pairs))]
    if not all((d / "labels.npy").exists() for d in dirs):
        return None
    out = {}
    for members in CELL_MEMBERS:
        if not all((d / f"{m}.npz").exists() for d in dirs for m in members):
            continue
        folds = [(np.load(d / "labels.npy"), (np.mean([np.load(d / f"{m}.npz")["proba"] for m in members], 0),
                                              sols[te])) for (_, te), d in zip(pairs, dirs)]
        out[member_name(members)] = {name: _pooled(folds, lambda b, st=steps, k=keep: per_batch(*b, st, k))
                                     for name, steps, keep in VARIANTS}
    return out


def scene_table(cells: LabelledCells, folder: CellFolder, cache: Path, proto: str) -> dict | None:
    """``{member: {way: {variant: summary}}}`` on the test cells of the whole
    scenes; ways: ``no adaptation``, ``priors from the cell set`` (from the
    sol's test cells of the cell set, all of them, as in the cells table)
    and ``priors from the whole scenes`` (from every grid cell of the sol's
    scenes)."""
    pairs, _ = ens.folds(cells, proto)
    files = [cache / proto / f"fold{i}.npz" for i in range(len(pairs))]
    if not all(f.exists() for f in files):
        return None
    scene_of = np.asarray(folder.meta["scene"])
    sols = np.asarray(cells.sols)
    sol_of_scene = {s: int(v) for s, v in zip(scene_of, sols)}
    loaded = []
    for (_, te), f in zip(pairs, files):
        z = dict(np.load(f))
        assert np.array_equal(z["test_index"], te), f"{f}: test cells differ from the fold's"
        grid_scenes = np.array([k.split("|")[0] for k in z["grid_keys"]])
        z["grid_sols"] = np.array([sol_of_scene[s] for s in grid_scenes])
        z["in_scene"] = np.isin(scene_of[te], np.unique(grid_scenes))
        z["sols"] = sols[te]
        loaded.append(z)
    out = {}
    for members in SCENE_MEMBERS:
        if not all(f"test_{m}" in z for z in loaded for m in members):
            continue
        # Per fold: the scene cells' labels and (all test cells' and the grid
        # cells' mean probabilities, the fold's arrays).
        folds = [(z["labels"][z["in_scene"]], (np.mean([z[f"test_{m}"] for m in members], 0),
                                              np.mean([z[f"grid_{m}"] for m in members], 0), z)) for z in loaded]

        def from_cells(b, steps, keep):
            p, _, z = b
            return per_batch(p, z["sols"], steps, keep)[z["in_scene"]]

        def from_scenes(b, steps, keep):
            p, g, z = b
            m = z["in_scene"]
            return per_batch(p[m], z["sols"][m], steps, keep, g, z["grid_sols"])

        out[member_name(members, SCENE_LABELS)] = {
            "no adaptation": {"none": _pooled(folds, lambda b: b[0][b[2]["in_scene"]])},
            "priors from the cell set": {n: _pooled(folds, lambda b, s=st, k=kp: from_cells(b, s, k))
                                         for n, st, kp in VARIANTS[1:]},
            "priors from the whole scenes": {n: _pooled(folds, lambda b, s=st, k=kp: from_scenes(b, s, k))
                                             for n, st, kp in VARIANTS[1:]}}
    return out


def _pct(s: dict) -> str:
    return f"**{100 * s['average']:.1f}** ({100 * s['minimum']:.1f})"


def _classes(s: dict) -> str:
    return " / ".join(f"{100 * s['per_class'][c]:.1f}" for c in CLASSES)


def write_report(cell: dict, scene: dict, md: Path, machine: str = "") -> None:
    names = [v[0] for v in VARIANTS]
    lines = ["# Class priors re-estimated per sol (issue 12)", "",
             "Command: `python scripts/eval_prior_shift.py`; method: the script's docstring (EM of Saerens, Latinne "
             "and Decaestecker 2002 on each sol's unlabelled cells, uniform training priors). Cells: pooled "
             "per-class average accuracy, % (**average**, minimum class in brackets), confusions summed over folds; "
             "per class sand / bedrock / gravel below each.", ""]
    for proto in ens.PROTOCOLS:
        if cell.get(proto):
            lines += [f"## The cell set's test cells, batched per sol ({proto})", "",
                      "| members | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
            for member, row in cell[proto].items():
                lines.append(f"| {member} | " + " | ".join(f"{_pct(row[n])}<br>{_classes(row[n])}" for n in names) + " |")
            lines.append("")
    for proto in ens.PROTOCOLS:
        if scene.get(proto):
            first = next(iter(scene[proto].values()))
            n = sum(first["no adaptation"]["none"]["n_test"].values())
            lines += [f"## The whole scenes' test cells ({proto}, {n} cells)", "",
                      "Priors per sol from the sol's test cells of the cell set (as above) or from every terrain grid "
                      "cell of its whole scenes (what an archive run sees), applied to the labelled test cells that "
                      "lie in those scenes. Members from `scripts/eval_spatial_smoothing.py`'s cache (CNN softmax "
                      "not calibrated there" + (f"; trained on {machine}" if machine else "") + ").", "",
                      "| members | no adaptation | priors from | " + " | ".join(names[1:]) + " |",
                      "|---|---|---|" + "---|" * (len(names) - 1)]
            for member, row in scene[proto].items():
                base = row["no adaptation"]["none"]
                for way in ("priors from the cell set", "priors from the whole scenes"):
                    lines.append(f"| {member} | {_pct(base)} | {way[len('priors from the '):]} | "
                                 + " | ".join(f"{_pct(row[way][v])}<br>{_classes(row[way][v])}" for v in names[1:])
                                 + " |")
            lines.append("")
    lines += ["What the tables say: docs/classification.md, \"Class priors re-estimated per sol\".", ""]
    md.write_text("\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default=str(ROOT.parent / "shared/data/mars/cells"))
    ap.add_argument("--ensemble-cache", default=str(ROOT / "runs/ensemble"))
    ap.add_argument("--smoothing-cache", default=str(ROOT / "runs/spatial_smoothing"))
    ap.add_argument("--out", default=str(ROOT / "docs/results"))
    args = ap.parse_args(argv)
    folder = CellFolder(args.cells, classes=CLASSES)
    cells = LabelledCells.from_folder(folder)
    cell = {p: cell_table(cells, Path(args.ensemble_cache), p) for p in ens.PROTOCOLS}
    scene = {p: scene_table(cells, folder, Path(args.smoothing_cache), p) for p in ens.PROTOCOLS}
    if not any(cell.values()):
        print(f"{args.ensemble_cache}: no cached members; run `python scripts/eval_ensemble.py` first", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fold0 = Path(args.smoothing_cache) / "sol-range" / "fold0.npz"
    machine = str(np.load(fold0)["machine"]) if fold0.exists() else ""
    write_report(cell, scene, out / "prior_shift.md", machine)
    (out / "prior_shift.json").write_text(json.dumps({"variants": VARIANTS, "cells": cell, "scenes": scene}, indent=1))
    print((out / "prior_shift.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
