"""Trafficability statistics, risk levels, interpolation, extrapolation,
penalty, batched prediction, run-time changes and input checks."""

import math

import numpy as np
import pytest
import torch

from asas_torch.traffic import TrafficabilityModel, TrafficInputError


def fill(m, terrain, slope_bin, slips, sinkage=0.0):
    for s in slips:
        m.add(terrain, min(slope_bin + 0.5, 45.0), s, sinkage)


class TestStatistics:
    def test_hand_computed_bin(self):
        m = TrafficabilityModel(queue_size=4)
        for s, k in ((0.05, 1.0), (0.3, 4.0), (0.1, 2.0), (0.25, 9.0)):
            m.add("gravel", 14.9, s, k)
        p = m.predict("gravel", 14.0)
        assert p.expected_slip == pytest.approx(0.175)
        assert p.max_slip == pytest.approx(0.3)
        assert p.expected_sinkage == pytest.approx(4.0)
        assert p.max_sinkage == pytest.approx(9.0)
        assert p.n_high_slip == 2 and p.samples == 4
        assert p.risk_factor == pytest.approx(0.5)
        assert p.risk_level == "medium" and p.source == "data"

    @pytest.mark.parametrize(
        "slips, level",
        [
            ([0.1] * 19 + [0.21], "medium"),  # risk factor 1/20 = 5 %
            ([0.1] * 20, "low"),
            ([0.1] * 7 + [0.21] * 13, "high"),  # 13/20 = 65 %
            ([0.1] * 8 + [0.21] * 12, "medium"),  # 60 %
            ([0.2] * 20, "medium"),  # expected slip 20 %, none above 20 %
            ([0.19] * 20, "low"),
        ],
    )
    def test_levels_at_thresholds(self, slips, level):
        m = TrafficabilityModel(queue_size=20)
        fill(m, "sand", 3, slips)
        assert m.predict("sand", 3.2).risk_level == level

    def test_expected_slip_rules_at_boundaries(self):
        # es_high is strict (> 50 %): exactly 50 % with no sample above the
        # slip threshold is still medium.
        m = TrafficabilityModel(queue_size=4, slip_threshold=0.6)
        fill(m, "sand", 3, [0.5] * 4)
        assert m.predict("sand", 3).risk_level == "medium"
        fill(m, "sand", 4, [0.5, 0.5, 0.5, 0.5000001])
        assert m.predict("sand", 4).risk_level == "high"

    def test_levels_non_decreasing(self):
        m = TrafficabilityModel(queue_size=4)
        for b in range(5):
            fill(m, "sand", b, [0.05] * 4)
        fill(m, "sand", 5, [0.6] * 4)  # high
        fill(m, "sand", 9, [0.05] * 4)  # low data, but above a high bin
        p = m.predict("sand", 9)
        es = m.table("sand")["expected_slip"][:10]
        assert p.expected_slip == max(es) >= 0.6  # expected slip made non-decreasing too
        assert p.risk_level == "high"
        assert m.thresholds("sand") == (5, 5)
        assert m.predict("sand", 4).risk_level == "low"

    def test_thresholds_none_without_medium(self):
        m = TrafficabilityModel(queue_size=4)
        for b in range(46):
            fill(m, "bedrock", b, [0.01] * 4)
        assert m.thresholds("bedrock") == (None, None)

    def test_penalty_above_45(self):
        m = TrafficabilityModel(queue_size=4)
        for b in range(46):
            fill(m, "bedrock", b, [0.01] * 4)
        p = m.predict("bedrock", 45.5)
        assert (p.expected_slip, p.risk_level, p.source) == (1.0, "high", "penalty")
        assert m.predict("bedrock", 45.0).source == "data"

    def test_skips(self):
        m = TrafficabilityModel(queue_size=4)
        assert m.add("sand", 45.01, 0.1) is False
        assert m.add("sand", -3.0, 0.1) is False
        assert m.skipped_ == {"pitch above 45": 1, "negative pitch": 1}
        assert m.n_samples() == 0
        m2 = TrafficabilityModel(queue_size=4, negative_pitch="abs")
        assert m2.add("sand", -3.7, 0.1) is True
        assert m2.queue("sand", 3).tolist() == [0.1]
        rep = m.add_many(["sand"] * 3, [50.0, -1.0, 2.0], [0.1, 0.1, 0.1])
        assert rep.accepted == 1 and rep.skipped == {"negative pitch": 1, "pitch above 45": 1}


