"""FOPDT plant against first principles: closed-form step response, scipy ZOH, fine simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from services.algorithms.plants.fopdt import FopdtPlant, split_delay
from services.algorithms.registry import build_plant


def run(plant: FopdtPlant, u: np.ndarray) -> np.ndarray:
    s = plant.initial_state()
    ys = []
    for k, uk in enumerate(u):
        ys.append(plant.output(s, k))
        s = plant.step(s, float(uk), k)
    return np.array(ys)


def analytic_step(K: float, T: float, tau: float, t: np.ndarray) -> np.ndarray:
    # unit step applied at t = 0: zero before the dead time, first-order rise after it
    return np.where(t >= tau, K * (1.0 - np.exp(-(t - tau) / T)), 0.0)


@pytest.mark.parametrize("tau", [0.0, 0.05, 0.1, 0.3])
def test_step_response_whole_sample_delay(tau: float) -> None:
    ts, K, T = 0.05, 2.0, 1.0
    p = FopdtPlant(ts=ts, K=K, T=T, tau=tau)
    assert p.coefficients()[2] == 0.0  # whole-sample delay: no fractional part
    t = np.arange(200) * ts
    np.testing.assert_allclose(run(p, np.ones(200)), analytic_step(K, T, tau, t), atol=1e-12)


@pytest.mark.parametrize("tau", [0.013, 0.07, 0.1234, 0.49])
def test_step_response_fractional_delay(tau: float) -> None:
    # exact at the sample instants even when τ falls between them
    ts, K, T = 0.05, 0.7, 0.4
    p = FopdtPlant(ts=ts, K=K, T=T, tau=tau)
    t = np.arange(120) * ts
    np.testing.assert_allclose(run(p, np.ones(120)), analytic_step(K, T, tau, t), atol=1e-12)


def test_whole_sample_delay_equals_scipy_cont2discrete() -> None:
    # delay-free part through scipy's ZOH, then d samples of pure delay on the input
    ts, K, T, d = 0.1, 1.5, 0.8, 3
    ss = (np.array([[-1 / T]]), np.array([[K / T]]), np.eye(1), np.zeros((1, 1)))
    ad, bd, _, _, _ = signal.cont2discrete(ss, ts, method="zoh")
    u = np.random.default_rng(1).uniform(-1, 1, 80)
    ref, y = [], 0.0
    for k in range(80):
        ref.append(y)
        y = ad[0, 0] * y + bd[0, 0] * (u[k - d] if k >= d else 0.0)
    np.testing.assert_allclose(run(FopdtPlant(ts=ts, K=K, T=T, tau=d * ts), u), ref, atol=1e-12)


def test_fractional_delay_against_fine_simulation() -> None:
    # lsim of the delay-free lag on a grid 1000x finer, where τ is a whole number of fine steps
    ts, K, T, tau, fine = 0.1, 1.3, 0.6, 0.237, 1000
    u = np.random.default_rng(2).uniform(-1, 1, 60)
    dt = ts / fine
    uf = np.repeat(u, fine)
    shift = round(tau / dt)
    uf = np.concatenate([np.zeros(shift), uf[:-shift]])
    tf = np.arange(uf.size) * dt
    _, yf, _ = signal.lsim(([K], [T, 1.0]), uf, tf, interp=False)
    np.testing.assert_allclose(run(FopdtPlant(ts=ts, K=K, T=T, tau=tau), u), yf[::fine], atol=1e-9)


def test_split_delay() -> None:
    assert split_delay(0.1, 0.05) == (2, 0.0)
    assert split_delay(0.3, 0.1) == (3, 0.0)  # 0.3/0.1 = 2.9999999999999996 in floats
    d, theta = split_delay(0.125, 0.05)
    assert d == 2 and theta == pytest.approx(0.025)


def test_gain_change_keeps_state_and_delay_line() -> None:
    # K 2 -> 0.2 mid-run (thesis eq. 4.17): the output is continuous, the inputs in flight keep
    # coming out, and the new steady state is 0.2 * u
    ts = 0.05
    p = FopdtPlant(ts=ts, K=2.0, T=1.0, tau=0.1)
    s = p.initial_state()
    for k in range(400):
        s = p.step(s, 1.0, k)
    assert s.y == pytest.approx(2.0, abs=1e-6)
    p2 = p.with_params(K=0.2)
    assert p2.truth(s)["static_gain"] == 0.2 and p2.truth(s)["tau"] == 0.1
    s2 = p2.step(s, 1.0, 400)
    # one sample of the lag towards the new equilibrium 0.2: y+ = φ y + 0.2 (1 - φ)
    phi = math.exp(-ts)
    assert s2.y == pytest.approx(phi * s.y + 0.2 * (1 - phi), abs=1e-12)
    for k in range(401, 800):
        s2 = p2.step(s2, 1.0, k)
    assert s2.y == pytest.approx(0.2, abs=1e-6)


def test_time_constant_change_and_load() -> None:
    p = FopdtPlant(ts=0.1, K=1.0, T=1.0, tau=0.2, load=0.5)
    s = p.initial_state()
    for k in range(300):
        s = p.step(s, 1.0, k)
    assert s.y == pytest.approx(1.5, abs=1e-9)  # K (u + load)
    p2 = p.with_params(T=3.0)
    s2 = p2.step(s, 1.0, 300)
    assert s2.u_past == s.u_past and s2.y == pytest.approx(1.5, abs=1e-9)


def test_tau_change_resizes_delay_line() -> None:
    p = FopdtPlant(ts=0.1, K=1.0, T=1.0, tau=0.1)
    s = p.step(p.initial_state(), 1.0, 0)
    longer = p.with_params(tau=0.4)
    s2 = longer.step(s, 1.0, 1)
    assert len(s2.u_past) == longer.delay_samples + 1 == 5
    shorter = p.with_params(tau=0.0)
    assert len(shorter.step(s, 1.0, 1).u_past) == 1


def test_noise_is_counter_based() -> None:
    p = FopdtPlant(ts=0.1, noise_std=0.1, seed=3)
    s = p.initial_state()
    assert p.output(s, 7) == p.output(s, 7) != p.output(s, 8)
    assert FopdtPlant(ts=0.1).output(s, 7) == 0.0


def test_registry_and_validation() -> None:
    p = build_plant("fopdt", 0.05, {"K": 2.0, "T": 1.0, "tau": 0.1})
    assert isinstance(p, FopdtPlant) and p.delay_samples == 2
    assert p.params()["K"] == 2.0
    bads = [({"T": 0.0}, "T"), ({"tau": -0.1}, "tau"), ({"noise_std": -1.0}, "noise_std")]
    for bad, field in bads:
        with pytest.raises(ValueError, match=f"^{field} "):
            FopdtPlant(ts=0.05, **bad)
    with pytest.raises(ValueError, match="^ts "):
        FopdtPlant(ts=0.0)
