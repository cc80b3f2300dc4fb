"""Build the pretrained terrain libraries in ``checkpoints/`` from the real
Mars cells, so ``asas classify`` works out of the box on rover images.

Each library holds every sand / bedrock / gravel cell of
``../shared/data/mars/cells`` (MarsScapes, Curiosity Mastcam mosaics),
described with the default config for that descriptor, plus the reference
mean intensity, the texton dictionary (textons), and provenance: the cells
folder, the classes, and the SHA-256 of its ``manifest.csv``.

Usage:
    python scripts/build_pretrained.py                    # hog, gist, textons
    python scripts/build_pretrained.py --descriptors hog  # just HOG
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLASSES = ["sand", "bedrock", "gravel"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "mars"),
                    help="the Mars development set (default ../shared/data/mars beside the project)")
    ap.add_argument("--out", default=str(ROOT / "checkpoints"))
    ap.add_argument("--descriptors", default="hog,gist,textons")
    ap.add_argument("--config", help="YAML config (default: the built-in defaults)")
    args = ap.parse_args(argv)

    from asas_torch.classify.build import build_library
    from asas_torch.config import load_config

    cfg = load_config(args.config)
    cells = Path(args.data) / "cells"
    if not cells.is_dir():
        print(f"build_pretrained: {cells} not found", file=sys.stderr)
        return 2
    for name in [d.strip() for d in args.descriptors.split(",") if d.strip()]:
        t0 = time.perf_counter()
        dcfg = dataclasses.replace(cfg.descriptor, name=name)
        lib = build_library(cells, CLASSES, dcfg, cfg.preprocess, progress=False)
        # Record the data path the way a user would type it from the project root.
        lib.provenance["cells_dir"] = "../shared/data/mars/cells"
        lib.provenance["dataset"] = "MarsScapes (Curiosity Mastcam mosaics, grey), see ../shared/data/mars/README.md"
        lib.provenance["built_by"] = "scripts/build_pretrained.py"
        path = lib.save(Path(args.out) / f"{name}.pt")
        size = path.stat().st_size / 1024
        print(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}: {len(lib)} cells {lib.counts()}, "
              f"{size:.0f} KiB, manifest sha256 {lib.provenance['manifest_sha256'][:12]}..., "
              f"{time.perf_counter() - t0:.0f}s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
