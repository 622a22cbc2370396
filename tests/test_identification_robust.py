"""The robust options of the frequency-response identifier (thesis ch. V; Ioannou and Sun ch. 8).

Each mechanism against first principles: a dead zone never updates on pure noise below its
threshold; the σ-modification gives ``(1 - γσ)^t`` decay without data and a drift bounded by the
data's error; the excitation monitor freezes the bands a constant input leaves without energy and
lets them learn again under sines. Plant outputs are scipy's lfilter from rest; all noise seeded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from services.algorithms.controllers.afrc import AfrcController
from services.algorithms.identification.frequency import FrequencyIdentifier

TS = 0.25
OMEGA = [0.0, 1.0, 5.0, 10.0]
FOPDT = ([0.1175], [1.0, -0.8825], 5)


def plant_out(u: np.ndarray) -> np.ndarray:
    num, den, delay = FOPDT
    return lfilter(np.concatenate([np.zeros(delay), num]), den, u)


def true_response(theta: np.ndarray) -> np.ndarray:
    num, den, delay = FOPDT
    zi = np.exp(-1j * theta)
    return zi ** delay * np.polyval(np.asarray(num)[::-1], zi) / np.polyval(np.asarray(den)[::-1], zi)


def sines(n: int, dc: float = 1.0) -> np.ndarray:
    t = np.arange(n)
    return dc + sum(np.sin(w * TS * t) for w in OMEGA[1:])


def run(ident: FrequencyIdentifier, u: np.ndarray, y: np.ndarray):
    """The identifier's state after every sample of (u, y), from its initial one."""
    s = ident.initial_state()
    for uk, yk in zip(u, y, strict=True):
        s = ident.advance(s, uk, yk)
    return s


def test_off_is_the_plain_update_bit_for_bit() -> None:
    u = sines(600) + np.random.default_rng(3).uniform(0, 0.5, 600)
    y = plant_out(u)
    plain, zeroed = FrequencyIdentifier(TS, OMEGA), FrequencyIdentifier(TS, OMEGA, dead_zone=0.0,
                                                                         leakage=0.0)
    assert not zeroed.robust
    s1, s2 = plain.initial_state(), zeroed.initial_state()
    for i in range(u.size):
        s1, s2 = plain.advance(s1, u[i], y[i]), zeroed.advance(s2, u[i], y[i])
    assert s1.c == s2.c and s1.d == s2.d


def test_dead_zone_never_updates_on_noise_below_its_threshold() -> None:
    # the identifier starts at the plant's own response; the output is the plant's plus noise
    # bounded by b, so its error is H'_k(noise), |·| <= b Σ|h'_k| <= the dead zone g(k)
    ident0 = FrequencyIdentifier(TS, OMEGA)
    truth = true_response(ident0.filters.theta)
    b = 0.05
    l1 = np.sum(np.abs(ident0._g), axis=1)  # Σ |h'_k|: the worst-case gain of the target's filter
    ident = FrequencyIdentifier(TS, OMEGA, dead_zone=tuple((b * l1 * 1.0001).tolist()))
    n, lead = 3000, 400  # the plant's transient (0.8825^400) is over before the identifier starts
    u = sines(n + lead, dc=2.0)
    noise = np.random.default_rng(7).uniform(-b, b, n)
    y = plant_out(u)[lead:] + noise
    u = u[lead:]
    s = ident.initial_state(truth, at_rest=False)
    c0, d0 = s.c, s.d
    for i in range(n):
        s = ident.advance(s, u[i], y[i])
    assert s.updates == n - ident.window + 1  # every sample with full windows was offered ...
    assert s.c == c0 and s.d == d0  # ... and none moved the estimate: the error was noise only
    # the same data without the dead zone does move it (the test is not vacuous)
    s = ident0.initial_state(truth, at_rest=False)
    for i in range(n):
        s = ident0.advance(s, u[i], y[i])
    assert max(abs(a - b_) for a, b_ in zip(s.c, c0, strict=True)) > 1e-4


def test_dead_zone_sized_from_the_noise() -> None:
    ident = FrequencyIdentifier(TS, OMEGA, dead_zone=0.01, noise_std=0.02)
    norms = np.sqrt(np.sum(ident._g ** 2, axis=1))  # ||H'_k||₂ from the filters' taps
    np.testing.assert_allclose(ident.noise_thresholds, 3 * 0.02 * norms)
    np.testing.assert_allclose(ident.thresholds, 0.01)


