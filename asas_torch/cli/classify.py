"""``asas classify``: batch-classify an archive of rover products against a
library (``--library``) or with a trained CNN (``--model``)."""

from __future__ import annotations

import argparse

from asas_torch.cli import CLIError, add_config_options, resolve_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("classify", help="classify folders / globs / files of PNG, JPG or PDS products into terrain "
                                        "cells (on this machine or a Dask cluster)")
    add_config_options(p)
    p.add_argument("inputs", nargs="*", metavar="INPUTS", help="folders (recursive), glob patterns or image files")
    p.add_argument("--index", metavar="FILE", help="an index from `asas index`: classify its readable products "
                                                   "(with --where, those it selects) instead of INPUTS")
    p.add_argument("--where", metavar="EXPR", help='select products of --index, e.g. "camera=NAVCAM and sol '
                                                   'between 100 and 200" (see docs/archive.md)')
    p.add_argument("--library", default=None, help="library .pt (default: checkpoints/hog.pt)")
    p.add_argument("--model", metavar="FILE", help="classify with a trained CNN checkpoint (checkpoints/cnn.ckpt) "
                                                   "instead of a library; its class names come from the file")
    p.add_argument("--out", required=True, help="output folder (cells/ parts, overlays/, summary.json, skipped.csv, "
                                                "config.yaml)")
    p.add_argument("--format", default="parquet", choices=["parquet", "csv"],
                   help="cell rows as Parquet parts (default) or CSV parts plus a merged cells.csv (small runs)")
    p.add_argument("--method", default="knn", choices=["knn", "svm"], help="classifier (default knn)")
    p.add_argument("--batch-cells", type=int, default=2048, help="cells per batch (bounds memory; default 2048)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes on this machine (default: one per core, up to 4; 0: all in this process)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads per worker (default 0: 1 with workers or Dask, else torch's choice)")
    p.add_argument("--dask", metavar="SPEC", help="run partitions on Dask: local[:N] starts a LocalCluster of N "
                                                  "workers; tcp://HOST:PORT joins a running scheduler")
    p.add_argument("--partition-size", type=int, default=None,
                   help="products per partition (default: about 8 per worker, 16 to 2000)")
    p.add_argument("--no-overlays", action="store_true", help="write no overlay PNGs")
    p.add_argument("--overlay-scale", type=float, default=0.5,
                   help="overlay size relative to the image, in (0, 1] (default 0.5; 1 = full resolution)")
    p.add_argument("--restart", action="store_true", help="remove earlier outputs in --out and start afresh")
    p.add_argument("--unknown-below", type=float, default=None,
                   help="confidence under which a cell is 'unknown' (default: pipeline.cell_unknown_threshold)")
    p.set_defaults(func=run)


def _inputs(args: argparse.Namespace) -> list:
    if args.index:
        if args.inputs:
            raise CLIError("give either INPUTS or --index, not both")
        from asas_torch.data.index import read_index, select

        chosen = select(read_index(args.index), args.where)
        if not chosen:
            raise CLIError(f"--index {args.index}: no readable product matches"
                           + (f" --where {args.where!r}" if args.where else ""))
        return chosen
    if args.where:
        raise CLIError("--where selects from an index: give --index FILE too")
    if not args.inputs:
        raise CLIError("nothing to classify: give INPUTS (folders, globs, files) or --index FILE")
    return args.inputs


def run(args: argparse.Namespace) -> int:
    from asas_torch.archive import classify_archive, run_settings
    from asas_torch.classify.library import TerrainLibrary

    cfg = resolve_config(args)
    workers, threads = run_settings(args.workers, args.threads)
    if workers < 0:
        raise CLIError("--workers must be >= 0")
    if args.batch_cells <= 0:
        raise CLIError(f"--batch-cells must be positive, got {args.batch_cells}")
    if args.partition_size is not None and args.partition_size <= 0:
        raise CLIError(f"--partition-size must be positive, got {args.partition_size}")
    if not 0 < args.overlay_scale <= 1:
        raise CLIError(f"--overlay-scale must be in (0, 1], got {args.overlay_scale}")
    inputs = _inputs(args)
    if args.model and args.library:
        raise CLIError("give --library or --model, not both")
    lib = model = None
    if args.model:
        from asas_torch.classify.cnn import CNNClassifier

        model = CNNClassifier.load(args.model)
    else:
        lib = TerrainLibrary.load(args.library or "checkpoints/hog.pt")
    unknown = args.unknown_below if args.unknown_below is not None else cfg.pipeline.cell_unknown_threshold
    client = None
    if args.dask:
        from asas_torch.archive.dask_runner import make_client

        client = make_client(args.dask)
    try:
        s = classify_archive(
            inputs, lib, args.out, cfg.classifier, cfg.preprocess, batch_cells=args.batch_cells,
            num_workers=workers, overlays=not args.no_overlays, overlay_scale=args.overlay_scale,
            resume=not args.restart, unknown_below=unknown, method=args.method, read_config=cfg.read,
            output_format=args.format, partition_size=args.partition_size, client=client, config=cfg,
            torch_threads=threads, model=model,
        )
    finally:
        if client is not None:
            cluster = getattr(client, "cluster", None)
            client.close()
            if cluster is not None and args.dask.startswith("local"):
                cluster.close()
    d = s.as_dict()
    r = d["run"]
    share = ", ".join(f"{k} {100 * v:.1f}%" for k, v in d["class_share"].items())
    print(f"asas classify: {r['images']} images this run ({d['already_done']} already done), {r['cells']} cells in "
          f"{r['seconds']:.1f}s ({r['cells_per_s']:,.0f} cells/s, {r['engine']}); {len(d['skipped'])} skipped")
    print(f"  archive so far: {d['images']} images, {d['cells']} cells; {share}")
    for item in d["skipped"]:
        print(f"  skipped {item['path']}: {item['reason']}")
    extra = ", cells.csv" if args.format == "csv" else ""
    print(f"  outputs in {args.out}: cells/ ({args.format} parts){extra}, overlays/, summary.json, skipped.csv, "
          f"config.yaml")
    return 0
