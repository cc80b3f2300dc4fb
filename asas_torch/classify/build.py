"""Building a :class:`TerrainLibrary` from a labelled-cell folder."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from .library import TerrainLibrary, file_sha256

__all__ = ["build_library", "library_from_cells"]


def library_from_cells(labelled, descriptor_config: Any = None, preprocess_config: Any = None,
                       provenance: dict | None = None, capacity: int = 0, progress: bool | None = None,
                       descriptor=None) -> TerrainLibrary:
    """A library from :class:`~asas_torch.data.cells.LabelledCells`.

    The reference mean is the mean of the raw cells; with
    ``intensity_normalization == "image"`` each group (source image) is scaled
    to it, the descriptor is fitted (textons learn their dictionary) and run.

    Args:
        labelled: the cells, labels, classes and groups.
        descriptor_config: a DescriptorConfig / dict (default: the defaults).
        preprocess_config: a PreprocessConfig (default: the defaults).
        provenance: recorded as is.
        capacity: per-class FIFO capacity.
        descriptor: an already-built descriptor (skips ``build_descriptor``).
    """
    from asas_torch.config import DescriptorConfig, PreprocessConfig
    from asas_torch.data.cells import normalize_cells_by_group, reference_mean_of
    from asas_torch.descriptors.registry import build_descriptor, describe

    from .evaluate import group_ids

    dcfg = descriptor_config if descriptor_config is not None else DescriptorConfig()
    pcfg = preprocess_config if preprocess_config is not None else PreprocessConfig()
    ref = reference_mean_of(labelled)
    if pcfg.intensity_normalization == "image":
        labelled = normalize_cells_by_group(labelled, ref)
    desc = descriptor if descriptor is not None else build_descriptor(dcfg)
    desc = desc.fit(labelled.cells) or desc
    d = describe(desc, labelled.cells, chunk_size=dcfg.chunk_size, progress=progress)
    state = {k: v for k, v in desc.state_dict().items()}
    prov = dict(provenance or {})
    prov.setdefault("n_cells", len(labelled))
    prov.setdefault("counts", labelled.counts())
    prov.setdefault("n_groups", len(set(labelled.groups)))
    return TerrainLibrary(
        d, labelled.labels, labelled.intensities, labelled.classes,
        descriptor_config=dataclasses.asdict(dcfg) if dataclasses.is_dataclass(dcfg) else dict(dcfg),
        descriptor_state=state, reference_mean=ref, provenance=prov, capacity=capacity,
        preprocess_config=pcfg, groups=group_ids(labelled.groups),
    )


def build_library(cells_dir: str | Path, classes=None, descriptor_config: Any = None,
                  preprocess_config: Any = None, capacity: int = 0, progress: bool | None = None) -> TerrainLibrary:
    """Load ``cells_dir`` (``<root>/<class>/*.png`` [+ manifest.csv]) and build
    a library; provenance records the folder, the classes, and the manifest's
    SHA-256 when there is one."""
    from asas_torch.data.cells import find_manifest, load_cell_folder

    root = Path(cells_dir)
    labelled = load_cell_folder(root, classes=classes, progress=progress)
    manifest = find_manifest(root, "auto")
    prov = {
        "cells_dir": "/".join(p for p in root.parts[-3:] if p != root.anchor) if root.is_absolute() else root.as_posix(),
        "classes": list(labelled.classes),
        "manifest": manifest.name if manifest is not None else None,
        "manifest_sha256": file_sha256(manifest) if manifest is not None else None,
    }
    return library_from_cells(labelled, descriptor_config, preprocess_config, prov, capacity, progress)
