"""scripts/eval_ensemble.py's breakdown by test sol and its derived members
(the seed and recipe means), on hand-made cached folds."""


import numpy as np
import pytest

@pytest.fixture(scope="module")
def ens(load_script):
    return load_script("eval_ensemble")


def _onehot(pred, n=3):
    return np.eye(n, dtype=np.float32)[np.asarray(pred)]


def test_by_sol_counts_each_sols_cells_and_the_score_without_it(ens, tmp_path):
    # Two folds; sol 7 holds the errors. Labels 0 = sand, 1 = bedrock, 2 = gravel.
    folds = [(np.array([0, 1, 1, 2]), np.array([5, 7, 7, 7]),
              {"cnn_seeds": [0, 0, 2, 2], "svm_hog": [0, 2, 2, 2], "cnn_seeds_tta": [0, 0, 0, 2],
               "knn_it_hog": [0, 0, 2, 2]}),
             (np.array([1, 2]), np.array([5, 5]),
              {"cnn_seeds": [1, 2], "svm_hog": [1, 2], "cnn_seeds_tta": [1, 2], "knn_it_hog": [1, 2]})]
    dirs = []
    for i, (y, _, preds) in enumerate(folds):
        d = tmp_path / f"fold{i}"
        d.mkdir()
        np.save(d / "labels.npy", y)
        for m, p in preds.items():
            ens._save(d / f"{m}.npz", p, _onehot(p))
        dirs.append(d)
    rows = {r["sol"]: r for r in ens.by_sol(dirs, [s for _, s, _ in folds])}
    assert sorted(rows) == [5, 7]
    # sol 5: sand, bedrock, gravel once each, all right (the mean of one-hot
    # CNN and SVM votes; their tie on cell 0 of fold 0 is sand either way)
    assert rows[5]["counts"] == [1, 1, 1] and rows[5]["per_class"] == [1.0, 1.0, 1.0]
    assert rows[5]["n_all_wrong"] == 0
    # sol 7: bedrock twice (the mean of [0, 2] and [2, 2]: ties go to the
    # lower class, argmax: 0 then 2, both wrong), gravel once (right)
    assert rows[7]["counts"] == [0, 2, 1] and rows[7]["per_class"] == [None, 0.0, 1.0]
    # all three of cnn_seeds_tta, svm_hog, knn_it_hog wrong: both bedrock cells
    assert rows[7]["n_all_wrong"] == 2 and rows[7]["all_wrong"] == pytest.approx(2 / 3)
    # without sol 7 every cell is right; without sol 5 sand is absent, bedrock 0, gravel 1
    assert rows[7]["without_average"] == pytest.approx(1.0)
    assert rows[5]["without_average"] == pytest.approx(0.5) and rows[5]["without_minimum"] == 0.0
    # a fold missing a member: no breakdown
    (dirs[1] / "knn_it_hog.npz").unlink()
    assert ens.by_sol(dirs, [s for _, s, _ in folds]) is None


def test_seed_and_recipe_means_are_members_of_their_own(ens, tmp_path, monkeypatch):
    # Every training cached: run_fold only averages.
    monkeypatch.setattr(ens, "DESCRIPTOR_METHODS", {})
    monkeypatch.setattr(ens, "SKLEARN_MEMBERS", {})
    monkeypatch.setattr(ens, "CNN_MEMBERS", {"cnn": "cell"})
    monkeypatch.setattr(ens, "RECIPE_MEMBERS", {"cnn_a": "cell+ema", "cnn_b": "cell+all"})
    rng = np.random.default_rng(0)
    probas = {}
    for name in ["cnn", "cnn_seed1", "cnn_seed2", "cnn_a", "cnn_b"]:
        for tta in ("", "_tta"):
            f = name.replace("_seed", f"{tta}_seed") if "_seed" in name else name + tta
            probas[f] = rng.dirichlet(np.ones(3), 4).astype(np.float32)
            ens._save(tmp_path / f"{f}.npz", probas[f].argmax(1), probas[f])

    class Test:
        labels = np.zeros(4, dtype=int)

    assert ens.run_fold(None, Test, tmp_path, None) is False
    for tta in ("", "_tta"):
        seeds = np.load(tmp_path / f"cnn_seeds{tta}.npz")["proba"]
        np.testing.assert_allclose(seeds, np.mean([probas[f"cnn{tta}"], probas[f"cnn{tta}_seed1"],
                                                   probas[f"cnn{tta}_seed2"]], axis=0), rtol=1e-6)
        recipes = np.load(tmp_path / f"cnn_recipes{tta}.npz")["proba"]
        np.testing.assert_allclose(recipes, np.mean([probas[f"cnn{tta}"], probas[f"cnn_a{tta}"],
                                                     probas[f"cnn_b{tta}"]], axis=0), rtol=1e-6)
