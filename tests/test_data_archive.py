"""Archive discovery and the streaming loader (batching, workers, skipping corrupt files)."""

import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from asas_torch.config import PreprocessConfig
from asas_torch.data.archive import ArchiveError, ArchiveLoader, find_images
from asas_torch.data.preprocess import preprocess_image
from asas_torch.data.readers import read_image

CFG = PreprocessConfig(far_field_fraction=0.4, cell_size=10, intensity_normalization="image")


def _img(path, h, w, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    a = np.random.default_rng(seed).integers(1, 256, (h, w), dtype=np.uint8)
    Image.fromarray(a).save(path)
    return path


@pytest.fixture
def archive(tmp_path):
    root = tmp_path / "arch"
    _img(root / "a.png", 50, 40, 0)  # cropped 30x40 -> 3x4 = 12 cells
    _img(root / "sub" / "b.png", 34, 25, 1)  # crop 13 -> 21x25 -> 2x2 = 4 cells
    (root / "sub" / "c_corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    _img(root / "sub" / "deeper" / "d.tif", 30, 30, 2)  # crop 12 -> 18x30 -> 1x3 = 3 cells
    _img(root / "tiny.png", 12, 12, 3)  # crop 4 -> 8x12: no cell fits
    (root / "readme.txt").write_text("not an image")
    return root


class TestFindImages:
    def test_dir_glob_file_sorted_unique(self, archive):
        names = [p.name for p in find_images([archive])]
        assert names == ["a.png", "b.png", "c_corrupt.png", "d.tif", "tiny.png"]
        paths = find_images([archive])
        assert [str(p) for p in paths] == sorted(str(p) for p in paths)
        both = find_images([archive, str(archive / "**" / "*.png"), archive / "a.png"])
        assert len(both) == 5  # no duplicates
        assert [p.name for p in find_images([str(archive / "sub" / "*.png")])] == ["b.png", "c_corrupt.png"]

    def test_errors_name_input(self, tmp_path):
        with pytest.raises(ArchiveError, match=r"nothing_\*\.png: pattern matches no image files"):
            find_images([str(tmp_path / "nothing_*.png")])
        with pytest.raises(ArchiveError, match=r"missing\.png: no such file"):
            find_images([tmp_path / "missing.png"])
        (tmp_path / "empty").mkdir()
        with pytest.raises(ArchiveError, match=r"empty: folder holds no images"):
            find_images([tmp_path / "empty"])

    def test_pds_label_twin_dropped(self, tmp_path):
        (tmp_path / "x.IMG").write_bytes(b"")
        (tmp_path / "x.LBL").write_text("")
        (tmp_path / "y.xml").write_text("")
        assert [p.name for p in find_images([tmp_path])] == ["x.IMG", "y.xml"]


class TestArchiveLoader:
    def _expected(self, loader, ref):
        out = {}
        for i, p in enumerate(loader.paths):
            try:
                out[i] = preprocess_image(read_image(p), CFG, ref)
            except ValueError:
                pass
        return out

    @pytest.mark.parametrize("num_workers", [0, 2])
    def test_batches_match_per_image_preprocessing(self, archive, num_workers):
        loader = ArchiveLoader([archive], CFG, reference_mean=0.3, batch_cells=5, num_workers=num_workers)
        with pytest.warns(UserWarning) as rec:
            batches = list(loader)
        messages = " ".join(str(w.message) for w in rec)
        assert "c_corrupt.png" in messages and "tiny.png" in messages
        skipped = {p.name: reason for p, reason in loader.skipped}
        assert set(skipped) == {"c_corrupt.png", "tiny.png"}
        assert "cannot decode" in skipped["c_corrupt.png"] and "cell size 10" in skipped["tiny.png"]

        assert [len(b) for b in batches] == [5, 5, 5, 4]  # 12 + 4 + 3 cells
        cells = torch.cat([b.cells for b in batches])
        origins = torch.cat([b.origins for b in batches])
        ids = torch.cat([b.image_ids for b in batches])
        expected = self._expected(loader, 0.3)
        assert sorted(set(ids.tolist())) == sorted(expected)
        for i, ref in expected.items():
            sel = ids == i
            torch.testing.assert_close(cells[sel], ref.cells)
            assert torch.equal(origins[sel], ref.origins)
        # each image is reported once, in the batch holding its last cell
        done = [(k, info) for k, b in enumerate(batches) for info in b.completed]
        assert sorted(info.image_id for _, info in done) == sorted(expected)
        for k, info in done:
            assert info.image_id in batches[k].image_ids.tolist()
            later = torch.cat([b.image_ids for b in batches[k + 1 :]]) if k + 1 < len(batches) else torch.zeros(0)
            assert info.image_id not in later.tolist()
            assert info.grid_shape == expected[info.image_id].grid_shape[0]
            assert info.n_cells == len(expected[info.image_id])
        a_info = next(info for _, info in done if info.path.name == "a.png")
        assert a_info.shape == (50, 40) and a_info.row_offset == 20 and a_info.grid_shape == (3, 4)

    def test_iter_images_and_no_warning_when_clean(self, tmp_path):
        _img(tmp_path / "p.png", 40, 40, 5)
        _img(tmp_path / "q.png", 40, 20, 6)
        loader = ArchiveLoader([tmp_path], CFG, batch_cells=3)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            items = list(loader.iter_images())
        assert [info.path.name for info, _, _ in items] == ["p.png", "q.png"]
        assert [c.shape[0] for _, c, _ in items] == [8, 4]
        torch.testing.assert_close(items[1][1], preprocess_image(read_image(tmp_path / "q.png"), CFG).cells)
        assert loader.skipped == []

    def test_bad_arguments(self, archive):
        with pytest.raises(ValueError, match="batch_cells"):
            ArchiveLoader([archive], CFG, batch_cells=0)
        with pytest.raises(ArchiveError, match="no such file"):
            ArchiveLoader([archive / "zzz.png"], CFG)
