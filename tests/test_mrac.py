"""The MIT-rule MRAC step against first principles."""

from __future__ import annotations

import numpy as np
import pytest

from services.algorithms.controllers import mrac
from services.algorithms.plants.first_order import FirstOrderPlant


def run(params: mrac.MracParams, plant: FirstOrderPlant, r: np.ndarray):
    ps, cs = plant.initial_state(), mrac.initial_state(params)
    ys, ums, th = [], [], []
    for k, rk in enumerate(r):
        y = plant.output(ps, k)
        cs, out = mrac.step(params, cs, float(rk), y)
        ps = plant.step(ps, out["u"], k)
        ys.append(y)
        ums.append(out["ym"])
        th.append((out["theta1"], out["theta2"]))
    return np.array(ys), np.array(ums), np.array(th)


def square(n: int, ts: float, period: float, amp: float = 1.0) -> np.ndarray:
    t = np.arange(n) * ts
    return np.where((t % period) < period / 2, amp, -amp)


def test_model_is_the_exact_zoh_of_bm_over_s_plus_am():
    p = mrac.MracParams(ts=0.01, am=2.0, bm=3.0, gamma=0.0)
    s = mrac.initial_state(p)
    ym = []
    for _ in range(300):
        s, out = mrac.step(p, s, 1.0, 0.0)
        ym.append(out["ym"])
    t = np.arange(300) * 0.01
    # a unit step applied from t = 0 through a ZOH: y_m(kT) = (bm/am)(1 - e^{-am kT})
    assert np.allclose(ym, 1.5 * (1 - np.exp(-2.0 * t)), rtol=0, atol=1e-13)


def test_discrete_ideal_parameters_give_perfect_following():
    plant = FirstOrderPlant(ts=0.01, a=1.0, b=2.0)
    p = mrac.MracParams(ts=0.01, am=3.0, bm=4.0, gamma=0.0)
    th1, th2 = mrac.discrete_ideal(1.0, 2.0, p)
    p = p.with_params(theta1_0=th1, theta2_0=th2)
    y, ym, _ = run(p, plant, square(2000, 0.01, 4.0))
    assert np.max(np.abs(y - ym)) < 1e-12


def test_continuous_ideal_is_close_to_discrete_by_order_ts():
    """Plant b/(s + a), model bm/(s + am), both sampled with a ZOH: φ = e^(-aT),
    Γ = (b/a)(1 - e^(-aT)), p = e^(-am T), km = (bm/am)(1 - e^(-am T)). Taylor in T:

        θ1 = km/Γ       = (bm/b)   [1 - (am - a) T/2 + ((am - a)²/8 + (am² - a²)/24) T² + O(T³)]
        θ2 = (φ - p)/Γ  = (am - a)/b - (am - a) am T/(2b) + c2 T² + O(T³),
        c2 = [(am - a) a²/12 - (am² - a²) a/4 + (am³ - a³)/6]/b.

    With a = 1, b = 2, am = 3, bm = 4 the gaps to the continuous design (bm/b, (am - a)/b) are
    -2T + (5/3)T² and -1.5T + 1.25T²: first order in T, so T/10 shrinks them tenfold, up to the
    T² term, which makes the factor from T = 0.01 to 0.001 10 (1 - 5/6 0.01)/(1 - 5/6 0.001)
    = 9.925 for both."""
    a, b, am, bm = 1.0, 2.0, 3.0, 4.0
    c = mrac.continuous_ideal(a, b, am, bm)
    assert c == (2.0, 1.0)
    gap = {}
    for ts in (0.01, 0.001):
        d = mrac.discrete_ideal(a, b, mrac.MracParams(ts=ts, am=am, bm=bm))
        gap[ts] = (d[0] - c[0], d[1] - c[1])
        # the series to second order; the O(T³) rest is about -T³ and -0.75 T³ here
        assert gap[ts][0] == pytest.approx(-2 * ts + 5 / 3 * ts**2, abs=2 * ts**3)
        assert gap[ts][1] == pytest.approx(-1.5 * ts + 1.25 * ts**2, abs=2 * ts**3)
    factor = 10 * (1 - 5 / 6 * 0.01) / (1 - 5 / 6 * 0.001)
    for i in (0, 1):
        shrink = gap[0.01][i] / gap[0.001][i]
        assert shrink == pytest.approx(factor, rel=2e-4)  # 9.925: tenfold, less the T² term
        assert shrink == pytest.approx(10, rel=0.01)


