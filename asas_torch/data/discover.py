"""Product discovery: expand archive inputs (folders, globs, files) into the
list of image products to read, one entry per product.

A PDS product often comes as two files; :func:`find_images` lists it once:

=====================================  ===================  ==============
files                                  kept                 dropped
=====================================  ===================  ==============
``X.IMG`` + detached ``X.LBL``         ``X.IMG``            ``X.LBL``
``x.img`` + ``x.img.lbl`` (MER)        ``x.img``            ``x.img.lbl``
``X.xml`` (PDS4) + its data file       ``X.xml``            the data file
=====================================  ===================  ==============

Suffixes and names are compared without regard to case. A PDS3 data file
and its label are twins when they sit in the same folder and the label's
name is the data file's stem or its full name plus ``.lbl``. A PDS4 label's
data file is an ``.img`` beside it with the same stem, or any file the label
names in a ``<file_name>`` element (read from the label's first 256 KiB,
only when the label says it is PDS4). The rule holds across all inputs: a
label and its data file given as two explicit files are one product too.

Example:
    >>> from asas_torch.data.discover import find_images
    >>> find_images(["volume/", "extra/*.png"], exclude=["volume/out"])  # doctest: +SKIP
    [PosixPath('volume/sol3423/NRB_701384494RAD_F0933408NCAM00200M1.IMG'), ...]
"""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path
from typing import Iterable, Sequence

from asas_torch.data.readers import IMAGE_SUFFIXES

__all__ = ["ArchiveError", "find_images", "drop_label_twins"]

_GLOB_CHARS = set("*?[")
#: PDS3 data files whose detached label may sit beside them.
_PDS3_DATA = (".img",)
_PDS3_LABEL = ".lbl"
_PDS4_LABEL = ".xml"
#: How much of an ``.xml`` is read to find the data files it names.
_XML_HEAD = 256 * 1024
_FILE_NAME = re.compile(rb"<(?:\w+:)?file_name>\s*([^<]+?)\s*</(?:\w+:)?file_name>", re.IGNORECASE)


class ArchiveError(ValueError):
    """An archive input (folder, glob, file) names nothing usable."""


def _is_image(p: Path) -> bool:
    return p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()


def _inside(path: Path, folders: Sequence[Path]) -> bool:
    return any(path == f or f in path.parents for f in folders)


def _walk(folder: Path, excluded: Sequence[Path]) -> list[Path]:
    """Image files under ``folder``, never descending into ``excluded``."""
    hits = []
    for dirpath, dirnames, filenames in os.walk(folder):
        here = Path(dirpath)
        # Prune excluded folders before descending (an output folder may
        # hold thousands of overlays).
        dirnames[:] = [d for d in dirnames if not _inside((here / d).resolve(), excluded)]
        hits.extend(p for p in (here / name for name in filenames) if _is_image(p))
    return hits


def _pds4_named_files(label: Path) -> list[str]:
    """The ``<file_name>`` entries of a PDS4 label (lower case), or [] when
    the file is not one (an ``.xml`` sidecar of some other kind)."""
    try:
        with open(label, "rb") as f:
            head = f.read(_XML_HEAD)
    except OSError:
        return []
    if b"pds.nasa.gov/pds4" not in head.lower() and b"product_observational" not in head.lower():
        return []
    return [m.decode("utf-8", "replace").strip().lower() for m in _FILE_NAME.findall(head)]


def drop_label_twins(paths: Iterable[Path]) -> list[Path]:
    """Keep one entry per PDS product (see the module docstring), in order.

    Args:
        paths: candidate files (any mix of folders' contents and explicit
            files).

    Returns:
        ``paths`` without the PDS3 detached labels whose data file is also
        listed and without the data files of listed PDS4 labels.
    """
    paths = list(paths)
    # (resolved folder, lower-case name) of each listed file.
    keyed = [(p.resolve().parent, p.name.lower()) for p in paths]
    present = set(keyed)
    drop: set[tuple[Path, str]] = set()
    for p, (folder, name) in zip(paths, keyed):
        suffix = p.suffix.lower()
        if suffix == _PDS3_LABEL:
            stem = name[: -len(_PDS3_LABEL)]
            # X.LBL beside X.IMG, or x.img.lbl beside x.img.
            twins = {stem + s for s in _PDS3_DATA} | ({stem} if stem.endswith(_PDS3_DATA) else set())
            if any((folder, t) in present for t in twins):
                drop.add((folder, name))
        elif suffix == _PDS4_LABEL:
            stem = name[: -len(_PDS4_LABEL)]
            data = {(folder, stem + s) for s in _PDS3_DATA}
            data |= {(folder, Path(n).name) for n in _pds4_named_files(p)}
            data.discard((folder, name))
            drop |= data & present
    return [p for p, k in zip(paths, keyed) if k not in drop]


def find_images(
    inputs: str | Path | Sequence[str | Path],
    exclude: Sequence[str | Path] = (),
) -> list[Path]:
    """Expand archive inputs into a sorted list of image products, no duplicates.

    Args:
        inputs: folders (searched recursively for
            :data:`~asas_torch.data.readers.IMAGE_SUFFIXES`, hidden files
            skipped), glob patterns (``**`` allowed) and files (taken as
            given, whatever the suffix).
        exclude: folders whose contents are never returned, however they
            are reached (``asas classify`` passes its output folder, so an
            ``--out`` inside the inputs never classifies its own overlays).

    Returns:
        The paths as found (not resolved), sorted by their text,
        de-duplicated by resolved path, one entry per PDS product (label
        twins dropped, see the module docstring).

    Raises:
        ArchiveError: a file or folder does not exist, a folder holds no
            images (outside ``exclude``), or a glob matches none (each
            naming the input).
    """
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    excluded = [Path(e).resolve() for e in exclude]
    where = f" outside the excluded folders ({', '.join(map(str, exclude))})" if excluded else ""
    found: list[Path] = []
    for item in inputs:
        text = str(item)
        p = Path(text)
        if p.is_dir():
            hits = [q for q in _walk(p, excluded) if not _inside(q.resolve(), excluded)]
            if not hits:
                raise ArchiveError(f"{p}: folder holds no images{where} (looked for {', '.join(IMAGE_SUFFIXES)})")
            found.extend(hits)
        elif p.is_file():
            if not _inside(p.resolve(), excluded):
                found.append(p)
        elif _GLOB_CHARS & set(text):
            matched = (Path(m) for m in glob.glob(text, recursive=True))
            hits = [q for q in matched if _is_image(q) and not _inside(q.resolve(), excluded)]
            if not hits:
                raise ArchiveError(f"{text}: pattern matches no image files{where}")
            found.extend(hits)
        else:
            raise ArchiveError(f"{text}: no such file or folder")
    unique: dict[Path, Path] = {}
    for q in found:
        unique.setdefault(q.resolve(), q)
    return drop_label_twins(sorted(unique.values(), key=str))
