"""The adaptive frequency-response compensator (thesis section 3.3.2) as a pure step.

Expected values come from first principles: the interpolation conditions G_c(z_k) = G_o/(A + jB)
evaluated here with numpy polyval, G_d r by scipy's lfilter, the fixed loop's static gain from
G_o(1), closed loops simulated by their recurrences. No bus (the bus tests are separate).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import lfilter

from services.algorithms.controllers.afrc import AfrcController
from services.algorithms.controllers.lagrange import LagrangeController
from services.algorithms.plants.fopdt import FopdtPlant
from services.algorithms.registry import build_controller
from services.core import loop
from services.core.experiment import load
from services.offline.simulate import simulate

TS = 0.25
# section 3.4: the nominal FOPDT of eq. 2.58 and the thermal specification of eq. 3.31
NOMINAL = {"plant_num": [0.1175], "plant_den": [1.0, -0.8825], "plant_delay": 5,
           "desired_num": [0.02], "desired_den": [1.0, -0.92], "desired_delay": 1,
           "omega": [0.0, 1.0, 5.0, 10.0]}
BOUNDS = {"A_min": [0.5, -1.0, -1.0, -1.0], "A_max": [2.5, 5.0, 5.0, 5.0],
          "B_min": [-1.0, -1.0, -1.0], "B_max": [5.0, 5.0, 5.0]}
THETA = np.asarray(NOMINAL["omega"]) * TS
ZI = np.exp(-1j * THETA)  # z_k^-1


def poly_at(p, zi=ZI) -> np.ndarray:
    return np.polyval(np.asarray(p, dtype=float)[::-1], zi)


def tf_at(num, den, delay, zi=ZI) -> np.ndarray:
    return zi**delay * poly_at(num, zi) / poly_at(den, zi)


G_NOM = tf_at(NOMINAL["plant_num"], NOMINAL["plant_den"], 5)
G_D = tf_at(NOMINAL["desired_num"], NOMINAL["desired_den"], 1)
G_O = G_D / (1 - G_D)  # eq. 2.15


def afrc(**kw) -> AfrcController:
    return AfrcController(ts=TS, **{**NOMINAL, **BOUNDS, **kw})


def thermal_r(k: int) -> float:
    return 12.0 + 3.0 * math.sin(0.0628 * k * TS)  # the reference of section 3.4


def test_the_initial_controller_interpolates_G_o_over_the_nominal_response() -> None:
    c = afrc()
    taps = c.initial_state().taps
    assert np.max(np.abs(poly_at(taps) - G_O / G_NOM)) < 1e-9  # eq. 2.19 at every ω_k
    out = c.step(c.initial_state(), 12.0, 3.0)[1]
    for k in range(4):
        assert complex(out[f"A{k}"], out[f"B{k}"]) == pytest.approx(G_NOM[k], abs=1e-12)


def test_outputs_are_flat_floats_with_ym_the_desired_response() -> None:
    c = afrc()
    s = c.initial_state()
    rs = [thermal_r(k) for k in range(60)]
    yms = []
    for k, r in enumerate(rs):
        s, out = c.step(s, r, 2.5 + 0.01 * k)
        yms.append(out["ym"])
    want = lfilter([0.0, 0.02], [1.0, -0.92], rs)  # G_d r from rest
    assert np.max(np.abs(np.array(yms) - want)) < 1e-12
    names = {"u", "e", "ym", "u_own", "offset", "saturated", "sat_count", "dc_gain", "pole_radius",
             "clamped", "clamp_hits", "unstable_count", "infeasible_count", "identified"}
    names |= {f"{p}{k}" for p in ("A", "B", "Af", "Bf", "c", "d") for k in range(4)}
    assert set(out) == names
    assert all(type(v) is float for v in out.values()), {k: type(v) for k, v in out.items()}
    assert out["B0"] == 0.0 and out["d0"] == 0.0


def test_every_applied_redesign_is_chapter_2s_design_for_the_clamped_estimates() -> None:
    """Drive it on a plant with twice the nominal gain; whenever the published verdicts say the
    design was applied, the taps interpolate G_o/(A + jB) of the published clamped estimates."""
    c = afrc()
    p = FopdtPlant(ts=TS, K=2.0, T=2.0, tau=1.0, y0=3.0, u0=1.5)
    ps, s = p.initial_state(), c.initial_state()
    checked = 0
    for k in range(300):
        y = p.output(ps, k)
        prev = s
        s, out = c.step(s, thermal_r(k), y)
        ps = p.step(ps, out["u"], k)
        if s.taps != prev.taps:
            g = np.array([complex(out[f"A{j}"], out[f"B{j}"]) for j in range(4)])
            assert np.max(np.abs(poly_at(s.taps) - G_O / g)) < 1e-8
            assert s.radius < 1.0
            checked += 1
    assert checked > 100


def run_gain_step(ctl, K2: float = 2.0, n: int = 600, k_step: int = 240) -> tuple[np.ndarray, ...]:
    """The nominal FOPDT (eq. 2.57) at its steady state y = u = 3; K steps to K2 at 60 s."""
    p = FopdtPlant(ts=TS, K=1.0, T=2.0, tau=1.0, y0=3.0, u0=3.0)
    ps, s = p.initial_state(), ctl.initial_state()
    ys, yms = np.empty(n), np.empty(n)
    for k in range(n):
        if k == k_step:
            p = p.with_params(K=K2)
        ys[k] = p.output(ps, k)
        s, out = ctl.step(s, thermal_r(k), ys[k])
        yms[k] = out["ym"]
        ps = p.step(ps, out["u"], k)
    return ys, yms, s


def test_after_a_gain_step_the_adaptive_loop_recovers_and_the_fixed_one_does_not() -> None:
    """K: 1 -> 2 at 60 s. The fixed controller keeps G_c(1) = C(0) = G_o(1) = 1/3, so its loop's
    static gain becomes 2/3/(1 + 2/3) = 0.4 against G_d(1) = 0.25: 60 % too high. The adaptive one
    re-identifies A(0) and is within 10 % of G_d r in 25 s (measured 14 s) and ends within 6 %."""
    t = np.arange(600) * TS
    y, ym, s = run_gain_step(afrc())
    rel = np.abs(y - ym) / np.maximum(ym, 1e-9)  # G_d r starts from 0 at t = 0
    after = t >= 60.0
    late = t[np.nonzero(after & (rel > 0.10))[0]]
    assert late.size and late[-1] < 60.0 + 25.0
    tail = t >= t[-1] - 20.0
    assert rel[tail].max() < 0.06
    yf, ymf, _ = run_gain_step(LagrangeController(ts=TS, **NOMINAL))
    relf = np.abs(yf - ymf) / np.maximum(ymf, 1e-9)
    assert relf[tail].mean() == pytest.approx(0.6, abs=0.05)  # the static-gain error above
    assert rel[tail].max() < relf[tail].min()
    assert np.mean(np.abs(y - ym)[tail]) < 0.1 * np.mean(np.abs(yf - ymf)[tail])


def test_the_bounds_clamp_the_estimates_the_design_uses() -> None:
    """Eq. 3.30 on a plant with 1.6 times the nominal gain and A(0) <= 1.2 a priori (γ = 0.03:
    at γ = 0.1 the start-up transient on so strong a plant upsets the identifier, docs/afrc.md)."""
    c = afrc(A_max=[1.2, 5.0, 5.0, 5.0], gamma=0.03, u_min=0.0, u_max=10.0)
    p = FopdtPlant(ts=TS, K=1.6, T=2.0, tau=1.0, y0=3.0, u0=3.0 / 1.6)
    ps, s = p.initial_state(), c.initial_state()
    for k in range(400):
        y = p.output(ps, k)
        s, out = c.step(s, thermal_r(k), y)
        ps = p.step(ps, out["u"], k)
    assert out["Af0"] > 1.4 and out["A0"] == 1.2
    assert out["clamped"] >= 1.0 and out["clamp_hits"] > 50
    assert np.max(np.abs(poly_at(s.taps)[0] - G_O[0] / 1.2)) < 1e-9  # designed for the bound


def test_an_unstable_redesign_is_not_applied_and_is_counted() -> None:
    """Estimates with |G(1)| a hundredth of the nominal ask for a controller 100 times too strong
    at 1 rad/s; on the check model (the nominal dynamics at the identified static gain) that loop
    diverges, so the previous controller stays."""
    c = afrc(A_min=None, A_max=None, B_min=None, B_max=None)
    s0 = c.initial_state()
    bad = G_NOM.copy()
    bad[1] *= 0.01
    s = replace(s0, ident=c.identifier.initial_state(bad, at_rest=False))
    s1, out = c.step(s, 12.0, 3.0)
    assert s1.taps == s0.taps and out["unstable_count"] == 1.0 and out["infeasible_count"] == 0.0
    assert out["pole_radius"] < 1.0
    # the refused controller, by its interpolation conditions, on the nominal loop: it diverges
    refused = c.redesign(np.concatenate([bad.real, bad.imag]))[0].controller_num
    assert np.max(np.abs(poly_at(refused) - G_O / bad)) < 1e-8
    b = np.concatenate([np.zeros(5), NOMINAL["plant_num"]])
    char = np.polyadd(np.asarray(NOMINAL["plant_den"])[::-1], np.convolve(b, refused)[::-1])[::-1]
    e = lfilter([1.0], char, np.r_[1.0, np.zeros(400)])  # impulse response of 1/(A + q^-n B G_c)
    assert abs(e[-1]) > 1e3
    s2, out2 = c.step(s1, 12.0, 3.0)  # same estimates: the same verdict, counted again
    assert s2.taps == s0.taps and out2["unstable_count"] == 2.0


def test_a_zero_response_is_infeasible_and_the_last_controller_stays() -> None:
    c = afrc(A_min=None, A_max=None, B_min=None, B_max=None)
    s0 = c.initial_state()
    bad = G_NOM.copy()
    bad[2] = 0.0
    s = replace(s0, ident=c.identifier.initial_state(bad, at_rest=False))
    s1, out = c.step(s, 12.0, 3.0)
    assert s1.taps == s0.taps and out["infeasible_count"] == 1.0


def test_standby_freezes_the_estimates_and_adopt_resumes_them_bumplessly() -> None:
    """afrc drives a plant with 1.3 times the nominal gain and adapts; the fixed Lagrange
    controller takes over at 40 s (afrc in standby: it does not see the applied u, so its
    estimates must not move); afrc takes back at 65 s from the owner's last outputs."""
    fixed = LagrangeController(ts=TS, u_min=0.0, u_max=10.0, **NOMINAL)
    ad = afrc(u_min=0.0, u_max=10.0)
    p = FopdtPlant(ts=TS, K=1.3, T=2.0, tau=1.0, y0=3.0, u0=3.0 / 1.3)
    ps = p.initial_state()
    ctrls = {"fixed": fixed, "afrc": ad}
    seats = {name: loop.seat(c, name) for name, c in ctrls.items()}
    k_away, k_back = 240, 340
    w = ad.identifier.window
    outs, prev = [], {}
    for k in range(k_back + w + 5):
        y, r = p.output(ps, k), thermal_r(k)
        owner = "fixed" if k_away <= k < k_back else "afrc"
        step = {}
        for name, c in ctrls.items():  # the loop kernel's handover: adopt the previous owner's outputs
            src = loop.adopts_from(seats[name], owner)
            if src is not None:
                seats[name] = loop.adopt(c, seats[name], prev[src])
            seats[name], step[name] = loop.step(c, seats[name], k, k * TS, r, y, owner)
        of, oa = step["fixed"], step["afrc"]
        u = of["u"] if owner == "fixed" else oa["u"]
        outs.append((oa, u))
        prev = {"fixed": of, "afrc": oa}
        ps = p.step(ps, u, k)
    assert outs[k_away - 1][0]["A0"] > 1.15  # it had adapted toward K = 1.3
    standby = [o for o, _ in outs[k_away + 1: k_back]]
    assert all(o["identified"] == 0.0 for o in standby)
    assert {(o["c0"], o["c1"], o["d1"], o["A0"]) for o in standby} == {
        (standby[0]["c0"], standby[0]["c1"], standby[0]["d1"], standby[0]["A0"])}
    oa, u = outs[k_back]
    u_before = outs[k_back - 1][1]
    gap = abs(oa["u_own"] - u_before)  # what a take-over without the offset would jump by
    assert gap > 0.3 and abs(u - u_before) < 0.1 * gap
    # the regressor window holds the adopted u from the swap on: N + 1 samples until updates
    flags = [o["identified"] for o, _ in outs[k_back:]]
    assert flags[: w - 1] == [0.0] * (w - 1) and flags[w - 1] == 1.0


