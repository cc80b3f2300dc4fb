"""The CNN baseline's network: a compact residual network sized for 50x50
grey cells (:class:`TerrainCNN`), and the one check of its input."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["TerrainCNN", "check_cells"]


def check_cells(cells: torch.Tensor, name: str = "cells") -> torch.Tensor:
    """``cells`` as a float tensor ``(B, 1, h, w)`` with finite values; a
    ValueError naming ``name`` otherwise."""
    cells = torch.as_tensor(cells)
    if cells.ndim != 4 or cells.shape[1] != 1:
        raise ValueError(f"{name}: expected shape (B, 1, h, w), got {tuple(cells.shape)}")
    if not torch.is_floating_point(cells):
        raise ValueError(f"{name}: expected a float tensor, got {cells.dtype}")
    if not torch.isfinite(cells).all():
        raise ValueError(f"{name}: holds NaN or inf")
    return cells.float()


class _BasicBlock(nn.Module):
    """Two 3x3 convs with batch norm and an identity (or 1x1 projected)
    shortcut, as in ResNet-18's basic block."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut = nn.Identity()
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x))


class TerrainCNN(nn.Module):
    """A residual network for small grey cells: a 3x3 stem at full resolution,
    three basic blocks that each halve the resolution (50 -> 25 -> 13 -> 7 px)
    with ``width``, ``2 width``, ``4 width`` channels, global average pooling
    and a linear head. With ``width = 16``: 77,587 parameters, 17.3 MFLOP per
    50x50 cell. Works on any cell size of at least 16 px.

    Args:
        n_classes: number of terrain classes.
        pixel_mean, pixel_std: standardisation of the input, fitted on the
            training cells as a whole (never per cell).
        width: channels of the stem and the first block.
        dropout: before the head.
    """

    def __init__(self, n_classes: int, pixel_mean: float = 0.5, pixel_std: float = 0.25, width: int = 16,
                 dropout: float = 0.2):
        super().__init__()
        self.register_buffer("pixel_mean", torch.tensor(float(pixel_mean)))
        self.register_buffer("pixel_std", torch.tensor(float(pixel_std)))
        self.stem = nn.Sequential(nn.Conv2d(1, width, 3, padding=1, bias=False), nn.BatchNorm2d(width),
                                  nn.ReLU(inplace=True))
        self.blocks = nn.Sequential(_BasicBlock(width, width, 2), _BasicBlock(width, 2 * width, 2),
                                    _BasicBlock(2 * width, 4 * width, 2))
        self.head = nn.Sequential(nn.Dropout(dropout), nn.Linear(4 * width, n_classes))

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """``(B, 1, h, w)`` cells -> ``(B, n_classes)`` logits."""
        x = (cells - self.pixel_mean) / self.pixel_std
        x = self.blocks(self.stem(x))
        return self.head(x.mean(dim=(2, 3)))
