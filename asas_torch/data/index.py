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

:func:`select` filters with the ``where`` language of
:mod:`asas_torch.data.where` (for example ``camera=NAVCAM and sol between
100 and 200``) over the columns above; no Python is evaluated.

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
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from asas_torch.atomic import fsync_dir, temp_path
from asas_torch.machine import default_workers
from asas_torch.data.discover import find_images
from asas_torch.data import where as where_language
from asas_torch.data.readers import PDS_SUFFIXES
from asas_torch.data.where import Clause, Where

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


def parse_where(text: str) -> Where:
    """Parse a ``where`` expression over the index's columns
    (:func:`asas_torch.data.where.parse_where` with :data:`INDEX_SCHEMA`).

    Example:
        >>> w = parse_where("camera=NAVCAM and sol between 100 and 200")
        >>> [(c.field, c.op, c.values) for c in w.clauses]
        [('camera', '=', ('navcam',)), ('sol', 'between', (100, 200))]
    """
    return where_language.parse_where(text, INDEX_SCHEMA)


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
