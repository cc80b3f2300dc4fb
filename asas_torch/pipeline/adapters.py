"""The classification stage of the rover step: what the pipeline needs from a
terrain classifier (:class:`CellClassifier`) and the adapters that make one
of a function or of a terrain library, chosen by type, not by attribute
probing."""

from __future__ import annotations

from typing import Callable, Protocol, Sequence, runtime_checkable

import torch

from asas_torch.config import Config

__all__ = ["CellClassifier", "FunctionClassifier", "LibraryClassifier", "as_classifier"]


@runtime_checkable
class CellClassifier(Protocol):
    """What the pipeline needs from a terrain classifier.

    ``classify(cells (B,1,h,w) float32, intensities (B,) float32)`` returns
    ``labels (B,)`` int64 indices into ``classes`` (-1 allowed for
    "unknown") and ``confidences (B,)`` in [0, 1]. A classifier that also
    has ``classify_with_proba(cells, intensities) -> (labels, confidences,
    (B, C) class probabilities)`` gets risk under uncertainty (:mod:`.risk`).
    """

    classes: Sequence[str]

    def classify(self, cells: torch.Tensor, intensities: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


class FunctionClassifier:
    """A :class:`CellClassifier` made of a function and its class names.

    Args:
        fn: ``fn(cells, intensities) -> (labels, confidences)``.
        classes: class names, index order of the labels.
        reference_mean: intensity mean the cells are normalised to (the
            library's), or None to leave images unnormalised.
    """

    def __init__(self, fn: Callable, classes: Sequence[str], reference_mean: float | None = None):
        self.fn = fn
        self.classes = list(classes)
        self.reference_mean = reference_mean

    def classify(self, cells, intensities):
        return self.fn(cells, intensities)


class LibraryClassifier:
    """A :class:`CellClassifier` over a ``TerrainLibrary``: the library's own
    descriptor, then its ``TerrainClassifier`` (k-NN or SVM + intensity
    thresholding). ``add(cells, labels)`` puts approved cells into the
    (FIFO) library; the next classification re-learns from it.

    Args:
        library: an :class:`asas_torch.classify.library.TerrainLibrary`, or
            a ``TerrainClassifier`` already bound to one.
        config: :class:`~asas_torch.config.Config` (classifier section,
            descriptor chunk size).
        method: "knn" or "svm" (ignored when a classifier is given).
    """

    def __init__(self, library, config: Config | None = None, method: str = "knn", descriptor=None):
        from asas_torch.classify.classifier import TerrainClassifier, descriptor_for

        cfg = config or Config()
        if isinstance(library, TerrainClassifier):
            self.classifier, library = library, library.library
        else:
            self.classifier = TerrainClassifier.from_config(library, cfg.classifier, method)
        self.library = library
        self.classes = list(library.classes)
        self.reference_mean = library.reference_mean
        self.descriptor = descriptor if descriptor is not None else descriptor_for(library)
        self.chunk_size = int(cfg.descriptor.chunk_size)

    def describe(self, cells: torch.Tensor) -> torch.Tensor:
        """``(B, D)`` descriptors of ``(B, 1, h, w)`` cells, in chunks."""
        from asas_torch.descriptors.registry import describe

        with torch.no_grad():
            return describe(self.descriptor, cells, chunk_size=self.chunk_size)

    def classify(self, cells, intensities):
        return self.classifier.predict(self.describe(cells), intensities)

    def classify_with_proba(self, cells, intensities):
        """``(labels, confidences, probabilities (B, C))`` from one
        description of the cells (:meth:`TerrainClassifier.predict_with_proba`)."""
        return self.classifier.predict_with_proba(self.describe(cells), intensities)

    def add(self, cells: torch.Tensor, labels) -> None:
        """Add approved cells (names or indices) to the library."""
        self.classifier.add_cells(cells, list(labels), descriptor=self.descriptor)


def as_classifier(obj, classes: Sequence[str] | None = None, config: Config | None = None) -> CellClassifier:
    """Turn ``obj`` into a :class:`CellClassifier`.

    Accepts a :class:`CellClassifier` (anything with ``classes`` and
    ``classify``), a ``TerrainLibrary`` or a ``TerrainClassifier`` (wrapped
    in :class:`LibraryClassifier`), or a function (then ``classes`` is
    required).
    """
    from asas_torch.classify.classifier import TerrainClassifier
    from asas_torch.classify.library import TerrainLibrary

    if isinstance(obj, CellClassifier):
        return obj
    if isinstance(obj, (TerrainLibrary, TerrainClassifier)):
        return LibraryClassifier(obj, config)
    if callable(obj):
        if classes is None:
            raise ValueError("classifier: a plain function needs its class names (classes=[...])")
        return FunctionClassifier(obj, classes)
    raise TypeError(
        f"classifier: {type(obj).__name__} is neither a CellClassifier, a function nor a terrain library"
    )
