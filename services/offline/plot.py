"""Run plots in the style of the paper's Figs. 12-15 (output, control, parameters).

Uses matplotlib's object API with the Agg canvas, not pyplot: no global backend switch and
no shared figure state, so it is safe inside the CLI or a service process.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from services.offline.runs import loop_arrays, loops

# panel -> [(array name, label, style kwargs)]; a panel is drawn when any series has data
_PANELS: list[tuple[str, list[tuple[str, str, dict]]]] = [
    ("output [V]", [
        ("r", "reference $r$", {"color": "0.5", "drawstyle": "steps-post", "lw": 1.0}),
        ("ym", "reference model $y_m$", {"color": "C1", "ls": "--"}),
        ("y", "plant output $y$", {"color": "C0"}),
    ]),
    ("control $u$ [V]", [
        ("u", "commanded $u$", {"color": "C2"}),
        ("u_applied", "applied $u$", {"color": "C3", "ls": ":"}),
    ]),
    (r"parameters $\theta$ [-]", [
        ("theta1", r"$\theta_1$", {"color": "C4"}),
        ("theta2", r"$\theta_2$", {"color": "C5"}),
        # the ideal values where they are known (report.log_theta_star: the plant's a, b and a
        # first-order reference model fitted to y_m; paper eq. 8)
        ("theta1_star", r"$\theta_1^* = b_m/b$", {"color": "C4", "ls": "--", "lw": 1.0}),
        ("theta2_star", r"$\theta_2^* = (a_m - a)/b$", {"color": "C5", "ls": "--", "lw": 1.0}),
    ]),
    ("static gain [V/V]", [
        ("bhat", r"estimate $\hat b$", {"color": "C6"}),
        ("bstar", r"true $b^*$ of the loop", {"color": "k", "ls": "--"}),
        ("static_gain", "plant static gain", {"color": "0.4", "ls": ":"}),
    ]),
]


def _has(a: dict[str, np.ndarray], name: str) -> bool:
    return name in a and bool(np.isfinite(a[name]).any())


def _time_axis(a: dict[str, np.ndarray]) -> tuple[np.ndarray, str]:
    if np.isfinite(a["t"]).any():
        return a["t"], "time $t$ [s]"
    return a["k"].astype(float), "tick $k$"


def _line(ax: Axes, x: np.ndarray, v: np.ndarray, **kw: object) -> None:
    ok = np.isfinite(x) & np.isfinite(v)  # draw only real samples so sparse topics still show
    ax.plot(x[ok], v[ok], **kw)  # type: ignore[arg-type]


def _save(fig: Figure, out_png: str | Path) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(out, format="png", dpi=120)
    return out


def plot_run(mcap_path: str | Path, out_png: str | Path, title: str | None = None) -> Path:
    """Stacked panels of one run: output (y, y_m, r), control u, θ1/θ2 with θ* where it is known,
    b̂ vs b*.

    Panels whose topics are absent are skipped; an empty log gives a figure saying so.
    Returns the PNG path.
    """
    from services.logger.mcap_io import read_mcap
    from services.offline.report import log_theta_star

    log = read_mcap(mcap_path)
    names = loops(log)
    a = loop_arrays(log)
    if names:
        log_theta_star(log, names[0], a)
    x, xlabel = _time_axis(a)
    panels = [(yl, [s for s in series if _has(a, s[0])]) for yl, series in _PANELS]
    # the truth alone is no panel: b* matters next to an estimate b̂
    panels = [(yl, s) for yl, s in panels if s and (yl != _PANELS[3][0] or _has(a, "bhat"))]
    fig = Figure(figsize=(9, 1.2 + 2.3 * max(1, len(panels))), layout="constrained")
    fig.suptitle(title if title is not None else Path(mcap_path).stem)
    if not panels:
        ax = fig.add_subplot()
        ax.text(0.5, 0.5, "no plottable loop topics in this log", ha="center", va="center")
        ax.set_axis_off()
        return _save(fig, out_png)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (ylabel, series) in zip(axes, panels, strict=True):
        for name, label, style in series:
            _line(ax, x, a[name], label=label, **{"lw": 1.4, **style})
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel(xlabel)
    return _save(fig, out_png)


def plot_compare(
    mcap_paths: Sequence[str | Path],
    labels: Sequence[str] | None,
    out_png: str | Path,
    title: str | None = None,
) -> Path:
    """Overlay several runs (e.g. a gamma sweep): y per run over r and y_m of the first run,
    and θ1 (solid) / θ2 (dashed) per run, or b̂ for runs without θ. Returns the PNG path."""
    if labels is None:
        labels = [Path(p).stem for p in mcap_paths]
    if len(labels) != len(mcap_paths):
        raise ValueError(f"{len(mcap_paths)} runs but {len(labels)} labels")
    fig = Figure(figsize=(9, 6.5), layout="constrained")
    fig.suptitle(title or "run comparison")
    ax_y, ax_p = fig.subplots(2, 1, sharex=True)
    xlabel = "time $t$ [s]"
    for i, (path, label) in enumerate(zip(mcap_paths, labels, strict=True)):
        a = loop_arrays(path)
        x, xlabel = _time_axis(a)
        color = f"C{i % 10}"
        if i == 0:  # reference and model are common to a sweep: draw them once
            if _has(a, "r"):
                _line(ax_y, x, a["r"], color="0.5", drawstyle="steps-post", lw=1.0,
                      label="reference $r$")
            if _has(a, "ym"):
                _line(ax_y, x, a["ym"], color="k", ls="--", lw=1.0, label="$y_m$")
        if _has(a, "y"):
            _line(ax_y, x, a["y"], color=color, lw=1.3, label=f"$y$ {label}")
        if _has(a, "theta1") or _has(a, "theta2"):
            for name, ls, sym in (("theta1", "-", r"\theta_1"), ("theta2", "--", r"\theta_2")):
                if _has(a, name):
                    _line(ax_p, x, a[name], color=color, ls=ls, lw=1.3, label=f"${sym}$ {label}")
        elif _has(a, "bhat"):
            _line(ax_p, x, a["bhat"], color=color, lw=1.3, label=rf"$\hat b$ {label}")
    ax_y.set_ylabel("output [V]")
    ax_p.set_ylabel("parameters [-]")
    ax_p.set_xlabel(xlabel)
    for ax in (ax_y, ax_p):
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize="small", ncol=2)
    return _save(fig, out_png)
