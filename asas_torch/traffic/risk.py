"""Trafficability statistics, risk levels, the fixed-intercept cubic fit and
cross-terrain extrapolation (thesis 4.3.5, 4.3.6.1, 4.4; SPEC.md section 2).

Everything works on whole ``[terrain, bin]`` tables at once, in numpy on
views of the model's torch buffers (numpy's per-call cost is far lower for
these small tables, which matters when the model is refreshed after every
sample). The functions are pure: they read queue arrays and return new
tables, so the model can recompute only the terrains an update touched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from asas_torch.config import TrafficConfig
from asas_torch.traffic.queues import N_BINS

__all__ = [
    "RiskRules",
    "LEVELS",
    "SOURCES",
    "queue_statistics",
    "intercept",
    "fit_fixed_intercept",
    "stored_expected_slip",
    "risk_levels",
    "extrapolate",
]

#: Risk level codes.
LEVELS = ("low", "medium", "high")
#: Prediction source codes.
SOURCES = ("data", "interpolated", "extrapolated", "penalty", "no data")
DATA, INTERPOLATED, EXTRAPOLATED, PENALTY, NO_DATA = range(5)


@dataclass(frozen=True)
class RiskRules:
    """The thresholds of the risk level (thesis 4.3.5, SPEC.md section 2).

    High if ``risk_factor >= rf_high`` or ``expected_slip > es_high``; else
    medium if ``risk_factor >= rf_medium`` or ``expected_slip >= es_medium``;
    else low. A sample counts as high slip when ``slip > slip_threshold``.
    """

    # One source of truth for the numbers: the config's defaults.
    slip_threshold: float = TrafficConfig.slip_threshold
    rf_medium: float = TrafficConfig.rf_medium
    rf_high: float = TrafficConfig.rf_high
    es_medium: float = TrafficConfig.es_medium
    es_high: float = TrafficConfig.es_high
    reliable_fraction: float = TrafficConfig.reliable_fraction


def queue_statistics(values: np.ndarray, mask: np.ndarray, slip_threshold: float) -> dict[str, np.ndarray]:
    """Per-queue statistics over the active window.

    Args:
        values: ``[T, B, 3, C]`` samples (slip, sinkage, roughness).
        mask: ``[T, B, C]`` true for the samples in the active window.
        slip_threshold: a sample above it counts as high slip.

    Returns:
        dict of ``[T, B]`` arrays: ``n`` (int64), ``mean_slip``, ``max_slip``,
        ``mean_sinkage``, ``max_sinkage``, ``n_high`` (int64), ``risk_factor``.
        Empty queues get NaN means and maxima and a zero risk factor.
    """
    n = mask.sum(-1)
    safe = np.maximum(n, 1).astype(np.float64)
    slip, sink = values[:, :, 0], values[:, :, 1]
    empty = n == 0
    n_high = (mask & (slip > slip_threshold)).sum(-1)
    with np.errstate(invalid="ignore"):
        return {
            "n": n,
            "mean_slip": np.where(empty, np.nan, np.where(mask, slip, 0.0).sum(-1) / safe),
            "max_slip": np.where(empty, np.nan, np.where(mask, slip, -np.inf).max(-1)),
            "mean_sinkage": np.where(empty, np.nan, np.where(mask, sink, 0.0).sum(-1) / safe),
            "max_sinkage": np.where(empty, np.nan, np.where(mask, sink, -np.inf).max(-1)),
            "n_high": n_high,
            "risk_factor": n_high / safe,
        }


def intercept(slip: np.ndarray, ages: np.ndarray, n: np.ndarray, queue_size: int) -> np.ndarray:
    """``slip0``: the mean of the first N slip samples from the lowest-slope
    queues (thesis 4.3.6.1 and 4.4.2), per terrain.

    Bins are taken from slope 0 upwards; a queue that is only partly needed
    gives its newest samples. NaN for a terrain with no samples.

    Args:
        slip: ``[T, B, C]`` slip values; ``ages``: ``[T, B, C]`` slot ages
        (0 = newest); ``n``: ``[T, B]`` active counts.

    Returns:
        ``[T]`` float64.
    """
    before = np.cumsum(n, 1) - n
    take = np.minimum(np.maximum(queue_size - before, 0), n)
    use = ages < take[..., None]
    total = use.sum((1, 2))
    s = np.where(use, slip, 0.0).sum((1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, s / np.maximum(total, 1), np.nan)


def fit_fixed_intercept(bins: np.ndarray, mean_slip: np.ndarray, weight: np.ndarray, c0: float) -> np.ndarray:
    """Least-squares polynomial through the fixed intercept ``c0``.

    Minimises ``sum_b weight_b (mean_slip_b - c0 - a1 b - a2 b^2 - a3 b^3)^2``,
    which is exactly the least-squares fit to every sample of the reliable
    queues (a queue's samples share its slope, so its mean with weight n
    stands for them). The degree is ``min(3, distinct slopes)`` so that one or
    two reliable bins still give a determined line or parabola.

    Args:
        bins: ``(K,)`` slopes of the reliable bins; ``mean_slip``: ``(K,)``;
        weight: ``(K,)`` sample counts; ``c0``: the intercept.

    Returns:
        ``(4,)`` coefficients ``[c0, a1, a2, a3]`` (unused degrees are 0),
        for the slope in degrees.

    Example:
        >>> c = fit_fixed_intercept(np.array([10.0]), np.array([0.3]), np.array([5]), 0.1)
        >>> [round(float(v), 3) for v in c]
        [0.1, 0.02, 0.0, 0.0]
    """
    coef = np.zeros(4)
    coef[0] = c0
    k = len(bins)
    if k == 0:
        return coef
    deg = min(3, k)
    x = np.asarray(bins, dtype=np.float64) / N_BINS  # scaled for conditioning
    design = np.stack([x**p for p in range(1, deg + 1)], 1)
    w = np.sqrt(np.asarray(weight, dtype=np.float64))[:, None]
    sol = np.linalg.lstsq(design * w, (np.asarray(mean_slip) - c0)[:, None] * w, rcond=None)[0][:, 0]
    coef[1 : deg + 1] = sol / np.array([float(N_BINS) ** p for p in range(1, deg + 1)])
    return coef


def polyval(coef: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``c0 + a1 x + a2 x^2 + a3 x^3``."""
    return coef[0] + x * (coef[1] + x * (coef[2] + x * coef[3]))


