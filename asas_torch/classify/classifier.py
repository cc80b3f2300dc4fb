"""A terrain classifier bound to a library: k-NN (or SVM) + intensity thresholding.

:class:`TerrainClassifier` watches its :class:`TerrainLibrary`'s ``version``:
when cells are added (the FIFO library) or evicted, the k-NN index, the SVM
and the adaptive IT thresholds are re-learned before the next prediction.
"""

from __future__ import annotations

import warnings
from typing import Any, Sequence

import torch

from .knn import KNNClassifier, check_class_weight, class_vote_weights, loo_neighbors, vote
from .library import TerrainLibrary
from .svm import SVMClassifier
from .thresholding import IntensityThresholder, relabel_probabilities

__all__ = ["TerrainClassifier", "descriptor_for", "METHODS"]

METHODS = ("knn", "svm")


def _rule_tuple(rule: Any) -> tuple[str, str, float | None]:
    if isinstance(rule, (tuple, list)):
        return str(rule[0]), str(rule[1]), (None if len(rule) < 3 or rule[2] is None else float(rule[2]))
    return str(rule.source), str(rule.target), (None if rule.threshold is None else float(rule.threshold))


def descriptor_for(library: TerrainLibrary):
    """The descriptor module that made ``library`` (config + learned state)."""
    from asas_torch.config import DescriptorConfig, from_dict
    from asas_torch.descriptors.registry import build_descriptor

    if library.descriptor_config is None:
        raise ValueError("library: it records no descriptor config, so new cells cannot be described like it")
    cfg = from_dict(DescriptorConfig, library.descriptor_config, "library descriptor_config")
    desc = build_descriptor(cfg)
    if library.descriptor_state:
        desc.load_state_dict(library.descriptor_state, strict=False)
    return desc.eval()


