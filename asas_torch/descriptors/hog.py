"""Simplified HOG: multi-scale, magnitude-weighted orientation histograms.

References:
    Thesis 3.2.2 (algorithm, centralised bins, RI) and 3.4.2 (the 1/sigma
    image sizes 50, 25, 12, 8 for a 50x50 cell).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from asas_torch.config import DESCRIPTOR_SCALES
from asas_torch.kernels import fused_cpu

from ._base import Descriptor
from ._checks import check_cells, check_option, check_scales
from .filters import resize_matrix
from .rotation import RI_MODES, mirror_symmetric, rotate_invariant

__all__ = ["HOG", "hog", "hog_scale_sizes", "NORMALIZE_MODES", "RESIZE_MODES", "MAGNITUDE_MODES"]

NORMALIZE_MODES = ("none", "l1", "l2")
RESIZE_MODES = ("1/sigma", "0.5/sigma")
MAGNITUDE_MODES = ("mean", "sum")


def _factor(sigma: float, resize: str) -> float:
    return (1.0 if resize == "1/sigma" else 0.5) / sigma


def hog_scale_sizes(n: int, scales, resize: str = "1/sigma") -> list[int]:
    """Side of a ``n``-pixel cell at each scale: ``floor(n * factor)`` (50 -> 50, 25, 12, 8)."""
    return [max(1, int(math.floor(n * _factor(s, resize) + 1e-9))) for s in scales]


def hog_min_size(scales, resize: str = "1/sigma") -> int:
    """Smallest cell side that leaves at least 3x3 pixels at every scale."""
    return max(3, max(int(math.ceil(3.0 / _factor(s, resize) - 1e-9)) for s in scales))


#: Cells per internal block of the torch path (GEMMs): larger blocks spill
#: the caches and make the allocator map fresh pages on every call (measured
#: 25% slower at 2,048). The fused CPU resize keeps no intermediates and
#: takes the batch in one call.
_SUB_BATCH = 512


class _ResizePlan(NamedTuple):
    """The resize of one cell size: float64 CPU matrices and their layout."""

    rows: dict  # scale index -> (m_h, h) row matrix, resized scales only
    cols: np.ndarray  # (w, sum of widths): the column matrices of the resized scales, stacked
    widths: tuple  # m_w of each resized scale, in order
    identity: tuple  # per scale: the cell's own size (no resize)


@lru_cache(maxsize=64)
def _resize_plan(h: int, w: int, scales: tuple, resize: str) -> _ResizePlan:
    # A scale whose size is the cell's own (sigma 1 at 1/sigma) is the
    # identity and skipped; the column matrices of all resized scales are
    # stacked so their column pass is one GEMM over the batch.
    hs, ws = hog_scale_sizes(h, scales, resize), hog_scale_sizes(w, scales, resize)
    identity = tuple(mh == h and mw == w for mh, mw in zip(hs, ws))
    rows = {s: resize_matrix(h, hs[s]) for s, same in enumerate(identity) if not same}
    cols = [resize_matrix(w, ws[s]) for s, same in enumerate(identity) if not same]
    cols_all = np.ascontiguousarray(np.concatenate(cols, 0).T) if cols else np.zeros((w, 0))
    return _ResizePlan(rows, cols_all, tuple(c.shape[0] for c in cols), identity)


def _check_mirror(mirror) -> None:
    if not isinstance(mirror, bool):
        raise ValueError(f"mirror: expected True or False, got {mirror!r}")


def _on(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return t.to(device=x.device, dtype=x.dtype)


def _column_matrices(cols_all: torch.Tensor, widths) -> list:
    """The ``(m_w, w)`` column matrix of each resized scale, from their
    stacked ``(w, >= sum m_w)`` form (views)."""
    out, start = [], 0
    for m in widths:
        out.append(cols_all[:, start : start + m].T)
        start += m
    return out


def _fused_resize(x, rows, cols_all, widths) -> bool:
    """Whether the CPU kernel does the resize (:func:`~asas_torch.kernels.hog_histograms_separable`):
    ``x`` takes the fused kernels and every row and column matrix is banded."""
    if not fused_cpu(x):
        return False
    from asas_torch.kernels import banded_rows_apply

    return banded_rows_apply(rows) and banded_rows_apply(_column_matrices(cols_all, widths))


def _hog_block(x, rows, cols_all, widths, identity, n_orientations, magnitude, fused_resize):
    """``(b, h, w)`` cells -> ``(b, S, n_orientations)`` histograms; ``rows``
    (``(m_h, h)`` per resized scale) and ``cols_all`` (``(w, sum m_w)``, the
    column matrices stacked) on ``x``'s device in its dtype; ``fused_resize``:
    :func:`_fused_resize` of them."""
    # A constant cell must give exactly zero, but the resize of a constant is
    # constant only up to rounding (its rows sum to 1 up to rounding), which
    # l1/l2 would blow up into a histogram of noise. With the cell's own size
    # among the scales, a cell is constant iff its gradients there are all
    # zero (the [-1 0 1] differences with replicated borders vanish only on a
    # constant image), so such cells are zeroed afterwards. Without it each
    # cell's first pixel is subtracted (gradients ignore the offset and the
    # resize keeps it), which costs a pass over the block.
    if not any(identity):
        x = x - x[:, :1, :1]
    sizes = iter([r.shape[0] * m for r, m in zip(rows, widths)])
    factors = [1.0 / (x.shape[1] * x.shape[2] if same else next(sizes)) if magnitude == "mean" else 1.0
               for same in identity]
    if fused_resize:
        from asas_torch.kernels import hog_histograms_separable

        # Both passes of the resize in the kernel, per cell and banded, while
        # the cell is in cache: no GEMM, and no resized image goes through
        # memory (docs/descriptors.md, "Measured").
        return hog_histograms_separable(x, rows, _column_matrices(cols_all, widths), identity, n_orientations,
                                        factors)
    t = torch.matmul(x, cols_all) if widths else x[:, :, :0]  # (b, h, sum of widths)
    smalls = []
    k = start = 0
    for same in identity:
        if same:
            smalls.append(x)
        else:
            smalls.append(torch.matmul(rows[k], t[:, :, start : start + widths[k]]))  # (b, m_h, m_w)
            start += widths[k]
            k += 1
    if fused_cpu(x):
        from asas_torch.kernels import hog_histograms

        return hog_histograms(smalls, n_orientations, factors)  # every scale in one call
    return torch.stack([_orientation_hist_torch(s, n_orientations) * f for s, f in zip(smalls, factors)], 1)


def _hog_descriptors(cells, rows, cols, plan, n_orientations, magnitude, ri, mirror):
    """``(B, 1, h, w)`` checked cells -> ``(B, S * K)`` rotated (and, with
    ``mirror``, mirror-symmetrised) bins, with the
    resize matrices ``rows`` (one per resized scale) and ``cols`` (stacked),
    any device and dtype: they are moved to the cells' device and dtype."""
    dtype = torch.float64 if cells.dtype == torch.float64 else torch.float32
    x = cells[:, 0].to(dtype)
    rows = [_on(r, x) for r in rows]
    cols = _on(cols, x)
    fused = _fused_resize(x, rows, cols, plan.widths)
    if dtype == torch.float32 and not fused:
        # Zero columns up to a multiple of 8 (the AVX width) make the skinny
        # column GEMM about 15% faster; the extra columns are never read and
        # the results matched the unpadded ones bit for bit. float64 stays
        # unpadded: there the GEMM's summation order changed the last bit.
        cols = F.pad(cols, (0, -cols.shape[1] % 8))
    # On the CPU, the torch path's sub-batches keep its intermediates in
    # cache; the fused resize keeps none, so it takes the batch in one call
    # (one parallel region, not one per sub-batch).
    step = x.shape[0] if fused or x.device.type != "cpu" else _SUB_BATCH
    hist = torch.cat([_hog_block(x[i : i + step], rows, cols, plan.widths, plan.identity, n_orientations, magnitude,
                                 fused) for i in range(0, x.shape[0], step)])
    # Constant cells (see _hog_block) are zeroed, then the bins rolled.
    constant_scale = plan.identity.index(True) if any(plan.identity) else -1
    if fused_cpu(hist):
        from asas_torch.kernels import hog_finish

        return hog_finish(hist, constant_scale, ri, mirror)  # all in one pass (0.5 us per cell in torch ops)
    if constant_scale >= 0:
        constant = hist[:, constant_scale].sum(1) == 0
        if bool(constant.any()):
            hist = hist.masked_fill(constant[:, None, None], 0.0)
    hist = rotate_invariant(hist, ri)
    return (mirror_symmetric(hist) if mirror else hist).flatten(1)


