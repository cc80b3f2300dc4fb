"""One rover step (SPEC.md section 3): camera image + slope -> classified
cells -> big grid -> per-cell and per-big-cell risk -> :class:`RiskMap`.

The classification stage takes any :class:`CellClassifier`: an object with
``classes`` and ``classify(cells, intensities) -> (labels, confidences)``.
A plain function is wrapped by :class:`FunctionClassifier`; a
``TerrainLibrary`` (asas_torch.classify) by :func:`as_classifier`. The risk
stage asks the trafficability model once, through ``predict_many``, for every
sub-cell and big cell together.

Example:
    >>> import numpy as np, torch
    >>> from asas_torch.config import Config
    >>> def by_brightness(cells, intensities):  # bright = bedrock, else sand
    ...     labels = (intensities > 0.5).long()
    ...     return labels, torch.ones(len(labels))
    >>> clf = FunctionClassifier(by_brightness, classes=["sand", "bedrock"])
    >>> rover = RoverStep(clf, model, Config())  # doctest: +SKIP
    >>> result = rover(image, slope=12.0)  # doctest: +SKIP
    >>> result.risk.big_risk_level  # doctest: +SKIP
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from asas_torch.config import Config, PipelineConfig
from asas_torch.pipeline.grid import BigGrid, big_grid, reduce_big
from asas_torch.pipeline.slope import resolve_cell_slopes

__all__ = [
    "RISK_LEVELS",
    "NO_DATA",
    "UNKNOWN",
    "CellClassifier",
    "FunctionClassifier",
    "LibraryClassifier",
    "as_classifier",
    "predict_risk",
    "RiskMap",
    "compose_risk_map",
    "StepResult",
    "run_step",
    "RoverStep",
]

#: Risk levels in increasing order; "no data" where no prediction is possible
#: (unknown terrain, a terrain the model does not know, no slope).
RISK_LEVELS = ("low", "medium", "high")
NO_DATA = "no data"
#: Name shown for label -1.
UNKNOWN = "unknown"


# --------------------------------------------------------------------------
# Classification stage
# --------------------------------------------------------------------------


@runtime_checkable
class CellClassifier(Protocol):
    """What the pipeline needs from a terrain classifier.

    ``classify(cells (B,1,h,w) float32, intensities (B,) float32)`` returns
    ``labels (B,)`` int64 indices into ``classes`` (-1 allowed for
    "unknown") and ``confidences (B,)`` in [0, 1].
    """

    classes: Sequence[str]

    def classify(self, cells: torch.Tensor, intensities: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


class FunctionClassifier:
    """A :class:`CellClassifier` made of a function and its class names.

    Args:
        fn: ``fn(cells, intensities) -> (labels, confidences)``.
        classes: class names, index order of the labels.
        reference_mean: intensity mean the cells are normalised to (the
            library's), or None to leave images unnormalised.
    """

    def __init__(self, fn: Callable, classes: Sequence[str], reference_mean: float | None = None):
        self.fn = fn
        self.classes = list(classes)
        self.reference_mean = reference_mean

    def classify(self, cells, intensities):
        return self.fn(cells, intensities)


class LibraryClassifier:
    """A :class:`CellClassifier` over a ``TerrainLibrary``: the library's own
    descriptor, then its ``TerrainClassifier`` (k-NN or SVM + intensity
    thresholding). ``add(cells, labels)`` puts approved cells into the
    (FIFO) library; the next classification re-learns from it.

    Args:
        library: an :class:`asas_torch.classify.library.TerrainLibrary`, or
            a ``TerrainClassifier`` already bound to one.
        config: :class:`~asas_torch.config.Config` (classifier section,
            descriptor chunk size).
        method: "knn" or "svm" (ignored when a classifier is given).
    """

    def __init__(self, library, config: Config | None = None, method: str = "knn", descriptor=None):
        from asas_torch.classify.classifier import TerrainClassifier, descriptor_for

        cfg = config or Config()
        if hasattr(library, "predict") and hasattr(library, "library"):
            self.classifier, library = library, library.library
        else:
            self.classifier = TerrainClassifier.from_config(library, cfg.classifier, method)
        self.library = library
        self.classes = list(library.classes)
        self.reference_mean = library.reference_mean
        self.descriptor = descriptor if descriptor is not None else descriptor_for(library)
        self.chunk_size = int(cfg.descriptor.chunk_size)

    def describe(self, cells: torch.Tensor) -> torch.Tensor:
        """``(B, D)`` descriptors of ``(B, 1, h, w)`` cells, in chunks."""
        from asas_torch.descriptors.registry import describe

        with torch.no_grad():
            return describe(self.descriptor, cells, chunk_size=self.chunk_size)

    def classify(self, cells, intensities):
        return self.classifier.predict(self.describe(cells), intensities)

    def add(self, cells: torch.Tensor, labels) -> None:
        """Add approved cells (names or indices) to the library."""
        self.classifier.add_cells(cells, list(labels), descriptor=self.descriptor)


def as_classifier(obj, classes: Sequence[str] | None = None, config: Config | None = None) -> CellClassifier:
    """Turn ``obj`` into a :class:`CellClassifier`.

    Accepts a :class:`CellClassifier`, a ``TerrainLibrary`` or a
    ``TerrainClassifier`` (wrapped in :class:`LibraryClassifier`), or a
    function (then ``classes`` is required).
    """
    if callable(getattr(obj, "classify", None)) and hasattr(obj, "classes"):
        return obj
    if hasattr(obj, "classes") and hasattr(obj, "descriptors") and hasattr(obj, "reference_mean"):
        return LibraryClassifier(obj, config)
    if hasattr(obj, "library") and hasattr(obj, "predict") and hasattr(obj, "add_cells"):
        return LibraryClassifier(obj, config)
    if callable(obj):
        if classes is None:
            raise ValueError("classifier: a plain function needs its class names (classes=[...])")
        return FunctionClassifier(obj, classes)
    raise TypeError(
        f"classifier: {type(obj).__name__} is neither a CellClassifier, a function nor a terrain library"
    )


# --------------------------------------------------------------------------
# Risk stage
# --------------------------------------------------------------------------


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
) -> RiskMap:
    """Big grid and risk from a classified cell grid (no image needed).

    Args:
        labels: ``(n_rows, n_cols)`` class indices (-1 unknown).
        confidences: ``(n_rows, n_cols)`` in [0, 1].
        slopes: ``(n_rows, n_cols)`` degrees (NaN: unknown slope).
        classes: class names of the label indices.
        model: trafficability model (``predict_many``).
        config: :class:`PipelineConfig` (big grid size, thresholds, slope
            reduction of sub-cells into big cells).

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
        big_risk_level=cut("risk_level", g, True),
        risk_source=cut("source", labels.shape, False),
        big_risk_source=cut("source", g, True),
        big_risk_share=share,
        big_worst_risk=worst,
        origins=origins,
        cell_size=cell_size,
        name=name,
    )


