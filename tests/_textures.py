"""Test textures shared by the descriptor tests."""

import numpy as np


def textured_cells(n, size=50, seed=0):
    """Random oriented gratings plus noise, in [0, 1], float64 numpy (n, size, size)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(float)
    out = []
    for _ in range(n):
        img = np.zeros((size, size))
        for _ in range(3):
            a, f, ph = rng.uniform(0, np.pi), rng.uniform(0.03, 0.3), rng.uniform(0, 2 * np.pi)
            img += rng.uniform(0.2, 1) * np.sin(2 * np.pi * f * (x * np.cos(a) + y * np.sin(a)) + ph)
        img += 0.3 * rng.standard_normal((size, size))
        out.append((img - img.min()) / (img.max() - img.min()))
    return np.stack(out)
