"""scripts/screen_cnn_data.py: its extra training cells (quadrants, the test
sols' range kept out), the renormalised main-class probabilities, the
out-of-fold stacking and the page, on hand-made cells and caches."""

import json

import numpy as np
import pytest
import torch

from asas_torch.data.cells import LabelledCells


@pytest.fixture(scope="module")
def cd(load_script):
    return load_script("screen_cnn_data")


def _cells(images, labels, files, sols, classes=("sand", "bedrock", "gravel")):
    x = torch.as_tensor(np.asarray(images, dtype=np.float32))[:, None]
    return LabelledCells(cells=x, labels=torch.tensor(labels), classes=list(classes), files=list(files),
                         groups=[f.split("/")[-1][3:8] for f in files], intensities=x.mean(dim=(1, 2, 3)),
                         sols=list(sols))


def test_cell_position(cd):
    assert cd.cell_position("cells100/bedrock/ms_401_1_x0150_y0300_s100.png") == ("401_1", 150, 300, 100)
    with pytest.raises(ValueError, match=r"foo\.png: not a Mars cell name"):
        cd.cell_position("cells/sand/foo.png")


def test_quadrants_are_the_missing_squares_of_the_grid(cd):
    rng = np.random.default_rng(0)
    imgs = rng.random((2, 4, 4))
    big = _cells(imgs, [1, 2], ["bedrock/ms_122_1_x0000_y0008_s4.png", "gravel/ms_401_2_x0004_y0000_s4.png"],
                 [122, 401])
    # the existing 2-px cells: the top-left quadrant of the first cell and the bottom-right of the second
    have = {("122_1", 0, 8), ("401_2", 6, 2)}
    q = cd.quadrants(big, have)
    assert len(q) == 6
    assert q.files == ["bedrock/ms_122_1_x0000_y0008_s4.png#2,0", "bedrock/ms_122_1_x0000_y0008_s4.png#0,2",
                       "bedrock/ms_122_1_x0000_y0008_s4.png#2,2", "gravel/ms_401_2_x0004_y0000_s4.png#0,0",
                       "gravel/ms_401_2_x0004_y0000_s4.png#2,0", "gravel/ms_401_2_x0004_y0000_s4.png#0,2"]
    assert q.labels.tolist() == [1, 1, 1, 2, 2, 2] and q.sols == [122] * 3 + [401] * 3
    assert q.groups == ["122_1"] * 3 + ["401_2"] * 3
    np.testing.assert_array_equal(q.cells[0, 0].numpy(), imgs[0, 0:2, 2:4].astype(np.float32))
    np.testing.assert_array_equal(q.cells[1, 0].numpy(), imgs[0, 2:4, 0:2].astype(np.float32))
    np.testing.assert_array_equal(q.cells[5, 0].numpy(), imgs[1, 2:4, 0:2].astype(np.float32))
    assert q.intensities[2].item() == pytest.approx(imgs[0, 2:4, 2:4].mean(), rel=1e-6)
    assert len(cd.quadrants(big, {(s, x, y) for s, x0, y0 in (("122_1", 0, 8), ("401_2", 4, 0))
                                  for x in (x0, x0 + 2) for y in (y0, y0 + 2)})) == 0


def test_no_extra_cell_from_the_test_sols_range(cd):
    z = np.zeros((6, 2, 2))
    main = _cells(z[:3], [0, 1, 2], [f"c/ms_1{i}_1_x0000_y0000_s2.png" for i in range(3)], [100, 140, 210])
    extra = _cells(z, [3, 3, 3, 3, 3, 3], [f"s/ms_2{i}_1_x0000_y0000_s2.png" for i in range(6)],
                   [100, 139, 140, 175, 210, 250], classes=("sand", "bedrock", "gravel", "soil"))
    extra.sols[0] = None  # no sol: left out
    # test sols 140 and 210: everything from 140 to 210 stays out, 139 and 250 join
    assert cd.outside_test_range(extra, [210, 140]).tolist() == [1, 5]
    train = cd.training_set(main, [0], extra, [140, 210], ["sand", "bedrock", "gravel", "soil"])
    assert train.sols == [100, 139, 250] and train.labels.tolist() == [0, 3, 3]
    assert train.classes == ["sand", "bedrock", "gravel", "soil"] and len(train.files) == len(train.groups) == 3


