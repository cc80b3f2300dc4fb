"""``asas classify``: classify an archive of rover products, resumably, on
this machine or on a Dask cluster, never stopped by a bad file.

A run (:func:`classify_archive`):

1. takes the output folder's lock (one run per ``--out`` at a time);
2. finds the products (:func:`~asas_torch.data.discover.find_images`; the
   output folder is never an input), keyed by resolved path;
3. drops those already in a complete part (resume), and splits the rest into
   partitions (:func:`plan_partitions`);
4. runs :func:`~asas_torch.archive.engine.run_partition` on each: in this
   process (``num_workers=0``), in a pool of worker processes, or on a Dask
   cluster (``client``); every partition writes its own part file;
5. writes ``summary.json`` (the whole archive so far, plus this run),
   ``skipped.csv`` and ``config.yaml``.

A product is never counted twice: it is done exactly when its key is in a
complete part, and a part's name is fixed by its run and partition.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import shutil
import time
import uuid
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asas_torch.classify.cnn import CNNClassifier
from asas_torch.classify.library import TerrainLibrary
from asas_torch.data.discover import ArchiveError, find_images
from asas_torch.machine import default_workers

from .engine import ArchiveSettings, Partition, PartitionReport, check_classifier, run_partition
from asas_torch.atomic import atomic_write_text

from .writers import FORMATS, archive_totals, clean_temporaries, done_keys, merge_csv, part_infos, write_skipped

__all__ = ["classify_archive", "ArchiveSummary", "plan_partitions", "default_workers", "run_settings",
           "LOCK_NAME"]

#: The lock file that keeps a second run out of the same output folder.
LOCK_NAME = ".asas-classify.lock"
#: Partition sizes chosen automatically stay in this range (products).
AUTO_PARTITION = (16, 2000)


@dataclass
class ArchiveSummary:
    """Totals of the whole archive as classified so far (every complete
    part, however many runs), and of this run.

    ``images`` / ``cells`` / ``class_counts`` are the archive's; ``run_*``
    and ``seconds`` this run's; ``already_done`` the products a resume
    skipped; ``skipped`` the products this run could not use (a run retries
    every product that is not done, so this is the archive's list too)."""

    images: int = 0
    cells: int = 0
    class_counts: dict = field(default_factory=dict)
    run_images: int = 0
    run_cells: int = 0
    seconds: float = 0.0
    already_done: int = 0
    partitions: int = 0
    skipped: list = field(default_factory=list)
    stage_s: dict = field(default_factory=lambda: {"load": 0.0, "describe": 0.0, "classify": 0.0, "write": 0.0})
    engine: str = "local"
    #: Largest peak resident memory of a process that ran a partition (MB).
    worker_peak_rss_mb: float = 0.0

    @property
    def cells_per_s(self) -> float:
        """This run's cells per second."""
        return self.run_cells / self.seconds if self.seconds > 0 else 0.0

    @property
    def images_per_s(self) -> float:
        return self.run_images / self.seconds if self.seconds > 0 else 0.0

    def as_dict(self) -> dict:
        total = sum(self.class_counts.values())
        return {
            "images": self.images,
            "cells": self.cells,
            "class_counts": dict(self.class_counts),
            "class_share": {k: (v / total if total else 0.0) for k, v in self.class_counts.items()},
            "skipped": [{"path": str(p), "reason": r} for p, r in self.skipped],
            "already_done": self.already_done,
            "run": {
                "images": self.run_images,
                "cells": self.run_cells,
                "seconds": round(self.seconds, 3),
                "cells_per_s": round(self.cells_per_s, 1),
                "images_per_s": round(self.images_per_s, 2),
                "partitions": self.partitions,
                "engine": self.engine,
                "worker_peak_rss_mb": round(self.worker_peak_rss_mb, 1),
                "stage_s": {k: round(v, 3) for k, v in self.stage_s.items()},
            },
        }


def run_settings(workers: int | None, threads: int = 0) -> tuple[int, int]:
    """``(workers, torch threads)`` for a run: ``None`` workers means
    :func:`default_workers`; ``0`` threads means one when there are workers
    (each worker then runs one torch thread, so they do not spin on each
    other's cores), else torch's choice (0)."""
    workers = default_workers() if workers is None else int(workers)
    return workers, (threads or (1 if workers > 0 else 0))


def plan_partitions(items: list[tuple[str, str]], run_id: str, size: int | None, workers: int) -> list[Partition]:
    """Split products into partitions of ``size`` (None: about eight per
    worker, clamped to :data:`AUTO_PARTITION`), named ``<run_id>-<n>``."""
    if size is None:
        size = math.ceil(len(items) / (8 * max(1, workers))) if items else 1
        size = min(max(size, AUTO_PARTITION[0]), AUTO_PARTITION[1])
    if size <= 0:
        raise ValueError(f"partition size must be positive, got {size}")
    return [Partition(f"{run_id}-{i // size:06d}", items[i: i + size]) for i in range(0, len(items), size)]


# ----------------------------------------------------------------- dispatch
_POOL_SETTINGS: ArchiveSettings | None = None


def _pool_init(settings: ArchiveSettings) -> None:
    global _POOL_SETTINGS
    _POOL_SETTINGS = settings


def _pool_task(partition: Partition) -> PartitionReport:
    return run_partition(partition, _POOL_SETTINGS)


def _run_in_process(partitions, settings, on_report, on_product):
    for part in partitions:
        on_report(run_partition(part, settings, on_product))


def _run_pool(partitions, settings, workers, on_report):
    from concurrent.futures import as_completed

    # Fork: the settings (library or model included) reach each worker once, without
    # pickling, and no interpreter start-up is paid.
    ctx = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=min(workers, len(partitions)), mp_context=ctx, initializer=_pool_init,
                             initargs=(settings,)) as pool:
        futures = [pool.submit(_pool_task, p) for p in partitions]
        try:
            for fut in as_completed(futures):
                on_report(fut.result())
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _lock(out: Path):
    from filelock import FileLock, Timeout

    lock = FileLock(str(out / LOCK_NAME))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise ArchiveError(f"{out}: another asas classify run is writing here (lock {out / LOCK_NAME}); "
                           f"wait for it or choose another --out") from None
    return lock


