"""``[precomp] arith = "hc11"``: the 68HC11 program (Appendix A) as the precompensator.

Expectations come from the listing and the converters, not from the code under test: the chip
gain (D/A $1840/256 x A/D $13/256) is written out here from the listing's constants, b* from the
plant's truth by eq. 4.4, the square's edges from SBRBINV's counter ($0100 samples per level).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, adaptlab, compare_figure_shows

from services.algorithms.chips.hc11_precomp import Hc11PrecompAlgo
from services.algorithms.chips.hc11_precomp_f64 import Hc11PrecompF64
from services.cli import main as cli_main
from services.core.experiment import load
from services.kernels.hc11 import adc_word
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

EXP = EXPERIMENTS / "precomp_hc11.toml"


# yy = b*_chip rf1 on the chip for y = b* rf [V/V]: PORTC = rf1 $1840/256, rf = PORTC vref/256,
# ADR1 = 256 y/vref, yy = ADR1 $13/256 (vref cancels)
CHIP_GAIN = (0x1840 / 256) * (0x13 / 256)
E_CLOCK_HZ = 2e6  # 8 MHz crystal / 4
PERIOD_TICKS = 0xF000  # Periodo: TOC1 every $F000 E-cycles
KP = 1.0  # the experiment's P controller


def static_loop(algo: object, b_star: float, n: int) -> list[dict]:
    """y_k = b* rf_{k-1} [V/V]: an analog loop that has settled within one sample."""
    s = algo.initial_state()
    rf, outs = 0.0, []
    for _ in range(n):
        s, o = algo.step(s, 0.0, b_star * rf)
        rf = o["rf"]
        outs.append(o)
    return outs


def plateau_ends(n: int, width: int = 64) -> list[slice]:
    """The last ``width`` samples of each of the chip's levels (edges at k = 255 + 256 j)."""
    return [slice(e - width, e) for e in range(255 + 256, n + 1, 256)]


def test_step_is_pure_and_ignores_r():
    a = Hc11PrecompAlgo()
    s0 = a.initial_state()
    assert a.initial_state(rf0=1.7) == s0  # the chip starts from its reset, not from the loop
    s1, o1 = a.step(s0, 0.0, 0.4)
    s1b, o1b = a.step(s0, 0.0, 0.4)  # same snapshot in: same bits out, s0 untouched
    assert s1 == s1b and o1 == o1b and s1 != s0
    s1c, o1c = a.step(s0, 123.0, 0.4)  # the chip makes its own square: r_{k+m} plays no part
    assert s1c == s1 and o1c == o1
    assert a.m == a.lag == 4  # SBRCorr: rf1 -> rf2 -> rf3 -> rf4 -> rfm


def test_a_gamma_change_reaches_the_running_chip():
    a = Hc11PrecompAlgo()
    s, rf = a.initial_state(), 0.0
    for _ in range(200):  # a static loop of gain 0.6, settled on level 3
        s, o = a.step(s, 0.0, 0.6 * rf)
        rf = o["rf"]
    y = 2 * 0.6 * rf  # the loop gain doubles: y reads high, b̂ must grow by a gamma-sized step
    steps = [a.with_params(gamma_mag=g).step(s, 0.0, y)[1]["parb"] - o["parb"]
             for g in (0x19, 0x32)]  # gamma 0.0977 and doubled, same snapshot
    assert steps[0] > 8 and 1.8 < steps[1] / steps[0] < 2.2, steps


def test_cycle_budget_is_published_and_fits_the_toc1_period():
    outs = static_loop(Hc11PrecompAlgo(), 0.6, 600)
    cyc = np.array([o["cycles"] for o in outs])
    util = np.array([o["utilization"] for o in outs])
    assert np.array_equal(util, cyc / PERIOD_TICKS)
    # docs/kernels.md: SBRADIN + SBRBINV + SBRADAPTA + SBRCorr + SBRDAOUT + entry/RTI, ~1.9k
    assert cyc[10:].min() > 1800 and cyc.max() < 2100
    assert cyc.max() / E_CLOCK_HZ < 1.1e-3  # about 1 ms of the 30.72 ms period
    assert util.max() < 0.05  # far below 100%: the period was for the BUFFALO display
    assert Hc11PrecompAlgo().period_s == pytest.approx(0.03072)


