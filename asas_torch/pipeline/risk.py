"""The risk stage of the rover step: the trafficability model asked once for
every sub-cell and big cell (:func:`predict_risk`), the :class:`RiskMap` of
an image (:func:`compose_risk_map`), and risk under classification
uncertainty (:func:`uncertain_risk`).

Risk levels and sources are the traffic module's (:data:`asas_torch.traffic.LEVELS`,
:data:`asas_torch.traffic.SOURCES`); "no data" is its last source.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from asas_torch.config import PipelineConfig
from asas_torch.pipeline.grid import BigGrid, big_grid, reduce_big
from asas_torch.traffic.risk import LEVELS, SOURCES

__all__ = ["RISK_LEVELS", "NO_DATA", "UNKNOWN", "predict_risk", "RiskMap", "compose_risk_map", "uncertain_risk"]

#: Risk levels in increasing order (the traffic module's); "no data" where no
#: prediction is possible (unknown terrain, a terrain the model does not
#: know, no slope).
RISK_LEVELS = tuple(LEVELS)
NO_DATA = SOURCES[-1]
#: Name shown for label -1.
UNKNOWN = "unknown"


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _field(result, name: str):
    if isinstance(result, dict):
        return result.get(name)
    return getattr(result, name, None)


def _risk_names(levels) -> np.ndarray:
    levels = _np(levels)
    if levels.dtype.kind in "iu":
        names = np.array(RISK_LEVELS + (NO_DATA,), dtype=object)
        return names[np.clip(levels.astype(np.int64), 0, len(names) - 1)]
    return levels.astype(object)


_FLOAT_FIELDS = ("expected_slip", "max_slip", "expected_sinkage", "risk_factor", "samples")


def _source_names(source, names) -> np.ndarray:
    source = _np(source)
    if source.dtype.kind in "iu":
        names = np.array(list(names or ("data", "interpolated", "extrapolated", "penalty", NO_DATA)), dtype=object)
        return names[np.clip(source.astype(np.int64), 0, len(names) - 1)]
    return source.astype(object)


def predict_risk(model, terrains: Sequence[str | None], slopes) -> dict[str, np.ndarray]:
    """Risk of each (terrain, slope) with ONE ``model.predict_many`` call.

    Entries with no terrain (``None`` / "unknown"), a terrain the model does
    not know, or a non-finite slope are not asked and get ``"no data"``.

    Args:
        model: a trafficability model with ``predict_many(terrains, slopes)``
            (and ``terrains``, the names it knows).
        terrains: ``N`` names (or None).
        slopes: ``(N,)`` degrees.

    Returns:
        dict of ``(N,)`` arrays: ``expected_slip``, ``max_slip``,
        ``expected_sinkage``, ``risk_factor``, ``samples`` (float, NaN where
        not asked), ``risk_level`` (object array of "low" / "medium" /
        "high" / "no data") and ``source`` (the model's "data",
        "interpolated", "extrapolated", "penalty", "no data"; "no data" where
        not asked). A model's own "no data" answer (no terrain has data) keeps
        the model's level (high, SPEC.md section 2).
    """
    slopes = np.asarray(slopes, dtype=np.float64).ravel()
    n = len(slopes)
    if len(terrains) != n:
        raise ValueError(f"risk: {len(terrains)} terrains for {n} slopes")
    known = getattr(model, "terrains", None)
    known = set(known) if known is not None else None
    ask = np.array(
        [t is not None and t != UNKNOWN and (known is None or t in known) and math.isfinite(s)
         for t, s in zip(terrains, slopes)],
        dtype=bool,
    )
    out = {k: np.full(n, np.nan) for k in _FLOAT_FIELDS}
    out["risk_level"] = np.full(n, NO_DATA, dtype=object)
    out["source"] = np.full(n, NO_DATA, dtype=object)
    if ask.any():
        idx = np.flatnonzero(ask)
        result = model.predict_many([terrains[i] for i in idx], torch.as_tensor(slopes[idx]))
        for key in _FLOAT_FIELDS:
            value = _field(result, key)
            if value is not None:
                out[key][idx] = _np(value).astype(np.float64).ravel()
        out["risk_level"][idx] = _risk_names(_field(result, "risk_level")).ravel()
        source = _field(result, "source")
        if source is not None:
            out["source"][idx] = _source_names(source, getattr(result, "SOURCES", None)).ravel()
        else:
            out["source"][idx] = "data"
    return out


@dataclass
class RiskMap:
    """Classified terrain and risk of one image, per sub-cell and big cell.

    Sub-cell arrays are ``(n_rows, n_cols)``; big-cell arrays ``(G, G)``.
    Label ``-1`` is "unknown"; risk levels are strings ("low", "medium",
    "high", "no data").
    """

    classes: list[str]
    labels: np.ndarray
    confidences: np.ndarray
    slopes: np.ndarray
    expected_slip: np.ndarray
    max_slip: np.ndarray
    risk_factor: np.ndarray
    risk_level: np.ndarray
    big: BigGrid
    big_slopes: np.ndarray
    big_expected_slip: np.ndarray
    big_risk_factor: np.ndarray
    big_risk_level: np.ndarray
    #: Where each prediction came from (see :func:`predict_risk`).
    risk_source: np.ndarray | None = None
    big_risk_source: np.ndarray | None = None
    #: ``(G, G, 4)`` share of each big cell's sub-cells at "low", "medium",
    #: "high", "no data" (the spread behind the big cell's one level), and
    #: ``(G, G)`` the worst sub-cell level ("no data" only if all are).
    big_risk_share: np.ndarray | None = None
    big_worst_risk: np.ndarray | None = None
    #: ``(n_rows, n_cols, 2)`` top-left pixel (row, col) of each sub-cell,
    #: and their side in pixels (for drawing); None when not from an image.
    origins: np.ndarray | None = None
    cell_size: int | None = None
    name: str = ""
    #: Risk under uncertainty (only with class probabilities): ``(n_rows,
    #: n_cols)`` / ``(G, G)`` expected risk factor over the terrains a cell
    #: may be, the probability that its risk is high, and whether that
    #: probability, not the most likely terrain, made it "high".
    p_high: np.ndarray | None = None
    expected_risk_factor: np.ndarray | None = None
    big_p_high: np.ndarray | None = None
    big_expected_risk_factor: np.ndarray | None = None
    big_high_by_uncertainty: np.ndarray | None = None

    @property
    def grid_shape(self) -> tuple[int, int]:
        return tuple(self.labels.shape)

    def name_of(self, label: int) -> str:
        return UNKNOWN if label < 0 else self.classes[label]

    def terrain_names(self) -> np.ndarray:
        """``(n_rows, n_cols)`` object array of sub-cell class names."""
        return np.array([[self.name_of(v) for v in row] for row in self.labels], dtype=object)

    def big_terrain_names(self) -> np.ndarray:
        return np.array([[self.name_of(v) for v in row] for row in self.big.labels], dtype=object)

    def records(self) -> list[dict[str, Any]]:
        """One dict per sub-cell (CSV / JSON rows)."""
        rows = []
        n_rows, n_cols = self.grid_shape
        for r in range(n_rows):
            for c in range(n_cols):
                b = int(self.big.index[r, c])
                rec = {
                    "image": self.name,
                    "row": r,
                    "col": c,
                    "terrain": self.name_of(int(self.labels[r, c])),
                    "confidence": float(self.confidences[r, c]),
                    "slope": float(self.slopes[r, c]),
                    "expected_slip": float(self.expected_slip[r, c]),
                    "risk_factor": float(self.risk_factor[r, c]),
                    "risk_level": str(self.risk_level[r, c]),
                    "risk_source": str(self.risk_source[r, c]) if self.risk_source is not None else "",
                    "p_high": float(self.p_high[r, c]) if self.p_high is not None else float("nan"),
                    "big_row": b // self.big.size,
                    "big_col": b % self.big.size,
                }
                if self.origins is not None:
                    rec["origin_row"], rec["origin_col"] = (int(v) for v in self.origins[r, c])
                rows.append(rec)
        return rows

    def big_records(self) -> list[dict[str, Any]]:
        """One dict per big cell."""
        g = self.big.size
        return [
            {
                "image": self.name,
                "big_row": i,
                "big_col": j,
                "terrain": self.name_of(int(self.big.labels[i, j])),
                "majority": self.name_of(int(self.big.majority[i, j])),
                "confidence": float(self.big.confidence[i, j]),
                "sub_cells": int(self.big.n_sub[i, j]),
                "slope": float(self.big_slopes[i, j]),
                "expected_slip": float(self.big_expected_slip[i, j]),
                "risk_level": str(self.big_risk_level[i, j]),
                "worst_sub_cell_risk": str(self.big_worst_risk[i, j]) if self.big_worst_risk is not None else "",
                "p_high": float(self.big_p_high[i, j]) if self.big_p_high is not None else float("nan"),
                "high_by_uncertainty": bool(self.big_high_by_uncertainty[i, j])
                if self.big_high_by_uncertainty is not None else False,
            }
            for i in range(g)
            for j in range(g)
        ]


_SPREAD_LEVELS = RISK_LEVELS + (NO_DATA,)


def _risk_spread(levels: np.ndarray, index: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Share of each big cell's sub-cells per level, and the worst level."""
    code = {name: i for i, name in enumerate(_SPREAD_LEVELS)}
    codes = np.array([code.get(str(v), 3) for v in levels.ravel()], dtype=np.int64)
    counts = np.zeros((size * size, len(_SPREAD_LEVELS)))
    np.add.at(counts, (np.asarray(index).ravel(), codes), 1.0)
    total = counts.sum(axis=1, keepdims=True)
    share = np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)
    known = counts[:, :3] > 0
    worst_code = np.where(known.any(axis=1), 2 - np.argmax(known[:, ::-1], axis=1), 3)
    worst = np.array(_SPREAD_LEVELS, dtype=object)[worst_code]
    return share.reshape(size, size, -1), worst.reshape(size, size)


