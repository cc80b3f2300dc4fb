"""Ensembles of the CNN and the SVMs on the sol splits (issue 12).

Each protocol's training cells train, fold by fold and with nothing from the
test cells: the CNN exactly as ``scripts/cnn_variants.py`` trains its default
variant (``cell``: at most 20 epochs, validation on whole held-out training
sols, seeds 0, 1 and 2: ``cnn`` is seed 0, ``cnn_seeds`` the mean of the
three networks' softmax, a seed ensemble), the SVM (config defaults) on
default HOG and on fused HOG + Textons (fitted on the training cells), and
k-NN + adaptive IT on HOG (config defaults); screened besides them (the
second round): the SVM and k-NN + adaptive IT on GIST, on Textons and on
fused HOG + GIST + Textons, gradient-boosted trees and logistic regression
(scikit-learn) on that fused block, and the CNN variant ``baseline``
(``cnn_dataset``: standardised over the training cells as a whole) with the
same three seeds; in a third round, the CNN trained by six other recipes of
``scripts/cnn_variants.py`` (dropout 0.5, weight averaging, weight decay
0.05, mixup, scale augmentation, noise + blur + scale augmentation; seed 0
each), whose mean with ``cnn`` is ``cnn_recipes``, a recipe ensemble of
seven networks. The probabilities (``predict_proba``, as ``asas eval``'s
``method_probas`` gives them) of every test cell are cached, so the report
needs no retraining. Ensembles are equal-weight averages of the members'
probabilities, or majority votes (no weight is tuned), scored like every
other page: pooled per-class average accuracy and minimum class, confusions
summed over folds. The page adds how much the members' errors overlap and an
oracle: the best weights chosen on the test cells, an upper bound on any
tuned weighting (not a result).

Protocols: ``sol-range`` (the 5 folds of ``asas eval --folds 5 --group-by
sol-range``) and ``sol`` (``asas eval --split sol``: train on the sols before
the cut ``selection.sol_split`` chooses, test on the rest).

Usage:
    python scripts/eval_ensemble.py                # train what is not cached, measure speed, write the page
    python scripts/eval_ensemble.py --report       # the page from the cache only
    python scripts/eval_ensemble.py --quick        # 2 CNN epochs, one fold each, to runs/ensemble/quick

Writes ``runs/ensemble/<protocol>/fold<i>/<method>.npz`` (test probabilities
and the method's own predictions; ``runs/`` is git-ignored, the page's JSON
keeps every confusion), ``runs/ensemble/speed.json`` and
``docs/results/ensemble_sol_split.md`` and ``.json`` (``--quick``: all under
``runs/ensemble/quick``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import cnn_variants  # noqa: E402
from asas_torch.classify.evaluate import EvalSetup, describe_cells, method_probas  # noqa: E402
from asas_torch.classify.metrics import confusion_matrix, summarize  # noqa: E402
from asas_torch.classify.selection import sol_range_folds, sol_split  # noqa: E402
from asas_torch.classify.thresholding import THESIS_JPL_THRESHOLD  # noqa: E402
from asas_torch.config import ClassifierConfig  # noqa: E402
from asas_torch.data.cells import LabelledCells  # noqa: E402
from asas_torch.data.dataset import CellFolder  # noqa: E402
from asas_torch.machine import cpu_name  # noqa: E402

CLASSES = cnn_variants.CLASSES
PROTOCOLS = ("sol-range", "sol")
#: Folds of each protocol (:func:`folds`).
N_FOLDS = {"sol-range": 5, "sol": 1}
DESCRIPTORS = {"hog": {"name": "hog"}, "hog_textons": {"name": "fused", "parts": ["hog", "textons"]},
               "gist": {"name": "gist"}, "textons": {"name": "textons"},
               "hog_gist_textons": {"name": "fused", "parts": ["hog", "gist", "textons"]}}
#: The harness's methods run on each descriptor (``method_probas``); the
#: members are ``svm_<descriptor>`` and ``knn_it_<descriptor>``.
DESCRIPTOR_METHODS = {"hog": ("svm", "knn_it_adaptive"), "hog_textons": ("svm",), "gist": ("svm", "knn_it_adaptive"),
                      "textons": ("svm", "knn_it_adaptive"), "hog_gist_textons": ("svm", "knn_it_adaptive")}
#: scikit-learn classifiers screened as members on the fused HOG + GIST +
#: Textons block (class-balanced sample weights; not methods of the
#: package): member -> its descriptor.
SKLEARN_MEMBERS = {"hgb_hog_gist_textons": "hog_gist_textons", "logreg_hog_gist_textons": "hog_gist_textons"}
#: CNN variants of ``scripts/cnn_variants.py`` trained per fold, each with
#: the seeds ``CNN_SEEDS``: ``cnn`` is the default (``cell``), ``cnn_dataset``
#: the training cells' standardisation as a whole (``baseline``).
CNN_MEMBERS = {"cnn": "cell", "cnn_dataset": "baseline"}
#: Seeds of the CNN; ``cnn_seeds`` (``_tta``) is the mean of their softmax.
CNN_SEEDS = (0, 1, 2)
#: The third round: the default CNN trained by other recipes of
#: ``scripts/cnn_variants.py`` (seed 0 each); ``cnn_recipes`` (``_tta``) is the
#: mean softmax of ``cnn`` and these, a recipe ensemble.
RECIPE_MEMBERS = {"cnn_drop0.5": "cell+drop0.5", "cnn_ema": "cell+ema", "cnn_wd0.05": "cell+wd0.05",
                  "cnn_mixup0.2": "cell+mixup0.2", "cnn_scale": "cell+scale", "cnn_all": "cell+all"}
LABELS = {"cnn": "CNN", "cnn_tta": "CNN TTA", "cnn_seeds": "CNN x3 seeds", "cnn_seeds_tta": "CNN x3 seeds TTA", "svm_hog": "SVM(hog)", "svm_hog_textons": "SVM(hog+textons)",
          "knn_it_hog": "k-NN+IT(hog)", "svm_gist": "SVM(gist)", "svm_textons": "SVM(textons)",
          "svm_hog_gist_textons": "SVM(hog+gist+textons)", "knn_it_gist": "k-NN+IT(gist)",
          "knn_it_textons": "k-NN+IT(textons)", "knn_it_hog_gist_textons": "k-NN+IT(hog+gist+textons)",
          "hgb_hog_gist_textons": "boosted trees(hog+gist+textons)",
          "logreg_hog_gist_textons": "logistic regression(hog+gist+textons)",
          "cnn_dataset": "CNN-dataset", "cnn_dataset_tta": "CNN-dataset TTA", "cnn_dataset_seeds": "CNN-dataset x3 seeds",
          "cnn_dataset_seeds_tta": "CNN-dataset x3 seeds TTA",
          "cnn_recipes": "CNN x7 recipes", "cnn_recipes_tta": "CNN x7 recipes TTA", "cnn_seed1": "CNN seed 1",
          **{m: f"CNN {v}" for m, v in RECIPE_MEMBERS.items()}}
#: Single methods, the equal-weight averages of probabilities ("mean") and
#: majority votes of the members' argmax (ties to the larger mean
#: probability; "vote": free of the members' probability scales).
ROWS = [("mean", m) for m in [
    ("cnn",), ("cnn_tta",), ("cnn_seeds",), ("cnn_seeds_tta",), ("svm_hog",), ("svm_hog_textons",), ("knn_it_hog",),
    ("svm_hog", "svm_hog_textons"), ("cnn", "svm_hog"), ("cnn", "svm_hog_textons"),
    ("cnn", "svm_hog", "svm_hog_textons"), ("cnn_tta", "svm_hog"), ("cnn_tta", "svm_hog_textons"),
    ("cnn_tta", "svm_hog", "svm_hog_textons"), ("cnn", "svm_hog", "svm_hog_textons", "knn_it_hog"),
    ("cnn_seeds", "svm_hog"), ("cnn_seeds_tta", "svm_hog"), ("cnn_seeds", "knn_it_hog"),
    ("cnn_seeds_tta", "knn_it_hog"), ("cnn_seeds_tta", "svm_hog", "knn_it_hog"),
    # screened members (the second round): other descriptors, fusion, scikit-learn classifiers, a CNN variant
    ("svm_gist",), ("svm_textons",), ("svm_hog_gist_textons",), ("knn_it_gist",), ("knn_it_textons",),
    ("knn_it_hog_gist_textons",), ("hgb_hog_gist_textons",), ("logreg_hog_gist_textons",), ("cnn_dataset",),
    ("cnn_dataset_tta",), ("cnn_dataset_seeds",), ("cnn_dataset_seeds_tta",),
    ("svm_hog", "svm_gist", "svm_textons"), ("svm_hog_gist_textons", "knn_it_hog"),
    ("cnn_seeds", "svm_hog_gist_textons"), ("cnn_seeds_tta", "svm_hog_gist_textons"),
    ("cnn_seeds_tta", "svm_hog_gist_textons", "knn_it_hog"), ("cnn_seeds_tta", "svm_gist"),
    ("cnn_seeds_tta", "svm_textons", "knn_it_hog"), ("cnn_seeds_tta", "logreg_hog_gist_textons"),
    ("cnn_seeds_tta", "hgb_hog_gist_textons", "knn_it_hog"), ("cnn_seeds_tta", "cnn_dataset_seeds_tta"),
    ("cnn_seeds_tta", "cnn_dataset_seeds_tta", "knn_it_hog"),
    ("cnn_seeds_tta", "cnn_dataset_seeds_tta", "svm_hog_gist_textons", "knn_it_hog"),
    # the third round: a recipe ensemble of the CNN
    ("cnn_recipes",), ("cnn_recipes_tta",), ("cnn_recipes", "svm_hog"), ("cnn_recipes_tta", "svm_hog"),
    ("cnn_recipes_tta", "cnn_seeds_tta", "svm_hog")]] + [
    ("vote", ("cnn", "svm_hog", "svm_hog_textons")), ("vote", ("cnn_tta", "svm_hog", "svm_hog_textons")),
    ("vote", ("cnn", "svm_hog", "svm_hog_textons", "knn_it_hog"))]


def row_name(rule: str, members) -> str:
    names = [LABELS[m] for m in members]
    return " + ".join(names) if rule == "mean" else "vote of " + ", ".join(names)


def combine(rule: str, probas) -> np.ndarray:
    """Predicted labels of the members' ``(N, C)`` probabilities."""
    mean = np.mean(probas, axis=0)
    if rule == "mean":
        return mean.argmax(1)
    votes = sum(np.eye(mean.shape[1])[p.argmax(1)] for p in probas)
    return (votes + 1e-3 * mean).argmax(1)


