"""One self-contained HTML page from simulate results or MCAP logs: claims, numbers, verdicts, plots.

The page builders here are pure (data in, HTML text out); ``adaptlab reproduce``
(services/offline/reproduce.py) feeds them the seeds' reproductions, ``adaptlab report RUN.mcap -o
R.html`` (``main`` below) one logged run. Plots are plotly figures whose JavaScript (plotly.js) is
bundled into the page once, so it works offline: zoom, pan and hover in any browser, no network.

Step metrics per reference step come from ``metrics.step_metrics`` (rise time 10-90 %, 2 % settling
time, overshoot past the response's own settled value, IAE and ISE of ``y - y_m`` or ``r - y``).
θ* lines are the paper's perfect-following values ``θ1 = b_m/b``, ``θ2 = (a_m - a)/b`` (paper eq. 8,
``mrac.continuous_ideal``), drawn wherever the plant's ``a, b`` and the model's ``a_m, b_m`` are known.
"""

from __future__ import annotations

import argparse
import base64
import datetime as _dt
import html
import json
import math
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.offline.diverged import headline
from services.offline.metrics import StepMetrics, forward_fill, iae, ise, step_metrics

REPRODUCED, PARTLY, NOT_REPRODUCED = "reproduced", "partly reproduced", "not reproduced"
MEASURED, SKIPPED, ERROR = "measured", "skipped", "error"
VERDICTS = (REPRODUCED, PARTLY, NOT_REPRODUCED, MEASURED, SKIPPED, ERROR)
MAX_POINTS = 2400  # per plotted series: min-max decimation keeps every peak visible

Arrays = dict[str, np.ndarray]


@dataclass
class Trace:
    """One plotted series. ``shape="hv"`` draws a held (step) signal; ``dash``: "dash", "dot"."""

    name: str
    x: np.ndarray
    y: np.ndarray
    dash: str | None = None
    mode: str = "lines"
    shape: str | None = None
    color: str | None = None
    width: float = 1.5


@dataclass
class Panel:
    y_title: str
    traces: list[Trace]
    x_title: str | None = None  # only drawn under the last panel when the x axis is shared
    log_x: bool = False


@dataclass
class Plot:
    panels: list[Panel]
    shared_x: bool = True
    x_title: str = "time t [s]"
    panel_height: int = 230


@dataclass
class StepTable:
    label: str  # which run / signal
    steps: list[StepMetrics]
    error: str  # what IAE and ISE integrate: "y - y_m" or "r - y"
    open: bool = False  # shown unfolded (a run report's one table)


@dataclass
class Section:
    """One figure, table or claim of a seed (or one logged run) on the page."""

    anchor: str
    seed: str  # "paper (seed 000)", "thesis (seed 001)", "run"
    figure: str  # "Fig. 10", "table 2.3.5", "Ilustr. 23"
    title: str
    claim: str = ""  # the seed's words in English, with its figure / equation number
    source: str = ""  # where in the seed
    measure: str = ""  # how the number is measured
    measured: list[tuple[str, str, str]] = field(default_factory=list)  # (quantity, ours, seed/ideal)
    headline: str = ""  # the measured number(s) for the summary table
    verdict: str = MEASURED
    reason: str = ""
    experiments: list[str] = field(default_factory=list)
    plot: Plot | None = None
    steps: list[StepTable] = field(default_factory=list)
    notes: str = ""
    seconds: float = 0.0


# ---------------------------------------------------------------------------------------- arrays

