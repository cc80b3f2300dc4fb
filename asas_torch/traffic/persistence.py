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

A batch (:meth:`~asas_torch.traffic.model.TrafficabilityModel.add_many`) is
journaled as one unit: a ``begin`` line (with the identity of the log it
came from, if any), its operations, and a ``commit`` line, written and
fsynced together before the model changes. Loading applies only committed
batches, so after a crash at any byte the model holds all of a batch or none
of it. Logs taken are recorded (``ingested`` lines: SHA-256 and length of the
bytes read, lines, samples), so ingesting the same log again never counts a
sample twice. A writer holds ``<file>.lock`` (:mod:`filelock`) from open to
close; a second writer waits ``lock_timeout`` seconds, then gets
:class:`ModelLockedError`.
"""

from __future__ import annotations

import hashlib
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from asas_torch.atomic import atomic_write_bytes
from asas_torch.traffic.queues import METRICS, N_BINS

__all__ = [
    "ModelFileError",
    "ModelLockedError",
    "LogRecord",
    "MAGIC",
    "VERSION",
    "LOCK_TIMEOUT",
    "model_to_text",
    "model_from_text",
    "save_model",
    "load_model",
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


class ModelFileError(ValueError):
    """A model or journal file is damaged, truncated, missing, of another
    version, or not a file."""


class ModelLockedError(ModelFileError):
    """Another process holds the model file's lock (is writing it)."""


@dataclass(frozen=True)
class LogRecord:
    """A drive log (or part of one) taken into a model.

    ``sha256`` and ``nbytes`` identify the bytes read (a log that has grown
    since starts with the same bytes); ``lines`` is the number of lines they
    hold (rows up to that line were taken); ``samples`` how many were stored.
    """

    sha256: str
    nbytes: int
    lines: int
    samples: int

    def fields(self) -> list[str]:
        return [self.sha256, str(self.nbytes), str(self.lines), str(self.samples)]

    @classmethod
    def parse(cls, parts: list[str], where: str) -> "LogRecord":
        try:
            sha, nbytes, lines, samples = parts
            if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
                raise ValueError
            return cls(sha, int(nbytes), int(lines), int(samples))
        except ValueError:
            raise ModelFileError(f"{where}: bad log record {' '.join(parts)!r}") from None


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
def model_to_text(model, journal: bool = False) -> str:
    """The file text of ``model`` (checksum line included); ``journal``: the
    file is bound to a journal (loading then requires it)."""
    lines = [
        f"{MAGIC} {VERSION}",
        "# ASAS-torch trafficability model: one line per queue, oldest sample first;",
        "# slip as a fraction, sinkage and roughness in mm; do not edit (checksummed).",
        f"queue_size {model.queue_size}",
        f"high_slip_detection {int(model.high_slip_detection)}",
    ]
    for key in sorted(model.options):
        lines.append(f"option {key} {model.options[key]!r}")
    lines.append("terrains " + " ".join(model.terrains))
    lines.append(f"seq {model.seq_}")
    lines.append(f"journal {int(journal)}")
    for rec in getattr(model, "ingested_", []):
        lines.append("ingested " + " ".join(rec.fields()))
    for reason in sorted(model.skipped_):
        lines.append(f"skipped {reason.replace(' ', '_')} {model.skipped_[reason]}")
    q = model._queues
    # All active windows in one gather, oldest first: slot of age a sits at
    # position n - 1 - a of its line.
    values, ages, count = q.arrays()
    order = np.argsort(-ages, axis=-1, kind="stable")  # oldest (largest age) first
    ordered = np.take_along_axis(values, order[:, :, None, :], axis=-1).tolist()
    skip = (q.capacity - count).tolist()
    for t, name in enumerate(model.terrains):
        for b in range(N_BINS):
            k = skip[t][b]
            for m, metric in enumerate(METRICS):
                vals = " ".join(map(repr, ordered[t][b][m][k:]))
                lines.append(f"q {name} {b} {metric} {vals}".rstrip())
    for t, name in enumerate(model.terrains):
        st = model._hsd[t]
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


def _literal(text: str, where: str):
    import ast

    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        raise ModelFileError(f"{where}: cannot read value {text!r}") from None


