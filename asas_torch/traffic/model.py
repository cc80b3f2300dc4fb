"""The online trafficability model (thesis chapter 4 and appendix; SPEC.md 2).

:class:`TrafficabilityModel` holds the correlated data model (FIFO queues of
slip, sinkage and roughness per terrain and 1-degree slope bin) and the
trafficability model computed from it (expected and max slip and sinkage,
risk factor, high-slip count, risk level, samples) after every update, so a
prediction is a lookup. See docs/traffic.md for the decisions.
"""

from __future__ import annotations

import math
import numbers
import os
from collections import Counter
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch

from asas_torch.traffic import risk as R
from asas_torch.traffic.hsd import HSDState, detect_window, normal_cut, welch_greater
from asas_torch.traffic.queues import METRICS, N_BINS, QueueTensor

__all__ = [
    "TrafficInputError",
    "Prediction",
    "RiskMapPrediction",
    "IngestReport",
    "TrafficabilityModel",
    "OPTION_DEFAULTS",
]

#: Highest stored slope bin; queries above it get the penalty.
MAX_SLOPE = 45
#: Rows of the packed prediction table per terrain: bins 0..45, penalty, no data.
_ROWS = N_BINS + 2
_PENALTY_ROW, _NODATA_ROW = N_BINS, N_BINS + 1

#: Options accepted by the constructor (the same names as TrafficConfig).
OPTION_DEFAULTS: dict[str, Any] = {
    "negative_pitch": "skip",
    "slip_threshold": 0.20,
    "rf_medium": 0.05,
    "rf_high": 0.65,
    "es_medium": 0.20,
    "es_high": 0.50,
    "reliable_fraction": 0.25,
    "hsd_alpha": 0.01,
    "hsd_min_increase": 0.10,
    "journal_fsync": True,
}
_NEGATIVE_PITCH = ("skip", "abs")
_FIELDS = ("expected_slip", "max_slip", "expected_sinkage", "max_sinkage", "risk_factor", "n_high_slip", "samples")


def queue_bytes(queue_size: int, n_terrains: int) -> int:
    """Bytes of the regular and HSD queue tensors for ``queue_size`` N."""
    from asas_torch.traffic.queues import spare_for

    return 2 * n_terrains * N_BINS * len(METRICS) * (queue_size + spare_for(queue_size)) * 8


