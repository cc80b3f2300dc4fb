"""A small CNN baseline on the same cells, trained with Lightning.

The thesis (3.4.2) leaves CNNs out for their cost on a rover's computer and
names a comparison as future work. This is that comparison's baseline: a
compact convolutional network on the raw grey cells (no per-cell
normalisation, so brightness stays available, as it does for intensity
thresholding), trained with class-balanced cross-entropy and the texture's
natural symmetries (flips, 90-degree rotations) as augmentation. It follows
the scikit-learn estimator API so the evaluation harness scores it exactly as
it scores the k-NN and SVM: ``fit`` / ``predict`` / ``predict_proba``.

Its cost is reported beside the descriptors' in operations per cell
(:meth:`CNNClassifier.flops_per_cell`, counted by
``torch.utils.flop_counter``) and measured cells per second.
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["TerrainCNN", "CNNClassifier"]


def _check_cells(cells: torch.Tensor, name: str = "cells") -> torch.Tensor:
    cells = torch.as_tensor(cells)
    if cells.ndim != 4 or cells.shape[1] != 1:
        raise ValueError(f"{name}: expected shape (B, 1, h, w), got {tuple(cells.shape)}")
    if not torch.is_floating_point(cells):
        raise ValueError(f"{name}: expected a float tensor, got {cells.dtype}")
    if not torch.isfinite(cells).all():
        raise ValueError(f"{name}: holds NaN or inf")
    return cells.float()


class TerrainCNN(nn.Module):
    """Three conv blocks (16-32-64 channels), global average pooling, a linear
    head. About 25 k parameters; works on any cell size of at least 16 px.

    Args:
        n_classes: number of terrain classes.
        pixel_mean, pixel_std: standardisation of the input, fitted on the
            training cells as a whole (never per cell).
    """

    def __init__(self, n_classes: int, pixel_mean: float = 0.5, pixel_std: float = 0.25, width: int = 16):
        super().__init__()
        self.register_buffer("pixel_mean", torch.tensor(float(pixel_mean)))
        self.register_buffer("pixel_std", torch.tensor(float(pixel_std)))

        def block(cin: int, cout: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
            )

        self.features = nn.Sequential(
            block(1, width),
            nn.MaxPool2d(2),
            block(width, 2 * width),
            nn.MaxPool2d(2),
            block(2 * width, 4 * width),
        )
        self.head = nn.Sequential(nn.Dropout(0.2), nn.Linear(4 * width, n_classes))

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """``(B, 1, h, w)`` cells -> ``(B, n_classes)`` logits."""
        x = (cells - self.pixel_mean) / self.pixel_std
        x = self.features(x)
        return self.head(x.mean(dim=(2, 3)))


def _augment(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A random one of the 8 symmetries of the square per batch (texture
    classes do not depend on orientation)."""
    k = int(torch.randint(0, 4, (1,), generator=generator))
    x = torch.rot90(x, k, dims=(2, 3))
    if bool(torch.randint(0, 2, (1,), generator=generator)):
        x = torch.flip(x, dims=(3,))
    return x


def _lightning_module(model: TerrainCNN, class_weight: torch.Tensor, lr: float, weight_decay: float, epochs: int, seed: int):
    import lightning as L

    class LitTerrainCNN(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.model = model
            self.register_buffer("class_weight", class_weight)
            self.aug_generator = torch.Generator().manual_seed(seed)

        def training_step(self, batch, batch_idx):
            x, y = batch
            x = _augment(x, self.aug_generator)
            loss = F.cross_entropy(self.model(x), y, weight=self.class_weight)
            self.log("train_loss", loss, prog_bar=False)
            return loss

        def configure_optimizers(self):
            opt = torch.optim.AdamW(self.model.parameters(), lr=lr, weight_decay=weight_decay)
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs, 1))
            return [opt], [sched]

    return LitTerrainCNN()


