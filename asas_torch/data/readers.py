"""Image readers: PNG / JPEG / TIFF through PIL, NASA PDS products through pdr.

Every reader returns one ``float32`` grayscale array ``(H, W)`` in ``[0, 1]``:

- colour is converted with the ITU-R 601 luma weights ``0.299 R + 0.587 G +
  0.114 B`` (what PIL's ``convert("L")`` does, and how the Mars cells in
  ``../shared/data/mars`` were made); an alpha channel is dropped;
- integer data is divided by the largest value of its bit depth: 8-bit by
  255, 16-bit by 65535; signed integers are clipped at 0 and divided by their
  positive maximum;
- NASA PDS products are read by :mod:`asas_torch.data.pds`, which maps them
  by the measured rule per product kind (``ReadConfig.pds_scaling``: 16-bit
  and 12-bit products get a per-product percentile stretch, 8-bit ones are
  divided by 255) and keeps their label metadata (:func:`read_product`);
- every reader refuses an image of more than ``ReadConfig.max_pixels``
  pixels before decoding it (PIL: from the header's size; PDS: from the
  label's LINES x LINE_SAMPLES x BANDS);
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

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from asas_torch.data.image_arrays import ImageReadError, combine_bands, to_grayscale_float

if TYPE_CHECKING:
    from asas_torch.config import ReadConfig
    from asas_torch.data.pds import ProductMeta

__all__ = [
    "ImageReadError",
    "IMAGE_SUFFIXES",
    "PIL_SUFFIXES",
    "PDS_SUFFIXES",
    "read_image",
    "read_product",
    "to_grayscale_float",
    "combine_bands",
]

#: Suffixes (lower case) decoded by PIL.
PIL_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
#: Suffixes handed to pdr: PDS3 data files with attached or detached labels
#: (``.img``), PDS3 detached labels (``.lbl``) and PDS4 labels (``.xml``).
PDS_SUFFIXES = (".img", ".lbl", ".xml")
#: Every suffix :func:`read_image` accepts (lower case, with the dot).
IMAGE_SUFFIXES = PIL_SUFFIXES + PDS_SUFFIXES


def _too_large(path: Path, width: int, height: int, bands: int, max_pixels: int) -> ImageReadError:
    return ImageReadError(
        path,
        f"image too large: {width}x{height}x{bands} = {width * height * bands} pixels "
        f"> read.max_pixels {max_pixels}",
    )


def _read_pil(path: Path, max_pixels: int) -> tuple[np.ndarray, int | None]:
    """``(grey image, bands of the file)``; bands is None for a TIFF only
    tifffile can read."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            # Refuse before decoding: the header gives the size.
            width, height = im.size
            if width * height > max_pixels:
                raise _too_large(path, width, height, 1, max_pixels)
            bands = len(im.getbands())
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
    except ImageReadError:
        raise
    except Image.DecompressionBombError as exc:
        raise ImageReadError(path, f"image too large for PIL's safety limit ({exc})") from None
    except Exception as exc:  # PIL raises many kinds (OSError, SyntaxError, ValueError, ...)
        if path.suffix.lower() in (".tif", ".tiff"):
            return _read_tifffile(path, exc, max_pixels), None
        raise ImageReadError(path, f"cannot decode image ({type(exc).__name__}: {exc})") from None
    return to_grayscale_float(arr), bands


def _read_tifffile(path: Path, pil_error: Exception, max_pixels: int) -> np.ndarray:
    # PIL cannot open some TIFFs (multi-channel 16-bit, odd compressions).
    try:
        import tifffile
    except ImportError:
        raise ImageReadError(path, f"cannot decode TIFF ({type(pil_error).__name__}: {pil_error})") from None
    try:
        with tifffile.TiffFile(path) as tif:
            shape = tif.series[0].shape if tif.series else ()
    except Exception as exc:  # tifffile raises many kinds; report them all the same way
        raise ImageReadError(path, f"cannot decode TIFF ({type(exc).__name__}: {exc})") from None
    if int(np.prod(shape, dtype=np.int64)) > max_pixels:
        raise ImageReadError(
            path, f"image too large: shape {tuple(shape)} = {int(np.prod(shape))} samples > read.max_pixels {max_pixels}"
        )
    try:
        arr = tifffile.imread(path)
    except Exception as exc:  # tifffile raises many kinds; report them all the same way
        raise ImageReadError(path, f"cannot decode TIFF ({type(exc).__name__}: {exc})") from None
    arr = np.squeeze(arr)
    if arr.ndim == 3 and arr.shape[0] in (3, 4) and arr.shape[-1] not in (3, 4):
        return to_grayscale_float(arr, channels_first=True)
    return to_grayscale_float(arr)


def _check_path(path: Path) -> str:
    if not path.exists():
        raise ImageReadError(path, "file not found")
    if not path.is_file():
        raise ImageReadError(path, "not a file")
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise ImageReadError(path, f"unknown image type {path.suffix!r}; allowed: {', '.join(IMAGE_SUFFIXES)}")
    return suffix


def _check_decoded(path: Path, image: np.ndarray) -> np.ndarray:
    if image.ndim != 2 or image.size == 0:
        raise ImageReadError(path, f"decoded to shape {image.shape}, expected a non-empty 2-D image")
    return image


def read_image(path: str | Path, config: ReadConfig | None = None) -> np.ndarray:
    """Read one image file as float32 grayscale ``(H, W)`` in ``[0, 1]``.

    Args:
        path: a PNG, JPEG or TIFF file, a PDS3 ``.IMG`` (attached label or a
            detached ``.LBL`` beside it), a PDS3 ``.LBL`` or a PDS4 ``.xml``
            label.
        config: reading options (:class:`~asas_torch.config.ReadConfig`:
            the pixel cap, the PDS mapping); None for the defaults.

    Returns:
        ``(H, W)`` float32 array in ``[0, 1]`` (see the module docstring for
        the conversion rules).

    Raises:
        ImageReadError: the file is missing, has an unknown suffix, has more
            than ``config.max_pixels`` pixels, or cannot be decoded; the
            message names the file and the cause.
    """
    return read_product(path, config)[0]


def read_product(path: str | Path, config: ReadConfig | None = None) -> tuple[np.ndarray, ProductMeta]:
    """Read one image file and its metadata.

    Returns:
        ``(image, meta)``: the image as :func:`read_image` gives it and a
        :class:`~asas_torch.data.pds.ProductMeta`: for a PDS product, what
        its label says; for any other file, ``product_id`` = the file stem
        and ``lines`` / ``samples`` / ``bands`` of the decoded image (bands
        of the file before the grey conversion when PIL knows them), the
        rest None.

    Raises:
        ImageReadError: as :func:`read_image`.
    """
    from asas_torch.config import ReadConfig
    from asas_torch.data.pds import ProductMeta, read_pds

    config = config or ReadConfig()
    path = Path(path)
    suffix = _check_path(path)
    if suffix in PDS_SUFFIXES:
        image, meta = read_pds(path, config)
        return _check_decoded(path, image), meta
    image, bands = _read_pil(path, config.max_pixels)
    image = _check_decoded(path, image)
    meta = ProductMeta(
        product_id=path.stem,
        lines=int(image.shape[0]),
        samples=int(image.shape[1]),
        bands=bands,
        label_path=None,
        data_path=str(path.resolve()),
    )
    return image, meta
