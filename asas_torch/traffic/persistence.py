"""Persistence of the trafficability model: a checksummed text file plus an
append-only sample journal (thesis 4.3.2; SPEC.md section 2).

The model file is human-readable, one line per queue as in the thesis
(``q <terrain> <bin> <metric> <values oldest first>``), with a version header
and a SHA-256 checksum line at the end. It is written atomically: a temporary
file in the same folder, fsync, rename over the old file, fsync of the
folder. Every operation accepted after a save (samples, HSD decisions, new
terrains, queue-size changes) is appended to ``<file>.journal`` with its
sequence number and a CRC-32 before it changes the model; loading replays the
journal entries newer than the file's ``seq``. So a crash at any moment, also
in the middle of a save, loses nothing that was accepted. A damaged file is
refused with :class:`ModelFileError` naming it; it is never replaced by an
empty model.

A batch (``TrafficabilityModel.add_many``) is
journaled as one unit: a ``begin`` line (with the identity of the log it
came from, if any), its operations, and a ``commit`` line, written and
fsynced together before the model changes. Loading applies only committed
batches, so after a crash at any byte the model holds all of a batch or none
of it. Logs taken are recorded (``ingested`` lines: SHA-256 and length of the
bytes read, lines, samples), so ingesting the same log again never counts a
sample twice. A writer holds ``<file>.lock`` (:mod:`filelock`) from open to
close; a second writer waits ``lock_timeout`` seconds, then gets
:class:`ModelLockedError`.

This module reads and writes only a :class:`~asas_torch.traffic.state.ModelState`
(the model's exported state) and holds a file's binding (:class:`ModelFile`:
writer lock and journal); it never imports the model. The journal's lines
are in :mod:`asas_torch.traffic.journal`.
"""

from __future__ import annotations

import ast
import hashlib
import os
from pathlib import Path
from typing import Any, Callable

import torch

from asas_torch.atomic import atomic_write_bytes
from asas_torch.traffic.checks import check_options, check_queue_size, check_terrains
from asas_torch.traffic.errors import ModelFileError, ModelLockedError
from asas_torch.traffic.hsd import HSDState
from asas_torch.traffic.journal import Journal, JournalBatch, committed, parse_log_record, read_journal
from asas_torch.traffic.queues import METRICS, N_BINS
from asas_torch.traffic.state import LogRecord, ModelState

__all__ = [
    "ModelFileError",
    "ModelLockedError",
    "LogRecord",
    "MAGIC",
    "VERSION",
    "LOCK_TIMEOUT",
    "state_to_text",
    "state_from_text",
    "model_to_text",
    "ModelFile",
    "save_state",
    "load_file",
    "check_no_orphan_journal",
    "read_journal",
    "Journal",
    "lock_model",
]

MAGIC = "ASAS-TRAFFIC-MODEL"
#: 2: ``journal`` and ``ingested`` lines, batch framing in the journal.
VERSION = 2
READABLE_VERSIONS = (1, 2)
#: Seconds a second writer waits for a model file's lock.
LOCK_TIMEOUT = 30.0


def _journal_path(path: Path) -> Path:
    return path.with_name(path.name + ".journal")


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


def lock_model(path, timeout: float | None = None):
    """Take the writer's lock of model file ``path`` (``<path>.lock``).

    Returns the held :class:`filelock.FileLock`; raises
    :class:`ModelLockedError` naming the file after ``timeout`` seconds
    (default :data:`LOCK_TIMEOUT`; 0: do not wait).
    """
    import filelock

    path = Path(path)
    timeout = LOCK_TIMEOUT if timeout is None else float(timeout)
    if path.is_dir():
        raise ModelFileError(f"{path}: is a folder, not a trafficability model file")
    lock = filelock.FileLock(str(_lock_path(path)), timeout=timeout)
    try:
        lock.acquire()
    except filelock.Timeout:
        raise ModelLockedError(
            f"{path}: another process is writing this model (lock {_lock_path(path).name} held; "
            f"waited {timeout:g} s); try again when it has finished"
        ) from None
    return lock


