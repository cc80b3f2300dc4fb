"""The demo's synthetic drive: frames, slope sidecars, a drive log and
approvals, replayed by the last demo step exactly as ``asas drive`` replays
a recorded one.

It lives here, not beside :mod:`asas_torch.data.synthetic`, because it
writes the pipeline's drive-log format and takes its slips from the traffic
simulator: the data layer imports neither (pyproject.toml, import-linter).

The drive (synthetic, like the rest of the embedded default): camera frames
of sand | gravel scenes (the left half sand, the right half gravel), each
with a slope sidecar (a per-pixel slope map, or on every other frame a
z-depth map ray-cast from a plane rising at 6 degrees, seen by the pinhole
camera of ``config.pipeline``). After each frame the rover drives over cells
of that frame's nearest row; the drive log's slip comes from the
terramechanics simulator for the *true* terrain of the cell, and on sand the
rover pulls the weighted sled (drawbar pull 0.35 W), so slip is above 20 %
at 6.0-6.4 degrees. Starting from the simulated Lafarge prior (sand L2M 19,
M2H 21 with N = 20), the first sand reading moves L2M to 6 and the 13th moves
M2H to 6, and the next frames' big cells on sand turn medium, then high.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

__all__ = ["make_drive"]


def _plane_depth(h: int, w: int, focal: float, tilt: float, rise_deg: float, cam_height: float = 1.2) -> np.ndarray:
    """z-depth of a ground plane rising ahead at ``rise_deg``, seen by the
    pinhole camera (ray-plane intersection; NaN where a ray misses)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xc, yc = (u - (w - 1) / 2) / focal, (v - (h - 1) / 2) / focal
    t = math.radians(tilt)
    d = np.stack([xc, math.cos(t) - yc * math.sin(t), -yc * math.cos(t) - math.sin(t)], -1)
    a = math.radians(rise_deg)
    normal = np.array([0.0, -math.sin(a), math.cos(a)])
    lam = (normal @ np.array([0.0, 0.0, -cam_height])) / (d @ normal)
    return np.where(lam > 0, lam, np.nan)


def make_drive(out_dir: str | Path, config, seed: int = 0, n_frames: int = 6, size: int = 500,
               readings_per_frame: int = 6) -> tuple[Path, Path, Path]:
    """Write a simulated drive: frames + slope sidecars, drive log, approvals.

    Returns:
        ``(images_dir, log_csv, approvals_csv)``.
    """
    from asas_torch.data.preprocess import far_field_rows
    from asas_torch.data.synthetic import generate_split_scene, save_image_png
    from asas_torch.pipeline.drive import DriveRow, write_drive_log
    from asas_torch.traffic.simulate import simulate_samples

    out = Path(out_dir)
    images = out / "frames"
    images.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed + 7)
    s = int(config.preprocess.cell_size)
    top = far_field_rows(size, config.preprocess.far_field_fraction)
    n_rows, n_cols = (size - top) // s, size // s
    near = n_rows - 1  # the row of cells just in front of the rover
    rows, t = [], 0.0
    sand_cols = [c for c in range(n_cols) if (c + 1) * s <= size // 2]
    gravel_cols = [c for c in range(n_cols) if c * s >= size // 2]
    for k in range(n_frames):
        name = f"frame_{k:03d}"
        image, mask = generate_split_scene("sand", "gravel", seed=seed * 1000 + k, height=size, width=size)
        save_image_png(images / f"{name}.png", image)
        if k % 2 == 0:
            # per-pixel slope map: about 6 degrees in the near field, steeper ahead
            rr = np.arange(size, dtype=np.float64)[:, None]
            smap = 6.0 + 8.0 * np.clip((size - s - rr) / size, 0, None) + np.zeros((1, size))
            np.save(images / f"{name}.slope.npy", smap.astype(np.float32))
        else:
            depth = _plane_depth(size, size, config.pipeline.camera_focal_px, config.pipeline.camera_tilt_deg, 6.2)
            np.save(images / f"{name}.depth.npy", depth.astype(np.float32))
        # the rover drives over the near row: mostly the sand half, one gravel cell per frame
        cols = list(rng.choice(sand_cols, readings_per_frame - 1)) + [int(rng.choice(gravel_cols))]
        for c in cols:
            t += 3.0
            truth = ("sand", "bedrock", "gravel")[int(np.bincount(
                mask[top + near * s: top + (near + 1) * s, c * s:(c + 1) * s].ravel()).argmax())]
            pitch = float(rng.uniform(6.0, 6.4))
            sim = simulate_samples(truth, np.array([pitch]), rng, drawbar_ratio=0.35 if truth == "sand" else 0.0)
            rows.append(DriveRow(line=len(rows) + 2, time=round(60.0 * k + t, 1), pitch=round(pitch, 2),
                                 slip=round(float(sim["slip"][0]), 4), sinkage=round(float(sim["sinkage"][0]), 2),
                                 roughness=round(float(sim["roughness"][0]), 2), image=name, row=near, col=int(c)))
    log = write_drive_log(out / "drive_log.csv", rows)
    approvals = out / "approvals.csv"
    with approvals.open("w", newline="") as fh:  # the user approves three cells of the first frame
        w = csv.writer(fh)
        w.writerow(["image", "row", "col", "label"])
        for c in (0, 1, n_cols - 1):
            w.writerow(["frame_000", near, c, ""])
    return images, log, approvals