def test_leakage_without_data_decays_as_one_minus_gamma_sigma() -> None:
    gamma, sigma = 0.1, 0.2
    ident = FrequencyIdentifier(TS, OMEGA, gamma=gamma, leakage=sigma)
    s = ident.initial_state(true_response(ident.filters.theta))
    start = np.array(s.c)
    s = type(s)(tuple((start + 1.0).tolist()), s.d, s.u_win, s.y_win, s.known, anchor=s.anchor)
    n = 50
    for _ in range(n):  # u = y = 0: φ = 0, ε = 0, only the leakage acts
        s = ident.advance(s, 0.0, 0.0)
    np.testing.assert_allclose(np.array(s.c) - start, (1.0 - gamma * sigma) ** n, rtol=1e-12)


def test_leakage_bounds_the_drift() -> None:
    # |ζ_{t+1} - ζ°| <= (1 - γσ)|ζ_t - ζ°| + γ |φ| |ε°| / m² (the update contracts for γ(1 + σ) <= 1),
    # so |ζ_t - ζ°| <= max(|ζ_0 - ζ°|, sup |φ||ε°|/m² / σ), ε° the anchor's error: computed here
    # from the data, then checked on every sample
    gamma, sigma = 0.1, 0.05
    ident = FrequencyIdentifier(TS, OMEGA, gamma=gamma, leakage=sigma)
    n = 4000
    rng = np.random.default_rng(11)
    u = 1.0 + 0.2 * rng.standard_normal(n)  # poor excitation ...
    y = plant_out(u) + 0.5 * np.sin(0.01 * np.arange(n)) + 0.3 * rng.standard_normal(n)  # ... big disturbance
    s = ident.initial_state(true_response(ident.filters.theta))
    c0, d0 = np.array(s.c), np.array(s.d)
    worst = np.zeros(ident.n_bands)
    dev = np.zeros(ident.n_bands)
    for i in range(n):
        s = ident.advance(s, u[i], y[i])
        ua, ya = np.array(s.u_win), np.array(s.y_win)
        p0, p1 = ident._f0 @ ua, ident._f1 @ ua
        e0 = ident._g @ ya - (p0 * c0 + p1 * d0)
        worst = np.maximum(worst, np.hypot(p0, p1) * np.abs(e0) / (1.0 + p0 * p0 + p1 * p1))
        dev = np.maximum(dev, np.hypot(np.array(s.c) - c0, np.array(s.d) - d0))
    assert np.all(dev <= worst / sigma + 1e-12)
    assert np.all(dev > 0)  # it did move


def test_a_constant_input_freezes_bands_1_to_L_and_sines_wake_them() -> None:
    ident = FrequencyIdentifier(TS, OMEGA, excitation_window=40, excitation_min=[0.0, 0.05, 0.05, 0.05])
    n = 800
    u = np.full(n, 2.0)
    y = plant_out(u) + 0.02 * np.random.default_rng(5).standard_normal(n)  # noise on y only
    s = ident.initial_state()
    frozen_at = None
    for i in range(n):
        s = ident.advance(s, u[i], y[i])
        ex = ident.excited(s)
        assert ex[0]  # a constant is rich at ω = 0 (Definition 3.1)
        if not ex[1:].any() and frozen_at is None:
            frozen_at = (i, s.c[1:], s.d[1:])
    assert frozen_at is not None and frozen_at[0] == 0  # never excited: frozen from the start
    assert s.c[1:] == frozen_at[1] and s.d[1:] == frozen_at[2]  # bit for bit
    assert s.c[0] != 0.0  # band 0 learned
    assert ident.amplitudes(s)[0] == pytest.approx(2.0)
    # sines at the design frequencies: every band is excited again and converges
    u2 = sines(12000, dc=2.0)
    y2 = plant_out(np.concatenate([u, u2]))[n:]
    for i in range(u2.size):
        s = ident.advance(s, u2[i], y2[i])
    assert ident.excited(s).all()
    np.testing.assert_allclose(ident.amplitudes(s)[1:], 1.0, rtol=0.05)
    a, b = ident.response(s)
    np.testing.assert_allclose(a + 1j * b, true_response(ident.filters.theta), atol=2e-3)


@pytest.mark.parametrize("field,value", [
    ("dead_zone", -0.1), ("dead_zone", [0.1, 0.1]), ("dead_zone", math.nan), ("noise_std", "x"),
    ("leakage", -1.0), ("leakage", 20.0), ("leak_to", "nowhere"), ("excitation_window", 2.5),
    ("excitation_min", [0, 1]), ("excitation_share", 1.5), ("normalization", -1.0)])
def test_bad_robust_options_name_their_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        FrequencyIdentifier(TS, OMEGA, **{field: value})


def test_normalization_needs_a_window() -> None:
    with pytest.raises(ValueError, match="excitation_window"):
        FrequencyIdentifier(TS, OMEGA, normalization=10.0)


