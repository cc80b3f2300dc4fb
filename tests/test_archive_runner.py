"""The archive runner (`asas classify`): one job per output folder, Parquet
parts that are complete or absent, resume by resolved path that never counts
a product twice, every runner (in process, worker pool) giving the same rows."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

from _libraries import small_library
from asas_torch.archive import CELL_SCHEMA, classify_archive, classify_products, run_settings
from asas_torch.archive.engine import ArchiveSettings, engine_for
from asas_torch.archive.writers import done_keys, part_files, part_infos, read_cells
from asas_torch.cli import main
from asas_torch.config import Config
from asas_torch.data.discover import ArchiveError


@pytest.fixture(scope="module")
def library():
    return small_library(Config())


@pytest.fixture(scope="module")
def library_file(library, tmp_path_factory):
    return library.save(tmp_path_factory.mktemp("lib") / "small.pt")


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Three 300x300 synthetic scenes (3x6 = 18 cells each below the far
    field) and one corrupt PNG."""
    from asas_torch.data.synthetic import make_synthetic_archive

    root = tmp_path_factory.mktemp("archive")
    pairs = make_synthetic_archive(root / "src", 3, seed=5, size=(300, 300))
    imgs = root / "images"
    imgs.mkdir()
    for img, _ in pairs:
        shutil.copyfile(img, imgs / img.name)
    (imgs / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    return imgs


def _rows(out):
    t = read_cells(out).to_pandas()
    return sorted(map(tuple, t[["path", "row", "col", "label", "confidence"]].astype(str).values.tolist()))


def _run(archive, library, out, **kw):
    with pytest.warns(UserWarning, match="corrupt.png"):
        return classify_archive(archive, library, out, progress=False, **kw)


def test_cli_classifies_skips_corrupt_and_resumes(library_file, archive, tmp_path):
    out = tmp_path / "cls"
    with pytest.warns(UserWarning, match="corrupt.png"):
        assert main(["classify", str(archive), "--library", str(library_file), "--out", str(out), "--workers", "0",
                     "--partition-size", "1"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert (s["images"], s["cells"], s["run"]["images"], s["run"]["partitions"]) == (3, 54, 3, 4)
    assert [k["path"].endswith("corrupt.png") for k in s["skipped"]] == [True]
    assert "cannot decode" in s["skipped"][0]["reason"]
    assert "corrupt.png" in (out / "skipped.csv").read_text()
    assert abs(sum(s["class_share"].values()) - 1.0) < 1e-6 and sum(s["class_counts"].values()) == 54
    parts = part_files(out)
    assert len(parts) == 3 and len(list((out / "overlays").glob("*.png"))) == 3
    rows = _rows(out)
    assert len(rows) == 54 and {r[3] for r in rows} <= {"sand", "bedrock", "gravel"}
    assert all(0.0 < float(r[4]) <= 1.0 for r in rows)
    # The resolved config is saved beside the outputs and loads back.
    from asas_torch.config import load_config

    assert load_config(out / "config.yaml").classifier.k == Config().classifier.k

    # An interrupted run: one part lost, a temporary file left behind.
    parts[1].unlink()
    (out / "cells" / ".part-x.parquet.123.tmp").write_bytes(b"half a file")
    with pytest.warns(UserWarning, match="corrupt.png"):
        assert main(["classify", str(archive), "--library", str(library_file), "--out", str(out), "--workers", "0",
                     "--partition-size", "1"]) == 0
    again = json.loads((out / "summary.json").read_text())
    assert (again["run"]["images"], again["already_done"], again["images"], again["cells"]) == (1, 2, 3, 54)
    assert not list((out / "cells").glob("*.tmp"))
    assert _rows(out) == rows


def test_runners_and_batchings_give_the_same_rows(library, archive, tmp_path):
    a = _run(archive, library, tmp_path / "a")
    b = _run(archive, library, tmp_path / "b", num_workers=2, batch_cells=20, partition_size=1)
    c = _run(archive, library, tmp_path / "c", batch_cells=7, overlays=False)
    assert (a.images, a.cells, len(a.skipped)) == (b.images, b.cells, len(b.skipped)) == (3, 54, 1)
    assert (c.images, c.cells, len(c.skipped)) == (3, 54, 1)
    assert (a.partitions, b.partitions, b.engine, a.engine) == (1, 4, "pool", "in-process")
    assert _rows(tmp_path / "a") == _rows(tmp_path / "b") == _rows(tmp_path / "c")
    assert sorted(p.name for p in (tmp_path / "b" / "overlays").glob("*.png")) == sorted(
        p.name for p in (tmp_path / "a" / "overlays").glob("*.png"))
    assert not (tmp_path / "c" / "overlays").exists()


def test_classify_products_equals_classifying_each_image(library, archive):
    from asas_torch.classify.classifier import TerrainClassifier, descriptor_for
    from asas_torch.data.preprocess import preprocess_image
    from asas_torch.data.readers import read_image

    paths = sorted(str(p) for p in archive.glob("*_image.png"))
    engine = engine_for(ArchiveSettings(library=library, out_dir="unused", batch_cells=25, overlays=False))
    images, skipped, _ = classify_products(paths + [str(archive / "corrupt.png")], engine)
    assert [im["path"] for im in images] == paths and [s[0] for s in skipped] == [str(archive / "corrupt.png")]
    clf = TerrainClassifier.from_config(library, Config().classifier)
    desc = descriptor_for(library)
    for im, p in zip(images, paths):
        tiles = preprocess_image(read_image(p), Config().preprocess)
        with torch.no_grad():
            lab, conf = clf.predict(desc(tiles.cells), tiles.intensities)
        np.testing.assert_array_equal(im["labels"], lab.numpy())
        np.testing.assert_allclose(im["confidence"], conf.numpy())
        np.testing.assert_array_equal(im["origins"], tiles.origins.numpy())
        assert im["meta"]["product_id"] == Path(p).stem


def test_settings_take_exactly_one_library_or_model(library, archive, tmp_path):
    from asas_torch.classify.cnn import CNNClassifier

    settings = ArchiveSettings(library=library, out_dir="unused")
    assert settings.model is None and settings.source is library
    assert settings.names == list(library.classes) + ["unknown"]
    cnn = CNNClassifier()  # the type is what is checked here; see test_classify_cnn.py for a trained one
    assert ArchiveSettings(model=cnn, out_dir="unused").source is cnn
    with pytest.raises(TypeError, match="exactly one of library .* and model .*; got both"):
        ArchiveSettings(library=library, model=cnn, out_dir="unused")
    with pytest.raises(TypeError, match="got neither"):
        ArchiveSettings(out_dir="unused")
    with pytest.raises(TypeError, match="library: expected a TerrainLibrary, got CNNClassifier; a trained CNN goes "
                                        "to model="):
        ArchiveSettings(library=cnn, out_dir="unused")
    with pytest.raises(TypeError, match="model: expected a CNNClassifier, got TerrainLibrary; a terrain library goes "
                                        "to library="):
        ArchiveSettings(model=library, out_dir="unused")
    with pytest.raises(TypeError, match="out_dir: required"):
        ArchiveSettings(library=library)
    # classify_archive checks the same before it touches the output folder.
    with pytest.raises(TypeError, match="got neither"):
        classify_archive(archive, out_dir=tmp_path / "none", progress=False)
    with pytest.raises(ValueError, match="out_dir: required"):
        classify_archive(archive, library, progress=False)
    assert not (tmp_path / "none").exists()


def test_parquet_parts_follow_the_schema(library, archive, tmp_path):
    out = tmp_path / "o"
    _run(archive, library, out)
    (part,) = part_files(out)
    table = pq.read_table(part)
    assert table.schema.remove_metadata() == CELL_SCHEMA
    info = json.loads(pq.read_schema(part).metadata[b"asas"])
    assert info["cells"] == 54 and len(info["images"]) == 3 and sum(info["class_counts"].values()) == 54
    assert set(table.column("image").to_pylist()) == {str(p.resolve()) for p in archive.glob("*_image.png")}
    assert done_keys(part_infos(out)) == set(info["images"])


def test_another_spelling_resumes_and_a_finished_job_keeps_its_summary(library, archive, tmp_path, monkeypatch):
    out = tmp_path / "o"
    _run(archive, library, out)
    first = _rows(out)
    monkeypatch.chdir(archive.parent)
    s = _run(Path("images"), library, out)  # relative spelling of the same folder
    assert (s.run_images, s.already_done, s.images, s.cells) == (0, 3, 3, 54)
    assert json.loads((out / "summary.json").read_text())["images"] == 3
    assert len(_rows(out)) == 54 and len(part_files(out)) == 1
    assert sorted(r[1:] for r in _rows(out)) == sorted(r[1:] for r in first)


def test_restart_starts_afresh(library, archive, tmp_path):
    out = tmp_path / "o"
    _run(archive, library, out)
    s = _run(archive, library, out, resume=False)
    assert (s.run_images, s.already_done, s.images) == (3, 0, 3) and len(part_files(out)) == 1


def test_out_inside_the_inputs_is_never_an_input(library, archive, tmp_path):
    root = tmp_path / "arc"
    shutil.copytree(archive, root)
    out = root / "results"
    _run(root, library, out)
    s = _run(root, library, out, resume=False)  # the overlays of the first run are not products
    assert (s.run_images, s.images, len(s.skipped)) == (3, 3, 1)


def test_one_run_per_output_folder(library, archive, tmp_path):
    from filelock import FileLock

    out = tmp_path / "o"
    out.mkdir()
    with FileLock(str(out / ".asas-classify.lock")):
        with pytest.raises(ArchiveError, match="another asas classify run is writing here"):
            classify_archive(archive, library, out, progress=False)
    assert not part_files(out)


def test_bad_arguments_are_named_errors(library_file, library, archive, tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("x")
    assert main(["classify", str(archive), "--library", str(library_file), "--out", str(f)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert main(["classify", str(archive), "--library", str(library_file), "--out", str(tmp_path / "o"),
                 "--overlay-scale", "0"]) == 2
    assert "--overlay-scale must be in (0, 1]" in capsys.readouterr().err
    assert main(["classify", "--library", str(library_file), "--out", str(tmp_path / "o")]) == 2
    assert "nothing to classify" in capsys.readouterr().err
    assert main(["classify", str(archive), "--where", "sol>1", "--library", str(library_file),
                 "--out", str(tmp_path / "o")]) == 2
    assert "--where selects from an index" in capsys.readouterr().err
    with pytest.raises(ValueError, match="partition size must be positive"):
        classify_archive(archive, library, tmp_path / "p", partition_size=0, progress=False)


def test_any_file_name_round_trips(library, tmp_path):
    """Names differing only by space / comma / underscore, with quotes or a
    newline: every product keeps its own rows and its own overlay."""
    from asas_torch.data.synthetic import generate_scene

    image, _ = generate_scene(seed=3, height=200, width=200)
    names = ["a b.png", "a,b.png", "a_b.png", 'q"uote.png', "new\nline.png"]
    root = tmp_path / "odd"
    root.mkdir()
    for n in names:
        Image.fromarray((image * 255).astype(np.uint8)).save(root / n)
    for fmt in ("parquet", "csv"):
        out = tmp_path / fmt
        s = classify_archive(root, library, out, progress=False, output_format=fmt)
        assert s.images == 5
        t = read_cells(out).to_pandas()
        assert sorted(set(t["path"])) == sorted(str(root / n) for n in names)
        assert t.groupby("path").size().tolist() == [8] * 5  # 200x200: 120 rows kept -> 2x4 cells of 50 px
        assert len(list((out / "overlays").glob("*.png"))) == 5
    import pyarrow.csv as pacsv

    merged = pacsv.read_csv(tmp_path / "csv" / "cells.csv",
                            parse_options=pacsv.ParseOptions(newlines_in_values=True)).to_pandas()
    assert sorted(set(merged["path"])) == sorted(str(root / n) for n in names) and len(merged) == 40


def test_constant_and_nan_images_are_skipped_with_a_reason(library, tmp_path):
    root = tmp_path / "flat"
    root.mkdir()
    Image.fromarray(np.full((200, 200), 77, np.uint8)).save(root / "flat.png")
    Image.fromarray(np.full((200, 200), np.nan, np.float32)).save(root / "nan.tif")
    with pytest.warns(UserWarning, match="same value"):
        s = classify_archive(root, library, tmp_path / "o", progress=False)
    assert s.images == 0 and sorted(Path(p).name for p, _ in s.skipped) == ["flat.png", "nan.tif"]
    assert all("same value" in r for _, r in s.skipped)


def test_run_settings_follow_the_workers(monkeypatch):
    import asas_torch.archive.runner as runner

    monkeypatch.setattr(runner, "default_workers", lambda: 3)
    assert runner.run_settings(None) == (3, 1)  # workers by default, one torch thread each
    assert runner.run_settings(0) == (0, 0)  # in-process: torch's own choice
    assert runner.run_settings(2, 4) == (2, 4)  # explicit values win
    assert run_settings is runner.run_settings


def test_partition_plan():
    from asas_torch.archive import plan_partitions

    items = [(f"p{i}", f"k{i}") for i in range(100)]
    parts = plan_partitions(items, "r", None, 2)
    assert [len(p.items) for p in parts] == [16] * 6 + [4]  # auto: 100 / 16 -> clamped up to 16
    assert [it for p in parts for it in p.items] == items and len({p.part_id for p in parts}) == 7
    assert [len(p.items) for p in plan_partitions(items, "r", 40, 2)] == [40, 40, 20]
    big = [(str(i), str(i)) for i in range(1_000_000)]
    assert len(plan_partitions(big, "r", None, 64)) == 512  # 1,000,000 / (8 x 64) = 1954 per partition
    assert os.path.sep not in parts[0].part_id


def test_classify_an_index_selection_of_real_pds_products(pds_root, tmp_path):
    """`asas index` then `asas classify --index --where`: only the selected
    real products are read, each once, with their label metadata on every
    row; the MSL Navcam frame is mostly gravel and bedrock."""
    vol = tmp_path / "volume"
    for sub, names in (("msl", ["NRB_701384494RAD_F0933408NCAM00200M1", "RLB_701384675RAS_F0933408RHAZ00337M1"]),
                       ("mer", ["1n579700548ffld2fcp1981l0m1", "1f581291004ednd2fcp1121r0m1"])):
        (vol / sub).mkdir(parents=True)
        for stem in names:
            for f in pds_root.glob(stem + "*"):
                shutil.copyfile(f, vol / sub / f.name)
    index = tmp_path / "index.parquet"
    assert main(["index", str(vol), "-o", str(index), "--workers", "0", "--no-progress"]) == 0
    out = tmp_path / "navcam"
    lib = Path(__file__).resolve().parents[1] / "checkpoints" / "hog.pt"
    assert main(["classify", "--index", str(index), "--where", "camera=NAVCAM", "--library", str(lib),
                 "--out", str(out), "--workers", "0"]) == 0
    t = read_cells(out).to_pandas()
    assert sorted(set(t["product_id"])) == ["1N579700548FFLD2FCP1981L0M1", "NRB_701384494RAD_F0933408NCAM00200M1"]
    s = json.loads((out / "summary.json").read_text())
    assert (s["images"], s["skipped"]) == (2, [])
    msl = t[t["product_id"].str.startswith("NRB")]
    assert (msl["sol"] == 3423).all() and (msl["instrument"] == "NAV_RIGHT_B").all()
    assert np.allclose(msl["rover_pitch_deg"], 11.41, atol=0.005)  # the label's attitude (data.md)
    share = msl["label"].value_counts(normalize=True)
    assert share.get("sand", 0.0) < 0.10 and share.get("gravel", 0.0) + share.get("bedrock", 0.0) > 0.90
    assert len(msl) == 12 * 20  # 1024x1024: 614 rows below the far field -> 12 x 20 cells of 50 px
