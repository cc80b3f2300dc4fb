"""NASA PDS rover products: the label metadata (PDS3 through pdr, PDS4 XML).

:func:`read_label` reads only the label of a PDS3 product (``X.IMG`` with an
attached label, a detached ``X.LBL`` or ``x.img.lbl``) or a PDS4 ``.xml``
label and returns a :class:`ProductMeta`: product id, instrument, product
type, mission, sol, spacecraft clock, start time, the rover's attitude and
the image object's size. :func:`asas_torch.data.pds.read_pds` also decodes the image and maps it
to float32 ``[0, 1]``.

Attitude convention
-------------------
``ORIGIN_ROTATION_QUATERNION`` of the rover coordinate-system group
(``ROVER_COORD_SYSTEM_PARMS`` on MSL, ``ROVER_COORDINATE_SYSTEM`` on MER) is
the rover frame relative to its reference frame, the local level site frame,
written scalar first ``(w, x, y, z)``. Its rotation matrix ``R`` takes rover
frame vectors to site frame vectors. Both frames are right-handed with +Z
down (rover: +X forward, +Y right; site: +X north, +Y east). We factor
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (intrinsic z-y'-x'', the aerospace
yaw-pitch-roll sequence), so

- ``rover_pitch_deg = asin(-R[2, 0])``: positive nose up;
- ``rover_roll_deg = atan2(R[2, 1], R[2, 2])``: positive right side down;
- ``rover_yaw_deg = atan2(R[1, 0], R[0, 0])``: heading, clockwise from
  site north.

The last row of ``R`` is gravity seen in the rover frame; the MSL and MER
labels also carry that vector (``ARTICULATION_DEV_VECTOR`` named ``GRAVITY``)
and the tests check the two agree.

Why one module of about 540 lines: the PDS3 and PDS4 parsers fill the same
:class:`ProductMeta` field by field, and keeping them beside the value
helpers they share is what keeps the two mappings parallel (a field added to
one is seen missing from the other in the same screen).

Example:
    >>> from asas_torch.data.pds import read_label
    >>> meta = read_label("NRB_701384494RAD_F0933408NCAM00200M1.LBL")  # doctest: +SKIP
    >>> meta.product_type, meta.sol, round(meta.rover_pitch_deg, 2)  # doctest: +SKIP
    ('RAD', 3423, 11.41)
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from asas_torch.data.image_arrays import ImageReadError

__all__ = ["ProductMeta", "META_FIELDS", "Label", "read_label", "parse_label", "open_pdr", "quaternion_to_euler_deg"]


@dataclass(frozen=True)
class ProductMeta:
    """What a product's label says about it (every field may be None).

    ``product_type`` is the three-letter product kind inside ``PRODUCT_ID``:
    characters 14-16 of an MSL id (``NRB_701384494RAD_...`` -> ``RAD``),
    characters 12-14 of a MER id (``1N579700548FFL...`` -> ``FFL``); for ids
    of neither form it is None. ``sample_bits`` is the bit length of
    ``SAMPLE_BIT_MASK`` when the image object has one (12 for MER's 12 bits
    in 16-bit words), else ``SAMPLE_BITS``. Attitude angles follow the
    convention in the module docstring.
    """

    product_id: str | None = None
    instrument: str | None = None
    product_type: str | None = None
    mission: str | None = None
    sol: int | None = None
    sclk: float | None = None
    start_time: str | None = None
    rover_pitch_deg: float | None = None
    rover_roll_deg: float | None = None
    rover_yaw_deg: float | None = None
    lines: int | None = None
    samples: int | None = None
    bands: int | None = None
    sample_bits: int | None = None
    label_path: str | None = None
    data_path: str | None = None

    def as_row(self) -> dict:
        """Plain python values keyed by field name (for CSV / JSON rows)."""
        return dataclasses.asdict(self)


#: :class:`ProductMeta` field names, in order.
META_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(ProductMeta))


@dataclass(frozen=True)
class Label:
    """A parsed label: the public metadata plus what the display mapping
    (:mod:`asas_torch.data.pds`) needs."""

    meta: ProductMeta
    #: Physical value = offset + factor * DN (MSL RADIANCE_*, PDS SCALING_*).
    scaling_factor: float | None = None
    scaling_offset: float | None = None
    #: DN values that mean "no data" (MISSING_CONSTANT, INVALID_CONSTANT).
    missing: tuple[float, ...] = ()
    #: Sample type text (PDS3 SAMPLE_TYPE or PDS4 data_type).
    sample_type: str | None = None
    #: Companding / bit reduction named by the label (None or "NONE": linear).
    companding: str | None = None


def _error(path, reason: str) -> Exception:
    return ImageReadError(path, reason)


# --------------------------------------------------------------------------
# Small value helpers
# --------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    """A label value without units (pdr gives ``{'value': v, 'units': u}``)."""
    if isinstance(value, dict) and "value" in value:
        return value["value"]
    return value


def _as_int(value: Any) -> int | None:
    value = _plain(value)
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str):
        text = value.strip().strip('"')
        if "#" in text:  # based integer, e.g. 2#0000111111111111#
            try:
                base, digits = text.strip("#").split("#", 1)
                return int(digits.strip("#"), int(base))
            except ValueError:
                return None
        try:
            return int(float(text))
        except ValueError:
            return None
    return None


def _as_float(value: Any) -> float | None:
    value = _plain(value)
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if isinstance(value, str):
        text = value.strip().strip('"')
        if "/" in text:  # SCLK with a partition prefix: "1/0701384494.811"
            text = text.split("/", 1)[1]
        try:
            return float(text)
        except ValueError:
            return None
    return None


def _as_text(value: Any) -> str | None:
    value = _plain(value)
    if value is None:
        return None
    if hasattr(value, "isoformat"):
        return value.isoformat()
    text = str(value).strip().strip('"').strip()
    return text or None


def _bits_of_mask(mask: Any) -> int | None:
    value = _as_int(mask)
    return int(value).bit_length() if value and value > 0 else None


def quaternion_to_euler_deg(q) -> tuple[float, float, float]:
    """``(pitch, roll, yaw)`` in degrees of a scalar-first unit quaternion.

    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (see the module docstring); the
    quaternion is normalised first. Raises ValueError on a zero or
    non-4-vector input.
    """
    w, x, y, z = (float(v) for v in q)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not norm > 0:
        raise ValueError(f"not a rotation quaternion: {tuple(q)}")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + w * z)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -r20))))
    roll = math.degrees(math.atan2(r21, r22))
    yaw = math.degrees(math.atan2(r10, r00))
    return pitch, roll, yaw


_MSL_ID = re.compile(r"^[A-Z]{3}_\d{9,10}([A-Z]{3})_", re.IGNORECASE)
_MER_ID = re.compile(r"^\d[A-Z]\d{9}([A-Z]{3})", re.IGNORECASE)


def _product_type(product_id: str | None) -> str | None:
    if not product_id:
        return None
    for pattern in (_MSL_ID, _MER_ID):
        match = pattern.match(product_id)
        if match:
            return match.group(1).upper()
    return None


# --------------------------------------------------------------------------
# PDS3 labels (through pdr's ODL parser; pdr reads data lazily)
# --------------------------------------------------------------------------


def open_pdr(path: Path):
    try:
        import pdr
    except ImportError:
        raise _error(path, "reading PDS products needs the 'pdr' package (pip install pdr)") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return pdr.read(str(path))
    except Exception as exc:  # pdr raises assorted errors on malformed labels
        raise _error(path, f"cannot read PDS label ({type(exc).__name__}: {exc})") from None


def _image_object_name(meta) -> str | None:
    """The label's image object: ``IMAGE``, else the first object whose name
    holds ``IMAGE`` and that has LINES (never IMAGE_HEADER or a thumbnail)."""
    keys = list(meta.keys())
    if "IMAGE" in keys and hasattr(meta["IMAGE"], "get") and meta["IMAGE"].get("LINES") is not None:
        return "IMAGE"
    for key in keys:
        block = meta[key]
        up = key.upper()
        if "IMAGE" in up and "HEADER" not in up and "THUMB" not in up and hasattr(block, "get"):
            if block.get("LINES") is not None:
                return key
    return None


def _rover_quaternion(meta):
    """ORIGIN_ROTATION_QUATERNION of the rover coordinate-system group."""
    candidates = []
    for key in meta.keys():
        block = meta[key]
        if not hasattr(block, "get"):
            continue
        up = key.upper()
        name = str(_as_text(block.get("COORDINATE_SYSTEM_NAME")) or "").upper()
        if "ROVER_COORD" in up or (up.endswith("COORD_SYSTEM_PARMS") and name.startswith("ROVER")):
            quat = block.get("ORIGIN_ROTATION_QUATERNION")
            if quat is not None:
                candidates.append(quat)
    return candidates[0] if candidates else None


def _find_beside(folder: Path, name: str) -> Path | None:
    """``folder / name``, matching the name's case loosely (PDS names are
    often upper case in labels and lower case on disk)."""
    exact = folder / name
    if exact.is_file():
        return exact
    low = name.lower()
    try:
        for candidate in folder.iterdir():
            if candidate.name.lower() == low and candidate.is_file():
                return candidate
    except OSError:
        return None
    return None


def _pds3_data_path(label_path: Path, pointer) -> Path | None:
    """The file holding the image: the one the ``^IMAGE`` pointer names, or,
    for a pointer without a file name, the label's own file, except for a
    detached copy of an attached label (``x.img.lbl`` -> ``x.img``)."""
    if pointer is None:
        return None
    name = None
    if isinstance(pointer, (tuple, list)) and pointer and isinstance(pointer[0], str):
        name = pointer[0]
    elif isinstance(pointer, str) and not pointer.strip().isdigit():
        name = pointer
    if name is not None:
        return _find_beside(label_path.parent, name.strip().strip('"'))
    if label_path.suffix.lower() == ".lbl":
        stripped = label_path.with_suffix("")
        if stripped.suffix and stripped.is_file():
            return stripped
    return label_path


def _top(meta, name: str):
    value = meta.get(name)
    return value


def _pds3_label(path: Path, data) -> Label:
    meta = data.metadata
    if meta is None or (meta.get("PDS_VERSION_ID") is None and _image_object_name(meta) is None):
        raise _error(path, "no PDS3 label (no PDS_VERSION_ID and no IMAGE object)")
    image_key = _image_object_name(meta)
    image = meta[image_key] if image_key else {}
    product_id = _as_text(_top(meta, "PRODUCT_ID"))
    mask_bits = _bits_of_mask(image.get("SAMPLE_BIT_MASK"))
    bits = mask_bits or _as_int(image.get("SAMPLE_BITS"))
    quat = _rover_quaternion(meta)
    pitch = roll = yaw = None
    if quat is not None:
        try:
            pitch, roll, yaw = quaternion_to_euler_deg([_as_float(v) for v in quat])
        except (TypeError, ValueError):
            pitch = roll = yaw = None

    # Radiometric scaling: MSL RADIANCE_* in DERIVED_IMAGE_PARMS, or the
    # generic SCALING_FACTOR / OFFSET of the image object.
    factor = _as_float(image.get("SCALING_FACTOR"))
    offset = _as_float(image.get("OFFSET"))
    for key in meta.keys():
        block = meta[key]
        if key.upper().startswith("DERIVED_IMAGE") and hasattr(block, "get"):
            for name in block.keys():
                up = name.upper()
                if up.endswith("RADIANCE_SCALING_FACTOR"):
                    factor = _as_float(block[name])
                elif up.endswith("RADIANCE_OFFSET"):
                    offset = _as_float(block[name])
    missing = tuple(
        v for v in (_as_float(image.get(n)) for n in ("MISSING_CONSTANT", "INVALID_CONSTANT")) if v is not None
    )
    companding = None
    for key in ("INSTRUMENT_STATE_PARMS", "IMAGE_REQUEST_PARMS"):
        block = meta.get(key)
        if hasattr(block, "get"):
            companding = _as_text(block.get("SAMPLE_BIT_MODE_ID")) or companding
            if companding and companding.upper() != "NONE":
                break

    label_path = Path(getattr(data, "labelname", None) or path)
    data_path = _pds3_data_path(label_path, meta.get("^" + image_key) if image_key else None)
    mission = _as_text(_top(meta, "INSTRUMENT_HOST_ID")) or _as_text(_top(meta, "MISSION_NAME"))
    meta_out = ProductMeta(
        product_id=product_id,
        instrument=_as_text(_top(meta, "INSTRUMENT_ID")),
        product_type=_product_type(product_id),
        mission=mission,
        sol=_as_int(_top(meta, "PLANET_DAY_NUMBER")),
        sclk=_as_float(_top(meta, "SPACECRAFT_CLOCK_START_COUNT")),
        start_time=_as_text(_top(meta, "START_TIME")),
        rover_pitch_deg=pitch,
        rover_roll_deg=roll,
        rover_yaw_deg=yaw,
        lines=_as_int(image.get("LINES")),
        samples=_as_int(image.get("LINE_SAMPLES")),
        bands=_as_int(image.get("BANDS")) or (1 if image_key else None),
        sample_bits=bits,
        label_path=str(label_path.resolve()),
        data_path=str(data_path.resolve()) if data_path is not None else None,
    )
    return Label(
        meta=meta_out,
        scaling_factor=factor,
        scaling_offset=offset,
        missing=missing,
        sample_type=_as_text(image.get("SAMPLE_TYPE")),
        companding=companding,
    )


# --------------------------------------------------------------------------
# PDS4 labels (XML, read with the standard library)
# --------------------------------------------------------------------------

_PDS4_BITS = {
    "UnsignedByte": 8,
    "SignedByte": 8,
    "UnsignedMSB2": 16,
    "UnsignedLSB2": 16,
    "SignedMSB2": 16,
    "SignedLSB2": 16,
    "UnsignedMSB4": 32,
    "UnsignedLSB4": 32,
    "SignedMSB4": 32,
    "SignedLSB4": 32,
    "IEEE754MSBSingle": 32,
    "IEEE754LSBSingle": 32,
    "IEEE754MSBDouble": 64,
    "IEEE754LSBDouble": 64,
}


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _find(node, name: str):
    for el in node.iter():
        if _local(el.tag) == name:
            return el
    return None


def _find_text(node, *names: str) -> str | None:
    for name in names:
        el = _find(node, name)
        if el is not None and el.text and el.text.strip():
            return el.text.strip()
    return None


def _pds4_label(path: Path) -> Label:
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise _error(path, f"cannot parse PDS4 label ({type(exc).__name__}: {exc})") from None
    array = None
    for el in root.iter():
        if _local(el.tag) in ("Array_2D_Image", "Array_3D_Image", "Array_3D_Spectrum", "Array_2D", "Array_3D"):
            array = el
            break
    if array is None:
        raise _error(path, "PDS4 label has no Array_2D_Image / Array_3D_Image")
    sizes = {}
    for axis in array:
        if _local(axis.tag) != "Axis_Array":
            continue
        name = (_find_text(axis, "axis_name") or "").lower()
        sizes[name] = _as_int(_find_text(axis, "elements"))
    data_type = _find_text(array, "data_type")
    element = _find(array, "Element_Array")
    factor = _as_float(_find_text(element, "scaling_factor")) if element is not None else None
    offset = _as_float(_find_text(element, "value_offset")) if element is not None else None
    missing = []
    constants = _find(array, "Special_Constants")
    if constants is not None:
        for el in constants:
            if _local(el.tag) in ("missing_constant", "invalid_constant"):
                value = _as_float(el.text)
                if value is not None:
                    missing.append(value)
    bit_mask = _find_text(array, "sample_bit_mask")
    bits = _bits_of_mask(bit_mask) if bit_mask else _PDS4_BITS.get(data_type or "")
    lid = _find_text(root, "logical_identifier")
    product_id = lid.rsplit(":", 1)[-1] if lid else None
    instrument = None
    for component in root.iter():
        if _local(component.tag) == "Observing_System_Component" and _find_text(component, "type") == "Instrument":
            instrument = _find_text(component, "name")
            break
    mission = None
    investigation = _find(root, "Investigation_Area")
    if investigation is not None:
        mission = _find_text(investigation, "name")
    data_file = _find_text(root, "file_name")
    lines = sizes.get("line") or sizes.get("y")
    samples = sizes.get("sample") or sizes.get("x")
    bands = sizes.get("band") or (1 if lines else None)
    meta = ProductMeta(
        product_id=product_id,
        instrument=instrument,
        product_type=_product_type(product_id),
        mission=mission,
        sol=_as_int(_find_text(root, "sol_number", "start_sol_number", "planet_day_number")),
        sclk=_as_float(_find_text(root, "spacecraft_clock_start", "spacecraft_clock_start_count")),
        start_time=_find_text(root, "start_date_time"),
        lines=lines,
        samples=samples,
        bands=bands,
        sample_bits=bits,
        label_path=str(path),
        data_path=str(path.parent / data_file) if data_file else None,
    )
    return Label(meta=meta, scaling_factor=factor, scaling_offset=offset, missing=tuple(missing), sample_type=data_type)


# --------------------------------------------------------------------------
# Public readers
# --------------------------------------------------------------------------


def _pds4_label_for(path: Path) -> Path | None:
    """The PDS4 label of ``path``: itself (``.xml``) or ``<stem>.xml`` beside it."""
    if path.suffix.lower() == ".xml":
        return path
    for candidate in (path.with_suffix(".xml"), path.with_suffix(".XML")):
        if candidate.is_file():
            return candidate
    return None


def _check_file(path: Path) -> None:
    if not path.exists():
        raise _error(path, "file not found")
    if not path.is_file():
        raise _error(path, "not a file")


def parse_label(path: Path) -> tuple[Label, Any]:
    """The label and, for PDS3, the (lazy) pdr object."""
    _check_file(path)
    pds4 = _pds4_label_for(path)
    if pds4 is not None:
        return _pds4_label(pds4), None
    data = open_pdr(path)
    return _pds3_label(path, data), data


def read_label(path: str | Path) -> ProductMeta:
    """Read a product's label (no image decode) into a :class:`ProductMeta`.

    Args:
        path: ``X.IMG`` (attached label, or a detached ``X.LBL`` /
            ``X.IMG.lbl`` beside it), a PDS3 ``.LBL`` / ``.img.lbl``, or a
            PDS4 ``.xml`` label (or its data file with the ``.xml`` beside it).

    Returns:
        The label's metadata; fields the label lacks are None. Values are
        looked up inside their own object or group (``LINES`` of the IMAGE
        object, not of the thumbnail request group).

    Raises:
        ImageReadError: the file is missing or has no readable label.
    """
    label, _ = parse_label(Path(path))
    return label.meta
