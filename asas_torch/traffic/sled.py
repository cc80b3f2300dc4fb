"""The thesis's sled test (section 5.1) as a reusable scenario.

A rover pre-trained on the "Lafarge" prior (sand thresholds L2M 19 and M2H
21 degrees with N = 20) drives on gentle sand (6.0-6.4 degrees) pulling a
weighted sled, so every reading is above 20 % slip. With N = 20 the first
reading moves L2M to 6 (1 of 20 = 5 % risk factor: medium) and the 13th
moves M2H to 6 (13 of 20 = 65 %: high). With N = 100 and a full queue at
6 degrees the same 13 readings give at most 13 % and leave M2H where it was;
L2M moves only at the 5th reading (5 of 100 = 5 %): stable but slower.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from asas_torch.traffic.model import TrafficabilityModel
from asas_torch.traffic.simulate import LAFARGE_SEED, lafarge_log, sled_readings

__all__ = ["lafarge_prior", "SledStep", "SledResult", "run_sled_test"]


def lafarge_prior(queue_size: int = 20, seed: int = LAFARGE_SEED, **model_kwargs) -> TrafficabilityModel:
    """The simulated "Lafarge" prior: the campaign log ingested into a model
    with queue size ``queue_size`` (each queue keeps the newest N readings)."""
    log = lafarge_log(seed)
    model = TrafficabilityModel(queue_size=queue_size, **model_kwargs)
    model.add_many(log["terrain"], log["pitch"], log["slip"], log["sinkage"], log["roughness"])
    return model


@dataclass
class SledStep:
    """One sled reading and the thresholds after it."""

    reading: int
    time: float
    pitch: float
    slip: float
    l2m: int | None
    m2h: int | None
    risk_factor: float
    moved: list[str] = field(default_factory=list)


@dataclass
class SledResult:
    """What :func:`run_sled_test` saw."""

    queue_size: int
    terrain: str
    prior_thresholds: tuple[int | None, int | None]
    steps: list[SledStep]
    model: TrafficabilityModel
    transcript: str

    def first_move(self, which: str) -> int | None:
        """The reading (1-based) at which ``"l2m"`` or ``"m2h"`` first moved."""
        for step in self.steps:
            if which in step.moved:
                return step.reading
        return None


def _clock(seconds: float) -> str:
    return f"{int(seconds // 60)}:{int(seconds % 60):02d}"


def run_sled_test(
    queue_size: int = 20,
    n_readings: int = 13,
    seed: int = 0,
    prior: TrafficabilityModel | None = None,
    readings: dict | None = None,
    terrain: str = "sand",
) -> SledResult:
    """Replay the sled test and record when each threshold moved.

    Args:
        queue_size: N of the prior (ignored when ``prior`` is given).
        n_readings: sled readings to feed.
        seed: seed of the sled readings.
        prior: a model to start from (default: :func:`lafarge_prior`); it is
            copied, not changed.
        readings: dict with ``time, pitch, slip`` (and optionally
            ``sinkage, roughness``) instead of the simulated ones.
        terrain: the terrain the sled runs on.

    Returns:
        :class:`SledResult` with per-reading thresholds and a transcript.
    """
    model = prior.copy() if prior is not None else lafarge_prior(queue_size)
    n = model.queue_size
    data = readings if readings is not None else sled_readings(n_readings, seed)
    before = model.thresholds(terrain)
    lines = [
        f"sled test on {terrain}, N = {n}: prior thresholds L2M {before[0]}, M2H {before[1]}",
    ]
    steps = []
    prev = before
    count = len(data["pitch"])
    for i in range(count):
        pitch, slip = float(data["pitch"][i]), float(data["slip"][i])
        sink = float(data["sinkage"][i]) if "sinkage" in data else 0.0
        rough = float(data["roughness"][i]) if "roughness" in data else 0.0
        model.add(terrain, pitch, slip, sink, rough)
        now = model.thresholds(terrain)
        p = model.predict(terrain, pitch)
        moved = [name for name, a, b in (("l2m", prev[0], now[0]), ("m2h", prev[1], now[1])) if a != b]
        t = float(data["time"][i]) if "time" in data else float(i)
        step = SledStep(i + 1, t, pitch, slip, now[0], now[1], p.risk_factor, moved)
        steps.append(step)
        for name in moved:
            old, new = (prev[0], now[0]) if name == "l2m" else (prev[1], now[1])
            lines.append(
                f"  reading {i + 1:2d} at {_clock(t)}: pitch {pitch:.2f} deg, slip {slip:.1%} -> "
                f"{name.upper()} {old} -> {new} (bin {int(np.floor(pitch))}: "
                f"{p.n_high_slip}/{p.samples} over 20% = {p.risk_factor:.0%}, expected slip {p.expected_slip:.1%})"
            )
        prev = now
    levels = model.table(terrain)["risk_level"]
    lo = prev[1]
    all_high = lo is not None and all(v == "high" for v in levels[lo:])
    lines.append(
        f"after {count} readings: L2M {prev[0]}, M2H {prev[1]}; "
        + (f"all slopes {lo}..45 high" if all_high else "not all slopes above M2H are high")
    )
    return SledResult(n, terrain, before, steps, model, "\n".join(lines))
