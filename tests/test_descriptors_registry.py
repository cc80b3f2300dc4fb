"""Registry, streaming, batch independence, bad input and whole-image description for all descriptors."""

import numpy as np
import pytest
import torch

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
            assert isinstance(d, cls) and d.out_dim == (24 if name in ("hog", "gist") else 32)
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
            d(torch.rand(2, 1, 10, 10))
        assert d(torch.rand(0, 1, 50, 50)).shape == (0, d.out_dim)

    def test_errors_are_value_errors(self):
        assert issubclass(DescriptorInputError, ValueError)


class TestDescribeImage:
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

    @pytest.mark.parametrize("name", ["hog", "gist", "textons"])
    def test_mode_field_removed(self, name):
        # Issue 13 removed the whole-image mode: neither the module nor the
        # config takes a mode any more, and the config error names the field.
        cls = {"hog": HOG, "gist": GIST, "textons": Textons}[name]
        with pytest.raises(TypeError, match="mode"):
            cls(mode="cell")
        with pytest.raises(ConfigError, match="mode"):
            build_descriptor({"name": name, "mode": "cell"})
        assert "mode" not in DescriptorConfig.__dataclass_fields__
