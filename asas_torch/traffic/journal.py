"""The append-only journal of a trafficability model file (thesis 4.3.2;
the format is described in :mod:`asas_torch.traffic.persistence`).

One line per accepted operation: ``<seq> <kind> <args...> <crc32>``. A batch
is framed by ``begin <n> <log record or ->`` and ``commit <n>
[<reason>:<count> ...]`` lines. :func:`read_journal` checks the lines and
:func:`committed` turns them into the operations to apply after a file's
``seq``, in order, whole batches only: a model applies those through its
public methods (the operations are the tuples the model journals).
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from asas_torch.traffic.errors import ModelFileError
from asas_torch.traffic.state import LogRecord

__all__ = ["Journal", "JournalBatch", "read_journal", "committed", "parse_log_record"]

#: Operation kind -> converters of its arguments (the model's journaled ops).
_OPS = {
    "add": (str, float, float, float, float),
    "accept_hsd": (str,),
    "discard_hsd": (str,),
    "add_terrain": (str,),
    "set_queue_size": (int,),
}


def parse_log_record(parts: list[str], where: str) -> LogRecord:
    """A :class:`LogRecord` from its fields; :class:`ModelFileError` naming
    ``where`` if they are not a record."""
    try:
        sha, nbytes, lines, samples = parts
        if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
            raise ValueError
        return LogRecord(sha, int(nbytes), int(lines), int(samples))
    except ValueError:
        raise ModelFileError(f"{where}: bad log record {' '.join(parts)!r}") from None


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

    def append(self, ops: list[tuple], seq: int, source: LogRecord | None = None, batch: bool = False,
               skipped: dict | None = None) -> int:
        """Write ``ops`` after sequence number ``seq`` (fsynced with
        ``fsync``); returns the new sequence number.

        With ``batch`` (or a ``source``), the ops are framed as one unit:
        ``begin <n> <source fields or ->``, the ops, ``commit <n>
        [<reason>:<count> ...]`` (the samples the batch skipped by rule).
        """
        if batch or source is not None:
            src = source.fields() if source is not None else ["-"]
            counts = [f"{k.replace(' ', '_')}:{v}" for k, v in sorted((skipped or {}).items()) if v]
            ops = [("begin", len(ops), *src), *ops, ("commit", len(ops), *counts)]
        data = "".join(_encode_op(seq + i + 1, op) for i, op in enumerate(ops)).encode()
        self._fh.write(data)
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        return seq + len(ops)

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


@dataclass
class JournalBatch:
    """Committed operations to apply as one unit (a lone operation is a
    batch of one with ``framed`` false). ``seq`` is the sequence number of
    its last line; ``skipped`` the samples it skipped by rule; ``record``
    the log it came from."""

    seq: int
    ops: list[tuple]
    framed: bool = True
    skipped: dict[str, int] = field(default_factory=dict)
    record: LogRecord | None = None


def _decode(kind: str, args: list[str], where: str) -> tuple:
    types = _OPS.get(kind)
    if types is None:
        raise ModelFileError(f"{where}: unknown journal operation {kind!r}")
    if len(args) != len(types):
        raise ModelFileError(f"{where}: operation {kind!r} has {len(args)} arguments, expected {len(types)}")
    try:
        return (kind, *(conv(a) for conv, a in zip(types, args)))
    except ValueError as exc:
        raise ModelFileError(f"{where}: cannot be applied ({exc})") from None


def committed(entries, seq: int, source: Path) -> tuple[list[JournalBatch], int]:
    """The committed operations newer than ``seq`` (a model file's), and the
    number of entries (from the start) that are committed, so a caller can
    cut an uncommitted tail.

    Raises:
        ModelFileError: entries that do not follow ``seq``, a batch inside a
        batch, a commit without a batch or of another size, a bad operation.
    """
    out: list[JournalBatch] = []
    n_committed = 0
    batch: tuple | None = None  # (begin args, [ops])
    for i, (s, kind, args) in enumerate(entries):
        if s <= seq:
            n_committed = i + 1
            continue  # already in the model file (saved after it was journaled)
        expect = seq + 1 + (0 if batch is None else 1 + len(batch[1]))
        if s != expect:
            raise ModelFileError(f"{source}: journal entry {s} does not follow the model's {expect - 1}")
        where = f"{source}: journal entry {s}"
        if kind == "begin":
            if batch is not None:
                raise ModelFileError(f"{where}: a batch begins inside another batch")
            batch = (args, [])
        elif kind == "commit":
            if batch is None:
                raise ModelFileError(f"{where}: commit without a batch")
            begin, ops = batch
            if int(begin[0]) != len(ops) or int(args[0]) != len(ops):
                raise ModelFileError(f"{where}: batch of {begin[0]} operations holds {len(ops)}")
            skipped: dict[str, int] = {}
            for item in args[1:]:
                reason, _, count = item.rpartition(":")
                reason = reason.replace("_", " ")
                try:
                    skipped[reason] = skipped.get(reason, 0) + int(count)
                except ValueError:
                    raise ModelFileError(f"{where}: bad skip count {item!r}") from None
            record = parse_log_record(begin[1:], f"{source} entry {s - len(ops) - 1}") if len(begin) == 5 else None
            out.append(JournalBatch(s, ops, True, skipped, record))
            seq, batch, n_committed = s, None, i + 1
        elif batch is not None:
            batch[1].append(_decode(kind, args, where))
        else:
            out.append(JournalBatch(s, [_decode(kind, args, where)], framed=False))
            seq, n_committed = s, i + 1
    return out, n_committed
