"""One rover step (SPEC.md section 3): camera image + slope -> classified
cells -> big grid -> per-cell and per-big-cell risk -> :class:`RiskMap`.

The classification stage takes any :class:`~asas_torch.pipeline.adapters.CellClassifier`
(:mod:`.adapters`); the risk stage (:mod:`.risk`) asks the trafficability
model once, through ``predict_many``, for every sub-cell and big cell
together.

Example:
    >>> import numpy as np, torch
    >>> from asas_torch.config import Config
    >>> from asas_torch.pipeline.adapters import FunctionClassifier
    >>> def by_brightness(cells, intensities):  # bright = bedrock, else sand
    ...     labels = (intensities > 0.5).long()
    ...     return labels, torch.ones(len(labels))
    >>> clf = FunctionClassifier(by_brightness, classes=["sand", "bedrock"])
    >>> rover = RoverStep(clf, model, Config())  # doctest: +SKIP
    >>> result = rover(image, slope=12.0)  # doctest: +SKIP
    >>> result.risk.big_risk_level  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from asas_torch.config import Config
from asas_torch.pipeline.adapters import as_classifier
from asas_torch.pipeline.risk import RiskMap, _np, compose_risk_map
from asas_torch.pipeline.slope import resolve_cell_slopes

__all__ = ["StepResult", "run_step", "RoverStep"]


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
    with_proba = callable(getattr(clf, "classify_with_proba", None))  # optional part of the CellClassifier protocol
    proba = None
    if len(origins):
        intensities = batch.mean(dim=(1, 2, 3))
        if with_proba:
            labels, conf, proba = clf.classify_with_proba(batch, intensities)
            proba = _np(proba).astype(np.float64)
        else:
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
    prob_grid = None
    if proba is not None:
        # Grid positions without a cell are unknown: uniform over the classes.
        prob_grid = np.full((n_rows, n_cols, len(clf.classes)), 1.0 / len(clf.classes))
        prob_grid[rc[:, 0], rc[:, 1]] = proba
    risk = compose_risk_map(lab_grid, conf_grid, slope_grid, clf.classes, model, pc, origin_grid, s, name,
                            probabilities=prob_grid)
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