def memory_limit() -> int:
    """Half the machine's physical memory (8 GiB where it cannot be read):
    the most the queues may take."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError, AttributeError):
        return 8 << 30


class TrafficInputError(ValueError):
    """A sample or query is invalid; the message names the field."""


@dataclass(frozen=True)
class Prediction:
    """The trafficability of one terrain at one slope.

    ``expected_slip`` and ``max_slip`` are fractions; sinkage in millimetres;
    ``risk_factor`` is the share of the queue's samples above 20 % slip;
    ``source`` says where the expected slip came from: "data",
    "interpolated", "extrapolated", "penalty" (slope above 45) or "no data";
    ``hsd`` is true while the terrain's high-slip model answers.
    """

    terrain: str
    slope: float
    expected_slip: float
    max_slip: float
    expected_sinkage: float
    max_sinkage: float
    risk_factor: float
    n_high_slip: int
    risk_level: str
    samples: int
    source: str
    hsd: bool = False


@dataclass
class RiskMapPrediction:
    """Batched predictions: tensors shaped like the query.

    ``risk_level`` holds codes into :data:`LEVELS` (0 low, 1 medium, 2 high)
    and ``source`` codes into :data:`SOURCES`.
    """

    expected_slip: torch.Tensor | None = None
    max_slip: torch.Tensor | None = None
    expected_sinkage: torch.Tensor | None = None
    max_sinkage: torch.Tensor | None = None
    risk_factor: torch.Tensor | None = None
    n_high_slip: torch.Tensor | None = None
    samples: torch.Tensor | None = None
    risk_level: torch.Tensor | None = None
    source: torch.Tensor | None = None

    LEVELS = R.LEVELS
    SOURCES = R.SOURCES


@dataclass
class IngestReport:
    """What :meth:`TrafficabilityModel.add_many` did."""

    accepted: int
    skipped: dict[str, int]


def _check_number(name: str, value: Any, row: int | None = None) -> float:
    where = name if row is None else f"{name} (row {row})"
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Real, np.number)):
        raise TrafficInputError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise TrafficInputError(f"{where}: must be finite, got {v!r}")
    return v + 0.0  # -0.0 -> 0.0: a reading has no sign of zero


def _as_float_array(name: str, value: Any, n: int | None) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        arr = value.detach().cpu().numpy()
    else:
        arr = np.asarray(value)
    if arr.ndim == 0:
        arr = arr.reshape(1) if n is None else np.full(n, arr.item() if arr.dtype != object else arr.item())
    arr = arr.reshape(-1)
    if arr.dtype.kind not in "iuf":
        for i, v in enumerate(arr):
            _check_number(name, v, i)  # raises for the first non-number
        arr = arr.astype(np.float64)
    arr = arr.astype(np.float64, copy=False)
    if n is not None and arr.size != n:
        raise TrafficInputError(f"{name}: expected {n} values, got {arr.size}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.argmax(bad))
        raise TrafficInputError(f"{name} (row {i}): must be finite, got {arr[i]!r}")
    return arr + 0.0  # -0.0 -> 0.0, as for single values


class TrafficabilityModel:
    """FIFO queues of slip/sinkage/roughness per terrain and slope bin, and the
    trafficability model computed from them.

    Args:
        terrains: the terrain types (an expert may add more at run time).
        queue_size: N, samples per queue (changeable at run time).
        high_slip_detection: run the appendix's HSD after each update (off by
            default, as in the thesis's field tests).
        **options: see :data:`OPTION_DEFAULTS` (the ``TrafficConfig`` names):
            ``negative_pitch`` ("skip" or "abs"), the risk thresholds
            ``slip_threshold, rf_medium, rf_high, es_medium, es_high``, the
            reliability share ``reliable_fraction`` (N/4), HSD's ``hsd_alpha``
            and ``hsd_min_increase``, and ``journal_fsync``.

    Example:
        >>> m = TrafficabilityModel(queue_size=4)
        >>> for s in (0.05, 0.06, 0.3, 0.07):
        ...     _ = m.add("sand", 10.2, s)
        >>> p = m.predict("sand", 10.5)
        >>> (round(p.expected_slip, 3), p.risk_factor, p.risk_level, p.source)
        (0.12, 0.25, 'medium', 'data')
    """

    def __init__(
        self,
        terrains: Sequence[str] = ("bedrock", "gravel", "sand"),
        queue_size: int = 20,
        high_slip_detection: bool = False,
        **options: Any,
    ):
        unknown = sorted(set(options) - set(OPTION_DEFAULTS))
        if unknown:
            raise TypeError(
                f"TrafficabilityModel: unknown option(s) {', '.join(unknown)}; allowed: {', '.join(OPTION_DEFAULTS)}"
            )
        self.options = {**OPTION_DEFAULTS, **options}
        if self.options["negative_pitch"] not in _NEGATIVE_PITCH:
            raise ValueError(
                f"negative_pitch: {self.options['negative_pitch']!r} is not allowed; expected one of {_NEGATIVE_PITCH}"
            )
        for f in fields(R.RiskRules):
            v = self.options[f.name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"{f.name}: expected a number in 0..1, got {v!r}")
        for key in ("hsd_alpha", "hsd_min_increase"):
            v = self.options[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"{key}: expected a number in 0..1, got {v!r}")
        if not isinstance(self.options["journal_fsync"], bool):
            raise ValueError(f"journal_fsync: expected true/false, got {self.options['journal_fsync']!r}")
        names = [str(t) for t in terrains]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"terrains: expected distinct names, got {names}")
        for name in names:
            self._check_terrain_name(name, names=[])
        self._check_queue_size(queue_size, len(names))
        self.terrains: list[str] = names
        self.queue_size = int(queue_size)
        self.high_slip_detection = bool(high_slip_detection)
        self.rules = R.RiskRules(
            **{f.name: float(self.options[f.name]) for f in fields(R.RiskRules)}
        )
        self._queues = QueueTensor(len(names), self.queue_size)
        self._hsd_queues = QueueTensor(len(names), self.queue_size)
        self._hsd = [HSDState() for _ in names]
        self.skipped_: Counter = Counter()
        self.seq_ = 0  # number of journaled operations so far
        #: Logs taken in (:class:`~asas_torch.traffic.persistence.LogRecord`), oldest first.
        self.ingested_: list = []
        self._journal = None  # set by persistence when bound to a file
        self._lock = None  # the file's writer lock while bound
        self._file_journal = False  # the loaded file said it was bound to a journal
        self._stats: dict[str, np.ndarray] = {}
        self._dirty: set[int] = set()
        self._recompute(range(len(names)))

    # ------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, config) -> "TrafficabilityModel":
        """Build from a :class:`~asas_torch.config.TrafficConfig`."""
        opts = {k: getattr(config, k) for k in OPTION_DEFAULTS if hasattr(config, k)}
        return cls(config.terrains, config.queue_size, config.high_slip_detection, **opts)

    @staticmethod
    def _check_queue_size(n: Any, n_terrains: int = 1) -> None:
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

    @staticmethod
    def _check_terrain_name(name: Any, names: Sequence[str]) -> None:
        from asas_torch.names import check_terrain_name

        check_terrain_name(name)
        if name in names:
            raise ValueError(f"terrain: {name!r} already exists")

    def terrain_index(self, terrain: str) -> int:
        """Index of ``terrain``; :class:`TrafficInputError` if unknown."""
        try:
            return self.terrains.index(terrain)
        except ValueError:
            raise TrafficInputError(
                f"terrain: {terrain!r} is not a known terrain; known: {', '.join(self.terrains)}"
            ) from None

    # ------------------------------------------------------------ ingest
    def _bin_pitch(self, pitch: float) -> int | str:
        """The bin of a checked pitch, or the reason it is skipped."""
        if pitch < 0:
            if self.options["negative_pitch"] == "skip":
                return "negative pitch"
            pitch = -pitch
        if pitch > MAX_SLOPE:
            return "pitch above 45"
        return int(math.floor(pitch))

    def add(self, terrain: str, pitch: float, slip: float, sinkage: float = 0.0, roughness: float = 0.0) -> bool:
        """Add one sample (slip as a fraction, pitch in degrees, sinkage mm).

        Returns:
            True if stored; False if skipped by rule (pitch above 45 degrees,
            or negative with ``negative_pitch="skip"``), counted in ``skipped_``.

        Raises:
            TrafficInputError: naming the field; the model is unchanged.
        """
        t = self.terrain_index(terrain) if isinstance(terrain, str) else self._bad_terrain(terrain)
        p = _check_number("pitch", pitch)
        s = _check_number("slip", slip)
        k = _check_number("sinkage", sinkage)
        r = _check_number("roughness", roughness)
        if not -1.0 <= s <= 1.0:
            raise TrafficInputError(f"slip: {s!r} is outside -1..1 (slip is a fraction: 0.25 = 25%)")
        if k < 0:
            raise TrafficInputError(f"sinkage: must be >= 0, got {k!r}")
        if r < 0:
            raise TrafficInputError(f"roughness: must be >= 0, got {r!r}")
        b = self._bin_pitch(p)
        if isinstance(b, str):
            self.skipped_[b] += 1
            return False
        self._journal_write([("add", terrain, p, s, k, r)])
        self._apply_one(t, b, s, k, r)
        self._refresh([t])
        return True

    def _bad_terrain(self, terrain: Any) -> int:
        raise TrafficInputError(f"terrain: expected a terrain name, got {type(terrain).__name__} {terrain!r}")

    def _apply_one(self, t: int, b: int, s: float, k: float, r: float) -> None:
        if self.high_slip_detection:
            self._add_with_hsd(t, b, s, k, r)
        else:
            self._push(self._queues, t, b, (s, k, r))

    @staticmethod
    def _push(q: QueueTensor, t: int, b: int, sample: tuple[float, float, float]) -> None:
        head, count = q.head.numpy(), q.count.numpy()  # views: no per-call torch overhead
        h = int(head[t, b])
        q.values.numpy()[t, b, :, h] = sample
        head[t, b] = (h + 1) % q.capacity
        count[t, b] = min(int(count[t, b]) + 1, q.capacity)

    def add_many(
        self,
        terrain: Any,
        pitch: Any = None,
        slip: Any = None,
        sinkage: Any = None,
        roughness: Any = None,
        source: Any = None,
    ) -> IngestReport:
        """Add a batch of samples, vectorised, in order, as one unit: when
        bound to a file, the batch is journaled between ``begin`` and
        ``commit`` lines, so a crash leaves all of it or none.

        Args:
            terrain: names (sequence/array; one name for the whole batch) or
                terrain indices (integer tensor/array), or a DataFrame / dict
                with columns ``terrain,
                pitch, slip`` and optionally ``sinkage, roughness``.
            pitch, slip, sinkage, roughness: ``(S,)`` numbers (tensors, arrays
                or lists); sinkage and roughness default to 0.
            source: optional :class:`~asas_torch.traffic.persistence.LogRecord`
                of the log these rows came from; it is recorded (with the
                stored count) in :attr:`ingested_` and the journal, so an
                ingest can tell which rows a model already has.

        Returns:
            :class:`IngestReport` (stored count and skipped counts by reason).

        Raises:
            TrafficInputError: naming the field and first bad row; nothing of
            the batch is stored.
        """
        if pitch is None and hasattr(terrain, "__getitem__") and not isinstance(terrain, (str, torch.Tensor, np.ndarray)):
            table = terrain
            try:
                terrain, pitch, slip = table["terrain"], table["pitch"], table["slip"]
            except (KeyError, IndexError, TypeError):
                raise TrafficInputError("add_many: a table needs columns terrain, pitch, slip") from None
            cols = getattr(table, "columns", None)
            keys = list(cols) if cols is not None else list(table.keys())
            sinkage = table["sinkage"] if "sinkage" in keys else None
            roughness = table["roughness"] if "roughness" in keys else None
        if pitch is None or slip is None:
            raise TrafficInputError("add_many: pitch and slip are required")
        if isinstance(terrain, str):  # one terrain for the whole batch
            n_rows = np.asarray(pitch.detach().cpu() if isinstance(pitch, torch.Tensor) else pitch).size
            terrain = [terrain] * n_rows
        t_idx = self._terrain_indices(terrain)
        n = t_idx.size
        p = _as_float_array("pitch", pitch, n)
        s = _as_float_array("slip", slip, n)
        k = np.zeros(n) if sinkage is None else _as_float_array("sinkage", sinkage, n)
        r = np.zeros(n) if roughness is None else _as_float_array("roughness", roughness, n)
        for name, arr, ok in (
            ("slip", s, (s >= -1) & (s <= 1)),
            ("sinkage", k, k >= 0),
            ("roughness", r, r >= 0),
        ):
            if not ok.all():
                i = int(np.argmin(ok))
                rule = "outside -1..1" if name == "slip" else "negative"
                raise TrafficInputError(f"{name} (row {i}): {arr[i]!r} is {rule}")
        skipped: Counter = Counter()
        if self.options["negative_pitch"] == "abs":
            p = np.abs(p)
        neg = p < 0
        high = p > MAX_SLOPE
        if neg.any():
            skipped["negative pitch"] += int(neg.sum())
        if high.any():
            skipped["pitch above 45"] += int(high.sum())
        keep = ~(neg | high)
        t_idx, p, s, k, r = t_idx[keep], p[keep], s[keep], k[keep], r[keep]
        b = np.floor(p).astype(np.int64)
        if source is not None:
            import dataclasses

            source = dataclasses.replace(source, samples=int(t_idx.size))
        if t_idx.size or source is not None or skipped:
            self._journal_write(
                [("add", self.terrains[ti], pi, si, ki, ri) for ti, pi, si, ki, ri in zip(t_idx.tolist(), p.tolist(), s.tolist(), k.tolist(), r.tolist())],
                source=source,
                batch=True,
                skipped=dict(skipped),
            )
        if source is not None:
            self.ingested_.append(source)
        if self.high_slip_detection:
            for ti, bi, si, ki, ri in zip(t_idx.tolist(), b.tolist(), s.tolist(), k.tolist(), r.tolist()):
                self._add_with_hsd(ti, bi, si, ki, ri)
        else:
            self._queues.push(
                torch.from_numpy(t_idx), torch.from_numpy(b), torch.from_numpy(np.stack([s, k, r], 1))
            )
        self.skipped_.update(skipped)
        self._refresh(sorted(set(t_idx.tolist())))
        return IngestReport(int(t_idx.size), dict(skipped))

    def _terrain_indices(self, terrain: Any) -> np.ndarray:
        if isinstance(terrain, torch.Tensor):
            terrain = terrain.detach().cpu().numpy()
        arr = np.asarray(terrain)
        if arr.ndim == 0:
            arr = arr.reshape(1)
        if arr.dtype.kind in "iu":
            bad = (arr < 0) | (arr >= len(self.terrains))
            if bad.any():
                i = int(np.argmax(bad))
                raise TrafficInputError(
                    f"terrain (row {i}): index {int(arr[i])} is out of range 0..{len(self.terrains) - 1}"
                )
            return arr.astype(np.int64)
        lookup = {name: i for i, name in enumerate(self.terrains)}
        out = np.empty(arr.size, dtype=np.int64)
        for i, name in enumerate(arr.reshape(-1).tolist()):
            if name not in lookup:
                raise TrafficInputError(
                    f"terrain (row {i}): {name!r} is not a known terrain; known: {', '.join(self.terrains)}"
                )
            out[i] = lookup[name]
        return out

    # ------------------------------------------------------------ HSD
    def _slip_window(self, q: QueueTensor, t: int, b: int, size: int | None = None) -> np.ndarray:
        return q.window(t, b, size)[0].numpy()

    def _add_with_hsd(self, t: int, b: int, s: float, k: float, r: float) -> None:
        st = self._hsd[t]
        alpha, inc = float(self.options["hsd_alpha"]), float(self.options["hsd_min_increase"])
        if not st.active:
            self._push(self._queues, t, b, (s, k, r))
            found = detect_window(self._slip_window(self._queues, t, b), alpha, inc)
            if found is None:
                return
            m, p = found
            moved = self._queues.pop_newest(t, b, m)
            st.active, st.slope_bin, st.m, st.p_value = True, b, m, p
            st.detections += 1
            st.arrivals = []
            for j in range(moved.shape[1]):
                sample = tuple(float(v) for v in moved[:, j])
                st.arrivals.append((b, *sample))
                self._push(self._hsd_queues, t, b, sample)
            return
        self._push(self._hsd_queues, t, b, (s, k, r))
        st.arrivals.append((b, s, k, r))
        reg = self._slip_window(self._queues, t, b)
        new = self._slip_window(self._hsd_queues, t, b, max(st.m, 4))
        if len(reg) < 2 or len(new) < 2:
            return  # nothing to compare with here: stay in HSD mode
        p = welch_greater(new, reg)
        st.p_value = p
        differ = p < alpha and float(new.mean() - reg.mean()) >= inc
        if not differ and s <= normal_cut(reg, self.rules.slip_threshold):
            self._end_hsd(t, keep_tail=True)

    def _end_hsd(self, t: int, keep_tail: bool) -> None:
        st = self._hsd[t]
        tail: list[tuple[int, float, float, float]] = []
        if keep_tail:
            cuts: dict[int, float] = {}
            for arrival in reversed(st.arrivals[st.m :]):
                b = arrival[0]
                if b not in cuts:
                    cuts[b] = normal_cut(self._slip_window(self._queues, t, b), self.rules.slip_threshold)
                if arrival[1] > cuts[b]:
                    break
                tail.append(arrival)
            tail.reverse()
        for b, s, k, r in tail:
            self._push(self._queues, t, b, (s, k, r))
        self._hsd_queues.clear_terrain(t)
        detections = st.detections
        self._hsd[t] = HSDState(detections=detections)

    def hsd_state(self, terrain: str) -> dict:
        """HSD state of ``terrain``: ``active, slope_bin, m, p_value, samples,
        detections``."""
        return self._hsd[self.terrain_index(terrain)].as_dict()

    def accept_hsd(self, terrain: str) -> int:
        """An expert accepts the high slips: every HSD sample goes into the
        regular model (in arrival order) and HSD mode ends. Returns how many."""
        t = self.terrain_index(terrain)
        self._journal_write([("accept_hsd", terrain)])
        n = self._accept(t)
        self._refresh([t])
        return n

    def _accept(self, t: int) -> int:
        st = self._hsd[t]
        for b, s, k, r in st.arrivals:
            self._push(self._queues, t, b, (s, k, r))
        n = len(st.arrivals)
        self._hsd_queues.clear_terrain(t)
        self._hsd[t] = HSDState(detections=st.detections)
        return n

    def discard_hsd(self, terrain: str) -> int:
        """An expert discards the HSD data; HSD mode ends. Returns how many."""
        t = self.terrain_index(terrain)
        self._journal_write([("discard_hsd", terrain)])
        n = self._hsd[t].samples
        self._end_hsd(t, keep_tail=False)
        self._refresh([t])
        return n

    # ------------------------------------------------------------ run-time changes
    def add_terrain(self, name: str) -> int:
        """Add an empty terrain type at run time; returns its index."""
        self._check_terrain_name(name, self.terrains)
        self._journal_write([("add_terrain", name)])
        self._add_terrain(name)
        return len(self.terrains) - 1

    def _add_terrain(self, name: str) -> None:
        self.terrains.append(name)
        self._queues.add_terrain()
        self._hsd_queues.add_terrain()
        self._hsd.append(HSDState())
        self._refresh([len(self.terrains) - 1])

    def set_queue_size(self, n: int) -> None:
        """Change N at run time; every queue keeps its newest samples."""
        self._check_queue_size(n, len(self.terrains))
        self._journal_write([("set_queue_size", int(n))])
        self._set_queue_size(int(n))

    def _set_queue_size(self, n: int) -> None:
        self.queue_size = n
        self._queues.resize(n)
        self._hsd_queues.resize(n)
        self._refresh(range(len(self.terrains)))

    # ------------------------------------------------------------ statistics
    def _refresh(self, terrains: Iterable[int]) -> None:
        """Mark ``terrains`` as changed. Their statistics are recomputed once,
        before the next read (prediction, thresholds, tables), however many
        samples came in between: a rover adding a sample per second and
        querying a risk map per image pays for one refresh per image."""
        self._dirty.update(int(t) for t in terrains)

    def _ensure(self) -> None:
        if self._dirty:
            ts = sorted(self._dirty)
            self._dirty.clear()
            self._recompute(ts)

    def _recompute(self, terrains: Iterable[int]) -> None:
        """Recompute the stored model of ``terrains`` and the prediction
        tables (extrapolation needs every terrain's stored model)."""
        ts = sorted(set(int(t) for t in terrains))
        if ts:
            values, ages, count = self._queues.arrays(ts)
            mask = ages < count[..., None]
            st = R.queue_statistics(values, mask, self.rules.slip_threshold)
            st["slip0"] = R.intercept(values[:, :, 0], ages, st["n"], self.queue_size)
            es, src, coef = R.stored_expected_slip(st, st["slip0"], self.queue_size, self.rules)
            st.update(stored_es=es, stored_src=src, coef=coef)
            t_all = len(self.terrains)
            for key, val in st.items():
                tab = self._stats.get(key)
                if tab is None or tab.shape[0] != t_all:
                    old = tab
                    tab = np.zeros((t_all,) + val.shape[1:], dtype=val.dtype)
                    if old is not None:
                        tab[: old.shape[0]] = old
                    self._stats[key] = tab
                tab[ts] = val
        self._build_tables()

    def _build_tables(self) -> None:
        s = self._stats
        es, src = R.extrapolate(s["stored_es"], s["stored_src"], s["slip0"])
        cols = {
            "expected_slip": es,
            "max_slip": s["max_slip"].copy(),
            "expected_sinkage": s["mean_sinkage"].copy(),
            "max_sinkage": s["max_sinkage"].copy(),
            "risk_factor": s["risk_factor"].copy(),
            "n_high_slip": s["n_high"].astype(np.float64),
            "samples": s["n"].astype(np.float64),
        }
        hsd_flag = np.zeros(es.shape, dtype=bool)
        active = [t for t, st in enumerate(self._hsd) if st.active]
        if active:
            values, ages, count = self._hsd_queues.arrays(active)
            h = R.queue_statistics(values, ages < count[..., None], self.rules.slip_threshold)
            has = h["n"] > 0
            for name, key in (
                ("expected_slip", "mean_slip"),
                ("max_slip", "max_slip"),
                ("expected_sinkage", "mean_sinkage"),
                ("max_sinkage", "max_sinkage"),
                ("risk_factor", "risk_factor"),
                ("n_high_slip", "n_high"),
                ("samples", "n"),
            ):
                cols[name][active] = np.where(has, h[key], cols[name][active])
            src = src.copy()
            src[active] = np.where(has, np.int8(R.DATA), src[active])
            hsd_flag[active] = has
        level = R.risk_levels(cols["expected_slip"], cols["risk_factor"], self.rules)
        t_count = es.shape[0]
        nf = len(_FIELDS)
        table = np.full((t_count, _ROWS, nf + 3), np.nan)
        for j, name in enumerate(_FIELDS):
            table[:, :N_BINS, j] = cols[name]
        table[:, :N_BINS, nf] = level
        table[:, :N_BINS, nf + 1] = src
        table[:, :N_BINS, nf + 2] = hsd_flag
        pen = table[:, _PENALTY_ROW]
        pen[:, 0] = pen[:, 1] = 1.0  # expected and max slip: 100 % (thesis 4.4.1)
        pen[:, 5] = pen[:, 6] = 0.0
        pen[:, nf], pen[:, nf + 1], pen[:, nf + 2] = 2, R.PENALTY, 0
        nod = table[:, _NODATA_ROW]
        nod[:, 5] = nod[:, 6] = 0.0
        nod[:, nf], nod[:, nf + 1], nod[:, nf + 2] = 2, R.NO_DATA, 0
        self._table = table
        self._tables_t = None  # torch copies for predict_many, built on demand

    def _torch_tables(self) -> tuple:
        self._ensure()
        if self._tables_t is None:
            flat = torch.from_numpy(self._table.reshape(-1, self._table.shape[-1]))
            nf = len(_FIELDS)
            self._tables_t = (
                [flat[:, j].to(torch.float32).contiguous() for j in range(nf)],
                flat[:, nf].to(torch.int8).contiguous(),
                flat[:, nf + 1].to(torch.int8).contiguous(),
            )
        return self._tables_t

    # ------------------------------------------------------------ prediction
    def predict(self, terrain: str, slope: float) -> Prediction:
        """The trafficability of ``terrain`` at ``slope`` degrees (a lookup).

        Slopes above 45 degrees get the penalty (expected slip 100 %, high);
        a negative slope is taken by its magnitude.
        """
        t = self.terrain_index(terrain) if isinstance(terrain, str) else self._bad_terrain(terrain)
        x = abs(_check_number("slope", slope))
        row = _PENALTY_ROW if x > MAX_SLOPE else int(math.floor(x))
        self._ensure()
        v = self._table[t, row].tolist()
        return Prediction(
            terrain=terrain,
            slope=float(slope),
            expected_slip=v[0],
            max_slip=v[1],
            expected_sinkage=v[2],
            max_sinkage=v[3],
            risk_factor=v[4],
            n_high_slip=int(v[5]),
            risk_level=R.LEVELS[int(v[7])],
            samples=int(v[6]),
            source=R.SOURCES[int(v[8])],
            hsd=bool(v[9]),
        )

    def predict_many(
        self,
        terrains: Any,
        slopes: Any,
        fields: Sequence[str] | None = None,
        classes: Sequence[str] | None = None,
    ) -> RiskMapPrediction:
        """Predictions for whole risk maps: one gather into the precomputed
        tables per field.

        Args:
            terrains: integer tensor of terrain indices (into ``self.terrains``,
                or into ``classes`` when given), any shape; a negative index
                means "unknown terrain" and gets "no data" (high risk). A
                sequence of names is accepted too.
            slopes: float tensor of slopes in degrees, same shape; NaN gives
                "no data"; above 45 the penalty.
            fields: which of ``expected_slip, max_slip, expected_sinkage,
                max_sinkage, risk_factor, n_high_slip, samples, risk_level,
                source`` to fill (default all).
            classes: names of the classes that ``terrains`` indexes (for a
                classifier with another class order).

        Returns:
            :class:`RiskMapPrediction` of float32 / int8 tensors shaped like
            ``slopes``.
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
                names = classes or self.terrains
                lookup = {n: i for i, n in enumerate(names)}
                for name in set(arr.reshape(-1).tolist()):
                    if name not in lookup:
                        raise TrafficInputError(
                            f"terrains: {name!r} is not a known terrain; known: {', '.join(names)}"
                        )
                t_idx = torch.tensor([lookup[n] for n in arr.reshape(-1).tolist()], dtype=torch.long).view(arr.shape)
        if t_idx.shape != slopes_t.shape:
            raise TrafficInputError(f"terrains/slopes: shapes differ, {tuple(t_idx.shape)} vs {tuple(slopes_t.shape)}")
        if classes is not None:
            mapping = torch.tensor([self.terrain_index(c) for c in classes], dtype=torch.long)
            hi = len(classes)
        else:
            mapping, hi = None, len(self.terrains)
        if t_idx.numel() and int(t_idx.max()) >= hi:
            raise TrafficInputError(f"terrains: index {int(t_idx.max())} is out of range 0..{hi - 1}")
        # Few full passes over the map: the row is built in float (floor,
        # then the penalty and no-data rows filled in place) and turned into
        # a flat index into the [terrain x 48] tables once.
        x = slopes_t.abs()
        row = x.floor()
        row.masked_fill_(x > MAX_SLOPE, float(_PENALTY_ROW))
        nan = torch.isnan(x)
        if bool(nan.any()):
            row.masked_fill_(nan, float(_NODATA_ROW))
        t_safe = t_idx
        if t_idx.numel() and int(t_idx.min()) < 0:
            row.masked_fill_(t_idx < 0, float(_NODATA_ROW))
            t_safe = t_idx.clamp(min=0)
        if mapping is not None:
            t_safe = mapping[t_safe]
        flat = t_safe.mul(_ROWS).add_(row.to(torch.long))
        wanted = set(fields) if fields is not None else set(_FIELDS) | {"risk_level", "source"}
        allowed = set(_FIELDS) | {"risk_level", "source"}
        if not wanted <= allowed:
            raise ValueError(f"fields: unknown {sorted(wanted - allowed)}; allowed: {sorted(allowed)}")
        cols, levels, sources = self._torch_tables()
        out = RiskMapPrediction()
        for j, name in enumerate(_FIELDS):
            if name in wanted:
                setattr(out, name, torch.take(cols[j], flat))
        if "risk_level" in wanted:
            out.risk_level = torch.take(levels, flat)
        if "source" in wanted:
            out.source = torch.take(sources, flat)
        return out

    # ------------------------------------------------------------ views
    def thresholds(self, terrain: str) -> tuple[int | None, int | None]:
        """``(l2m, m2h)``: the lowest slope bin whose level is at least
        medium, and at least high (None where there is none)."""
        t = self.terrain_index(terrain)
        self._ensure()
        level = self._table[t, :N_BINS, len(_FIELDS)]
        med, high = np.flatnonzero(level >= 1), np.flatnonzero(level >= 2)
        return (int(med[0]) if med.size else None, int(high[0]) if high.size else None)

    def table(self, terrain: str) -> dict[str, list]:
        """The prediction table of ``terrain`` over bins 0..45, as lists:
        the fields of :class:`Prediction` (levels and sources as names)."""
        t = self.terrain_index(terrain)
        self._ensure()
        tab = self._table[t, :N_BINS]
        out = {name: tab[:, j].tolist() for j, name in enumerate(_FIELDS)}
        out["risk_level"] = [R.LEVELS[int(v)] for v in tab[:, len(_FIELDS)]]
        out["source"] = [R.SOURCES[int(v)] for v in tab[:, len(_FIELDS) + 1]]
        return out

    def stored_table(self, terrain: str) -> dict[str, list]:
        """The stored trafficability model of ``terrain`` (no extrapolation,
        no HSD): ``expected_slip`` (NaN where not stored), ``source``
        ("data", "interpolated" or "no data"), ``samples``, ``slip0`` and the
        fit coefficients ``coef`` ``[c0, a1, a2, a3]`` (slope in degrees)."""
        t = self.terrain_index(terrain)
        self._ensure()
        s = self._stats
        return {
            "expected_slip": s["stored_es"][t].tolist(),
            "source": [R.SOURCES[int(v)] for v in s["stored_src"][t]],
            "samples": s["n"][t].tolist(),
            "slip0": float(s["slip0"][t]),
            "coef": s["coef"][t].tolist(),
        }

    def queue(self, terrain: str, slope_bin: int, metric: str = "slip") -> torch.Tensor:
        """The active queue of one bin, oldest first, ``(n,)`` float64."""
        t = self.terrain_index(terrain)
        if metric not in METRICS:
            raise ValueError(f"metric: {metric!r} is not allowed; expected one of {METRICS}")
        if isinstance(slope_bin, bool) or not isinstance(slope_bin, (int, np.integer)) or not 0 <= slope_bin <= MAX_SLOPE:
            raise ValueError(f"slope_bin: expected an integer 0..45, got {slope_bin!r}")
        return self._queues.window(t, int(slope_bin))[METRICS.index(metric)].clone()

    def n_samples(self) -> int:
        """Samples in all active queues."""
        return int(self._queues.active_count().sum())

    def copy(self) -> "TrafficabilityModel":
        """An unbound deep copy (no journal)."""
        from asas_torch.traffic.persistence import model_from_text, model_to_text

        return model_from_text(model_to_text(self), "<copy>")

    # ------------------------------------------------------------ persistence
    def _journal_write(self, ops: list[tuple], source: Any = None, batch: bool = False,
                       skipped: dict | None = None) -> None:
        if self._journal is not None:
            self._journal.append(ops, self, source=source, batch=batch, skipped=skipped)
        else:
            self.seq_ += len(ops) + (2 if batch or source is not None else 0)

    def save(self, path: str | Path, bind: bool = True, lock_timeout: float | None = None) -> Path:
        """Write the model atomically to ``path`` (text, checksummed). With
        ``bind`` (default) later updates go to the journal ``path +
        '.journal'`` before they change the model, so nothing accepted is lost
        between saves; ``bind=False`` writes a snapshot and leaves any
        current binding alone. Binding takes the file's writer lock
        (``<path>.lock``, held until :meth:`close`; a second writer waits
        ``lock_timeout`` seconds, then gets
        :class:`~asas_torch.traffic.persistence.ModelLockedError`)."""
        from asas_torch.traffic.persistence import save_model

        return save_model(self, path, bind=bind, lock_timeout=lock_timeout)

    @classmethod
    def load(cls, path: str | Path, bind: bool = True, lock_timeout: float | None = None) -> "TrafficabilityModel":
        """Load ``path`` and replay its journal's committed entries; refuse a
        damaged file, a missing journal the file expects, or a journal that is
        not a file with a :class:`~asas_torch.traffic.persistence.ModelFileError`.
        ``bind`` takes the writer lock (see :meth:`save`)."""
        from asas_torch.traffic.persistence import load_model

        return load_model(path, bind=bind, lock_timeout=lock_timeout)

    @classmethod
    def open(cls, path: str | Path, lock_timeout: float | None = None, **kwargs: Any) -> "TrafficabilityModel":
        """Load ``path`` if it exists, else create a model with ``kwargs``,
        save it there at once and bind it (so every sample is journaled).
        The writer lock is taken first, so two processes never both create."""
        from asas_torch.traffic.persistence import ModelFileError, load_model, lock_model

        p = Path(path)
        lock = lock_model(p, lock_timeout)
        try:
            if p.exists():
                return load_model(p, bind=True, lock=lock)
            journal = p.with_name(p.name + ".journal")
            if journal.exists() and (not journal.is_file() or journal.stat().st_size > 0):
                raise ModelFileError(
                    f"{p}: model file is missing but its journal {journal.name} has entries; "
                    "refusing to start an empty model over them (restore the file, or remove the journal)"
                )
            model = cls(**kwargs)
            model._lock = lock
            model.save(p)
            return model
        except BaseException:
            lock.release()
            raise

    def close(self) -> None:
        """Close the journal and release the writer lock (the model stays
        usable, unbound)."""
        if self._journal is not None:
            self._journal.close()
            self._journal = None
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __repr__(self) -> str:
        return (
            f"TrafficabilityModel(terrains={self.terrains}, queue_size={self.queue_size}, "
            f"high_slip_detection={self.high_slip_detection}, samples={self.n_samples()})"
        )
