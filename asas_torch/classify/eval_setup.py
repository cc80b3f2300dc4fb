"""What the evaluation harness runs: its method names and
:class:`EvalSetup`, everything it needs besides the cells."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

from .selection import DEFAULT_KS

__all__ = ["EvalSetup", "ALL_METHODS", "REQUIRED_METHODS", "CALIBRATED_METHODS"]

#: Methods whose names outside checks read from metrics.json.
REQUIRED_METHODS = ("nn", "knn", "knn_it_fixed", "knn_it_adaptive", "svm")
#: Extra methods: k chosen by grouped CV inside each training fold, SVM +
#: adaptive IT, and the CNN baseline on the raw cells (cnn.py).
ALL_METHODS = REQUIRED_METHODS + ("knn_cv", "svm_it_adaptive", "cnn")

#: Methods with a calibrated ``predict_proba`` in the harness (knn_cv's
#: inner selection of k is left out).
CALIBRATED_METHODS = ("nn", "knn", "knn_it_fixed", "knn_it_adaptive", "svm", "svm_it_adaptive", "cnn")


@dataclass
class EvalSetup:
    """What the harness needs besides the cells.

    Attributes:
        descriptor_factory: ``() -> nn.Module`` with ``fit(cells)`` and
            ``forward (B,1,h,w) -> (B,D)``; called once per split.
        classes: class names (the cells' label order).
        k: neighbours of ``knn`` (thesis: 25).
        it_rules: ``(source, target, fixed threshold or None)`` by class name.
        intensity_normalization: ``"image"`` or ``"none"``.
        svm_kernel, svm_C: SVM parameters.
        methods: which methods to run (subset of :data:`ALL_METHODS`).
        chunk_size: descriptor batch size.
        ks: candidate k for ``knn_cv``.
        adaptive_rule: how adaptive IT thresholds are learned (``loo`` or
            ``youden``; see :mod:`asas_torch.classify.thresholding`).
    """

    descriptor_factory: Callable
    classes: Sequence[str]
    k: int = 25
    it_rules: Sequence[tuple] = (("gravel", "bedrock", None),)
    intensity_normalization: str = "none"
    svm_kernel: str = "linear"
    svm_C: float = 3.0
    methods: Sequence[str] = REQUIRED_METHODS
    chunk_size: int = 2048
    ks: Sequence[int] = DEFAULT_KS
    descriptor_name: str = ""
    adaptive_rule: str = "loo"
    #: Vote weighting of nn / knn / knn_cv and of the adaptive IT's
    #: leave-one-scene-out votes: None (every vote 1) or ``"balanced"``
    #: (:func:`~asas_torch.classify.knn.class_vote_weights`).
    knn_class_weight: str | None = None
    #: Training epochs of the ``cnn`` method.
    cnn_epochs: int = 12
    #: Calibrated confidence (:mod:`~asas_torch.classify.calibration`):
    #: ``"none"`` skips it; ``"temperature"`` or ``"isotonic"`` fits that
    #: calibrator per split on a grouped validation part of the training
    #: cells, reports the ECE of the raw and both calibrated confidences
    #: and uses the named one for reliability diagrams and the unknown
    #: threshold.
    calibration: str = "none"
    #: Per-class average accuracy the unknown threshold must reach on the
    #: validation cells (:func:`~asas_torch.classify.calibration.choose_unknown_threshold`).
    unknown_target: float = 0.9
    #: Grouping of the inner validation folds the calibrators learn from:
    #: ``"scene"``, ``"sol-range"``, or ``"auto"`` (sol ranges under the sol
    #: protocols, scenes otherwise).
    calibration_groups: str = "auto"
    #: The descriptor learns nothing and is positively homogeneous in the
    #: image scale (D(a x) = a^p D(x): HOG, GIST). Then it runs once on all
    #: cells and every fold reuses the result (see :func:`evaluate`).
    homogeneous: bool = False
    extra: dict = field(default_factory=dict)

