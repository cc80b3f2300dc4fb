"""scripts/screen_lbp.py: its LBP histograms against hand-computed codes and
an independent implementation, LBP's invariances, and its scoring, overlap,
oracle, cache check and report on hand-made probabilities."""

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def lbp(load_script):
    return load_script("screen_lbp")


def _independent_uniform_codes(img, p, r):
    """Rotation-invariant uniform LBP (Ojala et al. 2002, riu2) written out:
    P samples on a circle of radius r (angle 2 pi k / P, row offset -r sin,
    column offset r cos, rounded to 5 decimals as scikit-image does),
    bilinearly interpolated; bit = sample >= centre; uniform when the
    circular bit string changes at most twice (wrap-around counted): code =
    number of ones, else P + 1. Border of r cropped."""
    img = img.astype(np.float64)
    h, w = img.shape
    rr, cc = np.mgrid[r:h - r, r:w - r]
    centre = img[rr, cc]
    bits = []
    for k in range(p):
        y = rr + np.round(-r * np.sin(2 * np.pi * k / p), 5)
        x = cc + np.round(r * np.cos(2 * np.pi * k / p), 5)
        y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
        y1, x1 = np.ceil(y).astype(int), np.ceil(x).astype(int)
        dy, dx = y - y0, x - x0
        top = (1 - dx) * img[y0, x0] + dx * img[y0, x1]
        bottom = (1 - dx) * img[y1, x0] + dx * img[y1, x1]
        sample = (1 - dy) * top + dy * bottom
        d = sample - centre
        # no sample within rounding of its centre but an exact tie: both implementations agree
        assert ((d == 0) | (np.abs(d) > 1e-9)).all()
        bits.append(d >= 0)
    bits = np.stack(bits)
    changes = (bits != np.roll(bits, 1, axis=0)).sum(0)
    return np.where(changes <= 2, bits.sum(0), p + 1)


def test_hand_computed_codes_of_a_3x3_cell(lbp):
    # One interior pixel each (R = 1 crops the border): a one-hot histogram.
    # Vertical step 0 | 5 | 9: east, north-east, north, south, south-east >= 5
    # (north and south tie at 5), west and the western diagonals below:
    # bits 1,1,1,0,0,0,1,1 counter-clockwise from east, uniform, 5 ones.
    step = np.array([[0, 5, 9]] * 3, dtype=np.uint8)
    # Centre 5, every neighbour 9: all ones, code P = 8.
    bright = np.full((3, 3), 9, dtype=np.uint8)
    bright[1, 1] = 5
    # Edge neighbours 9, corners 0: each diagonal sample interpolates
    # 0.2929 * (0.2929 * 9 + 0.7071 * 0) ... = 4.16 < 5: 1,0,1,0,... is not
    # uniform, code P + 1 = 9.
    cross = np.array([[0, 9, 0], [9, 5, 9], [0, 9, 0]], dtype=np.uint8)
    for img, code in ((step, 5), (bright, 8), (cross, 9)):
        expected = np.zeros(10)
        expected[code] = 1.0
        np.testing.assert_array_equal(lbp.uniform_hist(img, 8, 1), expected)
    # A flat patch: every sample ties with its centre, all ones at every radius.
    for p, r in lbp.RADII:
        np.testing.assert_array_equal(lbp.uniform_codes(np.full((9, 9), 7, np.uint8), p, r), p)


def test_histograms_equal_an_independent_count(lbp):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (20, 20)).astype(np.uint8)
    for p, r in lbp.RADII:
        codes = _independent_uniform_codes(img, p, r)
        np.testing.assert_array_equal(lbp.uniform_codes(img, p, r), codes)
        expected = np.array([(codes == k).mean() for k in range(p + 2)])
        np.testing.assert_allclose(lbp.uniform_hist(img, p, r), expected, rtol=0, atol=1e-15)


def test_histograms_sum_to_one(lbp):
    rng = np.random.default_rng(1)
    cells = rng.random((6, 1, 50, 50), dtype=np.float32)
    imgs = lbp.to_uint8(cells)
    assert imgs.dtype == np.uint8 and imgs.shape == (6, 50, 50)
    U, V = lbp.describe(imgs)
    for (p, r), u, v in zip(lbp.RADII, U, V):
        assert u.shape == (6, p + 2)
        np.testing.assert_allclose(u.sum(1), 1.0)
        assert v.shape == (6, (50 - 2 * r) ** 2) and v.dtype == np.float32 and (v >= 0).all()
    train = np.arange(4)
    for h in lbp.var_hists(V, train):
        assert h.shape == (6, lbp.VAR_BINS)
        np.testing.assert_allclose(h.sum(1), 1.0)
    # feature sets: one histogram per radius, multi the three, + VAR three more
    assert lbp.feature_matrix("u16_2", U, V, train) is U[1]
    np.testing.assert_allclose(lbp.feature_matrix("u_multi", U, V, train).sum(1), 3.0)
    x = lbp.feature_matrix("u_var_multi", U, V, train)
    assert x.shape == (6, sum(p + 2 for p, _ in lbp.RADII) + 3 * lbp.VAR_BINS)
    np.testing.assert_allclose(x.sum(1), 6.0)


