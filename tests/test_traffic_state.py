"""The model's exported state (TrafficabilityModel.export_state / from_state)
and the module structure behind it: persistence sees only the state, and the
traffic modules import each other without a circle."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

import asas_torch.traffic as traffic_pkg
from asas_torch.traffic import ModelState, TrafficabilityModel
from asas_torch.traffic.ingest import log_record
from asas_torch.traffic.persistence import model_to_text, state_from_text, state_to_text

TRAFFIC = Path(traffic_pkg.__file__).parent
NORMAL = [0.05 + 0.01 * np.sin(i) for i in range(40)]
BURST = [0.55, 0.6, 0.58, 0.62]


def _busy_model() -> TrafficabilityModel:
    """A model with every kind of state: samples in many bins, skips, a
    finished and an active HSD episode, a log record, a run-time terrain and
    a changed N."""
    m = TrafficabilityModel(queue_size=16, high_slip_detection=True, rf_medium=0.1)
    rng = np.random.default_rng(3)
    n = 300
    m.add_many(rng.choice(["bedrock", "gravel"], n), rng.uniform(-2, 47, n), rng.uniform(0, 0.4, n),
               rng.uniform(0, 9, n), rng.uniform(0, 3, n), source=log_record(b"time,terrain\n1,sand\n"))
    for s in NORMAL[:20] + BURST + NORMAL[20:32]:  # one episode, ended
        m.add("sand", 10.5, float(s))
    for s in BURST:  # a second one, still active
        m.add("sand", 10.5, float(s))
    m.add_terrain("mud")
    m.add("mud", 3.0, 0.12, 4.0, 1.0)
    m.set_queue_size(12)
    return m


def _same_model(a: TrafficabilityModel, b: TrafficabilityModel) -> None:
    """Same structure, counters, HSD states and queues (every sample,
    exactly); the same predictions. The float statistics are compared to
    1e-12: a loaded queue starts at slot 0 of its ring, a live one anywhere,
    and numpy's pairwise sums differ in the last bit with the slot order."""
    assert a.terrains == b.terrains and a.queue_size == b.queue_size and a.options == b.options
    assert (a.seq_, dict(a.skipped_), a.ingested_) == (b.seq_, dict(b.skipped_), b.ingested_)
    terr = torch.arange(len(a.terrains)).repeat_interleave(100)
    slopes = torch.linspace(-3, 50, 100).repeat(len(a.terrains))
    pa, pb = a.predict_many(terr, slopes), b.predict_many(terr, slopes)
    for name in ("n_high_slip", "samples", "risk_level", "source"):
        assert torch.equal(getattr(pa, name), getattr(pb, name)), name
    for name in ("expected_slip", "max_slip", "expected_sinkage", "max_sinkage", "risk_factor"):
        torch.testing.assert_close(getattr(pa, name), getattr(pb, name), rtol=1e-6, atol=0, equal_nan=True, msg=name)
    for t in a.terrains:
        assert a.hsd_state(t) == b.hsd_state(t)
        assert a.thresholds(t) == b.thresholds(t)
        sa, sb = a.stored_table(t), b.stored_table(t)
        assert sa["source"] == sb["source"] and sa["samples"] == sb["samples"]
        np.testing.assert_allclose(sa["expected_slip"], sb["expected_slip"], rtol=1e-12, atol=0)
        np.testing.assert_allclose(sa["coef"], sb["coef"], rtol=1e-12, atol=1e-15)
        for k in range(46):
            for metric in ("slip", "sinkage", "roughness"):
                assert torch.equal(a.queue(t, k, metric), b.queue(t, k, metric))


def test_round_trip_gives_the_same_model():
    m = _busy_model()
    assert m.hsd_state("sand")["active"] and m.hsd_state("sand")["detections"] == 2
    assert m.skipped_["negative pitch"] > 0 and m.skipped_["pitch above 45"] > 0
    back = TrafficabilityModel.from_state(m.export_state())
    _same_model(m, back)
    assert m.predict("sand", 10.5).hsd and back.predict("sand", 10.5).hsd
    # The same future: both take the same samples (HSD on) to the same state.
    for model in (m, back):
        for s in NORMAL[:12]:
            model.add("sand", 10.5, float(s))
        model.add_many(["mud"] * 3, [3.2, 4.1, 46.0], [0.2, 0.3, 0.1])
        model.accept_hsd("gravel")
    _same_model(m, back)