class TestInterpolation:
    def make(self):
        m = TrafficabilityModel(queue_size=8)  # reliable: n >= 2
        fill(m, "sand", 0, [0.04, 0.06] * 4)  # slip0 = 0.05
        data = {10: [0.07, 0.09, 0.08, 0.08], 20: [0.15, 0.17, 0.16], 30: [0.42, 0.38, 0.4, 0.41, 0.39]}
        for b, s in data.items():
            fill(m, "sand", b, s)
        return m, data

    def test_matches_lstsq_on_the_same_points(self):
        m, data = self.make()
        c0 = 0.05
        xs = [0.0] * 8 + [b for b, s in data.items() for _ in s]
        ys = [0.04, 0.06] * 4 + [v for s in data.values() for v in s]
        x = np.asarray(xs, float)
        a = np.linalg.lstsq(np.stack([x, x**2, x**3], 1), np.asarray(ys) - c0, rcond=None)[0]
        ref = lambda b: c0 + a[0] * b + a[1] * b**2 + a[2] * b**3  # noqa: E731
        st = m.stored_table("sand")
        assert st["slip0"] == pytest.approx(c0)
        assert st["coef"][1:] == pytest.approx(list(a), rel=1e-8)
        for b in (3, 7, 15, 25, 29):
            p = m.predict("sand", b + 0.3)
            assert p.source == "interpolated"
            assert p.expected_slip == pytest.approx(max(ref(k) for k in range(b + 1)) if b > 0 else ref(b), rel=1e-9)
        assert m.predict("sand", 10).source == "data"
        assert m.predict("sand", 10).expected_slip == pytest.approx(0.08)

    def test_refitted_as_samples_arrive(self):
        m, _ = self.make()
        before = m.predict("sand", 25).expected_slip
        fill(m, "sand", 30, [0.9] * 8)
        assert m.predict("sand", 25).expected_slip > before + 0.05

    def test_no_upturn_and_monotone(self):
        m = TrafficabilityModel(queue_size=8)
        data = {8: [0.12, 0.13], 10: [0.1, 0.1], 12: [0.1, 0.11], 20: [0.2, 0.2], 26: [0.5, 0.48]}
        for b, s in data.items():
            fill(m, "sand", b, s)
        x = np.repeat(list(data), 2).astype(float)
        y = np.concatenate(list(data.values()))
        free = np.polyval(np.polyfit(x, y, 3), np.arange(0, 9))
        assert free[0] > free[8]  # a free cubic turns up at low slope ...
        es = np.array(m.table("sand")["expected_slip"][:27])
        assert np.all(np.diff(es) >= 0)  # ... ours does not, and never decreases
        assert es[0] == pytest.approx(m.stored_table("sand")["slip0"])
        assert es[0] < es[8]

    def test_one_reliable_bin_is_a_line(self):
        m2 = TrafficabilityModel(queue_size=8)
        fill(m2, "gravel", 10, [0.3, 0.3])  # the only samples: slip0 = 0.3 too
        fill(m2, "gravel", 2, [0.02])  # unreliable, below it
        c0 = m2.stored_table("gravel")["slip0"]
        # slip0 = mean of the first 8 samples from the lowest queues
        assert c0 == pytest.approx((0.02 + 0.3 + 0.3) / 3)
        a1 = (0.3 - c0) / 10
        assert m2.predict("gravel", 2).expected_slip == pytest.approx(c0 + 2 * a1)
        assert m2.predict("gravel", 2).source == "interpolated"


