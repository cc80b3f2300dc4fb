"""Fixed filter banks and the convolution helpers the descriptors share.

Kernels are built once in float64 numpy (exact, cheap) and stored by the
descriptor modules as non-trainable buffers. All filtering here is
*correlation* (what ``torch.nn.functional.conv2d`` does); scipy and
scikit-image convolve. For the descriptors this never matters: the Gabor
magnitude is the same under both (a real image correlated with ``g`` is the
conjugate of it convolved with ``g``, as ``g(-x) = conj(g(x))``), and the MR8
responses are taken as absolute values with edge filters odd and bar filters
even.

Borders: cells are padded by mirror reflection without repeating the edge
pixel (``torch`` ``"reflect"``, ``scipy.ndimage`` ``mode="mirror"``).

References:
    Thesis 3.2.1 (Gabor bank), 3.2.2 (gradients, scales), 3.2.3 (MR8 bank);
    Varma & Zisserman, "A statistical approach to texture classification from
    single images", IJCV 62 (2005) for the MR8 bank.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "resize_matrix",
    "correlation_matrix",
    "gabor_kernel",
    "gabor_bank",
    "gabor_wavelength",
    "mr8_bank",
    "MR8_SUPPORT",
    "correlate_direct",
    "correlate_fft",
    "correlate_fft_packed",
    "circular_correlate",
    "fft_work",
    "fft_bank_for",
    "FFTBank",
    "fft_size",
]

#: Side of the MR8 kernels (Varma & Zisserman's 49x49 support).
MR8_SUPPORT = 49


# --------------------------------------------------------------------------
# Antialiased resize as a matrix (HOG scales)
# --------------------------------------------------------------------------


def _mirror_index(j: int, n: int) -> int:
    """Index ``j`` reflected into ``[0, n)`` without repeating the edge (scipy "mirror")."""
    if n == 1:
        return 0
    period = 2 * (n - 1)
    j = abs(j) % period
    return period - j if j >= n else j


def resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """The ``(n_out, n_in)`` matrix of a 1-D antialiased linear resize.

    Gaussian prefilter with ``sigma = max(0, (n_in / n_out - 1) / 2)``
    (truncated at 4 sigma, mirror borders), then linear interpolation at the
    pixel centres ``(i + 0.5) * n_in / n_out - 0.5``: the same operation as
    ``skimage.transform.resize(..., order=1, anti_aliasing=True)``. A 2-D
    resize of ``X`` is ``R_rows @ X @ R_cols.T``, one batched matmul.
    """
    if n_in < 1 or n_out < 1:
        raise ValueError(f"resize_matrix: sizes must be positive, got {n_in} -> {n_out}")
    factor = n_in / n_out
    sigma = max(0.0, (factor - 1.0) / 2.0)
    blur = np.zeros((n_in, n_in))
    if sigma > 0:
        radius = int(4.0 * sigma + 0.5)
        taps = np.arange(-radius, radius + 1)
        weights = np.exp(-0.5 * (taps / sigma) ** 2)
        weights /= weights.sum()
        for i in range(n_in):
            for t, wt in zip(taps, weights):
                blur[i, _mirror_index(i + t, n_in)] += wt
    else:
        blur = np.eye(n_in)
    interp = np.zeros((n_out, n_in))
    for i in range(n_out):
        # Outside [0, n_in - 1] (upsampling) the samples are mirrored too.
        src = (i + 0.5) * factor - 0.5
        j0 = int(math.floor(src))
        frac = src - j0
        interp[i, _mirror_index(j0, n_in)] += 1.0 - frac
        if frac > 0:
            interp[i, _mirror_index(j0 + 1, n_in)] += frac
    return interp @ blur


def correlation_matrix(kernel: np.ndarray, n: int) -> np.ndarray:
    """``(n, n)`` matrix ``M`` of a mirror-padded 1-D correlation.

    ``(X @ M)[..., j] = sum_t kernel[t + r] * X[..., mirror(j + t)]`` for a
    kernel of odd length ``2 r + 1``: the correlation along the last axis, the
    border folded into the matrix so no padding is needed.
    """
    r = len(kernel) // 2
    m = np.zeros((n, n), dtype=np.result_type(kernel, np.float64))
    for j in range(n):
        for t in range(-r, r + 1):
            m[_mirror_index(j + t, n), j] += kernel[t + r]
    return m


# --------------------------------------------------------------------------
# Gabor bank (GIST)
# --------------------------------------------------------------------------


def gabor_wavelength(sigma: float, wavelength: str | float) -> float:
    """Wavelength in pixels for ``wavelength`` in {"4", "8", "16", "2sigma", "4sigma"} or a number."""
    if isinstance(wavelength, (int, float)):
        return float(wavelength)
    if wavelength.endswith("sigma"):
        return float(wavelength[: -len("sigma")]) * sigma
    return float(wavelength)


def gabor_kernel(sigma: float, theta: float, wavelength: float, radius: int) -> np.ndarray:
    """A complex Gabor kernel on the square ``(2 radius + 1)^2`` grid.

    ``g(x, y) = exp(-(x^2 + y^2) / (2 sigma^2)) / (2 pi sigma^2) *
    exp(2 pi i x' / wavelength)``, ``x' = x cos(theta) + y sin(theta)``, with
    ``x`` the column and ``y`` the row offset: the definition of
    ``skimage.filters.gabor_kernel`` (``frequency = 1 / wavelength``,
    ``sigma_x = sigma_y = sigma``), on a fixed square window.
    """
    ax = np.arange(-radius, radius + 1, dtype=np.float64)
    y, x = np.meshgrid(ax, ax, indexing="ij")
    rot = x * math.cos(theta) + y * math.sin(theta)
    env = np.exp(-0.5 * (x**2 + y**2) / sigma**2) / (2.0 * math.pi * sigma**2)
    return env * np.exp(1j * 2.0 * math.pi * rot / wavelength)


def gabor_bank(
    scales, n_orientations: int, wavelength: str | float, window: float = 6.0
) -> list[np.ndarray]:
    """One complex ``(n_orientations, k, k)`` stack per scale.

    Orientation ``j`` is ``j * pi / n_orientations``; the window side is
    ``2 * ceil(window / 2 * sigma) + 1`` (about ``window`` sigma, odd).
    """
    out = []
    for sigma in scales:
        radius = max(1, int(math.ceil(window / 2.0 * sigma - 1e-9)))
        lam = gabor_wavelength(sigma, wavelength)
        out.append(
            np.stack(
                [gabor_kernel(sigma, j * math.pi / n_orientations, lam, radius) for j in range(n_orientations)]
            )
        )
    return out


# --------------------------------------------------------------------------
# MR8 bank (Textons)
# --------------------------------------------------------------------------


def _normalise(f: np.ndarray) -> np.ndarray:
    # Zero mean and unit L1 norm, as in Varma & Zisserman's filter code, so
    # every filter's responses live on a comparable scale.
    f = f - f.mean()
    return f / np.abs(f).sum()


def mr8_bank(scales=(1.0, 2.0, 4.0), n_orientations: int = 6, support: int = MR8_SUPPORT) -> np.ndarray:
    """The MR8 (maximum response) filter bank, ``(2 S n + 2, support, support)``.

    Order: edge filters (first derivative of an anisotropic Gaussian with
    sigma ``(3 s, s)`` along and across the orientation) for each scale ``s``
    and orientation ``j * pi / n``; then the bar filters (second derivative)
    in the same order; then an isotropic Gaussian and a Laplacian of Gaussian
    with sigma 10. Each filter has zero mean and unit L1 norm. With three
    scales and six orientations this is the 38-filter bank of thesis 3.2.3.
    """
    half = (support - 1) // 2
    ax = np.arange(-half, half + 1, dtype=np.float64)
    y, x = np.meshgrid(ax, ax, indexing="ij")

    def g1(sig, u, order):
        var = sig * sig
        g = np.exp(-u * u / (2 * var)) / math.sqrt(2 * math.pi * var)
        if order == 1:
            return -g * u / var
        if order == 2:
            return g * (u * u - var) / (var * var)
        return g

    edges, bars = [], []
    for s in scales:
        for j in range(n_orientations):
            a = j * math.pi / n_orientations
            along = x * math.cos(a) + y * math.sin(a)
            across = -x * math.sin(a) + y * math.cos(a)
            edges.append(_normalise(g1(3 * s, along, 0) * g1(s, across, 1)))
            bars.append(_normalise(g1(3 * s, along, 0) * g1(s, across, 2)))
    r2 = x * x + y * y
    sig = 10.0
    gauss = np.exp(-r2 / (2 * sig * sig))
    log = (r2 - 2 * sig * sig) / sig**4 * gauss
    return np.stack(edges + bars + [_normalise(gauss), _normalise(log)])


# --------------------------------------------------------------------------
# Correlation helpers
# --------------------------------------------------------------------------


def correlate_direct(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Mirror-padded correlation of ``x (B,1,h,w)`` with ``weight (K,1,k,k)`` -> ``(B,K,h,w)``.

    The torch reference path: ``kornia.filters.filter2d`` (``border_type=
    "reflect"``, correlation), with the ``K`` kernels as kornia's per-sample
    kernels over a ``(K, B, h, w)`` view of the cells.
    """
    from kornia.filters import filter2d

    k, b = weight.shape[0], x.shape[0]
    out = filter2d(x[:, 0].unsqueeze(0).expand(k, b, *x.shape[-2:]), weight[:, 0].to(x.dtype), border_type="reflect")
    return out.transpose(0, 1)


def fft_size(n: int) -> int:
    """Smallest size >= n whose prime factors are 2, 3 and 5 (fast FFT lengths)."""
    m = n
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


class FFTBank:
    """The spectra of a kernel stack, for FFT correlation at a fixed padded size.

    Correlating with ``K`` equals convolving with ``K`` flipped; the flipped
    kernel is placed with its centre at the origin (wrapped) so that the
    circular convolution of the mirror-padded input reproduces the linear
    correlation on the un-padded region. Real kernels are packed in pairs as
    ``K_2j + i K_2j+1``: for a real input the real and imaginary parts of one
    complex product are the two real responses, so one complex inverse FFT
    does the work of two real ones (measured 1.4x faster than ``irfft2``).
    """

    def __init__(self, kernels: np.ndarray, size: tuple[int, int]):
        kernels = np.asarray(kernels)
        self.n_kernels = kernels.shape[0]
        self.radius = kernels.shape[-1] // 2
        self.size = tuple(size)
        self.complex = bool(np.iscomplexobj(kernels))
        if not self.complex:
            if self.n_kernels % 2:
                kernels = np.concatenate([kernels, np.zeros_like(kernels[:1])])
            kernels = kernels[0::2] + 1j * kernels[1::2]
        k = kernels.shape[-1]
        buf = np.zeros((kernels.shape[0], *self.size), dtype=np.complex128)
        buf[:, :k, :k] = kernels[:, ::-1, ::-1]
        buf = np.roll(buf, (-self.radius, -self.radius), axis=(1, 2))
        self._spectrum128 = np.fft.fft2(buf)
        self.n_channels = self._spectrum128.shape[0]
        self._on: dict = {}

    def spectrum_for(self, device, double: bool) -> torch.Tensor:
        """The spectrum as ``complex128`` (``double``) or ``complex64`` on
        ``device``, built once per (device, precision) from the complex128
        master, so the module follows its input to any device."""
        key = (torch.device(device), bool(double))
        if key not in self._on:
            spec = self._spectrum128 if double else self._spectrum128.astype(np.complex64)
            self._on[key] = torch.from_numpy(spec).to(key[0])
        return self._on[key]

    @property
    def spectrum(self) -> torch.Tensor:
        """The complex64 spectrum on the CPU."""
        return self.spectrum_for("cpu", False)

    def bytes_per_cell(self, double: bool = False) -> int:
        """Bytes of the complex products of one cell (for sub-batching)."""
        return self.n_channels * self.size[0] * self.size[1] * (16 if double else 8)


def fft_bank_for(cache: dict, kernels: np.ndarray, radius: int, h: int, w: int) -> "FFTBank":
    """The :class:`FFTBank` of ``kernels`` for ``h x w`` cells mirror-padded
    by ``radius``, built once per size and kept in ``cache``."""
    if (h, w) not in cache:
        cache[(h, w)] = FFTBank(kernels, (fft_size(h + 2 * radius), fft_size(w + 2 * radius)))
    return cache[(h, w)]


def fft_work(bank: FFTBank, n_cells: int, device="cpu", double: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Two reusable ``(n_cells, C, H, W)`` complex buffers for :func:`correlate_fft_packed`."""
    dtype = torch.complex128 if double else torch.complex64
    return tuple(torch.empty((n_cells, bank.n_channels, *bank.size), dtype=dtype, device=device) for _ in range(2))


def correlate_fft_packed(x: torch.Tensor, bank: FFTBank, work=None):
    """The FFT correlation of :func:`correlate_fft` before unpacking.

    Args:
        x, bank: as for :func:`correlate_fft`.
        work: optional pair of complex buffers from :func:`fft_work` with at
            least ``B`` cells, of ``x``'s precision: the spectra products and
            the inverse transform go there instead of into fresh memory
            (reused across sub-batches, they stay in the caches and cost no
            page faults).

    Returns:
        ``(out, rows, cols)``: ``out`` is ``(B, C, H, W)`` complex at the
        padded FFT size, and ``rows``, ``cols`` the slices of it that hold
        the ``h x w`` output. For a real bank, real kernel ``q`` is the real
        (even ``q``) or imaginary (odd ``q``) part of channel ``q // 2``.
        Fused consumers (:mod:`asas_torch.kernels`) read it in place, without
        the copy that unpacking costs.
    """
    r = bank.radius
    x = x if x.dtype == torch.float64 else x.to(torch.float32)
    h, w = x.shape[-2:]
    xp = F.pad(x, (r, r, r, r), mode="reflect") if r else x
    return circular_correlate(xp, bank, work), slice(r, r + h), slice(r, r + w)


def circular_correlate(xp: torch.Tensor, bank: FFTBank, work=None) -> torch.Tensor:
    """Circular correlation of real ``xp (B, 1, H', W')`` (zero-filled to
    ``bank.size``) with the bank's kernels: ``(B, C, H, W)`` complex, packed
    as described in :class:`FFTBank`; ``work`` as for :func:`correlate_fft_packed`."""
    double = xp.dtype == torch.float64
    spec = torch.fft.fft2(xp, s=bank.size)
    kernel = bank.spectrum_for(xp.device, double)
    # One full 2-D inverse on contiguous memory: measured 1.2-1.5x faster per
    # MR8 cell than inverting along the columns, cutting them to the kept
    # ones and then inverting the rows (fewer 1-D transforms, but a strided
    # second pass and twice the allocations).
    if work is None:
        return torch.fft.ifft2(spec * kernel)
    b = xp.shape[0]
    return torch.fft.ifft2(torch.mul(spec, kernel, out=work[0][:b]), out=work[1][:b])


def correlate_fft(x: torch.Tensor, bank: FFTBank) -> torch.Tensor:
    """Mirror-padded correlation through the FFT.

    Args:
        x: ``(B, 1, h, w)`` cells (``h + 2 r`` and ``w + 2 r`` at most ``bank.size``).
        bank: the kernels' :class:`FFTBank`.

    Returns:
        ``(B, K, h, w)`` responses, complex for complex kernels.
    """
    full, rows, cols = correlate_fft_packed(x, bank)
    out = full[..., rows, cols]
    if bank.complex:
        return out
    b, _, h, w = out.shape
    return torch.view_as_real(out).permute(0, 1, 4, 2, 3).reshape(b, -1, h, w)[:, : bank.n_kernels]