def test_grey_level_and_rotation_invariance(lbp):
    rng = np.random.default_rng(2)
    img = rng.integers(130, 250, (24, 24)).astype(np.uint8)  # with ties
    # A strictly increasing, non-linear grey-level change (gamma 2 on 8
    # bits above 130: steps of more than one level, so distinct levels stay
    # distinct and ordered): where every sample falls on a pixel (P = 4,
    # R = 1) the codes are those of the original, LBP's defining invariance.
    gamma = np.rint(255 * (img / 255.0) ** 2).astype(np.uint8)
    assert len(np.unique(gamma)) == len(np.unique(img))
    np.testing.assert_array_equal(lbp.uniform_codes(gamma, 4, 1), lbp.uniform_codes(img, 4, 1))
    # The screen's operators interpolate most samples, which commutes with
    # increasing affine changes only (exposure, gain): those leave every
    # histogram as it is, a gamma does not.
    affine = (2 * (img.astype(np.int64) - 130) + 7).astype(np.uint8)
    for p, r in lbp.RADII:
        np.testing.assert_array_equal(lbp.uniform_hist(affine, p, r), lbp.uniform_hist(img, p, r))
        # rotation by 90 degrees maps the sampling circle onto itself
        for k in (1, 2, 3):
            np.testing.assert_array_equal(lbp.uniform_hist(np.rot90(img, k).copy(), p, r), lbp.uniform_hist(img, p, r))
    assert any((lbp.uniform_hist(gamma, p, r) != lbp.uniform_hist(img, p, r)).any() for p, r in lbp.RADII)


def test_members_rows_and_labels_are_the_original_screens(lbp):
    members = lbp.member_names(lbp.FEATURES)
    # 5 feature sets x (SVM C=1, C=10, k-NN) + inner-C SVMs on the two multi sets
    assert len(members) == 17 and members[:3] == ["lbpsvm_u8_1_C1", "lbpsvm_u8_1_C10", "lbpknn_u8_1"]
    assert "lbpsvm_u_var_multi_Cinner" in members and "lbpsvm_u8_1_Cinner" not in members
    # 4 references + 17 members + 3 reference ensembles + 17 x 5 with LBP
    assert len(lbp.rows(members)) == 109
    assert lbp.label("lbpsvm_u24_3_C10") == "SVM(LBP 24,3) C=10"
    assert lbp.label("lbpsvm_u_multi_Cinner") == "SVM(LBP multi) inner C"
    assert lbp.label("lbpknn_u_var_multi") == "k-NN(LBP+VAR multi)"
    assert lbp.label("svm_hog") == "SVM(hog)"
    assert lbp.FIXED_C == (1.0, 10.0) and lbp.INNER_C == (0.3, 1.0, 3.0, 10.0) and lbp.KNN_K == 19
    assert lbp.RADII == ((8, 1), (16, 2), (24, 3))


def _p(rows):
    return np.asarray(rows, dtype=np.float64)


def test_score_of_hand_made_probabilities(lbp):
    # Labels 0 = sand, 1 = bedrock, 2 = gravel; cells 2-4 are bedrock, 2 and 3 of scene 401_1.
    y = np.array([0, 0, 1, 1, 1, 2])
    groups = np.array(["100_1", "100_1", "401_1", "401_1", "402_1", "401_1"])
    a = _p([[.9, .1, 0], [.2, .7, .1], [.1, .8, .1], [.6, .3, .1], [.1, .2, .7], [0, .1, .9]])
    b = _p([[.8, .1, .1], [.5, .4, .1], [.2, .7, .1], [.1, .8, .1], [.3, .4, .3], [.1, .1, .8]])
    # mean argmax: 0, 1 (0.35 / 0.55), 1, 1 (0.35 / 0.55), 2 (0.3 / 0.5), 2
    s = lbp.score([a, b], y, groups)
    assert s["per_class"] == {"sand": 0.5, "bedrock": pytest.approx(2 / 3), "gravel": 1.0}
    assert s["average"] == pytest.approx((0.5 + 2 / 3 + 1.0) / 3)
    assert s["minimum"] == 0.5
    assert s["confusion"] == [[1, 1, 0], [0, 2, 1], [0, 0, 1]]
    # scene 401_1's bedrock: cells 2 and 3, both predicted bedrock
    assert s["401_1_bedrock"] == 1.0 and s["401_1_bedrock_n"] == 2
    # a alone: 0, 1, 1, 0, 2, 2: bedrock 1 of 3, 401_1 bedrock 1 of 2
    s = lbp.score([a], y, groups)
    assert s["per_class"]["bedrock"] == pytest.approx(1 / 3) and s["401_1_bedrock"] == 0.5
    # no 401_1 bedrock among the cells: None, not 0
    assert lbp.score([a], y, np.array(["x"] * 6))["401_1_bedrock"] is None


