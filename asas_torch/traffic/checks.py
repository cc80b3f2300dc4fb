"""The one input checker of the trafficability model: options, sizes,
terrain names and the readings (pitch, slip, sinkage, roughness), single or
in batches. The drive logs (:mod:`asas_torch.traffic.logs`) check their rows
with the same functions, so a reading means the same everywhere.

Every error names the field (and the row of a batch) and what was wrong.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import fields
from typing import Any, Sequence

import numpy as np
import torch

from asas_torch.config import TrafficConfig
from asas_torch.names import check_terrain_name
from asas_torch.traffic.queues import METRICS, N_BINS, spare_for
from asas_torch.traffic.risk import RiskRules

__all__ = [
    "TrafficInputError",
    "OPTION_DEFAULTS",
    "MODEL_DEFAULTS",
    "MAX_SLOPE",
    "check_options",
    "check_queue_size",
    "check_new_terrain",
    "check_terrains",
    "queue_bytes",
    "memory_limit",
    "check_number",
    "as_float_array",
    "check_reading",
    "check_readings",
    "terrain_indices",
    "query_indices",
]

#: Highest stored slope bin; queries above it get the penalty.
MAX_SLOPE = 45
#: The model's structure (terrains, N, HSD on/off) is given by position; the
#: rest are options. Every default has one home: :class:`TrafficConfig`.
_STRUCTURE = ("terrains", "queue_size", "high_slip_detection")
_DEFAULTS = TrafficConfig()
#: Options accepted by the model's constructor (the names of TrafficConfig).
OPTION_DEFAULTS: dict[str, Any] = {
    f.name: getattr(_DEFAULTS, f.name) for f in fields(TrafficConfig) if f.name not in _STRUCTURE
}
#: The constructor's structural defaults, from the same place.
MODEL_DEFAULTS: dict[str, Any] = {name: getattr(_DEFAULTS, name) for name in _STRUCTURE}
_NEGATIVE_PITCH = ("skip", "abs")
_FRACTIONS = tuple(f.name for f in fields(RiskRules)) + ("hsd_alpha", "hsd_min_increase")


class TrafficInputError(ValueError):
    """A sample or query is invalid; the message names the field."""


def check_options(options: dict[str, Any]) -> dict[str, Any]:
    """The options with their defaults filled in, checked.

    Raises:
        TypeError: an unknown option (the message lists the allowed ones).
        ValueError: a value out of its range, naming the option.
    """
    unknown = sorted(set(options) - set(OPTION_DEFAULTS))
    if unknown:
        raise TypeError(
            f"TrafficabilityModel: unknown option(s) {', '.join(unknown)}; allowed: {', '.join(OPTION_DEFAULTS)}"
        )
    out = {**OPTION_DEFAULTS, **options}
    if out["negative_pitch"] not in _NEGATIVE_PITCH:
        raise ValueError(f"negative_pitch: {out['negative_pitch']!r} is not allowed; expected one of {_NEGATIVE_PITCH}")
    for key in _FRACTIONS:
        v = out[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"{key}: expected a number in 0..1, got {v!r}")
    if not isinstance(out["journal_fsync"], bool):
        raise ValueError(f"journal_fsync: expected true/false, got {out['journal_fsync']!r}")
    return out


def queue_bytes(queue_size: int, n_terrains: int) -> int:
    """Bytes of the regular and HSD queue tensors for ``queue_size`` N."""
    return 2 * n_terrains * N_BINS * len(METRICS) * (queue_size + spare_for(queue_size)) * 8


def memory_limit() -> int:
    """Half the machine's physical memory (8 GiB where it cannot be read):
    the most the queues may take."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def check_queue_size(n: Any, n_terrains: int = 1) -> int:
    """``n`` as an int if it is a usable N (an integer >= 4 whose queues fit
    in :func:`memory_limit`); ValueError naming ``queue_size`` otherwise."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 4:
        raise ValueError(f"queue_size: expected an integer >= 4, got {n!r}")
    need = queue_bytes(int(n), n_terrains)
    limit = memory_limit()
    if need > limit:
        raise ValueError(
            f"queue_size: {int(n):,} would need {need:,} bytes ({need / 2**30:.1f} GiB) of queues for "
            f"{n_terrains} terrain(s); the limit is half this machine's memory, {limit:,} bytes "
            f"({limit / 2**30:.1f} GiB)"
        )
    return int(n)


def check_new_terrain(name: Any, names: Sequence[str]) -> str:
    """A valid terrain name not yet in ``names``."""
    check_terrain_name(name)
    if name in names:
        raise ValueError(f"terrain: {name!r} already exists")
    return name


def check_terrains(terrains: Sequence[Any]) -> list[str]:
    """Distinct valid terrain names (at least one), as a list."""
    names = [str(t) for t in terrains]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"terrains: expected distinct names, got {names}")
    for name in names:
        check_terrain_name(name)
    return names


def check_number(name: str, value: Any, row: int | None = None) -> float:
    """``value`` as a finite float (``-0.0`` becomes ``0.0``: a reading has
    no sign of zero); :class:`TrafficInputError` naming ``name`` (and the
    row) otherwise."""
    where = name if row is None else f"{name} (row {row})"
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Real, np.number)):
        raise TrafficInputError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise TrafficInputError(f"{where}: must be finite, got {v!r}")
    return v + 0.0


def as_float_array(name: str, value: Any, n: int | None) -> np.ndarray:
    """``value`` (tensor, array, list or one number for all ``n`` rows) as
    ``(n,)`` finite float64; errors name the field and the first bad row."""
    if isinstance(value, torch.Tensor):
        arr = value.detach().cpu().numpy()
    else:
        arr = np.asarray(value)
    if arr.ndim == 0:
        arr = arr.reshape(1) if n is None else np.full(n, arr.item())
    arr = arr.reshape(-1)
    if arr.dtype.kind not in "iuf":
        for i, v in enumerate(arr):
            check_number(name, v, i)  # raises for the first non-number
        arr = arr.astype(np.float64)
    arr = arr.astype(np.float64, copy=False)
    if n is not None and arr.size != n:
        raise TrafficInputError(f"{name}: expected {n} values, got {arr.size}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.argmax(bad))
        raise TrafficInputError(f"{name} (row {i}): must be finite, got {arr[i]!r}")
    return arr + 0.0  # -0.0 -> 0.0, as for single values


# The range rules of a reading, (field, low, high, problem); pitch has none
# (its bin decides). Single readings and batches are checked by the same table.
_RANGES = (
    ("slip", -1.0, 1.0, "is outside -1..1 (slip is a fraction: 0.25 = 25%)"),
    ("sinkage", 0.0, math.inf, "is negative (sinkage must be >= 0 mm)"),
    ("roughness", 0.0, math.inf, "is negative (roughness must be >= 0 mm)"),
)
# The same bounds unpacked, for the per-sample path (one chained test).
(_, _SLIP_LO, _SLIP_HI, _), (_, _SINK_LO, _SINK_HI, _), (_, _ROUGH_LO, _ROUGH_HI, _) = _RANGES


def check_reading(pitch: Any, slip: Any, sinkage: Any = 0.0, roughness: Any = 0.0) -> tuple[float, float, float, float]:
    """One reading as floats ``(pitch, slip, sinkage, roughness)``.

    Raises:
        TrafficInputError: naming the field (not a number, not finite, or
        out of its range: slip in -1..1, sinkage and roughness >= 0).

    Example:
        >>> check_reading(5, 0.1)
        (5.0, 0.1, 0.0, 0.0)
    """
    p = check_number("pitch", pitch)
    s, k, r = check_number("slip", slip), check_number("sinkage", sinkage), check_number("roughness", roughness)
    if not (_SLIP_LO <= s <= _SLIP_HI and _SINK_LO <= k <= _SINK_HI and _ROUGH_LO <= r <= _ROUGH_HI):
        for v, (name, lo, hi, problem) in zip((s, k, r), _RANGES):
            if not lo <= v <= hi:
                raise TrafficInputError(f"{name}: {v!r} {problem}")
    return p, s, k, r


def check_readings(pitch: Any, slip: Any, sinkage: Any, roughness: Any, n: int) -> tuple[np.ndarray, ...]:
    """A batch of ``n`` readings as ``(n,)`` float64 arrays (sinkage and
    roughness None: zeros); the rules of :func:`check_reading`, errors
    naming the first bad row."""
    vals = {
        "pitch": as_float_array("pitch", pitch, n),
        "slip": as_float_array("slip", slip, n),
        "sinkage": np.zeros(n) if sinkage is None else as_float_array("sinkage", sinkage, n),
        "roughness": np.zeros(n) if roughness is None else as_float_array("roughness", roughness, n),
    }
    for name, lo, hi, problem in _RANGES:
        arr = vals[name]
        ok = (arr >= lo) & (arr <= hi)
        if not ok.all():
            i = int(np.argmin(ok))
            raise TrafficInputError(f"{name} (row {i}): {float(arr[i])!r} {problem}")
    return vals["pitch"], vals["slip"], vals["sinkage"], vals["roughness"]


def terrain_indices(terrain: Any, terrains: Sequence[str]) -> np.ndarray:
    """Indices into ``terrains`` of names or integer indices (any shape),
    ``(S,)`` int64; errors name the first bad row."""
    if isinstance(terrain, torch.Tensor):
        terrain = terrain.detach().cpu().numpy()
    arr = np.asarray(terrain)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.dtype.kind in "iu":
        arr = arr.reshape(-1)
        bad = (arr < 0) | (arr >= len(terrains))
        if bad.any():
            i = int(np.argmax(bad))
            raise TrafficInputError(f"terrain (row {i}): index {int(arr[i])} is out of range 0..{len(terrains) - 1}")
        return arr.astype(np.int64)
    lookup = {name: i for i, name in enumerate(terrains)}
    out = np.empty(arr.size, dtype=np.int64)
    for i, name in enumerate(arr.reshape(-1).tolist()):
        if name not in lookup:
            raise TrafficInputError(f"terrain (row {i}): {name!r} is not a known terrain; known: {', '.join(terrains)}")
        out[i] = lookup[name]
    return out


def query_indices(terrains: Any, slopes: Any, known: Sequence[str],
                  classes: Sequence[str] | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The arguments of a batched query, checked: ``(t_idx, slopes,
    mapping)``.

    Args:
        terrains: integer indices (into ``known``, or into ``classes``; a
            negative index is "unknown terrain") or names, any shape.
        slopes: degrees, the same shape.
        known: the model's terrains.
        classes: the names ``terrains`` indexes, when not ``known``.

    Returns:
        long ``t_idx``, float ``slopes``, and ``mapping`` (long, class index
        -> model index) when ``classes`` is given, else None.
    """
    slopes_t = torch.as_tensor(slopes)
    if not slopes_t.is_floating_point():
        slopes_t = slopes_t.to(torch.float32)
    if isinstance(terrains, torch.Tensor) and not terrains.is_floating_point():
        t_idx = terrains.to(torch.long)
    else:
        arr = np.asarray(terrains)
        if arr.dtype.kind in "iu":
            t_idx = torch.from_numpy(arr.astype(np.int64))
        else:
            names = classes or known
            lookup = {n: i for i, n in enumerate(names)}
            for name in set(arr.reshape(-1).tolist()):
                if name not in lookup:
                    raise TrafficInputError(f"terrains: {name!r} is not a known terrain; known: {', '.join(names)}")
            t_idx = torch.tensor([lookup[n] for n in arr.reshape(-1).tolist()], dtype=torch.long).view(arr.shape)
    if t_idx.shape != slopes_t.shape:
        raise TrafficInputError(f"terrains/slopes: shapes differ, {tuple(t_idx.shape)} vs {tuple(slopes_t.shape)}")
    mapping, hi = None, len(known)
    if classes is not None:
        for c in classes:
            if c not in known:
                raise TrafficInputError(f"terrain: {c!r} is not a known terrain; known: {', '.join(known)}")
        mapping, hi = torch.tensor([list(known).index(c) for c in classes], dtype=torch.long), len(classes)
    if t_idx.numel() and int(t_idx.max()) >= hi:
        raise TrafficInputError(f"terrains: index {int(t_idx.max())} is out of range 0..{hi - 1}")
    return t_idx, slopes_t, mapping
