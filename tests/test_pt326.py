"""PT326 plant (docs/pt326.md) against first principles: the FOPDT step of eq. 2.56-2.58, textbook
thyristor and thermistor laws, step-test identification, and the documented directions of change."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from services.algorithms.plants.pt326 import (
    Pt326Plant,
    Pt326State,
    calibrate_heater_gain,
    relative_flow,
    small_signal,
)

THROTTLES = (20.0, 40.0, 60.0, 90.0, 120.0, 170.0)


def run(plant: Pt326Plant, u: np.ndarray, state: Pt326State | None = None, k0: int = 0,
        ) -> tuple[np.ndarray, Pt326State]:
    """Outputs y_k for k = k0 .. k0 + len(u) - 1 (y_k measured before u_k is applied), and the final state."""
    s = plant.initial_state() if state is None else state
    ys = []
    for i, uk in enumerate(u):
        ys.append(plant.output(s, k0 + i))
        s = plant.step(s, float(uk), k0 + i)
    return np.array(ys), s


def fopdt_step(K: float, T: float, tau: float, t: np.ndarray) -> np.ndarray:
    # unit step at t = 0 through K e^{-τs}/(Ts + 1): exact at any t, no discretization involved
    return np.where(t >= tau, K * -np.expm1(-np.clip(t - tau, 0.0, None) / T), 0.0)


def step_around(plant: Pt326Plant, u0: float, du: float, n: int) -> np.ndarray:
    """(y_k - y0)/du after a step u0 -> u0 + du at k = 0, from the steady state at u0."""
    p = plant.with_params(u0=u0)
    y, _ = run(p, np.full(n, u0 + du))
    return (y - y[0]) / du


def identify(plant: Pt326Plant, u0: float, du: float = 0.05) -> tuple[float, float, float]:
    """(K, T, τ) from a simulated step test: central difference of ±du steps (cancels the O(du²)
    term), K from the final value, T and τ from the straight line ln(1 - g/K) = -(t - τ)/T."""
    ts = plant.ts
    n = int(60.0 / ts)  # > 15 time constants at every throttle tested
    g = 0.5 * (step_around(plant, u0, du, n) + step_around(plant, u0, -du, n))
    K = g[-1]
    t = np.arange(n) * ts
    r = g / K
    m = (r > 0.05) & (r < 0.95)
    slope, icept = np.polyfit(t[m], np.log(1.0 - r[m]), 1)
    T = -1.0 / slope
    return K, T, icept * T


# ---- calibration: the thesis's nominal FOPDT (eq. 2.57) at throttle 90°, u0 = 5 V ----

# Linearization error bound (docs/pt326.md, "Calibration"). With y = h(Θ), Θ = filtered p(u), a step
# du gives Δy/du = K s(t) [1 + ½ (p''/p') du + ½ (h''/h'²) K s(t) du] + O(du²), s the unit FOPDT
# step. Over the whole 0-10 V, 20-70 °C range |p''/p'| <= 0.37 /V (act_curve 0.5: 2πa/(10·sqrt(1-a²)))
# and |h''/h'| <= 0.018 /°C with h' >= 0.155 V/°C, so |error| <= ½ du (0.37 + 0.018/0.155) for K s <= 1.
ONE_SIDED_PER_VOLT = 0.5 * (0.37 + 0.018 / 0.155)
# At the calibration point x0 = 0.5 the thyristor term vanishes (p'' ∝ sin 2πx0 = 0): the sensor's alone.
AT_CALIBRATION_PER_VOLT = 0.5 * 0.018 / 0.155


@pytest.mark.parametrize("ts", [0.25, 0.1, 0.3])  # 0.3 s: τ = 3 Ts + 0.1 s, a fractional delay
def test_small_signal_step_at_calibration_is_the_nominal_fopdt(ts: float) -> None:
    du = 0.1
    p = Pt326Plant(ts=ts)  # u0 = 0: cold start, then settle at 5 V first
    n_settle, n = int(80.0 / ts), int(20.0 / ts)
    _, s = run(p, np.full(n_settle, 5.0))
    y0 = p.output(s, n_settle)
    y, _ = run(p, np.full(n, 5.0 + du), s, n_settle)
    g = (y - y0) / du
    want = fopdt_step(1.0, 2.0, 1.0, np.arange(n) * ts)
    tol = AT_CALIBRATION_PER_VOLT * du  # 0.0058 for du = 0.1 V
    assert np.max(np.abs(g - want)) <= tol
    assert g[-1] == pytest.approx(1.0, abs=tol)


def test_sampled_small_signal_model_is_eq_2_58() -> None:
    # G_p(q) = 0.1175 q^-5/(1 - 0.8825 q^-1) at Ts = 0.25 s, printed to 4 decimals
    p = Pt326Plant(ts=0.25)
    g = 0.5 * (step_around(p, 5.0, 0.01, 60) + step_around(p, 5.0, -0.01, 60))  # central difference
    assert np.all(g[:5] == 0.0)  # four whole samples of dead time plus the ZOH sample
    assert g[5] == pytest.approx(0.1175, abs=5e-5)
    ratios = (g[7:40] - g[6:39]) / (g[6:39] - g[5:38])
    np.testing.assert_allclose(ratios, 0.8825, atol=5e-5)


@pytest.mark.parametrize("u0", [3.0, 7.5])
def test_linearization_error_is_second_order(u0: float) -> None:
    # away from the calibration point p'' != 0: one-sided error ∝ du, central-difference error ∝ du²
    p = Pt326Plant(ts=0.25)
    n = 80
    ref = small_signal(90.0, u0)
    want = fopdt_step(ref.K, ref.T, ref.tau, np.arange(n) * 0.25)

    def errors(du: float) -> tuple[float, float]:
        up, down = step_around(p, u0, du, n), step_around(p, u0, -du, n)
        return np.max(np.abs(up - want)), np.max(np.abs(0.5 * (up + down) - want))

    (e1, c1), (e2, c2) = errors(0.2), errors(0.1)
    assert e1 <= ONE_SIDED_PER_VOLT * 0.2
    assert e1 / e2 == pytest.approx(2.0, rel=0.1)
    assert c1 / c2 == pytest.approx(4.0, rel=0.1)


def test_default_heater_gain_is_the_calibrated_one() -> None:
    assert Pt326Plant(ts=1.0).heater_gain == pytest.approx(calibrate_heater_gain(), rel=1e-12)


# ---- the static maps against their textbook laws ----

def test_thyristor_is_the_phase_angle_law_and_saturates() -> None:
    # act_curve = 1: mean of sin² over the conduction interval [α, π], α = π (1 - u/10)
    theta = np.linspace(0.0, math.pi, 200_001)
    for u in (0.0, 1.0, 2.5, 5.0, 7.3, 10.0):
        alpha = math.pi * (1.0 - u / 10.0)
        on = theta >= alpha
        want = 2.0 * np.trapezoid(np.where(on, np.sin(theta) ** 2, 0.0), theta) / math.pi
        p = Pt326Plant(ts=1.0, act_curve=1.0)
        s = p.step(Pt326State(0.0, (0.0,) * (p.delay_samples + 1)), u, 0)
        assert s.p_past[0] == pytest.approx(want, abs=1e-4)  # the newest power in the delay line
    p = Pt326Plant(ts=1.0, act_curve=0.0)
    s0 = Pt326State(0.0, (0.0,) * (p.delay_samples + 1))
    assert p.step(s0, 3.7, 0).p_past[0] == pytest.approx(0.37, abs=1e-15)  # linear power stage
    assert p.step(s0, 15.0, 0).p_past[0] == 1.0 and p.step(s0, -3.0, 0).p_past[0] == 0.0


def test_sensor_is_an_ntc_divider_scaled_to_0_10_volts() -> None:
    B, zero, full, r25 = 3500.0, 20.0, 70.0, 10_000.0

    def r_ntc(c: float) -> float:
        return r25 * math.exp(B * (1.0 / (c + 273.15) - 1.0 / 298.15))

    r_fixed = r_ntc(0.5 * (zero + full))  # matched at mid-range

    def v(c: float) -> float:
        return r_fixed / (r_fixed + r_ntc(c))

    p = Pt326Plant(ts=1.0)
    for c in (15.0, 20.0, 33.3, 45.0, 61.0, 70.0, 85.0):
        want = 10.0 * (v(c) - v(zero)) / (v(full) - v(zero))
        assert p.output(Pt326State(c - p.ambient, ()), 0) == pytest.approx(want, abs=1e-12)


def test_input_saturates_at_0_and_10_volts() -> None:
    p = Pt326Plant(ts=0.25, u0=4.0)
    rng = np.random.default_rng(3)
    u = rng.uniform(-5.0, 15.0, 200)
    np.testing.assert_array_equal(run(p, u)[0], run(p, np.clip(u, 0.0, 10.0))[0])
    assert p.steady_output(12.0) == p.steady_output(10.0) and p.steady_output(-1.0) == p.steady_output(0.0)


def test_initial_state_is_the_steady_state_of_u0() -> None:
    for u0 in (0.0, 2.0, 5.0, 9.0):
        p = Pt326Plant(ts=0.25, u0=u0, throttle=40.0)
        y, _ = run(p, np.full(100, u0))
        np.testing.assert_allclose(y, y[0], atol=1e-12)


# ---- operating range (thesis 3.4.1, Ilustr. 9) and throttle (3.4, 4.6) ----

def static_slope(p: Pt326Plant, u: float, du: float = 0.01) -> float:
    # by simulation: hold u ± du for 40 time constants and difference the settled outputs
    n = int(40.0 * 4.0 / p.ts)
    hi = run(p.with_params(u0=u), np.full(n, u + du))[0][-1]
    lo = run(p.with_params(u0=u), np.full(n, u - du))[0][-1]
    return (hi - lo) / (2.0 * du)


def test_static_gain_depends_on_the_operating_range_as_documented() -> None:
    p = Pt326Plant(ts=0.25)
    g = {u: static_slope(p, u) for u in (1.0, 3.0, 5.0, 7.0, 9.0)}
    # largest mid-range, where the thyristor's power curve is steepest; falls toward both ends
    assert g[1.0] < g[3.0] < g[5.0] > g[7.0] > g[9.0]
    assert g[5.0] / g[1.0] > 2.0 and g[5.0] / g[9.0] > 2.0
    # with a linear power stage only the thermistor bends: above ~35 °C its slope falls with Θ
    lin = Pt326Plant(ts=0.25, act_curve=0.0, throttle=20.0)
    gl = [static_slope(lin, u) for u in (4.0, 6.0, 8.0)]  # about 49, 63, 77 °C
    assert gl[0] > gl[1] > gl[2]


def test_truth_static_gain_is_the_slope_of_the_static_curve() -> None:
    for th, u in ((40.0, 2.0), (90.0, 5.0), (170.0, 8.0)):
        p = Pt326Plant(ts=0.25, throttle=th, u0=u)
        truth = p.truth(p.initial_state())
        assert truth["static_gain"] == pytest.approx(static_slope(p, u), rel=1e-4)
        assert truth["u_eq"] == pytest.approx(u, abs=1e-9)


def test_gain_time_constant_and_delay_fall_as_the_throttle_opens() -> None:
    # identified from simulated step tests at the same command; more air: less rise per watt,
    # shorter transport delay, faster lag (docs/pt326.md, "Throttle")
    ident = [identify(Pt326Plant(ts=0.25, throttle=th), 5.0) for th in THROTTLES]
    for name, i in (("K", 0), ("T", 1), ("tau", 2)):
        seq = [x[i] for x in ident]
        assert all(a > b for a, b in zip(seq, seq[1:], strict=False)), (name, seq)
    # the pure function agrees with what the step test identifies
    for th, (K, T, tau) in zip(THROTTLES, ident, strict=True):
        ref = small_signal(th, 5.0)
        assert (K, T, tau) == pytest.approx((ref.K, ref.T, ref.tau), rel=2e-3)
    assert ident[3] == pytest.approx((1.0, 2.0, 1.0), rel=2e-3)


# ---- running changes ----

@pytest.mark.parametrize("before, after", [(170.0, 40.0), (40.0, 170.0), (90.0, 20.0)])
def test_throttle_change_mid_run_keeps_y_continuous(before: float, after: float) -> None:
    ts = 0.25
    p = Pt326Plant(ts=ts, throttle=before, u0=5.0)
    y1, s = run(p, np.full(40, 5.0))
    q = p.with_params(throttle=after)
    n = int(80.0 / ts)
    y2, s2 = run(q, np.full(n, 5.0), s, 40)
    y = np.concatenate([y1, y2])
    # no jump: the lag state is kept, so the output at the change is the same under both parameter
    # sets, and each later sample moves at most one sample of the new lag, (1 - e^{-Ts/T}) of the
    # remaining temperature gap, times the thermistor's slope ratio over 20-70 °C (0.218/0.155)
    y_new = q.steady_output(5.0)
    assert q.output(s, 40) == p.output(s, 40)
    assert y2[0] == pytest.approx(y1[-1], abs=1e-12)
    bound = (1.0 - math.exp(-ts / q.truth(s)["T"])) * abs(y_new - y1[-1]) * 0.218 / 0.155
    assert np.max(np.abs(np.diff(y))) <= bound
    assert y[-1] == pytest.approx(y_new, abs=1e-9)  # and it settles where a fresh plant at `after` sits
    assert len(s2.p_past) == q.delay_samples + 1


def test_delay_change_repads_with_the_oldest_input() -> None:
    # closing the throttle lengthens the tube delay: the powers already sent are not lost, and a
    # step sent after the change appears after the new delay
    ts = 0.25
    p = Pt326Plant(ts=ts, throttle=170.0, u0=5.0)
    _, s = run(p, np.full(20, 5.0))
    q = p.with_params(throttle=40.0)
    y, _ = run(q, np.full(200, 5.0), s, 20)
    y_step, _ = run(q, np.full(200, 6.0), s, 20)
    d = q.delay_samples
    first = int(np.argmax(np.abs(y_step - y) > 0.0))
    assert first == d + 1  # whole-sample part of τ plus the ZOH sample (fractional part < Ts)


def test_noise_is_deterministic_per_seed_and_tick() -> None:
    p = Pt326Plant(ts=0.25, u0=5.0, noise_std=0.02, seed=7)
    u = np.full(2000, 5.0)
    a, _ = run(p, u)
    b, _ = run(p, u)
    np.testing.assert_array_equal(a, b)
    c, _ = run(p.with_params(seed=8), u)
    assert not np.array_equal(a, c)
    clean, _ = run(p.with_params(noise_std=0.0), u)
    assert np.std(a - clean) == pytest.approx(0.02, rel=0.1)
    # counter-based: the noise at tick k does not depend on the state or on the ticks before
    s = Pt326State(3.0, ())
    assert p.output(s, 1234) - p.with_params(noise_std=0.0).output(s, 1234) == pytest.approx(
        a[1234] - clean[1234], abs=1e-15)


def test_params_rebuild_the_plant_with_plain_values() -> None:
    p = Pt326Plant(ts=0.25, throttle=40, noise_std=0.01, seed=3)
    params = p.params()
    assert all(isinstance(v, float | int | str) and not isinstance(v, bool) for v in params.values())
    assert params["throttle"] == 40.0 and isinstance(params["throttle"], float)
    assert Pt326Plant(**params) == p
    assert p.with_params(throttle=120.0).params() == {**params, "throttle": 120.0}


# ---- bad input ----

@pytest.mark.parametrize(
    "field, value, rule",
    [
        ("throttle", -1.0, "in [0, 180] degrees"),
        ("throttle", 180.5, "in [0, 180] degrees"),
        ("throttle", math.nan, "finite"),
        ("throttle", math.inf, "finite"),
        ("ts", 0.0, "> 0 s"),
        ("ts", -0.25, "> 0 s"),
        ("ts", math.inf, "finite"),
        ("heater_gain", -math.inf, "finite"),
        ("ambient", math.nan, "finite"),
        ("u0", 10.5, "in [0, 10] V"),
        ("T_ref", 0.0, "> 0 s"),
        ("act_curve", 1.5, "in [0, 1]"),
        ("leak_deg", 0.0, "> 0 degrees"),
        ("noise_std", -0.1, ">= 0 V"),
        ("sensor_full", 10.0, "> sensor_zero"),
        ("throttle", True, "a number"),
        ("throttle", "40", "a number"),
        ("seed", -1, "integer >= 0"),
    ],
)
def test_bad_input_is_refused_naming_the_field_and_rule(field: str, value: object, rule: str) -> None:
    kw: dict[str, object] = {"ts": 0.25, field: value}
    with pytest.raises(ValueError, match=re.escape(field)) as exc:
        Pt326Plant(**kw)  # type: ignore[arg-type]
    assert str(exc.value).startswith(f"{field} must be") and rule in str(exc.value)
    with pytest.raises(ValueError, match=re.escape(rule)):  # a run-time change: refused the same way
        Pt326Plant(ts=0.25).with_params(**{field: value})


def test_unknown_parameter_is_a_type_error() -> None:
    with pytest.raises(TypeError):
        Pt326Plant(ts=0.25, throtle=40.0)  # type: ignore[call-arg]


def test_operating_point_outside_the_range_is_refused() -> None:
    p = Pt326Plant(ts=0.25)
    with pytest.raises(ValueError, match=r"u0 must be in \[0, 10\] V"):
        p.small_signal(11.0)
    with pytest.raises(ValueError, match=r"y must be in"):
        p.steady_command(p.steady_output(10.0) + 0.1)
    assert p.steady_output(p.steady_command(3.0)) == pytest.approx(3.0, abs=1e-12)


# ---- the documentation's table is the model's ----

def test_docs_table_matches_the_model() -> None:
    text = (Path(__file__).resolve().parents[1] / "docs" / "pt326.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\|\s*(\d+)\s*\|\s*([\d.]+)\s*\|\s*([\d.]+)\s*\|\s*([\d.]+)\s*\|\s*([\d.]+)\s*\|"
                      r"\s*([\d.]+)\s*\|\s*([\d.]+)\s*\|", text, flags=re.M)
    assert len(rows) >= 18
    # the table prints 3 decimals: a correctly rounded entry is within half a unit of its last
    # digit, 5e-4, of the model's number; the slack is float parsing of the entry (~1e-15).
    # Measured: the largest gap over the 18 rows is 4.995e-4 (a digit that rounded just so).
    half_digit = 5e-4 + 1e-12
    for th, u0, y0, K, T, tau, q in rows:
        ss = small_signal(float(th), float(u0))
        plant = Pt326Plant(ts=0.25, throttle=float(th))
        flow = relative_flow(float(th), plant.leak_deg, plant.flow_knee)
        assert (ss.y0, ss.K, ss.T, ss.tau, flow) == pytest.approx(
            (float(y0), float(K), float(T), float(tau), float(q)), abs=half_digit), th
