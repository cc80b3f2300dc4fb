"""Screen more training data for the CNN, and stacked ensembles (issue 12).

The ensembles of ``scripts/eval_ensemble.py`` end about a point short of the
target (sol-range per-class average >= 88 %, every class >= 80 %), and the
CNN's own recipe is exhausted (``docs/results/cnn_variants.md``). What is
left untried is what the network learns from: the Mars cell set holds more
labelled cells than the three classes of the 50-px folder. This screens
three ways to use them, each a CNN trained exactly as the ensemble page's
default member (``scripts/cnn_variants.py``'s ``cell`` variant: at most 20
epochs, validation on whole held-out training sols, seeds 0, 1, 2) on a
larger training set, scored on the same test cells:

- ``cnn_soil``: the ``soil`` cells of the training sols as a fourth class;
- ``cnn_soil_bigrock``: ``soil`` and ``big_rock`` as a fourth and fifth;
- ``cnn_quadrants``: the quadrants of the 100-px cells (``cells100/``) of
  sand, bedrock and gravel that are not already 50-px cells of the set
  (both grids start at the panorama's corner, so each quadrant is a square
  of the 50-px grid; the dataset's caps left them out), labelled with their
  100-px cell's class (at least 90 % pure as a whole, so a quadrant can be
  less pure).

Extra cells from any sol of a fold's test range (between its first and last
test sol) are left out, so no test sol's ground trains. The extra classes
are trained (class-balanced loss over all of them, early stopping on the
balanced accuracy over all of them) and dropped at test time: the
probabilities of sand, bedrock and gravel, renormalised.

Each member is scored alone, as a three-seed ensemble, with and without
test-time averaging, and as an equal-weight mean with the cached members of
``scripts/eval_ensemble.py`` (CNN x3 seeds, SVM(hog), k-NN+IT(hog): nothing
of theirs is retrained). And a fourth idea, on those cached members only:
**stacking**, a multinomial logistic regression (class-balanced) on the
members' log-probabilities, trained on the cached test predictions of the
*other* sol-range folds (out-of-fold predictions, the usual way to train a
combiner without the test cells) and applied to the held-out fold.

**The replication** (``--replicate``): the best row of the screen, CNN +soil
x3 seeds + SVM(hog), is the best of about 40 rows. The plain CNN
(``cnn_plain``: the fold's training cells only, the ensemble page's ``cnn``
trained again) and ``cnn_soil`` are trained at three more seeds
(``REPLICATE_SEEDS``) and scored alone, with the HOG members, and pooled
with the first three seeds; the confirmatory rows (``CONFIRMATORY``) were
fixed before those seeds were trained.

Protocols: those of ``scripts/eval_ensemble.py`` (the same folds of the
same cells; the cached labels are checked against the folds):
``sol-range`` (the 5 folds of ``asas eval --folds 5 --group-by sol-range``)
and ``sol`` (``asas eval --split sol``; one fold, so no stacking there).

Usage:
    python scripts/eval_ensemble.py                  # first: the cached members in runs/ensemble/
    python scripts/screen_cnn_data.py                # train what is not cached, write the page (~55 min, 1 core)
    python scripts/screen_cnn_data.py --seeds 1      # one seed only (runs can go in separate processes)
    python scripts/screen_cnn_data.py --replicate    # the replication: the plain CNN and CNN +soil at seeds 3-5
    python scripts/screen_cnn_data.py --report       # the page from the cache only
    python scripts/screen_cnn_data.py --quick        # 1 member, 2 epochs, the first fold: runs/cnn_data/quick

Writes ``runs/cnn_data/<protocol>/fold<i>/<member>[_tta][_seed<s>].npz``
(test probabilities over sand, bedrock, gravel; ``runs/`` is git-ignored)
and ``docs/results/cnn_data_screen.md`` and ``.json`` (``--quick``: all
under ``runs/cnn_data/quick``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import cnn_variants  # noqa: E402
import eval_ensemble as ee  # noqa: E402
from asas_torch.classify.metrics import confusion_matrix, summarize  # noqa: E402
from asas_torch.data.cells import LabelledCells  # noqa: E402
from asas_torch.data.dataset import CellFolder  # noqa: E402
from asas_torch.machine import cpu_name  # noqa: E402

CLASSES = ee.CLASSES
PROTOCOLS = ee.PROTOCOLS
N_FOLDS = ee.N_FOLDS
SEEDS = ee.CNN_SEEDS
#: member -> (extra classes trained and dropped at test time, whether the 100-px quadrants join).
MEMBERS = {"cnn_soil": (("soil",), False), "cnn_soil_bigrock": (("soil", "big_rock"), False),
           "cnn_quadrants": ((), True)}
#: The replication (``--replicate``): the best row's member and the CNN on the fold's cells only
#: (``cnn_plain``, the ensemble page's ``cnn`` trained again here), at seeds the screen did not use.
REPLICATE_SEEDS = (3, 4, 5)
REPLICATE_MEMBERS = {"cnn_soil": MEMBERS["cnn_soil"], "cnn_plain": ((), False)}
TRAINED = {**MEMBERS, **REPLICATE_MEMBERS}
REPLICATE_LABEL = f" x{len(REPLICATE_SEEDS)} seeds ({REPLICATE_SEEDS[0]}-{REPLICATE_SEEDS[-1]})"
#: ``_x6``: the screen's seeds and the replication's, pooled (as many of each).
POOLED_LABEL = f" x{len(SEEDS) + len(REPLICATE_SEEDS)} seeds"
assert len(SEEDS) == len(REPLICATE_SEEDS)
LABELS = {"cnn_soil": "CNN +soil", "cnn_soil_bigrock": "CNN +soil+big_rock", "cnn_quadrants": "CNN +quadrants",
          "cnn_plain": "CNN", **ee.LABELS}
#: Cached members of scripts/eval_ensemble.py scored beside the new ones.
REFERENCE = ("cnn", "cnn_tta", "cnn_seeds", "cnn_seeds_tta", "svm_hog", "knn_it_hog")
REFERENCE_ROWS = [("cnn",), ("cnn_tta",), ("cnn_seeds",), ("cnn_seeds_tta",), ("cnn_seeds", "svm_hog"),
                  ("cnn_seeds_tta", "svm_hog"), ("cnn_seeds_tta", "knn_it_hog")]
#: Each new seed ensemble is added to each of these (the suffix _tta follows the member's).
WITH_NEW = [("svm_hog",), ("knn_it_hog",), ("cnn_seeds", "svm_hog"), ("cnn_seeds", "knn_it_hog")]
#: Stacked: a logistic regression on these members' log-probabilities, per C.
STACKED = [("cnn_seeds", "svm_hog"), ("cnn_seeds_tta", "svm_hog"), ("cnn_seeds_tta", "knn_it_hog"),
           ("cnn_seeds_tta", "svm_hog", "knn_it_hog")]
STACK_C = (0.01, 0.1, 1.0)
#: Probabilities are clipped to this before the log (a member's exact zeros).
STACK_EPS = 1e-6
TARGET_AVERAGE, TARGET_MINIMUM = 0.88, 0.80
_CELL_NAME = re.compile(r"ms_(\d+_\d+)_x(\d+)_y(\d+)_s(\d+)\.png$")


# --- training sets ------------------------------------------------------------------------------------------------

def cell_position(file: str) -> tuple[str, int, int, int]:
    """``(scene, x, y, size)`` of a Mars cell file ``.../ms_<sol>_<n>_x<X>_y<Y>_s<S>.png``
    (the layout of ``../shared/data/mars/README.md``)."""
    m = _CELL_NAME.search(file)
    if m is None:
        raise ValueError(f"{file}: not a Mars cell name (ms_<sol>_<n>_x<X>_y<Y>_s<S>.png)")
    return m.group(1), int(m.group(2)), int(m.group(3)), int(m.group(4))


def quadrants(big: LabelledCells, have: set) -> LabelledCells:
    """The four quadrants of each cell of ``big`` (``2s x 2s``) that are not
    in ``have`` (``(scene, x, y)`` of the existing ``s``-px cells), each with
    its parent's label, scene and sol; files ``<parent>#<dx>,<dy>``."""
    side = big.cells.shape[-1] // 2
    keep, files, groups, sols, labels = [], [], [], [], []
    for j, f in enumerate(big.files):
        scene, x0, y0, _ = cell_position(f)
        for dy in (0, side):
            for dx in (0, side):
                if (scene, x0 + dx, y0 + dy) in have:
                    continue
                keep.append(big.cells[j, :, dy:dy + side, dx:dx + side])
                files.append(f"{f}#{dx},{dy}")
                groups.append(big.groups[j])
                sols.append(None if big.sols is None else big.sols[j])
                labels.append(int(big.labels[j]))
    cells = torch.stack(keep) if keep else big.cells.new_zeros((0, 1, side, side))
    return LabelledCells(cells=cells, labels=torch.tensor(labels, dtype=torch.int64), classes=list(big.classes),
                         files=files, groups=groups, intensities=cells.mean(dim=(1, 2, 3)), sols=sols)


