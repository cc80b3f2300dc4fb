"""GIST: mean magnitude of a complex Gabor filter bank.

References:
    Thesis 3.2.1 (bank of 4 scales x 8 orientations, wavelength choice, RI)
    and 3.4.2 (window of about 6 sigma).
"""

from __future__ import annotations

import numpy as np
import torch

from asas_torch.config import DESCRIPTOR_SCALES
from asas_torch.kernels import fused_cpu

from ._base import Descriptor
from ._checks import check_cells, check_option, check_scales
from .batching import batch_size, memory_batches
from .filters import FFTBank, correlate_direct, correlate_fft, correlation_matrix, fft_bank_for, gabor_bank
from .rotation import RI_MODES, rotate_invariant

__all__ = ["GIST", "gist", "WAVELENGTHS", "CONV_MODES"]

WAVELENGTHS = ("4", "8", "16", "2sigma", "4sigma")
CONV_MODES = ("auto", "direct", "fft", "separable", "banded")
#: Bytes of temporaries per sub-batch (keeps memory bounded and the working
#: set near the caches).
_BUDGET = 12 * 2**20
#: The separable path's sub-batch per thread: its products stay in a core's
#: L2 cache (measured, one thread, 50x50 cells: 8-16 cells per block 80 us
#: per cell and scale, 40 cells 158 us). The GEMMs split a block over the
#: threads, so the block grows with them (and has fewer parallel regions).
_SEPARABLE_BUDGET = 4 * 2**20


def _path(conv: str, fused: bool = True) -> str:
    """The path ``conv`` takes for one scale; ``fused``: the cells take the
    CPU kernels (:func:`~asas_torch.kernels.fused_cpu`).

    "auto": the banded CPU kernel wherever the cells take the fused kernels,
    else the separable GEMM form (other devices, autograd). Since the banded
    kernel filters 8 cells at a time with the vector lanes across them, it
    wins at every kernel size against the GEMMs, which multiply the whole
    band matrices. Measured on 2 threads of an AMD EPYC (Zen 5), 4,096 cells,
    four alternations in one process: sigma 6 (37 taps) on 50-px cells
    22,882 cells/s against 11,010 separable, on 40 / 64 / 100-px cells
    36,962 / 16,172 / 7,280 against 20,351 / 6,336 / 1,925; sigma 4 (25
    taps) on 26-px cells 116,732 against 77,659. (The kernel before, one
    cell at a time with the lanes along its rows, lost to the GEMMs from
    kernels of more than half the cell's side: sigma 6 on 50-px cells
    4,448-7,349 against 6,935-9,489.) ``scripts/bench_descriptors.py
    --conv-sweep`` reruns the per-scale sweep.
    """
    if conv == "auto":
        return "banded" if fused else "separable"
    return conv


