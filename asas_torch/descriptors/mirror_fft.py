"""FFT correlation over the mirror period, each transform read four ways.

A cell mirror-padded without repeating its edge (torch ``"reflect"``, scipy
``mode="mirror"``), extended to the whole plane, is periodic with period
``P = 2 (h - 1)`` by ``Q = 2 (w - 1)`` and even about row 0 and column 0.
Its circular correlation ``c`` with a kernel ``k`` at size ``P x Q`` is the
mirror-padded correlation exactly (no padding to a larger FFT size), and,
``e`` being even, ``c`` read at mirrored positions gives the responses to
the mirrored kernels::

    c(-i, j) = (e * k(-s, t))(i, j)     c(i, -j) = (e * k(s, -t))(i, j)
    c(-i, -j) = (e * k(-s, -t))(i, j)   (``*``: correlation, ``s, t`` the row and column offsets)

So one real transform gives the responses to every filter in the span of
``k`` and its three mirror images. In the MR8 bank the filter at angle
``pi - a`` is the mirror image of the one at ``a``, and edges are odd and bars
even: the 38 filters take 14 real transforms (:meth:`MR8.mirror_groups
<asas_torch.descriptors.textons.MR8.mirror_groups>`), packed in pairs into 7
complex ones of 98 x 98 for a 50 x 50 cell, instead of 19 of 100 x 100
(measured 3.8-5x less time in the inverse FFTs, one thread).
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
import torch
import torch.nn.functional as F

from .filters import FFTBank, circular_correlate

__all__ = ["MirrorBank", "mirror_period_size", "correlate_mirror_packed", "mirror_responses"]

#: The four views of a transform, as (row flip, column flip).
_VIEWS = ((False, False), (True, False), (False, True), (True, True))


def mirror_period_size(h: int, w: int) -> tuple[int, int]:
    """``(2 (h - 1), 2 (w - 1))``: the period of an ``h x w`` cell's mirror extension."""
    return 2 * (h - 1), 2 * (w - 1)


def _view_weights(f: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Weights ``w`` (4,) with ``f = sum_v w_v view_v(k)``, as few non-zero as possible."""
    views = np.stack([k[:: -1 if rf else 1, :: -1 if cf else 1] for rf, cf in _VIEWS]).reshape(4, -1)
    target = f.ravel()
    for n in range(1, 5):
        for subset in combinations(range(4), n):
            a = views[list(subset)].T
            w = np.linalg.lstsq(a, target, rcond=None)[0]
            snapped = np.round(w * 4) / 4  # the weights are +-1, 1/2 or 1/4: make them exact
            w = np.where(np.abs(w - snapped) < 1e-9, snapped, w)
            if np.linalg.norm(a @ w - target) <= 1e-9 * np.linalg.norm(target):
                full = np.zeros(4)
                full[list(subset)] = w
                return full
    raise ValueError("MirrorBank: a filter is not in the span of its transform's kernel and its mirror images")


class MirrorBank:
    """A real filter bank grouped into transforms over the mirror period.

    Args:
        kernels: ``(K, k, k)`` real kernels (odd ``k``).
        groups: one ``(summed, mirrored)`` pair of kernel-index lists per
            real transform: its kernel is the sum of the ``summed`` kernels,
            and each of ``summed + mirrored`` is read from it, so each must be
            a combination of that kernel and its mirror images (checked).
        size: the mirror period ``(P, Q)`` of the cells (:func:`mirror_period_size`).

    Attributes:
        fft: the :class:`FFTBank` of the transforms (two per complex channel).
        transform: ``(K,)`` the transform of each kernel.
        weights: ``(K, 4)`` float64: kernel ``q``'s response at ``(i, j)`` is
            ``sum_v weights[q, v] * c_t(view_v(i, j))``, views ``(i, j)``,
            ``(-i, j)``, ``(i, -j)``, ``(-i, -j)`` modulo the period, ``c_t``
            the output of transform ``t = transform[q]``.
    """

    def __init__(self, kernels: np.ndarray, groups, size: tuple[int, int]):
        kernels = np.asarray(kernels, dtype=np.float64)
        if kernels.shape[-1] > min(size):
            raise ValueError(f"MirrorBank: kernels of {kernels.shape[-1]} do not fit in the mirror period {size}")
        groups = [(list(a), list(b)) for a, b in groups]
        covered = sorted(q for a, b in groups for q in a + b)
        if covered != list(range(kernels.shape[0])):
            raise ValueError(f"MirrorBank: groups must hold each of the {kernels.shape[0]} kernels once, got {groups}")
        sums = np.stack([kernels[a].sum(0) for a, _ in groups])
        self.n_kernels = kernels.shape[0]
        self.size = tuple(size)
        self.transform = np.zeros(self.n_kernels, dtype=np.int64)
        self.weights = np.zeros((self.n_kernels, 4))
        for t, (a, b) in enumerate(groups):
            for q in a + b:
                self.transform[q] = t
                self.weights[q] = _view_weights(kernels[q], sums[t])
        self.fft = FFTBank(sums, self.size)
        self.n_channels = self.fft.n_channels

    def bytes_per_cell(self, double: bool = False) -> int:
        return self.fft.bytes_per_cell(double)


def correlate_mirror_packed(x: torch.Tensor, bank: MirrorBank, work=None) -> torch.Tensor:
    """``(B, 1, h, w)`` real cells -> ``(B, C, P, Q)`` complex outputs of the
    bank's transforms (real transform ``t`` is the real part of channel
    ``t // 2`` for even ``t``, else the imaginary part); ``work`` from
    :func:`asas_torch.descriptors.filters.fft_work` of ``bank.fft``."""
    x = x if x.dtype == torch.float64 else x.to(torch.float32)
    h, w = x.shape[-2:]
    if mirror_period_size(h, w) != bank.size:
        raise ValueError(f"correlate_mirror_packed: {h}x{w} cells have the mirror period "
                         f"{mirror_period_size(h, w)}, the bank was built for {bank.size}")
    # One period: the cell, then its mirror image without the edge pixels.
    period = F.pad(x, (0, w - 2, 0, h - 2), mode="reflect")
    return circular_correlate(period, bank.fft, work)


def mirror_responses(packed: torch.Tensor, bank: MirrorBank, h: int, w: int) -> torch.Tensor:
    """``(B, K, h, w)`` responses of every kernel, in the bank's order, from
    :func:`correlate_mirror_packed` (the torch statement of what the fused
    kernel :func:`asas_torch.kernels.mr8_mirror_histograms` reads)."""
    b, c, p, q = packed.shape
    parts = torch.view_as_real(packed).permute(0, 1, 4, 2, 3).reshape(b, 2 * c, p, q)
    rows = (-torch.arange(h, device=packed.device)) % p
    cols = (-torch.arange(w, device=packed.device)) % q
    views = torch.stack([parts[..., rows if rf else slice(0, h), :][..., cols if cf else slice(0, w)]
                         for rf, cf in _VIEWS], 2)  # (B, 2C, 4, h, w)
    chosen = views[:, torch.from_numpy(bank.transform).to(packed.device)]
    weights = torch.from_numpy(bank.weights).to(packed.device, parts.dtype)
    return (chosen * weights[None, :, :, None, None]).sum(2)
