"""``asas classify``: batch-classify an archive of rover images against a library."""

from __future__ import annotations

import argparse

from asas_torch.cli import add_config_options, resolve_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("classify", help="classify folders / globs / files of PNG, JPG or PDS images into terrain cells")
    add_config_options(p)
    p.add_argument("inputs", nargs="+", metavar="INPUTS", help="folders (recursive), glob patterns or image files")
    p.add_argument("--library", default="checkpoints/hog.pt", help="library .pt (default: checkpoints/hog.pt)")
    p.add_argument("--out", required=True, help="output folder (cells.csv, overlays/, summary.json, skipped.csv)")
    p.add_argument("--method", default="knn", choices=["knn", "svm"], help="classifier (default knn)")
    p.add_argument("--batch-cells", type=int, default=2048, help="cells per batch (bounds memory; default 2048)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes that read, preprocess and describe images (default: one per core, up to 4; "
                        "0: all in this process)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads in this process (default 0: 1 with workers, which do the heavy work, "
                        "else torch's choice)")
    p.add_argument("--no-overlays", action="store_true", help="write no overlay PNGs")
    p.add_argument("--overlay-scale", type=float, default=0.5,
                   help="overlay size relative to the image (default 0.5; 1 = full resolution)")
    p.add_argument("--restart", action="store_true", help="ignore done.txt and start afresh")
    p.add_argument("--unknown-below", type=float, default=None,
                   help="confidence under which a cell is 'unknown' (default: pipeline.cell_unknown_threshold)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from asas_torch.classify.batch import classify_archive, run_settings
    from asas_torch.classify.library import TerrainLibrary

    cfg = resolve_config(args)
    workers, threads = run_settings(args.workers, args.threads)
    if workers < 0:
        print("asas classify: --workers must be >= 0")
        return 2
    import torch

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        lib = TerrainLibrary.load(args.library)
        unknown = args.unknown_below
        if unknown is None:
            unknown = float(getattr(cfg.pipeline, "cell_unknown_threshold", 0.0))
        s = classify_archive(
            args.inputs, lib, args.out, cfg.classifier, cfg.preprocess, batch_cells=args.batch_cells,
            num_workers=workers, overlays=not args.no_overlays, overlay_scale=args.overlay_scale,
            resume=not args.restart, unknown_below=unknown, method=args.method,
        )
    finally:
        torch.set_num_threads(before)
    d = s.as_dict()
    share = ", ".join(f"{k} {100 * v:.1f}%" for k, v in d["class_share"].items())
    print(f"asas classify: {d['images']} images ({d['already_done']} already done), {d['cells']} cells in "
          f"{d['seconds']:.1f}s ({d['cells_per_s']:,.0f} cells/s); {len(d['skipped'])} skipped; {share}")
    for item in d["skipped"]:
        print(f"  skipped {item['path']}: {item['reason']}")
    print(f"  outputs in {args.out}: cells.csv, overlays/, summary.json, skipped.csv")
    return 0
