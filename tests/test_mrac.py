"""The MIT-rule MRAC step against first principles."""

from __future__ import annotations

import numpy as np
import pytest

from services.algorithms.controllers import mrac
from services.algorithms.discretize import zoh_first_order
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


def linearized_rate(p: mrac.MracParams, a: float, b: float, r: np.ndarray) -> float:
    """Per-tick contraction of the plain MIT rule's gap θ - θ* near the discrete fixed point θ*.

    At θ* the loop equals the model, so y = y_m. To first order in θ̃ = θ - θ* the error is
    e = Γ/(q - p) (θ̃1 uc - θ̃2 y_m), and with g = 1 - p (the sensitivity filters' ZOH gain)
    Γ/(q - p) uc = (Γ/g) f1 and Γ/(q - p) y_m = (Γ/g) f2. The update θ̃+ = θ̃ - γT φ e with
    φ = (f1, -f2), averaged over a period of r (θ̃ moves slowly), is θ̃+ = (I - γT (Γ/g) R) θ̃,
    R = mean(φ φᵀ): the gap shrinks by exp(-γT (Γ/g) λ_min(R)) a tick along R's slow direction.
    """
    _, gam = zoh_first_order(a, b, p.ts)
    ym = f1 = f2 = 0.0
    phi = []
    for rk in r:
        phi.append((f1, -f2))
        f1, f2, ym = p.p * f1 + p.g * rk, p.p * f2 + p.g * ym, p.p * ym + p.km * rk
    phi_a = np.array(phi[len(r) // 2:])  # the second half: past the model's start-up
    lam = np.linalg.eigvalsh(phi_a.T @ phi_a / len(phi_a))[0]
    return float(np.exp(-p.gamma * p.ts * (gam / p.g) * lam))


@pytest.mark.parametrize("normalized", [False, True])
def test_theta_converges_to_bm_over_b_and_am_minus_a_over_b(normalized: bool):
    """Plant 0.5/(s+1), model 2/(s+2) (Åström & Wittenmark §5.2), r a ±1 square wave of 20 s,
    600 s at T = 0.01 s.

    The discrete fixed point θ* = discrete_ideal is exact (the sampled loop equals the sampled
    model there), so the normalized rule, which gets there within 300 s, must end on it to
    rounding: measured |θ - θ*| = 5e-15 and 1.2e-14, bound 1e-13 (a few ulps of θ ~ 4, summed
    over the last ticks' updates; a rule off by any O(T) term misses it by ~1e-2).

    The plain rule (γ = 1) is still on its way after 600 s (the gap halves every 5 periods):
    each 5-period window must shrink the gap at least by what the rule linearized at θ* and
    averaged over a period predicts, ρ = exp(-10000 γT (Γ/g) λ_min) = 0.532 (linearized_rate);
    measured 0.444, 0.485, 0.502, 0.510, 0.513 (faster far from θ*, tending to ρ), final |θ - θ*| = 0.029.

    The continuous targets b_m/b = 4 and (a_m - a)/b = 2 differ from θ* by the ZOH's O(T) error:
    the series of test_continuous_ideal_is_close_to_discrete_by_order_ts, with a = 1, b = 0.5,
    a_m = b_m = 2, gives θ*1 - 4 = -(b_m/b)(a_m - a)T/2 + (b_m/b)((a_m - a)²/8 + (a_m² - a²)/24)T²
    = -0.02 + T² and θ*2 - 2 = -(a_m - a)a_m T/(2b) + c2 T² = -0.02 + T² (c2 = 1), rest ~T³.
    So θ - c must equal -2T + T² to within 2T³ plus the gap |θ - θ*| bounded above
    (measured: -0.0199003 against -0.0199 for the normalized rule)."""
    ts = 0.01
    plant = FirstOrderPlant(ts=ts, a=1.0, b=0.5)
    gamma = 5.0 if normalized else 1.0
    p = mrac.MracParams(ts=ts, am=2.0, bm=2.0, gamma=gamma, normalized=normalized, alpha=0.01)
    r = square(60000, ts, 20.0)
    _, _, th = run(p, plant, r)
    ideal = np.array(mrac.discrete_ideal(1.0, 0.5, p))
    if normalized:
        gap_bound = 1e-13
        assert np.max(np.abs(th[-1] - ideal)) < gap_bound
    else:
        rho = linearized_rate(p, 1.0, 0.5, r[:4000]) ** 10000
        gaps = np.linalg.norm(th[9999::10000] - ideal, axis=1)  # after each 5 periods
        assert rho == pytest.approx(0.532, abs=1e-3)
        assert np.all(gaps[1:] <= rho * gaps[:-1]), gaps[1:] / gaps[:-1]
        gap_bound = gaps[-1]
    zoh_gap = -2 * ts + ts**2  # the same series for both targets here
    assert th[-1] - np.array([4.0, 2.0]) == pytest.approx([zoh_gap] * 2, abs=2 * ts**3 + gap_bound)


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
