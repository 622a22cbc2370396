"""The numbers and figures of docs/afrc.md: the adaptive compensator beside the fixed Lagrange
controller on the thesis's PT326 runs (section 3.4), from ``simulate`` results.

    .venv/bin/python -m services.offline.afrc_report [--plots docs/img] [--startup] [--robust]

Prints markdown tables: IAE of ``y - G_d r`` per throttle segment (0-100, 100-200, 200-300 s) for
each experiment pair and for ``γ`` variants of the adaptive runs, and per segment the time until y
stays within 10 % of ``G_d r`` with the largest relative error over its last 20 s; with
``--startup`` also the start-up table on the nominal FOPDT with another gain (γ against K).
``--plots DIR`` writes ``afrc_throttle.png`` and ``afrc_range.png``: y of both controllers against
G_d r, u, and the estimates A(k), B(k) with the plant's own values (band 0: the secant y/u of the
static curve at the present temperature, which is what the loop's static gain needs; bands k >= 1:
the linearization's response at ω_k). ``--robust`` prints only the table of the robust identifier
(thesis ch. V) on the robust, plain and noisy files; the reproduce entries use the same functions.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from services.algorithms.plants.fopdt import fopdt_coefficients
from services.core.experiment import load
from services.offline.metrics import iae
from services.offline.simulate import SimResult, simulate

REPO = Path(__file__).resolve().parents[2]
PAIRS = {  # figure name -> (adaptive, fixed) experiment files
    "throttle": ("experiments/afrc_pt326_throttle.toml", "experiments/pt326_thermal_fixed.toml"),
    "range": ("experiments/afrc_pt326_range.toml", "experiments/pt326_range_fixed.toml"),
}
SEGMENTS = ((0.0, 100.0), (100.0, 200.0), (200.0, 300.0))
SLOW_BAND0 = {"controller.params.gamma": [0.03, 0.1, 0.1, 0.1]}
VARIANTS = ({}, {"controller.params.gamma": 0.03}, SLOW_BAND0,
            {"controller.params.stability_model": "identified"})
FIGURE_VARIANTS = {("range", 2): "afrc_range_gamma0.png"}  # (pair, index in VARIANTS) -> file


def run(path: str, overrides: dict[str, Any] | None = None) -> SimResult:
    return simulate(load(REPO / path, overrides or {}))


def segment_iae(res: SimResult) -> list[float]:
    """IAE of y - G_d r (trapezoid, V·s) over each throttle segment."""
    out = []
    for a, b in SEGMENTS:
        m = (res.t >= a) & (res.t <= b)
        out.append(iae(res.t[m], res.y[m], res.outputs["ym"][m]))
    return out


RECOVERY_BAND = 0.10  # |y - G_d r| within 10 % of G_d r
LAST = 20.0  # s, the end of a segment whose largest relative error is reported


def segment_recovery(res: SimResult, y: np.ndarray | None = None) -> list[tuple[float | None, float]]:
    """Per throttle segment: the time from its start to the first sample from which
    ``|y - G_d r| <= 10 % |G_d r|`` holds to the segment's end (None: not by its end), and the
    largest ``|y - G_d r|/|G_d r|`` over its last 20 s. ``y``: another output (the noise-free one)."""
    t, ym = res.t, res.outputs["ym"]
    y = res.y if y is None else y
    out: list[tuple[float | None, float]] = []
    for a, b in SEGMENTS:
        m = (t >= a) & (t < b)
        tt, err, ref = t[m], np.abs(y[m] - ym[m]), np.abs(ym[m])
        bad = np.nonzero(~(err <= RECOVERY_BAND * ref))[0]
        if bad.size == 0:
            settle: float | None = 0.0
        elif bad[-1] == tt.size - 1:
            settle = None
        else:
            settle = float(tt[bad[-1] + 1] - a)
        last = tt >= b - LAST
        out.append((settle, float(np.max(err[last] / ref[last]))))
    return out


# ---- the robust identifier, noise, probing (thesis ch. V; docs/afrc.md) ----

# the plain identifier on a robust file: the monitor and the dynamic normalization off
ROBUST_OFF = {"controller.params.excitation_window": 0, "controller.params.normalization": 0.0,
              "controller.params.prefilter": 0.0, "controller.params.lag0": 0}
PROBE_OFF = {"controller.params.probe_amplitude": 0.0}
CYCLE_S = 30.0  # s: the end of a segment over which A(0)'s swing is measured
CYCLE_SLACK = 0.05  # A(0) may swing this much more than the plant's secant without a limit cycle


def true_output(res: SimResult, plant_params: dict[str, Any]) -> np.ndarray:
    """The PT326 model's noise-free output per tick: its sensor curve at the truth's temperature."""
    from services.algorithms.plants.pt326 import Pt326Plant, sensor_volts

    p = Pt326Plant(ts=0.25, **{k: v for k, v in plant_params.items() if k != "ts"})
    return np.array([sensor_volts(th, p.sensor_B, p.sensor_zero, p.sensor_full)
                     for th in res.truth["temperature"]])


def segment_ends(res: SimResult) -> list[int]:
    """The index of each throttle segment's last sample."""
    return [int(np.flatnonzero(res.t < b)[-1]) for _, b in SEGMENTS]


