"""Labelled-cell folders (``<root>/<class>/*.png``, the ImageFolder layout of
``../shared/data/mars/cells``) read into tensors, labels and source groups
(:class:`LabelledCells`), and the per-group intensity normalisation.

Listing a folder (classes, files, the manifest's groups and sols) is
:class:`~asas_torch.data.dataset.CellFolder`'s; this module reads a whole
:class:`CellFolder` at once (:meth:`LabelledCells.from_folder`,
:func:`load_cell_folder`). Intensity normalisation of pre-cut cells is done
per group, the source image (SPEC.md: never per cell, which would erase the
brightness that intensity thresholding uses).

Example:
    >>> from asas_torch.data.cells import load_cell_folder, normalize_cells_by_group, reference_mean_of
    >>> lib = load_cell_folder("cells", classes=["sand", "bedrock", "gravel"])  # doctest: +SKIP
    >>> lib = normalize_cells_by_group(lib, reference_mean_of(lib))  # doctest: +SKIP
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from asas_torch.data.dataset import (
    CELL_SUFFIXES,
    CellFolder,
    CellFolderError,
    find_manifest,
    group_from_filename,
    sol_from_filename,
)

__all__ = [
    "LabelledCells",
    "load_cell_folder",
    "normalize_cells_by_group",
    "reference_mean_of",
    "group_from_filename",
    "sol_from_filename",
    "CellFolderError",
    "find_manifest",
    "CellFolder",
    "CELL_SUFFIXES",
]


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

    @classmethod
    def from_folder(cls, folder: CellFolder, num_threads: int = 4, progress: bool | None = None) -> "LabelledCells":
        """Every cell of ``folder`` read at once (the stacked items of the
        :class:`~asas_torch.data.dataset.CellFolder`, without its transforms).

        Args:
            folder: the :class:`CellFolder` (or a ``subset`` of one).
            num_threads: decoding threads.
            progress: show a tqdm bar (None: only for thousands of files on a
                terminal).

        Raises:
            CellFolderError: cells differ in size (naming the odd file).
            ImageReadError: a cell file cannot be decoded (naming it).
        """
        files = [p for p, _ in folder.samples]
        if progress is None:
            progress = len(files) >= 2000
        bar = tqdm(total=len(files), desc=f"cells {folder.root.name}", unit="cell", disable=None if progress else True)

        def _read(i: int) -> np.ndarray:
            img = folder.image(i)
            bar.update(1)
            return img

        try:
            if num_threads > 1 and len(files) > 64:
                with ThreadPoolExecutor(max_workers=num_threads) as pool:
                    arrays = list(pool.map(_read, range(len(files))))
            else:
                arrays = [_read(i) for i in range(len(files))]
        finally:
            bar.close()
        if not arrays:
            raise CellFolderError(f"{folder.root}: no cells to read")
        shape = arrays[0].shape
        for p, a in zip(files, arrays):
            if a.shape != shape:
                raise CellFolderError(
                    f"{p}: cell is {a.shape[0]}x{a.shape[1]} but {files[0].name} is {shape[0]}x{shape[1]}; "
                    f"all cells of a folder must share one size"
                )
        cells = torch.from_numpy(np.stack(arrays)[:, None])
        return cls(
            cells=cells,
            labels=torch.tensor(folder.targets, dtype=torch.int64),
            classes=list(folder.classes),
            files=list(folder.files),
            groups=list(folder.groups),
            intensities=cells.mean(dim=(1, 2, 3)),
            sols=None if folder.sols is None else list(folder.sols),
        )


def load_cell_folder(
    root: str | Path,
    classes: Sequence[str] | None = None,
    manifest: str | Path | None = "auto",
    num_threads: int = 4,
    progress: bool | None = None,
) -> LabelledCells:
    """Load a labelled-cell folder ``<root>/<class>/*.png``: a
    :class:`~asas_torch.data.dataset.CellFolder` read at once
    (:meth:`LabelledCells.from_folder`).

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
    return LabelledCells.from_folder(CellFolder(root, classes, manifest), num_threads, progress)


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