AFRC = dict(plant_num=[0.1175], plant_den=[1.0, -0.8825], plant_delay=5, desired_num=[0.02],
            desired_den=[1.0, -0.92], desired_delay=1, omega=OMEGA)


def test_probe_adds_the_sines_and_nothing_when_off() -> None:
    plain = AfrcController(ts=TS, **AFRC)
    probed = AfrcController(ts=TS, **AFRC, probe_amplitude=[0.1, 0.2, 0.3])
    s1, s2 = plain.initial_state(), probed.initial_state()
    for k in range(20):
        s1, o1 = plain.step(s1, 1.0, 0.2)
        s2, o2 = probed.step(s2, 1.0, 0.2)
        expect = sum(a * math.sin(w * TS * k) for a, w in zip([0.1, 0.2, 0.3], OMEGA[1:], strict=True))
        assert plain.probe(k) == 0.0
        assert probed.probe(k) == pytest.approx(expect, abs=1e-12)
        if k < 7:  # before the first update (the windows fill) both design the same controller
            assert o2["u"] == pytest.approx(o1["u"] + expect, abs=1e-12)


@pytest.mark.parametrize("value", [-0.1, [0.1, 0.1], "a", [0.1, math.inf, 0.1]])
def test_bad_probe_names_its_field(value: object) -> None:
    with pytest.raises(ValueError, match="probe_amplitude"):
        AfrcController(ts=TS, **AFRC, probe_amplitude=value)


def test_prefilter_keeps_the_identity_at_the_design_frequencies() -> None:
    # the same unit-gain low-pass on u and y multiplies both sides of eq. 3.21's regression by
    # F(z_k) at every design frequency, so on sines at Ω it still converges to the plant's response
    ident = FrequencyIdentifier(TS, OMEGA, prefilter=0.5)
    assert ident.robust
    n = 30000  # |F(z_3)| = 0.34 at 10 rad/s: band 3's regressor is a third, its convergence slower
    u = sines(n, dc=1.0)
    y = plant_out(u)
    s = run(ident, u, y)
    a, b = ident.response(s)
    np.testing.assert_allclose(a + 1j * b, true_response(ident.filters.theta), atol=2e-3)


@pytest.mark.parametrize("value", [-0.1, 1.0, math.nan, "x"])
def test_bad_prefilter_names_its_field(value: object) -> None:
    with pytest.raises(ValueError, match="prefilter"):
        FrequencyIdentifier(TS, OMEGA, prefilter=value)


def test_leak_to_trusted_keeps_an_estimate_the_data_does_not_contradict() -> None:
    # u = y = 0: the error is 0, inside any dead zone, so the estimate becomes the anchor and the
    # leakage pulls it nowhere; toward the initial estimate it decays as (1 - γσ)^t instead
    gamma, sigma, n = 0.1, 0.2, 50
    ends = {}
    for to in ("trusted", "initial"):
        ident = FrequencyIdentifier(TS, OMEGA, gamma=gamma, leakage=sigma, dead_zone=0.01, leak_to=to)
        s = ident.initial_state(true_response(ident.filters.theta))
        start = np.array(s.c) + 1.0
        s = type(s)(tuple(start.tolist()), s.d, s.u_win, s.y_win, s.known, anchor=s.anchor)
        for _ in range(n):
            s = ident.advance(s, 0.0, 0.0)
        ends[to] = np.array(s.c) - (start - 1.0)
    assert np.all(ends["trusted"] == 1.0)
    np.testing.assert_allclose(ends["initial"], (1.0 - gamma * sigma) ** n, rtol=1e-12)


def test_excitation_share_holds_band_0_while_u_swings() -> None:
    # band 0's share of u's power: mean² / P. A swing of 1.5 V on 2 V gives 4/(4 + 1.125) = 0.78,
    # below 0.9: band 0 holds; a constant input gives 1 and band 0 learns again
    ident = FrequencyIdentifier(TS, OMEGA, excitation_window=20, excitation_share=[0.9, 0.0, 0.0, 0.0])
    n = 1500
    t = np.arange(n)
    u = np.concatenate([2.0 + 1.5 * np.sin(0.3 * TS * t), np.full(n, 2.0)])
    y = plant_out(u)
    s = ident.initial_state()
    held = []
    for i in range(u.size):
        s = ident.advance(s, u[i], y[i])
        if 300 <= i < n:  # the monitor's windows have seen the swing
            held.append(s.c[0])
            assert not ident.excited(s)[0]
    assert len(set(held)) == 1  # bit for bit
    assert ident.excited(s)[0] and s.c[0] != held[0]
    assert ident.amplitudes(s)[0] == pytest.approx(2.0, rel=1e-3)


