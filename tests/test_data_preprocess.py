"""Preprocessing: far-field crop, intensity normalisation, tiling (hand-computed cases)."""

import numpy as np
import pytest
import torch

from asas_torch.config import PreprocessConfig
from asas_torch.data.preprocess import (
    Cells,
    crop_far_field,
    normalize_intensity,
    preprocess_image,
    preprocess_images,
    tile,
)


class TestCropFarField:
    def test_hand_case(self):
        a = np.arange(40, dtype=np.float32).reshape(10, 4)
        cropped, off = crop_far_field(a, 0.4)
        assert off == 4
        np.testing.assert_array_equal(cropped, a[4:])

    def test_thesis_frame(self):
        cropped, off = crop_far_field(np.zeros((500, 500)), 0.4)
        assert off == 200 and cropped.shape == (300, 500)

    def test_floor_rounding_and_zero(self):
        assert crop_far_field(np.zeros((7, 3)), 0.4)[1] == 2  # floor(2.8)
        c, off = crop_far_field(np.ones((5, 5)), 0.0)
        assert off == 0 and c.shape == (5, 5)

    def test_tensor_input(self):
        t = torch.arange(20.0).reshape(5, 4)
        c, off = crop_far_field(t, 0.4)
        assert isinstance(c, torch.Tensor) and off == 2
        assert torch.equal(c, t[2:])

    @pytest.mark.parametrize("fraction", [-0.1, 1.0, 1.5])
    def test_bad_fraction(self, fraction):
        with pytest.raises(ValueError, match="far_field_fraction"):
            crop_far_field(np.zeros((4, 4)), fraction)

    def test_not_2d(self):
        with pytest.raises(ValueError, match="2-D"):
            crop_far_field(np.zeros((4, 4, 3)), 0.4)


class TestNormalizeIntensity:
    def test_hand_case(self):
        out = normalize_intensity(np.array([[0.1, 0.3]], np.float32), 0.4)
        np.testing.assert_allclose(out, [[0.2, 0.6]], rtol=1e-6)
        assert out.dtype == np.float32

    def test_mean_matches_reference_and_ratios_kept(self):
        rng = np.random.default_rng(1)
        a = rng.uniform(0.1, 0.9, (30, 40)).astype(np.float32)
        out = normalize_intensity(a, 0.37)
        assert out.mean(dtype=np.float64) == pytest.approx(0.37, rel=1e-5)
        np.testing.assert_allclose(out / a, np.full_like(a, 0.37 / a.mean(dtype=np.float64)), rtol=1e-5)

    def test_zero_image_unchanged(self):
        z = np.zeros((4, 4), np.float32)
        out = normalize_intensity(z, 0.5)
        assert np.all(out == 0) and not np.isnan(out).any()
        assert out is not z
        tz = normalize_intensity(torch.zeros(3, 3), 0.5)
        assert torch.equal(tz, torch.zeros(3, 3))

    def test_tensor(self):
        t = torch.tensor([[0.2, 0.4], [0.6, 0.8]])
        out = normalize_intensity(t, 0.25)
        assert isinstance(out, torch.Tensor)
        torch.testing.assert_close(out, t * 0.5)

    def test_bad_reference(self):
        with pytest.raises(ValueError, match="reference_mean"):
            normalize_intensity(np.ones((2, 2)), float("nan"))


