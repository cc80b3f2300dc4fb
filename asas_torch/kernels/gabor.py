"""Fused CPU kernel (Numba) of GIST: the mean magnitude of the recombined
separable Gabor responses, in one pass per cell.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from ._common import OPTS, run

__all__ = ['gabor_mean_magnitudes']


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
