"""P and PI controllers: the control law by hand, closed-loop steady state from eq. 4.4."""

from __future__ import annotations

import math

import pytest

from services.algorithms.controllers.pid import PController, PiController
from services.algorithms.plants.fopdt import FopdtPlant
from services.algorithms.registry import build_controller


def close_loop(plant: FopdtPlant, ctl: PController | PiController, r: float, n: int) -> float:
    s, c = plant.initial_state(), ctl.initial_state()
    for k in range(n):
        c, out = ctl.step(c, r, plant.output(s, k))
        s = plant.step(s, out["u"], k)
    return plant.output(s, n)


def test_p_law() -> None:
    c = PController(ts=0.05, kp=2.5)
    _, out = c.step(c.initial_state(), 1.0, 0.2)
    assert out["u"] == pytest.approx(2.5 * 0.8) and out["e"] == pytest.approx(0.8)


@pytest.mark.parametrize(("K", "kp"), [(2.0, 1.0), (0.2, 1.0), (1.0, 3.0)])
def test_p_loop_static_gain_eq_4_4(K: float, kp: float) -> None:
    # y/r at steady state = K kp/(1 + K kp) for the FOPDT of section 4.4
    plant = FopdtPlant(ts=0.05, K=K, T=1.0, tau=0.1)
    y = close_loop(plant, PController(ts=0.05, kp=kp), 1.5, 1200)
    assert y / 1.5 == pytest.approx(K * kp / (1 + K * kp), abs=1e-9)


def test_p_limits() -> None:
    c = PController(ts=0.05, kp=10.0, u_min=-1.0, u_max=1.0)
    s, out = c.step(c.initial_state(), 1.0, 0.0)
    assert out["u"] == 1.0 and out["saturated"] == 1 and s.sat_count == 1
    _, out = c.step(s, -1.0, 0.0)
    assert out["u"] == -1.0


def test_pi_law_by_hand() -> None:
    c = PiController(ts=0.1, kp=2.0, ki=0.5)
    s = c.initial_state()
    errors = [1.0, 0.5, -0.25]
    total = 0.0
    for e in errors:
        total += e
        s, out = c.step(s, e, 0.0)
        assert out["u"] == pytest.approx(2.0 * e + 0.5 * 0.1 * total)


def test_pi_removes_steady_state_error() -> None:
    plant = FopdtPlant(ts=0.05, K=0.2, T=1.0, tau=0.1)
    y = close_loop(plant, PiController(ts=0.05, kp=1.0, ki=1.0), 2.0, 4000)
    assert y == pytest.approx(2.0, abs=1e-6)


def test_pi_anti_windup_clamps_integral() -> None:
    # a limit the loop cannot beat: unclamped, i would reach 100 * ki ts e = 50 and hold u at the
    # limit for ~50 ticks after the error reverses
    c = PiController(ts=0.1, kp=0.1, ki=1.0, u_max=1.0)
    s = c.initial_state()
    for _ in range(100):
        s, out = c.step(s, 5.0, 0.0)
    assert out["u"] == 1.0 and out["saturated"] == 1 and s.sat_count == 99
    assert s.i == pytest.approx(0.5)  # integrated once (u = 1.0 exactly), then held
    s, out = c.step(s, 0.0, 1.0)  # e = -1: leaves the limit at once
    assert out["u"] == pytest.approx(-0.1 + 0.5 - 0.1)


def test_pi_integrates_out_of_saturation() -> None:
    # integrating towards the inside of the limits is always allowed
    c = PiController(ts=0.1, kp=1.0, ki=1.0, i0=5.0, u_min=0.0, u_max=1.0)
    s, out = c.step(c.initial_state(), 0.0, 1.0)
    assert s.i == pytest.approx(5.0 - 0.1) and out["u"] == 1.0


def test_pi_ki_change_is_bumpless() -> None:
    c = PiController(ts=0.1, kp=1.0, ki=1.0)
    s = c.initial_state()
    for _ in range(10):
        s, out = c.step(s, 1.0, 0.5)
    c2 = c.with_params(ki=3.0)
    _, out2 = c2.step(s, 1.0, 1.0)  # zero error: u is the held integral, whatever ki is
    assert out2["u"] == pytest.approx(s.i)


def test_registry_and_validation() -> None:
    p = build_controller("p", 0.05, {"kp": 1.0})
    pi = build_controller("pi", 0.05, {"kp": 1.0, "ki": 0.5, "u_max": 10.0})
    assert isinstance(p, PController) and isinstance(pi, PiController)
    assert p.params() == {"ts": 0.05, "kp": 1.0, "u_min": None, "u_max": None}
    assert pi.static_gain() == math.inf and p.static_gain() == 1.0
    with pytest.raises(ValueError, match="^u_min "):
        PiController(ts=0.1, u_min=1.0, u_max=1.0)
    with pytest.raises(ValueError, match="^ts "):
        PiController(ts=0.0)
    with pytest.raises(ValueError, match="^kp "):
        PController(ts=0.1, kp=math.nan)
