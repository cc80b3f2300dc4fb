"""Named errors at the command line (docs/reliability.md): every expected
failure is one line ``asas CMD: error: ...`` and exit 2, before any work;
a closed stdout is quiet (exit 141); only bugs show a traceback."""

from __future__ import annotations

import csv
import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

from asas_torch.cli import EXIT_BROKEN_PIPE, main
from asas_torch.traffic import TrafficabilityModel

ROOT = Path(__file__).resolve().parents[1]


def _csv(path, rows, header=("time", "terrain", "pitch", "slip", "sinkage", "roughness")):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def _error(capsys, code, *needles):
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and "Traceback" not in err
    assert any(line.startswith("asas ") and ": error: " in line and all(n in line for n in needles) for line in lines), err
    return err


@pytest.mark.parametrize("argv", [
    ["eval", "--train", "nowhere", "--descriptor", "hog", "--out", "{file}"],
    ["traffic", "replay", "{log}", "--out", "{file}"],
    ["drive", "--images", "nowhere", "--log", "{log}", "--out", "{file}"],
    ["demo", "--quick", "--out", "{file}"],
    ["traffic", "sled-test", "--out", "{file}"],
])
def test_out_naming_a_file_is_a_named_error(tmp_path, capsys, argv):
    file = tmp_path / "taken.txt"
    file.write_text("not a folder")
    log = _csv(tmp_path / "log.csv", [[0, "sand", 3.5, 0.1, 0, 0]])
    argv = [a.format(file=file, log=log) for a in argv]
    _error(capsys, main(argv), "--out", "taken.txt", "not a folder")
    assert file.read_text() == "not a folder"


def test_library_build_output_folder_is_a_named_error(tmp_path, capsys):
    _error(capsys, main(["library", "build", str(tmp_path), "-o", str(tmp_path)]), "is a folder")


@pytest.mark.parametrize("argv", [
    ["traffic", "ingest", "{log}", "--model", "{model}", "--queue-size", "100000000"],
    ["traffic", "replay", "{log}", "--queue-size", "100000000", "--out", "{out}"],
    ["traffic", "sled-test", "--queue-size", "100000000"],
])
def test_huge_queue_size_names_the_size_and_the_bytes(tmp_path, capsys, argv):
    log = _csv(tmp_path / "log.csv", [[0, "sand", 3.5, 0.1, 0, 0]])
    argv = [a.format(log=log, model=tmp_path / "m.txt", out=tmp_path / "out") for a in argv]
    _error(capsys, main(argv), "queue_size: 100,000,000 would need", "bytes")
    assert not (tmp_path / "m.txt").exists()


@pytest.mark.parametrize("setting, needle", [
    ("preprocess.cell_size=0", "preprocess.cell_size: 0 is not allowed"),
    ("preprocess.far_field_fraction=1.0", "preprocess.far_field_fraction: 1.0 is not allowed; expected a fraction in [0, 1)"),
    ("preprocess.far_field_fraction=-0.1", "preprocess.far_field_fraction"),
    ("classifier.k=0", "classifier.k"),
])
def test_invalid_config_values_stop_classify_before_any_work(tmp_path, capsys, setting, needle):
    out = tmp_path / "out"
    code = main(["classify", str(ROOT / "tests"), "--library", str(ROOT / "checkpoints" / "hog.pt"),
                 "--out", str(out), "--set", setting])
    _error(capsys, code, needle)
    assert not (out / "cells.csv").exists()


