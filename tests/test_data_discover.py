"""Product discovery: folders / globs / files -> one entry per product
(PDS label twins dropped), sorted, de-duplicated, excluded folders skipped."""

import shutil

import numpy as np
import pytest
from PIL import Image

from asas_torch.data import ArchiveError as ExportedArchiveError
from asas_torch.data import find_images as exported_find_images
from asas_torch.data.discover import ArchiveError, drop_label_twins, find_images

MSL = ("NRB_701384494RAD_F0933408NCAM00200M1", "RLB_701384675RAS_F0933408RHAZ00337M1")
MER = ("1n579700548ffld2fcp1981l0m1", "1f581291004ednd2fcp1121r0m1")


def _png(path, h=20, w=30):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((h, w), 128, np.uint8)).save(path)
    return path


def _touch(path, text=""):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def volume(pds_root, tmp_path_factory):
    """The four real products (eight files) in a nested volume tree."""
    root = tmp_path_factory.mktemp("volume") / "vol"
    layout = {
        "msl/sol3423/ncam": MSL[0], "msl/sol3423/rhaz": MSL[1],
        "mer/sol5086": MER[0], "mer/sol5104": MER[1],
    }
    for folder, stem in layout.items():
        (root / folder).mkdir(parents=True)
        for f in pds_root.glob(stem + "*"):
            shutil.copy(f, root / folder / f.name)
    return root


def test_exported_from_data_package():
    assert exported_find_images is find_images
    assert ExportedArchiveError is ArchiveError


class TestRealVolume:
    def test_four_products_four_entries(self, volume):
        found = find_images([volume])
        assert len(list(volume.rglob("*.*"))) == 8
        # Sorted by path: mer/sol5086, mer/sol5104, msl/sol3423/ncam, .../rhaz.
        assert [p.name for p in found] == [
            "1n579700548ffld2fcp1981l0m1.img",
            "1f581291004ednd2fcp1121r0m1.img",
            "NRB_701384494RAD_F0933408NCAM00200M1.IMG",
            "RLB_701384675RAS_F0933408RHAZ00337M1.IMG",
        ]
        assert not any(p.name.lower().endswith(".lbl") for p in found)

    def test_glob_and_explicit_twins(self, volume):
        assert len(find_images([str(volume / "**" / "*")])) == 4
        ncam = volume / "msl/sol3423/ncam"
        both = find_images([ncam / (MSL[0] + ".LBL"), ncam / (MSL[0] + ".IMG")])
        assert [p.name for p in both] == [MSL[0] + ".IMG"]
        mer = volume / "mer/sol5086"
        both = find_images([mer / (MER[0] + ".img.lbl"), mer / (MER[0] + ".img")])
        assert [p.name for p in both] == [MER[0] + ".img"]

    def test_label_alone_is_kept(self, volume):
        label = volume / "mer/sol5086" / (MER[0] + ".img.lbl")
        assert find_images([label]) == [label]


class TestTwins:
    def test_pds3_mer_pds4_case_insensitive(self, tmp_path):
        _touch(tmp_path / "X.IMG")
        _touch(tmp_path / "X.LBL")
        _touch(tmp_path / "a.img")
        _touch(tmp_path / "A.LBL")  # case differs: still a twin
        _touch(tmp_path / "m.img")
        _touch(tmp_path / "m.IMG.LBL")
        _touch(tmp_path / "lone.LBL")  # no data file beside it: kept
        _touch(tmp_path / "z.xml", "<Product_Observational xmlns='http://pds.nasa.gov/pds4/pds/v1'/>")
        _touch(tmp_path / "z.IMG")  # the PDS4 label's data file beside it
        names = [p.name for p in find_images([tmp_path])]
        assert names == ["X.IMG", "a.img", "lone.LBL", "m.img", "z.xml"]

    def test_pds4_named_data_file_dropped(self, tmp_path):
        label = (
            "<?xml version='1.0'?>\n<Product_Observational xmlns='http://pds.nasa.gov/pds4/pds/v1'>"
            "<File_Area_Observational><File><file_name> frame_0001.img </file_name></File>"
            "</File_Area_Observational></Product_Observational>"
        )
        _touch(tmp_path / "frame_0001_label.xml", label)
        _touch(tmp_path / "frame_0001.img")
        _touch(tmp_path / "other.img")
        assert [p.name for p in find_images([tmp_path])] == ["frame_0001_label.xml", "other.img"]

    def test_non_pds_xml_sidecar_keeps_its_image(self, tmp_path):
        # A Pascal-VOC style annotation beside a PNG is not a PDS4 label.
        _png(tmp_path / "scene.png")
        _touch(tmp_path / "scene.xml", "<annotation><filename>scene.png</filename></annotation>")
        assert [p.name for p in find_images([tmp_path])] == ["scene.png", "scene.xml"]

    def test_twins_in_other_folders_are_not_twins(self, tmp_path):
        _touch(tmp_path / "a" / "X.IMG")
        _touch(tmp_path / "b" / "X.LBL")
        assert [p.parent.name + "/" + p.name for p in find_images([tmp_path])] == ["a/X.IMG", "b/X.LBL"]

    def test_drop_label_twins_keeps_order(self, tmp_path):
        paths = [_touch(tmp_path / n) for n in ("b.img", "b.img.lbl", "a.IMG", "a.lbl")]
        assert [p.name for p in drop_label_twins(paths)] == ["b.img", "a.IMG"]


