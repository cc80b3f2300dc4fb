"""The steps of ``asas demo``, in order (:data:`STEPS`): the whole system on
the embedded **synthetic** default.

Each step is ``step(ctx: DemoContext) -> None``: it writes under ``ctx.out``,
prints a short line, and leaves what later steps need in the typed
``ctx.results`` (:class:`~asas_torch.demo.context.DemoResults`).
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np

from .context import DemoContext

__all__ = ["make_archive", "build_library", "classify_archive", "sled_test_replay", "drive_and_report", "STEPS"]


def make_archive(ctx: DemoContext) -> None:
    """First demo step: a small **synthetic** archive and a labelled-cell folder.

    Writes ``ctx.out/archive`` (12 scenes of 500x500, 4 with ``ctx.quick``;
    ``<name>_image.png`` + ``<name>_mask.png``) and ``ctx.out/cells`` (an
    ImageFolder with manifest.csv: 200 cells per class, 40 with ``ctx.quick``).
    The cells are cut from scenes of another seed stream than the archive's,
    so the library is never tested on its own scenes.

    Stores in ``ctx.results``: ``archive_dir``, ``archive_images``,
    ``archive_masks`` (lists of Paths, in order) and ``cells_dir``.
    """
    from asas_torch.data.synthetic import make_synthetic_archive, make_synthetic_cells

    t0 = time.perf_counter()
    n_images = 4 if ctx.quick else 12
    n_cells = 40 if ctx.quick else 200
    cell_size = int(ctx.config.preprocess.cell_size)
    archive_dir = ctx.out / "archive"
    pairs = make_synthetic_archive(archive_dir, n_images, seed=ctx.seed, size=(500, 500))
    cells_dir = make_synthetic_cells(ctx.out / "cells", n_per_class=n_cells, seed=ctx.seed, cell_size=cell_size)
    ctx.results.archive_dir = archive_dir
    ctx.results.archive_images = [p[0] for p in pairs]
    ctx.results.archive_masks = [p[1] for p in pairs]
    ctx.results.cells_dir = cells_dir
    print(
        f"  synthetic data: {n_images} scenes 500x500 in {archive_dir}, {n_cells} cells/class "
        f"({cell_size}x{cell_size}) in {cells_dir} ({time.perf_counter() - t0:.1f}s)"
    )


def build_library(ctx: DemoContext) -> None:
    """Build a HOG library from ``ctx.results.cells_dir`` (the synthetic
    labelled cells) and save it to ``ctx.out/library_hog.pt``."""
    from asas_torch.classify.build import build_library as _build

    t0 = time.perf_counter()
    cfg = ctx.config
    lib = _build(ctx.results.cells_dir, list(cfg.classifier.classes), cfg.descriptor, cfg.preprocess,
                 capacity=cfg.classifier.fifo_capacity, progress=False)
    path = lib.save(ctx.out / f"library_{cfg.descriptor.name}.pt")
    ctx.results.library_path = path
    ctx.results.library = lib
    print(f"  library: {len(lib)} cells {lib.counts()} ({cfg.descriptor.name}, {lib.dim}-d) -> {path.name} "
          f"({time.perf_counter() - t0:.1f}s)")


def classify_archive(ctx: DemoContext) -> None:
    """Classify the synthetic archive against the demo library; write
    ``ctx.out/classified`` (Parquet parts, overlays, summary.json) and, from the
    archive's known masks, ``ctx.out/classified/accuracy.md``."""
    from asas_torch.archive import classify_archive as _classify
    from asas_torch.archive.writers import read_cells
    from asas_torch.classify.metrics import confusion_matrix, summarize
    from asas_torch.data.scenes import read_mask

    t0 = time.perf_counter()
    lib = ctx.results.library
    out = ctx.out / "classified"
    images = list(ctx.results.archive_images)
    s = _classify(images, lib, out, ctx.config.classifier, ctx.config.preprocess, resume=False, progress=False)
    # Score every cell against its mask's majority label (pure cells only: 90%).
    masks = {str(i): m for i, m in zip(images, ctx.results.archive_masks)}
    size = int(lib.preprocess_config["cell_size"]) if lib.preprocess_config else 50
    truth, pred = [], []
    cache: dict[str, np.ndarray] = {}
    for row in read_cells(out, ["path", "row", "col", "label"]).to_pylist():
        path = row["path"]
        if row["label"] not in lib.classes or path not in masks:
            continue
        m = cache.get(path)
        if m is None:
            m = cache[path] = np.asarray(read_mask(masks[path]))
        r, c = int(row["row"]), int(row["col"])
        block = m[r : r + size, c : c + size].reshape(-1)
        block = block[block < len(lib.classes)]
        if block.size == 0:
            continue
        counts = np.bincount(block, minlength=len(lib.classes))
        if counts.max() < 0.9 * block.size:
            continue
        truth.append(int(counts.argmax()))
        pred.append(lib.classes.index(row["label"]))
    summary = summarize(confusion_matrix(truth, pred, len(lib.classes)), lib.classes)
    lines = ["| class | accuracy | cells |", "|---|---|---|"]
    for c in lib.classes:
        a = summary["per_class"][c]
        lines.append(f"| {c} | {'-' if a is None else f'{100 * a:.1f}%'} | {summary['n_test'][c]} |")
    avg = summary["average"]
    lines.append(f"| **average** | {'-' if avg is None else f'{100 * avg:.1f}%'} | {sum(summary['n_test'].values())} |")
    (out / "accuracy.md").write_text(
        "Synthetic archive, k-NN + IT against the demo library (pure cells, >= 90% one label)\n\n"
        + "\n".join(lines) + "\n"
    )
    ctx.results.classified_dir = out
    d = s.as_dict()
    print(f"  classified {d['images']} images, {d['cells']} cells ({d['run']['cells_per_s']:,.0f} cells/s); "
          f"average per-class accuracy {'-' if avg is None else f'{100 * avg:.1f}%'} -> {out} "
          f"({time.perf_counter() - t0:.1f}s)")


