"""The sled test (thesis 5.1) and the simulated Lafarge prior."""

import numpy as np
import pytest

from asas_torch.traffic import TrafficabilityModel
from asas_torch.traffic.simulate import sled_readings
from asas_torch.traffic.sled import lafarge_prior, run_sled_test


@pytest.fixture(scope="module")
def prior20():
    return lafarge_prior(20)


@pytest.fixture(scope="module")
def prior100():
    return lafarge_prior(100)


def test_prior_thresholds(prior20, prior100):
    assert prior20.thresholds("sand") == (19, 21)
    assert prior100.thresholds("sand")[1] == 21
    # Gravel and bedrock are stiffer than sand.
    for t in ("gravel", "bedrock"):
        assert prior20.thresholds(t)[0] > 25
    assert prior100.predict("sand", 6.2).samples == 100  # a full queue at 6


def test_readings_are_the_scenario():
    r = sled_readings(13)
    assert np.all((r["pitch"] >= 6.0) & (r["pitch"] <= 6.4))
    assert np.all(r["slip"] > 0.2)


def test_sled_n20(prior20):
    res = run_sled_test(prior=prior20)
    assert res.prior_thresholds == (19, 21)
    assert res.first_move("l2m") == 1 and res.steps[0].l2m == 6
    assert res.first_move("m2h") == 13 and res.steps[12].m2h == 6
    assert [s.m2h for s in res.steps[:12]] == [21] * 12
    levels = res.model.table("sand")["risk_level"]
    assert all(v == "high" for v in levels[6:]) and levels[5] == "low"
    assert prior20.thresholds("sand") == (19, 21)  # the prior itself is untouched


def test_sled_n100(prior100):
    res = run_sled_test(prior=prior100)
    assert res.first_move("l2m") == 5 and res.steps[4].l2m == 6
    assert [s.l2m for s in res.steps[:4]] == [prior100.thresholds("sand")[0]] * 4
    assert res.first_move("m2h") is None and res.steps[-1].m2h == 21
    assert res.steps[-1].risk_factor == pytest.approx(13 / 100)


def test_hand_made_prior_same_numbers():
    # Independent of the simulator: a prior with only the rules' ingredients.
    m = TrafficabilityModel(queue_size=20)
    for b in range(30):
        slip = 0.05 if b < 19 else (0.15 if b < 21 else 0.3)
        m.add_many(["sand"] * 20, np.full(20, b + 0.5), np.full(20, slip))
    m.add("sand", 19.5, 0.25)  # one reading over 20 % at 19: medium
    assert m.thresholds("sand") == (19, 21)
    readings = {"time": np.arange(13.0), "pitch": np.full(13, 6.2), "slip": np.full(13, 0.3)}
    res = run_sled_test(prior=m, readings=readings)
    assert (res.first_move("l2m"), res.first_move("m2h")) == (1, 13)
    assert "M2H 21 -> 6" in res.transcript


def test_shipped_checkpoint(prior20):
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "checkpoints" / "lafarge_prior.txt"
    if not path.is_file():
        pytest.skip("checkpoints/lafarge_prior.txt not built (scripts/make_lafarge_prior.py)")
    m = TrafficabilityModel.load(path, bind=False)
    assert m.thresholds("sand") == (19, 21)
    for t in m.terrains:
        assert m.table(t)["risk_level"] == prior20.table(t)["risk_level"]
    assert not (path.parent / "lafarge_prior.txt.journal").exists()
