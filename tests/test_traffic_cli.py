"""``asas traffic`` subcommands."""

import csv

import numpy as np
import pytest

from asas_torch.cli import main
from asas_torch.traffic import TrafficabilityModel


def write_csv(path, rows):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time", "terrain", "pitch", "slip", "sinkage", "roughness"])
        w.writerows(rows)
    return path


def test_ingest_reports_bad_rows_and_keeps_good(tmp_path, capsys):
    rows = [[i, "sand", 12.3, 0.1 + 0.01 * i, 2.0, 3.0] for i in range(6)]
    rows[2] = [2, "sand", "abc", 0.1, 2.0, 3.0]  # line 4 of the file
    rows[4] = [4, "mud", 12.3, 0.1, 2.0, 3.0]  # line 6
    rows.append([6, "gravel", 5.0, 1.7, 0.0, 0.0])  # line 8: slip out of range
    log = write_csv(tmp_path / "log.csv", rows)
    model = tmp_path / "m.txt"
    assert main(["traffic", "ingest", str(log), "--model", str(model), "--queue-size", "8"]) == 0
    out = capsys.readouterr()
    assert "log.csv:4: pitch: 'abc' is not a number" in out.err
    assert "log.csv:6: terrain: 'mud'" in out.err
    assert "log.csv:8: slip" in out.err
    assert "stored 4 samples" in out.out
    m = TrafficabilityModel.load(model, bind=False)
    assert m.queue("sand", 12).tolist() == pytest.approx([0.1, 0.11, 0.13, 0.15])
    assert m.queue_size == 8
    # Ingesting the same log again stores nothing twice (the model records it) ...
    assert main(["traffic", "ingest", str(log), "--model", str(model)]) == 0
    assert "stored 0 samples" in capsys.readouterr().out
    assert TrafficabilityModel.load(model, bind=False).predict("sand", 12).samples == 4
    # ... and another log appends to the same model.
    log2 = write_csv(tmp_path / "log2.csv", [[i, "sand", 12.3, 0.2 + 0.01 * i, 2.0, 3.0] for i in range(4)])
    assert main(["traffic", "ingest", str(log2), "--model", str(model)]) == 0
    assert TrafficabilityModel.load(model, bind=False).predict("sand", 12).samples == 8


def test_predict(tmp_path, capsys):
    m = TrafficabilityModel(queue_size=4)
    for s in (0.05, 0.3, 0.1, 0.15):
        m.add("sand", 12.5, s)
    m.save(tmp_path / "m.txt")
    m.close()
    assert main(["traffic", "predict", "--model", str(tmp_path / "m.txt"), "--terrain", "sand", "--slope", "12"]) == 0
    out = capsys.readouterr().out
    assert "risk medium (data)" in out and "expected slip 15.0%" in out and "1/4 over 20%" in out
    assert main(["traffic", "predict", "--model", str(tmp_path / "m.txt"), "--terrain", "mud", "--slope", "3"]) == 2
    assert "terrain: 'mud'" in capsys.readouterr().err


def test_damaged_model_is_an_error(tmp_path, capsys):
    (tmp_path / "m.txt").write_text("ASAS-TRAFFIC-MODEL 1\nqueue_size 20\n")
    code = main(["traffic", "predict", "--model", str(tmp_path / "m.txt"), "--terrain", "sand", "--slope", "3"])
    assert code == 2 and "m.txt: truncated" in capsys.readouterr().err


def test_replay_writes_csv_and_plots(tmp_path, capsys):
    prior = write_csv(tmp_path / "prior.csv", [[i, "sand", i % 7 + 0.5, 0.05, 0, 0] for i in range(56)])
    log = write_csv(tmp_path / "log.csv", [[100 + i, "sand", 6.2, 0.3, 0, 0] for i in range(8)])
    out = tmp_path / "out"
    assert main(["traffic", "replay", str(log), "--prior", str(prior), "--queue-size", "8", "--out", str(out)]) == 0
    with open(out / "thresholds.csv") as fh:
        hist = list(csv.DictReader(fh))
    assert len(hist) == 8
    # 1 of 8 over 20 % = 12.5 % >= 5 %: medium at 6 from the first reading;
    # 6 of 8 = 75 % >= 65 %: high at the 6th (5/8 = 62.5 % is not).
    assert [h["sand_l2m"] for h in hist] == ["6"] * 8
    assert [h["sand_m2h"] for h in hist] == ["7"] * 5 + ["6"] * 3
    for name in ("thresholds_sand.png", "slip_vs_slope_sand.png", "model.txt"):
        assert (out / name).stat().st_size > 1000
    assert "sand: L2M 7 -> 6, M2H 7 -> 6" in capsys.readouterr().out
    assert TrafficabilityModel.load(out / "model.txt", bind=False).predict("sand", 3).risk_level == "low"


def test_sled_test_cli(tmp_path, capsys):
    assert main(["traffic", "sled-test", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "prior thresholds L2M 19, M2H 21" in out
    assert "reading  1 at 5:14" in out and "L2M 19 -> 6" in out
    assert "reading 13 at" in out and "M2H 21 -> 6" in out
    assert (tmp_path / "sled_slip_vs_slope.png").exists()


def test_simulate_then_ingest_roundtrip(tmp_path):
    log = tmp_path / "csa.csv"
    assert main(["traffic", "simulate", "--site", "csa", "--out", str(log)]) == 0
    from asas_torch.traffic.logs import read_log
    from asas_torch.traffic.simulate import csa_log

    back, ref = read_log(log), csa_log(1)
    assert back.errors == [] and len(back) == len(ref["pitch"])
    np.testing.assert_array_equal(back.slip, ref["slip"])
    np.testing.assert_array_equal(back.pitch, ref["pitch"])
