"""Online learning while driving: drive-log reading, the join to the terrain
seen earlier, training the trafficability model, replay, bad input."""

import warnings

import numpy as np
import pytest
import torch

from asas_torch.config import Config
from asas_torch.data.synthetic import generate_split_scene
from asas_torch.pipeline.drive import (
    DriveLearner,
    DriveLogError,
    DriveLogWarning,
    DriveRow,
    Frame,
    read_drive_log,
    replay_drive,
    write_drive_log,
)
from asas_torch.pipeline.adapters import FunctionClassifier
from asas_torch.pipeline.step import RoverStep
from asas_torch.traffic import TrafficabilityModel
from asas_torch.traffic.logs import LogError, read_log
from asas_torch.traffic.simulate import lafarge_log, simulate_samples

CLASSES = ["sand", "bedrock", "gravel"]
H, W = 300, 400  # a 3 x 8 grid of 50-pixel cells below the far field


def gradient_classifier(cells, intensities):
    gy, gx = torch.gradient(cells[:, 0], dim=(1, 2))
    energy = torch.hypot(gx, gy).mean(dim=(1, 2))
    return torch.where(energy > 0.045, 2, 0), torch.clamp((energy - 0.045).abs() / 0.02, max=1.0)


@pytest.fixture(scope="module")
def scenes():
    sand = generate_split_scene("sand", "sand", seed=11, height=H, width=W)[0]
    split = generate_split_scene("sand", "gravel", seed=12, height=H, width=W)[0]
    return sand, split


def _prior(queue_size=20):
    """The simulated "Lafarge" prior (sand L2M 19, M2H 21 with N = 20)."""
    model = TrafficabilityModel(queue_size=queue_size)
    model.add_many(lafarge_log())
    return model


def _rover(model):
    return RoverStep(FunctionClassifier(gradient_classifier, CLASSES), model, Config())


