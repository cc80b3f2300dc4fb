"""Checked checkpoint files: ``torch.save`` dicts that refuse any damage.

A checked checkpoint is an ordinary ``torch.save`` zip of a dict (it still
opens with ``torch.load(path, weights_only=True)``) with two checks:

- a **content checksum**: the payload carries ``content_sha256``, the SHA-256
  of a canonical encoding of every other field (keys, strings, numbers, and
  each tensor's dtype, shape and raw bytes); it survives re-zipping and names
  what the file *means*;
- a **file checksum**: a trailer line ``ASAS-CHECKPOINT-SHA256 <hex>`` after
  the zip (zip readers, torch's included, ignore trailing bytes) holds the
  SHA-256 of every zip byte, so a flipped byte in zip metadata or alignment
  padding, which changes no value, is refused too.

Writes are atomic: a temporary file in the same folder, fsync, rename over
the target, fsync of the folder; a crash leaves the old file or the new one.

Files without either check (written before these existed) load with an
:class:`UncheckedCheckpointWarning` by default (``legacy="warn"``), or are
refused (``legacy="refuse"``). A file that has one check but not the other
was damaged and is refused.

Example:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> p = save_checked({"w": torch.ones(2)}, Path(tempfile.mkdtemp()) / "m.pt")
    >>> load_checked(p, "model")["w"]
    tensor([1., 1.])
"""

from __future__ import annotations

import hashlib
import io
import os
import struct
import warnings
from pathlib import Path
from typing import Any

from asas_torch.atomic import atomic_write_bytes

__all__ = [
    "CheckpointError",
    "UncheckedCheckpointWarning",
    "CONTENT_KEY",
    "TRAILER",
    "content_sha256",
    "save_checked",
    "load_checked",
    "is_checked",
]

#: Payload key of the content checksum.
CONTENT_KEY = "content_sha256"
#: Start of the file-checksum trailer line (after the zip).
TRAILER = b"\nASAS-CHECKPOINT-SHA256 "
_TRAILER_LEN = len(TRAILER) + 64 + 1  # marker, hex digest, newline


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable, damaged or not what was asked for."""


class UncheckedCheckpointWarning(UserWarning):
    """A checkpoint without checksums (an old file) was loaded unchecked."""


# ------------------------------------------------------------ content hash
def _feed(h, value: Any, where: str) -> None:
    """Feed a canonical, unambiguous encoding of ``value`` (type tag, length
    prefix, then the bytes) into ``h``."""
    import torch

    def tag(t: bytes, data: bytes) -> None:
        h.update(t + struct.pack("<Q", len(data)) + data)

    if value is None:
        tag(b"N", b"")
    elif isinstance(value, bool):
        tag(b"b", b"1" if value else b"0")
    elif isinstance(value, int):
        tag(b"i", str(value).encode())
    elif isinstance(value, float):
        tag(b"f", value.hex().encode())
    elif isinstance(value, str):
        tag(b"s", value.encode("utf-8", "surrogatepass"))
    elif isinstance(value, bytes):
        tag(b"y", value)
    elif isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        tag(b"T", f"{t.dtype}|{tuple(t.shape)}".encode())
        raw = t.reshape(-1).view(torch.uint8) if t.numel() else torch.zeros(0, dtype=torch.uint8)
        tag(b"B", raw.numpy().tobytes())
    elif isinstance(value, dict):
        tag(b"d", str(len(value)).encode())
        for key in sorted(value, key=lambda k: (type(k).__name__, str(k))):
            _feed(h, key, where)
            _feed(h, value[key], f"{where}.{key}")
    elif isinstance(value, (list, tuple)):
        tag(b"l" if isinstance(value, list) else b"t", str(len(value)).encode())
        for i, item in enumerate(value):
            _feed(h, item, f"{where}[{i}]")
    elif isinstance(value, torch.dtype):
        tag(b"D", str(value).encode())
    elif isinstance(value, torch.Size):
        tag(b"S", str(tuple(value)).encode())
    else:
        raise TypeError(f"{where}: cannot checksum a {type(value).__name__} (use tensors, numbers, strings, lists, dicts)")


def content_sha256(payload: dict) -> str:
    """Hex SHA-256 of a payload's content (every field except ``content_sha256``)."""
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in payload.items() if k != CONTENT_KEY}, "payload")
    return h.hexdigest()


