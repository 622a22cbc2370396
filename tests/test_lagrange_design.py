"""Lagrange interpolation design (thesis ch. II): checked against first principles and the seed's table.

Every expected value here is computed from the definitions (transfer functions evaluated by
``numpy.polynomial``, Lagrange polynomials built from their roots, loops simulated by their
recurrences) or printed in the thesis (table of section 2.3.5), never by the design code.

Tolerances: interpolation to 1e-9 relative to ``max(1, max_k |C + jD|)`` (rounding grows with the
size of the coefficients, which grows as |G_p| shrinks or frequencies crowd; the random frequency
sets keep gaps of at least π/(10(L + 1)) rad/sample); for μ < 1 the bound ``(1 - μ) Σ i |g_i|``
derived in the design module's docstring, plus the same rounding allowance.
"""

from __future__ import annotations

import argparse
import cmath
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import polynomial as P
from scipy.signal import lfilter

from services.algorithms.design.lagrange import (
    DiscreteTF,
    design_from_params,
    design_lagrange,
    filter_bank_output,
    lagrange_weights,
    lagrange_weights_product,
)
from services.offline import design as design_cli

REPO = Path(__file__).resolve().parents[1]
SETTINGS = settings(deadline=None, max_examples=60)

# Thesis section 2.3.5 (eqs. 2.58, 2.59)
EX = {"ts": 0.25, "plant_num": [0.1175], "plant_den": [1.0, -0.8825], "plant_delay": 5,
      "desired_num": [0.1106], "desired_den": [1.0, -0.7788], "desired_delay": 5,
      "omega": [0.0, 5.0265, 10.0531]}
TABLE = {"omega": [0.000, 5.027, 10.053], "A": [1.000, 0.069, 0.063], "B": [0.000, -0.080, -0.019],
         "c": [1.000, 2.123, 2.124], "d": [0.000, -0.639, 1.703]}

# A slow plant (K = 1, T = 50 s, Ts = 1 s, one sample of delay) and a fast spec: with Ω = {0, 0.05}
# the interpolant is a 3-tap FIR with huge taps and the loop is unstable; Ω = {0, 1, 2, 3} is stable.
SLOW = {"ts": 1.0, "plant_num": [0.0198], "plant_den": [1.0, -0.9802], "plant_delay": 1,
        "desired_num": [0.25], "desired_den": [1.0, -0.5], "desired_delay": 1}


def at(coefs: np.ndarray | list[float], theta: np.ndarray) -> np.ndarray:
    """``Σ c_i z^-i`` at ``z = e^{jθ}``."""
    return P.polyval(np.exp(-1j * np.asarray(theta)), np.asarray(coefs, dtype=float))


def tf(num: list[float], den: list[float], delay: int, theta: np.ndarray) -> np.ndarray:
    return np.exp(-1j * delay * theta) * at(num, theta) / at(den, theta)


def target(p: dict, theta: np.ndarray) -> np.ndarray:
    """``C + jD = G_o/G_p`` with ``G_o = G_d/(1 - G_d)`` (eqs. 2.15, 2.19), by hand."""
    gp = tf(p["plant_num"], p["plant_den"], p["plant_delay"], theta)
    gd = tf(p["desired_num"], p["desired_den"], p["desired_delay"], theta)
    return gd / (1 - gd) / gp


def simulate_loop(p: dict, taps: np.ndarray, n: int, r: float = 1.0) -> np.ndarray:
    """Unity feedback by the recurrences: plant ``A y = q^-d B u``, ``u_k = Σ g_i e_{k-i}``."""
    b = np.concatenate([np.zeros(p["plant_delay"]), p["plant_num"]])
    a = np.asarray(p["plant_den"], dtype=float)
    y, u, e = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):
        acc = sum(b[i] * u[k - i] for i in range(1, len(b)) if k - i >= 0)
        acc -= sum(a[i] * y[k - i] for i in range(1, len(a)) if k - i >= 0)
        if b[0] != 0.0:
            raise AssertionError("these loops have a delay")
        y[k] = acc / a[0]
        e[k] = r - y[k]
        u[k] = sum(taps[i] * e[k - i] for i in range(len(taps)) if k - i >= 0)
    return y