def _write(tmp_path, text, name="log.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


class TestReadLog:
    def test_reads_rows_with_line_numbers(self, tmp_path):
        path = _write(tmp_path, "time,pitch,slip,sinkage,roughness,image,row,col\n"
                                "1.0,5.5,0.05,3,1,f0.png,2,1\n2.0,6.5,0.30,,,f0,2,2\n")
        rows, issues, rejected = read_drive_log(path)
        assert [r.line for r in rows] == [2, 3] and issues == [] and rejected == []
        assert rows[0].image == "f0" and rows[1].image == "f0"  # file name or stem
        assert rows[1].sinkage == 0.0 and rows[1].slip == pytest.approx(0.30)

    def test_missing_column_names_the_file_and_column(self, tmp_path):
        path = _write(tmp_path, "time,slip,image,row,col\n1,0.1,f0,0,0\n")
        with pytest.raises(DriveLogError, match=r"log\.csv: missing column\(s\) pitch"):
            read_drive_log(path)

    def test_bad_value_warns_naming_the_line_and_keeps_the_row(self, tmp_path):
        path = _write(tmp_path, "time,pitch,slip,image,row,col\n1,5,0.1,f0,0,0\n2,five,0.1,f0,0,1\n3,5,0.2,f0,0,2\n")
        with pytest.warns(DriveLogWarning, match=r"line 3: pitch: 'five' is not a number"):
            rows, issues, rejected = read_drive_log(path)
        assert [r.line for r in rows] == [2, 4]
        assert len(rejected) == 1 and rejected[0]["line"] == 3 and rejected[0]["pitch"] == "five"

    def test_out_of_time_order_warns_and_sorts_nothing_lost(self, tmp_path):
        path = _write(tmp_path, "time,pitch,slip,x,y\n1,5,0.1,0,0\n3,5,0.1,0,0\n2,5,0.1,0,0\n4,5,0.1,0,0\n")
        with pytest.warns(DriveLogWarning, match=r"line 4: time 2 is earlier than 3 at line 3"):
            rows, issues, _ = read_drive_log(path)
        assert [r.time for r in rows] == [1, 2, 3, 4]
        assert [r.line for r in rows] == [2, 4, 3, 5]
        assert len(issues) == 1

    def test_round_trip_through_write(self, tmp_path):
        rows = [DriveRow(line=1, time=0.5, pitch=3.0, slip=0.1, image="a", row=1, col=2)]
        path = write_drive_log(tmp_path / "w.csv", rows)
        back, _, _ = read_drive_log(path)
        assert (back[0].time, back[0].image, back[0].row, back[0].col, back[0].slip) == (0.5, "a", 1, 2, 0.1)


    def test_drive_and_slip_logs_share_one_set_of_row_rules(self, tmp_path):
        # The same readings as a slip log (asas traffic) and as a drive log
        # (asas drive): the same rows are refused, for the same reason.
        readings = ["1,5,0.1,2,1", "2,five,0.1,2,1", "3,5,1.5,2,1", "4,5,0.1,-1,1", "5,5,0.1,2,inf",
                    "6,5,0.1,,", "7,,0.1,2,1"]
        slip = _write(tmp_path, "time,pitch,slip,sinkage,roughness,terrain\n"
                      + "".join(f"{r},sand\n" for r in readings), "slip.csv")
        drive = _write(tmp_path, "time,pitch,slip,sinkage,roughness,x,y\n"
                       + "".join(f"{r},0,0\n" for r in readings), "drive.csv")
        log = read_log(slip)
        rows, issues, rejected = read_drive_log(drive, warn=False)
        slip_reasons = {int(e.split(":")[1]): e.split(":", 2)[2].strip() for e in log.errors}
        drive_reasons = {r["line"]: r["reason"] for r in rejected}
        assert slip_reasons == drive_reasons
        assert sorted(drive_reasons) == [3, 4, 5, 6, 8]
        assert drive_reasons[4].startswith("slip: 1.5 is outside -1..1")
        assert drive_reasons[5].startswith("sinkage: -1.0 is negative")
        assert [r.line for r in rows] == log.lines.tolist() == [2, 7]
        assert [(r.pitch, r.slip, r.sinkage, r.roughness) for r in rows] == list(
            zip(log.pitch, log.slip, log.sinkage, log.roughness))
        assert len(issues) == 5 and all("drive.csv: line " in m for m in issues)

    def test_a_row_that_is_not_utf8_is_a_bad_row(self, tmp_path):
        path = tmp_path / "log.csv"
        path.write_bytes(b"time,pitch,slip,x,y\n1,5,0.1,0,0\n2,5\xff,0.1,0,0\n3,5,0.2,0,0\n")
        rows, _, rejected = read_drive_log(path, warn=False)
        assert [r.line for r in rows] == [2, 4]
        assert rejected[0]["line"] == 3 and "not UTF-8 text (byte 0xff)" in rejected[0]["reason"]

    def test_one_error_type_names_the_file(self, tmp_path):
        assert DriveLogError is LogError
        with pytest.raises(LogError, match="is not a file"):
            read_drive_log(tmp_path)
        with pytest.raises(LogError, match=r"empty\.csv: empty log"):
            read_drive_log(_write(tmp_path, "", "empty.csv"))
        with pytest.raises(LogError, match="no place columns"):
            read_drive_log(_write(tmp_path, "time,pitch,slip,image\n1,2,0.1,f0\n", "noplace.csv"))
        with pytest.raises(FileNotFoundError, match="nothere"):
            read_drive_log(tmp_path / "nothere.csv")


class TestJoin:
    def test_cell_join_and_never_seen_rows(self, scenes):
        model = _prior()
        learner = DriveLearner(model)
        result = _rover(model)(scenes[1], slope=5.0, name="f0")
        learner.observe(result, 0)
        before = model.n_samples()
        rows = [
            DriveRow(line=2, time=1, pitch=8.2, slip=0.11, image="f0", row=2, col=1),  # sand
            DriveRow(line=3, time=2, pitch=8.4, slip=0.12, image="f0", row=2, col=6),  # gravel
            DriveRow(line=4, time=3, pitch=8.6, slip=0.1, image="f9", row=0, col=0),  # never seen
            DriveRow(line=5, time=4, pitch=8.6, slip=0.1, image="f0", row=7, col=0),  # outside the grid
        ]
        with pytest.warns(DriveLogWarning) as rec:
            used = learner.feed(rows)
        messages = [str(w.message) for w in rec]
        assert used == 2
        assert any("line 4" in m and "image 'f9' was never seen" in m for m in messages)
        assert any("line 5" in m and "outside image 'f0'" in m for m in messages)
        assert [p.terrain for _, p in learner.joined] == ["sand", "gravel"]
        assert [u["line"] for u in learner.unjoined] == [4, 5]  # nothing lost
        assert model.n_samples() == before  # full queues: each new sample pushed out the oldest
        assert float(model.queue("sand", 8)[-1]) == 0.11 and float(model.queue("gravel", 8)[-1]) == 0.12

    def test_position_join_within_tolerance(self, scenes):
        model = _prior()
        learner = DriveLearner(model, tolerance=0.3)
        result = _rover(model)(scenes[1], slope=5.0, name="f0")
        # cell (r, c) centre at x = c * 0.5 m, y = 3 - r (metres ahead)
        pos = np.stack(np.meshgrid(np.arange(8) * 0.5, 3.0 - np.arange(3), indexing="xy"), -1)
        learner.observe(result, 0, positions=pos)
        rows = [DriveRow(line=2, time=1, pitch=4.0, slip=0.05, x=3.4, y=2.1),  # near cell (1, 7): gravel
                DriveRow(line=3, time=2, pitch=4.0, slip=0.05, x=0.1, y=2.9),  # near (0, 0): sand
                DriveRow(line=4, time=3, pitch=4.0, slip=0.05, x=9.0, y=9.0)]  # far from everything
        with pytest.warns(DriveLogWarning, match=r"line 4: position \(9, 9\) never seen: the nearest place seen is"):
            learner.feed(rows)
        assert [(p.terrain, p.row, p.col) for _, p in learner.joined] == [("gravel", 1, 7), ("sand", 0, 0)]

    def test_refused_sample_is_kept_naming_the_row(self, scenes):
        model = _prior()
        learner = DriveLearner(model)
        learner.observe(_rover(model)(scenes[0], slope=5.0, name="f0"), 0)
        before = model.n_samples()
        with pytest.warns(DriveLogWarning, match=r"line 7: the trafficability model refused the sample: slip"):
            learner.feed([DriveRow(line=7, time=1, pitch=5.0, slip=1.5, image="f0", row=0, col=0)])
        assert model.n_samples() == before and learner.unjoined[0]["line"] == 7

    def test_approve_adds_cells_to_the_fifo_library(self, scenes):
        class Library:
            def __init__(self):
                self.added = []

            def add(self, cells, labels):
                self.added.append((cells.clone(), list(labels)))

        lib = Library()
        model = _prior()
        learner = DriveLearner(model, library=lib)
        result = _rover(model)(scenes[1], slope=5.0, name="f0")
        n = learner.approve(result, [0, 2], [1, 6], [None, "bedrock"])
        assert n == 2 and learner.approved == 2 and lib.added[0][1] == ["sand", "bedrock"]
        # grid (0, 1) and (2, 6) are cells 1 and 2 * 8 + 6 = 22 of the row-major batch
        torch.testing.assert_close(lib.added[0][0], result.cells.cells[[1, 22]])
        with pytest.raises(ValueError, match=r"cell \(row 5, col 0\) is not in the grid"):
            learner.approve(result, [5], [0])


def _sand_drive(n_frames=4, per_frame=8, seed=0):
    """Rising slope on sand with a sled (slip above 20 %), 8 readings per frame
    over the cells of that frame's bottom row."""
    rng = np.random.default_rng(seed)
    rows, t = [], 0.0
    for k in range(n_frames):
        pitch = 4.0 + 1.5 * k + rng.uniform(0, 1.0, per_frame)
        sim = simulate_samples("sand", pitch, rng, drawbar_ratio=0.3)
        for j in range(per_frame):
            t += 1.0
            rows.append(DriveRow(line=len(rows) + 2, time=t, pitch=float(pitch[j]), slip=float(sim["slip"][j]),
                                 sinkage=float(sim["sinkage"][j]), roughness=float(sim["roughness"][j]),
                                 image=f"f{k}", row=2, col=j))
    return rows


def test_drive_over_sand_moves_thresholds_as_the_model_alone_would(scenes, tmp_path):
    rows = _sand_drive()
    frames = [Frame(f"f{k}.png", scenes[0], {"slope": 4.0 + 1.5 * k}) for k in range(4)]
    driven = _prior()
    alone = _prior()
    prior_l2m, prior_m2h = alone.thresholds("sand")
    learner = DriveLearner(driven)
    seen = []
    result = replay_drive(frames, rows, _rover(driven), learner,
                          on_step=lambda k, res, lr: seen.append((k, len(lr.joined), res.risk.big_risk_level.copy())))
    expected_hist = []
    for r in rows:
        alone.add("sand", r.pitch, r.slip, sinkage=r.sinkage, roughness=r.roughness)
        expected_hist.append(alone.thresholds("sand"))
    assert result.n_trained == len(rows) and learner.unjoined == []
    assert [(h["l2m"], h["m2h"]) for h in learner.history] == expected_hist
    assert [(h["sand_l2m"], h["sand_m2h"]) for h in learner.history] == expected_hist
    assert driven.thresholds("sand") == alone.thresholds("sand")
    got, want = driven.table("sand"), alone.table("sand")
    for key in want:  # NaN where a bin has no data: compare arrays, NaN equal to NaN
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]), err_msg=key)
    # the sled readings must actually move the thresholds down
    assert (prior_l2m, prior_m2h) == (19, 21)
    assert driven.thresholds("sand")[0] < 19
    # frame k's rows are learned right after frame k: 8, 16, 24, 32 samples
    assert [s[1] for s in seen] == [8, 16, 24, 32]
    # the next frame's risk uses what was learned: at least as risky as before
    order = {"low": 0, "medium": 1, "high": 2, "no data": 3}
    assert order[seen[-1][2][2, 1]] >= order[seen[0][2][2, 1]]