# --------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------


@dataclass
class StepResult:
    """What one rover step produced.

    Attributes:
        image: ``(H, W)`` float32 camera image.
        cells: the ``Cells`` of the image (for the exteroceptive library).
        grid_rc: ``(B, 2)`` grid (row, col) of every cell in ``cells``.
        risk: the :class:`RiskMap`.
        slope_source: "slope", "slope_map", "depth" or "height".
    """

    image: np.ndarray
    cells: Any
    grid_rc: np.ndarray
    risk: RiskMap
    slope_source: str
    extra: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.risk.name


def _grid_positions(origins: np.ndarray, cell_size: int, grid_shape) -> np.ndarray:
    rc = (origins - origins.min(axis=0, keepdims=True)) // cell_size
    n_rows, n_cols = (int(v) for v in grid_shape)
    if len(rc) and (rc[:, 0].max() >= n_rows or rc[:, 1].max() >= n_cols):
        raise ValueError(f"cells: origins do not lie on a {n_rows}x{n_cols} grid of {cell_size}-pixel cells")
    return rc


def run_step(
    image,
    classifier,
    model,
    *,
    slope: float | None = None,
    slope_map=None,
    depth=None,
    height=None,
    gsd: float | None = None,
    config: Config | None = None,
    reference_mean: float | None = None,
    name: str = "",
) -> StepResult:
    """Classify ``image`` and predict the risk of every cell and big cell.

    Give exactly one slope source: ``slope`` (one value for all cells),
    ``slope_map`` (``(H, W)`` degrees), ``depth`` (``(H, W)`` z-depth, pinhole
    camera from ``config.pipeline``) or ``height`` + ``gsd``. Maps must have
    the image's size.

    Args:
        image: ``(H, W)`` float32 in [0, 1].
        classifier: a :class:`CellClassifier`, a terrain library, or a
            function (see :func:`as_classifier`).
        model: trafficability model with ``predict_many``.
        config: full :class:`~asas_torch.config.Config` (preprocess and
            pipeline sections are used).
        reference_mean: intensity normalisation target; default the
            classifier's ``reference_mean``.
        name: image name carried into the records.

    Returns:
        :class:`StepResult`.
    """
    from asas_torch.data.preprocess import preprocess_image

    cfg = config or Config()
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 2:
        raise ValueError(f"image{' ' + name if name else ''}: expected a 2-D (H, W) grayscale array, got shape {image.shape}")
    clf = as_classifier(classifier, config=cfg)
    if reference_mean is None:
        reference_mean = getattr(clf, "reference_mean", None)
    pc = cfg.pipeline
    # Check slope inputs against the image before spending time on cells.
    for label, arr in (("slope map", slope_map), ("depth map", depth), ("height map", height)):
        if arr is not None and tuple(np.shape(arr)) != image.shape:
            from asas_torch.pipeline.slope import SlopeInputError

            raise SlopeInputError(
                f"{label}{' of ' + name if name else ''}: shape {tuple(np.shape(arr))} does not match "
                f"the image's {image.shape}; the map must be registered pixel for pixel with the image"
            )
    cells = preprocess_image(image, cfg.preprocess, reference_mean, name=name or None)
    s = int(cfg.preprocess.cell_size)
    origins = _np(cells.origins).astype(np.int64).reshape(-1, 2)
    cell_slope = resolve_cell_slopes(
        image.shape, origins, s, slope=slope, slope_map=slope_map, depth=depth, height=height, gsd=gsd,
        reduce=pc.slope_reduce, focal_px=pc.camera_focal_px, tilt_deg=pc.camera_tilt_deg,
    )
    source = next(k for k, v in (("slope", slope), ("slope_map", slope_map), ("depth", depth), ("height", height))
                  if v is not None)
    grid = cells.grid_shape
    # Cells.grid_shape is one (n_rows, n_cols) per image; this is one image.
    grid = grid[0] if len(grid) and not isinstance(grid[0], (int, np.integer)) else grid
    n_rows, n_cols = (int(v) for v in grid)
    rc = _grid_positions(origins, s, (n_rows, n_cols))
    batch = cells.cells
    if len(origins):
        intensities = batch.mean(dim=(1, 2, 3))
        labels, conf = clf.classify(batch, intensities)
        labels, conf = _np(labels).astype(np.int64).ravel(), _np(conf).astype(np.float64).ravel()
    else:
        labels, conf = np.zeros(0, np.int64), np.zeros(0)
    lab_grid = np.full((n_rows, n_cols), -1, dtype=np.int64)
    conf_grid = np.zeros((n_rows, n_cols))
    slope_grid = np.full((n_rows, n_cols), np.nan)
    origin_grid = np.zeros((n_rows, n_cols, 2), dtype=np.int64)
    lab_grid[rc[:, 0], rc[:, 1]] = labels
    conf_grid[rc[:, 0], rc[:, 1]] = conf
    slope_grid[rc[:, 0], rc[:, 1]] = cell_slope
    origin_grid[rc[:, 0], rc[:, 1]] = origins
    risk = compose_risk_map(lab_grid, conf_grid, slope_grid, clf.classes, model, pc, origin_grid, s, name)
    return StepResult(image=image, cells=cells, grid_rc=rc, risk=risk, slope_source=source)


