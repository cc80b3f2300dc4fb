"""FIFO ring buffers of the correlated data model."""

import numpy as np
import pytest
import torch

from asas_torch.traffic import TrafficabilityModel
from asas_torch.traffic.queues import QueueTensor


class TestFIFO:
    def test_holds_newest_n_in_order(self):
        m = TrafficabilityModel(queue_size=20)
        slips = [i / 100 for i in range(33)]
        for s in slips:
            m.add("sand", 7.5, s)
        assert m.queue("sand", 7).tolist() == slips[-20:]
        assert m.predict("sand", 7).samples == 20

    def test_batched_equals_sequential(self):
        rng = np.random.default_rng(0)
        n = 500
        terr = rng.choice(["bedrock", "gravel", "sand"], n)
        pitch = rng.uniform(0, 6, n)  # few bins, so many samples per queue
        slip = rng.uniform(-0.1, 0.6, n)
        sink = rng.uniform(0, 20, n)
        a = TrafficabilityModel(queue_size=8)
        b = TrafficabilityModel(queue_size=8)
        a.add_many(terr, pitch, slip, sink)
        for i in range(n):
            b.add(str(terr[i]), float(pitch[i]), float(slip[i]), float(sink[i]))
        for t in a.terrains:
            for k in range(7):
                for metric in ("slip", "sinkage"):
                    assert torch.equal(a.queue(t, k, metric), b.queue(t, k, metric))
            ta, tb = a.table(t), b.table(t)
            for key in ("expected_slip", "max_slip", "expected_sinkage", "risk_factor", "samples"):
                np.testing.assert_allclose(ta[key], tb[key], rtol=1e-12, equal_nan=True)
            assert ta["risk_level"] == tb["risk_level"] and ta["source"] == tb["source"]
            assert a.thresholds(t) == b.thresholds(t)

    def test_batch_larger_than_capacity_in_one_queue(self):
        m = TrafficabilityModel(queue_size=4)
        slips = np.linspace(0, 0.5, 50)
        m.add_many(["gravel"] * 50, np.full(50, 3.2), slips)
        assert m.queue("gravel", 3).tolist() == pytest.approx(slips[-4:].tolist())

    def test_resize_keeps_newest(self):
        m = TrafficabilityModel(queue_size=20)
        slips = [i / 100 for i in range(30)]
        m.add_many(["sand"] * 30, [12.0] * 30, slips)
        m.set_queue_size(8)
        assert m.queue("sand", 12).tolist() == slips[-8:]
        assert m.queue_size == 8
        # Growing again shows what the active window held, never evicted ones.
        m.set_queue_size(40)
        assert m.queue("sand", 12).tolist() == slips[-8:]
        m.add("sand", 12.0, 0.9)
        assert m.queue("sand", 12).tolist() == slips[-8:] + [0.9]

    def test_pop_newest_restores_spare(self):
        q = QueueTensor(1, 8)  # 2 spare slots (N/4) behind the window
        assert q.capacity == 10
        vals = torch.tensor([[float(v), 0.0, 0.0] for v in range(1, 12)], dtype=torch.float64)
        q.push(torch.zeros(11, dtype=torch.long), torch.zeros(11, dtype=torch.long), vals)
        assert q.window(0, 0)[0].tolist() == [4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0]
        out = q.pop_newest(0, 0, 2)
        assert out[0].tolist() == [10.0, 11.0]
        assert q.window(0, 0)[0].tolist() == [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
