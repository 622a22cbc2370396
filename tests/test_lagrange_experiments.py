"""The Lagrange and PT326 experiment files (issue 8, item 5): what docs/lagrange.md reports of them.

Each run is `simulate` of the file as shipped (in one process, lockstep). What follows from first
principles is derived here: the controller's taps from the interpolation conditions, the FOPDT
loop's whole response from its difference equations (so its settled value, overshoot and settling
time), the settled values of the PT326 loop from its static curve, and the desired response G_d r
in closed form. What is not (how the PT326's curvature shapes a transient, how far a fixed design
misses on it) is pinned to the numbers measured on 2026-12-23 and named so: a change there is a
change of behaviour to look at, not a proof of a wrong result. The bad-input rules of the design
and of the PT326 hold for experiment files as for the CLI: refused at load, exit 2, with a
message naming the value and the rule.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, adaptlab
from scipy import optimize, signal

from services.algorithms.controllers.lagrange import LagrangeController
from services.algorithms.plants.fopdt import fopdt_coefficients
from services.algorithms.plants.pt326 import Pt326Plant
from services.core.experiment import ExperimentError, load
from services.offline.simulate import simulate, simulate_to_mcap
from services.offline.summary import summarize

TS = 0.25


def _tf(num, den, delay: int, z: np.ndarray) -> np.ndarray:
    """``z^-delay num(z^-1)/den(z^-1)`` (coefficients in ascending powers of z^-1)."""
    return z ** (-delay) * np.polyval(num[::-1], 1 / z) / np.polyval(den[::-1], 1 / z)


def interpolating_taps(params: dict) -> np.ndarray:
    """The N = 2L + 1 FIR taps with G_c(e^{jω_k Ts}) = G_o/G_p, G_o = G_d/(1 - G_d), at each of
    the L + 1 design frequencies (docs/lagrange.md, step 1): 1 + 2L real linear conditions on N
    taps, so the μ = 1 design is this linear system's unique solution."""
    z = np.exp(1j * np.asarray(params["omega"]) * TS)
    gp = _tf(params["plant_num"], params["plant_den"], params["plant_delay"], z)
    gd = _tf(params["desired_num"], params["desired_den"], params["desired_delay"], z)
    target = gd / (1 - gd) / gp
    n = 2 * len(z) - 1
    rows, rhs = [], []
    for zk, tk in zip(z, target, strict=True):
        powers = zk ** -np.arange(n)
        rows.append(powers.real)
        rhs.append(tk.real)
        if zk.imag != 0:
            rows.append(powers.imag)
            rhs.append(tk.imag)
    return np.linalg.solve(np.array(rows), np.array(rhs))


def fopdt_loop(taps: np.ndarray, r: np.ndarray, K: float, T: float, tau: float) -> np.ndarray:
    """y of the unity-feedback loop u_k = Σ g_i e_{k-i}, e = r - y, around the exact ZOH of
    K e^{-τs}/(Ts + 1) from rest: y_{k+1} = φ y_k + b1 u_{k-d} + b2 u_{k-d-1} (fopdt.py's
    docstring), written out here, not taken from the plant or the loop under test."""
    phi, b1, b2, d = fopdt_coefficients(K, T, tau, TS)
    n = len(r)
    y, u, e = np.zeros(n + 1), np.zeros(n), np.zeros(n)
    for k in range(n):
        e[k] = r[k] - y[k]
        u[k] = sum(g * e[k - i] for i, g in enumerate(taps) if k >= i)
        y[k + 1] = (phi * y[k] + (b1 * u[k - d] if k >= d else 0.0)
                    + (b2 * u[k - d - 1] if k > d else 0.0))
    return y[:n]


def step_tail(taps: np.ndarray, K: float, T: float, tau: float, k: int) -> float:
    """How far the same loop's unit-step response can still be from its settled value k ticks
    after the step: Σ |r_i| |p_i|^k over the partial fractions r_i/(1 - p_i z^-1) of its
    closed-loop step response, the pole at 1 (the settled value) left out."""
    phi, b1, b2, d = fopdt_coefficients(K, T, tau, TS)
    num = np.convolve(np.concatenate([np.zeros(d + 1), [b1, b2]]), taps)
    den = num.copy()
    den[0] += 1.0
    den[1] -= phi
    res, poles, direct = signal.residuez(num, np.convolve(den, [1.0, -1.0]))
    assert not np.any(direct)
    moving = np.abs(poles - 1) > 1e-9
    return float(np.sum(np.abs(res[moving]) * np.abs(poles[moving]) ** k))


