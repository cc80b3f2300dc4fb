"""Multi-class SVM on the same descriptors (the thesis's future work).

scikit-learn's :class:`~sklearn.svm.SVC` (libsvm, one-vs-one) is the field's
reference implementation; this wrapper standardises the descriptors (the 32
bins differ in scale by orders of magnitude between sigma = 1 and 6), uses
balanced class weights (the thesis scores the per-class average), and exposes
the same ``fit`` / ``predict`` / ``predict_proba`` / ``predict_with_confidence``
as :class:`~asas_torch.classify.knn.KNNClassifier`. It is a scikit-learn
estimator (``BaseEstimator``, ``ClassifierMixin``), so ``clone``,
``GridSearchCV`` (e.g. over ``C``) and ``cross_val_score`` work on it.
``predict_proba`` is a
softmax of the one-vs-rest decision values: a ranking score, not a calibrated
probability (Platt scaling would refit the SVM five times); ``asas eval``
calibrates it on grouped validation folds (:mod:`.calibration`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from sklearn.base import BaseEstimator, ClassifierMixin

__all__ = ["SVMClassifier", "SVM_KERNELS"]

SVM_KERNELS = ("rbf", "linear", "poly")


def _np(x: Any, dtype=np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


class SVMClassifier(ClassifierMixin, BaseEstimator):
    """Standardised multi-class SVM, a scikit-learn classifier.

    ``__init__`` only stores the parameters (``fit`` checks them); ``fit``
    learns ``model_`` (the scaler + SVC pipeline, None for one class),
    ``n_classes_``, ``classes_`` (the label indices ``0..n_classes_-1``) and
    ``present_`` (the labels seen).

    Args:
        kernel: ``"linear"`` (the panorama-grouped sweep's choice,
            docs/results/sweep_defaults.md), ``"rbf"`` or ``"poly"``. The
            config default (``classifier.svm_kernel``) is ``"rbf"`` with
            C = 1, re-chosen on leave-sol-range-out CV
            (docs/results/sweep_defaults_sol_range.md).
        C: regularisation (default 3, the panorama sweep).
        gamma: RBF/poly width (scikit-learn's ``"scale"`` by default).
        class_weight: ``"balanced"`` or None.

    Example:
        >>> X = torch.tensor([[0.0], [0.1], [1.0], [1.1]]); y = torch.tensor([0, 0, 1, 1])
        >>> SVMClassifier(kernel="linear").fit(X, y).predict(torch.tensor([[0.9]])).tolist()
        [1]
    """

    def __init__(self, kernel: str = "linear", C: float = 3.0, gamma: str | float = "scale",
                 class_weight: str | None = "balanced"):
        self.kernel = kernel
        self.C = C
        self.gamma = gamma
        self.class_weight = class_weight

    def fit(self, X: Any, y: Any, n_classes: int | None = None) -> "SVMClassifier":
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVC

        if self.kernel not in SVM_KERNELS:
            raise ValueError(f"svm kernel: {self.kernel!r} is not one of {', '.join(SVM_KERNELS)}")
        Xn, yn = _np(X), _np(y, np.int64).reshape(-1)
        if Xn.ndim != 2 or Xn.shape[0] != yn.shape[0]:
            raise ValueError(f"X: expected (N, D) with N = {yn.shape[0]} labels, got shape {Xn.shape}")
        self.n_classes_ = int(yn.max()) + 1 if n_classes is None else int(n_classes)
        self.classes_ = np.arange(self.n_classes_)
        self.present_ = np.unique(yn)
        if self.present_.size == 1:
            # One class only: SVC refuses; every prediction is that class.
            self.model_ = None
        else:
            self.model_ = make_pipeline(
                StandardScaler(),
                SVC(kernel=self.kernel, C=self.C, gamma=self.gamma, class_weight=self.class_weight,
                    decision_function_shape="ovr"),
            ).fit(Xn, yn)
        return self

    def predict_proba(self, X: Any):
        if not hasattr(self, "present_"):
            raise RuntimeError("SVMClassifier: call fit() first")
        Xn = _np(X)
        out = np.zeros((Xn.shape[0], self.n_classes_), dtype=np.float32)
        if self.model_ is None:
            out[:, self.present_[0]] = 1.0
        else:
            dec = self.model_.decision_function(Xn)
            if dec.ndim == 1:  # two classes: one signed margin
                dec = np.stack([-dec, dec], axis=1)
            dec = dec - dec.max(1, keepdims=True)
            p = np.exp(dec)
            out[:, self.present_] = (p / p.sum(1, keepdims=True)).astype(np.float32)
        return torch.from_numpy(out) if isinstance(X, torch.Tensor) else out

    def predict_with_confidence(self, X: Any):
        if not hasattr(self, "present_"):
            raise RuntimeError("SVMClassifier: call fit() first")
        Xn = _np(X)
        if self.model_ is None:
            pred = np.full(Xn.shape[0], self.present_[0], dtype=np.int64)
            conf = np.ones(Xn.shape[0], dtype=np.float32)
        else:
            pred = self.model_.predict(Xn).astype(np.int64)
            proba = _np(self.predict_proba(Xn), np.float32)
            conf = proba[np.arange(len(pred)), pred] if len(pred) else np.zeros(0, np.float32)
        if isinstance(X, torch.Tensor):
            return torch.from_numpy(pred), torch.from_numpy(np.ascontiguousarray(conf))
        return pred, conf

    def predict(self, X: Any):
        return self.predict_with_confidence(X)[0]
