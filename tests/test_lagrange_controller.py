"""The lagrange controller: eq. 2.55 as a pure step, swapping, parameters, refusal of unstable designs.

Expected values come from scipy's ``lfilter`` of the realized polynomial, from the loop's static
gain (exact interpolation at ω = 0 makes it G_d(1)), and from the handover rule as stated.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from services.algorithms.controllers.lagrange import LagrangeController, LagrangeState
from services.algorithms.controllers.pid import PController
from services.algorithms.design.lagrange import design_from_params, filter_bank_output
from services.algorithms.plants.fopdt import FopdtPlant
from services.core import loop

SETTINGS = settings(deadline=None, max_examples=60)

# Thesis section 2.3.5: the FOPDT K = 1, T = 2 s, τ = 1 s at Ts = 0.25 s is 0.1175 q^-5/(1 - 0.8825 q^-1)
EX = {"plant_num": [0.1175], "plant_den": [1.0, -0.8825], "plant_delay": 5,
      "desired_num": [0.1106], "desired_den": [1.0, -0.7788], "desired_delay": 5,
      "omega": [0.0, 5.0265, 10.0531]}
TS = 0.25
SLOW = {"plant_num": [0.0198], "plant_den": [1.0, -0.9802], "plant_delay": 1,
        "desired_num": [0.25], "desired_den": [1.0, -0.5], "desired_delay": 1}


@st.composite
def controllers(draw: st.DrawFn) -> LagrangeController:
    ts = draw(st.floats(0.01, 1.0))
    L = draw(st.integers(1, 8))
    w = np.array(draw(st.lists(st.floats(1.0, 10.0), min_size=L + 1, max_size=L + 1)))
    omega = [0.0] + [float(v) for v in math.pi * np.cumsum(w)[:L] / w.sum() / ts]
    pole = draw(st.floats(0.0, 0.95))
    gain = draw(st.floats(0.2, 2.0))
    dpole = draw(st.floats(0.0, 0.9))
    return LagrangeController(
        ts=ts, plant_num=[gain * (1 - pole)], plant_den=[1.0, -pole],
        plant_delay=draw(st.integers(0, 5)), desired_num=[0.5 * (1 - dpole)],
        desired_den=[1.0, -dpole], desired_delay=draw(st.integers(0, 5)), omega=omega,
        mu=draw(st.sampled_from([1.0, 0.99, 0.95])), allow_unstable=True)


@SETTINGS
@given(controllers(), st.lists(st.floats(-10.0, 10.0), min_size=1, max_size=80))
def test_step_equals_lfilter_of_the_polynomial(ctl: LagrangeController, e: list[float]) -> None:
    s = ctl.initial_state()
    us = []
    for v in e:
        s, out = ctl.step(s, v, 0.0)
        assert out["e"] == v
        us.append(out["u"])
    want = lfilter(ctl.design.controller_num, [1.0], e)
    scale = float(np.sum(np.abs(ctl.design.controller_num))) * max(1.0, max(abs(v) for v in e))
    assert np.max(np.abs(np.array(us) - want)) <= 1e-12 * scale
    # the filter bank of eq. 2.51 realizes the same controller
    bank = filter_bank_output(ctl.design, e)
    assert np.max(np.abs(bank - want)) <= 1e-9 * scale


def test_uses_the_current_error() -> None:
    ctl = LagrangeController(ts=TS, **EX)
    _, out = ctl.step(ctl.initial_state(), 1.0, 0.25)
    assert out["e"] == 0.75 and out["u"] == pytest.approx(ctl.taps[0] * 0.75, rel=1e-15)
    assert all(isinstance(v, float) for v in out.values())


def test_closed_loop_with_the_fopdt_plant() -> None:
    # the project's FOPDT plant sampled at 0.25 s is the thesis's G_p (eq. 2.58) up to its
    # rounded digits; μ = 1: the loop's static gain G_p(1)G_c(1)/(1 + G_p(1)G_c(1)) with
    # G_c(1) = C(0) = G_o(1)/G_p(1) (eqs. 2.15, 2.19), i.e. G_d(1) = 0.5 for the printed G_p
    plant = FopdtPlant(ts=TS, K=1.0, T=2.0, tau=1.0)
    phi, b1, b2, d = plant.coefficients()
    assert (round(phi, 4), round(b1, 4), b2, d) == (0.8825, 0.1175, 0.0, 4)
    ctl = LagrangeController(ts=TS, **EX)
    ps, cs = plant.initial_state(), ctl.initial_state()
    y = []
    for k in range(400):
        yk = plant.output(ps, k)
        cs, out = ctl.step(cs, 1.0, yk)
        ps = plant.step(ps, out["u"], k)
        y.append(yk)
    gc1 = sum(ctl.taps)
    assert gc1 == pytest.approx(ctl.design.controller_response[0].real, rel=1e-12)
    assert y[-1] == pytest.approx(gc1 / (1 + gc1), abs=1e-9)  # true plant gain K = 1
    assert y[-1] == pytest.approx(0.5, abs=2e-3)


def run_swap(ctl: LagrangeController, n_before: int, n_after: int) -> dict[str, list[float]]:
    """P drives the FOPDT for n_before ticks with the lagrange controller in standby, then the
    lagrange controller takes over, as simulate and the controller service do it."""
    plant = FopdtPlant(ts=TS, K=1.0, T=2.0, tau=1.0)
    p = PController(ts=TS, kp=0.3)
    ps, pseat, lseat = plant.initial_state(), loop.seat(p, "p"), loop.seat(ctl, "lagrange")
    rec: dict[str, list[float]] = {"e": [], "u": [], "u_own": [], "offset": [], "p_u": []}
    p_prev = None
    for k in range(n_before + n_after):
        y = plant.output(ps, k)
        r = 1.0 if k < 30 else 0.6
        lagrange_owns = k >= n_before
        owner = "lagrange" if lagrange_owns else "p"
        if loop.adopts_from(lseat, owner) == "p":
            lseat = loop.adopt(ctl, lseat, p_prev)
        pseat, pout = loop.step(p, pseat, k, k * TS, r, y, owner)
        lseat, lout = loop.step(ctl, lseat, k, k * TS, r, y, owner)
        p_prev = pout
        u = lout["u"] if lagrange_owns else pout["u"]
        ps = plant.step(ps, u, k)
        for key in ("e", "u", "u_own", "offset"):
            rec[key].append(lout[key])
        rec["p_u"].append(pout["u"])
    return rec


def test_standby_keeps_the_filter_on_the_live_error() -> None:
    ctl = LagrangeController(ts=TS, **EX)
    rec = run_swap(ctl, 120, 0)
    assert rec["offset"] == [0.0] * 120 and rec["u"] == rec["u_own"]
    want = lfilter(ctl.design.controller_num, [1.0], rec["e"])
    assert np.max(np.abs(np.array(rec["u_own"]) - want)) < 1e-12


def test_bumpless_take_over() -> None:
    n = 120
    ctl = LagrangeController(ts=TS, **EX, bumpless_tau=1.0)
    rec = run_swap(ctl, n, 60)
    own_jump = rec["u_own"][n] - rec["u_own"][n - 1]
    # u continues the previous owner's: the step at the take-over is the controller's own increment
    assert rec["u"][n] - rec["p_u"][n - 1] == pytest.approx(own_jump, abs=1e-12)
    off0 = rec["p_u"][n - 1] - rec["u_own"][n - 1]
    assert abs(off0) > 0.1  # there was a bump to absorb
    decay = math.exp(-TS / 1.0)
    for j in range(60):
        assert rec["offset"][n + j] == pytest.approx(off0 * decay**j, rel=1e-12, abs=1e-15)
    # without the offset the take-over jumps by the full difference
    hard = run_swap(LagrangeController(ts=TS, **EX, bumpless_tau=0.0), n, 5)
    assert hard["u"][n] == hard["u_own"][n]
    assert abs(hard["u"][n] - hard["p_u"][n - 1]) > abs(off0) - abs(own_jump) - 1e-9


def test_handing_back_drops_the_offset() -> None:
    ctl = LagrangeController(ts=TS, **EX)
    s = ctl.adopt(ctl.initial_state(), {"u": 2.0})
    assert s.offset == 2.0
    s1, out = ctl.standby_step(s, 1.0, 0.0)  # another controller drives again
    assert out["offset"] == 0.0 and out["u"] == out["u_own"] and s1.offset == 0.0
    _, out = ctl.step(s, 1.0, 0.0)
    assert out["u"] == pytest.approx(out["u_own"] + 2.0, rel=1e-15)


def test_adopt_ignores_missing_or_bad_owner_u() -> None:
    ctl = LagrangeController(ts=TS, **EX)
    s = ctl.initial_state()
    for owner in ({}, {"u": math.nan}, {"u": "x"}, {"u": True}):
        assert ctl.adopt(s, owner) == s


def test_states_are_immutable_and_steps_pure() -> None:
    ctl = LagrangeController(ts=TS, **EX)
    s0 = ctl.initial_state()
    assert isinstance(s0, LagrangeState) and isinstance(s0.e_past, tuple) and len(s0.e_past) == 4
    a = ctl.step(s0, 1.0, 0.3)
    b = ctl.step(s0, 1.0, 0.3)
    assert a == b and s0 == ctl.initial_state()
    with pytest.raises(AttributeError):
        s0.offset = 1.0  # type: ignore[misc]


def test_params_round_trip_and_plain_types() -> None:
    ctl = LagrangeController(ts=TS, **EX, mu=0.99, convention="thesis", u_max=5.0)
    p = ctl.params()
    assert "u_min" not in p and p["u_max"] == 5.0  # TOML has no null: absent limits left out

    def plain(v: object) -> bool:
        if isinstance(v, list):
            return all(isinstance(x, float) for x in v)
        return isinstance(v, (bool, int, float, str))

    assert all(plain(v) for v in p.values())
    again = LagrangeController(**msgpack.unpackb(msgpack.packb(p)))
    assert again.taps == ctl.taps and again.params() == p


def test_with_params_redesigns() -> None:
    ctl = LagrangeController(ts=TS, **EX)
    s, _ = ctl.step(ctl.initial_state(), 1.0, 0.0)
    other = ctl.with_params(mu=0.99)
    assert other.taps == tuple(design_from_params(TS, **EX, mu=0.99).controller_num)
    assert other.taps != ctl.taps and ctl.mu == 1.0
    # more frequencies -> more taps; the error history is held at its oldest value, no exception
    wider = ctl.with_params(omega=[0.0, 2.0, 5.0, 8.0, 11.0])
    assert len(wider.taps) == 9
    s2, out = wider.step(s, 1.0, 0.0)
    assert len(s2.e_past) == 8 and math.isfinite(out["u"])
    with pytest.raises(TypeError):
        ctl.with_params(gain=2.0)


def test_saturation_clips() -> None:
    ctl = LagrangeController(ts=TS, **EX, u_min=-0.5, u_max=0.5)
    s, out = ctl.step(ctl.initial_state(), 1.0, 0.0)
    assert out["u"] == 0.5 and out["u_own"] > 0.5 and out["saturated"] == 1.0 and s.sat_count == 1


def test_unstable_design_refused_unless_allowed() -> None:
    with pytest.raises(ValueError, match=r"design is unstable: closed-loop pole radius 1\.65.*"
                                         r"Corollary 2\.1.*allow_unstable"):
        LagrangeController(ts=1.0, **SLOW, omega=[0.0, 0.05])
    ctl = LagrangeController(ts=1.0, **SLOW, omega=[0.0, 0.05], allow_unstable=True)
    assert not ctl.design.stable
    assert LagrangeController(ts=1.0, **SLOW, omega=[0.0, 1.0, 2.0, 3.0]).design.stable
    with pytest.raises(ValueError, match="unstable"):
        LagrangeController(ts=1.0, **SLOW, omega=[0.0, 1.0, 2.0, 3.0]).with_params(omega=[0.0, 0.05])


@pytest.mark.parametrize(("change", "pattern"), [
    ({"omega": [0.0, 5.0, 5.0]}, r"omega\[2\] = 5\.0 repeats"),
    ({"mu": 1.2}, r"mu = 1\.2: must be in \(0, 1\]"),
    ({"plant_den": [0.0, 1.0]}, r"plant_den\[0\] = 0"),
    ({"plant_num": [math.nan]}, r"plant_num\[0\] = nan: must be finite"),
    ({"bumpless_tau": -1.0}, r"bumpless_tau = -1\.0: must be a finite number of seconds >= 0"),
    ({"bumpless_tau": math.inf}, r"bumpless_tau = inf"),
    ({"allow_unstable": "yes"}, r"allow_unstable = 'yes': must be true or false"),
    ({"u_min": 1.0, "u_max": 0.0}, r"u_min must be < u_max"),
    ({"u_max": math.nan}, r"u_max: expected a finite number .*got nan"),
    ({"convention": "book"}, r"convention = 'book'"),
])
def test_bad_params(change: dict, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        LagrangeController(ts=TS, **{**EX, **change})


def test_from_params() -> None:
    ctl = LagrangeController.from_params(TS, dict(EX))
    assert ctl.algorithm == "lagrange" and ctl.taps == LagrangeController(ts=TS, **EX).taps
    with pytest.raises(ValueError, match="lagrange needs desired_num, desired_den"):
        LagrangeController.from_params(TS, {k: v for k, v in EX.items() if not k.startswith("desired_n")
                                            and k != "desired_den"})
    with pytest.raises(TypeError):
        LagrangeController.from_params(TS, {**EX, "gamma": 1.0})


def test_ym_is_the_desired_closed_loop_applied_to_r() -> None:
    """The ``ym`` output is G_d(q) r (thesis eq. 2.15's G_d): scipy's lfilter of the same numbers."""
    from scipy.signal import lfilter

    from services.algorithms.controllers.lagrange import LagrangeController

    c = LagrangeController(ts=0.25, plant_num=[0.1175], plant_den=[1.0, -0.8825], plant_delay=5,
                           desired_num=[0.1106], desired_den=[1.0, -0.7788], desired_delay=5,
                           omega=[0.0, 5.0265, 10.0531])
    rng = np.random.default_rng(3)
    r = rng.uniform(-1, 1, 200)
    s, ym = c.initial_state(), []
    for rk in r:
        s, out = c.step(s, float(rk), 0.0)
        ym.append(out["ym"])
    want = lfilter([0.0] * 5 + [0.1106], [1.0, -0.7788], r)
    assert np.allclose(ym, want, rtol=0, atol=1e-12)
