"""``adaptlab reproduce``: every experiment that reproduces a seed's figure, table or claim, one page.

The registry below (``registry()``) holds, per figure / table / claim of the two seeds, the
experiment file(s) that reproduce it, the seed's own words (in English, with the figure or equation
number), how the number is measured (services/offline/metrics.py, services/offline/sweeps.py), and a
criterion that turns the measured number into a verdict: reproduced, partly reproduced or not
reproduced, with the reason. The seeds are the paper on MIT-rule MRAC of a DC motor on a TMS320C31
(seed 000: section IV, Figs. 10-15, and its conclusion) and the thesis on Lagrange interpolation
control and adaptive precompensation (seed 001: section 2.3.5, Ilustr. 3, 9, 10-19, 23-24, 27-29).
docs/experiments.md, docs/lagrange.md, docs/pt326.md and docs/precomp.md discuss each result.

Every run is ``services.offline.simulate.simulate`` (one process, no bus: the same numbers as a
lockstep bus run, docs/architecture.md), each experiment run once however many entries use it.
The page is services/offline/report.py's: self-contained HTML with interactive plotly plots.

CLI: ``adaptlab reproduce [--out DIR] [--only NAME,...] [--list]``; writes DIR/reproduce.html and
DIR/reproduce.json (the same numbers, for scripts).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from services.core.experiment import Experiment, ExperimentError, load
from services.offline.metrics import plateaus, step_windows
from services.offline.report import (
    ERROR,
    MEASURED,
    NOT_REPRODUCED,
    PARTLY,
    REPRODUCED,
    SKIPPED,
    Arrays,
    Panel,
    Plot,
    Section,
    StepTable,
    Trace,
    loop_plot,
    page,
    sim_arrays,
    step_table,
    theta_star,
)
from services.offline.simulate import SimResult, simulate

REPO = Path(__file__).resolve().parents[2]
EXPERIMENTS = REPO / "experiments"
PAPER = "paper (seed 000)"
THESIS = "thesis (seed 001)"


# ------------------------------------------------------------------------------------ the registry

@dataclass(frozen=True)
class Run:
    """One experiment file with overrides (dotted keys, as ``--set`` / ``load(path, overrides)``)."""

    file: str  # relative to experiments/
    overrides: tuple[tuple[str, Any], ...] = ()
    note: str = ""  # how the overrides change the file, for the page

    def describe(self) -> str:
        over = ", ".join(f"{k} = {v}" for k, v in self.overrides if k != "reference.signal")
        extra = "; ".join(x for x in (over, self.note) if x)
        return f"experiments/{self.file}" + (f" ({extra})" if extra else "")

    def key(self) -> str:
        return json.dumps([self.file, [[k, v] for k, v in self.overrides]], sort_keys=True)


@dataclass
class Outcome:
    measured: list[tuple[str, str, str]]
    headline: str
    verdict: str
    reason: str
    plot: Plot | None = None
    steps: list[StepTable] = field(default_factory=list)
    notes: str = ""
    numbers: dict[str, Any] = field(default_factory=dict)  # for reproduce.json


@dataclass(frozen=True)
class Reproduction:
    name: str  # what --only takes
    seed: str
    figure: str
    title: str
    claim: str
    source: str
    measure: str
    runs: tuple[Run, ...]
    evaluate: Callable[[Runs, Reproduction], Outcome]
    extra_runs: str = ""  # runs an evaluation makes itself (sweeps), for the page

    def with_overrides(self, **over: Any) -> Reproduction:
        """The same entry with more overrides on every run (tests shorten ``loop.duration``)."""
        runs = tuple(replace(r, overrides=r.overrides + tuple(over.items())) for r in self.runs)
        return replace(self, runs=runs)


class Runs:
    """Loads and simulates each distinct run once; reports progress on stderr."""

    def __init__(self, progress: Callable[[str], None] | None = None) -> None:
        self._exp: dict[str, Experiment] = {}
        self._res: dict[str, SimResult] = {}
        self.progress = progress or (lambda msg: None)

    def exp(self, run: Run) -> Experiment:
        key = run.key()
        if key not in self._exp:
            self._exp[key] = load(EXPERIMENTS / run.file, dict(run.overrides))
        return self._exp[key]

    def sim(self, run: Run) -> SimResult:
        key = run.key()
        if key not in self._res:
            exp = self.exp(run)
            t0 = time.perf_counter()
            self._res[key] = simulate(exp)
            self.progress(f"  simulated {run.describe()}: {exp.ticks} ticks in "
                          f"{time.perf_counter() - t0:.2f} s")
        return self._res[key]

    def arrays(self, run: Run) -> Arrays:
        """``sim_arrays`` plus θ1*, θ2* for a float64 MRAC on a first-order plant (paper eq. 8)."""
        a = sim_arrays(self.sim(run))
        spec = self.exp(run).controller
        if spec.algorithm == "mrac" and spec.arith == "float64" and "a" in a and "b" in a:
            from services.algorithms.controllers.mrac import MracParams
            p = MracParams(ts=self.exp(run).ts, **{k: v for k, v in spec.params.items()
                                                   if k in ("am", "bm")})
            a["theta1_star"], a["theta2_star"] = theta_star(a["a"], a["b"], p.am, p.bm)
        return a


# ------------------------------------------------------------------------------------ helpers

def _sq(high: float) -> tuple[tuple[str, Any], ...]:
    """Override: the files' 0/high square of period 20 s."""
    return (("reference.signal", [{"kind": "square", "low": 0.0, "high": high, "period": 20.0}]),)


SLOW, GOOD, OSC = Run("mrac_gamma_slow.toml"), Run("mrac_gamma_good.toml"), Run("mrac_gamma_oscillatory.toml")
BM15, TAU24, TAU04 = Run("mrac_bm_1p5b.toml"), Run("mrac_tau_2p4.toml"), Run("mrac_tau_0p4.toml")
GOOD_10V = Run("mrac_gamma_good.toml", _sq(10.0), "a 0/10 V square instead of 0/1 V")
NORM_10V = Run("mrac_normalized.toml")
NORM_1V = Run("mrac_normalized.toml", _sq(1.0), "a 0/1 V square instead of 0/10 V")
PLAIN_10V = Run("mrac_normalized.toml", (("controller.params.normalized", False),))
PLAIN_1V = Run("mrac_normalized.toml", (("controller.params.normalized", False), *_sq(1.0)),
               "a 0/1 V square instead of 0/10 V")
C31 = Run("mrac_c31.toml", (("loop.duration", 2.0),), "2 s: the cycle count is the same every sample")
LAGRANGE = Run("lagrange_2_3_5.toml")
STATIC_GAIN = Run("pt326_static_gain.toml")
PRECOMP, UNCOMP = Run("precomp_sim.toml"), Run("precomp_sim_uncompensated.toml")
THERMAL_ON = Run("precomp_thermal.toml")
THERMAL_OFF = Run("precomp_thermal.toml", (("precomp.enabled", False),), "without the precompensator")


def mrac_numbers(ctx: Runs, run: Run) -> dict[str, float]:
    """``sweeps.metrics`` (the numbers of docs/experiments.md) plus the time θ1 first reaches 80 %
    of θ1* (inf if never) and the largest |y - y_m| over the last two steps."""
    from services.offline.sweeps import metrics

    res = ctx.sim(run)
    m = metrics(ctx.exp(run), res)
    th1, star = res.outputs["theta1"], m["theta1_ideal"]
    hit = np.flatnonzero(th1 >= 0.8 * star) if star > 0 else np.zeros(0, int)
    m["t80"] = float(res.t[hit[0]]) if hit.size else math.inf
    wins = step_windows(res.r, initial_from=0.0)
    late = wins[-2][0] if len(wins) >= 2 else 0
    m["e_late_max"] = float(np.max(np.abs(res.outputs["e"][late:])))
    m["y_move"] = float(np.max(np.abs(res.outputs["ym"])))
    return m


def _t(x: float) -> str:
    return "never" if not math.isfinite(x) else f"{x:.2f} s"


def _theta_rows(m: dict[str, float]) -> list[tuple[str, str, str]]:
    return [("θ1 at the end / θ1* = b_m/b", f"{m['theta1']:.3f}", f"{m['theta1_ideal']:.3f}"),
            ("θ2 at the end / θ2* = (a_m - a)/b", f"{m['theta2']:.3f}", f"{m['theta2_ideal']:.3f}")]


def _overlay(a: Arrays, label: str, color: str, panel: str = "output [V]",
             name: str = "y") -> tuple[str, Trace]:
    return panel, Trace(label, a["t"], a[name], color=color, width=1.0, dash="dash")


# ------------------------------------------------------------------------------------ paper

def _fig10(ctx: Runs, rep: Reproduction) -> Outcome:
    slow, good = mrac_numbers(ctx, SLOW), mrac_numbers(ctx, GOOD)
    ok = slow["t80"] > 3 * good["t80"] and slow["iae"] > 2 * good["iae"]
    a = ctx.arrays(SLOW)
    return Outcome(
        measured=[("γ [1/(V² s)] (paper: 0.3e-14 in DSP units)", "0.1", "a decade below the best"),
                  ("time for θ1 to reach 80 % of θ1*", _t(slow["t80"]), f"γ = 1: {_t(good['t80'])}"),
                  ("IAE of y - y_m over 120 s [V·s]", f"{slow['iae']:.3f}", f"γ = 1: {good['iae']:.3f}"),
                  *_theta_rows(slow)],
        headline=f"θ1 at 80 % of θ1*: {_t(slow['t80'])} (γ = 1: {_t(good['t80'])}); IAE {slow['iae']:.2f} "
                 f"vs {good['iae']:.2f} V·s",
        verdict=REPRODUCED if ok else NOT_REPRODUCED,
        reason=("the small γ adapts slowly: " if ok else "the small γ is not clearly slower: ")
        + f"θ1 reaches 80 % of its ideal {_t(slow['t80'])} into the run against {_t(good['t80'])} with γ = "
          f"1, and y lags y_m for minutes (IAE {slow['iae'] / good['iae']:.1f} times γ = 1's).",
        plot=loop_plot(a, [_overlay(ctx.arrays(GOOD), "y with γ = 1 (Fig. 12)", "#aaa")]),
        steps=[step_table("y against y_m, γ = 0.1", a)], numbers={"slow": slow, "good": good})


def _fig11(ctx: Runs, rep: Reproduction) -> Outcome:
    osc, good = mrac_numbers(ctx, OSC), mrac_numbers(ctx, GOOD)
    rings = osc["e_sign_changes"] >= 2 * good["e_sign_changes"] and osc["theta1_max"] > good["theta1_max"]
    in_y = osc["os_y_pct"] > good["os_y_pct"]
    verdict = REPRODUCED if rings and in_y else PARTLY if rings else NOT_REPRODUCED
    a = ctx.arrays(OSC)
    reason = (f"the adaptation oscillates: e changes sign {osc['e_sign_changes']} times in the first step "
              f"(γ = 1: {good['e_sign_changes']}), θ1 peaks at {osc['theta1_max']:.2f} (γ = 1: "
              f"{good['theta1_max']:.2f}) and u at {osc['u_max']:.2f} V" if rings else
              "no more ringing than with γ = 1")
    if rings and not in_y:
        reason += (f"; but y itself only wiggles (overshoot {osc['os_y_pct']:.1f} % against "
                   f"{good['os_y_pct']:.1f} % with γ = 1): this first-order emulator has none of the "
                   "motor's unmodelled dynamics and noise that make the real loop ring in y "
                   "(docs/experiments.md).")
    return Outcome(
        measured=[("γ [1/(V² s)] (paper: 30e-14 in DSP units)", "10", "a decade above the best"),
                  ("sign changes of e in the first step", str(osc["e_sign_changes"]),
                   f"γ = 1: {good['e_sign_changes']}"),
                  ("peak θ1 (θ1* = 1)", f"{osc['theta1_max']:.2f}", f"γ = 1: {good['theta1_max']:.2f}"),
                  ("peak |u| [V]", f"{osc['u_max']:.2f}", f"γ = 1: {good['u_max']:.2f}"),
                  ("overshoot of y, all steps [%]", f"{osc['os_y_pct']:.1f}",
                   f"γ = 1: {good['os_y_pct']:.1f}"),
                  *_theta_rows(osc)],
        headline=f"e rings {osc['e_sign_changes']}× in step 1 (γ = 1: {good['e_sign_changes']}×), θ1 peak "
                 f"{osc['theta1_max']:.2f}; y overshoot {osc['os_y_pct']:.1f} %",
        verdict=verdict, reason=reason, plot=loop_plot(a),
        steps=[step_table("y against y_m, γ = 10", a)], numbers={"oscillatory": osc, "good": good})


