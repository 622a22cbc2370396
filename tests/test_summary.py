"""Summary metrics checked against closed-form signals (not against the code itself)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad

from services.logger.mcap_io import McapLog
from services.offline.metrics import finite_max, iae, max_overshoot, overshoot, step_overshoots
from services.offline.summary import summarize, tick_gaps


def second_order_step(t: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), zero for t < 0."""
    t = np.asarray(t, dtype=float)
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    tt = np.maximum(t, 0.0)
    y = 1 - np.exp(-zeta * wn * tt) / math.sqrt(1 - zeta**2) * np.sin(wd * tt + phi)
    return np.where(t >= 0, y, 0.0)


def textbook_overshoot_pct(zeta: float) -> float:
    return 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))


def test_generator_is_a_step_response() -> None:
    # y(0) = 0, y'(0) = 0, y(inf) = 1: guards the analytic signal the other tests rely on
    t = np.array([0.0, 1e-6, 50.0])
    y = second_order_step(t, 0.3, 2.0)
    assert abs(y[0]) < 1e-12 and abs(y[1]) < 1e-9 and abs(y[2] - 1) < 1e-9


def test_iae_exponential_and_sign_change() -> None:
    t = np.linspace(0, 5, 5001)
    assert iae(t, np.exp(-t), np.zeros_like(t)) == pytest.approx(1 - math.exp(-5), abs=1e-6)
    t = np.linspace(0, 2 * math.pi, 20001)
    assert iae(t, 1 + np.sin(t), np.ones_like(t)) == pytest.approx(4.0, abs=1e-6)
    # constant error 2 over [0, 1] is exact even with a missing (nan) sample in the middle
    t = np.linspace(0, 1, 11)
    y = np.full(11, 2.0)
    y[5] = np.nan
    assert iae(t, y, np.zeros(11)) == pytest.approx(2.0, abs=1e-12)
    assert math.isnan(iae(t[:1], y[:1], y[:1]))


def test_first_order_has_no_overshoot() -> None:
    t = np.linspace(0, 10, 10001)
    assert overshoot(1 - np.exp(-t / 0.7), 0.0, 1.0) == 0.0
    assert overshoot(1 + 2 * (1 - np.exp(-t)), 1.0, 3.0) == 0.0
    assert overshoot(3 - 4 * (1 - np.exp(-t)), 3.0, -1.0) == 0.0  # down-step


@pytest.mark.parametrize("zeta", [0.1, 0.3, 0.5, 0.7, 0.9])
def test_second_order_overshoot_matches_textbook(zeta: float) -> None:
    wn = 3.0
    t = np.linspace(0, 20, 200001)
    s = second_order_step(t, zeta, wn)
    expected = textbook_overshoot_pct(zeta)
    assert overshoot(s, 0.0, 1.0) == pytest.approx(expected, rel=1e-4)
    # step size and direction must not matter: 2 -> -1
    assert overshoot(2 - 3 * s, 2.0, -1.0) == pytest.approx(expected, rel=1e-4)
    with pytest.raises(ValueError):
        overshoot(s, 1.0, 1.0)


def _staircase(t: np.ndarray, times: list[float], levels: list[float]) -> np.ndarray:
    r = np.zeros_like(t)
    for ti, lv in zip(times, levels, strict=True):
        r[t >= ti] = lv
    return r


def test_step_overshoots_each_step_of_a_linear_system() -> None:
    zeta, wn = 0.5, 4.0
    t = np.linspace(0, 16, 16001)
    times, levels = [1.0, 6.0, 11.0], [1.0, -1.0, -0.5]
    r = _staircase(t, times, levels)
    # linear system: response = superposition of delayed step responses
    y = np.zeros_like(t)
    prev = 0.0
    for ti, lv in zip(times, levels, strict=True):
        y += (lv - prev) * second_order_step(t - ti, zeta, wn)
        prev = lv
    steps = step_overshoots(t, y, r)
    assert [s["t"] for s in steps] == pytest.approx(times)
    assert [(s["r_from"], s["r_to"]) for s in steps] == [(0.0, 1.0), (1.0, -1.0), (-1.0, -0.5)]
    for s in steps:
        assert s["overshoot_pct"] == pytest.approx(textbook_overshoot_pct(zeta), abs=0.01)
    # the first-order response to the same reference never overshoots
    y1 = np.zeros_like(t)
    prev = 0.0
    for ti, lv in zip(times, levels, strict=True):
        y1 += (lv - prev) * np.where(t >= ti, 1 - np.exp(-(t - ti) / 0.5), 0.0)
        prev = lv
    assert [s["overshoot_pct"] for s in step_overshoots(t, y1, r)] == [0.0, 0.0, 0.0]


