"""A recorded drive from files: frames + drive log -> learned model, tables
and the mission-control report (what ``asas drive`` runs).

Folder layout (docs/pipeline.md): the camera frames are the images of
``images_dir`` (PNG / JPEG / TIFF / PDS), in name order; beside each frame
``<stem>.png`` its slope may be given as

- ``<stem>.slope.npy``: per-pixel slope map in degrees, or
- ``<stem>.depth.npy``: z-depth map (pinhole camera of ``config.pipeline``), or
- ``<stem>.height.npy``: height map (needs ``gsd``),

or one slope for all frames (``slope``). ``<stem>.positions.npy`` (optional)
holds ``(n_rows, n_cols, 2)`` cell-centre positions for position joins. Maps
can also live in other folders (``slopes_dir``, ``depth_dir``).

Outputs under ``out_dir``: ``report.html`` + ``figures/``, ``cells.csv`` and
``big_grid.csv`` (every step's cells and big cells), ``history.csv`` (the
thresholds after each learned sample), ``unjoined.csv`` / ``rejected.csv``
(log rows not used, with the reason: nothing is lost), the learned
``traffic_model.txt`` and the resolved ``config.yaml``.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from asas_torch.config import Config, to_dict
from asas_torch.pipeline.drive import DriveLearner, DriveResult, Frame, replay_drive
from asas_torch.traffic.logs import image_key, read_drive_log

__all__ = ["DriveFiles", "find_frames", "load_frames", "read_approvals", "default_model", "default_library",
           "write_csv", "run_drive"]

SIDECARS = ("slope", "depth", "height")


@dataclass
class DriveFiles:
    """What :func:`run_drive` wrote."""

    report: Path
    out_dir: Path
    result: DriveResult
    seconds: float


def find_frames(images_dir: str | Path) -> list[Path]:
    """The camera frames of a folder, in name order."""
    from asas_torch.data.readers import IMAGE_SUFFIXES

    root = Path(images_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: images folder not found")
    frames = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                    and p.suffix.lower() != ".lbl")
    if not frames:
        raise ValueError(f"{root}: no camera frames (PNG, JPEG, TIFF or PDS images) in this folder")
    return frames


def _load_npy(path: Path, what: str) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the {what} ({type(exc).__name__}: {exc})") from None


def load_frames(
    images_dir: str | Path,
    slope: float | None = None,
    slopes_dir: str | Path | None = None,
    depth_dir: str | Path | None = None,
    gsd: float | None = None,
) -> list[Frame]:
    """Read the frames and each one's slope source (see the module doc).

    Raises:
        ValueError: a frame has no slope source (naming it and the options),
            or a map file cannot be read.
    """
    from asas_torch.data.readers import read_image

    frames = []
    for path in find_frames(images_dir):
        stem = path.stem
        args: dict[str, Any] = {}
        if slope is not None:
            args["slope"] = float(slope)
        else:
            where = [(Path(slopes_dir) if slopes_dir else path.parent) / f"{stem}.slope.npy",
                     (Path(depth_dir) if depth_dir else path.parent) / f"{stem}.depth.npy",
                     path.parent / f"{stem}.height.npy"]
            for kind, candidate in zip(SIDECARS, where):
                if candidate.is_file():
                    key = "slope_map" if kind == "slope" else kind
                    args[key] = _load_npy(candidate, f"{kind} map")
                    if kind == "height":
                        args["gsd"] = gsd
                    break
            else:
                raise ValueError(
                    f"{path}: no slope for this frame; put {stem}.slope.npy (degrees) or {stem}.depth.npy "
                    f"(z-depth) beside it, or give --slope DEG for every frame"
                )
        pos_file = path.parent / f"{stem}.positions.npy"
        positions = _load_npy(pos_file, "cell positions") if pos_file.is_file() else None
        frames.append(Frame(path.name, read_image(path), args, positions))
    return frames


def read_approvals(path: str | Path) -> dict[str, list[tuple[int, int, str | None]]]:
    """Cells the user approved: CSV ``image,row,col[,label]`` (an empty
    label accepts the predicted class)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: approvals file not found")
    out: dict[str, list] = {}
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in ("image", "row", "col") if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)}; expected image,row,col[,label]")
        for raw in reader:
            try:
                r, c = int(raw["row"]), int(raw["col"])
            except (TypeError, ValueError):
                raise ValueError(f"{path}: line {reader.line_num}: row/col must be integers, got "
                                 f"{raw['row']!r}, {raw['col']!r}") from None
            label = (raw.get("label") or "").strip() or None
            out.setdefault(image_key(raw["image"]), []).append((r, c, label))
    return out


