"""Bin intervals of the trafficability model: the Wilson interval against
its formula and known values, Student's t for the mean, and the interval
narrowing as a bin fills."""

import math

import numpy as np
import pytest

from asas_torch.traffic import TrafficabilityModel
from asas_torch.traffic.uncertainty import bin_interval, mean_interval, wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(3, 10)
    assert (float(lo), float(hi)) == pytest.approx((0.10779, 0.60322), abs=1e-5)
    z2 = 1.959964**2
    lo, hi = wilson_interval(0, 3)  # never empty, stays in [0, 1]; at k = 0 the bound is z^2 / (n + z^2)
    assert float(lo) == 0.0 and float(hi) == pytest.approx(z2 / (3 + z2), abs=1e-6)
    lo, hi = wilson_interval(np.array([0, 20]), np.array([0, 20]))
    assert lo.tolist()[0] == 0.0 and hi.tolist()[0] == 1.0  # no samples: anything
    assert float(hi[1]) == 1.0 and float(lo[1]) == pytest.approx(20 / (20 + z2), abs=1e-6)
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 2, confidence=1.5)


def test_mean_interval_is_students_t():
    x = [0.1, 0.3, 0.2, 0.4]
    mean, lo, hi = mean_interval(x)
    half = 3.182446 * np.std(x, ddof=1) / 2  # t(0.975, 3)
    assert (mean, lo, hi) == pytest.approx((0.25, 0.25 - half, 0.25 + half), abs=1e-6)
    assert math.isnan(mean_interval([0.2])[1])


def test_interval_narrows_as_a_bin_fills():
    """Half the readings above 20 % slip at every size: the estimates stay,
    the intervals shrink."""
    m = TrafficabilityModel(["sand"], queue_size=40)
    widths, thin = [], []
    for n in (2, 4, 10, 20, 40):
        while m.n_samples() < n:
            m.add("sand", pitch=12.4, slip=(0.1, 0.3)[m.n_samples() % 2])
        iv = bin_interval(m, "sand", 12.9)
        assert iv.samples == n and iv.slope_bin == 12 and iv.risk_factor == 0.5
        assert iv.expected_slip == pytest.approx(0.2)
        assert iv.risk_factor_low <= iv.risk_factor <= iv.risk_factor_high
        assert iv.expected_slip_low < iv.expected_slip < iv.expected_slip_high
        widths.append((iv.risk_factor_high - iv.risk_factor_low, iv.expected_slip_high - iv.expected_slip_low))
        thin.append(iv.thin)
    assert all(a[0] > b[0] and a[1] > b[1] for a, b in zip(widths, widths[1:]))
    assert thin == [True, True, False, False, False]  # reliable from N/4 = 10 samples
