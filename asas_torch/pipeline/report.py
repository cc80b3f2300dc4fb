"""The mission-control report: one self-contained HTML page per drive.

Per step (camera frame) the page shows what the thesis's GUI showed
(figures 5-1 to 5-6): the camera image with the big grid coloured by risk and
the sub-cells by terrain, the rover state (time, terrain under the rover,
slip, slope), the big-grid table and the slip-vs-slope panel with its risk
bands for the terrain being driven on; at the end, the L2M / M2H threshold
history (figure 5-7) and every warning of the drive.

Self-contained: every image is a PNG embedded as a base64 ``data:`` URI, the
style sheet is inline, and the only script is an inline check that marks
the page when an image fails to decode (``data-images-loaded``,
``data-images-broken`` on ``<html>``), which the render test reads. Nothing
is fetched from the network. The same figures are written as PNG files
beside the page (``figures/``).

The traffic plots are the traffic module's own (:mod:`asas_torch.viz.traffic`).

Example:
    >>> report = MissionReport(out_dir)  # doctest: +SKIP
    >>> replay_drive(frames, rows, rover, learner, on_step=report.on_step)  # doctest: +SKIP
    >>> report.write(learner)  # doctest: +SKIP
"""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from asas_torch.viz.colors import RISK_COLORS, class_color
from asas_torch.viz.risk import png_bytes, risk_overlay