def folds(cells: LabelledCells, protocol: str):
    """``[(train_index, test_index)]`` and a description of the protocol."""
    if protocol == "sol":
        tr, te, cut = sol_split(cells.sols, cells.labels)
        return [(tr, te)], f"train sols < {cut} ({len(tr)} cells), test sols >= {cut} ({len(te)} cells)"
    pairs, ranges = sol_range_folds(cells.sols, N_FOLDS["sol-range"])
    return pairs, "test sol ranges " + ", ".join(f"{a}-{b}" for a, b in ranges)


def _setup(methods) -> EvalSetup:
    cfg = ClassifierConfig()
    rules = [(r.source, r.target, THESIS_JPL_THRESHOLD if r.threshold is None else r.threshold) for r in cfg.it_rules]
    return EvalSetup(descriptor_factory=None, classes=CLASSES, k=cfg.k, it_rules=rules, svm_kernel=cfg.svm_kernel,
                     svm_C=cfg.svm_C, adaptive_rule=cfg.adaptive_rule, knn_class_weight=cfg.knn_class_weight,
                     methods=methods)


def _descriptors(name: str, train: LabelledCells, test: LabelledCells):
    from asas_torch.descriptors.registry import build_descriptor

    desc = build_descriptor(DESCRIPTORS[name])
    desc = desc.fit(train.cells) or desc
    return desc, describe_cells(desc, train.cells), describe_cells(desc, test.cells)


