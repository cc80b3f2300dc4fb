"""Choosing k by grouped cross-validation (the thesis's future work).

Cells of one panorama share light and place, so folds are made of whole
groups (scenes); neighbouring sols share light, season and site too, so
:func:`sol_split` (train on earlier sols, test on later) and
:func:`sol_range_folds` (contiguous sol ranges as folds) split by time, the
way a library is used. Otherwise :func:`grouped_folds` uses scikit-learn's
``StratifiedGroupKFold`` (every scene in exactly one test fold, class shares
kept as even as the scenes allow). :func:`select_k` scores every candidate
k from one neighbour search per fold (the k nearest for the largest k hold
those of every smaller k) by the pooled per-class average accuracy, the
thesis's headline number.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from .knn import class_vote_weights, knn_search, vote
from .metrics import confusion_matrix, per_class_accuracy

__all__ = ["grouped_folds", "select_k", "DEFAULT_KS", "sol_cut", "sol_split", "sol_range_folds", "SolSplitError"]

DEFAULT_KS = (1, 3, 5, 7, 9, 11, 15, 19, 25, 31, 41, 51, 75, 101)


def grouped_folds(groups: Sequence[str], labels: Any, n_splits: int = 5, seed: int = 0):
    """``n_splits`` (train_index, test_index) pairs with whole groups per fold.

    Raises:
        ValueError: fewer distinct groups than folds (naming both counts).
    """
    from sklearn.model_selection import StratifiedGroupKFold

    g = np.asarray(list(groups), dtype=object).astype(str)
    y = labels.numpy() if isinstance(labels, torch.Tensor) else np.asarray(labels)
    n_groups = len(np.unique(g))
    if n_splits < 2:
        raise ValueError(f"folds: need at least 2, got {n_splits}")
    if n_groups < n_splits:
        raise ValueError(f"folds: {n_splits} folds need at least {n_splits} groups, the data has {n_groups}")
    cv = StratifiedGroupKFold(n_splits=n_splits, shuffle=True, random_state=seed)
    return [(tr, te) for tr, te in cv.split(np.zeros(len(y)), y, g)]


class SolSplitError(ValueError):
    """The cells cannot be split by sol as asked (no sols, too few sols, a
    class on one side only)."""


def _sols_array(sols) -> np.ndarray:
    if sols is None or any(s is None for s in sols):
        raise SolSplitError("sols: every cell needs a sol (the manifest's 'sol' column or a ms_<sol>_... file name)")
    return np.asarray([int(s) for s in sols], dtype=np.int64)


def sol_cut(sols: Sequence[int], labels: Any, test_fraction: float = 0.3, min_class_share: float = 0.05) -> int:
    """The first test sol of a train-on-earlier / test-on-later split.

    Every boundary between two consecutive distinct sols is a candidate
    (train: sols below it, test: the rest). Candidates that leave a class
    with less than ``min_class_share`` of its cells on either side are
    refused; of the others, the one whose test share of the cells is
    nearest ``test_fraction`` wins (ties: the later cut, a smaller test).

    Args:
        sols: each cell's sol.
        labels: each cell's class index.
        test_fraction: wanted share of the cells on the test side.
        min_class_share: the least share of every class on each side.

    Returns:
        The first sol of the test side.

    Raises:
        SolSplitError: fewer than two sols, or no boundary keeps every class
            on both sides.

    Example:
        >>> sol_cut([1, 1, 2, 3, 3, 4], [0, 1, 0, 1, 0, 1], test_fraction=0.34)
        3
    """
    s = _sols_array(sols)
    y = labels.numpy() if isinstance(labels, torch.Tensor) else np.asarray(labels)
    uniq = np.unique(s)
    if uniq.size < 2:
        raise SolSplitError(f"sols: need at least two distinct sols to split, got {uniq.tolist()}")
    classes = np.unique(y)
    totals = {c: int((y == c).sum()) for c in classes}
    best = None
    for cut in uniq[1:]:
        test = s >= cut
        ok = all(min((test & (y == c)).sum(), (~test & (y == c)).sum()) >= max(1, min_class_share * totals[c])
                 for c in classes)
        if not ok:
            continue
        key = (abs(float(test.mean()) - test_fraction), -int(cut))
        if best is None or key < best[0]:
            best = (key, int(cut))
    if best is None:
        raise SolSplitError(f"sols: no boundary between sols {uniq.min()}-{uniq.max()} keeps at least "
                            f"{100 * min_class_share:g} % of every class on both sides")
    return best[1]


def sol_split(sols: Sequence[int], labels: Any, test_fraction: float = 0.3, cut: int | None = None,
              min_class_share: float = 0.05):
    """``(train_index, test_index, cut)``: train on the sols before ``cut``,
    test on ``cut`` and later (``cut`` from :func:`sol_cut` when None). No
    sol is ever on both sides."""
    s = _sols_array(sols)
    if cut is None:
        cut = sol_cut(s, labels, test_fraction, min_class_share)
    test = s >= cut
    if test.all() or not test.any():
        raise SolSplitError(f"sol cut {cut}: one side is empty (sols {s.min()}-{s.max()})")
    return np.flatnonzero(~test), np.flatnonzero(test), int(cut)


def sol_range_folds(sols: Sequence[int], n_splits: int = 5):
    """Leave-sol-range-out folds: ``n_splits`` contiguous ranges of sols,
    each fold's test set one range, cut so the ranges hold about equal
    numbers of cells (the boundaries are the sols nearest the cell-count
    quantiles ``j / n_splits``; a sol is never split).

    Returns:
        ``(folds, ranges)``: ``[(train_index, test_index)]`` and the
        ``[(first_sol, last_sol)]`` of each fold's test range.

    Raises:
        SolSplitError: fewer distinct sols than folds.

    Example:
        >>> folds, ranges = sol_range_folds([1, 1, 2, 2, 3, 3, 4, 4], 2)
        >>> ranges
        [(1, 2), (3, 4)]
    """
    s = _sols_array(sols)
    if n_splits < 2:
        raise SolSplitError(f"folds: need at least 2, got {n_splits}")
    uniq, counts = np.unique(s, return_counts=True)
    if uniq.size < n_splits:
        raise SolSplitError(f"folds: {n_splits} sol ranges need at least {n_splits} sols, the data has {uniq.size}")
    cum = np.cumsum(counts)
    # Boundary j: the sol index whose cumulative count is nearest j/K of all,
    # kept strictly increasing so that every range holds at least one sol.
    bounds = [0]
    for j in range(1, n_splits):
        target = cum[-1] * j / n_splits
        b = int(np.argmin(np.abs(cum - target))) + 1
        b = max(b, bounds[-1] + 1)
        b = min(b, uniq.size - (n_splits - j))
        bounds.append(b)
    bounds.append(uniq.size)
    folds, ranges = [], []
    for a, b in zip(bounds[:-1], bounds[1:]):
        lo, hi = int(uniq[a]), int(uniq[b - 1])
        test = (s >= lo) & (s <= hi)
        folds.append((np.flatnonzero(~test), np.flatnonzero(test)))
        ranges.append((lo, hi))
    return folds, ranges


def select_k(
    X: Any,
    y: Any,
    groups: Sequence[str],
    ks: Sequence[int] = DEFAULT_KS,
    n_splits: int = 5,
    n_classes: int | None = None,
    seed: int = 0,
    folds=None,
    class_weight: str | None = None,
) -> tuple[int, dict[int, float]]:
    """The k with the best pooled per-class average accuracy in grouped CV.

    Args:
        X: ``(N, D)`` descriptors; y: ``(N,)`` class indices; groups: ``N`` names.
        ks: candidate k (those above a fold's library size are clipped).
        folds: precomputed (train, test) index pairs (else :func:`grouped_folds`).
        class_weight: the k-NN's vote weighting (None or ``"balanced"``,
            :func:`~asas_torch.classify.knn.class_vote_weights`, from each
            fold's training labels).

    Returns:
        ``(best_k, {k: average accuracy})``; ties go to the smaller k.
    """
    Xt = torch.as_tensor(np.asarray(X) if not isinstance(X, torch.Tensor) else X, dtype=torch.float32)
    yt = torch.as_tensor(np.asarray(y) if not isinstance(y, torch.Tensor) else y, dtype=torch.int64)
    n_classes = int(yt.max()) + 1 if n_classes is None else n_classes
    folds = folds if folds is not None else grouped_folds(groups, yt, n_splits, seed)
    ks = sorted(set(int(k) for k in ks))
    conf = {k: np.zeros((n_classes, n_classes), dtype=np.int64) for k in ks}
    for tr, te in folds:
        tr_t, te_t = torch.as_tensor(tr), torch.as_tensor(te)
        kmax = min(max(ks), len(tr))
        _, idx = knn_search(Xt[te_t], Xt[tr_t], kmax)
        nl = yt[tr_t][idx]
        weights = class_vote_weights(yt[tr_t], n_classes, class_weight)
        for k in ks:
            pred, _ = vote(nl[:, : min(k, kmax)], n_classes, weights)
            conf[k] += confusion_matrix(yt[te_t], pred, n_classes)
    scores = {}
    for k in ks:
        acc = [a for a in per_class_accuracy(conf[k]) if a is not None]
        scores[k] = float(np.mean(acc)) if acc else float("nan")
    best = max(ks, key=lambda k: (scores[k], -k))
    return best, scores
