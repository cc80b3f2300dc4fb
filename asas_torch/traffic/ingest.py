"""Idempotent ingest of drive logs into a model file.

:func:`ingest_log` reads a log's bytes once, works out which of its rows the
model already has, and adds the rest as one journaled batch that records the
log's identity (:class:`~asas_torch.traffic.state.LogRecord`: SHA-256
and length of the bytes read, their line count, the samples stored). A log
whose first ``nbytes`` bytes hash to a recorded digest has had its rows up to
that record's line taken: re-running the same ingest, after a crash (the
batch was committed or it was not: there is no half) or after success, stores
nothing twice; a log that has grown since only gives its new rows.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["IngestResult", "log_record", "taken_lines", "ingest_log"]


@dataclass
class IngestResult:
    """What :func:`ingest_log` did."""

    path: Path
    accepted: int
    skipped: dict[str, int]
    #: ``"FILE:LINE: field: problem"`` for each bad row (newly read rows only).
    errors: list[str] = field(default_factory=list)
    #: Lines of the log the model had already taken before this ingest.
    already_taken: int = 0
    #: The record added to the model (None when nothing was new).
    record: object = None


def _line_count(data: bytes) -> int:
    return data.count(b"\n") + (1 if data and not data.endswith(b"\n") else 0)


def log_record(data: bytes):
    """The identity of a log's bytes (samples 0 until stored)."""
    from asas_torch.traffic.state import LogRecord

    return LogRecord(hashlib.sha256(data).hexdigest(), len(data), _line_count(data), 0)


def taken_lines(model, data: bytes) -> int:
    """How many leading lines of ``data`` the model has already taken.

    The prefixes are hashed by one running SHA-256 over the records in
    length order, so a log ingested many times as it grew is read once, not
    once per record."""
    taken = 0
    running = hashlib.sha256()
    pos = 0
    for rec in sorted(model.ingested_, key=lambda r: r.nbytes):
        if rec.nbytes > len(data):
            break
        running.update(data[pos: rec.nbytes])
        pos = rec.nbytes
        if rec.lines > taken and running.copy().hexdigest() == rec.sha256:
            taken = rec.lines
    return taken


def ingest_log(model, path: str | Path) -> IngestResult:
    """Add the rows of log ``path`` that ``model`` has not taken yet, as one
    batch (see the module docstring).

    Raises:
        FileNotFoundError, LogError: the log cannot be read at all.
    """
    from asas_torch.traffic.logs import LogError, read_log

    path = Path(path)
    if path.exists() and not path.is_file():
        raise LogError(f"{path}: is not a file (a folder?); a CSV drive log was expected")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: log file not found")
    data = path.read_bytes()
    taken = taken_lines(model, data)
    record = log_record(data)
    if taken >= record.lines:
        return IngestResult(path, 0, {}, [], already_taken=taken)
    log = read_log(path, terrains=model.terrains, data=data, after_line=taken)
    rep = model.add_many(log.terrain, log.pitch, log.slip, log.sinkage, log.roughness, source=record)
    return IngestResult(path, rep.accepted, rep.skipped, log.errors, already_taken=taken, record=model.ingested_[-1])
