"""CSV export equals what was written; plots show the logged signals (each line's data, the axis
labels, the legend entries) and tolerate missing topics."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from services.logger.export import csv_name, export_csv
from services.logger.mcap_io import McapLog
from services.offline.plot import plot_compare, plot_run

B = "adaptlab/l1/"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path: Path) -> bool:
    return path.read_bytes()[:8] == PNG_MAGIC


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[Figure]:
    """The Figures the plot functions save, in order (each still written to its PNG)."""
    saved: list[Figure] = []
    real = Figure.savefig

    def savefig(self: Figure, *args: object, **kwargs: object) -> None:
        saved.append(self)
        real(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return saved


def _lines(ax: Axes) -> dict[str, Line2D]:
    """An axis's lines by label, checked to be the legend's entries in drawing order."""
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    legend = ax.get_legend()
    assert legend is not None and [t.get_text() for t in legend.get_texts()] == list(lines)
    return lines


def _data(ln: Line2D) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)


def test_export_csv_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    y_msgs = [
        {"k": 0, "t": 0.0, "y": 0.1},
        {"k": 1, "t": 0.01, "y": math.nan, "note": 'a,"quoted"\nline'},  # new field later
        {"k": 2, "y": 1 / 3},  # t missing
    ]
    st = {"k": 0, "theta1": 1e-300, "ok": True, "d": {"a": [1, 2]}, "l": [0.5]}
    with McapLog(p) as log:
        for i, m in enumerate(y_msgs):
            log.write(B + "plant/y", m, i)
        log.write(B + "controller/mit/state", st, 5)
        log.write(B + "rejects/plant", {"bad_type": 3, "too_big": 1}, 6)
    paths = export_csv(p, tmp_path / "csv")
    assert [x.name for x in paths] == [
        "adaptlab__l1__plant__y.csv",
        "adaptlab__l1__controller__mit__state.csv",
        "adaptlab__l1__rejects__plant.csv",
    ]
    with open(paths[0], newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["k", "t", "y", "note"]  # union, first-seen order
    assert rows[1] == ["0", "0.0", "0.1", ""]
    assert rows[2][:3] == ["1", "0.01", ""] and rows[2][3] == 'a,"quoted"\nline'
    assert int(rows[3][0]) == 2 and rows[3][1] == "" and float(rows[3][2]) == 1 / 3  # exact
    with open(paths[1], newline="") as f:
        hdr, row = list(csv.reader(f))
    rec = dict(zip(hdr, row, strict=True))
    assert float(rec["theta1"]) == 1e-300 and rec["ok"] == "true"
    assert json.loads(rec["d"]) == {"a": [1, 2]} and json.loads(rec["l"]) == [0.5]
    with open(paths[2], newline="") as f:
        assert list(csv.reader(f)) == [["bad_type", "too_big"], ["3", "1"]]


def test_csv_name_is_a_plain_file_name() -> None:
    assert csv_name("adaptlab/l1/plant/y") == "adaptlab__l1__plant__y.csv"
    assert "/" not in csv_name("_malformed/adaptlab/x y/*") and " " not in csv_name("a b")


def _signals(n: int = 300, speed: float = 1.0) -> dict[str, list[float]]:
    """What _write_run logs, per tick: a ±1 square r, y approaching it at rate ``speed``."""
    sig: dict[str, list[float]] = {name: [] for name in ("t", "r", "y", "theta1", "bhat")}
    for k in range(n):
        t = 0.01 * k
        r = 1.0 if k < n // 2 else -1.0
        for name, v in (("t", t), ("r", r), ("y", r * (1 - math.exp(-speed * t))),
                        ("theta1", speed * (1 - 1 / (k + 1))), ("bhat", 2.0 - 1 / (k + 1))):
            sig[name].append(v)
    return sig


def _write_run(p: Path, *, precomp: bool = False, n: int = 300, speed: float = 1.0) -> None:
    sig = _signals(n, speed)
    with McapLog(p) as log:
        for k in range(n):
            t, r = sig["t"][k], sig["r"][k]
            log.write(B + "plant/y", {"k": k, "t": t, "y": sig["y"][k]}, k)
            log.write(B + "reference/r", {"k": k, "t": t, "r": r}, k)
            log.write(B + "controller/mit/u", {"k": k, "t": t, "u": r, "controller": "mit",
                                      "epoch": 0}, k)
            log.write(B + "plant/applied", {"k": k, "t": t, "u": -r, "source": "mit"}, k)
            st = {"k": k, "t": t, "u": r, "theta1": sig["theta1"][k], "theta2": 0.2, "ym": r / 2,
                  "e": 0.0, "clamps": 0}
            log.write(B + "controller/mit/state", st, k)
            if precomp:
                pc = {"k": k, "t": t, "rf": r, "bhat": sig["bhat"][k], "e": 0.0}
                log.write(B + "precomp/pc/state", pc, k)
                if k % 100 == 0:  # the truth is published on change: held until the next one
                    log.write(B + "plant/truth", {"k": k, "t": t, "a": 1.0, "b": 2.0,
                                                  "static_gain": 2.0 + k / 100}, k)


def _shows(lines: dict[str, Line2D], label: str, x: list[float], y: list[float]) -> None:
    xs, ys = _data(lines[label])
    assert np.array_equal(xs, x) and np.array_equal(ys, y), label


def test_plot_run_shows_the_logged_signals_and_skips_absent_panels(tmp_path: Path,
                                                                   figures: list[Figure]) -> None:
    full = tmp_path / "full.mcap"
    _write_run(full, precomp=True)
    sig = _signals()
    t, r = sig["t"], sig["r"]
    out = plot_run(full, tmp_path / "figs" / "full.png", title="MRAC γ=1")
    assert _is_png(out)
    (fig,) = figures
    assert fig.get_suptitle() == "MRAC γ=1"
    axes = fig.axes
    assert [ax.get_ylabel() for ax in axes] == [
        "output [V]", "control $u$ [V]", r"parameters $\theta$ [-]", "static gain [V/V]"]
    assert axes[-1].get_xlabel() == "time $t$ [s]"
    out_l, ctl_l, par_l, gain_l = (_lines(ax) for ax in axes)
    assert list(out_l) == ["reference $r$", "reference model $y_m$", "plant output $y$"]
    _shows(out_l, "reference $r$", t, r)
    assert out_l["reference $r$"].get_drawstyle() == "steps-post"  # held between ticks
    _shows(out_l, "reference model $y_m$", t, [v / 2 for v in r])
    _shows(out_l, "plant output $y$", t, sig["y"])
    assert list(ctl_l) == ["commanded $u$", "applied $u$"]
    _shows(ctl_l, "commanded $u$", t, r)
    _shows(ctl_l, "applied $u$", t, [-v for v in r])
    assert list(par_l) == [r"$\theta_1$", r"$\theta_2$"]
    _shows(par_l, r"$\theta_1$", t, sig["theta1"])
    _shows(par_l, r"$\theta_2$", t, [0.2] * len(t))
    # no controller dc_gain in this log, so no b* of the loop: the estimate and the plant's gain
    assert list(gain_l) == [r"estimate $\hat b$", "plant static gain"]
    _shows(gain_l, r"estimate $\hat b$", t, sig["bhat"])
    _shows(gain_l, "plant static gain", t, [2.0 + k // 100 for k in range(len(t))])

    only_y = tmp_path / "y.mcap"
    with McapLog(only_y) as log:
        for k in range(50):
            log.write(B + "plant/y", {"k": k, "t": 0.01 * k, "y": float(k)}, k)
    assert _is_png(plot_run(only_y, tmp_path / "y.png"))
    (ax,) = figures[1].axes
    assert figures[1].get_suptitle() == "y" and ax.get_ylabel() == "output [V]"
    lines = _lines(ax)
    assert list(lines) == ["plant output $y$"]
    _shows(lines, "plant output $y$", [0.01 * k for k in range(50)], [float(k) for k in range(50)])

    no_loop = tmp_path / "status.mcap"
    with McapLog(no_loop) as log:  # nothing plottable: still a (placeholder) PNG
        log.write(B + "run/status", {"state": "idle", "k": 0}, 0)
        log.write("other/key", {"x": 1}, 1)
    assert _is_png(plot_run(no_loop, tmp_path / "none.png"))
    (ax,) = figures[2].axes
    assert not ax.get_lines() and not ax.axison
    assert [tx.get_text() for tx in ax.texts] == ["no plottable loop topics in this log"]


def test_plot_compare_overlays_each_run(tmp_path: Path, figures: list[Figure]) -> None:
    runs = [tmp_path / "g1.mcap", tmp_path / "g2.mcap"]
    _write_run(runs[0])
    _write_run(runs[1], precomp=True, speed=2.0)
    s1, s2 = _signals(), _signals(speed=2.0)
    t = s1["t"]
    assert _is_png(plot_compare(runs, ["γ=1", "γ=2"], tmp_path / "cmp.png"))
    (fig,) = figures
    assert fig.get_suptitle() == "run comparison"
    ax_y, ax_p = fig.axes
    assert (ax_y.get_ylabel(), ax_p.get_ylabel()) == ("output [V]", "parameters [-]")
    assert ax_p.get_xlabel() == "time $t$ [s]"
    ys = _lines(ax_y)
    # r and y_m once (the first run's), then y of every run
    assert list(ys) == ["reference $r$", "$y_m$", "$y$ γ=1", "$y$ γ=2"]
    _shows(ys, "reference $r$", t, s1["r"])
    _shows(ys, "$y_m$", t, [v / 2 for v in s1["r"]])
    _shows(ys, "$y$ γ=1", t, s1["y"])
    _shows(ys, "$y$ γ=2", t, s2["y"])
    ps = _lines(ax_p)
    # θ of each run (solid θ1, dashed θ2) even where a run also has a b̂
    assert list(ps) == [r"$\theta_1$ γ=1", r"$\theta_2$ γ=1", r"$\theta_1$ γ=2", r"$\theta_2$ γ=2"]
    _shows(ps, r"$\theta_1$ γ=1", t, s1["theta1"])
    _shows(ps, r"$\theta_1$ γ=2", t, s2["theta1"])
    _shows(ps, r"$\theta_2$ γ=2", t, [0.2] * len(t))
    assert [ps[f"$\\theta_{i}$ γ=1"].get_linestyle() for i in (1, 2)] == ["-", "--"]
    # one colour per run, shared by its y and its θ
    for run in ("γ=1", "γ=2"):
        colours = {ys[f"$y$ {run}"].get_color(), ps[rf"$\theta_1$ {run}"].get_color(),
                   ps[rf"$\theta_2$ {run}"].get_color()}
        assert len(colours) == 1, run
    assert ys["$y$ γ=1"].get_color() != ys["$y$ γ=2"].get_color()

    plot_compare(runs, None, tmp_path / "cmp2.png")  # labels default to the file names
    assert [ln.get_label() for ln in figures[1].axes[0].get_lines()][2:] == ["$y$ g1", "$y$ g2"]
    with pytest.raises(ValueError):
        plot_compare(runs, ["only one"], tmp_path / "bad.png")


def test_plot_run_draws_theta_star_where_it_is_known(tmp_path: Path, figures: list[Figure]) -> None:
    """An MRAC run: dashed θ1* = b_m/b and θ2* = (a_m - a)/b (paper eq. 8) beside θ, moving with
    the plant's b when it changes; the synthetic run above (y_m = r/2, no model) draws none."""
    from services.core.experiment import load
    from services.offline.simulate import simulate_to_mcap

    exp = load(Path(__file__).resolve().parents[1] / "experiments" / "mrac_demo.toml",
               {"loop.duration": 4.0, "plant.events": [{"t": 2.0, "set": {"b": 2.02}}]})
    run = tmp_path / "mrac.mcap"
    simulate_to_mcap(exp, run)
    plot_run(run, tmp_path / "mrac.png")
    (fig,) = figures
    par = _lines(next(ax for ax in fig.axes if ax.get_ylabel() == r"parameters $\theta$ [-]"))
    assert list(par) == [r"$\theta_1$", r"$\theta_2$", r"$\theta_1^* = b_m/b$", r"$\theta_2^* = (a_m - a)/b$"]
    x, th1 = _data(par[r"$\theta_1^* = b_m/b$"])
    _, th2 = _data(par[r"$\theta_2^* = (a_m - a)/b$"])
    assert th1[x < 1.99] == pytest.approx(1.0, rel=1e-6) and th1[x > 2.01] == pytest.approx(0.5, rel=1e-6)
    assert th2 == pytest.approx(0.0, abs=1e-6)  # a_m = a
    assert par[r"$\theta_1^* = b_m/b$"].get_linestyle() == "--"
