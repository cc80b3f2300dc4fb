"""The CNN baseline on the same cells: the scikit-learn classifier.

The thesis (3.4.2) leaves CNNs out for their cost on a rover's computer and
names a comparison as future work. This is that comparison's baseline: a
compact residual network sized for 50x50 grey cells (:mod:`.cnn_network`),
on the raw cells, each standardised by its own mean and std inside the
network (``input_norm="cell"``, since issue 12: invariant to the exposure
and gain that differ between sols; docs/results/cnn_variants.md), trained
with class-balanced
cross-entropy and batched ``kornia.augmentation`` (:mod:`.cnn_augment`) by a
Lightning loop whose validation split is grouped by sol or source image
(:mod:`.cnn_training`); a CPU training is reproducible bit for bit with the
same number of torch threads (one thread against two moved the sol-split
average of one model by a point). Standardisation over the training cells
as a whole (``input_norm="dataset"``, the default before issue 12) or with
the cell's mean as one more head input (``"cell+mean"``), test-time
averaging over the 8 symmetries of the square (``tta``), a filter-bank
network (``arch="energy"``) and stronger photometric augmentation are
options: none won on both the sol split and the sol-range CV
(docs/results/cnn_variants.md); ``label_smoothing`` and ``dropout`` are
parameters too, not measured there.

:class:`CNNClassifier` is a scikit-learn estimator (``BaseEstimator``,
``ClassifierMixin``: ``clone``, ``get_params``, ``GridSearchCV`` and
``cross_val_score`` work on it), so the evaluation harness scores it exactly
as it scores the k-NN and SVM: ``fit`` / ``predict`` / ``predict_proba``.
:meth:`CNNClassifier.fit_folder` trains on a labelled cell folder
(:class:`~asas_torch.data.dataset.CellFolder`) with its groups.
:meth:`CNNClassifier.save` / :meth:`CNNClassifier.load` write and read a
checkpoint with a content checksum (``asas classify --model``).

Its cost is reported beside the descriptors' in operations per cell
(:meth:`CNNClassifier.flops_per_cell`, counted by
``torch.utils.flop_counter``) and measured cells per second.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from sklearn.base import BaseEstimator, ClassifierMixin
from torch.nn import functional as F

from asas_torch.checkpoint_io import CheckpointError, load_checked, save_checked

from .cnn_augment import AUGMENTATIONS, DEFAULT_AUGMENT, build_augmentation, exact_rotation90
from .cnn_network import ARCHITECTURES, INPUT_NORMS, TerrainCNN, TextureEnergyNet, check_cells
from .cnn_training import train_network

__all__ = ["TerrainCNN", "TextureEnergyNet", "CNNClassifier", "build_augmentation", "exact_rotation90", "AUGMENTATIONS",
           "DEFAULT_AUGMENT", "CHECKPOINT_FORMAT", "CheckpointError"]

#: ``format`` field of a CNN checkpoint.
CHECKPOINT_FORMAT = "asas-terrain-cnn"
_CHECKPOINT_VERSION = 1


def _check_epochs(epochs) -> int:
    if isinstance(epochs, bool) or not isinstance(epochs, (int, np.integer)) or epochs < 1:
        raise ValueError(f"epochs must be an integer >= 1, got {epochs!r}")
    return int(epochs)


class CNNClassifier(ClassifierMixin, BaseEstimator):
    """A scikit-learn classifier on ``(B, 1, h, w)`` cells in [0, 1].

    ``__init__`` only stores the parameters (checked by :meth:`fit`); what
    training learns ends in ``_``: ``model_``, ``n_classes_``, ``classes_``
    (the label indices ``0..n_classes_-1``, as scikit-learn expects: what
    :meth:`predict` returns), ``class_names_``, ``cell_size_``,
    ``preprocess_config_``, ``reference_mean_``, ``best_epoch_``,
    ``epochs_run_``, ``val_score_``, ``n_val_``.

    Args:
        epochs: at most this many training epochs (>= 1); early stopping on
            the validation split may end sooner, and the weights of the best
            validation epoch are kept.
        batch_size: cells per step.
        lr, weight_decay: AdamW parameters; the learning rate halves when the
            validation loss has not improved for ``lr_patience`` epochs.
        class_weight: "balanced" (inverse class frequency) or None.
        width: channels of the first block (then 2x, 4x).
        augment: names from :data:`AUGMENTATIONS` (see :func:`build_augmentation`).
        val_fraction: share of the training cells (whole groups when
            ``fit`` gets ``groups``) held out for validation; 0: none (train
            all ``epochs``, keep the last weights).
        patience: early stopping after this many epochs without a better
            validation balanced accuracy.
        lr_patience: see ``lr``.
        seed: seeds initialisation, the validation split, shuffling and
            augmentation.
        log_dir: write TensorBoard curves (train/val loss, val balanced
            accuracy, learning rate) under this folder; None: none.
        input_norm: how the network standardises a cell (see
            :data:`~asas_torch.classify.cnn_network.INPUT_NORMS`): ``cell``
            (its own mean and std, the default), ``dataset`` (the training
            cells' mean and std), ``cell+mean`` (``cell`` plus its mean as a
            head input).
        dropout: before the linear head.
        label_smoothing: of the cross-entropy, in [0, 1).
        arch: the network, a name of
            :data:`~asas_torch.classify.cnn_network.ARCHITECTURES`:
            ``resnet`` (:class:`TerrainCNN`) or ``energy`` (a filter bank
            with log-energy pooling, :class:`TextureEnergyNet`).
        tta: :meth:`predict_proba` averages the softmax over the 8 symmetries
            of the square (flips x quarter turns; 8x the inference cost).
        mixup: the Beta(mixup, mixup) concentration of mixup (Zhang et al.
            2018: each training cell blended with another cell of its
            batch, the loss blended alike; one draw per batch, seeded);
            0: off (the default).
        ema: the per-step decay of an exponential moving average of the
            weights (Polyak averaging; 0.98 weighs about the last 50
            steps): validation, the kept best epoch and the returned
            network use the averaged weights, their batch-norm statistics
            recomputed over the training cells before each validation (as
            for the returned network); 0: off (the default).

    Example:
        >>> cells = torch.rand(64, 1, 32, 32); labels = torch.arange(64) % 2
        >>> clf = CNNClassifier(epochs=1).fit(cells, labels)
        >>> clf.predict(cells).shape
        torch.Size([64])
    """

    def __init__(
        self,
        epochs: int = 30,
        batch_size: int = 64,
        lr: float = 3e-3,
        weight_decay: float = 1e-4,
        class_weight: str | None = "balanced",
        width: int = 16,
        augment: Sequence[str] = DEFAULT_AUGMENT,
        val_fraction: float = 0.2,
        patience: int = 8,
        lr_patience: int = 3,
        seed: int = 0,
        log_dir: str | None = None,
        input_norm: str = "cell",
        dropout: float = 0.2,
        label_smoothing: float = 0.0,
        tta: bool = False,
        arch: str = "resnet",
        mixup: float = 0.0,
        ema: float = 0.0,
    ):
        self.epochs = epochs
        self.batch_size = batch_size
        self.lr = lr
        self.weight_decay = weight_decay
        self.class_weight = class_weight
        self.width = width
        self.augment = augment
        self.val_fraction = val_fraction
        self.patience = patience
        self.lr_patience = lr_patience
        self.seed = seed
        self.log_dir = log_dir
        self.input_norm = input_norm
        self.dropout = dropout
        self.label_smoothing = label_smoothing
        self.tta = tta
        self.arch = arch
        self.mixup = mixup
        self.ema = ema

    def fit(self, cells: torch.Tensor, labels, n_classes: int | None = None, groups: Sequence | None = None,
            classes: Sequence[str] | None = None, preprocess_config: dict | None = None,
            reference_mean: float | None = None) -> "CNNClassifier":
        """Train on labelled cells.

        Args:
            cells: ``(B, 1, h, w)`` float cells.
            labels: ``(B,)`` indices ``0..n_classes-1``.
            n_classes: number of classes (default: largest label + 1).
            groups: each cell's sol or source image: the validation split
                keeps groups whole (None: a stratified split of cells).
            classes, preprocess_config, reference_mean: recorded for the
                checkpoint (class names; how the cells were cut and
                normalised; their mean intensity).
        """
        epochs = _check_epochs(self.epochs)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.input_norm not in INPUT_NORMS:
            raise ValueError(f"input_norm: {self.input_norm!r} is not one of {', '.join(INPUT_NORMS)}")
        if self.arch not in ARCHITECTURES:
            raise ValueError(f"arch: {self.arch!r} is not one of {', '.join(ARCHITECTURES)}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not 0 <= self.label_smoothing < 1:
            raise ValueError(f"label_smoothing must be in [0, 1), got {self.label_smoothing}")
        if not 0 <= self.mixup:
            raise ValueError(f"mixup must be >= 0 (0: off), got {self.mixup}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema must be in [0, 1) (0: off), got {self.ema}")
        cells = check_cells(cells)
        labels = torch.as_tensor(np.asarray(labels), dtype=torch.long)
        if labels.shape != (cells.shape[0],):
            raise ValueError(f"labels: expected shape ({cells.shape[0]},), got {tuple(labels.shape)}")
        if cells.shape[-1] < 16 or cells.shape[-2] < 16:
            raise ValueError(f"cells: CNN needs cells of at least 16x16 px, got {tuple(cells.shape[-2:])}")
        if groups is not None and len(groups) != len(labels):
            raise ValueError(f"groups: expected {len(labels)} entries, got {len(groups)}")
        n_classes = int(n_classes or int(labels.max()) + 1)
        if classes is not None and len(classes) != n_classes:
            raise ValueError(f"classes: {len(classes)} names for {n_classes} classes")
        trained = train_network(
            cells, labels, n_classes, groups, epochs=epochs, batch_size=self.batch_size, lr=self.lr,
            weight_decay=self.weight_decay, class_weight=self.class_weight, width=self.width, augment=self.augment,
            val_fraction=self.val_fraction, patience=self.patience, lr_patience=self.lr_patience, seed=self.seed,
            log_dir=self.log_dir, input_norm=self.input_norm, dropout=float(self.dropout),
            label_smoothing=float(self.label_smoothing), arch=self.arch, mixup=float(self.mixup),
            ema=float(self.ema))
        self.model_ = trained.model
        self._set_classes(n_classes, classes)
        self.cell_size_ = int(cells.shape[-1])
        self.preprocess_config_ = dict(preprocess_config or {"cell_size": self.cell_size_})
        self.reference_mean_ = float(cells.double().mean()) if reference_mean is None else float(reference_mean)
        self.best_epoch_ = trained.best_epoch
        self.epochs_run_ = trained.epochs_run
        self.val_score_ = trained.val_score
        self.n_val_ = trained.n_val
        return self

    def fit_folder(self, folder, group_by: str = "sol", preprocess_config: dict | None = None) -> "CNNClassifier":
        """Train on a labelled cell folder with its groups.

        Args:
            folder: a :class:`~asas_torch.data.dataset.CellFolder` (read
                here), or the :class:`~asas_torch.data.cells.LabelledCells`
                already read from one (``LabelledCells.from_folder``, or a
                ``subset`` of it): its cells, labels and class names.
            group_by: what the validation split keeps whole: ``"sol"`` (the
                folder's ``sols``; the scenes where a cell has no sol) or
                ``"scene"`` (its ``groups``).
            preprocess_config: recorded for the checkpoint (see :meth:`fit`).

        Returns:
            self, fitted exactly as :meth:`fit` on the folder's stacked cells.
        """
        from asas_torch.data.cells import LabelledCells

        if group_by not in ("sol", "scene"):
            raise ValueError(f"group_by: {group_by!r} is not one of sol, scene")
        cells = folder if isinstance(folder, LabelledCells) else LabelledCells.from_folder(folder)
        groups = cells.groups
        if group_by == "sol" and cells.sols is not None:
            groups = [g if s is None else s for s, g in zip(cells.sols, cells.groups)]
        return self.fit(cells.cells, cells.labels, len(cells.classes), groups=groups, classes=cells.classes,
                        preprocess_config=preprocess_config)

    def _set_classes(self, n_classes: int, names: Sequence[str] | None) -> None:
        self.n_classes_ = int(n_classes)
        self.classes_ = np.arange(self.n_classes_)
        self.class_names_ = list(names) if names is not None else [str(c) for c in range(self.n_classes_)]

    def _check_fitted(self) -> None:
        if not hasattr(self, "model_"):
            raise RuntimeError("CNNClassifier is not fitted: call fit(cells, labels) first")

    @torch.no_grad()
    def predict_proba(self, cells: torch.Tensor, chunk_size: int = 2048) -> torch.Tensor:
        """``(B, n_classes)`` class probabilities (softmax; with ``tta`` the
        mean softmax over the 8 symmetries of the square)."""
        self._check_fitted()
        cells = check_cells(cells)
        self.model_.eval()
        out = [self._softmax(chunk) for chunk in cells.split(chunk_size)]
        return torch.cat(out) if out else torch.empty(0, self.n_classes_)

    def _softmax(self, cells: torch.Tensor) -> torch.Tensor:
        if not self.tta:
            return F.softmax(self.model_(cells), dim=1)
        total = 0.0
        for turns in range(4):
            turned = torch.rot90(cells, turns, dims=(-2, -1))
            for view in (turned, turned.flip(-1)):
                total = total + F.softmax(self.model_(view), dim=1)
        return total / 8

    def predict(self, cells: torch.Tensor) -> torch.Tensor:
        """``(B,)`` predicted class indices."""
        return self.predict_proba(cells).argmax(dim=1)

    def predict_with_confidence(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(labels, confidence)``: the arg-max class and its probability."""
        conf, pred = self.predict_proba(cells).max(dim=1)
        return pred, conf

    def score(self, cells: torch.Tensor, labels) -> float:
        """Plain accuracy (for scikit-learn compatibility)."""
        labels = torch.as_tensor(np.asarray(labels), dtype=torch.long)
        return float((self.predict(cells) == labels).double().mean())

    def flops_per_cell(self, cell_size: int = 50) -> int:
        """Floating-point operations of :meth:`predict_proba` on one cell:
        one forward pass, eight with ``tta`` (multiply-adds count 2; convs
        and matrix products, by ``torch.utils.flop_counter``)."""
        from torch.utils.flop_counter import FlopCounterMode

        self._check_fitted()
        counter = FlopCounterMode(display=False)
        with counter, torch.no_grad():
            self.model_.eval()
            self._softmax(torch.zeros(1, 1, cell_size, cell_size))
        return int(counter.get_total_flops())

    def n_parameters(self) -> int:
        self._check_fitted()
        return sum(p.numel() for p in self.model_.parameters())

    # ----------------------------------------------------------------------- checkpoint

    # What ``asas classify`` reads from a library, so a loaded CNN takes the
    # library's place in an archive run (classes, how cells are cut, their mean).
    @property
    def classes(self) -> list[str]:
        """The class names by label index."""
        self._check_fitted()
        return list(self.class_names_)

    @property
    def preprocess_config(self) -> dict:
        self._check_fitted()
        return dict(self.preprocess_config_)

    @property
    def reference_mean(self) -> float:
        self._check_fitted()
        return self.reference_mean_

    def check_preprocess(self, preprocess) -> None:
        """Refuse cells cut or normalised otherwise than the training cells.

        Args:
            preprocess: a :class:`~asas_torch.config.PreprocessConfig` (or a
                dict of its fields) the cells to classify come from.

        Raises:
            CheckpointError: naming the differing fields.
        """
        self._check_fitted()
        got = preprocess if isinstance(preprocess, dict) else dataclasses.asdict(preprocess)
        want = {"cell_size": self.cell_size_, **self.preprocess_config_}
        diff = [f"{k} {got.get(k)!r} (trained on {want[k]!r})" for k in ("cell_size", "intensity_normalization")
                if k in want and got.get(k) != want[k]]
        if diff:
            raise CheckpointError(f"CNN: cells preprocessed otherwise than its training cells: {'; '.join(diff)}")

    def save(self, path: str | Path, provenance: dict | None = None) -> Path:
        """Write the trained network, its class names, preprocessing and
        training parameters to ``path`` as a checked checkpoint
        (:func:`asas_torch.checkpoint_io.save_checked`: content and file
        SHA-256, verified by :meth:`load`; atomic)."""
        self._check_fitted()
        payload = {
            "format": CHECKPOINT_FORMAT,
            "format_version": _CHECKPOINT_VERSION,
            "state_dict": {k: v.detach().clone() for k, v in self.model_.state_dict().items()},
            "n_classes": self.n_classes_,
            "classes": list(self.class_names_),
            "width": int(self.width),
            "cell_size": self.cell_size_,
            "preprocess_config": dict(self.preprocess_config_),
            "reference_mean": float(self.reference_mean_),
            "params": {"epochs": int(self.epochs), "batch_size": int(self.batch_size), "lr": float(self.lr),
                       "weight_decay": float(self.weight_decay), "class_weight": self.class_weight,
                       "augment": list(self.augment), "val_fraction": float(self.val_fraction),
                       "patience": int(self.patience), "lr_patience": int(self.lr_patience), "seed": int(self.seed),
                       "input_norm": self.input_norm, "dropout": float(self.dropout),
                       "label_smoothing": float(self.label_smoothing), "tta": bool(self.tta), "arch": self.arch,
                       "mixup": float(self.mixup), "ema": float(self.ema)},
            "training": {"best_epoch": self.best_epoch_, "epochs_run": self.epochs_run_,
                         "val_balanced_accuracy": self.val_score_, "n_val": self.n_val_},
            "provenance": dict(provenance or {}),
        }
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return save_checked(payload, path, "CNN checkpoint")

    @classmethod
    def load(cls, path: str | Path) -> "CNNClassifier":
        """A fitted classifier from :meth:`save`'s file.

        Raises:
            CheckpointError: (a ValueError) the file is missing, not a CNN
                checkpoint, of another format version, or fails its content
                or file checksum (:mod:`asas_torch.checkpoint_io`); the
                message names the file.
        """
        path = Path(path)
        payload = load_checked(path, "CNN checkpoint", legacy="refuse")
        if payload.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{path}: not a CNN checkpoint (format {payload.get('format')!r}, expected "
                                  f"{CHECKPOINT_FORMAT!r}); a terrain library goes to --library")
        if payload.get("format_version") != _CHECKPOINT_VERSION:
            raise CheckpointError(f"{path}: CNN checkpoint format_version {payload.get('format_version')!r}; this "
                                  f"version reads {_CHECKPOINT_VERSION}")
        p = payload["params"]
        clf = cls(epochs=p["epochs"], batch_size=p["batch_size"], lr=p["lr"], weight_decay=p["weight_decay"],
                  class_weight=p["class_weight"], width=payload["width"], augment=tuple(p["augment"]),
                  val_fraction=p["val_fraction"], patience=p["patience"], lr_patience=p["lr_patience"],
                  seed=p["seed"], input_norm=p.get("input_norm", "dataset"), dropout=p.get("dropout", 0.2),
                  label_smoothing=p.get("label_smoothing", 0.0), tta=p.get("tta", False),
                  arch=p.get("arch", "resnet"), mixup=p.get("mixup", 0.0), ema=p.get("ema", 0.0))
        if clf.arch not in ARCHITECTURES:
            raise CheckpointError(f"{path}: CNN checkpoint arch {clf.arch!r} is not one of {', '.join(ARCHITECTURES)}")
        model = ARCHITECTURES[clf.arch](payload["n_classes"], width=payload["width"], dropout=clf.dropout,
                                        input_norm=clf.input_norm)
        model.load_state_dict(payload["state_dict"])
        clf.model_ = model.eval()
        clf._set_classes(int(payload["n_classes"]), payload["classes"])
        clf.cell_size_ = int(payload["cell_size"])
        clf.preprocess_config_ = dict(payload["preprocess_config"])
        clf.reference_mean_ = float(payload["reference_mean"])
        t = payload.get("training", {})
        clf.best_epoch_, clf.epochs_run_ = t.get("best_epoch"), t.get("epochs_run")
        clf.val_score_, clf.n_val_ = t.get("val_balanced_accuracy"), t.get("n_val")
        clf.provenance_ = dict(payload.get("provenance", {}))
        return clf