def extra_cells(member: str, cells_root: Path) -> LabelledCells:
    """The extra training cells of ``member`` (labels over ``CLASSES`` + its
    extra classes)."""
    extra, quads = TRAINED[member]
    if quads:
        have = {cell_position(f)[:3] for f in CellFolder(cells_root).files}
        big = LabelledCells.from_folder(CellFolder(Path(str(cells_root) + "100"), classes=CLASSES))
        return quadrants(big, have)
    both = LabelledCells.from_folder(CellFolder(cells_root, classes=CLASSES + list(extra)))
    return both.subset(both.labels >= len(CLASSES))


def concat(a: LabelledCells, b: LabelledCells, classes) -> LabelledCells:
    """``a`` then ``b`` as one set over ``classes`` (labels kept as they are)."""
    return LabelledCells(cells=torch.cat([a.cells, b.cells]), labels=torch.cat([a.labels, b.labels]),
                         classes=list(classes), files=a.files + b.files, groups=a.groups + b.groups,
                         intensities=torch.cat([a.intensities, b.intensities]),
                         sols=list(a.sols) + list(b.sols))


def outside_test_range(extra: LabelledCells, test_sols) -> np.ndarray:
    """Indices of the ``extra`` cells whose sol is outside ``[min, max]`` of
    ``test_sols`` (a cell without a sol is left out)."""
    lo, hi = min(test_sols), max(test_sols)
    return np.array([i for i, s in enumerate(extra.sols) if s is not None and not lo <= s <= hi], dtype=np.int64)