def test_replay_of_an_out_of_order_log_file_loses_nothing(scenes, tmp_path):
    rows = _sand_drive(n_frames=2, per_frame=4)
    shuffled = [rows[0], rows[2], rows[1]] + rows[3:]
    path = write_drive_log(tmp_path / "drive.csv", shuffled)
    with pytest.warns(DriveLogWarning, match="line 4: time 2 is earlier than 3"):
        back, issues, rejected = read_drive_log(path)
    model = _prior()
    learner = DriveLearner(model)
    frames = [Frame(f"f{k}", scenes[0], {"slope": 5.0}) for k in range(2)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the replay itself must not warn
        replay_drive(frames, back, _rover(model), learner)
    assert len(learner.joined) == len(rows) and not rejected
    assert [h["time"] for h in learner.history] == sorted(r.time for r in rows)


def test_approvals_for_unknown_frames_or_cells_warn_and_the_drive_goes_on(scenes):
    class Library:
        added = 0

        def add(self, cells, labels):
            Library.added += len(labels)

    model = _prior()
    learner = DriveLearner(model, library=Library())
    frames = [Frame("f0", scenes[1], {"slope": 5.0})]
    approvals = {"f0": [(0, 0, None), (9, 9, None)], "nope": [(0, 0, None)]}
    with pytest.warns(DriveLogWarning) as rec:
        result = replay_drive(frames, [], _rover(model), learner, approvals=approvals)
    messages = [str(w.message) for w in rec]
    assert any("approvals for nope: no frame of the drive has this name" in m for m in messages)
    assert any("approvals for f0: approve f0: cell (row 9, col 9) is not in the grid" in m for m in messages)
    assert len(result.steps) == 1 and Library.added == 0  # the bad batch is refused whole