def test_main_class_proba(cd):
    p = np.array([[0.2, 0.2, 0.1, 0.5], [0.0, 0.6, 0.3, 0.1]])
    np.testing.assert_allclose(cd.main_class_proba(p), [[0.4, 0.4, 0.2], [0.0, 2 / 3, 1 / 3]])
    np.testing.assert_allclose(cd.main_class_proba(p[:, :3] / p[:, :3].sum(1, keepdims=True)),
                               [[0.4, 0.4, 0.2], [0.0, 2 / 3, 1 / 3]])


def test_stacking_reads_no_label_of_the_held_out_fold(cd):
    rng = np.random.default_rng(1)
    ys = [rng.integers(0, 3, 60) for _ in range(3)]
    # member A is right where the label is even, member B (0.9 on the truth) everywhere
    a = [np.where((y % 2 == 0)[:, None], np.eye(3)[y], np.eye(3)[(y + 1) % 3]) * 0.8 + 0.2 / 3 for y in ys]
    b = [np.eye(3)[y] * 0.7 + 0.1 for y in ys]
    feats = [cd.stack_features([pa, pb]) for pa, pb in zip(a, b)]
    assert feats[0].shape == (60, 6)
    np.testing.assert_allclose(feats[0][:, 3:], np.log(b[0]))
    assert cd.stack_features([np.array([[0.0, 1.0, 0.0]])])[0, 0] == pytest.approx(np.log(cd.STACK_EPS))
    pred = cd.stacked_predictions(feats, ys, C=1.0)
    assert all((p == y).mean() == 1.0 for p, y in zip(pred, ys))  # it learns to follow B
    shuffled = [ys[0], ys[1], rng.permutation(ys[2])]
    assert (cd.stacked_predictions(feats, shuffled, C=1.0)[2] == pred[2]).all()
    # noise features; class 2 only in the held-out fold: never predicted there, as nothing else has it
    noise = [rng.normal(size=(40, 6)) for _ in range(3)]
    only = [rng.integers(0, 2, 40), rng.integers(0, 2, 40), np.full(40, 2)]
    assert 2 not in cd.stacked_predictions(noise, only, C=100.0)[2]


def _hand_made_caches(cd, tmp_path):
    ens, cache = tmp_path / "ensemble", tmp_path / "cnn_data"
    onehot = np.eye(3, dtype=np.float32)
    ys = [np.array([0, 1, 1, 2]), np.array([0, 0, 1, 2, 2])]
    for i, y in enumerate(ys):
        d = ens / "sol-range" / f"fold{i}"
        d.mkdir(parents=True)
        np.save(d / "labels.npy", y)
        for m in cd.REFERENCE:
            np.savez(d / f"{m}.npz", proba=onehot[y] * 0.7 + 0.1)  # every reference member right
        c = cache / "sol-range" / f"fold{i}"
        c.mkdir(parents=True)
        for m in cd.MEMBERS:
            for s in cd.SEEDS:
                for tta in (False, True):
                    # seed 0 calls everything sand, seeds 1 and 2 are right: the mean is right
                    p = onehot[np.zeros_like(y)] if s == 0 else onehot[y]
                    np.savez(c / f"{cd.ee.member_file(m, tta, s)}.npz", proba=p)
    run = {"protocols": {"sol-range": "hand-made"}, "n_folds": {"sol-range": 2},
           "extra_cells": {m: {"soil": 7} for m in cd.MEMBERS}, "fits": {}, "machine": "test"}
    (cache / "run.json").write_text(json.dumps(run))
    return ens, cache


def test_report_from_hand_made_caches(cd, tmp_path):
    ens, cache = _hand_made_caches(cd, tmp_path)
    out = tmp_path / "out"
    assert cd.main(["--report", "--protocols", "sol-range", "--folds", "2", "--ensemble-cache", str(ens),
                    "--cache", str(cache), "--out", str(out)]) == 0
    res = json.loads((out / "cnn_data_screen.json").read_text())
    t = res["table"]
    # seed 0 alone: all sand -> sand 1, bedrock 0, gravel 0
    assert t["cnn_soil"]["sol-range"]["per_class"] == {"sand": 1.0, "bedrock": 0.0, "gravel": 0.0}
    # the three seeds' mean: 1/3 on sand, 2/3 on the truth -> all right
    assert t["cnn_soil_seeds_tta"]["sol-range"]["average"] == 1.0
    assert t["cnn_quadrants_seeds + cnn_seeds + svm_hog"]["sol-range"]["minimum"] == 1.0
    assert "cnn_soil_bigrock_seeds_tta + cnn_seeds_tta + knn_it_hog" in t
    assert len(t) == len(cd.REFERENCE_ROWS) + len(cd.MEMBERS) * 2 * (2 + len(cd.WITH_NEW))
    assert len(res["stacked"]) == len(cd.STACKED) * len(cd.STACK_C)
    page = (out / "cnn_data_screen.md").read_text()
    assert "| CNN +soil | **33.3** | 0.0 | 100.0 / 0.0 / 0.0 |" in page
    assert "| CNN +soil x3 seeds TTA | **100.0** | 100.0 | 100.0 / 100.0 / 100.0 |" in page
    assert "**Stacking**" in page and "is reached**" in page