def training_set(main: LabelledCells, tr, extra: LabelledCells, test_sols, classes) -> LabelledCells:
    """The fold's training cells ``main[tr]`` and the extra cells outside the test sols' range."""
    return concat(main.subset(torch.as_tensor(np.asarray(tr))),
                  extra.subset(torch.as_tensor(outside_test_range(extra, test_sols))), classes)


def main_class_proba(proba, n: int = len(CLASSES)) -> np.ndarray:
    """The first ``n`` columns of ``proba`` renormalised to sum to 1 (the
    extra classes dropped)."""
    p = np.asarray(proba, dtype=np.float64)[:, :n]
    return p / p.sum(axis=1, keepdims=True)


# --- stacking -----------------------------------------------------------------------------------------------------

def stack_features(probas) -> np.ndarray:
    """The members' log-probabilities side by side, ``(N, members x classes)``."""
    return np.concatenate([np.log(np.clip(np.asarray(p, dtype=np.float64), STACK_EPS, 1.0)) for p in probas], axis=1)


def stacked_predictions(features, labels, C: float) -> list[np.ndarray]:
    """Per fold, the predictions of a class-balanced multinomial logistic
    regression fitted on the *other* folds' features and labels (fold ``i``'s
    labels are never read for fold ``i``)."""
    from sklearn.linear_model import LogisticRegression

    out = []
    for i in range(len(features)):
        others = [j for j in range(len(features)) if j != i]
        x = np.concatenate([features[j] for j in others])
        y = np.concatenate([labels[j] for j in others])
        model = LogisticRegression(C=C, class_weight="balanced", max_iter=5000).fit(x, y)
        out.append(model.predict(features[i]))
    return out


# --- caches -------------------------------------------------------------------------------------------------------

_rel = ee.rel_path


def _save(path: Path, proba) -> None:
    """Write the npz under a temporary name first (another process may run other seeds)."""
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez(tmp, proba=np.asarray(proba, dtype=np.float32))
    os.replace(tmp, path)


def check_ensemble_cache(cache: Path, protocols, n_folds: dict, members=REFERENCE) -> None:
    """The cached scripts/eval_ensemble.py members this screen reads are all
    there (else FileNotFoundError naming the first missing file)."""
    ee.check_cache(cache, protocols, n_folds, members)