def test_converters_are_each_others_inverse_and_rf_is_portc_volts():
    # one step is vref/256 on both sides: D/A word w sits at the bottom of A/D code w's bin
    # (exactly so for binary-friendly vref; 3.3 V can round a boundary down, so mid-bin there)
    for vref in (5.0, 2.5):
        assert all(adc_word(w * vref / 256, vref)[0] == w for w in range(256))
    assert all(adc_word((w + 0.5) * 3.3 / 256, 3.3)[0] == w for w in range(256))
    assert adc_word(5.0)[0] == 255 and adc_word(-0.1)[0] == 0  # saturating at the rails
    o = static_loop(Hc11PrecompAlgo(vref=2.5), 0.6, 3)[-1]
    assert o["rf"] == o["portc"] * 2.5 / 256
    # first sample: rf1 = 3/ParB0 = 3, PORTC = floor(3 x 24.25) = 72
    first = static_loop(Hc11PrecompAlgo(), 0.6, 1)[0]
    assert first["portc"] == 72 and first["rf"] == 72 * 5 / 256


def test_the_chip_square_edges_every_0x100_samples():
    outs = static_loop(Hc11PrecompAlgo(), 0.5, 1100)
    levels = np.array([o["level"] for o in outs])
    edges = np.flatnonzero(np.diff(levels)) + 1
    assert list(edges) == [255, 511, 767, 1023]  # Cont reaches $0100: 255 samples of 3 first
    assert levels[0] == 3.0 and levels[300] == 4.0
    # the experiment's fallback reference is that square in volts: level vref/19 (y at yy = level)
    exp = load(EXP)
    sim = simulate(exp)
    k = np.arange(len(sim.r))
    chip_sq = np.where(((k + 1) // 256) % 2 == 1, 4.0, 3.0) * 5.0 / 19
    assert np.array_equal(sim.r, chip_sq)


@pytest.mark.parametrize("b_star", [0.3, 0.6, 1.0])
def test_parb_converges_to_the_loop_gain_in_chip_units(b_star: float):
    """Static loop of gain b*: ParB/256 -> b* x 24.25 x 19/256, within 6% at the end of every
    level (A/D counts of 19/256 on yy = 3..4 and the 8.8 dead band, about 0.15 on |yy - rfm b|);
    the V/V estimate is ParB/256 over that gain."""
    outs = static_loop(Hc11PrecompAlgo(), b_star, 2048)
    b_chip = np.array([o["parb"] for o in outs]) / 256
    target = b_star * CHIP_GAIN
    for seg in plateau_ends(2048)[1:]:
        assert np.abs(b_chip[seg] / target - 1).max() < 0.06, (seg, b_chip[seg][-1], target)
    assert abs(b_chip[-1] - 1.0) > 0.1 or abs(target - 1.0) < 0.1  # it moved off ParB0 = 1.0
    assert outs[-1]["bhat"] == pytest.approx(b_chip[-1] / CHIP_GAIN, rel=1e-12)


def test_vref_cancels_in_the_chip_units():
    """Same loop gain, half the converter range: every chip word is the same, rf [V] halves."""
    a5 = static_loop(Hc11PrecompAlgo(vref=5.0), 0.6137, 800)
    a25 = static_loop(Hc11PrecompAlgo(vref=2.5), 0.6137, 800)
    assert [o["parb"] for o in a5] == [o["parb"] for o in a25]
    assert [o["rf"] / 2 for o in a5] == [o["rf"] for o in a25]


def _bstar(sim) -> np.ndarray:
    kp_k = KP * sim.truth["static_gain"]
    return kp_k / (1 + kp_k)  # eq. 4.4


def test_bhat_follows_each_gain_step_and_tracks_the_float64_twin():
    exp = load(EXP)
    hc = simulate(exp)
    tw = simulate(exp, precomp=Hc11PrecompF64(**exp.precomp.params))
    bstar = _bstar(hc)
    assert sorted(set(np.round(bstar, 6))) == [0.375, 0.5, 0.6]  # K = 1.5, 1.0, 0.6, kp = 1
    n = len(bstar)
    worst = {"hc11": 0.0, "f64": 0.0}
    for seg in plateau_ends(n):
        if bstar[seg.start] != bstar[seg.stop - 1]:
            continue  # a gain step inside this window
        for key, run in (("hc11", hc), ("f64", tw)):
            rel = np.abs(run.outputs["precomp.bhat"][seg] / bstar[seg] - 1).max()
            worst[key] = max(worst[key], float(rel))
        # the compensated loop's error against the uncompensated r (1 - b*) (eq. 4.4)
        err = np.abs(hc.r[seg] - hc.y[seg]).mean()
        assert err < 0.06 and err < 0.2 * hc.r[seg][0] * (1 - bstar[seg][0])
    # measured 4.5% (hc11: A/D counts + the dead band freeze b̂) and 2.9% (float64: A/D counts)
    assert worst["hc11"] < 0.06 and worst["f64"] < 0.04, worst
    d = hc.outputs["precomp.bhat"] - tw.outputs["precomp.bhat"]
    assert np.abs(d).max() < 0.03 and np.sqrt(np.mean(d * d)) < 0.02  # V/V; measured 0.022, 0.013
    assert np.abs(d).max() > 0  # the 8.8 arithmetic does change something
    assert hc.outputs["precomp.clamp_min"][-1] == hc.outputs["precomp.clamp_max"][-1] == 0


def test_compare_prints_rf_and_bhat_rows(tmp_path: Path):
    p = adaptlab("compare", str(EXP), "--plot", str(tmp_path / "cmp.png"))
    rows = {ln.split()[0]: [float(x) for x in ln.split()[1:]] for ln in p.stdout.splitlines()
            if ln.strip().split(" ")[0] in ("rf", "bhat", "u")}
    assert set(rows) == {"rf", "bhat", "u"}
    assert 0 < rows["bhat"][0] < 0.03 and 0 < rows["bhat"][1] < rows["bhat"][0]
    assert rows["rf"][0] >= 5 / 256  # at least one D/A count somewhere
    assert "cycles: max" in p.stdout and "utilization: max 0.03" in p.stdout
    shown = compare_figure_shows(tmp_path / "cmp.png", EXP, ("precomp.bhat",))
    assert shown["bhat"] == pytest.approx(rows["bhat"][0], rel=5e-4)  # the printed drift (4 digits)


BAD = [
    ({"precomp.gamma_mag": "0"}, "[precomp].gamma_mag"),
    ({"precomp.gamma_mag": "512"}, "[precomp].gamma_mag"),
    ({"precomp.parb0": "0"}, "[precomp].parb0"),
    ({"precomp.parb0": "1024"}, "[precomp].parb0"),
    ({"precomp.vref": "-5.0"}, "[precomp].vref"),
    ({"precomp.m": "2"}, "unknown parameter 'm'"),  # m = 4 is the program's
    ({"precomp.arith": '"c31"'}, "[precomp].arith"),
]


@pytest.mark.parametrize(("sets", "field"), BAD)
def test_bad_hc11_parameters_exit_2_naming_the_field(sets: dict, field: str, capsys):
    args = [a for key, v in sets.items() for a in ("--set", f"{key}={v}")]
    assert cli_main(["simulate", str(EXP), *args]) == 2
    assert field in capsys.readouterr().err


@pytest.mark.bus
def test_up_lockstep_equals_simulate_bit_for_bit(tmp_path: Path, short_exp):
    exp_path = short_exp("precomp_hc11.toml", loop={"duration": 9.0})  # 293 ticks: one edge
    out = tmp_path / "hc11.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    sim = simulate(load(exp_path))
    root = "adaptlab/precomp_hc11"
    st = {m["k"]: m for m in log[f"{root}/precomp/precomp/state"]}
    rf = {m["k"]: m["rf"] for m in log[f"{root}/precomp/precomp/rf"]}
    u = {m["k"]: m["u"] for m in log[f"{root}/controller/p/u"]}
    n = len(sim.u)
    assert n == 293 and sorted(rf) == list(range(n))
    assert np.array_equal([u[k] for k in range(n)], sim.u)
    assert np.array_equal([rf[k] for k in range(n)], sim.outputs["precomp.rf"])
    for f in ("bhat", "parb", "cycles", "portc", "yy"):
        assert np.array_equal([st[k][f] for k in range(n)], sim.outputs[f"precomp.{f}"]), f
    assert st[255]["level"] == 4.0 and st[254]["level"] == 3.0  # the chip's edge, on the bus too