def test_state_is_plain_typed_data_and_a_copy():
    m = _busy_model()
    st = m.export_state()
    assert isinstance(st, ModelState)
    assert st.windows.dtype == torch.float64 and tuple(st.windows.shape) == (4, 46, 3, 12)
    assert st.counts.dtype == torch.int64 and int(st.counts.max()) <= 12
    assert int(st.counts.sum()) == m.n_samples()
    # The window of a queue is the model's queue, oldest first.
    assert st.window(2, 10)[0].tolist() == m.queue("sand", 10).tolist()
    before = st.windows.clone(), st.counts.clone(), [h.as_dict() for h in st.hsd], st.seq
    m.add_many(["bedrock"] * 50, np.full(50, 5.5), np.full(50, 0.3))
    m.discard_hsd("sand")
    assert torch.equal(st.windows, before[0]) and torch.equal(st.counts, before[1])
    assert [h.as_dict() for h in st.hsd] == before[2] and st.seq == before[3]


def test_file_text_is_the_state_text_byte_for_byte():
    m = _busy_model()
    text = model_to_text(m, journal=True)
    assert text == state_to_text(m.export_state(), journal=True)
    state, bound = state_from_text(text, "<mem>")
    assert bound is True
    assert model_to_text(TrafficabilityModel.from_state(state), journal=True) == text


def test_from_state_refuses_a_state_no_model_has():
    st = TrafficabilityModel(queue_size=8).export_state()
    st.counts[0, 3] = 9  # more than N
    with pytest.raises(ValueError, match="counts"):
        TrafficabilityModel.from_state(st)
    st = TrafficabilityModel(queue_size=8).export_state()
    st.hsd = st.hsd[:2]
    with pytest.raises(ValueError, match="HSD states"):
        TrafficabilityModel.from_state(st)


# ------------------------------------------------------------ structure
def _imports(path: Path) -> set[str]:
    """Traffic modules imported anywhere in ``path`` (top level or lazily)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "asas_torch.traffic":
                out.update(a.name for a in node.names if (TRAFFIC / f"{a.name}.py").exists())
            elif node.module.startswith("asas_torch.traffic."):
                out.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            out.update(a.name.split(".")[2] for a in node.names if a.name.startswith("asas_torch.traffic."))
    return out


def _graph() -> dict[str, set[str]]:
    return {p.stem: _imports(p) for p in TRAFFIC.glob("*.py") if p.stem != "__init__"}


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        mod = todo.pop()
        if mod not in seen:
            seen.add(mod)
            todo.extend(graph[mod])
    return seen


def test_persistence_reaches_no_model_module():
    graph = _graph()
    assert "persistence" in _reachable(graph, "model")  # the model may use persistence ...
    seen = _reachable(graph, "persistence")
    assert not {"model", "binding", "tables"} & seen, seen  # ... never the other way round
    assert {"journal", "state"} <= seen


def test_persistence_touches_no_private_member_of_another_object():
    for name in ("persistence.py", "journal.py", "state.py"):
        for node in ast.walk(ast.parse((TRAFFIC / name).read_text())):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                assert isinstance(node.value, ast.Name) and node.value.id == "self", (name, node.lineno, node.attr)


def test_traffic_modules_import_without_a_circle():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(mod, path):
        if state.get(mod) == 1:
            raise AssertionError("import circle: " + " -> ".join(path + [mod]))
        if state.get(mod) == 2:
            return
        state[mod] = 1
        for dep in sorted(graph.get(mod, ())):
            visit(dep, path + [mod])
        state[mod] = 2

    for mod in sorted(graph):
        visit(mod, [])
    assert len(state) == len(graph) >= 15