def _fig12(ctx: Runs, rep: Reproduction) -> Outcome:
    slow, good, osc = (mrac_numbers(ctx, r) for r in (SLOW, GOOD, OSC))
    off = max(abs(good["theta1"] - good["theta1_ideal"]), abs(good["theta2"] - good["theta2_ideal"]))
    theta_ok = off < 0.01
    best = good["iae"] < slow["iae"] and good["e_sign_changes"] < osc["e_sign_changes"] / 2
    ok = theta_ok and good["os_y_late_pct"] < 2.0 and best
    a = ctx.arrays(GOOD)
    return Outcome(
        measured=[("γ [1/(V² s)] = 1/u_c² for u_c = 1 V (conclusion's rule)", "1",
                   "3e-14 in DSP units, best"),
                  *_theta_rows(good),
                  ("overshoot of y: first step / last two steps [%]",
                   f"{good['os_y_pct']:.1f} / {good['os_y_late_pct']:.1f}", ""),
                  ("IAE [V·s]: γ = 0.1 / 1 / 10",
                   f"{slow['iae']:.2f} / {good['iae']:.2f} / {osc['iae']:.2f}", ""),
                  ("sign changes of e in step 1: γ = 0.1 / 1 / 10",
                   f"{slow['e_sign_changes']} / {good['e_sign_changes']} / {osc['e_sign_changes']}", "")],
        headline=f"θ → ({good['theta1']:.3f}, {good['theta2']:.3f}) vs (1, 0); late overshoot "
                 f"{good['os_y_late_pct']:.1f} %",
        verdict=REPRODUCED if ok else PARTLY if theta_ok else NOT_REPRODUCED,
        reason=(f"γ = 1/u_c² adapts to θ* within {off:.3f}, y sits on y_m after the first step (overshoot "
                f"{good['os_y_late_pct']:.1f} % later), faster than γ = 0.1 (IAE {good['iae']:.2f} vs "
                f"{slow['iae']:.2f} V·s) without γ = 10's ringing ({good['e_sign_changes']} vs "
                f"{osc['e_sign_changes']} sign changes of e). The DSP's own γ = 3e-14 converted to volts "
                "lands 5-30 times lower (docs/experiments.md, 'Signal scaling')."),
        plot=loop_plot(a), steps=[step_table("y against y_m, γ = 1", a)], numbers={"good": good})


def _c31(ctx: Runs, rep: Reproduction) -> Outcome:
    res = ctx.sim(C31)
    exp = ctx.exp(C31)
    o = res.outputs
    cycles, util = int(np.max(o["cycles"])), float(np.max(o["utilization"]))
    faults = {f: int(np.max(o[f])) for f in ("overflows", "underflows", "fix_saturations", "adc_saturated")
              if f in o}
    ok = util < 1.0 and not any(faults.values())
    a = sim_arrays(res)
    return Outcome(
        measured=[("sample period T", f"{exp.ts * 1e6:.0f} µs", "100 µs (eq. 19)"),
                  ("C31 cycles per sample (Figs. 7a, 9a, 9b: 45 instructions)", str(cycles), ""),
                  ("time per sample at 40 ns a cycle (C31-50)", f"{cycles * 0.04:.2f} µs", ""),
                  ("share of the period used", f"{100 * util:.1f} %", "must be < 100 %"),
                  *[(f"{k} (emulated arithmetic)", str(v), "0") for k, v in faults.items()]],
        headline=f"{cycles} cycles = {cycles * 0.04:.1f} µs per sample, {100 * util:.1f} % of T = 100 µs",
        verdict=REPRODUCED if ok else NOT_REPRODUCED,
        reason=(f"the listing runs on the emulated TMS320C31 at the paper's 10 kHz in {100 * util:.1f} % of "
                "each period, with no overflow or saturation of its float and integer conversions"
                if ok else f"the listing does not fit or faults: utilization {100 * util:.0f} %, {faults}")
        + " (instruction timing: docs/kernels.md).",
        plot=Plot([Panel("θ (DSP units)", [Trace("θ1", a["t"], a["theta1"], color="#9467bd"),
                                           Trace("θ2", a["t"], a["theta2"], color="#8c564b")]),
                   Panel("u [V]", [Trace("u", a["t"], a["u"], color="#2ca02c")])]),
        numbers={"cycles": cycles, "utilization": util, **faults})


def _fig13(ctx: Runs, rep: Reproduction) -> Outcome:
    m = mrac_numbers(ctx, BM15)
    theta_ok = abs(m["theta1"] - m["theta1_ideal"]) < 0.015 and abs(m["theta2"] - m["theta2_ideal"]) < 0.01
    ok = m["os_y_pct"] < 20.0 and theta_ok
    a = ctx.arrays(BM15)
    return Outcome(
        measured=[("b_m / b", f"{m['bm_over_b']:.2f}", "1.5"),
                  ("overshoot of y, all steps / last two [%]", f"{m['os_y_pct']:.1f} / "
                                                               f"{m['os_y_late_pct']:.1f}",
                   "< 20"), *_theta_rows(m),
                  ("steady y on the high plateau [V] (b_m/a_m)", f"{np.max(a['ym']):.3f}",
                   f"{m['bm'] / m['am']:.3f}")],
        headline=f"overshoot {m['os_y_pct']:.1f} % (< 20 %); θ → ({m['theta1']:.3f}, {m['theta2']:.3f}) vs "
                 "(1.5, 0)",
        verdict=REPRODUCED if ok else PARTLY if theta_ok or m["os_y_pct"] < 20 else NOT_REPRODUCED,
        reason=f"y follows the taller model with {m['os_y_pct']:.1f} % overshoot at the adaptation "
               f"transient and θ ends {abs(m['theta1'] - 1.5):.3f} from θ1* = 1.5.",
        plot=loop_plot(a), steps=[step_table("y against y_m, b_m = 1.5 b", a)], numbers=m)


BM_RATIOS = (0.1, 0.2, 0.3, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)


def _bm_range(ctx: Runs, rep: Reproduction) -> Outcome:
    from services.offline.sweeps import bm_sweep, with_controller_params

    base = ctx.exp(BM15)
    t0 = time.perf_counter()
    g1 = bm_sweep(base, BM_RATIOS)
    g3 = bm_sweep(with_controller_params(base, gamma=3.0), BM_RATIOS)
    ctx.progress(f"  swept b_m/b over {len(BM_RATIOS)} ratios at γ = 1 and 3 in "
                 f"{time.perf_counter() - t0:.2f} s")
    inside = [i for i, q in enumerate(BM_RATIOS) if 0.3 <= q <= 4.0]
    outside = [i for i, q in enumerate(BM_RATIOS) if not 0.3 <= q <= 4.0]
    worst1 = max(g1[i]["os_y_pct"] for i in inside)
    q_worst = BM_RATIOS[max(inside, key=lambda i: g1[i]["os_y_pct"])]
    worst_late = max(g1[i]["os_y_late_pct"] for i in inside)
    worst3 = max(g3[i]["os_y_pct"] for i in inside)
    holds = [BM_RATIOS[i] for i in inside if g1[i]["os_y_pct"] < 20.0]
    out_max = max(g1[i]["os_y_pct"] for i in outside)
    settles = all(r["os_y_late_pct"] < 5.0 for r in g1)
    if worst1 < 20.0:
        verdict, why = REPRODUCED, f"under 20 % over 0.3 b-4 b (at most {worst1:.1f} %)"
    elif worst_late < 20.0 or worst3 < 20.0:
        verdict = PARTLY
        why = ("with γ = 1 and θ from 0 the first step stays under 20 % only for b_m/b in "
               f"{min(holds):g}-{max(holds):g} ({worst1:.1f} % at {q_worst:g} b); once adapted (last two "
               f"steps) at most {worst_late:.1f} % over the whole range, and with γ = 3 (the same as γ = 1 "
               f"with a √3 V square) at most {worst3:.1f} %")
    else:
        verdict, why = NOT_REPRODUCED, f"over 20 % in the range ({worst1:.1f} %) even after adaptation"
    why += (f". Outside the range the overshoot is not 'very large' here (at most {out_max:.1f} %), and y "
            f"{'always' if settles else 'does not always'} reach its steady value, as the paper says.")
    q = list(BM_RATIOS)
    plot = Plot([Panel("overshoot of y [%]", [
        Trace("γ = 1, all steps (adaptation transient)", np.array(q), np.array([r["os_y_pct"] for r in g1]),
              mode="lines+markers", color="#1f77b4"),
        Trace("γ = 1, last two steps (adapted)", np.array(q), np.array([r["os_y_late_pct"] for r in g1]),
              mode="lines+markers", color="#1f77b4", dash="dash"),
        Trace("γ = 3, all steps", np.array(q), np.array([r["os_y_pct"] for r in g3]), mode="lines+markers",
              color="#d62728"),
        Trace("20 % (paper)", np.array([q[0], q[-1]]), np.array([20.0, 20.0]), color="#000", dash="dot",
              width=1.0)], log_x=True)], x_title="b_m / b")
    return Outcome(
        measured=[("max overshoot over 0.3 b-4 b, γ = 1, all steps [%]", f"{worst1:.1f} (at {q_worst:g} b)",
                   "< 20"),
                  ("the same, last two steps (adapted) [%]", f"{worst_late:.1f}", "< 20"),
                  ("max overshoot over 0.3 b-4 b, γ = 3, all steps [%]", f"{worst3:.1f}", "< 20"),
                  ("max overshoot outside the range (0.1, 0.2, 6, 8 b), γ = 1 [%]", f"{out_max:.1f}",
                   "'very large'"),
                  *[(f"b_m = {r['bm_over_b']:g} b: overshoot all / late [%], θ1 / θ1*",
                     f"{r['os_y_pct']:.1f} / {r['os_y_late_pct']:.1f}, {r['theta1']:.3f} / "
                     f"{r['theta1_ideal']:.3f}",
                     "") for r in g1]],
        headline=f"γ = 1: ≤ {worst1:.1f} % (first step), ≤ {worst_late:.1f} % adapted; γ = 3: ≤ "
                 f"{worst3:.1f} %",
        verdict=verdict, reason=why, plot=plot,
        numbers={"gamma1": g1, "gamma3": g3, "ratios": q})


