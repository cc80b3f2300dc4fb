"""Dense mode: filter each whole image once, then pool the responses per cell.

Per-cell filtering pads every cell on its own (a 50x50 cell with the 49x49
MR8 kernels is filtered as a 98x98 patch); filtering the image once pads only
the image border, so the work per cell falls to about the cell's own pixels.
The numbers differ from per-cell filtering near cell borders (a pixel there
sees its real neighbours instead of a mirror image), so a library and its
queries must be described in the same mode (``DescriptorConfig.mode``).
Pre-cut cells can only be described in cell mode.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ._base import tile_cells
from .batching import memory_batches
from .filters import DIRECT_MAX_KERNEL, FFTBank, correlate_conv2d, correlate_direct, correlate_fft, fft_size
from .rotation import rotate_invariant

__all__ = ["tile_cells", "dense_gist", "dense_textons"]


#: Side of a dense tile in pixels (about): large enough that the halo is a
#: small share of the tile, small enough that its FFT stays in cache
#: (whole-image FFTs measured 2x slower than per-cell filtering; 150 px
#: tiles were the fastest of 100-300 px for MR8).
TILE_PIXELS = 150


def _tiles(image: torch.Tensor, radius: int, cell_size: int, rows: int, cols: int):
    """Overlapping tiles of a mirror-padded image, each with a ``radius`` halo.

    Returns ``(n_tiles, 1, L, L)`` tiles (``L = t * cell_size + 2 radius``),
    the tile grid and ``t`` (cells per tile side). Only the image border is
    mirrored; inside the image a tile's halo holds the real neighbours.
    """
    t = max(1, min(max(rows, cols), round(TILE_PIXELS / cell_size)))
    step = t * cell_size
    gr, gc = -(-rows // t), -(-cols // t)
    x = F.pad(image, (radius, radius, radius, radius), mode="reflect") if radius else image
    # Extra zeros at the bottom/right only reach cells beyond the grid (dropped).
    need_h, need_w = gr * step + 2 * radius, gc * step + 2 * radius
    x = F.pad(x, (0, max(0, need_w - x.shape[-1]), 0, max(0, need_h - x.shape[-2])))
    side = step + 2 * radius
    tiles = x[0, 0].unfold(0, side, step).unfold(1, side, step)[:gr, :gc]  # (gr, gc, side, side)
    return tiles.reshape(gr * gc, 1, side, side), (gr, gc), t


def _untile(resp: torch.Tensor, grid, t: int, cell_size: int, rows: int, cols: int) -> torch.Tensor:
    """``(n_tiles, C, step, step)`` -> ``(1, C, rows * cell_size, cols * cell_size)``."""
    gr, gc = grid
    step = t * cell_size
    c = resp.shape[1]
    full = resp.reshape(gr, gc, c, step, step).permute(2, 0, 3, 1, 4).reshape(1, c, gr * step, gc * step)
    return full[..., : rows * cell_size, : cols * cell_size]


def _tiled_fft(tiles: torch.Tensor, kernels, radius: int, cache: dict, key, reduce=None, budget: int = 12 * 2**20):
    """Valid FFT correlation of halo tiles with ``kernels``, in sub-batches of tiles."""
    side = tiles.shape[-1]
    full = (key, side)
    if full not in cache:
        n = fft_size(side)
        cache[full] = FFTBank(kernels, (n, n))
    fb = cache[full]
    parts = []
    for sl in memory_batches(tiles.shape[0], fb.bytes_per_cell(), budget):
        r = correlate_fft(tiles[sl], fb, padded=True)
        parts.append(reduce(r) if reduce else r)
    return torch.cat(parts)


def dense_gist(images: torch.Tensor, bank: list, reference: bool, cell_size: int, ri: str) -> torch.Tensor:
    """GIST per cell from whole-image Gabor responses (mirror at the image border only).

    Kernels up to ``DIRECT_MAX_KERNEL`` are applied to the whole image with
    one ``conv2d``; larger ones by FFT over overlapping tiles whose halos hold
    the real neighbours (the separable path needs each cell's own border).

    Args:
        images: ``(N, 1, H, W)``; bank: the module's per-scale Gabor kernels.
        reference: every scale through ``kornia.filters.filter2d`` on the
            whole image (``conv="direct"``, the reference path).

    Returns:
        ``(N, rows, cols, S * n)``.
    """
    n_img, _, h, w = images.shape
    rows, cols = h // cell_size, w // cell_size
    out = []
    for img in images:  # one whole image at a time (bounded memory)
        x = img[None]
        per_scale = []
        for s in bank:
            n = s.kernels.shape[0]
            if reference or s.side <= DIRECT_MAX_KERNEL:
                resp = (correlate_direct if reference else correlate_conv2d)(x, s.weight(x.device, x.dtype))
                re, im = resp[:, :n], resp[:, n:]
                mag = torch.addcmul(re * re, im, im).sqrt_()[..., : rows * cell_size, : cols * cell_size]
            else:
                tiles, grid, t = _tiles(x, s.radius, cell_size, rows, cols)
                mag = _tiled_fft(tiles, s.kernels, s.radius, s._fft, "dense", reduce=torch.abs)
                mag = _untile(mag.to(x.dtype), grid, t, cell_size, rows, cols)
            per_scale.append(F.avg_pool2d(mag, cell_size))  # (1, n, rows, cols)
        hist = torch.stack(per_scale, 1)[0]  # (S, n, rows, cols)
        out.append(hist.permute(2, 3, 0, 1).reshape(rows * cols, len(bank), -1))
    desc = rotate_invariant(torch.cat(out), ri)
    return desc.reshape(n_img, rows, cols, -1)


def dense_textons(images: torch.Tensor, mr8, textons: torch.Tensor, cell_size: int) -> torch.Tensor:
    """Texton histograms per cell from whole-image MR8 responses.

    Returns:
        ``(N, rows, cols, k)``, each histogram summing to 1.
    """
    n_img, _, h, w = images.shape
    rows, cols = h // cell_size, w // cell_size
    k = textons.shape[0]
    out = []
    for img in images:
        tiles, grid, t = _tiles(img[None], mr8.radius, cell_size, rows, cols)
        mr = _tiled_fft(tiles, mr8.kernels, mr8.radius, mr8._fft, "dense", reduce=mr8.reduce)
        mr = _untile(mr.to(img.dtype), grid, t, cell_size, rows, cols)  # (1, 8, rows*cs, cols*cs)
        x2 = mr[0].flatten(1).T  # (pixels, 8)
        tx = textons.to(x2.device, x2.dtype)
        label = torch.addmm(tx.pow(2).sum(1), x2, tx.T, alpha=-2).argmin(1)
        ii = torch.arange(rows * cell_size, device=x2.device) // cell_size
        jj = torch.arange(cols * cell_size, device=x2.device) // cell_size
        cell = (ii[:, None] * cols + jj[None, :]).flatten()
        counts = torch.bincount(cell * k + label, minlength=rows * cols * k).reshape(rows, cols, k)
        out.append(counts.to(torch.float32) / float(cell_size * cell_size))
    return torch.stack(out)
