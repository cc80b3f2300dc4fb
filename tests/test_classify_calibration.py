"""Calibration (asas_torch/classify/calibration.py): ECE, temperature and
isotonic calibrators, the coverage-accuracy curve and the unknown threshold,
and the harness's calibrated predict_proba on small synthetic data."""

import numpy as np
import pytest
import torch

from asas_torch.classify.calibration import (
    IsotonicCalibrator,
    TemperatureCalibrator,
    choose_unknown_threshold,
    coverage_accuracy_curve,
    expected_calibration_error,
    make_calibrator,
    reliability_bins,
)


def _overconfident(n=4000, seed=0, temperature=3.0):
    """True probabilities softmax(z); the model reports softmax(3 z): sure
    of itself far beyond its accuracy."""
    rng = np.random.default_rng(seed)
    z = rng.normal(0, 1.0, size=(n, 3))
    p_true = np.exp(z) / np.exp(z).sum(1, keepdims=True)
    y = np.array([rng.choice(3, p=p) for p in p_true])
    p_model = np.exp(temperature * z) / np.exp(temperature * z).sum(1, keepdims=True)
    return p_model, y


def test_ece_hand_made_values():
    # All at confidence 0.9: half right -> |0.5 - 0.9| = 0.4.
    assert expected_calibration_error([[0.9, 0.1], [0.9, 0.1]], [0, 1]) == pytest.approx(0.4)
    # Perfectly confident and right: 0.
    assert expected_calibration_error([[1.0, 0.0], [0.0, 1.0]], [0, 1]) == pytest.approx(0.0)
    # Two bins: conf 0.95 all right (gap 0.05), conf 0.55 none right (gap 0.55); equal weights.
    p = [[0.95, 0.05], [0.95, 0.05], [0.55, 0.45], [0.55, 0.45]]
    assert expected_calibration_error(p, [0, 0, 1, 1]) == pytest.approx((0.05 + 0.55) / 2)


def test_reliability_bins_are_15_equal_width_and_count_every_row():
    p, y = _overconfident(500)
    r = reliability_bins(p, y)
    assert len(r["edges"]) == 16 and np.allclose(np.diff(r["edges"]), 1 / 15)
    assert r["count"].sum() == 500


def test_pred_argument_scores_the_methods_own_labels():
    # The method predicted class 1 (e.g. after IT) though proba favours 0.
    p = np.array([[0.8, 0.2], [0.8, 0.2]])
    assert expected_calibration_error(p, [1, 1], pred=[1, 1]) == pytest.approx(0.8)  # conf 0.2, acc 1


@pytest.mark.parametrize("name", ["temperature", "isotonic"])
def test_calibration_lowers_ece_on_a_miscalibrated_case(name):
    p_fit, y_fit = _overconfident(4000, seed=1)
    p_test, y_test = _overconfident(4000, seed=2)
    before = expected_calibration_error(p_test, y_test)
    cal = make_calibrator(name).fit(p_fit, y_fit)
    after = expected_calibration_error(cal.transform(p_test), y_test)
    assert before > 0.15
    assert after < 0.04 and after < before / 4


def test_temperature_recovers_the_overconfidence_factor():
    p, y = _overconfident(6000, seed=3)
    t = TemperatureCalibrator().fit(p, y).temperature_
    assert t == pytest.approx(3.0, rel=0.1)
    # Temperature keeps the arg-max; rows still sum to 1.
    q = TemperatureCalibrator().fit(p, y).transform(torch.from_numpy(p))
    assert isinstance(q, torch.Tensor)
    assert torch.equal(q.argmax(1), torch.from_numpy(p).argmax(1))
    assert torch.allclose(q.sum(1), torch.ones(len(q)), atol=1e-5)


def test_isotonic_keeps_rows_normalised_and_monotone():
    p, y = _overconfident(3000, seed=4)
    cal = IsotonicCalibrator().fit(p, y)
    q = cal.transform(p)
    assert np.allclose(q.sum(1), 1.0, atol=1e-5)
    conf_in, conf_out = p.max(1), q[np.arange(len(q)), p.argmax(1)]
    order = np.argsort(conf_in)
    assert np.all(np.diff(conf_out[order]) >= -1e-6)


