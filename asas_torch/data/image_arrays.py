"""Decoded image arrays to the one image convention, shared by every reader.

float32 grayscale ``(H, W)`` in ``[0, 1]``: :func:`to_grayscale_float` maps
any decoded array (integers by their bit depth, floats by their range),
:func:`combine_bands` turns bands into one grey image (601 luma), and
:class:`ImageReadError` is the one error every reader raises. Kept apart from
:mod:`.readers` (PIL) and :mod:`.pds` (PDS) so that neither imports the other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["ImageReadError", "LUMA_601", "to_grayscale_float", "combine_bands"]

#: ITU-R 601 luma weights (R, G, B).
LUMA_601 = np.array([0.299, 0.587, 0.114], dtype=np.float64)


class ImageReadError(ValueError):
    """An image file is missing, of an unknown kind, or cannot be decoded.

    The message names the file and the cause; ``path`` and ``reason`` hold
    them separately (the archive loader records them for skipped files).
    """

    def __init__(self, path: str | Path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def _int_scale(dtype: np.dtype, bits: int | None) -> float:
    """The value that maps to 1.0 for integer data of ``dtype``."""
    info = np.iinfo(dtype)
    if bits is not None and 0 < bits <= info.bits:
        return float(2 ** (bits - 1) - 1 if info.min < 0 else 2**bits - 1)
    return float(info.max)


def to_grayscale_float(array: np.ndarray, bits: int | None = None, channels_first: bool = False) -> np.ndarray:
    """Convert a decoded image array to float32 grayscale in ``[0, 1]``.

    Args:
        array: ``(H, W)``, ``(H, W, C)`` (or ``(C, H, W)`` with
            ``channels_first``) of any integer, bool or float dtype.
        bits: significant bits per sample (a PDS ``SAMPLE_BITS``) or None to
            use the dtype's full range.
        channels_first: the band axis is the first one (PDS layout).

    Returns:
        ``(H, W)`` float32 array in ``[0, 1]``.

    Raises:
        ValueError: the array is not 2-D or 3-D, or is empty.
    """
    if isinstance(array, np.ma.MaskedArray):
        # PDS special constants (missing / saturated) come masked; count them as 0.
        array = array.filled(0)
    array = np.asarray(array)
    if array.ndim == 3:
        if not channels_first:
            array = np.moveaxis(array, -1, 0)
        if array.shape[0] == 1:
            array = array[0]
    if array.ndim not in (2, 3) or array.size == 0:
        raise ValueError(f"expected a 2-D image or a 3-D stack of bands, got shape {array.shape}")

    # Scale to [0, 1] first, then combine bands, so all bands share one scale.
    if array.dtype == bool:
        data = array.astype(np.float64)
    elif np.issubdtype(array.dtype, np.integer):
        data = np.clip(array.astype(np.float64), 0, None) / _int_scale(array.dtype, bits)
    elif np.issubdtype(array.dtype, np.floating):
        data = np.nan_to_num(array.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        lo, hi = float(data.min()), float(data.max())
        if lo < 0.0:
            data = (data - lo) / (hi - lo) if hi > lo else np.zeros_like(data)
        elif hi > 1.0:
            data = data / hi
    else:
        raise ValueError(f"unsupported sample type {array.dtype}")

    if data.ndim == 3:
        data = combine_bands(data)
    return np.clip(data, 0.0, 1.0).astype(np.float32)


def combine_bands(data: np.ndarray) -> np.ndarray:
    """``(bands, H, W)`` -> ``(H, W)`` float64: 3 or 4 bands (RGB, RGBA) by
    the 601 luma weights of the colour bands, 2 (grey + alpha) the first,
    any other count averaged."""
    n = data.shape[0]
    if n in (3, 4):
        return np.tensordot(LUMA_601, np.asarray(data[:3], dtype=np.float64), axes=1)
    if n == 2:
        return np.asarray(data[0], dtype=np.float64)
    return np.asarray(data, dtype=np.float64).mean(axis=0)