# ---------------------------------------------------------------- strategies


@st.composite
def poly_from_roots(draw: st.DrawFn, max_n: int, inside: float, outside: tuple[float, float] | None):
    n = draw(st.integers(0, max_n))
    roots: list[complex] = []

    def radius() -> float:
        if outside is not None and draw(st.booleans()):
            return draw(st.floats(*outside))
        return draw(st.floats(0.0, inside))

    while len(roots) < n:
        if n - len(roots) >= 2 and draw(st.booleans()):
            r, a = radius(), draw(st.floats(0.05, math.pi - 0.05))
            roots += [r * cmath.exp(1j * a), r * cmath.exp(-1j * a)]
        else:
            roots.append(radius() * draw(st.sampled_from([-1.0, 1.0])))
    return [float(v) for v in np.real(np.poly(roots))] if roots else [1.0]


@st.composite
def thetas(draw: st.DrawFn, max_l: int = 8) -> np.ndarray:
    """0 and L distinct normalized frequencies in (0, π); gaps >= π/(10 (L + 1)) by construction."""
    L = draw(st.integers(1, max_l))
    w = np.array(draw(st.lists(st.floats(1.0, 10.0), min_size=L + 1, max_size=L + 1)))
    return np.concatenate([[0.0], math.pi * np.cumsum(w)[:L] / w.sum()])


@st.composite
def problems(draw: st.DrawFn) -> dict:
    """A random stable plant (poles inside 0.95, zeros away from the unit circle), a first-order
    G_d with DC gain below 0.8 (so |1 - G_d| >= 0.2), and a random frequency set."""
    ts = draw(st.floats(0.01, 2.0))
    th = draw(thetas())
    gain = draw(st.floats(0.1, 3.0)) * draw(st.sampled_from([-1.0, 1.0]))
    num = [gain * v for v in draw(poly_from_roots(2, 0.9, (1.15, 2.0)))]
    den = draw(poly_from_roots(3, 0.95, None))
    pole = draw(st.floats(0.0, 0.95))
    g = draw(st.floats(0.1, 0.8))
    return {"ts": ts, "plant_num": num, "plant_den": den, "plant_delay": draw(st.integers(0, 5)),
            "desired_num": [g * (1.0 - pole)], "desired_den": [1.0, -pole],
            "desired_delay": draw(st.integers(0, 5)), "omega": [float(t / ts) for t in th]}


def theta_of(p: dict) -> np.ndarray:
    return np.asarray(p["omega"]) * p["ts"]


# ---------------------------------------------------------------- interpolation


@SETTINGS
@given(problems())
def test_interpolates_controller_response_mu_1(p: dict) -> None:
    des = design_from_params(**p)
    th = theta_of(p)
    want = target(p, th)
    scale = max(1.0, float(np.max(np.abs(want))))
    assert len(des.controller_num) == 2 * (len(th) - 1) + 1  # N = 2L + 1 taps (Prop. 2.1 i)
    assert np.max(np.abs(at(des.controller_num, th) - want)) <= 1e-9 * scale
    # and what it is for: the closed loop equals G_d at every design frequency (eq. 2.14)
    gp = tf(p["plant_num"], p["plant_den"], p["plant_delay"], th)
    loop = gp * at(des.controller_num, th)
    gd = tf(p["desired_num"], p["desired_den"], p["desired_delay"], th)
    assert np.max(np.abs(loop / (1 + loop) - gd)) <= 1e-9 * scale
    # the reported plant and controller responses are those of the definitions
    assert np.max(np.abs(des.plant_response - gp)) <= 1e-12 * max(1.0, float(np.max(np.abs(gp))))
    assert np.max(np.abs(des.controller_response - want)) <= 1e-9 * scale


