"""A labelled-cell folder as a ``torch.utils.data.Dataset``: :class:`CellFolder`.

The layout is torchvision's ``ImageFolder``: ``<root>/<class>/*.png`` (the
layout of ``../shared/data/mars/cells``), with its semantics (``classes``
sorted or given, ``class_to_idx``, ``samples`` of ``(path, label)``,
``targets``, optional ``transform`` / ``target_transform``), plus what a
manifest says of each cell: its source image (``groups``, the manifest's
``scene``), its ``sols`` and every other manifest column (``meta``).

Each cell's *group* is the source image (scene) it was cut from. Groups matter
twice: intensity normalisation of pre-cut cells is done per group (SPEC.md:
never per cell, which would erase the brightness that intensity thresholding
uses), and honest train/test splits keep groups apart.

:func:`~asas_torch.data.cells.load_cell_folder` (and
:meth:`~asas_torch.data.cells.LabelledCells.from_folder`) read a whole
:class:`CellFolder` into tensors: the one way a cell folder is listed.

Example:
    >>> ds = CellFolder("cells", classes=["sand", "bedrock", "gravel"])  # doctest: +SKIP
    >>> cell, label = ds[0]  # (1, 50, 50) float32 in [0, 1], 0 (sand)  # doctest: +SKIP
    >>> ds.groups[0], ds.sols[0], ds.meta["camera"][0]  # doctest: +SKIP
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from asas_torch.data.readers import PIL_SUFFIXES, read_image

__all__ = ["CellFolder", "CellFolderError", "find_manifest", "group_from_filename", "sol_from_filename",
           "CELL_SUFFIXES"]

#: Mars cell names: ``ms_<sol>_<n>_x<XXXX>_y<YYYY>_s<size>.png``.
_MARS_NAME = re.compile(r"^ms_(\d+)_(\d+)_x\d+_y\d+_s\d+$")
#: Cell file suffixes read from class folders.
CELL_SUFFIXES = PIL_SUFFIXES


class CellFolderError(ValueError):
    """A labelled-cell folder is missing, empty or inconsistent."""


def group_from_filename(name: str) -> str:
    """The source group of a cell file without a manifest: ``<sol>_<n>`` for a
    Mars-style name ``ms_<sol>_<n>_x..._y..._s50.png``, else the file stem."""
    stem = Path(name).stem
    m = _MARS_NAME.match(stem)
    return f"{m.group(1)}_{m.group(2)}" if m else stem


def sol_from_filename(name: str) -> int | None:
    """The sol of a Mars-style cell name ``ms_<sol>_<n>_x..._y..._s50.png``, else None."""
    m = _MARS_NAME.match(Path(name).stem)
    return int(m.group(1)) if m else None


def find_manifest(root: Path, manifest) -> Path | None:
    """The manifest of a cell folder: ``manifest="auto"`` looks for
    ``manifest.csv`` in the folder and its parent; a path is taken as given
    (an error naming it if missing); None / False / "none": no manifest."""
    if manifest is None or manifest is False or manifest == "none":
        return None
    if manifest == "auto":
        here = Path(os.path.abspath(root))
        for cand in (here / "manifest.csv", here.parent / "manifest.csv"):
            if cand.is_file():
                return cand
        return None
    path = Path(manifest)
    if not path.is_file():
        raise CellFolderError(f"{path}: manifest file not found")
    return path


def _read_manifest(path: Path) -> dict[str, dict[str, str]]:
    """Map of resolved cell path -> its manifest row, from a manifest with
    ``file`` and ``scene`` columns (``file`` relative to the manifest's
    folder); rows without a file or a scene are left out."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        if "file" not in cols or "scene" not in cols:
            raise CellFolderError(f"{path}: a manifest needs 'file' and 'scene' columns; found {', '.join(cols)}")
        base = Path(os.path.abspath(path.parent))
        return {os.path.normpath(base / row["file"]): row for row in reader if row.get("file") and row.get("scene")}


def _list_class(folder: Path) -> list[Path]:
    return sorted(
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in CELL_SUFFIXES and not p.name.startswith(".")
    )


