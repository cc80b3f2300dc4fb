"""Scenes: image + label mask into cells with majority labels and purity."""

import numpy as np
import pytest
import torch
from PIL import Image

from asas_torch.data.readers import ImageReadError
from asas_torch.data.scenes import cell_labels, load_scene, scene_cells


def _save(path, arr):
    Image.fromarray(np.asarray(arr, np.uint8)).save(path)
    return path


MASK = np.array(
    [
        [0, 0, 1, 1, 2, 2],
        [0, 1, 1, 1, 255, 2],
        [255, 255, 7, 3, 0, 0],
        [255, 255, 2, 3, 0, 1],
    ],
    np.uint8,
)


class TestSceneCells:
    def test_hand_case(self, tmp_path):
        img = np.arange(24, dtype=np.uint8).reshape(4, 6) * 10
        sc = load_scene(_save(tmp_path / "s_image.png", img), _save(tmp_path / "s_mask.png", MASK), cell_size=2)
        assert sc.cells.shape == (6, 1, 2, 2) and sc.grid_shape == (2, 3)
        assert sc.origins.tolist() == [[0, 0], [0, 2], [0, 4], [2, 0], [2, 2], [2, 4]]
        # cell 0: 0,0,0,1 -> sand 3/4; cell 1: all bedrock; cell 2: 2,2,2 (+255) -> gravel 3/3
        # cell 3: no labelled pixel; cell 4: 7,3,3 unlabelled, one 2 -> gravel 1/1; cell 5: 0,0,0,1
        assert sc.labels.tolist() == [0, 1, 2, -1, 2, 0]
        np.testing.assert_allclose(sc.purity.numpy(), [0.75, 1.0, 1.0, 0.0, 1.0, 0.75])
        np.testing.assert_allclose(sc.labelled_frac.numpy(), [1.0, 1.0, 0.75, 0.0, 0.25, 1.0])
        np.testing.assert_allclose(sc.cells[1, 0].numpy(), img[0:2, 2:4] / 255.0, rtol=1e-6)
        assert sc.image.shape == (4, 6) and sc.mask.shape == (4, 6)

    def test_min_purity_and_far_field(self):
        img = np.zeros((4, 6), np.float32)
        sc = scene_cells(img, MASK, cell_size=2, min_purity=0.9)
        assert sc.labels.tolist() == [1, 2, 2]
        assert sc.origins.tolist() == [[0, 2], [0, 4], [2, 2]]
        sc = scene_cells(img, MASK, cell_size=2, far_field_fraction=0.5)
        assert sc.origins.tolist() == [[2, 0], [2, 2], [2, 4]] and sc.row_offset == 2
        assert sc.labels.tolist() == [-1, 2, 0]

    def test_more_classes(self):
        sc = scene_cells(np.zeros((4, 6), np.float32), MASK, cell_size=2, classes=list("abcd"))
        assert sc.labels.tolist()[4] == 3  # value 3 is a class now: 3,3 beat a single 2

    def test_cell_labels_tie_goes_to_lower_index(self):
        labels, purity, _ = cell_labels(torch.tensor([[[[2, 1], [1, 2]]]]), 3)
        assert labels.tolist() == [1] and purity.tolist() == [0.5]

    def test_size_mismatch_names_both(self, tmp_path):
        ip = _save(tmp_path / "a_image.png", np.zeros((4, 6)))
        mp = _save(tmp_path / "a_mask.png", np.zeros((5, 6)))
        with pytest.raises(ValueError, match=r"a_mask\.png is 5x6 but image .*a_image\.png is 4x6"):
            load_scene(ip, mp, cell_size=2)

    def test_missing_and_colour_mask(self, tmp_path):
        ip = _save(tmp_path / "b_image.png", np.zeros((4, 6)))
        with pytest.raises(ImageReadError, match=r"none_mask\.png: mask file not found"):
            load_scene(ip, tmp_path / "none_mask.png")
        cp = _save(tmp_path / "c_mask.png", np.zeros((4, 6, 3)))
        with pytest.raises(ImageReadError, match=r"c_mask\.png: a label mask must have one channel"):
            load_scene(ip, cp, cell_size=2)

    def test_cell_larger_than_scene(self, tmp_path):
        ip = _save(tmp_path / "d_image.png", np.zeros((4, 6)))
        mp = _save(tmp_path / "d_mask.png", np.zeros((4, 6)))
        with pytest.raises(ValueError, match=r"d_image\.png.*cell size 50"):
            load_scene(ip, mp)

    def test_synthetic_scene_is_mostly_pure(self, synthetic_scene):
        image, mask = synthetic_scene
        sc = scene_cells(image, mask, cell_size=50)
        assert len(sc) == 100 and (sc.labels >= 0).all()
        assert float((sc.purity >= 0.9).float().mean()) > 0.5

    def test_real_mars_scene(self, mars_root):
        scenes = sorted((mars_root / "scenes").glob("*_image.png"))
        if not scenes:
            pytest.skip("no Mars scenes")
        ip = scenes[0]
        mp = ip.with_name(ip.name.replace("_image.png", "_mask.png"))
        sc = load_scene(ip, mp, cell_size=50, min_purity=0.9)
        assert len(sc) > 0 and sc.image.shape == sc.mask.shape
        r, c = sc.origins[0].tolist()
        block = sc.mask[r : r + 50, c : c + 50]
        k = int(sc.labels[0])
        inside = block[block < 3]
        assert np.mean(inside == k) == pytest.approx(float(sc.purity[0]), abs=1e-6)
