"""How sure the trafficability model is of one bin: intervals from the
samples in the bin (issue 12, "risk under uncertainty").

- The **risk factor** is a share of ``n`` samples (``k`` above the slip
  threshold): its interval is the **Wilson score interval** (E. B. Wilson,
  "Probable inference, the law of succession, and statistical inference",
  JASA 22, 1927). Unlike the normal approximation it stays inside [0, 1]
  and is not empty at ``k = 0`` or ``k = n``: 0 of 3 samples gives
  [0, 0.56] at 95 %, 0 of 20 gives [0, 0.16].
- The **expected slip** is a mean of ``n`` samples: its interval is
  Student's t, ``mean +- t(n-1) s / sqrt(n)`` (undefined below 2 samples).

A bin is **thin** when it holds fewer samples than the model's reliable
count (``reliable_fraction * N``, SPEC.md section 2); that is where the
interval matters, and where ``asas traffic predict`` prints it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["BinInterval", "wilson_interval", "mean_interval", "bin_interval"]


def _z(confidence: float) -> float:
    from scipy.stats import norm

    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a level in (0, 1), got {confidence}")
    return float(norm.ppf(0.5 + confidence / 2.0))


def wilson_interval(k, n, confidence: float = 0.95):
    """Wilson score interval of the share ``k / n`` (arrays broadcast);
    ``n = 0`` gives [0, 1].

    Example:
        >>> lo, hi = wilson_interval(3, 10)
        >>> round(float(lo), 4), round(float(hi), 4)
        (0.1078, 0.6032)
    """
    z = _z(confidence)
    k = np.asarray(k, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    safe = np.maximum(n, 1.0)
    p = k / safe
    denom = 1.0 + z * z / safe
    centre = (p + z * z / (2 * safe)) / denom
    half = z * np.sqrt(p * (1 - p) / safe + z * z / (4 * safe * safe)) / denom
    # Exact at the ends: 0 of n has low bound 0, n of n high bound 1.
    lo = np.where((n > 0) & (k > 0), np.clip(centre - half, 0.0, 1.0), 0.0)
    hi = np.where((n > 0) & (k < n), np.clip(centre + half, 0.0, 1.0), 1.0)
    return lo, hi


def mean_interval(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)`` of ``values`` by Student's t; NaN bounds below 2 values."""
    from scipy.stats import t

    x = np.asarray(values, dtype=np.float64).ravel()
    _z(confidence)  # checks the level
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if x.size < 2:
        return mean, math.nan, math.nan
    half = float(t.ppf(0.5 + confidence / 2.0, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return mean, mean - half, mean + half


@dataclass(frozen=True)
class BinInterval:
    """One bin's estimates with their intervals (fractions)."""

    terrain: str
    slope_bin: int
    samples: int
    confidence: float
    risk_factor: float
    risk_factor_low: float
    risk_factor_high: float
    expected_slip: float
    expected_slip_low: float
    expected_slip_high: float
    #: fewer samples than the model's reliable count
    thin: bool


def bin_interval(model, terrain: str, slope: float, confidence: float = 0.95) -> BinInterval:
    """Intervals for the bin of ``slope`` (floored to whole degrees) of
    ``terrain``, from the samples the model holds there (its regular queue)."""
    if not math.isfinite(float(slope)) or not 0.0 <= abs(float(slope)) <= 45.0:
        raise ValueError(f"slope: expected 0..45 degrees for a bin, got {slope}")
    b = int(math.floor(abs(float(slope))))
    slips = model.queue(terrain, b, "slip").numpy()
    n = int(slips.size)
    k = int((slips > model.rules.slip_threshold).sum())
    lo, hi = wilson_interval(k, n, confidence)
    mean, mlo, mhi = mean_interval(slips, confidence)
    reliable = model.rules.reliable_fraction * model.queue_size
    return BinInterval(terrain=terrain, slope_bin=b, samples=n, confidence=confidence,
                       risk_factor=k / n if n else math.nan, risk_factor_low=float(lo), risk_factor_high=float(hi),
                       expected_slip=mean, expected_slip_low=mlo, expected_slip_high=mhi, thin=n < reliable)
