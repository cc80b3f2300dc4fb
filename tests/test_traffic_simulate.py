"""The terramechanics slip simulator."""

import numpy as np
import pytest

from asas_torch.traffic.simulate import (
    CSA_MECHANICS,
    TERRAIN_MECHANICS,
    equilibrium_slip,
    lafarge_log,
    ramp_drives,
    simulate_samples,
    traction_ratio,
)

SLOPES = np.linspace(0, 45, 181)


@pytest.mark.parametrize("name", list(TERRAIN_MECHANICS))
def test_solves_the_traction_balance(name):
    mech = TERRAIN_MECHANICS[name]
    slip = equilibrium_slip(SLOPES, mech, 0.05)
    theta = np.radians(SLOPES)
    need = np.tan(theta) + mech.rolling_resistance + 0.05 / np.cos(theta)
    ok = slip < 1.0
    np.testing.assert_allclose(traction_ratio(slip[ok], mech, SLOPES[ok]), need[ok], atol=1e-9)
    # Where the wheel is immobilised, even 100 % slip cannot give enough thrust.
    assert np.all(traction_ratio(np.ones((~ok).sum()), mech, SLOPES[~ok]) <= need[~ok] + 1e-12)
    assert np.all(np.diff(slip) >= 0)


def test_thesis_shape():
    sand = equilibrium_slip(SLOPES, TERRAIN_MECHANICS["sand"])
    at = lambda s, deg: s[np.searchsorted(SLOPES, deg)]  # noqa: E731
    assert at(sand, 10) < 0.12 and 0.15 < at(sand, 20) < 0.25 and at(sand, 35) > 0.7 and at(sand, 37) == 1.0
    # Steep after 20 degrees: the rise from 20 to 35 is over 4 times that from 5 to 20.
    assert at(sand, 35) - at(sand, 20) > 4 * (at(sand, 20) - at(sand, 5))
    for other in ("gravel", "bedrock"):
        assert np.all(equilibrium_slip(SLOPES, TERRAIN_MECHANICS[other]) <= sand)
    assert np.all(equilibrium_slip(SLOPES, CSA_MECHANICS["sand"]) >= sand)  # CSA sand is softer


def test_drawbar_load_raises_slip():
    mech = TERRAIN_MECHANICS["sand"]
    assert equilibrium_slip(np.array([6.2]), mech, 0.35)[0] > 0.25 > equilibrium_slip(np.array([6.2]), mech)[0]


def test_noise_and_ranges():
    rng = np.random.default_rng(0)
    pitch = np.full(20000, 10.0)
    mech = TERRAIN_MECHANICS["gravel"]
    out = simulate_samples("gravel", pitch, rng)
    true = equilibrium_slip(np.array([10.0]), mech)[0]
    assert out["slip"].mean() == pytest.approx(true, abs=1e-3)
    assert out["slip"].std() == pytest.approx(mech.noise_abs + mech.noise_rel * true, rel=0.03)
    assert out["sinkage"].min() >= 0 and out["roughness"].min() >= 0
    hi = simulate_samples("sand", np.full(100, 40.0), rng)["slip"]
    assert hi.max() <= 1.0 and np.median(hi) > 0.95


def test_drives_cover_bins():
    rng = np.random.default_rng(0)
    d = ramp_drives("sand", 3, 10.0, rng)
    counts = np.bincount(np.floor(d["pitch"]).astype(int), minlength=10)
    assert counts.tolist() == [12] * 10 and np.all(np.diff(d["time"]) > 0)
    log = lafarge_log()
    assert set(log["terrain"]) == {"bedrock", "gravel", "sand"} and log["pitch"].max() < 34