@pytest.mark.parametrize("normalized", [False, True])
def test_theta_converges_to_bm_over_b_and_am_minus_a_over_b(normalized: bool):
    # plant 2/(s+1), model 2/(s+2): the textbook example (Åström & Wittenmark §5.2)
    ts = 0.01
    plant = FirstOrderPlant(ts=ts, a=1.0, b=0.5)
    gamma = 5.0 if normalized else 1.0
    p = mrac.MracParams(ts=ts, am=2.0, bm=2.0, gamma=gamma, normalized=normalized, alpha=0.01)
    _, _, th = run(p, plant, square(60000, ts, 20.0))
    ideal = mrac.discrete_ideal(1.0, 0.5, p)
    assert th[-1, 0] == pytest.approx(ideal[0], rel=0.02)
    assert th[-1, 1] == pytest.approx(ideal[1], rel=0.03)
    # and the continuous-time targets b_m/b = 4, (a_m - a)/b = 2
    assert th[-1, 0] == pytest.approx(4.0, rel=0.03)
    assert th[-1, 1] == pytest.approx(2.0, rel=0.05)


def test_sign_of_theta2_update_is_plus_gamma():
    # a plant slower than the model (a < a_m) needs θ2 > 0; with the printed -γ of eq. 15
    # θ2 would run the other way
    ts = 0.01
    plant = FirstOrderPlant(ts=ts, a=0.5, b=1.0)
    p = mrac.MracParams(ts=ts, am=2.0, bm=2.0, gamma=2.0)
    _, _, th = run(p, plant, square(20000, ts, 20.0))
    assert th[-1, 1] > 1.0  # (am - a)/b = 1.5


def test_projection_keeps_theta_in_bounds_and_counts():
    ts = 0.01
    plant = FirstOrderPlant(ts=ts, a=1.0, b=0.5)
    p = mrac.MracParams(ts=ts, am=2.0, bm=2.0, gamma=1.0, theta1_bounds=(0.0, 2.0),
                        theta2_bounds=(-0.5, 0.5))
    s = mrac.initial_state(p)
    ps = plant.initial_state()
    for k, rk in enumerate(square(20000, ts, 20.0)):
        s, out = mrac.step(p, s, float(rk), plant.output(ps, k))
        assert 0.0 <= out["theta1"] <= 2.0 and -0.5 <= out["theta2"] <= 0.5
        ps = plant.step(ps, out["u"], k)
    assert s.clamps > 0


def test_normalized_rule_removes_the_amplitude_dependence():
    """Plain MIT: the adaptation speed scales with r²; normalized: it does not (the paper's
    conclusion asks for a γ that depends on the reference)."""
    ts = 0.01
    plant = FirstOrderPlant(ts=ts, a=1.0, b=0.5)

    def rel_error(normalized: bool, amp: float) -> float:
        p = mrac.MracParams(ts=ts, am=2.0, bm=2.0, gamma=5.0 if normalized else 0.5,
                            normalized=normalized, alpha=0.01)
        y, ym, _ = run(p, plant, square(6000, ts, 20.0, amp))
        return float(np.mean(np.abs(y - ym)) / amp)

    plain = rel_error(False, 0.3), rel_error(False, 3.0)
    norm = rel_error(True, 0.3), rel_error(True, 3.0)
    assert max(norm) / min(norm) < 1.5
    # plain MIT adapts ~100 times slower at 0.3 than at 3.0 (γ r²): the small step follows worse
    assert plain[0] > 2.0 * plain[1]
