"""GIST: mean magnitude of a complex Gabor filter bank.

References:
    Thesis 3.2.1 (bank of 4 scales x 8 orientations, wavelength choice, RI)
    and 3.4.2 (window of about 6 sigma).
"""

from __future__ import annotations

import numpy as np
import torch

from ._base import Descriptor
from asas_torch.kernels import fused_cpu

from ._checks import check_cells, check_option, check_scales
from .filters import DIRECT_MAX_KERNEL, FFTBank, correlate_direct, correlate_fft, correlation_matrix, fft_bank_for, gabor_bank
from .rotation import RI_MODES, rotate_invariant

__all__ = ["GIST", "gist", "WAVELENGTHS", "CONV_MODES"]

WAVELENGTHS = ("4", "8", "16", "2sigma", "4sigma")
CONV_MODES = ("auto", "direct", "fft", "separable")
#: Bytes of complex FFT intermediates per sub-batch (keeps memory bounded and
#: the working set near the caches).
_FFT_BUDGET = 12 * 2**20


def _path(kernel_side: int, conv: str) -> str:
    # "auto": direct conv2d for the smallest kernels, the separable GEMM form
    # above. Measured (cells per CPU-second, 50x50 cells, 8 orientations):
    # sigma 1 (7x7) direct 2,800 / separable 2,140 / FFT 1,050; sigma 2 (13x13)
    # 1,770 / 2,340 / 1,210; sigma 4 (25x25) 780 / 2,240 / 780; sigma 6
    # (37x37) 360 / 2,020 / 670. Rerun with scripts/bench_descriptors.py
    # --conv-sweep on the target machine.
    if conv == "auto":
        return "direct" if kernel_side <= DIRECT_MAX_KERNEL else "separable"
    return conv


