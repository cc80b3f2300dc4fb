"""Plots of the trafficability model (PNG, matplotlib).

* :func:`plot_slip_vs_slope`: the thesis GUI's bottom panel (figures 5-2 to
  5-6): expected slip per slope, the queue samples, and the low / medium /
  high bands.
* :func:`plot_thresholds`: L2M and M2H over time with the measured slopes
  (figure 5-7).
* :func:`plot_simulator_curves`: the simulator's slip-vs-slope per terrain.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from asas_torch.viz.colors import RISK_COLORS, class_color

__all__ = ["plot_slip_vs_slope", "plot_thresholds", "plot_simulator_curves"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rgb(c) -> tuple:
    return tuple(v / 255 for v in c)


def _save(plt, fig, path: str | Path) -> Path:
    """Lay out, write (creating the folder) and close a figure."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_slip_vs_slope(model, terrain: str, path: str | Path, title: str | None = None, mark: tuple | None = None) -> Path:
    """Expected slip vs slope for ``terrain`` with the queue samples and the
    risk bands.

    Args:
        model: a :class:`~asas_torch.traffic.TrafficabilityModel`.
        terrain: which terrain.
        path: PNG to write.
        title: figure title (default: terrain, N and thresholds).
        mark: optional ``(pitch, slip)`` of the current reading (red cross).

    Returns:
        ``path``.
    """
    plt = _plt()
    tab = model.table(terrain)
    bins = np.arange(len(tab["expected_slip"]))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for b, level in zip(bins, tab["risk_level"]):
        ax.axvspan(b, b + 1, color=_rgb(RISK_COLORS[level]), alpha=0.25, lw=0)
    rng = np.random.default_rng(0)
    for b in bins:
        q = model.queue(terrain, int(b)).numpy()
        if q.size:
            ax.scatter(b + rng.uniform(0.15, 0.85, q.size), q * 100, s=6, color="0.2", alpha=0.6, lw=0)
    es = np.asarray(tab["expected_slip"], dtype=float) * 100
    src = np.asarray(tab["source"])
    own = np.isin(src, ["data", "interpolated"])
    ax.step(bins + 0.5, np.where(own, es, np.nan), where="mid", color="k", lw=2, label="expected slip")
    ext = src == "extrapolated"
    if ext.any():
        ax.step(bins + 0.5, np.where(ext, es, np.nan), where="mid", color="k", lw=1.5, ls="--", label="extrapolated")
    if mark is not None:
        ax.scatter([mark[0]], [mark[1] * 100], marker="x", s=60, color="red", zorder=5, label="current reading")
    l2m, m2h = model.thresholds(terrain)
    ax.set_xlim(0, 46)
    ax.set_ylim(-5, 105)
    ax.set_xlabel("slope (deg)")
    ax.set_ylabel("slip (%)")
    ax.set_title(title or f"{terrain}: N = {model.queue_size}, L2M {l2m}, M2H {m2h}")
    handles = [plt.Rectangle((0, 0), 1, 1, color=_rgb(RISK_COLORS[k]), alpha=0.4) for k in ("low", "medium", "high")]
    h0, l0 = ax.get_legend_handles_labels()
    ax.legend(h0 + handles, l0 + ["low", "medium", "high"], loc="upper left", fontsize=8, ncol=2)
    return _save(plt, fig, path)


def plot_thresholds(history: Sequence[dict], terrain: str, path: str | Path, title: str | None = None) -> Path:
    """L2M (yellow) and M2H (red) thresholds of ``terrain`` over time, with
    the measured slopes on that terrain (blue points), as in figure 5-7.

    Args:
        history: rows from :func:`asas_torch.traffic.replay.replay`.
    """
    plt = _plt()
    t = np.array([r["time"] for r in history], dtype=float)
    def col(key):
        return np.array([np.nan if r[key] in ("", None) else float(r[key]) for r in history])
    l2m, m2h = col(f"{terrain}_l2m"), col(f"{terrain}_m2h")
    on = np.array([r["terrain"] == terrain for r in history])
    pitch = np.array([r["pitch"] for r in history], dtype=float)
    fig, ax = plt.subplots(figsize=(9, 3.6))
    ax.scatter(t[on], pitch[on], s=5, color="tab:blue", label="measured slope")
    ax.step(t, l2m, where="post", color=_rgb(RISK_COLORS["medium"]), lw=2, label="L2M")
    ax.step(t, m2h, where="post", color=_rgb(RISK_COLORS["high"]), lw=2, label="M2H")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("slope (deg)")
    ax.set_ylim(0, 46)
    ax.set_title(title or f"risk thresholds over time: {terrain}")
    ax.legend(loc="upper right", fontsize=8)
    return _save(plt, fig, path)


def plot_simulator_curves(path: str | Path, curves: dict, readings: dict | None = None) -> Path:
    """The simulator's slip vs slope per terrain: noise-free equilibrium slip
    (lines) and noisy readings (points), as computed by
    :func:`asas_torch.traffic.simulate.simulator_curves`.

    Args:
        curves: terrain -> ``(slopes_deg, slip)`` arrays (slip as a fraction).
        readings: terrain -> ``(pitch_deg, slip)`` arrays, drawn as points.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, (name, (slopes, slip)) in enumerate(curves.items()):
        color = _rgb(class_color(name, k))
        ax.plot(slopes, np.asarray(slip) * 100, color=color, lw=2, label=name)
        if readings and name in readings:
            pts, values = readings[name]
            ax.scatter(pts, np.asarray(values) * 100, s=4, color=color, alpha=0.4)
    ax.axhline(20, color="0.4", ls=":", lw=1)
    ax.set_xlabel("slope (deg)")
    ax.set_ylabel("slip (%)")
    ax.set_ylim(-5, 105)
    ax.set_title("simulated slip vs slope (Janosi-Hanamoto traction balance)")
    ax.legend()
    return _save(plt, fig, path)