__all__ = ["MissionReport", "data_uri"]

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;background:#16181c;color:#e8e8e8;margin:0;padding:0 1.2em 2em}
h1{font-size:1.5em;margin:.8em 0 .2em}h2{font-size:1.15em;margin:1.4em 0 .4em;border-bottom:1px solid #444;padding-bottom:.2em}
a{color:#8cf}.muted{color:#aaa}.warn{color:#fc6}
.step{display:flex;flex-wrap:wrap;gap:1em;align-items:flex-start}
figure{margin:0;background:#0d0e10;padding:.4em;border:1px solid #333}
figure img{display:block;width:100%;height:auto}
figcaption{font-size:.8em;color:#bbb;margin-top:.3em}
table{border-collapse:collapse;font-size:.85em}td,th{border:1px solid #444;padding:.2em .5em;text-align:left}
th{background:#23262b}.grid td{text-align:center;min-width:6.5em;color:#111;font-weight:600}
.swatch{display:inline-block;width:.9em;height:.9em;margin:0 .3em 0 .8em;vertical-align:middle;border:1px solid #999}
nav a{margin-right:.6em}
"""

# Marks the page when an <img> failed to decode: the render test reads it.
_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  document.documentElement.setAttribute('data-images-loaded', ok + '/' + imgs.length);
  document.documentElement.setAttribute('data-images-broken', String(imgs.length - ok));
  if (ok < imgs.length) {
    var b = document.createElement('p'); b.className = 'warn';
    b.textContent = (imgs.length - ok) + ' image(s) failed to load';
    document.body.insertBefore(b, document.body.firstChild);
  }
});
"""


def data_uri(png: bytes) -> str:
    """A ``data:image/png;base64,...`` URI for PNG bytes."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _rgb_css(color) -> str:
    return "rgb({},{},{})".format(*color)


def _fmt(value, spec: str = ".1f", unit: str = "") -> str:
    if value is None:
        return "&ndash;"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return html.escape(str(value))
    if not math.isfinite(v):
        return "&ndash;"
    return f"{v:{spec}}{unit}"


@dataclass
class _Step:
    index: int
    name: str
    html: str
    figures: dict[str, bytes] = field(default_factory=dict)


class MissionReport:
    """Collects the drive step by step and writes the HTML page.

    Args:
        out_dir: where ``report.html`` and ``figures/*.png`` go.
        title: the page title.
        step_every: show every frame (1) or every n-th (long drives: the
            page embeds each shown frame's figures); the tables and the
            threshold history always cover the whole drive.

    The figures of a step are rendered when the step is added, so they show
    the model as it was then.
    """

    def __init__(self, out_dir: str | Path, title: str = "ASAS mission control: drive report",
                 step_every: int = 1):
        self.out_dir = Path(out_dir)
        self.title = title
        if int(step_every) < 1:
            raise ValueError(f"report: step_every must be >= 1, got {step_every!r}")
        self.step_every = int(step_every)
        self.steps: list[_Step] = []
        self.fig_dir = self.out_dir / "figures"
        self.fig_dir.mkdir(parents=True, exist_ok=True)
        self.notes: list[str] = []
        self.classes: list[str] = []
        self._joined_seen = 0

    # -- figures ---------------------------------------------------------

    def _slip_slope_png(self, k: int, model, terrain: str, current: tuple[float, float] | None) -> bytes:
        from asas_torch.viz.traffic import plot_slip_vs_slope

        path = self.fig_dir / f"step_{k:03d}_slip_slope.png"
        return plot_slip_vs_slope(model, terrain, path, mark=current).read_bytes()

    def _history_pngs(self, history: Sequence[dict]) -> dict[str, bytes]:
        """One L2M / M2H history figure per terrain driven on."""
        from asas_torch.viz.traffic import plot_thresholds

        out = {}
        for terrain in dict.fromkeys(str(r["terrain"]) for r in history):
            path = self.fig_dir / f"thresholds_{terrain}.png"
            out[terrain] = plot_thresholds(history, terrain, path).read_bytes()
        return out

    # -- steps -----------------------------------------------------------

    def on_step(self, k: int, result, learner) -> None:
        """``replay_drive``'s callback: add step ``k``."""
        self.add_step(k, result, learner, learner.model if learner is not None else None)

    def add_step(self, k: int, result, learner=None, model=None) -> None:
        """Render and keep step ``k`` (a :class:`StepResult`); steps that
        are not a multiple of ``step_every`` are left out."""
        if k % self.step_every:
            return
        risk = result.risk
        self.classes = self.classes or list(risk.classes)
        figures = {"overlay": png_bytes(risk_overlay(result.image, risk))}
        row = learner.last_row if learner is not None else None
        terrain = learner.last_terrain if learner is not None else None
        # The panel shows the terrain driven on most since the previous shown step
        # (the GUI's "given terrain type"), marked with its latest reading.
        joined = list(learner.joined) if learner is not None else []
        recent = joined[self._joined_seen:]
        self._joined_seen = len(joined)
        if recent:
            names = [p.terrain for _, p in recent]
            terrain = max(dict.fromkeys(names), key=names.count)
            row = next(r for r, p in reversed(recent) if p.terrain == terrain)
        if terrain is None:
            # Nothing driven yet: show the model of the terrain most of the view is.
            known = [int(v) for v in risk.big.labels.ravel() if v >= 0]
            if known:
                terrain = risk.classes[max(set(known), key=lambda v: (known.count(v), -v))]
        if model is not None and terrain in model.terrains:
            current = (row.pitch, row.slip) if row is not None else None
            figures["slip_slope"] = self._slip_slope_png(k, model, terrain, current)
        self.steps.append(_Step(k, risk.name, self._step_html(k, result, learner, model, terrain, figures), figures))

    def _state_table(self, learner, model) -> str:
        row = learner.last_row if learner is not None else None
        under = learner.last_terrain if learner is not None else None
        cells = [("terrain under the rover", html.escape(under) if under else "&ndash;")]
        if row is not None:
            cells += [
                ("time", _fmt(row.time, ".1f", " s")),
                ("slope (pitch)", _fmt(row.pitch, ".1f", "&deg;")),
                ("slip", _fmt(100 * row.slip, ".1f", " %")),
                ("sinkage", _fmt(row.sinkage, ".1f")),
                ("roughness", _fmt(row.roughness, ".1f")),
            ]
        else:
            cells.append(("drive log", "no sample yet"))
        if learner is not None:
            cells.append(("samples learned", str(len(learner.joined))))
            cells.append(("training", "enabled" if learner.learn else "disabled"))
        body = "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in cells)
        th = ""
        if model is not None:
            rows = []
            for t in model.terrains:
                l2m, m2h = model.thresholds(t)
                rows.append(f"<tr><td>{html.escape(t)}</td><td>{_fmt(l2m, '.0f', '&deg;')}</td>"
                            f"<td>{_fmt(m2h, '.0f', '&deg;')}</td></tr>")
            th = ("<table><tr><th>terrain</th><th>L2M</th><th>M2H</th></tr>" + "".join(rows) + "</table>")
        return f"<div><h3>Rover state</h3><table>{body}</table><h3>Risk thresholds</h3>{th}</div>"

    def _grid_table(self, risk) -> str:
        g = risk.big.size
        out = ["<table class='grid'>"]
        for i in range(g):
            out.append("<tr>")
            for j in range(g):
                level = str(risk.big_risk_level[i, j])
                color = RISK_COLORS.get(level, RISK_COLORS["no data"])
                name = risk.name_of(int(risk.big.labels[i, j]))
                worst = str(risk.big_worst_risk[i, j]) if risk.big_worst_risk is not None else level
                spread = f"<br><small>worst sub-cell: {html.escape(worst)}</small>" if worst != level else ""
                if risk.big_p_high is not None and math.isfinite(float(risk.big_p_high[i, j])):
                    # Where uncertainty about the terrain, not the terrain itself, makes the cell high.
                    why = " (uncertain terrain)" if bool(risk.big_high_by_uncertainty[i, j]) else ""
                    spread += f"<br><small>P(high) {100 * risk.big_p_high[i, j]:.0f}%{why}</small>"
                out.append(
                    f"<td style='background:{_rgb_css(color)}'>{html.escape(name)} "
                    f"{_fmt(100 * risk.big.confidence[i, j], '.0f', '%')}<br>"
                    f"{_fmt(risk.big_slopes[i, j], '.1f', '&deg;')} &middot; {html.escape(level)}{spread}</td>"
                )
            out.append("</tr>")
        out.append("</table>")
        return "".join(out)

    def _step_html(self, k, result, learner, model, terrain, figures) -> str:
        risk = result.risk
        name = html.escape(risk.name or f"step {k}")
        counts = {lvl: int((risk.risk_level == lvl).sum()) for lvl in ("low", "medium", "high", "no data")}
        summary = ", ".join(f"{v} {k_}" for k_, v in counts.items() if v)
        parts = [
            f"<section id='step-{k}'><h2>Step {k + 1}: {name}</h2>",
            f"<p class='muted'>slope from {html.escape(result.slope_source)}; sub-cells: {summary}</p>",
            "<div class='step'>",
            f"<figure><img src='{data_uri(figures['overlay'])}' alt='camera image of {name} with the risk grid'>"
            "<figcaption>Big grid coloured by the risk predicted when the frame was taken; sub-cells outlined by "
            "terrain class. The state beside it is after the drive-log rows that followed the frame.</figcaption>"
            "</figure>",
            "<div>" + self._state_table(learner, model) + "<h3>Big grid</h3>" + self._grid_table(risk) + "</div>",
        ]
        if "slip_slope" in figures:
            parts.append(
                f"<figure><img src='{data_uri(figures['slip_slope'])}' alt='slip vs slope for {html.escape(terrain)}'>"
                f"<figcaption>Predicted slip vs slope, {html.escape(terrain)} (the terrain driven on most since the "
                "previous frame; the cross is its latest reading), with risk bands.</figcaption></figure>"
            )
        parts.append("</div></section>")
        return "".join(parts)

    # -- the page --------------------------------------------------------

    def _legend(self, classes: Sequence[str]) -> str:
        risk = "".join(f"<span class='swatch' style='background:{_rgb_css(c)}'></span>risk {html.escape(k)}"
                       for k, c in RISK_COLORS.items())
        terr = "".join(f"<span class='swatch' style='background:{_rgb_css(class_color(n, i))}'></span>{html.escape(n)}"
                       for i, n in enumerate(list(classes) + ["unknown"]))
        return f"<p>{risk}</p><p>{terr}</p>"

    def write(self, learner=None, extra: dict[str, Any] | None = None, name: str = "report.html") -> Path:
        """Write ``report.html`` and ``figures/*.png``; returns the page's path.

        Args:
            learner: the drive's :class:`~asas_torch.pipeline.drive.DriveLearner`
                (history, warnings, counts), or None.
            extra: more ``{label: value}`` lines for the summary.
        """
        self.fig_dir.mkdir(parents=True, exist_ok=True)
        for step in self.steps:
            for kind, png in step.figures.items():
                (self.fig_dir / f"step_{step.index:03d}_{kind}.png").write_bytes(png)
        history = list(learner.history) if learner is not None else []
        hist_pngs = self._history_pngs(history) if history else {}
        issues = (list(learner.issues) if learner is not None else []) + self.notes
        summary = [("steps", len(self.steps))]
        if learner is not None:
            summary += [("samples learned", len(learner.joined)), ("rows not joined", len(learner.unjoined)),
                        ("cells approved into the library", learner.approved)]
        summary += list((extra or {}).items())
        summary += [("warnings", len(issues))]
        nav = "".join(f"<a href='#step-{s.index}'>{s.index + 1}</a>" for s in self.steps)
        body = [
            f"<h1>{html.escape(self.title)}</h1>",
            "<table>" + "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
                                for k, v in summary) + "</table>",
            self._legend(self.classes),
            f"<nav>steps: {nav} <a href='#history'>history</a> <a href='#warnings'>warnings</a></nav>",
        ]
        body += [s.html for s in self.steps]
        body.append("<section id='history'><h2>L2M / M2H threshold history</h2>")
        for terrain, png in hist_pngs.items():
            body.append(f"<figure><img src='{data_uri(png)}' alt='risk thresholds over time, {html.escape(terrain)}'>"
                        f"<figcaption>{html.escape(terrain)}: low-to-medium (L2M) and medium-to-high (M2H) slope "
                        "thresholds after each learned sample, with the slopes driven on it.</figcaption></figure>")
        if not hist_pngs:
            body.append("<p class='muted'>No sample was learned during this drive.</p>")
        body.append("</section><section id='warnings'><h2>Warnings</h2>")
        if issues:
            body.append("<ul>" + "".join(f"<li class='warn'>{html.escape(m)}</li>" for m in issues) + "</ul>")
        else:
            body.append("<p class='muted'>None.</p>")
        body.append("</section>")
        page = (
            "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            "<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head><body>"
            + "\n".join(body)
            + f"<script>{_SCRIPT}</script></body></html>\n"
        )
        path = self.out_dir / name
        path.write_text(page, encoding="utf-8")
        return path