@SETTINGS
@given(problems(), st.floats(0.9, 0.9999))
def test_mu_below_1_within_derived_bound(p: dict, mu: float) -> None:
    exact = design_from_params(**p)
    des = design_from_params(**p, mu=mu)
    th = theta_of(p)
    g1 = np.asarray(exact.controller_num)
    i = np.arange(g1.size)
    # the realized controller is G^I(q/μ): taps g_i μ^i, to rounding of the bank's sum (whose
    # terms, c_k and d_k times the band filters, can be far larger than the taps they add up to)
    terms = sum((abs(exact.c[k]) + abs(exact.d[k])) * float(np.sum(np.abs(exact.band_fir[k])))
                for k in range(th.size))
    assert np.max(np.abs(des.controller_num - g1 * mu**i)) <= 1e-12 * max(1.0, terms)
    want = target(p, th)
    scale = max(1.0, float(np.max(np.abs(want))))
    # |Σ g_i (μ^i - 1) z^-i| <= Σ |g_i| (1 - μ^i) <= (1 - μ) Σ i |g_i|
    bound = (1.0 - mu) * float(np.sum(i * np.abs(g1)))
    err = np.abs(at(des.controller_num, th) - want)
    assert np.all(err <= bound + 1e-9 * scale)
    assert des.mu_error_bound == pytest.approx(bound, rel=1e-9, abs=1e-12)


def test_mu_error_is_first_order_in_1_minus_mu() -> None:
    # the bound is O(1 - μ) and so is the error: err/(1 - μ) -> |Σ i g_i z_k^-i| as μ -> 1
    g1 = np.asarray(design_from_params(**EX).controller_num)
    th = theta_of(EX)
    slope = np.abs(at(np.arange(g1.size) * g1, th))
    for mu in (1 - 1e-4, 1 - 1e-6):
        err = np.abs(at(design_from_params(**EX, mu=mu).controller_num, th) - target(EX, th))
        assert err / (1 - mu) == pytest.approx(slope, rel=1e-3, abs=1e-6)


# ---------------------------------------------------------------- weights and filters


@SETTINGS
@given(thetas())
def test_closed_form_2_29_equals_direct_product(th: np.ndarray) -> None:
    L = th.size - 1
    N = 2 * L + 1
    z = np.exp(1j * th)
    pts = list(z) + [np.conj(v) for v in z[1:]]
    direct = []
    for k in range(L + 1):
        prod = 1.0 + 0j
        for m, zm in enumerate(pts):
            if m != k:
                prod *= 1 - zm / z[k]
        direct.append(prod / N)
    direct = np.array(direct)
    for got in (lagrange_weights(th), lagrange_weights_product(th)):
        assert np.all(np.abs(got - direct) <= 1e-10 * np.abs(direct) + 1e-300)


def test_equispaced_set_note_2_1() -> None:
    # θ_k = 2πk/N: α = 1, β = 0 (eq. 2.45) and the comb is (1 - z^-N)/N (eq. 2.46)
    for L in (1, 2, 5):
        N = 2 * L + 1
        th = 2 * math.pi * np.arange(L + 1) / N
        w = lagrange_weights(th)
        assert np.max(np.abs(w - 1.0)) < 1e-12
        des = design_lagrange(DiscreteTF([1.0], [1.0, -0.5], 1), DiscreteTF([0.25], [1.0, -0.5], 1),
                              list(th / 0.1), 0.1)
        comb = np.zeros(N + 1)
        comb[0], comb[N] = 1.0 / N, -1.0 / N
        assert np.max(np.abs(des.comb - comb)) < 1e-14