def test_terrain_names_are_names_everywhere(tmp_path, capsys):
    log = _csv(tmp_path / "log.csv", [[0, "sand", 3.5, 0.1, 0, 0]])
    out = tmp_path / "a" / "b" / "out"
    code = main(["traffic", "replay", str(log), "--out", str(out), "--set", "traffic.terrains=[sand, ../../../X]"])
    _error(capsys, code, "traffic.terrains")
    # A prior model file (checksum made to match) naming such a terrain.
    m = TrafficabilityModel(terrains=["sand", "X"], queue_size=4)
    m.save(tmp_path / "prior.txt", bind=False)
    text = (tmp_path / "prior.txt").read_text()
    body = text[: text.rindex("sha256 ")].replace("terrains sand X", "terrains sand ../../../X")
    (tmp_path / "prior.txt").write_text(body + f"sha256 {hashlib.sha256(body.encode()).hexdigest()}\n")
    code = main(["traffic", "replay", str(log), "--prior", str(tmp_path / "prior.txt"), "--out", str(out)])
    _error(capsys, code, "'../../../X' is not a valid terrain name")
    assert not list(tmp_path.glob("**/*X.png")) and not list(Path(tmp_path / "a").glob("*.png"))
    # In a log: a bad row, reported by line.
    bad = _csv(tmp_path / "bad.csv", [[0, "../../../X", 3.5, 0.1, 0, 0], [1, "sand", 3.5, 0.1, 0, 0]])
    assert main(["traffic", "ingest", str(bad), "--model", str(tmp_path / "m.txt")]) == 0
    assert "bad.csv:2: terrain: '../../../X' is not a valid terrain name" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not a valid terrain name"):
        TrafficabilityModel(queue_size=4).add_terrain("a/b")


def test_non_utf8_bytes_name_the_file_and_line(tmp_path, capsys):
    log = tmp_path / "log.csv"
    log.write_bytes(b"time,terrain,pitch,slip\n0,sand,3.5,0.1\n1,s\xffnd,3.5,0.1\n2,sand,4.5,0.2\n")
    assert main(["traffic", "ingest", str(log), "--model", str(tmp_path / "m.txt")]) == 0
    out = capsys.readouterr()
    assert "log.csv:3: the row is not UTF-8 text (byte 0xff)" in out.err and "stored 2 samples" in out.out
    cfg = tmp_path / "c.yaml"
    cfg.write_bytes(b"traffic:\n  queue_size: 20\n  terrains: [s\xe9nd]\n")
    code = main(["traffic", "replay", str(log), "--config", str(cfg), "--out", str(tmp_path / "o")])
    _error(capsys, code, "c.yaml:3: not UTF-8 text (byte 0xe9)")


def test_damaged_and_misplaced_files_are_named_errors(tmp_path, capsys):
    m = TrafficabilityModel(queue_size=4)
    m.save(tmp_path / "m.txt")
    m.close()
    journal = tmp_path / "m.txt.journal"
    journal.unlink()
    journal.mkdir()
    argv = ["traffic", "predict", "--model", str(tmp_path / "m.txt"), "--terrain", "sand", "--slope", "3"]
    _error(capsys, main(argv), "m.txt.journal", "not a file")
    journal.rmdir()
    _error(capsys, main(argv), "journal m.txt.journal is missing")
    _error(capsys, main(["traffic", "ingest", str(tmp_path), "--model", str(tmp_path / "n.txt")]), "is not a file")
    lib = tmp_path / "lib.pt"
    raw = bytearray((ROOT / "checkpoints" / "hog.pt").read_bytes())
    raw[len(raw) // 2] ^= 0x10
    lib.write_bytes(bytes(raw))
    _error(capsys, main(["library", "info", str(lib)]), "lib.pt", "damaged")


def test_a_closed_stdout_is_quiet(tmp_path):
    m = TrafficabilityModel(queue_size=4)
    m.save(tmp_path / "m.txt", bind=False)
    proc = subprocess.Popen(
        [sys.executable, "-m", "asas_torch", "traffic", "predict", "--model", str(tmp_path / "m.txt"),
         "--terrain", "sand", "--slope", "3"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
    )
    proc.stdout.close()  # like `asas ... | head` after head has exited
    err = proc.stderr.read().decode()
    assert proc.wait(120) == EXIT_BROKEN_PIPE
    assert err == ""
