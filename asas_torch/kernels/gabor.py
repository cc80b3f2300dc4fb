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
def _cell_gabor(prod, c, w, n, pair_hi, out):  # pragma: no cover - compiled
    u_count, h2, m2 = prod.shape
    h = h2 // 2
    m = m2 // 2
    zero = prod[0, 0, 0] - prod[0, 0, 0]
    x0 = c * w
    for u in range(u_count):
        s = zero
        p = zero
        paired = u >= 1 and u <= pair_hi
        for y in range(h):
            re_r = prod[u, y, x0 : x0 + w]  # Cr Yr
            re_i = prod[u, y, m + x0 : m + x0 + w]  # Cr Yi
            im_r = prod[u, h + y, x0 : x0 + w]  # Ci Yr
            im_i = prod[u, h + y, m + x0 : m + x0 + w]  # Ci Yi
            if paired:  # two loops, so each one is branch-free and vectorises
                for x in range(w):
                    a = re_r[x] - im_i[x]
                    b = im_r[x] + re_i[x]
                    s += math.sqrt(a * a + b * b)
                    a2 = re_r[x] + im_i[x]
                    b2 = im_r[x] - re_i[x]
                    p += math.sqrt(a2 * a2 + b2 * b2)
            else:
                for x in range(w):
                    a = re_r[x] - im_i[x]
                    b = im_r[x] + re_i[x]
                    s += math.sqrt(a * a + b * b)
        out[c, u] = s
        if paired:
            out[c, n - u] = p


@numba.njit(**OPTS)
def _gabor_serial(prod, w, n, pair_hi, out):  # pragma: no cover - compiled
    for c in range(out.shape[0]):
        _cell_gabor(prod, c, w, n, pair_hi, out)


@numba.njit(parallel=True, **OPTS)
def _gabor_parallel(prod, w, n, pair_hi, out):  # pragma: no cover - compiled
    for c in numba.prange(out.shape[0]):
        _cell_gabor(prod, c, w, n, pair_hi, out)


def gabor_mean_magnitudes(prod: torch.Tensor, n_cells: int, w: int, n_orientations: int) -> torch.Tensor:
    """Mean Gabor magnitudes from the column pass of the separable GIST path.

    Args:
        prod: ``(U, 2h, 2 n_cells w)`` products ``[[Cr Yr, Cr Yi], [Ci Yr, Ci Yi]]``
            of the unique orientations ``u = 0 .. n // 2`` (see
            :func:`asas_torch.descriptors.gist._separable_mean_magnitude`).
        n_cells, w: cells in the block and their width.
        n_orientations: ``n``; orientation ``n - u`` (``0 < u``, ``2u != n``)
            is the conjugate partner of ``u``.

    Returns:
        ``(n_cells, n)`` mean of ``|(Cr Yr - Ci Yi) + i (Ci Yr + Cr Yi)|`` for
        orientation ``u`` and of ``|(Cr Yr + Ci Yi) + i (Ci Yr - Cr Yi)|`` for
        its partner, over each cell.
    """
    x = prod.detach().contiguous().numpy()
    h = x.shape[1] // 2
    if x.shape[2] != 2 * n_cells * w:
        raise ValueError(f"gabor_mean_magnitudes: expected {2 * n_cells * w} columns, got {x.shape[2]}")
    pair_hi = (n_orientations - 1) // 2  # partners: u = 1 .. pair_hi
    out = np.zeros((n_cells, n_orientations), x.dtype)
    run(_gabor_serial, _gabor_parallel, n_cells, x, w, n_orientations, pair_hi, out)
    return torch.from_numpy(out / x.dtype.type(h * w))
