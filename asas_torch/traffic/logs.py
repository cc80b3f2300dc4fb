"""Rover drive logs as CSV: ``time, terrain, pitch, slip, sinkage, roughness``.

Slip is a fraction (0.25 = 25 %), pitch in degrees, sinkage and roughness in
millimetres. A bad row is reported with its line number and skipped; the good
rows are kept (SPEC.md section 2: batch jobs warn, skip and go on).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["COLUMNS", "LogError", "DriveLog", "read_log", "write_log", "csv_number"]

COLUMNS = ("time", "terrain", "pitch", "slip", "sinkage", "roughness")
_REQUIRED = ("terrain", "pitch", "slip")


class LogError(ValueError):
    """A log file cannot be read at all (not a file, no header, missing
    columns, not CSV); the message names the file (and line)."""


def _non_utf8(text: str) -> str | None:
    """The first undecodable byte (kept as a surrogate escape), as ``0x..``."""
    for ch in text:
        if "\udc80" <= ch <= "\udcff":
            return f"0x{ord(ch) - 0xDC00:02x}"
    return None


@dataclass
class DriveLog:
    """The good rows of a log, as columns, plus the rejected rows."""

    time: np.ndarray
    terrain: np.ndarray
    pitch: np.ndarray
    slip: np.ndarray
    sinkage: np.ndarray
    roughness: np.ndarray
    #: ``"FILE:LINE: field: problem"`` for each skipped row.
    errors: list[str] = field(default_factory=list)
    #: The source line number of each good row.
    lines: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.pitch.size)

    def columns(self) -> dict[str, np.ndarray]:
        return {c: getattr(self, c) for c in COLUMNS}


def csv_number(row: dict, name: str, default: float | None = None) -> float:
    """Field ``name`` of a CSV row as a finite float (``default`` when empty;
    with no default an empty field is an error). Errors name the field."""
    raw = (row.get(name) or "").strip()
    if raw == "":
        if default is None:
            raise ValueError(f"{name}: missing")
        return default
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{name}: {raw!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{name}: must be finite, got {raw!r}")
    return value


def read_log(
    path: str | Path, terrains: list[str] | None = None, data: bytes | None = None, after_line: int = 0
) -> DriveLog:
    """Read a drive log, checking every row.

    Args:
        path: the CSV file (header row with at least terrain, pitch, slip).
        terrains: if given, a row with another terrain is rejected (a name
            is always checked: letters, digits, ``_``, ``-``).
        data: the file's bytes, if already read (``path`` then only names it).
        after_line: rows ending at or before this line are not read (an
            ingest that already took them).

    Returns:
        :class:`DriveLog` of the good rows; ``errors`` lists the others with
        their line numbers.

    Raises:
        FileNotFoundError, LogError: when the file or its header is unusable
        (a row that is not UTF-8 text is a bad row, reported by line).
    """
    from asas_torch.names import check_terrain_name

    path = Path(path)
    if data is None:
        if path.exists() and not path.is_file():
            raise LogError(f"{path}: is not a file (a folder?); a CSV drive log was expected")
        if not path.is_file():
            raise FileNotFoundError(f"{path}: log file not found")
        data = path.read_bytes()
    rows: dict[str, list] = {c: [] for c in COLUMNS}
    lines: list[int] = []
    errors: list[str] = []
    text = data.decode("utf-8", errors="surrogateescape")
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        fieldnames = reader.fieldnames
    except csv.Error as exc:
        raise LogError(f"{path}:1: not a CSV header ({exc})") from None
    header = [h.strip() for h in (fieldnames or [])]
    bad = _non_utf8("".join(header))
    if bad:
        raise LogError(f"{path}:1: the header is not UTF-8 text (byte {bad})")
    missing = [c for c in _REQUIRED if c not in header]
    if missing:
        raise LogError(f"{path}: missing column(s) {', '.join(missing)}; expected {', '.join(COLUMNS)}")
    reader.fieldnames = header
    i = -1
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise LogError(f"{path}:{reader.line_num}: not CSV ({exc})") from None
        i += 1
        lineno = reader.line_num
        if lineno <= after_line:
            continue
        try:
            bad = _non_utf8("".join(str(v) for v in row.values() if v is not None))
            if bad:
                raise ValueError(f"the row is not UTF-8 text (byte {bad})")
            terrain = (row.get("terrain") or "").strip()
            if not terrain:
                raise ValueError("terrain: missing")
            check_terrain_name(terrain)
            if terrains is not None and terrain not in terrains:
                raise ValueError(f"terrain: {terrain!r} is not known; known: {', '.join(terrains)}")
            t = csv_number(row, "time", float(i))
            pitch = csv_number(row, "pitch", None)
            slip = csv_number(row, "slip", None)
            if not -1.0 <= slip <= 1.0:
                raise ValueError(f"slip: {slip!r} is outside -1..1 (a fraction: 0.25 = 25%)")
            sink = csv_number(row, "sinkage", 0.0)
            if sink < 0:
                raise ValueError(f"sinkage: must be >= 0, got {sink!r}")
            rough = csv_number(row, "roughness", 0.0)
            if rough < 0:
                raise ValueError(f"roughness: must be >= 0, got {rough!r}")
        except ValueError as exc:
            errors.append(f"{path}:{lineno}: {exc}")
            continue
        for key, value in zip(COLUMNS, (t, terrain, pitch, slip, sink, rough)):
            rows[key].append(value)
        lines.append(lineno)
    return DriveLog(
        time=np.asarray(rows["time"], dtype=np.float64),
        terrain=np.asarray(rows["terrain"], dtype=object),
        pitch=np.asarray(rows["pitch"], dtype=np.float64),
        slip=np.asarray(rows["slip"], dtype=np.float64),
        sinkage=np.asarray(rows["sinkage"], dtype=np.float64),
        roughness=np.asarray(rows["roughness"], dtype=np.float64),
        errors=errors,
        lines=np.asarray(lines, dtype=np.int64),
    )


def write_log(path: str | Path, columns: dict) -> Path:
    """Write ``columns`` (``time, terrain, pitch, slip, sinkage, roughness``)
    as a CSV log (numbers in their shortest exact form, so reading the log
    back gives the very same samples)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(columns["pitch"])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for i in range(n):
            w.writerow(
                [
                    repr(float(columns["time"][i])) if "time" in columns else i,
                    columns["terrain"][i],
                    repr(float(columns["pitch"][i])),
                    repr(float(columns["slip"][i])),
                    repr(float(columns["sinkage"][i])) if "sinkage" in columns else 0,
                    repr(float(columns["roughness"][i])) if "roughness" in columns else 0,
                ]
            )
    return path