def test_lagrange_2_3_5_summary_has_the_documented_step(tmp_path: Path) -> None:
    """Section 2.3.5 on the FOPDT (Ilustr. 3), every number derived: the taps are the unique
    solution of the interpolation conditions; the loop's y is that of the loop's difference
    equations around the exact ZOH of K = 1, T = 2 s, τ = 1 s; it settles at
    K G_c(1)/(1 + K G_c(1)) = 0.5 (interpolation is exact at ω = 0: G_c(1) = G_o(1)/G_p(1) = 1),
    overshoots 13.04 % where G_d (a first-order lag) cannot, and settles (2 %) in 4.75 s against
    G_d's 5 s, which is its delay and ceil(ln 0.02/ln 0.7788) = 16 ticks; the summary reports
    all of them."""
    exp = load(EXPERIMENTS / "lagrange_2_3_5.toml")
    params = exp.controllers[0].params
    taps = np.asarray(LagrangeController.from_params(TS, params).taps)
    # the design: measured 4e-16 from the linear system's solution; 1e-12 is rounding of taps ~1
    assert taps == pytest.approx(interpolating_taps(params), abs=1e-12)
    res = simulate_to_mcap(exp, tmp_path / "l.mcap")
    oracle = fopdt_loop(taps, res.r, K=1.0, T=2.0, tau=1.0)
    # the loop: measured 2e-16; 1e-12 is rounding over 160 ticks of a loop with poles inside 0.82
    assert np.max(np.abs(res.y - oracle)) < 1e-12
    k_step = round(1.0 / TS)
    gc1 = float(np.sum(taps))
    y_ss = gc1 / (1 + gc1)
    assert gc1 == pytest.approx(1.0, abs=1e-12) and y_ss == pytest.approx(0.5, abs=1e-12)
    # 19 s after the step: measured 1.98e-7 from y_ss, the partial-fraction bound is 2.23e-7
    assert abs(res.y[k_step + 75] - y_ss) <= step_tail(taps, 1.0, 2.0, 1.0, 75)
    k_end = round(21.0 / TS)  # the high half of the square ends at 21 s
    win = oracle[k_step:k_end]
    overshoot = 100 * (win.max() - win[-1]) / (win[-1] - 0.0)
    outside = np.flatnonzero(np.abs(win - win[-1]) > 0.02 * win[-1])
    settling = (outside[-1] + 1) * TS
    p = -params["desired_den"][1]  # G_d's pole
    settling_gd = (params["desired_delay"] - 1 + math.ceil(math.log(0.02) / math.log(p))) * TS
    assert overshoot == pytest.approx(13.0, abs=0.05)  # docs/lagrange.md prints 13.0 %
    assert (settling, settling_gd) == (4.75, 5.0)  # as docs/lagrange.md prints them
    s = summarize(tmp_path / "l.mcap")
    first = s["steps"][0]
    assert (first["r_from"], first["r_to"]) == (0.0, 1.0)
    assert first["overshoot_y_pct"] == pytest.approx(overshoot, abs=1e-9)
    assert first["overshoot_ym_pct"] == 0.0  # a first-order lag's step never passes its end
    assert first["settling_y_s"] == settling
    assert first["settling_ym_s"] == settling_gd


# regression pins: measured on 2026-12-23 by `simulate` of the files as shipped (code of commit
# def914f), not derived. simulate is deterministic, so they hold to rounding (1e-9); the digits
# docs/lagrange.md prints are these, rounded.
PIN_PT326_STEP = {"y_before": 3.2479174811003, "step_end": 0.4985218564139,
                  "max_gap_to_fopdt": 0.0110023505662}
