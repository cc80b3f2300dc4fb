"""Fused CPU kernel for HOG's per-pixel stage (gradients, magnitude, binning).

In eager torch the per-pixel stage is about ten passes over the batch
(differences, magnitude, orientation, bin index, scatter), each one a trip
through memory; on two cores that stage alone held HOG near 40,000 cells/s.
This kernel does it in one pass per cell with the cell's intermediates in the
L1 cache, compiled by Numba, with the cells spread over the cores.

Binning without an arctangent. The orientation is folded into [0, 180) by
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

__all__ = ["orientation_sums"]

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
    threads = min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)
    if threads > 1 and x.shape[0] >= _PARALLEL_MIN_CELLS:
        numba.set_num_threads(threads)
        _sums_parallel(x, cb, sb, out)
    else:
        _sums_serial(x, cb, sb, out)
    s = out.astype(np.float64)
    total, above = s[:, 0], s[:, 1:]
    hist = np.empty((x.shape[0], n_orientations))
    hist[:, 0] = total - above[:, 0] + above[:, -1]
    hist[:, 1:] = above[:, :-1] - above[:, 1:]
    # Rounding of the differences can leave -1e-8 in an empty bin.
    np.maximum(hist, 0.0, out=hist)
    return torch.from_numpy(hist).to(img.dtype)