def stored_expected_slip(
    stats: dict[str, np.ndarray], slip0: np.ndarray, queue_size: int, rules: RiskRules
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stored model's expected slip per terrain and bin.

    Reliable bins (n >= N/4) keep their mean; an unreliable bin below the
    highest reliable one gets the fixed-intercept fit; the result is made
    non-decreasing in slope. Bins above the highest reliable bin are left NaN:
    they are extrapolated at prediction time only, never stored.

    Returns:
        ``(expected_slip [T, B], source [T, B] int8, coefficients [T, 4])``.
    """
    n, mean = stats["n"], stats["mean_slip"]
    t_count = n.shape[0]
    reliable = (n > 0) & (n >= rules.reliable_fraction * queue_size)
    bins = np.arange(N_BINS)
    es = np.full(mean.shape, np.nan)
    src = np.full(n.shape, NO_DATA, dtype=np.int8)
    coefs = np.zeros((t_count, 4))
    for t in range(t_count):
        rel = reliable[t]
        if not rel.any():
            continue
        top = int(bins[rel].max())
        gap = (bins <= top) & ~rel
        coefs[t] = fit_fixed_intercept(bins[rel], mean[t][rel], n[t][rel], float(slip0[t]))
        es[t][rel] = mean[t][rel]
        src[t][rel] = DATA
        if gap.any():
            es[t][gap] = np.clip(polyval(coefs[t], bins[gap].astype(np.float64)), -1.0, 1.0)
            src[t][gap] = INTERPOLATED
        # Monotone in slope over the defined prefix 0..top.
        es[t, : top + 1] = np.maximum.accumulate(es[t, : top + 1])
    return es, src, coefs


def risk_levels(expected_slip: np.ndarray, risk_factor: np.ndarray, rules: RiskRules) -> np.ndarray:
    """Risk level codes (0 low, 1 medium, 2 high), made non-decreasing in
    slope (last axis). A NaN expected slip (no data) is high."""
    with np.errstate(invalid="ignore"):
        high = (risk_factor >= rules.rf_high) | (expected_slip > rules.es_high) | np.isnan(expected_slip)
        med = (risk_factor >= rules.rf_medium) | (expected_slip >= rules.es_medium)
    level = np.where(high, 2, np.where(med, 1, 0)).astype(np.int8)
    return np.maximum.accumulate(level, axis=-1)


def extrapolate(stored_es: np.ndarray, stored_src: np.ndarray, slip0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cross-terrain extrapolation for the bins with no reliable bin at or
    above them (thesis 4.4.2), for prediction only:

    ``ES_i(phi) = max_j ES_j(phi) * max(slip0_i / slip0_j, 1)``, over the
    other terrains ``j`` whose stored model covers ``phi`` (data or
    interpolation). The ratio is taken as 1 where it is undefined (a terrain
    without samples, or a non-positive ``slip0_j``); results are clamped to
    100 % and then kept non-decreasing after the terrain's own prefix.

    Args:
        stored_es: ``[T, B]`` stored expected slip (NaN where undefined).
        stored_src: ``[T, B]`` stored sources.
        slip0: ``[T]`` intercepts.

    Returns:
        ``(expected_slip [T, B], source [T, B])`` for prediction: stored
        values where defined, extrapolated ones where possible, NaN with
        source "no data" where no terrain can predict. The inputs are not
        modified.

    Example:
        >>> es = np.array([[0.1, 0.2], [0.05, np.nan]])
        >>> src = np.array([[DATA, DATA], [DATA, NO_DATA]], dtype=np.int8)
        >>> out, s = extrapolate(es, src, np.array([0.1, 0.2]))
        >>> round(float(out[1, 1]), 3), SOURCES[s[1, 1]]
        (0.4, 'extrapolated')
    """
    t_count = stored_es.shape[0]
    defined = stored_src != NO_DATA
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # non-finite ratios are dropped below
        ratio = slip0[:, None] / slip0[None, :]  # [i, j]
    bad = ~np.isfinite(ratio) | (slip0[None, :] <= 0) | np.isnan(slip0[:, None])
    ratio = np.maximum(np.where(bad, 1.0, ratio), 1.0)
    cand = stored_es[None, :, :] * ratio[:, :, None]  # [i, j, B]
    ok = defined[None, :, :] & ~np.eye(t_count, dtype=bool)[:, :, None]
    cand = np.where(ok, cand, -np.inf)
    best = cand.max(1) if t_count > 1 else np.full(stored_es.shape, -np.inf)
    fill = ~defined & np.isfinite(best)
    es = np.where(fill, np.minimum(best, 1.0), stored_es)
    src = np.where(fill, np.int8(EXTRAPOLATED), stored_src).astype(np.int8)
    # Non-decreasing over the whole row, ignoring NaN (no data) entries.
    nan = np.isnan(es)
    mono = np.maximum.accumulate(np.where(nan, -np.inf, es), axis=1)
    return np.where(nan, es, mono), src