def secant_gap(res: SimResult, y: np.ndarray | None = None) -> list[tuple[float, float]]:
    """Per segment end: ``A(0)`` (clamped, as designed with) and the plant's secant ``y/u_eq``."""
    y = res.y if y is None else y
    u_eq = res.truth["u_eq"]
    return [(float(res.outputs["A0"][j]), float(y[j] / u_eq[j])) for j in segment_ends(res)]


def a0_swing(res: SimResult) -> list[tuple[float, float]]:
    """Per segment: max - min over its last 30 s, relative to the mean there, of ``A(0)`` and of the
    plant's secant ``y/u_eq``. A limit cycle swings A(0) far more than the plant's gain moves (1.3
    against 0.5 on the plain range run); a settled estimate follows the operating point only."""
    sec = res.y / res.truth["u_eq"]
    out = []
    for _, b in SEGMENTS:
        m = (res.t >= b - CYCLE_S) & (res.t < b)
        x, g = res.outputs["A0"][m], sec[m]
        out.append((float((x.max() - x.min()) / abs(x.mean())), float((g.max() - g.min()) / abs(g.mean()))))
    return out


def band_errors(res: SimResult, omega: list[float], ts: float) -> list[np.ndarray]:
    """Per segment end: ``|Â(k) + jB̂(k) - G(k)|/|G(k)|`` for every band, ``G`` the plant's own
    (plant_values: the secant for band 0, the small-signal FOPDT at ω_k for k >= 1)."""
    truth = plant_values(res, omega, ts)
    o = res.outputs
    out = []
    for j in segment_ends(res):
        est = np.array([o[f"Af{k}"][j] + 1j * o[f"Bf{k}"][j] for k in range(len(omega))])
        out.append(np.abs(est - truth[j]) / np.abs(truth[j]))
    return out


def tracking_rms(res: SimResult, after: float = 0.0) -> float:
    """RMS of ``y - G_d r`` from ``after`` seconds on."""
    e = (res.y - res.outputs["ym"])[res.t >= after]
    return float(np.sqrt(np.mean(e * e)))


def recovery_cell(settle: float | None, worst: float) -> str:
    return f"{'never' if settle is None else f'{settle:.2f} s'}; {100 * worst:.1f} %"


