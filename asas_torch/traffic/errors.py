"""Errors of trafficability model files (shared by the file and journal
modules and the model)."""

from __future__ import annotations

__all__ = ["ModelFileError", "ModelLockedError"]


class ModelFileError(ValueError):
    """A model or journal file is damaged, truncated, missing, of another
    version, or not a file."""


class ModelLockedError(ModelFileError):
    """Another process holds the model file's lock (is writing it)."""
