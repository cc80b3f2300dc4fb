"""One split of the evaluation harness: each method fitted on the training
cells (descriptors, intensities) and applied to the test cells, as labels
(:func:`run_split`) or as labels and probabilities (:func:`method_probas`,
for calibration)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from .eval_setup import CALIBRATED_METHODS, EvalSetup
from .knn import KNNClassifier, class_vote_weights, loo_neighbors, vote
from .selection import select_k
from .svm import SVMClassifier
from .thresholding import IntensityThresholder, relabel_probabilities

__all__ = ["describe_cells", "normalise_cells", "group_ids", "library_loo_predictions", "run_split",
           "method_probas", "SplitData"]


def describe_cells(descriptor, cells: torch.Tensor, chunk_size: int = 2048) -> torch.Tensor:
    """Descriptors of ``cells`` in chunks (bounded memory), no autograd."""
    out = []
    with torch.no_grad():
        for i in range(0, cells.shape[0], chunk_size):
            out.append(descriptor(cells[i : i + chunk_size]).to(torch.float32))
    if not out:
        return torch.zeros(0, 0)
    return torch.cat(out)


def normalise_cells(cells, reference_mean: float, mode: str):
    """``cells`` (LabelledCells) with every source image scaled to
    ``reference_mean`` (``mode="image"``), or as they are (``"none"``)."""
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


def library_loo_predictions(descriptors, labels, groups, k: int, n_classes: int,
                            class_weight: str | None = None) -> torch.Tensor:
    """k-NN predictions of each library cell from the cells of *other*
    groups (scenes): the library's own honest predictions, for the ``loo``
    adaptive IT rule (votes weighted as the k-NN's, ``class_weight``)."""
    gid = None if groups is None else group_ids(groups)
    idx = loo_neighbors(descriptors, k, gid)
    labels = torch.as_tensor(labels, dtype=torch.int64)
    return vote(labels[idx], n_classes, class_vote_weights(labels, n_classes, class_weight))[0]


def _thresholder(setup: EvalSetup, rules, mode: str, train, d_tr, n_classes: int) -> IntensityThresholder:
    """Intensity thresholding (``mode`` fixed or adaptive) learned on the
    training cells; the ``loo`` adaptive rule from the library's own
    leave-scene-out k-NN predictions."""
    loo = None
    if mode == "adaptive" and setup.adaptive_rule == "loo":
        loo = library_loo_predictions(d_tr, train.labels, train.groups, setup.k, n_classes, setup.knn_class_weight)
    return IntensityThresholder(rules, mode, setup.adaptive_rule).fit(train.intensities, train.labels, loo)


@dataclasses.dataclass
class SplitData:
    """One split as the methods saw it: the (normalised) training and test
    cells and their descriptors."""

    train: object
    test: object
    d_train: torch.Tensor
    d_test: torch.Tensor


def run_split(train, test, setup: EvalSetup, seed: int, timings: dict,
              cached=None) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], SplitData]:
    """Predictions of every method on one split: ``{method: (y_true, y_pred)}``,
    and the :class:`SplitData` they came from (for calibration).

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
        train_n = normalise_cells(train, ref, setup.intensity_normalization)
        test_n = normalise_cells(test, ref, setup.intensity_normalization)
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
    i_te = test_n.intensities
    rules = _rule_indices(setup.it_rules, classes)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def record(name: str, pred, seconds: float):
        out[name] = (y_te.numpy(), np.asarray(torch.as_tensor(pred)))
        timings.setdefault("predict_s", {}).setdefault(name, 0.0)
        timings["predict_s"][name] += seconds

    methods = set(setup.methods)
    cw = setup.knn_class_weight
    knn_needed = methods & {"knn", "knn_it_fixed", "knn_it_adaptive"}
    if "nn" in methods:
        t0 = time.perf_counter()
        pred = KNNClassifier(1, class_weight=cw).fit(d_tr, y_tr, n_classes).predict(d_te)
        record("nn", pred, time.perf_counter() - t0)
    if knn_needed:
        t0 = time.perf_counter()
        knn_pred = KNNClassifier(setup.k, class_weight=cw).fit(d_tr, y_tr, n_classes).predict(d_te)
        t_knn = time.perf_counter() - t0
        if "knn" in methods:
            record("knn", knn_pred, t_knn)
        for mode in ("fixed", "adaptive"):
            name = f"knn_it_{mode}"
            if name in methods:
                # Learning the thresholds is library-time work, not per-query cost.
                it = _thresholder(setup, rules, mode, train_n, d_tr, n_classes)
                t0 = time.perf_counter()
                pred = it.transform(knn_pred, i_te)
                record(name, pred, t_knn + time.perf_counter() - t0)
                timings.setdefault("thresholds", {}).setdefault(name, []).append(it.thresholds_)
    if "knn_cv" in methods:
        inner = min(5, len(set(train_n.groups)))
        best_k, _ = select_k(d_tr, y_tr, train_n.groups, setup.ks, inner, n_classes, seed, class_weight=cw)
        t0 = time.perf_counter()
        pred = KNNClassifier(best_k, class_weight=cw).fit(d_tr, y_tr, n_classes).predict(d_te)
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
            it = _thresholder(setup, rules, "adaptive", train_n, d_tr, n_classes)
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
    return out, SplitData(train_n, test_n, d_tr, d_te)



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
        clf = KNNClassifier(1, proba_weights="distance", class_weight=setup.knn_class_weight).fit(d_tr, y_tr, n_classes)
        out["nn"] = (clf.predict(d_te), clf.predict_proba(d_te))
    if methods & {"knn", "knn_it_fixed", "knn_it_adaptive"}:
        clf = KNNClassifier(setup.k, proba_weights="distance", class_weight=setup.knn_class_weight).fit(
            d_tr, y_tr, n_classes)
        pred, proba = clf.predict(d_te), clf.predict_proba(d_te)
        if "knn" in methods:
            out["knn"] = (pred, proba)
        for mode in ("fixed", "adaptive"):
            name = f"knn_it_{mode}"
            if name in methods:
                it = _thresholder(setup, rules, mode, train, d_tr, n_classes)
                p2 = torch.as_tensor(it.transform(pred, test.intensities))
                out[name] = (p2, relabel_probabilities(proba, pred, p2))
    if methods & {"svm", "svm_it_adaptive"}:
        svm = SVMClassifier(setup.svm_kernel, setup.svm_C).fit(d_tr, y_tr, n_classes)
        pred, proba = svm.predict_with_confidence(d_te)[0], svm.predict_proba(d_te)
        if "svm" in methods:
            out["svm"] = (pred, proba)
        if "svm_it_adaptive" in methods:
            it = _thresholder(setup, rules, "adaptive", train, d_tr, n_classes)
            p2 = torch.as_tensor(it.transform(pred, test.intensities))
            out["svm_it_adaptive"] = (p2, relabel_probabilities(proba, pred, p2))
    if "cnn" in methods:
        from .cnn import CNNClassifier

        cnn = CNNClassifier(epochs=setup.cnn_epochs, seed=seed).fit(train.cells, y_tr, n_classes)
        proba = cnn.predict_proba(test.cells).detach()
        out["cnn"] = (proba.argmax(1), proba)
    return {k: (torch.as_tensor(p).long(), torch.as_tensor(q).float()) for k, (p, q) in out.items()}
