"""Persistence: checksummed text file, atomic save, journal, crash safety."""

import multiprocessing as mp
import os
import signal

import numpy as np
import pytest

from asas_torch.traffic import ModelFileError, TrafficabilityModel

def sample(i):
    terrains = ("bedrock", "gravel", "sand")
    return terrains[i % 3], (i * 7) % 40 + 0.3, ((i * 13) % 50) / 100, (i % 11) * 0.5, (i % 5) * 1.0


def reference(n, queue_size=8):
    m = TrafficabilityModel(queue_size=queue_size)
    for i in range(n):
        m.add(*sample(i))
    return m


def assert_same(a, b):
    assert a.terrains == b.terrains and a.queue_size == b.queue_size
    for t in a.terrains:
        ta, tb = a.table(t), b.table(t)
        for key in ta:
            if key in ("risk_level", "source"):
                assert ta[key] == tb[key]
            else:
                np.testing.assert_array_equal(np.asarray(ta[key]), np.asarray(tb[key]))
        for k in range(46):
            assert a.queue(t, k).tolist() == b.queue(t, k).tolist()


def test_round_trip_identical(tmp_path):
    m = reference(300)
    m.add_terrain("clay")
    m.add("clay", 3.3, 0.1, 2.0)
    path = m.save(tmp_path / "model.txt")
    m.close()
    back = TrafficabilityModel.load(path, bind=False)
    assert_same(m, back)
    assert back.seq_ == m.seq_
    text = path.read_text()
    assert text.startswith("ASAS-TRAFFIC-MODEL 2\n")  # version 2: journal and ingested lines
    # One line per queue: 46 bins x 3 metrics per terrain.
    assert sum(1 for line in text.splitlines() if line.startswith("q ")) == 4 * 46 * 3
    assert "\nq sand 4 slip " in text


def test_round_trip_with_hsd_state(tmp_path):
    m = TrafficabilityModel(queue_size=20, high_slip_detection=True)
    for i in range(20):
        m.add("sand", 10.5, 0.05 + 0.01 * np.sin(i))
    for s in (0.55, 0.6, 0.58, 0.62):
        m.add("sand", 10.5, s)
    assert m.hsd_state("sand")["active"]
    m.save(tmp_path / "m.txt")
    m.close()
    back = TrafficabilityModel.load(tmp_path / "m.txt", bind=False)
    assert back.hsd_state("sand") == m.hsd_state("sand")
    assert back.predict("sand", 10.5) == m.predict("sand", 10.5)


def test_journal_replayed(tmp_path):
    path = tmp_path / "model.txt"
    m = TrafficabilityModel.open(path, queue_size=8)
    for i in range(40):
        m.add(*sample(i))
    m.set_queue_size(6)
    m.add_many(["sand", "gravel"], [3.5, 4.5], [0.3, 0.4])
    m.close()  # no save: everything since open() is only in the journal
    back = TrafficabilityModel.load(path)
    ref = reference(40)
    ref.set_queue_size(6)
    ref.add_many(["sand", "gravel"], [3.5, 4.5], [0.3, 0.4])
    assert_same(back, ref)
    # Saving again folds the journal into the file and empties the journal.
    back.save(path)
    assert (tmp_path / "model.txt.journal").stat().st_size == 0
    back.add(*sample(99))
    back.close()
    ref.add(*sample(99))
    assert_same(TrafficabilityModel.load(path, bind=False), ref)


def test_flipped_byte_refused(tmp_path):
    path = reference(100).save(tmp_path / "model.txt")
    data = bytearray(path.read_bytes())
    i = data.index(b"0.", len(data) // 2) + 3  # a digit of a sample in the middle
    data[i] = ord("7") if data[i] != ord("7") else ord("3")
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match=r"model\.txt.*checksum"):
        TrafficabilityModel.load(path)