@SETTINGS
@given(problems())
def test_interpolating_filters_delta_and_lagrange_pairs(p: dict) -> None:
    des = design_from_params(**p)
    th = theta_of(p)
    L = th.size - 1
    z = np.exp(1j * th)
    pts = np.concatenate([z, np.conj(z[1:][::-1])])  # z_{N-k} = conj(z_k) (eq. 2.27)
    # I_k(z) = Π_{m≠k}(1 - z_m z^-1)/Π_{m≠k}(1 - z_m/z_k) (eq. 2.25), as a polynomial in z^-1
    lag = []
    for k in range(pts.size):
        others = np.delete(pts, k)
        lag.append(np.poly(others) / np.prod(1 - others / pts[k]))
    for k in range(L + 1):
        h = np.asarray(des.interp_filters[k])
        want = lag[0] if k == 0 else lag[k] + lag[pts.size - k]  # eq. 2.44
        scale = max(1.0, float(np.sum(np.abs(want))))
        assert np.max(np.abs(h - want)) <= 1e-9 * scale
        # H'_k(z_j) = δ_kj at all N points, conjugates included
        vals = P.polyval(1 / pts, h)
        delta = np.zeros(pts.size)
        delta[k] = 1.0
        if k:
            delta[pts.size - k] = 1.0  # H'_k = I_k + I_{N-k} is 1 at z_k and at its conjugate
        assert np.max(np.abs(vals - delta)) <= 1e-9 * scale


@pytest.mark.parametrize("mu", [1.0, 0.99])
def test_filter_bank_equals_realized_polynomial(mu: float) -> None:
    rng = np.random.default_rng(7)
    e = rng.standard_normal(400)
    for p in (EX, {**SLOW, "omega": [0.0, 1.0, 2.0, 3.0]}, {**EX, "omega": [0.0, 1.0, 3.0, 7.0, 12.0]}):
        des = design_from_params(**p, mu=mu)
        u_poly = lfilter(des.controller_num, [1.0], e)
        u_bank = filter_bank_output(des, e)
        assert np.max(np.abs(u_bank - u_poly)) <= 1e-9 * max(1.0, float(np.max(np.abs(u_poly))))


@pytest.mark.parametrize("mu", [1.0, 0.97])
def test_unnormalized_filters_of_2_51_2_52(mu: float) -> None:
    # comb (1 - μz^-1) Π (1 - 2μ cos θ_m z^-1 + μ² z^-2) without 1/N, band filters without
    # 1/(α² + β²): Σ (c_u + d_u z^-1) H_k must be the same controller
    p = {**EX, "omega": [0.0, 1.0, 3.0, 7.0, 12.0]}
    des = design_from_params(**p, mu=mu)
    th = theta_of(p)
    L = th.size - 1
    secs = [np.array([1.0, -mu])] + [np.array([1.0, -2 * mu * math.cos(t), mu * mu]) for t in th[1:]]
    cu, du = des.unnormalized_coefficients()
    g = np.zeros(2 * L + 2)
    for k in range(L + 1):
        hk = np.array([1.0])
        for m, s in enumerate(secs):
            if m != k:
                hk = np.convolve(hk, s)
        term = np.convolve([cu[k], du[k]], hk)
        g[: term.size] += term
    assert np.max(np.abs(g[: 2 * L + 1] - des.controller_num)) < 1e-12 * np.sum(np.abs(g))
    alpha0_254 = 2.0**L * np.prod(1 - np.cos(th[1:]))  # eq. 2.54, which is N times eq. 2.29
    assert cu[0] == pytest.approx(des.controller_response[0].real / alpha0_254, rel=1e-12)


# ---------------------------------------------------------------- the thesis's example


def test_table_2_3_5_thesis_convention() -> None:
    des = design_from_params(**EX, mu=0.99, convention="thesis")
    bands = des.to_dict()["bands"]
    for key, printed in TABLE.items():
        for b, v in zip(bands, printed, strict=True):
            assert abs(b[key] - v) <= 0.0005 + 1e-12, (key, b["k"], b[key], v)
    assert des.stable


def test_table_2_3_5_first_principles_interpolates() -> None:
    th = theta_of(EX)
    want = target(EX, th)
    des = design_from_params(**EX)
    assert np.max(np.abs(at(des.controller_num, th) - want)) < 1e-12
    fp99 = design_from_params(**EX, mu=0.99)
    # c is the same, d differs from the printed table beyond its digits (sign of the D term)
    assert [round(v, 3) for v in fp99.c] == TABLE["c"]
    assert abs(fp99.d[1] - TABLE["d"][1]) > 0.01 and abs(fp99.d[2] - TABLE["d"][2]) > 0.002
    # the printed sign interpolates ((α+jβ)/(α-jβ)) conj(C + jD), which is not C + jD
    th_des = design_from_params(**EX, convention="thesis")
    w = lagrange_weights(th)
    assert np.max(np.abs(at(th_des.controller_num, th) - w / np.conj(w) * np.conj(want))) < 1e-12
    assert abs(at(th_des.controller_num, th)[1] - want[1]) > 0.01


