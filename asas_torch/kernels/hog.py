"""Fused CPU kernels (Numba) for the per-pixel stages of HOG, GIST and the
MR8 textons, and for the k-nearest selection of the k-NN classifier.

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
from functools import lru_cache

import numba
import numpy as np
import torch

from ._common import OPTS, run

__all__ = ["hog_histograms"]


@numba.njit(**OPTS)
def _sub(a, b, out):  # pragma: no cover - compiled
    for j in range(out.shape[0]):
        out[j] = a[j] - b[j]


@numba.njit(**OPTS)
def _cell_hist(f, n, cb, sb, dxs, dys, mags, dst, scale):  # pragma: no cover - compiled
    # One image, flat (m * n,) with rows of n -> dst[:K] = its K bins times
    # ``scale``. dxs, dys, mags: flat scratch of at least m * n.
    # The differences run over the whole image through shifted views, every
    # index a bare loop counter: an index like ``j - n`` makes Numba check
    # for negative (wrap-around) indices on each access, which kept this
    # pass scalar and three times slower.
    npx = f.shape[0]
    m = npx // n
    zero = f[0] - f[0]
    if m > 2:
        _sub(f[2 * n :], f[: npx - 2 * n], dys[n : npx - n])
    _sub(f[n : 2 * n], f[:n], dys[:n])  # replicated borders: one-sided
    _sub(f[npx - n : npx], f[npx - 2 * n : npx - n], dys[npx - n : npx])
    if n > 2:
        _sub(f[2:], f[: npx - 2], dxs[1 : npx - 1])  # row ends are fixed below
    for r in range(m):
        e = r * n
        dxs[e] = f[e + 1] - f[e]
        dxs[e + n - 1] = f[e + n - 1] - f[e + n - 2]
    total = zero
    for j in range(npx):
        dx = dxs[j]
        dy = dys[j]
        mg = math.sqrt(dx * dx + dy * dy)
        flip = (dy < 0) | ((dy == 0) & (dx < 0))
        dxs[j] = -dx if flip else dx
        dys[j] = -dy if flip else dy
        mags[j] = mg
        total += mg
    # S_k into dst[k]: four edges per pass over the pixels (a third faster
    # than one per pass: the pixels are read from memory half as often).
    k_count = cb.shape[0]
    k4 = k_count - k_count % 4
    for k in range(0, k4, 4):
        c0, c1, c2, c3 = cb[k], cb[k + 1], cb[k + 2], cb[k + 3]
        s0, s1, s2, s3 = sb[k], sb[k + 1], sb[k + 2], sb[k + 3]
        a0 = zero
        a1 = zero
        a2 = zero
        a3 = zero
        for j in range(npx):
            dy = dys[j]
            dx = dxs[j]
            mg = mags[j]
            a0 += mg if c0 * dy - s0 * dx >= 0 else zero
            a1 += mg if c1 * dy - s1 * dx >= 0 else zero
            a2 += mg if c2 * dy - s2 * dx >= 0 else zero
            a3 += mg if c3 * dy - s3 * dx >= 0 else zero
        dst[k], dst[k + 1], dst[k + 2], dst[k + 3] = a0, a1, a2, a3
    for k in range(k4, k_count):
        ck = cb[k]
        sk = sb[k]
        a0 = zero
        for j in range(npx):
            a0 += mags[j] if ck * dys[j] - sk * dxs[j] >= 0 else zero
        dst[k] = a0
    # Bin k = S_{k-1} - S_k, in place from the top (float64: the difference
    # of two sums; rounding can leave -1e-8 in an empty bin); bin 0 wraps.
    first = float(dst[0])
    last = float(dst[k_count - 1])
    for k in range(k_count - 1, 0, -1):
        dst[k] = max(float(dst[k - 1]) - float(dst[k]), 0.0) * scale
    dst[0] = max(float(total) - first + last, 0.0) * scale


@numba.njit(**OPTS)
def _hog_serial(imgs, widths, cb, sb, scales, out):  # pragma: no cover - compiled
    # imgs: S flat (B, m_s * n_s) images, rows of widths[s].
    size = 0
    for s in range(len(imgs)):
        size = max(size, imgs[s].shape[1])
    dxs = np.empty(size, imgs[0].dtype)
    dys = np.empty(size, imgs[0].dtype)
    mags = np.empty(size, imgs[0].dtype)
    for i in range(out.shape[0]):
        for s in range(len(imgs)):
            _cell_hist(imgs[s][i], widths[s], cb, sb, dxs, dys, mags, out[i, s], scales[s])


@numba.njit(parallel=True, **OPTS)
def _hog_parallel(imgs, widths, cb, sb, scales, out):  # pragma: no cover - compiled
    size = 0
    for s in range(len(imgs)):
        size = max(size, imgs[s].shape[1])
    for i in numba.prange(out.shape[0]):
        dxs = np.empty(size, imgs[0].dtype)
        dys = np.empty(size, imgs[0].dtype)
        mags = np.empty(size, imgs[0].dtype)
        for s in range(len(imgs)):
            _cell_hist(imgs[s][i], widths[s], cb, sb, dxs, dys, mags, out[i, s], scales[s])



@lru_cache(maxsize=16)
def _edges(n_orientations: int, dtype: str):
    width = math.pi / n_orientations
    edges = width / 2 + width * np.arange(n_orientations)
    return np.cos(edges).astype(dtype), np.sin(edges).astype(dtype)


def hog_histograms(images, n_orientations: int, scales) -> torch.Tensor:
    """Orientation histograms of several images per cell, in one call.

    Args:
        images: ``S`` CPU tensors ``(B, m_s, n_s)`` of one float dtype (the
            cells at each HOG scale), each at least 2x2.
        n_orientations: bins ``K``.
        scales: ``S`` factors applied to each image's bins (``1 / (m_s n_s)``
            for the per-pixel mean, 1 for the sum).

    Returns:
        ``(B, S, K)`` magnitude sums per bin (times the factor), in the
        images' dtype. Same definition as the torch path of
        :mod:`asas_torch.descriptors.hog` (replicated borders, centralised
        bins, bin 0 wrapping around 180 deg, a gradient on an edge goes to
        the upper bin as with ``np.histogram``).
    """
    arrays = tuple(np.ascontiguousarray(t.detach().numpy()) for t in images)
    if not arrays:
        raise ValueError("hog_histograms: no images given")
    if len({a.dtype for a in arrays}) != 1 or len({a.shape[0] for a in arrays}) != 1:
        raise ValueError(f"hog_histograms: images must share dtype and batch size, got "
                         f"{[(a.dtype, a.shape) for a in arrays]}")
    if any(a.shape[1] < 2 or a.shape[2] < 2 for a in arrays):
        raise ValueError(f"hog_histograms: images must be at least 2x2, got {[a.shape[1:] for a in arrays]}")
    dtype = arrays[0].dtype
    cb, sb = _edges(n_orientations, dtype.str)
    factors = np.asarray(scales, dtype=np.float64)
    out = np.empty((arrays[0].shape[0], len(arrays), n_orientations), dtype)
    widths = np.asarray([a.shape[2] for a in arrays], dtype=np.int64)
    flat = tuple(a.reshape(a.shape[0], -1) for a in arrays)
    run(_hog_serial, _hog_parallel, out.shape[0], flat, widths, cb, sb, factors, out)
    return torch.from_numpy(out)
