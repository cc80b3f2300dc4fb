"""What an archive run writes, and how it reads it back to resume.

Layout of ``OUT/``:

- ``cells/part-<run>-<partition>.parquet`` (or ``.csv``): the cell rows of
  one partition of products, written to a temporary name, flushed to disk
  and renamed, so a part is either complete or absent. The schema is
  :data:`CELL_SCHEMA` (one row per cell, the product's label metadata
  repeated on each row; Parquet stores repeats dictionary-encoded). A
  Parquet part also carries, in its footer's key-value metadata under
  ``asas``, the list of product keys it holds and its per-class counts, so
  resuming and totalling read footers, not rows.
- ``overlays/<name>.png`` (:func:`~asas_torch.archive.overlays.overlay_name`).
- ``skipped.csv`` (path, reason), ``summary.json``, ``config.yaml`` (the
  resolved config of the run), and with ``--format csv`` a merged
  ``cells.csv``.

A product counts as done exactly when its key is in a complete part; a
partition that is written twice (a retried task) writes the same name, so
it is still counted once.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa

from asas_torch.atomic import atomic_write_text, fsync_dir, temp_path

__all__ = ["CELL_SCHEMA", "FORMATS", "cells_table", "write_part", "part_files", "part_infos", "done_keys", "archive_totals",
           "write_skipped", "read_cells", "merge_csv", "clean_temporaries"]

#: Output formats of the cell rows.
FORMATS = ("parquet", "csv")

#: One row per classified cell.
CELL_SCHEMA = pa.schema([
    pa.field("image", pa.string(), nullable=False),      # the product's key: its resolved path
    pa.field("path", pa.string(), nullable=False),       # the path as found / given
    pa.field("product_id", pa.string()),                 # PDS PRODUCT_ID (file stem for plain images)
    pa.field("instrument", pa.string()),                 # PDS INSTRUMENT_ID
    pa.field("product_type", pa.string()),               # RAD, RAS, FFL, EDN, ...
    pa.field("sol", pa.int32()),                         # PLANET_DAY_NUMBER
    pa.field("sclk", pa.float64()),                      # SPACECRAFT_CLOCK_START_COUNT
    pa.field("start_time", pa.string()),                 # START_TIME (UTC, ISO 8601)
    pa.field("rover_pitch_deg", pa.float32()),           # rover attitude at image time
    pa.field("rover_roll_deg", pa.float32()),
    pa.field("row", pa.int32(), nullable=False),         # cell's top-left pixel in the product
    pa.field("col", pa.int32(), nullable=False),
    pa.field("label", pa.string(), nullable=False),      # class name, or "unknown"
    pa.field("confidence", pa.float32(), nullable=False),
])

_META_COLUMNS = ("product_id", "instrument", "product_type", "sol", "sclk", "start_time", "rover_pitch_deg",
                 "rover_roll_deg")
_PART_GLOB = "part-*"


def cells_table(images: Sequence[dict], names: Sequence[str]) -> pa.Table:
    """The rows of classified products as a :data:`CELL_SCHEMA` table.

    Args:
        images: per product ``key, path, meta (dict), origins (n, 2),
            labels (n,) class indices, confidence (n,)``.
        names: class names by index (the last one may be "unknown").
    """
    counts = np.array([len(im["labels"]) for im in images], dtype=np.int64)
    n = int(counts.sum())
    which = pa.array(np.repeat(np.arange(len(images), dtype=np.int32), counts), pa.int32())

    def per_image(values, typ):
        # Repeat one value per product over its cells, in C++ (dictionary decode).
        return pa.DictionaryArray.from_arrays(which, pa.array(values, typ)).dictionary_decode()

    cols = {"image": per_image([im["key"] for im in images], pa.string()),
            "path": per_image([im["path"] for im in images], pa.string())}
    for f in CELL_SCHEMA:
        if f.name in _META_COLUMNS:
            cols[f.name] = per_image([im["meta"].get(f.name) for im in images], f.type)
    origins = np.concatenate([np.asarray(im["origins"]).reshape(-1, 2) for im in images]) if images else np.zeros((0, 2))
    labels = np.concatenate([np.asarray(im["labels"]) for im in images]) if images else np.zeros(0, np.int64)
    conf = np.concatenate([np.asarray(im["confidence"]) for im in images]) if images else np.zeros(0)
    cols["row"] = pa.array(origins[:, 0].astype(np.int32))
    cols["col"] = pa.array(origins[:, 1].astype(np.int32))
    cols["label"] = pa.DictionaryArray.from_arrays(pa.array(labels.astype(np.int32)),
                                                   pa.array(list(names), pa.string())).dictionary_decode()
    cols["confidence"] = pa.array(conf.astype(np.float32))
    assert all(len(c) == n for c in cols.values())
    return pa.Table.from_pydict(cols, schema=CELL_SCHEMA)


def write_part(table: pa.Table, out_dir: str | Path, part_id: str, fmt: str = "parquet",
               class_counts: dict | None = None) -> Path:
    """Write one partition's rows as ``OUT/cells/part-<part_id>.<fmt>``,
    complete or not at all (temporary file, fsync, rename)."""
    if fmt not in FORMATS:
        raise ValueError(f"output format {fmt!r} is not allowed; expected one of {', '.join(FORMATS)}")
    folder = Path(out_dir) / "cells"
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"part-{part_id}.{fmt}"
    tmp = temp_path(final)
    keys = list(dict.fromkeys(table.column("image").to_pylist())) if table.num_rows else []
    if fmt == "parquet":
        import pyarrow.parquet as pq

        info = {"images": keys, "cells": table.num_rows, "class_counts": class_counts or {}}
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), b"asas": json.dumps(info).encode()})
        pq.write_table(table, tmp, compression="zstd")
    else:
        import pyarrow.csv as pacsv

        pacsv.write_csv(table, tmp)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)
    fsync_dir(folder)
    return final


def part_files(out_dir: str | Path) -> list[Path]:
    """The complete part files under ``OUT/cells``, sorted by name."""
    folder = Path(out_dir) / "cells"
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob(_PART_GLOB) if p.suffix in (".parquet", ".csv") and p.is_file())


def _read_csv_columns(path: Path, columns: list[str]) -> pa.Table:
    import pyarrow.csv as pacsv

    return pacsv.read_csv(
        path,
        parse_options=pacsv.ParseOptions(newlines_in_values=True),
        convert_options=pacsv.ConvertOptions(include_columns=columns,
                                             column_types={c: CELL_SCHEMA.field(c).type for c in columns}),
    )


def _part_info(path: Path) -> dict:
    """``images`` (keys), ``cells``, ``class_counts`` of one complete part."""
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        meta = pq.read_schema(path).metadata or {}
        if b"asas" in meta:
            return json.loads(meta[b"asas"])
        table = pq.read_table(path, columns=["image", "label"])
    else:
        table = _read_csv_columns(path, ["image", "label"])
    counts = table.column("label").value_counts().to_pylist() if table.num_rows else []
    return {"images": list(dict.fromkeys(table.column("image").to_pylist())), "cells": table.num_rows,
            "class_counts": {c["values"]: int(c["counts"]) for c in counts}}


def part_infos(out_dir: str | Path, known: dict | None = None) -> dict[Path, dict]:
    """:func:`_part_info` of every complete part under ``OUT/cells``; parts
    already in ``known`` (an earlier result) are not read again, so a run
    reads each footer once: at its start, and its own new parts at its end."""
    known = known or {}
    return {p: known[p] if p in known else _part_info(p) for p in part_files(out_dir)}


def done_keys(infos: dict[Path, dict]) -> set[str]:
    """Keys of every product in the parts of :func:`part_infos` (what a
    resume skips)."""
    return {key for info in infos.values() for key in info["images"]}


def archive_totals(infos: dict[Path, dict]) -> dict:
    """Products, cells and cells per class over the parts of
    :func:`part_infos`: the whole archive as classified so far, however many
    runs it took."""
    counts: dict[str, int] = {}
    for info in infos.values():
        for k, v in info["class_counts"].items():
            counts[k] = counts.get(k, 0) + int(v)
    return {"images": len(done_keys(infos)), "cells": sum(int(i["cells"]) for i in infos.values()),
            "class_counts": counts, "parts": len(infos)}


def write_skipped(out_dir: str | Path, skipped: Iterable[tuple[str, str]]) -> Path:
    """``OUT/skipped.csv``: ``path, reason`` of every product skipped."""
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["path", "reason"])
    w.writerows([str(p), r] for p, r in skipped)
    return atomic_write_text(Path(out_dir) / "skipped.csv", buf.getvalue())


def read_cells(out_dir: str | Path, columns: Sequence[str] | None = None) -> pa.Table:
    """Every complete part's rows as one :data:`CELL_SCHEMA` table (or just
    ``columns``), in part order: what a run wrote, ready for pandas
    (``.to_pandas()``)."""
    import pyarrow.parquet as pq

    names = list(columns) if columns else CELL_SCHEMA.names
    schema = pa.schema([CELL_SCHEMA.field(c) for c in names])
    tables = [(pq.read_table(p, columns=names) if p.suffix == ".parquet" else _read_csv_columns(p, names))
              .select(names).cast(schema) for p in part_files(out_dir)]
    return pa.concat_tables(tables) if tables else schema.empty_table()


def merge_csv(out_dir: str | Path) -> Path:
    """``OUT/cells.csv``: every complete part's rows in one CSV (for small
    runs), rebuilt from the parts and replaced atomically."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    final = Path(out_dir) / "cells.csv"
    tmp = temp_path(final)
    with pacsv.CSVWriter(tmp, CELL_SCHEMA) as writer:
        for p in part_files(out_dir):
            table = pq.read_table(p) if p.suffix == ".parquet" else _read_csv_columns(p, CELL_SCHEMA.names)
            writer.write_table(table.select(CELL_SCHEMA.names).cast(CELL_SCHEMA))
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)
    return final


def clean_temporaries(out_dir: str | Path) -> int:
    """Remove temporary files that an interrupted run left (never complete
    parts); returns how many."""
    n = 0
    for folder in (Path(out_dir), Path(out_dir) / "cells"):
        if folder.is_dir():
            for p in folder.glob(".*.tmp"):
                p.unlink(missing_ok=True)
                n += 1
    return n
