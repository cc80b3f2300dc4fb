"""Fused CPU kernels (Numba) of GIST.

- :func:`gabor_banded_mean_magnitudes`: the whole filtering of one scale,
  :data:`LANES` cells at a time with the vector lanes across them: the
  mirror-padded block, the column pass of each unique orientation's complex
  kernel (only its ``2 r + 1`` taps, where the GEMM form multiplies the
  whole ``h x h`` band matrix), the row pass into the four real products of
  the orientation and of its conjugate partner, and their mean magnitudes.
  No full-size intermediate leaves the core, and the blocks are spread over
  the threads (the GEMM form splits each product over them instead, which
  gained 1.2-1.35x on two cores).
- :func:`gabor_mean_magnitudes`: the mean magnitude of the recombined
  separable Gabor responses of the GEMM path, in one pass per cell.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from ._common import OPTS, chunk, run

__all__ = ['gabor_mean_magnitudes', 'gabor_banded_mean_magnitudes', 'padded_taps']


@numba.njit(**OPTS)
def _cell_gabor(prod, c, bs, n, pair_hi, out):  # pragma: no cover - compiled
    # prod[u, (p, y, cell), (q, x)] = (C_p X_cell T_q)[y, x]; p, q = re, im.
    u_count, rows, w2 = prod.shape
    h = rows // (2 * bs)
    w = w2 // 2
    zero = prod[0, 0, 0] - prod[0, 0, 0]
    for u in range(u_count):
        s = zero
        p = zero
        paired = u >= 1 and u <= pair_hi
        for y in range(h):
            real = prod[u, y * bs + c]  # Cr X [Tr | Ti]
            imag = prod[u, (h + y) * bs + c]  # Ci X [Tr | Ti]
            if paired:  # two loops, so each one is branch-free and vectorises
                for x in range(w):
                    a = real[x] - imag[w + x]
                    b = imag[x] + real[w + x]
                    s += math.sqrt(a * a + b * b)
                    a2 = real[x] + imag[w + x]
                    b2 = imag[x] - real[w + x]
                    p += math.sqrt(a2 * a2 + b2 * b2)
            else:
                for x in range(w):
                    a = real[x] - imag[w + x]
                    b = imag[x] + real[w + x]
                    s += math.sqrt(a * a + b * b)
        out[c, u] = s
        if paired:
            out[c, n - u] = p


@numba.njit(**OPTS)
def _gabor_serial(prod, bs, n, pair_hi, out):  # pragma: no cover - compiled
    for c in range(out.shape[0]):
        _cell_gabor(prod, c, bs, n, pair_hi, out)


@numba.njit(parallel=True, **OPTS)
def _gabor_parallel(prod, bs, n, pair_hi, out):  # pragma: no cover - compiled
    for c in numba.prange(out.shape[0]):
        _cell_gabor(prod, c, bs, n, pair_hi, out)


def gabor_mean_magnitudes(prod: torch.Tensor, n_cells: int, n_orientations: int) -> torch.Tensor:
    """Mean Gabor magnitudes from the products of the separable GIST path.

    Args:
        prod: ``(U, 2 h n_cells, 2 w)``: ``prod[u, (p, y, c), (q, x)]`` is
            ``(C_p X_c T_q)[y, x]``, the column (``C``) and row (``T``)
            correlations of cell ``c``, real (``p, q = 0``) and imaginary
            parts, for the unique orientations ``u = 0 .. n // 2`` (see
            :func:`asas_torch.descriptors.gist._separable_mean_magnitude`).
        n_cells: cells in the block.
        n_orientations: ``n``; orientation ``n - u`` (``0 < u``, ``2u != n``)
            is the conjugate partner of ``u``.

    Returns:
        ``(n_cells, n)`` mean of ``|(Cr X Tr - Ci X Ti) + i (Ci X Tr + Cr X Ti)|``
        for orientation ``u`` and of ``|(Cr X Tr + Ci X Ti) + i (Ci X Tr - Cr X Ti)|``
        for its partner, over each cell.
    """
    x = prod.detach().contiguous().numpy()
    if x.shape[1] % (2 * n_cells) or x.shape[2] % 2:
        raise ValueError(f"gabor_mean_magnitudes: expected (U, 2 h {n_cells}, 2 w) products, got {tuple(x.shape)}")
    h, w = x.shape[1] // (2 * n_cells), x.shape[2] // 2
    pair_hi = (n_orientations - 1) // 2  # partners: u = 1 .. pair_hi
    out = np.zeros((n_cells, n_orientations), x.dtype)
    run(_gabor_serial, _gabor_parallel, n_cells, x, n_cells, n_orientations, pair_hi, out)
    return torch.from_numpy(out / x.dtype.type(h * w))


# --------------------------------------------------------------------------
# The banded path: the filtering itself, LANES cells at a time
# --------------------------------------------------------------------------

#: Cells filtered together: the vector lanes of every loop run across them
#: (value ``l`` of pixel ``(y, x)`` is cell ``l``'s), so each loop covers a
#: whole padded row of all of them, with no remainder across a row's width.
#: 8 float32 (one 256-bit vector) measured faster than 16 (one AVX-512
#: vector: the padded block no longer fits the level-2 cache's share as
#: well) and 32, and than one cell with the lanes along its row (below).
LANES = 8


def padded_taps(taps: int) -> int:
    """The taps a kernel of ``taps`` is filtered with: padded with zero taps
    to a multiple of 4, so that every pass takes four at a time (also the
    cost model's count)."""
    return -(-taps // 4) * 4


@numba.njit(**OPTS)
def _mirror(j, n):  # pragma: no cover - compiled
    # j reflected into [0, n) without repeating the edge, for -n < j < 2 n - 1
    # (descriptors.filters._mirror_index, compiled, for a pad under n).
    if j < 0:
        return -j
    if j >= n:
        return 2 * (n - 1) - j
    return j


@numba.njit(**OPTS)
def _pack(x, c0, r, xp):  # pragma: no cover - compiled
    # xp[yy, xx L + l] = cell c0 + l mirror-padded by r at (yy, xx); past the
    # last cell the last one again (its outputs are not written).
    last = x.shape[0] - 1
    h, w = x.shape[1], x.shape[2]
    for yy in range(h + 2 * r):
        row = _mirror(yy - r, h)
        for xx in range(w + 2 * r):
            col = _mirror(xx - r, w)
            o = xx * LANES
            for lane in range(LANES):
                xp[yy, o + lane] = x[min(c0 + lane, last), row, col]


@numba.njit(**OPTS)
def _column_pass(xp, y, kr, ki, real, zr, zi):  # pragma: no cover - compiled
    # zr + i zi = sum_s (kr[s] + i ki[s]) xp[y + s] over the whole padded
    # row of the LANES cells, taps four at a time (the first group assigns;
    # the kernels come padded with zero taps to a multiple of 4). real: ki =
    # 0, zi not written. (The loop over `groups`, not over `taps` itself: with
    # `range(0, taps, 4)` the compiled passes ran 3-5x slower.)
    taps, wp = kr.shape[0], xp.shape[1]
    groups = taps // 4 * 4
    for s in range(0, groups, 4):
        k0, k1, k2, k3 = kr[s], kr[s + 1], kr[s + 2], kr[s + 3]
        y0 = y + s
        if real:
            for j in range(wp):
                v = k0 * xp[y0, j] + k1 * xp[y0 + 1, j] + k2 * xp[y0 + 2, j] + k3 * xp[y0 + 3, j]
                if s == 0:
                    zr[j] = v
                else:
                    zr[j] += v
        else:
            i0, i1, i2, i3 = ki[s], ki[s + 1], ki[s + 2], ki[s + 3]
            for j in range(wp):
                v0, v1, v2, v3 = xp[y0, j], xp[y0 + 1, j], xp[y0 + 2, j], xp[y0 + 3, j]
                re = k0 * v0 + k1 * v1 + k2 * v2 + k3 * v3
                im = i0 * v0 + i1 * v1 + i2 * v2 + i3 * v3
                if s == 0:
                    zr[j] = re
                    zi[j] = im
                else:
                    zr[j] += re
                    zi[j] += im


@numba.njit(**OPTS)
def _row_pass(zr, zi, tr, ti, kind, a, b, cc, d):  # pragma: no cover - compiled
    # a = zr (x) tr, b = zi (x) ti, cc = zi (x) tr, d = zr (x) ti, with
    # (f (x) t)[j] = sum_s t[s] f[j + s LANES] over the row's outputs of the
    # LANES cells; kind 1: zi = 0 (b, cc not computed), kind 2: ti = 0 (b, d
    # not computed), kind 0: all four. Taps four at a time (a multiple of 4,
    # as in the column pass).
    taps, wl = tr.shape[0], a.shape[0]
    for j in range(wl):
        a[j] = zr[j] * 0
        b[j] = a[j]
        cc[j] = a[j]
        d[j] = a[j]
    groups = taps // 4 * 4
    for s in range(0, groups, 4):
        k0, k1, k2, k3 = tr[s], tr[s + 1], tr[s + 2], tr[s + 3]
        i0, i1, i2, i3 = ti[s], ti[s + 1], ti[s + 2], ti[s + 3]
        o0, o1, o2, o3 = s * LANES, (s + 1) * LANES, (s + 2) * LANES, (s + 3) * LANES
        if kind == 1:
            for j in range(wl):
                v0, v1, v2, v3 = zr[j + o0], zr[j + o1], zr[j + o2], zr[j + o3]
                a[j] += k0 * v0 + k1 * v1 + k2 * v2 + k3 * v3
                d[j] += i0 * v0 + i1 * v1 + i2 * v2 + i3 * v3
        elif kind == 2:
            for j in range(wl):
                a[j] += k0 * zr[j + o0] + k1 * zr[j + o1] + k2 * zr[j + o2] + k3 * zr[j + o3]
                cc[j] += k0 * zi[j + o0] + k1 * zi[j + o1] + k2 * zi[j + o2] + k3 * zi[j + o3]
        else:
            for j in range(wl):
                v0, v1, v2, v3 = zr[j + o0], zr[j + o1], zr[j + o2], zr[j + o3]
                w0, w1, w2, w3 = zi[j + o0], zi[j + o1], zi[j + o2], zi[j + o3]
                a[j] += k0 * v0 + k1 * v1 + k2 * v2 + k3 * v3
                b[j] += i0 * w0 + i1 * w1 + i2 * w2 + i3 * w3
                cc[j] += k0 * w0 + k1 * w1 + k2 * w2 + k3 * w3
                d[j] += i0 * v0 + i1 * v1 + i2 * v2 + i3 * v3


@numba.njit(**OPTS)
def _cells_banded(x, c0, r, colr, coli, rowr, rowi, n, col0_real, last_real, out,
                  xp, zr, zi, a, b, cc, d, sm, sp):  # pragma: no cover - compiled
    # Cells c0 .. c0 + LANES - 1 (those that exist) of one scale.
    h, w = x.shape[1], x.shape[2]
    wl = w * LANES
    _pack(x, c0, r, xp)
    u_count = colr.shape[0]
    scale = 1.0 / (h * w)
    zero = xp[0, 0] * 0
    for u in range(u_count):
        real_col = col0_real and u == 0  # theta = 0: Ci = 0
        real_row = last_real and u == u_count - 1  # theta = 90 deg: Ti = 0
        kind = 1 if real_col else (2 if real_row else 0)
        paired = u >= 1 and 2 * u != n
        for j in range(wl):
            sm[j] = zero
            sp[j] = zero
        if real_col:
            for j in range(zi.shape[0]):
                zi[j] = zero
        for y in range(h):
            # Column pass of row y over every padded column: Z = Cr X + i Ci X;
            # row pass: A = Z_r Tr, B = Z_i Ti, C = Z_i Tr, D = Z_r Ti. The
            # orientation is (A - B) + i (C + D), its partner (A + B) + i (C - D);
            # their magnitudes are summed per pixel and lane over the rows.
            _column_pass(xp, y, colr[u], coli[u], real_col, zr, zi)
            _row_pass(zr, zi, rowr[u], rowi[u], kind, a, b, cc, d)
            if paired:  # two loops, so each one is branch-free and vectorises
                for j in range(wl):
                    p = a[j] - b[j]
                    q = cc[j] + d[j]
                    p2 = a[j] + b[j]
                    q2 = cc[j] - d[j]
                    sm[j] += math.sqrt(p * p + q * q)
                    sp[j] += math.sqrt(p2 * p2 + q2 * q2)
            else:
                for j in range(wl):
                    p = a[j] - b[j]
                    q = cc[j] + d[j]
                    sm[j] += math.sqrt(p * p + q * q)
        for lane in range(min(LANES, out.shape[0] - c0)):
            tm = zero
            tp = zero
            for xx in range(w):
                tm += sm[xx * LANES + lane]
                tp += sp[xx * LANES + lane]
            out[c0 + lane, u] = tm * scale
            if paired:
                out[c0 + lane, n - u] = tp * scale


@numba.njit(**OPTS)
def _banded_buffers(h, w, r, taps, dtype):  # pragma: no cover - compiled
    # The padded block (with the taps' zero padding as more zero rows and
    # columns, read by the zero taps), the column pass's row (zi zeroed: a real column kernel
    # never writes it), the four products and the two sums, a few hundred kB
    # for LANES cells of 50 px.
    pad = taps - 2 * r - 1
    wp, wl = (w + 2 * r + pad) * LANES, w * LANES
    return (np.zeros((h + 2 * r + pad, wp), dtype), np.empty(wp, dtype), np.zeros(wp, dtype),
            np.empty(wl, dtype), np.empty(wl, dtype), np.empty(wl, dtype), np.empty(wl, dtype),
            np.empty(wl, dtype), np.empty(wl, dtype))


@numba.njit(**OPTS)
def _banded_serial(x, r, colr, coli, rowr, rowi, n, col0_real, last_real, out):  # pragma: no cover - compiled
    bufs = _banded_buffers(x.shape[1], x.shape[2], r, colr.shape[1], x.dtype)
    for blk in range((x.shape[0] + LANES - 1) // LANES):
        _cells_banded(x, blk * LANES, r, colr, coli, rowr, rowi, n, col0_real, last_real, out, *bufs)


@numba.njit(parallel=True, **OPTS)
def _banded_parallel(x, r, colr, coli, rowr, rowi, n, col0_real, last_real, out,
                     n_chunks):  # pragma: no cover - compiled
    blocks = (x.shape[0] + LANES - 1) // LANES
    for c in numba.prange(n_chunks):
        start, stop = chunk(c, blocks, n_chunks)
        bufs = _banded_buffers(x.shape[1], x.shape[2], r, colr.shape[1], x.dtype)  # once per chunk
        for blk in range(start, stop):
            _cells_banded(x, blk * LANES, r, colr, coli, rowr, rowi, n, col0_real, last_real, out, *bufs)


def gabor_banded_mean_magnitudes(cells: torch.Tensor, col: np.ndarray, row: np.ndarray, n_orientations: int,
                                 col0_real: bool, last_real: bool) -> torch.Tensor:
    """Mean magnitudes of one scale's complex separable Gabor bank, filtered here.

    The cells go through in blocks of :data:`LANES`, each block mirror-padded
    into one array whose vector lanes run across its cells; per row, the
    column pass of each unique orientation's complex kernel over the padded
    columns and the row pass into the four real products of the orientation
    and of its conjugate partner, only each kernel's ``2 r + 1`` taps (padded
    with zero taps to a multiple of 4); their magnitudes summed. No
    full-size intermediate leaves the core; the blocks are spread over the
    threads.

    Args:
        cells: ``(B, 1, h, w)`` real cells (float32 or float64; computed in
            that dtype), at least ``2 r + 1`` pixels a side.
        col, row: ``(U, 2 r + 1)`` complex column and row kernels of the
            unique orientations ``u = 0 .. n // 2`` (kernel ``u`` is
            ``col[u][:, None] * row[u][None, :]``; orientation ``n - u`` has
            the column kernel of ``u`` and the conjugate row kernel).
        n_orientations: ``n``.
        col0_real, last_real: whether ``col[0]`` and (``n`` even) ``row[-1]``
            are real: their imaginary products are not computed.

    Returns:
        ``(B, n)``: the mean over each cell of ``|g_j * x|``, the
        mirror-padded correlation (scipy ``mode="mirror"``) with kernel ``j``.
    """
    x = cells.detach()[:, 0].contiguous().numpy()
    u, taps = col.shape
    r = taps // 2
    if row.shape != col.shape or taps % 2 == 0 or u != n_orientations // 2 + 1:
        raise ValueError(f"gabor_banded_mean_magnitudes: expected ({n_orientations // 2 + 1}, 2 r + 1) column and "
                         f"row kernels, got {col.shape} and {row.shape}")
    if min(x.shape[1:]) < taps:
        raise ValueError(f"gabor_banded_mean_magnitudes: {x.shape[1]}x{x.shape[2]} cells are smaller than the "
                         f"{taps}-tap kernels")
    dt = x.dtype
    # Zero taps up to a multiple of 4, so that every pass takes four taps at
    # a time: measured 2.7x faster at 7 taps and 1.2-1.4x at 13 and 25 than
    # passes of the last one to three taps (which ran far below the groups'
    # rate), for up to 3 taps' more multiply-adds.
    padded = padded_taps(taps)
    parts = [np.ascontiguousarray(np.pad(v, ((0, 0), (0, padded - taps))), dt)
             for v in (col.real, col.imag, row.real, row.imag)]
    out = np.zeros((x.shape[0], n_orientations), dt)
    if x.shape[0]:
        run(_banded_serial, _banded_parallel, (x.shape[0] + LANES - 1) // LANES, x, r, *parts, n_orientations,
            bool(col0_real), bool(last_real), out, min_cells=2, chunked=True)
    return torch.from_numpy(out)
