"""The paper's section IV results (seed 000, Figs. 10-15) on the emulated motor, in float64 volts.

Each test checks a claim of the paper or a first-principles value, with metrics computed here
from the raw simulated arrays (not by the sweep code under test), at ts = 0.01 s.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.core.experiment import load
from services.offline import sweeps
from services.offline.simulate import SimResult, simulate

EXP = Path(__file__).resolve().parent.parent / "experiments"
A, B = 1 / 1.4, 1.01  # the motor, eq. 1


def run(name: str, **over: object) -> SimResult:
    return simulate(load(EXP / f"{name}.toml", {"loop.ts": 0.01, **over}))


def first_window(res: SimResult) -> np.ndarray:
    """Indices of the first high half-period of the 0/high square (20 s period)."""
    return np.flatnonzero(res.t < 10.0 - 1e-9)


def sign_changes(x: np.ndarray) -> int:
    big = x[np.abs(x) > 0.01 * np.max(np.abs(x))]
    return int(np.sum(np.diff(np.sign(big)) != 0))


def overshoot_own(y: np.ndarray) -> float:
    """Percent past the window's end value, relative to the rise from the window's start."""
    return 100.0 * max(0.0, (y.max() - y[-1]) / (y[-1] - y[0]))


@pytest.mark.parametrize("name", ["mrac_gamma_slow", "mrac_gamma_good", "mrac_gamma_oscillatory",
                                  "mrac_bm_1p5b", "mrac_tau_2p4", "mrac_tau_0p4", "mrac_normalized"])
def test_files_load_and_say_what_they_show(name: str) -> None:
    path = EXP / f"{name}.toml"
    head = path.read_text().splitlines()[0]
    assert head.startswith("# ") and ("Fig." in head or "Normalized" in head)
    exp = load(path)
    assert exp.ts == 0.01 and 60.0 <= exp.duration <= 120.0


def test_own_overshoot_matches_second_order_formula() -> None:
    """Underdamped 2nd-order step response: overshoot = exp(-πζ/√(1-ζ²)), here up and down."""
    zeta, wn, ts = 0.3, 2.0, 0.001
    t = np.arange(0, 30, ts)  # settled by the window end (e^-18): the steady value is the end value
    wd = wn * math.sqrt(1 - zeta**2)
    s = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    y = np.concatenate([2.0 * s, 2.0 * (1 - s)])  # steady value 2 (not the reference's 1)
    r = np.concatenate([np.ones_like(t), np.zeros_like(t)])
    expected = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))  # 37.2%
    got = sweeps.own_overshoots(y, r)
    # What sampling the analytic response costs: the peak at t_p = π/ω_d falls within ts/2 of a
    # sample, where the response is short of its peak by at most ½ |s''(t_p)| (ts/2)², and
    # s''(t_p) = -ω_n² M_p (M_p = overshoot / 100): 100 ω_n² M_p ts²/8 = 1.9e-5 pp. The window's
    # end misses the steady value by ε = e^(-ζ ω_n 30)/√(1 - ζ²) = 1.6e-8, which moves the
    # overshoot of the first step by at most 100 ε (1 + M_p) and the second's, whose start is
    # that end, by 100 ε M_p more. Measured errors: -7.5e-6 and -7.0e-6 pp; bound 2.1e-5.
    mp = expected / 100
    eps = math.exp(-zeta * wn * t[-1]) / math.sqrt(1 - zeta**2)
    bound = 100 * (wn**2 * mp * ts**2 / 8 + eps * (1 + 2 * mp))
    assert got == pytest.approx([expected, expected], abs=bound)


def test_gamma_slow_good_oscillatory() -> None:
    """Figs. 10-12: larger gamma, faster θ1; the largest rings (e changes sign, θ1 overshoots)."""
    t80, rings, peak = [], [], []
    for name in ("mrac_gamma_slow", "mrac_gamma_good", "mrac_gamma_oscillatory"):
        res = run(name, **{"loop.duration": 20.0})
        th1 = res.outputs["theta1"]  # ideal b_m/b = 1
        hit = np.flatnonzero(th1 >= 0.8)
        t80.append(res.t[hit[0]] if hit.size else math.inf)
        rings.append(sign_changes(res.outputs["e"][first_window(res)]))
        peak.append(th1.max() - 1.0)
    assert t80[0] > t80[1] > t80[2]
    assert t80[0] == math.inf and t80[1] < 5.0  # slow: not at 80% in 20 s; good: within 5 s
    assert rings[0] <= 1 and rings[2] >= 2 * rings[1] >= 4  # oscillatory: e rings
    assert peak[2] > 0.5 > peak[1]  # θ1 shoots >50% past its ideal only with the large gamma


def test_theta_converges_on_plant_unlike_model() -> None:
    """Good gamma, plant 2/(s+1), model 1.01/(s+1/1.4): θ -> (b_m/b, (a_m-a)/b) from θ = 0.

    The sampled loop's exact ideal differs from the continuous one by O(T) (~0.0007 here).
    """
    a, b = 1.0, 2.0
    res = run("mrac_gamma_good", **{"plant.a": a, "plant.b": b})
    am, bm = 1 / 1.4, 1.01
    assert res.outputs["theta1"][-1] == pytest.approx(bm / b, abs=0.005)
    assert res.outputs["theta2"][-1] == pytest.approx((am - a) / b, abs=0.005)
    late = res.t > res.t[-1] - 20.0
    assert np.max(np.abs(res.outputs["e"][late])) < 0.01  # y follows y_m within 10 mV


def test_model_time_constant_orders_overshoot() -> None:
    """Figs. 14-15: smaller model time constant, more overshoot of y (first step, θ from 0)."""
    os_ = {}
    for name in ("mrac_tau_2p4", "mrac_gamma_good", "mrac_tau_0p4"):
        res = run(name, **{"loop.duration": 20.0})
        w = first_window(res)
        os_[name] = overshoot_own(res.y[w])
        ym = res.outputs["ym"][w]
        assert overshoot_own(ym) < 0.1  # a first-order model does not overshoot
        # same DC gain in every file: the model settles at b/a * 1 V
        assert ym[-1] == pytest.approx(B / A, rel=0.02)
    assert os_["mrac_tau_2p4"] < os_["mrac_gamma_good"] < os_["mrac_tau_0p4"]


def _relative_iae(res: SimResult, amp: float) -> float:
    return float(np.sum(np.abs(res.outputs["e"])) * 0.01 / amp)


def test_normalized_rule_is_amplitude_invariant() -> None:
    """The normalized rule tracks alike at 1 V and 10 V (relative IAE); the plain rule does not."""
    ratio = {}
    for norm in (True, False):
        iae = []
        for amp in (1.0, 10.0):
            sig = [{"kind": "square", "low": 0.0, "high": amp, "period": 20.0}]
            res = run("mrac_normalized", **{"loop.duration": 20.0, "reference.signal": sig,
                                            "controller.params.normalized": norm})
            iae.append(_relative_iae(res, amp))
        ratio[norm] = max(iae) / min(iae)
    assert ratio[True] < 1.5
    assert ratio[False] > 3.0  # plain: effective gain gamma*amp^2 changes 100-fold


def test_plain_rule_rings_at_the_normalized_files_amplitude() -> None:
    """At 10 V the plain rule with the normalized file's gamma rings; the normalized one does not."""
    norm = run("mrac_normalized", **{"loop.duration": 20.0})
    plain = run("mrac_normalized", **{"loop.duration": 20.0, "controller.params.normalized": False})
    w = first_window(norm)
    assert sign_changes(plain.outputs["e"][w]) > 5 * sign_changes(norm.outputs["e"][w])
    assert plain.outputs["theta1"].max() > 2.0 > 1.5 > norm.outputs["theta1"].max()