def _tau(run: Run, label: str, larger: bool) -> Callable[[Runs, Reproduction], Outcome]:
    def evaluate(ctx: Runs, rep: Reproduction) -> Outcome:
        m, good = mrac_numbers(ctx, run), mrac_numbers(ctx, GOOD)
        slow_m, fast_m = mrac_numbers(ctx, TAU24), mrac_numbers(ctx, TAU04)
        order = m["os_y_pct"] < good["os_y_pct"] if larger else m["os_y_pct"] > good["os_y_pct"]
        chain = slow_m["os_y_pct"] < good["os_y_pct"] < fast_m["os_y_pct"]
        follow = m["e_late_max"] < 0.05 * m["y_move"]
        verdict = REPRODUCED if order and follow else PARTLY if order else NOT_REPRODUCED
        word = "smaller" if larger else "larger"
        reason = (f"the overshoot of y is {word} than with τ = 1.4 s ({m['os_y_pct']:.1f} % against "
                  f"{good['os_y_pct']:.1f} %)" if order
                  else f"the overshoot is not {word} than with τ = 1.4 s")
        reason += ("; over the three models it grows with the pole a_m = 1/τ: 2.4 s "
                   f"{slow_m['os_y_pct']:.1f} % < 1.4 s {good['os_y_pct']:.1f} % < 0.4 s "
                   f"{fast_m['os_y_pct']:.1f} %" if chain else
                   "; the three models are not in order")
        reason += (f". y follows y_m within {m['e_late_max']:.3f} V over the last two steps" if follow else
                   f". Following is not yet perfect after 120 s: |y - y_m| up to {m['e_late_max']:.3f} V "
                   f"over the last two steps, θ1 = {m['theta1']:.2f} of {m['theta1_ideal']:.2f} (θ2 has far "
                   "to go and the 0/1 V square excites it slowly, docs/experiments.md)")
        a = ctx.arrays(run)
        return Outcome(
            measured=[("model time constant τ = 1/a_m [s]", f"{1 / m['am']:.1f}", label),
                      ("overshoot of y, all steps [%]", f"{m['os_y_pct']:.1f}",
                       f"{word} than τ = 1.4 s: {good['os_y_pct']:.1f}"),
                      ("overshoot of y, last two steps [%]", f"{m['os_y_late_pct']:.1f}", ""),
                      ("max |y - y_m| over the last two steps [V]", f"{m['e_late_max']:.4f}",
                       "'perfect following'"),
                      *_theta_rows(m)],
            headline=f"overshoot {m['os_y_pct']:.1f} % vs {good['os_y_pct']:.1f} % at τ = 1.4 s",
            verdict=verdict, reason=reason + ".",
            plot=loop_plot(a, [_overlay(ctx.arrays(GOOD), "y with τ = 1.4 s (Fig. 12)", "#aaa")]),
            steps=[step_table(f"y against y_m, τ = {1 / m['am']:.1f} s", a)], numbers=m)
    return evaluate


def _rel_iae(res: SimResult, amp: float) -> float:
    from services.offline.metrics import iae
    return iae(res.t, res.y, res.outputs["ym"]) / amp


def _large_steps(ctx: Runs, rep: Reproduction) -> Outcome:
    m1, m10 = mrac_numbers(ctx, GOOD), mrac_numbers(ctx, GOOD_10V)
    big_os = m10["os_y_pct"] > max(20.0, 2 * m1["os_y_pct"])
    rings = m10["e_sign_changes"] >= 2 * m1["e_sign_changes"]
    settles = m10["e_late_max"] < 0.05 * m10["y_move"]
    verdict = (REPRODUCED if big_os and settles else PARTLY if (rings or big_os) and settles
               else NOT_REPRODUCED)
    reason = ("with the plain MIT rule tuned for 1 V (γ = 1), a 10 V square makes the transient misbehave: "
              f"e changes sign {m10['e_sign_changes']} times in the first step (1 V: "
              f"{m1['e_sign_changes']}), θ1 peaks at {m10['theta1_max']:.2f} and u at {m10['u_max']:.1f} "
              "V" if rings else
              "a 10 V square does not make the transient worse than 1 V")
    reason += (f"; the overshoot of y is {m10['os_y_pct']:.1f} % (1 V: {m1['os_y_pct']:.1f} %)"
               + ("" if big_os else ", not 'very large': the trouble shows in e, u and θ, not in y, in "
                                    "this emulator without unmodelled dynamics"))
    reason += (f"; it always settles (|y - y_m| ≤ {m10['e_late_max']:.3f} V over the last two steps)."
               if settles
               else "; it does not settle.")
    a = ctx.arrays(GOOD_10V)
    return Outcome(
        measured=[("overshoot of y, all steps [%]: 1 V / 10 V",
                   f"{m1['os_y_pct']:.1f} / {m10['os_y_pct']:.1f}",
                   "'very large' at large steps"),
                  ("sign changes of e in step 1: 1 V / 10 V", f"{m1['e_sign_changes']} / "
                                                              f"{m10['e_sign_changes']}", ""),
                  ("peak θ1: 1 V / 10 V (θ1* = 1)", f"{m1['theta1_max']:.2f} / {m10['theta1_max']:.2f}", ""),
                  ("peak |u| / amplitude: 1 V / 10 V", f"{m1['u_max']:.2f} / {m10['u_max'] / 10:.2f}", ""),
                  ("max |y - y_m| over the last two steps, 10 V [V]", f"{m10['e_late_max']:.4f}",
                   "'always settles'")],
        headline=f"10 V: e rings {m10['e_sign_changes']}× (1 V: {m1['e_sign_changes']}×), y overshoot "
                 f"{m10['os_y_pct']:.1f} %",
        verdict=verdict, reason=reason, plot=loop_plot(a),
        steps=[step_table("y against y_m, plain rule, γ = 1, 0/10 V", a)], numbers={"1V": m1, "10V": m10})


def _normalized(ctx: Runs, rep: Reproduction) -> Outcome:
    rel = {name: _rel_iae(ctx.sim(run), amp) for name, run, amp in (
        ("norm1", NORM_1V, 1.0), ("norm10", NORM_10V, 10.0), ("plain1", PLAIN_1V, 1.0),
        ("plain10", PLAIN_10V, 10.0))}
    r_norm = max(rel["norm1"], rel["norm10"]) / min(rel["norm1"], rel["norm10"])
    r_plain = max(rel["plain1"], rel["plain10"]) / min(rel["plain1"], rel["plain10"])
    mn, mp = mrac_numbers(ctx, NORM_10V), mrac_numbers(ctx, PLAIN_10V)
    ok = r_norm < 1.5 and r_plain > 3.0
    a, p = ctx.arrays(NORM_10V), ctx.arrays(PLAIN_10V)
    extra = [("θ [-]", Trace("θ1, plain rule (same γ)", p["t"], p["theta1"], color="#aaa", width=1.0)),
             ("control u [V]", Trace("u, plain rule (same γ)", p["t"], p["u"], color="#aaa", width=1.0))]
    return Outcome(
        measured=[("relative IAE (IAE / amplitude) at 1 V / 10 V, normalized rule",
                   f"{rel['norm1']:.3f} / {rel['norm10']:.3f} (ratio {r_norm:.2f})",
                   "independent of the amplitude"),
                  ("the same, plain MIT rule, same γ = 3", f"{rel['plain1']:.3f} / {rel['plain10']:.3f} "
                                                           f"(ratio {r_plain:.1f})", ""),
                  ("sign changes of e in step 1 at 10 V: normalized / plain",
                   f"{mn['e_sign_changes']} / {mp['e_sign_changes']}", ""),
                  ("peak θ1 at 10 V: normalized / plain",
                   f"{mn['theta1_max']:.2f} / {mp['theta1_max']:.2f}", ""),
                  *_theta_rows(mn)],
        headline=f"relative IAE ratio 10 V : 1 V = {r_norm:.2f} (plain rule {r_plain:.1f})",
        verdict=REPRODUCED if ok else PARTLY if r_norm < r_plain else NOT_REPRODUCED,
        reason=("dividing the update by α + φᵀφ (the normalized MIT rule) makes the adaptation speed "
                f"independent of the reference's size: the relative IAE changes by {r_norm:.2f}× from 1 V "
                f"to 10 V against {r_plain:.1f}× for the plain rule, whose only scale is γ u_c², and e "
                f"rings {mn['e_sign_changes']} instead of {mp['e_sign_changes']} times at 10 V."),
        plot=loop_plot(a, extra), steps=[step_table("y against y_m, normalized, 0/10 V", a)],
        numbers={"relative_iae": rel, "ratio_normalized": r_norm, "ratio_plain": r_plain})


# ------------------------------------------------------------------------------------ thesis

TABLE_2_3_5 = (  # section 2.3.5 as printed: k, ω_k, A(k), B(k), c(k), d(k)
    (0, 0.000, 1.000, 0.000, 1.000, 0.000),
    (1, 5.027, 0.069, -0.080, 2.123, -0.639),
    (2, 10.053, 0.063, -0.019, 2.124, 1.703),
)
DESIGN_2_3_5: dict[str, Any] = {"ts": 0.25, "plant_num": [0.1175], "plant_den": [1.0, -0.8825],
                                "plant_delay": 5,
                                "desired_num": [0.1106], "desired_den": [1.0, -0.7788], "desired_delay": 5,
                                "omega": [0.0, 5.0265, 10.0531]}


def _table_2_3_5(ctx: Runs, rep: Reproduction) -> Outcome:
    from services.algorithms.design.lagrange import design_from_params

    d = design_from_params(**DESIGN_2_3_5, convention="thesis", mu=0.99)
    fp = design_from_params(**DESIGN_2_3_5, convention="first-principles", mu=1.0)
    rows, worst = [], 0.0
    for (k, w, A, B, c, dd), g, ck, dk, dfp in zip(TABLE_2_3_5, d.plant_response, d.c, d.d, fp.d,
                                                   strict=True):
        got = (float(g.real), float(g.imag), float(ck), float(dk))
        worst = max(worst, *(abs(x - p) for x, p in zip(got, (A, B, c, dd), strict=True)))
        ours = ", ".join(f"{x:.3f}" for x in got) + f"  (d first principles, μ = 1: {dfp:.3f})"
        rows.append((f"k = {k}, ω = {w:.3f}: A, B, c, d", ours, f"{A:.3f}, {B:.3f}, {c:.3f}, {dd:.3f}"))
    ok = worst <= 0.0005 + 1e-12
    wgrid = np.linspace(0.0, math.pi / d.ts, 400)
    h = d.controller_response_at(wgrid)
    om, cd = np.asarray(d.omega), d.controller_response
    ks = np.array([r[0] for r in TABLE_2_3_5], dtype=float)
    plot = Plot([
        Panel("controller response", [
            Trace("Re G_c(e^{jωTs}) (thesis, μ = 0.99)", wgrid, h.real, color="#1f77b4"),
            Trace("Im G_c(e^{jωTs})", wgrid, h.imag, color="#ff7f0e"),
            Trace("C(k) = Re G_o/G_p at Ω (eq. 2.19)", om, cd.real, mode="markers", color="#1f77b4"),
            Trace("D(k) = Im G_o/G_p at Ω", om, cd.imag, mode="markers", color="#ff7f0e")],
            x_title="ω [rad/s] (Nyquist 12.57)"),
        Panel("coefficient", [
            Trace("c(k) printed", ks, np.array([r[4] for r in TABLE_2_3_5]), mode="markers", color="#2ca02c"),
            Trace("c(k) computed", ks, np.asarray(d.c), mode="lines+markers", color="#2ca02c", dash="dot"),
            Trace("d(k) printed", ks, np.array([r[5] for r in TABLE_2_3_5]), mode="markers", color="#d62728"),
            Trace("d(k) computed", ks, np.asarray(d.d), mode="lines+markers", color="#d62728", dash="dot")],
            x_title="k")], shared_x=False)
    return Outcome(
        measured=[*rows, ("largest |computed - printed|", f"{worst:.5f}", "≤ 0.0005 (3 decimals)"),
                  ("closed-loop pole radius (stable < 1)", f"{d.max_pole_radius:.4f}", ""),
                  ("σ = min |G_p| at Ω (section 2.3.4.1)", f"{d.sigma:.4f}", "")],
        headline=f"all 12 printed numbers to 3 decimals (largest difference {worst:.5f})" if ok else
                 f"largest difference {worst:.4f}",
        verdict=REPRODUCED if ok else NOT_REPRODUCED,
        reason=("A, B, c and d come out to every printed digit with eq. 2.53's sign of the D term, eq. "
                "2.37's factor 2 and μ = 0.99 (convention = \"thesis\"); the first-principles design "
                "differs in d (docs/lagrange.md, 'The convention question')." if ok else
                "the computed table differs from the printed one beyond rounding."),
        plot=plot, numbers={"worst": worst, "c": list(map(float, d.c)), "d": list(map(float, d.d))})


