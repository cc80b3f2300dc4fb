"""``asas index``: build the Parquet index of an archive (one row per product)."""

from __future__ import annotations

import argparse

#: Unreadable products listed on the terminal; the rest are in the index.
SHOW_UNREADABLE = 20


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "index",
        help="index a PDS volume tree / folders / globs / files: one row per product (docs/archive.md)",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUTS", help="folders (recursive), glob patterns or image files")
    p.add_argument("-o", "--out", required=True, metavar="INDEX.parquet", help="the index file to write (atomically)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes that parse labels (default: one per core, up to 4; 0: all in this process)")
    p.add_argument("--exclude", action="append", default=[], metavar="DIR",
                   help="a folder whose contents are never indexed (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    from asas_torch.cli import CLIError
    from asas_torch.data.index import build_index

    if args.workers is not None and args.workers < 0:
        raise CLIError(f"--workers must be >= 0, got {args.workers}")
    start = time.perf_counter()
    table = build_index(args.inputs, args.out, workers=args.workers,
                        progress=False if args.no_progress else None, exclude=args.exclude)
    readable = table.column("readable").to_pylist()
    bad = [(p, r) for p, ok, r in zip(table.column("path").to_pylist(), readable, table.column("reason").to_pylist())
           if not ok]
    print(f"asas index: {table.num_rows} products ({table.num_rows - len(bad)} readable, {len(bad)} unreadable) "
          f"in {time.perf_counter() - start:.1f}s -> {args.out}")
    for path, reason in bad[:SHOW_UNREADABLE]:
        print(f"  unreadable {path}: {reason}")
    if len(bad) > SHOW_UNREADABLE:
        print(f"  ... and {len(bad) - SHOW_UNREADABLE} more (the index's reason column says why)")
    return 0
