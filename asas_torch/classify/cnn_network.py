"""The CNN baseline's networks: a compact residual network sized for 50x50
grey cells (:class:`TerrainCNN`, the default), a learned filter bank with
energy pooling (:class:`TextureEnergyNet`, a variant that lost), their input
standardisation (:data:`INPUT_NORMS`) and the one check of their input."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["TerrainCNN", "TextureEnergyNet", "ARCHITECTURES", "check_cells", "INPUT_NORMS"]

#: How :class:`TerrainCNN` standardises its input: ``dataset`` (the training
#: cells' mean and std as a whole), ``cell`` (each cell by its own mean and
#: std: invariant to exposure and gain), ``cell+mean`` (``cell``, with the
#: cell's mean intensity, dataset-standardised, as one more head input).
INPUT_NORMS = ("dataset", "cell", "cell+mean")
#: Floor of a cell's std under ``cell`` standardisation (cells in [0, 1]): a
#: flat cell is not blown up to unit contrast noise.
CELL_STD_FLOOR = 0.01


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


def _check_input_norm(input_norm: str) -> str:
    if input_norm not in INPUT_NORMS:
        raise ValueError(f"input_norm: {input_norm!r} is not one of {', '.join(INPUT_NORMS)}")
    return input_norm


class _StandardisedInput(nn.Module):
    """What every network here shares: the input standardisation of
    :data:`INPUT_NORMS` (``input_norm``; buffers ``pixel_mean`` and
    ``pixel_std``, the training cells' as a whole) and how many extra head
    inputs it gives (``n_extra``: the cell mean under ``cell+mean``)."""

    def __init__(self, pixel_mean: float, pixel_std: float, input_norm: str):
        super().__init__()
        self.input_norm = _check_input_norm(input_norm)
        self.register_buffer("pixel_mean", torch.tensor(float(pixel_mean)))
        self.register_buffer("pixel_std", torch.tensor(float(pixel_std)))
        self.n_extra = 1 if input_norm == "cell+mean" else 0

    def standardise(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The standardised cells and, for ``cell+mean``, the ``(B, 1)``
        standardised cell means (else None)."""
        if self.input_norm == "dataset":
            return (cells - self.pixel_mean) / self.pixel_std, None
        if not len(cells):  # the std of no cells warns; there is nothing to standardise
            return cells, cells.new_zeros(0, 1) if self.n_extra else None
        mean = cells.mean(dim=(2, 3), keepdim=True)
        std = cells.std(dim=(2, 3), keepdim=True).clamp_min(CELL_STD_FLOOR)
        extra = (mean.flatten(1) - self.pixel_mean) / self.pixel_std if self.n_extra else None
        return (cells - mean) / std, extra


class TerrainCNN(_StandardisedInput):
    """A residual network for small grey cells: a 3x3 stem at full resolution,
    three basic blocks that each halve the resolution (50 -> 25 -> 13 -> 7 px)
    with ``width``, ``2 width``, ``4 width`` channels, global average pooling
    and a linear head. With ``width = 16``: 77,587 parameters (77,590 with
    ``cell+mean``: the cell's mean is one more head input), 17.3 MFLOP per
    50x50 cell. Works on any cell size of at least 16 px.

    Args:
        n_classes: number of terrain classes.
        pixel_mean, pixel_std: the training cells' mean and std as a whole:
            the input standardisation under ``dataset``, the cell mean's
            under ``cell+mean``.
        width: channels of the stem and the first block.
        dropout: before the head.
        input_norm: one of :data:`INPUT_NORMS`.
    """

    def __init__(self, n_classes: int, pixel_mean: float = 0.5, pixel_std: float = 0.25, width: int = 16,
                 dropout: float = 0.2, input_norm: str = "dataset"):
        super().__init__(pixel_mean, pixel_std, input_norm)
        self.stem = nn.Sequential(nn.Conv2d(1, width, 3, padding=1, bias=False), nn.BatchNorm2d(width),
                                  nn.ReLU(inplace=True))
        self.blocks = nn.Sequential(_BasicBlock(width, width, 2), _BasicBlock(width, 2 * width, 2),
                                    _BasicBlock(2 * width, 4 * width, 2))
        self.head = nn.Sequential(nn.Dropout(dropout), nn.Linear(4 * width + self.n_extra, n_classes))

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """``(B, 1, h, w)`` cells -> ``(B, n_classes)`` logits."""
        x, extra = self.standardise(cells)
        feats = self.blocks(self.stem(x)).mean(dim=(2, 3))
        if extra is not None:
            feats = torch.cat([feats, extra], dim=1)
        return self.head(feats)


class TextureEnergyNet(_StandardisedInput):
    """A learned filter bank with energy pooling, the CNN counterpart of the
    texture descriptors: ``width`` 7x7 filters, shared over three scales
    (the cell and its 2x and 4x box-averaged versions), each response's log
    mean energy pooled over the whole cell (``3 width`` numbers, invariant to
    where the texture lies), batch norm, a hidden layer of ``2 width`` and a
    linear head. With ``width = 16``: 2,547 parameters (plus one head input
    for ``cell+mean``).

    Args: as :class:`TerrainCNN`.
    """

    def __init__(self, n_classes: int, pixel_mean: float = 0.5, pixel_std: float = 0.25, width: int = 16,
                 dropout: float = 0.2, input_norm: str = "dataset"):
        super().__init__(pixel_mean, pixel_std, input_norm)
        self.bank = nn.Conv2d(1, width, 7, padding=3, bias=False)
        n_feat = 3 * width + self.n_extra
        self.head = nn.Sequential(nn.BatchNorm1d(n_feat), nn.Linear(n_feat, 2 * width), nn.ReLU(inplace=True),
                                  nn.Dropout(dropout), nn.Linear(2 * width, n_classes))

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """``(B, 1, h, w)`` cells -> ``(B, n_classes)`` logits."""
        x, extra = self.standardise(cells)
        feats = []
        for scale in (1, 2, 4):
            view = x if scale == 1 else F.avg_pool2d(x, scale)
            feats.append(torch.log(self.bank(view).square().mean(dim=(2, 3)) + 1e-4))
        if extra is not None:
            feats.append(extra)
        return self.head(torch.cat(feats, dim=1))


#: Network architectures by name (``CNNClassifier(arch=...)``).
ARCHITECTURES = {"resnet": TerrainCNN, "energy": TextureEnergyNet}