PIN_THERMAL = {170: {"y_min": 0.985944847211143, "y_max": 1.9190961128356698,
                     "rms": 1.4091038078017704},
               40: {"y_min": 1.630223185366827, "y_max": 3.103662288313293,
                    "rms": 0.5937586500758659}}
PIN_ABS = 1e-9


def test_pt326_at_calibration_follows_the_fopdt_run() -> None:
    """The same design on the PT326 at 90°, u = 5 V. Derived: the loop's settled value y solves
    y = steady_output(G_c(1)(r - y)) on the static curve; at r = 8.248 V that is the calibration
    point, y0 = 3.248 V (docs/pt326.md's table at u0 = 5 V, to its three decimals), and the 1 V
    step moves it by y1 - y0 = 0.4984 V, not the small-signal 0.5 (the curve bends). Pinned: the
    run's values, y before the step (still 9e-5 short of y0: the controller's start-up), the step
    19 s later, and how far its response strays from the FOPDT run's (0.011 V)."""
    exp_f, exp_p = load(EXPERIMENTS / "lagrange_2_3_5.toml"), load(EXPERIMENTS / "pt326_lagrange_2_3_5.toml")
    fopdt, pt = simulate(exp_f), simulate(exp_p)
    k_f, k_p, n = round(1.0 / TS), round(10.0 / TS), round(19.0 / TS) + 1
    step_f = fopdt.y[k_f : k_f + n]
    step_p = pt.y[k_p : k_p + n] - pt.y[k_p - 1]
    plant = Pt326Plant(ts=TS, throttle=90.0)
    gc1 = LagrangeController.from_params(TS, exp_p.controllers[0].params).static_gain()

    def settled(r: float) -> float:
        return optimize.brentq(lambda y: plant.steady_output(gc1 * (r - y)) - y, 0.0, 10.0,
                               xtol=1e-14)

    y0, y1 = settled(8.248), settled(9.248)
    assert y0 == pytest.approx(3.248, abs=5e-4 + 1e-12)  # measured 8.7e-6
    assert gc1 * (8.248 - y0) == pytest.approx(5.0, abs=5e-4 + 1e-12)  # r chosen for u = 5 V
    # the static curve explains the step: its y1 - y0 is 10 times nearer the run's step than
    # the small-signal 0.5 is (measured: 9.1e-5 against 1.5e-3)
    assert abs(step_p[-1] - (y1 - y0)) < abs(0.5 - (y1 - y0)) / 10
    assert pt.y[k_p - 1] == pytest.approx(PIN_PT326_STEP["y_before"], abs=PIN_ABS)
    assert step_p[-1] == pytest.approx(PIN_PT326_STEP["step_end"], abs=PIN_ABS)
    diff = float(np.max(np.abs(step_p - step_f)))
    assert diff == pytest.approx(PIN_PT326_STEP["max_gap_to_fopdt"], abs=PIN_ABS)


