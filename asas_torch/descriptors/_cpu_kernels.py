"""Fused CPU kernels (Numba) for the per-pixel stages of HOG and GIST.

In eager torch a per-pixel stage is a chain of passes over the whole batch,
each one a trip through memory. HOG's (differences, magnitude, orientation,
bin index, scatter: about ten passes) held it near 40,000 cells/s on two
cores; GIST's (recombining the complex parts of each Gabor response, its
magnitude, the per-cell mean: about a dozen passes and two gathers) took
about half of GIST's time. Each kernel here does its stage in one pass per
cell, compiled by Numba, with the cells spread over the cores. The filtering
itself (GEMMs, FFTs, convolutions) stays in torch.

Threads: a kernel runs on ``torch.get_num_threads()`` cores, and serially
with one thread, so a forked worker (one torch thread) never starts a
thread pool.

HOG: binning without an arctangent. The orientation is folded into [0, 180) by
flipping ``(dx, dy)`` to the upper half-plane; the bin edges are
``beta_k = width / 2 + k * width`` (k = 0 .. n-1) and a folded gradient lies
at or above edge k iff ``cos(beta_k) * dy - sin(beta_k) * dx >= 0`` (the sign
of a 2-D cross product; both angles lie in [0, 180), so the test is exact up
to rounding at the edge itself). With ``T`` the sum of all magnitudes and
``S_k`` the sum of the magnitudes at or above edge k, bin k >= 1 holds
``S_{k-1} - S_k`` and bin 0 (which wraps around 180) holds
``T - S_0 + S_{n-1}``. Every sum is a branch-free reduction the compiler
vectorises, where a per-pixel ``hist[bin] += mag`` would not vectorise. The
sums are kept per cell in the input's dtype and combined in float64.

Borders are replicated (one-sided differences on the edge rows and columns),
exactly as :func:`asas_torch.descriptors.hog._gradients`.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

__all__ = ["orientation_sums", "gabor_mean_magnitudes"]

_OPTS = dict(cache=True, nogil=True, boundscheck=False, error_model="numpy",
             # Reassociation lets the reductions vectorise; no flag that
             # assumes finite values (inputs are checked finite upstream).
             fastmath={"reassoc", "contract", "nsz"})


@numba.njit(**_OPTS)
def _cell_sums(im, cb, sb, dxs, dys, mags, out):  # pragma: no cover - compiled
    m, n = im.shape
    zero = im[0, 0] - im[0, 0]
    for r in range(m):
        r0 = r - 1 if r > 0 else 0
        r1 = r + 1 if r < m - 1 else m - 1
        for c in range(n):
            dys[r, c] = im[r1, c] - im[r0, c]
        dxs[r, 0] = im[r, 1] - im[r, 0]
        for c in range(1, n - 1):
            dxs[r, c] = im[r, c + 1] - im[r, c - 1]
        dxs[r, n - 1] = im[r, n - 1] - im[r, n - 2]
    fx = dxs.reshape(m * n)
    fy = dys.reshape(m * n)
    total = zero
    for j in range(m * n):
        dx = fx[j]
        dy = fy[j]
        mg = math.sqrt(dx * dx + dy * dy)
        flip = (dy < 0) | ((dy == 0) & (dx < 0))
        fx[j] = -dx if flip else dx
        fy[j] = -dy if flip else dy
        mags[j] = mg
        total += mg
    out[0] = total
    for k in range(cb.shape[0]):
        ck = cb[k]
        sk = sb[k]
        s = zero
        for j in range(m * n):
            s += mags[j] if ck * fy[j] - sk * fx[j] >= 0 else zero
        out[k + 1] = s


@numba.njit(**_OPTS)
def _sums_serial(img, cb, sb, out):  # pragma: no cover - compiled
    b, m, n = img.shape
    dxs = np.empty((m, n), img.dtype)
    dys = np.empty((m, n), img.dtype)
    mags = np.empty(m * n, img.dtype)
    for i in range(b):
        _cell_sums(img[i], cb, sb, dxs, dys, mags, out[i])


@numba.njit(parallel=True, **_OPTS)
def _sums_parallel(img, cb, sb, out):  # pragma: no cover - compiled
    b, m, n = img.shape
    for i in numba.prange(b):
        dxs = np.empty((m, n), img.dtype)
        dys = np.empty((m, n), img.dtype)
        mags = np.empty(m * n, img.dtype)
        _cell_sums(img[i], cb, sb, dxs, dys, mags, out[i])


#: Below this many cells the serial kernel is used (thread start-up costs
#: more than it saves).
_PARALLEL_MIN_CELLS = 32


def _run(serial, parallel, n_cells: int, *args) -> None:
    threads = min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)
    if threads > 1 and n_cells >= _PARALLEL_MIN_CELLS:
        numba.set_num_threads(threads)
        parallel(*args)
    else:
        serial(*args)


def orientation_sums(img: torch.Tensor, n_orientations: int) -> torch.Tensor:
    """``(B, m, n)`` CPU images -> ``(B, n_orientations)`` magnitude sums per bin.

    Same definition as the torch path of :mod:`asas_torch.descriptors.hog`
    (replicated borders, centralised bins, bin 0 wrapping around 180 deg,
    a gradient on an edge goes to the upper bin as with ``np.histogram``).
    Runs on ``torch.get_num_threads()`` cores (the serial kernel for one
    thread, so a forked worker never starts a thread pool).
    """
    x = img.detach().contiguous().numpy()
    if x.shape[1] < 2 or x.shape[2] < 2:
        raise ValueError(f"orientation_sums: images must be at least 2x2, got {tuple(x.shape[1:])}")
    width = math.pi / n_orientations
    edges = width / 2 + width * np.arange(n_orientations)
    cb, sb = np.cos(edges).astype(x.dtype), np.sin(edges).astype(x.dtype)
    out = np.empty((x.shape[0], n_orientations + 1), x.dtype)
    _run(_sums_serial, _sums_parallel, x.shape[0], x, cb, sb, out)
    s = out.astype(np.float64)
    total, above = s[:, 0], s[:, 1:]
    hist = np.empty((x.shape[0], n_orientations))
    hist[:, 0] = total - above[:, 0] + above[:, -1]
    hist[:, 1:] = above[:, :-1] - above[:, 1:]
    # Rounding of the differences can leave -1e-8 in an empty bin.
    np.maximum(hist, 0.0, out=hist)
    return torch.from_numpy(hist).to(img.dtype)


# --------------------------------------------------------------------------
# GIST: mean magnitude of the recombined separable Gabor responses
# --------------------------------------------------------------------------


@numba.njit(**_OPTS)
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


@numba.njit(**_OPTS)
def _gabor_serial(prod, w, n, pair_hi, out):  # pragma: no cover - compiled
    for c in range(out.shape[0]):
        _cell_gabor(prod, c, w, n, pair_hi, out)


@numba.njit(parallel=True, **_OPTS)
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
    _run(_gabor_serial, _gabor_parallel, n_cells, x, w, n_orientations, pair_hi, out)
    return torch.from_numpy(out / x.dtype.type(h * w))
