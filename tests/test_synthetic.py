"""The synthetic Mars-like generator: determinism, label masks, class cues, files."""

import csv

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from asas_torch.data.readers import read_image
from asas_torch.data.synthetic import (
    generate_scene,
    generate_split_scene,
    make_synthetic_archive,
    scene_seed,
)


class TestGenerateScene:
    def test_deterministic(self):
        a_img, a_mask = generate_scene(7, 120, 160)
        b_img, b_mask = generate_scene(7, 120, 160)
        assert np.array_equal(a_img, b_img) and np.array_equal(a_mask, b_mask)
        c_img, c_mask = generate_scene(8, 120, 160)
        assert not np.array_equal(a_img, c_img)

    def test_types_ranges_labels(self, synthetic_scene):
        img, mask = synthetic_scene
        assert img.shape == mask.shape == (500, 500)
        assert img.dtype == np.float32 and mask.dtype == np.uint8
        assert 0.0 <= img.min() and img.max() <= 1.0
        assert set(np.unique(mask).tolist()) == {0, 1, 2}
        # large patches: most 50x50 cells are pure
        blocks = mask.reshape(10, 50, 10, 50)
        assert (blocks.min(axis=(1, 3)) == blocks.max(axis=(1, 3))).mean() > 0.35

    def test_class_cues(self):
        # brightness: bedrock > sand > gravel; texture (gradient): gravel >> sand
        bright, grad = np.zeros(3), np.zeros(3)
        for seed in range(3):
            img, mask = generate_scene(seed, 300, 300)
            g = np.hypot(ndimage.sobel(img, 0), ndimage.sobel(img, 1))
            inner = [ndimage.binary_erosion(mask == k, iterations=3) for k in range(3)]
            bright += [img[m].mean() for m in inner]
            grad += [g[m].mean() for m in inner]
        assert bright[1] > bright[0] + 0.05 * 3 and bright[0] > bright[2] + 0.03 * 3
        assert grad[2] > 2 * grad[0] and grad[2] > 2 * grad[1]

    def test_split_scene(self):
        img, mask = generate_split_scene("bedrock", "gravel", seed=1, height=60, width=81)
        assert (mask[:, :40] == 1).all() and (mask[:, 40:] == 2).all()
        assert img[:, :40].mean() > img[:, 40:].mean()
        h_img, h_mask = generate_scene(3, 40, 40, layout="halves")
        assert (h_mask[:, :20] == 0).all() and (h_mask[:, 20:] == 2).all()
        with pytest.raises(ValueError, match="not a synthetic class"):
            generate_split_scene("ice", "sand")
        with pytest.raises(ValueError, match="layout"):
            generate_scene(0, layout="stripes")


class TestFiles:
    def test_archive(self, tmp_path):
        pairs = make_synthetic_archive(tmp_path, 2, seed=4, size=(64, 96))
        assert [p.name for p in pairs[0]] == ["synth_s4_000_image.png", "synth_s4_000_mask.png"]
        img, mask = generate_scene(scene_seed(4, 0, 1), 64, 96)
        np.testing.assert_array_equal(np.array(Image.open(pairs[1][1])), mask)
        np.testing.assert_allclose(read_image(pairs[1][0]), img, atol=0.5 / 255 + 1e-6)

    def test_cells(self, synthetic_cells_dir):
        with open(synthetic_cells_dir / "manifest.csv") as fh:
            rows = list(csv.DictReader(fh))
        assert {"file", "label", "scene", "x", "y", "size"} <= set(rows[0])
        counts = {c: sum(r["label"] == c for r in rows) for c in ("sand", "bedrock", "gravel")}
        assert counts == {"sand": 40, "bedrock": 40, "gravel": 40}
        assert len({r["scene"] for r in rows}) >= 6
        # a cell is exactly the crop of its scene, and the scene's mask is pure there
        for r in rows[::37]:
            k = int(r["scene"].rsplit("_c", 1)[1])
            img, mask = generate_scene(scene_seed(0, 1, k), 500, 500)
            y, x, s = int(r["y"]), int(r["x"]), int(r["size"])
            cell = read_image(synthetic_cells_dir / r["file"])
            np.testing.assert_allclose(cell, img[y : y + s, x : x + s], atol=0.5 / 255 + 1e-6)
            assert (mask[y : y + s, x : x + s] == ("sand", "bedrock", "gravel").index(r["label"])).all()

    def test_seed_streams_differ(self):
        assert scene_seed(0, 0, 0) != scene_seed(0, 1, 0)
        assert scene_seed(0, 0, 1) == scene_seed(0, 0, 1)


def test_demo_step_quick(tmp_path):
    from asas_torch.config import Config
    from asas_torch.data.cells import load_cell_folder
    from asas_torch.demo import DemoContext
    from asas_torch.demo.steps import make_archive

    ctx = DemoContext(out=tmp_path, config=Config(), quick=True)
    make_archive(ctx)
    assert len(ctx.results.archive_images) == 4 == len(ctx.results.archive_masks)
    assert all(p.is_file() for p in ctx.results.archive_images)
    lc = load_cell_folder(ctx.results.cells_dir, classes=["sand", "bedrock", "gravel"])
    assert lc.counts() == {"sand": 40, "bedrock": 40, "gravel": 40}
    # cells are cut from other scenes than the archive's: no cell matches the
    # archive image at its own position
    archive = [read_image(p) for p in ctx.results.archive_images]
    with open(ctx.results.cells_dir / "manifest.csv") as fh:
        rows = list(csv.DictReader(fh))[::10]
    for r in rows:
        y, x, s = int(r["y"]), int(r["x"]), int(r["size"])
        cell = read_image(ctx.results.cells_dir / r["file"])
        assert all(np.abs(a[y : y + s, x : x + s] - cell).max() > 0.05 for a in archive)
