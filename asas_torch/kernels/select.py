"""Fused CPU kernel (Numba) of the k-NN: the running ``k`` smallest distances
of each query row, updated one library tile at a time.

The k-NN computes a tile of distances (``B`` queries x ``T`` library rows,
small enough to stay in the core's cache) with one matrix product and hands
it here at once, so every distance is read while it is still in cache and
no ``(B, N)`` block ever goes through memory.

The int8 path of the k-NN (:mod:`asas_torch.classify.knn_tiles`) hands a
tile of int8 products instead: :func:`lower_bound_update` turns it into
lower bounds of the distances (in the pass that takes the group minima) and
merges those the same way; :func:`nearest_candidates` then ranks each
query's candidates by their direct distances.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from ._common import OPTS, run

__all__ = ['smallest_k_update', 'lower_bound_update', 'nearest_candidates']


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
def _scan_groups(row, col0, n_groups, vals, idx, gm, half):  # pragma: no cover - compiled
    # The entries of the groups whose minimum (gm) is at or below the bound,
    # each kept by insertion into the sorted running k smallest.
    k = vals.shape[0]
    n = row.shape[0]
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
def _row_update(row, col0, n_groups, vals, idx, gm, tmp, half):  # pragma: no cover - compiled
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
    _scan_groups(row, col0, n_groups, vals, idx, gm, half)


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


@numba.njit(**OPTS)
def _lower_bound_row(prod, c, q_norm, q_err, scale, err, norm, sq, row, gm, n_groups):  # pragma: no cover - compiled
    # One query's int32 product row into lower bounds of |l'|^2 - 2 q'.l'
    # (the notation of lower_bound_update), written to ``row``, with the
    # minima of the strided groups in the same pass.
    two = np.float32(2.0)
    gm[:] = np.inf
    for o in range(0, row.shape[0], n_groups):
        p, r = prod[o:o + n_groups], row[o:o + n_groups]
        s_, e_, l_, q_ = scale[o:o + n_groups], err[o:o + n_groups], norm[o:o + n_groups], sq[o:o + n_groups]
        for j in range(n_groups):
            x = q_[j] - two * (c * s_[j] * np.float32(p[j]) + q_norm * e_[j] + q_err * l_[j])
            r[j] = x
            g = gm[j]
            gm[j] = x if x < g else g


@numba.njit(**OPTS)
def _bounds_serial(prod, col0, n_groups, c, q_norm, q_err, scale, err, norm, sq, vals, idx, half):  # pragma: no cover - compiled
    gm = np.empty(n_groups, np.float32)
    row = np.empty(prod.shape[1], np.float32)
    for i in range(prod.shape[0]):
        _lower_bound_row(prod[i], c[i], q_norm[i], q_err[i], scale, err, norm, sq, row, gm, n_groups)
        _scan_groups(row, col0, n_groups, vals[i], idx[i], gm, half)


@numba.njit(parallel=True, **OPTS)
def _bounds_parallel(prod, col0, n_groups, c, q_norm, q_err, scale, err, norm, sq, vals, idx, half):  # pragma: no cover - compiled
    for i in numba.prange(prod.shape[0]):
        gm = np.empty(n_groups, np.float32)
        row = np.empty(prod.shape[1], np.float32)
        _lower_bound_row(prod[i], c[i], q_norm[i], q_err[i], scale, err, norm, sq, row, gm, n_groups)
        _scan_groups(row, col0, n_groups, vals[i], idx[i], gm, half)


def lower_bound_update(prod: torch.Tensor, col0: int, n_groups: int, queries: tuple, library: tuple,
                       vals: torch.Tensor, idx: torch.Tensor) -> None:
    """Merge a tile of int8 distance products, as lower bounds of the
    distances, into each row's running ``K'`` smallest.

    Queries ``q'`` and library rows ``l'`` (both centred) are stored as
    ``q' = c a + e_q`` and ``l' = s b + e_l`` with int8 ``a`` and ``b``;
    ``prod`` holds ``a . b`` exactly. Since ``q'.l' - c s (a . b) = q'.e_l +
    e_q.(s b)``, Cauchy-Schwarz gives the lower bound
    ``|l'|^2 - 2 (c s (a . b) + |q'| |e_l| + |e_q| |s b|)`` of
    ``|l'|^2 - 2 q'.l'`` (the squared distance less ``|q'|^2``), which is
    what is merged (as :func:`smallest_k_update` merges distances).

    Args:
        prod: ``(B, T)`` int32 products (C contiguous), column ``j`` being
            library row ``col0 + j``; ``T`` a multiple of ``n_groups``.
        col0, n_groups: as for :func:`smallest_k_update` (``G >= K'``).
        queries: ``(c, |q'|, |e_q|)``, three ``(B,)`` float32 tensors.
        library: ``(s, |e_l|, |s b|, |l'|^2)`` of the tile's columns, four
            ``(T,)`` float32 tensors (padding columns: ``|l'|^2`` = +inf,
            the others 0).
        vals, idx: ``(B, K')`` float32 / int64 running smallest bounds
            and their library rows, as for :func:`smallest_k_update`.
    """
    p, v, i = prod.numpy(), vals.numpy(), idx.numpy()
    qs = [t.numpy() for t in queries]
    ls = [t.numpy() for t in library]
    if (p.ndim != 2 or p.dtype != np.int32 or v.shape != i.shape or v.shape[0] != p.shape[0]
            or not 1 <= v.shape[1] <= n_groups or p.shape[1] % n_groups or v.dtype != np.float32
            or i.dtype != np.int64 or any(q.shape != (p.shape[0],) or q.dtype != np.float32 for q in qs)
            or any(x.shape != (p.shape[1],) or x.dtype != np.float32 for x in ls) or len(qs) != 3 or len(ls) != 4):
        raise ValueError(f"lower_bound_update: products {p.shape} {p.dtype}, {n_groups} groups, running values "
                         f"{v.shape} {v.dtype} / indices {i.shape} {i.dtype} and the query / library terms do not fit")
    if not (p.flags.c_contiguous and v.flags.c_contiguous and i.flags.c_contiguous):
        raise ValueError("lower_bound_update: products, vals and idx must be C-contiguous")
    run(_bounds_serial, _bounds_parallel, p.shape[0], p, int(col0), int(n_groups), *qs, *ls, v, i, np.float32(0.5))


@numba.njit(**OPTS)
def _nearest_of(lib, q, cand, d2, out):  # pragma: no cover - compiled
    k = d2.shape[0]
    for j in range(k):
        d2[j] = np.inf
        out[j] = np.iinfo(np.int64).max
    for j in range(cand.shape[0]):
        c = cand[j]
        s = np.float32(0.0)
        for t in range(q.shape[0]):
            x = lib[c, t] - q[t]
            s += x * x
        if s < d2[k - 1] or (s == d2[k - 1] and c < out[k - 1]):
            _insert(d2, out, s, c)


@numba.njit(**OPTS)
def _nearest_serial(lib, q, cand, d2, out):  # pragma: no cover - compiled
    for i in range(q.shape[0]):
        _nearest_of(lib, q[i], cand[i], d2[i], out[i])


@numba.njit(parallel=True, **OPTS)
def _nearest_parallel(lib, q, cand, d2, out):  # pragma: no cover - compiled
    for i in numba.prange(q.shape[0]):
        _nearest_of(lib, q[i], cand[i], d2[i], out[i])


def nearest_candidates(library: torch.Tensor, queries: torch.Tensor, cand: torch.Tensor,
                       d2: torch.Tensor, out: torch.Tensor) -> None:
    """Each query's ``k`` nearest among its candidate rows, by the direct
    squared distance ``|q - l|^2`` (float32), sorted; among equal distances
    the lower row first.

    Args:
        library: ``(N, D)`` float32; queries: ``(B, D)`` float32.
        cand: ``(B, K')`` int64 candidate rows of each query (distinct).
        d2, out: ``(B, k)`` float32 / int64 outputs, ``k <= K'``.
    """
    lib, q, c, d, o = (t.numpy() for t in (library, queries, cand, d2, out))
    if (lib.ndim != 2 or q.ndim != 2 or q.shape[1] != lib.shape[1] or c.shape[0] != q.shape[0]
            or d.shape != o.shape or d.shape[0] != q.shape[0] or not 1 <= d.shape[1] <= c.shape[1]
            or lib.dtype != np.float32 or q.dtype != np.float32 or d.dtype != np.float32
            or c.dtype != np.int64 or o.dtype != np.int64):
        raise ValueError(f"nearest_candidates: library {lib.shape} {lib.dtype}, queries {q.shape} {q.dtype}, "
                         f"candidates {c.shape} {c.dtype} and outputs {d.shape} / {o.shape} do not fit")
    if not all(a.flags.c_contiguous for a in (lib, q, c, d, o)):
        raise ValueError("nearest_candidates: every array must be C-contiguous")
    if c.size and (c.min() < 0 or c.max() >= lib.shape[0]):
        raise ValueError(f"nearest_candidates: candidate rows must lie in [0, {lib.shape[0]}), "
                         f"got {c.min()} to {c.max()}")
    run(_nearest_serial, _nearest_parallel, q.shape[0], lib, q, c, d, o)