def test_truncated_refused(tmp_path):
    path = reference(100).save(tmp_path / "model.txt")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated"):
        TrafficabilityModel.load(path)
    with pytest.raises(FileNotFoundError, match="nothere"):
        TrafficabilityModel.load(tmp_path / "nothere.txt")
    (tmp_path / "other.txt").write_text("hello\n")
    with pytest.raises(ModelFileError, match="not a trafficability model"):
        TrafficabilityModel.load(tmp_path / "other.txt")


def test_open_refuses_to_start_empty_over_a_journal(tmp_path):
    path = tmp_path / "model.txt"
    m = TrafficabilityModel.open(path, queue_size=8)
    m.add(*sample(0))
    m.close()
    path.unlink()  # the file is lost, the journal is not
    with pytest.raises(ModelFileError, match="journal"):
        TrafficabilityModel.open(path, queue_size=8)
    assert (tmp_path / "model.txt.journal").stat().st_size > 0


def test_damaged_journal_refused_torn_line_ignored(tmp_path):
    path = tmp_path / "model.txt"
    m = TrafficabilityModel.open(path, queue_size=8)
    for i in range(10):
        m.add(*sample(i))
    m.close()
    jpath = tmp_path / "model.txt.journal"
    good = jpath.read_bytes()
    jpath.write_bytes(good + b"11 add sand 3.0 0.1")  # a write cut off by a crash
    back = TrafficabilityModel.load(path)
    assert back.seq_ == 10
    back.add(*sample(10))  # appends cleanly after the dropped fragment
    back.close()
    assert TrafficabilityModel.load(path, bind=False).seq_ == 11
    lines = jpath.read_bytes().split(b"\n")
    lines[3] = lines[3].replace(b"add", b"adx")
    jpath.write_bytes(b"\n".join(lines))
    with pytest.raises(ModelFileError, match=r"journal:4: .*damaged"):
        TrafficabilityModel.load(path)


def _child(mode, path, conn=None):
    """Runs in a forked subprocess: adds samples and dies by SIGKILL."""
    from asas_torch.traffic import persistence

    m = TrafficabilityModel.open(path, queue_size=8, journal_fsync=False)
    if mode == "loop":
        i = 0
        while True:
            m.add(*sample(i))
            i += 1
            conn.send(m.seq_)
            if i % 3 == 0:
                m.save(path)
    for i in range(50):
        m.add(*sample(i))

    def die(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGKILL)

    if mode == "before_rename":
        persistence.os.replace = die  # killed after the temp file, before the rename
    elif mode == "mid_write":
        persistence.os.fsync = die  # killed while the temp file is being written
    m.save(path)


ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
needs_fork = pytest.mark.skipif(ctx is None, reason="needs the fork start method")


@needs_fork
@pytest.mark.parametrize("mode", ["before_rename", "mid_write"])
def test_sigkill_during_save(tmp_path, mode):
    path = tmp_path / "model.txt"
    proc = ctx.Process(target=_child, args=(mode, path))
    proc.start()
    proc.join(60)
    assert proc.exitcode == -signal.SIGKILL
    # the temporary file of the interrupted save (asas_torch.atomic.temp_path) is left, the model intact
    assert any(p.name.startswith(".model.txt.") and p.name.endswith(".tmp") for p in tmp_path.iterdir())
    back = TrafficabilityModel.load(path, bind=False)
    assert back.seq_ == 50
    assert_same(back, reference(50))


@needs_fork
def test_sigkill_at_a_random_moment(tmp_path):
    path = tmp_path / "model.txt"
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=("loop", path, send))
    proc.start()
    last = 0
    try:
        while last < 150:
            if not recv.poll(30):
                break
            last = recv.recv()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(60)
    assert proc.exitcode == -signal.SIGKILL and last >= 150
    back = TrafficabilityModel.load(path, bind=False)
    assert back.seq_ >= last  # every sample accepted before the kill is there
    assert_same(back, reference(back.seq_))
