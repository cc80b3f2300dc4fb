"""Splits that look like use (issue 12): the train-earlier / test-later sol
split, leave-sol-range-out folds, the manifest's sol column, the harness and
``asas eval --split sol / --group-by sol-range`` on small synthetic data."""

import csv
import json

import numpy as np
import pytest
import torch

from asas_torch.classify.selection import SolSplitError, sol_cut, sol_range_folds, sol_split


def _sols_labels():
    # Sols 1..10; class 2 appears only on sols 1-2 and 9-10 (like bedrock).
    sols, labels = [], []
    for s in range(1, 11):
        for c in (0, 1):
            sols += [s] * 5
            labels += [c] * 5
        if s in (1, 2, 9, 10):
            sols += [s] * 5
            labels += [2] * 5
    return np.array(sols), np.array(labels)


def test_sol_split_never_puts_one_sol_on_both_sides():
    sols, labels = _sols_labels()
    for frac in (0.1, 0.3, 0.5):
        tr, te, cut = sol_split(sols, labels, test_fraction=frac)
        assert set(sols[tr]).isdisjoint(set(sols[te]))
        assert sols[tr].max() < cut <= sols[te].min()
        assert len(tr) + len(te) == len(sols)


def test_sol_cut_keeps_every_class_on_both_sides():
    sols, labels = _sols_labels()
    # 30 % test would cut at sol 8 (test 8-10: 40 of 120 = 33 %); class 2 is on both sides.
    cut = sol_cut(sols, labels, test_fraction=0.3)
    assert cut == 8
    test = sols >= cut
    for c in range(3):
        assert (test & (labels == c)).any() and (~test & (labels == c)).any()
    # A class only on early sols: no boundary keeps it on both sides.
    with pytest.raises(SolSplitError, match="every class"):
        sol_cut([1, 1, 2, 2], [0, 1, 0, 0])
    with pytest.raises(SolSplitError, match="two distinct sols"):
        sol_cut([3, 3], [0, 1])
    with pytest.raises(SolSplitError, match="needs a sol"):
        sol_split([1, None], [0, 1])


def test_sol_split_explicit_cut():
    sols, labels = _sols_labels()
    tr, te, cut = sol_split(sols, labels, cut=6)
    assert cut == 6 and sols[te].min() == 6 and sols[tr].max() == 5


def test_sol_range_folds_are_contiguous_disjoint_and_cover_everything():
    sols, _ = _sols_labels()
    folds, ranges = sol_range_folds(sols, 4)
    assert len(folds) == 4 == len(ranges)
    seen = np.concatenate([te for _, te in folds])
    assert sorted(seen.tolist()) == list(range(len(sols)))
    for (tr, te), (lo, hi) in zip(folds, ranges):
        assert set(sols[te]) == set(range(lo, hi + 1))  # contiguous
        assert set(sols[tr]).isdisjoint(set(sols[te]))
    assert [r[0] for r in ranges] == sorted(r[0] for r in ranges)
    sizes = [len(te) for _, te in folds]
    assert max(sizes) - min(sizes) <= 15  # about equal cell counts
    with pytest.raises(SolSplitError, match="at least 3 sols"):
        sol_range_folds([1, 1, 2], 3)


