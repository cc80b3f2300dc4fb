"""Fused CPU kernel (Numba) of the MR8 textons: the maximum responses over
the orientations, the nearest texton and the histogram, in one pass per cell.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from ._common import OPTS, run

__all__ = ['mr8_texton_histograms']


@numba.njit(**OPTS)
def _cell_textons(raw, c, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, resp, best, label, out):
    # pragma: no cover - compiled
    # raw: (B, C, H, W, 2) float view of the packed complex responses; real
    # filter q is part q % 2 of channel q // 2. resp: (D, h * w) scratch, the
    # cell's MR8 responses pixel by pixel; best, label: (h * w,).
    k_count, d_count = textons.shape
    npx = h * w
    for g in range(2, d_count):
        for j in range(npx):
            resp[g, j] = 0.0
    for ch in range(n_oriented // 2):  # |edge| and |bar|: maxima over the orientations
        g0 = 2 + (2 * ch) // n_orient
        g1 = 2 + (2 * ch + 1) // n_orient
        for y in range(h):
            src = raw[c, ch, row0 + y]
            base = y * w
            for x in range(w):
                a = abs(src[col0 + x, 0])
                b = abs(src[col0 + x, 1])
                r0 = resp[g0, base + x]
                resp[g0, base + x] = a if a > r0 else r0
                r1 = resp[g1, base + x]
                resp[g1, base + x] = b if b > r1 else r1
    ch = n_oriented // 2  # the Gaussian (real part) and the LoG (imaginary part), signed
    for y in range(h):
        src = raw[c, ch, row0 + y]
        base = y * w
        for x in range(w):
            resp[0, base + x] = src[col0 + x, 0]
            resp[1, base + x] = src[col0 + x, 1]
    # Nearest texton: argmin_k |t_k|^2 / 2 - r . t_k (|r|^2 is common to all
    # k); a strictly smaller distance replaces, so ties keep the lower k.
    for j in range(npx):
        best[j] = np.inf
    if d_count == 8:  # the default bank (three scales): the dot product unrolled
        for k in range(k_count):
            t0, t1, t2, t3 = textons[k, 0], textons[k, 1], textons[k, 2], textons[k, 3]
            t4, t5, t6, t7 = textons[k, 4], textons[k, 5], textons[k, 6], textons[k, 7]
            hk = half_sq[k]
            for j in range(npx):
                dist = hk - (resp[0, j] * t0 + resp[1, j] * t1 + resp[2, j] * t2 + resp[3, j] * t3
                             + resp[4, j] * t4 + resp[5, j] * t5 + resp[6, j] * t6 + resp[7, j] * t7)
                better = dist < best[j]
                best[j] = dist if better else best[j]
                label[j] = k if better else label[j]
    else:
        for k in range(k_count):
            hk = half_sq[k]
            for j in range(npx):
                dist = hk
                for g in range(d_count):
                    dist -= resp[g, j] * textons[k, g]
                better = dist < best[j]
                best[j] = dist if better else best[j]
                label[j] = k if better else label[j]
    for j in range(npx):
        out[c, label[j]] += 1.0


@numba.njit(**OPTS)
def _textons_serial(raw, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, out):
    # pragma: no cover - compiled
    d = textons.shape[1]
    resp = np.empty((d, h * w), raw.dtype)
    best = np.empty(h * w, raw.dtype)
    label = np.zeros(h * w, np.int32)
    for c in range(out.shape[0]):
        _cell_textons(raw, c, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, resp, best, label, out)


@numba.njit(parallel=True, **OPTS)
def _textons_parallel(raw, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, out):
    # pragma: no cover - compiled
    d = textons.shape[1]
    for c in numba.prange(out.shape[0]):
        resp = np.empty((d, h * w), raw.dtype)
        best = np.empty(h * w, raw.dtype)
        label = np.zeros(h * w, np.int32)
        _cell_textons(raw, c, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, resp, best, label, out)


def mr8_texton_histograms(packed: torch.Tensor, rows: slice, cols: slice, n_oriented: int, n_orient: int,
                          textons: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Texton histograms straight from the packed complex MR8 filter outputs.

    Args:
        packed: ``(B, C, H, W)`` complex; real filter ``q`` of the MR8 bank
            (order of :func:`asas_torch.descriptors.filters.mr8_bank`) is the
            real part (even ``q``) or imaginary part (odd ``q``) of channel
            ``q // 2``. Only ``[rows, cols]`` of each cell is used.
        rows, cols: the cell's pixels inside ``H x W`` (step 1).
        n_oriented: oriented filters (``2 * scales * n_orient``), then the
            Gaussian and the LoG.
        n_orient: orientations per scale.
        textons: ``(k, 2 + 2 * scales)`` centres, in the MR8 response order
            (Gaussian, LoG, max |edge| per scale, max |bar| per scale).

        out: optional contiguous ``(B, k)`` tensor of the input's float
            dtype to write into (a slice of one result buffer: a small result
            allocated between the large FFT temporaries of every sub-batch
            kept glibc from reusing their memory, measured 2.2 GB of RSS for
            2,048 cells instead of 0.5 GB).

    Returns:
        ``(B, k)`` histograms of the nearest texton of each pixel, summing to 1
        (the same as ``texton_histogram(MR8.reduce(responses), textons)``;
        ties go to the lower texton index, as with ``argmin``).
    """
    packed = packed.detach().resolve_conj()
    if not packed.is_contiguous() and packed.transpose(-1, -2).is_contiguous():
        # torch's FFT along the rows leaves them as the fastest axis; a
        # histogram does not care about the pixel order, so read the
        # transpose in place rather than copy (a transposing copy cost more
        # than the whole kernel).
        packed, rows, cols = packed.transpose(-1, -2), cols, rows
    raw = torch.view_as_real(packed.contiguous()).numpy()
    h, w = rows.stop - rows.start, cols.stop - cols.start
    t = textons.detach().to("cpu", torch.float64 if raw.dtype == np.float64 else torch.float32).contiguous().numpy()
    half_sq = (0.5 * (t * t).sum(1)).astype(t.dtype)
    if n_oriented % 2:
        raise ValueError(f"mr8_texton_histograms: expected an even number of oriented filters, got {n_oriented}")
    if out is None:
        out = torch.zeros((raw.shape[0], t.shape[0]), dtype=torch.float64 if raw.dtype == np.float64 else torch.float32)
    if out.shape != (raw.shape[0], t.shape[0]) or not out.is_contiguous() or out.numpy().dtype != raw.dtype:
        raise ValueError(f"mr8_texton_histograms: out must be a contiguous {(raw.shape[0], t.shape[0])} tensor "
                         f"of {raw.dtype}, got {tuple(out.shape)} {out.dtype}")
    counts = out.numpy()
    counts[:] = 0.0
    run(_textons_serial, _textons_parallel, raw.shape[0], raw, rows.start, cols.start, h, w, n_oriented, n_orient,
         t, half_sq, counts)
    counts /= raw.dtype.type(h * w)
    return out