def uncertain_risk(model, probabilities, classes: Sequence[str], slopes) -> dict[str, np.ndarray]:
    """Risk over the terrains a cell may be, with ONE model call.

    For every cell and every class ``c`` the model is asked the risk of
    ``(c, slope)``; then, with ``p_c`` the cell's class probabilities,

    - ``expected_risk_factor = sum_c p_c RF_c``;
    - ``p_high = sum_c p_c [level_c is high]``.

    A class the model cannot answer for (a terrain it does not know, or its
    own "no data") counts as risk factor 1 and high: not knowing is the
    worst case for a rover (the same rule the model applies to a terrain
    with no data, SPEC.md section 2). Cells with a non-finite slope get NaN.

    Args:
        model: trafficability model (``predict_many``).
        probabilities: ``(N, C)``, rows summing to 1 (class order ``classes``).
        classes: ``C`` class names.
        slopes: ``(N,)`` degrees.

    Returns:
        dict of ``(N,)`` float arrays ``expected_risk_factor`` and ``p_high``.

    Example:
        A cell 70 % sand at a slope where sand is high (RF 0.8) and gravel
        low (RF 0.0): expected RF 0.56, P(high) 0.7.
    """
    p = np.asarray(probabilities, dtype=np.float64)
    slopes = np.asarray(slopes, dtype=np.float64).ravel()
    n, c = p.shape if p.ndim == 2 else (0, 0)
    if p.ndim != 2 or n != len(slopes) or c != len(classes):
        raise ValueError(f"risk: probabilities {p.shape} for {len(slopes)} slopes and {len(classes)} classes; "
                         f"expected ({len(slopes)}, {len(classes)})")
    terr = [name for _ in range(n) for name in classes]
    rep = np.repeat(slopes, c)
    risk = predict_risk(model, terr, rep)
    rf = risk["risk_factor"].reshape(n, c)
    level = risk["risk_level"].reshape(n, c)
    unanswered = (level == NO_DATA) | ~np.isfinite(rf)
    rf = np.where(unanswered, 1.0, rf)
    high = (level == "high") | unanswered
    finite = np.isfinite(slopes)
    out = {
        "expected_risk_factor": np.where(finite, (p * rf).sum(axis=1), np.nan),
        "p_high": np.where(finite, (p * high).sum(axis=1), np.nan),
    }
    return out