def compute(args, cache: Path, ens_cache: Path, protocols, members, seeds, epochs) -> dict:
    """Train every (member, seed, fold) not in ``cache``. Returns the run description."""
    torch.set_num_threads(args.threads)
    root = Path(args.cells)
    main = LabelledCells.from_folder(CellFolder(root, classes=CLASSES))
    run = {"protocols": {}, "n_folds": {}, "extra_cells": {}, "fits": {}}
    extras = {}
    for m in members:
        extras[m] = extra_cells(m, root)
        run["extra_cells"][m] = {c: n for c, n in extras[m].counts().items() if n}
    for proto in protocols:
        pairs, run["protocols"][proto] = ee.folds(main, proto)
        pairs = pairs[: args.folds or len(pairs)]
        run["n_folds"][proto] = len(pairs)
        for i, (tr, te) in enumerate(pairs):
            labels = np.load(ens_cache / proto / f"fold{i}" / "labels.npy")
            if len(labels) != len(te) or (labels != np.asarray(main.labels)[te]).any():
                raise SystemExit(f"{_rel(ens_cache / proto / f'fold{i}')}: the cached test cells are not those of "
                                 f"{proto} fold {i} of these cells; rerun scripts/eval_ensemble.py on them")
            d = cache / proto / f"fold{i}"
            d.mkdir(parents=True, exist_ok=True)
            test = main.subset(torch.as_tensor(te))
            test_sols = sorted({main.sols[j] for j in te})
            for m in members:
                classes = CLASSES + list(TRAINED[m][0])
                for seed in seeds:
                    if (d / f"{ee.member_file(m, True, seed)}.npz").exists():
                        continue
                    train = training_set(main, tr, extras[m], test_sols, classes)
                    params = dict(cnn_variants.VARIANTS["cell"], **({"epochs": epochs} if epochs else {}))
                    clf, fit_s = cnn_variants._fit(train, params, seed)
                    for tta in (False, True):
                        clf.tta = tta
                        _save(d / f"{ee.member_file(m, tta, seed)}.npz",
                              main_class_proba(clf.predict_proba(test.cells).detach().numpy()))
                    n_extra = len(train) - len(tr)
                    run["fits"][f"{proto}/{i}/{m}/{seed}"] = {"fit_s": fit_s, "best_epoch": clf.best_epoch_,
                                                              "epochs_run": clf.epochs_run_, "extra": n_extra}
                    print(f"{proto} fold {i + 1}/{len(pairs)} {m} seed {seed}: {len(tr)} + {n_extra} training cells, "
                          f"fit {fit_s:.0f} s, best epoch {clf.best_epoch_} of {clf.epochs_run_}", flush=True)
    run["machine"] = cpu_name()
    return run


def load(cache: Path, ens_cache: Path, n_folds: dict, members, seeds) -> dict:
    """Per protocol and fold: labels, the reference members' cached
    probabilities and each new member's (seed 0, and the mean over ``seeds``
    as ``<member>_seeds``), with and without TTA."""
    data = {}
    for proto, n in n_folds.items():
        folds = []
        for i in range(n):
            d, ens = cache / proto / f"fold{i}", ens_cache / proto / f"fold{i}"
            f = {"y": np.load(ens / "labels.npy"), "probas": {m: np.load(ens / f"{m}.npz")["proba"] for m in REFERENCE}}
            for m in members:
                for tta in (False, True):
                    paths = [d / f"{ee.member_file(m, tta, s)}.npz" for s in seeds]
                    missing = [p for p in paths if not p.exists()]
                    if missing:
                        raise FileNotFoundError(f"{_rel(missing[0])} is missing: run scripts/screen_cnn_data.py "
                                                "without --report")
                    ps = [np.load(p)["proba"] for p in paths]
                    suffix = "_tta" if tta else ""
                    f["probas"][m + suffix] = ps[0]
                    f["probas"][m + "_seeds" + suffix] = np.mean(ps, axis=0)
            folds.append(f)
        data[proto] = folds
    return data