def test_bm_sweep_overshoot_claim() -> None:
    """Paper: overshoot under 20% for b_m from 0.3 b to 4 b. In our units (volts, θ from 0, 1 V
    square, 120 s, ts = 0.01), measured first:

    - gamma = 1 (the good gamma): the adaptation transient (first step) stays under 20% only for
      b_m/b in [0.3, 1.5] (11-18%); 20-27% for 2-4; after adaptation (last two steps) < 1%
      over all of 0.3-4.
    - gamma = 3 (same as gamma 1 with a sqrt(3) V step): under 10% over all of 0.3-4.
    """
    ratios = [0.3, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0]
    base = load(EXP / "mrac_bm_1p5b.toml")
    rows = sweeps.bm_sweep(base, ratios)
    assert [r["bm_over_b"] for r in rows] == pytest.approx(ratios)
    for q, r in zip(ratios, rows, strict=True):
        assert math.isfinite(r["os_y_pct"]) and r["os_ym_pct"] < 0.1
        assert r["os_y_late_pct"] < 1.0
        assert r["theta1_ideal"] == pytest.approx(q) and r["theta2_ideal"] == pytest.approx(0.0)
        assert r["theta1"] == pytest.approx(q, rel=0.07)  # 4b converges slowest: 3.75 after 120 s
        if q <= 1.5:
            assert r["os_y_pct"] < 20.0
    assert rows[-1]["os_y_pct"] > 20.0  # the claim does not hold at 4b with gamma = 1
    rows3 = sweeps.bm_sweep(load(EXP / "mrac_bm_1p5b.toml", {"controller.params.gamma": 3.0}), ratios)
    assert max(r["os_y_pct"] for r in rows3) < 10.0


def test_sweep_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "sweep.png"
    assert sweeps.main([str(EXP / "mrac_demo.toml"), "--ratios", "0.5,2", "--plot", str(png)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:2] == ["bm/b", "bm"]
    assert [ln.split()[0] for ln in lines[1:3]] == ["0.50", "2.00"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sweeps.main([str(EXP / "mrac_demo.toml"), "--ratios", "x"]) == 2
    assert sweeps.main([str(EXP / "mrac_demo.toml"), "--ratios", "-1"]) == 2