def test_closed_loop_dc_gain_is_g_d_of_1() -> None:
    # exact interpolation at ω = 0: the loop's static gain is G_d(1) = 0.1106/0.2212 = 0.5
    des = design_from_params(**EX)
    y = simulate_loop(EX, np.asarray(des.controller_num), 600)
    assert y[-1] == pytest.approx(0.5, abs=1e-9)
    assert des.stable and des.max_pole_radius < 1


def test_unstable_design_flagged() -> None:
    sparse = design_from_params(**SLOW, omega=[0.0, 0.05])
    assert not sparse.stable and sparse.max_pole_radius > 1.5
    y = simulate_loop(SLOW, np.asarray(sparse.controller_num), 200)
    assert np.max(np.abs(y)) > 1e6  # grows like radius^k
    dense = design_from_params(**SLOW, omega=[0.0, 1.0, 2.0, 3.0])
    assert dense.stable
    y = simulate_loop(SLOW, np.asarray(dense.controller_num), 3000)
    assert y[-1] == pytest.approx(0.5, abs=1e-6)  # G_d(1) = 0.25/0.5


def test_thesis_sign_can_destabilize() -> None:
    # where the controller needs phase, the printed sign of eq. 2.53 puts it at the conjugate
    p = {"ts": 1.0, "plant_num": [0.5], "plant_den": [1.0, -0.5], "plant_delay": 1,
         "desired_num": [0.35], "desired_den": [1.0, -0.3], "desired_delay": 1,
         "omega": [0.0, 0.5, 1.5, 2.5]}
    fp = design_from_params(**p)
    th = design_from_params(**p, convention="thesis")
    assert fp.stable and not th.stable
    assert simulate_loop(p, np.asarray(fp.controller_num), 300)[-1] == pytest.approx(0.5, abs=1e-9)
    assert np.max(np.abs(simulate_loop(p, np.asarray(th.controller_num), 600))) > 10


def test_sigma_is_min_plant_gain() -> None:
    des = design_from_params(**EX)
    gp = tf(EX["plant_num"], EX["plant_den"], EX["plant_delay"], theta_of(EX))
    assert des.sigma == pytest.approx(float(np.min(np.abs(gp))), rel=1e-12)


# ---------------------------------------------------------------- bad input