def test_missing_caches_name_the_file(cd, tmp_path, capsys):
    ens, cache = _hand_made_caches(cd, tmp_path)
    (ens / "sol-range" / "fold1" / "svm_hog.npz").unlink()
    with pytest.raises(SystemExit) as e:
        cd.main(["--report", "--protocols", "sol-range", "--folds", "2", "--ensemble-cache", str(ens),
                 "--cache", str(cache), "--out", str(tmp_path / "out")])
    assert e.value.code == 2
    assert "sol-range/fold1/svm_hog.npz is missing" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    ens, cache = _hand_made_caches(cd, tmp_path / "b")
    (cache / "sol-range" / "fold0" / "cnn_quadrants_tta_seed2.npz").unlink()
    assert cd.main(["--report", "--protocols", "sol-range", "--folds", "2", "--ensemble-cache", str(ens),
                    "--cache", str(cache), "--out", str(tmp_path / "b" / "out")]) == 1
    assert "fold0/cnn_quadrants_tta_seed2.npz is missing" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cd.main(["--members", "cnn_bogus", "--report"])


def test_compute_trains_each_member_fold_and_seed_once(cd, mars_root, tmp_path, monkeypatch):
    # The training itself is stubbed: what is checked is what compute() hands
    # it, what it caches, and that a second run trains nothing.
    import argparse

    from asas_torch.data.dataset import CellFolder

    calls = []

    class Stub:
        best_epoch_, epochs_run_, tta = 1, 2, False

        def __init__(self, n):
            self.n = n

        def predict_proba(self, cells):
            p = torch.rand(len(cells), self.n, generator=torch.Generator().manual_seed(len(cells)))
            return p / p.sum(1, keepdim=True)

    def fit(train, params, seed):
        calls.append((len(train), tuple(train.classes), seed, sorted({s for s, y in zip(train.sols, train.labels.tolist())
                                                                       if y >= 3})))
        assert params == cd.cnn_variants.VARIANTS["cell"]
        return Stub(len(train.classes)), 0.5

    monkeypatch.setattr(cd.cnn_variants, "_fit", fit)
    main = LabelledCells.from_folder(CellFolder(mars_root / "cells", classes=cd.CLASSES))
    (tr, te), = cd.ee.folds(main, "sol")[0]
    ens = tmp_path / "ens" / "sol" / "fold0"
    ens.mkdir(parents=True)
    np.save(ens / "labels.npy", np.asarray(main.labels)[te])
    args = argparse.Namespace(cells=str(mars_root / "cells"), threads=1, folds=0)
    cache = tmp_path / "cache"
    run = cd.compute(args, cache, tmp_path / "ens", ["sol"], ["cnn_soil", "cnn_quadrants"], (0, 1), None)
    assert [(c[1], c[2]) for c in calls] == [(("sand", "bedrock", "gravel", "soil"), 0),
                                            (("sand", "bedrock", "gravel", "soil"), 1),
                                            (("sand", "bedrock", "gravel"), 0), (("sand", "bedrock", "gravel"), 1)]
    test_sols = {main.sols[j] for j in te}
    assert calls[0][3] and not any(min(test_sols) <= s <= max(test_sols) for s in calls[0][3])  # soil: training sols only
    assert run["extra_cells"]["cnn_soil"] == {"soil": 800}
    assert set(run["extra_cells"]["cnn_quadrants"]) == {"sand", "bedrock", "gravel"}
    assert 0 < run["fits"]["sol/0/cnn_quadrants/0"]["extra"] < sum(run["extra_cells"]["cnn_quadrants"].values())
    for m in ("cnn_soil", "cnn_quadrants"):
        for s in (0, 1):
            for tta in (False, True):
                p = np.load(cache / "sol" / "fold0" / f"{cd.ee.member_file(m, tta, s)}.npz")["proba"]
                assert p.shape == (len(te), 3)
                np.testing.assert_allclose(p.sum(1), 1, rtol=1e-5)
    assert run["fits"]["sol/0/cnn_soil/1"]["extra"] == calls[1][0] - len(tr)
    cd.compute(args, cache, tmp_path / "ens", ["sol"], ["cnn_soil", "cnn_quadrants"], (0, 1), None)
    assert len(calls) == 4  # all cached
    np.save(ens / "labels.npy", np.asarray(main.labels)[te][::-1])
    with pytest.raises(SystemExit, match="not those of sol fold 0"):
        cd.compute(args, cache, tmp_path / "ens", ["sol"], ["cnn_soil"], (0,), None)