def plant_values(res: SimResult, omega: list[float], ts: float) -> np.ndarray:
    """Per tick and band: the secant y/u_eq (k = 0) and the small-signal FOPDT's G(e^{jω_k Ts})."""
    tr = res.truth
    out = np.empty((res.t.size, len(omega)), dtype=complex)
    out[:, 0] = res.y / tr["u_eq"]
    zi = np.exp(-1j * np.asarray(omega[1:]) * ts)
    for i in range(res.t.size):
        phi, b1, b2, d = fopdt_coefficients(tr["K"][i], tr["T"][i], tr["tau"][i], ts)
        out[i, 1:] = zi ** (d + 1) * (b1 + b2 * zi) / (1.0 - phi * zi)
    return out


def plot_pair(ad: SimResult, fx: SimResult, omega: list[float], ts: float, title: str,
              out: Path) -> Path:
    fig = Figure(figsize=(10, 11))
    axs = fig.subplots(4, 1, sharex=True)
    t = ad.t
    ax = axs[0]
    ax.plot(t, ad.outputs["ym"], color="k", ls="--", lw=1.2, label="$G_d r$ (desired)")
    ax.plot(t, ad.y, color="C0", label="y, adaptive (afrc)")
    ax.plot(fx.t, fx.y, color="C3", alpha=0.8, label="y, fixed Lagrange")
    ax.set_ylabel("output [V]")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax = axs[1]
    ax.plot(t, ad.u, color="C0", label="u, adaptive")
    ax.plot(fx.t, fx.u, color="C3", alpha=0.8, label="u, fixed")
    ax.set_ylabel("control u [V]")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    truth = plant_values(ad, omega, ts)
    for ax, part, name in ((axs[2], "real", "A"), (axs[3], "imag", "B")):
        for k in range(len(omega)):
            if part == "imag" and k == 0:
                continue
            ax.plot(t, ad.outputs[f"{name}{k}"], color=f"C{k}", label=f"${name}({k})$, ω = {omega[k]:g}")
            ax.plot(t, getattr(truth[:, k], part), color=f"C{k}", ls=":", lw=1.0)
        ax.set_ylabel(f"{name}(k): estimate (—), plant (⋯)")
        ax.legend(loc="upper right", fontsize=8, ncol=4)
    for ax in axs:
        for a, _ in SEGMENTS[1:]:
            ax.axvline(a, color="0.6", lw=0.8)
        ax.grid(True, alpha=0.3)
    axs[-1].set_xlabel("time t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(out, format="png", dpi=100)
    return out


def _fmt(v: float) -> str:
    return "diverged" if not math.isfinite(v) else f"{v:.1f}"


def tables(plots: Path | None) -> str:
    lines = []
    recovery: list[tuple[str, SimResult]] = []
    for name, (ad_path, fx_path) in PAIRS.items():
        fx = run(fx_path)
        recovery.append((f"{name}, fixed", fx))
        lines += [f"### {name}: {ad_path} against {fx_path}", "",
                  "| controller | IAE 0-100 s | IAE 100-200 s | IAE 200-300 s | total | refused redesigns "
                  "(unstable / infeasible) | clamp hits |", "|---|---:|---:|---:|---:|---:|---:|"]
        seg = segment_iae(fx)
        figures: list[Path] = []
        lines.append(f"| fixed Lagrange | {' | '.join(_fmt(v) for v in seg)} | {_fmt(sum(seg))} | - | - |")
        for ov in VARIANTS:
            ad = run(ad_path, ov)
            seg = segment_iae(ad)
            o = ad.outputs
            what = "adaptive, as the file" if not ov else "adaptive, " + ", ".join(
                f"{k.split('.')[-1]} = {v}" for k, v in ov.items())
            lines.append(f"| {what} | {' | '.join(_fmt(v) for v in seg)} | {_fmt(sum(seg))} | "
                         f"{o['unstable_count'][-1]:.0f} / {o['infeasible_count'][-1]:.0f} | "
                         f"{o['clamp_hits'][-1]:.0f} |")
            i = VARIANTS.index(ov)
            if i in (0, VARIANTS.index(SLOW_BAND0)):
                recovery.append((f"{name}, adaptive " + ("γ = 0.1" if i == 0 else "γ(0) = 0.03"), ad))
            fname = f"afrc_{name}.png" if not ov else FIGURE_VARIANTS.get((name, i))
            if fname is not None and plots is not None:
                exp = load(REPO / ad_path)
                omega = list(exp.controller.params["omega"])
                extra = "" if not ov else " with " + ", ".join(f"{k.split('.')[-1]} = {v}"
                                                                for k, v in ov.items())
                figures.append(plot_pair(ad, fx, omega, exp.ts, f"{Path(ad_path).name}{extra} "
                                         f"against {Path(fx_path).name}", plots / fname))
        lines.append("")
        lines += [f"(figure: {f})" for f in figures] + ([""] if figures else [])
    lines += [f"Time from each segment's start until |y - G_d r| stays within "
              f"{100 * RECOVERY_BAND:.0f} % of G_d r; the largest relative error over its last "
              f"{LAST:.0f} s:", "", "| run | " + " | ".join(f"{a:.0f}-{b:.0f} s" for a, b in SEGMENTS)
              + " |", "|---|" + "---|" * len(SEGMENTS)]
    for what, res in recovery:
        lines.append(f"| {what} | " + " | ".join(recovery_cell(*c) for c in segment_recovery(res))
                     + " |")
    return "\n".join(lines)


def startup(gammas: tuple[float, ...] = (0.1, 0.03, 0.01),
            gains: tuple[float, ...] = (0.6, 0.8, 1.0, 1.3, 1.6, 2.0), n: int = 800) -> str:
    """Start-up on the FOPDT of eq. 2.57 with gain K from its steady state at y = 3 V, under the
    reference of section 3.4, u in 0..10 V: the largest |y - G_d r|/G_d r over the last 20 s."""
    from services.algorithms.controllers.afrc import AfrcController
    from services.algorithms.controllers.lagrange import LagrangeController
    from services.algorithms.plants.fopdt import FopdtPlant

    exp = load(REPO / PAIRS["throttle"][0])
    params = dict(exp.controller.params)
    ts = exp.ts
    fixed_keys = ("plant_num", "plant_den", "plant_delay", "desired_num", "desired_den",
                  "desired_delay", "omega", "u_min", "u_max")

    def tail_error(ctl: Any, K: float) -> float:
        p = FopdtPlant(ts=ts, K=K, T=2.0, tau=1.0, y0=3.0, u0=3.0 / K)
        ps, s = p.initial_state(), ctl.initial_state()
        err = []
        for k in range(n):
            y = p.output(ps, k)
            s, o = ctl.step(s, 12.0 + 3.0 * math.sin(0.0628 * k * ts), y)
            ps = p.step(ps, o["u"], k)
            err.append(abs(y - o["ym"]) / o["ym"] if o["ym"] > 0 else 0.0)
        return max(err[-int(20 / ts):])

    head = "| controller | " + " | ".join(f"K = {K:g}" for K in gains) + " |"
    lines = [head, "|---|" + "---:|" * len(gains)]
    for g in gammas:
        ctl = AfrcController(ts=ts, **{**params, "gamma": g})
        lines.append(f"| adaptive, γ = {g:g} | " + " | ".join(f"{tail_error(ctl, K):.3f}" for K in gains)
                     + " |")
    fixed = LagrangeController(ts=ts, **{k: params[k] for k in fixed_keys})
    lines.append("| fixed Lagrange | " + " | ".join(f"{tail_error(fixed, K):.3f}" for K in gains) + " |")
    return "\n".join(lines)


ROBUST_RUNS = (  # (label, file, overrides) of docs/afrc.md's robust and noise tables
    ("range, plain", "experiments/afrc_pt326_range.toml", {}),
    ("range, robust", "experiments/afrc_pt326_range_robust.toml", {}),
    ("throttle, plain", "experiments/afrc_pt326_throttle.toml", {}),
    ("throttle, robust", "experiments/afrc_pt326_throttle_robust.toml", {}),
    *((f"{run}, σ = 0.{tag} V, {what}", f"experiments/robust_noise{tag}_{run}.toml", over)
      for tag in ("02", "05") for run in ("range", "throttle")
      for what, over in (("robust", {}), ("plain", ROBUST_OFF))))


def robust_tables() -> str:
    """The robust identifier's table (thesis ch. V): IAE, the settle time on the noise-free output
    with the worst relative error over each segment's last 20 s, and A(0) against the secant."""
    lines = ["| run | IAE (V·s) | settled after (noise-free y; worst over the last 20 s) | "
             "A(0) / secant at the segment ends |", "|---|---:|---|---|"]
    for label, path, over in ROBUST_RUNS:
        exp = load(REPO / path, over)
        res = simulate(exp)
        yt = true_output(res, exp.plant_params)
        cells = " / ".join(recovery_cell(*c) for c in segment_recovery(res, yt))
        gap = ", ".join(f"{a:.3f} / {b:.3f}" for a, b in secant_gap(res, yt))
        lines.append(f"| {label} | {sum(segment_iae(res)):.1f} | {cells} | {gap} |")
    return "\n".join(lines)


def probe_open_loop(n: int = 4000, amps: tuple[float, ...] = (0.3, 0.2, 0.2)) -> str:
    """The probing files' sines identified in open loop on the PT326 model at a fixed operating
    point, with and without a 1 V slow sine at the reference's 0.0628 rad/s on top: the relative
    error of bands 1-3 against the small-signal FOPDT at u0 after n samples (γ = 0.1, the probing
    files' m0)."""
    from services.algorithms.identification.frequency import FrequencyIdentifier
    from services.algorithms.plants.pt326 import Pt326Plant

    ts, om = 0.25, [0.0, 1.0, 5.0, 10.0]
    zi = np.exp(-1j * np.array(om[1:]) * ts)
    lines = ["| throttle, u0 | slow sine | bands 1 / 2 / 3 off the small-signal response |", "|---|---|---|"]
    for th, u0 in ((20.0, 2.5), (40.0, 3.5), (170.0, 4.0)):
        p = Pt326Plant(ts=ts, throttle=th, u0=u0)
        ss = p.small_signal(u0)
        phi, b1, b2, d = fopdt_coefficients(ss.K, ss.T, ss.tau, ts)
        truth = zi ** (d + 1) * (b1 + b2 * zi) / (1.0 - phi * zi)
        for slow in (0.0, 1.0):
            ident = FrequencyIdentifier(ts, om, gamma=0.1, m0=[1.0, 1.0, 0.01, 0.01])
            s, st = ident.initial_state(at_rest=False), p.initial_state()
            for k in range(n):
                u = u0 + slow * math.sin(0.0628 * k * ts) + sum(
                    a * math.sin(w * ts * k) for a, w in zip(amps, om[1:], strict=True))
                s = ident.advance(s, u, p.output(st, k))
                st = p.step(st, u, k)
            a, b = ident.response(s)
            err = np.abs((a + 1j * b)[1:] - truth) / np.abs(truth)
            lines.append(f"| {th:g}°, {u0:g} V | {slow:g} V | " + " / ".join(f"{100 * x:.1f} %" for x in err)
                         + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.offline.afrc_report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plots", metavar="DIR", help="write afrc_throttle.png and afrc_range.png there")
    ap.add_argument("--startup", action="store_true", help="also the start-up table (gamma against K)")
    ap.add_argument("--robust", action="store_true",
                    help="only the robust identifier's tables (thesis ch. V, docs/afrc.md)")
    args = ap.parse_args(argv)
    if args.robust:
        print(robust_tables())
        print(probe_open_loop())
        return 0
    print(tables(Path(args.plots) if args.plots else None))
    if args.startup:
        print(startup())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
