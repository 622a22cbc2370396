"""The frequency-response identifier (thesis eqs. 3.5, 3.21-3.24) and ``adaptlab identify``.

True responses are evaluated here from the transfer functions' polynomials at ``e^{jθ}`` (numpy
polyval), outputs by scipy's lfilter from rest; eq. 3.5 is checked against its printed matrix and
against chapter II's design code (which computes c, d by eqs. 2.34, 2.37), not against itself.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from services.algorithms.design.lagrange import design_from_params
from services.algorithms.identification.frequency import (
    FrequencyIdentifier,
    coefficients_from_response,
    response_from_coefficients,
    response_matrix,
)
from services.cli import main as cli_main
from services.offline.identify import main as identify_main

TS = 0.25
OMEGA = [0.0, 1.0, 5.0, 10.0]  # thesis section 3.4
FOPDT = ([0.1175], [1.0, -0.8825], 5)  # eq. 2.58
# a resonant second-order plant (poles 0.8 e^{±0.6j}) and an FIR, both without feedthrough
RESONANT = ([0.0, 0.05, 0.04], [1.0, -2 * 0.8 * math.cos(0.6), 0.64], 1)
FIR = ([0.4, -0.2, 0.1, 0.05], [1.0], 2)


def true_response(num: list[float], den: list[float], delay: int, theta: np.ndarray) -> np.ndarray:
    zi = np.exp(-1j * np.asarray(theta))  # z^-1 on the unit circle
    b = np.polyval(np.asarray(num)[::-1], zi)
    a = np.polyval(np.asarray(den)[::-1], zi)
    return zi**delay * b / a


def sines(omega: list[float], n: int, dc: float = 1.0) -> np.ndarray:
    t = np.arange(n)
    return dc + np.sum([np.sin(w * TS * t) for w in omega[1:]], axis=0)


def run(ident: FrequencyIdentifier, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, list]:
    s = ident.initial_state()
    hist = []
    for i in range(u.size):
        s = ident.advance(s, u[i], y[i])
        hist.append(s)
    a, b = ident.response(s)
    return a + 1j * b, hist


@pytest.mark.parametrize("plant", [FOPDT, RESONANT, FIR], ids=["fopdt", "resonant", "fir"])
@pytest.mark.parametrize("omega", [OMEGA, [0.0, 2.0, 7.0]], ids=["thesis", "three"])
def test_sinusoids_at_the_band_frequencies_converge_to_the_true_response(plant, omega) -> None:
    """Theorem 3.1 ii: u = 1 + Σ sin(ω_k Ts t), an LTI plant from rest, zero initial estimates."""
    num, den, delay = plant
    n = 6000
    u = sines(omega, n)
    y = lfilter(np.concatenate([np.zeros(delay), num]), den, u)
    got, _ = run(FrequencyIdentifier(TS, omega, gamma=0.3), u, y)
    want = true_response(num, den, delay, np.asarray(omega) * TS)
    assert np.max(np.abs(got - want)) < 1e-4
    assert got[0].imag == 0.0  # band 0 is scalar: B(0) = 0


def test_the_thesis_gain_converges_too() -> None:
    """γ(k) = 0.1 of section 3.4 on the nominal FOPDT (eq. 2.58): slower, same limit."""
    num, den, delay = FOPDT
    u = sines(OMEGA, 9000)
    y = lfilter(np.concatenate([np.zeros(delay), num]), den, u)
    got, _ = run(FrequencyIdentifier(TS, OMEGA, gamma=0.1), u, y)
    assert np.max(np.abs(got - true_response(num, den, delay, np.asarray(OMEGA) * TS))) < 1e-4


def test_a_constant_input_identifies_band_0_only() -> None:
    """A constant is rich at ω = 0 only (Definition 3.1): H_k u = H_k(1) u = 0 for k >= 1 once
    the N-tap filters are past the start, so those estimates stop where the start left them."""
    num, den, delay = FOPDT
    ident = FrequencyIdentifier(TS, OMEGA, gamma=0.5)
    n = 3000
    u = np.full(n, 2.0)
    y = lfilter(np.concatenate([np.zeros(delay), num]), den, u)
    got, hist = run(ident, u, y)
    want = true_response(num, den, delay, np.asarray(OMEGA) * TS)
    assert abs(got[0] - want[0]) < 1e-9  # the static gain, 1
    frozen = hist[ident.window + 5]
    assert hist[-1].c[1:] == pytest.approx(frozen.c[1:], abs=1e-12)
    assert hist[-1].d[1:] == pytest.approx(frozen.d[1:], abs=1e-12)
    assert np.all(np.abs(got[1:] - want[1:]) / np.abs(want[1:]) > 0.3)  # not identified


def test_eq_3_5_is_the_printed_matrix() -> None:
    ident = FrequencyIdentifier(TS, OMEGA)
    w, th = ident.filters.weights, ident.filters.theta
    m = response_matrix(w, th)
    for k in range(1, len(OMEGA)):
        a, b, t = w[k].real, w[k].imag, th[k]
        s = 2 * (a * a + b * b)
        printed = np.array([[a + b / math.tan(t), b / math.sin(t)],
                            [b - a / math.tan(t), -a / math.sin(t)]]) / s
        assert m[k] == pytest.approx(printed, rel=1e-12)
    assert m[0].tolist() == [[1.0, 0.0], [0.0, 0.0]]


@st.composite
def frequency_sets(draw: st.DrawFn) -> list[float]:
    L = draw(st.integers(1, 6))
    parts = np.array(draw(st.lists(st.floats(0.5, 5.0), min_size=L + 1, max_size=L + 1)))
    return [0.0] + [float(v) for v in math.pi / TS * np.cumsum(parts)[:L] / parts.sum()]


@settings(deadline=None, max_examples=40)
@given(frequency_sets(), st.floats(0.2, 3.0), st.floats(0.0, 0.95), st.integers(0, 6))
def test_eq_3_5_inverts_the_chapter_2_coefficients(omega, gain, pole, delay) -> None:
    """Chapter II's design computes c, d from C + jD by eqs. 2.34, 2.37; eq. 3.5 gives C + jD back."""
    des = design_from_params(TS, [gain * (1 - pole)], [1.0, -pole], [0.3], [1.0, -0.6], omega,
                             plant_delay=delay, desired_delay=1)
    back = response_from_coefficients(des.c, des.d, des.weights, des.theta)
    scale = max(1.0, float(np.max(np.abs(des.controller_response))))
    assert np.max(np.abs(back - des.controller_response)) <= 1e-9 * scale


