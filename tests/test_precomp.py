"""Adaptive precompensator: update law by hand, eq. 4.15 contraction, eq. 4.4 limit, section 4.4."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.algorithms.controllers.pid import PController
from services.algorithms.plants.fopdt import FopdtPlant
from services.algorithms.precomp.static_gain import Precompensator
from services.offline.precomp_loop import run_loop, section_4_4, square_wave, trace_plateaus

# ---- the update law and its timing, by hand -------------------------------------------------


def test_first_samples_by_hand() -> None:
    # m = 2: b̂ cannot move until the first rf has been in the loop for 2 samples
    p = Precompensator(gamma=0.5, b0=1.0, bmin=0.1, bmax=4.0, m=2)
    s = p.initial_state()
    s, o0 = p.step(s, 2.0, 0.3)  # regressor rf_{-2} = 0
    assert o0["bhat"] == 1.0 and o0["rf"] == 2.0 and o0["e"] == -0.3
    s, o1 = p.step(s, 2.0, 0.3)
    assert o1["bhat"] == 1.0 and o1["regressor"] == 0.0
    s, o2 = p.step(s, 4.0, 1.0)  # regressor rf_0 = 2: ŷ = 2, e = 1
    b = 1.0 - 0.5 * 2.0 * 1.0 / (1.0 + 4.0)
    assert o2["regressor"] == 2.0 and o2["e"] == pytest.approx(1.0)
    assert o2["bhat"] == pytest.approx(b) and o2["rf"] == pytest.approx(4.0 / b)  # update, then rf
    _, o3 = p.step(s, 4.0, 1.0)
    assert o3["regressor"] == 2.0  # rf_1
    assert o3["yhat"] == pytest.approx(b * 2.0)


def static_loop_run(p: Precompensator, bstar: float, r: list[float]) -> list[float]:
    """A loop that is exactly eq. 4.3: y_t = b* rf_{t-lag} (lag = m, or 1 for m = 0)."""
    lag = max(p.m, 1)
    rf_hist = [0.0] * lag
    s = p.initial_state()
    bhats = [s.bhat]
    for rt in r:
        y = bstar * rf_hist[-lag]
        s, out = p.step(s, rt, y)
        rf_hist.append(out["rf"])
        bhats.append(out["bhat"])
    return bhats


@pytest.mark.parametrize("m", [0, 1, 2, 4])
@pytest.mark.parametrize("gamma", [0.1, 1.0, 1.9])
def test_contraction_eq_4_15(m: int, gamma: float) -> None:
    # b̃_{t+1} = (1 - γ rf²/(1 + rf²)) b̃_t exactly, with rf the regressor of that sample
    p = Precompensator(gamma=gamma, b0=1.5, bmin=0.05, bmax=5.0, m=m)
    bstar = 0.4
    r = [1.0 + 0.5 * math.sin(0.3 * k) for k in range(400)]
    s = p.initial_state()
    lag = max(m, 1)
    rf_hist = [0.0] * lag
    for rt in r:
        reg = rf_hist[-lag]
        before = s.bhat - bstar
        s, out = p.step(s, rt, bstar * reg)
        rf_hist.append(out["rf"])
        assert out["bhat"] - bstar == pytest.approx((1 - gamma * reg**2 / (1 + reg**2)) * before)
    assert s.bhat == pytest.approx(bstar, abs=1e-9)


def test_zero_reference_leaves_bhat_alone() -> None:
    # no excitation: rf = 0, the regressor is 0, the update is exactly 0 whatever y does
    p = Precompensator(gamma=1.0, b0=0.8, bmin=0.1, bmax=2.0, m=2)
    s = p.initial_state()
    rng = np.random.default_rng(0)
    for _ in range(100):
        s, out = p.step(s, 0.0, float(rng.normal()))
        assert out["bhat"] == 0.8 and out["rf"] == 0.0 and out["regressor"] == 0.0
    assert s.clamps == 0


def test_reference_dropping_to_zero_freezes_bhat_after_lag() -> None:
    p = Precompensator(gamma=0.5, b0=1.0, bmin=0.1, bmax=2.0, m=3)
    r = [1.0] * 50 + [0.0] * 50
    bhats = static_loop_run(p, 0.5, r)
    frozen = bhats[50 + 3 + 1]  # the last nonzero rf leaves the delay line 3 samples later
    assert all(b == frozen for b in bhats[50 + 3 + 1 :])
    assert frozen == pytest.approx(0.5, abs=1e-6)


def test_zero_reference_in_a_noisy_fopdt_loop() -> None:
    plant = FopdtPlant(ts=0.05, K=2.0, T=1.0, tau=0.1, y0=1.0, noise_std=0.05, seed=7)
    pre = Precompensator(m=2)
    tr = run_loop(plant, PController(ts=0.05), lambda k: 0.0, 400, pre)
    assert np.all(tr["bhat"] == pre.b0) and np.all(tr["sp"] == 0.0)


def test_bounds_clamp_and_report() -> None:
    # true b* above bmax: b̂ sticks to bmax, flagged at every sample that wanted more
    p = Precompensator(gamma=1.0, b0=1.0, bmin=0.1, bmax=2.0, m=1)
    bhats = static_loop_run(p, 3.0, [1.0] * 100)
    assert bhats[-1] == 2.0 and max(bhats) == 2.0
    p = Precompensator(gamma=1.0, b0=1.0, bmin=0.5, bmax=2.0, m=1)
    s = p.initial_state(rf0=1.0)
    s, out = p.step(s, 1.0, -3.0)  # y far below ŷ = 1: the step would go below bmin
    assert out["bhat"] == 0.5 and out["clamped"] == 1 and out["bound"] == -1
    assert out["clamp_count"] == 1 == s.clamps


def test_m_change_while_running() -> None:
    p = Precompensator(m=1)
    s, _ = p.step(p.initial_state(rf0=1.0), 1.0, 0.5)
    p3 = p.with_params(m=3)
    s3, out = p3.step(s, 1.0, 0.5)
    assert len(s3.rf_past) == 3 and out["regressor"] == s.rf_past[-1]  # padded with the oldest


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"gamma": 0.0}, "gamma"),
        ({"gamma": 2.0}, "gamma"),
        ({"gamma": -0.5}, "gamma"),
        ({"gamma": math.nan}, "gamma"),
        ({"b0": 0.0}, "b0"),
        ({"bmin": 2.0, "bmax": 2.0}, "bmin"),
        ({"bmin": 3.0, "bmax": 2.0}, "bmin"),
        ({"bmin": -1.0, "bmax": 2.0}, "bmin"),  # b̂ could reach 0 and rf = r/b̂ blow up
        ({"b0": 3.0}, "b0"),
        ({"m": -1}, "m"),
        ({"m": 1.5}, "m"),
    ],
)
def test_bad_parameters_name_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"^{field}"):
        Precompensator(**changes)


def test_negative_gain_bounds_are_allowed() -> None:
    p = Precompensator(b0=-1.0, bmin=-2.0, bmax=-0.1, m=1)
    assert static_loop_run(p, -0.5, [1.0] * 400)[-1] == pytest.approx(-0.5, abs=1e-9)


# ---- on a real LTI loop: FOPDT + P ----------------------------------------------------------


@pytest.mark.parametrize(("K", "kp", "r"), [(2.0, 1.0, 1.5), (0.2, 1.0, 1.0), (1.0, 4.0, -2.0)])
def test_converges_to_eq_4_4_on_fopdt_p_loop(K: float, kp: float, r: float) -> None:
    plant = FopdtPlant(ts=0.05, K=K, T=1.0, tau=0.1)
    pre = Precompensator(gamma=0.1, b0=1.0, bmin=0.05, bmax=2.0, m=2)
    tr = run_loop(plant, PController(ts=0.05, kp=kp), lambda k: r, 1600, pre)
    bstar = K * kp / (1 + K * kp)
    assert tr["bhat"][-1] == pytest.approx(bstar, rel=1e-6)
    assert tr["y"][-1] == pytest.approx(r, rel=1e-6)  # the compensated loop tracks exactly


def test_square_wave() -> None:
    r = square_wave(1.0, 2.0, 20.0, 0.05)
    assert [r(0), r(199), r(200), r(399), r(400)] == [1.0, 1.0, 2.0, 2.0, 1.0]
    assert square_wave(1.0, 2.0, 1.0, 0.5, high_first=True)(0) == 2.0


# ---- section 4.4 ----------------------------------------------------------------------------


@pytest.mark.parametrize("with_precomp", [True, False])
def test_section_4_4_equals_simulate_bit_for_bit(with_precomp: bool) -> None:
    """The pure loop and the experiment files describe the same run (docs/precomp.md)."""
    from conftest import EXPERIMENTS

    from services.core.experiment import load
    from services.offline.simulate import simulate

    name = "precomp_sim.toml" if with_precomp else "precomp_sim_uncompensated.toml"
    sim = simulate(load(EXPERIMENTS / name))
    tr = section_4_4(with_precomp)
    for key, got in (("r", sim.r), ("y", sim.y), ("u", sim.u)):
        assert np.array_equal(tr[key], got), key
    if with_precomp:
        assert np.array_equal(tr["bhat"], sim.outputs["precomp.bhat"])
        assert np.array_equal(tr["sp"], sim.outputs["precomp.rf"])


@pytest.fixture(scope="module")
def loops() -> tuple[dict, dict]:
    return section_4_4(True), section_4_4(False)


def test_section_4_4_true_bstar(loops: tuple[dict, dict]) -> None:
    comp, _ = loops
    t = comp["t"]
    assert np.allclose(comp["bstar"][t < 25.0], 2 / 3)
    assert np.allclose(comp["bstar"][t >= 25.0], 1 / 6)


def test_section_4_4_bhat(loops: tuple[dict, dict]) -> None:
    comp, _ = loops
    t, bhat = comp["t"], comp["bhat"]
    # settled at the end of each plateau before the drop: the last second before 10, 20 and 25 s
    for end in (10.0, 20.0, 25.0):
        last = (t >= end - 1.0) & (t < end)
        assert np.all(np.abs(bhat[last] / (2 / 3) - 1) < 0.02), end
    # by the end: the last second before 50 s
    assert np.all(np.abs(bhat[t >= 49.0] / (1 / 6) - 1) < 0.05)
    assert np.all((bhat >= 0.1) & (bhat <= 2.0))


def test_section_4_4_steady_state_errors(loops: tuple[dict, dict]) -> None:
    comp, raw = loops
    for pc, pr in zip(trace_plateaus(comp), trace_plateaus(raw), strict=True):
        if pc["t_start"] == 25.0:  # the 5 s right after the drop: both loops still settling
            continue
        assert pr["e_ss"] == pytest.approx((1 - pr["bstar"]) * pr["r"], abs=1e-3)  # eq. 4.5
        assert abs(pc["e_ss"]) < 0.01 * pc["r"], pc
    # the uncompensated error grows with the gain drop (r = 2 plateaus before and after 25 s)
    before = next(p for p in trace_plateaus(raw) if p["t_end"] < 25.0 and p["t_start"] == 20.0)
    after = next(p for p in trace_plateaus(raw) if p["t_start"] == 40.0)
    assert after["e_ss"] > 2 * before["e_ss"] > 0.6


# ---- joining and leaving a running loop (services/algorithms/precomp/transitions.py) --------


def test_the_leave_ramp_goes_linearly_from_the_last_rf_back_to_r() -> None:
    from services.algorithms.precomp.transitions import Ramp, ramp_ticks, setpoint

    n = ramp_ticks(0.2, 0.05)
    assert n == 4
    ramp, sp = setpoint(Ramp(), 1.0, 1.5, n)  # the precompensator is there: rf is the set-point
    assert sp == 1.5 and ramp == Ramp(0.5, n)
    sps = []
    for r in (1.0, 1.0, 2.0, 2.0, 2.0, 2.0):  # it left: r plus the last offset, ramped to 0
        ramp, sp = setpoint(ramp, r, None, n)
        sps.append(sp)
    assert sps == [1.0 + 0.5 * 3 / 4, 1.0 + 0.5 * 2 / 4, 2.0 + 0.5 * 1 / 4, 2.0, 2.0, 2.0]
    assert ramp.left == 0
    # no ramp: back to r at once; never a precompensator: r
    assert setpoint(setpoint(Ramp(), 1.0, 3.0, 0)[0], 1.0, None, 0)[1] == 1.0
    assert setpoint(Ramp(), 0.7, None, n) == (Ramp(), 0.7)


def test_the_join_hold_keeps_bhat_and_feeds_the_delay_line_as_step_does() -> None:
    p = Precompensator(gamma=0.5, b0=1.25, bmin=0.1, bmax=4.0, m=2)
    s = p.initial_state(rf0=0.8)  # joined live: the loop was fed r = 0.8
    held, adapted = s, s
    for r_ahead, y in ((1.0, 0.3), (2.0, 0.9), (2.0, 1.4), (1.0, 1.6)):
        held, out_h = p.hold_step(held, r_ahead, y)
        adapted, out_a = p.step(adapted, r_ahead, y)
        assert out_h["bhat"] == held.bhat == 1.25  # b̂ held at b0
        assert out_h["rf"] == r_ahead / 1.25
        assert set(out_h) == set(out_a)  # the same outputs as a step
    assert adapted.bhat != 1.25  # (the same samples do move b̂ when it adapts)
    assert held.rf_past == (1.0 / 1.25, 2.0 / 1.25) and held.k == 4
    # the regressor is the rf of m samples before, as in step: the first two are the loop's r
    assert p.hold_step(s, 1.0, 0.3)[1]["regressor"] == 0.8
