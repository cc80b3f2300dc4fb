"""The fused descriptor (asas_torch/descriptors/fused.py): HOG, GIST and
Textons side by side with per-block scaling learned on training cells."""

import math

import pytest
import torch

from asas_torch.descriptors import GIST, HOG, NotFittedError, build_descriptor
from asas_torch.descriptors.fused import Fused


@pytest.fixture(scope="module")
def cells():
    g = torch.Generator().manual_seed(0)
    return torch.rand(24, 1, 50, 50, generator=g)


class TestFused:
    def test_smoke_and_cardinality(self, cells):
        d = Fused(["hog", "gist"]).fit(cells)
        assert d.out_dim == 48 and d(cells[:3]).shape == (3, 48)
        assert d(cells[:0]).shape == (0, 48)

    def test_blocks_are_the_standardised_single_descriptors(self, cells):
        d = Fused(["hog", "gist"]).fit(cells)
        out = d(cells)
        for raw, sl in ((HOG()(cells), slice(0, 24)), (GIST()(cells), slice(24, 48))):
            mu, sd = raw.mean(0), raw.std(0)
            ref = (raw - mu) / sd / math.sqrt(24)
            torch.testing.assert_close(out[:, sl], ref, rtol=1e-4, atol=1e-5)
        # Each block carries the same total variance on the training cells: 1.
        for sl in (slice(0, 24), slice(24, 48)):
            assert out[:, sl].var(0).sum().item() == pytest.approx(1.0, rel=1e-4)

    def test_textons_part_is_fitted_with_the_fusion(self, cells):
        d = build_descriptor({"name": "fused", "parts": ["hog", "textons"], "n_textons": 4, "kmeans_iters": 5})
        assert not d.is_fitted
        with pytest.raises(NotFittedError, match="fit"):
            d(cells)
        d.fit(cells)
        assert d.is_fitted and d(cells).shape == (24, 28)

    def test_config_round_trip_and_state_dict(self, cells):
        d = build_descriptor({"name": "fused", "parts": ["hog", "gist"]}).fit(cells)
        assert d.config.name == "fused" and d.config.parts == ["hog", "gist"]
        e = build_descriptor(d.config)
        e.load_state_dict(d.state_dict())
        torch.testing.assert_close(e(cells), d(cells))

    def test_exceptions(self, cells):
        with pytest.raises(ValueError, match="allowed: hog, gist, textons"):
            Fused(["hog", "sift"])
        with pytest.raises(ValueError, match="at most once"):
            Fused(["hog", "hog"])
        with pytest.raises(ValueError, match="at least one"):
            Fused([])
        with pytest.raises(ValueError, match="two training cells"):
            Fused(["hog"]).fit(cells[:1])

    def test_non_contiguous_input(self, cells):
        d = Fused(["hog"]).fit(cells)
        t = cells.transpose(2, 3)
        torch.testing.assert_close(d(t), d(t.contiguous()))

    def test_yaml_file_builds(self):
        from pathlib import Path

        root = Path(__file__).resolve().parents[1]
        d = build_descriptor(root / "configs" / "descriptors" / "fused.yaml")
        assert isinstance(d, Fused) and d.parts == ["hog", "gist", "textons"]
