"""Streaming over unlabelled image archives (a directory tree, globs, files).

:class:`ArchiveLoader` decodes and preprocesses images (in worker processes
when ``num_workers > 0``) and yields :class:`ArchiveBatch` es of up to
``batch_cells`` cells gathered across images, so the descriptor and the
classifier see full batches whatever the image size. Only a few images are
in memory at a time (the workers' prefetch plus one partial batch), so the
archive size does not bound anything. A file that cannot be read or tiled is
skipped with a warning naming it, recorded in :attr:`ArchiveLoader.skipped`,
and the iteration goes on.

Example:
    >>> from asas_torch.config import PreprocessConfig
    >>> from asas_torch.data.archive import ArchiveLoader
    >>> loader = ArchiveLoader(["archive/"], PreprocessConfig(), batch_cells=1024)  # doctest: +SKIP
    >>> for batch in loader:  # doctest: +SKIP
    ...     batch.cells.shape, [info.path for info in batch.completed]
"""

from __future__ import annotations

import glob
import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import torch

from asas_torch.config import PreprocessConfig
from asas_torch.data.preprocess import far_field_rows, preprocess_image
from asas_torch.data.readers import IMAGE_SUFFIXES, ImageReadError, read_image

__all__ = ["find_images", "ArchiveImage", "ArchiveBatch", "ArchiveLoader", "ArchiveError"]

log = logging.getLogger(__name__)

_GLOB_CHARS = set("*?[")
#: Suffixes that are data files whose PDS label may sit beside them.
_PDS_DATA = (".img",)
_PDS_LABELS = (".lbl", ".xml")


