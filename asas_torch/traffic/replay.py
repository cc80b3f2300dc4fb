"""Replaying a drive log through a model, sample by sample, recording the
L2M / M2H thresholds over time (the thesis's figure 5-7)."""

from __future__ import annotations

import csv
from pathlib import Path

from asas_torch.traffic.model import TrafficabilityModel

__all__ = ["replay", "write_history"]


def replay(model: TrafficabilityModel, log: dict) -> list[dict]:
    """Feed ``log`` (columns ``time, terrain, pitch, slip, sinkage,
    roughness``) to ``model`` one sample at a time (the thesis's training
    iteration) and record every terrain's thresholds after each sample.

    Returns:
        One dict per sample: ``time, terrain, pitch, slip, stored`` and
        ``<terrain>_l2m`` / ``<terrain>_m2h`` for every terrain.
    """
    history = []
    n = len(log["pitch"])
    for i in range(n):
        terrain = str(log["terrain"][i])
        stored = model.add(
            terrain,
            float(log["pitch"][i]),
            float(log["slip"][i]),
            float(log["sinkage"][i]) if "sinkage" in log else 0.0,
            float(log["roughness"][i]) if "roughness" in log else 0.0,
        )
        row = {
            "time": float(log["time"][i]) if "time" in log else float(i),
            "terrain": terrain,
            "pitch": float(log["pitch"][i]),
            "slip": float(log["slip"][i]),
            "stored": int(stored),
        }
        for name in model.terrains:
            l2m, m2h = model.thresholds(name)
            row[f"{name}_l2m"] = "" if l2m is None else l2m
            row[f"{name}_m2h"] = "" if m2h is None else m2h
        history.append(row)
    return history


def write_history(history: list[dict], path: str | Path) -> Path:
    """Write :func:`replay`'s rows as CSV."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not history:
        path.write_text("time,terrain,pitch,slip,stored\n")
        return path
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)
    return path