def sled_test_replay(ctx: DemoContext) -> None:
    """Run the sled test (N = 20, and N = 100 unless quick), replay simulated
    CSA drives on the Lafarge prior with N = 32 (figure 5-7), and keep the
    trained model in ``ctx.results.traffic_model``.

    Writes under ``ctx.out / "traffic"``: ``sled_transcript.txt``,
    ``sled_slip_vs_slope.png``, ``simulator_curves.png``, the replay's
    ``thresholds.csv`` and ``thresholds_<terrain>.png`` /
    ``slip_vs_slope_<terrain>.png``, the drive logs and ``model.txt``.
    """
    from asas_torch.traffic.logs import write_log
    from asas_torch.traffic.replay import replay, write_history
    from asas_torch.traffic.simulate import csa_log, lafarge_log, simulator_curves
    from asas_torch.traffic.sled import lafarge_prior, run_sled_test
    from asas_torch.viz.traffic import plot_simulator_curves, plot_slip_vs_slope, plot_thresholds

    out = ctx.out / "traffic"
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    texts = []
    for n in (20,) if ctx.quick else (20, 100):
        res = run_sled_test(queue_size=n, seed=ctx.seed)
        texts.append(res.transcript)
        if n == 20:
            last = res.steps[-1]
            paths["sled_plot"] = plot_slip_vs_slope(
                res.model, "sand", out / "sled_slip_vs_slope.png", mark=(last.pitch, last.slip)
            )
    transcript = "\n".join(texts)
    (out / "sled_transcript.txt").write_text(transcript + "\n")
    paths["sled_transcript"] = out / "sled_transcript.txt"
    for line in transcript.splitlines():
        print(f"    {line}")
    paths["simulator_curves"] = plot_simulator_curves(out / "simulator_curves.png", *simulator_curves(ctx.seed))

    # Figure 5-7: a prior learned at Lafarge adapts to the CSA Mars Yard.
    paths["lafarge_log"] = write_log(out / "lafarge_log.csv", lafarge_log())
    drives = csa_log(seed=ctx.seed + 1, n_drives=2 if ctx.quick else 6)
    paths["csa_log"] = write_log(out / "csa_log.csv", drives)
    model = lafarge_prior(32)
    before = {t: model.thresholds(t) for t in model.terrains}
    history = replay(model, drives)
    paths["thresholds_csv"] = write_history(history, out / "thresholds.csv")
    for name in model.terrains:
        paths[f"thresholds_{name}"] = plot_thresholds(history, name, out / f"thresholds_{name}.png")
        paths[f"slip_vs_slope_{name}"] = plot_slip_vs_slope(model, name, out / f"slip_vs_slope_{name}.png")
        after = model.thresholds(name)
        print(f"    N = 32 replay of {len(drives['pitch'])} CSA readings: {name} L2M {before[name][0]} -> {after[0]}, "
              f"M2H {before[name][1]} -> {after[1]}")
    model.save(out / "model.txt")
    model.close()
    paths["model"] = out / "model.txt"
    ctx.results.traffic_files = paths
    ctx.results.traffic_model = model


def drive_and_report(ctx: DemoContext) -> None:
    """Last demo step: the simulated sled drive and the mission-control report.

    Uses the library of the classify step (``ctx.results.library``, an
    object or a path) when there is one, else builds one from the embedded
    synthetic default. The trafficability model starts from the simulated
    Lafarge prior (not the traffic step's model, which has already learned
    the sled) so the report shows the thresholds moving. Stores
    ``drive_report`` (Path) and ``drive_model`` in ``ctx.results``.
    """
    from asas_torch.pipeline.replay import default_model, run_drive

    from .drive import make_drive

    t0 = time.perf_counter()
    cfg = ctx.config
    n_frames = 4 if ctx.quick else 6
    drive_dir = ctx.out / "drive"
    images, log, approvals = make_drive(drive_dir / "input", cfg, seed=ctx.seed, n_frames=n_frames)
    library = ctx.results.library if ctx.results.library is not None else ctx.results.library_path
    if library is not None and not isinstance(library, (str, Path)):
        library = copy.deepcopy(library)  # approvals add cells: leave the classify step's library as it was
    model = default_model(cfg)
    before = model.thresholds("sand") if "sand" in model.terrains else (None, None)
    files = run_drive(images, log, drive_dir, cfg, library=library, model=model, approvals=approvals,
                      title="ASAS mission control: simulated sled drive (synthetic)")
    after = model.thresholds("sand") if "sand" in model.terrains else (None, None)
    lr = files.result.learner
    ctx.results.drive_report = files.report
    ctx.results.drive_model = model
    print(
        f"  drive: {n_frames} frames, {len(lr.joined)} samples learned, {lr.approved} cells approved; "
        f"sand L2M {before[0]} -> {after[0]}, M2H {before[1]} -> {after[1]} ({time.perf_counter() - t0:.1f}s)"
    )
    print(f"  mission-control report: {files.report.resolve()}")


#: The demo, in order.
STEPS = (make_archive, build_library, classify_archive, sled_test_replay, drive_and_report)
