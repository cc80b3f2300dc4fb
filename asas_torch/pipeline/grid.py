"""The thesis GUI's "big grid" (thesis 5, figure 5-1): the cell grid cut into
``G x G`` big cells, each labelled by the majority of its sub-cells.

Rules (docs/pipeline.md):

- Block bounds along an axis of ``n`` sub-cells are ``floor(i * n / G)``,
  ``i = 0..G``, so blocks differ by at most one sub-cell; with ``n < G`` some
  big cells hold no sub-cells and are "unknown" with confidence 0.
- A sub-cell labelled ``-1`` ("unknown") votes for no class but still counts
  in the block's size.
- The big cell's class is the most frequent sub-cell class; its confidence is
  that class's share of the block's sub-cells, ``count / block size``.
- Ties are broken by the larger summed sub-cell confidence of the tied
  classes, then by the lower class index (the library's class order).
- A big cell whose confidence is below ``unknown_threshold`` is "unknown"
  (label ``-1``); its majority class is kept in ``majority``.

Example:
    >>> import numpy as np
    >>> labels = np.array([[0, 0, 2, 2], [0, 1, 2, 2]])
    >>> g = big_grid(labels, np.ones((2, 4)), n_classes=3, size=2, unknown_threshold=0.5)
    >>> g.labels.tolist(), g.confidence.tolist()  # lower left: a 1-1 tie, sand comes first
    ([[0, 2], [0, 2]], [[1.0, 1.0], [0.5, 1.0]])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from asas_torch.pipeline.slope import reduce_slopes

__all__ = ["BigGrid", "block_bounds", "big_cell_index", "big_grid", "reduce_big"]


def block_bounds(n: int, size: int) -> np.ndarray:
    """``(size + 1,)`` bounds of ``size`` near-equal blocks over ``n`` items."""
    if size < 1:
        raise ValueError(f"pipeline.big_grid: {size!r} must be at least 1")
    return (np.arange(size + 1) * n) // size


def big_cell_index(grid_shape: tuple[int, int], size: int) -> np.ndarray:
    """``(n_rows, n_cols)`` int array: the flat big-cell index (row-major,
    ``0 .. size*size - 1``) that holds each sub-cell."""
    n_rows, n_cols = grid_shape
    rb, cb = block_bounds(n_rows, size), block_bounds(n_cols, size)
    r = np.searchsorted(rb, np.arange(n_rows), side="right") - 1
    c = np.searchsorted(cb, np.arange(n_cols), side="right") - 1
    return r[:, None] * size + c[None, :]


@dataclass
class BigGrid:
    """The big-grid view of one image.

    Attributes:
        labels: ``(G, G)`` int class index, -1 for "unknown".
        majority: ``(G, G)`` int majority class before the unknown threshold
            (-1 where a block has no voting sub-cell).
        confidence: ``(G, G)`` share of the majority class in the block.
        counts: ``(G, G, K)`` sub-cell votes per class.
        n_sub: ``(G, G)`` sub-cells per block.
        row_bounds, col_bounds: ``(G + 1,)`` block bounds in sub-cells.
        index: ``(n_rows, n_cols)`` flat big-cell index of every sub-cell.
    """

    labels: np.ndarray
    majority: np.ndarray
    confidence: np.ndarray
    counts: np.ndarray
    n_sub: np.ndarray
    row_bounds: np.ndarray
    col_bounds: np.ndarray
    index: np.ndarray

    @property
    def size(self) -> int:
        return int(self.labels.shape[0])


def big_grid(
    labels, confidences, n_classes: int, size: int = 3, unknown_threshold: float = 0.5
) -> BigGrid:
    """Majority vote of sub-cells into a ``size x size`` big grid.

    Args:
        labels: ``(n_rows, n_cols)`` int sub-cell classes (-1 unknown).
        confidences: ``(n_rows, n_cols)`` sub-cell confidences (tie-break).
        n_classes: number of classes K.
        size: big cells per side G.
        unknown_threshold: confidence under which a big cell is unknown.

    Returns:
        :class:`BigGrid`.
    """
    labels = np.asarray(labels, dtype=np.int64)
    confidences = np.asarray(confidences, dtype=np.float64)
    if labels.ndim != 2 or confidences.shape != labels.shape:
        raise ValueError(
            f"big grid: labels {labels.shape} and confidences {confidences.shape} must be the same 2-D grid"
        )
    if labels.size and (labels.max() >= n_classes or labels.min() < -1):
        raise ValueError(f"big grid: labels must be -1 (unknown) or 0..{n_classes - 1}, got {labels.min()}..{labels.max()}")
    index = big_cell_index(labels.shape, size)
    nb = size * size
    flat_idx, flat_lab, flat_conf = index.ravel(), labels.ravel(), confidences.ravel()
    n_sub = np.bincount(flat_idx, minlength=nb)
    voting = flat_lab >= 0
    counts = np.zeros((nb, n_classes), dtype=np.int64)
    conf_sum = np.zeros((nb, n_classes), dtype=np.float64)
    np.add.at(counts, (flat_idx[voting], flat_lab[voting]), 1)
    np.add.at(conf_sum, (flat_idx[voting], flat_lab[voting]), np.nan_to_num(flat_conf[voting]))
    top = counts.max(axis=1, keepdims=True)
    tied = (counts == top) & (top > 0)
    # argmax returns the first maximum: equal summed confidences -> lower index.
    majority = np.where(tied, conf_sum, -np.inf).argmax(axis=1)
    majority = np.where(top[:, 0] > 0, majority, -1)
    confidence = np.where(n_sub > 0, top[:, 0] / np.maximum(n_sub, 1), 0.0)
    final = np.where((confidence >= unknown_threshold) & (majority >= 0), majority, -1)
    shape = (size, size)
    return BigGrid(
        labels=final.reshape(shape),
        majority=majority.reshape(shape),
        confidence=confidence.reshape(shape),
        counts=counts.reshape(size, size, n_classes),
        n_sub=n_sub.reshape(shape),
        row_bounds=block_bounds(labels.shape[0], size),
        col_bounds=block_bounds(labels.shape[1], size),
        index=index,
    )


def reduce_big(values, index: np.ndarray, size: int, reduce: str = "mean") -> np.ndarray:
    """Reduce a per-sub-cell array (e.g. slopes) to ``(G, G)`` per big cell,
    ignoring NaN; empty blocks give NaN."""
    values = np.asarray(values, dtype=np.float64).ravel()
    idx = np.asarray(index).ravel()
    out = np.full(size * size, np.nan)
    order = np.argsort(idx, kind="stable")
    sorted_idx, sorted_vals = idx[order], values[order]
    starts = np.searchsorted(sorted_idx, np.arange(size * size))
    ends = np.searchsorted(sorted_idx, np.arange(size * size), side="right")
    for b in range(size * size):
        if ends[b] > starts[b]:
            out[b] = reduce_slopes(sorted_vals[starts[b]:ends[b]], reduce)
    return out.reshape(size, size)