class TerrainClassifier:
    """Classify descriptors against a library (scikit-learn style predict).

    Not a scikit-learn estimator, by design: its training data is the
    :class:`TerrainLibrary` it is bound to (a live, mutable FIFO library,
    passed at construction), not an ``X, y`` given to ``fit``; ``fit`` /
    :meth:`refresh` take no data and re-learn only when the library changed,
    and ``predict`` needs the cells' intensities beside the descriptors.
    ``clone`` / ``GridSearchCV`` would copy or share that library, so they
    are not offered. The estimators it wraps are scikit-learn classifiers
    (:class:`~asas_torch.classify.svm.SVMClassifier`,
    :class:`~asas_torch.classify.knn.KNNClassifier`); tune those, or the
    whole harness (:func:`~asas_torch.classify.evaluate.evaluate`).

    Args:
        library: the :class:`TerrainLibrary`.
        k: neighbours (1 = NN).
        method: ``"knn"`` or ``"svm"``.
        intensity_thresholding: ``"none"``, ``"fixed"`` or ``"adaptive"``.
        it_rules: ``(source, target, threshold)`` by class name, or
            :class:`~asas_torch.config.ITRule` s. Rules naming a class the
            library lacks are dropped with a warning.
        chunk_size: k-NN query chunk.
        svm_kernel, svm_C: SVM parameters (``method="svm"``).
        adaptive_rule: ``"loo"`` or ``"youden"`` (adaptive IT).
        knn_class_weight: None / ``"none"`` (every vote 1, the thesis) or
            ``"balanced"`` (votes divided by their class's library share,
            :func:`~asas_torch.classify.knn.class_vote_weights`), for the
            k-NN and the adaptive IT's leave-one-scene-out votes. Re-learned
            with the library's counts on every change (the config default,
            via :meth:`from_config`, is ``"balanced"``).

    Example:
        >>> lib = TerrainLibrary(torch.tensor([[0.0], [1.0]]), torch.tensor([0, 1]), torch.tensor([0.3, 0.7]),
        ...                      ["gravel", "bedrock"])
        >>> clf = TerrainClassifier(lib, k=1, it_rules=[("gravel", "bedrock", 0.5)], intensity_thresholding="fixed")
        >>> clf.predict(torch.tensor([[0.1], [0.1]]), torch.tensor([0.2, 0.9]))[0].tolist()
        [0, 1]
    """

    def __init__(
        self,
        library: TerrainLibrary,
        k: int = 25,
        method: str = "knn",
        intensity_thresholding: str = "adaptive",
        it_rules: Sequence[Any] = (("gravel", "bedrock", None),),
        chunk_size: int = 8192,
        svm_kernel: str = "linear",
        svm_C: float = 3.0,
        adaptive_rule: str = "loo",
        knn_class_weight: str | None = None,
    ):
        if method not in METHODS:
            raise ValueError(f"method: {method!r} is not one of {', '.join(METHODS)}")
        self.library = library
        self.k = k
        self.method = method
        self.intensity_thresholding = intensity_thresholding
        self.it_rules = [_rule_tuple(r) for r in it_rules]
        self.chunk_size = chunk_size
        self.svm_kernel = svm_kernel
        self.svm_C = svm_C
        self.adaptive_rule = adaptive_rule
        self.knn_class_weight = knn_class_weight
        check_class_weight(knn_class_weight)
        self._fitted_version: int | None = None
        self._fitted_id: int | None = None

    @classmethod
    def from_config(cls, library: TerrainLibrary, config, method: str = "knn") -> "TerrainClassifier":
        """From a :class:`~asas_torch.config.ClassifierConfig`."""
        return cls(
            library,
            k=config.k,
            method=method,
            intensity_thresholding=config.intensity_thresholding,
            it_rules=config.it_rules,
            chunk_size=config.chunk_size,
            svm_kernel=config.svm_kernel,
            svm_C=config.svm_C,
            adaptive_rule=config.adaptive_rule,
            knn_class_weight=config.knn_class_weight,
        )

    # ------------------------------------------------------------------ fit
    def _rules_idx(self) -> list[tuple[int, int, float | None]]:
        out = []
        for s, t, th in self.it_rules:
            if s not in self.library.classes or t not in self.library.classes:
                warnings.warn(
                    f"IT rule {s} -> {t}: class not in the library ({', '.join(self.library.classes)}); rule dropped",
                    stacklevel=3,
                )
                continue
            out.append((self.library.classes.index(s), self.library.classes.index(t), th))
        return out

    def refresh(self) -> "TerrainClassifier":
        """Re-learn everything from the library if it changed since the last fit."""
        if self._fitted_version == self.library.version and self._fitted_id == id(self.library):
            return self
        lib = self.library
        if len(lib) == 0:
            raise ValueError("library: it is empty; add labelled cells first")
        n_classes = len(lib.classes)
        if self.method == "knn":
            lib.check_k(self.k)  # warns when k exceeds the library
            self.model_ = KNNClassifier(self.k, self.chunk_size, class_weight=self.knn_class_weight).fit(
                lib.descriptors, lib.labels, n_classes)
        else:
            self.model_ = SVMClassifier(self.svm_kernel, self.svm_C).fit(lib.descriptors, lib.labels, n_classes)
        rules = self._rules_idx()
        loo = None
        if self.intensity_thresholding == "adaptive" and self.adaptive_rule == "loo" and rules:
            # The library's own predictions, each cell voted on by other scenes only.
            idx = loo_neighbors(lib.descriptors, self.k, lib.groups, 1024)
            weights = class_vote_weights(lib.labels, n_classes, self.knn_class_weight)
            loo = vote(lib.labels[idx], n_classes, weights)[0] if idx.shape[1] else lib.labels.clone()
        self.thresholder_ = IntensityThresholder(rules, self.intensity_thresholding, self.adaptive_rule).fit(
            lib.intensities, lib.labels, loo
        )
        self._fitted_version = lib.version
        self._fitted_id = id(lib)
        return self

    fit = refresh

    @property
    def thresholds(self) -> dict[str, float]:
        """``{"source->target": threshold}`` as currently learned."""
        self.refresh()
        names = self.library.classes
        return {
            f"{names[s]}->{names[t]}": th for (s, t, _), th in zip(self.thresholder_.rules, self.thresholder_.thresholds_)
        }

    # -------------------------------------------------------------- predict
    def predict(self, descriptors: torch.Tensor, intensities: torch.Tensor | None = None):
        """``(labels (M,), confidence (M,))`` as tensors.

        ``intensities`` (mean normalised cell values) are needed when IT is on;
        a cell that IT relabels keeps the confidence of the texture vote.
        """
        labels, conf, _ = self._predict(descriptors, intensities, with_proba=False)
        return labels, conf

    def predict_proba(self, descriptors: torch.Tensor, intensities: torch.Tensor | None = None) -> torch.Tensor:
        """``(M, C)`` class probabilities: the model's (k-NN votes, SVM
        probabilities), with intensity thresholding applied as it is to the
        labels (:func:`~asas_torch.classify.thresholding.relabel_probabilities`:
        a relabelled cell's source and target probabilities swap)."""
        return self._predict(descriptors, intensities, with_proba=True)[2]

    def predict_with_proba(self, descriptors: torch.Tensor, intensities: torch.Tensor | None = None):
        """``(labels, confidence, probabilities)`` in one pass: what
        :meth:`predict` and :meth:`predict_proba` give, without predicting
        twice."""
        return self._predict(descriptors, intensities, with_proba=True)

    def _predict(self, descriptors, intensities, with_proba: bool):
        self.refresh()
        x = torch.as_tensor(descriptors, dtype=torch.float32)
        pred, conf = self.model_.predict_with_confidence(x)
        pred, conf = torch.as_tensor(pred), torch.as_tensor(conf)
        proba = torch.as_tensor(self.model_.predict_proba(x), dtype=torch.float32) if with_proba else None
        if self.intensity_thresholding != "none" and self.thresholder_.rules:
            if intensities is None:
                raise ValueError("intensities: needed for intensity thresholding (or set it to 'none')")
            moved = torch.as_tensor(self.thresholder_.transform(pred, intensities))
            if proba is not None:
                proba = relabel_probabilities(proba, pred, moved)
            pred = moved
        return pred, conf, proba

    # ------------------------------------------------------- cells directly
    def add_cells(self, cells: torch.Tensor, labels: Any, descriptor=None, groups: Any = None) -> "TerrainClassifier":
        """Describe labelled (already normalised) cells and add them to the
        library (FIFO eviction applies); the next prediction re-learns."""
        desc = descriptor if descriptor is not None else descriptor_for(self.library)
        with torch.no_grad():
            d = desc(cells)
        self.library.add(d, labels, cells.mean(dim=(1, 2, 3)), groups)
        return self
