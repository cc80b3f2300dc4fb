"""Fused CPU kernel (Numba) of the k-NN: the running ``k`` smallest distances
of each query row, updated one library tile at a time.

The k-NN computes a tile of distances (``B`` queries x ``T`` library rows,
small enough to stay in the core's cache) with one matrix product and hands
it here at once, so every distance is read while it is still in cache and
no ``(B, N)`` block ever goes through memory.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from ._common import OPTS, run

__all__ = ['smallest_k_update']


@numba.njit(**OPTS)
def _insert(vals, idx, v, c):  # pragma: no cover - compiled
    # Into the sorted (vals, idx) of length k, dropping the last; among equal
    # values the lower column comes first.
    p = vals.shape[0] - 1
    while p > 0 and (vals[p - 1] > v or (vals[p - 1] == v and idx[p - 1] > c)):
        vals[p] = vals[p - 1]
        idx[p] = idx[p - 1]
        p -= 1
    vals[p] = v
    idx[p] = c


@numba.njit(**OPTS)
def _count_le(a, x):  # pragma: no cover - compiled
    c = np.int32(0)
    for j in range(a.shape[0]):
        c += np.int32(a[j] <= x)
    return c


@numba.njit(**OPTS)
def _bound(gm, k, half):  # pragma: no cover - compiled
    # A value with at least k group minima at or below it, close to the k-th
    # smallest: bisection on the value, each step one vectorised count,
    # stopping once at most 2k minima lie at or below. (A quickselect's
    # unpredictable branches cost more than the whole distance scan.)
    # ``half`` is 0.5 in the tile's dtype: a float literal would make every
    # comparison double precision.
    lo = gm[0]
    hi = gm[0]
    for g in range(gm.shape[0]):
        x = gm[g]
        lo = x if x < lo else lo
        hi = x if x > hi else hi
    for _ in range(24):
        mid = lo + (hi - lo) * half
        if not (lo < mid < hi):
            break
        c = _count_le(gm, mid)
        if c < k:
            lo = mid
        else:
            hi = mid
            if c <= 2 * k:
                break
    return hi


@numba.njit(**OPTS)
def _min_into(x, src, dst):  # pragma: no cover - compiled
    # dst = elementwise min(x, src); dst is not src, so the loop vectorises
    # (in place, ``src[g] = min(x[g], src[g])``, LLVM keeps it scalar).
    for g in range(dst.shape[0]):
        a = x[g]
        b = src[g]
        dst[g] = a if a < b else b


@numba.njit(**OPTS)
def _row_update(row, col0, n_groups, vals, idx, gm, tmp, half):  # pragma: no cover - compiled
    k = vals.shape[0]
    n = row.shape[0]
    # Minima of the strided groups (column g + j * G in group g): the row as
    # (n / G, G), its runs of G folded elementwise into gm and tmp in turn.
    runs = row.reshape(n // n_groups, n_groups)
    n_runs = runs.shape[0]
    gm[:] = runs[0]
    for s in range(1, n_runs):
        if s & 1:
            _min_into(runs[s], gm, tmp)
        else:
            _min_into(runs[s], tmp, gm)
    if n_runs % 2 == 0:
        gm[:] = tmp
    bound = vals[k - 1]
    if bound == np.inf:  # first tile: k minima at or below the bound exist
        bound = _bound(gm, k, half)
    for g in range(n_groups):
        if gm[g] <= bound:
            for s in range(g, n, n_groups):
                v = row[s]
                c = col0 + s
                last = vals[k - 1]
                if v <= bound and (v < last or (v == last and c < idx[k - 1])):
                    _insert(vals, idx, v, c)
            bound = min(bound, vals[k - 1])


@numba.njit(**OPTS)
def _update_serial(tile, col0, n_groups, vals, idx, half):  # pragma: no cover - compiled
    gm = np.empty(n_groups, tile.dtype)
    tmp = np.empty(n_groups, tile.dtype)
    for i in range(tile.shape[0]):
        _row_update(tile[i], col0, n_groups, vals[i], idx[i], gm, tmp, half)


@numba.njit(parallel=True, **OPTS)
def _update_parallel(tile, col0, n_groups, vals, idx, half):  # pragma: no cover - compiled
    for i in numba.prange(tile.shape[0]):
        gm = np.empty(n_groups, tile.dtype)
        tmp = np.empty(n_groups, tile.dtype)
        _row_update(tile[i], col0, n_groups, vals[i], idx[i], gm, tmp, half)


def smallest_k_update(tile: torch.Tensor, col0: int, n_groups: int, vals: torch.Tensor, idx: torch.Tensor) -> None:
    """Merge a tile of distances into each row's running ``k`` smallest.

    Args:
        tile: ``(B, T)`` float32 or float64 distances (finite or +inf, C
            contiguous), column ``c`` of the tile being library row
            ``col0 + c``; ``T`` a multiple of ``n_groups``.
        col0: the library row of the tile's first column.
        n_groups: ``G``, the strided groups the tile is split into (column
            ``g + j * G`` belongs to group ``g``), ``G >= k``.
        vals: ``(B, k)`` the running smallest values, sorted, ``+inf`` before
            the first tile (of at least ``k`` finite entries); updated in place.
        idx: ``(B, k)`` int64 their library rows; updated in place.

    Among equal values the lower library row comes first, so the result does
    not depend on how the library is cut into tiles.

    Per row: the minimum of each group, then only the groups whose minimum
    is at or below the bound are examined, each entry kept by insertion
    into the sorted list. The bound is the running ``k``-th smallest, or on
    the first tile a value with at least ``k`` group minima under it (those
    are ``k`` entries, so the ``k`` smallest lie at or below it).
    """
    t, v, i = tile.detach().numpy(), vals.numpy(), idx.numpy()
    if (t.ndim != 2 or v.shape != i.shape or v.shape[0] != t.shape[0] or not 1 <= v.shape[1] <= n_groups
            or t.shape[1] % n_groups or v.dtype != t.dtype or i.dtype != np.int64):
        raise ValueError(f"smallest_k_update: tile {t.shape} {t.dtype}, {n_groups} groups and running "
                         f"values {v.shape} {v.dtype} / indices {i.shape} {i.dtype} do not fit")
    if not (t.flags.c_contiguous and v.flags.c_contiguous and i.flags.c_contiguous):
        raise ValueError("smallest_k_update: tile, vals and idx must be C-contiguous")
    run(_update_serial, _update_parallel, t.shape[0], t, int(col0), int(n_groups), v, i, t.dtype.type(0.5))
