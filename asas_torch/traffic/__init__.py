"""The online trafficability model (thesis chapter 4 and appendix).

FIFO queues of slip, sinkage and roughness per terrain and slope bin, the
trafficability model computed from them (risk levels, the fixed-intercept
cubic fit, cross-terrain extrapolation, high-slip detection), checksummed
persistence with a journal of all-or-nothing batches, one writer per file,
idempotent log ingest (:mod:`asas_torch.traffic.ingest`), and a terramechanics slip simulator.

Modules by concern: ``checks`` (the one input checker and the option
defaults), ``queues``, ``hsd`` (the high-slip state machine), ``risk`` and
``tables`` (statistics and prediction tables), ``model`` (composes them;
``binding``: its save/load/open and journal replay), ``state`` (the exported
state), ``persistence`` and ``journal`` (the file and its journal, which see
only the state), ``errors``, ``logs`` (the one drive-log schema:
slip logs and ``asas drive`` logs), ``ingest``, ``replay``, ``simulate``,
``sled``, ``uncertainty``.
"""

from asas_torch.traffic.model import (
    IngestReport,
    Prediction,
    RiskMapPrediction,
    TrafficabilityModel,
    TrafficInputError,
)
from asas_torch.traffic.errors import ModelFileError, ModelLockedError
from asas_torch.traffic.risk import LEVELS, SOURCES, RiskRules
from asas_torch.traffic.state import LogRecord, ModelState

__all__ = [
    "TrafficabilityModel",
    "Prediction",
    "RiskMapPrediction",
    "IngestReport",
    "TrafficInputError",
    "ModelFileError",
    "ModelLockedError",
    "LogRecord",
    "ModelState",
    "RiskRules",
    "LEVELS",
    "SOURCES",
]