def _ilustr3(ctx: Runs, rep: Reproduction) -> Outcome:
    a = ctx.arrays(LAGRANGE)
    ty = step_table("y against G_d r", a, initial_from=None)
    tm = step_table("G_d r (the desired response) against r", {**{k: v for k, v in a.items() if k != "ym"},
                                                              "y": a["ym"]}, initial_from=None)
    s, sm = ty.steps[0], tm.steps[0]
    gd1 = 0.1106 / (1 - 0.7788)
    ok = abs(s["y_to"] - gd1) < 0.005 and s["overshoot_pct"] > 1.0 and sm["overshoot_pct"] < 0.5
    return Outcome(
        measured=[("settled y after the unit step", f"{s['y_to']:.4f}",
                   f"G_d(1) = {gd1:.4f} (eq. 2.59: gain 0.5)"),
                  ("overshoot of y / of G_d r [%]", f"{s['overshoot_pct']:.1f} / {sm['overshoot_pct']:.1f}",
                   "y overshoots, G_d does not"),
                  ("rise time 10-90 % of y / of G_d r [s]", f"{s['rise_s']:.2f} / {sm['rise_s']:.2f}", ""),
                  ("2 % settling time of y / of G_d r [s]",
                   f"{s['settling_s']:.2f} / {sm['settling_s']:.2f}", ""),
                  ("max |y - G_d r| [V]", f"{float(np.nanmax(np.abs(a['y'] - a['ym']))):.3f}", "")],
        headline=f"settles at {s['y_to']:.4f} = G_d(1); overshoot {s['overshoot_pct']:.1f} % (G_d: "
                 f"{sm['overshoot_pct']:.1f} %)",
        verdict=REPRODUCED if ok else NOT_REPRODUCED,
        reason=("the loop settles at G_d(1) = 0.5 (interpolation is exact at ω = 0) and overshoots by "
                f"{s['overshoot_pct']:.1f} % where G_d does not; the thesis gives no number for the "
                "overshoot (the figure is lost in the OCR) and we do not test its cause, the dead time."),
        plot=loop_plot(a), steps=[ty, tm], numbers={"step": s, "desired": sm})


def _dc_levels(exp: Experiment) -> np.ndarray:
    """The DC level of pt326_static_gain.toml's reference at every tick (its constant components)."""
    ref = exp.reference_signal()
    return np.array([sum(c["value"] for c in ref.components_at(k) if c["kind"] == "constant")
                     for k in range(exp.ticks)], dtype=float)


def _ilustr9(ctx: Runs, rep: Reproduction) -> Outcome:
    a, exp = ctx.arrays(STATIC_GAIN), ctx.exp(STATIC_GAIN)
    levels = _dc_levels(exp)
    ps = plateaus(a["t"], a["y"], levels, tail_s=40.0, extra={"u": a["u"], "y": a["y"]})
    u = np.array([p["u_tail"] for p in ps])
    y = np.array([p["y_tail"] for p in ps])
    secant = y / u
    slope = np.diff(y) / np.diff(u)
    ratio = float(secant.max() / secant.min())
    ok = ratio > 1.5
    rows = [(f"DC {p['r']:g} V: mean u, mean y, y/u", f"{uu:.2f} V, {yy:.3f} V, {s:.3f}", "")
            for p, uu, yy, s in zip(ps, u, y, secant, strict=True)]
    plot = Plot([
        Panel("signals [V]", [Trace("u = r (DC + U[0, 1])", a["t"], a["u"], color="#2ca02c", width=0.8),
                              Trace("y", a["t"], a["y"], color="#1f77b4")], x_title="time t [s]"),
        Panel("gain [V/V]", [Trace("secant y/u per level", u, secant, mode="lines+markers", color="#d62728"),
                             Trace("slope between levels", 0.5 * (u[1:] + u[:-1]), slope,
                                   mode="lines+markers",
                                   color="#9467bd")], x_title="mean u [V]")], shared_x=False)
    return Outcome(
        measured=[*rows, ("largest / smallest secant gain", f"{ratio:.2f}",
                          "'varies with the operating range'"),
                  ("slope between levels [V/V]", ", ".join(f"{s:.3f}" for s in slope), "")],
        headline=f"static gain y/u {secant.min():.2f}..{secant.max():.2f} over the range (×{ratio:.1f})",
        verdict=REPRODUCED if ok else NOT_REPRODUCED,
        reason=("the PT326 model's static gain depends on where it runs: the secant y/u goes from "
                f"{secant.min():.3f} to {secant.max():.3f} and the local slope peaks mid-range, from the "
                "thyristor's and the thermistor's curves (docs/pt326.md). Ilustr. 9 itself is lost in the "
                "OCR, so only the effect, not its values, can be compared." if ok else
                f"the gain varies by only ×{ratio:.2f}."),
        plot=plot, numbers={"secant": secant.tolist(), "slope": slope.tolist(), "u": u.tolist()})


def _precomp_plateaus(a: Arrays, cut: str) -> list[dict[str, float]]:
    extra = {name: a[name] for name in ("bhat", "bstar", "regressor", "y", "throttle") if name in a}
    return plateaus(a["t"], a["y"], a["r"], tail_s=1.0, cut=a[cut], extra=extra)


def _ilustr23(ctx: Runs, rep: Reproduction) -> Outcome:
    pc, un = ctx.arrays(PRECOMP), ctx.arrays(UNCOMP)
    pp, pu = _precomp_plateaus(pc, "K"), _precomp_plateaus(un, "K")
    change = 25.0
    before = [abs(p["e_ss"]) for p in pu if p["t_start"] < change]
    after = [abs(p["e_ss"]) for p in pu if p["t_start"] >= change]
    settled = [p for p in pp if abs(p["t_start"] - change) > 1e-9]
    worst_rel = max(abs(p["e_ss"]) / abs(p["r"]) for p in settled)
    transient = [p for p in pp if abs(p["t_start"] - change) <= 1e-9]
    ok_un = min(before + after) > 0.3 and np.mean(after) > np.mean(before)
    ok = ok_un and worst_rel < 0.02
    rows = [(f"plateau {p['t_start']:g}-{p['t_end'] + 0.05:g} s, r = {p['r']:g}: r - y", f"{p['e_ss']:+.4f}",
             f"without: {q['e_ss']:+.4f}") for p, q in zip(pp, pu, strict=True)]
    plot = Plot([
        Panel("output [V]", [Trace("r", pc["t"], pc["r"], color="#888", shape="hv", width=1.0),
                             Trace("y with the precompensator", pc["t"], pc["y"], color="#1f77b4"),
                             Trace("y of the original loop", un["t"], un["y"], color="#ff7f0e")]),
        Panel("tracking error r - y [V]", [Trace("with", pc["t"], pc["r"] - pc["y"], color="#1f77b4"),
                                           Trace("without", un["t"], un["r"] - un["y"], color="#ff7f0e")])])
    return Outcome(
        measured=[*rows, ("largest |r - y| / r at a plateau end with, except the one where K drops",
                          f"{100 * worst_rel:.2f} %",
                          "'the desired performance'"),
                  ("mean |r - y| without: K = 2 / K = 0.2", f"{np.mean(before):.3f} / {np.mean(after):.3f}",
                   "'always an error, worse when K_p changes'")],
        headline=f"|r - y| at plateau ends: with ≤ {100 * worst_rel:.1f} % of r; without "
                 f"{min(before + after):.2f}..{max(before + after):.2f}",
        verdict=REPRODUCED if ok else PARTLY if ok_un or worst_rel < 0.02 else NOT_REPRODUCED,
        reason=("the original P loop keeps an error of (1 - b*) r at every plateau (eq. 4.5), "
                f"{np.mean(before):.2f} on average before and {np.mean(after):.2f} after K_p drops; with "
                f"the precompensator every plateau ends within {100 * worst_rel:.1f} % of r, except the one "
                f"during which K_p drops ({transient[0]['e_ss']:+.3f} at its end: b̂ is still re-adapting)."
                if transient else "no plateau starts at the change of K_p"),
        plot=plot, steps=[step_table("y with the precompensator (errors r - y)", pc),
                          step_table("y of the original loop", un)],
        numbers={"with": pp, "without": pu})


def _ilustr24(ctx: Runs, rep: Reproduction) -> Outcome:
    pc = ctx.arrays(PRECOMP)
    t = pc["t"]
    i_before, i_end = int(np.flatnonzero(t < 25.0)[-1]), t.size - 1
    rows, ok = [], True
    for i, b_seed in ((i_before, 0.667), (i_end, 0.167)):
        err = abs(pc["bhat"][i] - pc["bstar"][i]) / pc["bstar"][i]
        ok &= err < 0.02
        rows.append((f"b̂ at t = {t[i]:.2f} s", f"{pc['bhat'][i]:.4f} ({100 * err:.2f} % off b*)",
                     f"b* = {b_seed} (eq. 4.19); ours {pc['bstar'][i]:.4f}"))
    low = float(np.min(pc["bhat"][t >= 25.0]))
    return Outcome(
        measured=[*rows, ("lowest b̂ after the drop", f"{low:.3f}", "")],
        headline=f"b̂ {pc['bhat'][i_before]:.4f} → {pc['bhat'][i_end]:.4f} vs b* 0.667 → 0.167",
        verdict=REPRODUCED if ok else NOT_REPRODUCED,
        reason=("b̂ converges to the closed loop's static gain b* = K/(1 + K) of eq. 4.4 before and after "
                f"K_p drops (within 2 %); after the drop it undershoots to {low:.3f} and rings around 1/6, "
                "re-excited at every edge (docs/precomp.md)." if ok else "b̂ does not settle at b*."),
        plot=Plot([Panel("static gain [V/V]", [Trace("b̂", t, pc["bhat"], color="#e377c2"),
                                               Trace("b* (eq. 4.4)", t, pc["bstar"], color="#000",
                                                     dash="dash")])]),
        numbers={"bhat_before": float(pc["bhat"][i_before]), "bhat_end": float(pc["bhat"][i_end])})


def _segments(ps: list[dict[str, float]]) -> dict[float, list[dict[str, float]]]:
    out: dict[float, list[dict[str, float]]] = {}
    for p in ps:
        out.setdefault(p["throttle"], []).append(p)
    return out


