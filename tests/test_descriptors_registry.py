"""Registry, streaming, batch independence, bad input and dense mode for all descriptors."""

import numpy as np
import pytest
import torch
from scipy.signal import fftconvolve

from asas_torch.config import ConfigError, DescriptorConfig
from asas_torch.descriptors import (
    GIST,
    HOG,
    DescriptorInputError,
    Textons,
    build_descriptor,
    describe,
    tile_cells,
)
from asas_torch.descriptors.filters import gabor_bank, mr8_bank


def textured(n, size=50, seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(float)
    img = np.zeros((n, size, size))
    for i in range(n):
        for _ in range(3):
            a, f, ph = rng.uniform(0, np.pi), rng.uniform(0.03, 0.3), rng.uniform(0, 2 * np.pi)
            img[i] += rng.uniform(0.2, 1) * np.sin(2 * np.pi * f * (x * np.cos(a) + y * np.sin(a)) + ph)
        img[i] += 0.3 * rng.standard_normal((size, size))
        img[i] = (img[i] - img[i].min()) / (img[i].max() - img[i].min())
    return torch.from_numpy(img).float()[:, None]


@pytest.fixture(scope="module")
def descriptors():
    tex = Textons(n_textons=8).fit(textured(4, seed=9))
    return {"hog": HOG(), "gist": GIST(), "textons": tex}


class TestRegistry:
    def test_from_config_dict_and_yaml(self, tmp_path):
        d = build_descriptor(DescriptorConfig(name="gist", ri="global", wavelength="8"))
        assert isinstance(d, GIST) and d.ri == "global" and d.wavelength == "8"
        d = build_descriptor({"name": "hog", "normalize": "l2", "resize": "0.5/sigma"})
        assert isinstance(d, HOG) and d.normalize == "l2" and d.resize == "0.5/sigma"
        f = tmp_path / "t.yaml"
        f.write_text("name: textons\nn_textons: 16\nseed: 3\n")
        d = build_descriptor(f)
        assert isinstance(d, Textons) and d.out_dim == 16 and d.seed == 3
        whole = tmp_path / "whole.yaml"
        whole.write_text("descriptor:\n  name: gist\n  ri: none\n")
        assert build_descriptor(str(whole)).ri == "none"
        assert isinstance(build_descriptor(), HOG)

    def test_shipped_configs(self):
        from pathlib import Path

        root = Path(__file__).resolve().parents[1] / "configs" / "descriptors"
        for name, cls in [("hog", HOG), ("gist", GIST), ("textons", Textons)]:
            d = build_descriptor(root / f"{name}.yaml")
            assert isinstance(d, cls) and d.out_dim == 32
            assert d.config == build_descriptor(d.config).config

    def test_config_round_trip_same_numbers(self, descriptors):
        x = textured(3, seed=1)
        for name in ("hog", "gist"):
            d = descriptors[name]
            assert torch.equal(build_descriptor(d.config)(x), d(x))

    def test_bad_config(self, tmp_path):
        with pytest.raises(ConfigError, match="sigma.*unknown key|unknown key.*sigma"):
            build_descriptor({"name": "hog", "sigma": 2})
        with pytest.raises(ConfigError, match="ri.*'twice'"):
            build_descriptor({"ri": "twice"})
        with pytest.raises(ConfigError, match="config file not found"):
            build_descriptor(tmp_path / "missing.yaml")
        with pytest.raises(TypeError, match="expected a DescriptorConfig"):
            build_descriptor(42)


class TestBatchIndependence:
    @pytest.mark.parametrize("name", ["hog", "gist", "textons"])
    def test_batch_and_chunk_independent(self, descriptors, name):
        d = descriptors[name]
        x = textured(7, seed=2)
        full = d(x)
        alone = torch.cat([d(x[i : i + 1]) for i in range(7)])
        assert torch.allclose(full, alone, rtol=1e-5, atol=1e-7)
        shuffled = d(x.flip(0)).flip(0)
        assert torch.allclose(full, shuffled, rtol=1e-5, atol=1e-7)
        for chunk in (1, 3, 5):
            assert torch.allclose(describe(d, x, chunk_size=chunk), full, rtol=1e-5, atol=1e-7)
        stream = describe(d, (x[i : i + 2] for i in range(0, 7, 2)), chunk_size=4)
        assert torch.allclose(stream, full, rtol=1e-5, atol=1e-7)


class TestMemoryBatches:
    def test_slices_cover_in_order_within_budget(self):
        from asas_torch.descriptors.batching import batch_size, memory_batches

        for n, per, budget in [(10, 4, 12), (7, 5, 100), (5, 50, 10), (1, 1, 1)]:
            parts = list(memory_batches(n, per, budget))
            assert [i for sl in parts for i in range(n)[sl]] == list(range(n))
            sizes = [sl.stop - sl.start for sl in parts]
            assert all(s == batch_size(per, budget) for s in sizes[:-1]) and 1 <= sizes[-1] <= sizes[0]
            assert sizes[0] == min(n, max(1, budget // per)) and (sizes[0] == 1 or sizes[0] * per <= budget)
        assert list(memory_batches(0, 8, 64)) == []

    def test_bad_sizes(self):
        from asas_torch.descriptors.batching import memory_batches

        with pytest.raises(ValueError, match="bytes_per_item: expected a positive byte count, got 0"):
            list(memory_batches(3, 0, 10))
        with pytest.raises(ValueError, match="budget: expected a positive byte count, got -1"):
            list(memory_batches(3, 4, -1))


class TestBadInput:
    @pytest.mark.parametrize("name", ["hog", "gist", "textons"])
    def test_errors(self, descriptors, name):
        d = descriptors[name]
        with pytest.raises(DescriptorInputError, match=r"shape \(B, 1, h, w\).*got shape \(2, 50, 50\)"):
            d(torch.rand(2, 50, 50))
        with pytest.raises(DescriptorInputError, match=r"got shape \(2, 3, 50, 50\)"):
            d(torch.rand(2, 3, 50, 50))
        with pytest.raises(DescriptorInputError, match="must be float.*torch.uint8"):
            d(torch.zeros(2, 1, 50, 50, dtype=torch.uint8))
        with pytest.raises(DescriptorInputError, match="torch.Tensor"):
            d(np.zeros((2, 1, 50, 50), np.float32))
        bad = torch.rand(4, 1, 50, 50)
        bad[2, 0, 3, 3] = float("nan")
        with pytest.raises(DescriptorInputError, match=r"NaN or inf.*\[2\]"):
            d(bad)
        bad[2, 0, 3, 3] = float("inf")
        with pytest.raises(DescriptorInputError, match="NaN or inf"):
            d(bad)
        with pytest.raises(DescriptorInputError, match="smaller than the largest filter support"):
            d(torch.rand(2, 1, 12, 12))
        assert d(torch.rand(0, 1, 50, 50)).shape == (0, d.out_dim)

    def test_errors_are_value_errors(self):
        assert issubclass(DescriptorInputError, ValueError)


class TestDense:
    def test_tile_cells_order(self):
        img = torch.arange(2 * 4 * 6, dtype=torch.float32).reshape(2, 1, 4, 6)
        cells, (rows, cols) = tile_cells(img, 2)
        assert (rows, cols) == (2, 3) and cells.shape == (12, 1, 2, 2)
        assert torch.equal(cells[4], img[0, :, 2:4, 2:4]) and torch.equal(cells[6], img[1, :, 0:2, 0:2])

    @pytest.mark.parametrize("name", ["hog", "gist", "textons"])
    def test_cell_mode_equals_tiles(self, descriptors, name):
        d = descriptors[name]
        img = torch.rand(1, 1, 110, 160)
        out = d.describe_image(img, 50)
        cells, _ = tile_cells(img, 50)
        assert out.shape == (1, 2, 3, d.out_dim)
        assert torch.allclose(out.reshape(-1, d.out_dim), d(cells), rtol=1e-5, atol=1e-7)

    def test_dense_gist_matches_reference(self):
        # 170 x 330 px: 3 x 6 full cells of 50, a partial strip at the right and
        # bottom (real neighbours of the last cells), and several halo tiles.
        img = textured(1, size=330, seed=3)[:, :, :170]
        d = GIST(ri="none", mode="dense")
        ours = d.describe_image(img, 50)[0].numpy()  # (3, 6, 32)
        assert ours.shape == (3, 6, 32)
        im = img[0, 0].double().numpy()
        for s_i, bank in enumerate(gabor_bank((1.0, 2.0, 4.0, 6.0), 8, "2sigma")):
            r = bank.shape[-1] // 2
            padded = np.pad(im, r, mode="reflect")
            for j, k in enumerate(bank):
                mag = np.abs(fftconvolve(padded, k[::-1, ::-1], mode="valid"))[:150, :300]
                ref = mag.reshape(3, 50, 6, 50).mean(axis=(1, 3))
                np.testing.assert_allclose(ours[:, :, s_i * 8 + j], ref, rtol=1e-4)
        # dense differs from per-cell filtering at cell borders
        per_cell = GIST(ri="none").describe_image(img, 50)[0].numpy()
        assert np.abs(per_cell - ours).max() > 1e-4

    def test_dense_textons_matches_reference(self, descriptors):
        t = descriptors["textons"]
        dense = Textons(n_textons=8, mode="dense")
        dense.load_state_dict(t.state_dict())
        img = textured(1, size=260, seed=4)[:, :, :110]  # 2 x 5 cells, two halo tiles
        ours = dense.describe_image(img.double(), 50)[0].numpy()
        assert ours.shape == (2, 5, 8)
        im = img[0, 0].double().numpy()
        bank = mr8_bank()
        padded = np.pad(im, 24, mode="reflect")
        resp = np.stack([fftconvolve(padded, k[::-1, ::-1], mode="valid") for k in bank])
        hh, ww = im.shape
        mr = np.concatenate(
            [resp[36:38], np.abs(resp[:18]).reshape(3, 6, hh, ww).max(1), np.abs(resp[18:36]).reshape(3, 6, hh, ww).max(1)]
        )
        c = t.textons.double().numpy()
        label = np.linalg.norm(mr.reshape(8, -1).T[:, None] - c[None], axis=-1).argmin(1).reshape(hh, ww)
        for i in range(2):
            for j in range(5):
                blk = label[50 * i : 50 * (i + 1), 50 * j : 50 * (j + 1)]
                np.testing.assert_allclose(ours[i, j], np.bincount(blk.ravel(), minlength=8) / 2500, atol=1e-12)
        assert np.allclose(ours.sum(-1), 1)
