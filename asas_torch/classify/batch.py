"""Batch classification of image archives (``asas classify``): streamed,
resumable, never stopped by a bad file.

Images stream through :class:`~asas_torch.data.archive.ArchiveLoader` in
batches of cells (memory bounded by the batch, not the archive), or, with
``num_workers > 0``, through worker processes that read, preprocess and
describe groups of images while this process classifies and writes. For each
image, as soon as its last cell is classified:

- its rows are appended to ``OUT/cells.csv`` (``image, row, col, label,
  confidence``; ``row, col`` = the cell's top-left pixel in the original
  image) and flushed;
- its overlay is written to ``OUT/overlays/<name>.png``: the analysed region
  (below the discarded far field, full cells only) rebuilt from the
  normalised cells and tinted by class;
- its path is appended to ``OUT/done.txt`` (the resume journal, written last).

A re-run skips every image listed in ``done.txt``; rows of an image that was
interrupted between its rows and its journal line are dropped first, so no
image is ever counted twice. Unreadable files are listed in
``OUT/skipped.csv`` (path, reason) and the run goes on. ``OUT/summary.json``
holds the totals (images, cells, seconds, cells/s, share of each class).
"""

from __future__ import annotations

import csv
import json
from collections import deque
from concurrent.futures import ThreadPoolExecutor
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .classifier import TerrainClassifier, descriptor_for
from .library import TerrainLibrary

__all__ = ["classify_archive", "ArchiveSummary", "overlay_name", "default_workers", "run_settings"]

CSV_HEADER = ["image", "row", "col", "label", "confidence"]


@dataclass
class ArchiveSummary:
    images: int = 0
    cells: int = 0
    seconds: float = 0.0
    already_done: int = 0
    skipped: list = field(default_factory=list)
    class_counts: dict = field(default_factory=dict)
    #: Wall time by stage: loading (decode + preprocess), describing,
    #: classifying, writing rows and overlays.
    stage_s: dict = field(default_factory=lambda: {"load": 0.0, "describe": 0.0, "classify": 0.0, "write": 0.0})

    @property
    def cells_per_s(self) -> float:
        return self.cells / self.seconds if self.seconds > 0 else 0.0

    def as_dict(self) -> dict:
        total = sum(self.class_counts.values())
        return {
            "images": self.images,
            "cells": self.cells,
            "seconds": round(self.seconds, 3),
            "cells_per_s": round(self.cells_per_s, 1),
            "images_per_s": round(self.images / self.seconds, 2) if self.seconds > 0 else 0.0,
            "already_done": self.already_done,
            "skipped": [{"path": str(p), "reason": r} for p, r in self.skipped],
            "class_share": {k: (v / total if total else 0.0) for k, v in self.class_counts.items()},
            "class_counts": dict(self.class_counts),
            "stage_s": {k: round(v, 3) for k, v in self.stage_s.items()},
        }


def default_workers() -> int:
    """Worker processes ``asas classify`` uses unless told: one per core, up
    to 4, and none on a single core. Measured on two cores (2,000-image
    synthetic archive, ``scripts/bench_classify.py``): two workers classify
    about 1.6x as many images per second as the in-process path, whose
    decoding shares one interpreter (and its lock) with everything else."""
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 0 if cores < 2 else min(cores, 4)


def run_settings(workers: int | None, threads: int = 0) -> tuple[int, int]:
    """``(workers, torch threads)`` for a run: ``None`` workers means
    :func:`default_workers`; ``0`` threads means one when there are workers
    (this process then only classifies and writes, and more torch threads
    would spin on the cores the workers need), else torch's choice (0)."""
    workers = default_workers() if workers is None else int(workers)
    return workers, (threads or (1 if workers > 0 else 0))


def overlay_name(path: Path) -> str:
    """A flat, safe file name for an image's overlay."""
    parts = [p for p in Path(path).with_suffix("").parts[-3:] if p not in ("/", "\\")]
    return re.sub(r"[^A-Za-z0-9._-]+", "_", "__".join(parts)) + ".png"


