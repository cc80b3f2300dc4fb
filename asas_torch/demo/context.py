"""What the demo's steps share: where they write, the config, and the typed
results each step leaves for the next ones."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["DemoContext", "DemoResults"]


@dataclass
class DemoResults:
    """Filled step by step; a field is None (or empty) until its step ran."""

    #: make_archive: the synthetic archive (images and their masks, in order)
    #: and the labelled-cell folder the library is built from.
    archive_dir: Path | None = None
    archive_images: list[Path] = field(default_factory=list)
    archive_masks: list[Path] = field(default_factory=list)
    cells_dir: Path | None = None
    #: build_library: the library and where it was saved.
    library: Any = None
    library_path: Path | None = None
    #: classify_archive: the archive run's output folder.
    classified_dir: Path | None = None
    #: sled_test_replay: the files it wrote (by name) and the trained model.
    traffic_files: dict[str, Path] = field(default_factory=dict)
    traffic_model: Any = None
    #: drive_and_report: the mission-control report and the drive's model.
    drive_report: Path | None = None
    drive_model: Any = None


@dataclass
class DemoContext:
    """``out``: the demo's folder; ``config``: the resolved
    :class:`~asas_torch.config.Config`; ``quick``: smaller sizes (tests)."""

    out: Path
    config: Any
    seed: int = 0
    quick: bool = False
    results: DemoResults = field(default_factory=DemoResults)
