"""scripts/eval_prior_shift.py: the EM of Saerens et al. (2002) recovers a
known label shift, its steps and the posterior adjustment equal hand
computations, and batches adapt independently."""

import numpy as np
import pytest


@pytest.fixture(scope="module")
def ps(load_script):
    return load_script("eval_prior_shift")


def _shifted_sample(prior, n, seed):
    """Three 1-D Gaussian classes (means -2, 0, 2, sd 1) drawn with ``prior``;
    the exact posteriors of a classifier trained with uniform priors."""
    rng = np.random.default_rng(seed)
    y = rng.choice(3, n, p=prior)
    x = rng.normal(np.array([-2.0, 0.0, 2.0])[y], 1.0)
    like = np.exp(-0.5 * (x[:, None] - np.array([-2.0, 0.0, 2.0])) ** 2)
    return y, like / like.sum(1, keepdims=True)


def test_em_recovers_a_known_label_shift(ps):
    prior = np.array([0.7, 0.2, 0.1])
    y, p = _shifted_sample(prior, 20_000, 0)
    pi = ps.em_priors(p, 500)
    np.testing.assert_allclose(pi, prior, atol=0.02)
    assert abs(pi.sum() - 1) < 1e-9
    # Labelling by the adjusted posteriors is more accurate under the shift.
    before = (p.argmax(1) == y).mean()
    after = (ps.adjust(p, pi).argmax(1) == y).mean()
    assert after > before + 0.02
    # Without a shift the priors stay (nearly) uniform.
    _, p0 = _shifted_sample(np.full(3, 1 / 3), 20_000, 1)
    np.testing.assert_allclose(ps.em_priors(p0, 500), 1 / 3, atol=0.02)


def test_adjust_and_one_step_equal_hand_computations(ps):
    p = np.array([[0.5, 0.3, 0.2]])
    # 0.5 * 0.2 = 0.10, 0.3 * 0.3 = 0.09, 0.2 * 0.5 = 0.10; over 0.29
    np.testing.assert_allclose(ps.adjust(p, np.array([0.2, 0.3, 0.5])), [[0.10 / 0.29, 0.09 / 0.29, 0.10 / 0.29]])
    q = np.array([[0.9, 0.1, 0.0], [0.2, 0.8, 0.0], [0.1, 0.1, 0.8]])
    # From uniform, the first step's priors are the plain mean of the posteriors.
    np.testing.assert_allclose(ps.em_priors(q, 1), [0.4, 1 / 3, 0.8 / 3])
    # The second: adjust by those, then the mean.
    second = ps.adjust(q, np.array([0.4, 1 / 3, 0.8 / 3])).mean(0)
    np.testing.assert_allclose(ps.em_priors(q, 2), second)
    # Variants: no steps or no share kept give uniform priors; half keeps half.
    np.testing.assert_allclose(ps.adapted_priors(q, 0, 1.0), 1 / 3)
    np.testing.assert_allclose(ps.adapted_priors(q, 1, 0.0), 1 / 3)
    np.testing.assert_allclose(ps.adapted_priors(q, 1, 0.5), 0.5 * np.array([0.4, 1 / 3, 0.8 / 3]) + 0.5 / 3)


def test_batches_adapt_independently_and_from_a_source(ps):
    _, a = _shifted_sample(np.array([0.8, 0.1, 0.1]), 3_000, 2)
    _, b = _shifted_sample(np.array([0.1, 0.1, 0.8]), 2_000, 3)
    both = np.concatenate([a, b])
    batch = np.array([401] * len(a) + [412] * len(b))
    out = ps.per_batch(both, batch, 200, 1.0)
    np.testing.assert_allclose(out[: len(a)], ps.adjust(a, ps.em_priors(a, 200)))
    np.testing.assert_allclose(out[len(a):], ps.adjust(b, ps.em_priors(b, 200)))
    assert out[: len(a)].argmax(1).tolist().count(0) > a.argmax(1).tolist().count(0)
    # Priors from other rows of the same batch (a scene's grid cells): the
    # batch's own rows are adjusted by the source's priors.
    src = ps.per_batch(a[:10], np.full(10, 401), 200, 1.0, source=a, source_batches=np.full(len(a), 401))
    np.testing.assert_allclose(src, ps.adjust(a[:10], ps.em_priors(a, 200)))
    # A batch with no source rows is left as it is.
    np.testing.assert_allclose(ps.per_batch(a[:10], np.full(10, 7), 200, 1.0, source=a,
                                            source_batches=np.full(len(a), 401)), a[:10])
