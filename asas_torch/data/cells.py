"""Labelled-cell folders (``<root>/<class>/*.png``, the ImageFolder layout of
``../shared/data/mars/cells``) into tensors, labels and source groups.

Each cell's *group* is the source image (scene) it was cut from. Groups matter
twice: intensity normalisation of pre-cut cells is done per group (SPEC.md:
never per cell, which would erase the brightness that intensity thresholding
uses), and honest train/test splits keep groups apart.

Example:
    >>> from asas_torch.data.cells import load_cell_folder, normalize_cells_by_group, reference_mean_of
    >>> lib = load_cell_folder("cells", classes=["sand", "bedrock", "gravel"])  # doctest: +SKIP
    >>> lib = normalize_cells_by_group(lib, reference_mean_of(lib))  # doctest: +SKIP
"""

from __future__ import annotations

import csv
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from asas_torch.data.readers import PIL_SUFFIXES, read_image

__all__ = [
    "LabelledCells",
    "load_cell_folder",
    "normalize_cells_by_group",
    "reference_mean_of",
    "group_from_filename",
    "sol_from_filename",
    "CellFolderError",
    "find_manifest",
]

#: Mars cell names: ``ms_<sol>_<n>_x<XXXX>_y<YYYY>_s<size>.png``.
_MARS_NAME = re.compile(r"^ms_(\d+)_(\d+)_x\d+_y\d+_s\d+$")
#: Cell file suffixes read from class folders.
CELL_SUFFIXES = PIL_SUFFIXES


class CellFolderError(ValueError):
    """A labelled-cell folder is missing, empty or inconsistent."""


@dataclass
class LabelledCells:
    """Labelled cells with their sources.

    Attributes:
        cells: ``(B, 1, h, w)`` float32.
        labels: ``(B,)`` int64 indices into ``classes``.
        classes: class names.
        files: each cell's file, relative to the folder root (``/`` separated).
        groups: each cell's source image / scene.
        intensities: ``(B,)`` float32 mean of each cell.
        sols: each cell's sol (the manifest's ``sol`` column, else the
            first number of a Mars-style file name; None when unknown), for
            the sol splits of :mod:`asas_torch.classify.selection`.
    """

    cells: torch.Tensor
    labels: torch.Tensor
    classes: list[str]
    files: list[str]
    groups: list[str]
    intensities: torch.Tensor
    sols: list | None = None

    def __len__(self) -> int:
        return int(self.cells.shape[0])

    def counts(self) -> dict[str, int]:
        """Number of cells of each class."""
        bc = torch.bincount(self.labels, minlength=len(self.classes)).tolist()
        return dict(zip(self.classes, bc))

    def subset(self, index) -> "LabelledCells":
        """The cells selected by ``index`` (a boolean mask or integer indices)."""
        idx = torch.as_tensor(index)
        if idx.dtype == torch.bool:
            idx = idx.nonzero().flatten()
        ids = idx.tolist()
        return LabelledCells(
            cells=self.cells[idx],
            labels=self.labels[idx],
            classes=list(self.classes),
            files=[self.files[i] for i in ids],
            groups=[self.groups[i] for i in ids],
            intensities=self.intensities[idx],
            sols=None if self.sols is None else [self.sols[i] for i in ids],
        )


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