class _GaborScale:
    """One scale's 8 complex kernels and the operators derived from them.

    The float64 numpy kernels are the masters; the tensors a path computes
    with (``conv2d`` weights, FFT spectra, separable matrices) are built from
    them once per (device, dtype, cell size) and cached, so the descriptor
    computes on whatever device its input is on.
    """

    def __init__(self, kernels: np.ndarray):
        self.kernels = kernels
        self.side = kernels.shape[-1]
        self.radius = self.side // 2
        self._fft = {}
        self._ops = {}
        # Separable factors: g[y, x] = col[y] * row[x] (exact for the isotropic
        # Gabor): row = middle row / sqrt(centre), col = middle column / sqrt(centre).
        r = self.radius
        centre = np.sqrt(kernels[:, r, r])[:, None]
        self.row, self.col = kernels[:, r, :] / centre, kernels[:, :, r] / centre
        if not np.allclose(self.col[:, :, None] * self.row[:, None, :], kernels, rtol=1e-9, atol=1e-12):
            raise ValueError("Gabor kernels are not separable (anisotropic sigma?)")

    def _cached(self, key, build):
        if key not in self._ops:
            self._ops[key] = build()
        return self._ops[key]

    def weight(self, device, dtype) -> torch.Tensor:
        """Real parts then imaginary parts as one ``(2n, 1, k, k)`` conv weight."""
        k = self.kernels
        return self._cached(("weight", torch.device(device), dtype), lambda: torch.from_numpy(
            np.concatenate([k.real, k.imag])[:, None]).to(device, dtype))

    def fft(self, h: int, w: int) -> FFTBank:
        """The FFT spectra for ``h x w`` cells (built once per size; per device inside)."""
        return fft_bank_for(self._fft, self.kernels, self.radius, h, w)

    def matrices(self, h: int, w: int, device="cpu", dtype=torch.float64):
        """Column and row matrices of the separable path for ``h x w`` cells.

        Orientations ``j`` and ``n - j`` (theta and pi - theta) share the column
        kernel and have conjugate row kernels, so for a real cell
        ``Y_{n-j} = conj(Y_j)``: only ``j = 0 .. n // 2`` are computed.

        Returns:
            ``(cols, rows, pairs)``: ``cols`` ``(U * 2h, h)``, the stacked
            ``[Cr_u; Ci_u]`` of the column correlations as left products;
            ``rows`` ``(U, w, 2w)``, ``[Tr_u | Ti_u]`` of the row correlations
            as right products; ``pairs`` the ``u`` with a partner ``n - u``.
        """
        return self._cached(("mats", h, w, torch.device(device), dtype), lambda: self._matrices(h, w, device, dtype))

    def _matrices(self, h, w, device, dtype):
        n = self.kernels.shape[0]
        uniq = list(range(n // 2 + 1))
        cols, rows = [], []
        for j in uniq:
            c = correlation_matrix(self.col[j], h).T  # out[y'] = sum_y C[y', y] X[y]
            cols.append(np.concatenate([c.real, c.imag], 0))  # (2h, h)
            m = correlation_matrix(self.row[j], w)  # out[x'] = sum_x X[x] M[x, x']
            rows.append(np.concatenate([m.real, m.imag], 1))  # (w, 2w)
        return (torch.from_numpy(np.concatenate(cols)).to(device, dtype),
                torch.from_numpy(np.stack(rows)).to(device, dtype),
                [j for j in uniq if 0 < j and 2 * j != n])

    def real_factors(self) -> tuple[bool, bool]:
        """Whether the first unique orientation's column kernel (theta = 0)
        and the last one's row kernel (theta = 90 deg, even ``n``) are real,
        so the separable path can skip their imaginary products."""
        n = self.kernels.shape[0]
        last = n // 2

        def real(v):
            return bool(np.abs(v.imag).max() <= 1e-12 * np.abs(v.real).max())

        return real(self.col[0]), n % 2 == 0 and last > 0 and real(self.row[last])


def _separable_bytes(u: int, h: int, w: int, itemsize: int) -> int:
    """Bytes of the separable path's temporaries per cell: the column
    products (2 per unique orientation), the row products (4 per unique
    orientation) and the transposed input."""
    return (6 * u + 1) * h * w * itemsize


def _separable_mean_magnitude(cells: torch.Tensor, scale: _GaborScale) -> torch.Tensor:
    """Separable Gabor filtering as matrix products (GEMM), column pass first.

    Column pass ``Z = [Cr; Ci]_u @ X`` for every unique orientation ``u`` as
    one GEMM over the cells laid side by side (``X`` real: half the work of
    a complex column pass after the row pass); row pass ``P_u = Z_u @ [Tr_u
    | Ti_u]`` as one batched GEMM whose operand is ``Z`` as it lies (no
    transposing copy of a full-size intermediate); then the four real
    products of orientation ``u`` and of its partner ``n - u`` are
    recombined. Theta = 0 has a real column kernel and theta = 90 deg a real
    row kernel: their imaginary products are zeros, not computed (a fifth
    of the row pass). Sub-batches of cells, in two buffers reused across
    them, bound the temporaries.
    """
    b, _, h, w = cells.shape
    n = scale.kernels.shape[0]
    dtype = torch.float64 if cells.dtype == torch.float64 else torch.float32
    cst, rst, pairs = scale.matrices(h, w, cells.device, dtype)
    u = rst.shape[0]
    per_cell = _separable_bytes(u, h, w, cst.element_size())
    budget = _SEPARABLE_BUDGET * torch.get_num_threads()
    most = min(b, batch_size(per_cell, budget))
    # Autograd cannot follow out= products: then the plain (full) products.
    grad = torch.is_grad_enabled() and cells.requires_grad
    bufs = None if grad else (cells.new_empty((u * 2 * h * most * w,), dtype=dtype),
                              cells.new_empty((u * 2 * h * most * 2 * w,), dtype=dtype))
    out = cells.new_empty((b, n), dtype=dtype)
    for sl in memory_batches(b, per_cell, budget):
        x = cells[sl, 0].to(dtype)
        bs = x.shape[0]
        xt = x.transpose(0, 1).reshape(h, bs * w)  # (y, [cell, x])
        if bufs is None:
            z = torch.mm(cst, xt).view(u, 2 * h * bs, w)  # rows (u, part, y, cell)
            prod = torch.bmm(z, rst)  # (u, [part, y, cell], [part', x]): C_part X T_part'
        else:
            prod = _separable_products_into(xt, cst, rst, scale.real_factors(), bufs, bs, h, w)
        out[sl] = _recombined_mean_abs(prod, bs, h, w, n, pairs)
    return out


def _separable_products_into(xt, cst, rst, real_factors, bufs, bs, h, w):
    """The products of :func:`_separable_mean_magnitude` in the buffers
    ``bufs``, skipping the zero products of the real factors."""
    col0_real, last_real = real_factors
    u = rst.shape[0]
    mid = slice(1, u - 1 if last_real else u)  # the orientations with full products
    z = bufs[0][: u * 2 * h * bs * w].view(u * 2 * h, bs * w)
    prod = bufs[1][: u * 2 * h * bs * 2 * w].view(u, 2 * h * bs, 2 * w)
    if col0_real:  # Ci of theta = 0 is zero: neither computed nor read
        torch.mm(cst[:h], xt, out=z[:h])
        torch.mm(cst[2 * h :], xt, out=z[2 * h :])
    else:
        torch.mm(cst, xt, out=z)
    z = z.view(u, 2 * h * bs, w)  # (u, [part, y, cell], x)
    if col0_real:
        torch.mm(z[0, : h * bs], rst[0], out=prod[0, : h * bs])
        prod[0, h * bs :].zero_()
    else:
        torch.mm(z[0], rst[0], out=prod[0])
    if mid.stop > mid.start:
        torch.bmm(z[mid], rst[mid], out=prod[mid])
    if last_real and u > 1:  # Ti of theta = 90 deg is zero
        torch.mm(z[u - 1], rst[u - 1, :, :w], out=prod[u - 1, :, :w])
        prod[u - 1, :, w:].zero_()
    return prod


def _recombined_mean_abs(prod: torch.Tensor, bs: int, h: int, w: int, n: int, pairs: list) -> torch.Tensor:
    """``(bs, n)`` mean magnitudes from the separable products ``prod``.

    ``prod`` is ``(U, 2 h bs, 2 w)``: ``prod[u, (p, y, c), (q, x)]`` is
    ``(C_p X_c T_q)[y, x]`` with ``p, q`` = real, imaginary. Orientation ``u``
    is ``(Cr X Tr - Ci X Ti) + i (Ci X Tr + Cr X Ti)`` and its partner ``n -
    u`` is ``(Cr X Tr + Ci X Ti) + i (Ci X Tr - Cr X Ti)``. On the CPU
    (without autograd) one fused pass (:mod:`asas_torch.kernels`); elsewhere
    torch ops (:func:`_recombined_mean_abs_torch`).
    """
    if fused_cpu(prod):
        from asas_torch.kernels import gabor_mean_magnitudes

        return gabor_mean_magnitudes(prod, bs, n)
    return _recombined_mean_abs_torch(prod, bs, h, w, n, pairs)


def _recombined_mean_abs_torch(prod: torch.Tensor, bs: int, h: int, w: int, n: int, pairs: list) -> torch.Tensor:
    """Torch ops for :func:`_recombined_mean_abs` (any device, differentiable)."""
    u = prod.shape[0]
    p = prod.view(u, 2, h, bs, 2, w)
    crr, cri, cir, cii = p[:, 0, :, :, 0], p[:, 0, :, :, 1], p[:, 1, :, :, 0], p[:, 1, :, :, 1]  # (u, h, bs, w)
    out = prod.new_empty((bs, n))
    out[:, :u] = _mean_abs(crr - cii, cir + cri).T
    if pairs:
        # The partners are u = 1 .. len(pairs): slices, not gathers.
        lo, hi = pairs[0], pairs[-1] + 1
        out[:, n - hi + 1 : n - lo + 1] = _mean_abs(crr[lo:hi] + cii[lo:hi], cir[lo:hi] - cri[lo:hi]).T.flip(1)
    return out


def _mean_abs(re: torch.Tensor, im: torch.Tensor) -> torch.Tensor:
    """Mean over each cell of ``|re + i im|`` for ``(u, h, bs, w)`` parts -> ``(u, bs)``."""
    # sqrt(re^2 + im^2) is twice as fast as hypot here.
    return torch.addcmul(re * re, im, im).sqrt_().mean(dim=(1, 3))


def _gabor_mean_magnitude(cells: torch.Tensor, scale: _GaborScale, conv: str) -> torch.Tensor:
    """``(B, 1, h, w)`` -> ``(B, n_orientations)`` mean |response|."""
    n = scale.kernels.shape[0]
    h, w = cells.shape[-2:]
    fused = fused_cpu(cells)
    path = _path(conv, fused)
    if path == "banded":
        if not fused:
            raise ValueError("conv='banded' is the CPU kernel (no autograd); use 'separable' or 'auto' for "
                             f"cells on {cells.device} or tracked by autograd")
        from asas_torch.kernels import gabor_banded_mean_magnitudes

        u = n // 2 + 1
        return gabor_banded_mean_magnitudes(cells, scale.col[:u], scale.row[:u], n, *scale.real_factors())
    if path == "direct":  # the reference: kornia's filter2d
        weight = scale.weight(cells.device, cells.dtype)
        parts = []
        for sl in memory_batches(cells.shape[0], 2 * n * h * w * cells.element_size() * 3, _BUDGET):
            out = correlate_direct(cells[sl], weight)
            re, im = out[:, :n], out[:, n:]
            parts.append(torch.addcmul(re * re, im, im).sqrt_().mean(dim=(-2, -1)))
        return torch.cat(parts)
    if path == "separable":
        return _separable_mean_magnitude(cells, scale)
    bank = scale.fft(h, w)
    parts = []
    for sl in memory_batches(cells.shape[0], bank.bytes_per_cell(), _BUDGET):  # sub-batches, not single cells
        resp = correlate_fft(cells[sl], bank)
        parts.append(resp.abs().mean(dim=(-2, -1)))
    return torch.cat(parts).to(cells.dtype)


def gist(
    cells: torch.Tensor,
    scales=DESCRIPTOR_SCALES,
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
        conv: "auto" (the fastest measured: "banded" on the CPU without
            autograd, "separable" elsewhere), "direct" (the reference:
            ``kornia.filters.filter2d``), "fft", "separable" (column then
            row pass as matrix products, exact for the isotropic Gabor) or
            "banded" (the same two passes, only each kernel's taps, in a
            compiled CPU kernel, 8 cells at a time).

    Returns:
        ``(B, len(scales) * n_orientations)``.

    Example:
        >>> gist(torch.rand(2, 1, 50, 50)).shape
        torch.Size([2, 24])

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
    """GIST as a module: ``(B, 1, h, w) -> (B, 8 * len(scales))``.

    The Gabor kernels are built once in float64 (:attr:`kernels`); the
    tensors each path computes with are derived from them per (device, dtype,
    cell size) and cached, so the module computes on its input's device (it
    registers no buffers: it has nothing to move or save).

    Example:
        >>> GIST(wavelength="2sigma", ri="local")(torch.rand(2, 1, 50, 50)).shape
        torch.Size([2, 24])
    """

    name = "gist"

    def __init__(
        self,
        scales=DESCRIPTOR_SCALES,
        n_orientations: int = 8,
        wavelength: str = "2sigma",
        ri: str = "local",
        window: float = 6.0,
        conv: str = "auto",
    ):
        super().__init__()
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
    @property
    def min_size(self) -> int:
        return max(s.side for s in self._bank)

    @property
    def kernels(self) -> torch.Tensor:
        """The complex128 bank ``(out_dim, k, k)``, each scale zero-padded to the largest window."""
        side = self.min_size
        stack = np.zeros((self.out_dim, side, side), dtype=np.complex128)
        for i, s in enumerate(self._bank):
            o = (side - s.side) // 2
            stack[i * self.n_orientations : (i + 1) * self.n_orientations, o : o + s.side, o : o + s.side] = s.kernels
        return torch.from_numpy(stack)

    @property
    def config(self):
        from asas_torch.config import DescriptorConfig

        return DescriptorConfig(
            name="gist", scales=list(self.scales), n_orientations=self.n_orientations, ri=self.ri,
            wavelength=self.wavelength, window=self.window, conv=self.conv,
        )

    @classmethod
    def from_config(cls, cfg) -> "GIST":
        return cls(cfg.scales, cfg.n_orientations, cfg.wavelength, cfg.ri, cfg.window, cfg.conv)

    def _describe(self, cells):
        return gist(cells, self.scales, self.n_orientations, self.wavelength, self.ri, self.window, self.conv,
                    _bank=self._bank)

    def _repr_fields(self):
        return dict(scales=self.scales, n_orientations=self.n_orientations, wavelength=self.wavelength,
                    ri=self.ri, window=self.window, conv=self.conv)