def compose_risk_map(
    labels,
    confidences,
    slopes,
    classes: Sequence[str],
    model,
    config: PipelineConfig | None = None,
    origins: np.ndarray | None = None,
    cell_size: int | None = None,
    name: str = "",
    probabilities: np.ndarray | None = None,
) -> RiskMap:
    """Big grid and risk from a classified cell grid (no image needed).

    Args:
        labels: ``(n_rows, n_cols)`` class indices (-1 unknown).
        confidences: ``(n_rows, n_cols)`` in [0, 1].
        slopes: ``(n_rows, n_cols)`` degrees (NaN: unknown slope).
        classes: class names of the label indices.
        model: trafficability model (``predict_many``).
        config: :class:`PipelineConfig` (big grid size, thresholds, slope
            reduction of sub-cells into big cells, ``high_risk_probability``).
        probabilities: ``(n_rows, n_cols, C)`` class probabilities, or None.
            With them the map carries risk under uncertainty
            (:func:`uncertain_risk`): a big cell's probabilities are the mean
            of its sub-cells', and a big cell whose probability of high risk
            exceeds ``config.high_risk_probability`` is "high" even where its
            most likely terrain is not (``big_high_by_uncertainty``).

    Returns:
        :class:`RiskMap`.
    """
    cfg = config or PipelineConfig()
    labels = np.asarray(labels, dtype=np.int64).copy()
    confidences = np.asarray(confidences, dtype=np.float64)
    slopes = np.asarray(slopes, dtype=np.float64)
    if not (labels.shape == confidences.shape == slopes.shape) or labels.ndim != 2:
        raise ValueError(
            f"risk map: labels {labels.shape}, confidences {confidences.shape} and slopes {slopes.shape} "
            "must be the same 2-D grid"
        )
    classes = list(classes)
    labels[confidences < cfg.cell_unknown_threshold] = -1
    big = big_grid(labels, confidences, len(classes), cfg.big_grid, cfg.unknown_threshold)
    big_slopes = reduce_big(slopes, big.index, cfg.big_grid, cfg.slope_reduce)

    def names(lab):
        return [None if v < 0 else classes[v] for v in lab.ravel()]

    terr = names(labels) + names(big.labels)
    all_slopes = np.concatenate([slopes.ravel(), big_slopes.ravel()])
    risk = predict_risk(model, terr, all_slopes)
    n = labels.size

    def cut(key, shape, big_part):
        arr = risk[key][n:] if big_part else risk[key][:n]
        return arr.reshape(shape)

    g = (cfg.big_grid, cfg.big_grid)
    share, worst = _risk_spread(cut("risk_level", labels.shape, False), big.index, cfg.big_grid)
    extra: dict[str, np.ndarray] = {}
    big_level = cut("risk_level", g, True)
    if probabilities is not None:
        prob = np.asarray(probabilities, dtype=np.float64)
        if prob.shape != labels.shape + (len(classes),):
            raise ValueError(f"risk map: probabilities {prob.shape}; expected {labels.shape + (len(classes),)}")
        k = cfg.big_grid * cfg.big_grid
        flat = prob.reshape(-1, len(classes))
        sums = np.zeros((k, len(classes)))
        np.add.at(sums, big.index.ravel(), flat)
        members = np.bincount(big.index.ravel(), minlength=k)[:, None]
        big_prob = np.where(members > 0, sums / np.maximum(members, 1), 0.0)
        both = uncertain_risk(model, np.concatenate([flat, big_prob]), classes,
                              np.concatenate([slopes.ravel(), big_slopes.ravel()]))
        p_high, erf = both["p_high"], both["expected_risk_factor"]
        big_p = p_high[n:].reshape(g)
        by_uncertainty = (big_p > cfg.high_risk_probability) & (big_level != "high") & (members.reshape(g) > 0)
        big_level = np.where(by_uncertainty, "high", big_level).astype(object)
        extra = dict(p_high=p_high[:n].reshape(labels.shape), expected_risk_factor=erf[:n].reshape(labels.shape),
                     big_p_high=big_p, big_expected_risk_factor=erf[n:].reshape(g),
                     big_high_by_uncertainty=by_uncertainty)
    return RiskMap(
        classes=classes,
        labels=labels,
        confidences=confidences,
        slopes=slopes,
        expected_slip=cut("expected_slip", labels.shape, False),
        max_slip=cut("max_slip", labels.shape, False),
        risk_factor=cut("risk_factor", labels.shape, False),
        risk_level=cut("risk_level", labels.shape, False),
        big=big,
        big_slopes=big_slopes,
        big_expected_slip=cut("expected_slip", g, True),
        big_risk_factor=cut("risk_factor", g, True),
        big_risk_level=big_level,
        risk_source=cut("source", labels.shape, False),
        big_risk_source=cut("source", g, True),
        big_risk_share=share,
        big_worst_risk=worst,
        origins=origins,
        cell_size=cell_size,
        name=name,
        **extra,
    )


# --------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------