@settings(deadline=None, max_examples=40)
@given(frequency_sets(), st.data())
def test_eq_3_5_and_eqs_2_34_2_37_are_inverse_maps(omega, data) -> None:
    ident = FrequencyIdentifier(TS, omega)
    w, th = ident.filters.weights, ident.filters.theta
    n = len(omega)
    vals = st.floats(-10.0, 10.0)
    c = np.array(data.draw(st.lists(vals, min_size=n, max_size=n)))
    d = np.array(data.draw(st.lists(vals, min_size=n, max_size=n)))
    d[0] = 0.0
    g = response_from_coefficients(c, d, w, th)
    c2, d2 = coefficients_from_response(g, w, th)
    assert np.max(np.abs(c2 - c)) + np.max(np.abs(d2 - d)) <= 1e-8 * max(1.0, np.max(np.abs(c)),
                                                                        np.max(np.abs(d)))
    assert g[0].imag == 0.0


@pytest.mark.parametrize("gamma, field", [
    (0.0, "gamma"), (2.0, "gamma"), (-0.1, "gamma"), (math.nan, "gamma"), (True, "gamma"),
    ("fast", "gamma"), ([0.1, 0.1, 2.5, 0.1], "gamma[2]"), ([0.1, 0.1], "gamma has 2 values")])
def test_bad_gains_are_refused_naming_the_value(gamma, field) -> None:
    with pytest.raises(ValueError, match=re_escape(field)):
        FrequencyIdentifier(TS, OMEGA, gamma=gamma)


@pytest.mark.parametrize("kw, field", [
    ({"omega": [0.0, 1.0, 20.0]}, "omega[2]"), ({"omega": [1.0, 2.0]}, "omega[0]"),
    ({"omega": [0.0, 5.0, 1.0]}, "omega[2]"), ({"ts": 0.0}, "ts"), ({"mu": 1.5}, "mu")])
def test_bad_frequencies_and_radii_are_refused(kw, field) -> None:
    args = {"ts": TS, "omega": OMEGA, **kw}
    with pytest.raises(ValueError, match=re_escape(field)):
        FrequencyIdentifier(**args)


def re_escape(s: str) -> str:
    return re.escape(s)


# ---- the command line ----
PLANT_FLAGS = ["--ts", "0.25", "--omega", "0,1,5,10", "--plant-num", "0.1175",
               "--plant-den", "1,-0.8825", "--plant-delay", "5"]