def model_from_text(text: str, source: str):
    """Parse and verify a model file's text (``source`` names it in errors)."""
    from asas_torch.traffic.hsd import HSDState
    from asas_torch.traffic.model import TrafficabilityModel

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
            ingested.append(LogRecord.parse(rest.split(" "), where))
        elif key in ("queue_size", "high_slip_detection", "terrains", "seq", "journal"):
            header[key] = rest
        else:
            raise ModelFileError(f"{where}: unknown line type {key!r}")
    for need in ("queue_size", "high_slip_detection", "terrains", "seq"):
        if need not in header:
            raise ModelFileError(f"{source}: missing '{need}' line")
    try:
        model = TrafficabilityModel(
            header["terrains"].split(),
            int(header["queue_size"]),
            bool(int(header["high_slip_detection"])),
            **options,
        )
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{source}: {exc}") from None
    for (name, b), metrics in queues.items():
        if name not in model.terrains or not 0 <= b < N_BINS or set(metrics) != set(METRICS):
            raise ModelFileError(f"{source}: queue {name} {b} is incomplete or unknown")
        lengths = {len(v) for v in metrics.values()}
        if len(lengths) != 1 or lengths.pop() > model.queue_size:
            raise ModelFileError(f"{source}: queue {name} {b}: metric lines of different lengths or over N")
        t = model.terrains.index(name)
        model._queues.load_window(t, b, torch.tensor([metrics[m] for m in METRICS], dtype=torch.float64))
    for name, info in hsd.items():
        if name not in model.terrains:
            raise ModelFileError(f"{source}: HSD state for unknown terrain {name!r}")
        t = model.terrains.index(name)
        st = HSDState(
            active=info.get("active", False),
            slope_bin=None if info.get("slope_bin", -1) < 0 else info["slope_bin"],
            m=info.get("m", 0),
            p_value=info.get("p_value"),
            arrivals=list(info["samples"]),
            detections=info.get("detections", 0),
        )
        model._hsd[t] = st
        for b, s, k, r in st.arrivals:
            model._push(model._hsd_queues, t, b, (s, k, r))
    try:
        model.seq_ = int(header["seq"])
        model._file_journal = bool(int(header.get("journal", "0")))
    except ValueError:
        raise ModelFileError(f"{source}: bad 'seq' or 'journal' line") from None
    model.ingested_ = ingested
    model.skipped_.update(skipped)
    model._recompute(range(len(model.terrains)))
    return model


# ---------------------------------------------------------------- journal
def _crc(text: str) -> str:
    return f"{zlib.crc32(text.encode()) & 0xFFFFFFFF:08x}"


def _encode_op(seq: int, op: tuple) -> str:
    kind, *args = op
    text = " ".join([str(seq), kind] + [repr(a) if isinstance(a, float) else str(a) for a in args])
    return f"{text} {_crc(text)}\n"


class Journal:
    """Append-only journal of accepted operations (one line each; a batch
    framed by ``begin`` and ``commit`` lines and written in one go)."""

    def __init__(self, path: Path, fsync: bool):
        self.path = Path(path)
        self.fsync = fsync
        if self.path.exists() and not self.path.is_file():
            raise ModelFileError(f"{self.path}: the journal is not a file (a folder?); refusing to use it")
        self._fh = open(self.path, "ab")

    def append(self, ops: list[tuple], model, source: "LogRecord | None" = None, batch: bool = False,
               skipped: dict | None = None) -> None:
        """Write ``ops`` (fsynced with ``fsync``) and advance ``model.seq_``.

        With ``batch`` (or a ``source``), the ops are framed as one unit:
        ``begin <n> <source fields or ->``, the ops, ``commit <n>
        [<reason>:<count> ...]`` (the samples the batch skipped by rule).
        """
        seq = model.seq_
        if batch or source is not None:
            src = source.fields() if source is not None else ["-"]
            counts = [f"{k.replace(' ', '_')}:{v}" for k, v in sorted((skipped or {}).items()) if v]
            ops = [("begin", len(ops), *src), *ops, ("commit", len(ops), *counts)]
        data = "".join(_encode_op(seq + i + 1, op) for i, op in enumerate(ops)).encode()
        self._fh.write(data)
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        model.seq_ = seq + len(ops)

    def close(self) -> None:
        self._fh.close()


