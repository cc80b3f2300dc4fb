"""Per-class accuracy, confusion matrices and the thesis's summary numbers.

The thesis reports, per terrain class, the share of that class's test cells
labelled correctly (the recall), then their average and minimum (tables
3-17). A class with no test cells has no accuracy: it is ``None`` and is left
out of the average and the minimum.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

__all__ = ["confusion_matrix", "per_class_accuracy", "summarize"]


def _to_numpy_int(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x).reshape(-1)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: expected integer class indices, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def confusion_matrix(y_true: Any, y_pred: Any, n_classes: int) -> np.ndarray:
    """``C[i, j]`` = number of cells of true class ``i`` predicted ``j``.

    Example:
        >>> confusion_matrix([0, 0, 1], [0, 1, 1], 2).tolist()
        [[1, 1], [0, 1]]
    """
    t = _to_numpy_int(y_true, "y_true")
    p = _to_numpy_int(y_pred, "y_pred")
    if t.shape != p.shape:
        raise ValueError(f"y_pred: {p.size} predictions for {t.size} labels")
    for name, a in (("y_true", t), ("y_pred", p)):
        if a.size and (a.min() < 0 or a.max() >= n_classes):
            raise ValueError(f"{name}: class indices must lie in [0, {n_classes}), got [{a.min()}, {a.max()}]")
    return np.bincount(t * n_classes + p, minlength=n_classes * n_classes).reshape(n_classes, n_classes)


def per_class_accuracy(confusion: np.ndarray) -> list[float | None]:
    """Recall of each class from a confusion matrix; None for absent classes."""
    c = np.asarray(confusion)
    support = c.sum(1)
    return [float(c[i, i] / support[i]) if support[i] > 0 else None for i in range(c.shape[0])]


def summarize(confusion: np.ndarray, classes: list[str], seconds: float | None = None) -> dict:
    """The metrics.json entry of one method.

    Returns:
        ``{"per_class": {class: acc or None}, "average", "minimum",
        "confusion": [[...]], "n_test": {class: count}, "cells_per_s"}``.
    """
    c = np.asarray(confusion, dtype=np.int64)
    acc = per_class_accuracy(c)
    present = [a for a in acc if a is not None]
    n = int(c.sum())
    rate = None
    if seconds is not None and seconds > 0 and n > 0:
        rate = float(n / seconds)
    return {
        "per_class": dict(zip(classes, acc)),
        "average": float(np.mean(present)) if present else None,
        "minimum": float(np.min(present)) if present else None,
        "confusion": c.tolist(),
        "n_test": dict(zip(classes, (int(v) for v in c.sum(1)))),
        "cells_per_s": rate if rate is None or math.isfinite(rate) else None,
    }
