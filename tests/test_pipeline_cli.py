"""``asas drive``: a simulated drive replayed from files."""

import csv
import warnings

import numpy as np
import pytest

from asas_torch.cli import main
from asas_torch.config import Config
from asas_torch.demo.drive import make_drive
from asas_torch.pipeline.drive import DriveLogWarning
from _libraries import small_library

CLASSES = ["sand", "bedrock", "gravel"]


def _small_library(cfg, path):
    return small_library(cfg).save(path)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("drive")
    cfg = Config()
    images, log, approvals = make_drive(root / "input", cfg, seed=1, n_frames=3, size=300, readings_per_frame=5)
    lib = _small_library(cfg, root / "lib.pt")
    return root, images, log, approvals, lib


def _read(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_drive_command_writes_report_tables_and_model(drive, capsys):
    root, images, log, approvals, lib = drive
    out = root / "out"
    rc = main(["drive", "--images", str(images), "--log", str(log), "--out", str(out), "--library", str(lib),
               "--approvals", str(approvals), "--set", "classifier.k=5"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "3 frames, 15 samples learned, 0 log rows not used" in printed
    assert f"report: {(out / 'report.html').resolve()}" in printed
    cells = _read(out / "cells.csv")
    assert len(cells) == 3 * 3 * 6  # 300x300 frames: 180 rows below the far field -> 3 x 6 cells each
    assert {r["terrain"] for r in cells if int(r["col"]) < 3} == {"sand"}
    assert {r["terrain"] for r in cells if int(r["col"]) >= 3} == {"gravel"}
    assert len(_read(out / "big_grid.csv")) == 3 * 9
    history = _read(out / "history.csv")
    assert len(history) == 15 and history[0]["terrain"] in ("sand", "gravel")
    from asas_torch.traffic import TrafficabilityModel

    model = TrafficabilityModel.load(out / "traffic_model.txt", bind=False)
    assert model.thresholds("sand") == (int(history[-1]["sand_l2m"]), int(history[-1]["sand_m2h"]))
    assert model.thresholds("sand")[0] == 6  # the sled readings at 6.0-6.4 degrees moved L2M from 19
    # slope from the slope map (frame 0) and from the depth map (frame 1, a plane rising 6.2 degrees)
    frame1 = [float(r["slope"]) for r in cells if r["image"] == "frame_001"]
    np.testing.assert_allclose(frame1, 6.2, atol=1e-3)
    assert (out / "config.yaml").read_text().count("k: 5") == 1
    assert "cells approved into the library</th><td>3" in (out / "report.html").read_text()


def test_missing_slope_is_a_one_line_error(drive, tmp_path, capsys):
    root, images, log, approvals, lib = drive
    bare = tmp_path / "frames"
    bare.mkdir()
    (bare / "frame_000.png").write_bytes((images / "frame_000.png").read_bytes())
    rc = main(["drive", "--images", str(bare), "--log", str(log), "--out", str(tmp_path / "o"), "--library", str(lib)])
    err = capsys.readouterr().err
    assert rc == 2 and "frame_000.png: no slope for this frame" in err


def test_slope_map_of_another_size_names_the_frame(drive, tmp_path, capsys):
    root, images, log, approvals, lib = drive
    bad = tmp_path / "frames"
    bad.mkdir()
    (bad / "frame_000.png").write_bytes((images / "frame_000.png").read_bytes())
    np.save(bad / "frame_000.slope.npy", np.zeros((300, 200), np.float32))
    rc = main(["drive", "--images", str(bad), "--log", str(log), "--out", str(tmp_path / "o"), "--library", str(lib)])
    err = capsys.readouterr().err
    assert rc == 2 and "slope map of frame_000: shape (300, 200) does not match the image's (300, 300)" in err


def test_single_slope_and_log_rows_for_unseen_frames(drive, tmp_path, capsys):
    root, images, log, approvals, lib = drive
    one = tmp_path / "frames"
    one.mkdir()
    (one / "frame_000.png").write_bytes((images / "frame_000.png").read_bytes())
    with warnings.catch_warnings():
        warnings.simplefilter("always", DriveLogWarning)
        rc = main(["drive", "--images", str(one), "--log", str(log), "--out", str(tmp_path / "o"),
                   "--library", str(lib), "--slope", "3.5"])
    assert rc == 0
    # one line per row on stderr, naming the file and line
    never = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("asas drive: warning:")]
    assert len(never) == 10
    assert "drive_log.csv: line 7: cell (frame_001, row 2" in never[0] and "image 'frame_001' was never seen" in never[0]
    unjoined = _read(tmp_path / "o" / "unjoined.csv")
    assert len(unjoined) == 10 and {r["image"] for r in unjoined} == {"frame_001", "frame_002"}
    assert all("never seen" in r["reason"] for r in unjoined)
    assert {float(r["slope"]) for r in _read(tmp_path / "o" / "cells.csv")} == {3.5}
