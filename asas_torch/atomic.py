"""Writing files so that they are complete or absent: a temporary name beside
the target, flushed to disk, renamed over it, and the folder's entry flushed
too (POSIX rename is atomic; the folder fsync makes the rename survive a
power loss). Every writer of a file that must survive a crash uses this."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

__all__ = ["fsync_dir", "temp_path", "atomic_write_bytes", "atomic_write_text"]


def fsync_dir(folder: str | Path) -> None:
    """Flush a folder's entries (after a rename into it); a no-op where the
    filesystem does not let a folder be opened or synced."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_path(final: str | Path) -> Path:
    """A hidden temporary name beside ``final``, unique per process and
    attempt (a retried task never writes into another attempt's file)."""
    final = Path(final)
    return final.with_name(f".{final.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path``: complete or not at all."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path``: complete or not at all."""
    return atomic_write_bytes(path, text.encode("utf-8"))
