"""Online learning while driving (thesis 1.1 figure 1-5 (b), chapter 5).

The rover classifies the terrain ahead (a :class:`~asas_torch.pipeline.step.
StepResult` per camera image); the places it saw are remembered in a
:class:`TerrainMemory`. When it later drives over a place, a drive-log row
(time, pitch, slip, sinkage, roughness and the cell or position driven over)
is joined to the terrain predicted for that place and trains the
trafficability model (:class:`DriveLearner`). :func:`replay_drive` runs a
whole recorded drive: frames and log rows interleaved in time.

The drive log (time, pitch, slip, sinkage, roughness and the place driven
over) has one schema, one error type and one set of row rules with the slip
logs of ``asas traffic``: :mod:`asas_torch.traffic.logs` (its names are
re-exported here). Rows that cannot be used at the join (a place never seen,
an unknown terrain there, a sample the model refuses) are warned about
naming the line and returned in ``unjoined`` with their reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from asas_torch.pipeline.risk import UNKNOWN
from asas_torch.pipeline.step import StepResult
from asas_torch.traffic.logs import (
    DriveLogError,
    DriveLogWarning,
    DriveRow,
    image_key,
    read_drive_log,
    sort_by_time,
    warn_row,
    write_drive_log,
)

__all__ = [
    "DriveLogError",
    "DriveLogWarning",
    "DriveRow",
    "read_drive_log",
    "write_drive_log",
    "image_key",
    "Place",
    "TerrainMemory",
    "DriveLearner",
    "Frame",
    "DriveResult",
    "replay_drive",
    "sort_by_time",
]

# --------------------------------------------------------------------------
# Places seen
# --------------------------------------------------------------------------


@dataclass
class Place:
    """The terrain predicted for a place when it was seen."""

    terrain: str
    confidence: float
    slope: float
    image: str
    row: int
    col: int
    step: int


class TerrainMemory:
    """Every place the rover has classified, by cell and by position.

    A place's terrain is its sub-cell's class; an "unknown" sub-cell takes
    its big cell's class if that is known (docs/pipeline.md).

    Args:
        tolerance: largest distance (metres) for a position join.
    """

    def __init__(self, tolerance: float = 0.5):
        self.tolerance = float(tolerance)
        self.cells: dict[tuple[str, int, int], Place] = {}
        self._pos: list[np.ndarray] = []
        self._pos_places: list[Place] = []
        self._pos_cache: np.ndarray | None = None

    def register(self, result: StepResult, step: int, positions=None) -> None:
        """Remember the places of one step.

        Args:
            result: the step's result.
            step: its index in the drive.
            positions: optional ``(n_rows, n_cols, 2)`` position (x, y) of each
                cell centre in metres (NaN: unknown).
        """
        risk = result.risk
        key = image_key(result.name) or f"step{step}"
        names = risk.terrain_names()
        big_names = risk.big_terrain_names()
        g = risk.big.size
        n_rows, n_cols = risk.grid_shape
        if positions is not None:
            positions = np.asarray(positions, dtype=np.float64)
            if positions.shape != (n_rows, n_cols, 2):
                raise ValueError(
                    f"positions of {key}: expected shape {(n_rows, n_cols, 2)} (one x, y per cell), "
                    f"got {positions.shape}"
                )
        for r in range(n_rows):
            for c in range(n_cols):
                terrain = names[r, c]
                if terrain == UNKNOWN:
                    b = int(risk.big.index[r, c])
                    terrain = big_names[b // g, b % g]
                place = Place(terrain, float(risk.confidences[r, c]), float(risk.slopes[r, c]), key, r, c, step)
                self.cells[(key, r, c)] = place
                if positions is not None and np.isfinite(positions[r, c]).all():
                    self._pos.append(positions[r, c])
                    self._pos_places.append(place)
        self._pos_cache = None

    def knows_image(self, name: str) -> bool:
        key = image_key(name)
        return any(k[0] == key for k in self.cells)

    def lookup(self, row: DriveRow) -> tuple[Place | None, str]:
        """The place a log row drove over, or None and why not."""
        if row.image is not None and row.row is not None and row.col is not None:
            place = self.cells.get((row.image, row.row, row.col))
            if place is not None:
                return place, ""
            if not self.knows_image(row.image):
                reason = f"image {row.image!r} was never seen"
            else:
                reason = f"cell (row {row.row}, col {row.col}) is outside image {row.image!r}'s grid"
            if row.x is None or row.y is None:
                return None, f"{row.place()} never seen: {reason}"
        if row.x is not None and row.y is not None:
            if not self._pos:
                return None, f"{row.place()} never seen: no positions were given with the frames"
            if self._pos_cache is None:
                self._pos_cache = np.stack(self._pos)
            d = np.hypot(self._pos_cache[:, 0] - row.x, self._pos_cache[:, 1] - row.y)
            # Nearest; among equally near, the latest seen (the last index).
            best = len(d) - 1 - int(np.argmin(d[::-1]))
            if d[best] <= self.tolerance:
                return self._pos_places[best], ""
            return None, (f"{row.place()} never seen: the nearest place seen is {d[best]:.2f} m away "
                          f"(tolerance {self.tolerance:g} m)")
        return None, f"{row.place()} never seen"


# --------------------------------------------------------------------------
# Learning
# --------------------------------------------------------------------------


class DriveLearner:
    """Joins drive-log rows to the terrain seen earlier and trains the model.

    Args:
        model: the trafficability model (``terrains``, ``add``, ``thresholds``); shared
            with the :class:`~asas_torch.pipeline.step.RoverStep` so that
            the next image's risk reflects what was learned.
        tolerance: position-join distance (metres).
        learn: False joins and records but does not train (the GUI's
            "training enabled" box unchecked).
        library: optional exteroceptive FIFO library (``add(cells, labels)``)
            for :meth:`approve`.

    Attributes:
        memory: the :class:`TerrainMemory`.
        joined: ``(row, place)`` of every row used for training.
        unjoined: dicts (the row plus ``reason``) of rows not used.
        history: one dict per trained row, after the update: ``time,
            terrain, pitch, slip, line``, that terrain's ``l2m`` / ``m2h``
            (None where none) and ``<name>_l2m`` / ``<name>_m2h`` for every
            terrain ("" where none), the columns of
            :func:`asas_torch.traffic.replay.replay`.
        issues: every warning message.
    """

    def __init__(self, model, tolerance: float = 0.5, learn: bool = True, library=None):
        self.model = model
        self.memory = TerrainMemory(tolerance)
        self.learn = learn
        self.library = library
        self.joined: list[tuple[DriveRow, Place]] = []
        self.unjoined: list[dict] = []
        self.history: list[dict] = []
        self.issues: list[str] = []
        self.approved = 0
        self.last_row: DriveRow | None = None
        self.last_terrain: str | None = None

    def observe(self, result: StepResult, step: int, positions=None) -> None:
        """Remember what one step classified."""
        self.memory.register(result, step, positions)

    def _reject(self, row: DriveRow, reason: str) -> None:
        self.unjoined.append({**row.as_dict(), "reason": reason})
        warn_row(self.issues, row.where, reason + "; row kept in the unjoined rows")

    def feed(self, rows: Sequence[DriveRow]) -> int:
        """Join and (if ``learn``) train on ``rows`` in the given order.

        Returns:
            the number of rows that trained the model.
        """
        used = 0
        known = self.model.terrains
        for row in rows:
            place, reason = self.memory.lookup(row)
            if place is None:
                self._reject(row, reason)
                continue
            if place.terrain == UNKNOWN:
                self._reject(row, f"{row.place()}: the terrain there was not classified (unknown)")
                continue
            if place.terrain not in known:
                self._reject(row, f"{row.place()}: terrain {place.terrain!r} is not in the trafficability model")
                continue
            self.last_row, self.last_terrain = row, place.terrain
            if self.learn:
                try:
                    self.model.add(place.terrain, row.pitch, row.slip, sinkage=row.sinkage, roughness=row.roughness)
                except ValueError as exc:
                    self._reject(row, f"the trafficability model refused the sample: {exc}")
                    continue
            self.joined.append((row, place))
            used += 1
            self.history.append(self._history_row(row, place.terrain))
        return used

    def _history_row(self, row: DriveRow, terrain: str) -> dict:
        # The same columns as asas_torch.traffic.replay.replay's history (so the
        # traffic plots read it), plus the row's line and its terrain's pair.
        rec = {"time": row.time, "terrain": terrain, "pitch": row.pitch, "slip": row.slip, "line": row.line}
        for name in self.model.terrains:
            l2m, m2h = self.model.thresholds(name)
            rec[f"{name}_l2m"] = "" if l2m is None else l2m
            rec[f"{name}_m2h"] = "" if m2h is None else m2h
            if name == terrain:
                rec["l2m"], rec["m2h"] = l2m, m2h
        return rec

    def approve(self, result: StepResult, rows: Sequence[int], cols: Sequence[int], labels=None) -> int:
        """Add cells whose class the user approved to the FIFO library.

        Args:
            result: the step whose cells are approved.
            rows, cols: grid positions of the approved cells.
            labels: class names per cell (the user's correction), or None
                to accept the predicted class.

        Returns:
            the number of cells added.
        """
        if self.library is None:
            raise ValueError("approve: no exteroceptive FIFO library was given to the DriveLearner")
        import torch

        rc = {(int(r), int(c)): i for i, (r, c) in enumerate(result.grid_rc)}
        risk = result.risk
        idx, names = [], []
        for k, (r, c) in enumerate(zip(rows, cols)):
            i = rc.get((int(r), int(c)))
            if i is None:
                raise ValueError(f"approve {result.name}: cell (row {r}, col {c}) is not in the grid {risk.grid_shape}")
            name = labels[k] if labels is not None and labels[k] else risk.name_of(int(risk.labels[r, c]))
            if name == UNKNOWN:
                raise ValueError(f"approve {result.name}: cell (row {r}, col {c}) is unknown; give its label")
            idx.append(i)
            names.append(name)
        if not idx:
            return 0
        cells = result.cells.cells[torch.as_tensor(idx)]
        self.library.add(cells, names)
        self.approved += len(idx)
        return len(idx)


# --------------------------------------------------------------------------
# Replay
# --------------------------------------------------------------------------


@dataclass
class Frame:
    """One camera frame of a drive: its name, image and slope source
    (``slope``, ``slope_map``, ``depth`` or ``height`` + ``gsd``), and
    optionally cell positions for position joins."""

    name: str
    image: np.ndarray
    slope_args: dict = field(default_factory=dict)
    positions: np.ndarray | None = None


@dataclass
class DriveResult:
    """What a replayed drive produced."""

    steps: list[StepResult]
    learner: DriveLearner
    issues: list[str]
    rejected: list[dict] = field(default_factory=list)

    @property
    def n_trained(self) -> int:
        return len(self.learner.joined)


def replay_drive(
    frames: Sequence[Frame],
    rows: Sequence[DriveRow],
    rover,
    learner: DriveLearner,
    on_step: Callable[[int, StepResult, DriveLearner], None] | None = None,
    approvals: dict[str, list[tuple[int, int, str | None]]] | None = None,
) -> DriveResult:
    """Run a recorded drive: frames in order, log rows in time order.

    After frame ``k`` is classified (with the model as learned so far), the
    log rows are fed in time order up to the first row that names a frame
    not yet seen (the rover cannot drive over a place before seeing it);
    rows naming no frame of the drive, or given by position, are fed at
    their turn. ``on_step(k, result, learner)`` is called after each frame's
    rows (the report renders the state then). The remaining rows are fed
    after the last frame.

    Args:
        frames: the drive's :class:`Frame` list, in capture order.
        rows: drive-log rows (already in time order).
        rover: a :class:`~asas_torch.pipeline.step.RoverStep` sharing
            ``learner.model``.
        learner: the :class:`DriveLearner`.
        approvals: per frame name, ``(row, col, label or None)`` cells to add
            to the FIFO library after that frame.

    Returns:
        :class:`DriveResult`.
    """
    frame_index = {image_key(f.name): k for k, f in enumerate(frames)}
    if len(frame_index) != len(frames):
        raise ValueError("replay: two frames have the same name; names must be unique (they key the log)")
    for name in sorted(set(approvals or {}) - set(frame_index)):
        warn_row(learner.issues, f"approvals for {name}", "no frame of the drive has this name; not added")
    steps: list[StepResult] = []
    pos = 0
    rows = list(rows)
    for k, frame in enumerate(frames):
        result = rover(frame.image, name=image_key(frame.name), **frame.slope_args)
        learner.observe(result, k, frame.positions)
        steps.append(result)
        if approvals and image_key(frame.name) in approvals:
            cells = approvals[image_key(frame.name)]
            try:
                learner.approve(result, [c[0] for c in cells], [c[1] for c in cells], [c[2] for c in cells])
            except ValueError as exc:  # a bad approval must not stop the drive
                warn_row(learner.issues, f"approvals for {frame.name}", f"{exc}; these cells were not added")
        end = pos
        while end < len(rows):
            needed = frame_index.get(rows[end].image) if rows[end].image is not None else None
            if needed is not None and needed > k:
                break
            end += 1
        learner.feed(rows[pos:end])
        pos = end
        if on_step is not None:
            on_step(k, result, learner)
    if pos < len(rows):
        learner.feed(rows[pos:])
    return DriveResult(steps=steps, learner=learner, issues=learner.issues)
