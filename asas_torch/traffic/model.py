"""The online trafficability model (thesis chapter 4 and appendix; SPEC.md 2).

:class:`TrafficabilityModel` holds the correlated data model (FIFO queues of
slip, sinkage and roughness per terrain and 1-degree slope bin) and the
trafficability model computed from it (expected and max slip and sinkage,
risk factor, high-slip count, risk level, samples) after every update, so a
prediction is a lookup. See docs/traffic.md for the decisions.

The model composes its concerns: the input checks
(:mod:`~asas_torch.traffic.checks`), the queues
(:mod:`~asas_torch.traffic.queues`), high-slip detection
(:mod:`~asas_torch.traffic.hsd`), the statistics and prediction tables
(:mod:`~asas_torch.traffic.tables`), and its file
(:mod:`~asas_torch.traffic.binding`: save, load, the journal), which
persistence (:mod:`~asas_torch.traffic.persistence`) writes and reads as the
state that :meth:`TrafficabilityModel.export_state` gives.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from typing import Any, Sequence

import numpy as np
import torch

from asas_torch.traffic import risk as R
from asas_torch.traffic.checks import (
    MAX_SLOPE,
    MODEL_DEFAULTS,
    OPTION_DEFAULTS,
    TrafficInputError,
    as_float_array,
    check_new_terrain,
    check_number,
    check_options,
    check_queue_size,
    check_reading,
    check_readings,
    check_terrains,
    memory_limit,
    query_indices,
    queue_bytes,
    terrain_indices,
)
from asas_torch.traffic.binding import FileBinding
from asas_torch.traffic.hsd import HighSlipDetector
from asas_torch.traffic.queues import METRICS, N_BINS, QueueTensor
from asas_torch.traffic.state import ModelState
from asas_torch.traffic.tables import Prediction, PredictionTables, RiskMapPrediction

__all__ = [
    "TrafficInputError",
    "Prediction",
    "RiskMapPrediction",
    "IngestReport",
    "TrafficabilityModel",
    "ModelState",
    "OPTION_DEFAULTS",
    "MAX_SLOPE",
    "queue_bytes",
    "memory_limit",
]


@dataclasses.dataclass
class IngestReport:
    """What :meth:`TrafficabilityModel.add_many` did."""

    accepted: int
    skipped: dict[str, int]


class TrafficabilityModel(FileBinding):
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

    The defaults are those of :class:`~asas_torch.config.TrafficConfig`.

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
        terrains: Sequence[str] = tuple(MODEL_DEFAULTS["terrains"]),
        queue_size: int = MODEL_DEFAULTS["queue_size"],
        high_slip_detection: bool = MODEL_DEFAULTS["high_slip_detection"],
        **options: Any,
    ):
        self.options = check_options(options)
        names = check_terrains(terrains)
        self.queue_size = check_queue_size(queue_size, len(names))
        self.terrains: list[str] = names
        self.high_slip_detection = bool(high_slip_detection)
        self.rules = R.RiskRules(**{f.name: float(self.options[f.name]) for f in dataclasses.fields(R.RiskRules)})
        self._queues = QueueTensor(len(names), self.queue_size)
        self._hsd = HighSlipDetector(len(names), self.queue_size, float(self.options["hsd_alpha"]),
                                     float(self.options["hsd_min_increase"]), self.rules.slip_threshold)
        self._tables = PredictionTables(self._queues, self._hsd, self.rules)
        self.skipped_: Counter = Counter()
        self.seq_ = 0  # number of journaled operations so far
        #: Logs taken in (:class:`~asas_torch.traffic.state.LogRecord`), oldest first.
        self.ingested_: list = []
        self._file = None  # the bound file (persistence.ModelFile: lock, journal), see FileBinding

    # ------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, config) -> "TrafficabilityModel":
        """Build from a :class:`~asas_torch.config.TrafficConfig`."""
        opts = {k: getattr(config, k) for k in OPTION_DEFAULTS}
        return cls(config.terrains, config.queue_size, config.high_slip_detection, **opts)

    def export_state(self) -> ModelState:
        """Everything this model is, as plain data (copies: later updates
        do not change it); :meth:`from_state` rebuilds the model."""
        windows, counts = self._queues.export_windows()
        return ModelState(
            terrains=list(self.terrains), queue_size=self.queue_size,
            high_slip_detection=self.high_slip_detection, options=dict(self.options),
            windows=windows, counts=counts, hsd=[st.copy() for st in self._hsd.states],
            seq=self.seq_, skipped=dict(self.skipped_), ingested=list(self.ingested_),
        )

    @classmethod
    def from_state(cls, state: ModelState) -> "TrafficabilityModel":
        """The (unbound) model of an exported ``state``.

        Raises:
            ValueError: the state is not one a model can have (naming what).
        """
        model = cls(state.terrains, state.queue_size, state.high_slip_detection, **state.options)
        shape = (len(model.terrains), N_BINS, len(METRICS), model.queue_size)
        if tuple(state.windows.shape) != shape or tuple(state.counts.shape) != shape[:2]:
            raise ValueError(f"state: windows {tuple(state.windows.shape)} / counts {tuple(state.counts.shape)} "
                             f"do not match {shape}")
        if state.counts.numel() and not 0 <= int(state.counts.min()) <= int(state.counts.max()) <= model.queue_size:
            raise ValueError(f"state: queue counts must lie in 0..{model.queue_size}")
        if len(state.hsd) != len(model.terrains):
            raise ValueError(f"state: {len(state.hsd)} HSD states for {len(model.terrains)} terrains")
        model._queues.load_windows(state.windows, state.counts)
        for t, st in enumerate(state.hsd):
            model._hsd.restore(t, st)
        model.seq_ = int(state.seq)
        model.skipped_.update(state.skipped)
        model.ingested_ = list(state.ingested)
        model._tables.mark(range(len(model.terrains)))
        return model

    def terrain_index(self, terrain: str) -> int:
        """Index of ``terrain``; :class:`TrafficInputError` if unknown."""
        if not isinstance(terrain, str):
            raise TrafficInputError(f"terrain: expected a terrain name, got {type(terrain).__name__} {terrain!r}")
        try:
            return self.terrains.index(terrain)
        except ValueError:
            raise TrafficInputError(
                f"terrain: {terrain!r} is not a known terrain; known: {', '.join(self.terrains)}"
            ) from None

    # ------------------------------------------------------------ ingest
    def add(self, terrain: str, pitch: float, slip: float, sinkage: float = 0.0, roughness: float = 0.0) -> bool:
        """Add one sample (slip as a fraction, pitch in degrees, sinkage mm).

        Returns:
            True if stored; False if skipped by rule (pitch above 45 degrees,
            or negative with ``negative_pitch="skip"``), counted in ``skipped_``.

        Raises:
            TrafficInputError: naming the field; the model is unchanged.
        """
        t = self.terrain_index(terrain)
        p, s, k, r = check_reading(pitch, slip, sinkage, roughness)
        if p < 0:
            if self.options["negative_pitch"] == "skip":
                self.skipped_["negative pitch"] += 1
                return False
        if abs(p) > MAX_SLOPE:
            self.skipped_["pitch above 45"] += 1
            return False
        self._journal_write([("add", terrain, p, s, k, r)])
        b = int(math.floor(abs(p)))
        if self.high_slip_detection:
            self._hsd.add(self._queues, t, b, (s, k, r))
        else:
            self._queues.push_one(t, b, (s, k, r))
        self._tables.mark([t])
        return True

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
            source: optional :class:`~asas_torch.traffic.state.LogRecord`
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
            terrain = [terrain] * as_float_array("pitch", pitch, None).size
        t_idx = terrain_indices(terrain, self.terrains)
        p, s, k, r = check_readings(pitch, slip, sinkage, roughness, t_idx.size)
        skipped: Counter = Counter()
        if self.options["negative_pitch"] == "abs":
            p = np.abs(p)
        neg, high = p < 0, p > MAX_SLOPE
        if neg.any():
            skipped["negative pitch"] += int(neg.sum())
        if high.any():
            skipped["pitch above 45"] += int(high.sum())
        keep = ~(neg | high)
        t_idx, p, s, k, r = t_idx[keep], p[keep], s[keep], k[keep], r[keep]
        b = np.floor(p).astype(np.int64)
        if source is not None:
            source = dataclasses.replace(source, samples=int(t_idx.size))
        if t_idx.size or source is not None or skipped:
            rows = zip(t_idx.tolist(), p.tolist(), s.tolist(), k.tolist(), r.tolist())
            self._journal_write([("add", self.terrains[ti], pi, si, ki, ri) for ti, pi, si, ki, ri in rows],
                                source=source, batch=True, skipped=dict(skipped))
        if source is not None:
            self.ingested_.append(source)
        if self.high_slip_detection:
            for ti, bi, si, ki, ri in zip(t_idx.tolist(), b.tolist(), s.tolist(), k.tolist(), r.tolist()):
                self._hsd.add(self._queues, ti, bi, (si, ki, ri))
        else:
            self._queues.push(torch.from_numpy(t_idx), torch.from_numpy(b), torch.from_numpy(np.stack([s, k, r], 1)))
        self.skipped_.update(skipped)
        self._tables.mark(sorted(set(t_idx.tolist())))
        return IngestReport(int(t_idx.size), dict(skipped))

    # ------------------------------------------------------------ HSD
    def hsd_state(self, terrain: str) -> dict:
        """HSD state of ``terrain``: ``active, slope_bin, m, p_value, samples,
        detections``."""
        return self._hsd.states[self.terrain_index(terrain)].as_dict()

    def accept_hsd(self, terrain: str) -> int:
        """An expert accepts the high slips: every HSD sample goes into the
        regular model (in arrival order) and HSD mode ends. Returns how many."""
        t = self.terrain_index(terrain)
        self._journal_write([("accept_hsd", terrain)])
        n = self._hsd.accept(self._queues, t)
        self._tables.mark([t])
        return n

    def discard_hsd(self, terrain: str) -> int:
        """An expert discards the HSD data; HSD mode ends. Returns how many."""
        t = self.terrain_index(terrain)
        self._journal_write([("discard_hsd", terrain)])
        n = self._hsd.discard(self._queues, t)
        self._tables.mark([t])
        return n

    # ------------------------------------------------------------ run-time changes
    def add_terrain(self, name: str) -> int:
        """Add an empty terrain type at run time; returns its index."""
        check_new_terrain(name, self.terrains)
        self._journal_write([("add_terrain", name)])
        self.terrains.append(name)
        self._queues.add_terrain()
        self._hsd.add_terrain()
        self._tables.mark([len(self.terrains) - 1])
        return len(self.terrains) - 1

    def set_queue_size(self, n: int) -> None:
        """Change N at run time; every queue keeps its newest samples."""
        n = check_queue_size(n, len(self.terrains))
        self._journal_write([("set_queue_size", n)])
        self.queue_size = n
        self._queues.resize(n)
        self._hsd.resize(n)
        self._tables.mark(range(len(self.terrains)))

    # ------------------------------------------------------------ prediction
    def predict(self, terrain: str, slope: float) -> Prediction:
        """The trafficability of ``terrain`` at ``slope`` degrees (a lookup).

        Slopes above 45 degrees get the penalty (expected slip 100 %, high);
        a negative slope is taken by its magnitude.
        """
        t = self.terrain_index(terrain)
        return self._tables.prediction(t, terrain, slope, abs(check_number("slope", slope)))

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
        t_idx, slopes_t, mapping = query_indices(terrains, slopes, self.terrains, classes)
        return self._tables.gather(t_idx, slopes_t, mapping, fields)

    # ------------------------------------------------------------ views
    def thresholds(self, terrain: str) -> tuple[int | None, int | None]:
        """``(l2m, m2h)``: the lowest slope bin whose level is at least
        medium, and at least high (None where there is none)."""
        return self._tables.thresholds(self.terrain_index(terrain))

    def table(self, terrain: str) -> dict[str, list]:
        """The prediction table of ``terrain`` over bins 0..45, as lists:
        the fields of :class:`Prediction` (levels and sources as names)."""
        return self._tables.table(self.terrain_index(terrain))

    def stored_table(self, terrain: str) -> dict[str, list]:
        """The stored trafficability model of ``terrain`` (no extrapolation,
        no HSD): ``expected_slip`` (NaN where not stored), ``source``
        ("data", "interpolated" or "no data"), ``samples``, ``slip0`` and the
        fit coefficients ``coef`` ``[c0, a1, a2, a3]`` (slope in degrees)."""
        return self._tables.stored_table(self.terrain_index(terrain))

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
        return type(self).from_state(self.export_state())

    def __repr__(self) -> str:
        return (
            f"TrafficabilityModel(terrains={self.terrains}, queue_size={self.queue_size}, "
            f"high_slip_detection={self.high_slip_detection}, samples={self.n_samples()})"
        )
