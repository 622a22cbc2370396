"""The tracking precompensator (thesis ch. V; services/algorithms/precomp/tracking.py).

Checked against first principles: with the pole's gain off it is the static precompensator of
eqs. 4.7-4.16 bit for bit; on a loop that is exactly its model, with the true estimates, the
tracking error obeys ``e_{t+m} = a e_{t+m-1}`` for any reference; from wrong estimates under a
rich reference they converge to the loop's own a and b. Loops are written out here from the model
equation, all signals seeded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import REPO

from services.algorithms.precomp.static_gain import Precompensator
from services.algorithms.precomp.tracking import TrackingPrecompensator
from services.algorithms.registry import build_precomp
from services.core.experiment import load


def loop(pre: TrackingPrecompensator, a: float, b: float, m: int, r, n: int) -> tuple[list, list, object]:
    """The loop ``y_{t+1} = a y_t + (1 - a) b rf_{t+1-m}`` (y_t = a y_{t-1} + (1 - a) b rf_{t-m})
    driven by the precompensator on ``r(t + m)``; returns (y_t, r_t) per tick and the last state."""
    s = pre.initial_state()
    rf = [0.0] * (m + 1)  # rf_t, rf_{t-1}, ...: from rest
    y, ys, rs = 0.0, [], []
    for t in range(n):
        s, out = pre.step(s, r(t + m), y)
        ys.append(y)
        rs.append(r(t))
        rf = [out["rf"], *rf[:-1]]
        y = a * y + (1.0 - a) * b * rf[m - 1]
    return ys, rs, s


# m >= 1: the loop's delay is the model's m (with m = 0 a sampled loop still answers one sample late)


def test_without_the_pole_it_is_the_static_precompensator_bit_for_bit() -> None:
    rng = np.random.default_rng(2)
    kw = dict(gamma=0.3, b0=1.0, bmin=0.1, bmax=2.0, m=3)
    st, tr = Precompensator(**kw), TrackingPrecompensator(**kw, gamma_a=0.0)
    s1, s2 = st.initial_state(0.5), tr.initial_state(0.5)
    for k in range(400):
        r, y = 1.0 + rng.uniform(-0.5, 0.5), rng.uniform(0.0, 2.0)
        step = "hold_step" if k % 50 == 7 else "step"
        s1, o1 = getattr(st, step)(s1, r, y)
        s2, o2 = getattr(tr, step)(s2, r, y)
        for key in ("rf", "bhat", "yhat", "e", "regressor", "clamped", "bound", "clamp_count"):
            assert o1[key] == o2[key], (k, key)
    assert o2["ahat"] == 0.0


@pytest.mark.parametrize("a,b,m", [(0.8, 0.5, 2), (0.6, 1.4, 1), (0.9, 0.3, 4)])
def test_with_the_true_model_the_error_decays_by_a_for_any_reference(a: float, b: float, m: int) -> None:
    pre = TrackingPrecompensator(gamma=0.5, gamma_a=0.5, a0=a, b0=b, bmin=0.1, bmax=2.0, amax=0.95, m=m)

    def r(t: int) -> float:  # a moving reference: a sine plus a ramp, no plateau anywhere
        return 2.0 + math.sin(0.07 * t) + 0.002 * t

    ys, rs, s = loop(pre, a, b, m, r, 600)
    e = np.array(ys) - np.array(rs)
    lag = max(m, 1) + 1
    np.testing.assert_allclose(e[lag + 1:], a * e[lag:-1], atol=1e-9)
    assert abs(s.ahat - a) < 1e-9 and abs(s.bhat - b) < 1e-9  # the data never contradicted them
    assert np.max(np.abs(e[-100:])) < 1e-9


def test_from_wrong_estimates_it_converges_to_the_loops_gain_and_pole() -> None:
    a, b, m = 0.8, 0.5, 2
    pre = TrackingPrecompensator(gamma=0.5, gamma_a=0.1, b0=1.0, bmin=0.1, bmax=2.0, m=m)

    def r(t: int) -> float:  # plateaus (for b) and a sine (for a)
        return 1.0 + 0.5 * ((t // 40) % 2) + 0.3 * math.sin(0.05 * t)

    n = 2000
    ys, rs, s = loop(pre, a, b, m, r, n)
    assert abs(s.bhat - b) < 1e-3 and abs(s.ahat - a) < 1e-3
    e = np.abs(np.array(ys) - np.array(rs))
    static = Precompensator(gamma=0.5, b0=1.0, bmin=0.1, bmax=2.0, m=m)
    s2 = static.initial_state()
    rf, y, e2 = [0.0] * (m + 1), 0.0, []
    for t in range(n):  # the same loop with the static one: it lags the sine
        s2, out = static.step(s2, r(t + m), y)
        e2.append(abs(y - r(t)))
        rf = [out["rf"], *rf[:-1]]
        y = a * y + (1.0 - a) * b * rf[m - 1]
    late = slice(n - 500, n)
    assert np.sqrt(np.mean(e[late] ** 2)) < np.sqrt(np.mean(np.array(e2)[late] ** 2)) / 3


@pytest.mark.parametrize("field,value", [
    ("gamma", 0.0), ("gamma", 2.0), ("gamma_a", -0.1), ("delta", 0.0), ("bmin", -1.0),
    ("b0", 5.0), ("amax", 1.0), ("amin", -1.0), ("a0", 0.99), ("m", -1), ("m", 1.5),
    ("gamma", math.nan), ("b0", "x")])
def test_bad_parameters_name_their_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        TrackingPrecompensator(**{field: value})


def test_registered_for_the_service_and_the_experiment_loads() -> None:
    pre = build_precomp("tracking", {"gamma": 0.2, "m": 4})
    assert isinstance(pre, TrackingPrecompensator) and pre.lag == 4
    assert pre.with_params(gamma=0.3).params()["gamma"] == 0.3
    exp = load(REPO / "experiments" / "tracking_thermal.toml")
    assert exp.precomp_on is not None and exp.precomp_on.arith == "tracking"


def test_no_admissible_input_beats_the_start_bound_and_a_null_event_costs_nothing() -> None:
    # start_bound is the full heater's shortfall from rest: the heater power is monotone in u and
    # the thermal dynamics positive, so any u in [0, 10] V leaves y below it and r - y larger
    from services.offline.precomp_loop import replay, start_bound, step_bound

    ts, n, params = 0.25, 120, {"throttle": 60.0}
    r = 3.0 + 0.75 * np.sin(0.0628 * ts * np.arange(n))
    bound = start_bound("pt326", ts, params, r, 10.0)
    assert bound > 1.0  # y = 0 at t = 0 and the dead time: far from r at the start
    rng = np.random.default_rng(5)
    for _ in range(8):
        u = np.clip(10.0 - rng.exponential(2.0, n), 0.0, 10.0)
        y = replay("pt326", ts, params, u, {})
        assert np.sum(np.maximum(r - y, 0.0) ** 2) * ts >= bound - 1e-12
    u = np.full(n, 5.0)
    (k0, same), = step_bound("pt326", ts, params, u, {60: {"throttle": 60.0}})
    (_, real), = step_bound("pt326", ts, params, u, {60: {"throttle": 90.0}})
    assert k0 == 60 and same == 0.0 and real > 0.0


def affine_loop(pre: TrackingPrecompensator, a: float, B: float, C: float, m: int, r, n: int,
                ) -> tuple[np.ndarray, np.ndarray, object]:
    """``y_t = a y_{t-1} + (1 - a)(B rf_{t-m} + C)``: a loop whose static curve is the line
    ``y = B rf + C`` (its secant y/rf changes with the level, its tangent B does not)."""
    s = pre.initial_state()
    rf = [0.0] * (m + 1)
    y, ys, rs = C, [], []
    for t in range(n):
        s, out = pre.step(s, r(t + m), y)
        ys.append(y)
        rs.append(r(t))
        rf = [out["rf"], *rf[:-1]]
        y = a * y + (1.0 - a) * (B * rf[m - 1] + C)
    return np.array(ys), np.array(rs), s


def test_around_the_operating_point_it_finds_the_tangent_and_tracks_an_affine_loop() -> None:
    # e = y° + b̂ (x - x°) - y = (b̂ - B)(x - x°) once y° = B x° + C: the gradient drives b̂ to the
    # tangent B and the inverse is then exact, so the error decays by a per sample on a sine; the
    # secant model (center = 0) needs b = y/rf, which moves along the sine, and keeps an error
    a, B, C, m, n = 0.7, 0.5, -1.0, 3, 3000

    def r(t: int) -> float:
        return 2.0 + 0.5 * math.sin(0.02 * t)

    kw = dict(gamma=0.3, b0=1.0, bmin=0.05, bmax=2.0, m=m, a0=a, gamma_a=0.0)
    y, rr, s = affine_loop(TrackingPrecompensator(**kw, center=0.9), a, B, C, m, r, n)
    assert abs(s.bhat - B) < 1e-4
    late = slice(n - 1000, n)
    rms_c = float(np.sqrt(np.mean((rr[late] - y[late]) ** 2)))
    y2, _, s2 = affine_loop(TrackingPrecompensator(**kw), a, B, C, m, r, n)
    rms_s = float(np.sqrt(np.mean((rr[late] - y2[late]) ** 2)))
    assert rms_c < 1e-4 and rms_s > 100 * rms_c, (rms_c, rms_s)


@pytest.mark.parametrize("ratio", [0.3, 1.0, 1.8])
def test_the_operating_point_regulates_to_r_for_any_gain_with_b_over_bhat_below_2(ratio: float) -> None:
    # a constant r, b̂ held (x - x° -> 0 leaves the gradient nothing): the fixed point of
    # rf = x° + (r - y°)/b̂ is y = r, and the loop through x° has gain |1 - B/b̂| < 1 (stable)
    B, C, m = 0.6, 0.4, 2
    pre = TrackingPrecompensator(gamma=1e-9, b0=B / ratio, bmin=0.05, bmax=5.0, m=m, center=0.9,
                                 gamma_a=0.0)
    y, rr, _ = affine_loop(pre, 0.0, B, C, m, lambda t: 3.0, 600)
    assert abs(y[-1] - 3.0) < 1e-6


def test_bad_center_names_its_field() -> None:
    for v in (-0.1, 1.0, math.nan):
        with pytest.raises(ValueError, match="center"):
            TrackingPrecompensator(center=v)