def load_replication(cache: Path, data: dict) -> bool:
    """Add the replication's members to ``data`` (from :func:`load`): per fold
    ``<member>_rep`` (the mean over ``REPLICATE_SEEDS``) and ``<member>_x6``
    (the mean over those and ``SEEDS``, the screen's: for ``cnn_plain`` the
    ensemble page's ``cnn_seeds``), with and without TTA. False (``data``
    unchanged) when a file of it is missing."""
    paths = {(proto, i, m, tta): [cache / proto / f"fold{i}" / f"{ee.member_file(m, tta, s)}.npz"
                                  for s in REPLICATE_SEEDS]
             for proto, folds in data.items() for i in range(len(folds))
             for m in REPLICATE_MEMBERS for tta in (False, True)}
    if not all(p.exists() for ps in paths.values() for p in ps):
        return False
    for (proto, i, m, tta), ps in paths.items():
        probas, suffix = data[proto][i]["probas"], "_tta" if tta else ""
        first = probas["cnn_seeds" + suffix] if m == "cnn_plain" else probas[m + "_seeds" + suffix]
        probas[m + "_rep" + suffix] = np.mean([np.load(p)["proba"] for p in ps], axis=0)
        probas[m + "_x6" + suffix] = (first + probas[m + "_rep" + suffix]) / 2  # equal seed counts
    return True


def replication_rows() -> list[tuple]:
    """The replication's rows: each seed set of the plain and the soil CNN,
    alone and with each HOG member, with and without TTA."""
    out = []
    for t in ("", "_tta"):
        for base in ("cnn_seeds", "cnn_plain_rep", "cnn_plain_x6", "cnn_soil_seeds", "cnn_soil_rep", "cnn_soil_x6"):
            out += [(base + t,), (base + t, "svm_hog"), (base + t, "knn_it_hog")]
    return out


# --- scoring ------------------------------------------------------------------------------------------------------

def summary(y, pred) -> dict:
    s = summarize(confusion_matrix(np.asarray(y), np.asarray(pred), len(CLASSES)), CLASSES)
    return {"average": s["average"], "minimum": s["minimum"], "per_class": s["per_class"], "confusion": s["confusion"]}


def pooled(folds, members) -> dict:
    """:func:`summary` over all folds of the argmax of the members' mean probabilities."""
    y = np.concatenate([f["y"] for f in folds])
    pred = np.concatenate([np.mean([f["probas"][m] for m in members], axis=0).argmax(1) for f in folds])
    return summary(y, pred)


def rows(members) -> list[tuple]:
    out = list(REFERENCE_ROWS)
    for m in members:
        for t in ("", "_tta"):
            out += [(m + t,), (m + "_seeds" + t,)]
            out += [(m + "_seeds" + t,) + tuple(r + t if r.startswith("cnn") else r for r in extra)
                    for extra in WITH_NEW]
    return out


def evaluate(data: dict, members) -> dict:
    table = {" + ".join(r): {p: pooled(folds, r) for p, folds in data.items()} for r in rows(members)}
    stacked = {}
    if len(data.get("sol-range", [])) > 1:  # each fold's combiner needs other folds
        folds = data["sol-range"]
        y = np.concatenate([f["y"] for f in folds])
        for ms in STACKED:
            feats = [stack_features([f["probas"][m] for m in ms]) for f in folds]
            for C in STACK_C:
                preds = stacked_predictions(feats, [f["y"] for f in folds], C)
                stacked[f"stack C={C:g}: " + " + ".join(ms)] = {"sol-range": summary(y, np.concatenate(preds)),
                                                                 "mean": pooled(folds, ms)}
    return {"table": table, "stacked": stacked}


# --- page ---------------------------------------------------------------------------------------------------------

_pct = ee._pct


def label(key: str, n_seeds: int = len(SEEDS)) -> str:
    def one(m):
        tta, base = m.endswith("_tta"), m.removesuffix("_tta")
        for suffix, text in (("_seeds", f" x{n_seeds} seeds"), ("_rep", REPLICATE_LABEL), ("_x6", POOLED_LABEL)):
            if base.endswith(suffix) and base.removesuffix(suffix) in TRAINED:
                return LABELS[base.removesuffix(suffix)] + text + (" TTA" if tta else "")
        if base in TRAINED:
            return LABELS[base] + (" TTA" if tta else "")
        return LABELS[m]
    return " + ".join(one(m) for m in key.split(" + "))