# ---------------------------------------------------------------- text form
def state_to_text(state: ModelState, journal: bool = False) -> str:
    """The file text of a model's ``state`` (checksum line included);
    ``journal``: the file is bound to a journal (loading then requires it)."""
    lines = [
        f"{MAGIC} {VERSION}",
        "# ASAS-torch trafficability model: one line per queue, oldest sample first;",
        "# slip as a fraction, sinkage and roughness in mm; do not edit (checksummed).",
        f"queue_size {state.queue_size}",
        f"high_slip_detection {int(state.high_slip_detection)}",
    ]
    for key in sorted(state.options):
        lines.append(f"option {key} {state.options[key]!r}")
    lines.append("terrains " + " ".join(state.terrains))
    lines.append(f"seq {state.seq}")
    lines.append(f"journal {int(journal)}")
    for rec in state.ingested:
        lines.append("ingested " + " ".join(rec.fields()))
    for reason in sorted(state.skipped):
        lines.append(f"skipped {reason.replace(' ', '_')} {state.skipped[reason]}")
    windows, counts = state.windows.tolist(), state.counts.tolist()  # one conversion for all lines
    for t, name in enumerate(state.terrains):
        for b in range(N_BINS):
            n = counts[t][b]
            for m, metric in enumerate(METRICS):
                vals = " ".join(map(repr, windows[t][b][m][:n]))
                lines.append(f"q {name} {b} {metric} {vals}".rstrip())
    for name, st in zip(state.terrains, state.hsd):
        if st.active or st.detections:
            lines.append(
                f"hsd {name} {int(st.active)} {st.slope_bin if st.slope_bin is not None else -1} "
                f"{st.m} {st.p_value!r} {st.detections}"
            )
            for b, s, k, r in st.arrivals:
                lines.append(f"hsd_sample {name} {b} {s!r} {k!r} {r!r}")
    lines.append("end")
    body = "\n".join(lines) + "\n"
    digest = hashlib.sha256(body.encode()).hexdigest()
    return body + f"sha256 {digest}\n"


def model_to_text(model: Any, journal: bool = False) -> str:
    """The file text of ``model`` (anything with ``export_state()``)."""
    return state_to_text(model.export_state(), journal)