BAD = [
    ({"omega": [0.5, 5.0]}, r"omega\[0\] = 0\.5.*must start at 0"),
    ({"omega": [0.0]}, r"omega = \[0\.0\].*at least one more frequency"),
    ({"omega": [0.0, 5.0, 5.0]}, r"omega\[2\] = 5\.0 repeats omega\[1\].*distinct"),
    ({"omega": [0.0, 10.0, 5.0]}, r"omega\[2\] = 5\.0 comes after omega\[1\] = 10\.0.*increasing"),
    ({"omega": [0.0, 4 * math.pi]}, r"omega\[1\] = 12\.56.* >= π/ts.*Nyquist"),
    ({"omega": [0.0, 20.0]}, r"omega\[1\] = 20\.0.* >= π/ts"),
    ({"omega": [0.0, math.nan]}, r"omega\[1\] = nan: must be finite"),
    ({"omega": "0,5"}, r"omega = '0,5': must be a list"),
    ({"plant_num": []}, r"plant_num is empty"),
    ({"desired_den": []}, r"desired_den is empty"),
    ({"plant_num": [0.0, 0.0]}, r"plant_num = \[0\.0, 0\.0\] is identically zero"),
    ({"plant_num": 0.1175}, r"plant_num = 0\.1175: must be a list"),
    ({"plant_num": [[0.1175]]}, r"plant_num\[0\] = \[0\.1175\]: must be a flat list"),
    ({"plant_den": [0.0, 1.0]}, r"plant_den\[0\] = 0: the leading denominator coefficient"),
    ({"desired_den": [0.0, -0.7788]}, r"desired_den\[0\] = 0: the leading denominator"),
    ({"plant_den": [1.0, math.inf]}, r"plant_den\[1\] = inf: must be finite"),
    ({"desired_num": [math.nan]}, r"desired_num\[0\] = nan: must be finite"),
    ({"plant_num": ["a"]}, r"plant_num\[0\] = 'a': must be a number"),
    ({"plant_delay": -1}, r"plant_delay = -1: must be a whole number of samples >= 0"),
    ({"plant_delay": 2.5}, r"plant_delay = 2\.5: must be a whole number"),
    ({"desired_delay": True}, r"desired_delay = True: must be a whole number"),
    ({"mu": 0.0}, r"mu = 0\.0: must be in \(0, 1\]"),
    ({"mu": 1.5}, r"mu = 1\.5: must be in \(0, 1\]"),
    ({"mu": math.nan}, r"mu = nan: must be finite"),
    ({"ts": 0.0}, r"ts = 0\.0: the sample time must be > 0"),
    ({"ts": math.inf}, r"ts = inf: must be finite"),
    ({"convention": "printed"}, r"convention = 'printed': must be one of first-principles, thesis"),
    ({"gain_floor": -1.0}, r"gain_floor = -1\.0: must be > 0"),
    # |G_p| at ω = 10.0531 is 0.066: a floor of 0.1 refuses it
    ({"gain_floor": 0.1}, r"\|G_p\| = 0\.0656 at omega\[2\] = 10\.0531 rad/s is below gain_floor = 0\.1"),
    # a zero of B on the unit circle at a design frequency: 1 + q^-2 vanishes at θ = π/2,
    # i.e. at ω = 2π rad/s with Ts = 0.25
    ({"plant_num": [1.0, 0.0, 1.0], "omega": [0.0, 2 * math.pi]}, r"\|G_p\| = .* at omega\[1\]"),
    # G_d(1) = 1: G_o infinite at ω = 0
    ({"desired_num": [0.2212]}, r"\|1 - G_d\| = .* at omega\[0\] = 0\.0.*2\.15.*infinite"),
]