class CNNClassifier:
    """scikit-learn style CNN classifier on ``(B, 1, h, w)`` cells.

    Args:
        epochs: training epochs.
        batch_size: cells per step.
        lr, weight_decay: AdamW parameters (cosine schedule).
        class_weight: "balanced" (inverse class frequency) or None.
        width: channels of the first block (then 2x, 4x).
        seed: seeds initialisation, shuffling and augmentation.

    Example:
        >>> cells = torch.rand(64, 1, 32, 32); labels = torch.arange(64) % 2
        >>> clf = CNNClassifier(epochs=1).fit(cells, labels)
        >>> clf.predict(cells).shape
        torch.Size([64])
    """

    def __init__(
        self,
        epochs: int = 20,
        batch_size: int = 64,
        lr: float = 3e-3,
        weight_decay: float = 1e-4,
        class_weight: str | None = "balanced",
        width: int = 16,
        seed: int = 0,
    ):
        self.epochs = epochs
        self.batch_size = batch_size
        self.lr = lr
        self.weight_decay = weight_decay
        self.class_weight = class_weight
        self.width = width
        self.seed = seed

    def fit(self, cells: torch.Tensor, labels, n_classes: int | None = None) -> "CNNClassifier":
        """Train on labelled cells. ``labels`` index ``0..n_classes-1``."""
        import lightning as L

        cells = _check_cells(cells)
        labels = torch.as_tensor(np.asarray(labels), dtype=torch.long)
        if labels.shape != (cells.shape[0],):
            raise ValueError(f"labels: expected shape ({cells.shape[0]},), got {tuple(labels.shape)}")
        if cells.shape[-1] < 16 or cells.shape[-2] < 16:
            raise ValueError(f"cells: CNN needs cells of at least 16x16 px, got {tuple(cells.shape[-2:])}")
        n_classes = int(n_classes or int(labels.max()) + 1)
        counts = torch.bincount(labels, minlength=n_classes).float()
        if self.class_weight == "balanced":
            weight = counts.sum() / (n_classes * counts.clamp(min=1))
        elif self.class_weight is None:
            weight = torch.ones(n_classes)
        else:
            raise ValueError(f"class_weight: {self.class_weight!r} is not allowed; expected 'balanced' or None")

        torch.manual_seed(self.seed)
        std = float(cells.std()) or 1.0
        model = TerrainCNN(n_classes, float(cells.mean()), std, width=self.width)
        lit = _lightning_module(model, weight, self.lr, self.weight_decay, self.epochs, self.seed)
        loader = torch.utils.data.DataLoader(
            torch.utils.data.TensorDataset(cells, labels),
            batch_size=self.batch_size,
            shuffle=True,
            generator=torch.Generator().manual_seed(self.seed),
        )
        for name in ("lightning.pytorch", "lightning.fabric", "pytorch_lightning"):
            logging.getLogger(name).setLevel(logging.ERROR)
        trainer = L.Trainer(
            max_epochs=self.epochs,
            accelerator="cpu",
            devices=1,
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            deterministic=True,
        )
        with warnings.catch_warnings():
            # Lightning's advice on num_workers for a tiny in-memory dataset.
            warnings.filterwarnings("ignore", message=".*does not have many workers.*")
            # A deprecation inside Lightning itself (torch's pytree API), not ours.
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
            trainer.fit(lit, loader)
        self.model_ = model.eval()
        self.n_classes_ = n_classes
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "model_"):
            raise RuntimeError("CNNClassifier is not fitted: call fit(cells, labels) first")

    @torch.no_grad()
    def predict_proba(self, cells: torch.Tensor, chunk_size: int = 2048) -> torch.Tensor:
        """``(B, n_classes)`` class probabilities (softmax)."""
        self._check_fitted()
        cells = _check_cells(cells)
        out = [F.softmax(self.model_(chunk), dim=1) for chunk in cells.split(chunk_size)]
        return torch.cat(out) if out else torch.empty(0, self.n_classes_)

    def predict(self, cells: torch.Tensor) -> torch.Tensor:
        """``(B,)`` predicted class indices."""
        return self.predict_proba(cells).argmax(dim=1)

    def score(self, cells: torch.Tensor, labels) -> float:
        """Plain accuracy (for scikit-learn compatibility)."""
        labels = torch.as_tensor(np.asarray(labels), dtype=torch.long)
        return float((self.predict(cells) == labels).float().mean())

    def flops_per_cell(self, cell_size: int = 50) -> int:
        """Floating-point operations of one forward pass on one cell
        (multiply-adds count 2), by ``torch.utils.flop_counter``."""
        from torch.utils.flop_counter import FlopCounterMode

        self._check_fitted()
        counter = FlopCounterMode(display=False)
        with counter, torch.no_grad():
            self.model_(torch.zeros(1, 1, cell_size, cell_size))
        return int(counter.get_total_flops())
