"""Crash and concurrency test of ``asas traffic ingest`` (docs/reliability.md).

Kill trials: an ingest of a fresh drive log into one model file is SIGKILLed
at a random moment (uniform over 1.1 x its measured run time, so some runs
finish; the run time is re-measured on every full re-run, as load changes); then the model must load, hold that log's samples all or not at all,
and equal a reference built from exactly the logs the model records, in their
order. The same ingest is then re-run to completion and must store the rest
once (never a sample twice). Every few trials an already-ingested log is
ingested again and must store nothing.

Writer trials: two ingests of different logs start at once on one model;
both must succeed one after the other (the second waits for the lock), or
fail with the named lock error, never both "succeed" with one lost. Every
other writer trial SIGKILLs both at a random moment.

Counted: samples lost (a log whose ingest reported success, or that the model
records, missing samples), samples duplicated (a log recorded twice, or
model state that is not the reference), load errors.

Usage:
    python scripts/crash_test.py --trials 50 --writers 10
    python scripts/crash_test.py --trials 5 --writers 2 --subprocess   # the real `asas` executable
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_log(path: Path, rows: int, seed: int) -> Path:
    """A distinct simulated-looking log of ``rows`` rows."""
    import numpy as np

    from asas_torch.traffic.logs import write_log

    rng = np.random.default_rng(seed)
    terrains = np.array(["bedrock", "gravel", "sand"])[rng.integers(0, 3, rows)]
    pitch = rng.uniform(-2, 47, rows)  # some skipped by rule (negative, above 45)
    slip = np.clip(0.02 + pitch / 60 + rng.normal(0, 0.05, rows), -1, 1)
    cols = {
        "time": np.arange(rows, dtype=float) + seed * 1e6,
        "terrain": terrains,
        "pitch": pitch,
        "slip": slip,
        "sinkage": rng.uniform(0, 10, rows),
        "roughness": rng.uniform(0, 20, rows),
    }
    return write_log(path, cols)


class Runner:
    """Starts ``asas traffic ingest`` as a forked child (fast: torch is
    already imported) or as a real subprocess of the ``asas`` executable."""

    def __init__(self, use_subprocess: bool, queue_size: int):
        self.use_subprocess = use_subprocess
        self.queue_size = queue_size

    def argv(self, log: Path, model: Path) -> list[str]:
        return ["traffic", "ingest", str(log), "--model", str(model), "--queue-size", str(self.queue_size),
                "--lock-timeout", "60"]

    def start(self, log: Path, model: Path):
        if self.use_subprocess:
            return subprocess.Popen([sys.executable, "-m", "asas_torch", *self.argv(log, model)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
        pid = os.fork()
        if pid == 0:  # child
            code = 70
            try:
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, 1)
                from asas_torch.cli import main

                code = main(self.argv(log, model))
            finally:
                os._exit(code)
        return pid

    def kill(self, proc) -> None:
        try:
            if self.use_subprocess:
                proc.send_signal(signal.SIGKILL)
            else:
                os.kill(proc, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def wait(self, proc) -> int:
        """Exit code (negative: killed by that signal)."""
        if self.use_subprocess:
            proc.communicate()
            return proc.returncode
        deadline = time.monotonic() + 120  # a hung child is a failure, not a hung test
        while True:
            pid, status = os.waitpid(proc, os.WNOHANG)
            if pid:
                return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
            if time.monotonic() > deadline:
                os.kill(proc, signal.SIGKILL)
                os.waitpid(proc, 0)
                raise RuntimeError(f"ingest child {proc} did not finish in 120 s")
            time.sleep(0.01)


_REFERENCES: dict = {}


def reference_state(model_path: Path, logs: dict[str, Path], queue_size: int):
    """(ok, problems, model): the model at ``model_path`` checked against a
    fresh model given exactly the logs it records, in that order."""
    from asas_torch.traffic import TrafficabilityModel
    from asas_torch.traffic.ingest import ingest_log
    from asas_torch.traffic.persistence import model_to_text

    problems = []
    journal = model_path.with_name(model_path.name + ".journal")
    if not model_path.exists() and (not journal.exists() or journal.stat().st_size == 0):
        # Killed before the model file was first written: nothing was stored,
        # nothing reported (a missing file with a non-empty journal is a loss).
        return True, [], TrafficabilityModel(queue_size=queue_size)
    try:
        model = TrafficabilityModel.load(model_path, bind=False)
    except Exception as exc:  # noqa: BLE001 - any load failure is a finding
        return False, [f"load failed: {type(exc).__name__}: {exc}"], None
    shas = [r.sha256 for r in model.ingested_]
    if len(shas) != len(set(shas)):
        problems.append(f"a log recorded twice: {len(shas) - len(set(shas))} duplicate record(s)")
    # The reference grows with the model's records (they are only ever
    # appended), so it is built incrementally per model file.
    cached = _REFERENCES.get(model_path)
    if cached is None or shas[: len(cached[1])] != cached[1]:
        cached = (TrafficabilityModel(queue_size=queue_size), [])
    ref, applied = cached
    for sha in shas[len(applied):]:
        if sha not in logs:
            problems.append(f"unknown log record {sha[:12]}")
            continue
        ingest_log(ref, logs[sha])
        applied.append(sha)
    _REFERENCES[model_path] = (ref, applied)
    if model_to_text(model) != model_to_text(ref):
        problems.append("model state differs from the reference built from its recorded logs")
    return not problems, problems, model


def run_trials(workdir: Path, trials: int, writers: int, rows: int = 10000, seed: int = 0,
               use_subprocess: bool = False, queue_size: int = 20, verbose: bool = True) -> dict:
    """Run the kill and writer trials in ``workdir``; returns the counts.
    (Forked runs need ``torch.set_num_threads(1)`` in this process first.)"""
    import hashlib

    rng = random.Random(seed)
    runner = Runner(use_subprocess, queue_size)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    logs: dict[str, Path] = {}
    counter = [0]

    def new_log() -> Path:
        counter[0] += 1
        path = make_log(workdir / f"log{counter[0]:03d}.csv", rows, seed * 1000 + counter[0])
        logs[hashlib.sha256(path.read_bytes()).hexdigest()] = path
        return path

    def log_samples(path: Path) -> int:
        from asas_torch.traffic import TrafficabilityModel
        from asas_torch.traffic.ingest import ingest_log

        return ingest_log(TrafficabilityModel(queue_size=queue_size), path).accepted

    stats = {"kill_trials": 0, "killed_before_commit": 0, "killed_after_commit": 0, "finished_before_kill": 0,
             "writer_trials": 0, "writers_both_succeeded": 0, "writers_lock_error": 0, "writers_killed": 0,
             "samples_lost": 0, "samples_duplicated": 0, "state_mismatches": 0, "load_errors": 0, "problems": []}

    # Calibrate the kill window: the second of two full runs (the first
    # creates the model and warms this process's imports).
    model = workdir / "kill_model.txt"
    first, second = new_log(), new_log()
    assert runner.wait(runner.start(first, model)) == 0, "calibration ingest failed"
    reference_state(model, logs, queue_size)
    t0 = time.perf_counter()
    assert runner.wait(runner.start(second, model)) == 0, "calibration ingest failed"
    duration = time.perf_counter() - t0
    if verbose:
        print(f"one ingest of {rows:,} rows: {duration:.2f} s (kill window 0..{1.1 * duration:.2f} s)")
    expected_counts = {}

    def check(model_path: Path, what: str, must_have: list[Path]) -> None:
        ok, problems, m = reference_state(model_path, logs, queue_size)
        if m is None:
            stats["load_errors"] += 1
        recorded = {r.sha256: r for r in (m.ingested_ if m is not None else [])}
        for path in must_have:  # ingests that reported success
            sha = hashlib.sha256(path.read_bytes()).hexdigest()
            if sha not in recorded:
                stats["samples_lost"] += expected_counts.setdefault(sha, log_samples(path))
                problems.append(f"{path.name}: reported stored but not in the model")
        for sha, rec in recorded.items():
            want = expected_counts.setdefault(sha, log_samples(logs[sha]))
            if rec.samples < want:
                stats["samples_lost"] += want - rec.samples
                problems.append(f"{logs[sha].name}: {rec.samples} of {want} samples")
        if m is not None:
            shas = [r.sha256 for r in m.ingested_]
            for sha in set(shas):
                extra = shas.count(sha) - 1
                if extra:
                    stats["samples_duplicated"] += extra * expected_counts.setdefault(sha, log_samples(logs[sha]))
        if not ok:
            stats["state_mismatches"] += 1
        for p in problems:
            stats["problems"].append(f"{what}: {p}")

    done = [first, second]
    for trial in range(trials):
        log = new_log()
        proc = runner.start(log, model)
        time.sleep(rng.uniform(0, 1.1 * duration))
        runner.kill(proc)
        code = runner.wait(proc)
        stats["kill_trials"] += 1
        _, _, m = reference_state(model, logs, queue_size)
        sha = hashlib.sha256(log.read_bytes()).hexdigest()
        in_model = m is not None and any(r.sha256 == sha for r in m.ingested_)
        if code == 0:
            stats["finished_before_kill"] += 1
        elif in_model:
            stats["killed_after_commit"] += 1
        else:
            stats["killed_before_commit"] += 1
        check(model, f"kill trial {trial}", done + ([log] if code == 0 else []))
        # Re-run the same ingest to completion: it must take the log exactly once.
        t0 = time.perf_counter()
        assert runner.wait(runner.start(log, model)) == 0, f"re-run of kill trial {trial} failed"
        if not in_model:  # a full run: keep the kill window at the run time the machine gives now
            duration = 0.5 * duration + 0.5 * (time.perf_counter() - t0)
        done.append(log)
        if trial % 5 == 4:  # an old log again: stores nothing
            assert runner.wait(runner.start(rng.choice(done[:-1]), model)) == 0
        check(model, f"kill trial {trial} re-run", done)
        if verbose:
            print(f"kill trial {trial + 1}/{trials}: exit {code}, batch {'in' if in_model else 'absent'}; "
                  f"lost {stats['samples_lost']}, duplicated {stats['samples_duplicated']}")

    for trial in range(writers):
        model = workdir / f"writers_model_{trial}.txt"
        a, b = new_log(), new_log()
        pa, pb = runner.start(a, model), runner.start(b, model)
        kill = trial % 2 == 1
        if kill:
            time.sleep(rng.uniform(0, 1.5 * duration))
            runner.kill(pa)
            runner.kill(pb)
        ca, cb = runner.wait(pa), runner.wait(pb)
        stats["writer_trials"] += 1
        if kill:
            stats["writers_killed"] += 1
        elif ca == 0 and cb == 0:
            stats["writers_both_succeeded"] += 1
        elif 2 in (ca, cb):
            stats["writers_lock_error"] += 1
        succeeded = [p for p, c in ((a, ca), (b, cb)) if c == 0]
        check(model, f"writer trial {trial}", succeeded)
        if verbose:
            print(f"writer trial {trial + 1}/{writers}: exits {ca}, {cb}{' (killed)' if kill else ''}; "
                  f"lost {stats['samples_lost']}, duplicated {stats['samples_duplicated']}")
    return stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=50, help="kill trials (default 50)")
    ap.add_argument("--writers", type=int, default=10, help="two-writer trials (default 10)")
    ap.add_argument("--rows", type=int, default=10000, help="rows per log (default 10,000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--subprocess", action="store_true", help="run the real `asas` executable (slower) instead of forks")
    ap.add_argument("--workdir", help="keep the files here (default: a temporary folder)")
    args = ap.parse_args(argv)
    if not args.subprocess and not hasattr(os, "fork"):
        print("crash_test: needs fork; use --subprocess", file=sys.stderr)
        return 2
    import torch

    # Imported before forking, so each child starts fast; one thread, because
    # a forked child cannot use an OpenMP pool its parent started (it hangs).
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.workdir) if args.workdir else Path(tmp)
        t0 = time.perf_counter()
        stats = run_trials(work, args.trials, args.writers, args.rows, args.seed, args.subprocess)
        stats["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(stats, indent=2))
    bad = (stats["samples_lost"] or stats["samples_duplicated"] or stats["state_mismatches"] or stats["load_errors"]
           or stats["problems"])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