def member_file(member: str, tta: bool = False, seed: int = 0) -> str:
    """The cached file stem of a member: ``<member>[_tta][_seed<s>]``."""
    return member + ("_tta" if tta else "") + ("" if seed == 0 else f"_seed{seed}")


def _save(path: Path, pred, proba, **extra) -> None:
    np.savez(path, pred=np.asarray(pred), proba=np.asarray(proba, dtype=np.float32), **extra)


def run_fold(train: LabelledCells, test: LabelledCells, out: Path, epochs: int | None) -> bool:
    """Every method of one fold not yet in ``out``; whether any was computed."""
    out.mkdir(parents=True, exist_ok=True)
    computed = False
    np.save(out / "labels.npy", np.asarray(test.labels))
    n = len(CLASSES)
    # A part is done when all its files are there (delete one to recompute it).
    for name, methods in DESCRIPTOR_METHODS.items():
        files = [f"svm_{name}"] + [f"knn_it_{name}"] * ("knn_it_adaptive" in methods)
        sk = [m for m, d in SKLEARN_MEMBERS.items() if d == name]
        if all((out / f"{f}.npz").exists() for f in files + sk):
            continue
        t0, computed = time.perf_counter(), True
        _, d_tr, d_te = _descriptors(name, train, test)
        res = method_probas(_setup(methods), train, d_tr, test, d_te, n, seed=0)
        if "knn_it_adaptive" in res:
            _save(out / f"knn_it_{name}.npz", *res["knn_it_adaptive"])
        _save(out / f"svm_{name}.npz", *res["svm"])
        for m in sk:
            _save(out / f"{m}.npz", *_sklearn_member(m, d_tr, train.labels, d_te))
        print(f"  {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    trainings = [(m, v, s) for m, v in CNN_MEMBERS.items() for s in CNN_SEEDS]
    trainings += [(m, v, 0) for m, v in RECIPE_MEMBERS.items()]
    for member, variant, seed in trainings:
        if (out / f"{member_file(member, True, seed)}.npz").exists():
            continue
        computed = True
        params = dict(cnn_variants.VARIANTS[variant], **({"epochs": epochs} if epochs else {}))
        clf, fit_s = cnn_variants._fit(train, params, seed=seed)
        info = {"fit_s": fit_s, "best_epoch": clf.best_epoch_, "epochs_run": clf.epochs_run_}
        for tta in (False, True):
            clf.tta = tta
            proba = clf.predict_proba(test.cells).detach()
            _save(out / f"{member_file(member, tta, seed)}.npz", proba.argmax(1), proba, info=json.dumps(info))
        print(f"  {member} seed {seed}: fit {fit_s:.0f} s, best epoch {clf.best_epoch_} of {clf.epochs_run_}",
              flush=True)
    # The seed ensembles and the recipe ensemble: members of their own.
    ensembles = {f"{m}_seeds": [(m, s) for s in CNN_SEEDS] for m in CNN_MEMBERS}
    ensembles["cnn_recipes"] = [("cnn", 0)] + [(m, 0) for m in RECIPE_MEMBERS]
    for name, parts in ensembles.items():
        for tta in (False, True):
            mean = np.mean([np.load(out / f"{member_file(m, tta, s)}.npz")["proba"] for m, s in parts], axis=0)
            _save(out / f"{member_file(name, tta)}.npz", mean.argmax(1), mean)
    return computed


def _sklearn_member(name: str, d_tr, y_tr, d_te):
    """(predictions, probabilities) of a scikit-learn member, fitted with
    class-balanced sample weights: gradient-boosted trees (300 rounds,
    learning rate 0.05) or L2 logistic regression (C = 0.1)."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.utils.class_weight import compute_sample_weight

    model = (HistGradientBoostingClassifier(max_iter=300, learning_rate=0.05, random_state=0)
             if name.startswith("hgb_") else LogisticRegression(C=0.1, max_iter=2000))
    x_tr, x_te, y = np.asarray(d_tr), np.asarray(d_te), np.asarray(y_tr)
    proba = model.fit(x_tr, y, sample_weight=compute_sample_weight("balanced", y)).predict_proba(x_te)
    return proba.argmax(1), proba


def score(fold_dirs) -> dict:
    """``{row name: summary}`` from the cached folds (rows with a member
    missing in some fold are left out); a single method is scored by the
    argmax of its probabilities, like the ensembles, and its own ``predict``
    as ``<method> (own predict)`` (the SVM's one-vs-one vote: the number of
    ``asas eval``; the k-NN's vote, not its distance-weighted shares)."""
    out = {}
    for rule, row in ROWS:
        conf = np.zeros((len(CLASSES),) * 2, dtype=np.int64)
        own = conf.copy()
        for d in fold_dirs:
            files = [d / f"{m}.npz" for m in row]
            if not all(f.exists() for f in files + [d / "labels.npy"]):
                break
            y = np.load(d / "labels.npy")
            data = [np.load(f) for f in files]
            conf += confusion_matrix(y, combine(rule, [z["proba"] for z in data]), len(CLASSES))
            own += confusion_matrix(y, data[0]["pred"], len(CLASSES))
        else:
            out[row_name(rule, row)] = summarize(conf, CLASSES)
            if len(row) == 1 and not row[0].startswith("cnn"):
                out[f"{LABELS[row[0]]} (own predict)"] = summarize(own, CLASSES)
    return out


#: Member sets of the oracle: the best weighted average with the weights
#: chosen on the test cells themselves (an upper bound, not a method).
ORACLE = [("cnn", "svm_hog"), ("cnn_tta", "svm_hog"), ("cnn_tta", "svm_hog_textons"),
          ("cnn_tta", "svm_hog", "svm_hog_textons"), ("cnn_tta", "svm_hog", "svm_hog_textons", "knn_it_hog"),
          ("cnn_seeds_tta", "svm_hog", "svm_hog_textons", "knn_it_hog"),
          ("cnn_seeds_tta", "cnn_dataset_seeds_tta", "svm_hog_gist_textons", "knn_it_hog"),
          ("cnn_recipes_tta", "cnn_seeds_tta", "svm_hog", "knn_it_hog")]


def weighted_score(probas, y, weights) -> dict:
    """The summary (``summarize``) of the argmax of ``sum_i w_i p_i``."""
    pred = np.tensordot(np.asarray(weights, dtype=float), np.stack(probas), 1).argmax(1)
    return summarize(confusion_matrix(np.asarray(y), pred, len(CLASSES)), CLASSES)


def best_weights(probas, y, steps: int = 10) -> dict:
    """The weights (multiples of 1/``steps``, summing to 1; the first best in
    ``itertools.product`` order) whose weighted average of the probabilities
    ``probas`` scores the best per-class average on the cells ``y``
    themselves: how far any tuned weighting could go. Its summary with
    ``weights``."""
    best = None
    for w in itertools.product(range(steps + 1), repeat=len(probas)):
        if sum(w) != steps:
            continue
        m = weighted_score(probas, y, [x / steps for x in w])
        if best is None or m["average"] > best["average"]:
            best = dict(m, weights=[x / steps for x in w])
    return best


def oracle(fold_dirs, members, steps: int = 10) -> dict | None:
    """:func:`best_weights` of ``members`` over the cached folds' test cells."""
    if not all((d / f"{m}.npz").exists() for d in fold_dirs for m in members):
        return None
    y = np.concatenate([np.load(d / "labels.npy") for d in fold_dirs])
    p = [np.concatenate([np.load(d / f"{m}.npz")["proba"] for d in fold_dirs]) for m in members]
    return best_weights(p, y, steps)


PAIRS = [("cnn", "svm_hog"), ("cnn", "svm_hog_textons"), ("svm_hog", "svm_hog_textons"), ("cnn", "knn_it_hog"),
         ("cnn", "cnn_seed1"), ("cnn", "cnn_drop0.5"), ("cnn", "cnn_all")]


def overlap(pa, pb, y) -> dict:
    """How decorrelated two members' errors are (argmax of probabilities
    ``pa`` and ``pb`` against ``y``): the share each gets wrong, both get
    wrong, and the correlation (phi) of the two error indicators (None where
    a member is never or always wrong)."""
    ea, eb = np.asarray(pa).argmax(1) != y, np.asarray(pb).argmax(1) != y
    phi = float(np.corrcoef(ea, eb)[0, 1]) if ea.std() > 0 and eb.std() > 0 else None
    return {"a_wrong": float(ea.mean()), "b_wrong": float(eb.mean()), "both_wrong": float((ea & eb).mean()), "phi": phi}


def error_overlap(fold_dirs, a: str, b: str) -> dict | None:
    """:func:`overlap` of members ``a`` and ``b`` over all cached test cells."""
    if not all((d / f"{m}.npz").exists() for d in fold_dirs for m in (a, b)):
        return None
    y = np.concatenate([np.load(d / "labels.npy") for d in fold_dirs])
    pa, pb = (np.concatenate([np.load(d / f"{m}.npz")["proba"] for d in fold_dirs]) for m in (a, b))
    return overlap(pa, pb, y)


#: The ensemble broken down by test sol, and the members whose errors are
#: counted together there.
BY_SOL = ("cnn_seeds", "svm_hog")
BY_SOL_ALL_WRONG = ("cnn_seeds_tta", "svm_hog", "knn_it_hog")


def by_sol(fold_dirs, test_sols) -> list[dict] | None:
    """Per test sol (``test_sols``: each fold's test cells' sols): its cells
    by class, the :data:`BY_SOL` ensemble's per-class accuracy on them, the
    share of its cells every member of :data:`BY_SOL_ALL_WRONG` gets wrong,
    and the pooled score of the protocol without that sol: which sols hold
    the errors."""
    members = set(BY_SOL) | set(BY_SOL_ALL_WRONG)
    if not all((d / f"{m}.npz").exists() for d in fold_dirs for m in members):
        return None
    y = np.concatenate([np.load(d / "labels.npy") for d in fold_dirs])
    sols = np.concatenate([np.asarray(s) for s in test_sols])
    if len(sols) != len(y):
        return None

    proba = {m: np.concatenate([np.load(d / f"{m}.npz")["proba"] for d in fold_dirs]) for m in members}
    pred = np.mean([proba[m] for m in BY_SOL], axis=0).argmax(1)
    all_wrong = np.logical_and.reduce([proba[m].argmax(1) != y for m in BY_SOL_ALL_WRONG])
    rows = []
    for sol in np.unique(sols):
        here = sols == sol
        rest = summarize(confusion_matrix(y[~here], pred[~here], len(CLASSES)), CLASSES)
        counts = np.bincount(y[here], minlength=len(CLASSES))
        correct = [float((pred[here & (y == c)] == c).mean()) if counts[c] else None for c in range(len(CLASSES))]
        rows.append({"sol": int(sol), "counts": counts.tolist(), "per_class": correct,
                     "all_wrong": float(all_wrong[here].mean()), "n_all_wrong": int(all_wrong[here].sum()),
                     "without_average": rest["average"], "without_minimum": rest["minimum"]})
    return rows


def speed(cells: LabelledCells, n_cells: int = 512, repeats: int = 5) -> dict:
    """Prediction cells/s of each part on ``n_cells`` test cells of the sol
    split (one process; the parts alternate inside each repetition, the
    median counts): descriptors, and the SVMs and k-NN fitted on the sol
    split's training cells beforehand; the CNN untrained (its cost does not
    depend on the weights)."""
    from asas_torch.classify.cnn_network import ARCHITECTURES
    from asas_torch.classify.knn import KNNClassifier
    from asas_torch.classify.svm import SVMClassifier

    cfg = ClassifierConfig()
    tr, te = folds(cells, "sol")[0][0]
    train, test = cells.subset(torch.as_tensor(tr)), cells.subset(torch.as_tensor(te[:n_cells]))
    parts = {}
    for name in DESCRIPTORS:
        desc, d_tr, d_te = _descriptors(name, train, test)
        svm = SVMClassifier(cfg.svm_kernel, cfg.svm_C).fit(d_tr, train.labels, len(CLASSES))
        parts[f"descriptor {name}"] = lambda desc=desc: describe_cells(desc, test.cells)
        parts[f"SVM on {name}"] = lambda svm=svm, d=d_te: svm.predict_proba(d)
        if name == "hog":
            knn = KNNClassifier(cfg.k, proba_weights="distance", class_weight=cfg.knn_class_weight).fit(d_tr, train.labels, len(CLASSES))
            parts["k-NN on hog"] = lambda knn=knn, d=d_te: (knn.predict(d), knn.predict_proba(d))
    for tta in (False, True):
        clf = cnn_variants.CNNClassifier(input_norm="cell", tta=tta)
        clf.model_ = ARCHITECTURES["resnet"](len(CLASSES), input_norm="cell").eval()
        clf._set_classes(len(CLASSES), CLASSES)
        parts["CNN TTA" if tta else "CNN"] = lambda clf=clf: clf.predict_proba(test.cells)
    times = {k: [] for k in parts}
    for _ in range(repeats):
        for k, f in parts.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    rates = {k: n_cells / float(np.median(t)) for k, t in times.items()}
    print(rates, flush=True)
    return {"n_cells": n_cells, "repeats": repeats, "threads": torch.get_num_threads(), "cells_per_s": rates}


#: Parts each member needs, and how many times (the fused descriptor
#: computes its own HOG; the seed ensemble runs three networks).
NEEDS = {"cnn": {"CNN": 1}, "cnn_tta": {"CNN TTA": 1}, "cnn_seeds": {"CNN": len(CNN_SEEDS)},
         "cnn_seeds_tta": {"CNN TTA": len(CNN_SEEDS)}, "svm_hog": {"descriptor hog": 1, "SVM on hog": 1},
         "svm_hog_textons": {"descriptor hog_textons": 1, "SVM on hog_textons": 1},
         "knn_it_hog": {"descriptor hog": 1, "k-NN on hog": 1},
         "cnn_dataset": {"CNN-dataset": 1}, "cnn_dataset_tta": {"CNN-dataset TTA": 1},
         "cnn_dataset_seeds": {"CNN-dataset": len(CNN_SEEDS)}, "cnn_dataset_seeds_tta": {"CNN-dataset TTA": len(CNN_SEEDS)},
         "cnn_recipes": {"CNN": 1 + len(RECIPE_MEMBERS)}, "cnn_recipes_tta": {"CNN TTA": 1 + len(RECIPE_MEMBERS)},
         **{f"svm_{d}": {f"descriptor {d}": 1, f"SVM on {d}": 1} for d in ("gist", "textons", "hog_gist_textons")}}


#: Parts timed as another: the CNN variants differ only in the input's
#: standardisation, so they cost what the default network costs (but two
#: variants in one row are two networks, not one shared part).
TIMED_AS = {"CNN-dataset": "CNN", "CNN-dataset TTA": "CNN TTA"}


def _rate(members, rates: dict) -> float | None:
    """cells/s of a row: one over the summed seconds per cell of its parts
    (a descriptor two members share counted once)."""
    if any(m not in NEEDS for m in members):  # no speed measured for it
        return None
    parts: dict = {}
    for m in members:
        for part, times in NEEDS[m].items():
            parts[part] = max(parts.get(part, 0), times)
    keys = {k: TIMED_AS.get(k, k) for k in parts}
    if not rates or any(k not in rates for k in keys.values()):
        return None
    return 1.0 / sum(times / rates[keys[k]] for k, times in parts.items())


def rel_path(path: Path) -> str:
    """``path`` relative to the project when it lies inside it (for messages)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def check_cache(cache: Path, protocols, n_folds: dict, members) -> None:
    """For the scripts that read this cache (the screens): raise
    FileNotFoundError naming the first missing file of ``members`` (and of
    the labels) in ``cache``, ``n_folds[protocol]`` folds per protocol."""
    for proto in protocols:
        for i in range(n_folds[proto]):
            for f in ["labels.npy"] + [f"{m}.npz" for m in members]:
                path = Path(cache) / proto / f"fold{i}" / f
                if not path.exists():
                    raise FileNotFoundError(
                        f"{rel_path(path)} is missing: this screen reads the cached members of "
                        "scripts/eval_ensemble.py; run `python scripts/eval_ensemble.py` first (or point "
                        "--ensemble-cache at its cache)")


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _best(r: dict, ensembles: bool) -> str:
    """The name of the best-average row among ensembles or single methods."""
    names = [n for n in r if ("+ " in n or n.startswith("vote")) == ensembles]
    return max(names, key=lambda n: r[n]["average"])


def conclusion(results: dict, oracles: dict) -> str:
    """Whether the target (sol-range average >= 88 %, minimum >= 80 %) is
    reached; the best ensemble against the best single method per protocol;
    the oracle bound."""
    r = results.get("sol-range", {})
    hit = [n for n, m in r.items() if m["average"] >= 0.88 and m["minimum"] >= 0.80]
    text = [f"**The target (sol-range average >= 88 %, every class >= 80 %) is {'reached' if hit else 'not reached'}**"
            + (f" (by {', '.join(hit)})" if hit else "") + "."]
    for proto, res in results.items():
        if any("+ " in n for n in res):
            e, s1 = _best(res, True), _best(res, False)
            text.append(f"{proto}: the best ensemble, {e}, scores {_pct(res[e]['average'])} % (minimum "
                        f"{_pct(res[e]['minimum'])} %) against {_pct(res[s1]['average'])} % (minimum "
                        f"{_pct(res[s1]['minimum'])} %) for the best single method, {s1}.")
    bound = [o for _, o in oracles.get("sol-range", []) if o is not None]
    if bound and not hit:
        o = max(bound, key=lambda o: o["average"])
        ok = o["average"] >= 0.88 and o["minimum"] >= 0.80
        text.append(f"The weights chosen on the sol-range test cells themselves {'reach' if ok else 'do not reach'} "
                    f"it either: {_pct(o['average'])} % (minimum {_pct(o['minimum'])} %)"
                    + ("." if ok else ", so no tuned weighting of these members can close the gap."))
    return " ".join(text)


def write_report(results: dict, protos: dict, rates: dict, oracles: dict, overlaps: dict, md_path: Path, command: str,
                 machine: str = "", sols: dict | None = None) -> None:
    head = "| method | " + " | ".join(f"{p} average | {p} minimum | {p} sand / bedrock / gravel" for p in results)
    cfg = ClassifierConfig()
    lines = ["# Ensembles of the CNN and the SVMs on the sol splits (issue 12)", "",
             "Target of issue 12: per-class average accuracy >= 88 % with every class >= 80 % on the sol-range "
             "split. Members trained on each fold's training cells only: the CNN as `scripts/cnn_variants.py` "
             "trains its default variant (`input_norm=\"cell\"`, at most 20 epochs, validation on held-out "
             f"training sols, 1 torch thread; `CNN` is seed 0, `CNN x3 seeds` the mean softmax of seeds "
             f"{', '.join(map(str, CNN_SEEDS))}, a seed ensemble at three times the cost), the SVM ({cfg.svm_kernel}, C = {cfg.svm_C:g}, the config "
             "default) on default HOG and on fused HOG + Textons (dictionary and scaling fitted on the training "
             f"cells), k-NN + adaptive IT (k = {cfg.k}, {cfg.knn_class_weight} votes) on HOG; screened as members in a "
             "second round: SVM and k-NN + adaptive IT on GIST, Textons and fused HOG + GIST + Textons, "
             "scikit-learn's gradient-boosted trees (300 rounds, learning rate 0.05) and logistic regression "
             "(C = 0.1) on the fused block with class-balanced weights, and the CNN standardised over the "
             "training cells as a whole (`CNN-dataset`, the `baseline` variant, the same seeds); in a third round, "
             "`CNN x7 recipes`: the mean softmax of `CNN` and six networks trained by other recipes of "
             "`scripts/cnn_variants.py` (seed 0 each: dropout 0.5, weight averaging, weight decay 0.05, mixup, "
             "scale augmentation, noise + blur + scale augmentation). Ensembles `A + B` average the members' `predict_proba` with equal weights (no "
             "weight or temperature tuned on anything; the SVM's softmax of decision values is far less "
             "peaked than the CNN's softmax, so the CNN weighs more where it is sure); `vote of` rows take the "
             "members' majority (ties to the larger mean probability), free of those scales. Every row, single methods included, predicts the argmax of its "
             "(averaged) probabilities; `(own predict)` rows give the method's own `predict` (the SVM's "
             "one-vs-one vote, k-NN's (weighted) vote: the numbers `asas eval` and docs/results/features_sol_split.json "
             "report, which they equal; the CNN rows equal the `cell` rows of docs/results/cnn_variants.md where both "
             "were trained on one kind of CPU: a CPU training is reproducible bit for bit on one machine, not across "
             "CPUs whose matrix kernels round differently). Pooled per-class accuracy (%) over "
             "the test cells of all folds, confusions summed over folds."
             + (f" Members trained on: {machine}." if machine else ""), "",
             *[f"- `{p}`: {d}." for p, d in protos.items()], "",
             f"Command: `{command}` (probabilities cached per fold under `runs/ensemble/`; "
             "`--report` rewrites this page from them).", "",
             head + " | cells/s |", "|---|" + "---|" * (3 * len(results) + 1)]
    rows = [(n, members) for rule, members in ROWS
            for n in (row_name(rule, members), *[f"{LABELS[members[0]]} (own predict)"] * (len(members) == 1))
            if any(n in r for r in results.values())]
    for n, members in rows:
        cols = []
        for r in results.values():
            m = r.get(n)
            cols += ["-"] * 3 if m is None else [f"**{_pct(m['average'])}**", _pct(m["minimum"]),
                                                  " / ".join(_pct(m["per_class"][c]) for c in CLASSES)]
        rate = _rate(members, rates.get("cells_per_s", {}))
        lines.append(f"| {n} | " + " | ".join(cols) + f" | {'-' if rate is None else f'{rate:,.0f}'} |")
    if rates:
        lines += ["", f"cells/s: prediction on {rates['n_cells']} cells of the sol split's test side, one process, "
                      f"{rates['threads']} torch thread(s), median of {rates['repeats']} alternating repetitions "
                      "on 2 shared cores (ratios matter, not the absolute numbers); a row's rate sums its parts' "
                      "seconds per cell (HOG counted once; the fused descriptor computes its own HOG). Parts: "
                      + ", ".join(f"{k} {v:,.0f}" for k, v in rates["cells_per_s"].items()) + "."]
    if oracles:
        lines += ["", "Oracle: the weighted average whose weights (multiples of 0.1) score best on the *test* "
                      "cells themselves. An upper bound on what any tuned weighting of these members could "
                      "give, not a result:", "", "| protocol | weights | average | minimum |", "|---|---|---|---|"]
        lines += [f"| {p} | {' + '.join(f'{w:g} {LABELS[m]}' for m, w in zip(mem, o['weights']))} | "
                  f"{_pct(o['average'])} | {_pct(o['minimum'])} |"
                  for p, od in oracles.items() for mem, o in od if o is not None]
    if overlaps:
        lines += ["", "Error overlap (argmax of each member's probabilities, all test cells; phi: correlation of "
                      "the two members' error indicators, 0 = independent, 1 = the same cells):", "",
                  "| protocol | members | A wrong | B wrong | both wrong | phi |", "|---|---|---|---|---|---|"]
        lines += [f"| {p} | {LABELS[a]} / {LABELS[b]} | {_pct(o['a_wrong'])} | {_pct(o['b_wrong'])} | "
                  f"{_pct(o['both_wrong'])} | {o['phi']:.2f} |"
                  for p, od in overlaps.items() for (a, b), o in od if o is not None]
    for p, rows in (sols or {}).items():
        if not rows:
            continue
        total = sum(r["n_all_wrong"] for r in rows)
        lines += ["", f"By test sol ({p}): each sol's cells (sand / bedrock / gravel), the per-class accuracy of "
                      f"{row_name('mean', BY_SOL)} on them, the share of them that "
                      f"{', '.join(LABELS[m] for m in BY_SOL_ALL_WRONG)} all get wrong (of {total} such cells in "
                      "all), and the pooled score of the protocol without that sol:", "",
                  "| sol | cells | sand / bedrock / gravel correct | all wrong | average without it | "
                  "minimum without it |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['sol']} | {' / '.join(map(str, r['counts']))} | "
                  + " / ".join(_pct(c) for c in r["per_class"])
                  + f" | {_pct(r['all_wrong'])} ({r['n_all_wrong']}) | {_pct(r['without_average'])} | "
                    f"{_pct(r['without_minimum'])} |" for r in rows]
    lines += ["", "## Conclusion", "", conclusion(results, oracles)]
    md_path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default=str(ROOT.parent / "shared/data/mars/cells"))
    ap.add_argument("--protocols", default="sol-range,sol", help="comma-separated: sol-range, sol")
    ap.add_argument("--cache", default=str(ROOT / "runs/ensemble"))
    ap.add_argument("--out", default=str(ROOT / "docs/results"), help="folder of the page and its JSON")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as cnn_variants.py)")
    ap.add_argument("--quick", action="store_true", help="2 CNN epochs, the first fold only; all under CACHE/quick")
    ap.add_argument("--report", action="store_true", help="only the page from the cached folds")
    ap.add_argument("--no-speed", action="store_true", help="keep CACHE/speed.json as it is")
    args = ap.parse_args(argv)
    protocols = [p for p in args.protocols.split(",") if p]
    if any(p not in PROTOCOLS for p in protocols):
        ap.error(f"--protocols: expected some of {', '.join(PROTOCOLS)}, got {args.protocols!r}")
    torch.set_num_threads(args.threads)
    cache, out = Path(args.cache), Path(args.out)
    if args.quick:
        cache = out = cache / "quick"
    cache.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    cells = LabelledCells.from_folder(CellFolder(args.cells, classes=CLASSES))
    results, protos, oracles, overlaps, sols = {}, {}, {}, {}, {}
    trained = False
    for proto in protocols:
        pairs, protos[proto] = folds(cells, proto)
        pairs = pairs[:1] if args.quick else pairs
        dirs = [cache / proto / f"fold{i}" for i in range(len(pairs))]
        for i, ((tr, te), d) in enumerate(zip(pairs, dirs)):
            if not args.report:
                print(f"{proto} fold {i + 1}/{len(pairs)}", flush=True)
                trained |= run_fold(cells.subset(torch.as_tensor(tr)), cells.subset(torch.as_tensor(te)), d,
                         2 if args.quick else None)
        results[proto] = score(dirs)
        fits = [json.loads(str(np.load(d / "cnn.npz")["info"]))["fit_s"] for d in dirs if (d / "cnn.npz").exists()]
        protos[proto] += f"; CNN training {sum(fits):.0f} s over {len(fits)} fold(s)"
        oracles[proto] = [(m, oracle(dirs, m)) for m in ORACLE]
        overlaps[proto] = [((a, b), error_overlap(dirs, a, b)) for a, b in PAIRS]
        sols[proto] = by_sol(dirs, [np.asarray(cells.sols)[te] for _, te in pairs])
    machine_path = cache / "machine.txt"  # where the cached members were trained
    if not args.report and (not machine_path.exists() or trained):
        machine_path.write_text(cpu_name())
    machine = machine_path.read_text().strip() if machine_path.exists() else ""
    speed_path = cache / "speed.json"
    if not (args.report or args.no_speed):
        speed_path.write_text(json.dumps(speed(cells), indent=1))
    rates = json.loads(speed_path.read_text()) if speed_path.exists() else {}
    command = "python scripts/eval_ensemble.py" + (" --quick" if args.quick else "")
    write_report(results, protos, rates, oracles, overlaps, out / "ensemble_sol_split.md", command, machine, sols)
    (out / "ensemble_sol_split.json").write_text(json.dumps(
        {"protocols": protos, "machine": machine, "results": results, "speed": rates,
         "error_overlap": {p: [{"members": list(m), **(o or {})} for m, o in od] for p, od in overlaps.items()},
         "oracle": {p: [{"members": list(m), **(o or {})} for m, o in od] for p, od in oracles.items()},
         "by_sol": {"members": list(BY_SOL), "all_wrong_members": list(BY_SOL_ALL_WRONG), **sols}}, indent=1))
    print((out / "ensemble_sol_split.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