def _read_manifest(path: Path, column: str = "scene") -> dict[str, str]:
    """Map of resolved cell path -> ``column`` (default the scene), from a
    manifest with ``file`` and ``scene`` columns (``file`` relative to the
    manifest's folder). A missing optional column gives an empty map."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        if "file" not in cols or "scene" not in cols:
            raise CellFolderError(f"{path}: a manifest needs 'file' and 'scene' columns; found {', '.join(cols)}")
        if column not in cols:
            return {}
        base = Path(os.path.abspath(path.parent))
        out = {}
        for row in reader:
            if row.get("file") and row.get("scene") and row.get(column):
                out[os.path.normpath(base / row["file"])] = row[column]
    return out


def _list_class(folder: Path) -> list[Path]:
    return sorted(
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in CELL_SUFFIXES and not p.name.startswith(".")
    )


def load_cell_folder(
    root: str | Path,
    classes: Sequence[str] | None = None,
    manifest: str | Path | None = "auto",
    num_threads: int = 4,
    progress: bool | None = None,
) -> LabelledCells:
    """Load a labelled-cell folder ``<root>/<class>/*.png``.

    Args:
        root: the folder holding one sub-folder per class.
        classes: the classes to load, in label order; other folders are
            ignored. Default: every sub-folder, sorted by name.
        manifest: ``"auto"`` uses ``manifest.csv`` in ``root`` or its parent
            (for its ``scene`` column), a path uses that file, None uses no
            manifest (groups from the file names).
        num_threads: decoding threads.
        progress: show a tqdm bar (None: only for thousands of files on a
            terminal).

    Returns:
        :class:`LabelledCells` (intensities are the raw, un-normalised cell
        means).

    Raises:
        CellFolderError: ``root`` is not a folder, has no class folders, a
            named class has no folder or no images, or cells differ in size
            (naming the odd file).
        ImageReadError: a cell file cannot be decoded (naming it).
    """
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

    files: list[Path] = []
    labels: list[int] = []
    for k, name in enumerate(classes):
        folder = root / name
        if not folder.is_dir():
            present = sorted(p.name for p in root.iterdir() if p.is_dir())
            raise CellFolderError(f"{folder}: no folder for class {name!r}; folders present: {', '.join(present)}")
        found = _list_class(folder)
        if not found:
            raise CellFolderError(
                f"{folder}: class {name!r} has no images (looked for {', '.join(CELL_SUFFIXES)})"
            )
        files.extend(found)
        labels.extend([k] * len(found))

    if progress is None:
        progress = len(files) >= 2000
    bar = tqdm(total=len(files), desc=f"cells {root.name}", unit="cell", disable=None if progress else True)

    def _read(p: Path) -> np.ndarray:
        img = read_image(p)
        bar.update(1)
        return img

    try:
        if num_threads > 1 and len(files) > 64:
            with ThreadPoolExecutor(max_workers=num_threads) as pool:
                arrays = list(pool.map(_read, files))
        else:
            arrays = [_read(p) for p in files]
    finally:
        bar.close()

    shape = arrays[0].shape
    for p, a in zip(files, arrays):
        if a.shape != shape:
            raise CellFolderError(
                f"{p}: cell is {a.shape[0]}x{a.shape[1]} but {files[0].name} is {shape[0]}x{shape[1]}; "
                f"all cells of a folder must share one size"
            )
    cells = torch.from_numpy(np.stack(arrays)[:, None])

    mpath = find_manifest(root, manifest)
    scenes = _read_manifest(mpath) if mpath is not None else {}
    groups = [scenes.get(os.path.normpath(os.path.abspath(p))) or group_from_filename(p.name) for p in files]
    sol_map = _read_manifest(mpath, "sol") if mpath is not None else {}
    sols = []
    for p in files:
        v = sol_map.get(os.path.normpath(os.path.abspath(p)))
        sols.append(int(float(v)) if v not in (None, "") else sol_from_filename(p.name))

    return LabelledCells(
        cells=cells,
        labels=torch.tensor(labels, dtype=torch.int64),
        classes=classes,
        files=[p.relative_to(root).as_posix() for p in files],
        groups=groups,
        intensities=cells.mean(dim=(1, 2, 3)),
        sols=None if all(v is None for v in sols) else sols,
    )


def reference_mean_of(cells) -> float:
    """The mean intensity over (training) cells: the reference every image or
    group is normalised to. Accepts :class:`LabelledCells` or a tensor."""
    t = cells.cells if isinstance(cells, LabelledCells) else torch.as_tensor(cells)
    if t.numel() == 0:
        raise ValueError("reference_mean_of: no cells")
    return float(t.double().mean())


def normalize_cells_by_group(cells, reference_mean: float, groups: Sequence[str] | None = None):
    """Scale each group (source image) so the mean of its cells equals
    ``reference_mean``. One factor per group, never per cell, so brightness
    differences between cells of one image survive.

    Args:
        cells: :class:`LabelledCells`, or a ``(B, 1, h, w)`` tensor with
            ``groups``.
        reference_mean: target mean.
        groups: ``B`` group names (only with a tensor).

    Returns:
        A new :class:`LabelledCells` (with updated intensities) or a new
        tensor. A group whose mean is zero is left unchanged.
    """
    if isinstance(cells, LabelledCells):
        tensor, groups = cells.cells, cells.groups
    else:
        tensor = torch.as_tensor(cells)
        if groups is None:
            raise ValueError("normalize_cells_by_group: a tensor needs its groups")
    if len(groups) != tensor.shape[0]:
        raise ValueError(f"normalize_cells_by_group: {tensor.shape[0]} cells but {len(groups)} groups")
    names, inverse = np.unique(np.asarray(list(groups), dtype=object).astype(str), return_inverse=True)
    inv = torch.from_numpy(inverse.astype(np.int64))
    per_cell = tensor.double().mean(dim=tuple(range(1, tensor.ndim)))
    sums = torch.zeros(len(names), dtype=torch.float64).index_add_(0, inv, per_cell)
    counts = torch.bincount(inv, minlength=len(names)).double()
    means = sums / counts
    factor = torch.where(means > 0, reference_mean / means.clamp_min(1e-300), torch.ones_like(means))
    scaled = (tensor.double() * factor[inv].view(-1, *([1] * (tensor.ndim - 1)))).to(torch.float32)
    if isinstance(cells, LabelledCells):
        return replace(cells, cells=scaled, intensities=scaled.mean(dim=(1, 2, 3)))
    return scaled