def test_unfitted_and_unknown_calibrators_refuse():
    with pytest.raises(RuntimeError, match="fit"):
        TemperatureCalibrator().transform(np.ones((1, 2)) / 2)
    with pytest.raises(ValueError, match="temperature, isotonic"):
        make_calibrator("platt")
    with pytest.raises(ValueError, match=r"\(N, C\)"):
        expected_calibration_error([0.5, 0.5], [0])


def test_coverage_accuracy_curve_and_threshold_choice():
    # Confident rows right, unsure rows wrong: a threshold between them keeps only right ones.
    p = np.array([[0.95, 0.05]] * 6 + [[0.55, 0.45]] * 4)
    y = np.array([0] * 6 + [1] * 4)
    c = coverage_accuracy_curve(p, y, thresholds=[0.0, 0.6, 0.99])
    assert c["coverage"] == [1.0, 0.6, 0.0]
    assert c["accuracy"][0] == pytest.approx(0.6) and c["accuracy"][1] == 1.0 and c["accuracy"][2] is None
    t = choose_unknown_threshold(c, target_accuracy=0.9, min_coverage=0.5)
    assert t["threshold"] == 0.6 and t["coverage"] == 0.6 and "smallest" in t["rule"]
    # Target out of reach: the best average at enough coverage, said so.
    t2 = choose_unknown_threshold(c, target_accuracy=0.9, min_coverage=0.7)
    assert t2["threshold"] == 0.0 and "not reached" in t2["rule"]


def test_knn_distance_weighted_proba():
    from asas_torch.classify.knn import KNNClassifier

    X = torch.tensor([[0.0], [1.0], [10.0]])
    y = torch.tensor([0, 0, 1])
    clf = KNNClassifier(3, proba_weights="distance").fit(X, y, 2)
    p = clf.predict_proba(torch.tensor([[9.0]]))
    # distances 9, 8, 1 (+ eps = 1e-3 * 9): weights 1/9.009, 1/8.009, 1/1.009
    w = np.array([1 / 9.009, 1 / 8.009, 1 / 1.009])
    assert p[0, 1].item() == pytest.approx(w[2] / w.sum(), rel=1e-4)
    assert clf.predict(torch.tensor([[9.0]])).tolist() == [0]  # the vote stays the majority
    # The default stays the vote shares.
    assert KNNClassifier(3).fit(X, y, 2).predict_proba(torch.tensor([[9.0]]))[0, 1].item() == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="uniform, distance"):
        KNNClassifier(3, proba_weights="gauss").fit(X, y, 2).predict_proba(X)


def test_harness_reports_ece_and_writes_reliability_pngs(synthetic_cells_dir, tmp_path):
    from asas_torch.classify.evaluate import cross_validate, write_outputs
    from asas_torch.data.cells import load_cell_folder

    cells = load_cell_folder(synthetic_cells_dir, classes=["sand", "bedrock", "gravel"])
    m = cross_validate(cells, {"name": "hog"}, methods=("knn", "knn_it_adaptive", "svm"), folds=3,
                       calibration="isotonic")
    cal = m["calibration"]
    assert set(cal) == {"knn", "knn_it_adaptive", "svm"}
    for name, c in cal.items():
        assert c["bins"] == 15
        for kind in ("raw", "temperature", "isotonic"):
            assert 0.0 <= c[f"ece_{kind}"] <= 1.0
        assert sum(c["reliability_raw"]["count"]) == 120
        assert 0.0 <= c["unknown_threshold"]["threshold"] < 1.0
    out = write_outputs(m, tmp_path / "ev")
    assert (out / "reliability_knn.png").stat().st_size > 1000
    assert (out / "coverage_accuracy.png").stat().st_size > 1000
    assert "15 equal-width bins" in (out / "calibration.md").read_text()
    rows = (out / "coverage_accuracy.csv").read_text().splitlines()
    assert rows[0] == "method,split,threshold,coverage,accuracy,average" and len(rows) == 1 + 3 * 2 * 100
