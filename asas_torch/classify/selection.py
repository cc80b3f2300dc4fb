"""Choosing k by grouped cross-validation (the thesis's future work).

Cells of one panorama share light and place, so folds are made of whole
groups (scenes): :func:`grouped_folds` uses scikit-learn's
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

from .knn import knn_search, vote
from .metrics import confusion_matrix, per_class_accuracy

__all__ = ["grouped_folds", "select_k", "DEFAULT_KS"]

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


def select_k(
    X: Any,
    y: Any,
    groups: Sequence[str],
    ks: Sequence[int] = DEFAULT_KS,
    n_splits: int = 5,
    n_classes: int | None = None,
    seed: int = 0,
    folds=None,
) -> tuple[int, dict[int, float]]:
    """The k with the best pooled per-class average accuracy in grouped CV.

    Args:
        X: ``(N, D)`` descriptors; y: ``(N,)`` class indices; groups: ``N`` names.
        ks: candidate k (those above a fold's library size are clipped).
        folds: precomputed (train, test) index pairs (else :func:`grouped_folds`).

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
        for k in ks:
            pred, _ = vote(nl[:, : min(k, kmax)], n_classes)
            conf[k] += confusion_matrix(yt[te_t], pred, n_classes)
    scores = {}
    for k in ks:
        acc = [a for a in per_class_accuracy(conf[k]) if a is not None]
        scores[k] = float(np.mean(acc)) if acc else float("nan")
    best = max(ks, key=lambda k: (scores[k], -k))
    return best, scores
