"""The CNN baseline: learns a separable texture problem, follows the
estimator API, counts its FLOPs, rejects bad input; its augmentation, seeded
determinism, checksummed checkpoint and ``asas classify --model``."""

import json
import shutil

import numpy as np
import pytest
import torch

pytest.importorskip("lightning")
pytest.importorskip("kornia")

from asas_torch.classify.cnn import (AUGMENTATIONS, CheckpointError, CNNClassifier, TerrainCNN,  # noqa: E402
                                     build_augmentation, exact_rotation90)

CLASSES = ["sand", "bedrock", "gravel"]


def _stripes_vs_noise(n: int, seed: int):
    """Class 0: smooth stripes; class 1: white noise (rough). Same mean."""
    g = torch.Generator().manual_seed(seed)
    yy = torch.arange(24).float().view(1, 24, 1)
    phase = torch.rand(n, 1, 1, generator=g) * 6.28
    stripes = 0.5 + 0.1 * torch.sin(yy / 3 + phase).expand(n, 24, 24)
    noise = 0.5 + 0.2 * (torch.rand(n, 24, 24, generator=g) - 0.5)
    cells = torch.cat([stripes, noise]).unsqueeze(1)
    labels = torch.cat([torch.zeros(n), torch.ones(n)]).long()
    return cells, labels


def test_learns_texture_and_generalises():
    x, y = _stripes_vs_noise(64, seed=0)
    clf = CNNClassifier(epochs=4, batch_size=32, seed=0).fit(x, y)
    xt, yt = _stripes_vs_noise(32, seed=1)
    assert clf.score(xt, yt) >= 0.95
    proba = clf.predict_proba(xt)
    assert proba.shape == (64, 2)
    torch.testing.assert_close(proba.sum(1), torch.ones(64))
    assert torch.equal(clf.predict(xt), proba.argmax(1))


def test_seed_makes_training_reproducible():
    x, y = _stripes_vs_noise(16, seed=0)
    a = CNNClassifier(epochs=1, seed=3).fit(x, y).predict_proba(x)
    b = CNNClassifier(epochs=1, seed=3).fit(x, y).predict_proba(x)
    torch.testing.assert_close(a, b)


@pytest.mark.parametrize("input_norm, extra", [("dataset", 0), ("cell+mean", 1)])
def test_flops_match_hand_count(input_norm, extra):
    clf = CNNClassifier(epochs=1, width=4, input_norm=input_norm, tta=False).fit(*_stripes_vs_noise(8, seed=0))
    # 2 * MACs: the 3x3 stem at 50x50, then three basic blocks (two 3x3
    # convs, the first with stride 2) at 25x25, 13x13 and 7x7, each with a
    # 1x1 stride-2 projection shortcut, and the head. (The residual net
    # replaced the plain three-conv net, so the hand count changed with it.)
    stem = 9 * 1 * 4 * 50 * 50
    b1 = 2 * 9 * 4 * 4 * 25 * 25 + 4 * 4 * 25 * 25
    b2 = 9 * 4 * 8 * 13 * 13 + 9 * 8 * 8 * 13 * 13 + 4 * 8 * 13 * 13
    b3 = 9 * 8 * 16 * 7 * 7 + 9 * 16 * 16 * 7 * 7 + 8 * 16 * 7 * 7
    head = (16 + extra) * 2  # cell+mean: the cell's mean is one more head input
    assert clf.flops_per_cell(50) == 2 * (stem + b1 + b2 + b3 + head)
    clf.tta = True  # eight forward passes per cell
    assert clf.flops_per_cell(50) == 8 * 2 * (stem + b1 + b2 + b3 + head)


