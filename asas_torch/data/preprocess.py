"""Preprocessing (thesis 3.1.1, SPEC.md section 1): far-field crop, intensity
normalisation and tiling into square cells.

The order is crop -> normalise -> tile. The normalisation mean is taken over
the cropped image (the part that is classified), so a library built from the
same crop has the same reference.

Example:
    >>> import numpy as np
    >>> from asas_torch.config import PreprocessConfig
    >>> from asas_torch.data.preprocess import preprocess_image
    >>> cells = preprocess_image(np.full((500, 500), 0.5, np.float32), PreprocessConfig(), 0.4)
    >>> tuple(cells.cells.shape), cells.grid_shape[0], int(cells.origins[0, 0])
    ((60, 1, 50, 50), (6, 10), 200)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from asas_torch.config import PreprocessConfig

__all__ = [
    "Cells",
    "crop_far_field",
    "normalize_intensity",
    "tile",
    "preprocess_image",
    "preprocess_images",
    "far_field_rows",
]


@dataclass
class Cells:
    """Square cells cut from one or more images.

    Attributes:
        cells: ``(B, 1, s, s)`` float32.
        origins: ``(B, 2)`` int64, ``(row, col)`` of each cell's top-left pixel
            in the coordinates of the original (uncropped) image.
        image_index: ``(B,)`` int64, which input image each cell comes from.
        grid_shape: ``(n_rows, n_cols)`` of the cell grid of each image.
        row_offsets: rows removed from the top of each image before tiling.
    """

    cells: torch.Tensor
    origins: torch.Tensor
    image_index: torch.Tensor
    grid_shape: list[tuple[int, int]] = field(default_factory=list)
    row_offsets: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.cells.shape[0])

    @property
    def cell_size(self) -> int:
        return int(self.cells.shape[-1])

    @property
    def intensities(self) -> torch.Tensor:
        """``(B,)`` mean pixel value of each cell."""
        return self.cells.mean(dim=(1, 2, 3))


def _check_image(image, name: str | None = None) -> None:
    where = f"{name}: " if name else ""
    if not isinstance(image, (np.ndarray, torch.Tensor)):
        raise TypeError(f"{where}expected a numpy array or a tensor, got {type(image).__name__}")
    if image.ndim != 2:
        raise ValueError(f"{where}expected a 2-D grayscale image (H, W), got shape {tuple(image.shape)}")


def far_field_rows(height: int, fraction: float) -> int:
    """Rows discarded from the top of an image of ``height`` rows.

    ``floor(fraction * height)`` (with a tiny tolerance so that 0.4 * 500 is
    200, not 199 from rounding error).
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"far_field_fraction must be in [0, 1), got {fraction}")
    return int(math.floor(fraction * height + 1e-9))


def crop_far_field(image, fraction: float = 0.4):
    """Discard the upper ``fraction`` of an image (the far field).

    Args:
        image: ``(H, W)`` numpy array or tensor.
        fraction: share of the rows to drop from the top, in ``[0, 1)``.

    Returns:
        ``(cropped, row_offset)``: the lower ``H - row_offset`` rows (a view,
        same type as the input) and the number of rows removed,
        ``floor(fraction * H)``.

    Example:
        >>> import numpy as np
        >>> cropped, off = crop_far_field(np.zeros((10, 4)), 0.4)
        >>> cropped.shape, off
        ((6, 4), 4)
    """
    _check_image(image)
    offset = far_field_rows(int(image.shape[0]), fraction)
    return image[offset:], offset


def normalize_intensity(image, reference_mean: float):
    """Scale an image so that its mean equals ``reference_mean``.

    A pure multiplication (the thesis's intensity normalisation), so texture
    contrast scales with it and values may end above 1. An image whose mean
    is zero (all black) or not finite is returned unchanged (no NaN).

    Args:
        image: ``(H, W)`` (or any shape) numpy array or tensor.
        reference_mean: the target mean, e.g. the training library's mean
            cell intensity.

    Returns:
        The scaled image, float32, same type as the input.

    Example:
        >>> import numpy as np
        >>> normalize_intensity(np.array([[0.1, 0.3]]), 0.4).round(4)
        array([[0.2, 0.6]], dtype=float32)
    """
    if not math.isfinite(float(reference_mean)) or reference_mean < 0:
        raise ValueError(f"reference_mean must be a finite non-negative number, got {reference_mean}")
    if isinstance(image, torch.Tensor):
        image = image.to(torch.float32)
        mean = float(image.double().mean()) if image.numel() else 0.0
        if not math.isfinite(mean) or mean <= 0.0:
            return image.clone()
        return image * (reference_mean / mean)
    image = np.asarray(image, dtype=np.float32)
    mean = float(image.mean(dtype=np.float64)) if image.size else 0.0
    if not math.isfinite(mean) or mean <= 0.0:
        return image.copy()
    return (image * np.float32(reference_mean / mean)).astype(np.float32)


def _tile_one(image, cell_size: int, name: str | None):
    _check_image(image, name)
    h, w = int(image.shape[0]), int(image.shape[1])
    if cell_size > h or cell_size > w:
        where = f"{name}: " if name else ""
        raise ValueError(
            f"{where}cell size {cell_size} is larger than the image ({h}x{w} after cropping); "
            f"no complete cell fits"
        )
    t = image if isinstance(image, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(image))
    t = t.to(torch.float32)
    nr, nc = h // cell_size, w // cell_size
    # (nr*s, nc*s) -> (nr, s, nc, s) -> (nr, nc, s, s): row-major over the grid.
    cells = t[: nr * cell_size, : nc * cell_size].reshape(nr, cell_size, nc, cell_size).permute(0, 2, 1, 3)
    cells = cells.reshape(nr * nc, 1, cell_size, cell_size).contiguous()
    rows = torch.arange(nr, dtype=torch.int64) * cell_size
    cols = torch.arange(nc, dtype=torch.int64) * cell_size
    origins = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(-1, 2)
    return cells, origins, (nr, nc)