class TestExtrapolation:
    def test_thesis_formula(self):
        m = TrafficabilityModel(queue_size=4)
        fill(m, "gravel", 0, [0.1] * 4)  # slip0 gravel = 0.1
        fill(m, "gravel", 10, [0.12] * 4)
        fill(m, "sand", 0, [0.05] * 4)  # slip0 sand = 0.05
        fill(m, "sand", 20, [0.2] * 4)
        fill(m, "sand", 30, [0.3] * 4)
        fill(m, "bedrock", 0, [0.2] * 4)  # slip0 bedrock = 0.2: ratio 0.5 -> 1
        fill(m, "bedrock", 30, [0.35] * 4)
        # gravel at 30: max(sand 0.3 * max(0.1/0.05, 1), bedrock 0.35 * max(0.5, 1)) = 0.6
        p = m.predict("gravel", 30)
        assert p.source == "extrapolated"
        assert p.expected_slip == pytest.approx(0.6)
        assert p.risk_level == "high"
        # At 20 only sand can predict (bedrock's 20 is interpolated: counts too).
        bed20 = m.predict("bedrock", 20).expected_slip
        assert m.predict("gravel", 20).expected_slip == pytest.approx(max(0.2 * 2, bed20))

    def test_never_stored(self):
        m = TrafficabilityModel(queue_size=4)
        fill(m, "gravel", 0, [0.1] * 4)
        fill(m, "sand", 0, [0.05] * 4)
        fill(m, "sand", 30, [0.3] * 4)
        assert m.predict("gravel", 30).source == "extrapolated"
        st = m.stored_table("gravel")
        assert math.isnan(st["expected_slip"][30]) and st["source"][30] == "no data"
        assert m.queue("gravel", 30).numel() == 0
        # A change in sand changes gravel's prediction: computed, not stored.
        fill(m, "sand", 30, [0.1] * 4)
        assert m.predict("gravel", 30).expected_slip == pytest.approx(0.2)
        assert math.isnan(m.stored_table("gravel")["expected_slip"][30])

    def test_no_terrain_can_predict(self):
        m = TrafficabilityModel(queue_size=4)
        fill(m, "sand", 5, [0.05] * 4)
        p = m.predict("sand", 20)
        assert p.source == "no data" and p.risk_level == "high" and math.isnan(p.expected_slip)
        empty = TrafficabilityModel()
        assert empty.predict("bedrock", 1).source == "no data"


class TestPredictMany:
    def test_equals_single_predictions(self):
        rng = np.random.default_rng(1)
        m = TrafficabilityModel(queue_size=6)
        m.add_many(rng.choice(m.terrains, 800), rng.uniform(0, 30, 800), rng.uniform(0, 0.5, 800), rng.uniform(0, 9, 800))
        t = torch.from_numpy(rng.integers(0, 3, (17, 13)))
        s = torch.from_numpy(rng.uniform(-2, 50, (17, 13))).float()
        s[0, 0] = float("nan")
        t[0, 1] = -1
        out = m.predict_many(t, s)
        assert out.expected_slip.shape == (17, 13)
        for i in range(17):
            for j in range(13):
                if (i, j) in ((0, 0), (0, 1)):
                    assert out.source[i, j] == out.SOURCES.index("no data") and out.risk_level[i, j] == 2
                    continue
                p = m.predict(m.terrains[int(t[i, j])], float(s[i, j]))
                assert out.LEVELS[int(out.risk_level[i, j])] == p.risk_level
                assert out.SOURCES[int(out.source[i, j])] == p.source
                np.testing.assert_allclose(float(out.expected_slip[i, j]), p.expected_slip, rtol=1e-6)
                assert int(out.samples[i, j]) == p.samples

    def test_class_order_mapping(self):
        m = TrafficabilityModel(queue_size=4)
        fill(m, "sand", 3, [0.6] * 4)
        # A classifier with the order sand, bedrock, gravel: index 0 is sand.
        out = m.predict_many(torch.tensor([0, 1]), torch.tensor([3.5, 3.5]), classes=["sand", "bedrock", "gravel"])
        assert out.expected_slip[0].item() == pytest.approx(0.6)
        names = m.predict_many(np.array(["sand", "gravel"]), torch.tensor([3.5, 3.5]), fields=["risk_level"])
        assert names.expected_slip is None and names.risk_level.tolist() == [2, 2]