def default_model(config: Config):
    """The simulated "Lafarge" prior (thesis chapter 5) for ``config.traffic``."""
    from asas_torch.traffic import TrafficabilityModel
    from asas_torch.traffic.simulate import lafarge_log

    model = TrafficabilityModel.from_config(config.traffic)
    log = lafarge_log()
    keep = np.isin(log["terrain"], model.terrains)
    model.add_many({k: v[keep] for k, v in log.items()})
    return model


def default_library(config: Config, work_dir: str | Path, n_per_class: int = 60, seed: int = 0):
    """A library built from the embedded synthetic default (labelled cells
    written under ``work_dir/cells``), as ``asas demo`` does."""
    from asas_torch.classify.build import build_library
    from asas_torch.data.synthetic import make_synthetic_cells

    cells = make_synthetic_cells(Path(work_dir) / "cells", n_per_class=n_per_class, seed=seed,
                                 cell_size=config.preprocess.cell_size)
    return build_library(cells, descriptor_config=config.descriptor, preprocess_config=config.preprocess,
                         capacity=config.classifier.fifo_capacity)


def write_csv(path: Path, rows: list[dict]) -> Path | None:
    """Write dict rows (the union of their keys as columns); None if empty."""
    if not rows:
        return None
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    return path


def run_drive(
    images_dir: str | Path,
    log_path: str | Path,
    out_dir: str | Path,
    config: Config | None = None,
    library=None,
    model=None,
    slope: float | None = None,
    slopes_dir: str | Path | None = None,
    depth_dir: str | Path | None = None,
    gsd: float | None = None,
    approvals: str | Path | None = None,
    learn: bool = True,
    title: str = "ASAS mission control: drive report",
    report_every: int = 1,
) -> DriveFiles:
    """Replay a recorded drive from files and write the report and tables.

    Args:
        images_dir: the camera frames (and their slope sidecars).
        log_path: the drive log CSV (:func:`~asas_torch.traffic.logs.read_drive_log`).
        out_dir: output folder.
        config: :class:`~asas_torch.config.Config`.
        library: a ``TerrainLibrary`` (or a path to one, or a
            :class:`~asas_torch.pipeline.adapters.CellClassifier`); default: built
            from the embedded synthetic default.
        model: a ``TrafficabilityModel`` or a path to a saved one; default:
            the simulated Lafarge prior.
        slope, slopes_dir, depth_dir, gsd: slope sources (module doc).
        approvals: CSV of cells approved into the FIFO library.
        learn: train the model on the joined rows.
        report_every: show every n-th frame in the report (tables: all).

    Returns:
        :class:`DriveFiles`.
    """
    from asas_torch.pipeline.report import MissionReport
    from asas_torch.pipeline.adapters import as_classifier
    from asas_torch.pipeline.step import RoverStep

    t0 = time.perf_counter()
    cfg = config or Config()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, issues, rejected = read_drive_log(log_path)
    frames = load_frames(images_dir, slope, slopes_dir, depth_dir, gsd)
    approved = read_approvals(approvals) if approvals is not None else None
    if isinstance(library, (str, Path)):
        from asas_torch.classify.library import TerrainLibrary

        library = TerrainLibrary.load(library)
    if library is None:
        library = default_library(cfg, out)
    if isinstance(model, (str, Path)):
        from asas_torch.traffic import TrafficabilityModel

        model = TrafficabilityModel.load(model, bind=False)
    if model is None:
        model = default_model(cfg)
    classifier = as_classifier(library, config=cfg)
    rover = RoverStep(classifier, model, cfg)
    learner = DriveLearner(model, cfg.pipeline.position_tolerance, learn=learn,
                           library=classifier if hasattr(classifier, "add") else None)
    learner.issues.extend(issues)
    report = MissionReport(out, title=title, step_every=report_every)
    result = replay_drive(frames, rows, rover, learner, on_step=report.on_step, approvals=approved)
    result.rejected = rejected
    page = report.write(learner, extra={"frames": len(frames), "log rows": len(rows) + len(rejected)})
    write_csv(out / "cells.csv", [r for s in result.steps for r in s.risk.records()])
    write_csv(out / "big_grid.csv", [r for s in result.steps for r in s.risk.big_records()])
    write_csv(out / "history.csv", [{k: v for k, v in h.items() if k not in ("l2m", "m2h")}
                                    for h in learner.history])
    write_csv(out / "unjoined.csv", learner.unjoined)
    write_csv(out / "rejected.csv", rejected)
    import yaml

    (out / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    model.save(out / "traffic_model.txt")
    model.close()
    return DriveFiles(report=page, out_dir=out, result=result, seconds=time.perf_counter() - t0)