def test_step_overshoots_initial_step_and_non_steps() -> None:
    t = np.linspace(0, 10, 10001)
    s = second_order_step(t, 0.3, 3.0)
    r = np.ones_like(t)  # reference already at 1 when the record starts, y at 0
    assert step_overshoots(t, s, r) == []
    (st,) = step_overshoots(t, s, r, initial_from=0.0)
    assert st["t"] == 0.0 and st["overshoot_pct"] == pytest.approx(textbook_overshoot_pct(0.3),
                                                                    rel=1e-3)
    assert step_overshoots(t, s, np.sin(t)) == []  # a sampled sine is not a staircase
    r_nan = _staircase(t, [2.0], [1.0])
    r_nan[3000:3010] = np.nan  # dropped reference samples hold the last value
    assert len(step_overshoots(t, s, r_nan)) == 1


def test_tick_gaps() -> None:
    ks = [k for k in range(100) if k not in (10, 11, 50)]
    g = tick_gaps(ks)
    assert (g["first_k"], g["last_k"], g["stride"]) == (0, 99, 1)
    assert g["missing"] == 3 and g["missing_ticks"] == [10, 11, 50]
    assert g["duplicates"] == 0 and g["out_of_order"] == 0
    dec = tick_gaps([k for k in range(0, 1000, 10) if k != 500])  # decimated topic
    assert dec["stride"] == 10 and dec["missing"] == 1
    g2 = tick_gaps([0, 1, 2, 2, 4, 3, 5])
    assert g2["missing"] == 0 and g2["duplicates"] == 1 and g2["out_of_order"] == 1
    assert tick_gaps([])["missing"] == 0


