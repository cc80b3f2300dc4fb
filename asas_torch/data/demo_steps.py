"""``asas demo`` steps of the data package."""

from __future__ import annotations

import time

from asas_torch.data.synthetic import make_synthetic_archive, make_synthetic_cells

__all__ = ["make_archive"]


def make_archive(ctx) -> None:
    """First demo step: a small **synthetic** archive and a labelled-cell folder.

    Writes ``ctx.out/archive`` (12 scenes of 500x500, 4 with ``ctx.quick``;
    ``<name>_image.png`` + ``<name>_mask.png``) and ``ctx.out/cells`` (an
    ImageFolder with manifest.csv: 200 cells per class, 40 with ``ctx.quick``).
    The cells are cut from scenes of another seed stream than the archive's,
    so the library is never tested on its own scenes.

    Stores in ``ctx.results``: ``archive_dir``, ``archive_images``,
    ``archive_masks`` (lists of Paths, in order) and ``cells_dir``.
    """
    t0 = time.perf_counter()
    n_images = 4 if ctx.quick else 12
    n_cells = 40 if ctx.quick else 200
    cell_size = int(getattr(getattr(ctx.config, "preprocess", None), "cell_size", 50))
    archive_dir = ctx.out / "archive"
    pairs = make_synthetic_archive(archive_dir, n_images, seed=ctx.seed, size=(500, 500))
    cells_dir = make_synthetic_cells(ctx.out / "cells", n_per_class=n_cells, seed=ctx.seed, cell_size=cell_size)
    ctx.results["archive_dir"] = archive_dir
    ctx.results["archive_images"] = [p[0] for p in pairs]
    ctx.results["archive_masks"] = [p[1] for p in pairs]
    ctx.results["cells_dir"] = cells_dir
    print(
        f"  synthetic data: {n_images} scenes 500x500 in {archive_dir}, {n_cells} cells/class "
        f"({cell_size}x{cell_size}) in {cells_dir} ({time.perf_counter() - t0:.1f}s)"
    )
