"""NASA PDS rover products: decoding and the mapping to the display range.

:func:`read_pds` decodes a product (labels and metadata come from
:mod:`asas_torch.data.pds_label`) and maps it to float32 ``[0, 1]`` on the
scale the terrain library was built on (8-bit display PNGs), with the rule
chosen per product kind by measurement (docs/data.md, "PDS products";
``scripts/measure_pds_stretch.py``). The label names are re-exported here,
so ``from asas_torch.data.pds import read_label, ProductMeta`` keeps working.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from asas_torch.data.image_arrays import ImageReadError, combine_bands
from asas_torch.data.pds_label import (META_FIELDS, Label, ProductMeta, open_pdr, parse_label,
                                       quaternion_to_euler_deg, read_label)

if TYPE_CHECKING:
    from asas_torch.config import ReadConfig

__all__ = [
    "ProductMeta",
    "META_FIELDS",
    "read_label",
    "read_pds",
    "pds_image",
    "quaternion_to_euler_deg",
    "stretch_to_unit",
    "scaling_rule",
]

# --------------------------------------------------------------------------
# Mapping to the display range
# --------------------------------------------------------------------------


def stretch_to_unit(
    array: np.ndarray, percentiles, valid: np.ndarray | None = None, out_range=(0.0, 1.0)
) -> np.ndarray:
    """Linear stretch: the ``percentiles[0]`` value -> ``out_range[0]``,
    ``percentiles[1]`` -> ``out_range[1]``, then clipped to [0, 1];
    percentiles over ``valid`` pixels (all by default).

    Returns float32 in [0, 1]; a flat image becomes all 0.
    """
    raw = np.asarray(array)
    if raw.dtype.kind in "iu" and raw.dtype.itemsize <= 2 and raw.size:
        return _stretch_integers(raw, percentiles, valid, out_range)
    data = raw.astype(np.float64)
    sample = data[valid] if valid is not None else data.ravel()
    sample = sample[np.isfinite(sample)]
    if sample.size == 0:
        return np.zeros(data.shape, np.float32)
    lo, hi = np.percentile(sample, [float(percentiles[0]), float(percentiles[1])])
    if not hi > lo:
        return np.zeros(data.shape, np.float32)
    a, b = float(out_range[0]), float(out_range[1])
    out = a + (data - lo) * ((b - a) / (hi - lo))
    out = np.nan_to_num(out, nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _stretch_integers(array: np.ndarray, percentiles, valid, out_range) -> np.ndarray:
    """:func:`stretch_to_unit` for 8- and 16-bit integers, the same values
    four times faster: the percentiles from the histogram (numpy's
    ``linear`` method, exactly), the mapping as one lookup per pixel."""
    lo_v = int(array.min())
    codes = array.astype(np.int32) - lo_v if lo_v else array.astype(np.int32, copy=False)
    span = int(array.max()) - lo_v + 1
    hist = np.bincount((codes[valid] if valid is not None else codes).ravel(), minlength=span)
    n = int(hist.sum())
    if n == 0:
        return np.zeros(array.shape, np.float32)
    cum = np.cumsum(hist)

    def order_stat(k: int) -> float:  # the k-th smallest valid value (0-based)
        return float(lo_v + int(np.searchsorted(cum, k, side="right")))

    def percentile(q: float) -> float:
        h = (n - 1) * (float(q) / 100.0)
        k = int(np.floor(h))
        a, b = order_stat(k), order_stat(min(k + 1, n - 1))
        t = h - k
        # numpy's lerp: exact at both ends.
        return b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t

    lo, hi = percentile(percentiles[0]), percentile(percentiles[1])
    if not hi > lo:
        return np.zeros(array.shape, np.float32)
    a, b = float(out_range[0]), float(out_range[1])
    values = np.arange(lo_v, lo_v + span, dtype=np.float64)
    lut = np.clip(a + (values - lo) * ((b - a) / (hi - lo)), 0.0, 1.0).astype(np.float32)
    return np.take(lut, codes)


def scaling_rule(label_or_meta, dtype: np.dtype, scaling: str = "auto") -> str:
    """Which mapping a product gets: ``"stretch"`` or ``"bits"``.

    ``"auto"`` (the measured per-kind rule): float data, integer data with
    more than 8 significant bits (12 bits in 16 of MER FFL / EDN / EDR,
    16-bit MSL RAD / RAS / ILT) and any product whose label gives a
    radiometric scaling are stretched per product; 8-bit data is divided by
    255. ``"stretch"`` / ``"bits"`` force one rule for every product.
    """
    if scaling in ("stretch", "bits"):
        return scaling
    if scaling != "auto":  # the config loader checks this too; direct callers may not
        raise ValueError(f"pds_scaling {scaling!r} is not allowed; expected one of 'auto', 'stretch', 'bits'")
    label = label_or_meta if isinstance(label_or_meta, Label) else None
    meta = label.meta if label is not None else label_or_meta
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return "stretch"
    if label is not None and label.scaling_factor not in (None, 1.0):
        return "stretch"
    bits = meta.sample_bits if meta is not None and meta.sample_bits else dtype.itemsize * 8
    return "stretch" if bits > 8 else "bits"


def _divide_by_bits(array: np.ndarray, bits: int | None) -> np.ndarray:
    """Integers / ``2**bits - 1`` (the bit mask's length or SAMPLE_BITS; a
    signed type without a mask uses its positive maximum), clipped at 0.
    Floats: kept in [0, 1], else divided by their maximum (the readers' rule).
    """
    data = array.astype(np.float64)
    if array.dtype.kind in "iu":
        width = array.dtype.itemsize * 8
        n = bits if bits and 0 < bits <= width else width
        if array.dtype.kind == "i" and n == width:
            n -= 1
        return np.clip(data, 0, None) / float(2**n - 1)
    if array.dtype.kind == "b":
        return data
    finite = data[np.isfinite(data)]
    top = float(finite.max()) if finite.size else 0.0
    lo = float(finite.min()) if finite.size else 0.0
    if lo < 0.0:
        return (data - lo) / (top - lo) if top > lo else np.zeros_like(data)
    return data / top if top > 1.0 else data


def _valid_mask(array: np.ndarray, missing: tuple[float, ...]) -> np.ndarray:
    valid = np.isfinite(array) if array.dtype.kind == "f" else np.ones(array.shape, bool)
    for value in missing:
        valid &= array != value
    return valid


def _pds_array(path: Path, data, label: Label) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        array, _ = pds_image(data, path)
    return array


def read_pds(path: str | Path, config: ReadConfig | None = None) -> tuple[np.ndarray, ProductMeta]:
    """Decode a PDS product and map it to float32 ``(H, W)`` in ``[0, 1]``.

    The pixel cap (``config.max_pixels``) is checked on the label's
    ``LINES * LINE_SAMPLES * BANDS`` before any data is read. Mapping
    (``config.pds_scaling``): ``"bits"`` divides integers by ``2**bits - 1``
    (the bit mask's length, else SAMPLE_BITS); ``"stretch"`` maps the
    product's ``stretch_percentiles`` to 0 and 1 over its valid pixels
    (MISSING_CONSTANT / INVALID_CONSTANT and NaN excluded, and set to 0);
    ``"auto"`` picks per product with :func:`scaling_rule`. Multi-band data
    is combined after the mapping (3/4 bands by 601 luma, else averaged).

    Raises:
        ImageReadError: missing file, bad label, too many pixels, or data
            that cannot be decoded; the message names the file.
    """
    from asas_torch.config import ReadConfig

    config = config or ReadConfig()
    path = Path(path)
    label, data = parse_label(path)
    meta = label.meta
    if meta.lines is not None and meta.samples is not None:
        pixels = meta.lines * meta.samples * (meta.bands or 1)
        if pixels > config.max_pixels:
            raise ImageReadError(
                path,
                f"image too large: {meta.lines}x{meta.samples}x{meta.bands or 1} = {pixels} pixels "
                f"> read.max_pixels {config.max_pixels}",
            )
    if data is None:  # PDS4: pdr reads the data through the .xml label
        data = open_pdr(Path(meta.label_path or path))
    elif meta.data_path is not None and Path(meta.data_path) != path.resolve():
        # A detached label: open the data file (pdr then finds the label
        # beside it, or the attached copy of ``x.img.lbl`` inside ``x.img``).
        data = open_pdr(Path(meta.data_path))
    try:
        array = _pds_array(path, data, label)
    except ImageReadError:
        raise
    except Exception as exc:  # pdr raises assorted errors on broken data
        raise ImageReadError(path, f"cannot decode image ({type(exc).__name__}: {exc})") from None
    if array.size > config.max_pixels:
        raise ImageReadError(path, f"image too large: {array.size} pixels > read.max_pixels {config.max_pixels}")

    if isinstance(array, np.ma.MaskedArray):
        masked = np.ma.getmaskarray(array)
        array = np.asarray(array.filled(label.missing[0] if label.missing else 0))
    else:
        masked = None
        array = np.asarray(array)
    if array.ndim == 3 and array.shape[0] == 1:
        array = array[0]
        masked = masked[0] if masked is not None else None
    if array.ndim not in (2, 3) or array.size == 0:
        raise ImageReadError(path, f"PDS image has shape {array.shape}; expected (H, W) or (bands, H, W)")

    rule = scaling_rule(label, array.dtype, config.pds_scaling)
    valid = _valid_mask(array, label.missing)
    if masked is not None:
        valid &= ~masked
    if rule == "bits":
        unit = _divide_by_bits(array, meta.sample_bits)
    else:  # single-band integers stay integers: the stretch has a table path for them
        unit = array if array.ndim == 2 and array.dtype.kind in "iu" else array.astype(np.float64)
    if unit.ndim == 3:
        grey = combine_bands(np.where(valid, unit, 0.0))
        valid = valid.all(axis=0)
    else:
        grey = unit
    if rule == "bits":
        image = np.clip(np.nan_to_num(grey, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0).astype(np.float32)
    else:
        image = stretch_to_unit(grey, config.stretch_percentiles, valid, config.stretch_range)
    image[~valid] = 0.0
    meta = dataclasses.replace(meta, lines=meta.lines or image.shape[0], samples=meta.samples or image.shape[1])
    return image, meta


def pds_image(data, path: Path) -> tuple[np.ndarray, str]:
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
