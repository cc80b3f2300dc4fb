"""High-slip detection (thesis appendix)."""

import numpy as np
import pytest
from scipy import stats

from asas_torch.traffic import TrafficabilityModel
from asas_torch.traffic.hsd import detect_window, welch_greater

NORMAL = [0.05 + 0.01 * np.sin(i) for i in range(40)]
BURST = [0.55, 0.6, 0.58, 0.62, 0.57, 0.6]


def feed(m, slips, pitch=10.5):
    for s in slips:
        m.add("sand", pitch, float(s))


def test_welch_matches_scipy_one_sided():
    a, b = np.array([0.5, 0.6, 0.55]), np.array([0.05, 0.06, 0.04, 0.05, 0.07])
    ref = stats.ttest_ind(a, b, equal_var=False, alternative="greater").pvalue
    assert welch_greater(a, b) == pytest.approx(ref)
    assert welch_greater(b, a) > 0.99


def test_detect_window_first_positive_m():
    slip = np.array(NORMAL[:18] + [0.6, 0.58])
    m, p = detect_window(slip, alpha=0.01, min_increase=0.1)
    assert m == 2
    ref = stats.ttest_ind(slip[-2:], slip[:-2], equal_var=False, alternative="greater").pvalue
    assert p == pytest.approx(ref) and p < 0.01
    assert detect_window(np.array(NORMAL[:20]), 0.01, 0.1) is None


def test_burst_detected_used_and_discarded():
    m = TrafficabilityModel(queue_size=20, high_slip_detection=True)
    ref = TrafficabilityModel(queue_size=20, high_slip_detection=True)
    feed(m, NORMAL[:20])
    feed(ref, NORMAL[:20])
    before = m.predict("sand", 10.5)
    feed(m, BURST[:3])
    st = m.hsd_state("sand")
    assert st["active"] and st["slope_bin"] == 10 and st["m"] == 3
    # While it lasts, predictions come from the HSD model ...
    p = m.predict("sand", 10.5)
    assert p.hsd and p.risk_level == "high" and p.expected_slip == pytest.approx(np.mean(BURST[:3]))
    # ... and the regular queue is as before the burst (evicted samples restored).
    assert m.queue("sand", 10).tolist() == pytest.approx(NORMAL[:20])
    feed(m, BURST[3:])
    assert m.hsd_state("sand")["samples"] == 6
    assert m.predict("sand", 10.5).expected_slip == pytest.approx(np.mean(BURST))
    # Back to normal: HSD ends and its data is discarded.
    feed(m, NORMAL[20:30])
    feed(ref, NORMAL[20:30])
    assert not m.hsd_state("sand")["active"] and m.hsd_state("sand")["detections"] == 1
    assert m.queue("sand", 10).tolist() == pytest.approx(ref.queue("sand", 10).tolist())
    a, b = m.predict("sand", 10.5), ref.predict("sand", 10.5)
    assert (a.expected_slip, a.risk_level, a.samples, a.hsd) == (b.expected_slip, b.risk_level, b.samples, False)
    assert before.risk_level == a.risk_level == "low"


def test_sustained_rise_detected_and_accepted():
    m = TrafficabilityModel(queue_size=20, high_slip_detection=True)
    feed(m, NORMAL[:20])
    high = [0.6 + 0.02 * np.cos(i) for i in range(15)]
    feed(m, high)
    st = m.hsd_state("sand")
    assert st["active"] and st["samples"] == 15
    assert m.predict("sand", 10.5).hsd
    assert m.predict("sand", 10.5).risk_level == "high"
    assert m.accept_hsd("sand") == 15
    assert not m.hsd_state("sand")["active"]
    q = m.queue("sand", 10).tolist()
    assert q == pytest.approx(NORMAL[15:20] + high)  # FIFO: the newest 20
    p = m.predict("sand", 10.5)
    assert not p.hsd and p.risk_level == "high" and p.n_high_slip == 15


def test_discard_by_expert():
    m = TrafficabilityModel(queue_size=20, high_slip_detection=True)
    feed(m, NORMAL[:20])
    feed(m, [0.6] * 8)
    assert m.hsd_state("sand")["active"]
    assert m.discard_hsd("sand") == 8
    assert m.queue("sand", 10).tolist() == pytest.approx(NORMAL[:20])
    assert not m.predict("sand", 10.5).hsd


def test_off_by_default_and_noise_does_not_trip():
    m = TrafficabilityModel(queue_size=20)
    feed(m, NORMAL[:20] + BURST)
    assert not m.hsd_state("sand")["active"]
    rng = np.random.default_rng(0)
    h = TrafficabilityModel(queue_size=20, high_slip_detection=True)
    feed(h, 0.08 + rng.normal(0, 0.02, 400))
    assert h.hsd_state("sand")["detections"] == 0


def test_batched_ingest_runs_hsd_in_order():
    m = TrafficabilityModel(queue_size=20, high_slip_detection=True)
    s = NORMAL[:20] + BURST[:3]
    m.add_many(["sand"] * len(s), [10.5] * len(s), s)
    assert m.hsd_state("sand")["active"] and m.hsd_state("sand")["m"] == 3


def test_detector_is_the_models_state_machine():
    # HighSlipDetector on its own queues behaves as the model's HSD: the
    # same state, the burst out of the regular queue, restore by arrivals.
    from asas_torch.traffic.hsd import HighSlipDetector
    from asas_torch.traffic.queues import QueueTensor

    q = QueueTensor(1, 20)
    d = HighSlipDetector(1, 20, alpha=0.01, min_increase=0.1, slip_threshold=0.2)
    m = TrafficabilityModel(["sand"], 20, high_slip_detection=True)
    for s in NORMAL[:20] + BURST[:3]:
        d.add(q, 0, 10, (float(s), 1.0, 0.5))
        m.add("sand", 10.5, float(s), 1.0, 0.5)
    assert d.states[0].as_dict() == m.hsd_state("sand") and d.states[0].active
    assert q.window(0, 10)[0].tolist() == m.queue("sand", 10).tolist() == pytest.approx(NORMAL[:20])
    assert d.queues.window(0, 10)[0].tolist() == pytest.approx(BURST[:3])
    other = HighSlipDetector(1, 20, alpha=0.01, min_increase=0.1, slip_threshold=0.2)
    other.restore(0, d.states[0])
    assert other.states[0].as_dict() == d.states[0].as_dict()
    assert other.queues.window(0, 10).tolist() == d.queues.window(0, 10).tolist()
    assert d.accept(q, 0) == 3 and not d.states[0].active and d.states[0].detections == 1
    assert q.window(0, 10)[0].tolist() == pytest.approx(NORMAL[3:20] + BURST[:3])
    assert other.discard(q, 0) == 3 and other.queues.count.sum() == 0
