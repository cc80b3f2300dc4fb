"""The public cell-folder Dataset: ImageFolder semantics (class order,
``class_to_idx``, ``samples``, ``targets``, transforms), the manifest's
groups, sols and columns, and the same tensors as ``load_cell_folder``."""

import csv
from collections import Counter

import numpy as np
import pytest
import torch
from PIL import Image

from asas_torch.data.cells import LabelledCells, load_cell_folder
from asas_torch.data.dataset import CellFolder, CellFolderError


def _png(path, pixels):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(pixels, np.uint8)).save(path)
    return np.asarray(pixels, np.float32) / 255


@pytest.fixture
def folder(tmp_path):
    """bedrock: 2 cells, sand: 3 (one not in the manifest, Mars-style name),
    a hidden folder and a text file that are not cells; a manifest with
    scene, sol and camera columns."""
    rng = np.random.default_rng(0)
    root = tmp_path / "cells"
    pixels = {}
    names = {"sand": ["a.png", "b.png", "ms_77_2_x0000_y0050_s6.png"], "bedrock": ["c.png", "d.png"]}
    for cls, files in names.items():
        for f in files:
            pixels[f"{cls}/{f}"] = _png(root / cls / f, rng.integers(0, 256, (6, 6)))
    _png(root / ".hidden" / "e.png", np.zeros((6, 6)))
    (root / "sand" / "notes.txt").write_text("not a cell")
    rows = [("cells/sand/a.png", "p1", "12", "NAVCAM"), ("cells/sand/b.png", "p2", "30", "MASTCAM"),
            ("cells/bedrock/c.png", "p1", "12", "NAVCAM"), ("cells/bedrock/d.png", "p3", "", "NAVCAM")]
    with open(tmp_path / "manifest.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["file", "scene", "sol", "camera"])
        w.writerows(rows)
    return root, pixels


def test_imagefolder_semantics_and_manifest_groups(folder):
    root, pixels = folder
    ds = CellFolder(root)
    assert ds.classes == ["bedrock", "sand"] and ds.class_to_idx == {"bedrock": 0, "sand": 1}
    want_files = ["bedrock/c.png", "bedrock/d.png", "sand/a.png", "sand/b.png", "sand/ms_77_2_x0000_y0050_s6.png"]
    assert ds.files == want_files and len(ds) == 5
    assert ds.samples == [(root / f, 0 if f.startswith("bedrock") else 1) for f in want_files]
    assert ds.targets == [0, 0, 1, 1, 1] and ds.counts() == {"bedrock": 2, "sand": 3}
    assert ds.manifest == root.parent / "manifest.csv"
    # The manifest's scene, else the Mars name's <sol>_<n>; its sol, else the name's, else None.
    assert ds.groups == ["p1", "p3", "p1", "p2", "77_2"]
    assert ds.sols == [12, None, 12, 30, 77]
    assert ds.meta["camera"] == ["NAVCAM", "NAVCAM", "NAVCAM", "MASTCAM", ""]
    assert list(ds.meta) == ["file", "scene", "sol", "camera"]
    for i, f in enumerate(want_files):
        cell, label = ds[i]
        assert cell.shape == (1, 6, 6) and cell.dtype == torch.float32 and label == ds.targets[i]
        np.testing.assert_array_equal(cell[0].numpy(), pixels[f])  # 8-bit / 255, as PIL reads it


def test_given_classes_set_the_label_order_and_transforms_apply(folder):
    root, pixels = folder
    ds = CellFolder(root, classes=["sand", "bedrock"], manifest=None, transform=lambda c: 1 - c,
                    target_transform=lambda y: y + 10)
    assert ds.class_to_idx == {"sand": 0, "bedrock": 1} and ds.files[0] == "sand/a.png"
    cell, label = ds[0]
    np.testing.assert_allclose(cell[0].numpy(), 1 - pixels["sand/a.png"], atol=1e-7)
    assert label == 10
    assert ds.groups[:3] == ["a", "b", "77_2"] and ds.meta == {} and ds.manifest is None
    only = CellFolder(root, classes=["bedrock"])
    assert only.targets == [0, 0] and only.groups == ["p1", "p3"]


def test_the_same_tensors_as_load_cell_folder(folder):
    root, _ = folder
    ds = CellFolder(root)
    lc = load_cell_folder(root)
    loader = torch.utils.data.DataLoader(ds, batch_size=2)
    cells = torch.cat([x for x, _ in loader])
    labels = torch.cat([y for _, y in loader])
    assert torch.equal(cells, lc.cells) and torch.equal(labels, lc.labels)
    assert (lc.classes, lc.files, lc.groups, lc.sols) == (ds.classes, ds.files, ds.groups, ds.sols)
    part = ds.subset([4, 0, 2])
    assert part.files == [ds.files[i] for i in (4, 0, 2)] and part.sols == [77, 12, 12]
    assert part.meta["scene"] == ["", "p1", "p1"] and part.groups == ["77_2", "p1", "p1"]
    sub = LabelledCells.from_folder(part)
    ref = lc.subset(torch.tensor([4, 0, 2]))
    assert torch.equal(sub.cells, ref.cells) and sub.groups == ref.groups and sub.sols == ref.sols
    mask = ds.subset(np.array(ds.targets) == 1)
    assert mask.files == ds.files[2:] and mask.classes == ds.classes and len(ds) == 5


def test_missing_and_empty_classes(folder, tmp_path):
    root, _ = folder
    with pytest.raises(CellFolderError, match="no folder for class 'gravel'; folders present: .hidden, bedrock"):
        CellFolder(root, classes=["sand", "gravel"])
    (root / "soil").mkdir()
    with pytest.raises(CellFolderError, match="class 'soil' has no images"):
        CellFolder(root, classes=["soil"])
    ds = CellFolder(root, classes=["gravel", "sand", "soil"], allow_empty=True)
    assert ds.targets == [1, 1, 1] and ds.counts() == {"gravel": 0, "sand": 3, "soil": 0}
    with pytest.raises(CellFolderError, match="none of the classes gravel, soil has a folder with images"):
        CellFolder(root, classes=["gravel", "soil"], allow_empty=True)
    with pytest.raises(CellFolderError, match="duplicate class names"):
        CellFolder(root, classes=["sand", "sand"])
    with pytest.raises(CellFolderError, match="cell folder not found"):
        CellFolder(tmp_path / "nowhere")
    bad = tmp_path / "bad_manifest.csv"
    bad.write_text("path,label\nx,y\n")
    with pytest.raises(CellFolderError, match="needs 'file' and 'scene' columns; found path, label"):
        CellFolder(root, classes=["sand"], manifest=bad)


def test_real_mars_cells_match_the_manifest(mars_root):
    ds = CellFolder(mars_root / "cells")
    with open(mars_root / "manifest.csv", newline="") as fh:
        # The manifest also lists the other cell folders beside cells/ (cells100/).
        rows = {r["file"]: r for r in csv.DictReader(fh) if r["file"].startswith("cells/")}
    counts = Counter(r["label"] for r in rows.values())
    assert ds.counts() == {c: counts[c] for c in ds.classes}
    files = ["cells/" + f for f in ds.files]
    assert ds.groups == [rows[f]["scene"] for f in files]
    assert ds.sols == [int(rows[f]["sol"]) for f in files]
    assert ds.meta["camera"] == [rows[f]["camera"] for f in files]
    cell, label = ds[len(ds) // 2]
    assert cell.shape == (1, 50, 50) and 0 <= float(cell.min()) <= float(cell.max()) <= 1
    assert ds.classes[label] == rows[files[len(ds) // 2]]["label"]
