"""The trafficability model's state as plain data: what
:meth:`~asas_torch.traffic.model.TrafficabilityModel.export_state` gives and
:meth:`~asas_torch.traffic.model.TrafficabilityModel.from_state` takes, and
all that persistence (:mod:`asas_torch.traffic.persistence`) reads and
writes. The model and its file meet here, so neither imports the other's
insides.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from asas_torch.traffic.hsd import HSDState

__all__ = ["LogRecord", "ModelState"]


@dataclass(frozen=True)
class LogRecord:
    """A drive log (or part of one) taken into a model.

    ``sha256`` and ``nbytes`` identify the bytes read (a log that has grown
    since starts with the same bytes); ``lines`` is the number of lines they
    hold (rows up to that line were taken); ``samples`` how many were stored.
    """

    sha256: str
    nbytes: int
    lines: int
    samples: int

    def fields(self) -> list[str]:
        return [self.sha256, str(self.nbytes), str(self.lines), str(self.samples)]


@dataclass
class ModelState:
    """Everything a trafficability model is, as plain data (no derived
    statistics: the model recomputes them).

    Attributes:
        terrains: the terrain names, in index order.
        queue_size: N.
        high_slip_detection: whether HSD runs.
        options: every option (see :data:`~asas_torch.traffic.checks.OPTION_DEFAULTS`).
        windows: ``(T, 46, 3, N)`` float64: the regular queue of each terrain
            and bin, metrics ``slip, sinkage, roughness``, oldest sample first
            (left-aligned; zeros after ``counts``).
        counts: ``(T, 46)`` int64: samples in each queue.
        hsd: one :class:`~asas_torch.traffic.hsd.HSDState` per terrain (its
            arrivals are the HSD queues' samples, in order).
        seq: operations journaled so far.
        skipped: samples skipped by rule, by reason.
        ingested: the logs taken in, oldest first.

    The state is what the model file holds: the spare ring slots behind each
    window (the samples pushed out most recently, which HSD puts back when it
    takes a burst out of a queue) are not part of it, and a queue comes back
    starting at slot 0 of its ring (so float sums over it may differ from the
    live model's in the last bit).
    """

    terrains: list[str]
    queue_size: int
    high_slip_detection: bool
    options: dict[str, Any]
    windows: torch.Tensor
    counts: torch.Tensor
    hsd: list[HSDState]
    seq: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    ingested: list[LogRecord] = field(default_factory=list)

    def window(self, t: int, b: int) -> torch.Tensor:
        """Queue ``(terrain t, bin b)``, ``(3, n)`` oldest first."""
        return self.windows[t, b, :, : int(self.counts[t, b])]