def conclusion(res: dict, n_seeds: int = len(SEEDS)) -> str:
    label_ = lambda k: label(k, n_seeds)  # noqa: E731
    sr = {k: v["sol-range"] for k, v in res["table"].items() if "sol-range" in v}
    if not sr:
        return "No sol-range result."
    hit = [k for k, s in sr.items() if s["average"] >= TARGET_AVERAGE and s["minimum"] >= TARGET_MINIMUM]
    new = max((k for k in sr if any(m in k for m in MEMBERS)), key=lambda k: sr[k]["average"])
    old = max((k for k in sr if not any(m in k for m in MEMBERS)), key=lambda k: sr[k]["average"])
    text = [f"**The target (sol-range average >= {100 * TARGET_AVERAGE:.0f} %, every class >= "
            f"{100 * TARGET_MINIMUM:.0f} %) is {'reached' if hit else 'not reached'}**"
            + (f" (by {', '.join(label_(k) for k in hit)})" if hit else "") + ".",
            f"The best row with a CNN trained on more data, {label_(new)}, scores {_pct(sr[new]['average'])} % "
            f"(minimum {_pct(sr[new]['minimum'])} %); the best row of the cached members alone, {label_(old)}, "
            f"{_pct(sr[old]['average'])} % (minimum {_pct(sr[old]['minimum'])} %)."]
    if res["stacked"]:
        k = max(res["stacked"], key=lambda k: res["stacked"][k]["sol-range"]["average"])
        s = res["stacked"][k]
        head, ms = k.split(": ")
        text.append(f"The best stacked combiner, {head} on {label_(ms)}, scores {_pct(s['sol-range']['average'])} % (minimum "
                    f"{_pct(s['sol-range']['minimum'])} %) against {_pct(s['mean']['average'])} % for the equal-weight "
                    "mean of the same members.")
    return " ".join(text)


def write_report(res: dict, run: dict, seeds, md_path: Path, command: str) -> None:
    protos = list(run["protocols"])
    extra = "; ".join(f"{label(m, len(seeds))}: " + ", ".join(f"{c} {n:,}" for c, n in counts.items())
                      for m, counts in run["extra_cells"].items() if m in MEMBERS)
    lines = [
        "# More training data for the CNN, and stacked ensembles (issue 12 screen)", "",
        f"Command: `{command}` (probabilities cached per fold under `runs/cnn_data/`, `--report` rewrites this page "
        "from them; it reads the cached members of `python scripts/eval_ensemble.py` under `runs/ensemble/`). "
        "Method (the script's docstring has it in full): the ensemble page's default CNN (`cell`, at most 20 "
        "epochs, validation on whole held-out training sols) trained on each fold's training cells plus extra "
        "labelled cells of the Mars set from sols outside the fold's test range, scored on the same test cells "
        f"over sand, bedrock and gravel (extra classes dropped, the rest renormalised); seeds {', '.join(map(str, seeds))}. "
        "`CNN +soil` (+`big_rock`): those classes' 50-px cells as a fourth (and fifth) class; `CNN +quadrants`: the "
        "quadrants of the 100-px sand, bedrock and gravel cells that are not 50-px cells of the set, with their "
        f"100-px cell's label. Extra cells before the test range is removed: {extra}. CNN, CNN x3 seeds (TTA), "
        "SVM(hog) and k-NN+IT(hog) are the cached members of [ensemble_sol_split.md](ensemble_sol_split.md), not "
        "retrained; `A + B` rows average the members' probabilities with equal weights; every row predicts the "
        f"argmax. Trained on {run.get('machine', 'an unrecorded machine')}, 1 torch thread.", "",
        *[f"- `{p}`: {run['protocols'][p]}." for p in protos], "",
        "Columns: pooled per-class accuracy (%) over the test cells of all folds (confusions summed); **average** "
        "is the per-class average, minimum the worst class.", ""]
    lines += table_lines(res["table"], protos, len(seeds))
    if res["stacked"]:
        lines += ["", "**Stacking** (sol-range only): a class-balanced multinomial logistic regression on the members' "
                      f"log-probabilities (clipped at {STACK_EPS:g}), fitted for each fold on the cached test "
                      "predictions and labels of the other four folds and applied to the held-out fold, beside the "
                      "equal-weight mean of the same members:", "",
                  "| combiner | members | sol-range **average** | minimum | sand / bedrock / gravel | equal-weight mean: average | minimum |",
                  "|---|---|---|---|---|---|---|"]
        for key, r in res["stacked"].items():
            head, ms = key.split(": ")
            s, mean = r["sol-range"], r["mean"]
            lines.append(f"| {head} | {label(ms, len(seeds))} | **{_pct(s['average'])}** | {_pct(s['minimum'])} | "
                         + " / ".join(_pct(s["per_class"][c]) for c in CLASSES)
                         + f" | {_pct(mean['average'])} | {_pct(mean['minimum'])} |")
    lines += ["", "## Conclusion", "", conclusion(res, len(seeds))]
    if "replication" in res:
        lines += ["", f"## Replication: seeds {', '.join(map(str, REPLICATE_SEEDS))}", "",
                  "The best row above is the best of about 40, so optimistic. Its replication: the plain CNN "
                  "(`python scripts/screen_cnn_data.py --replicate`: the fold's training cells only, the ensemble "
                  "page's recipe trained again here) and CNN +soil, each trained at three seeds the screen did not "
                  f"use ({', '.join(map(str, REPLICATE_SEEDS))}), scored alone, with the HOG members, and pooled with "
                  "the first three seeds (x6). `x3 seeds` without a range: seeds 0, 1, 2 (the plain CNN's from the "
                  "ensemble page's cache). The confirmatory rows, fixed before these seeds were trained: CNN +soil "
                  "x3 seeds (3-5) + SVM(hog) and CNN +soil x6 seeds + SVM(hog).", ""]
        lines += table_lines(res["replication"], protos, len(seeds))
        lines += ["", replication_conclusion(res["replication"])]
    md_path.write_text("\n".join(lines) + "\n")


