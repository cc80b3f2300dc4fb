"""High-slip detection (thesis appendix, figure 8-1).

After each update of a queue with ``N*`` samples, the newest ``M`` samples
are compared with the older ``N* - M`` by Welch's two-sample t-test
(unequal variances, one-sided: newer greater), for ``M = 2 .. N*/4``. The
first positive test puts the terrain in HSD mode. Decisions of ours, where
the thesis is silent (docs/traffic.md):

* a test is positive when ``p < alpha`` **and** the mean rises by at least
  ``min_increase`` (so ordinary noise, tested up to N/4 - 1 times per update,
  does not trip it);
* the window of the first positive test is widened over the older samples
  just before it that lie above the regular range (a burst's first sample
  never tests positive alone), up to N*/4;
* while in HSD mode, the queue's newest ``max(M, 4)`` HSD samples are tested
  against the regular queue of the same bin; HSD ends when they no longer
  differ and the newest sample is back in the regular range
  (``mean + 3 std`` of the regular queue, ``std`` at least 1 %);
* at the end, the trailing run of HSD-mode samples that lie in the regular
  range goes back to the regular model (in order); the burst is discarded.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

__all__ = ["HSDState", "welch_greater", "detect_window", "normal_cut"]


@dataclass
class HSDState:
    """HSD state of one terrain.

    Attributes:
        active: whether the terrain is in HSD mode.
        slope_bin: the bin whose queue triggered it.
        m: the window size ``M`` of the positive test.
        p_value: the p-value of the latest test.
        arrivals: HSD-mode samples in arrival order, ``(bin, slip, sinkage,
            roughness)``; the first ``m`` are those moved out of the queue.
        detections: how many times HSD was entered for this terrain.
    """

    active: bool = False
    slope_bin: int | None = None
    m: int = 0
    p_value: float | None = None
    arrivals: list[tuple[int, float, float, float]] = field(default_factory=list)
    detections: int = 0

    @property
    def samples(self) -> int:
        return len(self.arrivals)

    def as_dict(self) -> dict:
        return {
            "active": self.active,
            "slope_bin": self.slope_bin,
            "m": self.m,
            "p_value": self.p_value,
            "samples": self.samples,
            "detections": self.detections,
        }


def welch_greater(new: np.ndarray, old: np.ndarray) -> float:
    """One-sided Welch t-test p-value for ``mean(new) > mean(old)``.

    Uses ``scipy.stats.ttest_ind(equal_var=False, alternative='greater')``.
    Two constant samples give NaN from scipy; then the p-value is 0 if the
    new mean is higher and 1 otherwise.
    """
    if len(new) < 2 or len(old) < 2:
        return 1.0
    with warnings.catch_warnings():  # nearly constant samples: scipy warns, we handle NaN below
        warnings.simplefilter("ignore", RuntimeWarning)
        p = float(stats.ttest_ind(new, old, equal_var=False, alternative="greater").pvalue)
    if math.isnan(p):
        return 0.0 if float(np.mean(new)) > float(np.mean(old)) else 1.0
    return p


def detect_window(slip: np.ndarray, alpha: float, min_increase: float) -> tuple[int, float] | None:
    """The detection loop over one queue (oldest first).

    Returns:
        ``(M, p)`` of the first positive test for ``M = 2 .. N*/4`` (widened
        over the burst's start), or None.
    """
    n_star = len(slip)
    top = n_star // 4
    for m in range(2, top + 1):
        new, old = slip[-m:], slip[:-m]
        if float(new.mean() - old.mean()) < min_increase:
            continue
        p = welch_greater(new, old)
        if p < alpha:
            # The burst may have begun before the newest m samples (the
            # first high sample alone never tests positive): take in the
            # older samples that lie above the regular range as well.
            while m < top and slip[-(m + 1)] > normal_cut(slip[: -(m + 1)], np.inf):
                m += 1
            return m, p
    return None


def normal_cut(regular: np.ndarray, slip_threshold: float) -> float:
    """Upper edge of the regular range of one queue: mean + 3 std (std at
    least 1 %); the slip threshold when the queue has fewer than 2 samples."""
    if len(regular) < 2:
        return slip_threshold
    return float(regular.mean() + 3.0 * max(float(regular.std(ddof=1)), 0.01))