def _thermal_plot(a: Arrays, label: str, b: Arrays | None = None) -> Plot:
    out = [Trace("r", a["t"], a["r"], color="#888", shape="hv", width=1.0),
           Trace(f"y {label}", a["t"], a["y"], color="#1f77b4")]
    if b is not None:
        out.append(Trace("y without the precompensator", b["t"], b["y"], color="#ff7f0e", width=1.0))
    err = [Trace(f"r - y {label}", a["t"], a["r"] - a["y"], color="#1f77b4")]
    if b is not None:
        err.append(Trace("r - y without", b["t"], b["r"] - b["y"], color="#ff7f0e", width=1.0))
    return Plot([Panel("output [V]", out), Panel("error r - y [V]", err),
                 Panel("throttle [°]", [Trace("throttle", a["t"], a["throttle"], color="#555", shape="hv")])])


def _ilustr27(ctx: Runs, rep: Reproduction) -> Outcome:
    a = ctx.arrays(THERMAL_OFF)
    seg = _segments(_precomp_plateaus(a, "throttle"))
    means = {th: float(np.mean([abs(p["e_ss"]) for p in ps])) for th, ps in seg.items()}
    lo = min(abs(p["e_ss"]) for ps in seg.values() for p in ps)
    order = list(means.values())
    ok = lo > 0.1 * 3.0 and all(x < y for x, y in zip(order, order[1:], strict=False))
    rows = [(f"throttle {th:g}°: r - y at plateau ends",
             f"{min(p['e_ss'] for p in ps):.2f}..{max(p['e_ss'] for p in ps):.2f} (mean |·| "
             f"{means[th]:.3f})", "") for th, ps in seg.items()]
    return Outcome(
        measured=[*rows, ("smallest |r - y| at any plateau end", f"{lo:.2f}", "'error at all times'")],
        headline=f"r - y {lo:.2f}..{max(abs(p['e_ss']) for ps in seg.values() for p in ps):.2f} V, growing "
                 "as the throttle opens",
        verdict=REPRODUCED if ok else NOT_REPRODUCED,
        reason=(f"without the precompensator the P loop never reaches the reference (at least {lo:.2f} V "
                "short) and the error grows at each throttle step 60° → 90° → 120° (mean "
                + " → ".join(f"{v:.2f}" for v in order) + " V), as the static gain falls (docs/precomp.md)."
                if ok else "the error does not behave as stated."),
        plot=_thermal_plot(a, "without the precompensator"),
        steps=[step_table("y without the precompensator (errors r - y)", a)],
        numbers={"plateaus": [p for ps in seg.values() for p in ps]})


def _ilustr28(ctx: Runs, rep: Reproduction) -> Outcome:
    on, off = ctx.arrays(THERMAL_ON), ctx.arrays(THERMAL_OFF)
    pon, poff = _precomp_plateaus(on, "throttle"), _precomp_plateaus(off, "throttle")
    later = [(p, q) for p, q in zip(pon, poff, strict=True) if p["t_start"] >= 20.0]
    worst = max(abs(p["e_ss"]) / abs(q["e_ss"]) for p, q in later)
    ok = worst < 0.05
    rows = [(f"throttle {th:g}°: r - y at plateau ends, with",
             f"{min(p['e_ss'] for p in ps):+.3f}..{max(p['e_ss'] for p in ps):+.3f}", "")
            for th, ps in _segments(pon).items()]
    return Outcome(
        measured=[*rows, ("largest |r - y| with / without on the same plateau, after the first 20 s",
                          f"{100 * worst:.1f} %", "'the error is corrected'")],
        headline=f"after 20 s every plateau ends within {100 * worst:.1f} % of the uncompensated error",
        verdict=REPRODUCED if ok else PARTLY if worst < 0.5 else NOT_REPRODUCED,
        reason=("with the precompensator the steady-state error is corrected: after the first two plateaus "
                f"(b̂ on its way from b̂_0 = 1) every plateau ends with at most {100 * worst:.1f} % of the "
                "error the original loop has there, through both throttle steps."),
        plot=_thermal_plot(on, "with the precompensator", off),
        steps=[step_table("y with the precompensator (errors r - y)", on)], numbers={"plateaus": pon})


def _ilustr29(ctx: Runs, rep: Reproduction) -> Outcome:
    on = ctx.arrays(THERMAL_ON)
    seg = _segments(_precomp_plateaus(on, "throttle"))
    ends = {th: ps[-1] for th, ps in seg.items()}
    bh = [p["bhat_tail"] for p in ends.values()]
    secant = {th: p["y_tail"] / p["regressor_tail"] for th, p in ends.items()}
    falls = all(x > y for x, y in zip(bh, bh[1:], strict=False))
    close = all(abs(p["bhat_tail"] - secant[th]) / secant[th] < 0.03 for th, p in ends.items())
    rows = [(f"throttle {th:g}°, end of its last plateau: b̂", f"{p['bhat_tail']:.4f}",
             f"y/rf there {secant[th]:.4f}; local b* {p['bstar_tail']:.3f}") for th, p in ends.items()]
    return Outcome(
        measured=rows,
        headline="b̂ " + " → ".join(f"{v:.3f}" for v in bh) + " as the throttle opens",
        verdict=REPRODUCED if falls and close else PARTLY if falls or close else NOT_REPRODUCED,
        reason=("b̂ adapts to each throttle setting and falls as the throttle opens (more air, lower "
                "gain), settling within 3 % of the operating point's ratio y/rf (the secant gain: the "
                "PT326 model is not linear, so b̂ is not the local small-signal b*, docs/precomp.md)."
                if falls and close else "b̂ does not track the throttle as stated."),
        plot=Plot([Panel("static gain [V/V]", [Trace("b̂", on["t"], on["bhat"], color="#e377c2"),
                                               Trace("local b* (eq. 4.4 on the slope)", on["t"], on["bstar"],
                                                     color="#000", dash="dash")]),
                   Panel("throttle [°]", [Trace("throttle", on["t"], on["throttle"], color="#555",
                                                shape="hv")])]),
        numbers={"bhat": bh, "secant": list(secant.values())})


# ------------------------------------------------------------------------------------ afrc (Ilustr. 10-19)

ILUSTR_10 = ("Ilustr. 10 shows the closed-loop response of the plant and the desired response (G_d(q) r_t) "
             "to the reference r_t = 12 + 3 sin(0.0628 t). The frequency response of the plant at the set "
             "of points Ω is shown in Ilustr. 11 to Ilustr. 14.")
ILUSTR_15 = ("Ilustr. 15 shows the closed-loop response of the plant at different operating points. One "
             "can see that the frequency response of the plant at the set Ω (Ilustr. 16 to Ilustr. 19) "
             "goes from one set of convergence values to another according to the change of the reference "
             "signal.")


