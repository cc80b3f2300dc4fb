"""The archive index: one row per product of a PDS volume tree (or of any
list of folders, globs and files), written once, queried many times.

:func:`build_index` finds the products with
:func:`~asas_torch.data.discover.find_images` (label twins are one product),
reads each PDS label once with :func:`asas_torch.data.pds.read_label` (in a
process pool when ``workers > 0``; rows keep the discovery order) and each
PNG / JPEG / TIFF header with PIL (no pixels decoded), and writes a Parquet
file atomically (a temporary file beside it, then a rename). A bad label is
a row with ``readable`` False and its ``reason``; it never stops the run.
:func:`select` picks the readable products that match a ``where``
expression (:func:`parse_where`), in index order.

Schema (:data:`INDEX_SCHEMA`, Parquet; every column but ``path``, ``key``,
``size_bytes``, ``readable`` and ``reason`` may be null):

===================  =======  ==================================================
column               type     meaning
===================  =======  ==================================================
``path``             string   the product as found (``X.IMG``, ``x.img``, ``X.xml``, ``f.png``)
``key``              string   its resolved absolute path (unique per row)
``product_id``       string   label ``PRODUCT_ID`` (PDS4: the LID's last part); file stem otherwise
``instrument``       string   label ``INSTRUMENT_ID`` as written (``NAV_RIGHT_B``, ``NAVCAM_LEFT``)
``camera``           string   camera family derived from ``instrument`` (:func:`camera_of`)
``product_type``     string   the three-letter product kind in the id (``RAD``, ``FFL``, ``EDN``)
``mission``          string   ``INSTRUMENT_HOST_ID`` (``MSL``, ``MER1``), else the mission name
``sol``              int64    ``PLANET_DAY_NUMBER``
``sclk``             float64  spacecraft clock start count, seconds
``start_time``       string   ``START_TIME``, ISO 8601 as in the label (UTC)
``rover_pitch_deg``  float64  rover attitude at image time (see :mod:`asas_torch.data.pds`)
``rover_roll_deg``   float64
``rover_yaw_deg``    float64
``lines``            int64    image rows
``samples``          int64    image columns
``bands``            int64    image bands (1 for grey)
``sample_bits``      int64    significant bits per sample (12 for MER's 12-in-16)
``label_path``       string   the file that holds the label (null for PNG/JPEG/TIFF)
``data_path``        string   the file that holds the image array
``size_bytes``       int64    size of the data file (of the file as found when unknown)
``readable``         bool     see below
``reason``           string   why not readable ("" when readable)
===================  =======  ==================================================

Readable means, for a PDS product: the label parses, it has an image object
with LINES and LINE_SAMPLES, and the data file holds at least
``lines * samples * bands * ceil(sample_bits / 8)`` bytes (a lower bound: the
label or headers in front of the image are not counted). For PNG / JPEG /
TIFF: PIL (or tifffile) reads the header and gives a size. Nothing is
decoded, so a file cut short after its header can still be "readable"; the
classifier then skips it with its reason.

``camera`` (:func:`camera_of`): the instrument id upper-cased and split on
``_`` / ``-`` / spaces: a part ``MAHLI`` -> MAHLI; ``MI`` or a part starting
``MICRO`` -> MICRO_IMAGER; a part containing ``HAZ`` -> HAZCAM; a part
starting ``NAV`` -> NAVCAM; a part starting ``PANCAM`` -> PANCAM; a part
starting ``MAST`` or ``MCZ`` (Mastcam-Z) -> MASTCAM; any other id -> OTHER; no
id (PNG / JPEG / TIFF) -> null. So ``NAV_RIGHT_B`` and ``NAVCAM_LEFT`` are
NAVCAM, ``RHAZ_LEFT_B`` and ``FRONT_HAZCAM_RIGHT`` are HAZCAM.

The ``where`` language (:func:`parse_where`): clauses joined by ``and``,
each ``FIELD OP VALUE`` (OP one of ``= == != < <= > >=``), ``FIELD between A
and B`` (inclusive) or ``FIELD in (A, B, ...)``. FIELD is an index column;
values are numbers, bare words (``NAV_RIGHT_B``, ``2022-03-24``) or quoted
strings (``'...'`` or ``"..."``); ``readable`` takes ``true`` / ``false``.
Keywords and string comparisons ignore case. A row whose FIELD is null
matches no clause on it (``!=`` included). No Python is evaluated.

Example:
    >>> from asas_torch.data.index import build_index, read_index, select
    >>> build_index(["volume/"], "index.parquet")  # doctest: +SKIP
    >>> select(read_index("index.parquet"), "camera=NAVCAM and sol between 100 and 200")  # doctest: +SKIP
    [PosixPath('volume/sol0150/NLB_...M1.IMG'), ...]
"""

