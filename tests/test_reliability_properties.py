"""Property-based tests (hypothesis): the FIFO queues and their statistics
against a naive reference, save/load round trips of random models, journal
replay after truncation at any byte, and the drive-log parser on arbitrary
rows (docs/reliability.md)."""

from __future__ import annotations

import collections

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asas_torch.traffic import TrafficabilityModel
from asas_torch.traffic.logs import LogError, read_log
from asas_torch.traffic.persistence import model_to_text

TERRAINS = ("bedrock", "gravel", "sand")
SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

samples = st.tuples(
    st.sampled_from(TERRAINS),
    st.floats(-3, 48, allow_nan=False),  # some skipped: negative or above 45
    st.floats(-1, 1, allow_nan=False),
    st.floats(0, 50, allow_nan=False),
    st.floats(0, 50, allow_nan=False),
)
# A sequence of updates: single adds or batches.
updates = st.lists(st.one_of(samples.map(lambda s: [s]), st.lists(samples, min_size=0, max_size=12)), max_size=12)


def _apply(model, ups):
    for batch in ups:
        if len(batch) == 1:
            t, p, s, k, r = batch[0]
            model.add(t, p, s, k, r)
        elif batch:
            cols = list(zip(*batch))
            model.add_many(list(cols[0]), *(np.array(c) for c in cols[1:]))


class Naive:
    """FIFO of the newest N samples per (terrain, floored pitch), as lists."""

    def __init__(self, n):
        self.n = n
        self.q = collections.defaultdict(lambda: collections.deque(maxlen=n))

    def add_all(self, ups):
        for batch in ups:
            for t, p, s, k, r in batch:
                if 0 <= p <= 45:
                    self.q[(t, int(np.floor(p)))].append((s, k, r))


@SETTINGS
@given(ups=updates, n=st.integers(4, 9))
def test_queues_and_statistics_match_a_naive_fifo(ups, n):
    model = TrafficabilityModel(queue_size=n)
    _apply(model, ups)
    ref = Naive(n)
    ref.add_all(ups)
    for t in TERRAINS:
        table = model.table(t)
        for b in range(46):
            want = list(ref.q[(t, b)])
            for m, metric in enumerate(("slip", "sinkage", "roughness")):
                assert model.queue(t, b, metric).tolist() == [w[m] for w in want]
            assert table["samples"][b] == len(want)
            if want:
                slips = np.array([w[0] for w in want])
                assert table["max_slip"][b] == pytest.approx(slips.max())
                assert table["max_sinkage"][b] == pytest.approx(max(w[1] for w in want))
                assert table["n_high_slip"][b] == int((slips > 0.20).sum())
                assert table["risk_factor"][b] == pytest.approx((slips > 0.20).mean())


@SETTINGS
@given(ups=updates, n=st.integers(4, 9), extra=st.booleans())
def test_save_load_round_trip_of_random_models(tmp_path_factory, ups, n, extra):
    model = TrafficabilityModel(queue_size=n)
    if extra:
        model.add_terrain("clay-2")
    _apply(model, ups)
    path = tmp_path_factory.mktemp("rt") / "m.txt"
    model.save(path)
    model.close()
    back = TrafficabilityModel.load(path, bind=False)
    assert model_to_text(back) == model_to_text(model)  # every stored sample, exactly
    for t in model.terrains:
        # The statistics derived from those samples: the reloaded queues sit at
        # other ring-buffer slots, so sums and maxima run in another order and
        # may differ in the last bit (hypothesis found 16.035989216086627 vs
        # ...623); counts and levels are exact. NaN where no data, on both sides.
        got, want = back.table(t), model.table(t)
        assert got.keys() == want.keys()
        for key in want:
            g, w = np.asarray(got[key]), np.asarray(want[key])
            if w.dtype.kind == "f":
                np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=key)
            else:
                np.testing.assert_array_equal(g, w, err_msg=key)


@SETTINGS
@given(ups=st.lists(st.lists(samples.filter(lambda s: 0 <= s[1] <= 45), min_size=2, max_size=6), min_size=1, max_size=5),
       cut=st.floats(0, 1))
