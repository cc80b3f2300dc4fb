"""Fused CPU kernels (Numba) of GIST.

- :func:`gabor_banded_mean_magnitudes`: the whole filtering of one scale per
  cell, while the cell is in cache: the mirror-padded cell, the column pass
  of each unique orientation's complex kernel (only its ``2 r + 1`` taps,
  where the GEMM form multiplies the whole ``h x h`` band matrix), the row
  pass into the four real products of the orientation and of its conjugate
  partner, and their mean magnitudes. No full-size intermediate leaves the
  core, and the cells are spread over the threads (the GEMM form splits
  each product over them instead, which gained 1.2-1.35x on two cores).
- :func:`gabor_mean_magnitudes`: the mean magnitude of the recombined
  separable Gabor responses of the GEMM path, in one pass per cell.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from ._common import OPTS, run

__all__ = ['gabor_mean_magnitudes', 'gabor_banded_mean_magnitudes']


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
# The banded path: the filtering itself, per cell
# --------------------------------------------------------------------------

#: Row widths are rounded up to this many values (the AVX2 float vector), so
#: the compiled loops run on whole vectors (measured a little faster than the
#: exact widths, within the noise); the extra columns are zeros in, ignored out.
_LANES = 8


@numba.njit(**OPTS)
def _column_pass(xp, y, kr, ki, complex_kernel, zr, zi):  # pragma: no cover - compiled
    # zr[x] + i zi[x] = sum_s (kr[s] + i ki[s]) xp[y + s, x] over the padded
    # row; taps four at a time, so each output is loaded and stored once
    # per four taps. (xp indexed as 2-D: the same loops over flat offsets
    # did not vectorise, 6x slower.)
    taps, wpe = kr.shape[0], xp.shape[1]
    groups = taps // 4 * 4
    for s in range(0, groups, 4):
        k0, k1, k2, k3 = kr[s], kr[s + 1], kr[s + 2], kr[s + 3]
        y0 = y + s
        if complex_kernel:
            i0, i1, i2, i3 = ki[s], ki[s + 1], ki[s + 2], ki[s + 3]
            for x in range(wpe):
                v0, v1, v2, v3 = xp[y0, x], xp[y0 + 1, x], xp[y0 + 2, x], xp[y0 + 3, x]
                re = k0 * v0 + k1 * v1 + k2 * v2 + k3 * v3
                im = i0 * v0 + i1 * v1 + i2 * v2 + i3 * v3
                if s == 0:
                    zr[x] = re
                    zi[x] = im
                else:
                    zr[x] += re
                    zi[x] += im
        else:
            for x in range(wpe):
                re = k0 * xp[y0, x] + k1 * xp[y0 + 1, x] + k2 * xp[y0 + 2, x] + k3 * xp[y0 + 3, x]
                if s == 0:
                    zr[x] = re
                else:
                    zr[x] += re
    for s in range(groups, taps):
        k0, i0 = kr[s], ki[s]
        y0 = y + s
        for x in range(wpe):
            v = xp[y0, x]
            if s == 0:
                zr[x] = k0 * v
                zi[x] = i0 * v
            else:
                zr[x] += k0 * v
                zi[x] += i0 * v


@numba.njit(**OPTS)
def _row_pass(zr, zi, kr, ki, we, a, b, cc, d, kind):  # pragma: no cover - compiled
    # a = zr (x) kr, b = zi (x) ki, cc = zi (x) kr, d = zr (x) ki, with
    # (f (x) k)[x] = sum_s k[s] f[x + s]; kind 1: zi = 0 (b, cc not
    # computed), kind 2: ki = 0 (b, d not computed), kind 0: all four.
    for x in range(we):
        a[x] = zr[x] * 0
        b[x] = a[x]
        cc[x] = a[x]
        d[x] = a[x]
    taps = kr.shape[0]
    pairs = taps // 2 * 2
    for s in range(0, pairs, 2):  # taps two at a time: half the loads and stores of the outputs
        k0, k1, i0, i1 = kr[s], kr[s + 1], ki[s], ki[s + 1]
        if kind == 1:
            for x in range(we):
                v0, v1 = zr[x + s], zr[x + s + 1]
                a[x] += k0 * v0 + k1 * v1
                d[x] += i0 * v0 + i1 * v1
        elif kind == 2:
            for x in range(we):
                a[x] += k0 * zr[x + s] + k1 * zr[x + s + 1]
                cc[x] += k0 * zi[x + s] + k1 * zi[x + s + 1]
        else:
            for x in range(we):
                v0, v1 = zr[x + s], zr[x + s + 1]
                w0, w1 = zi[x + s], zi[x + s + 1]
                a[x] += k0 * v0 + k1 * v1
                b[x] += i0 * w0 + i1 * w1
                cc[x] += k0 * w0 + k1 * w1
                d[x] += i0 * v0 + i1 * v1
    for s in range(pairs, taps):
        k0, i0 = kr[s], ki[s]
        for x in range(we):
            vr = zr[x + s]
            vi = zi[x + s]
            a[x] += k0 * vr
            b[x] += i0 * vi
            cc[x] += k0 * vi
            d[x] += i0 * vr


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
def _cell_banded(x, c, r, colr, coli, rowr, rowi, n, col0_real, last_real, out,
                 xp, zr, zi, a, b, cc, d):  # pragma: no cover - compiled
    h, w = x.shape[1], x.shape[2]
    wpe = xp.shape[1]  # padded row, rounded up
    we = a.shape[0]  # row-pass outputs per row, rounded up
    zero = x[c, 0, 0] - x[c, 0, 0]
    for yy in range(h + 2 * r):  # the cell, mirror-padded by r; zeros beyond
        row = _mirror(yy - r, h)
        for xx in range(w + 2 * r):
            xp[yy, xx] = x[c, row, _mirror(xx - r, w)]
        for xx in range(w + 2 * r, wpe):
            xp[yy, xx] = zero
    u_count = colr.shape[0]
    scale = 1.0 / (h * w)
    for u in range(u_count):
        real_col = col0_real and u == 0  # theta = 0: Ci = 0
        real_row = last_real and u == u_count - 1  # theta = 90 deg: Ti = 0
        kind = 1 if real_col else (2 if real_row else 0)
        paired = u >= 1 and 2 * u != n
        sm = zero
        sp = zero
        for y in range(h):
            # Column pass of row y over every padded column: Z = Cr X + i Ci X;
            # row pass: A = Z_r Tr, B = Z_i Ti, C = Z_i Tr, D = Z_r Ti. The
            # orientation is (A - B) + i (C + D), its partner (A + B) + i (C - D).
            _column_pass(xp, y, colr[u], coli[u], not real_col, zr, zi)
            _row_pass(zr, zi, rowr[u], rowi[u], we, a, b, cc, d, kind)
            if paired:  # two loops, so each one is branch-free and vectorises
                for j in range(w):
                    p = a[j] - b[j]
                    q = cc[j] + d[j]
                    p2 = a[j] + b[j]
                    q2 = cc[j] - d[j]
                    sm += math.sqrt(p * p + q * q)
                    sp += math.sqrt(p2 * p2 + q2 * q2)
            else:
                for j in range(w):
                    p = a[j] - b[j]
                    q = cc[j] + d[j]
                    sm += math.sqrt(p * p + q * q)
        out[c, u] = sm * scale
        if paired:
            out[c, n - u] = sp * scale


@numba.njit(**OPTS)
def banded_widths(w, r):  # pragma: no cover - compiled
    """``(we, wpe)``: the row pass's outputs per row and the padded row of
    ``w``-pixel rows and radius ``r``, rounded up to whole vectors (what the
    kernel computes; also called from Python by the cost model)."""
    we = (w + _LANES - 1) // _LANES * _LANES
    return we, (we + 2 * r + _LANES - 1) // _LANES * _LANES


@numba.njit(**OPTS)
def _banded_buffers(h, w, r, dtype):  # pragma: no cover - compiled
    we, wpe = banded_widths(w, r)
    return (np.empty((h + 2 * r, wpe), dtype), np.empty(wpe, dtype), np.zeros(wpe, dtype),
            np.empty(we, dtype), np.empty(we, dtype), np.empty(we, dtype), np.empty(we, dtype))


@numba.njit(**OPTS)
def _banded_serial(x, r, colr, coli, rowr, rowi, n, col0_real, last_real, out):  # pragma: no cover - compiled
    xp, zr, zi, a, b, cc, d = _banded_buffers(x.shape[1], x.shape[2], r, x.dtype)
    for c in range(x.shape[0]):
        _cell_banded(x, c, r, colr, coli, rowr, rowi, n, col0_real, last_real, out, xp, zr, zi, a, b, cc, d)


@numba.njit(parallel=True, **OPTS)
def _banded_parallel(x, r, colr, coli, rowr, rowi, n, col0_real, last_real, out):  # pragma: no cover - compiled
    for c in numba.prange(x.shape[0]):
        xp, zr, zi, a, b, cc, d = _banded_buffers(x.shape[1], x.shape[2], r, x.dtype)  # a few kB, per cell
        _cell_banded(x, c, r, colr, coli, rowr, rowi, n, col0_real, last_real, out, xp, zr, zi, a, b, cc, d)


def gabor_banded_mean_magnitudes(cells: torch.Tensor, col: np.ndarray, row: np.ndarray, n_orientations: int,
                                 col0_real: bool, last_real: bool) -> torch.Tensor:
    """Mean magnitudes of one scale's complex separable Gabor bank, filtered here.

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
    parts = [np.ascontiguousarray(v, dt) for v in (col.real, col.imag, row.real, row.imag)]
    out = np.zeros((x.shape[0], n_orientations), dt)
    run(_banded_serial, _banded_parallel, x.shape[0], x, r, *parts, n_orientations, bool(col0_real),
        bool(last_real), out)
    return torch.from_numpy(out)