class CellFolder(torch.utils.data.Dataset):
    """Labelled cells ``<root>/<class>/*.png`` (ImageFolder semantics) with
    the manifest's groups.

    Args:
        root: the folder holding one sub-folder per class.
        classes: the classes, in label order; other folders are ignored.
            Default: every sub-folder not starting with ".", sorted by name.
        manifest: ``"auto"`` uses ``manifest.csv`` in ``root`` or its parent,
            a path uses that file, None uses no manifest (groups and sols
            from the file names).
        transform: applied to each cell tensor ``(1, h, w)``.
        target_transform: applied to each label.
        allow_empty: a named class whose folder is missing or has no images
            keeps its label and simply has no samples (as torchvision's
            ``allow_empty``); at least one class must have images.

    Attributes:
        classes, class_to_idx: names by label and labels by name.
        samples: ``(path, label)`` per cell, by class then file name.
        targets: each cell's label.
        files: each cell's file, relative to ``root`` (``/`` separated).
        groups: each cell's source image: the manifest's ``scene``, else
            ``<sol>_<n>`` of a Mars-style file name, else the file stem.
        sols: each cell's sol (the manifest's ``sol`` column, else the first
            number of a Mars-style file name; None when unknown); None when
            no cell has one.
        meta: the manifest as columns: ``{column: [value per cell]}`` (every
            column of the manifest; "" for a cell the manifest lacks); empty
            without a manifest.
        manifest: the manifest file used, or None.

    Items:
        ``(cell, label)``: ``(1, h, w)`` float32 in [0, 1] (the file read by
        :func:`~asas_torch.data.readers.read_image`), then ``transform``;
        the label index, then ``target_transform``.

    Raises:
        CellFolderError: ``root`` is not a folder, has no class folders, a
            named class has no folder or no images (unless ``allow_empty``),
            the class names repeat, or the manifest lacks ``file`` / ``scene``.
    """

    def __init__(self, root: str | Path, classes: Sequence[str] | None = None, manifest: str | Path | None = "auto",
                 transform: Callable | None = None, target_transform: Callable | None = None,
                 allow_empty: bool = False):
        root = Path(root)
        if not root.is_dir():
            raise CellFolderError(f"{root}: cell folder not found")
        if classes is None:
            classes = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
            if not classes:
                raise CellFolderError(f"{root}: no class folders (expected <root>/<class>/*.png)")
        classes = [str(c) for c in classes]
        if len(set(classes)) != len(classes):
            raise CellFolderError(f"{root}: duplicate class names in {classes}")
        self.root = root
        self.classes = classes
        self.class_to_idx = {c: i for i, c in enumerate(classes)}
        self.transform = transform
        self.target_transform = target_transform
        self.samples = self._find_samples(allow_empty)
        self.targets = [label for _, label in self.samples]
        self.files = [p.relative_to(root).as_posix() for p, _ in self.samples]
        self.manifest = find_manifest(root, manifest)
        self._read_groups()

    def _find_samples(self, allow_empty: bool) -> list[tuple[Path, int]]:
        samples: list[tuple[Path, int]] = []
        for k, name in enumerate(self.classes):
            folder = self.root / name
            if not folder.is_dir():
                if allow_empty:
                    continue
                present = sorted(p.name for p in self.root.iterdir() if p.is_dir())
                raise CellFolderError(f"{folder}: no folder for class {name!r}; folders present: {', '.join(present)}")
            found = _list_class(folder)
            if not found and not allow_empty:
                raise CellFolderError(
                    f"{folder}: class {name!r} has no images (looked for {', '.join(CELL_SUFFIXES)})"
                )
            samples.extend((p, k) for p in found)
        if not samples:
            raise CellFolderError(f"{self.root}: none of the classes {', '.join(self.classes)} has a folder with "
                                  f"images")
        return samples

    def _read_groups(self) -> None:
        rows = _read_manifest(self.manifest) if self.manifest is not None else {}
        found = [rows.get(os.path.normpath(os.path.abspath(p)), {}) for p, _ in self.samples]
        self.groups = [r.get("scene") or group_from_filename(p.name) for r, (p, _) in zip(found, self.samples)]
        sols = [int(float(r["sol"])) if r.get("sol") else sol_from_filename(p.name)
                for r, (p, _) in zip(found, self.samples)]
        self.sols = None if all(v is None for v in sols) else sols
        columns = list(next(iter(rows.values()))) if rows else []
        self.meta = {c: [r.get(c, "") for r in found] for c in columns}

    def __len__(self) -> int:
        return len(self.samples)

    def image(self, index: int) -> np.ndarray:
        """Cell ``index`` as read: ``(h, w)`` float32 in [0, 1], no transform."""
        return read_image(self.samples[index][0])

    def __getitem__(self, index: int):
        cell = torch.from_numpy(self.image(index))[None]
        label = self.samples[index][1]
        if self.transform is not None:
            cell = self.transform(cell)
        if self.target_transform is not None:
            label = self.target_transform(label)
        return cell, label

    def subset(self, index) -> "CellFolder":
        """The cells selected by ``index`` (a boolean mask or integer
        indices), with their groups, sols and manifest rows; same classes."""
        idx = np.asarray(index)
        ids = np.flatnonzero(idx).tolist() if idx.dtype == bool else idx.astype(np.int64).reshape(-1).tolist()
        out = object.__new__(type(self))
        out.__dict__.update(self.__dict__)
        out.samples = [self.samples[i] for i in ids]
        out.targets = [self.targets[i] for i in ids]
        out.files = [self.files[i] for i in ids]
        out.groups = [self.groups[i] for i in ids]
        out.sols = None if self.sols is None else [self.sols[i] for i in ids]
        out.meta = {c: [v[i] for i in ids] for c, v in self.meta.items()}
        return out

    def counts(self) -> dict[str, int]:
        """Number of cells of each class."""
        bc = np.bincount(np.asarray(self.targets, dtype=np.int64), minlength=len(self.classes)).tolist()
        return dict(zip(self.classes, bc))

    def __repr__(self) -> str:
        return (f"CellFolder({str(self.root)!r}, {len(self)} cells, classes {self.classes}, "
                f"manifest {None if self.manifest is None else self.manifest.name!r})")
