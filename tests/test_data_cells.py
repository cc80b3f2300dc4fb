"""Labelled-cell folders, per-group normalisation and the reference mean."""

import csv

import numpy as np
import pytest
import torch
from PIL import Image

from asas_torch.data.cells import (
    CellFolderError,
    LabelledCells,
    group_from_filename,
    load_cell_folder,
    normalize_cells_by_group,
    reference_mean_of,
)


def _png(path, value, size=(4, 4)):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full(size, value, np.uint8)).save(path)


class TestLoadCellFolder:
    def test_synthetic_folder(self, synthetic_cells_dir):
        lc = load_cell_folder(synthetic_cells_dir, classes=["sand", "bedrock", "gravel"])
        assert lc.cells.shape == (120, 1, 50, 50) and lc.cells.dtype == torch.float32
        assert lc.labels.dtype == torch.int64
        assert lc.counts() == {"sand": 40, "bedrock": 40, "gravel": 40}
        for f, lab in zip(lc.files, lc.labels.tolist()):
            assert f.split("/")[0] == lc.classes[lab]
        # groups come from manifest.csv's scene column
        with open(synthetic_cells_dir / "manifest.csv") as fh:
            scene_of = {r["file"]: r["scene"] for r in csv.DictReader(fh)}
        assert lc.groups == [scene_of[f] for f in lc.files]
        assert len(set(lc.groups)) >= 6
        torch.testing.assert_close(lc.intensities, lc.cells.mean(dim=(1, 2, 3)))

    def test_default_class_order_and_subset(self, tmp_path):
        _png(tmp_path / "zeta" / "a.png", 10)
        _png(tmp_path / "alpha" / "b.png", 20)
        _png(tmp_path / "alpha" / "c.png", 30)
        lc = load_cell_folder(tmp_path)
        assert lc.classes == ["alpha", "zeta"] and lc.labels.tolist() == [0, 0, 1]
        assert lc.files == ["alpha/b.png", "alpha/c.png", "zeta/a.png"]
        np.testing.assert_allclose(lc.intensities.numpy(), [20 / 255, 30 / 255, 10 / 255], rtol=1e-6)
        only = load_cell_folder(tmp_path, classes=["zeta"])
        assert only.classes == ["zeta"] and len(only) == 1 and only.labels.tolist() == [0]

    def test_groups_without_manifest(self, tmp_path):
        _png(tmp_path / "sand" / "ms_122_1_x0050_y0200_s50.png", 5)
        _png(tmp_path / "sand" / "ms_401_3_x0000_y0300_s50.png", 5)
        _png(tmp_path / "sand" / "other_cell.png", 5)
        lc = load_cell_folder(tmp_path, manifest=None)
        assert lc.groups == ["122_1", "401_3", "other_cell"]
        assert group_from_filename("ms_12_7_x0001_y0002_s100.png") == "12_7"

    def test_manifest_in_parent(self, tmp_path):
        _png(tmp_path / "cells" / "sand" / "x.png", 5)
        (tmp_path / "manifest.csv").write_text("file,label,scene\ncells/sand/x.png,sand,pano_9\n")
        assert load_cell_folder(tmp_path / "cells").groups == ["pano_9"]

    def test_missing_class_folder(self, tmp_path):
        _png(tmp_path / "sand" / "a.png", 1)
        with pytest.raises(CellFolderError, match=r"gravel.*no folder for class 'gravel'"):
            load_cell_folder(tmp_path, classes=["sand", "gravel"])

    def test_empty_class_folder(self, tmp_path):
        _png(tmp_path / "sand" / "a.png", 1)
        (tmp_path / "gravel").mkdir()
        (tmp_path / "gravel" / "notes.txt").write_text("x")
        with pytest.raises(CellFolderError, match=r"class 'gravel' has no images"):
            load_cell_folder(tmp_path, classes=["sand", "gravel"])

    def test_size_mismatch_names_file(self, tmp_path):
        _png(tmp_path / "sand" / "a.png", 1, (4, 4))
        _png(tmp_path / "sand" / "odd.png", 1, (5, 4))
        with pytest.raises(CellFolderError, match=r"odd\.png: cell is 5x4"):
            load_cell_folder(tmp_path)

    def test_missing_and_empty_root(self, tmp_path):
        with pytest.raises(CellFolderError, match="not found"):
            load_cell_folder(tmp_path / "nothing")
        with pytest.raises(CellFolderError, match="no class folders"):
            load_cell_folder(tmp_path)

    def test_unreadable_cell_names_file(self, tmp_path):
        _png(tmp_path / "sand" / "a.png", 1)
        (tmp_path / "sand" / "bad.png").write_bytes(b"not a png")
        with pytest.raises(ValueError, match=r"bad\.png"):
            load_cell_folder(tmp_path)

    def test_real_mars_cells(self, mars_root):
        lc = load_cell_folder(mars_root / "cells", classes=["big_rock"])
        assert lc.cells.shape[1:] == (1, 50, 50) and len(lc) > 0
        # manifest scenes agree with the scene encoded in the Mars file names
        assert lc.groups == [group_from_filename(f) for f in lc.files]


class TestGroupNormalisation:
    def _cells(self):
        # group a: cells of mean 0.2 and 0.4 (group mean 0.3); group b: mean 0.1
        vals = [0.2, 0.4, 0.1, 0.0]
        cells = torch.tensor(vals).view(4, 1, 1, 1).expand(4, 1, 2, 2).clone()
        return LabelledCells(
            cells=cells,
            labels=torch.tensor([0, 1, 0, 1]),
            classes=["sand", "bedrock"],
            files=["a1", "a2", "b1", "z1"],
            groups=["a", "a", "b", "z"],
            intensities=torch.tensor(vals),
        )

    def test_hand_case(self):
        lc = self._cells()
        out = normalize_cells_by_group(lc, 0.6)
        # group a scaled by 0.6 / 0.3 = 2; group b by 6; all-zero group z unchanged
        torch.testing.assert_close(out.intensities, torch.tensor([0.4, 0.8, 0.6, 0.0]))
        torch.testing.assert_close(out.cells[:, 0, 0, 0], out.intensities)
        assert not torch.isnan(out.cells).any()
        assert out.groups == lc.groups and out.files == lc.files
        # not per cell: the brightness ratio inside a group survives
        assert float(out.intensities[1] / out.intensities[0]) == pytest.approx(2.0)
        # the input is left alone
        torch.testing.assert_close(lc.intensities, torch.tensor([0.2, 0.4, 0.1, 0.0]))

    def test_tensor_form(self):
        lc = self._cells()
        t = normalize_cells_by_group(lc.cells, 0.6, groups=lc.groups)
        torch.testing.assert_close(t, normalize_cells_by_group(lc, 0.6).cells)
        with pytest.raises(ValueError, match="groups"):
            normalize_cells_by_group(lc.cells, 0.6)

    def test_reference_mean(self, synthetic_cells_dir):
        lc = load_cell_folder(synthetic_cells_dir)
        ref = reference_mean_of(lc)
        assert ref == pytest.approx(float(lc.cells.double().mean()))
        out = normalize_cells_by_group(lc, ref)
        for g in set(out.groups):
            idx = [i for i, x in enumerate(out.groups) if x == g]
            assert float(out.cells[idx].double().mean()) == pytest.approx(ref, rel=1e-5)
