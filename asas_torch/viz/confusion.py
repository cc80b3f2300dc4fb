"""Confusion-matrix figures (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["confusion_figure", "save_confusion_png"]


def confusion_figure(confusion, classes: Sequence[str], title: str = ""):
    """A matplotlib Figure: rows = true class, columns = predicted; each cell
    shows the row share (per-class accuracy on the diagonal) and the count."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    c = np.asarray(confusion, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] != len(classes):
        raise ValueError(f"confusion: expected a {len(classes)}x{len(classes)} matrix, got shape {c.shape}")
    rows = c.sum(1, keepdims=True)
    share = np.divide(c, rows, out=np.zeros_like(c), where=rows > 0)
    n = len(classes)
    fig, ax = plt.subplots(figsize=(1.3 * n + 1.8, 1.3 * n + 1.2), dpi=100)
    ax.imshow(share, vmin=0.0, vmax=1.0, cmap="Blues")
    for i in range(n):
        for j in range(n):
            ax.text(j, i, f"{share[i, j]:.0%}\n({int(c[i, j])})", ha="center", va="center",
                    color="white" if share[i, j] > 0.6 else "black", fontsize=9)
    ax.set_xticks(range(n), classes, rotation=30)
    ax.set_yticks(range(n), classes)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def save_confusion_png(path: str | Path, confusion, classes: Sequence[str], title: str = "") -> Path:
    """Write :func:`confusion_figure` as a PNG; returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = confusion_figure(confusion, classes, title)
    fig.savefig(path)
    plt.close(fig)
    return path