class TestTile:
    def test_shapes_origins_values(self):
        a = np.arange(35, dtype=np.float32).reshape(5, 7)
        c = tile(a, 2)
        assert isinstance(c, Cells)
        assert c.cells.shape == (6, 1, 2, 2) and c.cells.dtype == torch.float32
        assert c.grid_shape == [(2, 3)]
        assert c.origins.dtype == torch.int64
        assert c.origins.tolist() == [[0, 0], [0, 2], [0, 4], [2, 0], [2, 2], [2, 4]]
        for k, (r, col) in enumerate(c.origins.tolist()):
            np.testing.assert_array_equal(c.cells[k, 0].numpy(), a[r : r + 2, col : col + 2])
        # the dropped partial cells: row 4 and column 6 are in no cell
        assert 4 * 7 + 6 not in set(c.cells.flatten().int().tolist())
        assert c.image_index.tolist() == [0] * 6

    def test_row_offset_added(self):
        c = tile(np.zeros((4, 4), np.float32), 2, row_offsets=10)
        assert c.origins[:, 0].tolist() == [10, 10, 12, 12]

    def test_several_images(self):
        a = np.zeros((4, 6), np.float32)
        b = np.ones((6, 2), np.float32)
        c = tile([a, b], 2, row_offsets=[0, 3])
        assert c.grid_shape == [(2, 3), (3, 1)]
        assert c.image_index.tolist() == [0] * 6 + [1] * 3
        assert c.origins[6:].tolist() == [[3, 0], [5, 0], [7, 0]]
        assert float(c.cells[6:].min()) == 1.0 and float(c.cells[:6].max()) == 0.0

    def test_non_contiguous_tensor(self):
        t = torch.arange(64.0).reshape(8, 8).t()
        c = tile(t, 4)
        torch.testing.assert_close(c.cells[1, 0], t[0:4, 4:8])

    def test_cell_larger_than_image(self):
        with pytest.raises(ValueError, match=r"frame\.png.*cell size 60.*50x80"):
            tile(np.zeros((50, 80)), 60, names="frame.png")

    @pytest.mark.parametrize("size", [0, -3, 2.5])
    def test_bad_cell_size(self, size):
        with pytest.raises(ValueError, match="cell_size"):
            tile(np.zeros((4, 4)), size)


class TestPreprocessImage:
    def test_hand_case(self):
        a = np.arange(100, dtype=np.float32).reshape(10, 10) / 100
        cfg = PreprocessConfig(far_field_fraction=0.4, cell_size=3, intensity_normalization="image")
        c = preprocess_image(a, cfg, reference_mean=0.5)
        cropped = a[4:]
        expected = cropped * (0.5 / cropped.mean(dtype=np.float64))
        assert c.grid_shape == [(2, 3)]
        assert c.origins.tolist() == [[4, 0], [4, 3], [4, 6], [7, 0], [7, 3], [7, 6]]
        for k, (r, col) in enumerate(c.origins.tolist()):
            np.testing.assert_allclose(c.cells[k, 0].numpy(), expected[r - 4 : r - 1, col : col + 3], rtol=1e-5)

    def test_no_normalisation(self):
        a = np.full((6, 6), 0.2, np.float32)
        for cfg, ref in [(PreprocessConfig(0.0, 3, "none"), 0.5), (PreprocessConfig(0.0, 3, "image"), None)]:
            c = preprocess_image(a, cfg, ref)
            assert torch.allclose(c.cells, torch.full_like(c.cells, 0.2))

    def test_default_frame(self):
        cfg = PreprocessConfig(intensity_normalization="image")
        c = preprocess_image(np.full((500, 500), 0.3, np.float32), cfg, 0.6)
        assert c.cells.shape == (60, 1, 50, 50) and c.grid_shape == [(6, 10)]
        assert c.origins[0].tolist() == [200, 0] and c.origins[-1].tolist() == [450, 450]
        assert float(c.cells.mean()) == pytest.approx(0.6, rel=1e-5)

    def test_too_small_after_crop(self):
        cfg = PreprocessConfig(far_field_fraction=0.4, cell_size=50)
        with pytest.raises(ValueError, match=r"img\.png.*cell size 50.*48x100"):
            preprocess_image(np.zeros((80, 100), np.float32), cfg, name="img.png")

    def test_batch_of_images(self):
        cfg = PreprocessConfig(far_field_fraction=0.5, cell_size=2, intensity_normalization="none")
        c = preprocess_images([np.zeros((4, 4)), np.ones((8, 2))], cfg)
        assert c.image_index.tolist() == [0, 0, 1, 1]
        assert c.origins.tolist() == [[2, 0], [2, 2], [4, 0], [6, 0]]
        assert c.grid_shape == [(1, 2), (2, 1)]
