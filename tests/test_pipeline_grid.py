"""The big grid: majority of sub-cells, confidence, unknown, ties."""

import numpy as np
import pytest

from asas_torch.pipeline.grid import big_cell_index, big_grid, block_bounds, reduce_big


def _reference(labels, conf, k, g, thr):
    """Plain loop over blocks, written from the documented rules."""
    n_rows, n_cols = labels.shape
    rb = [i * n_rows // g for i in range(g + 1)]
    cb = [j * n_cols // g for j in range(g + 1)]
    out_lab = np.full((g, g), -1)
    out_conf = np.zeros((g, g))
    for i in range(g):
        for j in range(g):
            block = labels[rb[i]:rb[i + 1], cb[j]:cb[j + 1]].ravel()
            bconf = conf[rb[i]:rb[i + 1], cb[j]:cb[j + 1]].ravel()
            if block.size == 0:
                continue
            best = None
            for c in range(k):
                key = ((block == c).sum(), bconf[block == c].sum(), -c)
                if key[0] > 0 and (best is None or key > best[0]):
                    best = (key, c)
            if best is None:
                continue
            share = best[0][0] / block.size
            out_conf[i, j] = share
            out_lab[i, j] = best[1] if share >= thr else -1
    return out_lab, out_conf


def test_block_bounds_are_near_equal():
    np.testing.assert_array_equal(block_bounds(10, 3), [0, 3, 6, 10])
    np.testing.assert_array_equal(block_bounds(6, 3), [0, 2, 4, 6])
    idx = big_cell_index((6, 10), 3)
    assert idx[0, 2] == 0 and idx[0, 3] == 1 and idx[5, 9] == 8
    assert np.bincount(idx.ravel()).tolist() == [6, 6, 8, 6, 6, 8, 6, 6, 8]


def test_hand_computed_majorities_and_confidences():
    # 6 x 6 grid, 3 x 3 big cells of 2 x 2 sub-cells. 0 sand, 1 bedrock, 2 gravel.
    labels = np.array([
        [0, 0, 2, 2, 1, 0],
        [0, 0, 2, 0, 2, 1],
        [0, 1, -1, -1, 2, 2],
        [2, 1, -1, 0, 2, 2],
        [1, 1, 0, 2, 0, 0],
        [1, 1, 2, 0, 1, 2],
    ])
    conf = np.full(labels.shape, 0.9)
    conf[0, 4] = conf[1, 5] = 0.2  # weak bedrock votes still win by count in block (0, 2)
    g = big_grid(labels, conf, n_classes=3, size=3, unknown_threshold=0.5)
    # block (0,0): 4 sand -> sand, 1.0
    assert g.labels[0, 0] == 0 and g.confidence[0, 0] == 1.0
    # block (0,1): gravel 3 of 4 -> 0.75
    assert g.labels[0, 1] == 2 and g.confidence[0, 1] == 0.75
    # block (0,2): bedrock 2 (0.2 + 0.2 = 0.4), sand 1, gravel 1 -> bedrock by count, 0.5
    assert g.labels[0, 2] == 1 and g.confidence[0, 2] == 0.5
    # block (1,0): sand 1, bedrock 2, gravel 1 -> bedrock 0.5
    assert g.labels[1, 0] == 1 and g.confidence[1, 0] == 0.5
    # block (1,1): three unknown sub-cells, one sand -> share 0.25 < 0.5 -> unknown
    assert g.labels[1, 1] == -1 and g.majority[1, 1] == 0 and g.confidence[1, 1] == 0.25
    # block (1,2): 4 gravel
    assert g.labels[1, 2] == 2
    # block (2,1): sand 2, gravel 2, equal confidences -> lower index (sand) wins
    assert g.labels[2, 1] == 0 and g.confidence[2, 1] == 0.5
    np.testing.assert_array_equal(g.counts[2, 1], [2, 0, 2])
    assert g.n_sub.sum() == 36


def test_tie_broken_by_summed_confidence_before_class_order():
    labels = np.array([[0, 2], [0, 2]])
    conf = np.array([[0.6, 0.9], [0.6, 0.9]])
    g = big_grid(labels, conf, 3, size=1, unknown_threshold=0.5)
    assert g.labels[0, 0] == 2  # gravel: same count, larger summed confidence
    g2 = big_grid(labels, np.ones((2, 2)), 3, size=1, unknown_threshold=0.5)
    assert g2.labels[0, 0] == 0  # all equal: the first class in order


@pytest.mark.parametrize("shape,g", [((6, 10), 3), ((7, 5), 3), ((2, 2), 3), ((9, 9), 4)])
def test_matches_reference_loop(shape, g):
    rng = np.random.default_rng(sum(shape) + g)
    labels = rng.integers(-1, 3, shape)
    conf = rng.uniform(0, 1, shape)
    got = big_grid(labels, conf, 3, size=g, unknown_threshold=0.4)
    ref_lab, ref_conf = _reference(labels, conf, 3, g, 0.4)
    np.testing.assert_array_equal(got.labels, ref_lab)
    np.testing.assert_allclose(got.confidence, ref_conf)


def test_grid_smaller_than_big_grid_leaves_empty_unknown_blocks():
    g = big_grid(np.array([[1, 1]]), np.ones((1, 2)), 3, size=3)
    assert g.n_sub.sum() == 2
    assert (g.labels == -1).sum() == 9 - int((g.n_sub > 0).sum())
    assert (g.confidence[g.n_sub == 0] == 0).all()


def test_reduce_big_mean_and_max():
    slopes = np.arange(36, dtype=float).reshape(6, 6)
    slopes[0, 0] = np.nan
    idx = big_cell_index((6, 6), 3)
    mean = reduce_big(slopes, idx, 3, "mean")
    mx = reduce_big(slopes, idx, 3, "max")
    assert mean[0, 0] == pytest.approx((1 + 6 + 7) / 3)
    assert mx[2, 2] == 35
    assert mean[1, 2] == pytest.approx(np.mean([16, 17, 22, 23]))


def test_bad_labels_are_refused():
    with pytest.raises(ValueError, match="labels must be -1"):
        big_grid(np.array([[3]]), np.ones((1, 1)), 3)
    with pytest.raises(ValueError, match="same 2-D grid"):
        big_grid(np.zeros((2, 2), int), np.ones((2, 3)), 3)