def _read_done(path: Path) -> set[str]:
    if not path.is_file():
        return set()
    return {line.rstrip("\n") for line in path.read_text().splitlines() if line.strip()}


def _drop_orphan_rows(csv_path: Path, done: set[str]) -> int:
    """Remove rows of images not in the journal (an interrupted image)."""
    if not csv_path.is_file():
        return 0
    with open(csv_path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return 0
    body = rows[1:] if rows[0] == CSV_HEADER else rows
    keep = [r for r in body if r and r[0] in done]
    dropped = len(body) - len(keep)
    if dropped:
        tmp = csv_path.with_name(csv_path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(CSV_HEADER)
            w.writerows(keep)
        tmp.replace(csv_path)
    return dropped


def _overlay_rgb(small: np.ndarray, origins: np.ndarray, labels: np.ndarray, row_offset: int, cell_size: int,
                 grid: tuple[int, int], table: np.ndarray, n_classes: int) -> np.ndarray:
    """The analysed region rebuilt from (downscaled) cells and tinted: one
    lookup per pixel in ``table`` (:func:`~asas_torch.viz.overlay.tint_table`,
    flattened to ``((C + 2) * 256, 3)``). ``small`` is ``(n, s', s')`` uint8
    grey cells; the result equals :func:`~asas_torch.viz.overlay.overlay_cells`
    on the rebuilt grey image."""
    sp = small.shape[1]
    rows, cols = max(grid[0], 1), max(grid[1], 1)
    r = (origins[:, 0] - row_offset) // cell_size
    c = origins[:, 1] // cell_size
    lab = np.where((labels < 0) | (labels >= n_classes), n_classes, labels)
    key = np.full((rows, cols, sp, sp), (n_classes + 1) * 256, dtype=np.intp)  # "no cell", grey 0
    key[r, c] = lab[:, None, None] * 256 + small
    key = key.transpose(0, 2, 1, 3).reshape(rows * sp, cols * sp)
    return np.take(table, key, axis=0)


def _small_cells(cells: torch.Tensor, factor: int) -> np.ndarray:
    """``(n, s/factor, s/factor)`` uint8 copies of cells for the overlays:
    ``factor x factor`` means (a remainder row or column dropped), clipped to
    [0, 1], scaled to 0-255. Summed from strided views: four times faster
    than ``avg_pool2d`` on CPU for 50-px cells."""
    x = cells.detach()[:, 0].numpy()
    if factor > 1 and min(x.shape[1:]) >= factor:
        m, n = x.shape[1] // factor * factor, x.shape[2] // factor * factor
        acc = x[:, 0:m:factor, 0:n:factor].copy()
        for i in range(factor):
            for j in range(factor):
                if i or j:
                    acc += x[:, i:m:factor, j:n:factor]
        x, scale = acc, 255.0 / (factor * factor)
    else:
        x, scale = x.copy(), 255.0
    x *= scale
    np.clip(x, 0, 255, out=x)
    return np.rint(x, out=x).astype(np.uint8)


class _DescribedImages(torch.utils.data.Dataset):
    """Worker-side work for a group of images: read, preprocess, describe,
    pool the overlay copies; or the reason a file failed. Runs in DataLoader worker
    processes (one torch thread each), so decoding and description scale
    with the cores while the main process classifies and writes."""

    def __init__(self, paths, config, reference_mean, descriptor, pool):
        self.paths, self.config, self.reference_mean = paths, config, reference_mean
        self.descriptor, self.pool = descriptor, pool

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, indices) -> list[dict]:
        """Several images per call (a list of indices), described in one
        batch: per-call descriptor overhead is paid once per group."""
        from asas_torch.data.preprocess import preprocess_image
        from asas_torch.data.readers import ImageReadError, read_image

        items, parts = [], []
        t0 = time.perf_counter()
        for i in indices:
            path = self.paths[i]
            try:
                image = read_image(path)
                cells = preprocess_image(image, self.config, self.reference_mean, name=str(path))
            except ImageReadError as exc:
                items.append({"index": i, "error": exc.reason})
                continue
            except Exception as exc:  # a batch job skips whatever breaks one file
                items.append({"index": i, "error": f"{type(exc).__name__}: {exc}"})
                continue
            items.append({"index": i, "n": len(cells), "origins": cells.origins.numpy(), "row_offset": cells.row_offsets[0],
                          "grid": cells.grid_shape[0]})
            parts.append(cells.cells)
        t1 = time.perf_counter()
        good = [it for it in items if "error" not in it]
        if parts:
            allc = torch.cat(parts)
            with torch.no_grad():
                d = self.descriptor(allc) if len(allc) else torch.zeros(0, 32)
            inten = allc.mean(dim=(1, 2, 3))
            small = self.pool(allc)
            pos = 0
            # numpy, not tensors: a tensor crosses to the main process through
            # a shared-memory segment of its own, which for these few-kB
            # arrays costs more than pickling the bytes.
            d, inten = d.numpy(), inten.numpy()
            for it in good:
                n = it["n"]
                it.update(descriptors=d[pos : pos + n], intensities=inten[pos : pos + n],
                          small=None if small is None else small[pos : pos + n])
                pos += n
        t2 = time.perf_counter()
        if good:
            good[0]["load_s"], good[0]["describe_s"] = t1 - t0, t2 - t1
        return items


def _keep(item):
    return item


def _run_workers(todo, pcfg, library, desc, pool_small, classify, write_image, summary, batch_cells, num_workers, bar):
    """The multi-process path: images described in workers, classified in
    batches of about ``batch_cells`` cells here, written in order."""
    import warnings

    ds = _DescribedImages(todo, pcfg, library.reference_mean, desc, pool_small)
    # Groups of images per worker call: HOG on 60 cells at a time costs about
    # twice its per-cell cost on a few hundred.
    per_item = 8
    groups = [list(range(i, min(i + per_item, len(todo)))) for i in range(0, len(todo), per_item)]
    loader = torch.utils.data.DataLoader(ds, batch_size=None, sampler=groups, shuffle=False,
                                         num_workers=min(num_workers, len(groups)), collate_fn=_keep,
                                         prefetch_factor=2)
    st = summary.stage_s
    acc: list[dict] = []
    n_acc = 0

    def flush():
        nonlocal acc, n_acc
        if not acc:
            return
        d = torch.from_numpy(np.concatenate([a["descriptors"] for a in acc]))
        inten = torch.from_numpy(np.concatenate([a["intensities"] for a in acc]))
        lab, conf = classify(d, inten)
        t = time.perf_counter()
        pos = 0
        for a in acc:
            n = a["descriptors"].shape[0]
            write_image(str(todo[a["index"]]), a["origins"], lab[pos : pos + n], conf[pos : pos + n],
                        a["small"], a["row_offset"], a["grid"])
            pos += n
        st["write"] += time.perf_counter() - t
        acc, n_acc = [], 0

    for group in loader:
        for item in group:
            if "error" in item:
                path = todo[item["index"]]
                summary.skipped.append((path, item["error"]))
                warnings.warn(f"skipping {path}: {item['error']}", stacklevel=3)
                bar.update(1)
                continue
            # Worker time, summed over workers (it overlaps with this process).
            st["load"] += item.get("load_s", 0.0)
            st["describe"] += item.get("describe_s", 0.0)
            acc.append(item)
            n_acc += int(item["descriptors"].shape[0])
        if n_acc >= batch_cells:
            flush()
    flush()


def _finish_image(job, overlay_path: Path, key: str, done_file) -> None:
    """Writer thread: the overlay (if any), then the journal line."""
    from asas_torch.viz.overlay import save_overlay_png

    if job is not None:
        save_overlay_png(overlay_path, _overlay_rgb(*job))
    done_file.write(key + "\n")
    done_file.flush()


def _csv_rows(key, origins, labels, confs, names) -> str:
    """Rows for a path that needs CSV quoting (commas, quotes)."""
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerows([key, r, c, names[l], f"{v:.4f}"] for (r, c), l, v in zip(origins.tolist(), labels.tolist(), confs.tolist()))
    return buf.getvalue()


def classify_archive(
    inputs: Any,
    library: TerrainLibrary,
    out_dir: str | Path,
    classifier_config=None,
    preprocess_config=None,
    batch_cells: int = 2048,
    num_workers: int = 0,
    overlays: bool = True,
    overlay_scale: float = 0.5,
    resume: bool = True,
    unknown_below: float = 0.0,
    method: str = "knn",
    progress: bool | None = None,
) -> ArchiveSummary:
    """Classify every image of an archive; see the module docstring.

    Args:
        inputs: folders, globs, files or a list of them (``find_images``).
        library: the :class:`TerrainLibrary` (its descriptor config, texton
            dictionary and reference mean are used).
        out_dir: output folder.
        classifier_config: :class:`~asas_torch.config.ClassifierConfig`.
        preprocess_config: :class:`~asas_torch.config.PreprocessConfig`; its
            cell size and normalisation are taken from the library when the
            library records them.
        batch_cells: cells per batch (bounds memory).
        num_workers: worker processes that read, preprocess and describe
            images (0: everything in this process, through ArchiveLoader).
        overlays: write overlay PNGs.
        overlay_scale: overlay size relative to the image (0.5: each 50-px
            cell drawn as 25 px; 1: full resolution).
        resume: skip images listed in ``done.txt`` (False starts afresh).
        unknown_below: cells with confidence under this are "unknown".
        method: ``knn`` or ``svm``.

    Returns:
        :class:`ArchiveSummary` (also written to ``summary.json``).
    """
    from tqdm import tqdm

    from asas_torch.config import ClassifierConfig, PreprocessConfig, from_dict
    from asas_torch.data.archive import ArchiveLoader, find_images
    from asas_torch.viz.overlay import palette, tint_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ccfg = classifier_config or ClassifierConfig()
    pcfg = preprocess_config or PreprocessConfig()
    if library.preprocess_config:
        lib_p = from_dict(PreprocessConfig, library.preprocess_config, "library preprocess_config")
        # Cells must be cut and normalised the way the library's were.
        pcfg = PreprocessConfig(far_field_fraction=pcfg.far_field_fraction, cell_size=lib_p.cell_size,
                                intensity_normalization=lib_p.intensity_normalization)
    csv_path, done_path = out / "cells.csv", out / "done.txt"
    if not resume:
        for p in (csv_path, done_path):
            if p.exists():
                p.unlink()
    done = _read_done(done_path)
    _drop_orphan_rows(csv_path, done)
    paths = find_images(inputs)
    todo = [p for p in paths if str(p) not in done]
    summary = ArchiveSummary(already_done=len(paths) - len(todo), class_counts={c: 0 for c in library.classes})
    if unknown_below > 0:
        summary.class_counts["unknown"] = 0
    names = list(library.classes) + ["unknown"]

    desc = descriptor_for(library)
    clf = TerrainClassifier.from_config(library, ccfg, method=method).refresh()
    t0 = time.perf_counter()
    new_csv = not csv_path.is_file() or csv_path.stat().st_size == 0
    csv_file = open(csv_path, "a", newline="")
    done_file = open(done_path, "a")
    if new_csv:
        csv_file.write(",".join(CSV_HEADER) + "\n")
    cell_size = pcfg.cell_size
    pending: dict[int, list] = {}
    futures: deque = deque()
    writer_pool = ThreadPoolExecutor(max_workers=1)
    table = tint_table(palette(library.classes)).reshape(-1, 3)
    n_cls = len(library.classes)
    factor = max(1, int(round(1.0 / overlay_scale))) if overlays else 1
    bar = tqdm(total=len(todo), desc="classify", unit="img", disable=None if progress is None else not progress)
    st = summary.stage_s

    def pool_small(cells: torch.Tensor):
        return _small_cells(cells, factor) if overlays and len(cells) else None

    def write_image(key: str, origins, labels, confs, small, row_offset: int, grid) -> None:
        csv_file.write("".join(
            f"{key},{r},{c},{names[l]},{v:.4f}\n" for (r, c), l, v in zip(origins.tolist(), labels.tolist(), confs.tolist())
        ) if "," not in key and '"' not in key else _csv_rows(key, origins, labels, confs, names))
        csv_file.flush()
        job = None
        if overlays and small is not None and len(labels):
            job = (small, origins, labels, row_offset, cell_size, grid, table, n_cls)
        # One writer thread blends and saves the overlay (PNG encoding
        # releases the GIL), then journals the image (in order), while this
        # thread goes on. At most 32 images wait, so memory stays bounded.
        futures.append(writer_pool.submit(_finish_image, job, out / "overlays" / overlay_name(Path(key)), key, done_file))
        while len(futures) > 32:
            futures.popleft().result()
        counts = np.bincount(labels, minlength=len(names))
        for i, n in enumerate(names):
            if n in summary.class_counts:
                summary.class_counts[n] += int(counts[i])
        summary.images += 1
        summary.cells += int(labels.shape[0])
        bar.update(1)

    def classify(d: torch.Tensor, intensities: torch.Tensor):
        t2 = time.perf_counter()
        with torch.no_grad():
            pred, conf = clf.predict(d, intensities)
        if unknown_below > 0:
            pred = torch.where(conf < unknown_below, torch.full_like(pred, n_cls), pred)
        st["classify"] += time.perf_counter() - t2
        return pred.numpy(), conf.numpy()

    try:
        if todo and num_workers > 0:
            _run_workers(todo, pcfg, library, desc, pool_small, classify, write_image, summary, batch_cells,
                         num_workers, bar)
        elif todo:
            loader = ArchiveLoader(todo, pcfg, library.reference_mean, batch_cells=batch_cells, num_workers=0)
            t_load = time.perf_counter()
            for batch in loader:
                t1 = time.perf_counter()
                st["load"] += t1 - t_load
                with torch.no_grad():
                    d = desc(batch.cells) if len(batch) else torch.zeros(0, library.dim)
                st["describe"] += time.perf_counter() - t1
                lab_b, conf_b = classify(d, batch.cells.mean(dim=(1, 2, 3)))
                t3 = time.perf_counter()
                small = pool_small(batch.cells)
                # Cells of one image are contiguous in a batch: slice, don't mask.
                ids = batch.image_ids.numpy()
                org = batch.origins.numpy()
                if len(ids):
                    cuts = np.flatnonzero(np.diff(ids)) + 1
                    for a, b in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [len(ids)]])):
                        pending.setdefault(int(ids[a]), []).append(
                            (None if small is None else small[a:b], org[a:b], lab_b[a:b], conf_b[a:b])
                        )
                for info in batch.completed:
                    parts = pending.pop(info.image_id, [])
                    if not parts:
                        continue
                    write_image(
                        str(info.path), np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]),
                        np.concatenate([p[3] for p in parts]),
                        np.concatenate([p[0] for p in parts]) if overlays else None, info.row_offset, info.grid_shape,
                    )
                t_load = time.perf_counter()
                st["write"] += t_load - t3
            summary.skipped = list(loader.skipped)
            bar.update(len(summary.skipped))
    finally:
        try:
            while futures:
                futures.popleft().result()
        finally:
            writer_pool.shutdown(wait=True)
            bar.close()
            csv_file.close()
            done_file.close()
    summary.seconds = time.perf_counter() - t0
    with open(out / "skipped.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "reason"])
        w.writerows([str(p), r] for p, r in summary.skipped)
    (out / "summary.json").write_text(json.dumps(summary.as_dict(), indent=2))
    return summary
