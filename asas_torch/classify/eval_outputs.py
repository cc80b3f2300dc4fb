"""What ``asas eval`` writes: ``metrics.json``, ``table.md`` / ``table.csv``
(the shape of thesis tables 14-17), confusion PNGs, the calibration outputs
and TensorBoard logs."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["markdown_table", "write_outputs"]


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def markdown_table(metrics: dict, title: str | None = None) -> str:
    """Thesis table 14-17 shape: one row per class, then average and minimum;
    one column per method."""
    classes = metrics["classes"]
    methods = list(metrics["methods"])
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append("| Terrain type | " + " | ".join(methods) + " |")
    lines.append("|---|" + "---|" * len(methods))
    for c in classes:
        lines.append(f"| {c} | " + " | ".join(_pct(metrics["methods"][m]["per_class"][c]) for m in methods) + " |")
    for key in ("average", "minimum"):
        lines.append(f"| **{key}** | " + " | ".join(_pct(metrics["methods"][m][key]) for m in methods) + " |")
    rates = [metrics["methods"][m].get("cells_per_s") for m in methods]
    lines.append("| cells/s (classifier) | " + " | ".join("-" if r is None else f"{r:,.0f}" for r in rates) + " |")
    n = metrics["methods"][methods[0]]["n_test"] if methods else {}
    lines += ["", "Test cells per class: " + ", ".join(f"{c} {n.get(c, 0)}" for c in classes) + "."]
    return "\n".join(lines) + "\n"


def write_outputs(metrics: dict, out_dir: str | Path, config_dict: dict | None = None) -> Path:
    """Write metrics.json, table.md, table.csv, confusion PNGs and TensorBoard logs."""
    from asas_torch.viz.confusion import confusion_figure, save_confusion_png

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    proto = metrics.get("protocol", {})
    desc = f"{metrics.get('descriptor') or 'descriptor'}, {proto.get('type', '')}"
    if proto.get("type") == "grouped-cv":
        desc += f" ({proto['folds']} folds by {proto['group_by']}, {proto['n_groups']} groups)"
    (out / "table.md").write_text(markdown_table(metrics, f"Per-class accuracy: {desc}"))
    import csv

    with open(out / "table.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method"] + [f"acc_{c}" for c in metrics["classes"]] + ["average", "minimum", "cells_per_s"])
        for name, m in metrics["methods"].items():
            w.writerow([name] + [m["per_class"][c] for c in metrics["classes"]]
                       + [m["average"], m["minimum"], m["cells_per_s"]])
    for name, m in metrics["methods"].items():
        # The CNN works on the raw cells, not on the run's descriptor.
        source = "raw cells" if name == "cnn" else metrics.get("descriptor", "")
        save_confusion_png(out / f"confusion_{name}.png", m["confusion"], metrics["classes"],
                           f"{source} {name}: avg {_pct(m['average'])}")
    if metrics.get("calibration"):
        _write_calibration(metrics, out)
    if config_dict is not None:
        import yaml

        (out / "config.yaml").write_text(yaml.safe_dump(config_dict, sort_keys=False))
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a declared dependency; keep going if absent
        return out
    import matplotlib.pyplot as plt

    writer = SummaryWriter(log_dir=str(out / "tensorboard"))
    for i, (name, m) in enumerate(metrics["methods"].items()):
        for key in ("average", "minimum"):
            if m[key] is not None:
                writer.add_scalar(f"{name}/{key}", m[key], 0)
        for c, a in m["per_class"].items():
            if a is not None:
                writer.add_scalar(f"{name}/accuracy_{c}", a, 0)
        fig = confusion_figure(m["confusion"], metrics["classes"], name)
        writer.add_figure(f"confusion/{name}", fig, 0)
        plt.close(fig)
    writer.add_text("table", markdown_table(metrics), 0)
    writer.close()
    return out


def _write_calibration(metrics: dict, out: Path) -> None:
    """reliability_<method>.png, coverage_accuracy.png / .csv and
    calibration.md (ECE raw / temperature / isotonic, chosen threshold)."""
    import csv

    from .calibration import save_coverage_png, save_reliability_png

    cal = metrics["calibration"]
    chosen = next(iter(cal.values()))["calibrator"]
    lines = [f"ECE of the top-label confidence, {next(iter(cal.values()))['bins']} equal-width bins; "
             f"calibrators fitted on out-of-fold predictions of grouped inner folds of each training split.", "",
             "| method | ECE raw | ECE temperature | ECE isotonic | unknown threshold "
             f"({chosen}) | val coverage / avg | test coverage / avg |", "|---|---|---|---|---|---|---|"]
    for name, m in cal.items():
        save_reliability_png(out / f"reliability_{name}.png", m["reliability_raw"], m[f"reliability_{chosen}"],
                             f"{metrics.get('descriptor', '')} {name}", m["ece_raw"], m[f"ece_{chosen}"])
        t = m["unknown_threshold"]
        lines.append(f"| {name} | {m['ece_raw']:.3f} | {m['ece_temperature']:.3f} | {m['ece_isotonic']:.3f} | "
                     f"{t['threshold']:.2f} | {_pct(t['coverage'])} / {_pct(t['average'])} | "
                     f"{_pct(t['test_coverage'])} / {_pct(t['test_average'])} |")
    lines += ["", "Threshold rule: " + "; ".join(sorted({m["unknown_threshold"]["rule"] for m in cal.values()}))]
    (out / "calibration.md").write_text("\n".join(lines) + "\n")
    save_coverage_png(out / "coverage_accuracy.png", {n: m["coverage_test"] for n, m in cal.items()},
                      f"test cells, {chosen}-calibrated confidence")
    with open(out / "coverage_accuracy.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "split", "threshold", "coverage", "accuracy", "average"])
        for name, m in cal.items():
            for part in ("val", "test"):
                c = m[f"coverage_{part}"]
                for row in zip(c["threshold"], c["coverage"], c["accuracy"], c["average"]):
                    w.writerow([name, part, *row])
