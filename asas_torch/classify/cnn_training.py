"""The CNN baseline's training loop (Lightning): a validation split grouped
by sol or source image, class-balanced cross-entropy, AdamW with a plateau
(or cosine) schedule, early stopping on the validation balanced accuracy
(of a moving average of the weights with ``ema``, its batch-norm
statistics recomputed before each validation), and batch-norm
statistics recomputed with the final weights. Seeds fix initialisation,
shuffling, the split and every augmentation draw, so a CPU training is
reproducible bit for bit."""

from __future__ import annotations

import copy
import logging
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .cnn_augment import build_augmentation
from .cnn_network import ARCHITECTURES, TerrainCNN

__all__ = ["train_network", "TrainedNetwork"]


def _validation_split(labels: torch.Tensor, groups, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Train / validation indices. With ``groups`` whole groups go to one side
    (StratifiedGroupKFold, the fold nearest ``fraction``); without, a
    stratified split of cells."""
    from sklearn.model_selection import StratifiedGroupKFold, StratifiedShuffleSplit

    y = labels.numpy()
    idx = np.arange(len(y))
    if groups is not None:
        g = np.asarray([str(v) for v in groups])
        n_groups = len(set(g))
        n_splits = max(2, min(n_groups, int(round(1 / fraction))))
        if n_groups >= 2:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*least populated class.*")
                splits = list(StratifiedGroupKFold(n_splits, shuffle=True, random_state=seed).split(idx, y, g))
            # The fold holding every class if possible, then nearest the fraction.
            n_cls = len(np.unique(y))
            tr, va = min(splits, key=lambda s: (len(np.unique(y[s[1]])) < n_cls, abs(len(s[1]) / len(y) - fraction)))
            return tr, va
    counts = np.bincount(y)
    if (counts[counts > 0] < 2).any() or len(y) * fraction < len(counts[counts > 0]):
        rng = np.random.default_rng(seed)
        perm = rng.permutation(len(y))
        n_val = max(1, int(round(len(y) * fraction)))
        return np.sort(perm[n_val:]), np.sort(perm[:n_val])
    sss = StratifiedShuffleSplit(1, test_size=fraction, random_state=seed)
    return next(sss.split(idx, y))


def _balanced_accuracy(pred: torch.Tensor, y: torch.Tensor, n_classes: int) -> float:
    accs = [float((pred[y == c] == c).float().mean()) for c in range(n_classes) if (y == c).any()]
    return float(np.mean(accs)) if accs else 0.0


def _lightning_module(model: TerrainCNN, augment: nn.Module, class_weight: torch.Tensor, lr: float,
                      weight_decay: float, n_classes: int, lr_patience: int, epochs: int, validate: bool,
                      label_smoothing: float, mixup: float, seed: int, ema: float, *, bn_cells: torch.Tensor,
                      batch_size: int):
    import lightning as L

    class LitTerrainCNN(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.model = model
            self.augment = augment
            self.register_buffer("class_weight", class_weight)
            self.best_score = -1.0
            self.best_epoch = -1
            self.best_state = None
            self._val = []
            # mixup's draws, seeded apart from the augmentation's
            self._mix_rng = np.random.default_rng(seed)
            self._mix_perm = torch.Generator().manual_seed(seed)
            # Polyak averaging: a copy of the network whose weights follow the
            # trained ones; validated and kept in their place
            self.averaged = copy.deepcopy(model).requires_grad_(False) if ema > 0 else None

        def on_train_batch_end(self, outputs, batch, batch_idx):
            if self.averaged is None:
                return
            with torch.no_grad():
                for a, p in zip(self.averaged.parameters(), self.model.parameters()):
                    a.lerp_(p, 1.0 - ema)

        def on_validation_epoch_start(self):
            # The averaged weights are not the trained ones, so the trained
            # network's running batch-norm statistics do not fit them: they
            # are recomputed over the training cells first, as for the
            # returned network (Izmailov et al. 2018, SWA's update of the
            # batch norms). The kept state is then the network returned.
            if self.averaged is not None:
                _recalibrate_batchnorm(self.averaged, bn_cells, batch_size)

        @property
        def evaluated(self) -> nn.Module:
            return self.model if self.averaged is None else self.averaged

        def training_step(self, batch, batch_idx):
            x, y = batch
            with torch.no_grad():
                x = self.augment(x)
            def loss_of(logits, target):
                return F.cross_entropy(logits, target, weight=self.class_weight, label_smoothing=label_smoothing)

            if mixup > 0:  # Zhang et al. 2018: each cell blended with another of the batch, and its loss
                lam = float(self._mix_rng.beta(mixup, mixup))
                perm = torch.randperm(len(y), generator=self._mix_perm)
                logits = self.model(lam * x + (1 - lam) * x[perm])
                loss = lam * loss_of(logits, y) + (1 - lam) * loss_of(logits, y[perm])
            else:
                loss = loss_of(self.model(x), y)
            self.log("train/loss", loss, on_step=False, on_epoch=True)
            return loss

        def validation_step(self, batch, batch_idx):
            x, y = batch
            logits = self.evaluated(x)
            self._val.append((logits.argmax(1), y, F.cross_entropy(logits, y, weight=self.class_weight,
                                                                   reduction="sum")))

        def on_validation_epoch_end(self):
            if not self._val:
                return
            pred = torch.cat([p for p, _, _ in self._val])
            y = torch.cat([t for _, t, _ in self._val])
            loss = sum(float(v) for _, _, v in self._val) / float(self.class_weight[y].sum())
            self._val = []
            score = _balanced_accuracy(pred, y, n_classes)
            self.log("val/loss", loss)
            self.log("val/balanced_accuracy", score)
            self.log("lr", self.trainer.optimizers[0].param_groups[0]["lr"])
            if self.trainer.sanity_checking:
                return
            if score > self.best_score:
                self.best_score, self.best_epoch = score, int(self.current_epoch)
                self.best_state = copy.deepcopy(self.evaluated.state_dict())

        def configure_optimizers(self):
            opt = torch.optim.AdamW(self.model.parameters(), lr=lr, weight_decay=weight_decay)
            if not validate:  # nothing to watch: a cosine decay over the epochs
                return [opt], [torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs)]
            sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5, patience=lr_patience)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": "val/loss"}}

    return LitTerrainCNN()


@torch.no_grad()
def _recalibrate_batchnorm(model: nn.Module, cells: torch.Tensor, batch_size: int) -> None:
    """Recompute every batch norm's running mean and variance as the plain
    average over the training cells, with the final weights. The running
    averages of training (momentum 0.1) lag the weights and, after a short
    training, still hold much of their initial values: on 120 synthetic cells
    and 3 epochs that alone cost 34 points (0.57 against 0.91 accuracy).
    Only the batch norms run in training mode: dropout stays off and draws
    nothing from torch's generator, which the augmentation of a training
    still under way draws from."""
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not bns or not len(cells):
        return
    saved = [m.momentum for m in bns]
    model.eval()
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches below
        m.train()
    for chunk in cells.split(max(batch_size, 2)):
        if len(chunk) > 1:
            model(chunk)
    for m, mom in zip(bns, saved):
        m.momentum = mom
    model.eval()


@dataclass
class TrainedNetwork:
    """What :func:`train_network` returns: the network (eval mode) and how
    its training went."""

    model: TerrainCNN
    best_epoch: int
    epochs_run: int
    val_score: float | None
    n_val: int


def train_network(cells: torch.Tensor, labels: torch.Tensor, n_classes: int, groups: Sequence | None, *,
                  epochs: int, batch_size: int, lr: float, weight_decay: float, class_weight: str | None,
                  width: int, augment: Sequence[str], val_fraction: float, patience: int, lr_patience: int,
                  seed: int, log_dir: str | None, input_norm: str = "dataset", dropout: float = 0.2,
                  label_smoothing: float = 0.0, arch: str = "resnet", mixup: float = 0.0,
                  ema: float = 0.0) -> TrainedNetwork:
    """Train a :class:`TerrainCNN` on checked cells ``(B, 1, h, w)`` and
    labels ``(B,)`` (see :class:`~asas_torch.classify.cnn.CNNClassifier` for
    the parameters)."""
    import lightning as L

    aug = build_augmentation(augment)
    if val_fraction > 0 and len(labels) >= 4:
        tr, va = _validation_split(labels, groups, val_fraction, seed)
    else:
        tr, va = np.arange(len(labels)), np.arange(0)
    tr, va = torch.as_tensor(tr, dtype=torch.long), torch.as_tensor(va, dtype=torch.long)
    x_tr, y_tr = cells[tr], labels[tr]
    counts = torch.bincount(y_tr, minlength=n_classes).float()
    if class_weight == "balanced":
        weight = counts.sum() / (n_classes * counts.clamp(min=1))
    elif class_weight is None:
        weight = torch.ones(n_classes)
    else:
        raise ValueError(f"class_weight: {class_weight!r} is not allowed; expected 'balanced' or None")

    torch.manual_seed(seed)
    std = float(x_tr.std()) or 1.0
    model = ARCHITECTURES[arch](n_classes, float(x_tr.mean()), std, width=width, dropout=dropout,
                                input_norm=input_norm)
    lit = _lightning_module(model, aug, weight, lr, weight_decay, n_classes, lr_patience, epochs, bool(len(va)),
                            label_smoothing, mixup, seed, ema, bn_cells=x_tr, batch_size=batch_size)
    loader = torch.utils.data.DataLoader(
        torch.utils.data.TensorDataset(x_tr, y_tr), batch_size=batch_size, shuffle=True,
        generator=torch.Generator().manual_seed(seed),
    )
    val_loader = None
    callbacks = []
    if len(va):
        from lightning.pytorch.callbacks import EarlyStopping

        val_loader = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(cells[va], labels[va]),
                                                 batch_size=512)
        callbacks.append(EarlyStopping("val/balanced_accuracy", mode="max", patience=patience))
    for name in ("lightning.pytorch", "lightning.fabric", "pytorch_lightning"):
        logging.getLogger(name).setLevel(logging.ERROR)
    logger = False
    if log_dir is not None:
        from lightning.pytorch.loggers import TensorBoardLogger

        logger = TensorBoardLogger(str(log_dir), name="", version="", default_hp_metric=False)
    trainer = L.Trainer(
        max_epochs=epochs, accelerator="cpu", devices=1, logger=logger, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, deterministic=True, callbacks=callbacks,
        num_sanity_val_steps=0, log_every_n_steps=1,
    )
    with warnings.catch_warnings():
        # Lightning's advice on num_workers for a tiny in-memory dataset.
        warnings.filterwarnings("ignore", message=".*does not have many workers.*")
        # A deprecation inside Lightning itself (torch's pytree API), not ours.
        warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
        warnings.filterwarnings("ignore", message=r".*hparams.*")
        # val_fraction = 0: no validation split, by request.
        warnings.filterwarnings("ignore", message=r".*validation_step` but have no `val_dataloader.*")
        trainer.fit(lit, loader, val_loader)
    if lit.best_state is not None:
        model.load_state_dict(lit.best_state)
    elif lit.averaged is not None:  # no validation: the averaged weights of the last step
        model.load_state_dict(lit.averaged.state_dict())
    _recalibrate_batchnorm(model, x_tr, batch_size)
    return TrainedNetwork(model.eval(), lit.best_epoch, int(trainer.current_epoch),
                          lit.best_score if len(va) else None, int(len(va)))
