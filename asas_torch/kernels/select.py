"""Fused CPU kernel (Numba) of the k-NN: the k smallest distances of a row,
from the minima of its strided column groups.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from ._common import OPTS, run

__all__ = ['smallest_k_grouped']


@numba.njit(**OPTS)
def _kth_smallest(a, kk):  # pragma: no cover - compiled
    # In-place quickselect (Hoare partition, median-of-three pivot): the
    # kk-th smallest (0-based) of ``a``, no allocation.
    lo = 0
    hi = a.shape[0] - 1
    while lo < hi:
        mid = (lo + hi) // 2
        x, y, z = a[lo], a[mid], a[hi]
        if x > y:
            x, y = y, x
        if y > z:
            y = z
        if x > y:
            y = x
        pivot = y
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if kk <= j:
            hi = j
        elif kk >= i:
            lo = i
        else:
            return a[kk]
    return a[kk]


@numba.njit(**OPTS)
def _row_smallest(row, gmin, m, vals, idx, scratch):  # pragma: no cover - compiled
    # row: (G * m,) distances, column gi + j * G in group gi; gmin: (G,) the
    # group minima. Writes the k smallest (vals, idx), sorted, ties to the
    # lower column.
    k = vals.shape[0]
    n_groups = gmin.shape[0]
    for g in range(n_groups):
        scratch[g] = gmin[g]
    bound = _kth_smallest(scratch, k - 1)
    for j in range(k):
        vals[j] = np.inf
        idx[j] = -1
    for g in range(n_groups):
        if gmin[g] <= bound:
            for j in range(m):
                c = g + j * n_groups
                v = row[c]
                last = vals[k - 1]
                if v <= bound and (v < last or (v == last and c < idx[k - 1])):
                    p = k - 1
                    while p > 0 and (vals[p - 1] > v or (vals[p - 1] == v and idx[p - 1] > c)):
                        vals[p] = vals[p - 1]
                        idx[p] = idx[p - 1]
                        p -= 1
                    vals[p] = v
                    idx[p] = c


@numba.njit(**OPTS)
def _smallest_serial(d, gmin, m, vals, idx):  # pragma: no cover - compiled
    scratch = np.empty(gmin.shape[1], d.dtype)
    for i in range(d.shape[0]):
        _row_smallest(d[i], gmin[i], m, vals[i], idx[i], scratch)


@numba.njit(parallel=True, **OPTS)
def _smallest_parallel(d, gmin, m, vals, idx):  # pragma: no cover - compiled
    for i in numba.prange(d.shape[0]):
        scratch = np.empty(gmin.shape[1], d.dtype)
        _row_smallest(d[i], gmin[i], m, vals[i], idx[i], scratch)


def smallest_k_grouped(d: torch.Tensor, group_min: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` smallest entries of each row of ``d``, sorted, given the
    minima of its strided column groups.

    Args:
        d: ``(B, G * m)`` float32 (finite or +inf); column ``g + j * G`` is
            member ``j`` of group ``g``.
        group_min: ``(B, G)`` the minimum of each group, ``G >= k``.
        k: entries per row.

    Returns:
        ``(values, columns)``, ``(B, k)`` float32 and int64, smallest first;
        among equal values the lower column comes first.

    Every one of the ``k`` smallest lies at or below the ``k``-th smallest
    group minimum ``T`` (the ``k`` smallest minima are ``k`` entries no larger
    than ``T``), and so in a group whose minimum is at most ``T``. Per row:
    ``T`` by quickselect over the ``G`` minima, then only those groups'
    entries are examined, each kept by insertion into a sorted list of
    ``k``. That replaces a ``topk`` over the groups, a gather and a second
    ``topk`` (three passes, two of them allocating), measured 1.5x to 1.7x
    faster per query at 10,000 columns.
    """
    dn = d.detach().numpy()
    gm = group_min.detach().contiguous().numpy()
    n_groups = gm.shape[1]
    if dn.ndim != 2 or gm.shape[0] != dn.shape[0] or dn.shape[1] % n_groups or not 1 <= k <= n_groups:
        raise ValueError(f"smallest_k_grouped: d {dn.shape}, group minima {gm.shape} and k = {k} do not fit")
    if not dn.flags.c_contiguous:
        dn = np.ascontiguousarray(dn)
    vals = np.empty((dn.shape[0], k), dn.dtype)
    idx = np.empty((dn.shape[0], k), np.int64)
    run(_smallest_serial, _smallest_parallel, dn.shape[0], dn, gm, dn.shape[1] // n_groups, vals, idx)
    return torch.from_numpy(vals), torch.from_numpy(idx)