class _GaborScale:
    """One scale's 8 complex kernels, ready for direct and FFT correlation."""

    def __init__(self, kernels: np.ndarray):
        self.kernels = kernels
        self.side = kernels.shape[-1]
        self.radius = self.side // 2
        # Real parts then imaginary parts as one real conv2d weight.
        # float64 masters, cast to the input's dtype per call (a few hundred values).
        self.weight = torch.from_numpy(np.concatenate([kernels.real, kernels.imag])[:, None])
        self._fft = {}
        # Separable factors: g[y, x] = col[y] * row[x] (exact for the isotropic
        # Gabor): row = middle row / sqrt(centre), col = middle column / sqrt(centre).
        r = self.radius
        centre = np.sqrt(kernels[:, r, r])[:, None]
        self.row, self.col = kernels[:, r, :] / centre, kernels[:, :, r] / centre
        if not np.allclose(self.col[:, :, None] * self.row[:, None, :], kernels, rtol=1e-9, atol=1e-12):
            raise ValueError("Gabor kernels are not separable (anisotropic sigma?)")
        self._mats = {}

    def fft(self, h: int, w: int) -> FFTBank:
        """The FFT spectra for ``h x w`` cells (built once per size)."""
        return fft_bank_for(self._fft, self.kernels, self.radius, h, w)

    def matrices(self, h: int, w: int):
        """Row and column matrices of the separable path for ``h x w`` cells.

        Orientations ``j`` and ``n - j`` (theta and pi - theta) share the column
        kernel and have conjugate row kernels, so for a real cell
        ``Y_{n-j} = conj(Y_j)``: only ``j = 0 .. n // 2`` are computed.
        """
        if (h, w) in self._mats:
            return self._mats[(h, w)]
        n = self.kernels.shape[0]
        uniq = list(range(n // 2 + 1))
        rows = []
        for j in uniq:
            m = correlation_matrix(self.row[j], w)
            rows += [m.real, m.imag]
        t = np.concatenate(rows, 1)  # (w, U * 2 * w): [re_0 | im_0 | re_1 | ...]
        cstack = []
        for j in uniq:
            c = correlation_matrix(self.col[j], h).T  # out[y'] = sum_y C[y', y] Y[y]
            cstack.append(np.concatenate([c.real, c.imag], 0))  # (2h, h)
        mats = (
            torch.from_numpy(t),
            torch.from_numpy(np.stack(cstack)),
            [j for j in uniq if 0 < j and 2 * j != n],  # orientations with a partner n - j
        )
        self._mats[(h, w)] = mats
        return mats


def _separable_mean_magnitude(cells: torch.Tensor, scale: _GaborScale) -> torch.Tensor:
    """Separable Gabor filtering as two batched matrix products (GEMM).

    Row pass ``Y = X @ T`` for the unique orientations; column pass
    ``[Cr; Ci] @ [Yr | Yi]`` as one batched matmul; then the complex parts of
    orientation ``j`` and of its partner ``n - j`` are recombined.
    """
    b, _, h, w = cells.shape
    n = scale.kernels.shape[0]
    t64, c64, pairs = scale.matrices(h, w)
    dtype = torch.float64 if cells.dtype == torch.float64 else torch.float32
    t, cst = t64.to(dtype), c64.to(dtype)
    u = cst.shape[0]
    out = cells.new_empty((b, n), dtype=dtype)
    sub = max(1, _FFT_BUDGET // (u * 4 * h * w * 4 * 3))
    for i in range(0, b, sub):  # sub-batches of cells bound the working set
        x = cells[i : i + sub, 0].to(dtype)
        bs = x.shape[0]
        y = torch.matmul(x, t).reshape(bs, h, u, 2, w).permute(2, 1, 3, 0, 4).reshape(u, h, 2 * bs * w)
        prod = torch.bmm(cst, y)  # (u, 2h, 2 bs w): [[Cr Yr, Cr Yi], [Ci Yr, Ci Yi]]
        out[i : i + bs] = _recombined_mean_abs(prod, bs, h, w, n, pairs)
    return out


def _recombined_mean_abs(prod: torch.Tensor, bs: int, h: int, w: int, n: int, pairs: list) -> torch.Tensor:
    """``(bs, n)`` mean magnitudes from the column-pass products ``prod``.

    Orientation ``u`` is ``(Cr Yr - Ci Yi) + i (Ci Yr + Cr Yi)`` and its
    partner ``n - u`` is ``(Cr Yr + Ci Yi) + i (Ci Yr - Cr Yi)``. On the CPU
    (without autograd) one fused pass (:mod:`asas_torch.kernels`); elsewhere
    torch ops (:func:`_recombined_mean_abs_torch`).
    """
    if fused_cpu(prod):
        from asas_torch.kernels import gabor_mean_magnitudes

        return gabor_mean_magnitudes(prod, bs, w, n)
    return _recombined_mean_abs_torch(prod, bs, h, w, n, pairs)


def _recombined_mean_abs_torch(prod: torch.Tensor, bs: int, h: int, w: int, n: int, pairs: list) -> torch.Tensor:
    """Torch ops for :func:`_recombined_mean_abs` (any device, differentiable)."""
    u = prod.shape[0]
    m = bs * w
    crr, cri, cir, cii = prod[:, :h, :m], prod[:, :h, m:], prod[:, h:, :m], prod[:, h:, m:]
    out = prod.new_empty((bs, n))
    out[:, :u] = _mean_abs(crr - cii, cir + cri, bs, h, w).T
    if pairs:
        # The partners are u = 1 .. len(pairs): slices, not gathers.
        lo, hi = pairs[0], pairs[-1] + 1
        out[:, n - hi + 1 : n - lo + 1] = _mean_abs(crr[lo:hi] + cii[lo:hi], cir[lo:hi] - cri[lo:hi], bs, h, w).T.flip(1)
    return out


def _mean_abs(re: torch.Tensor, im: torch.Tensor, bs: int, h: int, w: int) -> torch.Tensor:
    """Mean over each cell of ``|re + i im|`` for ``(u, h, bs * w)`` parts -> ``(u, bs)``."""
    # sqrt(re^2 + im^2) is twice as fast as hypot here; reduce rows first
    # (contiguous), then each cell's columns.
    mag = torch.addcmul(re * re, im, im).sqrt_()
    return mag.sum(1).reshape(-1, bs, w).sum(-1) / float(h * w)


def _gabor_mean_magnitude(cells: torch.Tensor, scale: _GaborScale, conv: str) -> torch.Tensor:
    """``(B, 1, h, w)`` -> ``(B, n_orientations)`` mean |response|."""
    n = scale.kernels.shape[0]
    h, w = cells.shape[-2:]
    path = _path(scale.side, conv)
    if path == "direct":
        weight = scale.weight.to(cells.dtype)
        sub = max(1, _FFT_BUDGET // (2 * n * h * w * 4 * 3))
        parts = []
        for i in range(0, cells.shape[0], sub):  # sub-batches of cells bound the memory
            out = correlate_direct(cells[i : i + sub], weight)
            re, im = out[:, :n], out[:, n:]
            parts.append(torch.addcmul(re * re, im, im).sqrt_().mean(dim=(-2, -1)))
        return torch.cat(parts)
    if path == "separable":
        return _separable_mean_magnitude(cells, scale)
    bank = scale.fft(h, w)
    per_cell = bank.spectrum.shape[0] * bank.size[0] * bank.size[1] * 8
    sub = max(1, _FFT_BUDGET // per_cell)
    parts = []
    for i in range(0, cells.shape[0], sub):  # sub-batches of cells, not single cells
        resp = correlate_fft(cells[i : i + sub], bank)
        parts.append(resp.abs().mean(dim=(-2, -1)))
    return torch.cat(parts).to(cells.dtype)


def gist(
    cells: torch.Tensor,
    scales=(1.0, 2.0, 4.0, 6.0),
    n_orientations: int = 8,
    wavelength: str = "2sigma",
    ri: str = "local",
    window: float = 6.0,
    conv: str = "auto",
    _bank: list | None = None,
) -> torch.Tensor:
    """GIST descriptor of a batch of cells.

    For each scale ``sigma`` and orientation ``j * 180 / n`` deg, the cell
    (mirror-padded) is filtered with a complex Gabor kernel of wavelength
    ``lambda`` (4, 8, 16 px, 2 sigma or 4 sigma) on a square window of about
    ``window * sigma``; the bin is the mean magnitude of the complex response
    over the cell. Then rotational invariance per scale.

    Args:
        cells: ``(B, 1, h, w)`` float cells in [0, 1]; ``h, w`` at least the
            largest kernel side (37 for sigma 6).
        scales: Gabor sigmas (thesis: 1, 2, 4, 6).
        n_orientations: orientations per scale (8).
        wavelength: "4", "8", "16", "2sigma" or "4sigma".
        ri: "none", "local" or "global".
        window: kernel window in multiples of sigma (6).
        conv: "auto" (direct conv2d for 7x7 kernels, the separable form
            above), "direct", "fft" or "separable" (row then column pass as
            two batched matrix products, exact for the isotropic Gabor).

    Returns:
        ``(B, len(scales) * n_orientations)``.

    Example:
        >>> gist(torch.rand(2, 1, 50, 50)).shape
        torch.Size([2, 32])

    References:
        Thesis 3.2.1; skimage.filters.gabor_kernel for the kernel definition.
    """
    scales = check_scales(scales)
    check_option("wavelength", str(wavelength), WAVELENGTHS)
    check_option("ri", ri, RI_MODES)
    check_option("conv", conv, CONV_MODES)
    bank = _bank or [_GaborScale(k) for k in gabor_bank(scales, n_orientations, str(wavelength), window)]
    if _bank is None:  # the module checks once in forward
        cells = check_cells(cells, max(s.side for s in bank), "gist")
    if cells.shape[0] == 0:
        return cells.new_zeros((0, len(scales) * n_orientations))
    hist = torch.stack([_gabor_mean_magnitude(cells, s, conv) for s in bank], 1)
    return rotate_invariant(hist, ri).flatten(1)


class GIST(Descriptor):
    """GIST as a module: ``(B, 1, h, w) -> (B, 32)``.

    The Gabor kernels are built once (``kernels_real``/``kernels_imag``
    buffers, zero-padded to the largest window) and their FFT spectra cached
    per cell size.

    Example:
        >>> GIST(wavelength="2sigma", ri="local")(torch.rand(2, 1, 50, 50)).shape
        torch.Size([2, 32])
    """

    name = "gist"

    def __init__(
        self,
        scales=(1.0, 2.0, 4.0, 6.0),
        n_orientations: int = 8,
        wavelength: str = "2sigma",
        ri: str = "local",
        window: float = 6.0,
        conv: str = "auto",
        mode: str = "cell",
    ):
        super().__init__(mode)
        self.scales = check_scales(scales)
        if not isinstance(n_orientations, int) or n_orientations < 1:
            raise ValueError(f"n_orientations: expected a positive integer, got {n_orientations!r}")
        check_option("wavelength", str(wavelength), WAVELENGTHS)
        check_option("ri", ri, RI_MODES)
        check_option("conv", conv, CONV_MODES)
        if not window > 0:
            raise ValueError(f"window: expected a positive multiple of sigma, got {window!r}")
        self.n_orientations, self.wavelength, self.ri = n_orientations, str(wavelength), ri
        self.window, self.conv = float(window), conv
        self.out_dim = len(self.scales) * n_orientations
        self._bank = [_GaborScale(k) for k in gabor_bank(self.scales, n_orientations, self.wavelength, self.window)]
        side = max(s.side for s in self._bank)
        stack = np.zeros((self.out_dim, side, side), dtype=np.complex128)
        for i, s in enumerate(self._bank):
            o = (side - s.side) // 2
            stack[i * n_orientations : (i + 1) * n_orientations, o : o + s.side, o : o + s.side] = s.kernels
        self.register_buffer("kernels_real", torch.from_numpy(stack.real.astype(np.float32)), persistent=False)
        self.register_buffer("kernels_imag", torch.from_numpy(stack.imag.astype(np.float32)), persistent=False)

    @property
    def min_size(self) -> int:
        return max(s.side for s in self._bank)

    @property
    def config(self):
        from asas_torch.config import DescriptorConfig

        return DescriptorConfig(
            name="gist", scales=list(self.scales), n_orientations=self.n_orientations, ri=self.ri,
            wavelength=self.wavelength, window=self.window, conv=self.conv, mode=self.mode,
        )

    @classmethod
    def from_config(cls, cfg) -> "GIST":
        return cls(cfg.scales, cfg.n_orientations, cfg.wavelength, cfg.ri, cfg.window, cfg.conv, cfg.mode)

    def _describe(self, cells):
        return gist(cells, self.scales, self.n_orientations, self.wavelength, self.ri, self.window, self.conv,
                    _bank=self._bank)

    def _describe_dense(self, images, cell_size):
        from .dense import dense_gist

        return dense_gist(images, self._bank, cell_size, self.ri, self.conv)

    def _repr_fields(self):
        return dict(scales=self.scales, n_orientations=self.n_orientations, wavelength=self.wavelength,
                    ri=self.ri, window=self.window, conv=self.conv, mode=self.mode)