def test_summarize_synthetic_log(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    dt, n = 1e-3, 8001
    z_y, z_m, wn = 0.3, 0.7, 3.0
    dropped = set(range(200, 205))
    base = "adaptlab/l1/"
    with McapLog(p) as log:
        log.write(base + "run/status", {"state": "running", "k": 0}, 0)
        for k in range(n):
            t = k * dt
            y = float(second_order_step(np.array([t]), z_y, wn)[0])
            ym = float(second_order_step(np.array([t]), z_m, wn)[0])
            th1 = 2 - math.exp(-t) if k < n - 1 else math.nan  # last sample lost to NaN
            if k not in dropped:
                log.write(base + "plant/y", {"k": k, "t": t, "y": y}, k)
            log.write(base + "reference/r", {"k": k, "t": t, "r": 1.0}, k)
            log.write(base + "controller/mit/u", {"k": k, "t": t, "u": 0.0, "controller": "mit",
                                         "epoch": 0}, k)
            log.write(base + "controller/mit/state", {"k": k, "t": t, "u": 0.0, "theta1": th1,
                      "theta2": 0.5, "ym": ym, "e": y - ym, "clamps": 0}, k)
            if k % 10 == 0 and k != 3000:
                log.write(base + "controller/c/diag", {"k": k, "t": t, "late": 0}, k)
        log.write(base + "run/status", {"state": "done", "k": n - 1}, n)
        log.write(base + "rejects/controller", {"bad_type": 2}, n)
    out = summarize(p)
    json.dumps(out, allow_nan=False)  # the CLI prints it: must be strict JSON
    T = (n - 1) * dt
    exact, _ = quad(lambda s: abs(second_order_step(np.array([s]), z_y, wn)[0]
                                  - second_order_step(np.array([s]), z_m, wn)[0]),
                    0, T, limit=200)
    assert out["loop"] == "l1" and out["n_ticks"] == n
    assert out["duration_s"] == pytest.approx(T)
    assert out["iae"] == pytest.approx(exact, rel=1e-4)
    # overshoot is measured against the value the response has reached at the window's end
    for key, z in (("overshoot_y_pct", z_y), ("overshoot_ym_pct", z_m)):
        peak = 1 + textbook_overshoot_pct(z) / 100
        end = float(second_order_step(np.array([T]), z, wn)[0])
        assert out[key] == pytest.approx((peak - end) / end * 100, rel=1e-3)
    assert len(out["steps"]) == 1 and out["steps"][0]["r_from"] == pytest.approx(0, abs=1e-12)
    assert out["final"]["theta1"] == pytest.approx(2 - math.exp(-(n - 2) * dt))
    assert out["final"]["theta2"] == 0.5
    assert out["counts"][base + "plant/y"] == n - len(dropped)
    assert out["counts"][base + "run/status"] == 2
    assert out["counts"][base + "rejects/controller"] == 1
    gaps = out["gaps"]
    assert gaps[base + "plant/y"]["missing_ticks"] == sorted(dropped)
    assert gaps[base + "controller/mit/u"]["missing"] == 0
    assert gaps[base + "controller/c/diag"]["stride"] == 10
    assert gaps[base + "controller/c/diag"]["missing"] == 1
    assert base + "run/status" not in gaps and base + "rejects/controller" not in gaps


def test_settling_time_of_a_first_order_step_is_tau_ln_50() -> None:
    """y = 1 - e^{-t/τ} enters the 2 % band for good at t = τ ln 50 (= 3.912 τ); with a dead time
    θ that moves by θ. Sampled at dt, the first sample inside: within one dt."""
    from services.offline.metrics import settling_time

    tau, theta, dt = 1.5, 0.7, 1e-3
    t = np.arange(0.0, 20.0, dt)
    y = np.where(t < theta, 0.0, 1.0 - np.exp(-(t - theta) / tau))
    assert settling_time(t, y, 0.0, 1.0) == pytest.approx(theta + tau * math.log(50), abs=dt)
    assert settling_time(t, 3.0 * y - 1.0, -1.0, 2.0) == pytest.approx(theta + tau * math.log(50), abs=dt)
    assert math.isnan(settling_time(t, np.zeros_like(t), 0.0, 0.0))  # no move, no settling
    ring = 1.0 - np.exp(-t) * np.cos(3 * t)  # still outside at the end of a short window: nan
    assert math.isnan(settling_time(t[:200], ring[:200], 0.0, 1.0))


def test_the_worst_overshoot_skips_steps_where_y_did_not_move():
    # one copy for the summary and the sweeps (services/offline/metrics.py)
    assert finite_max([1.0, math.nan, 3.0, math.inf, -2.0]) == 3.0
    assert math.isnan(finite_max([])) and math.isnan(finite_max([math.nan]))
    t = np.arange(40.0)
    r = np.where(t < 10, 0.0, np.where(t < 20, 1.0, 2.0))  # steps at 10 and 20
    y = np.concatenate([np.zeros(10), [1.3, 1.0] + [1.0] * 8, [2.0, 2.2] + [2.1] * 18])
    steps = step_overshoots(t, y, r)
    assert [s["overshoot_pct"] for s in steps] == pytest.approx([30.0, 100 * 0.1 / 1.1])
    assert max_overshoot(steps) == pytest.approx(30.0)
    assert math.isnan(max_overshoot(step_overshoots(t, np.ones(40), r)[1:]))


def test_summary_has_rise_time_iae_and_ise_per_step(tmp_path: Path) -> None:
    """y and y_m first-order steps of time constants a > b: rise time a ln 9, IAE of y - y_m
    a - b, ISE a/2 + b/2 - 2ab/(a + b) (windows long enough for the tails to vanish)."""
    a, b, dt, n = 0.8, 0.5, 1e-3, 20001
    p = tmp_path / "fo.mcap"
    base = "adaptlab/l1/"
    with McapLog(p) as log:
        for k in range(n):
            t = k * dt
            y, ym = 1 - math.exp(-t / a), 1 - math.exp(-t / b)
            log.write(base + "plant/y", {"k": k, "t": t, "y": y}, k)
            log.write(base + "reference/r", {"k": k, "t": t, "r": 1.0}, k)
            log.write(base + "controller/m/state", {"k": k, "t": t, "u": 0.0, "ym": ym, "e": y - ym}, k)
    out = summarize(p)
    json.dumps(out, allow_nan=False)
    (st,) = out["steps"]
    assert st["rise_y_s"] == pytest.approx(a * math.log(9), abs=2 * dt)
    assert out["rise_y_s"] == st["rise_y_s"]
    assert st["iae"] == pytest.approx(a - b, rel=1e-3)
    exact_ise = a / 2 + b / 2 - 2 * a * b / (a + b)
    assert st["ise"] == pytest.approx(exact_ise, rel=1e-3)
    assert out["ise"] == pytest.approx(exact_ise, rel=1e-3)
    from services.tools import format_summary

    text = format_summary(out)
    assert "rise time y" in text and "ISE of y - y_m" in text and "per reference step" in text