from __future__ import annotations

import math
import os
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from asas_torch.atomic import fsync_dir, temp_path
from asas_torch.machine import default_workers
from asas_torch.data.discover import find_images
from asas_torch.data.readers import PDS_SUFFIXES

__all__ = [
    "INDEX_SCHEMA",
    "CAMERAS",
    "ArchiveIndexError",
    "Clause",
    "Where",
    "build_index",
    "camera_of",
    "default_workers",
    "index_row",
    "parse_where",
    "read_index",
    "select",
    "write_index",
]

#: Version written into the Parquet metadata (``asas_index_version``).
INDEX_VERSION = "1"

INDEX_SCHEMA = pa.schema(
    [
        pa.field("path", pa.string(), nullable=False),
        pa.field("key", pa.string(), nullable=False),
        pa.field("product_id", pa.string()),
        pa.field("instrument", pa.string()),
        pa.field("camera", pa.string()),
        pa.field("product_type", pa.string()),
        pa.field("mission", pa.string()),
        pa.field("sol", pa.int64()),
        pa.field("sclk", pa.float64()),
        pa.field("start_time", pa.string()),
        pa.field("rover_pitch_deg", pa.float64()),
        pa.field("rover_roll_deg", pa.float64()),
        pa.field("rover_yaw_deg", pa.float64()),
        pa.field("lines", pa.int64()),
        pa.field("samples", pa.int64()),
        pa.field("bands", pa.int64()),
        pa.field("sample_bits", pa.int64()),
        pa.field("label_path", pa.string()),
        pa.field("data_path", pa.string()),
        pa.field("size_bytes", pa.int64(), nullable=False),
        pa.field("readable", pa.bool_(), nullable=False),
        pa.field("reason", pa.string(), nullable=False),
    ],
    metadata={"asas_index_version": INDEX_VERSION},
)

#: The values of the ``camera`` column (besides null).
CAMERAS = ("NAVCAM", "HAZCAM", "MASTCAM", "PANCAM", "MAHLI", "MICRO_IMAGER", "OTHER")

_PIL_BITS = {"1": 1, "L": 8, "P": 8, "LA": 8, "PA": 8, "RGB": 8, "RGBA": 8, "RGBX": 8, "CMYK": 8, "YCbCr": 8,
             "LAB": 8, "HSV": 8, "I;16": 16, "I;16L": 16, "I;16B": 16, "I;16N": 16, "I": 32, "F": 32}


class ArchiveIndexError(ValueError):
    """A file is not an archive index (missing, not Parquet, wrong columns)."""


def camera_of(instrument: str | None) -> str | None:
    """The camera family of an instrument id (rules in the module docstring).

    Example:
        >>> camera_of("NAV_RIGHT_B"), camera_of("FRONT_HAZCAM_RIGHT"), camera_of("CHEMCAM_RMI")
        ('NAVCAM', 'HAZCAM', 'OTHER')
    """
    if instrument is None or not str(instrument).strip():
        return None
    parts = [p for p in re.split(r"[_\-\s]+", str(instrument).upper()) if p]
    if "MAHLI" in parts:
        return "MAHLI"
    if "MI" in parts or any(p.startswith("MICRO") for p in parts):
        return "MICRO_IMAGER"
    if any("HAZ" in p for p in parts):
        return "HAZCAM"
    if any(p.startswith("NAV") for p in parts):
        return "NAVCAM"
    if any(p.startswith("PANCAM") for p in parts):
        return "PANCAM"
    if any(p.startswith(("MAST", "MCZ")) for p in parts):
        return "MASTCAM"
    return "OTHER"


# --------------------------------------------------------------------------
# One row per product
# --------------------------------------------------------------------------