def test_error_overlap_and_oracle(lbp):
    y = np.array([0, 0, 0, 0])
    right, wrong = [1, 0, 0], [0, 1, 0]
    # A wrong on cells 0, 1; B on 0, 2: both on one of four, independent errors (phi 0)
    o = lbp.error_overlap(_p([wrong, wrong, right, right]), _p([wrong, right, wrong, right]), y)
    assert o == {"a_wrong": 0.5, "b_wrong": 0.5, "both_wrong": 0.25, "phi": 0.0}
    same = _p([wrong, right, right, right])
    assert lbp.error_overlap(same, same, y)["phi"] == pytest.approx(1.0)
    assert lbp.error_overlap(_p([right] * 4), same, y)["phi"] is None  # A never wrong: undefined
    # Oracle: A right on cell 0 where w_A > 0.22, B right on cell 1 where w_A < 0.8:
    # the first grid point with both right is (0.3, 0.7).
    y = np.array([0, 1])
    a, b = _p([[.85, .15, 0], [.6, .4, 0]]), _p([[.4, .6, 0], [.1, .9, 0]])
    best = lbp.oracle([a, b], y)
    assert best["weights"] == [0.3, 0.7] and best["average"] == 1.0
    assert lbp.weighted([a, b], y, [1, 0])["average"] == 0.5 and lbp.weighted([a, b], y, [0, 1])["average"] == 0.5


def test_missing_ensemble_cache_names_the_path(lbp, tmp_path, capsys):
    ens = tmp_path / "ensemble"
    with pytest.raises(FileNotFoundError, match=r"sol-range/fold0/labels.npy is missing.*scripts/eval_ensemble.py"):
        lbp.check_ensemble_cache(ens, ["sol-range", "sol"], {"sol-range": 5, "sol": 1})
    d = ens / "sol" / "fold0"
    d.mkdir(parents=True)
    np.save(d / "labels.npy", np.zeros(2, int))
    for m in lbp.REFERENCE[:-1]:
        np.savez(d / f"{m}.npz", proba=np.zeros((2, 3), np.float32))
    with pytest.raises(SystemExit) as e:  # main stops before it reads a cell
        lbp.main(["--protocols", "sol", "--ensemble-cache", str(ens), "--cache", str(tmp_path / "lbp"),
                  "--out", str(tmp_path / "out")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"sol/fold0/{lbp.REFERENCE[-1]}.npz is missing" in err and "run `python scripts/eval_ensemble.py` first" in err
    assert not (tmp_path / "out").exists()


def test_report_from_a_hand_made_cache(lbp, tmp_path):
    # One sol fold of 6 test cells; the LBP cache holds cells 1..5 of it (pos).
    rng = np.random.default_rng(3)
    y_fold = np.array([0, 0, 1, 1, 1, 2])
    ens, cache, out = tmp_path / "ensemble" / "sol" / "fold0", tmp_path / "lbp", tmp_path / "out"
    ens.mkdir(parents=True)
    np.save(ens / "labels.npy", y_fold)
    onehot = np.eye(3, dtype=np.float32)
    ref = {"cnn_seeds": [0, 1, 1, 1, 1, 2], "cnn_seeds_tta": [0, 0, 0, 1, 1, 2], "svm_hog": [0, 0, 1, 0, 1, 2],
           "knn_it_hog": [1, 0, 1, 1, 1, 2]}
    for m, p in ref.items():
        np.savez(ens / f"{m}.npz", proba=onehot[p], pred=np.array(p))
    d = cache / "sol" / "fold0"
    d.mkdir(parents=True)
    pos = np.arange(1, 6)
    np.savez(d / "test.npz", labels=y_fold[pos], groups=np.array(["401_1"] * 5), sols=np.full(5, 401), pos=pos,
             index=pos)
    members = lbp.member_names(lbp.FEATURES)
    for m in members:
        p = rng.dirichlet(np.ones(3), 5).astype(np.float32)
        np.savez(d / f"{m}.npz", proba=p, pred=p.argmax(1), C=1.0 if "_C" in m else np.nan)
    (cache / "run.json").write_text(json.dumps({"protocols": {"sol": "hand-made"}, "n_folds": {"sol": 1},
                                                "features": list(lbp.FEATURES), "quick": False}))
    assert lbp.main(["--report", "--protocols", "sol", "--ensemble-cache", str(tmp_path / "ensemble"),
                     "--cache", str(cache), "--out", str(out)]) == 0
    res = json.loads((out / "lbp_screen.json").read_text())
    # SVM(hog) on cells 1..5 (y 0 1 1 1 2, pred 0 1 0 1 2): sand 1, bedrock 2/3, gravel 1;
    # all three bedrock cells are scene 401_1's
    s = res["table"]["svm_hog"]["sol"]
    assert s["per_class"] == {"sand": 1.0, "bedrock": pytest.approx(2 / 3), "gravel": 1.0}
    assert s["401_1_bedrock"] == pytest.approx(2 / 3) and s["401_1_bedrock_n"] == 3
    assert len(res["table"]) == 109 and res["inner_C"]["sol/lbpsvm_u_multi_Cinner"] == [1.0]
    page = (out / "lbp_screen.md").read_text()
    assert "| SVM(hog) | **88.9** | 66.7 | 100.0 / 66.7 / 100.0 | 66.7 |" in page
    assert "upper bound, not a result" in page and "## Conclusion" in page
