"""The picture of docs/archive.md: real PDS products as `asas classify` reads
them (left) and their overlays (right), with the class shares.

Usage:
    python scripts/make_archive_figure.py [--pds ../shared/data/pds] [-o docs/images/archive_pds_overlays.png]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pds", default=str(ROOT.parent / "shared" / "data" / "pds"))
    ap.add_argument("--library", default=str(ROOT / "checkpoints" / "hog.pt"))
    ap.add_argument("-o", "--out", default=str(ROOT / "docs" / "images" / "archive_pds_overlays.png"))
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Patch
    from PIL import Image

    from asas_torch.archive import classify_archive
    from asas_torch.archive.overlays import overlay_name
    from asas_torch.archive.writers import read_cells
    from asas_torch.classify.library import TerrainLibrary
    from asas_torch.data.readers import read_product
    from asas_torch.viz.colors import class_color

    lib = TerrainLibrary.load(args.library)
    with tempfile.TemporaryDirectory() as tmp:
        classify_archive(args.pds, lib, tmp, progress=False, overlay_scale=0.5)
        cells = read_cells(tmp).to_pandas()
        keys = list(dict.fromkeys(cells["image"]))
        fig, axes = plt.subplots(len(keys), 2, figsize=(9, 3.1 * len(keys)))
        for row, key in zip(np.atleast_2d(axes), keys):
            image, meta = read_product(key)
            with Image.open(Path(tmp) / "overlays" / overlay_name(key)) as im:
                overlay = np.asarray(im.convert("RGB"))
            mine = cells[cells["image"] == key]
            share = mine["label"].value_counts(normalize=True)
            row[0].imshow(image, cmap="gray", vmin=0, vmax=1)
            row[0].set_title(f"{meta.product_id}\n{meta.instrument}, sol {meta.sol}, {meta.product_type}", fontsize=8)
            row[1].imshow(overlay)
            row[1].set_title("  ".join(f"{c} {100 * share.get(c, 0):.0f}%" for c in lib.classes), fontsize=8)
            for ax in row:
                ax.set_axis_off()
        fig.legend(handles=[Patch(color=np.array(class_color(c)) / 255, label=c) for c in lib.classes],
                   loc="lower center", ncol=3, frameon=False)
        fig.suptitle("Real PDS products read by asas classify (left) and their overlays (right; far field not "
                     "analysed)\npretrained Mars HOG library, k-NN + adaptive IT", fontsize=9)
        fig.tight_layout(rect=(0, 0.03, 1, 0.96))
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
