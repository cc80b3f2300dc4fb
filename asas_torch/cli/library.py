"""``asas library build``: a terrain library from a labelled-cell folder."""

from __future__ import annotations

import argparse

from asas_torch.cli import CLIError, add_config_options, output_file, resolve_config


def _classes(text: str | None):
    if text is None:
        return None
    names = [c.strip() for c in text.split(",") if c.strip()]
    if not names:
        raise CLIError(f"--classes: no class names in {text!r} (expected e.g. sand,bedrock,gravel)")
    return names


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("library", help="build or inspect terrain libraries (descriptors + labels)")
    lsub = p.add_subparsers(dest="library_command", metavar="ACTION")
    lsub.required = True
    b = lsub.add_parser("build", help="build a library from CELLS_DIR (<root>/<class>/*.png [+ manifest.csv])")
    add_config_options(b)
    b.add_argument("cells_dir", metavar="CELLS_DIR")
    b.add_argument("--descriptor", choices=["hog", "gist", "textons"], help="descriptor (default: the config's)")
    b.add_argument("--classes", help="comma-separated classes in label order (default: the config's)")
    b.add_argument("--capacity", type=int, default=None, help="per-class FIFO capacity (default: config fifo_capacity)")
    b.add_argument("-o", "--output", required=True, help="output .pt file, e.g. checkpoints/hog.pt")
    b.set_defaults(func=run_build)
    i = lsub.add_parser("info", help="show what a library holds")
    i.add_argument("library", metavar="LIBRARY.pt")
    i.set_defaults(func=run_info)


def run_build(args: argparse.Namespace) -> int:
    import dataclasses

    from asas_torch.classify.build import build_library

    cfg = resolve_config(args)
    output_file(args.output, option="-o/--output")  # a folder here is an error before the build
    dcfg = cfg.descriptor
    if args.descriptor:
        dcfg = dataclasses.replace(dcfg, name=args.descriptor)
    classes = _classes(args.classes) or list(cfg.classifier.classes)
    cap = cfg.classifier.fifo_capacity if args.capacity is None else args.capacity
    lib = build_library(args.cells_dir, classes, dcfg, cfg.preprocess, capacity=cap)
    path = lib.save(args.output)
    print(f"library {path}: {len(lib)} cells {lib.counts()}, descriptor {dcfg.name} ({lib.dim}-d), "
          f"reference mean {lib.reference_mean:.4f}")
    return 0


def run_info(args: argparse.Namespace) -> int:
    import json

    from asas_torch.classify.library import TerrainLibrary

    lib = TerrainLibrary.load(args.library)
    print(json.dumps({
        "cells": len(lib), "counts": lib.counts(), "dim": lib.dim, "reference_mean": lib.reference_mean,
        "capacity": lib.capacity, "descriptor_config": lib.descriptor_config,
        "preprocess_config": lib.preprocess_config, "provenance": lib.provenance,
    }, indent=2))
    return 0