def test_every_robust_option_reaches_the_identifier_from_the_afrc_controller() -> None:
    """The AFRC controller passes ROBUST_OPTIONS on by name: an option the identifier gains but
    the list lacks would be silently left at its default."""
    import dataclasses

    from services.algorithms.controllers.afrc import AfrcController
    from services.algorithms.identification.frequency import ROBUST_OPTIONS, FrequencyIdentifier

    own = {f.name for f in dataclasses.fields(FrequencyIdentifier) if f.init}
    assert own - {"ts", "omega", "gamma", "mu"} == set(ROBUST_OPTIONS)
    assert set(ROBUST_OPTIONS) <= {f.name for f in dataclasses.fields(AfrcController)}
    # the controller declares them again (its parameters): off by the same defaults
    ident = {f.name: f.default for f in dataclasses.fields(FrequencyIdentifier)}
    ctrl = {f.name: f.default for f in dataclasses.fields(AfrcController)}
    assert {n: ctrl[n] for n in ROBUST_OPTIONS} == {n: ident[n] for n in ROBUST_OPTIONS}


def test_bandpass_keeps_the_identity_and_confines_the_fit_to_its_band() -> None:
    # the same real resonator F_k on band k's regressor and target multiplies both sides of eq.
    # 3.21's regression by F_k(z_k) (modulus 1) at ω_k: on sines at Ω the limit is the plant's
    # response. Content away from ω_k that H_1 passes (a slow sine, as the section 3.4 reference,
    # |H_1| = 1.7 there, and white noise, |H_1| up to 44.9) biases band 1 without it (the 2-tap
    # band model is exact only at z_1), and F_1 (bandwidth ~ (1 - ρ)/Ts) cuts that bias down
    ident = FrequencyIdentifier(TS, OMEGA, bandpass=0.95)
    assert ident.robust
    n = 6000
    u = sines(n, dc=1.0)
    y = plant_out(u)
    s = run(ident, u, y)
    a, b = ident.response(s)
    np.testing.assert_allclose(a + 1j * b, true_response(ident.filters.theta), atol=1e-3)
    t = np.arange(n)
    rng = np.random.default_rng(0)
    u_off = (1.0 + 0.2 * np.sin(1.0 * TS * t) + 1.0 * np.sin(0.0628 * TS * t)
             + 0.3 * rng.standard_normal(n))
    y_off = plant_out(u_off)
    g1 = true_response(ident.filters.theta)[1]
    err = {}
    for rho in (0.0, 0.95):
        idn = FrequencyIdentifier(TS, OMEGA, bandpass=rho)
        s = run(idn, u_off, y_off)
        a, b = idn.response(s)
        err[rho] = abs(a[1] + 1j * b[1] - g1) / abs(g1)
    assert err[0.95] < err[0.0] / 3, err


@pytest.mark.parametrize("value", [[0.9, 0.9, 0.9, 0.9], 1.0, -0.1, [0, 0.9, 0.9]])
def test_bad_bandpass_names_its_field(value: object) -> None:
    with pytest.raises(ValueError, match="bandpass"):
        FrequencyIdentifier(TS, OMEGA, bandpass=value)


def test_lag0_makes_band_0_exact_on_a_delayed_plant_under_a_slow_input() -> None:
    # y_t = g u_{t-d} and u = 1 + sin(0.3 t) (below ω_1, not in Ω): band 0's regression H'_0 y_t
    # = c(0) H_0 u_{t-δ} is exact for every input when δ = d (H'_0 = H_0 here, A(0) = c(0)); with
    # δ = 0 the normalized gradient reads y's lag behind u as a gain that swings along the sine
    g, dl, n = 0.8, 6, 3000
    t = np.arange(n)
    u = 1.0 + np.sin(0.3 * TS * t)
    y = np.concatenate([np.zeros(dl), g * u[:-dl]])
    worst = {}
    for lag in (0, dl):
        ident = FrequencyIdentifier(TS, OMEGA, lag0=lag)
        assert ident.robust == (lag > 0)
        s, a0 = ident.initial_state(), []
        for i in range(n):
            s = ident.advance(s, u[i], y[i])
            a0.append(ident.response(s)[0][0])
        worst[lag] = float(np.max(np.abs(np.array(a0[-1000:]) - g)))
    assert worst[dl] < 1e-9 and worst[0] > 0.05, worst


@pytest.mark.parametrize("value", [-1, 1.5, "x", True])
def test_bad_lag0_names_its_field(value: object) -> None:
    with pytest.raises(ValueError, match="lag0"):
        FrequencyIdentifier(TS, OMEGA, lag0=value)