def _coerce(value: Any, type_: pa.DataType) -> Any:
    """A label value as the column's Python type (None when it is not one)."""
    if value is None:
        return None
    try:
        if pa.types.is_string(type_):
            text = value.isoformat() if hasattr(value, "isoformat") else str(value)
            return text
        if pa.types.is_integer(type_):
            return None if isinstance(value, bool) else int(value)
        if pa.types.is_floating(type_):
            number = float(value)
            return None if math.isnan(number) else number
    except (TypeError, ValueError, OverflowError):
        return None
    return value


def _empty_row(path: Path) -> dict:
    row = {name: None for name in INDEX_SCHEMA.names}
    row.update(path=str(path), key=str(path.resolve()), readable=False, reason="")
    try:
        row["size_bytes"] = path.stat().st_size
    except OSError:
        row["size_bytes"] = 0
    return row


def _pds_row(path: Path, row: dict) -> dict:
    from asas_torch.data.pds import read_label
    from asas_torch.data.readers import ImageReadError

    try:
        meta = read_label(path)
    except ImageReadError as exc:
        row["reason"] = exc.reason
        return row
    values = meta.as_row()
    for field in INDEX_SCHEMA:
        if field.name in values:
            row[field.name] = _coerce(values[field.name], field.type)
    row["camera"] = camera_of(row["instrument"])
    lines, samples, bits = row["lines"], row["samples"], row["sample_bits"]
    bands = row["bands"] or 1
    if not lines or not samples or lines <= 0 or samples <= 0:
        row["reason"] = f"label has no image object with LINES and LINE_SAMPLES (lines={lines}, samples={samples})"
        return row
    if not bits or bits <= 0:
        row["reason"] = "label's image object gives no SAMPLE_BITS"
        return row
    data = Path(row["data_path"]) if row["data_path"] else path
    try:
        row["size_bytes"] = data.stat().st_size
    except OSError:
        row["reason"] = f"data file {data} not found"
        return row
    needed = lines * samples * bands * math.ceil(bits / 8)
    if row["size_bytes"] < needed:
        row["reason"] = (
            f"data file {data.name} holds {row['size_bytes']} bytes; the image needs at least {needed} "
            f"({lines} lines x {samples} samples x {bands} bands x {math.ceil(bits / 8)} bytes)"
        )
        return row
    row["readable"] = True
    return row


def _raster_row(path: Path, row: dict) -> dict:
    from PIL import Image

    row["product_id"] = path.stem
    row["data_path"] = str(path)
    try:
        with Image.open(path) as im:  # reads the header only
            width, height = im.size
            row["bands"] = len(im.getbands())
            row["sample_bits"] = _PIL_BITS.get(im.mode)
    except Exception as exc:  # PIL raises many kinds on broken headers
        pil_error = f"{type(exc).__name__}: {exc}"
        if path.suffix.lower() not in (".tif", ".tiff"):
            row["reason"] = f"cannot read image header ({pil_error})"
            return row
        try:  # TIFFs PIL cannot open (the readers fall back to tifffile too)
            import tifffile

            with tifffile.TiffFile(path) as tif:
                page = tif.pages[0]
                height, width = int(page.imagelength), int(page.imagewidth)
                row["bands"] = int(page.samplesperpixel)
                row["sample_bits"] = int(page.bitspersample)
        except Exception as exc2:  # tifffile too raises many kinds
            row["reason"] = f"cannot read image header ({pil_error}; tifffile: {type(exc2).__name__}: {exc2})"
            return row
    row["lines"], row["samples"] = int(height), int(width)
    if row["lines"] <= 0 or row["samples"] <= 0:
        row["reason"] = f"image header gives size {width}x{height}"
        return row
    row["readable"] = True
    return row


def index_row(path: str | Path) -> dict:
    """The index row of one product (a dict keyed by :data:`INDEX_SCHEMA`
    names); never raises for a bad file: ``readable`` is False and
    ``reason`` says why."""
    path = Path(path)
    row = _empty_row(path)
    try:
        if path.suffix.lower() in PDS_SUFFIXES:
            return _pds_row(path, row)
        return _raster_row(path, row)
    except Exception as exc:  # one broken file must never stop an index run
        row["readable"] = False
        row["reason"] = f"{type(exc).__name__}: {exc}"
        return row