def test_journal_truncated_at_any_byte_gives_whole_committed_batches(tmp_path_factory, ups, cut):
    folder = tmp_path_factory.mktemp("j")
    path = folder / "m.txt"
    model = TrafficabilityModel.open(path, queue_size=4)
    base = model_to_text(model)
    prefixes = [base]  # the model after 0, 1, 2, ... whole batches
    ref = TrafficabilityModel(queue_size=4)
    for batch in ups:
        cols = list(zip(*batch))
        model.add_many(list(cols[0]), *(np.array(c) for c in cols[1:]))
        ref.add_many(list(cols[0]), *(np.array(c) for c in cols[1:]))
        prefixes.append(model_to_text(ref))
    model.close()
    jpath = folder / "m.txt.journal"
    raw = jpath.read_bytes()
    jpath.write_bytes(raw[: int(cut * len(raw))])
    back = TrafficabilityModel.load(path, bind=False)
    assert model_to_text(back) in prefixes
    # Binding drops the uncommitted tail; a new batch then follows cleanly.
    again = TrafficabilityModel.load(path)
    again.add_many(["sand", "sand"], [3.5, 3.6], [0.1, 0.2])
    again.close()
    assert TrafficabilityModel.load(path, bind=False).queue("sand", 3).tolist()[-2:] == [0.1, 0.2]


# Arbitrary bytes and rows for the drive-log parser.
cell = st.one_of(
    st.text(max_size=8),
    st.sampled_from(["sand", "gravel", "../../x", "nan", "inf", "-0", "1e308", "", " ", '"', "\n", "\x00"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)


def _fuzzed_csv(tmp_path_factory, name: str, header, rows, junk: bytes):
    """A CSV of ``header`` and ``rows`` followed by ``junk`` bytes, written to
    a fresh ``<name>.csv``; returns its path and its bytes."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    data = buf.getvalue().encode("utf-8", "surrogatepass") + junk
    path = tmp_path_factory.mktemp(name) / f"{name}.csv"
    path.write_bytes(data)
    return path, data


@SETTINGS
@given(header=st.lists(st.sampled_from(["time", "terrain", "pitch", "slip", "sinkage", "roughness", "x", ""]),
                       max_size=7),
       rows=st.lists(st.lists(cell, max_size=8), max_size=8),
       junk=st.binary(max_size=40))
def test_drive_log_parser_raises_only_its_named_error(tmp_path_factory, header, rows, junk):
    path, data = _fuzzed_csv(tmp_path_factory, "log", header, rows, junk)
    try:
        log = read_log(path, terrains=list(TERRAINS))
    except LogError as exc:
        assert str(path) in str(exc)
        return
    assert len(log) + len(log.errors) <= data.count(b"\n") + data.count(b"\r") + 1
    for e in log.errors:
        assert e.startswith(f"{path}:")
    assert set(log.terrain.tolist()) <= set(TERRAINS)
    assert np.isfinite(log.pitch).all() and ((log.slip >= -1) & (log.slip <= 1)).all()


@SETTINGS
@given(header=st.lists(st.sampled_from(["time", "pitch", "slip", "sinkage", "roughness", "image", "row", "col", "x",
                                        "y", ""]), max_size=9),
       rows=st.lists(st.lists(cell, max_size=10), max_size=8),
       junk=st.binary(max_size=40))
def test_drive_log_reader_raises_only_its_named_error(tmp_path_factory, header, rows, junk):
    """The drive log of ``asas drive``: the same single error type, and every
    row kept obeys the reading rules of the slip log."""
    from asas_torch.traffic.logs import read_drive_log

    path, data = _fuzzed_csv(tmp_path_factory, "drive", header, rows, junk)
    try:
        kept, issues, rejected = read_drive_log(path, warn=False)
    except LogError as exc:
        assert str(path) in str(exc)
        return
    assert len(kept) + len(rejected) <= data.count(b"\n") + data.count(b"\r") + 1
    assert len(issues) >= len(rejected) and all(m.startswith(f"{path}: line ") for m in issues)
    assert [r.time for r in kept] == sorted(r.time for r in kept)
    for r in kept:
        assert all(np.isfinite([r.time, r.pitch, r.slip, r.sinkage, r.roughness]))
        assert -1 <= r.slip <= 1 and r.sinkage >= 0 and r.roughness >= 0
        assert (r.image is not None and r.row is not None and r.col is not None) or (r.x is not None and r.y is not None)
