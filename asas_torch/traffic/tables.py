"""The trafficability model's statistics and prediction tables (thesis
4.3.3-4.4; SPEC.md 2).

:class:`PredictionTables` keeps, per terrain and 1-degree slope bin, the
statistics of the regular queues (the stored model: expected slip with its
fit and interpolation, max slip, sinkage, risk factor, high-slip count,
samples) and one packed table ``[terrain, 48, field]`` of what a query gets:
bins 0..45 (the HSD model's statistics where a terrain is in HSD mode, the
cross-terrain extrapolation where a bin has no stored slip), the penalty row
(slope above 45) and the "no data" row. A prediction is a lookup; the
statistics of changed terrains are recomputed once, before the next read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch

from asas_torch.traffic import risk as R
from asas_torch.traffic.checks import MAX_SLOPE
from asas_torch.traffic.hsd import HighSlipDetector
from asas_torch.traffic.queues import N_BINS, QueueTensor

__all__ = ["Prediction", "RiskMapPrediction", "PredictionTables", "FIELDS", "ROWS", "PENALTY_ROW", "NODATA_ROW"]

#: Rows of the packed prediction table per terrain: bins 0..45, penalty, no data.
ROWS = N_BINS + 2
PENALTY_ROW, NODATA_ROW = N_BINS, N_BINS + 1
#: The numeric fields of the table, in column order (then level, source, HSD flag).
FIELDS = ("expected_slip", "max_slip", "expected_sinkage", "max_sinkage", "risk_factor", "n_high_slip", "samples")
_NF = len(FIELDS)
#: Table field <- statistic of :func:`~asas_torch.traffic.risk.queue_statistics` (HSD override).
_HSD_STATS = (
    ("expected_slip", "mean_slip"),
    ("max_slip", "max_slip"),
    ("expected_sinkage", "mean_sinkage"),
    ("max_sinkage", "max_sinkage"),
    ("risk_factor", "risk_factor"),
    ("n_high_slip", "n_high"),
    ("samples", "n"),
)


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


class PredictionTables:
    """Statistics and prediction tables over a model's queues.

    Args:
        queues: the regular queues (read, never changed).
        hsd: the high-slip detector (its active terrains' HSD queues answer).
        rules: the risk rules.
    """

    def __init__(self, queues: QueueTensor, hsd: HighSlipDetector, rules: R.RiskRules):
        self.queues, self.hsd, self.rules = queues, hsd, rules
        self._stats: dict[str, np.ndarray] = {}
        self._dirty: set[int] = set()
        self._table: np.ndarray | None = None
        self._tables_t: tuple | None = None
        self.recompute(range(queues.n_terrains))

    def mark(self, terrains: Iterable[int]) -> None:
        """Mark ``terrains`` as changed. Their statistics are recomputed once,
        before the next read (prediction, thresholds, tables), however many
        samples came in between: a rover adding a sample per second and
        querying a risk map per image pays for one refresh per image."""
        self._dirty.update(int(t) for t in terrains)

    def ensure(self) -> np.ndarray:
        """The packed table ``[terrain, 48, 10]``, up to date."""
        if self._dirty:
            ts = sorted(self._dirty)
            self._dirty.clear()
            self.recompute(ts)
        return self._table

    def recompute(self, terrains: Iterable[int]) -> None:
        """Recompute the stored model of ``terrains`` and the prediction
        tables (extrapolation needs every terrain's stored model)."""
        ts = sorted(set(int(t) for t in terrains))
        n = self.queues.queue_size
        if ts:
            values, ages, count = self.queues.arrays(ts)
            st = R.queue_statistics(values, ages < count[..., None], self.rules.slip_threshold)
            st["slip0"] = R.intercept(values[:, :, 0], ages, st["n"], n)
            es, src, coef = R.stored_expected_slip(st, st["slip0"], n, self.rules)
            st.update(stored_es=es, stored_src=src, coef=coef)
            t_all = self.queues.n_terrains
            for key, val in st.items():
                tab = self._stats.get(key)
                if tab is None or tab.shape[0] != t_all:
                    old = tab
                    tab = np.zeros((t_all,) + val.shape[1:], dtype=val.dtype)
                    if old is not None:
                        tab[: old.shape[0]] = old
                    self._stats[key] = tab
                tab[ts] = val
        self._build()

    def _build(self) -> None:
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
        active = self.hsd.active()
        if active:
            values, ages, count = self.hsd.queues.arrays(active)
            h = R.queue_statistics(values, ages < count[..., None], self.rules.slip_threshold)
            has = h["n"] > 0
            for name, key in _HSD_STATS:
                cols[name][active] = np.where(has, h[key], cols[name][active])
            src = src.copy()
            src[active] = np.where(has, np.int8(R.DATA), src[active])
            hsd_flag[active] = has
        level = R.risk_levels(cols["expected_slip"], cols["risk_factor"], self.rules)
        table = np.full((es.shape[0], ROWS, _NF + 3), np.nan)
        for j, name in enumerate(FIELDS):
            table[:, :N_BINS, j] = cols[name]
        table[:, :N_BINS, _NF] = level
        table[:, :N_BINS, _NF + 1] = src
        table[:, :N_BINS, _NF + 2] = hsd_flag
        pen = table[:, PENALTY_ROW]
        pen[:, 0] = pen[:, 1] = 1.0  # expected and max slip: 100 % (thesis 4.4.1)
        pen[:, 5] = pen[:, 6] = 0.0
        pen[:, _NF], pen[:, _NF + 1], pen[:, _NF + 2] = 2, R.PENALTY, 0
        nod = table[:, NODATA_ROW]
        nod[:, 5] = nod[:, 6] = 0.0
        nod[:, _NF], nod[:, _NF + 1], nod[:, _NF + 2] = 2, R.NO_DATA, 0
        self._table = table
        self._tables_t = None  # torch copies for gather, built on demand

    def _torch_tables(self) -> tuple:
        table = self.ensure()
        if self._tables_t is None:
            flat = torch.from_numpy(table.reshape(-1, table.shape[-1]))
            self._tables_t = (
                [flat[:, j].to(torch.float32).contiguous() for j in range(_NF)],
                flat[:, _NF].to(torch.int8).contiguous(),
                flat[:, _NF + 1].to(torch.int8).contiguous(),
            )
        return self._tables_t

    # ------------------------------------------------------------ reads
    def prediction(self, t: int, terrain: str, slope: float, x: float) -> Prediction:
        """The :class:`Prediction` of terrain index ``t`` (named ``terrain``)
        at ``slope`` (``x`` its checked magnitude)."""
        row = PENALTY_ROW if x > MAX_SLOPE else int(math.floor(x))
        v = self.ensure()[t, row].tolist()
        return Prediction(
            terrain=terrain, slope=float(slope), expected_slip=v[0], max_slip=v[1], expected_sinkage=v[2],
            max_sinkage=v[3], risk_factor=v[4], n_high_slip=int(v[5]), risk_level=R.LEVELS[int(v[_NF])],
            samples=int(v[6]), source=R.SOURCES[int(v[_NF + 1])], hsd=bool(v[_NF + 2]),
        )

    def gather(self, t_idx: torch.Tensor, slopes: torch.Tensor, mapping: torch.Tensor | None,
               fields: Sequence[str] | None) -> RiskMapPrediction:
        """Batched lookup: ``t_idx`` long terrain indices (negative: unknown,
        "no data"; through ``mapping`` into the model's terrains when given),
        ``slopes`` float degrees of the same shape (NaN: "no data")."""
        allowed = set(FIELDS) | {"risk_level", "source"}
        wanted = set(fields) if fields is not None else allowed
        if not wanted <= allowed:
            raise ValueError(f"fields: unknown {sorted(wanted - allowed)}; allowed: {sorted(allowed)}")
        # Few full passes over the map: the row is built in float (floor,
        # then the penalty and no-data rows filled in place) and turned into
        # a flat index into the [terrain x 48] tables once.
        x = slopes.abs()
        row = x.floor()
        row.masked_fill_(x > MAX_SLOPE, float(PENALTY_ROW))
        nan = torch.isnan(x)
        if bool(nan.any()):
            row.masked_fill_(nan, float(NODATA_ROW))
        t_safe = t_idx
        if t_idx.numel() and int(t_idx.min()) < 0:
            row.masked_fill_(t_idx < 0, float(NODATA_ROW))
            t_safe = t_idx.clamp(min=0)
        if mapping is not None:
            t_safe = mapping[t_safe]
        flat = t_safe.mul(ROWS).add_(row.to(torch.long))
        cols, levels, sources = self._torch_tables()
        out = RiskMapPrediction()
        for j, name in enumerate(FIELDS):
            if name in wanted:
                setattr(out, name, torch.take(cols[j], flat))
        if "risk_level" in wanted:
            out.risk_level = torch.take(levels, flat)
        if "source" in wanted:
            out.source = torch.take(sources, flat)
        return out

    def thresholds(self, t: int) -> tuple[int | None, int | None]:
        """``(l2m, m2h)`` of terrain index ``t`` (see the model's method)."""
        level = self.ensure()[t, :N_BINS, _NF]
        med, high = np.flatnonzero(level >= 1), np.flatnonzero(level >= 2)
        return (int(med[0]) if med.size else None, int(high[0]) if high.size else None)

    def table(self, t: int) -> dict[str, list]:
        """The prediction table of terrain index ``t`` over bins 0..45."""
        tab = self.ensure()[t, :N_BINS]
        out = {name: tab[:, j].tolist() for j, name in enumerate(FIELDS)}
        out["risk_level"] = [R.LEVELS[int(v)] for v in tab[:, _NF]]
        out["source"] = [R.SOURCES[int(v)] for v in tab[:, _NF + 1]]
        return out

    def stored_table(self, t: int) -> dict[str, list]:
        """The stored model of terrain index ``t`` (see the model's method)."""
        self.ensure()
        s = self._stats
        return {
            "expected_slip": s["stored_es"][t].tolist(),
            "source": [R.SOURCES[int(v)] for v in s["stored_src"][t]],
            "samples": s["n"][t].tolist(),
            "slip0": float(s["slip0"][t]),
            "coef": s["coef"][t].tolist(),
        }