# --------------------------------------------------------------------------
# Build, write, read
# --------------------------------------------------------------------------


def write_index(table: pa.Table, path: str | Path) -> Path:
    """Write ``table`` to ``path`` atomically (temporary file + rename), so a
    reader never sees half an index and an interrupted run leaves the old
    one in place."""
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)
    return path


def build_index(
    inputs: str | Path | Sequence[str | Path],
    out_path: str | Path | None = None,
    workers: int | None = None,
    progress: bool | None = None,
    exclude: Sequence[str | Path] = (),
) -> pa.Table:
    """Index the products found in ``inputs``.

    Args:
        inputs: folders, globs and files (see
            :func:`~asas_torch.data.discover.find_images`).
        out_path: where to write the Parquet index (None: write nothing).
        workers: label-parsing processes (None: :func:`default_workers`;
            0: in this process). Rows keep the discovery order either way.
        progress: show a tqdm bar (None: only on a terminal).
        exclude: folders whose contents are never indexed.

    Returns:
        The index, a :class:`pyarrow.Table` with :data:`INDEX_SCHEMA`.

    Raises:
        ArchiveError: an input names nothing (see ``find_images``).
        ValueError: ``workers`` is negative.
    """
    from tqdm.auto import tqdm

    workers = default_workers() if workers is None else int(workers)
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    paths = [str(p) for p in find_images(inputs, exclude=exclude)]
    workers = min(workers, len(paths)) if len(paths) > 1 else 0
    rows: list[dict] = []
    # The pool starts before the bar so no tqdm monitor thread is forked.
    pool = ProcessPoolExecutor(max_workers=workers) if workers else None
    try:
        if pool is not None:
            results = pool.map(index_row, paths, chunksize=max(1, min(64, len(paths) // (8 * workers))))
        else:
            results = (index_row(p) for p in paths)
        disable = None if progress is None else not progress  # None: tqdm shows it on a terminal only
        bar = tqdm(total=len(paths), desc="asas index", unit="product", disable=disable)
        with bar:
            for row in results:
                rows.append(row)
                bar.update(1)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    table = pa.Table.from_pylist(rows, schema=INDEX_SCHEMA)
    if out_path is not None:
        write_index(table, out_path)
    return table


def read_index(path: str | Path) -> pa.Table:
    """Read an index written by :func:`build_index`.

    Returns:
        The table with exactly the :data:`INDEX_SCHEMA` columns, in order
        (extra columns are dropped).

    Raises:
        ArchiveIndexError: the file is missing, is not Parquet, lacks index
            columns or has a column of the wrong type (the message names the
            file and the columns).
    """
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise ArchiveIndexError(f"{path}: no such index file")
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid / OSError kinds
        raise ArchiveIndexError(f"{path}: not an archive index (cannot read it as Parquet: {exc})") from None
    missing = [name for name in INDEX_SCHEMA.names if name not in table.column_names]
    if missing:
        raise ArchiveIndexError(
            f"{path}: not an archive index: missing column(s) {', '.join(missing)} (build one with `asas index`)"
        )
    table = table.select(INDEX_SCHEMA.names)
    wrong = [
        f"{f.name} is {table.schema.field(f.name).type}, expected {f.type}"
        for f in INDEX_SCHEMA
        if not table.schema.field(f.name).type.equals(f.type) and not pa.types.is_null(table.schema.field(f.name).type)
    ]
    if wrong:
        raise ArchiveIndexError(f"{path}: not an archive index: {'; '.join(wrong)}")
    try:
        return table.cast(INDEX_SCHEMA)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:  # e.g. nulls in a required column
        raise ArchiveIndexError(f"{path}: not an archive index: {exc}") from None


# --------------------------------------------------------------------------
# The where language
# --------------------------------------------------------------------------

_OPS = ("=", "!=", "<", "<=", ">", ">=")
_TOKEN = re.compile(
    r"""\s*(?:
        (?P<str>"[^"]*"|'[^']*')
      | (?P<op>==|!=|<=|>=|=|<|>)
      | (?P<punct>[(),])
      | (?P<word>[^\s"'(),=!<>]+)
      | (?P<bad>\S)
    )""",
    re.VERBOSE,
)
_INT = re.compile(r"[+-]?\d+\Z")
_FLOAT = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z")
_BOOLS = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}
_INT64 = 2**63


@dataclass(frozen=True)
class _Token:
    kind: str  # "str", "op", "punct", "word", "end"
    text: str  # the value (a quoted string without its quotes)
    pos: int  # 0-based character offset in the expression


@dataclass(frozen=True)
class Clause:
    """One condition: ``op`` is one of ``= != < <= > >= between in``;
    ``values`` are typed for the column (lower-cased text for strings)."""

    field: str
    op: str
    values: tuple


@dataclass(frozen=True)
class Where:
    """A parsed ``where`` expression: all clauses must hold."""

    text: str
    clauses: tuple[Clause, ...]

    def mask(self, table: pa.Table) -> np.ndarray:
        """``(len(table),)`` bool: the rows that match every clause."""
        import pyarrow.compute as pc

        out = np.ones(table.num_rows, dtype=bool)
        for clause in self.clauses:
            if clause.field not in table.column_names:
                raise ValueError(f"where {self.text!r}: the table has no column {clause.field!r}")
            column = table.column(clause.field)
            if pa.types.is_string(column.type) or pa.types.is_large_string(column.type):
                column = pc.utf8_lower(column)
            if clause.op == "in":
                values = list(clause.values)
                if any(isinstance(v, float) for v in values):  # compare an int column as floats
                    column, values = pc.cast(column, pa.float64()), [float(v) for v in values]
                hit = pc.is_in(column, value_set=pa.array(values, type=column.type))
                hit = pc.and_kleene(hit, pc.is_valid(column))
            elif clause.op == "between":
                lo, hi = (pa.scalar(v) for v in clause.values)
                hit = pc.and_kleene(pc.greater_equal(column, lo), pc.less_equal(column, hi))
            else:
                fn = {"=": pc.equal, "!=": pc.not_equal, "<": pc.less, "<=": pc.less_equal,
                      ">": pc.greater, ">=": pc.greater_equal}[clause.op]
                hit = fn(column, pa.scalar(clause.values[0]))
            out &= np.asarray(pc.fill_null(hit, False).to_numpy(zero_copy_only=False), dtype=bool)
        return out


def _tokens(text: str) -> list[_Token]:
    out = []
    pos = 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:  # only trailing whitespace left
            break
        kind = m.lastgroup
        start = m.start(kind)
        value = m.group(kind)
        if kind == "bad":
            if value in "\"'":
                raise _error(text, start, f"unterminated string (the {value} is never closed)")
            raise _error(text, start, f"unexpected character {value!r}")
        if kind == "str":
            value = value[1:-1]
        out.append(_Token(kind, value, start))
        pos = m.end()
    out.append(_Token("end", "", len(text)))
    return out


def _error(text: str, pos: int, what: str) -> ValueError:
    return ValueError(f"bad where expression {text!r}: {what} at character {pos + 1}")


def _found(tok: _Token) -> str:
    return "the end" if tok.kind == "end" else repr(tok.text)


def _is_kw(tok: _Token, word: str) -> bool:
    return tok.kind == "word" and tok.text.lower() == word


def _typed(text: str, tok: _Token, field: pa.Field) -> Any:
    """A value token as the column's type (raises naming field and token)."""
    if tok.kind not in ("word", "str"):
        raise _error(text, tok.pos, f"expected a value for {field.name}, found {_found(tok)}")
    raw = tok.text
    if pa.types.is_string(field.type):
        return raw.lower()
    if pa.types.is_boolean(field.type):
        if raw.lower() not in _BOOLS:
            raise _error(text, tok.pos, f"{field.name} is true or false, not {raw!r}")
        return _BOOLS[raw.lower()]
    number = raw.strip()
    if _INT.match(number) and len(number) <= 40:  # (longer: a float; int() refuses > 4300 digits)
        value = int(number)
        # Past int64 Arrow cannot compare it as an integer; as a float it still orders right.
        return value if pa.types.is_integer(field.type) and -_INT64 <= value < _INT64 else float(value)
    if _FLOAT.match(number):
        return float(number)
    raise _error(text, tok.pos, f"{field.name} holds numbers; {raw!r} is not a number")


def parse_where(text: str) -> Where:
    """Parse a ``where`` expression (the language is in the module docstring).

    Example:
        >>> w = parse_where("camera=NAVCAM and sol between 100 and 200")
        >>> [(c.field, c.op, c.values) for c in w.clauses]
        [('camera', '=', ('navcam',)), ('sol', 'between', (100, 200))]

    Raises:
        ValueError: the message quotes the expression and says what was
            wrong at which character (an unknown field lists the columns).
    """
    if not isinstance(text, str):
        raise ValueError(f"a where expression is text, got {type(text).__name__}")
    toks = _tokens(text)
    if toks[0].kind == "end":
        raise ValueError(f"bad where expression {text!r}: it is empty")
    fields = {f.name: f for f in INDEX_SCHEMA}
    clauses = []
    i = 0
    while True:
        tok = toks[i]
        if tok.kind != "word":
            raise _error(text, tok.pos, f"expected a field name, found {_found(tok)}")
        field = fields.get(tok.text.lower())
        if field is None:
            raise _error(text, tok.pos, f"unknown field {tok.text!r} (fields: {', '.join(INDEX_SCHEMA.names)})")
        op = toks[i + 1]
        if op.kind == "op":
            value = _typed(text, toks[i + 2], field)
            clauses.append(Clause(field.name, "=" if op.text == "==" else op.text, (value,)))
            i += 3
        elif _is_kw(op, "between"):
            lo = _typed(text, toks[i + 2], field)
            if not _is_kw(toks[i + 3], "and"):
                raise _error(text, toks[i + 3].pos, f"expected 'and' after '{field.name} between {toks[i + 2].text}', "
                             f"found {_found(toks[i + 3])}")
            hi = _typed(text, toks[i + 4], field)
            clauses.append(Clause(field.name, "between", (lo, hi)))
            i += 5
        elif _is_kw(op, "in"):
            if not (toks[i + 2].kind == "punct" and toks[i + 2].text == "("):
                raise _error(text, toks[i + 2].pos,
                             f"expected '(' after '{field.name} in', found {_found(toks[i + 2])}")
            values = []
            j = i + 3
            while True:
                values.append(_typed(text, toks[j], field))
                sep = toks[j + 1]
                if sep.kind == "punct" and sep.text == ")":
                    break
                if not (sep.kind == "punct" and sep.text == ","):
                    raise _error(text, sep.pos, f"expected ',' or ')' in the list of {field.name}, found {_found(sep)}")
                j += 2
            clauses.append(Clause(field.name, "in", tuple(values)))
            i = j + 2
        else:
            raise _error(text, op.pos, f"expected an operator ({', '.join(_OPS)}, ==, between, in) after "
                         f"{field.name!r}, found {_found(op)}")
        tok = toks[i]
        if tok.kind == "end":
            break
        if not _is_kw(tok, "and"):
            raise _error(text, tok.pos, f"expected 'and' or the end, found {_found(tok)}")
        i += 1
    return Where(text, tuple(clauses))


def select(table: pa.Table, where: str | Where | None = None) -> list[Path]:
    """The readable products of an index that match ``where``.

    Args:
        table: an index (:func:`read_index` / :func:`build_index`).
        where: an expression (:func:`parse_where`), a parsed :class:`Where`,
            or None / blank for every readable product.

    Returns:
        ``path`` of the matching readable rows, in index order (as found,
        not resolved).

    Raises:
        ValueError: a malformed expression (see :func:`parse_where`).
    """
    for name in ("path", "readable"):
        if name not in table.column_names:
            raise ArchiveIndexError(f"not an archive index: no column {name!r}")
    keep = np.asarray(table.column("readable").fill_null(False).to_numpy(zero_copy_only=False), dtype=bool)
    if isinstance(where, str) and where.strip():
        where = parse_where(where)
    if isinstance(where, Where):
        keep &= where.mask(table)
    elif where is not None and not isinstance(where, str):
        raise ValueError(f"where must be an expression (text) or None, got {type(where).__name__}")
    paths = table.column("path").to_pylist()
    return [Path(paths[i]) for i in np.flatnonzero(keep)]