def _prefetched(dataset, ahead: int) -> Iterator[dict]:
    """``dataset[0], dataset[1], ...`` in order, read by one background
    thread that stays at most ``ahead`` images in front (memory stays
    bounded). Measured on 500x500 PNGs, two cores: decoding overlapped with
    describing and classifying lifted ``asas classify --workers 0`` from 42%
    to about 50% of the bare decode rate (worker processes do better)."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    n = len(dataset)
    ahead = max(1, int(ahead))
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="asas-read") as pool:
        queue: deque = deque(pool.submit(dataset.__getitem__, i) for i in range(min(ahead, n)))
        nxt = len(queue)
        while queue:
            item = queue.popleft().result()
            if nxt < n:
                queue.append(pool.submit(dataset.__getitem__, nxt))
                nxt += 1
            yield item


class ArchiveError(ValueError):
    """An archive input (folder, glob, file) names nothing usable."""


def _is_image(p: Path) -> bool:
    return p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")


def _drop_label_twins(paths: list[Path]) -> list[Path]:
    """In a folder, a PDS3 ``X.IMG`` and its detached ``X.LBL`` (or PDS4
    ``X.xml``) are one product: keep the data file only."""
    data_stems = {(p.parent, p.stem.lower()) for p in paths if p.suffix.lower() in _PDS_DATA}
    return [
        p for p in paths if not (p.suffix.lower() in _PDS_LABELS and (p.parent, p.stem.lower()) in data_stems)
    ]


def find_images(inputs: str | Path | Sequence[str | Path]) -> list[Path]:
    """Expand archive inputs into a sorted list of image files, no duplicates.

    Args:
        inputs: folders (searched recursively for
            :data:`~asas_torch.data.readers.IMAGE_SUFFIXES`), glob patterns
            (``**`` allowed) and files (taken as given, whatever the suffix).

    Returns:
        Sorted, de-duplicated paths. Inside folders and glob results a PDS
        label beside its ``.IMG`` is dropped (one product, one entry).

    Raises:
        ArchiveError: a file or folder does not exist, a folder holds no
            images, or a glob matches nothing (each naming the input).
    """
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    found: list[Path] = []
    for item in inputs:
        text = str(item)
        p = Path(text)
        if p.is_dir():
            hits = sorted(q for q in p.rglob("*") if _is_image(q))
            if not hits:
                raise ArchiveError(f"{p}: folder holds no images (looked for {', '.join(IMAGE_SUFFIXES)})")
            found.extend(_drop_label_twins(hits))
        elif p.is_file():
            found.append(p)
        elif _GLOB_CHARS & set(text):
            matched = [Path(m) for m in glob.glob(text, recursive=True)]
            hits = sorted(q for q in matched if _is_image(q))
            if not hits:
                raise ArchiveError(f"{text}: pattern matches no image files")
            found.extend(_drop_label_twins(hits))
        else:
            raise ArchiveError(f"{text}: no such file or folder")
    unique = {}
    for q in found:
        unique.setdefault(q.resolve(), q)
    return sorted(unique.values(), key=lambda q: str(q))


@dataclass
class ArchiveImage:
    """An image whose cells are all delivered (in this batch or earlier)."""

    image_id: int
    path: Path
    grid_shape: tuple[int, int]
    #: ``(H, W)`` of the image as read (before the far-field crop).
    shape: tuple[int, int]
    row_offset: int
    n_cells: int
    #: mean intensity of the cropped image before normalisation.
    raw_mean: float


@dataclass
class ArchiveBatch:
    """Up to ``batch_cells`` cells from one or more images.

    Attributes:
        cells: ``(B, 1, s, s)`` float32.
        origins: ``(B, 2)`` int64 ``(row, col)`` in the original images.
        image_ids: ``(B,)`` int64 indices into :attr:`ArchiveLoader.paths`.
        completed: the images whose last cell is in this batch.
    """

    cells: torch.Tensor
    origins: torch.Tensor
    image_ids: torch.Tensor
    completed: list[ArchiveImage] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.cells.shape[0])

    @property
    def images(self) -> list[ArchiveImage]:
        """Alias of :attr:`completed`."""
        return self.completed


class _ImageDataset(torch.utils.data.Dataset):
    """One item per image: its preprocessed cells, or the reason it failed."""

    def __init__(self, paths: list[Path], config: PreprocessConfig, reference_mean: float | None):
        self.paths = paths
        self.config = config
        self.reference_mean = reference_mean

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> dict:
        path = self.paths[i]
        try:
            image = read_image(path)
            offset = far_field_rows(image.shape[0], self.config.far_field_fraction)
            cropped_mean = float(image[offset:].mean(dtype='float64'))
            cells = preprocess_image(image, self.config, self.reference_mean, name=str(path))
        except ImageReadError as exc:
            return {"index": i, "error": exc.reason}
        except ValueError as exc:  # our own checks (e.g. cell size larger than the image)
            return {"index": i, "error": str(exc).removeprefix(f"{path}: ")}
        except Exception as exc:  # a batch job skips whatever breaks one file
            return {"index": i, "error": f"{type(exc).__name__}: {exc}"}
        return {
            "index": i,
            "cells": cells.cells,
            "origins": cells.origins,
            "grid_shape": cells.grid_shape[0],
            "shape": tuple(int(s) for s in image.shape),
            "row_offset": cells.row_offsets[0],
            "raw_mean": cropped_mean,
        }


def _keep(item):
    # batch_size=None hands items one by one; keep them as they are.
    return item


class ArchiveLoader:
    """Iterate over the cells of an image archive in batches.

    Args:
        inputs_or_paths: folders, globs and files (see :func:`find_images`).
        config: :class:`~asas_torch.config.PreprocessConfig`.
        reference_mean: the library's mean intensity, for
            ``intensity_normalization == "image"`` (None: no normalisation).
        batch_cells: most cells per batch (the last batch may be smaller).
        num_workers: decoding processes (0: in this process, where one
            thread decodes the next images while the caller works: image
            decoding and numpy release the GIL).
        prefetch_factor: images each worker decodes ahead.

    Attributes:
        paths: the images, in order; ``image_ids`` index this list.
        skipped: ``(path, reason)`` of every file skipped so far.

    Raises:
        ArchiveError: an input names nothing (see :func:`find_images`).
    """

    def __init__(
        self,
        inputs_or_paths,
        config: PreprocessConfig | None = None,
        reference_mean: float | None = None,
        batch_cells: int = 2048,
        num_workers: int = 0,
        prefetch_factor: int = 2,
    ):
        if batch_cells <= 0:
            raise ValueError(f"batch_cells must be positive, got {batch_cells}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.paths: list[Path] = find_images(inputs_or_paths)
        self.config = config or PreprocessConfig()
        self.reference_mean = reference_mean
        self.batch_cells = int(batch_cells)
        self.num_workers = int(num_workers)
        self.prefetch_factor = int(prefetch_factor)
        self.skipped: list[tuple[Path, str]] = []

    def __len__(self) -> int:
        """Number of images (not batches)."""
        return len(self.paths)

    def _items(self) -> Iterator[dict]:
        dataset = _ImageDataset(self.paths, self.config, self.reference_mean)
        if self.num_workers == 0:
            yield from _prefetched(dataset, self.prefetch_factor)
            return
        loader = torch.utils.data.DataLoader(
            dataset,
            batch_size=None,
            shuffle=False,
            num_workers=min(self.num_workers, max(1, len(dataset))),
            collate_fn=_keep,
            prefetch_factor=self.prefetch_factor,
        )
        yield from loader

    def _skip(self, path: Path, reason: str) -> None:
        self.skipped.append((path, reason))
        message = f"skipping {path}: {reason}"
        log.warning(message)
        warnings.warn(message, stacklevel=3)

    def __iter__(self) -> Iterator[ArchiveBatch]:
        self.skipped = []
        # Pending pieces: (cells, origins, image_id), and per image the info
        # plus how many of its cells are still not emitted.
        pieces: list[tuple[torch.Tensor, torch.Tensor, int]] = []
        n_pending = 0
        infos: dict[int, ArchiveImage] = {}
        remaining: dict[int, int] = {}

        def emit(n: int) -> ArchiveBatch:
            nonlocal pieces, n_pending
            take_c, take_o, take_i = [], [], []
            got = 0
            completed = []
            while got < n:
                c, o, iid = pieces[0]
                k = min(n - got, c.shape[0])
                take_c.append(c[:k])
                take_o.append(o[:k])
                take_i.append(torch.full((k,), iid, dtype=torch.int64))
                got += k
                remaining[iid] -= k
                if k == c.shape[0]:
                    pieces.pop(0)
                else:
                    pieces[0] = (c[k:], o[k:], iid)
                if remaining[iid] == 0:
                    completed.append(infos.pop(iid))
                    del remaining[iid]
            n_pending -= n
            return ArchiveBatch(torch.cat(take_c), torch.cat(take_o), torch.cat(take_i), completed)

        for item in self._items():
            i = int(item["index"])
            if "error" in item:
                self._skip(self.paths[i], item["error"])
                continue
            cells = torch.as_tensor(item["cells"])
            infos[i] = ArchiveImage(
                image_id=i,
                path=self.paths[i],
                grid_shape=tuple(item["grid_shape"]),
                shape=tuple(item["shape"]),
                row_offset=int(item["row_offset"]),
                n_cells=int(cells.shape[0]),
                raw_mean=float(item["raw_mean"]),
            )
            remaining[i] = int(cells.shape[0])
            pieces.append((cells, torch.as_tensor(item["origins"]), i))
            n_pending += int(cells.shape[0])
            while n_pending >= self.batch_cells:
                yield emit(self.batch_cells)
        if n_pending > 0:
            yield emit(n_pending)

    def iter_images(self) -> Iterator[tuple[ArchiveImage, torch.Tensor, torch.Tensor]]:
        """Per-image iteration: ``(info, cells (n,1,s,s), origins (n,2))``,
        for callers that want whole images (e.g. one risk map each)."""
        buf: dict[int, list[tuple[torch.Tensor, torch.Tensor]]] = {}
        for batch in self:
            for iid in batch.image_ids.unique().tolist():
                sel = batch.image_ids == iid
                buf.setdefault(iid, []).append((batch.cells[sel], batch.origins[sel]))
            for info in batch.completed:
                parts = buf.pop(info.image_id)
                yield info, torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
