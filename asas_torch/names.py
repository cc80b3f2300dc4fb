"""Terrain names: what a name may be, and the only way one goes into a path.

A terrain name comes from configs, prior files, logs, the command line and
``add_terrain``; it ends up in file names (``thresholds_<terrain>.png``). So a
name is letters, digits, ``_`` and ``-`` only (1-64 characters), checked
where it enters, and :func:`terrain_path` checks it again and that the path
stays inside its folder.
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["TERRAIN_NAME", "check_terrain_name", "terrain_path"]

#: A valid terrain name.
TERRAIN_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


def check_terrain_name(name, where: str = "terrain") -> str:
    """``name`` if it is a valid terrain name, else ``ValueError`` naming
    ``where`` and the rule.

    Example:
        >>> check_terrain_name("sand")
        'sand'
    """
    if not isinstance(name, str) or TERRAIN_NAME.fullmatch(name) is None:
        raise ValueError(
            f"{where}: {name!r} is not a valid terrain name (1-64 letters, digits, '_' or '-')"
        )
    return name


def terrain_path(folder: str | Path, prefix: str, name: str, suffix: str) -> Path:
    """``folder / f"{prefix}{name}{suffix}"``, refusing a name that is not a
    valid terrain name or a result outside ``folder``."""
    folder = Path(folder)
    check_terrain_name(name)
    path = folder / f"{prefix}{name}{suffix}"
    if path.resolve().parent != folder.resolve():
        raise ValueError(f"terrain {name!r}: the file {path} would lie outside {folder}")
    return path
