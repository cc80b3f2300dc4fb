"""The whole rover step (SPEC.md section 3, docs/pipeline.md).

- :mod:`~asas_torch.pipeline.slope`: slope per cell from a slope map, one
  slope, a height map or a stereo depth map (pinhole camera).
- :mod:`~asas_torch.pipeline.grid`: the GUI's 3x3 big grid (majority vote).
- :mod:`~asas_torch.pipeline.adapters`: the classifier the step needs
  (:class:`CellClassifier`) and adapters of functions and libraries.
- :mod:`~asas_torch.pipeline.risk`: risk of cells and big cells, the
  :class:`RiskMap`, risk under classification uncertainty.
- :mod:`~asas_torch.pipeline.step`: image + slope -> :class:`RiskMap`
  (:func:`run_step`, :class:`RoverStep`).
- :mod:`~asas_torch.pipeline.drive`: drive logs, the join to the terrain
  seen earlier, online learning, :func:`replay_drive`.
- :mod:`~asas_torch.pipeline.replay`: a drive from files (``asas drive``).
- :mod:`~asas_torch.pipeline.report`: the self-contained HTML report.
"""

from asas_torch.pipeline.drive import (
    DriveLearner,
    DriveLogError,
    DriveLogWarning,
    DriveRow,
    Frame,
    TerrainMemory,
    read_drive_log,
    replay_drive,
    write_drive_log,
)
from asas_torch.pipeline.grid import BigGrid, big_grid
from asas_torch.pipeline.report import MissionReport
from asas_torch.pipeline.slope import (
    SlopeInputError,
    cell_slopes,
    resolve_cell_slopes,
    slope_from_depth,
    slope_from_height,
)
from asas_torch.pipeline.adapters import CellClassifier, FunctionClassifier, LibraryClassifier, as_classifier
from asas_torch.pipeline.risk import RiskMap, compose_risk_map, predict_risk, uncertain_risk
from asas_torch.pipeline.step import RoverStep, StepResult, run_step

__all__ = [
    "BigGrid",
    "big_grid",
    "SlopeInputError",
    "cell_slopes",
    "resolve_cell_slopes",
    "slope_from_depth",
    "slope_from_height",
    "CellClassifier",
    "FunctionClassifier",
    "LibraryClassifier",
    "RiskMap",
    "RoverStep",
    "StepResult",
    "as_classifier",
    "compose_risk_map",
    "predict_risk",
    "uncertain_risk",
    "run_step",
    "DriveLearner",
    "DriveLogError",
    "DriveLogWarning",
    "DriveRow",
    "Frame",
    "TerrainMemory",
    "read_drive_log",
    "replay_drive",
    "write_drive_log",
    "MissionReport",
]