def test_replication_section_from_hand_made_caches(cd, tmp_path):
    ens, cache = _hand_made_caches(cd, tmp_path)
    onehot = np.eye(3, dtype=np.float32)
    out = tmp_path / "out"
    args = ["--report", "--protocols", "sol-range", "--folds", "2", "--ensemble-cache", str(ens), "--cache", str(cache),
            "--out", str(out)]
    for i in range(2):
        y = np.load(ens / "sol-range" / f"fold{i}" / "labels.npy")
        for m in cd.REPLICATE_MEMBERS:
            for s in cd.REPLICATE_SEEDS:
                for tta in (False, True):
                    # the plain CNN calls everything bedrock; CNN +soil: seed 3 gravel, seeds 4 and 5 right
                    p = onehot[np.ones_like(y)] if m == "cnn_plain" else onehot[np.full_like(y, 2) if s == 3 else y]
                    if (i, m, s, tta) != (1, "cnn_soil", 5, True):  # one file left out first
                        np.savez(cache / "sol-range" / f"fold{i}" / f"{cd.ee.member_file(m, tta, s)}.npz", proba=p)
    assert cd.main(args) == 0
    assert "replication" not in json.loads((out / "cnn_data_screen.json").read_text())
    assert "## Replication" not in (out / "cnn_data_screen.md").read_text()
    y1 = np.load(ens / "sol-range" / "fold1" / "labels.npy")
    np.savez(cache / "sol-range" / "fold1" / "cnn_soil_tta_seed5.npz", proba=onehot[y1])
    assert cd.main(args) == 0
    rep = json.loads((out / "cnn_data_screen.json").read_text())["replication"]
    assert len(rep) == len(cd.replication_rows()) == 36
    assert rep["cnn_plain_rep"]["sol-range"]["per_class"] == {"sand": 0.0, "bedrock": 1.0, "gravel": 0.0}
    assert rep["cnn_soil_rep_tta"]["sol-range"]["average"] == 1.0
    # x6: the reference seed set (0.7 on the truth + 0.1) and all-bedrock, averaged: 0.45 / 0.55 -> bedrock
    assert rep["cnn_plain_x6"]["sol-range"]["per_class"]["bedrock"] == 1.0
    assert rep["cnn_plain_x6 + svm_hog"]["sol-range"]["average"] == 1.0
    page = (out / "cnn_data_screen.md").read_text()
    assert "## Replication: seeds 3, 4, 5" in page
    assert "| CNN x3 seeds (3-5) | **33.3** | 0.0 | 0.0 / 100.0 / 0.0 |" in page
    assert "| CNN +soil x6 seeds + SVM(hog) | **100.0** |" in page
    assert ("CNN +soil x3 seeds (3-5) + SVM(hog): 100.0 % (minimum 100.0 %), the target reached. "
            "CNN +soil x6 seeds + SVM(hog): 100.0 % (minimum 100.0 %), the target reached.") in page
    # soil against plain: seeds 0-2 both 100; 3-5: 100 against 33.3; all six: 100 against 33.3
    assert "(seeds 0-2, 3-5, all six): +0.0 / +66.7 / +66.7 points." in page
    fold = {"probas": {"cnn_seeds": onehot[[0, 1]], "cnn_seeds_tta": onehot[[0, 1]],
                       "cnn_soil_seeds": onehot[[2, 2]], "cnn_soil_seeds_tta": onehot[[2, 2]]}}
    data = {"sol-range": [fold]}
    assert not cd.load_replication(tmp_path / "nothing", data) and set(fold["probas"]) == {
        "cnn_seeds", "cnn_seeds_tta", "cnn_soil_seeds", "cnn_soil_seeds_tta"}


def test_replicate_flag_checks(cd, capsys):
    for argv in (["--replicate", "--members", "cnn_soil"], ["--replicate", "--quick"], ["--replicate", "--seeds", "0"]):
        with pytest.raises(SystemExit) as e:
            cd.main(argv)
        assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--replicate trains its own members" in err and "the replication's seeds are 3, 4, 5" in err
