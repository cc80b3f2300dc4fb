"""The CNN baseline: learns a separable texture problem, follows the
estimator API, counts its FLOPs, rejects bad input."""

import pytest
import torch

pytest.importorskip("lightning")

from asas_torch.classify.cnn import CNNClassifier, TerrainCNN  # noqa: E402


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


def test_flops_match_hand_count():
    clf = CNNClassifier(epochs=1, width=4).fit(*_stripes_vs_noise(8, seed=0))
    # 2 * MACs of the three 3x3 convs (50x50, 25x25, 12x12) and the head.
    convs = 2 * 9 * (1 * 4 * 50 * 50 + 4 * 8 * 25 * 25 + 8 * 16 * 12 * 12)
    head = 2 * 16 * 2
    assert clf.flops_per_cell(50) == convs + head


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