def _rms_by_segment(a: Arrays, cut: np.ndarray) -> list[tuple[float, float, float, int]]:
    """(t_start, t_end, RMS of y - y_m over the second half, index of the segment's last sample) per
    segment between changes of ``cut`` (the throttle)."""
    edges = [0, *(np.flatnonzero(np.diff(cut) != 0) + 1).tolist(), cut.size]
    out = []
    for i, j in zip(edges[:-1], edges[1:], strict=True):
        e = (a["y"] - a["ym"])[(i + j) // 2:j]
        e = e[np.isfinite(e)]
        if e.size:
            out.append((float(a["t"][i]), float(a["t"][j - 1]), float(np.sqrt(np.mean(e ** 2))), j - 1))
    return out


def _afrc(run: Run, baseline: Run | None) -> Callable[[Runs, Reproduction], Outcome]:
    def evaluate(ctx: Runs, rep: Reproduction) -> Outcome:
        a, res = ctx.arrays(run), ctx.sim(run)
        if "ym" not in a:
            return Outcome([], "no y_m (G_d r) in the run", MEASURED,
                           "the controller publishes no desired response y_m to compare y with")
        cut = a.get("throttle", np.zeros_like(a["t"]))
        seg = _rms_by_segment(a, cut)
        rows = [(f"{t0:g}-{t1:g} s (throttle {cut[j]:g}°, second half): RMS of y - G_d r [V]",
                 f"{rms:.3f}", "")
                for t0, t1, rms, j in seg]
        if "A0" in res.outputs and "static_gain" in a:
            rows += [(f"A(0) at {a['t'][j]:g} s (throttle {cut[j]:g}°)", f"{res.outputs['A0'][j]:.3f}",
                      f"local static gain of the plant {a['static_gain'][j]:.3f}") for *_, j in seg]
        verdict, reason = MEASURED, "no fixed-design baseline with the same segments to compare with"
        numbers: dict[str, Any] = {"segments": seg}
        if baseline is not None:
            exp, base_exp = ctx.exp(run), ctx.exp(baseline)
            if exp.duration == base_exp.duration and exp.plant_events == base_exp.plant_events:
                b = ctx.arrays(baseline)
                fs = _rms_by_segment(b, b.get("throttle", np.zeros_like(b["t"])))
                rows += [(f"{t0:g}-{t1:g} s: the same with the fixed design ({baseline.file})",
                          f"{rms:.3f}", "")
                         for t0, t1, rms, _ in fs]
                wins = sum(x[2] < y[2] for x, y in zip(seg, fs, strict=False))
                total = max(len(seg), len(fs))
                verdict = REPRODUCED if wins == total else PARTLY if 2 * wins > total else NOT_REPRODUCED
                ratio = ", ".join(f"{x[2] / y[2]:.2f}" for x, y in zip(seg, fs, strict=False))
                reason = (f"y is closer to G_d r with adaptation than with the fixed design in {wins} of "
                          f"{total} throttle segments (RMS of y - G_d r, adaptive / fixed: {ratio})")
                numbers["fixed"] = fs
        palette = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")
        extra = [("identified response at Ω", Trace(f"{ab}({k})", a["t"], res.outputs[f"{ab}{k}"],
                                                     color=palette[k], dash=None if ab == "A" else "dash"))
                 for k in range(len(palette)) for ab in ("A", "B")
                 if f"{ab}{k}" in res.outputs and not (ab == "B" and k == 0)]
        plot = loop_plot(a)
        if extra:
            plot.panels.append(Panel("identified response at Ω", [tr for _, tr in extra]))
        head = "RMS of y - G_d r per segment: " + ", ".join(f"{s[2]:.3f}" for s in seg)
        if "fixed" in numbers:
            head += " (fixed design: " + ", ".join(f"{s[2]:.3f}" for s in numbers["fixed"]) + ")"
        return Outcome(rows, head, verdict,
                       reason + ".", plot=plot, numbers=numbers)
    return evaluate


def _afrc_entries() -> tuple[list[Reproduction], list[Section]]:
    """An entry per experiments/afrc_*.toml that loads; a skipped section (with the reason) otherwise.
    The fixed-design baseline is the ``experiments/*_fixed.toml`` its header names."""
    import re

    files = sorted(EXPERIMENTS.glob("afrc_*.toml"))
    entries: list[Reproduction] = []
    skipped: list[Section] = []
    if not files:
        skipped.append(Section(anchor="thesis-ilustr10-19", seed=THESIS, figure="Ilustr. 10-19",
                               title="adaptive frequency-response compensator on the thermal process",
                               claim=ILUSTR_10, source="section 3.4.3", verdict=SKIPPED,
                               headline="no experiments/afrc_*.toml yet",
                               reason="no experiments/afrc_*.toml exists yet: the compensator of chapter "
                                      "III (afrc) is not in the tree; its runs join this page when they "
                                      "land."))
        return entries, skipped
    for f in files:
        header = [line.lstrip("# ") for line in f.read_text().splitlines() if line.startswith("#")]
        text = " ".join(header)
        second = "Ilustr. 15" in text
        figure = "Ilustr. 15-19" if second else "Ilustr. 10-14"
        named = re.search(r"experiments/(\w+_fixed\.toml)", text)
        baseline = Run(named.group(1)) if named and (EXPERIMENTS / named.group(1)).exists() else None
        try:
            load(f)
            if baseline is not None:
                load(EXPERIMENTS / baseline.file)
        except ExperimentError as exc:
            skipped.append(Section(anchor=f"thesis-{f.stem}", seed=THESIS, figure=figure, title=f.stem,
                                   verdict=SKIPPED, headline="does not load",
                                   reason=f"experiments/{f.name} does not load: {exc}"))
            continue
        run = Run(f.name)
        first = re.split(r"\.\s", text.split(":", 1)[-1].strip(), maxsplit=1)[0]
        title = first  # the whole first sentence: a heading is not cut mid-sentence
        entries.append(Reproduction(
            name=f"thesis-{f.stem.replace('_', '-')}", seed=THESIS, figure=figure, title=title or f.stem,
            claim=ILUSTR_15 if second else ILUSTR_10, source="section 3.4.3",
            measure="RMS of y - G_d r (the controller's y_m) over the second half of each segment between "
                    "throttle changes, against the fixed Lagrange design on the same run"
                    + (f" (experiments/{baseline.file})" if baseline else "")
                    + "; the identified A(0) against the plant model's local static gain at each segment's "
                      "end.",
            runs=(run,) + ((baseline,) if baseline else ()), evaluate=_afrc(run, baseline)))
    entries.sort(key=lambda rep: rep.figure)  # Ilustr. 10-14 before 15-19
    return entries, skipped


# ------------------------------------------------------------------------------------ ch. V: future work

CH5_ROBUST = ("[Future work:] find an identification structure more robust to noise and to changes of "
              "the reference, so that the parameters need not be re-tuned for disturbances that do not "
              "affect the process dynamics.")
CH5_TRACKING = ("[Future work:] extend the precompensator so that it identifies more terms and solves "
                "tracking problems, not only regulation.")
_OFF = tuple(__import__("services.offline.afrc_report", fromlist=["ROBUST_OFF"]).ROBUST_OFF.items())
ROBUST_RANGE, ROBUST_THROTTLE = Run("afrc_pt326_range_robust.toml"), Run("afrc_pt326_throttle_robust.toml")
PLAIN_RANGE, PLAIN_THROTTLE = Run("afrc_pt326_range.toml"), Run("afrc_pt326_throttle.toml")
FIXED_RANGE = Run("pt326_range_fixed.toml")
TRACKING, TRACKING_STATIC = Run("tracking_thermal.toml"), Run(
    "tracking_thermal.toml", (("precomp.center", 0.0), ("precomp.a0", 0.0), ("precomp.gamma_a", 0.0)),
    "the static precompensator: eqs. 4.7-4.16, which the tracking one is bit for bit with these")
TRACKING_HC11 = Run("tracking_hc11.toml")  # the same run, the tracking one as a 68HC11 8.8 program


def _noisy(file: str) -> tuple[Run, Run]:
    return Run(file), Run(file, _OFF, "the plain identifier")


def _settle_rows(label: str, res: SimResult, y: np.ndarray | None = None) -> list[tuple[str, str, str]]:
    from services.offline import afrc_report as ar

    cells = [ar.recovery_cell(*c) for c in ar.segment_recovery(res, y)]
    return [(f"{label}: time to stay within 10 % of G_d r; worst over the last 20 s, per segment",
             " | ".join(cells), "within 30 s")]


def _robust(run: Run, plain: Run, fixed: Run | None) -> Callable[[Runs, Reproduction], Outcome]:
    """The issue's targets on a robust run: every segment within 10 % of G_d r after at most 30 s,
    A(0) settled (no limit cycle), IAE below the fixed design's (range) / the plain one's (throttle)."""
    def evaluate(ctx: Runs, rep: Reproduction) -> Outcome:
        from services.offline import afrc_report as ar

        res, pl = ctx.sim(run), ctx.sim(plain)
        iae_r, iae_p = sum(ar.segment_iae(res)), sum(ar.segment_iae(pl))
        base = sum(ar.segment_iae(ctx.sim(fixed))) if fixed is not None else iae_p
        settle = [c[0] for c in ar.segment_recovery(res)]
        swing = ar.a0_swing(res)
        ok_settle = all(x is not None and x <= 30.0 for x in settle)
        ok_cycle = all(a <= g + ar.CYCLE_SLACK for a, g in swing)
        ok_iae = iae_r < base if fixed is not None else iae_r <= iae_p
        rows = [*_settle_rows("robust", res), *_settle_rows("plain (as the thesis)", pl),
                ("IAE of y - G_d r, robust / plain [V·s]", f"{iae_r:.1f} / {iae_p:.1f}",
                 f"below {base:.1f} ({'fixed design' if fixed is not None else 'plain'})"),
                ("A(0) swing / the plant's secant's swing over each segment's last 30 s, robust",
                 " | ".join(f"{100 * a:.1f} / {100 * g:.1f} %" for a, g in swing),
                 "no limit cycle (A(0) within 5 points of the plant)"),
                ("A(0) / secant y/u at each segment's end, robust", " | ".join(
                    f"{a:.3f} / {b:.3f}" for a, b in ar.secant_gap(res)), "")]
        met = sum((ok_settle, ok_cycle, ok_iae))
        verdict = REPRODUCED if met == 3 else PARTLY if met else NOT_REPRODUCED
        return Outcome(rows, f"robust IAE {iae_r:.1f} (plain {iae_p:.1f}, baseline {base:.1f}); settled "
                       + ", ".join("never" if x is None else f"{x:.2f} s" for x in settle), verdict,
                       f"with the thesis's γ = 0.1: settle within 30 s {'met' if ok_settle else 'not met'}, "
                       f"no limit cycle {'met' if ok_cycle else 'not met'}, "
                       f"IAE {'met' if ok_iae else 'not met'}.",
                       plot=loop_plot(ctx.arrays(run)), numbers={"iae": iae_r, "plain_iae": iae_p,
                                                                  "settle": settle, "swing": swing})
    return evaluate


def _noise(run: Run, plain: Run) -> Callable[[Runs, Reproduction], Outcome]:
    """Noisy run: the noise-free output within 10 % of G_d r after at most 30 s in every segment and
    A(0) within 10 % of the plant's secant at every segment's end; the plain identifier beside it."""
    def evaluate(ctx: Runs, rep: Reproduction) -> Outcome:
        from services.offline import afrc_report as ar

        res, pl = ctx.sim(run), ctx.sim(plain)
        params = ctx.exp(run).plant_params
        yt, ytp = ar.true_output(res, params), ar.true_output(pl, params)
        settle = [c[0] for c in ar.segment_recovery(res, yt)]
        gap = ar.secant_gap(res, yt)
        rel = [abs(a - b) / b for a, b in gap]
        ok_settle = all(x is not None and x <= 30.0 for x in settle)
        ok_gain = max(rel) <= 0.10
        rows = [*_settle_rows("robust, noise-free output", res, yt),
                *_settle_rows("robust, measured output", res),
                *_settle_rows("plain, noise-free output", pl, ytp),
                ("A(0) / secant at each segment's end, robust", " | ".join(
                    f"{a:.3f} / {b:.3f} ({100 * r:.1f} %)" for (a, b), r in zip(gap, rel, strict=True)),
                 "within 10 %"),
                ("IAE, robust / plain [V·s]",
                 f"{sum(ar.segment_iae(res)):.1f} / {sum(ar.segment_iae(pl)):.1f}", "")]
        met = ok_settle + ok_gain
        return Outcome(rows, f"A(0) off the secant by at most {100 * max(rel):.1f} %; settled "
                       + ", ".join("never" if x is None else f"{x:.2f} s" for x in settle),
                       REPRODUCED if met == 2 else PARTLY if met else NOT_REPRODUCED,
                       f"sensor noise σ = {params.get('noise_std', 0):g} V: 10 % band after 30 s "
                       f"{'met' if ok_settle else 'not met'}, "
                       f"A(0) within 10 % {'met' if ok_gain else 'not met'}.",
                       plot=loop_plot(ctx.arrays(run)), numbers={"settle": settle, "gap": gap})
    return evaluate


def _probing(run: Run) -> Callable[[Runs, Reproduction], Outcome]:
    """Probing on: bands 1-3 within 15 % of the plant's small-signal response at each segment's end,
    at a cost (RMS of y - G_d r with minus without, over the run) below 2 % of RMS(G_d r)."""
    def evaluate(ctx: Runs, rep: Reproduction) -> Outcome:
        from services.offline import afrc_report as ar

        off = replace(run, overrides=run.overrides + tuple(ar.PROBE_OFF.items()), note="no probe")
        res, no = ctx.sim(run), ctx.sim(off)
        exp = ctx.exp(run)
        omega = list(exp.controller.params["omega"])
        err, err_no = ar.band_errors(res, omega, exp.ts), ar.band_errors(no, omega, exp.ts)
        worst = max(float(np.max(e[1:])) for e in err)
        ym_rms = float(np.sqrt(np.mean(res.outputs["ym"] ** 2)))
        cost = (ar.tracking_rms(res) - ar.tracking_rms(no)) / ym_rms
        rows = [(f"segment {i + 1} end: |estimate - plant|/|plant|, bands 1-3, with / without probe",
                 " ".join(f"{100 * x:.1f}" for x in e[1:]) + " % / "
                 + " ".join(f"{100 * x:.1f}" for x in f[1:])
                 + " %", "within 15 %") for i, (e, f) in enumerate(zip(err, err_no, strict=True))]
        rows.append(("cost: RMS(y - G_d r) with minus without, over RMS(G_d r)", f"{100 * cost:.2f} %",
                     "below 2 %"))
        ok = (worst <= 0.15) + (cost < 0.02)
        return Outcome(rows, f"bands 1-3 within {100 * worst:.1f} % at the segment ends; "
                       f"cost {100 * cost:.2f} %",
                       REPRODUCED if ok == 2 else PARTLY if ok else NOT_REPRODUCED,
                       f"identification within 15 % {'met' if worst <= 0.15 else 'not met'} (worst "
                       f"{100 * worst:.1f} %), cost below 2 % {'met' if cost < 0.02 else 'not met'}.",
                       plot=loop_plot(ctx.arrays(run)), numbers={"worst": worst, "cost": cost})
    return evaluate


def _tracking(ctx: Runs, rep: Reproduction) -> Outcome:
    """RMS of r - y with the tracking precompensator at most a third of the static one's, beside
    the least RMS any causal precompensator can reach on this run (precomp_loop.start_bound,
    step_bound): the start from rest with u <= 10 V and the throttle steps inside the loop's
    dead time."""
    from services.offline import precomp_loop as pl

    tr, st, hc = ctx.sim(TRACKING), ctx.sim(TRACKING_STATIC), ctx.sim(TRACKING_HC11)
    exp = ctx.exp(TRACKING)

    def rms(res: SimResult, after: float = 0.0, until: float = math.inf) -> float:
        e = (res.r - res.y)[(res.t >= after) & (res.t < until)]
        return float(np.sqrt(np.mean(e * e)))

    events = {int(round(ev.t / exp.ts)): ev.set for ev in exp.plant_events}
    start = pl.start_bound(exp.plant_model, exp.ts, exp.plant_params, st.r, 10.0)
    steps = pl.step_bound(exp.plant_model, exp.ts, exp.plant_params, st.u, events)
    n, n20 = st.t.size, int(np.sum(st.t >= 20.0))
    low = math.sqrt((start + sum(b for _, b in steps)) / (n * exp.ts))
    low20 = math.sqrt(sum(b for _, b in steps) / (n20 * exp.ts))
    ratio, late = rms(tr) / rms(st), rms(tr, 20.0) / rms(st, 20.0)
    best, best20 = low / rms(st), low20 / rms(st, 20.0)
    settled = [(rms(tr, a, a + 15.0), rms(st, a, a + 15.0)) for a in (25.0, 65.0, 105.0)]
    rows = [("RMS of r - y, whole run: tracking / static [V]", f"{rms(tr):.4f} / {rms(st):.4f}",
             "ratio at most 1/3"),
            ("ratio, whole run / after 20 s", f"{ratio:.3f} / {late:.3f}", "≤ 0.333"),
            ("least RMS any precompensator can reach, whole run / after 20 s [V] (start from rest "
             "with u <= 10 V; throttle steps within the loop's dead time)", f"{low:.4f} / {low20:.4f}",
             ""),
            ("so the least ratio to the static one, whole run / after 20 s", f"{best:.3f} / {best20:.3f}",
             "above 1/3: the target cannot be met on this run"),
            ("RMS over 25-40 / 65-80 / 105-120 s (settled), tracking / static [V]", " | ".join(
                f"{a:.4f} / {b:.4f} ({a / b:.2f})" for a, b in settled), ""),
            ("b̂ (the loop's incremental gain) / â at the end of each throttle segment", " | ".join(
                f"{tr.outputs['precomp.bhat'][j]:.3f} / {tr.outputs['precomp.ahat'][j]:.3f}"
                for j in (159, 319, 479)), ""),
            ("the same on the 68HC11 in 8.8 (tracking_hc11.toml): RMS whole run | 25-40 / 65-80 / "
             "105-120 s [V]", f"{rms(hc):.4f} | " + " / ".join(f"{rms(hc, a, a + 15.0):.4f}"
                                                      for a in (25.0, 65.0, 105.0)),
             "within the converters' 40 mV steps of the float one")]
    a = ctx.arrays(TRACKING)
    met = ratio <= 1 / 3
    return Outcome(rows, f"RMS(r - y) tracking / static = {ratio:.3f} (after 20 s {late:.3f}); no "
                   f"precompensator can go below {best:.3f} ({best20:.3f})",
                   REPRODUCED if met else NOT_REPRODUCED,
                   "the target (at most a third) is " + ("met." if met else "not met, and cannot be "
                   f"on this run: the start from rest alone costs {start:.1f} V²s with the full heater, "
                   f"the throttle steps {sum(b for _, b in steps):.3f} V²s before any answer can reach y, "
                   f"so no causal precompensator does better than {best:.2f} ({best20:.2f} after 20 s) of "
                   "the static one. Once settled, the tracking one's error is "
                   + " / ".join(f"{x / y:.2f}" for x, y in settled)
                   + " of the static one's (docs/precomp.md)."), plot=_thermal_plot(a, "tracking"),
                   numbers={"ratio": ratio, "ratio_after_20s": late, "least_ratio": best,
                            "least_ratio_after_20s": best20,
                            "settled_ratios": [x / y for x, y in settled]})


def _ch5_entries() -> list[Reproduction]:
    def rep(name: str, fig: str, title: str, claim: str, measure: str, runs: tuple[Run, ...],
            ev: Callable[[Runs, Reproduction], Outcome]) -> Reproduction:
        source = "chapter V (future work), on the run of section " + (
            "4.6" if "tracking" in name else "3.4.3")
        return Reproduction(name, THESIS, fig, title, claim, source, measure, runs, ev)

    out = [rep("thesis-ch5-robust-range", "ch. V, Ilustr. 15-19", "robust identifier, range run",
               CH5_ROBUST + " " + ILUSTR_15, "afrc_report: settle time, A(0) swing, IAE against the fixed "
               "design", (ROBUST_RANGE, PLAIN_RANGE, FIXED_RANGE),
               _robust(ROBUST_RANGE, PLAIN_RANGE, FIXED_RANGE)),
           rep("thesis-ch5-robust-throttle", "ch. V, Ilustr. 10-14", "robust identifier, throttle run",
               CH5_ROBUST + " " + ILUSTR_10, "as the range entry, IAE against the plain identifier's",
               (ROBUST_THROTTLE, PLAIN_THROTTLE), _robust(ROBUST_THROTTLE, PLAIN_THROTTLE, None))]
    for tag in ("02", "05"):
        for what in ("range", "throttle"):
            r, pl = _noisy(f"robust_noise{tag}_{what}.toml")
            out.append(rep(f"thesis-ch5-noise{tag}-{what}", "ch. V",
                           f"σ = 0.{tag} V sensor noise, {what} run",
                           CH5_ROBUST, "settle time on the noise-free output; A(0) against the secant",
                           (r, pl), _noise(r, pl)))
    for what in ("range", "throttle"):
        r = Run(f"probing_{what}.toml")
        out.append(rep(f"thesis-ch5-probing-{what}", "ch. V, Definition 3.1",
                       f"probing excitation, {what} run", CH5_ROBUST,
                       "bands 1-3 against the small-signal FOPDT at ω_k; cost in RMS of y - G_d r",
                       (r,), _probing(r)))
    out.append(rep("thesis-ch5-tracking", "ch. V", "tracking precompensator", CH5_TRACKING,
                   "RMS of r - y, tracking against the static precompensator on the same run",
                   (TRACKING, TRACKING_STATIC, TRACKING_HC11), _tracking))
    return out


# ------------------------------------------------------------------------------------ the list

def _p(text: str) -> str:
    """A paragraph written across source lines, as one line of text."""
    return " ".join(text.split())


_GAMMA_CLAIM = _p("""Figures 10, 11 and 12 show the closed-loop response of the system for different values
    of gamma: if gamma is small the response is slow and if gamma is large the system becomes oscillatory.""")
_MEASURE_MRAC = _p("""services.offline.sweeps.metrics on the simulated run (ts = 0.01 s, 120 s, 0/1 V square
    of period 20 s, θ from 0): IAE of y - y_m, overshoot of y past its own settled value per step
    (metrics.step_overshoots), sign changes of e in the first step, θ at the end against θ* = (b_m/b,
    (a_m - a)/b) of eq. 8.""")
_TAU_CLAIM = _p("""Figures 14 and 15 show how, varying τ to values other than 1.4 s, perfect following of the
    model is still obtained; the only difference is that with a larger τ (Fig. 14) the overshoot is smaller
    than with τ = 1.4 s (Fig. 12), while with a smaller τ (Fig. 15) it is larger. The magnitude of the
    overshoot increases as the value of the pole increases.""")
_BM_CLAIM = _p("""Different variations of the model gain b_m were made and the control responded keeping an
    overshoot below 20 % for variations in the range 0.3b to 4b. Figure 13 shows one of the tests with a
    variation of 1.5b. For variations outside the mentioned range there are very large overshoots, yet it
    always reaches the steady state.""")

_PAPER: list[tuple[str, str, str, str, str, str, str, tuple[Run, ...], Any]] = [
    # name, figure, title, claim, source, measure, extra_runs, runs, evaluate
    ("paper-fig10", "Fig. 10", "small γ: slow adaptation",
     _GAMMA_CLAIM + " (Fig. 10: 'Response of the system with a gamma of 0.3e-14'.)",
     "section IV, tests with different values of gamma",
     _MEASURE_MRAC + " Plus the time θ1 first reaches 80 % of θ1*, against the good γ's.", "",
     (SLOW, GOOD), _fig10),
    ("paper-fig11", "Fig. 11", "large γ: oscillatory adaptation",
     _GAMMA_CLAIM + " (Fig. 11: 'Response of the system to a gamma of 30e-14'.)",
     "section IV, tests with different values of gamma", _MEASURE_MRAC, "", (OSC, GOOD), _fig11),
    ("paper-fig12", "Fig. 12", "the best γ, and γ ≈ 1/u_c²",
     _p("""The value with which it performed best was 3e-14 (Fig. 12). [Conclusion:] By experiment, a first
        approximation of the value of gamma could be the inverse of the reference (U_c) squared, and from
        there adjust until the right value is obtained."""),
     "section IV and section V (conclusions)", _MEASURE_MRAC, "", (SLOW, GOOD, OSC), _fig12),
    ("paper-fig7-9", "Figs. 7, 9", "the DSP listing at T = 100 µs",
     _p("""The model was discretized for a time T = 100 µs (eq. 19). [...] The main idea of figures 9 and 10
        [sic] is to show the simplicity of the implementation of the controller in the DSP. [Conclusion:]
        the implementation of the controller in the DSP is relatively simple, above all if one with
        floating-point operations is used."""),
     "sections II, III and V",
     _p("""The paper's listing (Figs. 7a, 9a, 9b) with its printed constants on the emulated TMS320C31
        (docs/kernels.md): cycles per sample from the instruction count, the share of T = 100 µs at 40 ns a
        cycle, and the arithmetic's overflow and saturation counters."""), "", (C31,), _c31),
    ("paper-fig13", "Fig. 13", "model gain b_m = 1.5 b", _BM_CLAIM, "section IV, tests changing the gain",
     _MEASURE_MRAC, "", (BM15,), _fig13),
    ("paper-bm-range", "section IV", "overshoot under 20 % for b_m from 0.3 b to 4 b", _BM_CLAIM,
     "section IV, tests changing the gain",
     _p(f"""services.offline.sweeps.bm_sweep: one run per b_m = q b, q in {', '.join(f'{q:g}' for q in
        BM_RATIOS)}, at γ = 1 and γ = 3; overshoot of y past its own settled value over all steps (the
        adaptation transient) and over the last two (adapted)."""),
     f"b_m/b in {', '.join(f'{q:g}' for q in BM_RATIOS)}, γ = 1 and 3 (22 runs)", (BM15,), _bm_range),
    ("paper-fig14", "Fig. 14", "model time constant 2.4 s: less overshoot", _TAU_CLAIM,
     "section IV, tests changing the pole",
     _MEASURE_MRAC + " The model keeps the plant's DC gain (b_m = a_m b/a).", "", (TAU24, GOOD, TAU04),
     _tau(TAU24, "2.4 (larger than 1.4)", True)),
    ("paper-fig15", "Fig. 15", "model time constant 0.4 s: more overshoot", _TAU_CLAIM,
     "section IV, tests changing the pole",
     _MEASURE_MRAC + " The model keeps the plant's DC gain (b_m = a_m b/a).", "", (TAU04, GOOD, TAU24),
     _tau(TAU04, "0.4 (smaller than 1.4)", False)),
    ("paper-large-steps", "section IV", "large reference steps",
     _p("""Making abrupt changes in the reference, the controller has problems in the transient since the
        overshoot becomes very large; however it always settles at the desired reference level."""),
     "section IV, last paragraph",
     _MEASURE_MRAC + " The good-γ loop (γ = 1, tuned for 1 V) with a 0/10 V square against the 0/1 V file.",
     "", (GOOD, GOOD_10V), _large_steps),
    ("paper-normalized", "section V", "γ adjusted to the reference (normalized MIT rule)",
     _p("""For large changes of the reference there is a large overshoot; this could be solved (it is being
        worked on) by a dynamic adjustment of gamma depending on the value of the reference."""),
     "section V (conclusions)",
     _p("""The normalized MIT rule (update divided by α + φᵀφ) against the plain rule with the same γ = 3 at
        0/1 V and 0/10 V: the relative IAE (IAE of y - y_m divided by the amplitude) at both sizes, and the
        ringing of e at 10 V."""), "", (NORM_1V, NORM_10V, PLAIN_1V, PLAIN_10V), _normalized),
]

_THESIS_2: list[tuple[str, str, str, str, str, str, tuple[Run, ...], Any]] = [
    # name, figure, title, claim, source, measure, runs, evaluate
    ("thesis-table-2.3.5", "table 2.3.5", "Lagrange design of the numerical example",
     _p("""The design procedure is illustrated by controlling a first-order plant with dead time [eq. 2.56]
        with K_p = 1, T_p = 2, τ = 1 [eq. 2.57], Ts = 0.25 s, G_p(q) = 0.1175 q^-5/(1 - 0.8825 q^-1) [eq.
        2.58]; the specifications were given as G_d(q) = 0.1106 q^-5/(1 - 0.7788 q^-1) [eq. 2.59] at 3
        frequency points Ω = {0, 5.0265, 10.0531}. The controller parameters are given in the following
        table: A(k) 1.000, 0.069, 0.063; B(k) 0.000, -0.080, -0.019; c(k) 1.000, 2.123, 2.124; d(k) 0.000,
        -0.639, 1.703."""), "section 2.3.5",
     _p("""services/algorithms/design/lagrange.py design_from_params(..., convention="thesis", mu=0.99): the
        plant's response A + jB at Ω (eq. 2.17) and the coefficients c, d (eqs. 2.37, 2.53), each against
        the printed value."""), (), _table_2_3_5),
    ("thesis-ilustr3", "Ilustr. 3", "closed-loop step response of the 2.3.5 design",
     _p("""In the following graph one can see the desired closed-loop response and the response obtained
        with the controller and the plant to a step input. The overshoot that appears is due to the dead
        time being very large (4 samples). [G_d of eq. 2.59] corresponds to a system with time constant
        equal to 1 and steady-state gain equal to 0.5."""), "section 2.3.5",
     _p("""metrics.step_metrics of y and of G_d r (the controller's y_m) after the unit step at 1 s: settled
        value, overshoot past it, 10-90 % rise and 2 % settling time."""), (LAGRANGE,), _ilustr3),
    ("thesis-ilustr9", "Ilustr. 9", "the static gain depends on the operating range",
     _p("""The heat exchanger presents some nonlinearities due to the actuator and the sensor that show as
        variations of the static gain of the process in different operating ranges. [...] [Ilustr. 9] shows
        the identified value of the static gain A(0) in different operating ranges when the plant was
        excited by a random signal uniformly distributed in [0, 1] plus a DC component."""),
     "sections 3.4.1 and 3.4.3",
     _p("""metrics.plateaus over the DC levels (means of u and y over the last 40 s of each 60 s level, open
        loop u = r, throttle 90°): the secant gain y/u per level and the slope between levels."""),
     (STATIC_GAIN,), _ilustr9),
]

_THESIS_4: list[tuple[str, str, str, str, str, str, tuple[Run, ...], Any]] = [
    ("thesis-ilustr23", "Ilustr. 23", "precompensated vs original loop (section 4.4)",
     _p("""In the upper graph of Ilustr. 23 one can see the output y of the original system and of the
        compensated system, and in the lower graph the tracking error in both cases. The original system
        always has a steady-state error and it worsens when the value of the parameter K_p changes, while
        with the precompensator the desired performance is obtained."""), "section 4.4, eqs. 4.17-4.20",
     _p("""metrics.plateaus: mean r - y over the last second of every plateau of the square reference (cut
        where K_p changes), with and without the precompensator."""), (PRECOMP, UNCOMP), _ilustr23),
    ("thesis-ilustr24", "Ilustr. 24", "the estimate b̂ (section 4.4)",
     _p("""[The desired performance is obtained] due to the adaptation of the parameter [b̂], as can be seen
        in Ilustr. 24. The steady-state gains of the closed loop are b* = 0.667 for 0 ≤ t < 25 s and 0.167
        for t ≥ 25 s [eq. 4.19]."""), "section 4.4, eq. 4.19",
     _p("""b̂ at the last sample before K_p drops and at the end, against b* = K_c K_p/(1 + K_c K_p) (eq.
        4.4) from the plant's truth."""), (PRECOMP,), _ilustr24),
    ("thesis-ilustr27", "Ilustr. 27", "thermal process without the precompensator",
     _p("""For the first experiment, one can see in Ilustr. 27 that the performance is poor in steady state,
        since at all times there is a regulation error, and it worsens when the dynamics change [the
        throttle opened from 60° to 90° and then to 120°, a square reference between 3 and 4]."""),
     "section 4.6",
     _p("""metrics.plateaus: mean r - y over the last second of every plateau, cut at the throttle changes,
        on the PT326 model (docs/pt326.md)."""), (THERMAL_OFF,), _ilustr27),
    ("thesis-ilustr28", "Ilustr. 28", "thermal process with the precompensator",
     _p("""For the second experiment the adaptive precompensation was used and the results can be seen in
        Ilustr. 28, where one sees that the steady-state error is corrected."""), "section 4.6",
     _p("""metrics.plateaus as for Ilustr. 27, with the precompensator; each plateau's |r - y| against the
        original loop's on the same plateau."""), (THERMAL_ON, THERMAL_OFF), _ilustr28),
    ("thesis-ilustr29", "Ilustr. 29", "the estimate b̂ on the thermal process",
     _p("""[The steady-state error is corrected] due to the adaptation of the parameter [b̂], as can be seen
        in Ilustr. 29."""), "section 4.6",
     _p("""b̂ over the last second of each throttle segment, against the ratio y/rf of the operating point
        there (rf delayed by m, the regressor the estimator uses) and the local b* of eq. 4.4."""),
     (THERMAL_ON,), _ilustr29),
]


def registry() -> tuple[list[Reproduction], list[Section]]:
    """Every registered reproduction, in the seeds' order, plus sections for the ones that cannot run
    (with the reason): today only experiments/afrc_*.toml (Ilustr. 10-19) can be missing."""
    afrc, skipped = _afrc_entries()
    paper = [Reproduction(name, PAPER, fig, title, claim, source, measure, runs, ev, extra_runs=extra)
             for name, fig, title, claim, source, measure, extra, runs, ev in _PAPER]
    thesis = [Reproduction(name, THESIS, fig, title, claim, source, measure, runs, ev)
              for name, fig, title, claim, source, measure, runs, ev in _THESIS_2]
    thesis += afrc
    thesis += [Reproduction(name, THESIS, fig, title, claim, source, measure, runs, ev)
               for name, fig, title, claim, source, measure, runs, ev in _THESIS_4]
    thesis += _ch5_entries()
    return paper + thesis, skipped


# ------------------------------------------------------------------------------------ running

def run_entry(ctx: Runs, rep: Reproduction) -> Section:
    """Evaluate one reproduction into a page section; an exception becomes an 'error' section."""
    t0 = time.perf_counter()
    exps = [r.describe() for r in rep.runs] + ([rep.extra_runs] if rep.extra_runs else [])
    base = {"anchor": rep.name, "seed": rep.seed, "figure": rep.figure, "title": rep.title,
            "claim": rep.claim, "source": rep.source, "measure": rep.measure, "experiments": exps}
    try:
        out = rep.evaluate(ctx, rep)
    except Exception as exc:  # one broken entry must not hide the others' results
        return Section(**base, verdict=ERROR, headline=f"{type(exc).__name__}",
                       reason=f"the reproduction failed: {type(exc).__name__}: {exc}",
                       seconds=time.perf_counter() - t0)
    return Section(**base, measured=out.measured, headline=out.headline, verdict=out.verdict,
                   reason=out.reason,
                   plot=out.plot, steps=out.steps, notes=out.notes, seconds=time.perf_counter() - t0)


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def reproduce(entries: Sequence[Reproduction], out_dir: Path, skipped: Sequence[Section] = (),
              progress: Callable[[str], None] | None = None) -> tuple[Path, list[Section]]:
    """Run ``entries``, write ``out_dir``/reproduce.html and reproduce.json; returns the page's path."""
    say = progress or (lambda msg: None)
    ctx = Runs(say)
    sections = []
    for i, rep in enumerate(entries, 1):
        say(f"[{i}/{len(entries)}] {rep.name}: {rep.seed.split(' ')[0]} {rep.figure}, {rep.title}")
        sec = run_entry(ctx, rep)
        say(f"  -> {sec.verdict}: {sec.headline} ({sec.seconds:.2f} s)")
        sections.append(sec)
    sections += list(skipped)
    intro = ("<p>Each section below is one figure, table or claim of the two seeds: the paper on MIT-rule "
             "MRAC of a DC motor on a TMS320C31 (seed 000) and the thesis on Lagrange interpolation "
             "control and adaptive precompensation (seed 001). It quotes the seed (in English), says how "
             "the number is measured, gives the number and the verdict, and plots the run. Every run is "
             "<code>adaptlab simulate</code> of the experiment file named (the same numbers as a lockstep "
             "bus run); docs/experiments.md, docs/lagrange.md, docs/pt326.md and docs/precomp.md discuss "
             "them.</p>")
    text = page("adaptlab: the seeds reproduced", sections, intro=intro)
    out_dir.mkdir(parents=True, exist_ok=True)
    html_path = out_dir / "reproduce.html"
    html_path.write_text(text, encoding="utf-8")
    doc = [{"name": s.anchor, "seed": s.seed, "figure": s.figure, "title": s.title, "verdict": s.verdict,
            "headline": s.headline, "reason": s.reason,
            "measured": [{"quantity": q, "measured": m, "seed": e} for q, m, e in s.measured]}
           for s in sections]
    (out_dir / "reproduce.json").write_text(json.dumps(_json_safe(doc), indent=1, ensure_ascii=False),
                                            encoding="utf-8")
    return html_path, sections


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="adaptlab reproduce", description="Run every experiment that "
                                                                       "reproduces a figure, table or "
                                                                       "claim of the seeds and write one "
                                                                       "self-contained HTML page (claim, "
                                                                       "measured number, verdict, "
                                                                       "interactive plot per figure).")
    p.add_argument("--out", default="runs/reproduce", metavar="DIR",
                   help="where to write reproduce.html and reproduce.json (default %(default)s)")
    p.add_argument("--only", metavar="NAME,...", help="only these reproductions (see --list)")
    p.add_argument("--list", action="store_true", help="list the reproductions and exit")
    args = p.parse_args(argv)
    entries, skipped = registry()
    if args.list:
        for rep in entries:
            print(f"{rep.name:26s} {rep.seed.split(' ')[0]} {rep.figure}: {rep.title}")
        for s in skipped:
            print(f"{'(skipped)':26s} {s.seed.split(' ')[0]} {s.figure}: {s.reason}")
        return 0
    if args.only:
        want = [w.strip() for w in args.only.split(",") if w.strip()]
        names = {rep.name: rep for rep in entries}
        unknown = [w for w in want if w not in names]
        if unknown or not want:
            print(f"adaptlab reproduce: --only: unknown name(s) {', '.join(unknown) or '(none given)'}; "
                  f"known: {', '.join(names)}", file=sys.stderr)
            return 2
        entries, skipped = [names[w] for w in want], []

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        path, sections = reproduce(entries, Path(args.out), skipped, say)
    except OSError as exc:
        print(f"adaptlab reproduce: cannot write under {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    tally: dict[str, int] = {}
    for s in sections:
        tally[s.verdict] = tally.get(s.verdict, 0) + 1
    say(f"reproduce: {', '.join(f'{n} {v}' for v, n in tally.items())} in {time.perf_counter() - t0:.1f} s")
    print(path)
    return 1 if tally.get(ERROR) else 0


if __name__ == "__main__":
    sys.exit(main())
