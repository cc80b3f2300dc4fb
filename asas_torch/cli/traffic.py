"""``asas traffic``: the online trafficability model from the command line.

Subcommands: ``ingest`` (add a drive log to a model file), ``predict``,
``replay`` (thresholds over time, with plots), ``sled-test`` (the thesis's
scenario) and ``simulate`` (write simulated drive logs).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from asas_torch.cli import CLIError, add_config_options, output_folder, resolve_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("traffic", help="online slip-vs-slope trafficability model (ingest, predict, replay, sled test)")
    tsub = p.add_subparsers(dest="traffic_command", metavar="SUBCOMMAND")
    tsub.required = True

    q = tsub.add_parser("ingest", help="add a CSV drive log (time,terrain,pitch,slip,sinkage,roughness) to a model file")
    q.add_argument("log", help="CSV drive log")
    q.add_argument("--model", required=True, help="model file (created if absent)")
    q.add_argument("--queue-size", type=int, help="N for a new model (default: config traffic.queue_size)")
    q.add_argument("--lock-timeout", type=float, metavar="S",
                   help="seconds to wait while another process writes the model "
                   "(default: traffic.persistence.LOCK_TIMEOUT, 30; 0: fail at once)")
    add_config_options(q)
    q.set_defaults(func=_ingest)

    q = tsub.add_parser("predict", help="predict slip and risk for a terrain and slope")
    q.add_argument("--model", required=True, help="model file")
    q.add_argument("--terrain", required=True)
    q.add_argument("--slope", required=True, type=float, help="degrees")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=_predict)

    q = tsub.add_parser("replay", help="replay a drive log sample by sample; thresholds over time as CSV and plots")
    q.add_argument("log", help="CSV drive log")
    q.add_argument("--prior", help="prior: a CSV drive log or a model file")
    q.add_argument("--queue-size", type=int, help="N (default: config traffic.queue_size)")
    q.add_argument("--out", required=True, help="output folder")
    add_config_options(q)
    q.set_defaults(func=_replay)

    q = tsub.add_parser("sled-test", help="the thesis's sled test (5.1) on the simulated Lafarge prior")
    q.add_argument("--queue-size", type=int, default=20, help="N (default 20)")
    q.add_argument("--readings", type=int, default=13, help="sled readings (default 13)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--out", help="also write plots and the transcript here")
    q.set_defaults(func=_sled)

    q = tsub.add_parser("simulate", help="write a simulated drive log (terramechanics slip simulator)")
    q.add_argument("--site", choices=("lafarge", "csa"), default="lafarge")
    q.add_argument("--seed", type=int)
    q.add_argument("--out", required=True, help="CSV to write")
    q.set_defaults(func=_simulate)


def _model_options(args) -> dict:
    from asas_torch.config import to_dict

    cfg = to_dict(resolve_config(args).traffic)
    if args.queue_size is not None:
        cfg["queue_size"] = args.queue_size
    return cfg


def _model_kwargs(args) -> dict:
    from asas_torch.traffic.checks import OPTION_DEFAULTS

    cfg = _model_options(args)
    opts = {k: cfg[k] for k in OPTION_DEFAULTS}
    return dict(terrains=cfg["terrains"], queue_size=cfg["queue_size"],
                high_slip_detection=cfg["high_slip_detection"], **opts)


def _new_model(args):
    from asas_torch.traffic import TrafficabilityModel

    return TrafficabilityModel(**_model_kwargs(args))


def _report_errors(errors: list[str], limit: int = 20) -> None:
    for line in errors[:limit]:
        print(f"warning: skipped {line}", file=sys.stderr)
    if len(errors) > limit:
        print(f"warning: ... and {len(errors) - limit} more bad rows", file=sys.stderr)


def _ingest(args) -> int:
    from asas_torch.traffic import TrafficabilityModel
    from asas_torch.traffic.ingest import ingest_log

    path = Path(args.model)
    log_path = Path(args.log)
    if not log_path.is_file():
        raise CLIError(f"{log_path}: log file not found" if not log_path.exists() else f"{log_path}: is not a file")
    kwargs = _model_kwargs(args)  # config errors stop here, before the model is touched
    # One writer at a time: the model's lock is held from open to close, and
    # the log's rows go in as one journaled batch with the log's identity, so
    # a kill at any moment leaves all of them or none, and a re-run (after a
    # crash or after success) takes only rows the model does not have yet.
    model = TrafficabilityModel.open(path, lock_timeout=args.lock_timeout, **kwargs)
    try:
        result = ingest_log(model, log_path)
        _report_errors(result.errors)
        if result.record is not None:
            model.save(path)
    finally:
        model.close()
    skipped = ", ".join(f"{v} {k}" for k, v in result.skipped.items()) or "none"
    if result.record is None:
        print(f"{path}: stored 0 samples from {args.log}: the model already has all its {result.already_taken} "
              "lines (ingested before)")
    else:
        again = f" (its first {result.already_taken} lines were ingested before)" if result.already_taken else ""
        print(f"{path}: stored {result.accepted} samples from {args.log}{again}; skipped by rule: {skipped}; "
              f"bad rows: {len(result.errors)}")
    for name in model.terrains:
        l2m, m2h = model.thresholds(name)
        print(f"  {name}: L2M {l2m}, M2H {m2h}")
    return 0


def _predict(args) -> int:
    from asas_torch.traffic import TrafficabilityModel

    from asas_torch.traffic.uncertainty import bin_interval

    model = TrafficabilityModel.load(args.model, bind=False)
    p = model.predict(args.terrain, args.slope)
    iv = bin_interval(model, args.terrain, args.slope) if abs(args.slope) <= 45 else None
    if args.json:
        from dataclasses import asdict

        out = asdict(p)
        if iv is not None:
            out["interval"] = asdict(iv)

        def clean(d):
            return {k: clean(v) if isinstance(v, dict) else (None if isinstance(v, float) and v != v else v)
                    for k, v in d.items()}

        print(json.dumps(clean(out)))
    else:
        print(
            f"{p.terrain} at {p.slope:g} deg: risk {p.risk_level} ({p.source}); expected slip {p.expected_slip:.1%}, "
            f"max {p.max_slip:.1%}; risk factor {p.risk_factor:.0%} ({p.n_high_slip}/{p.samples} over 20%); "
            f"expected sinkage {p.expected_sinkage:.1f} mm"
        )
        if iv is not None and iv.thin:
            slip = ("" if iv.expected_slip_low != iv.expected_slip_low else
                    f", mean slip of its samples {iv.expected_slip:.1%} [{iv.expected_slip_low:.1%}, "
                    f"{iv.expected_slip_high:.1%}]")
            print(f"  thin bin ({iv.samples} samples, fewer than the reliable {model.rules.reliable_fraction:g} x N): "
                  f"risk factor 95% interval [{iv.risk_factor_low:.0%}, {iv.risk_factor_high:.0%}] (Wilson){slip}")
    return 0


def _load_prior(args):
    from asas_torch.traffic import TrafficabilityModel
    from asas_torch.traffic.checks import check_queue_size
    from asas_torch.traffic.logs import read_log
    from asas_torch.traffic.persistence import MAGIC

    model = None
    if args.queue_size is not None:
        check_queue_size(args.queue_size, len(resolve_config(args).traffic.terrains))
    if args.prior:
        prior = Path(args.prior)
        if not prior.is_file():
            raise FileNotFoundError(f"{prior}: prior not found" if not prior.exists() else f"{prior}: is not a file")
        with open(prior, "rb") as fh:
            is_model = fh.read(len(MAGIC)) == MAGIC.encode()
        if is_model:
            model = TrafficabilityModel.load(prior, bind=False)
            if args.queue_size is not None:
                model.set_queue_size(args.queue_size)
            return model
        model = _new_model(args)
        log = read_log(prior, terrains=model.terrains)
        _report_errors(log.errors)
        model.add_many(log.terrain, log.pitch, log.slip, log.sinkage, log.roughness)
        return model
    return _new_model(args)


def _replay(args) -> int:
    from asas_torch.traffic.logs import read_log
    from asas_torch.traffic.replay import replay, write_history
    from asas_torch.viz.traffic import plot_slip_vs_slope, plot_thresholds

    from asas_torch.names import terrain_path

    out = output_folder(args.out)
    model = _load_prior(args)
    before = {t: model.thresholds(t) for t in model.terrains}
    log = read_log(args.log, terrains=model.terrains)
    _report_errors(log.errors)
    history = replay(model, log.columns())
    csv_path = write_history(history, out / "thresholds.csv")
    print(f"replayed {len(log)} samples (N = {model.queue_size}); thresholds over time: {csv_path}")
    for name in model.terrains:
        plot_thresholds(history, name, terrain_path(out, "thresholds_", name, ".png"))
        plot_slip_vs_slope(model, name, terrain_path(out, "slip_vs_slope_", name, ".png"))
        print(f"  {name}: L2M {before[name][0]} -> {model.thresholds(name)[0]}, M2H {before[name][1]} -> {model.thresholds(name)[1]}")
    model.save(out / "model.txt")
    model.close()
    print(f"plots and model.txt in {out}")
    return 0


def _sled(args) -> int:
    from asas_torch.traffic.sled import run_sled_test

    if args.queue_size < 4:
        raise CLIError("--queue-size: must be at least 4")
    from asas_torch.traffic.checks import check_queue_size

    check_queue_size(args.queue_size, 3)  # memory check before any work
    out = output_folder(args.out) if args.out else None
    result = run_sled_test(queue_size=args.queue_size, n_readings=args.readings, seed=args.seed)
    print(result.transcript)
    if out is not None:
        from asas_torch.viz.traffic import plot_slip_vs_slope

        (out / "sled_transcript.txt").write_text(result.transcript + "\n")
        last = result.steps[-1] if result.steps else None
        plot_slip_vs_slope(result.model, result.terrain, out / "sled_slip_vs_slope.png",
                           mark=(last.pitch, last.slip) if last else None)
        print(f"transcript and plot in {out}")
    return 0


def _simulate(args) -> int:
    from asas_torch.traffic.logs import write_log
    from asas_torch.traffic.simulate import LAFARGE_SEED, csa_log, lafarge_log

    if args.site == "lafarge":
        cols = lafarge_log(LAFARGE_SEED if args.seed is None else args.seed)
    else:
        cols = csa_log(1 if args.seed is None else args.seed)
    path = write_log(args.out, cols)
    print(f"{path}: {len(cols['pitch'])} simulated readings ({args.site})")
    return 0
