"""The online trafficability model (thesis chapter 4 and appendix).

FIFO queues of slip, sinkage and roughness per terrain and slope bin, the
trafficability model computed from them (risk levels, the fixed-intercept
cubic fit, cross-terrain extrapolation, high-slip detection), checksummed
persistence with a journal of all-or-nothing batches, one writer per file,
idempotent log ingest (:mod:`asas_torch.traffic.ingest`), and a terramechanics slip simulator.
"""

from asas_torch.traffic.model import (
    IngestReport,
    Prediction,
    RiskMapPrediction,
    TrafficabilityModel,
    TrafficInputError,
)
from asas_torch.traffic.persistence import LogRecord, ModelFileError, ModelLockedError
from asas_torch.traffic.risk import LEVELS, SOURCES, RiskRules

__all__ = [
    "TrafficabilityModel",
    "Prediction",
    "RiskMapPrediction",
    "IngestReport",
    "TrafficInputError",
    "ModelFileError",
    "ModelLockedError",
    "LogRecord",
    "RiskRules",
    "LEVELS",
    "SOURCES",
]