def decimate(x: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most about ``max_points`` samples: per bucket its first, min and max (in time order), so
    peaks, overshoots and edges survive; short series are returned as they are."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    n = x.size
    if n <= max_points:
        return x, y
    width = math.ceil(n / max(1, max_points // 3))
    rows = math.ceil(n / width)
    yy = np.concatenate([y, np.full(rows * width - n, np.nan)]).reshape(rows, width)
    fin = np.isfinite(yy)
    base = np.arange(rows) * width
    lo = base + np.where(fin, yy, np.inf).argmin(axis=1)
    hi = base + np.where(fin, yy, -np.inf).argmax(axis=1)
    keep = np.unique(np.concatenate([base, lo, hi, [n - 1]]))
    keep = keep[keep < n]
    return x[keep], y[keep]


def sim_arrays(res: Any) -> Arrays:
    """A ``simulate`` result as the arrays ``runs.loop_arrays`` gives for a log (same names)."""
    a: Arrays = {"t": np.asarray(res.t, float), "y": np.asarray(res.y, float),
                 "u": np.asarray(res.u, float), "r": np.asarray(res.r, float)}
    for name, col in res.outputs.items():
        prefixed = name in ("precomp.bhat", "precomp.rf", "precomp.regressor")
        key = name.removeprefix("precomp.") if prefixed else name
        if key in ("ym", "e", "theta1", "theta2", "bhat", "rf", "regressor", "dc_gain"):
            a[key] = np.asarray(col, dtype=float)
    for name in ("static_gain", "a", "b", "K", "throttle"):
        if name in res.truth:
            a[name] = np.asarray(res.truth[name], dtype=float)
    if "static_gain" in a and "dc_gain" in a:
        from services.offline.metrics import loop_static_gain
        a["bstar"] = np.asarray(loop_static_gain(a["dc_gain"], a["static_gain"]), dtype=float)
    return a


def theta_star(a: np.ndarray | float, b: np.ndarray | float, am: float, bm: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """θ*(t) = (b_m/b, (a_m - a)/b) (paper eq. 8; ``mrac.continuous_ideal``) for time-varying a, b."""
    a_, b_ = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return bm / b_, (am - a_) / b_


def fit_reference_model(ts: float, r: np.ndarray, ym: np.ndarray) -> tuple[float, float] | None:
    """(a_m, b_m) of a first-order model ``b_m/(s + a_m)`` sampled exactly (ZOH) that produced
    ``ym`` from ``r`` (``ym[k+1] = p ym[k] + k_m r[k]``, as services/algorithms/controllers/mrac.py
    steps it), by least squares; None unless it explains ``ym`` to rounding (so not an MRAC, or
    not enough excitation, gives no θ* rather than a wrong one)."""
    r, ym = np.asarray(r, float), np.asarray(ym, float)
    ok = np.isfinite(r[:-1]) & np.isfinite(ym[:-1]) & np.isfinite(ym[1:])
    if ok.sum() < 10 or not ts > 0:
        return None
    A = np.column_stack([ym[:-1][ok], r[:-1][ok]])
    target = ym[1:][ok]
    if np.linalg.matrix_rank(A) < 2:
        return None
    (p, km), *_ = np.linalg.lstsq(A, target, rcond=None)
    resid = float(np.max(np.abs(A @ np.array([p, km]) - target)))
    if not (0.0 < p < 1.0) or resid > 1e-9 * max(1.0, float(np.max(np.abs(target)))):
        return None
    am = -math.log(p) / ts
    return am, float(km * am / (1.0 - p))


# ---------------------------------------------------------------------------------------- plots

def loop_plot(a: Mapping[str, np.ndarray], extra: Sequence[tuple[str, Trace]] = ()) -> Plot:
    """The paper's Figs. 12-15 layout for one loop: output (r, y_m, y), control u, θ with θ*
    (dashed), static gain (b̂, b*); a panel only when it has data. ``extra``: (panel, trace)."""
    t = a["t"]
    spec: list[tuple[str, list[tuple[str, str, dict[str, Any]]]]] = [
        ("output [V]", [("r", "reference r", {"color": "#888", "shape": "hv", "width": 1.0}),
                        ("ym", "model / desired y_m", {"color": "#ff7f0e", "dash": "dash"}),
                        ("y", "plant output y", {"color": "#1f77b4"})]),
        ("control u [V]", [("u", "u", {"color": "#2ca02c"})]),
        ("θ [-]", [("theta1", "θ1", {"color": "#9467bd"}), ("theta2", "θ2", {"color": "#8c564b"}),
                   ("theta1_star", "θ1* = b_m/b", {"color": "#9467bd", "dash": "dot", "width": 1.0}),
                   ("theta2_star", "θ2* = (a_m - a)/b", {"color": "#8c564b", "dash": "dot", "width": 1.0})]),
        ("static gain [V/V]", [("bhat", "estimate b̂", {"color": "#e377c2"}),
                               ("bstar", "b* of the loop (eq. 4.4)", {"color": "#000", "dash": "dash"})]),
    ]
    if "bhat" not in a:  # b* (eq. 4.4) is what a precompensator estimates: shown beside its b̂ only
        spec = spec[:-1]
    panels = []
    for title, series in spec:
        traces = [Trace(label, t, a[name], **style) for name, label, style in series
                  if name in a and np.isfinite(a[name]).any()]
        traces += [tr for p, tr in extra if p == title]
        if traces:
            panels.append(Panel(title, traces))
    return Plot(panels)


def _typed(a: np.ndarray) -> dict[str, str]:
    """A plotly.js typed array (float32, little-endian, base64): a quarter of the JSON text."""
    return {"dtype": "f4", "bdata": base64.b64encode(np.asarray(a, dtype="<f4").tobytes()).decode()}


def figure_spec(plot: Plot) -> dict[str, Any]:
    """The plotly.js figure (``data``, ``layout``) of ``plot``: panels stacked, one legend per panel,
    x axes linked when shared (zoom one, all follow)."""
    n = len(plot.panels)
    gap = 0.08 if n > 1 else 0.0
    h = (1.0 - gap * (n - 1)) / n
    data: list[dict[str, Any]] = []
    layout: dict[str, Any] = {
        "height": plot.panel_height * n + 70, "margin": {"l": 70, "r": 200, "t": 20, "b": 50},
        "hovermode": "x unified" if plot.shared_x else "closest", "plot_bgcolor": "#fff",
        "paper_bgcolor": "#fff", "font": {"size": 12}}
    for i, panel in enumerate(plot.panels):
        sfx = "" if i == 0 else str(i + 1)
        top = 1.0 - i * (h + gap)
        xaxis: dict[str, Any] = {"anchor": f"y{sfx}", "domain": [0.0, 1.0], "gridcolor": "#e6e6e6",
                                 "zeroline": False, "hoverformat": ".4g"}
        if panel.log_x:
            xaxis["type"] = "log"
        if plot.shared_x and i > 0:
            xaxis["matches"] = "x"
        if plot.shared_x and i < n - 1:
            xaxis["showticklabels"] = False
        title = plot.x_title if plot.shared_x and i == n - 1 else None if plot.shared_x else panel.x_title
        if title:
            xaxis["title"] = {"text": title}
        layout[f"xaxis{sfx}"] = xaxis
        layout[f"yaxis{sfx}"] = {"anchor": f"x{sfx}", "domain": [max(0.0, top - h), top],
                                 "title": {"text": panel.y_title}, "gridcolor": "#e6e6e6",
                                 "zerolinecolor": "#c8c8c8", "hoverformat": ".5g"}
        layout[f"legend{sfx}"] = {"x": 1.01, "xanchor": "left", "y": top, "yanchor": "top",
                                  "font": {"size": 11}}
        for tr in panel.traces:
            x, y = decimate(tr.x, tr.y) if tr.mode == "lines" else (np.asarray(tr.x), np.asarray(tr.y))
            line: dict[str, Any] = {"width": tr.width}
            for key, val in (("dash", tr.dash), ("shape", tr.shape), ("color", tr.color)):
                if val:
                    line[key] = val
            trace: dict[str, Any] = {"type": "scatter", "x": _typed(x), "y": _typed(y), "name": tr.name,
                                     "mode": tr.mode, "line": line, "xaxis": f"x{sfx}", "yaxis": f"y{sfx}",
                                     "legend": f"legend{sfx}"}
            if "markers" in tr.mode:
                trace["marker"] = {"size": 8, **({"color": tr.color} if tr.color else {})}
            data.append(trace)
    return {"data": data, "layout": layout}


# ---------------------------------------------------------------------------------------- tables

SIG = 4  # significant digits of every number in a table of report and reproduce


def fmt(x: Any, digits: int = SIG) -> str:
    """Numbers for people: ``digits`` significant digits (a diverged run's 1e224 is ``1e+224``,
    not 226 digits), ints exact, '—' for None / nan."""
    if x is None:
        return "—"
    if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    v = float(x)
    if not math.isfinite(v):
        return "—"
    return _sig(v, digits)


def _sig(v: float, digits: int) -> str:
    """``digits`` significant digits, trailing zeros kept (1.000: four of them)."""
    out = f"{v:#.{digits}g}"
    return out.replace(".e", "e").rstrip(".") if "e" in out or out.endswith(".") else out


# a decimal number standing alone (not a part of "3.4.3", a name or a version)
_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?(?![\w.])")


def sig_text(text: str, digits: int = SIG) -> str:
    """``text`` with every decimal number of more than ``digits`` significant digits rounded to
    ``digits`` (integers stay exact): the cells reproduce.py writes with f-strings get the same
    precision as ``fmt``'s."""
    def one(m: re.Match[str]) -> str:
        tok = m.group(0)
        if not any(c in tok for c in ".eE"):
            return tok
        mant = tok.lstrip("+-").split("e")[0].split("E")[0].replace(".", "").lstrip("0")
        return tok if len(mant) <= digits else _sig(float(tok), digits)

    return _NUMBER.sub(one, text)


def step_table(label: str, a: Mapping[str, np.ndarray], initial_from: float | None = 0.0) -> StepTable:
    """Step metrics of ``y`` per step of ``r`` (errors against ``y_m`` when the run has one)."""
    ym = a.get("ym")
    has_ym = ym is not None and bool(np.isfinite(ym).any())
    steps = step_metrics(a["t"], a["y"], a["r"], ym if has_ym else None, initial_from=initial_from)
    return StepTable(label, steps, "y - y_m" if has_ym else "r - y")


def _esc(s: Any) -> str:
    return html.escape(str(s), quote=True)


def _step_html(tab: StepTable) -> str:
    head = ("<tr><th>t [s]</th><th>r: from → to</th><th>y: from → settled</th><th>rise 10-90 % "
            f"[s]</th><th>settling 2 % [s]</th><th>overshoot [%]</th><th>IAE of {_esc(tab.error)} "
            f"[V·s]</th><th>ISE of {_esc(tab.error)} [V²·s]</th></tr>")
    rows = "".join(
        f"<tr><td>{fmt(s['t'])}</td><td>{fmt(s['r_from'])} → {fmt(s['r_to'])}</td>"
        f"<td>{fmt(s['y_from'])} → {fmt(s['y_to'])}</td><td>{fmt(s['rise_s'])}</td>"
        f"<td>{fmt(s['settling_s'])}</td><td>{fmt(s['overshoot_pct'])}</td>"
        f"<td>{fmt(s['iae'])}</td><td>{fmt(s['ise'])}</td></tr>" for s in tab.steps)
    if not tab.steps:
        rows = "<tr><td colspan='8'>no held reference step in this run</td></tr>"
    n = len(tab.steps)
    unfold = " open" if tab.open else ""
    return (f"<details{unfold}><summary>step metrics per reference step: {_esc(tab.label)} ({n} "
            f"step{'s' if n != 1 else ''})</summary><table class='num'>{head}{rows}</table></details>")


def _badge(verdict: str) -> str:
    cls = {REPRODUCED: "ok", PARTLY: "part", NOT_REPRODUCED: "no", SKIPPED: "skip", ERROR: "err"}.get(
        verdict, "meas")
    return f"<span class='badge {cls}'>{_esc(verdict)}</span>"


# ---------------------------------------------------------------------------------------- page

_CSS = """
body{font:15px/1.45 system-ui,-apple-system,'Segoe UI',sans-serif;margin:0 auto;max-width:1200px;
padding:0 18px 60px;color:#222}
h1{font-size:26px;margin:22px 0 4px} h2{font-size:20px;margin:0 0 6px}
section{border-top:2px solid #ddd;padding-top:16px;margin-top:26px}
blockquote{margin:8px 0;padding:6px 12px;border-left:4px solid #c9d6ea;background:#f5f8fc}
table{border-collapse:collapse;margin:8px 0;font-size:13.5px}
th,td{border:1px solid #ddd;padding:3px 7px;text-align:left;vertical-align:top}
th{background:#f3f3f3} table.num td{font-variant-numeric:tabular-nums}
.badge{display:inline-block;padding:1px 8px;border-radius:10px;font-size:12.5px;font-weight:600;
white-space:nowrap}
.ok{background:#d8f3dc;color:#1b5e20}.part{background:#fff1c2;color:#7a5a00}
.no{background:#fde2e1;color:#9b1c1c}
.skip{background:#eee;color:#555}.err{background:#9b1c1c;color:#fff}.meas{background:#e3ecfa;color:#1d3f73}
.meta{color:#666;font-size:13px} .plot{min-height:200px} details{margin:6px 0}
.why{color:#444;font-size:14px} code{font-size:13px;background:#f4f4f4;padding:0 3px}
#js-errors:empty{display:none} #js-errors{background:#fde2e1;padding:8px;white-space:pre-wrap}
.warn{background:#fff1c2;border:1px solid #e0c060;padding:8px 12px;margin:10px 0}
"""

# runs before anything else: any script error, rejected promise or console.error is recorded in the
# page (#js-errors, data-errors) as well as in the browser's console
_ERRORS_JS = """
window.__adaptlabErrors = [];
(function () {
  function note(msg) { window.__adaptlabErrors.push(String(msg)); }
  window.addEventListener('error', function (e) { note('error: ' + e.message); });
  window.addEventListener('unhandledrejection', function (e) { note('rejection: ' + e.reason); });
  var orig = console.error;
  console.error = function () { note('console.error: ' + Array.prototype.join.call(arguments, ' '));
    return orig.apply(console, arguments); };
})();
"""

_RENDER_JS = """
(function () {
  var status = document.getElementById('js-status');
  var specs = document.querySelectorAll('script[type="application/json"][data-plot]');
  var config = {responsive: true, displaylogo: false, scrollZoom: false};
  var jobs = [];
  function done() {
    var errs = window.__adaptlabErrors;
    status.setAttribute('data-errors', String(errs.length));
    document.getElementById('js-errors').textContent = errs.join('\\n');
  }
  try {
    specs.forEach(function (s) {
      var fig = JSON.parse(s.textContent);
      jobs.push(Plotly.newPlot(s.getAttribute('data-plot'), fig.data, fig.layout, config));
    });
  } catch (e) { window.__adaptlabErrors.push('render: ' + e); }
  Promise.all(jobs).then(function () {
    var drawn = Array.prototype.filter.call(document.querySelectorAll('div.plot'),
      function (d) { return d.querySelector('svg.main-svg') !== null; });
    status.setAttribute('data-rendered', String(drawn.length));
    done();
  }, function (e) { window.__adaptlabErrors.push('render: ' + e); done(); });
})();
"""


def _section_html(s: Section, fig_id: str | None) -> str:
    parts = [f"<section id='{_esc(s.anchor)}'><h2>{_esc(s.seed.split(' ')[0].capitalize())} "
             f"{_esc(s.figure)}: {_esc(s.title)} {_badge(s.verdict)}</h2>"]
    if s.claim:
        parts.append(f"<blockquote>“{_esc(s.claim)}”<div "
                     f"class='meta'>{_esc(s.seed)}{', ' + _esc(s.source) if s.source else ''} (our "
                     "translation)</div></blockquote>")
    if s.reason:
        parts.append(f"<p class='why'><b>Verdict:</b> {_badge(s.verdict)} {_esc(s.reason)}</p>")
    if s.measure:
        parts.append(f"<p class='why'><b>How it is measured:</b> {_esc(s.measure)}</p>")
    if s.measured:
        rows = "".join(f"<tr><td>{_esc(q)}</td><td>{_esc(sig_text(m))}</td><td>{_esc(sig_text(e))}</td></tr>"
                       for q, m, e in s.measured)
        parts.append("<table class='num'><tr><th>quantity</th><th>measured</th><th>seed says / "
                     f"ideal</th></tr>{rows}</table>")
    if s.experiments:
        parts.append("<p class='meta'>Runs: " + "; ".join(f"<code>{_esc(e)}</code>" for e in s.experiments)
                     + (f" ({s.seconds:.1f} s)" if s.seconds else "") + "</p>")
    if fig_id is not None:
        parts.append(f"<div class='plot' id='{fig_id}'></div>")
    parts.extend(_step_html(tab) for tab in s.steps)
    if s.notes:
        parts.append(f"<p class='why'>{_esc(s.notes)}</p>")
    parts.append("</section>")
    return "".join(parts)


def _summary_html(sections: Sequence[Section]) -> str:
    rows = "".join(
        f"<tr><td><a href='#{_esc(s.anchor)}'>{_esc(s.seed.split(' ')[0])} {_esc(s.figure)}</a></td>"
        f"<td>{_esc(s.title)}</td><td>{_esc(sig_text(s.headline))}</td><td>{_badge(s.verdict)}</td></tr>"
        for s in sections)
    counts = {v: sum(1 for s in sections if s.verdict == v) for v in VERDICTS}
    tally = ", ".join(f"{n} {v}" for v, n in counts.items() if n)
    return (f"<p>{_esc(tally)}.</p><table><tr><th>figure</th><th>what</th><th>measured</th>"
            f"<th>verdict</th></tr>{rows}</table>")


def page(title: str, sections: Sequence[Section], intro: str = "", warnings: Sequence[str] = (),
         generated: str | None = None) -> str:
    """The whole HTML page: summary table, one section per figure, plotly.js bundled once."""
    from plotly.offline import get_plotlyjs

    when = generated or _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    body, specs = [], []
    for i, s in enumerate(sections):
        fig_id = f"fig-{i}" if s.plot is not None and s.plot.panels else None
        body.append(_section_html(s, fig_id))
        if fig_id is not None and s.plot is not None:
            spec = json.dumps(figure_spec(s.plot), separators=(",", ":"), ensure_ascii=False)
            spec = spec.replace("</", "<\\/")  # a string in it cannot close the script element
            specs.append(f"<script type='application/json' data-plot='{fig_id}'>{spec}</script>")
    warn = "".join(f"<div class='warn'>{_esc(w)}</div>" for w in warnings)
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>{_esc(title)}</title><script>{_ERRORS_JS}</script><style>{_CSS}</style>"
        f"<script>{get_plotlyjs()}</script></head><body>"
        f"<h1>{_esc(title)}</h1><p class='meta'>adaptlab, generated {_esc(when)}. Plots: drag to zoom, "
        "double-click to reset, hover for values; everything is in this one file.</p>"
        f"{warn}{intro}{_summary_html(sections)}{''.join(body)}"
        "<pre id='js-errors'></pre><div id='js-status' data-rendered='0' data-errors='0' "
        f"data-figures='{len(specs)}'></div>{''.join(specs)}<script>{_RENDER_JS}</script></body></html>")


# ---------------------------------------------------------------------------------------- one run

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class McapCheck:
    """What a sequential read of an MCAP file found (``problem`` set: unusable)."""

    size: int = 0
    complete: bool = False  # the footer and closing magic were read
    end_byte: int = 0  # where the last complete record ends
    messages: int = 0
    last_k: int | None = None
    last_t: float | None = None
    problem: str | None = None
    cause: str = ""


def check_mcap(path: Path) -> McapCheck:
    """Read ``path`` as services/logger/mcap_io.read_mcap does (sequentially, complete chunks
    only) and say whether it is an MCAP file, whether it is complete and, if not, where it ends."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    chk = McapCheck()
    try:
        chk.size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
            if not head:
                chk.problem = "is empty (0 bytes), not an MCAP log"
                return chk
            if head != MCAP_MAGIC:
                chk.problem = f"is not an MCAP file (it starts with {head[:8]!r}, not the MCAP magic)"
                return chk
            f.seek(0)
            try:
                for rec in StreamReader(f).records:
                    chk.end_byte = f.tell()
                    if isinstance(rec, Message):
                        chk.messages += 1
                        try:
                            m = json.loads(rec.data)
                        except ValueError:
                            continue
                        if isinstance(m, dict) and isinstance(m.get("k"), int):
                            chk.last_k = m["k"]
                            chk.last_t = m.get("t") if isinstance(m.get("t"), (int, float)) else chk.last_t
                chk.complete = True  # the reader stops only after the footer and the closing magic
            except Exception as exc:  # a damaged tail can fail in the reader or the decompressor
                chk.cause = type(exc).__name__
    except IsADirectoryError:
        chk.problem = "is a directory, not an MCAP log"
    except FileNotFoundError:
        chk.problem = "does not exist"
    except OSError as exc:
        chk.problem = f"cannot be read: {exc.strerror or exc}"
    if chk.problem is None and chk.messages == 0:
        chk.problem = ("has no complete message" + (f" (it ends after byte {chk.end_byte} of {chk.size})"
                                                    if not chk.complete else ""))
    return chk


def truncation_note(path: Path, chk: McapCheck) -> str:
    where = f"tick k = {chk.last_k}" if chk.last_k is not None else "its last complete message"
    if chk.last_t is not None:
        where += f", t = {chk.last_t:.6g} s"
    return (f"{path} is truncated: its complete data ends at byte {chk.end_byte} of {chk.size} ({where}); "
            "the rest is lost (no closing summary: the logger stopped mid-chunk)")


def log_theta_star(log: Mapping[str, list[dict[str, Any]]], loop: str, a: Arrays) -> None:
    """Add θ1*, θ2* to ``a`` when the plant's truth has a, b and y_m is a first-order model's."""
    if "ym" not in a or "r" not in a or "theta1" not in a:
        return
    t = a["t"][np.isfinite(a["t"])]
    if t.size < 3:
        return
    ts = float(np.median(np.diff(t)))
    fit = fit_reference_model(ts, a["r"], a["ym"])
    truth = log.get(f"adaptlab/{loop}/plant/truth", [])
    if fit is None or not truth:
        return
    index = {int(k): i for i, k in enumerate(a["k"])}
    pa, pb = np.full(a["k"].size, np.nan), np.full(a["k"].size, np.nan)
    for m in truth:
        i = index.get(m.get("k")) if isinstance(m.get("k"), int) else None
        if i is not None and isinstance(m.get("a"), (int, float)) and isinstance(m.get("b"), (int, float)):
            pa[i], pb[i] = m["a"], m["b"]
    if not np.isfinite(pb).any():
        return
    a["theta1_star"], a["theta2_star"] = theta_star(forward_fill(pa), forward_fill(pb), *fit)
    a["_am_bm"] = np.array(fit)


def _start_from(y: np.ndarray, r: np.ndarray) -> float | None:
    """Where the loop starts when that is away from the first reference (a run from rest under a
    step counts that start as a step, as services/offline/summary.py does); else None."""
    fy, fr = y[np.isfinite(y)], r[np.isfinite(r)]
    if not fy.size or not fr.size:
        return None
    return float(fy[0]) if abs(fy[0] - fr[0]) > 0.01 * max(float(np.max(np.abs(fr))), 1e-12) else None


def run_sections(path: Path, log: Mapping[str, list[dict[str, Any]]] | None = None,
                 only_loop: str | None = None) -> list[Section]:
    """One section per loop of a logged run: summary numbers, θ against θ*, plateaus, step metrics,
    message counts and missing ticks, and the plot."""
    from services.logger.mcap_io import read_mcap
    from services.offline.runs import loop_arrays, loops
    from services.offline.summary import summarize

    log = read_mcap(path) if log is None else log
    out = []
    for loop in [only_loop] if only_loop else loops(log):
        a = loop_arrays(dict(log), loop=loop)
        summ = summarize(path, loop=loop)
        log_theta_star(log, loop, a)
        rows: list[tuple[str, str, str]] = [("ticks", str(summ["n_ticks"]), ""),
                                            ("duration [s]", fmt(summ["duration_s"]), "")]
        err = "y - y_m"
        if "y" in a and "ym" in a:
            rows += [("IAE of y - y_m [V·s]", fmt(iae(a["t"], a["y"], a["ym"])), ""),
                     ("ISE of y - y_m [V²·s]", fmt(ise(a["t"], a["y"], a["ym"])), "")]
        elif "y" in a and "r" in a:
            err = "r - y"
            rows += [("IAE of r - y [V·s]", fmt(iae(a["t"], a["y"], forward_fill(a["r"]))), ""),
                     ("ISE of r - y [V²·s]", fmt(ise(a["t"], a["y"], forward_fill(a["r"]))), "")]
        rows += [("max overshoot of y [%]", fmt(summ["overshoot_y_pct"]), ""),
                 ("max 2 % settling time of y [s]", fmt(summ["settling_y_s"]), "")]
        for name, (val) in summ["final"].items():
            ideal = ""
            star = a.get(f"{name}_star")
            if star is not None:
                fin = star[np.isfinite(star)]
                ideal = f"{fmt(fin[-1] if fin.size else None)} (θ* of eq. 8)"
            rows.append((f"final {name}", fmt(val), ideal))
        if "_am_bm" in a:
            am, bm = a.pop("_am_bm")
            rows.append(("reference model (fitted from r, y_m)", f"a_m = {am:.6g}, b_m = {bm:.6g}", ""))
        for p in summ["plateaus"] if "bhat" in a else []:
            rows.append((f"plateau {fmt(p['t_start'])}-{fmt(p['t_end'])} s, r = {fmt(p['r'])}: mean r "
                         "- y over its tail", fmt(p["e_ss"]), ""))
        if summ.get("diverged"):
            rows.insert(0, ("diverged", headline(summ["diverged"]).removeprefix("diverged "), ""))
        missing = {k: g["missing"] for k, g in summ["gaps"].items() if g.get("missing")}
        rows.append(("topics / messages", f"{len(summ['counts'])} / {sum(summ['counts'].values())}", ""))
        rows.append(("ticks missing", ", ".join(f"{k}: {v}" for k, v in missing.items()) or "none", ""))
        steps = ([step_table(f"y of loop {loop}", a, initial_from=_start_from(a["y"], a["r"]))]
                 if "r" in a and "y" in a else [])
        if steps:
            steps[0].error, steps[0].open = err, True
        out.append(Section(anchor=f"loop-{loop}", seed="run", figure=f"loop {loop}",
                           title=f"{path.name}", measured=rows,
                           headline=(headline(summ["diverged"]) if summ.get("diverged") else
                                     next((f"IAE {m}" for q, m, _ in rows if q.startswith("IAE")), "")),
                           verdict=MEASURED, reason="a logged run: no seed claim is attached to it",
                           experiments=[str(path)], plot=loop_plot(a), steps=steps))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="adaptlab report", description="One self-contained HTML report "
                                                                    "(numbers, step metrics, interactive "
                                                                    "plots) of a logged run.")
    p.add_argument("mcap", metavar="RUN.mcap")
    p.add_argument("-o", "--out", metavar="R.html", help="the page to write (default: RUN.html)")
    p.add_argument("--loop", help="only this loop of the file (default: every loop in it)")
    args = p.parse_args(argv)
    path = Path(args.mcap)
    out = Path(args.out) if args.out else path.with_suffix(".html")
    chk = check_mcap(path)
    if chk.problem is not None:
        print(f"adaptlab report: {path} {chk.problem}", file=sys.stderr)
        return 2
    from services.logger.mcap_io import read_mcap
    from services.offline.runs import loops

    try:
        log = read_mcap(path)
    except Exception as exc:  # damage the sequential check did not see: still one line, exit 2
        print(f"adaptlab report: {path} cannot be read as an MCAP log ({type(exc).__name__}: {exc})",
              file=sys.stderr)
        return 2
    names = loops(log)
    if not names:
        print(f"adaptlab report: {path} has no adaptlab/<loop>/... topics", file=sys.stderr)
        return 2
    if args.loop is not None and args.loop not in names:
        print(f"adaptlab report: {path} has no loop {args.loop!r} (it has {', '.join(names)})",
              file=sys.stderr)
        return 2
    from services.offline.diverged import divergence

    warnings = [] if chk.complete else [truncation_note(path, chk)]
    bad = [f"loop {lp}: {headline(d)}" for lp in ([args.loop] if args.loop else names)
           if (d := divergence(log, lp)) is not None]
    text = page(f"adaptlab run report: {path.name}", run_sections(path, log, args.loop),
                warnings=bad + warnings)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        print(f"adaptlab report: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(out)
    for line in bad:
        print(f"adaptlab report: {line}", file=sys.stderr)
    if warnings:  # the page is written and says where the data ends; the input was still damaged
        print(f"adaptlab report: {warnings[0]}; wrote {out} from the complete part", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
