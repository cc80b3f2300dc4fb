"""Terrain classification (thesis 3.3): the terrain library (also the
exteroceptive FIFO library), NN / k-NN, intensity thresholding, SVM, grouped
cross-validation, the evaluation harness and batch archive classification.
See docs/classification.md."""

from .classifier import TerrainClassifier, descriptor_for
from .knn import KNNClassifier, knn_search, vote
from .library import LibraryError, TerrainLibrary
from .metrics import confusion_matrix, per_class_accuracy, summarize
from .svm import SVMClassifier
from .thresholding import IntensityThresholder, apply_rules

__all__ = [
    "TerrainLibrary",
    "LibraryError",
    "KNNClassifier",
    "knn_search",
    "vote",
    "IntensityThresholder",
    "apply_rules",
    "SVMClassifier",
    "TerrainClassifier",
    "descriptor_for",
    "confusion_matrix",
    "per_class_accuracy",
    "summarize",
]