def test_cli_json_has_the_issue_keys_and_converges_on_sines(capsys) -> None:
    rc = cli_main(["identify", *PLANT_FLAGS, "--input", "sines", "--samples", "8000", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res) == {"bands", "converged_1pct", "converged_5pct"}
    assert [set(b) for b in res["bands"]] == [{"k", "omega", "A", "B", "A_true", "B_true", "A_avg",
                                               "B_avg"}] * 4
    want = true_response(*FOPDT, np.asarray(OMEGA) * TS)
    for b, g in zip(res["bands"], want, strict=True):
        assert b["A_true"] == pytest.approx(g.real, abs=1e-12)
        assert b["B_true"] == pytest.approx(g.imag, abs=1e-12)
        assert abs(complex(b["A"], b["B"]) - g) < 1e-4
    c1, c5 = res["converged_1pct"], res["converged_5pct"]
    assert isinstance(c1, int) and isinstance(c5, int) and 0 < c5 <= c1 < 8000 - 1


def test_cli_broadband_input_is_biased_and_never_converges(capsys) -> None:
    rc = identify_main([*PLANT_FLAGS, "--input", "uniform", "--dc", "0", "--seed", "3",
                        "--samples", "3000", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["converged_1pct"] is None and res["converged_5pct"] is None
    a0 = res["bands"][0]
    assert abs(a0["A_avg"] - a0["A_true"]) > 0.5  # the documented bias (docs/afrc.md)


@pytest.mark.parametrize("extra", [["--input", "uniform", "--amplitude", "0", "--dc", "2"],
                                   ["--input", "sines", "--amplitude", "0"]])
def test_cli_refuses_a_constant_input(capsys, extra) -> None:
    rc = identify_main([*PLANT_FLAGS, *extra, "--samples", "200"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("adaptlab identify: error: the input is constant")
    assert "Definition 3.1" in err and "Traceback" not in err


@pytest.mark.parametrize("argv, needle", [
    ([*PLANT_FLAGS, "--input", "sines", "--samples", "10", "--gamma", "2"], "gamma = 2.0"),
    ([*PLANT_FLAGS, "--input", "sines", "--samples", "10", "--gamma", "0.1,0.2"], "gamma has 2 values"),
    ([*PLANT_FLAGS, "--input", "sines", "--samples", "0"], "--samples 0"),
    ([*PLANT_FLAGS, "--input", "sines"], "--samples N is required"),
    (["--ts", "0.25", "--omega", "0,1", "--plant-num", "1", "--plant-den", "1,-1.5",
      "--input", "sines", "--samples", "10"], "not asymptotically stable"),
    (["--ts", "0.25", "--omega", "0,1,x", *PLANT_FLAGS[4:], "--input", "sines", "--samples", "9"],
     "--omega 'x'"),
    (["--omega", "0,1", "--mcap", "/nonexistent/run.mcap"], "no such file"),
    ([*PLANT_FLAGS, "--input", "sines", "--mcap", "x.mcap"], "exclude each other"),
    (["--input", "sines"], "required: --omega"),
])
def test_cli_errors_exit_2_with_the_value(capsys, argv, needle) -> None:
    try:
        rc = identify_main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2
    assert "adaptlab identify: error:" in err and needle in err and "Traceback" not in err


def test_cli_help_has_an_example(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        identify_main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "adaptlab identify --ts 0.25 --omega 0,1,5,10" in out and "--mcap" in out


def test_cli_on_a_logged_open_loop_run(tmp_path, capsys) -> None:
    """--mcap: the FOPDT driven open loop by sinusoids at the band frequencies, logged by simulate."""
    from services.core.experiment import load
    from services.offline.simulate import simulate_to_mcap

    comps = "\n".join(f'[[reference.signal]]\nkind = "sine"\noffset = {1.0 if i == 0 else 0.0}\n'
                      f"amplitude = 1.0\nfrequency = {w / (2 * math.pi)!r}\n"
                      for i, w in enumerate(OMEGA[1:]))
    exp = tmp_path / "open.toml"
    exp.write_text(f'[loop]\nname = "ident"\nts = 0.25\nduration = 400.0\ntiming = "lockstep"\n\n'
                   f'[plant]\nmodel = "fopdt"\nK = 1.0\nT = 2.0\ntau = 1.0\n\n{comps}\n'
                   f'[controller]\nname = "open"\nalgorithm = "open"\n')
    run = tmp_path / "open.mcap"
    simulate_to_mcap(load(exp), run)
    rc = identify_main(["--omega", "0,1,5,10", "--gamma", "0.5", "--mcap", str(run),
                        "--plant-num", "0.1175", "--plant-den", "1,-0.8825", "--plant-delay", "5",
                        "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    want = true_response(*FOPDT, np.asarray(OMEGA) * TS)
    for b, g in zip(res["bands"], want, strict=True):
        assert abs(complex(b["A"], b["B"]) - g) < 1e-4
    assert isinstance(res["converged_1pct"], int)


def test_cli_convergence_on_a_plant_with_a_zero_at_a_band_frequency(capsys) -> None:
    """G = 0.5 - 0.5 q^-1 has G(1) = 0 at ω_0 = 0: the relative error of band 0 is undefined, its
    absolute error counts (no division by zero, and the run does converge)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rc = identify_main(["--ts", "0.25", "--omega", "0,1,5,10", "--plant-num=0.5,-0.5",
                            "--plant-den", "1", "--input", "sines", "--samples", "6000",
                            "--gamma", "0.3", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["bands"][0]["A_true"] == 0.0
    assert abs(res["bands"][0]["A"]) < 1e-9
    assert isinstance(res["converged_1pct"], int) and 0 < res["converged_1pct"] < 6000 - 1
