"""The common shape of every descriptor module."""

from __future__ import annotations

import torch
from torch import nn

from ._checks import check_cells

__all__ = ["Descriptor", "tile_cells"]


def tile_cells(images: torch.Tensor, cell_size: int) -> tuple[torch.Tensor, tuple[int, int]]:
    """Cut ``(N, 1, H, W)`` images into full ``cell_size`` cells, row-major per image.

    Returns:
        ``(N * rows * cols, 1, cell_size, cell_size)`` cells and ``(rows, cols)``.
    """
    if isinstance(cell_size, bool) or not isinstance(cell_size, int) or cell_size < 1:
        raise ValueError(f"cell_size: expected a positive integer, got {cell_size!r}")
    n, _, h, w = images.shape
    rows, cols = h // cell_size, w // cell_size
    x = images[:, :, : rows * cell_size, : cols * cell_size]
    x = x.reshape(n, 1, rows, cell_size, cols, cell_size).permute(0, 2, 4, 1, 3, 5)
    return x.reshape(n * rows * cols, 1, cell_size, cell_size), (rows, cols)


class Descriptor(nn.Module):
    """Base class: ``(B, 1, h, w)`` cells -> ``(B, out_dim)`` descriptors.

    Subclasses set ``name``, ``out_dim``, ``min_size`` and implement
    ``_describe(cells)`` and the ``config`` property. ``fit`` is a no-op
    returning ``self`` unless the descriptor learns something (Textons).
    """

    name = "descriptor"

    @property
    def min_size(self) -> int:  # the largest filter support
        return 1

    @property
    def is_fitted(self) -> bool:
        return True

    def fit(self, cells: torch.Tensor) -> "Descriptor":
        """Nothing to learn; returns ``self``."""
        return self

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        cells = check_cells(cells, self.min_size, type(self).__name__)
        if cells.shape[0] == 0:
            return cells.new_zeros((0, self.out_dim))
        return self._describe(cells)

    def describe_image(self, images: torch.Tensor, cell_size: int) -> torch.Tensor:
        """Descriptors of every full cell of whole images.

        The images are tiled and each cell filtered on its own: the same
        numbers as :meth:`forward` on the pre-cut cells, so whole images can be
        queried against a library of cells. Partial cells at the right/bottom
        are dropped.

        Args:
            images: ``(N, 1, H, W)`` float images.
            cell_size: side of the square cells in pixels.

        Returns:
            ``(N, H // cell_size, W // cell_size, out_dim)``.
        """
        if isinstance(cell_size, bool) or not isinstance(cell_size, int) or cell_size < 1:
            raise ValueError(f"cell_size: expected a positive integer, got {cell_size!r}")
        images = check_cells(images, max(cell_size, self.min_size), f"{type(self).__name__}.describe_image")
        cells, (rows, cols) = tile_cells(images, cell_size)
        return self(cells).reshape(images.shape[0], rows, cols, self.out_dim)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self._repr_fields().items())

    def _repr_fields(self) -> dict:
        return {}