# ------------------------------------------------------------------ write
def save_checked(payload: dict, path: str | Path, what: str = "checkpoint") -> Path:
    """Write ``payload`` (a dict of tensors, numbers, strings, lists, dicts)
    as a checked checkpoint, atomically.

    Args:
        payload: what to save; must not use the key ``content_sha256``.
        path: the file to write (its folder is created).
        what: what the file is, for error messages ("terrain library").

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        IsADirectoryError: ``path`` is a folder.
        TypeError / ValueError: the payload is not a dict or holds a type
            that cannot be checksummed.
    """
    import torch

    path = Path(path)
    if not isinstance(payload, dict):
        raise TypeError(f"{path}: a {what} payload must be a dict, got {type(payload).__name__}")
    if CONTENT_KEY in payload:
        raise ValueError(f"{path}: the payload key {CONTENT_KEY!r} is reserved for the checksum")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; name the {what} file to write (e.g. {path / 'model.pt'})")
    full = dict(payload)
    full[CONTENT_KEY] = content_sha256(payload)
    buf = io.BytesIO()
    torch.save(full, buf)
    raw = buf.getvalue()
    data = raw + TRAILER + hashlib.sha256(raw).hexdigest().encode() + b"\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, data)


# ------------------------------------------------------------------- read
def _split_trailer(raw: bytes) -> tuple[bytes, str | None]:
    """(zip bytes, hex file digest or None when there is no trailer)."""
    if len(raw) >= _TRAILER_LEN and raw.endswith(b"\n") and raw[-_TRAILER_LEN:].startswith(TRAILER):
        return raw[:-_TRAILER_LEN], raw[-65:-1].decode("ascii", "replace")
    return raw, None


def is_checked(path: str | Path) -> bool:
    """Whether ``path`` ends with a file-checksum trailer (it may still be damaged)."""
    with open(path, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        fh.seek(max(0, size - _TRAILER_LEN))
        return _split_trailer(fh.read())[1] is not None


def load_checked(path: str | Path, what: str, legacy: str = "warn") -> dict:
    """Read and verify a checkpoint written by :func:`save_checked`.

    Args:
        path: the file.
        what: what it should be, for messages ("terrain library", "CNN weights").
        legacy: a file with no checksums at all (written before they
            existed): ``"warn"`` loads it with an
            :class:`UncheckedCheckpointWarning`, ``"refuse"`` raises.

    Returns:
        The payload dict, without ``content_sha256``.

    Raises:
        CheckpointError: the file is missing, not a file, unreadable by
            ``torch.load(weights_only=True)``, not a dict, fails either
            checksum, or is unchecked with ``legacy="refuse"``. The message
            names the file.
    """
    import torch

    if legacy not in ("warn", "refuse"):
        raise ValueError(f"legacy: must be 'warn' or 'refuse', got {legacy!r}")
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: {what} file not found")
    if not path.is_file():
        raise CheckpointError(f"{path}: is not a file (a {what} file was expected)")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the {what} file ({exc.strerror or exc})") from None
    body, file_digest = _split_trailer(raw)
    if file_digest is not None and hashlib.sha256(body).hexdigest() != file_digest:
        raise CheckpointError(f"{path}: file checksum mismatch: the {what} file is damaged; refusing to load it")
    try:
        data = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"{path}: not a readable {what} file ({type(exc).__name__}: {first})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: not a {what} file (holds a {type(data).__name__}, not a dict)")
    stored = data.pop(CONTENT_KEY, None)
    if stored is None and file_digest is None:
        if legacy == "refuse":
            raise CheckpointError(f"{path}: the {what} file has no checksum (an old file); re-save it to add one")
        warnings.warn(
            f"{path}: the {what} file has no checksum (written by an older version); loaded unchecked. "
            "Re-save it to add one.",
            UncheckedCheckpointWarning,
            stacklevel=2,
        )
        return data
    if stored is None or file_digest is None:
        missing = "content checksum" if stored is None else "file-checksum trailer"
        raise CheckpointError(f"{path}: the {what} file lacks its {missing}: it is damaged; refusing to load it")
    try:
        actual = content_sha256(data)
    except TypeError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    if actual != stored:
        raise CheckpointError(f"{path}: content checksum mismatch: the {what} file is damaged; refusing to load it")
    return data