class TestBehaviourKept:
    @pytest.fixture
    def archive(self, tmp_path):
        root = tmp_path / "arch"
        _png(root / "a.png")
        _png(root / "sub" / "b.png")
        (root / "sub" / "c_corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
        _png(root / "sub" / "deeper" / "d.tif")
        _png(root / ".hidden.png")
        (root / "readme.txt").write_text("not an image")
        return root

    def test_dir_glob_file_sorted_unique(self, archive):
        paths = find_images([archive])
        assert [p.name for p in paths] == ["a.png", "b.png", "c_corrupt.png", "d.tif"]
        assert [str(p) for p in paths] == sorted(str(p) for p in paths)
        both = find_images([archive, str(archive / "**" / "*.png"), archive / "a.png", archive.resolve()])
        assert len(both) == 4
        assert [p.name for p in find_images([str(archive / "sub" / "*.png")])] == ["b.png", "c_corrupt.png"]
        # Files are taken as given, whatever the suffix.
        assert find_images(archive / "readme.txt") == [archive / "readme.txt"]

    def test_paths_as_found(self, archive, monkeypatch):
        monkeypatch.chdir(archive.parent)
        assert [str(p) for p in find_images(["arch/sub"])] == ["arch/sub/b.png", "arch/sub/c_corrupt.png",
                                                              "arch/sub/deeper/d.tif"]

    def test_errors_name_input(self, tmp_path):
        with pytest.raises(ArchiveError, match=r"nothing_\*\.png: pattern matches no image files"):
            find_images([str(tmp_path / "nothing_*.png")])
        with pytest.raises(ArchiveError, match=r"missing\.png: no such file or folder"):
            find_images([tmp_path / "missing.png"])
        (tmp_path / "empty").mkdir()
        with pytest.raises(ArchiveError, match=r"empty: folder holds no images \(looked for \.png"):
            find_images([tmp_path / "empty"])


class TestExclude:
    @pytest.fixture
    def tree(self, tmp_path):
        _png(tmp_path / "in" / "a.png")
        _png(tmp_path / "in" / "out" / "overlays" / "a_overlay.png")
        _png(tmp_path / "in" / "out" / "b.png")
        return tmp_path / "in"

    def test_folder_glob_and_file(self, tree):
        out = tree / "out"
        assert len(find_images([tree])) == 3
        assert [p.name for p in find_images([tree], exclude=[out])] == ["a.png"]
        assert [p.name for p in find_images([str(tree / "**" / "*.png")], exclude=[str(out)])] == ["a.png"]
        assert find_images([tree / "a.png", out / "b.png"], exclude=[out]) == [tree / "a.png"]

    def test_exclude_by_other_spelling(self, tree, monkeypatch):
        monkeypatch.chdir(tree)
        assert [p.name for p in find_images([tree.resolve()], exclude=["out"])] == ["a.png"]

    def test_only_excluded_contents_is_an_error(self, tree):
        with pytest.raises(ArchiveError, match=r"out: folder holds no images outside the excluded folders"):
            find_images([tree / "out"], exclude=[tree / "out"])
