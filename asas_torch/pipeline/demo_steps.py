"""``asas demo`` step of the pipeline: a simulated drive with the sled test
(thesis 5.1), replayed exactly as ``asas drive`` replays a recorded one, and
the mission-control report.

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

import copy
import csv
import math
import time
from pathlib import Path

import numpy as np

__all__ = ["make_drive", "drive_and_report"]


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


def drive_and_report(ctx) -> None:
    """Last demo step: the simulated sled drive and the mission-control report.

    Uses the library of the classify step (``ctx.results["library"]``, an
    object or a path) when there is one, else builds one from the embedded
    synthetic default. The trafficability model starts from the simulated
    Lafarge prior (not the traffic step's model, which has already learned
    the sled) so the report shows the thresholds moving. Stores
    ``drive_report`` (Path) and ``drive_model`` in ``ctx.results``.
    """
    from asas_torch.pipeline.replay import default_model, run_drive

    t0 = time.perf_counter()
    cfg = ctx.config
    n_frames = 4 if ctx.quick else 6
    drive_dir = ctx.out / "drive"
    images, log, approvals = make_drive(drive_dir / "input", cfg, seed=ctx.seed, n_frames=n_frames)
    library = ctx.results.get("library") or ctx.results.get("library_path")
    if library is not None and not isinstance(library, (str, Path)):
        library = copy.deepcopy(library)  # approvals add cells: leave the classify step's library as it was
    model = default_model(cfg)
    before = model.thresholds("sand") if "sand" in model.terrains else (None, None)
    files = run_drive(images, log, drive_dir, cfg, library=library, model=model, approvals=approvals,
                      title="ASAS mission control: simulated sled drive (synthetic)")
    after = model.thresholds("sand") if "sand" in model.terrains else (None, None)
    lr = files.result.learner
    ctx.results["drive_report"] = files.report
    ctx.results["drive_model"] = model
    print(
        f"  drive: {n_frames} frames, {len(lr.joined)} samples learned, {lr.approved} cells approved; "
        f"sand L2M {before[0]} -> {after[0]}, M2H {before[1]} -> {after[1]} ({time.perf_counter() - t0:.1f}s)"
    )
    print(f"  mission-control report: {files.report.resolve()}")
