"""The archive's one dataset: each product read once (pixels and label
metadata), checked, cropped, normalised and tiled into cells.

:class:`ProductDataset` is a ``torch.utils.data.Dataset`` with one item per
product: a :class:`PreparedProduct` holding its cells, or the reason it
cannot be used (unreadable, over the pixel cap, all one value, smaller than
a cell). Nothing raises for one bad product: a batch job lists it and goes
on. :func:`prefetched` iterates a dataset with one background thread reading
ahead (decoding releases the GIL), so reading overlaps describing.

Example:
    >>> from asas_torch.archive.products import ProductDataset
    >>> ds = ProductDataset(["frame.png"], PreprocessConfig())  # doctest: +SKIP
    >>> item = ds[0]; item.cells.shape, item.meta["product_id"]  # doctest: +SKIP
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np
import torch

from asas_torch.config import PreprocessConfig
from asas_torch.data.preprocess import preprocess_image

__all__ = ["PreparedProduct", "ProductDataset", "prefetched", "unusable_reason"]


@dataclass
class PreparedProduct:
    """One product ready to describe, or the reason it is not.

    Attributes:
        index: position in the dataset.
        path: the path as found; ``key`` its resolved form (the identity used
            for resuming and in the output rows).
        cells: ``(n, 1, s, s)`` float32, normalised as the library's were.
        origins: ``(n, 2)`` int64 ``(row, col)`` of each cell in the image.
        grid: ``(rows, cols)`` of the cell grid; ``row_offset`` the first
            analysed row (below the far field).
        shape: ``(H, W)`` as read.
        meta: the label's metadata (:class:`~asas_torch.data.pds.ProductMeta`
            as a dict).
        error: why the product was skipped (then ``cells`` is None).
    """

    index: int
    path: str
    key: str
    cells: torch.Tensor | None = None
    origins: np.ndarray | None = None
    grid: tuple[int, int] = (0, 0)
    row_offset: int = 0
    shape: tuple[int, int] = (0, 0)
    meta: dict = field(default_factory=dict)
    error: str | None = None


def unusable_reason(image: np.ndarray) -> str | None:
    """Why an image that was read holds nothing to classify: every pixel
    one value (an all-NaN product reads as all zeros), or None."""
    lo, hi = float(image.min()), float(image.max())
    if not hi > lo:
        return f"every pixel has the same value ({lo:g}): nothing to classify"
    return None


class ProductDataset(torch.utils.data.Dataset):
    """One :class:`PreparedProduct` per product path.

    Args:
        items: ``(path, key)`` pairs (or plain paths, then ``key = path``).
        preprocess: crop / cell size / normalisation (the library's).
        read: :class:`~asas_torch.config.ReadConfig` (PDS scaling, pixel cap).
        reference_mean: the library's mean intensity, for
            ``intensity_normalization == "image"``.
    """

    def __init__(self, items: Sequence, preprocess: PreprocessConfig | None = None, read=None,
                 reference_mean: float | None = None):
        self.items = [(str(i[0]), str(i[1])) if isinstance(i, (tuple, list)) else (str(i), str(i)) for i in items]
        self.preprocess = preprocess or PreprocessConfig()
        self.read = read
        self.reference_mean = reference_mean

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> PreparedProduct:
        from asas_torch.data.readers import ImageReadError, read_product

        path, key = self.items[i]
        item = PreparedProduct(index=i, path=path, key=key)
        try:
            image, meta = read_product(path, self.read)
            item.meta = meta.as_row()
            reason = unusable_reason(image)
            if reason:
                item.error = reason
                return item
            tiles = preprocess_image(image, self.preprocess, self.reference_mean, name=path)
        except ImageReadError as exc:
            item.error = exc.reason
            return item
        except ValueError as exc:  # our own checks (e.g. cell size larger than the image)
            item.error = str(exc).removeprefix(f"{path}: ")
            return item
        except Exception as exc:  # a batch job skips whatever breaks one file
            item.error = f"{type(exc).__name__}: {exc}"
            return item
        item.cells = tiles.cells
        item.origins = tiles.origins.numpy()
        item.grid = tuple(int(g) for g in tiles.grid_shape[0])
        item.row_offset = int(tiles.row_offsets[0])
        item.shape = (int(image.shape[0]), int(image.shape[1]))
        return item


def prefetched(dataset, ahead: int = 2) -> Iterator:
    """``dataset[0], dataset[1], ...`` in order, read by one background
    thread at most ``ahead`` items in front (memory stays bounded). Measured
    on 500x500 PNGs, two cores: overlapping decoding with describing lifted
    the in-process archive path from 42% to about 50% of the decode rate."""
    n = len(dataset)
    ahead = max(1, int(ahead))
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="asas-read") as pool:
        queue: deque = deque(pool.submit(dataset.__getitem__, i) for i in range(min(ahead, n)))
        nxt = len(queue)
        while queue:
            item = queue.popleft().result()
            if nxt < n:
                queue.append(pool.submit(dataset.__getitem__, nxt))
                nxt += 1
            yield item