def table_lines(table: dict, protos, n_seeds: int) -> list[str]:
    """A Markdown table of ``{row key: {protocol: summary}}``."""
    head = "| method | " + " | ".join(f"{p} **average** | {p} minimum | {p} sand / bedrock / gravel" for p in protos) + " |"
    lines = [head, "|---|" + "---|" * (3 * len(protos))]
    for key, r in table.items():
        cols = []
        for p in protos:
            s = r[p]
            cols += [f"**{_pct(s['average'])}**", _pct(s["minimum"]), " / ".join(_pct(s["per_class"][c]) for c in CLASSES)]
        lines.append(f"| {label(key, n_seeds)} | " + " | ".join(cols) + " |")
    return lines


#: The replication's confirmatory rows (fixed before its seeds were trained).
CONFIRMATORY = ("cnn_soil_rep + svm_hog", "cnn_soil_x6 + svm_hog")


def replication_conclusion(table: dict) -> str:
    """Whether the confirmatory rows reach the target on the sol-range CV, and
    how the fourth class compares with the plain CNN seed set for seed set."""
    out = []
    for key in CONFIRMATORY:
        s = table[key].get("sol-range")
        if s is None:
            continue
        hit = s["average"] >= TARGET_AVERAGE and s["minimum"] >= TARGET_MINIMUM
        out.append(f"{label(key)}: {_pct(s['average'])} % (minimum {_pct(s['minimum'])} %), the target "
                   f"{'reached' if hit else 'not reached'}.")
    pairs = [("cnn_seeds", "cnn_soil_seeds"), ("cnn_plain_rep", "cnn_soil_rep"), ("cnn_plain_x6", "cnn_soil_x6")]
    for proto in ("sol-range", "sol"):
        gains = [table[soil][proto]["average"] - table[plain][proto]["average"]
                 for plain, soil in pairs if proto in table[plain]]
        if gains:
            out.append(f"The fourth class against the plain CNN on the {proto} {'CV' if proto == 'sol-range' else 'split'}"
                       f" (seeds 0-2, 3-5, all six): " + " / ".join(f"{100 * g:+.1f}" for g in gains) + " points.")
    return " ".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default=str(ROOT.parent / "shared/data/mars/cells"),
                    help="the 50-px cell folder; its 100-px twin is the same path with '100' appended")
    ap.add_argument("--protocols", default="sol-range,sol", help="comma-separated: sol-range, sol")
    ap.add_argument("--members", default=None, help=f"comma-separated: {', '.join(MEMBERS)} (default: all)")
    ap.add_argument("--seeds", default=None, help="seeds to train (default, and what the page needs: "
                    f"{', '.join(map(str, SEEDS))}; with --replicate {', '.join(map(str, REPLICATE_SEEDS))})")
    ap.add_argument("--replicate", action="store_true",
                    help=f"train {' and '.join(REPLICATE_MEMBERS)} at the seeds {', '.join(map(str, REPLICATE_SEEDS))} "
                         "(the page's replication section)")
    ap.add_argument("--ensemble-cache", default=str(ROOT / "runs/ensemble"),
                    help="the cache of scripts/eval_ensemble.py (read only)")
    ap.add_argument("--cache", default=str(ROOT / "runs/cnn_data"))
    ap.add_argument("--out", default=str(ROOT / "docs/results"), help="folder of the page and its JSON")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--folds", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="cnn_soil, 2 epochs, seed 0, the first fold; under CACHE/quick")
    ap.add_argument("--report", action="store_true", help="only the page from the cache")
    args = ap.parse_args(argv)
    protocols = [p for p in args.protocols.split(",") if p]
    if args.replicate and (args.members is not None or args.quick):
        ap.error("--replicate trains its own members: give it without --members and --quick")
    members = [m for m in (args.members or ",".join(MEMBERS)).split(",") if m]
    if not protocols or any(p not in PROTOCOLS for p in protocols):
        ap.error(f"--protocols: expected some of {', '.join(PROTOCOLS)}, got {args.protocols!r}")
    if not members or any(m not in MEMBERS for m in members):
        ap.error(f"--members: expected some of {', '.join(MEMBERS)}, got {args.members!r}")
    try:
        seeds = tuple(int(s) for s in (args.seeds or ",".join(map(str, REPLICATE_SEEDS if args.replicate else SEEDS)))
                      .split(",") if s)
    except ValueError:
        ap.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    if args.replicate and not set(seeds) <= set(REPLICATE_SEEDS):
        ap.error(f"--seeds: the replication's seeds are {', '.join(map(str, REPLICATE_SEEDS))}, got {args.seeds!r}")
    cache, out, ens_cache = Path(args.cache), Path(args.out), Path(args.ensemble_cache)
    epochs = None
    if args.quick:
        cache = out = cache / "quick"
        members, seeds, epochs, args.folds = ["cnn_soil"], (0,), 2, 1
    n_folds = {p: args.folds or N_FOLDS[p] for p in protocols}
    try:
        check_ensemble_cache(ens_cache, protocols, n_folds)
        if args.report and not (cache / "run.json").exists():
            raise FileNotFoundError(f"{_rel(cache / 'run.json')} is missing: run scripts/screen_cnn_data.py without --report")
    except FileNotFoundError as e:
        ap.error(str(e))
    cache.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    page_seeds = (0,) if args.quick else SEEDS
    if args.report:
        run = json.loads((cache / "run.json").read_text())
    else:
        t0 = time.perf_counter()
        run = compute(args, cache, ens_cache, protocols, list(REPLICATE_MEMBERS) if args.replicate else members,
                      seeds, epochs)
        old = json.loads((cache / "run.json").read_text()) if (cache / "run.json").exists() else {}
        for key in ("fits", "extra_cells", "protocols", "n_folds"):  # other processes' members, seeds, protocols stay
            run[key] = {**old.get(key, {}), **run[key]}
        (cache / "run.json").write_text(json.dumps(run, indent=1))
        print(f"trained in {time.perf_counter() - t0:.0f} s", flush=True)
    try:
        data = load(cache, ens_cache, {p: run["n_folds"][p] for p in protocols}, members, page_seeds)
    except FileNotFoundError as e:
        print(f"page not written: {e}", file=sys.stderr)
        return 0 if set(seeds) != set(page_seeds) else 1
    res = evaluate(data, members)
    if not args.quick and load_replication(cache, data):
        res["replication"] = {" + ".join(r): {p: pooled(folds, r) for p, folds in data.items()} for r in replication_rows()}
    elif args.replicate:
        print("replication section not written: its other seeds are not all cached yet", file=sys.stderr)
    command = "python scripts/screen_cnn_data.py" + (" --quick" if args.quick else "")
    shown = dict(run, protocols={p: run["protocols"][p] for p in protocols})  # the page's protocols only
    write_report(res, shown, page_seeds, out / "cnn_data_screen.md", command)
    (out / "cnn_data_screen.json").write_text(json.dumps(
        {"command": command, "protocols": {p: run["protocols"][p] for p in protocols}, "extra_cells": run["extra_cells"],
         # fit seconds stay in the cache's run.json: wall time, not comparable between processes
         "fits": {k: {f: v for f, v in fit.items() if f != "fit_s"} for k, fit in run["fits"].items()},
         "machine": run.get("machine"), **res}, indent=1))
    print((out / "cnn_data_screen.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
