"""Rover logs as CSV: the one schema of the slip logs of ``asas traffic`` and
the drive logs of ``asas drive`` (docs/traffic.md, docs/pipeline.md).

Both hold one reading per row, the :data:`READING_COLUMNS` ``time, pitch,
slip, sinkage, roughness`` (slip a fraction, 0.25 = 25 %; pitch in degrees;
sinkage and roughness in millimetres), checked by the model's own rules
(:func:`~asas_torch.traffic.checks.check_reading`: finite numbers, slip in
-1..1, sinkage and roughness >= 0; sinkage and roughness 0 when empty). What
the row was driven on is where they differ:

- a **slip log** (:func:`read_log`, :data:`COLUMNS`) names the ``terrain``;
  ``time`` may be left out (the row's index);
- a **drive log** (:func:`read_drive_log`, :data:`DRIVE_COLUMNS`) names the
  place, :data:`PLACE_COLUMNS`: ``image, row, col`` (the cell's grid row /
  column in that image, the image named by its file name or stem) or ``x, y``
  (metres, in the frame of the positions given with the frames); a row may
  have both (the cell is used first). ``time`` is required: the rows are
  used in time order (a row out of order is warned about and sorted,
  stable; nothing is dropped). Any other column is kept but not used.

A file that cannot be read at all (missing, a folder, no header, missing
columns, not CSV) raises :class:`LogError` naming the file (and line). A bad
row is reported with its file, line and field and skipped; the good rows are
kept (SPEC.md section 2: batch jobs warn, skip and go on).
"""

from __future__ import annotations

import csv
import io
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from asas_torch.names import check_terrain_name
from asas_torch.traffic.checks import check_reading

__all__ = [
    "READING_COLUMNS", "COLUMNS", "PLACE_COLUMNS", "DRIVE_COLUMNS", "LogError", "DriveLogError",
    "DriveLogWarning", "DriveLog", "DriveRow", "read_log", "write_log", "read_drive_log", "write_drive_log",
    "sort_by_time", "image_key", "csv_number",
]

#: The reading of every row, in both kinds of log.
READING_COLUMNS = ("time", "pitch", "slip", "sinkage", "roughness")
#: A slip log: the reading and the terrain driven on.
COLUMNS = ("time", "terrain", "pitch", "slip", "sinkage", "roughness")
#: A drive log's place: the cell of an image (image, row, col), or a position (x, y).
PLACE_COLUMNS = ("image", "row", "col", "x", "y")
#: A drive log, in the order :func:`write_drive_log` writes it.
DRIVE_COLUMNS = ("time", "image", "row", "col", "x", "y", "pitch", "slip", "sinkage", "roughness")
_SLIP_REQUIRED = ("terrain", "pitch", "slip")
_DRIVE_REQUIRED = ("time", "pitch", "slip")


class LogError(ValueError):
    """A log file cannot be read at all (not a file, no header, missing
    columns, not CSV); the message names the file (and line)."""


#: The same error, by the name the drive pipeline has used.
DriveLogError = LogError


class DriveLogWarning(UserWarning):
    """A drive-log row is out of order or cannot be used; it names the row."""


def _non_utf8(text: str) -> str | None:
    """The first undecodable byte (kept as a surrogate escape), as ``0x..``."""
    for ch in text:
        if "\udc80" <= ch <= "\udcff":
            return f"0x{ord(ch) - 0xDC00:02x}"
    return None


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


def _check_text(row: dict) -> None:
    bad = _non_utf8("".join(str(v) for v in row.values() if v is not None))
    if bad:
        raise ValueError(f"the row is not UTF-8 text (byte {bad})")


def _reading(row: dict, time_default: float | None) -> tuple[float, float, float, float, float]:
    """``(time, pitch, slip, sinkage, roughness)`` of a row, by the rules of
    every reading; ValueError naming the field."""
    t = csv_number(row, "time", time_default)
    p, s, k, r = check_reading(csv_number(row, "pitch"), csv_number(row, "slip"),
                               csv_number(row, "sinkage", 0.0), csv_number(row, "roughness", 0.0))
    return t, p, s, k, r