class TestRunTime:
    def test_add_terrain(self):
        m = TrafficabilityModel(queue_size=4)
        fill(m, "sand", 0, [0.05] * 4)
        fill(m, "sand", 10, [0.3] * 4)
        assert m.add_terrain("clay") == 3
        assert m.predict("clay", 10).source == "extrapolated"  # from sand, ratio 1
        assert m.predict("clay", 10).expected_slip == pytest.approx(0.3)
        fill(m, "clay", 10, [0.02] * 4)
        assert m.predict("clay", 10).source == "data"
        with pytest.raises(ValueError, match="already exists"):
            m.add_terrain("sand")

    def test_bad_options(self):
        with pytest.raises(TypeError, match="unknown option"):
            TrafficabilityModel(queue_sise=4)
        with pytest.raises(ValueError, match="rf_high"):
            TrafficabilityModel(rf_high="high")
        with pytest.raises(ValueError, match="negative_pitch"):
            TrafficabilityModel(negative_pitch="fold")
        with pytest.raises(ValueError, match="queue_size"):
            TrafficabilityModel(queue_size=2)

    def test_from_config(self):
        from asas_torch.config import load_config

        cfg = load_config(None, ["traffic.queue_size=32", "traffic.rf_medium=0.1"]).traffic
        m = TrafficabilityModel.from_config(cfg)
        assert m.queue_size == 32 and m.rules.rf_medium == 0.1


class TestBadInput:
    @pytest.mark.parametrize(
        "kwargs, field",
        [
            (dict(terrain="mud"), "terrain"),
            (dict(pitch=float("nan")), "pitch"),
            (dict(pitch=float("inf")), "pitch"),
            (dict(pitch="12"), "pitch"),
            (dict(slip=1.5), "slip"),
            (dict(slip=-1.01), "slip"),
            (dict(slip=float("nan")), "slip"),
            (dict(sinkage=-0.1), "sinkage"),
            (dict(roughness=float("inf")), "roughness"),
            (dict(pitch=True), "pitch"),
        ],
    )
    def test_single_refused_model_unchanged(self, kwargs, field):
        m = TrafficabilityModel(queue_size=4)
        fill(m, "sand", 5, [0.1, 0.2])
        before = (m.table("sand"), m.n_samples(), m.seq_)
        args = dict(terrain="sand", pitch=5.5, slip=0.1, sinkage=0.0, roughness=0.0) | kwargs
        with pytest.raises(TrafficInputError, match=f"^{field}"):
            m.add(**args)
        assert m.n_samples() == before[1] and m.seq_ == before[2]
        assert m.queue("sand", 5).tolist() == [0.1, 0.2]

    def test_batch_refused_whole(self):
        m = TrafficabilityModel(queue_size=4)
        with pytest.raises(TrafficInputError, match=r"slip \(row 2\)"):
            m.add_many(["sand"] * 3, [1.0, 2.0, 3.0], [0.1, 0.2, 7.0])
        with pytest.raises(TrafficInputError, match=r"pitch \(row 1\)"):
            m.add_many(["sand"] * 2, np.array([1.0, "x"], dtype=object), [0.1, 0.2])
        with pytest.raises(TrafficInputError, match=r"terrain \(row 1\)"):
            m.add_many(["sand", "mud"], [1.0, 2.0], [0.1, 0.2])
        with pytest.raises(TrafficInputError, match="pitch"):
            m.add_many(["sand"] * 2, [1.0, float("nan")], [0.1, 0.2])
        assert m.n_samples() == 0

    def test_dataframe_batch(self):
        import pandas as pd

        m = TrafficabilityModel(queue_size=4)
        df = pd.DataFrame({"terrain": ["sand", "gravel"], "pitch": [3.2, 4.9], "slip": [0.1, 0.2], "sinkage": [1.0, 2.0]})
        rep = m.add_many(df)
        assert rep.accepted == 2
        assert m.queue("gravel", 4, "sinkage").tolist() == [2.0]

    def test_tensor_batch_one_terrain(self):
        import torch

        m = TrafficabilityModel(queue_size=4)
        rep = m.add_many("sand", torch.tensor([3.2, 3.7, 50.0]), torch.tensor([0.1, 0.3, 0.2]))
        assert rep.accepted == 2 and m.queue("sand", 3).tolist() == pytest.approx([0.1, 0.3])
        with pytest.raises(TrafficInputError, match="slip: expected 3 values"):
            m.add_many("sand", [1.0, 2.0, 3.0], [0.1, 0.2])

    def test_predict_unknown_terrain(self):
        with pytest.raises(TrafficInputError, match="terrain"):
            TrafficabilityModel().predict("mud", 3)
        with pytest.raises(TrafficInputError, match="slope"):
            TrafficabilityModel().predict("sand", float("nan"))
