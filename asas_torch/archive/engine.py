"""The one way a batch of products is classified, wherever it runs.

:func:`classify_products` reads, preprocesses, describes and classifies a
list of products, in batches of about ``batch_cells`` cells (memory is
bounded by the batch, not by the list), writing each product's overlay as it
completes. :func:`run_partition` is the unit of work of an archive run:
:func:`classify_products` on one partition, then its rows written as one
part file that is complete or absent. The in-process runner, the local
process pool and the Dask runner all call :func:`run_partition`; only the
dispatch differs (:mod:`asas_torch.archive.runner`,
:mod:`asas_torch.archive.dask_runner`).

:class:`ArchiveSettings` is everything a worker needs (the library, or the
CNN model, included); it is sent to each worker once, and each process
builds its :class:`Engine` (descriptor and classifier, or the CNN; the
overlay table) from it once.
"""

from __future__ import annotations

import time
import uuid
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from asas_torch.classify.classifier import TerrainClassifier, descriptor_for
from asas_torch.classify.cnn import CNNClassifier
from asas_torch.classify.library import TerrainLibrary
from asas_torch.config import ClassifierConfig, PreprocessConfig

from .overlays import overlay_indexed, overlay_name, small_cells
from .products import ProductDataset, prefetched
from .writers import cells_table, write_part

__all__ = ["ArchiveSettings", "check_classifier", "Partition", "PartitionReport", "Engine", "engine_for", "classify_products",
           "run_partition", "tune_malloc"]

#: Overlays waiting for the writer thread at most (bounds memory).
_MAX_PENDING_OVERLAYS = 32


def check_classifier(library, model) -> None:
    """Refuse anything but exactly one of a :class:`TerrainLibrary`
    (``library``) and a :class:`CNNClassifier` (``model``).

    Raises:
        TypeError: naming the argument and what was wrong.
    """
    if (library is None) == (model is None):
        raise TypeError("give exactly one of library (a TerrainLibrary) and model (a CNNClassifier); got "
                        + ("both" if library is not None else "neither"))
    if library is not None and not isinstance(library, TerrainLibrary):
        hint = "; a trained CNN goes to model=" if isinstance(library, CNNClassifier) else ""
        raise TypeError(f"library: expected a TerrainLibrary, got {type(library).__name__}{hint}")
    if model is not None and not isinstance(model, CNNClassifier):
        hint = "; a terrain library goes to library=" if isinstance(model, TerrainLibrary) else ""
        raise TypeError(f"model: expected a CNNClassifier, got {type(model).__name__}{hint}")


@dataclass
class ArchiveSettings:
    """What every worker of a run needs; sent to each worker once.

    Exactly one of ``library`` and ``model`` classifies the run's cells:
    ``library``, a :class:`TerrainLibrary` (its descriptor, then k-NN or SVM
    with intensity thresholding, :class:`TerrainClassifier`), or ``model``, a
    trained CNN (:meth:`CNNClassifier.load`, ``asas classify --model``) that
    reads the cells themselves. Either carries the class names, the
    preprocessing and the reference mean a run needs (:attr:`source`).

    Raises:
        TypeError: both or neither given, or one of another type (named).
    """

    library: TerrainLibrary | None = None
    out_dir: str = ""
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    read: object | None = None
    method: str = "knn"
    unknown_below: float = 0.0
    batch_cells: int = 2048
    overlays: bool = True
    overlay_scale: float = 0.5
    output_format: str = "parquet"
    #: torch threads in a worker (0: leave as is).
    torch_threads: int = 0
    #: Undo Dask's allocator setting in the worker (:func:`tune_malloc`).
    tune_malloc: bool = False
    #: Identity of the run: engines are cached per process under it.
    token: str = field(default_factory=lambda: uuid.uuid4().hex)
    #: The CNN that classifies this run's cells instead of a library.
    model: CNNClassifier | None = None

    def __post_init__(self):
        check_classifier(self.library, self.model)
        if not self.out_dir:
            raise TypeError("ArchiveSettings.out_dir: required (the run's output folder)")

    @property
    def source(self) -> TerrainLibrary | CNNClassifier:
        """What the run classifies with: its class names, preprocessing
        (``preprocess_config``) and ``reference_mean``."""
        return self.model if self.model is not None else self.library

    @property
    def names(self) -> list[str]:
        """Class names by label index; the last is "unknown"."""
        return list(self.source.classes) + ["unknown"]


