"""``asas demo`` steps of the classification package."""

from __future__ import annotations

import time

import numpy as np

__all__ = ["build_library", "classify_archive"]


def build_library(ctx) -> None:
    """Build a HOG library from ``ctx.results["cells_dir"]`` (the synthetic
    labelled cells) and save it to ``ctx.out/library_hog.pt``."""
    from asas_torch.classify.build import build_library as _build

    t0 = time.perf_counter()
    cfg = ctx.config
    lib = _build(ctx.results["cells_dir"], list(cfg.classifier.classes), cfg.descriptor, cfg.preprocess,
                 capacity=cfg.classifier.fifo_capacity, progress=False)
    path = lib.save(ctx.out / f"library_{cfg.descriptor.name}.pt")
    ctx.results["library_path"] = path
    ctx.results["library"] = lib
    print(f"  library: {len(lib)} cells {lib.counts()} ({cfg.descriptor.name}, {lib.dim}-d) -> {path.name} "
          f"({time.perf_counter() - t0:.1f}s)")


def classify_archive(ctx) -> None:
    """Classify the synthetic archive against the demo library; write
    ``ctx.out/classified`` (Parquet parts, overlays, summary.json) and, from the
    archive's known masks, ``ctx.out/classified/accuracy.md``."""
    from asas_torch.archive import classify_archive as _classify
    from asas_torch.archive.writers import read_cells
    from asas_torch.classify.metrics import confusion_matrix, summarize
    from asas_torch.data.scenes import read_mask

    t0 = time.perf_counter()
    lib = ctx.results["library"]
    out = ctx.out / "classified"
    images = list(ctx.results["archive_images"])
    s = _classify(images, lib, out, ctx.config.classifier, ctx.config.preprocess, resume=False, progress=False)
    # Score every cell against its mask's majority label (pure cells only: 90%).
    masks = {str(i): m for i, m in zip(images, ctx.results["archive_masks"])}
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
    ctx.results["classified_dir"] = out
    d = s.as_dict()
    print(f"  classified {d['images']} images, {d['cells']} cells ({d['run']['cells_per_s']:,.0f} cells/s); "
          f"average per-class accuracy {'-' if avg is None else f'{100 * avg:.1f}%'} -> {out} "
          f"({time.perf_counter() - t0:.1f}s)")