def _rows(path: Path, data: bytes | None, required: tuple[str, ...], expected: str,
          extra_check=None) -> Iterator[tuple[int, int, dict]]:
    """``(line, index, row)`` of each row of a CSV log, after the checks of
    the file and its header (``expected`` ends the missing-columns message;
    ``extra_check(header)`` may raise more header errors)."""
    if data is None:
        if path.exists() and not path.is_file():
            raise LogError(f"{path}: is not a file (a folder?); a CSV log was expected")
        if not path.is_file():
            raise FileNotFoundError(f"{path}: log file not found")
        data = path.read_bytes()
    reader = csv.DictReader(io.StringIO(data.decode("utf-8", errors="surrogateescape"), newline=""))
    try:
        fieldnames = reader.fieldnames
    except csv.Error as exc:
        raise LogError(f"{path}:1: not a CSV header ({exc})") from None
    if fieldnames is None:
        raise LogError(f"{path}: empty log (no header line); expected {expected}")
    header = [h.strip() for h in fieldnames]
    bad = _non_utf8("".join(header))
    if bad:
        raise LogError(f"{path}:1: the header is not UTF-8 text (byte {bad})")
    missing = [c for c in required if c not in header]
    if missing:
        raise LogError(f"{path}: missing column(s) {', '.join(missing)}; expected {expected}")
    if extra_check is not None:
        extra_check(header)
    reader.fieldnames = header
    i = -1
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise LogError(f"{path}:{reader.line_num}: not CSV ({exc})") from None
        i += 1
        yield reader.line_num, i, row


# ---------------------------------------------------------------- slip logs
@dataclass
class DriveLog:
    """The good rows of a slip log, as columns, plus the rejected rows."""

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


