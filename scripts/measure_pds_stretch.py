"""Measure how PDS products should be mapped to [0, 1] (docs/data.md, "PDS products").

The pretrained library (checkpoints/hog.pt) was built from 8-bit display PNGs
of Curiosity Mastcam (../shared/data/mars). This script compares, for every
product in ../shared/data/pds and every candidate rule ("bits": divide by
2**bits - 1; "stretch p_lo-p_hi": percentiles to 0 and 1), the grey-level
statistics of the part that is classified (the far field cropped off) with
those of the Mars scenes, and prints the class shares the library gives:

    python scripts/measure_pds_stretch.py [--pds DIR] [--mars DIR]

Distance to the scenes = |mean - scene mean| + |std - scene std| +
|p1 - scene p1| + |p99 - scene p99| (scene values averaged over the scenes,
their black out-of-mosaic pixels excluded).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PERCENTILES = [(0.1, 99.9), (0.5, 99.5), (1.0, 99.0), (2.0, 98.0), (5.0, 95.0)]


def stats(values: np.ndarray) -> dict:
    p1, p99 = np.percentile(values, [1, 99])
    return {"mean": float(values.mean()), "std": float(values.std()), "p1": float(p1), "p99": float(p99)}


def scene_reference(mars: Path) -> dict:
    from PIL import Image

    rows = []
    for path in sorted((mars / "scenes").glob("*_image.png")):
        grey = np.asarray(Image.open(path).convert("L"), dtype=np.float64) / 255.0
        rows.append(stats(grey[grey > 0]))
    ref = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    ref["n"] = len(rows)
    ref["mean_range"] = (min(r["mean"] for r in rows), max(r["mean"] for r in rows))
    return ref


def classify_shares(image: np.ndarray, library, cfg) -> dict:
    from asas_torch.classify import TerrainClassifier, descriptor_for
    from asas_torch.data import preprocess_image

    tiles = preprocess_image(image, cfg.preprocess, library.reference_mean)
    clf = TerrainClassifier.from_config(library, cfg.classifier)
    labels, _ = clf.predict(descriptor_for(library)(tiles.cells), tiles.intensities)
    labels = np.asarray(labels)
    return {name: float((labels == i).mean()) for i, name in enumerate(cfg.classifier.classes)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pds", type=Path, default=ROOT.parent / "shared" / "data" / "pds")
    parser.add_argument("--mars", type=Path, default=ROOT.parent / "shared" / "data" / "mars")
    parser.add_argument("--library", type=Path, default=ROOT / "checkpoints" / "hog.pt")
    args = parser.parse_args()

    from asas_torch.classify import TerrainLibrary
    from asas_torch.config import Config, ReadConfig
    from asas_torch.data.pds import read_pds

    cfg = Config()
    library = TerrainLibrary.load(args.library)
    ref = scene_reference(args.mars)
    print(f"Mars scenes (n={ref['n']}, grey, black excluded): mean {ref['mean']:.3f} "
          f"(range {ref['mean_range'][0]:.3f}-{ref['mean_range'][1]:.3f}), std {ref['std']:.3f}, "
          f"p1 {ref['p1']:.3f}, p99 {ref['p99']:.3f}")
    products = sorted(p for p in args.pds.iterdir() if p.suffix.lower() == ".img")
    totals: dict[str, float] = {}
    print(f"\n{'product':42s} {'rule':22s} {'mean':>6s} {'std':>6s} {'p1':>6s} {'p99':>6s} {'dist':>6s}  shares")
    for path in products:
        # Candidates: bits; each percentile pair to [0, 1]; each pair to the
        # scenes' own p1..p99 grey levels.
        target = [round(ref["p1"], 2), round(ref["p99"], 2)]
        candidates = [("bits", None, None)] + [("stretch", p, [0.0, 1.0]) for p in PERCENTILES]
        candidates += [("stretch", p, target) for p in PERCENTILES]
        for rule, pct, out in candidates:
            rc = ReadConfig(pds_scaling=rule, stretch_percentiles=list(pct) if pct else [1.0, 99.0],
                            stretch_range=out or [0.0, 1.0])
            image, meta = read_pds(path, rc)
            crop = image[int(cfg.preprocess.far_field_fraction * image.shape[0]):]
            s = stats(crop)
            dist = sum(abs(s[k] - ref[k]) for k in ("mean", "std", "p1", "p99"))
            name = rule if pct is None else f"{pct[0]:g}-{pct[1]:g}->{out[0]:g}-{out[1]:g}"
            totals[name] = totals.get(name, 0.0) + dist
            shares = classify_shares(image, library, cfg)
            share_text = " ".join(f"{k} {v:.2f}" for k, v in shares.items())
            print(f"{path.name:42s} {name:22s} {s['mean']:6.3f} {s['std']:6.3f} {s['p1']:6.3f} {s['p99']:6.3f} "
                  f"{dist:6.3f}  {share_text}  [{meta.product_type}, {meta.sample_bits} bits]")
    print("\nsummed distance over the products:")
    for name, total in sorted(totals.items(), key=lambda kv: kv[1]):
        print(f"  {name:22s} {total:.3f}")


if __name__ == "__main__":
    main()
