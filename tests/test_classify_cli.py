"""`asas library build`, `asas eval` and `asas classify` end to end on small
synthetic data (the archive runner itself: tests/test_archive_runner.py); the
real-Mars smoke test skips when the data is absent."""

import json

import pytest

from asas_torch.cli import main


@pytest.fixture(scope="module")
def hog_library(synthetic_cells_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("lib") / "hog.pt"
    assert main(["library", "build", str(synthetic_cells_dir), "--descriptor", "hog",
                 "--classes", "sand,bedrock,gravel", "-o", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    from asas_torch.data.synthetic import make_synthetic_archive

    root = tmp_path_factory.mktemp("archive")
    pairs = make_synthetic_archive(root / "src", 3, seed=5, size=(300, 300))
    imgs = root / "images"
    imgs.mkdir()
    for img, _ in pairs:
        (imgs / img.name).write_bytes(img.read_bytes())
    (imgs / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    return imgs


def test_library_build_records_provenance(hog_library):
    from asas_torch.classify.library import TerrainLibrary

    lib = TerrainLibrary.load(hog_library)
    assert lib.counts() == {"sand": 40, "bedrock": 40, "gravel": 40}
    assert lib.descriptor_config["name"] == "hog" and lib.dim == 24
    assert len(lib.provenance["manifest_sha256"]) == 64
    assert 0.0 < lib.reference_mean < 1.0


def test_eval_writes_well_formed_metrics(synthetic_cells_dir, tmp_path):
    out = tmp_path / "eval"
    assert main(["eval", "--train", str(synthetic_cells_dir), "--folds", "3", "--group-by", "scene",
                 "--descriptor", "hog", "--classes", "sand,bedrock,gravel", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["descriptor"] == "hog" and m["classes"] == ["sand", "bedrock", "gravel"]
    assert set(m["methods"]) == {"nn", "knn", "knn_it_fixed", "knn_it_adaptive", "svm"}
    for name, r in m["methods"].items():
        conf = r["confusion"]
        assert len(conf) == 3 and all(len(row) == 3 for row in conf)
        assert sum(map(sum, conf)) == 120  # every cell tested exactly once
        assert r["n_test"] == {"sand": 40, "bedrock": 40, "gravel": 40}
        accs = [r["per_class"][c] for c in m["classes"]]
        assert r["average"] == pytest.approx(sum(accs) / 3) and r["minimum"] == pytest.approx(min(accs))
        for i, c in enumerate(m["classes"]):
            assert r["per_class"][c] == pytest.approx(conf[i][i] / 40)
        assert r["cells_per_s"] > 0
    assert (out / "table.md").read_text().count("|") > 20
    assert (out / "confusion_knn.png").stat().st_size > 1000
    assert list((out / "tensorboard").glob("events.out.tfevents*"))


def test_eval_cnn_baseline_on_the_same_harness(synthetic_cells_dir, tmp_path):
    pytest.importorskip("lightning")
    out = tmp_path / "eval"
    assert main(["eval", "--train", str(synthetic_cells_dir), "--test", str(synthetic_cells_dir), "--descriptor", "hog",
                 "--classes", "sand,bedrock,gravel", "--methods", "knn,cnn", "--cnn-epochs", "3",
                 # Calibration would train 4 more CNNs on inner folds (tests/test_classify_calibration.py).
                 "--calibration", "none", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["methods"]) == {"knn", "cnn"}
    cnn = m["methods"]["cnn"]
    assert sum(map(sum, cnn["confusion"])) == 120 and cnn["cells_per_s"] > 0
    # Synthetic textures are easy; a CNN trained on them must beat chance clearly.
    assert cnn["average"] > 0.6
    assert m["cnn"]["epochs"] == 3 and m["cnn"]["flops_per_cell"] > 1e6


def test_eval_class_absent_from_test_is_null(synthetic_cells_dir, tmp_path):
    # A test folder without gravel: gravel's accuracy is null and not averaged.
    import shutil

    test = tmp_path / "test"
    for c in ("sand", "bedrock"):
        shutil.copytree(synthetic_cells_dir / c, test / c)
    out = tmp_path / "eval"
    assert main(["eval", "--train", str(synthetic_cells_dir), "--test", str(test), "--descriptor", "hog",
                 "--classes", "sand,bedrock,gravel", "--methods", "nn,knn,svm", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["classes"] == ["sand", "bedrock", "gravel"]
    for r in m["methods"].values():
        assert r["n_test"] == {"sand": 40, "bedrock": 40, "gravel": 0}
        assert r["per_class"]["gravel"] is None
        assert r["average"] == pytest.approx((r["per_class"]["sand"] + r["per_class"]["bedrock"]) / 2)
        assert r["minimum"] == pytest.approx(min(r["per_class"]["sand"], r["per_class"]["bedrock"]))
        assert sum(map(sum, r["confusion"])) == 80


def test_classify_refuses_missing_library(archive, tmp_path, capsys):
    assert main(["classify", str(archive), "--library", str(tmp_path / "nope.pt"), "--out", str(tmp_path)]) == 2
    assert "library file not found" in capsys.readouterr().err


def test_real_mars_hog_library_smoke(mars_root, tmp_path):
    from asas_torch.classify.build import build_library

    lib = build_library(mars_root / "cells", ["sand", "bedrock", "gravel"], progress=False)
    assert lib.counts() == {"sand": 576, "bedrock": 1200, "gravel": 1200}
    assert len(lib.provenance["manifest_sha256"]) == 64


def test_demo_steps_build_classify_and_score(synthetic_cells_dir, tmp_path):
    from pathlib import Path

    from asas_torch.demo import DemoContext
    from asas_torch.demo.steps import build_library, classify_archive
    from asas_torch.config import Config
    from asas_torch.data.synthetic import make_synthetic_archive

    pairs = make_synthetic_archive(tmp_path / "arc", 2, seed=7, size=(300, 300))
    ctx = DemoContext(out=tmp_path / "demo", config=Config(), quick=True)
    ctx.out.mkdir()
    ctx.results.cells_dir = Path(synthetic_cells_dir)
    ctx.results.archive_images = [p[0] for p in pairs]
    ctx.results.archive_masks = [p[1] for p in pairs]
    build_library(ctx)
    classify_archive(ctx)
    assert (ctx.out / "library_hog.pt").is_file()
    table = (ctx.out / "classified" / "accuracy.md").read_text()
    avg = float(table.split("**average** | ")[1].split("%")[0])
    assert avg > 70.0  # synthetic textures are easy: the demo measures ~99%
    assert len(list((ctx.out / "classified" / "overlays").glob("*.png"))) == 2
