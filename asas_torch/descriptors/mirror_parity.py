"""Mirror-border correlation as cosine and sine transforms, by matrix products.

A cell mirror-padded without repeating its edge (torch ``"reflect"``, scipy
``mode="mirror"``) and extended to the whole plane is periodic, with period
``P = 2 (h - 1)`` by ``Q = 2 (w - 1)``, and even about row 0 and column 0
(:mod:`.mirror_fft`). Split a kernel into its four parity parts,
``k = k_ee + k_eo + k_oe + k_oo`` (even or odd in the row offset, then in
the column offset). The correlation of the even extension with each part
has that part's parity. It is therefore fixed by its values on the cell,
and it is a product of real matrices on the cell's ``h x w`` frequencies
(a type-I cosine transform ``A_+`` for even, sine ``A_-`` for odd)::

    E = A_+^h x (A_+^w)^T                (the extension's spectrum, real)
    c_pq = A_p^h (E * H_pq) (A_q^w)^T    (H_pq: the part's spectrum, real)

This is the mirror-border correlation exactly, with no 2x period and no
complex numbers. Each product is a GEMM of ``h`` or ``w`` deep. The MR8
bank's rotated Gaussian derivatives each have one parity part (the axis
filters, the Gaussian, the LoG) or two (the others, edges ``eo + oe`` and
bars ``ee + oo``). The filters at ``a`` and ``pi - a`` share their parts up
to sign, so the 38 filters are sums of 38 parts, one transform of
``h x w`` each. For 50 x 50 cells that is 19 MFLOP a cell in GEMMs, against
the mirror FFT's 7 complex 98 x 98 transforms, and the transforms
measured about 3x faster on one thread of an AMD EPYC (docs/descriptors.md). GEMM work grows
as ``h w (h + w)`` and FFT work as ``h w log(h w)``, so for large cells
:meth:`MR8.fused_path <asas_torch.descriptors.textons.MR8.fused_path>`
keeps the FFT.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["ParityBank", "parity_work", "parity_components", "parity_responses"]

#: The four parities (row, column) of a kernel's parts: +1 even, -1 odd.
PARITIES = ((1, 1), (1, -1), (-1, 1), (-1, -1))


def _parts(k: np.ndarray) -> dict:
    """The non-zero parity parts of one kernel, ``{(p, q): part}``."""
    rows, cols, both = k[::-1, :], k[:, ::-1], k[::-1, ::-1]
    scale = np.abs(k).max()
    parts = {}
    for p, q in PARITIES:
        part = (k + p * rows + q * cols + p * q * both) / 4
        if np.abs(part).max() > 1e-12 * scale:  # a rounding residue is no part (e.g. cos(pi/2) != 0)
            parts[(p, q)] = part
    return parts


def _spectrum(part: np.ndarray, parity: tuple, period: tuple, h: int, w: int) -> np.ndarray:
    """``H_pq``: the part's correlation spectrum on the ``h x w`` frequencies
    (the signs of the inverse sine transforms folded in), over ``P Q``."""
    r = part.shape[-1] // 2
    buf = np.zeros(period)
    offsets = np.arange(-r, r + 1)
    buf[np.ix_(offsets % period[0], offsets % period[1])] = part  # centre at the origin, wrapped
    spec = np.fft.fft2(buf)[:h, :w]
    p, q = parity
    # Correlation is the conjugate spectrum; the inverse of an odd axis
    # brings a factor i: ee Re, eo and oe Im, oo -Re (checked against
    # scipy.ndimage in the tests).
    real = spec.imag if p != q else (spec.real if p == 1 else -spec.real)
    return real / (period[0] * period[1])


def _transform(n: int, parity: int) -> np.ndarray:
    """``(n, n)``: the type-I cosine (even) or sine (odd) transform along
    one axis of ``n`` pixels, ``T[i, u] = w_u cos|sin(2 pi i u / (2 (n - 1)))``
    with ``w`` 1 at both ends and 2 between. The cosine one is both the even
    extension's spectrum (``E = T x T^T``) and, with the ``1 / (P Q)`` of
    :func:`_spectrum`, the inverse of an even axis; the sine one the inverse
    of an odd axis."""
    weight = np.where((np.arange(n) == 0) | (np.arange(n) == n - 1), 1.0, 2.0)
    angle = 2 * np.pi * np.outer(np.arange(n), np.arange(n)) / (2 * (n - 1))
    return (np.cos(angle) if parity == 1 else np.sin(angle)) * weight[None, :]


def _sign(part: np.ndarray, known: np.ndarray) -> float:
    """``1`` or ``-1`` where ``part`` is ``known`` or its negative (to 1e-10), else ``0``."""
    tol = 1e-10 * np.abs(known).max()
    return 1.0 if np.abs(part - known).max() <= tol else -1.0 if np.abs(part + known).max() <= tol else 0.0


#: The buffers of one sub-batch: the spectra products, the first GEMM pass, the parts.
_BUFFERS = 3


class ParityBank:
    """A real filter bank as parity parts, for :func:`parity_components`.

    Args:
        kernels: ``(K, k, k)`` real kernels (odd ``k``, at most the mirror
            period ``2 (min(h, w) - 1)``).
        h, w: the cells' size.

    Attributes:
        groups: one ``(parity, first, count)`` per parity, in the order of
            the components: its parts are components ``first .. first + count - 1``.
        n_components: the number of distinct parts (up to sign).
        constant_parts: the components whose part does not sum to zero.
        parts: ``(K, 2)`` int64, the component(s) each kernel sums (the
            second equal to the first where it has one part);
        signs: ``(K, 2)`` float64, their signs (the second 0 where it has one part):
            kernel ``q``'s response is ``signs[q, 0] * c[parts[q, 0]] + signs[q, 1] * c[parts[q, 1]]``.
    """

    def __init__(self, kernels: np.ndarray, h: int, w: int):
        kernels = np.asarray(kernels, dtype=np.float64)
        period = (2 * (h - 1), 2 * (w - 1))
        if kernels.shape[-1] > min(period):
            raise ValueError(f"ParityBank: kernels of {kernels.shape[-1]} do not fit in the mirror period {period}")
        self.size = (h, w)
        self.n_kernels = kernels.shape[0]
        found = {par: [] for par in PARITIES}  # the distinct parts of each parity
        uses = []  # per kernel: [(parity, index in its parity, sign)]
        for q, k in enumerate(kernels):
            use = []
            for par, part in _parts(k).items():
                for i, known in enumerate(found[par]):
                    sign = _sign(part, known)
                    if sign:
                        use.append((par, i, sign))
                        break
                else:
                    found[par].append(part)
                    use.append((par, len(found[par]) - 1, 1.0))
            if len(use) > 2:
                raise ValueError(f"ParityBank: kernel {q} has {len(use)} parity parts; at most 2 are supported")
            uses.append(use)
        self.groups, first, self.n_components = [], {}, 0
        for par in PARITIES:
            if found[par]:
                first[par] = self.n_components
                self.groups.append((par, first[par], len(found[par])))
                self.n_components += len(found[par])
        self.parts = np.zeros((self.n_kernels, 2), np.int64)
        self.signs = np.zeros((self.n_kernels, 2))
        for q, use in enumerate(uses):
            for slot, (par, i, sign) in enumerate(use):
                self.parts[q, slot], self.signs[q, slot] = first[par] + i, sign
            if len(use) == 1:
                self.parts[q, 1] = self.parts[q, 0]
        # Each part's sum, its response to a constant: non-zero for even parts
        # only, and taken as zero where it is rounding (the MR8 filters have
        # zero mean), so that no pass over the outputs adds it.
        parts = [part for par in PARITIES for part in found[par]]
        self._sums = np.array([p.sum() if abs(p.sum()) > 1e-12 * np.abs(p).sum() else 0.0 for p in parts])
        self.constant_parts = np.flatnonzero(self._sums)
        self._spectra = np.stack([_spectrum(part, par, period, h, w) for par in PARITIES for part in found[par]])
        self._matrices = {f"a{axis}{p}": _transform(n, p) for axis, n in (("h", h), ("w", w)) for p in (1, -1)}
        self._on: dict = {}

    def tensors(self, device, dtype) -> dict:
        """The spectra (``"H"``, ``(C, h, w)``) and transform matrices in
        ``dtype`` on ``device``, built once per pair."""
        key = (torch.device(device), dtype)
        if key not in self._on:
            arrays = {"H": self._spectra, "sums": self._sums, **self._matrices}
            self._on[key] = {name: torch.from_numpy(a).to(key[0], dtype) for name, a in arrays.items()}
        return self._on[key]

    def bytes_per_cell(self, double: bool = False) -> int:
        """Bytes of the products of one cell (the spectra products, the first
        pass and the components), for sub-batching."""
        return _BUFFERS * self.n_components * self.size[0] * self.size[1] * (8 if double else 4)

    def flops_per_cell(self) -> int:
        """Multiply-adds x 2 of the transforms (forward and every component's
        inverse) and the spectra products."""
        h, w = self.size
        return 2 * h * w * (h + w) * (1 + self.n_components) + self.n_components * h * w


def parity_work(bank: ParityBank, n_cells: int, device="cpu", double: bool = False) -> torch.Tensor:
    """A reusable buffer for :func:`parity_components` of up to ``n_cells`` cells."""
    dtype = torch.float64 if double else torch.float32
    return torch.empty(n_cells * bank.bytes_per_cell(double) // dtype.itemsize, dtype=dtype, device=device)


def parity_components(x: torch.Tensor, bank: ParityBank, work: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, 1, h, w)`` real cells -> ``(C, B, h, w)``: the correlation of
    each cell's mirror extension with each of the bank's parts, on the cell
    (float64 for float64 input, else float32). ``work``: from
    :func:`parity_work`, for this many cells or more; the result is a view
    of it. (Fresh buffers for the products cost more than the GEMMs: each
    large allocation is new pages to fault in, measured 290 us per 50 x 50
    cell for the products alone.)"""
    dtype = torch.float64 if x.dtype == torch.float64 else torch.float32
    h, w = x.shape[-2:]
    if (h, w) != bank.size:
        raise ValueError(f"parity_components: the bank was built for {bank.size} cells, got {h}x{w}")
    b = x.shape[0]
    size = bank.n_components * b * h * w
    if work is None:
        work = parity_work(bank, b, x.device, dtype == torch.float64)
    if work.dtype != dtype or work.numel() < _BUFFERS * size:
        raise ValueError(f"parity_components: work must hold {_BUFFERS * size} {dtype} values, "
                         f"got {work.numel()} {work.dtype}")
    shape = (bank.n_components, b, h, w)
    products, first_pass, out = (work[i * size:(i + 1) * size].view(shape) for i in range(_BUFFERS))
    m = bank.tensors(x.device, dtype)
    # The transforms run on the cell less its mean, whose response (the
    # part's sum times the mean) is added back: a constant has the largest
    # spectrum value and no other, so in float32 it set the rounding of
    # every product (measured: errors of 1.1e-6 of the largest MR8 response
    # without it, 4e-7 with it).
    cell = x[:, 0].to(dtype)
    mean = cell.mean((-2, -1))
    spec = m["ah1"] @ (cell - mean[:, None, None]) @ m["aw1"].T  # (B, h, w): the even extension's spectrum
    for (p, q), first, count in bank.groups:
        sl = slice(first, first + count)
        # (count, B, h, w) contiguous: each pass is one batched GEMM
        torch.mul(m["H"][sl, None], spec[None], out=products[sl])
        torch.matmul(products[sl], m[f"aw{q}"].T, out=first_pass[sl])
        torch.matmul(m[f"ah{p}"], first_pass[sl], out=out[sl])
    for c in bank.constant_parts:
        out[c] += (m["sums"][c] * mean)[:, None, None]
    return out


def parity_responses(components: torch.Tensor, bank: ParityBank) -> torch.Tensor:
    """``(B, K, h, w)`` responses of every kernel from :func:`parity_components`
    (the torch statement of what :func:`asas_torch.kernels.mr8_parity_histograms` reads)."""
    parts = torch.from_numpy(bank.parts).to(components.device)
    signs = torch.from_numpy(bank.signs).to(components.device, components.dtype)
    resp = signs[:, 0, None, None, None] * components[parts[:, 0]] + signs[:, 1, None, None, None] * components[parts[:, 1]]
    return resp.transpose(0, 1)
