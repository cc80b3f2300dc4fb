"""Scenes: a whole image with a per-pixel label mask, tiled into cells with a
majority label and a purity per cell.

Mask convention (``../shared/data/mars/scenes``, the synthetic generator):
one 8-bit value per pixel, the class index (0 sand, 1 bedrock, 2 gravel for
the default classes); any value ``>= len(classes)`` (other terrain, sky,
255 = no data) counts as unlabelled.

Example:
    >>> from asas_torch.data.scenes import load_scene
    >>> sc = load_scene("122_1_image.png", "122_1_mask.png", min_purity=0.9)  # doctest: +SKIP
    >>> sc.cells.shape, sc.labels.unique()  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from asas_torch.data.preprocess import crop_far_field, tile
from asas_torch.data.readers import ImageReadError, read_image

__all__ = ["SceneCells", "load_scene", "read_mask", "scene_cells", "cell_labels"]


@dataclass
class SceneCells:
    """The cells of one scene.

    Attributes:
        cells: ``(B, 1, s, s)`` float32.
        origins: ``(B, 2)`` int64 ``(row, col)`` in the original image.
        labels: ``(B,)`` int64 majority class per cell, -1 where the cell has
            no labelled pixel.
        purity: ``(B,)`` float32 share of the cell's labelled pixels that carry
            the majority label (0 where none is labelled).
        labelled_frac: ``(B,)`` float32 share of the cell's pixels that carry
            any of the classes.
        image: ``(H, W)`` float32, the whole image as read.
        mask: ``(H, W)`` uint8, the whole mask as read.
        classes: class names.
        grid_shape: ``(n_rows, n_cols)`` of the full cell grid (before any
            purity filter).
        row_offset: rows cropped from the top before tiling.
    """

    cells: torch.Tensor
    origins: torch.Tensor
    labels: torch.Tensor
    purity: torch.Tensor
    labelled_frac: torch.Tensor
    image: np.ndarray
    mask: np.ndarray
    classes: list[str] = field(default_factory=list)
    grid_shape: tuple[int, int] = (0, 0)
    row_offset: int = 0
    image_path: str = ""
    mask_path: str = ""

    def __len__(self) -> int:
        return int(self.cells.shape[0])


def read_mask(path: str | Path) -> np.ndarray:
    """Read a label mask: one 8-bit value per pixel, ``(H, W)`` uint8.

    Raises:
        ImageReadError: missing, undecodable, or not a single-channel mask.
    """
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(path, "mask file not found")
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode not in ("L", "P", "I", "I;16", "1"):
                raise ImageReadError(
                    path, f"a label mask must have one channel of class indices, got PIL mode {im.mode!r}"
                )
            arr = np.array(im)
    except ImageReadError:
        raise
    except Exception as exc:  # PIL raises many kinds (OSError, SyntaxError, ValueError, ...)
        raise ImageReadError(path, f"cannot decode mask ({type(exc).__name__}: {exc})") from None
    if arr.max(initial=0) > 255 or arr.min(initial=0) < 0:
        raise ImageReadError(path, f"mask values must be in 0..255, found {arr.min()}..{arr.max()}")
    return arr.astype(np.uint8)


def cell_labels(mask_cells: torch.Tensor, n_classes: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Majority label, purity and labelled fraction of mask cells.

    Args:
        mask_cells: ``(B, 1, s, s)`` (or ``(B, s, s)``) integer class indices;
            values outside ``0..n_classes-1`` are unlabelled.
        n_classes: number of classes.

    Returns:
        ``(labels (B,) int64, purity (B,) float32, labelled_frac (B,) float32)``;
        label -1 and purity 0 where no pixel is labelled. Ties go to the lower
        class index.
    """
    m = mask_cells.reshape(mask_cells.shape[0], -1).to(torch.int64)
    counts = torch.stack([(m == k).sum(dim=1) for k in range(n_classes)], dim=1)
    labelled = counts.sum(dim=1)
    top, arg = counts.max(dim=1)
    labels = torch.where(labelled > 0, arg, torch.full_like(arg, -1))
    purity = torch.where(labelled > 0, top.double() / labelled.clamp_min(1).double(), torch.zeros_like(top.double()))
    frac = labelled.double() / m.shape[1]
    return labels, purity.float(), frac.float()


def scene_cells(
    image: np.ndarray,
    mask: np.ndarray,
    cell_size: int = 50,
    classes: Sequence[str] = ("sand", "bedrock", "gravel"),
    min_purity: float = 0.0,
    far_field_fraction: float = 0.0,
    image_name: str | None = None,
    mask_name: str | None = None,
) -> SceneCells:
    """:func:`load_scene` on arrays already in memory (e.g. a synthetic scene)."""
    if image.shape != mask.shape:
        raise ValueError(
            f"mask {mask_name or '<mask>'} is {mask.shape[0]}x{mask.shape[1]} but image "
            f"{image_name or '<image>'} is {image.shape[0]}x{image.shape[1]}; they must be the same size"
        )
    if not 0.0 <= min_purity <= 1.0:
        raise ValueError(f"min_purity must be in [0, 1], got {min_purity}")
    classes = list(classes)
    img_c, offset = crop_far_field(image, far_field_fraction)
    msk_c, _ = crop_far_field(mask, far_field_fraction)
    tiled = tile(img_c, cell_size, row_offsets=offset, names=image_name)
    mtiled = tile(torch.from_numpy(msk_c.astype(np.float32)), cell_size)
    labels, purity, frac = cell_labels(mtiled.cells, len(classes))
    keep = torch.ones_like(labels, dtype=torch.bool)
    if min_purity > 0:
        keep = (labels >= 0) & (purity >= min_purity - 1e-9)
    return SceneCells(
        cells=tiled.cells[keep],
        origins=tiled.origins[keep],
        labels=labels[keep],
        purity=purity[keep],
        labelled_frac=frac[keep],
        image=image,
        mask=mask,
        classes=classes,
        grid_shape=tiled.grid_shape[0],
        row_offset=offset,
        image_path=str(image_name or ""),
        mask_path=str(mask_name or ""),
    )


def load_scene(
    image_path: str | Path,
    mask_path: str | Path,
    cell_size: int = 50,
    classes: Sequence[str] = ("sand", "bedrock", "gravel"),
    min_purity: float = 0.0,
    far_field_fraction: float = 0.0,
) -> SceneCells:
    """Read a scene (image + label mask) and tile it into labelled cells.

    Args:
        image_path: the image (any :func:`~asas_torch.data.readers.read_image`
            format).
        mask_path: the mask, same size, one class index per pixel.
        cell_size: side of the cells.
        classes: class names; mask value ``k`` is ``classes[k]``, values
            ``>= len(classes)`` are unlabelled.
        min_purity: keep only labelled cells whose purity is at least this
            (0 keeps every cell, including unlabelled ones with label -1).
        far_field_fraction: share of the upper rows to drop (0 for the
            MarsScapes panoramas, whose upper part is sky).

    Returns:
        :class:`SceneCells`.

    Raises:
        ImageReadError: a file is missing or unreadable.
        ValueError: mask and image differ in size (naming both files and
            sizes), or the cell size is larger than the image.
    """
    image = read_image(image_path)
    mask = read_mask(mask_path)
    return scene_cells(
        image,
        mask,
        cell_size=cell_size,
        classes=classes,
        min_purity=min_purity,
        far_field_fraction=far_field_fraction,
        image_name=str(image_path),
        mask_name=str(mask_path),
    )
