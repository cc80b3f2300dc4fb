"""The evaluation harness: train/test or grouped cross-validation of NN, k-NN,
k-NN + IT (fixed and adaptive) and SVM on labelled cells, written as
``metrics.json``, ``table.md`` (the shape of thesis tables 14-17), confusion
PNGs and TensorBoard logs.

Per split, in this order (so no test information reaches the library):

1. the reference mean intensity is the mean of the *training* cells;
2. with ``intensity_normalization == "image"`` every source image (the
   ``groups``: a manifest's ``scene``) of train and test is scaled so its
   cells' mean equals that reference (one factor per image, never per cell);
3. the descriptor is built and fitted on the training cells (textons learn
   their dictionary here), then describes both sets;
4. each method is fitted on the training descriptors / intensities and
   predicts the test cells.

Confusion matrices are summed over folds (pooled), so a class missing from
one fold's test scenes still gets one accuracy over all its cells.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from .knn import KNNClassifier, loo_neighbors, vote
from .metrics import confusion_matrix, summarize
from .selection import DEFAULT_KS, grouped_folds, select_k
from .svm import SVMClassifier
from .thresholding import IntensityThresholder, relabel_probabilities

__all__ = ["EvalSetup", "evaluate", "cross_validate", "library_loo_predictions", "group_ids", "describe_cells", "write_outputs", "markdown_table", "ALL_METHODS",
           "REQUIRED_METHODS", "CALIBRATED_METHODS", "method_probas", "validation_folds", "calibration_summary"]

#: Methods whose names outside checks read from metrics.json.
REQUIRED_METHODS = ("nn", "knn", "knn_it_fixed", "knn_it_adaptive", "svm")
#: Extra methods: k chosen by grouped CV inside each training fold, SVM +
#: adaptive IT, and the CNN baseline on the raw cells (cnn.py).
ALL_METHODS = REQUIRED_METHODS + ("knn_cv", "svm_it_adaptive", "cnn")


@dataclass
class EvalSetup:
    """What the harness needs besides the cells.

    Attributes:
        descriptor_factory: ``() -> nn.Module`` with ``fit(cells)`` and
            ``forward (B,1,h,w) -> (B,D)``; called once per split.
        classes: class names (the cells' label order).
        k: neighbours of ``knn`` (thesis: 25).
        it_rules: ``(source, target, fixed threshold or None)`` by class name.
        intensity_normalization: ``"image"`` or ``"none"``.
        svm_kernel, svm_C: SVM parameters.
        methods: which methods to run (subset of :data:`ALL_METHODS`).
        chunk_size: descriptor batch size.
        ks: candidate k for ``knn_cv``.
        adaptive_rule: how adaptive IT thresholds are learned (``loo`` or
            ``youden``; see :mod:`asas_torch.classify.thresholding`).
    """

    descriptor_factory: Callable
    classes: Sequence[str]
    k: int = 25
    it_rules: Sequence[tuple] = (("gravel", "bedrock", None),)
    intensity_normalization: str = "none"
    svm_kernel: str = "linear"
    svm_C: float = 3.0
    methods: Sequence[str] = REQUIRED_METHODS
    chunk_size: int = 2048
    ks: Sequence[int] = DEFAULT_KS
    descriptor_name: str = ""
    adaptive_rule: str = "loo"
    #: Training epochs of the ``cnn`` method.
    cnn_epochs: int = 12
    #: Calibrated confidence (:mod:`~asas_torch.classify.calibration`):
    #: ``"none"`` skips it; ``"temperature"`` or ``"isotonic"`` fits that
    #: calibrator per split on a grouped validation part of the training
    #: cells, reports the ECE of the raw and both calibrated confidences
    #: and uses the named one for reliability diagrams and the unknown
    #: threshold.
    calibration: str = "none"
    #: Per-class average accuracy the unknown threshold must reach on the
    #: validation cells (:func:`~asas_torch.classify.calibration.choose_unknown_threshold`).
    unknown_target: float = 0.9
    #: Grouping of the inner validation folds the calibrators learn from:
    #: ``"scene"``, ``"sol-range"``, or ``"auto"`` (sol ranges under the sol
    #: protocols, scenes otherwise).
    calibration_groups: str = "auto"
    #: The descriptor learns nothing and is positively homogeneous in the
    #: image scale (D(a x) = a^p D(x): HOG, GIST). Then it runs once on all
    #: cells and every fold reuses the result (see :func:`evaluate`).
    homogeneous: bool = False
    extra: dict = field(default_factory=dict)


def describe_cells(descriptor, cells: torch.Tensor, chunk_size: int = 2048) -> torch.Tensor:
    """Descriptors of ``cells`` in chunks (bounded memory), no autograd."""
    out = []
    with torch.no_grad():
        for i in range(0, cells.shape[0], chunk_size):
            out.append(descriptor(cells[i : i + chunk_size]).to(torch.float32))
    if not out:
        return torch.zeros(0, 0)
    return torch.cat(out)


def _normalise(cells, reference_mean: float, mode: str):
    from asas_torch.data.cells import normalize_cells_by_group

    if mode == "none":
        return cells
    if mode != "image":
        raise ValueError(f"intensity_normalization: {mode!r} is not one of image, none")
    return normalize_cells_by_group(cells, reference_mean)


def _rule_indices(rules, classes) -> list[tuple[int, int, float | None]]:
    out = []
    for s, t, *th in rules:
        if s in classes and t in classes:
            out.append((list(classes).index(s), list(classes).index(t), th[0] if th else None))
    return out


def group_ids(groups) -> torch.Tensor:
    """Integer ids of group names (``-1`` for None)."""
    names: dict = {}
    return torch.tensor([-1 if g is None else names.setdefault(g, len(names)) for g in groups], dtype=torch.int64)


def library_loo_predictions(descriptors, labels, groups, k: int, n_classes: int) -> torch.Tensor:
    """k-NN predictions of each library cell from the cells of *other*
    groups (scenes): the library's own honest predictions, for the ``loo``
    adaptive IT rule."""
    gid = None if groups is None else group_ids(groups)
    idx = loo_neighbors(descriptors, k, gid)
    labels = torch.as_tensor(labels, dtype=torch.int64)
    return vote(labels[idx], n_classes)[0]


def _run_split(train, test, setup: EvalSetup, seed: int, timings: dict,
               cached=None, probas: dict | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Predictions of every method on one split: ``{method: (y_true, y_pred)}``.

    ``cached`` = (train descriptors, test descriptors, train unit
    intensities, test unit intensities) from cells normalised to mean 1 (see
    :func:`evaluate`); the fold's reference mean then only scales intensities.
    """
    from asas_torch.data.cells import reference_mean_of

    classes = list(setup.classes)
    n_classes = len(classes)
    ref = reference_mean_of(train)
    if cached is not None:
        d_tr, d_te, u_tr, u_te = cached
        scale = ref if setup.intensity_normalization == "image" else 1.0
        train_n = dataclasses.replace(train, intensities=u_tr * scale)
        test_n = dataclasses.replace(test, intensities=u_te * scale)
    else:
        train_n = _normalise(train, ref, setup.intensity_normalization)
        test_n = _normalise(test, ref, setup.intensity_normalization)
        t0 = time.perf_counter()
        desc = setup.descriptor_factory()
        if hasattr(desc, "fit"):
            desc = desc.fit(train_n.cells) or desc
        timings["descriptor_fit_s"] = timings.get("descriptor_fit_s", 0.0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        d_tr = describe_cells(desc, train_n.cells, setup.chunk_size)
        d_te = describe_cells(desc, test_n.cells, setup.chunk_size)
        timings["describe_s"] = timings.get("describe_s", 0.0) + time.perf_counter() - t0
        timings["described"] = timings.get("described", 0) + len(train_n) + len(test_n)

    y_tr, y_te = train_n.labels, test_n.labels
    i_tr, i_te = train_n.intensities, test_n.intensities
    rules = _rule_indices(setup.it_rules, classes)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def record(name: str, pred, seconds: float):
        out[name] = (y_te.numpy(), np.asarray(torch.as_tensor(pred)))
        timings.setdefault("predict_s", {}).setdefault(name, 0.0)
        timings["predict_s"][name] += seconds

    methods = set(setup.methods)
    knn_needed = methods & {"knn", "knn_it_fixed", "knn_it_adaptive"}
    if "nn" in methods:
        t0 = time.perf_counter()
        pred = KNNClassifier(1).fit(d_tr, y_tr, n_classes).predict(d_te)
        record("nn", pred, time.perf_counter() - t0)
    if knn_needed:
        t0 = time.perf_counter()
        knn_pred = KNNClassifier(setup.k).fit(d_tr, y_tr, n_classes).predict(d_te)
        t_knn = time.perf_counter() - t0
        if "knn" in methods:
            record("knn", knn_pred, t_knn)
        for mode in ("fixed", "adaptive"):
            name = f"knn_it_{mode}"
            if name in methods:
                loo = None
                if mode == "adaptive" and setup.adaptive_rule == "loo":
                    loo = library_loo_predictions(d_tr, y_tr, train_n.groups, setup.k, n_classes)
                # Learning the thresholds is library-time work, not per-query cost.
                it = IntensityThresholder(rules, mode, setup.adaptive_rule).fit(i_tr, y_tr, loo)
                t0 = time.perf_counter()
                pred = it.transform(knn_pred, i_te)
                record(name, pred, t_knn + time.perf_counter() - t0)
                timings.setdefault("thresholds", {}).setdefault(name, []).append(it.thresholds_)
    if "knn_cv" in methods:
        inner = min(5, len(set(train_n.groups)))
        best_k, _ = select_k(d_tr, y_tr, train_n.groups, setup.ks, inner, n_classes, seed)
        t0 = time.perf_counter()
        pred = KNNClassifier(best_k).fit(d_tr, y_tr, n_classes).predict(d_te)
        record("knn_cv", pred, time.perf_counter() - t0)
        timings.setdefault("chosen_k", []).append(best_k)
    if methods & {"svm", "svm_it_adaptive"}:
        svm = SVMClassifier(setup.svm_kernel, setup.svm_C).fit(d_tr, y_tr, n_classes)
        t0 = time.perf_counter()
        svm_pred = svm.predict(d_te)
        t_svm = time.perf_counter() - t0
        if "svm" in methods:
            record("svm", svm_pred, t_svm)
        if "svm_it_adaptive" in methods:
            loo = None
            if setup.adaptive_rule == "loo":
                loo = library_loo_predictions(d_tr, y_tr, train_n.groups, setup.k, n_classes)
            it = IntensityThresholder(rules, "adaptive", setup.adaptive_rule).fit(i_tr, y_tr, loo)
            record("svm_it_adaptive", it.transform(torch.as_tensor(svm_pred), i_te), t_svm)
    if "cnn" in methods:
        from .cnn import CNNClassifier

        # The CNN sees the (normalised) cells themselves, not the descriptors.
        t0 = time.perf_counter()
        cnn = CNNClassifier(epochs=setup.cnn_epochs, seed=seed).fit(train_n.cells, y_tr, n_classes)
        timings["cnn_fit_s"] = timings.get("cnn_fit_s", 0.0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        record("cnn", cnn.predict(test_n.cells), time.perf_counter() - t0)
        timings["cnn_flops_per_cell"] = cnn.flops_per_cell(int(test_n.cells.shape[-1]))
    if probas is not None and setup.calibration != "none":
        _calibrate_split(train_n, test_n, d_tr, d_te, setup, seed, probas)
    return out


#: Methods with a calibrated ``predict_proba`` in the harness (knn_cv's
#: inner selection of k is left out).
CALIBRATED_METHODS = ("nn", "knn", "knn_it_fixed", "knn_it_adaptive", "svm", "svm_it_adaptive", "cnn")


def method_probas(setup: EvalSetup, train, d_tr, test, d_te, n_classes: int, seed: int,
                  methods=None) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """``{method: (predictions, probabilities)}`` of every calibrated method
    fitted on ``train`` (LabelledCells + descriptors ``d_tr``) and applied
    to ``test``: k-NN distance-weighted votes (``proba_weights="distance"``;
    the prediction stays the majority vote), IT as a swap of the two
    classes it exchanges, SVM softmax of decision values, CNN softmax."""
    methods = set(setup.methods if methods is None else methods) & set(CALIBRATED_METHODS)
    rules = _rule_indices(setup.it_rules, list(setup.classes))
    y_tr = train.labels
    out = {}
    if "nn" in methods:
        clf = KNNClassifier(1, proba_weights="distance").fit(d_tr, y_tr, n_classes)
        out["nn"] = (clf.predict(d_te), clf.predict_proba(d_te))
    if methods & {"knn", "knn_it_fixed", "knn_it_adaptive"}:
        clf = KNNClassifier(setup.k, proba_weights="distance").fit(d_tr, y_tr, n_classes)
        pred, proba = clf.predict(d_te), clf.predict_proba(d_te)
        if "knn" in methods:
            out["knn"] = (pred, proba)
        for mode in ("fixed", "adaptive"):
            name = f"knn_it_{mode}"
            if name in methods:
                loo = None
                if mode == "adaptive" and setup.adaptive_rule == "loo":
                    loo = library_loo_predictions(d_tr, y_tr, train.groups, setup.k, n_classes)
                it = IntensityThresholder(rules, mode, setup.adaptive_rule).fit(train.intensities, y_tr, loo)
                p2 = torch.as_tensor(it.transform(pred, test.intensities))
                out[name] = (p2, relabel_probabilities(proba, pred, p2))
    if methods & {"svm", "svm_it_adaptive"}:
        svm = SVMClassifier(setup.svm_kernel, setup.svm_C).fit(d_tr, y_tr, n_classes)
        pred, proba = svm.predict_with_confidence(d_te)[0], svm.predict_proba(d_te)
        if "svm" in methods:
            out["svm"] = (pred, proba)
        if "svm_it_adaptive" in methods:
            loo = None
            if setup.adaptive_rule == "loo":
                loo = library_loo_predictions(d_tr, y_tr, train.groups, setup.k, n_classes)
            it = IntensityThresholder(rules, "adaptive", setup.adaptive_rule).fit(train.intensities, y_tr, loo)
            p2 = torch.as_tensor(it.transform(pred, test.intensities))
            out["svm_it_adaptive"] = (p2, relabel_probabilities(proba, pred, p2))
    if "cnn" in methods:
        from .cnn import CNNClassifier

        cnn = CNNClassifier(epochs=setup.cnn_epochs, seed=seed).fit(train.cells, y_tr, n_classes)
        proba = cnn.predict_proba(test.cells).detach()
        out["cnn"] = (proba.argmax(1), proba)
    return {k: (torch.as_tensor(p).long(), torch.as_tensor(q).float()) for k, (p, q) in out.items()}


def validation_folds(cells, seed: int = 0, by: str = "scene", n_folds: int = 4):
    """Grouped inner folds of training cells whose out-of-fold predictions
    calibrate: ``by="sol-range"`` uses ``n_folds`` contiguous sol ranges
    (falling back to scenes when the cells have too few sols), ``"scene"``
    scene-grouped folds. Every training cell is a validation cell once, so
    the calibration set is as large and as varied as the training set."""
    from .selection import SolSplitError, sol_range_folds

    if by == "sol-range" and cells.sols is not None:
        try:
            return sol_range_folds(cells.sols, n_folds)[0]
        except SolSplitError:
            pass
    return grouped_folds(cells.groups, cells.labels, min(n_folds, len(set(cells.groups))), seed)


def _calibrate_split(train_n, test_n, d_tr, d_te, setup: EvalSetup, seed: int, probas: dict) -> None:
    """Out-of-fold probabilities of the training cells (grouped inner
    folds, :func:`validation_folds`) fit the calibrators (temperature and
    isotonic); the methods refitted on all training cells give the test
    probabilities, to which both calibrators are applied; appended to
    ``probas``."""
    from .calibration import make_calibrator

    n_classes = len(setup.classes)
    if len(set(train_n.groups)) < 2 and train_n.sols is None:
        return  # nothing to hold out: no calibration for this split
    parts: dict = {}
    for fit_i, val_i in validation_folds(train_n, seed, setup.extra.get("_val_by", "scene")):
        fi, vi = torch.as_tensor(fit_i), torch.as_tensor(val_i)
        for name, (p, q) in method_probas(setup, train_n.subset(fi), d_tr[fi], train_n.subset(vi), d_tr[vi],
                                          n_classes, seed).items():
            parts.setdefault(name, []).append((p, q, train_n.labels[vi]))
    val = {n: tuple(torch.cat([x[j] for x in v]) for j in range(3)) for n, v in parts.items()}
    te = method_probas(setup, train_n, d_tr, test_n, d_te, n_classes, seed)
    y_te = test_n.labels
    for name, (pred, raw) in te.items():
        vpred, vraw, y_val = val[name]
        entry = probas.setdefault(name, {"y": [], "pred": [], "raw": [], "val_y": [], "val_pred": [], "val_raw": [],
                                         "temperature": [], "isotonic": [], "val_temperature": [],
                                         "val_isotonic": [], "params": []})
        entry["y"].append(y_te)
        entry["pred"].append(pred)
        entry["raw"].append(raw)
        entry["val_y"].append(y_val)
        entry["val_pred"].append(vpred)
        entry["val_raw"].append(vraw)
        params = {}
        for cal_name in ("temperature", "isotonic"):
            cal = make_calibrator(cal_name).fit(vraw.numpy(), y_val.numpy(), vpred.numpy())
            entry[cal_name].append(torch.as_tensor(cal.transform(raw.numpy(), pred.numpy())))
            entry[f"val_{cal_name}"].append(torch.as_tensor(cal.transform(vraw.numpy(), vpred.numpy())))
            params[cal_name] = cal.params()
        entry["params"].append(params)


def calibration_summary(probas: dict, setup: EvalSetup) -> dict:
    """Pooled ECE (15 equal-width bins) of raw, temperature- and
    isotonic-calibrated confidences per method, reliability bins, the
    validation and test coverage-accuracy curves and the chosen unknown
    threshold (on the validation cells, with ``setup.calibration``)."""
    from .calibration import (ECE_BINS, choose_unknown_threshold, coverage_accuracy_curve,
                              expected_calibration_error, reliability_bins)

    out = {}
    for name, e in probas.items():
        cat = {k: torch.cat(v) for k, v in e.items() if k != "params"}
        y, pred = cat["y"].numpy(), cat["pred"].numpy()
        m = {"bins": ECE_BINS, "calibrator": setup.calibration, "params": e["params"]}
        for kind in ("raw", "temperature", "isotonic"):
            m[f"ece_{kind}"] = expected_calibration_error(cat[kind].numpy(), y, ECE_BINS, pred)
            r = reliability_bins(cat[kind].numpy(), y, ECE_BINS, pred)
            m[f"reliability_{kind}"] = {k: [None if (isinstance(x, float) and np.isnan(x)) else x
                                            for x in np.asarray(v).tolist()] for k, v in r.items()}
        chosen = setup.calibration
        vcurve = coverage_accuracy_curve(cat[f"val_{chosen}"].numpy(), cat["val_y"].numpy(), pred=cat["val_pred"].numpy())
        tcurve = coverage_accuracy_curve(cat[chosen].numpy(), y, pred=pred)
        thr = choose_unknown_threshold(vcurve, setup.unknown_target)
        # What the chosen threshold gives on the test cells.
        i = int(np.argmin(np.abs(np.asarray(tcurve["threshold"]) - thr["threshold"])))
        thr["test_coverage"], thr["test_average"] = tcurve["coverage"][i], tcurve["average"][i]
        m.update({"coverage_val": vcurve, "coverage_test": tcurve, "unknown_threshold": thr})
        out[name] = m
    return out


def evaluate(train, setup: EvalSetup, test=None, folds: int = 5, seed: int = 0, progress: bool | None = None,
             group_by: str = "scene", split: str | None = None, sol_cut: int | None = None,
             test_fraction: float = 0.3) -> dict:
    """Score every method of ``setup``; returns the metrics.json dict.

    Args:
        train: :class:`~asas_torch.data.cells.LabelledCells` (its ``groups``
            are the scenes).
        setup: :class:`EvalSetup`.
        test: held-out cells; None cross-validates ``train`` over ``folds``
            folds of whole groups.
        folds: number of grouped folds (without ``test``).
        seed: fold assignment seed.
        group_by: ``"scene"`` (StratifiedGroupKFold over panoramas) or
            ``"sol-range"`` (``folds`` contiguous sol ranges,
            :func:`~asas_torch.classify.selection.sol_range_folds`).
        split: ``"sol"``: one split of ``train``, earlier sols train, later
            sols test (cut at ``sol_cut``, else chosen by
            :func:`~asas_torch.classify.selection.sol_cut` for
            ``test_fraction``); overrides ``folds``/``group_by``.

    Returns:
        ``{"descriptor", "classes", "protocol", "methods": {name: summary}, ...}``
        (see :func:`~asas_torch.classify.metrics.summarize`).
    """
    from tqdm import tqdm

    classes = list(setup.classes)
    for name in setup.methods:
        if name not in ALL_METHODS:
            raise ValueError(f"methods: {name!r} is not one of {', '.join(ALL_METHODS)}")
    if list(train.classes) != classes:
        raise ValueError(f"train: classes {train.classes} differ from the requested {classes}")
    if test is not None and list(test.classes) != classes:
        raise ValueError(f"test: classes {test.classes} differ from the requested {classes}")
    timings: dict = {}
    conf = {m: np.zeros((len(classes), len(classes)), dtype=np.int64) for m in setup.methods}
    if group_by not in ("scene", "sol-range"):
        raise ValueError(f"group_by: {group_by!r} is not one of scene, sol-range")
    if split not in (None, "sol"):
        raise ValueError(f"split: {split!r} is not one of sol (or None)")
    if test is not None:
        splits = [(train, test)]
        index_pairs = [(None, None)]
        protocol = {"type": "train/test", "n_train": len(train), "n_test": len(test)}
    elif split == "sol":
        from .selection import sol_split

        tr, te, cut = sol_split(train.sols, train.labels, test_fraction, sol_cut)
        index_pairs = [(tr, te)]
        splits = [(train.subset(torch.as_tensor(tr)), train.subset(torch.as_tensor(te)))]
        sols = np.asarray(train.sols)
        protocol = {"type": "sol-split", "cut": cut, "train_sols": [int(sols[tr].min()), int(sols[tr].max())],
                    "test_sols": [int(sols[te].min()), int(sols[te].max())],
                    "n_train": len(tr), "n_test": len(te),
                    "train_counts": splits[0][0].counts(), "test_counts": splits[0][1].counts()}
    else:
        if group_by == "sol-range":
            from .selection import sol_range_folds

            pairs, ranges = sol_range_folds(train.sols, folds)
        else:
            pairs = grouped_folds(train.groups, train.labels, folds, seed)
        index_pairs = pairs
        splits = [(train.subset(torch.as_tensor(tr)), train.subset(torch.as_tensor(te))) for tr, te in pairs]
        protocol = {"type": "grouped-cv", "folds": folds, "group_by": group_by, "seed": seed,
                    "n_cells": len(train), "n_groups": len(set(train.groups))}
        if group_by == "sol-range":
            protocol["sol_ranges"] = [list(r) for r in ranges]
            protocol["fold_counts"] = [te_cells.counts() for _, te_cells in splits]
    cache = None
    if setup.homogeneous and (test is None):
        # Every fold scales each scene to its training reference mean r. For a
        # descriptor with D(a x) = a^p D(x) that multiplies all descriptors of
        # the fold by r^p and all intensities by r: k-NN rankings, the
        # standardised SVM and learned thresholds are unchanged, so one pass
        # on scenes normalised to mean 1 serves every fold exactly; only the
        # intensities (for fixed thresholds) are rescaled per fold.
        unit = _normalise(train, 1.0, setup.intensity_normalization)
        t0 = time.perf_counter()
        desc = setup.descriptor_factory()
        d_all = describe_cells(desc, unit.cells, setup.chunk_size)
        timings["describe_s"] = time.perf_counter() - t0
        timings["described"] = len(unit)
        cache = (d_all, unit.intensities)
    probas: dict = {}
    for (tr, te), (tr_idx, te_idx) in tqdm(list(zip(splits, index_pairs)), desc="eval splits",
                                         disable=None if progress is None else not progress):
        cached = None
        if cache is not None:
            ti, si = torch.as_tensor(tr_idx), torch.as_tensor(te_idx)
            cached = (cache[0][ti], cache[0][si], cache[1][ti], cache[1][si])
        setup.extra["_val_by"] = (setup.calibration_groups if setup.calibration_groups != "auto" else
                                  "sol-range" if (split == "sol" or group_by == "sol-range") else "scene")
        for name, (yt, yp) in _run_split(tr, te, setup, seed, timings, cached, probas).items():
            conf[name] += confusion_matrix(yt, yp, len(classes))
    n_test = int(sum(len(te) for _, te in splits))
    methods = {}
    for name in setup.methods:
        secs = timings.get("predict_s", {}).get(name)
        methods[name] = summarize(conf[name], classes, secs)
    result = {
        "descriptor": setup.descriptor_name,
        "classes": classes,
        "protocol": protocol,
        "methods": methods,
        "k": setup.k,
        "it_rules": [list(r) for r in setup.it_rules],
        "intensity_normalization": setup.intensity_normalization,
        "svm": {"kernel": setup.svm_kernel, "C": setup.svm_C},
        "descriptor_cells_per_s": (timings["described"] / timings["describe_s"]) if timings.get("describe_s") else None,
        "n_test_total": n_test,
    }
    if "thresholds" in timings:
        result["it_thresholds"] = timings["thresholds"]
    if "chosen_k" in timings:
        result["chosen_k"] = timings["chosen_k"]
    if "cnn_fit_s" in timings:
        result["cnn"] = {"epochs": setup.cnn_epochs, "fit_s": timings["cnn_fit_s"],
                         "flops_per_cell": timings["cnn_flops_per_cell"]}
    if probas:
        result["calibration"] = calibration_summary(probas, setup)
        result["calibration_groups"] = setup.extra.get("_val_by")
    result.update({k: v for k, v in setup.extra.items() if not k.startswith("_")})
    return result


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def markdown_table(metrics: dict, title: str | None = None) -> str:
    """Thesis table 14-17 shape: one row per class, then average and minimum;
    one column per method."""
    classes = metrics["classes"]
    methods = list(metrics["methods"])
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append("| Terrain type | " + " | ".join(methods) + " |")
    lines.append("|---|" + "---|" * len(methods))
    for c in classes:
        lines.append(f"| {c} | " + " | ".join(_pct(metrics["methods"][m]["per_class"][c]) for m in methods) + " |")
    for key in ("average", "minimum"):
        lines.append(f"| **{key}** | " + " | ".join(_pct(metrics["methods"][m][key]) for m in methods) + " |")
    rates = [metrics["methods"][m].get("cells_per_s") for m in methods]
    lines.append("| cells/s (classifier) | " + " | ".join("-" if r is None else f"{r:,.0f}" for r in rates) + " |")
    n = metrics["methods"][methods[0]]["n_test"] if methods else {}
    lines += ["", "Test cells per class: " + ", ".join(f"{c} {n.get(c, 0)}" for c in classes) + "."]
    return "\n".join(lines) + "\n"


def write_outputs(metrics: dict, out_dir: str | Path, config_dict: dict | None = None) -> Path:
    """Write metrics.json, table.md, table.csv, confusion PNGs and TensorBoard logs."""
    from asas_torch.viz.confusion import confusion_figure, save_confusion_png

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    proto = metrics.get("protocol", {})
    desc = f"{metrics.get('descriptor') or 'descriptor'}, {proto.get('type', '')}"
    if proto.get("type") == "grouped-cv":
        desc += f" ({proto['folds']} folds by {proto['group_by']}, {proto['n_groups']} groups)"
    (out / "table.md").write_text(markdown_table(metrics, f"Per-class accuracy: {desc}"))
    import csv

    with open(out / "table.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method"] + [f"acc_{c}" for c in metrics["classes"]] + ["average", "minimum", "cells_per_s"])
        for name, m in metrics["methods"].items():
            w.writerow([name] + [m["per_class"][c] for c in metrics["classes"]]
                       + [m["average"], m["minimum"], m["cells_per_s"]])
    for name, m in metrics["methods"].items():
        # The CNN works on the raw cells, not on the run's descriptor.
        source = "raw cells" if name == "cnn" else metrics.get("descriptor", "")
        save_confusion_png(out / f"confusion_{name}.png", m["confusion"], metrics["classes"],
                           f"{source} {name}: avg {_pct(m['average'])}")
    if metrics.get("calibration"):
        _write_calibration(metrics, out)
    if config_dict is not None:
        import yaml

        (out / "config.yaml").write_text(yaml.safe_dump(config_dict, sort_keys=False))
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a declared dependency; keep going if absent
        return out
    import matplotlib.pyplot as plt

    writer = SummaryWriter(log_dir=str(out / "tensorboard"))
    for i, (name, m) in enumerate(metrics["methods"].items()):
        for key in ("average", "minimum"):
            if m[key] is not None:
                writer.add_scalar(f"{name}/{key}", m[key], 0)
        for c, a in m["per_class"].items():
            if a is not None:
                writer.add_scalar(f"{name}/accuracy_{c}", a, 0)
        fig = confusion_figure(m["confusion"], metrics["classes"], name)
        writer.add_figure(f"confusion/{name}", fig, 0)
        plt.close(fig)
    writer.add_text("table", markdown_table(metrics), 0)
    writer.close()
    return out


def _write_calibration(metrics: dict, out: Path) -> None:
    """reliability_<method>.png, coverage_accuracy.png / .csv and
    calibration.md (ECE raw / temperature / isotonic, chosen threshold)."""
    import csv

    from .calibration import save_coverage_png, save_reliability_png

    cal = metrics["calibration"]
    chosen = next(iter(cal.values()))["calibrator"]
    lines = [f"ECE of the top-label confidence, {next(iter(cal.values()))['bins']} equal-width bins; "
             f"calibrators fitted on out-of-fold predictions of grouped inner folds of each training split.", "",
             "| method | ECE raw | ECE temperature | ECE isotonic | unknown threshold "
             f"({chosen}) | val coverage / avg | test coverage / avg |", "|---|---|---|---|---|---|---|"]
    for name, m in cal.items():
        save_reliability_png(out / f"reliability_{name}.png", m["reliability_raw"], m[f"reliability_{chosen}"],
                             f"{metrics.get('descriptor', '')} {name}", m["ece_raw"], m[f"ece_{chosen}"])
        t = m["unknown_threshold"]
        lines.append(f"| {name} | {m['ece_raw']:.3f} | {m['ece_temperature']:.3f} | {m['ece_isotonic']:.3f} | "
                     f"{t['threshold']:.2f} | {_pct(t['coverage'])} / {_pct(t['average'])} | "
                     f"{_pct(t['test_coverage'])} / {_pct(t['test_average'])} |")
    lines += ["", "Threshold rule: " + "; ".join(sorted({m["unknown_threshold"]["rule"] for m in cal.values()}))]
    (out / "calibration.md").write_text("\n".join(lines) + "\n")
    save_coverage_png(out / "coverage_accuracy.png", {n: m["coverage_test"] for n, m in cal.items()},
                      f"test cells, {chosen}-calibrated confidence")
    with open(out / "coverage_accuracy.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "split", "threshold", "coverage", "accuracy", "average"])
        for name, m in cal.items():
            for part in ("val", "test"):
                c = m[f"coverage_{part}"]
                for row in zip(c["threshold"], c["coverage"], c["accuracy"], c["average"]):
                    w.writerow([name, part, *row])


def cross_validate(cells, descriptor_config, classes=None, methods=REQUIRED_METHODS, folds: int = 5, seed: int = 0,
                   k: int = 15, it_rules=(("gravel", "bedrock", None),), intensity_normalization: str = "none",
                   adaptive_rule: str = "loo", svm_kernel: str = "linear", svm_C: float = 3.0,
                   test=None, group_by: str = "scene", split: str | None = None, calibration: str = "none",
                   sol_cut: int | None = None, calibration_groups: str = "auto") -> dict:
    """:func:`evaluate` for a descriptor config (dict or DescriptorConfig):
    the one-call form the sweep scripts use. HOG and GIST use the exact
    one-pass shortcut (``homogeneous``); textons are refitted per fold."""
    from asas_torch.descriptors.registry import build_descriptor

    cfg = dict(descriptor_config) if isinstance(descriptor_config, dict) else dataclasses.asdict(descriptor_config)
    setup = EvalSetup(
        descriptor_factory=lambda: build_descriptor(cfg), classes=list(classes or cells.classes), k=k,
        it_rules=it_rules, intensity_normalization=intensity_normalization, svm_kernel=svm_kernel, svm_C=svm_C,
        methods=methods, descriptor_name=cfg.get("name", ""), adaptive_rule=adaptive_rule,
        homogeneous=cfg.get("name") in ("hog", "gist"), calibration=calibration,
        calibration_groups=calibration_groups,
    )
    return evaluate(cells, setup, test=test, folds=folds, seed=seed, progress=False, group_by=group_by,
                    split=split, sol_cut=sol_cut)