@dataclass
class Partition:
    """A slice of the archive: ``part_id`` names its part file; ``items``
    are ``(path as found, key)``."""

    part_id: str
    items: list[tuple[str, str]]


@dataclass
class PartitionReport:
    """What a worker sends back: small, whatever the partition's size."""

    part_id: str
    keys: list[str] = field(default_factory=list)
    cells: int = 0
    class_counts: dict = field(default_factory=dict)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    stage_s: dict = field(default_factory=lambda: {"load": 0.0, "describe": 0.0, "classify": 0.0, "write": 0.0})
    part_path: str | None = None
    #: Peak resident memory of the process that ran the partition (MB).
    peak_rss_mb: float = 0.0


def peak_rss_mb() -> float:
    """This process's peak resident memory in MB (Linux ``VmHWM``; else
    ``ru_maxrss``)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Engine:
    """Per-process state built once from :class:`ArchiveSettings`."""

    def __init__(self, settings: ArchiveSettings):
        from asas_torch.viz.overlay import indexed_palette

        if settings.tune_malloc:
            tune_malloc()
        if settings.torch_threads:
            torch.set_num_threads(int(settings.torch_threads))
        self.settings = settings
        lib = settings.library
        self.model = settings.model
        if self.model is not None:
            self.model.check_preprocess(settings.preprocess)
            self.descriptor = self.classifier = None
        else:
            self.descriptor = descriptor_for(lib)
            self.classifier = TerrainClassifier.from_config(lib, settings.classifier, method=settings.method).refresh()
        classes = settings.source.classes
        self.n_classes = len(classes)
        self.names = settings.names
        self.levels, self.colours = indexed_palette(classes)
        self.factor = max(1, int(round(1.0 / settings.overlay_scale)))

    def describe_classify(self, cells: torch.Tensor, stage_s: dict) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        if self.model is not None:  # the CNN reads the cells themselves: all of it is "classify"
            t1 = t0
            pred, conf = self.model.predict_with_confidence(cells)
        else:
            with torch.no_grad():
                d = self.descriptor(cells) if len(cells) else torch.zeros(0, self.settings.library.dim)
            t1 = time.perf_counter()
            with torch.no_grad():
                pred, conf = self.classifier.predict(d, cells.mean(dim=(1, 2, 3)))
        if self.settings.unknown_below > 0:
            pred = torch.where(conf < self.settings.unknown_below, torch.full_like(pred, self.n_classes), pred)
        stage_s["describe"] += t1 - t0
        stage_s["classify"] += time.perf_counter() - t1
        return pred.numpy(), conf.numpy()


_ENGINES: dict[str, Engine] = {}


def tune_malloc() -> bool:
    """Undo, in this process, what Dask's nanny default
    ``MALLOC_TRIM_THRESHOLD_=65536`` does to glibc: any fixed trim threshold
    also freezes the mmap threshold at 128 KiB, so every image-sized buffer
    becomes a fresh ``mmap`` whose pages fault in one by one. Measured on a
    1,200-image archive, LocalCluster of 2: 1.74 million page faults and 2.4 s
    of system time per worker, against 24,000 and 0.3 s, and 25% fewer
    images/s. Sets a 32 MiB mmap threshold (glibc's own ceiling for its
    dynamic one) and a 64 MiB trim threshold through ``mallopt``; a no-op
    (False) where glibc is not the allocator."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc malloc.h
        return bool(libc.mallopt(m_mmap_threshold, 32 << 20)) and bool(libc.mallopt(m_trim_threshold, 64 << 20))
    except (OSError, AttributeError):
        return False


def engine_for(settings: ArchiveSettings) -> Engine:
    """This process's engine for the run ``settings.token`` (built once)."""
    engine = _ENGINES.get(settings.token)
    if engine is None:
        _ENGINES.clear()  # one run at a time per process: drop an old run's engine
        engine = _ENGINES[settings.token] = Engine(settings)
    return engine