def _reset(out: Path) -> None:
    for name in ("cells", "overlays"):
        if (out / name).is_dir():
            shutil.rmtree(out / name)
    for name in ("cells.csv", "skipped.csv", "summary.json", "done.txt"):
        (out / name).unlink(missing_ok=True)


def classify_archive(
    inputs: Any,
    library: TerrainLibrary | None = None,
    out_dir: str | Path | None = None,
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
    *,
    read_config=None,
    output_format: str = "parquet",
    partition_size: int | None = None,
    client=None,
    config=None,
    torch_threads: int = 0,
    model: CNNClassifier | None = None,
) -> ArchiveSummary:
    """Classify every product of an archive; see the module docstring.

    Args:
        inputs: folders, globs, files or a list of them (``find_images``), e.g.
            the paths an index selected.
        library: the :class:`TerrainLibrary` (its descriptor config, texton
            dictionary and reference mean are used); None with ``model``.
        out_dir: output folder (created; must not be a file); required.
        classifier_config: :class:`~asas_torch.config.ClassifierConfig`.
        preprocess_config: :class:`~asas_torch.config.PreprocessConfig`; its
            cell size and normalisation are taken from the library when the
            library records them.
        batch_cells: cells described and classified at a time (bounds a
            worker's memory).
        num_workers: worker processes on this machine (0: this process).
            Ignored with ``client``.
        overlays: write overlay PNGs; ``overlay_scale`` their size relative
            to the image (0.5: each 50-px cell drawn as 25 px).
        resume: skip products already in a complete part (False: start afresh,
            removing earlier outputs).
        unknown_below: cells with confidence under this are "unknown".
        method: ``knn`` or ``svm``.
        read_config: :class:`~asas_torch.config.ReadConfig` (PDS scaling,
            pixel cap).
        output_format: ``parquet`` (default) or ``csv`` part files; with
            ``csv`` a merged ``cells.csv`` is written as well.
        partition_size: products per partition (None: automatic).
        client: a ``distributed.Client``: partitions run on its cluster.
        config: the resolved :class:`~asas_torch.config.Config`, saved as
            ``config.yaml`` beside the outputs.
        torch_threads: torch threads per worker (0: one with workers or a
            client, else torch's choice).
        model: a trained :class:`CNNClassifier` that classifies the cells
            instead of a library (``asas classify --model``); its class
            names, preprocessing and reference mean are used. Give exactly
            one of ``library`` and ``model``.

    Returns:
        :class:`ArchiveSummary` (also written to ``summary.json``).

    Raises:
        ArchiveError: an input names nothing, ``out_dir`` is a file, or
            another run holds the output folder.
        ValueError: a bad argument (named).
        TypeError: not exactly one of ``library`` and ``model``, or one of
            another type (:func:`~asas_torch.archive.engine.check_classifier`).
    """
    from tqdm import tqdm

    from asas_torch.config import ClassifierConfig, PreprocessConfig, from_dict

    if out_dir is None:
        raise ValueError("out_dir: required (the output folder)")
    check_classifier(library, model)
    source = model if model is not None else library
    if batch_cells <= 0:
        raise ValueError(f"batch_cells must be positive, got {batch_cells}")
    if num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {num_workers}")
    if not overlay_scale > 0 or overlay_scale > 1:
        raise ValueError(f"overlay_scale must be in (0, 1], got {overlay_scale}")
    if output_format not in FORMATS:
        raise ValueError(f"output format {output_format!r} is not allowed; expected one of {', '.join(FORMATS)}")
    if method not in ("knn", "svm"):
        raise ValueError(f"method {method!r} is not allowed; expected knn or svm")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ArchiveError(f"{out}: exists and is not a folder; --out names the output folder")
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)
    try:
        if not resume:
            _reset(out)
        clean_temporaries(out)
        paths = find_images(inputs, exclude=[out])
        ccfg = classifier_config or ClassifierConfig()
        pcfg = preprocess_config or PreprocessConfig()
        if source.preprocess_config:
            lib_p = from_dict(PreprocessConfig, source.preprocess_config,
                              f"{'model' if model is not None else 'library'} preprocess_config")
            # Cells must be cut and normalised the way the library's (or the CNN's) were.
            pcfg = PreprocessConfig(far_field_fraction=pcfg.far_field_fraction, cell_size=lib_p.cell_size,
                                    intensity_normalization=lib_p.intensity_normalization)
        infos = part_infos(out)
        done = done_keys(infos)
        items: dict[str, str] = {}
        for p in paths:
            items.setdefault(str(Path(p).resolve()), str(p))
        todo = [(path, key) for key, path in items.items() if key not in done]
        workers = 0 if client is not None else num_workers
        n_workers = _client_workers(client) if client is not None else workers
        threads = torch_threads or (1 if (client is not None or workers > 0) else 0)
        settings = ArchiveSettings(library=library, model=model, out_dir=str(out.resolve()), classifier=ccfg,
                                   preprocess=pcfg,
                                   read=read_config, method=method, unknown_below=float(unknown_below),
                                   batch_cells=int(batch_cells), overlays=overlays, overlay_scale=overlay_scale,
                                   output_format=output_format, torch_threads=threads)
        run_id = time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
        partitions = plan_partitions(todo, run_id, partition_size, n_workers)
        summary = ArchiveSummary(already_done=len(items) - len(todo), partitions=len(partitions),
                                 engine="dask" if client is not None else ("pool" if workers else "in-process"))
        bar = tqdm(total=len(todo), desc="classify", unit="img", disable=None if progress is None else not progress)
        # In this process the bar moves per product; elsewhere per partition report.
        per_product = summary.engine == "in-process"

        def on_report(rep: PartitionReport) -> None:
            summary.run_images += len(rep.keys)
            summary.run_cells += rep.cells
            summary.worker_peak_rss_mb = max(summary.worker_peak_rss_mb, rep.peak_rss_mb)
            for k, v in rep.stage_s.items():
                summary.stage_s[k] = summary.stage_s.get(k, 0.0) + v
            for path, reason in rep.skipped:
                summary.skipped.append((path, reason))
                warnings.warn(f"skipping {path}: {reason}", stacklevel=4)
            if not per_product:
                bar.update(len(rep.keys) + len(rep.skipped))

        t0 = time.perf_counter()
        try:
            if partitions and client is not None:
                from .dask_runner import run_on_dask

                run_on_dask(client, partitions, settings, on_report)
            elif partitions and workers > 0:
                _run_pool(partitions, settings, workers, on_report)
            elif partitions:
                _run_in_process(partitions, settings, on_report, lambda: bar.update(1))
        finally:
            bar.close()
        summary.seconds = time.perf_counter() - t0
        totals = archive_totals(part_infos(out, known=infos))
        summary.images, summary.cells = totals["images"], totals["cells"]
        names = list(source.classes) + (["unknown"] if unknown_below > 0 else [])
        summary.class_counts = {n: totals["class_counts"].get(n, 0) for n in names}
        for n, v in totals["class_counts"].items():
            summary.class_counts.setdefault(n, v)
        summary.skipped.sort(key=lambda s: str(s[0]))
        write_skipped(out, summary.skipped)
        if output_format == "csv":
            merge_csv(out)
        if config is not None:
            _save_config(out, config)
        atomic_write_text(out / "summary.json", json.dumps(summary.as_dict(), indent=2))
        return summary
    finally:
        lock.release()


def _client_workers(client) -> int:
    try:
        return max(1, len(client.scheduler_info().get("workers", {})))
    except Exception:  # an unreachable scheduler shows up on submit, with its own error
        return 1


def _save_config(out: Path, config) -> None:
    import yaml

    from asas_torch.config import to_dict

    atomic_write_text(out / "config.yaml", yaml.safe_dump(to_dict(config), sort_keys=False))