@pytest.fixture(scope="module")
def sol_cells_dir(synthetic_cells_dir, tmp_path_factory):
    """The synthetic cells with a ``sol`` column: each scene gets a sol."""
    import shutil

    root = tmp_path_factory.mktemp("sol_cells") / "cells"
    shutil.copytree(synthetic_cells_dir, root)
    with open(root / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    scenes = sorted({r["scene"] for r in rows})
    sol_of = {s: 100 + 10 * i for i, s in enumerate(scenes)}
    for r in rows:
        r["sol"] = sol_of[r["scene"]]
    with open(root / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return root


def test_load_cell_folder_reads_the_sol_column(sol_cells_dir, synthetic_cells_dir):
    from asas_torch.data.cells import load_cell_folder, sol_from_filename

    cells = load_cell_folder(sol_cells_dir, classes=["sand", "bedrock", "gravel"])
    assert cells.sols is not None and all(isinstance(s, int) for s in cells.sols)
    # One sol per scene, carried by subset().
    pairs = set(zip(cells.groups, cells.sols))
    assert len(pairs) == len(set(cells.groups))
    sub = cells.subset(torch.tensor([0, 5]))
    assert sub.sols == [cells.sols[0], cells.sols[5]]
    # Without a sol column and without Mars names there are no sols.
    assert load_cell_folder(synthetic_cells_dir, classes=["sand"]).sols is None
    assert sol_from_filename("ms_388_2_x0100_y0550_s50.png") == 388
    assert sol_from_filename("cell_7.png") is None


def test_harness_sol_split_and_sol_range_cv(sol_cells_dir):
    from asas_torch.classify.evaluate import cross_validate
    from asas_torch.data.cells import load_cell_folder

    cells = load_cell_folder(sol_cells_dir, classes=["sand", "bedrock", "gravel"])
    m = cross_validate(cells, {"name": "hog"}, methods=("knn", "svm"), split="sol")
    p = m["protocol"]
    assert p["type"] == "sol-split" and p["train_sols"][1] < p["cut"] <= p["test_sols"][0]
    assert p["n_train"] + p["n_test"] == len(cells)
    assert all(n > 0 for n in p["train_counts"].values()) and all(n > 0 for n in p["test_counts"].values())
    assert sum(map(sum, m["methods"]["knn"]["confusion"])) == p["n_test"]
    r = cross_validate(cells, {"name": "hog"}, methods=("knn",), folds=3, group_by="sol-range")
    assert r["protocol"]["group_by"] == "sol-range" and len(r["protocol"]["sol_ranges"]) == 3
    assert sum(map(sum, r["methods"]["knn"]["confusion"])) == len(cells)  # each cell tested once
    with pytest.raises(ValueError, match="scene, sol-range"):
        cross_validate(cells, {"name": "hog"}, methods=("knn",), group_by="month")


def test_cli_eval_split_sol_with_calibration(sol_cells_dir, tmp_path):
    from asas_torch.cli import main

    out = tmp_path / "ev"
    assert main(["eval", "--train", str(sol_cells_dir), "--split", "sol", "--descriptor", "hog",
                 "--methods", "knn,knn_it_adaptive,svm", "--calibration", "isotonic", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["protocol"]["type"] == "sol-split"
    assert set(m["calibration"]) == {"knn", "knn_it_adaptive", "svm"}
    assert m["calibration_groups"] == "sol-range"
    assert (out / "reliability_svm.png").is_file() and (out / "coverage_accuracy.csv").is_file()
    out2 = tmp_path / "ev2"
    assert main(["eval", "--train", str(sol_cells_dir), "--folds", "3", "--group-by", "sol-range",
                 "--methods", "knn", "--calibration", "none", "--out", str(out2)]) == 0
    m2 = json.loads((out2 / "metrics.json").read_text())
    assert m2["protocol"]["group_by"] == "sol-range" and "calibration" not in m2


def test_cli_eval_split_sol_without_sols_is_a_clear_error(synthetic_cells_dir, tmp_path, capsys):
    from asas_torch.cli import main

    rc = main(["eval", "--train", str(synthetic_cells_dir), "--split", "sol", "--methods", "knn",
               "--out", str(tmp_path / "x")])
    assert rc != 0
    assert "sol" in capsys.readouterr().err


def test_real_mars_sol_split_cut_and_counts(mars_root):
    """The documented cut: sols 122-388 train, 401-429 test (32.8 % of the
    cells), every class on both sides."""
    rows = [r for r in csv.DictReader(open(mars_root / "manifest.csv"))
            if r["size"] == "50" and r["label"] in ("sand", "bedrock", "gravel")]
    sols = np.array([int(r["sol"]) for r in rows])
    labels = np.array([("sand", "bedrock", "gravel").index(r["label"]) for r in rows])
    tr, te, cut = sol_split(sols, labels, test_fraction=0.3)
    assert cut == 401 and len(te) == 975 and len(tr) == 2001
    assert np.bincount(labels[te], minlength=3).tolist() == [120, 262, 593]
    assert np.bincount(labels[tr], minlength=3).tolist() == [456, 938, 607]
    _, ranges = sol_range_folds(sols, 5)
    assert ranges == [(122, 127), (137, 340), (343, 378), (383, 404), (406, 429)]
