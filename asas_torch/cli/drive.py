"""``asas drive``: replay a recorded drive (frames + drive log) with online
learning and write the mission-control report."""

from __future__ import annotations

import argparse
import functools
import sys
import warnings

from asas_torch.cli import CLIError, add_config_options, output_folder, resolve_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "drive",
        help="replay a drive: classify frames, predict risk, learn from the drive log, write the report",
        description="Replay a recorded drive. Frames are the images of --images in name order; each needs a "
        "slope: <stem>.slope.npy (degrees) or <stem>.depth.npy (z-depth, pinhole camera from "
        "pipeline.camera_*) beside it, or --slope for all. The drive log CSV has time, pitch, slip "
        "[, sinkage, roughness] and image,row,col or x,y (see docs/pipeline.md).",
    )
    add_config_options(p)
    p.add_argument("--images", required=True, metavar="DIR", help="folder of camera frames (and slope sidecars)")
    p.add_argument("--log", required=True, metavar="LOG.csv", help="drive log CSV")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (report.html, figures/, tables)")
    p.add_argument("--library", metavar="FILE.pt",
                   help="terrain library (default: built from the embedded synthetic default)")
    p.add_argument("--model", metavar="FILE", help="trafficability model file (default: the simulated Lafarge prior)")
    p.add_argument("--slope", type=float, metavar="DEG", help="one slope for every frame (instead of sidecars)")
    p.add_argument("--slopes", metavar="DIR", help="folder of <stem>.slope.npy slope maps (default: beside the frames)")
    p.add_argument("--depth", metavar="DIR", help="folder of <stem>.depth.npy depth maps (default: beside the frames)")
    p.add_argument("--gsd", type=float, help="ground sample distance of <stem>.height.npy height maps")
    p.add_argument("--approvals", metavar="CSV", help="cells approved into the FIFO library: image,row,col[,label]")
    p.add_argument("--no-learn", action="store_true", help="join and report, but do not train the model")
    p.add_argument("--report-every", type=int, default=1, metavar="N",
                   help="show every N-th frame in the report (long drives; the CSV tables cover all frames)")
    p.set_defaults(func=run)


def _show_drive_warning(message, category, filename, lineno, file=None, line=None, _default=None):
    from asas_torch.traffic.logs import DriveLogWarning

    if issubclass(category, DriveLogWarning):
        print(f"asas drive: warning: {message}", file=sys.stderr)
    else:
        _default(message, category, filename, lineno, file, line)


def run(args: argparse.Namespace) -> int:
    from asas_torch.pipeline.replay import run_drive

    cfg = resolve_config(args)
    if args.slope is not None and (args.slopes or args.depth):
        raise CLIError("give either --slope or --slopes/--depth, not both")
    if args.report_every < 1:
        raise CLIError(f"--report-every: must be >= 1, got {args.report_every}")
    output_folder(args.out)
    if args.library is None:
        print("asas drive: no --library: building one from the embedded synthetic default "
              "(synthetic textures; give --library for real terrain)")
    with warnings.catch_warnings():
        # Drive-log problems as one line each (they name the file and line),
        # not Python's "file:line: Category:" form.
        default = warnings.showwarning
        warnings.showwarning = functools.partial(_show_drive_warning, _default=default)
        files = run_drive(
            args.images, args.log, args.out, cfg, library=args.library, model=args.model, slope=args.slope,
            slopes_dir=args.slopes, depth_dir=args.depth, gsd=args.gsd, approvals=args.approvals,
            learn=not args.no_learn, report_every=args.report_every,
        )
    lr = files.result.learner
    print(
        f"asas drive: {len(files.result.steps)} frames, {len(lr.joined)} samples learned, "
        f"{len(lr.unjoined) + len(files.result.rejected)} log rows not used, {len(lr.issues)} warnings "
        f"({files.seconds:.1f}s)"
    )
    print(f"asas drive: report: {files.report.resolve()}")
    return 0
