"""Class-balanced k-NN votes (``classifier.knn_class_weight``): hand-computed
votes and ties, scikit-learn's balanced weights, equality with plain votes
on a balanced library, the FIFO library's counts and the config path."""

import numpy as np
import pytest
import torch

from asas_torch.classify.classifier import TerrainClassifier
from asas_torch.classify.eval_methods import library_loo_predictions
from asas_torch.classify.knn import KNNClassifier, class_vote_weights, loo_neighbors, vote
from asas_torch.classify.library import TerrainLibrary
from asas_torch.classify.selection import select_k
from asas_torch.config import ClassifierConfig


def _imbalanced_library():
    # Class 0: nine cells at 0..0.8, class 1: three cells at 1.0..1.2 (1-D).
    x = torch.tensor([[0.1 * i] for i in range(9)] + [[1.0], [1.1], [1.2]])
    y = torch.tensor([0] * 9 + [1] * 3)
    return x, y


class TestWeights:
    def test_equal_scikit_learn_balanced(self):
        from sklearn.utils.class_weight import compute_class_weight

        y = torch.tensor([0] * 7 + [1] * 2 + [2] * 11)
        ours = class_vote_weights(y, 3, "balanced").numpy()
        ref = compute_class_weight("balanced", classes=np.arange(3), y=y.numpy())
        np.testing.assert_allclose(ours, ref, rtol=1e-12)

    def test_absent_class_gets_zero_and_none_means_plain(self):
        w = class_vote_weights(torch.tensor([0, 0, 2]), 3, "balanced")
        assert w.tolist() == pytest.approx([0.75, 0.0, 1.5])  # 3 / (2 * 2), 3 / (2 * 1)
        assert class_vote_weights(torch.tensor([0, 1]), 2, None) is None
        assert class_vote_weights(torch.tensor([0, 1]), 2, "none") is None

    def test_bad_name_is_refused(self):
        with pytest.raises(ValueError, match="class_weight"):
            class_vote_weights(torch.tensor([0, 1]), 2, "inverse")
        with pytest.raises(ValueError, match="class_weight"):
            KNNClassifier(3, class_weight="inverse").fit(torch.zeros(2, 1), torch.tensor([0, 1]))
        x, y = _imbalanced_library()
        lib = TerrainLibrary(x, y, torch.full((12,), 0.5), ["a", "b"])
        with pytest.raises(ValueError, match="class_weight"):
            TerrainClassifier(lib, k=3, knn_class_weight="inverse")


class TestWeightedVote:
    def test_hand_computed(self):
        # Votes 0, 0, 1 with weights 0.6, 3.0: class 0 scores 1.2, class 1 3.0.
        pred, share = vote(torch.tensor([[0, 0, 1]]), 2, torch.tensor([0.6, 3.0]))
        assert pred.tolist() == [1]
        assert share[0].tolist() == pytest.approx([1.2 / 4.2, 3.0 / 4.2])
        # Without weights the majority wins.
        assert vote(torch.tensor([[0, 0, 1]]), 2)[0].tolist() == [0]

    def test_weighted_tie_goes_to_the_nearer_class(self):
        # 2 x 1.5 = 3 x 1.0: a tie; class 1's first vote is nearer in row 0, class 0's in row 1.
        labels = torch.tensor([[1, 0, 0, 1, 0], [0, 1, 1, 0, 0]])
        w = torch.tensor([1.0, 1.5])
        assert vote(labels, 2, w)[0].tolist() == [1, 0]

    def test_unit_weights_equal_the_plain_vote(self):
        g = torch.Generator().manual_seed(0)
        labels = torch.randint(0, 3, (500, 7), generator=g)
        plain = vote(labels, 3)
        weighted = vote(labels, 3, torch.ones(3, dtype=torch.float64))
        assert torch.equal(plain[0], weighted[0])
        torch.testing.assert_close(plain[1], weighted[1])