def _literal(text: str, where: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        raise ModelFileError(f"{where}: cannot read value {text!r}") from None


def _verified_body(text: str, source: str) -> str:
    """The text before the checksum line, after the header and checksum checks."""
    if not text.startswith(MAGIC + " "):
        raise ModelFileError(f"{source}: not a trafficability model file (no '{MAGIC}' header)")
    first = text.split("\n", 1)[0]
    try:
        version = int(first.split()[1])
    except (IndexError, ValueError):
        raise ModelFileError(f"{source}: bad header line {first!r}") from None
    if version not in READABLE_VERSIONS:
        raise ModelFileError(
            f"{source}: file version {version} is not supported (this version reads "
            f"{', '.join(map(str, READABLE_VERSIONS))})"
        )
    cut = text.rfind("\nsha256 ")
    if cut < 0 or not text.endswith("\n"):
        raise ModelFileError(f"{source}: truncated or damaged (no checksum line at the end)")
    body, check = text[: cut + 1], text[cut + 1 :].split()
    if len(check) != 2 or hashlib.sha256(body.encode()).hexdigest() != check[1]:
        raise ModelFileError(f"{source}: checksum mismatch: the file is damaged; refusing to load it")
    return body


def state_from_text(text: str, source: str) -> tuple[ModelState, bool]:
    """Parse and verify a model file's text (``source`` names it in errors).

    Returns:
        ``(state, journal)``: the model's state, and whether the file says it
        is bound to a journal (which must then exist).
    """
    body = _verified_body(text, source)
    header: dict[str, str] = {}
    options: dict = {}
    skipped: dict[str, int] = {}
    queues: dict[tuple[str, int], dict[str, list[float]]] = {}
    hsd: dict[str, dict] = {}
    ingested: list[LogRecord] = []
    for lineno, line in enumerate(body.split("\n")[1:], start=2):
        if not line or line.startswith("#") or line == "end":
            continue
        where = f"{source}:{lineno}"
        key, _, rest = line.partition(" ")
        if key == "q":
            parts = rest.split(" ")
            if len(parts) < 3 or parts[2] not in METRICS:
                raise ModelFileError(f"{where}: bad queue line")
            try:
                vals = [float(v) for v in parts[3:]]
                queues.setdefault((parts[0], int(parts[1])), {})[parts[2]] = vals
            except ValueError:
                raise ModelFileError(f"{where}: bad number in queue line") from None
        elif key == "option":
            name, _, value = rest.partition(" ")
            options[name] = _literal(value, where)
        elif key == "skipped":
            reason, _, count = rest.partition(" ")
            skipped[reason.replace("_", " ")] = int(count)
        elif key == "hsd":
            p = rest.split(" ")
            hsd.setdefault(p[0], {"samples": []}).update(
                active=bool(int(p[1])), slope_bin=int(p[2]), m=int(p[3]), p_value=_literal(p[4], where), detections=int(p[5])
            )
        elif key == "hsd_sample":
            p = rest.split(" ")
            hsd.setdefault(p[0], {"samples": []})["samples"].append((int(p[1]), float(p[2]), float(p[3]), float(p[4])))
        elif key == "ingested":
            ingested.append(parse_log_record(rest.split(" "), where))
        elif key in ("queue_size", "high_slip_detection", "terrains", "seq", "journal"):
            header[key] = rest
        else:
            raise ModelFileError(f"{where}: unknown line type {key!r}")
    for need in ("queue_size", "high_slip_detection", "terrains", "seq"):
        if need not in header:
            raise ModelFileError(f"{source}: missing '{need}' line")
    try:
        terrains = check_terrains(header["terrains"].split())
        options = check_options(options)  # defaults filled in for files that predate an option
        n = check_queue_size(int(header["queue_size"]), len(terrains))
        high_slip = bool(int(header["high_slip_detection"]))
        seq, journal = int(header["seq"]), bool(int(header.get("journal", "0")))
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{source}: {exc}") from None
    windows = torch.zeros(len(terrains), N_BINS, len(METRICS), n, dtype=torch.float64)
    counts = torch.zeros(len(terrains), N_BINS, dtype=torch.long)
    for (name, b), metrics in queues.items():
        if name not in terrains or not 0 <= b < N_BINS or set(metrics) != set(METRICS):
            raise ModelFileError(f"{source}: queue {name} {b} is incomplete or unknown")
        lengths = {len(v) for v in metrics.values()}
        if len(lengths) != 1 or lengths.pop() > n:
            raise ModelFileError(f"{source}: queue {name} {b}: metric lines of different lengths or over N")
        t, k = terrains.index(name), len(metrics["slip"])
        windows[t, b, :, :k] = torch.tensor([metrics[m] for m in METRICS], dtype=torch.float64)
        counts[t, b] = k
    states = [HSDState() for _ in terrains]
    for name, info in hsd.items():
        if name not in terrains:
            raise ModelFileError(f"{source}: HSD state for unknown terrain {name!r}")
        states[terrains.index(name)] = HSDState(
            active=info.get("active", False),
            slope_bin=None if info.get("slope_bin", -1) < 0 else info["slope_bin"],
            m=info.get("m", 0),
            p_value=info.get("p_value"),
            arrivals=list(info["samples"]),
            detections=info.get("detections", 0),
        )
    state = ModelState(terrains, n, high_slip, options, windows, counts, states, seq, skipped, ingested)
    return state, journal


# ---------------------------------------------------------------- the bound file
class ModelFile:
    """A model file bound for writing: its path, its writer lock (held until
    :meth:`close`) and, once saved, its open journal."""

    def __init__(self, path: Path, lock, journal: Journal | None = None):
        self.path, self.lock, self.journal = Path(path), lock, journal

    def append(self, ops: list[tuple], seq: int, **frame: Any) -> int:
        """Journal ``ops`` after ``seq`` (see :meth:`Journal.append`); returns
        the new sequence number."""
        return self.journal.append(ops, seq, **frame)

    def close_journal(self) -> None:
        if self.journal is not None:
            self.journal.close()
            self.journal = None

    def close(self) -> None:
        """Close the journal and release the lock."""
        self.close_journal()
        if self.lock is not None:
            self.lock.release()
            self.lock = None


def save_state(state: ModelState, path, binding: ModelFile | None, bind: bool = True,
               lock_timeout: float | None = None) -> ModelFile | None:
    """Write ``state`` atomically to ``path``; with ``bind``, (re)start its
    journal there, taking the writer lock unless ``binding`` holds it.

    Returns:
        the binding to journal later operations to: a new one when ``bind``
        moved it (the old one is closed), else ``binding`` unchanged
        (``bind=False`` writes a snapshot only).

    Raises:
        ModelLockedError: after ``lock_timeout`` seconds of another writer.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; name the model file to write (e.g. {path / 'model.txt'})")
    jpath = _journal_path(path)
    bound_here = binding is not None and binding.journal is not None and binding.journal.path == jpath
    if bind and not bound_here:
        path.parent.mkdir(parents=True, exist_ok=True)
        if binding is None or binding.lock is None or Path(binding.lock.lock_file) != _lock_path(path):
            lock = lock_model(path, lock_timeout)
            if binding is not None:
                binding.close()  # the old binding and its lock
            binding = ModelFile(path, lock)
        else:
            binding.close_journal()
            binding.path = path
    if bind and jpath.exists() and not jpath.is_file():
        raise ModelFileError(f"{jpath}: the journal is not a file (a folder?); refusing to use it")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, state_to_text(state, journal=bind or bound_here).encode())
    if not bind:
        return binding
    # The file now holds every operation up to seq; the journal restarts.
    # A crash before this truncation is harmless: the entries' seq numbers
    # are not above the file's, so loading skips them.
    binding.close_journal()
    with open(jpath, "wb") as fh:
        fh.flush()
        os.fsync(fh.fileno())
    binding.journal = Journal(jpath, bool(state.options["journal_fsync"]))
    return binding


def check_no_orphan_journal(path) -> None:
    """Refuse to start an empty model at ``path`` over a journal with entries."""
    p = Path(path)
    journal = _journal_path(p)
    if journal.exists() and (not journal.is_file() or journal.stat().st_size > 0):
        raise ModelFileError(
            f"{p}: model file is missing but its journal {journal.name} has entries; "
            "refusing to start an empty model over them (restore the file, or remove the journal)"
        )


def load_file(path, build: Callable[[ModelState, list[JournalBatch], Path], Any], bind: bool = True,
              lock_timeout: float | None = None, lock=None) -> tuple[Any, ModelFile | None]:
    """Read model file ``path`` and its journal's committed operations, and
    have ``build(state, batches, journal_path)`` make the model of them;
    with ``bind`` keep journaling there (holding the file's writer lock, or
    the given held ``lock``, in the returned :class:`ModelFile`).

    Returns:
        ``(model, binding)`` (binding None without ``bind``).
    """
    path = Path(path)
    if path.exists() and not path.is_file():
        raise ModelFileError(f"{path}: is not a file (a folder?); a trafficability model file was expected")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: trafficability model file not found")
    if bind and lock is None:
        lock = lock_model(path, lock_timeout)
    elif not bind:
        lock = None
    try:
        try:
            text = path.read_bytes().decode()
        except UnicodeDecodeError:
            raise ModelFileError(f"{path}: not a text file (damaged?); refusing to load it") from None
        state, bound = state_from_text(text, str(path))
        jpath = _journal_path(path)
        if bound and not jpath.exists():
            raise ModelFileError(
                f"{path}: its journal {jpath.name} is missing; operations accepted since the last save would be "
                f"lost. Restore the journal, or, to accept the loss, create an empty one (touch {jpath})"
            )
        entries, good = read_journal(jpath)
        batches, n_committed = committed(entries, state.seq, jpath)
        try:
            model = build(state, batches, jpath)
        except ModelFileError:
            raise
        except (TypeError, ValueError) as exc:  # a state no model can have: the file is damaged
            raise ModelFileError(f"{path}: {exc}") from None
        binding = None
        if bind:
            if n_committed < len(entries):  # an uncommitted batch at the end: never reported, dropped
                raw = jpath.read_bytes()
                good = 0
                for _ in range(n_committed):
                    good = raw.index(b"\n", good) + 1
            if jpath.exists() and jpath.stat().st_size != good:
                with open(jpath, "r+b") as fh:  # drop a cut-off tail before appending
                    fh.truncate(good)
                    fh.flush()
                    os.fsync(fh.fileno())
            binding = ModelFile(path, lock, Journal(jpath, bool(state.options["journal_fsync"])))
            lock = None
    finally:
        if lock is not None:
            lock.release()
    return model, binding