def _gradients(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``[-1 0 1]`` and its transpose, correlated, with replicated borders.

    ``kornia.filters.spatial_gradient`` in ``"diff"`` mode, unnormalised (its
    normalised form is half of this); kornia always replicates the border,
    which gives every pixel a gradient (one-sided at the edge) and adds no
    artificial edge, unlike zero padding. Any device, differentiable.
    """
    from kornia.filters import spatial_gradient

    g = spatial_gradient(img[:, None], mode="diff", normalized=False)[:, 0]  # (B, 2, m, n)
    return g[:, 0], g[:, 1]


def _orientation_hist_torch(img: torch.Tensor, n_orientations: int) -> torch.Tensor:
    """``(B, m, n)`` images -> ``(B, n_orientations)`` magnitude sums, as torch
    ops (any device, differentiable; the CPU runs the fused kernel instead)."""
    dx, dy = _gradients(img)
    mag = torch.sqrt(torch.addcmul(dx * dx, dy, dy)).flatten(1)  # 2x faster than hypot here
    # Folded orientation: atan(dy / dx) equals atan2(dy, dx) modulo pi, which
    # is all a [0, 180) histogram needs, and is faster than atan2. dx = 0 gives
    # +-inf -> +-pi/2 (90 deg, as it should); 0/0 (no gradient, zero weight)
    # is mapped to 0.
    width = math.pi / n_orientations
    if n_orientations % 2:
        # Odd counts: sector edges of the atan range do not fall on bin edges.
        theta = torch.atan2(dy, dx).flatten(1)  # (-pi, pi]
        b = torch.floor((theta + (math.pi + width / 2)) / width).long() % n_orientations
        return img.new_zeros((img.shape[0], n_orientations)).scatter_add_(1, b, mag)
    phi = torch.nan_to_num_(torch.atan(dy / dx), nan=0.0).flatten(1)  # [-pi/2, pi/2]
    # Sector s = floor((phi + pi/2) / width + 1/2) in [0, n]; the argument is
    # positive, so truncation is floor (straight to int64: a third faster than
    # via int32). phi = 0 (theta 0 or 180) is sector n/2.
    # Bin k (centred on k * width, bin 0 wrapping around 180) collects sectors
    # (k + n/2) mod n, plus sector n for the bin of 90 deg; the fold is done
    # on the n + 1 sums, not per pixel.
    sector = phi.mul_(1.0 / width).add_(math.pi / 2 / width + 0.5).long()
    sums = img.new_zeros((img.shape[0], n_orientations + 1)).scatter_add_(1, sector, mag)
    half = n_orientations // 2
    hist = torch.roll(sums[:, :n_orientations], -half, dims=1)
    hist[:, (n_orientations - half) % n_orientations] += sums[:, n_orientations]
    return hist


def hog(
    cells: torch.Tensor,
    scales=DESCRIPTOR_SCALES,
    n_orientations: int = 8,
    ri: str = "local",
    normalize: str = "none",
    resize: str = "1/sigma",
    magnitude: str = "mean",
    mirror: bool = True,
    _checked: bool = False,
    _ops=None,
) -> torch.Tensor:
    """Simplified multi-scale HOG of a batch of cells.

    Each cell is resized (antialiased, linear) by ``1/sigma`` (or ``0.5/sigma``)
    per scale; gradients from ``[-1 0 1]`` and its transpose; each pixel's
    magnitude ``sqrt(dx^2 + dy^2)`` is added to the bin of its orientation
    ``atan2(dy, dx)`` folded into ``[0, 180)``, with ``n_orientations``
    centralised bins (bin ``k`` centred at ``k * 180 / n`` deg, bin 0 wrapping
    around 180). ``magnitude="mean"`` divides each scale's bins by its pixel
    count; then rotational invariance, mirror symmetry and normalisation
    over all bins.

    Args:
        cells: ``(B, 1, h, w)`` float cells in [0, 1].
        scales: sigmas (default :data:`asas_torch.config.DESCRIPTOR_SCALES`, 1, 2, 4; thesis: 1, 2, 4, 6).
        n_orientations: bins per scale (8).
        ri: "none", "local" or "global" (see :mod:`.rotation`).
        normalize: "none", "l1" or "l2" over the whole descriptor (zero
            descriptors stay zero).
        resize: "1/sigma" (3.4.2 sizes) or "0.5/sigma" (3.2.2 text).
        magnitude: "mean" (per-pixel mean per scale) or "sum".
        mirror: average each scale's bins with their reflection, which is
            the mean of the descriptors of the cell and its mirror image
            (:func:`~asas_torch.descriptors.rotation.mirror_symmetric`).

    Returns:
        ``(B, len(scales) * n_orientations)`` float32.

    Example:
        >>> hog(torch.rand(4, 1, 50, 50)).shape
        torch.Size([4, 24])

    References:
        Thesis 3.2.2.
    """
    if not _checked:  # the module checks once in forward
        scales = check_scales(scales)
        check_option("ri", ri, RI_MODES)
        check_option("normalize", normalize, NORMALIZE_MODES)
        check_option("resize", resize, RESIZE_MODES)
        check_option("magnitude", magnitude, MAGNITUDE_MODES)
        _check_mirror(mirror)
        cells = check_cells(cells, hog_min_size(scales, resize), "hog")
    b, _, h, w = cells.shape
    if b == 0:
        return cells.new_zeros((0, len(scales) * n_orientations))
    if _ops is None:
        plan = _resize_plan(h, w, tuple(scales), resize)
        _ops = [torch.from_numpy(r) for r in plan.rows.values()], torch.from_numpy(plan.cols), plan
    desc = _hog_descriptors(cells, *_ops, n_orientations, magnitude, ri, mirror)
    if normalize == "l1":
        desc = desc / desc.sum(1, keepdim=True).clamp_min(1e-12)
    elif normalize == "l2":
        desc = desc / desc.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return desc


class HOG(Descriptor):
    """Simplified HOG as a module: ``(B, 1, h, w) -> (B, 8 * len(scales))``.

    Args: as :func:`hog`, and ``cell_size``, the cell side whose resize
    matrices the module holds as buffers (default 50, the thesis's cells).

    Buffers (float64, not saved in the ``state_dict``: they follow from the
    options): ``resize_rows_{s}`` the ``(m_s, cell_size)`` row matrix of each
    resized scale ``s`` and ``resize_cols`` the column matrices of those
    scales stacked, ``(cell_size, sum m_s)``. These are the tensors forward
    computes with, on their device and cast to the input's dtype, so
    ``HOG().to(device)`` runs there. Cells of another size take matrices
    built for their size (cached on the CPU) and moved to their device.

    Example:
        >>> HOG(ri="local")(torch.rand(2, 1, 50, 50)).shape
        torch.Size([2, 24])
    """

    name = "hog"
    nonfinite_propagates = True  # see Descriptor; tests/test_descriptors_hog.py checks it

    def __init__(
        self,
        scales=DESCRIPTOR_SCALES,
        n_orientations: int = 8,
        ri: str = "local",
        normalize: str = "none",
        resize: str = "1/sigma",
        magnitude: str = "mean",
        cell_size: int = 50,
        mirror: bool = True,
    ):
        super().__init__()
        self.scales = check_scales(scales)
        if not isinstance(n_orientations, int) or n_orientations < 1:
            raise ValueError(f"n_orientations: expected a positive integer, got {n_orientations!r}")
        check_option("ri", ri, RI_MODES)
        check_option("normalize", normalize, NORMALIZE_MODES)
        check_option("resize", resize, RESIZE_MODES)
        check_option("magnitude", magnitude, MAGNITUDE_MODES)
        _check_mirror(mirror)
        self.mirror = mirror
        self.n_orientations, self.ri, self.normalize = n_orientations, ri, normalize
        self.resize, self.magnitude = resize, magnitude
        self.out_dim = len(self.scales) * n_orientations
        if isinstance(cell_size, bool) or not isinstance(cell_size, int) or cell_size < self.min_size:
            raise ValueError(f"cell_size: expected an integer of at least {self.min_size} (the smallest cell "
                             f"these scales allow), got {cell_size!r}")
        self.cell_size = cell_size
        self._plan = _resize_plan(cell_size, cell_size, self.scales, resize)
        # Copies: the plan is shared (cached) and a module's buffers are its own.
        for s, r in self._plan.rows.items():
            self.register_buffer(f"resize_rows_{s}", torch.tensor(r), persistent=False)
        self.register_buffer("resize_cols", torch.tensor(self._plan.cols), persistent=False)

    @property
    def min_size(self) -> int:
        return hog_min_size(self.scales, self.resize)

    @property
    def config(self):
        from asas_torch.config import DescriptorConfig

        return DescriptorConfig(
            name="hog", scales=list(self.scales), n_orientations=self.n_orientations, ri=self.ri,
            normalize=self.normalize, resize=self.resize, hog_magnitude=self.magnitude, hog_mirror=self.mirror,
        )

    @classmethod
    def from_config(cls, cfg) -> "HOG":
        return cls(cfg.scales, cfg.n_orientations, cfg.ri, cfg.normalize, cfg.resize, cfg.hog_magnitude,
                   mirror=cfg.hog_mirror)

    def _describe(self, cells):
        ops = None
        if cells.shape[-2:] == (self.cell_size, self.cell_size):
            ops = [getattr(self, f"resize_rows_{s}") for s in self._plan.rows], self.resize_cols, self._plan
        return hog(cells, self.scales, self.n_orientations, self.ri, self.normalize, self.resize, self.magnitude,
                   self.mirror, _checked=True, _ops=ops)

    def _repr_fields(self):
        return dict(scales=self.scales, n_orientations=self.n_orientations, ri=self.ri, normalize=self.normalize,
                    resize=self.resize, magnitude=self.magnitude, mirror=self.mirror)