class TestClassifier:
    def test_balanced_moves_a_minority_query(self):
        x, y = _imbalanced_library()
        q = torch.tensor([[0.85]])  # 5 nearest: 0.8, 0.7 (class 0); 1.0, 1.1 (class 1); 0.6 (class 0)
        assert KNNClassifier(5).fit(x, y).predict(q).tolist() == [0]  # 3 against 2
        bal = KNNClassifier(5, class_weight="balanced").fit(x, y)
        # Weights 12 / (2 * 9) and 12 / (2 * 3): 3 * 0.667 = 2 against 2 * 2 = 4.
        assert bal.predict(q).tolist() == [1]
        _, conf = bal.predict_with_confidence(q)
        assert float(conf[0]) == pytest.approx(4 / 6)
        assert bal.predict_proba(q)[0].tolist() == pytest.approx([2 / 6, 4 / 6])

    def test_distance_weighted_proba_hand_computed(self):
        x, y = _imbalanced_library()
        q = torch.tensor([[0.85]])
        clf = KNNClassifier(5, proba_weights="distance", class_weight="balanced").fit(x.double(), y)
        d = np.abs(np.array([0.8, 0.7, 1.0, 1.1, 0.6]) - 0.85)
        wd = 1.0 / (d + 1e-3 * d.max())
        cw = np.array([12 / 18, 12 / 6])[[0, 0, 1, 1, 0]]
        p1 = (wd * cw)[2:4].sum() / (wd * cw).sum()
        assert clf.predict_proba(q.double())[0].tolist() == pytest.approx([1 - p1, p1], rel=1e-5)

    def test_balanced_library_is_unchanged(self):
        g = torch.Generator().manual_seed(1)
        x = torch.randn(300, 6, generator=g)
        y = torch.arange(300) % 3  # 100 per class: every weight is 1
        q = torch.randn(400, 6, generator=g)
        a = KNNClassifier(9).fit(x, y, 3)
        b = KNNClassifier(9, class_weight="balanced").fit(x, y, 3)
        assert torch.equal(a.predict(q), b.predict(q))
        torch.testing.assert_close(a.predict_proba(q), b.predict_proba(q))

    def test_balanced_raises_the_per_class_average_on_an_imbalanced_task(self):
        from asas_torch.classify.metrics import confusion_matrix, per_class_accuracy

        rng = np.random.default_rng(0)
        # Two overlapping 1-D Gaussians, the library 9:1, test cells 1:1.
        def draw(n0, n1):
            x = np.concatenate([rng.normal(0.0, 1.0, n0), rng.normal(1.5, 1.0, n1)])
            return torch.tensor(x, dtype=torch.float32)[:, None], torch.tensor([0] * n0 + [1] * n1)
        x, y = draw(900, 100)
        q, yq = draw(2000, 2000)
        avg = {}
        for cw in (None, "balanced"):
            pred = KNNClassifier(25, class_weight=cw).fit(x, y, 2).predict(q)
            avg[cw] = np.mean(per_class_accuracy(confusion_matrix(yq, pred, 2)))
        # Bayes with equal priors cuts at 0.75 (per-class average ~0.77);
        # the 9:1 prior pushes the plain vote's cut to ~2.2 (~0.63).
        assert avg["balanced"] > avg[None] + 0.08
        assert avg["balanced"] > 0.72


class TestLibraryAndConfig:
    def _library(self):
        x, y = _imbalanced_library()
        groups = torch.arange(12) % 4
        return TerrainLibrary(x, y, torch.linspace(0.2, 0.8, 12), ["gravel", "bedrock"], groups=groups)

    def test_from_config_uses_the_balanced_default(self):
        assert ClassifierConfig().knn_class_weight == "balanced"
        lib = self._library()
        clf = TerrainClassifier.from_config(lib, ClassifierConfig(k=5, intensity_thresholding="none"))
        ref = KNNClassifier(5, class_weight="balanced").fit(lib.descriptors, lib.labels, 2)
        q = torch.linspace(0, 1.3, 40)[:, None]
        assert torch.equal(clf.predict(q)[0], ref.predict(q))
        plain = TerrainClassifier(lib, k=5, intensity_thresholding="none")  # the constructor: thesis votes
        assert torch.equal(plain.predict(q)[0], KNNClassifier(5).fit(lib.descriptors, lib.labels, 2).predict(q))

    def test_weights_follow_the_fifo_library(self):
        lib = self._library()
        clf = TerrainClassifier(lib, k=5, intensity_thresholding="none", knn_class_weight="balanced")
        clf.refresh()
        assert clf.model_.class_weights_.tolist() == pytest.approx([12 / 18, 12 / 6])
        lib.add(torch.tensor([[1.3], [1.4], [1.5]]), torch.tensor([1, 1, 1]), torch.full((3,), 0.5))
        clf.refresh()  # 9 against 6 now
        assert clf.model_.class_weights_.tolist() == pytest.approx([15 / 18, 15 / 12])

    def test_loo_predictions_use_the_weights(self):
        lib = self._library()
        groups = [f"s{i % 4}" for i in range(12)]
        plain = library_loo_predictions(lib.descriptors, lib.labels, groups, 5, 2)
        bal = library_loo_predictions(lib.descriptors, lib.labels, groups, 5, 2, "balanced")
        from asas_torch.classify.eval_methods import group_ids

        idx = loo_neighbors(lib.descriptors, 5, group_ids(groups))
        w = class_vote_weights(lib.labels, 2, "balanced")
        assert torch.equal(bal, vote(lib.labels[idx], 2, w)[0])
        assert torch.equal(plain, vote(lib.labels[idx], 2)[0])
        assert not torch.equal(plain, bal)  # the weights change some of these 12 votes

    def test_select_k_scores_the_weighted_vote(self):
        from asas_torch.classify.metrics import confusion_matrix, per_class_accuracy
        from asas_torch.classify.selection import grouped_folds

        rng = np.random.default_rng(3)
        x = torch.tensor(np.concatenate([rng.normal(0, 1, 400), rng.normal(1.2, 1, 60)]), dtype=torch.float32)[:, None]
        y = torch.tensor([0] * 400 + [1] * 60)
        groups = [f"g{i % 10}" for i in range(460)]
        folds = grouped_folds(groups, y, 5)
        for cw in (None, "balanced"):
            _, scores = select_k(x, y, groups, ks=(15,), folds=folds, class_weight=cw)
            cm = sum(confusion_matrix(y[te], KNNClassifier(15, class_weight=cw).fit(x[tr], y[tr], 2).predict(x[te]), 2)
                     for tr, te in folds)
            assert scores[15] == pytest.approx(np.mean(per_class_accuracy(cm)))