def test_parameters_round_trip_and_a_change_of_bands_restarts_the_estimates() -> None:
    c = afrc(gamma=[0.1, 0.05, 0.05, 0.05], u_min=0.0, u_max=10.0)
    assert AfrcController(**c.params()) == c
    assert build_controller("afrc", TS, {k: v for k, v in c.params().items() if k != "ts"}) == c
    s = c.initial_state()
    for k in range(30):
        s, _ = c.step(s, thermal_r(k), 3.0)
    omega = [0.0, 2.0, 8.0]
    c2 = c.with_params(omega=omega, gamma=0.1, A_min=None, A_max=None, B_min=None, B_max=None)
    s2, out = c2.step(s, 12.0, 3.0)
    assert len(s2.ident.c) == 3 and "A3" not in out and len(s2.taps) == 5
    g2 = tf_at(NOMINAL["plant_num"], NOMINAL["plant_den"], 5, np.exp(-1j * np.asarray(omega) * TS))
    for k in range(3):  # restarted from the nominal response at the new frequencies
        assert complex(out[f"A{k}"], out[f"B{k}"]) == pytest.approx(g2[k], abs=1e-12)


@pytest.mark.parametrize("kw, needle", [
    ({"gamma": 2.0}, "gamma = 2.0"),
    ({"gamma": [0.1, 0.1]}, "gamma has 2 values"),
    ({"A_min": [2.6, -1, -1, -1]}, "A_min[0] = 2.6 > A_max[0] = 2.5"),
    ({"A_min": [1.1, -1, -1, -1]}, "A(0) = 1 of the initial estimate"),
    ({"B_max": [-0.5, 5.0, 5.0]}, "B(1) = -0.353"),
    ({"A_max": [2.5, 5.0, 5.0]}, "A_max has 3 values but needs 4"),
    ({"B_min": [-1.0, -1.0, -1.0, -1.0]}, "B_min has 4 values but needs 3"),
    ({"A_min": [0.5, -1, math.inf, -1]}, "A_min[2] = inf"),
    ({"omega": [0.0, 1.0, 5.0, 20.0]}, "omega[3] = 20.0"),
    ({"plant_den": [1.0, -1.1]}, "plant_den = [1.0, -1.1]"),
    ({"stability_model": "oracle"}, "stability_model = 'oracle'"),
    ({"u_min": 5.0, "u_max": 1.0}, "u_min must be < u_max"),
    ({"bumpless_tau": -1.0}, "bumpless_tau = -1.0"),
])
def test_bad_parameters_are_refused_naming_the_field(kw, needle) -> None:
    with pytest.raises(ValueError) as exc:
        afrc(**kw)
    assert needle in str(exc.value)


