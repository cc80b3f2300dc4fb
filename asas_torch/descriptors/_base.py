"""The common shape of every descriptor module."""

from __future__ import annotations

import torch
from torch import nn

from ._checks import check_cells, check_finite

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
    #: True where any NaN or inf in a cell makes that cell's descriptor
    #: non-finite (HOG: every pixel enters its gradient sums and, through the
    #: resize GEMMs, every resized pixel of its row; tested): then forward
    #: skips the pass over the input that looks for them and scans it only
    #: when the output is not finite, with the same error (HOG: 0.5 of 5 us
    #: per cell, a tenth of its time). Textons may not: a NaN distance never
    #: wins the nearest-texton search, so its histogram stays finite.
    nonfinite_propagates = False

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
        what = type(self).__name__
        cells = check_cells(cells, self.min_size, what, finite=not self.nonfinite_propagates)
        if cells.shape[0] == 0:
            return cells.new_zeros((0, self.out_dim))
        out = self._describe(cells)
        if self.nonfinite_propagates and not bool(torch.isfinite(out).all()):
            check_finite(cells, what)  # raises naming the bad cells (finite cells that overflow pass)
        return out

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