def _segment(res, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    sel = (res.t >= t0) & (res.t < t1)
    return res.y[sel], np.asarray(res.outputs["ym"])[sel]


def test_thermal_spec_fixed_controller_misses_on_both_throttles() -> None:
    """G_d = 0.02 q^-1/(1 - 0.92 q^-1), Ω = {0, 1, 5, 10}, fixed design, throttle 170° -> 40° ->
    170°. Derived: G_d r in closed form, the sine through G_d's frequency response plus the
    decaying start from y_m = 0 (so its range 2.26..3.54 V over 40-100 s and 140-200 s, as
    docs/lagrange.md prints). Pinned: y's range and RMS error over those windows (y far below
    G_d r at 170°, nearer, still below, at 40°: the fixed design misses the static gain)."""
    res = simulate(load(EXPERIMENTS / "pt326_thermal_fixed.toml"))
    assert res.diverged_at is None
    w, p = 2 * math.pi * 0.01, 0.92  # r = 12 + 3 sin(w t)
    gd = _tf([0.02], [1.0, -p], 1, np.exp(1j * w * TS))
    steady = 12.0 * 0.02 / (1 - p) + 3.0 * abs(gd) * np.sin(w * res.t + np.angle(gd))
    ym_exact = steady - steady[0] * p ** np.arange(res.t.size)  # y_m starts at 0
    # measured 4e-15; 1e-12 is rounding over 1200 ticks of a recursion with pole 0.92
    assert np.max(np.abs(np.asarray(res.outputs["ym"]) - ym_exact)) < 1e-12
    for throttle, (t0, t1) in ((170, (40.0, 100.0)), (40, (140.0, 200.0))):
        y, ym = _segment(res, t0, t1)
        assert (ym.min(), ym.max()) == (pytest.approx(2.26, abs=5e-3), pytest.approx(3.54, abs=5e-3))
        pin = PIN_THERMAL[throttle]
        assert (y.min(), y.max()) == (pytest.approx(pin["y_min"], abs=PIN_ABS),
                                      pytest.approx(pin["y_max"], abs=PIN_ABS))
        assert math.sqrt(float(np.mean((y - ym) ** 2))) == pytest.approx(pin["rms"], abs=PIN_ABS)
        assert y.max() < ym.max() and y.min() < ym.min()  # below G_d r on both throttles


@pytest.mark.parametrize(("file", "override", "pattern"), [
    ("pt326_lagrange_2_3_5.toml", {"plant.throttle": 180.5},
     r"\[plant\]: throttle must be in \[0, 180\] degrees, got 180\.5"),
    ("pt326_lagrange_2_3_5.toml", {"plant.throttle": -1.0},
     r"throttle must be in \[0, 180\] degrees, got -1\.0"),
    ("pt326_thermal_fixed.toml", {"plant.events.0.set.throttle": 200.0},
     r"toml: \[plant\]\.events\[0\] \(t = 100 s\): throttle must be in \[0, 180\] degrees, got 200\.0"),
    ("pt326_swap.toml", {"plant.events.0.set.owner": "nope"},
     r"^[^:]*toml: \[plant\]\.events\[0\]\.set\.owner: expected one of the controllers "
     r"\['mrac', 'lagrange'\], got 'nope'$"),
    ("pt326_lagrange_2_3_5.toml", {"plant.throttle": math.inf}, r"throttle: expected a finite number"),
    ("lagrange_2_3_5.toml", {"controller.params.omega": [0.5, 5.0]},
     r"omega\[0\] = 0\.5 rad/s: the frequency set must start at 0"),
    ("lagrange_2_3_5.toml", {"controller.params.omega": [0.0, 5.0, 5.0]},
     r"omega\[2\] = 5\.0 repeats omega\[1\]"),
    ("lagrange_2_3_5.toml", {"controller.params.omega": [0.0, math.pi / TS]},
     r"omega\[1\] = 12\.566.* rad/s is >= π/ts"),
    ("lagrange_2_3_5.toml", {"controller.params.omega": [0.0, math.nan]},
     r"omega: expected a finite number"),
    ("lagrange_2_3_5.toml", {"controller.params.plant_num": []}, r"plant_num is empty"),
    ("lagrange_2_3_5.toml", {"controller.params.desired_den": [0.0, 1.0]},
     r"desired_den\[0\] = 0: the leading denominator coefficient must be nonzero"),
    ("lagrange_2_3_5.toml", {"controller.params.mu": 0.0}, r"mu = 0\.0: must be in \(0, 1\]"),
    ("lagrange_2_3_5.toml", {"controller.params.mu": 1.5}, r"mu = 1\.5: must be in \(0, 1\]"),
    ("lagrange_2_3_5.toml", {"controller.params.gain_floor": 0.2},
     r"\|G_p\| = 0\.106 at omega\[1\] = 5\.0265 rad/s is below gain_floor = 0\.2"),
])
def test_experiment_bad_input_refused_at_load(file: str, override: dict, pattern: str) -> None:
    with pytest.raises(ExperimentError, match=pattern):
        load(EXPERIMENTS / file, override)


def test_experiment_bad_throttle_exits_2_from_the_cli() -> None:
    r = adaptlab("simulate", str(EXPERIMENTS / "pt326_lagrange_2_3_5.toml"),
                 "--set", "plant.throttle=190", check=False)
    assert r.returncode == 2, r.stderr
    assert "throttle must be in [0, 180] degrees, got 190.0" in r.stderr