def classify_products(items: Sequence, engine: Engine, overlay_dir: str | Path | None = None,
                      on_product: Callable[[], None] | None = None) -> tuple[list[dict], list[tuple[str, str]], dict]:
    """Classify products; the one function every runner ends in.

    Args:
        items: ``(path, key)`` pairs (or paths).
        engine: :func:`engine_for` the run's settings.
        overlay_dir: write each product's overlay PNG here (None: none).
        on_product: called once per product done or skipped (progress).

    Returns:
        ``(images, skipped, stage_s)``: per classified product a dict with
        ``key, path, meta, origins, labels, confidence`` (input order);
        ``(path, reason)`` per skipped product; seconds by stage.
    """
    from asas_torch.viz.overlay import save_overlay_png

    s = engine.settings
    stage = {"load": 0.0, "describe": 0.0, "classify": 0.0, "write": 0.0}
    dataset = ProductDataset(items, s.preprocess, s.read, s.source.reference_mean)
    images: list[dict] = []
    skipped: list[tuple[str, str]] = []
    group: list = []
    n_group = 0
    pending: deque = deque()
    writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="asas-overlay") if overlay_dir else None
    cell_size = s.preprocess.cell_size

    def flush() -> None:
        nonlocal group, n_group
        if not group:
            return
        cells = group[0].cells if len(group) == 1 else torch.cat([g.cells for g in group])
        labels, conf = engine.describe_classify(cells, stage)
        t = time.perf_counter()
        small = small_cells(cells, engine.factor) if writer is not None else None
        pos = 0
        for g in group:
            n = g.cells.shape[0]
            lab = labels[pos: pos + n]
            images.append({"key": g.key, "path": g.path, "meta": g.meta, "origins": g.origins, "labels": lab,
                           "confidence": conf[pos: pos + n]})
            if writer is not None and n:
                job = (small[pos: pos + n], g.origins, lab, g.row_offset, cell_size, g.grid, engine.n_classes,
                       engine.levels)
                target = Path(overlay_dir) / overlay_name(g.key)
                pending.append(writer.submit(
                    lambda j=job, p=target: save_overlay_png(p, overlay_indexed(*j), colours=engine.colours)))
                while len(pending) > _MAX_PENDING_OVERLAYS:
                    pending.popleft().result()
            pos += n
            if on_product is not None:
                on_product()
        stage["write"] += time.perf_counter() - t
        group, n_group = [], 0

    try:
        t_load = time.perf_counter()
        for item in prefetched(dataset, 2):
            stage["load"] += time.perf_counter() - t_load
            if item.error is not None:
                skipped.append((item.path, item.error))
                if on_product is not None:
                    on_product()
            else:
                group.append(item)
                n_group += int(item.cells.shape[0])
                if n_group >= s.batch_cells:
                    flush()
            t_load = time.perf_counter()
        flush()
        t = time.perf_counter()
        while pending:
            pending.popleft().result()
        stage["write"] += time.perf_counter() - t
    finally:
        if writer is not None:
            writer.shutdown(wait=True)
    return images, skipped, stage


def run_partition(partition: Partition, settings: ArchiveSettings,
                  on_product: Callable[[], None] | None = None) -> PartitionReport:
    """Classify one partition and write its part file (complete or absent).

    Re-running a partition (a retried task) rewrites the same part name with
    the same rows, so each product is still counted once."""
    engine = engine_for(settings)
    out = Path(settings.out_dir)
    overlay_dir = None
    if settings.overlays:
        overlay_dir = out / "overlays"
        overlay_dir.mkdir(parents=True, exist_ok=True)
    images, skipped, stage = classify_products(partition.items, engine, overlay_dir, on_product)
    report = PartitionReport(partition.part_id, skipped=skipped, stage_s=stage)
    if images:
        t = time.perf_counter()
        counts = np.bincount(np.concatenate([im["labels"] for im in images]), minlength=len(engine.names))
        report.class_counts = {n: int(c) for n, c in zip(engine.names, counts) if c}
        table = cells_table(images, engine.names)
        report.part_path = str(write_part(table, out, partition.part_id, settings.output_format,
                                          report.class_counts))
        report.keys = [im["key"] for im in images]
        report.cells = table.num_rows
        stage["write"] += time.perf_counter() - t
    report.peak_rss_mb = peak_rss_mb()
    return report