def _parse_line(line: str) -> tuple[int, str, list[str]] | None:
    text, _, crc = line.rpartition(" ")
    if not text or _crc(text) != crc:
        return None
    seq, kind, *args = text.split(" ")
    try:
        return int(seq), kind, args
    except ValueError:
        return None


def read_journal(path: Path) -> tuple[list[tuple[int, str, list[str]]], int]:
    """Entries of a journal and the byte length of its complete lines.

    A last line without its newline (a write cut off by a crash) is ignored;
    a complete line with a bad CRC, a last fragment that is a whole valid line
    plus one byte (a damaged newline), or a path that is not a file is an
    error. Sequence numbers must rise by one from line to line (two writers
    at once, or a journal of another model, break that): an error too.
    """
    if not path.exists():
        return [], 0
    if not path.is_file():
        raise ModelFileError(f"{path}: the journal is not a file (a folder?); refusing to load")
    raw = path.read_bytes()
    good = raw.rfind(b"\n") + 1
    tail = raw[good:]
    if len(tail) > 1 and _parse_line(tail[:-1].decode(errors="replace")) is not None:
        raise ModelFileError(f"{path}: the journal's last line is damaged (its newline is gone); refusing to load")
    entries = []
    prev = None
    for lineno, line in enumerate(raw[:good].decode(errors="replace").split("\n")[:-1], start=1):
        parsed = _parse_line(line)
        if parsed is None:
            raise ModelFileError(f"{path}:{lineno}: journal line is damaged (CRC mismatch); refusing to load")
        if prev is not None and parsed[0] != prev + 1:
            what = "repeats an earlier one" if parsed[0] <= prev else "skips numbers"
            raise ModelFileError(
                f"{path}:{lineno}: journal sequence number {parsed[0]} after {prev} {what} "
                "(two writers at once, or a journal of another model?); refusing to load"
            )
        prev = parsed[0]
        entries.append(parsed)
    return entries, good


def _apply(model, kind: str, args: list[str], source: Path) -> None:
    if kind == "add":
        model.add(args[0], float(args[1]), float(args[2]), float(args[3]), float(args[4]))
    elif kind == "accept_hsd":
        model.accept_hsd(args[0])
    elif kind == "discard_hsd":
        model.discard_hsd(args[0])
    elif kind == "add_terrain":
        model.add_terrain(args[0])
    elif kind == "set_queue_size":
        model.set_queue_size(int(args[0]))
    else:
        raise ModelFileError(f"{source}: unknown journal operation {kind!r}")


def _replay(model, entries, source: Path) -> int:
    """Apply the committed entries newer than the model's ``seq``; returns
    the number of entries (from the start) that are committed, so a caller
    can cut an uncommitted tail."""
    from asas_torch.traffic.model import TrafficInputError

    committed = 0
    batch: list | None = None  # (begin args, [(kind, args)])
    for i, (seq, kind, args) in enumerate(entries):
        if seq <= model.seq_:
            committed = i + 1
            continue  # already in the model file (saved after it was journaled)
        expect = model.seq_ + 1 + (0 if batch is None else 1 + len(batch[1]))
        if seq != expect:
            raise ModelFileError(f"{source}: journal entry {seq} does not follow the model's {expect - 1}")
        if kind == "begin":
            if batch is not None:
                raise ModelFileError(f"{source}: journal entry {seq}: a batch begins inside another batch")
            batch = (args, [])
            continue
        if kind == "commit":
            if batch is None:
                raise ModelFileError(f"{source}: journal entry {seq}: commit without a batch")
            begin, ops = batch
            if int(begin[0]) != len(ops) or int(args[0]) != len(ops):
                raise ModelFileError(f"{source}: journal entry {seq}: batch of {begin[0]} operations holds {len(ops)}")
            try:
                if ops and all(k == "add" for k, _ in ops):  # one vectorised add, as it was accepted
                    cols = list(zip(*(a for _, a in ops)))
                    model.add_many(list(cols[0]), *(np.array(c, dtype=np.float64) for c in cols[1:5]))
                else:
                    for k, a in ops:
                        _apply(model, k, a, source)
            except (TrafficInputError, ValueError, IndexError) as exc:
                raise ModelFileError(f"{source}: journal batch ending at entry {seq} cannot be applied ({exc})") from None
            for item in args[1:]:
                reason, _, count = item.rpartition(":")
                try:
                    model.skipped_[reason.replace("_", " ")] += int(count)
                except ValueError:
                    raise ModelFileError(f"{source}: journal entry {seq}: bad skip count {item!r}") from None
            if len(begin) == 5:
                model.ingested_.append(LogRecord.parse(begin[1:], f"{source} entry {seq - len(ops) - 1}"))
            model.seq_ = seq
            batch = None
            committed = i + 1
            continue
        if batch is not None:
            batch[1].append((kind, args))
            continue
        try:
            _apply(model, kind, args, source)
        except (TrafficInputError, ValueError, IndexError) as exc:
            raise ModelFileError(f"{source}: journal entry {seq} cannot be applied ({exc})") from None
        model.seq_ = seq
        committed = i + 1
    return committed