@pytest.mark.parametrize(("change", "pattern"), BAD)
def test_bad_input_names_value_and_rule(change: dict, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        design_from_params(**{**EX, **change})


# ---------------------------------------------------------------- CLI


def cli_args(*extra: str) -> list[str]:
    return ["lagrange", "--ts", "0.25", "--omega", "0,5.0265,10.0531", "--plant-num", "0.1175",
            "--plant-den", "1,-0.8825", "--plant-delay", "5", "--desired-num", "0.1106",
            "--desired-den", "1,-0.7788", "--desired-delay", "5", *extra]


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    ap = argparse.ArgumentParser(prog="adaptlab design")
    design_cli.add_args(ap)
    rc = design_cli.run(ap.parse_args(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_json_object(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run_cli(cli_args("--convention", "thesis", "--mu", "0.99", "--json"), capsys)
    assert rc == 0 and err == ""
    obj = json.loads(out)
    assert set(obj) == {"bands", "stable", "max_pole_radius", "controller_num", "sigma"}
    assert [set(b) for b in obj["bands"]] == [{"k", "omega", "A", "B", "C", "D", "alpha", "beta",
                                                "c", "d"}] * 3
    assert [b["k"] for b in obj["bands"]] == [0, 1, 2]
    for key, printed in TABLE.items():
        assert [round(b[key], 3) for b in obj["bands"]] == pytest.approx(printed, abs=1e-12)
    assert obj["stable"] is True and 0 < obj["max_pole_radius"] < 1
    assert len(obj["controller_num"]) == 5 and obj["sigma"] == pytest.approx(0.0656, abs=1e-4)


def test_cli_table(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run_cli(cli_args("--convention", "thesis", "--mu", "0.99"), capsys)
    assert rc == 0
    rows = [line.split() for line in out.splitlines() if line[:1] in "012" and len(line.split()) == 8]
    assert [r[0] for r in rows] == ["0", "1", "2"]
    # columns k, ω, A, B, C, D, c, d as the thesis prints them (C, D added)
    assert [[r[1], r[2], r[3], r[6], r[7]] for r in rows] == [
        ["0.000", "1.000", "0.000", "1.000", "0.000"], ["5.027", "0.069", "-0.080", "2.123", "-0.639"],
        ["10.053", "0.063", "-0.019", "2.124", "1.703"]]
    assert "closed loop: stable" in out


def test_cli_unstable_is_reported_not_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["lagrange", "--ts", "1", "--omega", "0,0.05", "--plant-num", "0.0198", "--plant-den",
            "1,-0.9802", "--plant-delay", "1", "--desired-num", "0.25", "--desired-den", "1,-0.5",
            "--desired-delay", "1"]
    rc, out, _ = run_cli(argv, capsys)
    assert rc == 0 and "UNSTABLE" in out
    rc, out, _ = run_cli([*argv, "--json"], capsys)
    assert rc == 0 and json.loads(out)["stable"] is False


@pytest.mark.parametrize(("extra", "pattern"), [
    (["--omega", "1,5"], "omega[0] = 1.0 rad/s: the frequency set must start at 0"),
    (["--omega", "0,5,5"], "repeats"),
    (["--omega", "0,13"], ">= π/ts"),
    (["--omega", "0,,5"], "--omega '0,,5': an empty item"),
    (["--plant-num", "0.1,a"], "--plant-num 'a': not a number"),
    (["--plant-den", "0,1"], "plant_den[0] = 0"),
    (["--plant-delay", "1.5"], "--plant-delay '1.5': must be a whole number"),
    (["--mu", "2"], "mu = 2.0: must be in (0, 1]"),
    (["--ts", "nan"], "ts = nan: must be finite"),
    (["--desired-num", "inf"], "desired_num[0] = inf: must be finite"),
])
def test_cli_bad_input_exit_2(extra: list[str], pattern: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run_cli(cli_args(*extra), capsys)
    assert rc == 2 and out == ""
    assert err.startswith("adaptlab design: error: ") and pattern in err and "Traceback" not in err


def test_cli_process_exit_codes() -> None:
    main = ("import argparse, sys; from services.offline import design; "
            "p = argparse.ArgumentParser(prog='adaptlab design'); design.add_args(p); "
            "sys.exit(design.run(p.parse_args(sys.argv[1:])))")
    ok = subprocess.run([sys.executable, "-c", main, *cli_args("--json")], cwd=REPO,
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and json.loads(ok.stdout)["stable"] is True
    bad = subprocess.run([sys.executable, "-c", main, *cli_args("--mu", "0")], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.startswith("adaptlab design: error: mu = 0.0") and "Traceback" not in bad.stderr


def test_the_cli_prints_the_2_3_5_design_and_refuses_bad_input() -> None:
    """`adaptlab design lagrange` as a user runs it: the issue's JSON keys, the thesis's table with
    its convention, and exit 2 naming the rule."""
    from conftest import adaptlab

    base = ["design", "lagrange", "--ts", "0.25", "--omega", "0,5.0265,10.0531", "--plant-num", "0.1175",
            "--plant-den", "1,-0.8825", "--plant-delay", "5", "--desired-num", "0.1106",
            "--desired-den", "1,-0.7788", "--desired-delay", "5"]
    got = json.loads(adaptlab(*base, "--convention", "thesis", "--mu", "0.99", "--json").stdout)
    assert set(got) == {"bands", "stable", "max_pole_radius", "controller_num", "sigma"}
    assert [round(b["d"], 3) for b in got["bands"]] == [0.0, -0.639, 1.703]
    assert got["stable"] is True
    bad = adaptlab(*base[:3], "0", *base[4:], check=False)
    assert bad.returncode == 2 and "ts" in bad.stderr and "Traceback" not in bad.stderr
