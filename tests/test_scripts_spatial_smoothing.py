"""The smoothing rules of scripts/eval_spatial_smoothing.py on hand-computed cases."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

@pytest.fixture(scope="module")
def ss(load_script):
    return load_script("eval_spatial_smoothing")


P = np.array([[0.9, 0.1, 0.0], [0.2, 0.5, 0.3], [0.0, 0.0, 1.0]])
NB = [[1], [0, 2], []]


def test_plain_is_the_weighted_mean_with_the_neighbours(ss):
    out = ss.smooth(P, NB, P, "plain", 1.0)
    np.testing.assert_allclose(out[0], [0.55, 0.3, 0.15])  # (0.9 + 0.2, 0.1 + 0.5, 0 + 0.3) / 2
    np.testing.assert_allclose(out[1], [(0.2 + 0.9) / 3, (0.5 + 0.1) / 3, (0.3 + 1.0) / 3])
    np.testing.assert_array_equal(out[2], P[2])  # no neighbour: unchanged
    half = ss.smooth(P, NB, P, "plain", 0.5)
    np.testing.assert_allclose(half[0], (P[0] + 0.5 * P[1]) / 1.5)


def test_low_confidence_smooths_only_uncertain_cells(ss):
    out = ss.smooth(P, NB, P, "low-confidence", 1.0)
    np.testing.assert_array_equal(out[0], P[0])  # top 0.9 >= 0.6
    np.testing.assert_allclose(out[1], (P[1] + P[0] + P[2]) / 3)


def test_confidence_weighted_ignores_uniform_neighbours(ss):
    q = P.copy()
    q[1] = 1 / 3  # a neighbour with no opinion weighs nothing
    out = ss.smooth(P, NB, q, "confidence-weighted", 1.0)
    np.testing.assert_allclose(out[0], P[0])
    w0, w2 = 1.5 * (0.9 - 1 / 3), 1.5 * (1.0 - 1 / 3)
    np.testing.assert_allclose(out[1], (P[1] + w0 * q[0] + w2 * q[2]) / (1 + w0 + w2))


def test_positions_and_neighbour_agreement(ss):
    folder = SimpleNamespace(root=Path("cells"), meta={"scene": ["122_1", "122_1", "122_1", "137_1"],
                                                       "x": ["50", "100", "150", "100"],
                                                       "y": ["200", "250", "200", "200"]})
    pos = ss.cell_positions(folder)
    assert pos[0] == ("122_1", 50, 200) and pos[3] == ("137_1", 100, 200)
    # 0-1 diagonal neighbours (same label), 1-2 diagonal (different), 0-2 two apart, 3 another scene
    agree = ss.neighbour_agreement(pos, [0, 0, 2, 1])
    assert agree == {"pairs": 4, "same_label": 0.5}
    assert ss.grid_neighbours({q: i for i, q in enumerate(pos)}, pos) == [[1], [0, 2], [1], []]
    with pytest.raises(ValueError, match="cells: the manifest has no x, y column"):
        ss.cell_positions(SimpleNamespace(root=Path("cells"), meta={"scene": ["122_1"]}))