class RoverStep:
    """The rover step as an object holding its classifier, model and config.

    Args:
        classifier: see :func:`as_classifier`.
        model: trafficability model (shared with the drive learner, so what
            it learns shows in the next step's risk).
        config: :class:`~asas_torch.config.Config`.
        reference_mean: intensity normalisation target (default: the
            classifier's).

    Example:
        >>> rover = RoverStep(library, model, Config())  # doctest: +SKIP
        >>> rover(image, slope_map=slopes, name="frame_0001").risk.big_risk_level  # doctest: +SKIP
    """

    def __init__(self, classifier, model, config: Config | None = None, reference_mean: float | None = None):
        self.config = config or Config()
        self.classifier = as_classifier(classifier, config=self.config)
        self.model = model
        self.reference_mean = reference_mean

    def __call__(
        self,
        image,
        *,
        slope: float | None = None,
        slope_map=None,
        depth=None,
        height=None,
        gsd: float | None = None,
        name: str = "",
    ) -> StepResult:
        """One step on ``image`` with one slope source (see :func:`run_step`)."""
        return run_step(
            image, self.classifier, self.model, slope=slope, slope_map=slope_map, depth=depth, height=height,
            gsd=gsd, config=self.config, reference_mean=self.reference_mean, name=name,
        )