# ---------------------------------------------------------------- save/load
def save_model(model, path, bind: bool = True, lock_timeout: float | None = None) -> Path:
    """Write ``model`` atomically to ``path`` and (``bind``) journal every
    later update next to it; ``bind=False`` writes a snapshot only.

    Binding takes the file's writer lock (held until ``model.close()``);
    :class:`ModelLockedError` after ``lock_timeout`` seconds."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; name the model file to write (e.g. {path / 'model.txt'})")
    jpath = _journal_path(path)
    bound_here = model._journal is not None and model._journal.path == jpath
    if bind and not bound_here:
        path.parent.mkdir(parents=True, exist_ok=True)
        held = model._lock
        if held is None or Path(held.lock_file) != _lock_path(path):
            lock = lock_model(path, lock_timeout)
            model.close()  # the old binding and its lock
            model._lock = lock
        elif model._journal is not None:
            model._journal.close()
            model._journal = None
    if bind and jpath.exists() and not jpath.is_file():
        raise ModelFileError(f"{jpath}: the journal is not a file (a folder?); refusing to use it")
    path.parent.mkdir(parents=True, exist_ok=True)
    data = model_to_text(model, journal=bind or bound_here).encode()
    atomic_write_bytes(path, data)
    if not bind:
        return path
    # The file now holds every operation up to seq_; the journal restarts.
    # A crash before this truncation is harmless: the entries' seq numbers
    # are not above the file's, so loading skips them.
    if model._journal is not None:
        model._journal.close()
        model._journal = None
    with open(jpath, "wb") as fh:
        fh.flush()
        os.fsync(fh.fileno())
    model._journal = Journal(jpath, bool(model.options.get("journal_fsync", True)))
    return path


def load_model(path, bind: bool = True, lock_timeout: float | None = None, lock=None):
    """Load ``path``, replay its journal, and (``bind``) keep journaling there
    (holding the file's writer lock, or the given held ``lock``, until
    ``model.close()``)."""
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
        model = model_from_text(text, str(path))
        jpath = _journal_path(path)
        if model._file_journal and not jpath.exists():
            raise ModelFileError(
                f"{path}: its journal {jpath.name} is missing; operations accepted since the last save would be "
                f"lost. Restore the journal, or, to accept the loss, create an empty one (touch {jpath})"
            )
        entries, good = read_journal(jpath)
        committed = _replay(model, entries, jpath)
        if bind:
            if committed < len(entries):  # an uncommitted batch at the end: never reported, dropped
                raw = jpath.read_bytes()
                good = 0
                for _ in range(committed):
                    good = raw.index(b"\n", good) + 1
            if jpath.exists() and jpath.stat().st_size != good:
                with open(jpath, "r+b") as fh:  # drop a cut-off tail before appending
                    fh.truncate(good)
                    fh.flush()
                    os.fsync(fh.fileno())
            model._journal = Journal(jpath, bool(model.options.get("journal_fsync", True)))
            model._lock = lock
            lock = None
    finally:
        if lock is not None:
            lock.release()
    return model
