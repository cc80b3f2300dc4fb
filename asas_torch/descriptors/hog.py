"""Simplified HOG: multi-scale, magnitude-weighted orientation histograms.

References:
    Thesis 3.2.2 (algorithm, centralised bins, RI) and 3.4.2 (the 1/sigma
    image sizes 50, 25, 12, 8 for a 50x50 cell).
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
import torch.nn.functional as F

from ._base import Descriptor
from asas_torch.kernels import fused_cpu

from ._checks import check_cells, check_option, check_scales
from .filters import resize_matrix
from .rotation import RI_MODES, rotate_invariant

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


#: Cells per internal block: larger blocks spill the caches and make the
#: allocator map fresh pages on every call (measured 25% slower at 2,048).
_SUB_BATCH = 512


@lru_cache(maxsize=64)
def _resize_ops(h: int, w: int, scales: tuple, resize: str):
    # Row matrices per scale and the column matrices of all resized scales
    # stacked, so their column pass is one GEMM over the batch. A scale whose
    # size is the cell's own (sigma 1 at 1/sigma) is the identity and skipped.
    hs, ws = hog_scale_sizes(h, scales, resize), hog_scale_sizes(w, scales, resize)
    identity = tuple(mh == h and mw == w for mh, mw in zip(hs, ws))
    rows = [torch.from_numpy(resize_matrix(h, m)) for m, same in zip(hs, identity) if not same]
    cols = [torch.from_numpy(resize_matrix(w, m)) for m, same in zip(ws, identity) if not same]
    cols_all = torch.cat(cols, 0).T.contiguous() if cols else torch.zeros(w, 0, dtype=torch.float64)
    # float32: zero columns up to a multiple of 8 (the AVX width) make the
    # skinny column GEMM about 15% faster; the extra columns are never read
    # and the results matched the unpadded ones bit for bit. float64 stays
    # unpadded: there the GEMM's summation order changed the last bit.
    cols32 = F.pad(cols_all.float(), (0, -cols_all.shape[1] % 8))
    return [r.float() for r in rows], cols32, [c.shape[0] for c in cols], rows, cols_all, identity


def _hog_block(x, rows, cols_all, widths, identity, n_orientations, magnitude):
    """``(b, h, w)`` cells -> ``(b, S, n_orientations)`` histograms."""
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
    t = torch.matmul(x, cols_all) if widths else None  # (b, h, sum of widths)
    smalls = []
    k = start = 0
    for same in identity:
        if same:
            smalls.append(x)
        else:
            smalls.append(torch.matmul(rows[k], t[:, :, start : start + widths[k]]))  # (b, m_h, m_w)
            start += widths[k]
            k += 1
    factors = [1.0 / (s.shape[1] * s.shape[2]) if magnitude == "mean" else 1.0 for s in smalls]
    if fused_cpu(x):
        from asas_torch.kernels import hog_histograms

        out = hog_histograms(smalls, n_orientations, factors)  # every scale in one call
    else:
        out = torch.stack([_orientation_hist_torch(s, n_orientations) * f for s, f in zip(smalls, factors)], 1)
    if any(identity):
        constant = out[:, identity.index(True)].sum(1) == 0
        if bool(constant.any()):
            out[constant] = 0.0
    return out


def _gradients(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``[-1 0 1]`` and its transpose, correlated, with replicated borders.

    Replicating the border gives every pixel a gradient (one-sided at the
    edge) and adds no artificial edge, unlike zero padding.
    """
    if torch.is_grad_enabled() and img.requires_grad:  # out= is not differentiable
        p = F.pad(img[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
        return p[:, 1:-1, 2:] - p[:, 1:-1, :-2], p[:, 2:, 1:-1] - p[:, :-2, 1:-1]
    dx = torch.empty_like(img)
    dy = torch.empty_like(img)
    torch.sub(img[:, :, 2:], img[:, :, :-2], out=dx[:, :, 1:-1])
    torch.sub(img[:, :, 1:2], img[:, :, 0:1], out=dx[:, :, 0:1])
    torch.sub(img[:, :, -1:], img[:, :, -2:-1], out=dx[:, :, -1:])
    torch.sub(img[:, 2:], img[:, :-2], out=dy[:, 1:-1])
    torch.sub(img[:, 1:2], img[:, 0:1], out=dy[:, 0:1])
    torch.sub(img[:, -1:], img[:, -2:-1], out=dy[:, -1:])
    return dx, dy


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
    scales=(1.0, 2.0, 4.0, 6.0),
    n_orientations: int = 8,
    ri: str = "local",
    normalize: str = "none",
    resize: str = "1/sigma",
    magnitude: str = "mean",
    _checked: bool = False,
) -> torch.Tensor:
    """Simplified multi-scale HOG of a batch of cells.

    Each cell is resized (antialiased, linear) by ``1/sigma`` (or ``0.5/sigma``)
    per scale; gradients from ``[-1 0 1]`` and its transpose; each pixel's
    magnitude ``sqrt(dx^2 + dy^2)`` is added to the bin of its orientation
    ``atan2(dy, dx)`` folded into ``[0, 180)``, with ``n_orientations``
    centralised bins (bin ``k`` centred at ``k * 180 / n`` deg, bin 0 wrapping
    around 180). ``magnitude="mean"`` divides each scale's bins by its pixel
    count; then rotational invariance and normalisation over all bins.

    Args:
        cells: ``(B, 1, h, w)`` float cells in [0, 1].
        scales: sigmas (thesis: 1, 2, 4, 6).
        n_orientations: bins per scale (8).
        ri: "none", "local" or "global" (see :mod:`.rotation`).
        normalize: "none", "l1" or "l2" over the whole descriptor (zero
            descriptors stay zero).
        resize: "1/sigma" (3.4.2 sizes) or "0.5/sigma" (3.2.2 text).
        magnitude: "mean" (per-pixel mean per scale) or "sum".

    Returns:
        ``(B, len(scales) * n_orientations)`` float32.

    Example:
        >>> hog(torch.rand(4, 1, 50, 50)).shape
        torch.Size([4, 32])

    References:
        Thesis 3.2.2.
    """
    if not _checked:  # the module checks once in forward
        scales = check_scales(scales)
        check_option("ri", ri, RI_MODES)
        check_option("normalize", normalize, NORMALIZE_MODES)
        check_option("resize", resize, RESIZE_MODES)
        check_option("magnitude", magnitude, MAGNITUDE_MODES)
        cells = check_cells(cells, hog_min_size(scales, resize), "hog")
    b, _, h, w = cells.shape
    if b == 0:
        return cells.new_zeros((0, len(scales) * n_orientations))
    rows, cols_all, widths, rows64, cols64, identity = _resize_ops(h, w, scales, resize)
    dtype = torch.float64 if cells.dtype == torch.float64 else torch.float32
    x = cells[:, 0].to(dtype)
    if dtype == torch.float64:
        rows, cols_all = rows64, cols64
    desc = torch.cat(
        [_hog_block(x[i : i + _SUB_BATCH], rows, cols_all, widths, identity, n_orientations, magnitude)
         for i in range(0, b, _SUB_BATCH)]  # sub-batches keep intermediates in cache
    )
    desc = rotate_invariant(desc, ri).flatten(1)
    if normalize == "l1":
        desc = desc / desc.sum(1, keepdim=True).clamp_min(1e-12)
    elif normalize == "l2":
        desc = desc / desc.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return desc


class HOG(Descriptor):
    """Simplified HOG as a module: ``(B, 1, h, w) -> (B, 32)``.

    Args: as :func:`hog`. ``mode`` is accepted for a uniform API; HOG's
    ``describe_image`` always tiles (its per-cell cost is already tiny and a
    per-cell resize must not mix neighbouring cells).

    Example:
        >>> HOG(ri="local")(torch.rand(2, 1, 50, 50)).shape
        torch.Size([2, 32])
    """

    name = "hog"

    def __init__(
        self,
        scales=(1.0, 2.0, 4.0, 6.0),
        n_orientations: int = 8,
        ri: str = "local",
        normalize: str = "none",
        resize: str = "1/sigma",
        magnitude: str = "mean",
        mode: str = "cell",
    ):
        super().__init__(mode)
        self.scales = check_scales(scales)
        if not isinstance(n_orientations, int) or n_orientations < 1:
            raise ValueError(f"n_orientations: expected a positive integer, got {n_orientations!r}")
        check_option("ri", ri, RI_MODES)
        check_option("normalize", normalize, NORMALIZE_MODES)
        check_option("resize", resize, RESIZE_MODES)
        check_option("magnitude", magnitude, MAGNITUDE_MODES)
        self.n_orientations, self.ri, self.normalize = n_orientations, ri, normalize
        self.resize, self.magnitude = resize, magnitude
        self.out_dim = len(self.scales) * n_orientations
        # The [-1 0 1] derivative is applied by slicing; kept as a buffer so
        # the module shows (and saves) the exact kernel it uses.
        self.register_buffer("derivative", torch.tensor([-1.0, 0.0, 1.0]), persistent=False)

    @property
    def min_size(self) -> int:
        return hog_min_size(self.scales, self.resize)

    @property
    def config(self):
        from asas_torch.config import DescriptorConfig

        return DescriptorConfig(
            name="hog", scales=list(self.scales), n_orientations=self.n_orientations, ri=self.ri,
            normalize=self.normalize, resize=self.resize, hog_magnitude=self.magnitude, mode=self.mode,
        )

    @classmethod
    def from_config(cls, cfg) -> "HOG":
        return cls(cfg.scales, cfg.n_orientations, cfg.ri, cfg.normalize, cfg.resize, cfg.hog_magnitude, cfg.mode)

    def _describe(self, cells):
        return hog(cells, self.scales, self.n_orientations, self.ri, self.normalize, self.resize, self.magnitude,
                   _checked=True)

    def _repr_fields(self):
        return dict(scales=self.scales, n_orientations=self.n_orientations, ri=self.ri, normalize=self.normalize,
                    resize=self.resize, magnitude=self.magnitude)