def test_bad_input():
    clf = CNNClassifier(epochs=1)
    with pytest.raises(RuntimeError, match="not fitted"):
        clf.predict(torch.zeros(1, 1, 24, 24))
    with pytest.raises(ValueError, match=r"\(B, 1, h, w\)"):
        clf.fit(torch.zeros(4, 24, 24), torch.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        clf.fit(torch.full((2, 1, 24, 24), float("nan")), torch.zeros(2))
    with pytest.raises(ValueError, match="labels"):
        clf.fit(torch.zeros(4, 1, 24, 24), torch.zeros(3))


def test_module_shapes():
    net = TerrainCNN(3)
    assert net(torch.rand(5, 1, 50, 50)).shape == (5, 3)
    assert net(torch.rand(2, 1, 100, 100)).shape == (2, 3)
    # Sized for 50x50 cells: a few hundred KB of weights, far under 5 MB.
    assert 50_000 < sum(p.numel() for p in net.parameters()) < 150_000


# ------------------------------------------------- input norm, TTA, options


def test_cell_standardisation_is_invariant_to_exposure_and_gain():
    torch.manual_seed(0)
    x = 0.3 + 0.2 * torch.rand(6, 1, 50, 50)
    relit = 0.1 + 1.7 * x  # gain and offset, still well above the std floor
    cell = TerrainCNN(3, input_norm="cell").eval()
    torch.testing.assert_close(cell(relit), cell(x), rtol=1e-4, atol=1e-4)
    dataset = TerrainCNN(3, input_norm="dataset").eval()
    assert (dataset(relit) - dataset(x)).abs().max() > 1e-2  # the test can tell
    # cell+mean sees the gain and offset only through the mean, one more head input.
    with_mean = TerrainCNN(3, input_norm="cell+mean", width=4).eval()
    assert with_mean.head[1].in_features == 4 * 4 + 1
    expected_shift = with_mean.head[1].weight[:, -1] * (relit - x).mean(dim=(1, 2, 3)).view(-1, 1) / 0.25
    torch.testing.assert_close(with_mean(relit) - with_mean(x), expected_shift, rtol=1e-3, atol=1e-4)


def test_tta_is_the_mean_softmax_over_the_eight_symmetries():
    x, y = _stripes_vs_noise(8, seed=0)
    clf = CNNClassifier(epochs=1, width=4, seed=0).fit(x, y)
    plain = clf.predict_proba(x)
    views = [torch.rot90(x, k, dims=(2, 3)) for k in range(4)]
    views += [v.transpose(2, 3) for v in views]  # a transpose is a flip after a turn: the other four
    reference = torch.stack([clf.predict_proba(v) for v in views]).mean(0)
    clf.tta = True
    torch.testing.assert_close(clf.predict_proba(x), reference)
    # The average is over the whole group: every symmetry of the input gives it.
    for v in views[1:]:
        torch.testing.assert_close(clf.predict_proba(v), reference, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(plain, reference)


@pytest.mark.parametrize("field, value, message", [
    ("input_norm", "image", r"input_norm: 'image' is not one of dataset, cell, cell\+mean"),
    ("dropout", 1.0, r"dropout must be in \[0, 1\), got 1.0"),
    ("label_smoothing", -0.1, r"label_smoothing must be in \[0, 1\), got -0.1"),
    ("mixup", -0.2, r"mixup must be >= 0 \(0: off\), got -0.2"),
    ("ema", 1.0, r"ema must be in \[0, 1\) \(0: off\), got 1.0"),
    ("arch", "vit", r"arch: 'vit' is not one of resnet, energy"),
])
def test_bad_options_are_named(field, value, message):
    with pytest.raises(ValueError, match=message):
        CNNClassifier(epochs=1, **{field: value}).fit(*_stripes_vs_noise(4, seed=0))


def test_weight_average_follows_the_weights_and_is_kept():
    """ema: a decay near 0 averages nothing (without a validation split, the
    network of ema = 0, up to rounding; with one, the averaged network is
    validated with its own recomputed batch-norm statistics, the plain one
    with its running ones, so the kept epochs may differ); a real decay
    keeps other weights, reproducibly, with and without a validation split."""
    x, y = _stripes_vs_noise(8, seed=0)
    for val in (0.2, 0.0):
        kw = dict(epochs=3, width=4, seed=0, val_fraction=val)
        plain = CNNClassifier(**kw).fit(x, y)
        if val == 0.0:
            near0 = CNNClassifier(ema=1e-12, **kw).fit(x, y)
            for a, b in zip(plain.model_.parameters(), near0.model_.parameters()):
                torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
        e1 = CNNClassifier(ema=0.5, **kw).fit(x, y)
        e2 = CNNClassifier(ema=0.5, **kw).fit(x, y)
        assert torch.equal(e1.predict_proba(x), e2.predict_proba(x))
        diff = max(float((a - b).detach().abs().max()) for a, b in zip(plain.model_.parameters(),
                                                                   e1.model_.parameters()))
        assert diff > 1e-4


def test_weight_average_is_validated_as_it_is_returned():
    """ema with a validation split: the averaged weights are validated with
    batch-norm statistics recomputed for them, so the validation score kept
    is the returned network's balanced accuracy on the validation cells.
    Random labels keep the score off 1.0; with the trained network's running
    statistics (the defect this guards) it stayed at 0.5 on all four seeds."""
    from asas_torch.classify.cnn_training import _balanced_accuracy, _validation_split

    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(80, 1, 24, 24, generator=g), torch.randint(0, 2, (80,), generator=g)
    scores = []
    for seed in range(4):
        clf = CNNClassifier(ema=0.5, epochs=4, width=4, seed=seed, val_fraction=0.3).fit(x, y)
        _, va = _validation_split(y, None, 0.3, seed)
        va = torch.as_tensor(va)
        assert clf.n_val_ == len(va)
        assert clf.val_score_ == pytest.approx(_balanced_accuracy(clf.predict(x[va]), y[va], 2), abs=1e-12)
        scores.append(clf.val_score_)
    assert len(set(scores)) > 1  # not a constant prediction


def test_batchnorm_recalibration_leaves_dropout_and_the_generator_alone():
    """The batch-norm pass runs only the batch norms in training mode: the
    statistics are the plain mean and the batches' mean unbiased variance
    over the cells, and torch's generator, which the augmentation draws from, is not
    advanced (dropout stays off)."""
    from torch import nn

    from asas_torch.classify.cnn_training import _recalibrate_batchnorm

    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(1, 3, 3), nn.BatchNorm2d(3), nn.Dropout(0.5), nn.Flatten(), nn.LazyLinear(2))
    cells = torch.rand(10, 1, 8, 8)
    model(cells)  # materialise the lazy layer
    state = torch.get_rng_state()
    _recalibrate_batchnorm(model, cells, batch_size=5)
    assert torch.equal(torch.get_rng_state(), state)
    assert not model.training
    feats = model[0](cells)
    bn = model[1]
    torch.testing.assert_close(bn.running_mean, feats.mean(dim=(0, 2, 3)), rtol=1e-5, atol=1e-6)
    # two batches of 5: the running variance is the mean of the batches' unbiased variances
    per_batch = torch.stack([f.transpose(0, 1).reshape(3, -1).var(dim=1) for f in feats.split(5)])
    torch.testing.assert_close(bn.running_var, per_batch.mean(0), rtol=1e-5, atol=1e-6)


def test_label_smoothing_changes_training_and_strong_photometric_stays_in_range():
    x, y = _stripes_vs_noise(8, seed=0)
    a = CNNClassifier(epochs=1, width=4, seed=0).fit(x, y).predict_proba(x)
    b = CNNClassifier(epochs=1, width=4, seed=0, label_smoothing=0.2).fit(x, y).predict_proba(x)
    assert not torch.equal(a, b)
    # mixup: another training, reproducible from the seed
    m1 = CNNClassifier(epochs=1, width=4, seed=0, mixup=0.2).fit(x, y).predict_proba(x)
    m2 = CNNClassifier(epochs=1, width=4, seed=0, mixup=0.2).fit(x, y).predict_proba(x)
    assert not torch.equal(a, m1) and torch.equal(m1, m2)
    torch.manual_seed(0)
    cells = torch.rand(64, 1, 50, 50)
    strong = build_augmentation(("photometric_strong",))(cells)
    torch.manual_seed(0)
    light = build_augmentation(("photometric",))(cells)
    assert float(strong.min()) >= 0 and float(strong.max()) <= 1
    # Wider ranges: the strong set moves the cells' means further.
    spread = [float((v.mean(dim=(1, 2, 3)) - cells.mean(dim=(1, 2, 3))).abs().mean()) for v in (strong, light)]
    assert spread[0] > 1.5 * spread[1]


# ------------------------------------------------------------------ epochs


@pytest.mark.parametrize("epochs", [0, -3, 1.5, True])
def test_epochs_below_one_are_refused(epochs):
    with pytest.raises(ValueError, match=r"epochs must be an integer >= 1"):
        CNNClassifier(epochs=epochs).fit(*_stripes_vs_noise(4, seed=0))


def test_cli_refuses_cnn_epochs_below_one(synthetic_cells_dir, tmp_path, capsys):
    from asas_torch.cli import main

    for bad in ("0", "-2"):
        with pytest.raises(SystemExit) as e:
            main(["eval", "--train", str(synthetic_cells_dir), "--methods", "cnn", "--cnn-epochs", bad,
                  "--out", str(tmp_path / "e")])
        assert e.value.code == 2
        assert f"--cnn-epochs must be an integer >= 1, got {bad}" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


# ------------------------------------------------------------ augmentation


def test_augmentation_keeps_shape_and_range():
    x = torch.rand(32, 1, 50, 50)
    for names in [(), ("flip",), ("rot90",), ("photometric",), ("noise",), ("blur",), ("scale",), AUGMENTATIONS]:
        torch.manual_seed(0)
        y = build_augmentation(names)(x)
        assert y.shape == x.shape and y.dtype == x.dtype, names
        assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0, names
    torch.manual_seed(1)
    a = build_augmentation(AUGMENTATIONS)(x)
    torch.manual_seed(1)
    b = build_augmentation(AUGMENTATIONS)(x)
    assert torch.equal(a, b) and not torch.equal(a, x)  # seeded draws repeat
    with pytest.raises(ValueError, match="'mixup' not allowed; expected a subset of flip, rot90"):
        build_augmentation(["flip", "mixup"])


def test_rotation90_is_exact_and_uses_every_turn():
    torch.manual_seed(0)
    x = torch.rand(200, 1, 50, 50)
    y = exact_rotation90()(x)
    turns = []
    for i in range(len(x)):
        match = [k for k in range(4) if torch.equal(y[i], torch.rot90(x[i], k, dims=(1, 2)))]
        assert len(match) == 1, i  # bit-exact: pixels moved, never resampled
        turns.append(match[0])
    counts = torch.bincount(torch.tensor(turns), minlength=4)
    assert (counts > 25).all(), counts  # about 50 each


def test_flips_and_rotations_only_move_pixels():
    torch.manual_seed(0)
    x = torch.rand(16, 1, 50, 50)
    y = build_augmentation(("flip", "rot90"))(x)
    assert torch.equal(y.flatten(1).sort(1).values, x.flatten(1).sort(1).values)


# -------------------------------------------------- fit / predict on cells


@pytest.fixture(scope="module")
def synthetic(synthetic_cells_dir):
    from asas_torch.data.cells import load_cell_folder

    return load_cell_folder(synthetic_cells_dir, classes=CLASSES)


@pytest.fixture(scope="module")
def fitted(synthetic):
    return CNNClassifier(epochs=3, seed=5).fit(synthetic.cells, synthetic.labels, 3, groups=synthetic.groups,
                                               classes=synthetic.classes)


def test_fit_predict_shapes_on_synthetic_cells(fitted, synthetic):
    n = len(synthetic)
    proba = fitted.predict_proba(synthetic.cells)
    assert proba.shape == (n, 3) and proba.dtype == torch.float32
    torch.testing.assert_close(proba.sum(1), torch.ones(n))
    pred = fitted.predict(synthetic.cells)
    assert pred.shape == (n,) and pred.dtype == torch.int64 and torch.equal(pred, proba.argmax(1))
    labels, conf = fitted.predict_with_confidence(synthetic.cells)
    assert torch.equal(labels, pred) and torch.equal(conf, proba.max(1).values)
    assert fitted.predict_proba(synthetic.cells[:0]).shape == (0, 3)
    # The validation split holds whole scenes out of training.
    assert 0 < fitted.n_val_ < n and 0 <= fitted.best_epoch_ < 3 and fitted.val_score_ is not None
    assert fitted.classes == CLASSES


def test_seeded_fit_is_deterministic(fitted, synthetic):
    again = CNNClassifier(epochs=3, seed=5).fit(synthetic.cells, synthetic.labels, 3, groups=synthetic.groups,
                                                classes=synthetic.classes)
    assert torch.equal(again.predict_proba(synthetic.cells), fitted.predict_proba(synthetic.cells))
    other = CNNClassifier(epochs=3, seed=6).fit(synthetic.cells, synthetic.labels, 3, groups=synthetic.groups)
    assert not torch.equal(other.predict_proba(synthetic.cells), fitted.predict_proba(synthetic.cells))


def test_fit_folder_equals_fit_on_the_stacked_cells_with_their_sols(tmp_path):
    # A cell folder with Mars-style names and no manifest: 3 sols, 6 scenes.
    from PIL import Image

    from asas_torch.data.dataset import CellFolder

    rng = np.random.default_rng(0)
    for i in range(24):
        cls = ("sand", "gravel")[i % 2]
        pixels = rng.integers(0, 256, (16, 16)) if cls == "gravel" else np.full((16, 16), 100 + i)
        (tmp_path / cls).mkdir(exist_ok=True)
        Image.fromarray(pixels.astype(np.uint8)).save(tmp_path / cls / f"ms_{10 + i % 3}_{i % 6}_x{i:04d}_y0000_s16.png")
    folder = CellFolder(tmp_path, classes=["sand", "gravel"], manifest=None)
    params = dict(epochs=1, batch_size=8, width=4, val_fraction=0.3, seed=1)
    a = CNNClassifier(**params).fit_folder(folder)
    stacked = torch.stack([folder[i][0] for i in range(len(folder))])
    b = CNNClassifier(**params).fit(stacked, folder.targets, 2, groups=folder.sols, classes=folder.classes)
    assert all(torch.equal(v, b.model_.state_dict()[k]) for k, v in a.model_.state_dict().items())
    assert a.classes == ["sand", "gravel"] and a.n_val_ == b.n_val_ > 0
    assert len(set(folder.sols)) == 3 and len(set(folder.groups)) == 6
    c = CNNClassifier(**params).fit_folder(folder, group_by="scene")
    d = CNNClassifier(**params).fit(stacked, folder.targets, 2, groups=folder.groups, classes=folder.classes)
    assert torch.equal(c.predict_proba(stacked), d.predict_proba(stacked))
    with pytest.raises(ValueError, match="group_by: 'camera' is not one of sol, scene"):
        CNNClassifier(**params).fit_folder(folder, group_by="camera")


def test_tensorboard_curves(synthetic, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    CNNClassifier(epochs=2, seed=0, log_dir=str(tmp_path / "tb")).fit(synthetic.cells, synthetic.labels, 3,
                                                                      groups=synthetic.groups)
    events = list((tmp_path / "tb").rglob("events.out.tfevents*"))
    assert events
    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/loss", "val/loss", "val/balanced_accuracy", "lr"} <= tags
    assert len(acc.Scalars("val/loss")) == 2


# -------------------------------------------------------------- checkpoint


def test_checkpoint_round_trip(fitted, synthetic, tmp_path):
    path = fitted.save(tmp_path / "cnn.ckpt", provenance={"cells": "synthetic"})
    loaded = CNNClassifier.load(path)
    assert torch.equal(loaded.predict_proba(synthetic.cells), fitted.predict_proba(synthetic.cells))
    assert loaded.classes == fitted.classes and loaded.cell_size_ == 50
    assert loaded.flops_per_cell() == fitted.flops_per_cell()
    assert loaded.provenance_ == {"cells": "synthetic"} and loaded.epochs == 3 and loaded.seed == 5
    assert path.stat().st_size < 1_000_000
    assert (loaded.input_norm, loaded.dropout, loaded.label_smoothing, loaded.tta) == ("cell", 0.2, 0.0, False)
    # Still an ordinary weights-only torch file.
    assert torch.load(path, weights_only=True)["format"] == "asas-terrain-cnn"


def test_checkpoint_keeps_the_input_norm_and_tta(synthetic, tmp_path):
    clf = CNNClassifier(epochs=1, width=4, seed=0, input_norm="cell+mean", tta=True, label_smoothing=0.1,
                        mixup=0.4, ema=0.9).fit(synthetic.cells, synthetic.labels, 3)
    loaded = CNNClassifier.load(clf.save(tmp_path / "cell.ckpt"))
    assert (loaded.input_norm, loaded.tta, loaded.label_smoothing, loaded.mixup, loaded.ema) == (
        "cell+mean", True, 0.1, 0.4, 0.9)
    assert torch.equal(loaded.predict_proba(synthetic.cells), clf.predict_proba(synthetic.cells))


def test_checkpoint_from_before_the_input_norm_loads_as_it_was_trained(synthetic, tmp_path):
    from asas_torch.checkpoint_io import load_checked, save_checked

    old = CNNClassifier(epochs=1, width=4, seed=0, input_norm="dataset", tta=False).fit(
        synthetic.cells, synthetic.labels, 3)
    payload = load_checked(old.save(tmp_path / "new.ckpt"), "CNN checkpoint")
    payload.pop("content_sha256", None)
    for key in ("input_norm", "dropout", "label_smoothing", "tta", "arch", "mixup", "ema"):
        del payload["params"][key]  # what a checkpoint written before them holds
    loaded = CNNClassifier.load(save_checked(payload, tmp_path / "old.ckpt", "CNN checkpoint"))
    assert (loaded.input_norm, loaded.tta, loaded.arch, loaded.mixup, loaded.ema) == (
        "dataset", False, "resnet", 0.0, 0.0)
    assert torch.equal(loaded.predict_proba(synthetic.cells), old.predict_proba(synthetic.cells))


def test_checkpoint_with_a_flipped_byte_is_refused(fitted, tmp_path):
    path = fitted.save(tmp_path / "cnn.ckpt")
    data = path.read_bytes()
    for where in (100, len(data) // 2, len(data) - 10):
        bad = bytearray(data)
        bad[where] ^= 0x01
        damaged = tmp_path / f"damaged_{where}.ckpt"
        damaged.write_bytes(bytes(bad))
        with pytest.raises(ValueError, match=f"damaged_{where}.ckpt"):
            CNNClassifier.load(damaged)


def test_load_refuses_other_files(tmp_path):
    from asas_torch.checkpoint_io import save_checked

    with pytest.raises(CheckpointError, match="not found"):
        CNNClassifier.load(tmp_path / "missing.ckpt")
    save_checked({"format": "asas-terrain-library"}, tmp_path / "lib.pt")
    with pytest.raises(CheckpointError, match="not a CNN checkpoint"):
        CNNClassifier.load(tmp_path / "lib.pt")
    torch.save({"format": "asas-terrain-cnn"}, tmp_path / "unchecked.ckpt")
    with pytest.raises(CheckpointError, match="no checksum"):
        CNNClassifier.load(tmp_path / "unchecked.ckpt")


def test_preprocessing_must_match_the_training_cells(fitted):
    from asas_torch.config import PreprocessConfig

    fitted.check_preprocess(PreprocessConfig())
    with pytest.raises(CheckpointError, match=r"cell_size 100 \(trained on 50\)"):
        fitted.check_preprocess(PreprocessConfig(cell_size=100))


# --------------------------------------------------- asas classify --model


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Two 300x300 synthetic scenes (3 x 6 cells each below the far field)."""
    from asas_torch.data.synthetic import make_synthetic_archive

    root = tmp_path_factory.mktemp("cnn_archive")
    imgs = root / "images"
    imgs.mkdir()
    for img, _ in make_synthetic_archive(root / "src", 2, seed=3, size=(300, 300)):
        shutil.copyfile(img, imgs / img.name)
    return imgs


def test_classify_with_model_end_to_end(fitted, archive, tmp_path):
    from asas_torch.archive import classify_products
    from asas_torch.archive.engine import ArchiveSettings, Engine
    from asas_torch.archive.writers import read_cells
    from asas_torch.cli import main
    from asas_torch.config import PreprocessConfig
    from asas_torch.data import preprocess_image, read_image

    ckpt = fitted.save(tmp_path / "cnn.ckpt")
    out = tmp_path / "cls"
    assert main(["classify", str(archive), "--model", str(ckpt), "--out", str(out), "--workers", "0"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert (s["images"], s["cells"]) == (2, 36)
    rows = read_cells(out).to_pandas()
    assert len(rows) == 36 and set(rows["label"]) <= set(CLASSES)
    assert ((rows["confidence"] > 1 / 3 - 1e-6) & (rows["confidence"] <= 1)).all()
    assert len(list((out / "overlays").glob("*.png"))) == 2
    # The labels are the CNN's own on the same preprocessed cells.
    engine = Engine(ArchiveSettings(model=CNNClassifier.load(ckpt), out_dir=str(out), overlays=False))
    assert engine.model is not None and engine.descriptor is None and engine.classifier is None
    images, _, _ = classify_products(sorted(str(p) for p in archive.iterdir()), engine)
    for im in images:
        cells = preprocess_image(read_image(im["path"]), PreprocessConfig(), fitted.reference_mean).cells
        want = fitted.predict(cells).numpy()
        assert (im["labels"] == want).all()
        got = rows[rows["path"].str.endswith(im["path"].split("/")[-1])].sort_values(["row", "col"])
        assert list(got["label"]) == [CLASSES[i] for i in want]


def test_classify_archive_takes_the_cnn_as_model(fitted, archive, tmp_path):
    # The explicit slot: classify_archive(model=...) gives the CLI's rows, in
    # this process and in a pool of workers; a CNN in the library slot is refused.
    from asas_torch.archive import classify_archive
    from asas_torch.archive.writers import read_cells
    from asas_torch.cli import main

    ckpt = fitted.save(tmp_path / "cnn.ckpt")
    assert main(["classify", str(archive), "--model", str(ckpt), "--out", str(tmp_path / "cli"), "--workers", "0",
                 "--no-overlays"]) == 0

    def rows(out):
        t = read_cells(out).to_pandas()
        return sorted(map(tuple, t[["path", "row", "col", "label", "confidence"]].astype(str).values.tolist()))

    s = classify_archive(archive, out_dir=tmp_path / "api", model=fitted, progress=False, overlays=False,
                         batch_cells=7)
    p = classify_archive(archive, out_dir=tmp_path / "pool", model=fitted, progress=False, overlays=False,
                         num_workers=2, partition_size=1)
    assert (s.images, s.cells, p.engine) == (2, 36, "pool")
    assert rows(tmp_path / "api") == rows(tmp_path / "cli") == rows(tmp_path / "pool")
    with pytest.raises(TypeError, match="library: expected a TerrainLibrary, got CNNClassifier; a trained CNN "
                                        "goes to model="):
        classify_archive(archive, fitted, tmp_path / "x", progress=False)


def test_classify_model_errors_are_named(fitted, archive, tmp_path, capsys):
    from asas_torch.cli import main

    ckpt = fitted.save(tmp_path / "cnn.ckpt")
    assert main(["classify", str(archive), "--model", str(ckpt), "--library", "checkpoints/hog.pt",
                 "--out", str(tmp_path / "o")]) == 2
    assert "give --library or --model, not both" in capsys.readouterr().err
    bad = bytearray(ckpt.read_bytes())
    bad[len(bad) // 3] ^= 0x10
    (tmp_path / "bad.ckpt").write_bytes(bytes(bad))
    assert main(["classify", str(archive), "--model", str(tmp_path / "bad.ckpt"), "--out", str(tmp_path / "o")]) == 2
    assert "bad.ckpt" in capsys.readouterr().err