def tile(
    image_or_images,
    cell_size: int,
    row_offsets: int | Sequence[int] | None = None,
    names: str | Sequence[str | None] | None = None,
) -> Cells:
    """Cut images into non-overlapping ``cell_size`` squares; partial cells
    at the right and bottom edges are dropped.

    Args:
        image_or_images: one ``(H, W)`` array / tensor or a list of them
            (sizes may differ).
        cell_size: side of the square cells in pixels.
        row_offsets: rows already cropped from the top of each image (added
            to the origins' row so they are in original coordinates).
        names: file name of each image, for error messages.

    Returns:
        :class:`Cells` with cells ``(B, 1, s, s)`` in row-major grid order per
        image, images one after another.

    Raises:
        ValueError: ``cell_size`` is not positive or larger than an image
            (the message names the sizes and the file when known).

    Example:
        >>> import numpy as np
        >>> c = tile(np.zeros((5, 7), np.float32), 2)
        >>> tuple(c.cells.shape), c.grid_shape, c.origins[-1].tolist()
        ((6, 1, 2, 2), [(2, 3)], [2, 4])
    """
    if isinstance(cell_size, bool) or not isinstance(cell_size, (int, np.integer)) or cell_size <= 0:
        raise ValueError(f"cell_size must be a positive integer, got {cell_size!r}")
    cell_size = int(cell_size)
    single = isinstance(image_or_images, (np.ndarray, torch.Tensor))
    images = [image_or_images] if single else list(image_or_images)
    n = len(images)
    if row_offsets is None:
        offsets = [0] * n
    elif isinstance(row_offsets, (int, np.integer)):
        offsets = [int(row_offsets)] * n
    else:
        offsets = [int(o) for o in row_offsets]
    if isinstance(names, str) or names is None:
        names_list = [names] * n
    else:
        names_list = list(names)
    if len(offsets) != n or len(names_list) != n:
        raise ValueError(f"got {n} images but {len(offsets)} row offsets and {len(names_list)} names")

    all_cells, all_origins, all_index, grids = [], [], [], []
    for i, (img, off, name) in enumerate(zip(images, offsets, names_list)):
        cells, origins, grid = _tile_one(img, cell_size, name)
        origins[:, 0] += off
        all_cells.append(cells)
        all_origins.append(origins)
        all_index.append(torch.full((cells.shape[0],), i, dtype=torch.int64))
        grids.append(grid)
    if n == 0:
        return Cells(
            torch.zeros((0, 1, cell_size, cell_size)),
            torch.zeros((0, 2), dtype=torch.int64),
            torch.zeros((0,), dtype=torch.int64),
        )
    return Cells(
        cells=torch.cat(all_cells),
        origins=torch.cat(all_origins),
        image_index=torch.cat(all_index),
        grid_shape=grids,
        row_offsets=offsets,
    )


def preprocess_image(
    image,
    config: PreprocessConfig | None = None,
    reference_mean: float | None = None,
    name: str | None = None,
) -> Cells:
    """Crop, normalise and tile one image (SPEC.md section 1).

    Args:
        image: ``(H, W)`` float grayscale array or tensor.
        config: :class:`~asas_torch.config.PreprocessConfig` (defaults when
            None): ``far_field_fraction``, ``cell_size``,
            ``intensity_normalization``.
        reference_mean: the library's mean intensity; the image is normalised
            to it when given and ``intensity_normalization == "image"``.
        name: the file name, for error messages.

    Returns:
        :class:`Cells` with origins in original image coordinates.

    Raises:
        ValueError: the cell size is larger than the cropped image.
    """
    config = config or PreprocessConfig()
    _check_image(image, name)
    cropped, offset = crop_far_field(image, config.far_field_fraction)
    if config.intensity_normalization == "image" and reference_mean is not None:
        cropped = normalize_intensity(cropped, reference_mean)
    elif config.intensity_normalization not in ("image", "none"):
        raise ValueError(
            f"preprocess.intensity_normalization: {config.intensity_normalization!r} is not allowed; "
            f"expected 'image' or 'none'"
        )
    return tile(cropped, config.cell_size, row_offsets=offset, names=name)


def preprocess_images(
    images: Sequence,
    config: PreprocessConfig | None = None,
    reference_mean: float | None = None,
    names: Sequence[str | None] | None = None,
) -> Cells:
    """:func:`preprocess_image` over several images, all cells in one batch
    (``image_index`` says which image each cell came from)."""
    images = list(images)
    names = list(names) if names is not None else [None] * len(images)
    parts = [preprocess_image(img, config, reference_mean, nm) for img, nm in zip(images, names)]
    if not parts:
        s = (config or PreprocessConfig()).cell_size
        return tile([], s)
    index = [torch.full((len(p),), i, dtype=torch.int64) for i, p in enumerate(parts)]
    return Cells(
        cells=torch.cat([p.cells for p in parts]),
        origins=torch.cat([p.origins for p in parts]),
        image_index=torch.cat(index),
        grid_shape=[p.grid_shape[0] for p in parts],
        row_offsets=[p.row_offsets[0] for p in parts],
    )
