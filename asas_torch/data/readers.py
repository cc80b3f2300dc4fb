"""Image readers: PNG / JPEG / TIFF through PIL, NASA PDS products through pdr.

Every reader returns one ``float32`` grayscale array ``(H, W)`` in ``[0, 1]``:

- colour is converted with the ITU-R 601 luma weights ``0.299 R + 0.587 G +
  0.114 B`` (what PIL's ``convert("L")`` does, and how the Mars cells in
  ``../shared/data/mars`` were made); an alpha channel is dropped;
- integer data is divided by the largest value of its bit depth: 8-bit by
  255, 16-bit by 65535, and a PDS product by ``2**bits - 1`` where ``bits``
  is the bit length of the label's ``SAMPLE_BIT_MASK`` when it has one (12-bit
  samples stored in 16-bit words then span ``[0, 1]``), else its
  ``SAMPLE_BITS``; signed integers are clipped at 0 and divided by their positive
  maximum;
- floating-point data already inside ``[0, 1]`` is kept as is; non-negative
  float data with a maximum above 1 is divided by its maximum (a pure scale,
  which the later intensity normalisation undoes anyway); float data with
  negative values is min-max scaled to ``[0, 1]``; NaN / inf become 0;
- a multi-band PDS image ``(bands, H, W)`` with 3 bands is taken as RGB (601
  weights), any other band count is averaged.

Failures raise :class:`ImageReadError` (a ``ValueError``) naming the file and
the cause, never a bare library traceback.

Example:
    >>> from asas_torch.data.readers import read_image
    >>> img = read_image("frame.png")  # doctest: +SKIP
    >>> img.dtype, img.ndim  # doctest: +SKIP
    (dtype('float32'), 2)
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

__all__ = [
    "ImageReadError",
    "IMAGE_SUFFIXES",
    "PIL_SUFFIXES",
    "PDS_SUFFIXES",
    "read_image",
    "to_grayscale_float",
]

#: Suffixes (lower case) decoded by PIL.
PIL_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
#: Suffixes handed to pdr: PDS3 data files with attached or detached labels
#: (``.img``), PDS3 detached labels (``.lbl``) and PDS4 labels (``.xml``).
PDS_SUFFIXES = (".img", ".lbl", ".xml")
#: Every suffix :func:`read_image` accepts (lower case, with the dot).
IMAGE_SUFFIXES = PIL_SUFFIXES + PDS_SUFFIXES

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
        n = data.shape[0]
        if n in (3, 4):  # RGB or RGBA: luma of the colour bands, alpha dropped
            data = np.tensordot(LUMA_601, data[:3], axes=1)
        elif n == 2:  # grey + alpha
            data = data[0]
        else:
            data = data.mean(axis=0)
    return np.clip(data, 0.0, 1.0).astype(np.float32)


def _read_pil(path: Path) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode in ("L", "1", "I;16", "I;16B", "I;16L", "I;16N", "F"):
                arr = np.array(im)
                if mode == "1":
                    arr = arr.astype(bool)
            elif mode == "I":
                arr = np.array(im)
                # 32-bit integer mode is how PIL opens some 16-bit files;
                # treat values that fit 16 bits as 16-bit data.
                if arr.min() >= 0 and arr.max() <= 65535:
                    arr = arr.astype(np.uint16)
            elif mode in ("RGB", "RGBA", "P", "PA", "LA", "CMYK", "YCbCr", "LAB", "HSV", "RGBX", "La"):
                # PIL's own 601 conversion: bit-identical to how the Mars cells were made.
                arr = np.array(im.convert("L"))
            else:
                arr = np.array(im)
    except Image.DecompressionBombError as exc:
        raise ImageReadError(path, f"image too large for PIL's safety limit ({exc})") from None
    except Exception as exc:  # PIL raises many kinds (OSError, SyntaxError, ValueError, ...)
        if path.suffix.lower() in (".tif", ".tiff"):
            return _read_tifffile(path, exc)
        raise ImageReadError(path, f"cannot decode image ({type(exc).__name__}: {exc})") from None
    return to_grayscale_float(arr)


def _read_tifffile(path: Path, pil_error: Exception) -> np.ndarray:
    # PIL cannot open some TIFFs (multi-channel 16-bit, odd compressions).
    try:
        import tifffile
    except ImportError:
        raise ImageReadError(path, f"cannot decode TIFF ({type(pil_error).__name__}: {pil_error})") from None
    try:
        arr = tifffile.imread(path)
    except Exception as exc:  # tifffile raises many kinds; report them all the same way
        raise ImageReadError(path, f"cannot decode TIFF ({type(exc).__name__}: {exc})") from None
    arr = np.squeeze(arr)
    if arr.ndim == 3 and arr.shape[0] in (3, 4) and arr.shape[-1] not in (3, 4):
        return to_grayscale_float(arr, channels_first=True)
    return to_grayscale_float(arr)


def _pds_image(data, path: Path) -> tuple[np.ndarray, str]:
    """Pick the image array out of a ``pdr.Data`` object."""
    keys = list(data.keys())
    preferred = [k for k in keys if k.upper() == "IMAGE"] + [k for k in keys if "IMAGE" in k.upper()]
    others = [k for k in keys if k not in preferred]
    errors = []
    for key in preferred + others:
        if key.upper() in ("LABEL", "TABLE") or key.upper().endswith("_TABLE"):
            continue
        try:
            value = data[key]
        except Exception as exc:  # pdr raises assorted errors for broken objects
            errors.append(f"{key}: {type(exc).__name__}: {exc}")
            continue
        if isinstance(value, np.ndarray) and value.ndim in (2, 3) and value.size > 0:
            return value, key
    detail = f" ({'; '.join(errors)})" if errors else ""
    raise ImageReadError(path, f"no image array in the PDS product (objects: {', '.join(keys) or 'none'}){detail}")


def _bits_value(value) -> int | None:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value > 0:
        return int(value)
    if isinstance(value, str):  # e.g. "2#0000111111111111#" if the parser left it as text
        text = value.strip().strip("#")
        try:
            if "#" in text:
                base, digits = text.split("#", 1)
                return int(digits.strip("#"), int(base))
            return int(text)
        except ValueError:
            return None
    return None


def _pds_label_value(data, key: str, name: str):
    meta = getattr(data, "metadata", None)
    if meta is None:
        return None
    for getter in (lambda: meta[key][name], lambda: meta.metaget(name)):
        try:
            value = getter()
        except Exception:  # the label layout differs between PDS3 and PDS4
            continue
        if value is not None:
            return value
    return None


def _pds_sample_bits(data, key: str) -> int | None:
    """Significant bits per sample: from ``SAMPLE_BIT_MASK`` (e.g. 12 valid
    bits of a 16-bit word) when the label has one, else ``SAMPLE_BITS``."""
    mask = _bits_value(_pds_label_value(data, key, "SAMPLE_BIT_MASK"))
    if mask:
        return int(mask).bit_length()
    return _bits_value(_pds_label_value(data, key, "SAMPLE_BITS"))


def _read_pds(path: Path) -> np.ndarray:
    try:
        import pdr
    except ImportError:
        raise ImageReadError(path, "reading PDS products needs the 'pdr' package (pip install pdr)") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data = pdr.read(str(path))
    except Exception as exc:  # pdr raises assorted errors on malformed labels
        raise ImageReadError(path, f"cannot read PDS product ({type(exc).__name__}: {exc})") from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        array, key = _pds_image(data, path)
    bits = _pds_sample_bits(data, key)
    # pdr gives multi-band images as (bands, H, W).
    try:
        return to_grayscale_float(array, bits=bits, channels_first=True)
    except ValueError as exc:
        raise ImageReadError(path, f"PDS object {key!r}: {exc}") from None


def read_image(path: str | Path) -> np.ndarray:
    """Read one image file as float32 grayscale ``(H, W)`` in ``[0, 1]``.

    Args:
        path: a PNG, JPEG or TIFF file, a PDS3 ``.IMG`` (attached label or a
            detached ``.LBL`` beside it), a PDS3 ``.LBL`` or a PDS4 ``.xml``
            label.

    Returns:
        ``(H, W)`` float32 array in ``[0, 1]`` (see the module docstring for
        the conversion rules).

    Raises:
        ImageReadError: the file is missing, has an unknown suffix, or cannot
            be decoded; the message names the file and the cause.
    """
    path = Path(path)
    if not path.exists():
        raise ImageReadError(path, "file not found")
    if not path.is_file():
        raise ImageReadError(path, "not a file")
    suffix = path.suffix.lower()
    if suffix in PIL_SUFFIXES:
        image = _read_pil(path)
    elif suffix in PDS_SUFFIXES:
        image = _read_pds(path)
    else:
        raise ImageReadError(path, f"unknown image type {path.suffix!r}; allowed: {', '.join(IMAGE_SUFFIXES)}")
    if image.ndim != 2 or image.size == 0:
        raise ImageReadError(path, f"decoded to shape {image.shape}, expected a non-empty 2-D image")
    return image