def test_missing_parameters_and_an_unstable_initial_design_are_refused() -> None:
    with pytest.raises(ValueError, match="afrc needs omega"):
        AfrcController.from_params(TS, {k: v for k, v in NOMINAL.items() if k != "omega"})
    slow = {"plant_num": [0.0198], "plant_den": [1.0, -0.9802], "plant_delay": 1,
            "desired_num": [0.25], "desired_den": [1.0, -0.5], "desired_delay": 1,
            "omega": [0.0, 0.05]}  # docs/lagrange.md, "An unstable design": radius 1.654
    with pytest.raises(ValueError, match="initial design .* unstable: closed-loop pole radius 1.654"):
        AfrcController(ts=1.0, **slow)


@pytest.mark.parametrize("name", ["afrc_pt326_throttle", "afrc_pt326_range"])
def test_the_experiments_load_and_run(name) -> None:
    exp = load(f"experiments/{name}.toml", {"loop.duration": 15.0})
    res = simulate(exp)
    assert res.y.size == 60 and np.all(np.isfinite(res.y))
    assert {"A0", "B3", "c1", "unstable_count", "clamp_hits"} <= set(res.outputs)
    first = simulate(exp)
    assert np.array_equal(first.u, res.u)  # deterministic to the bit


def test_the_report_recovery_table_measures_each_segment() -> None:
    """docs/afrc.md's recovery table (services/offline/afrc_report.py) on a made-up run: G_d r = 2,
    y 50 % off until 10 s then 5 %; one 20 % sample at 130 s; the last sample 20 % off."""
    from types import SimpleNamespace

    from services.offline.afrc_report import segment_recovery

    t = np.arange(1200) * TS
    ym = np.full(t.size, 2.0)
    y = ym * 1.05
    y[t < 10.0] = 3.0
    y[t == 130.0] = 2.4
    y[-1] = 1.6
    got = segment_recovery(SimpleNamespace(t=t, y=y, outputs={"ym": ym}))
    assert got[0] == (10.0, pytest.approx(0.05))
    assert got[1] == (30.25, pytest.approx(0.05))
    assert got[2] == (None, pytest.approx(0.2))