def read_log(
    path: str | Path, terrains: list[str] | None = None, data: bytes | None = None, after_line: int = 0
) -> DriveLog:
    """Read a slip log, checking every row.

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
    path = Path(path)
    cols: dict[str, list] = {c: [] for c in COLUMNS}
    lines: list[int] = []
    errors: list[str] = []
    for lineno, i, row in _rows(path, data, _SLIP_REQUIRED, ", ".join(COLUMNS)):
        if lineno <= after_line:
            continue
        try:
            _check_text(row)
            terrain = (row.get("terrain") or "").strip()
            if not terrain:
                raise ValueError("terrain: missing")
            check_terrain_name(terrain)
            if terrains is not None and terrain not in terrains:
                raise ValueError(f"terrain: {terrain!r} is not known; known: {', '.join(terrains)}")
            reading = _reading(row, float(i))
        except ValueError as exc:
            errors.append(f"{path}:{lineno}: {exc}")
            continue
        t, p, s, k, r = reading
        for key, value in zip(COLUMNS, (t, terrain, p, s, k, r)):
            cols[key].append(value)
        lines.append(lineno)
    arrays = {c: np.asarray(v, dtype=object if c == "terrain" else np.float64) for c, v in cols.items()}
    return DriveLog(**arrays, errors=errors, lines=np.asarray(lines, dtype=np.int64))


def write_log(path: str | Path, columns: dict) -> Path:
    """Write ``columns`` (``time, terrain, pitch, slip, sinkage, roughness``)
    as a CSV slip log (numbers in their shortest exact form, so reading the
    log back gives the very same samples)."""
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


# ---------------------------------------------------------------- drive logs
def image_key(name: str | Path | None) -> str | None:
    """How images are named in logs: the file name without its suffix."""
    if name is None:
        return None
    name = str(name).strip()
    if not name:
        return None
    return Path(name).stem if Path(name).suffix else Path(name).name


@dataclass
class DriveRow:
    """One drive-log row. ``line`` is its line number in the file (the
    header is line 1), or its 1-based position when not from a file."""

    line: int
    time: float
    pitch: float
    slip: float
    sinkage: float = 0.0
    roughness: float = 0.0
    image: str | None = None
    row: int | None = None
    col: int | None = None
    x: float | None = None
    y: float | None = None
    source: str = ""

    @property
    def where(self) -> str:
        return f"{self.source + ': ' if self.source else ''}line {self.line}"

    def place(self) -> str:
        if self.image is not None and self.row is not None and self.col is not None:
            return f"cell ({self.image}, row {self.row}, col {self.col})"
        if self.x is not None and self.y is not None:
            return f"position ({self.x:g}, {self.y:g})"
        return "no place"

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("line",) + READING_COLUMNS + PLACE_COLUMNS}


def warn_row(issues: list, row_where: str, message: str) -> None:
    """Record ``row_where: message`` in ``issues`` and warn it as a
    :class:`DriveLogWarning`."""
    text = f"{row_where}: {message}"
    issues.append(text)
    warnings.warn(DriveLogWarning(text), stacklevel=3)


def _cell_index(raw: dict, key: str) -> int | None:
    text = (raw.get(key) or "").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{key}: {text!r} is not a cell index") from None
    if not math.isfinite(value) or value != int(value) or value < 0:
        raise ValueError(f"{key}: {text!r} is not a non-negative integer cell index")
    return int(value)


def _drive_row(raw: dict, line: int, source: str) -> DriveRow:
    """Parse one CSV dict of a drive log; raises ValueError naming the field."""
    _check_text(raw)
    t, p, s, k, r = _reading(raw, None)
    x, y = ((csv_number(raw, key) if (raw.get(key) or "").strip() else None) for key in ("x", "y"))
    row = DriveRow(line=line, time=t, pitch=p, slip=s, sinkage=k, roughness=r, image=image_key(raw.get("image")),
                   row=_cell_index(raw, "row"), col=_cell_index(raw, "col"), x=x, y=y, source=source)
    has_cell = row.image is not None and row.row is not None and row.col is not None
    if not (has_cell or (row.x is not None and row.y is not None)):
        raise ValueError("no place: needs image, row, col or x, y")
    return row


def read_drive_log(path: str | Path, warn: bool = True) -> tuple[list[DriveRow], list[str], list[dict]]:
    """Read a drive log CSV.

    Args:
        path: the CSV file.
        warn: emit a :class:`DriveLogWarning` per problem (they are returned
            in ``issues`` either way).

    Returns:
        ``(rows, issues, rejected)``: the usable rows sorted by time
        (stable), one message per problem (naming the line), and the raw
        dicts of rows that could not be parsed (with ``line`` and
        ``reason``), so nothing is lost.

    Raises:
        FileNotFoundError: no such file.
        LogError (:data:`DriveLogError`): not a file, no header, a required
        column missing, not CSV.
    """
    path = Path(path)

    def places(header: list[str]) -> None:
        if not ({"image", "row", "col"} <= set(header) or {"x", "y"} <= set(header)):
            raise LogError(f"{path}: no place columns; expected image,row,col or x,y (got {', '.join(header)})")

    expected = "time, pitch, slip and image,row,col or x,y (optional: sinkage, roughness)"
    issues: list[str] = []
    rejected: list[dict] = []
    rows: list[DriveRow] = []
    for line, _, raw in _rows(path, None, _DRIVE_REQUIRED, expected, places):
        try:
            rows.append(_drive_row(raw, line, str(path)))
        except ValueError as exc:
            rejected.append({**raw, "line": line, "reason": str(exc)})
            if warn:
                warn_row(issues, f"{path}: line {line}", f"{exc}; row kept in the rejected rows")
            else:
                issues.append(f"{path}: line {line}: {exc}")
    return sort_by_time(rows, issues, warn), issues, rejected


def sort_by_time(rows: list[DriveRow], issues: list[str] | None = None, warn: bool = True) -> list[DriveRow]:
    """``rows`` sorted by time (stable), with an issue (naming the line) about each row that
    came earlier in time than the row before it."""
    issues = issues if issues is not None else []
    latest = None
    for r in rows:
        if latest is not None and r.time < latest.time:
            msg = (f"time {r.time:g} is earlier than {latest.time:g} at line {latest.line} "
                   "(log out of time order); the row is used in time order")
            if warn:
                warn_row(issues, r.where, msg)
            else:
                issues.append(f"{r.where}: {msg}")
        if latest is None or r.time >= latest.time:
            latest = r
    return sorted(rows, key=lambda r: r.time)


def write_drive_log(path: str | Path, rows: Iterable[DriveRow | dict]) -> Path:
    """Write rows (DriveRow or dicts with the log columns) as a drive log CSV."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(DRIVE_COLUMNS), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            d = r.as_dict() if isinstance(r, DriveRow) else dict(r)
            w.writerow({k: ("" if d.get(k) is None else d.get(k)) for k in DRIVE_COLUMNS})
    return path
