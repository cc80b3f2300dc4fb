"""Archive overlays: the analysed region of each product rebuilt from
(downscaled) cells and tinted by class, written as an indexed (palette) PNG.

The overlay of a product is written to ``OUT/overlays/<name>.png`` where
``<name>`` is :func:`overlay_name` of the product's key: readable (the last
three path parts, flattened) and unique (a hash of the whole resolved path),
so two files whose names differ only in characters a file name cannot keep
(space, comma, ``/``) never overwrite each other's overlay.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import torch

__all__ = ["overlay_name", "overlay_indexed", "small_cells"]


def overlay_name(key: str | Path) -> str:
    """A flat, safe and unique file name for the overlay of product ``key``
    (its resolved path): ``<last three parts, sanitised>-<8 hex>.png``."""
    text = str(key)
    parts = [p for p in Path(text).with_suffix("").parts[-3:] if p not in ("/", "\\")]
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", "__".join(parts))[:120]
    digest = hashlib.sha1(text.encode("utf-8", "surrogateescape")).hexdigest()[:8]
    return f"{stem}-{digest}.png"


def overlay_indexed(small: np.ndarray, origins: np.ndarray, labels: np.ndarray, row_offset: int, cell_size: int,
                    grid: tuple[int, int], n_classes: int, levels: int) -> np.ndarray:
    """The analysed region rebuilt from (downscaled) cells as palette
    indices (:func:`~asas_torch.viz.overlay.indexed_palette`): class ``k``
    and grey ``g`` give ``k * levels + round(g * (levels - 1) / 255)``,
    unknown ``C * levels``, no cell ``C * levels + 1``. ``small`` is
    ``(n, s', s')`` uint8 grey cells. Decoded with its palette, the overlay
    equals :func:`~asas_torch.viz.overlay.overlay_cells` on the rebuilt
    image with its grey quantised to ``levels`` levels."""
    sp = small.shape[1]
    rows, cols = max(grid[0], 1), max(grid[1], 1)
    r = (origins[:, 0] - row_offset) // cell_size
    c = origins[:, 1] // cell_size
    quant = np.rint(np.arange(256) * ((levels - 1) / 255.0)).astype(np.uint8)
    known = (labels >= 0) & (labels < n_classes)
    base = np.where(known, labels * levels, n_classes * levels).astype(np.uint8)
    key = np.full((rows, cols, sp, sp), n_classes * levels + 1, dtype=np.uint8)
    key[r, c] = base[:, None, None] + np.where(known[:, None, None], quant[small], 0).astype(np.uint8)
    return key.transpose(0, 2, 1, 3).reshape(rows * sp, cols * sp)


def small_cells(cells: torch.Tensor, factor: int) -> np.ndarray:
    """``(n, s/factor, s/factor)`` uint8 copies of cells for the overlays:
    ``factor x factor`` means (a remainder row or column dropped), clipped to
    [0, 1], scaled to 0-255. Summed from strided views: four times faster
    than ``avg_pool2d`` on CPU for 50-px cells."""
    x = cells.detach()[:, 0].numpy()
    if factor > 1 and min(x.shape[1:]) >= factor:
        m, n = x.shape[1] // factor * factor, x.shape[2] // factor * factor
        acc = x[:, 0:m:factor, 0:n:factor].copy()
        for i in range(factor):
            for j in range(factor):
                if i or j:
                    acc += x[:, i:m:factor, j:n:factor]
        x, scale = acc, 255.0 / (factor * factor)
    else:
        x, scale = x.copy(), 255.0
    x *= scale
    np.clip(x, 0, 255, out=x)
    return np.rint(x, out=x).astype(np.uint8)
