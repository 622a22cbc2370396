"""``[precomp] arith = "tracking_hc11"``: the tracking precompensator as a 68HC11 8.8 program.

Expectations from first principles, not from the code under test: (a) an independent integer
model of the program (tests/models/hc11_tracking.py, from the routines' meaning) equals the C
kernel word for word on a fixed input sequence; (b) one chip step stays within the truncation
bound derived below of the same step in float64, and the chip's closed loop tracks the float
one's within the converters' quantization; (c) the E-cycles are the sum of the documented
instruction costs, path by path, and fit the period; (d) bad words raise naming the field.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from conftest import EXPERIMENTS
from models.hc11 import mult_cycles
from models.hc11_tracking import Program, sm_add
from services.kernels._ckernels import ffi, lib

from services.algorithms.chips.hc11_precomp import CHIP_GAIN
from services.algorithms.chips.hc11_tracking import Hc11TrackingAlgo, kinv_word
from services.algorithms.chips.hc11_tracking_f64 import Hc11TrackingF64, TwinState
from services.algorithms.registry import PRECOMPS, build_precomp
from services.cli import main as cli_main
from services.core.experiment import load
from services.kernels import hc11
from services.offline.simulate import simulate

EXP = EXPERIMENTS / "tracking_hc11.toml"
FLOAT_EXP = EXPERIMENTS / "tracking_thermal.toml"
Q = 1 / 256  # one 8.8 LSB
N = 0x80


def words(seed: int, n: int) -> list[tuple[int, int]]:
    """A fixed A/D sequence: y a bounded random walk with jumps, r a noisy sine, both 8-bit."""
    rnd, y, out = random.Random(seed), 80, []
    for k in range(n):
        y = rnd.randint(0, 255) if k % 400 == 0 else min(max(y + rnd.randint(-6, 6), 0), 255)
        r = min(max(int(150 + 60 * math.sin(k / 30)) + rnd.randint(-3, 3), 0), 255)
        out.append((y, r))
    return out


def chip(algo: Hc11TrackingAlgo | None = None) -> tuple[object, object]:
    t = (algo or Hc11TrackingAlgo()).reset_state()
    return t, ffi.addressof(t.cpu)


# --- (a) bit-exact against the integer model -----------------------------------------------

def test_golden_vector_equals_the_integer_model_word_for_word() -> None:
    t, s = chip()
    model = Program(kinv=kinv_word(0xB3))
    for k, (adr1, adr2) in enumerate(words(1, 1500)):
        cyc = lib.hc11t_step(t, adr1, adr2)
        o = model.step(adr1, adr2)
        got = {"portc": t.cpu.portc, "parb": lib.hc11_get16(s, lib.HC11_PARB),
               "rf1": lib.hc11_get3(s, lib.HC11_RF1), "x": lib.hc11_get3(s, lib.HC11T_X),
               "x0": lib.hc11_get3(s, lib.HC11T_X0), "y0": lib.hc11_get3(s, lib.HC11T_Y0),
               "yhat": lib.hc11_get3(s, lib.HC11T_YHAT), "e": lib.hc11_get3(s, lib.HC11T_ERR),
               "yy": lib.hc11_get16(s, lib.HC11_YY), "rr": lib.hc11_get16(s, lib.HC11T_RR),
               "cycles": cyc}
        assert got == {key: o[key] for key in got}, k
    c = t.cpu.cnt
    have = {"mult_sat": c.mult_sat, "div_sat": c.div_sat, "clamp_min": c.clamp_min,
            "clamp_max": c.clamp_max, "inc_wrap": c.inc_wrap, "add_sat": t.add_sat,
            "rf_neg": t.rf_neg}
    assert have == model.cnt
    # the sequence is hostile enough to reach the saturating and clamping paths
    assert min(have["mult_sat"], have["clamp_min"], have["add_sat"], have["rf_neg"],
               have["inc_wrap"]) > 0, have


def test_kinv_and_the_unit_gain_pole_words() -> None:
    assert kinv_word(0xB3) == 0x0353  # 256/77 = 3.3247 -> 851/256 = 3.3242
    t, s = chip()
    assert lib.hc11_get3(s, lib.HC11T_A1) == 0x100 - 0xB3  # a + (1 - a) = 1 exactly
    assert lib.hc11_get3(s, lib.HC11T_LAM1) == 0x100 - 0xE6
    assert lib.hc11_get3(s, lib.HC11_GAMMA) == (N << 16) | 0x19  # descends: gamma < 0 in RAM


# --- (b) within the quantization of float64 -------------------------------------------------

def to_twin(s: object) -> TwinState:
    """The chip's RAM as the float64 twin's state (exact: 8.8 words are doubles)."""
    v = [hc11.value(lib.hc11_get3(s, a)) for a in (lib.HC11_RF2, lib.HC11_RF3, lib.HC11_RF4,
                                                      lib.HC11_RFM)]
    return TwinState(lib.hc11_get16(s, lib.HC11_PARB) / 256, tuple(v),
                     hc11.value(lib.hc11_get3(s, lib.HC11T_X)),
                     hc11.value(lib.hc11_get3(s, lib.HC11T_X0)),
                     hc11.value(lib.hc11_get3(s, lib.HC11T_Y0)),
                     lib.hc11_get16(s, lib.HC11T_RPREV) / 256)


def one_step_bound(tw: TwinState, out: dict, nxt: TwinState, p: Hc11TrackingAlgo) -> dict:
    """|chip - float64| after one step from the same state, each truncation < Q (toward 0):

    x = a x + (1-a) rfm             two products                     dX < 2Q
    b dx, yhat, e                   one product of dx (b equal)      dE < Q + b dX
    dx e, gamma dx e                dP < Q + |dx| dE + |e| dX + dX dE;  dG < Q + gamma dP
    1 + dx^2                        dD < Q + 2 |dx| dX + dX^2
    step = G/D (IDIV+FDIV)          dB < Q + (dG + |step| dD)/(D - dD)   (the clamps are 1-Lipschitz)
    x0 = lam x0 + (1-lam) x         dX0 < 2Q + (1-lam) dX;   y0: dY0 < 2Q (yy is exact)
    rt = (rr - a rprev) KInv        dR < Q + KInv Q          (rr, rprev exact)
    rf1 = x0 + (rt - y0)/b          dF < dX0 + Q + (dR + dY0)/b + |rt - y0| dB/(b (b - dB))
    """
    a, lam, g = p.a_mag / 256, p.lam_mag / 256, p.gamma_mag / 256
    kinv = kinv_word(p.a_mag) / 256
    x = nxt.x
    dx, b = x - tw.x0, tw.b
    e = tw.y0 + b * dx - out["yy_chip"]
    dX = 2 * Q
    dE = Q + b * dX
    dP = Q + abs(dx) * dE + abs(e) * dX + dX * dE
    dG = Q + g * dP
    den = 1 + dx * dx
    dD = Q + 2 * abs(dx) * dX + dX * dX
    step = g * abs(dx * e) / den
    dB = Q + (dG + step * dD) / (den - dD)
    dX0 = 2 * Q + (1 - lam) * dX
    dY0 = 2 * Q
    dR = Q + kinv * Q
    b1 = nxt.b
    d = abs((out["rr_chip"] - a * tw.rprev) * kinv - nxt.y0)
    dF = dX0 + Q + (dR + dY0) / b1 + d * dB / (b1 * (b1 - dB))
    return {"x": dX, "b": dB, "x0": dX0, "y0": dY0, "rf1": dF}


def test_one_step_is_within_the_derived_truncation_bound_of_float64() -> None:
    p = Hc11TrackingAlgo()
    tw_algo = Hc11TrackingF64()
    state = p.initial_state()
    rnd = random.Random(7)
    rf, worst = 0.0, dict.fromkeys(("x", "b", "x0", "y0", "rf1"), 0.0)
    for k in range(600):  # a static loop of gain 0.5 V/V on a sine: states the chip visits
        r = 3.0 + 0.75 * math.sin(0.0628 * 0.25 * k) + rnd.uniform(-0.1, 0.1)
        y = 0.5 * rf
        t = ffi.new("hc11t_state *")
        ffi.memmove(t, state, len(state))
        tw = to_twin(ffi.addressof(t.cpu))
        state, out = p.step(state, r, y)
        nxt, _ = tw_algo.step(tw, r, y)
        t2 = ffi.new("hc11t_state *")
        ffi.memmove(t2, state, len(state))
        got = to_twin(ffi.addressof(t2.cpu))
        bound = one_step_bound(tw, {"yy_chip": out["yy"] / 256, "rr_chip": out["rr"] / 256},
                               nxt, p)
        diff = {"x": abs(got.x - nxt.x), "b": abs(got.b - nxt.b), "x0": abs(got.x0 - nxt.x0),
                "y0": abs(got.y0 - nxt.y0), "rf1": abs(hc11.value(out["rf1"]) - nxt.line[0])}
        for key in diff:
            assert diff[key] <= bound[key], (k, key, diff[key], bound[key])
            worst[key] = max(worst[key], diff[key] / bound[key])
        rf = out["rf"]
    assert worst["rf1"] > 0.05  # the bound is not vacuous: truncations do show


def _rms(sim, t0: float, t1: float) -> float:
    k0, k1 = round(t0 / 0.25), round(t1 / 0.25)
    d = (sim.r - sim.y)[k0:k1]
    return float(np.sqrt(np.mean(d * d)))


SETTLED = ((25.0, 40.0), (65.0, 80.0), (105.0, 120.0))


def test_closed_loop_tracks_the_float_version_within_the_converters_quantization() -> None:
    """tracking_thermal with the chip against the float tracking precompensator. The chip's
    extra error is the converters': the A/D reads y and r in steps of vref/256 = 40 mV, the D/A
    writes rf in the same steps, moving y by b* of that (b* <= 0.6 V/V on this loop); a
    quantization error uniform over one step has RMS step/sqrt(12), so on the settled windows
    RMS(r - y) chip <= float + (1 + 1 + 0.6) 40 mV/sqrt(12) = float + 0.030 V."""
    exp = load(EXP)
    hc = simulate(exp)
    fl = simulate(load(FLOAT_EXP))
    lsb = exp.precomp.params["vref"] / 256
    for t0, t1 in SETTLED:
        assert _rms(hc, t0, t1) <= _rms(fl, t0, t1) + 2.6 * lsb / math.sqrt(12), (t0, t1)
    whole_hc, whole_fl = _rms(hc, 0, 120), _rms(fl, 0, 120)
    assert abs(whole_hc - whole_fl) < 0.01 * whole_fl  # measured 0.4387 vs 0.4360 V
    out = hc.outputs
    assert all(out[f"precomp.{c}"][-1] == 0 for c in ("mult_sat", "div_sat", "add_sat", "rf_neg",
                                                       "clamp_min", "clamp_max", "inc_wrap"))
    # b̂ in V/V beside the float one's: within 10% once both have seen the swing (t > 20 s)
    k = round(20 / 0.25)
    rel = np.abs(out["precomp.bhat"][k:] / fl.outputs["precomp.bhat"][k:] - 1)
    assert rel.max() < 0.10, rel.max()


# --- (c) E-cycles ---------------------------------------------------------------------------

@pytest.mark.parametrize(("a", "b"), [((0, 0x0300), (0, 0x0100)), ((0, 0xFF00), (0, 0x0200)),
                                      ((0, 0x0300), (N, 0x0100)), ((N, 0x0100), (0, 0x0300)),
                                      ((N, 0x0100), (0, 0x0100))])
def test_sbrsuma_paths_cost_what_the_table_says(a: tuple[int, int], b: tuple[int, int]) -> None:
    """39 (same signs), 42 (saturated), 36 (|AA| >= |BB|), 48 (|AA| < |BB|), RTS included."""
    t, s = chip()
    pa, pb = hc11.pack(bool(a[0]), a[1]), hc11.pack(bool(b[0]), b[1])
    lib.hc11_put3(s, lib.HC11_AA, pa)
    lib.hc11_put3(s, lib.HC11_BB, pb)
    cyc = lib.hc11t_sbrsuma(t)
    want, sat, want_cyc = sm_add(pa, pb)
    assert (lib.hc11_get3(s, lib.HC11_SALMULT), cyc) == (want, want_cyc)
    expect = {(0, 0x0300, 0, 0x0100): 39, (0, 0xFF00, 0, 0x0200): 42,
              (0, 0x0300, N, 0x0100): 36, (N, 0x0100, 0, 0x0300): 48, (N, 0x0100, 0, 0x0100): 36}
    assert cyc == expect[(*a, *b)] and sat == (cyc == 42)


def test_isr_cycles_are_the_instruction_sums_and_fit_the_period() -> None:
    t, s = chip()
    model = Program(kinv=kinv_word(0xB3))
    per_routine = {"adin", "filt", "adapta", "oper", "inv", "corr", "daout"}
    isr = []
    for adr1, adr2 in words(3, 400):
        lib.hc11t_step(t, adr1, adr2)
        model.step(adr1, adr2)
        got = {r: int(getattr(t, f"cyc_{r}")) for r in per_routine | {"isr"}}
        assert got == {r: model.cyc[r] for r in got}
        isr.append(got["isr"])
    # fixed parts: SBRCorr 196 + JSR, SBRDAOUT 41 + JSR + SBRMULT (docs/kernels.md)
    sda = lib.hc11_get16(s, lib.HC11_SDA)
    assert t.cyc_corr == 202 and t.cyc_daout == 47 + mult_cycles(sda, 0x1840)
    # the tracking_thermal run: 3945..4348 E-cycles, about 2 ms at 2 MHz
    sim = simulate(load(EXP))
    cyc = sim.outputs["precomp.cycles"]
    assert cyc.min() > 3800 and cyc.max() < 4500
    util = sim.outputs["precomp.utilization"]
    assert np.array_equal(util, cyc / 500000)  # ts = 0.25 s = 500000 E-cycles (TOC1 / 16: $7A12)
    assert util.max() < 0.01
    assert cyc.max() < 0xF000 / 10  # also under 10% of the static program's $F000 period
    assert Hc11TrackingAlgo(ts=0.25).toc1_ticks == 0x7A12


# --- (d) bad parameters ---------------------------------------------------------------------

BAD = [
    ({"precomp.gamma_mag": "0"}, "[precomp].gamma_mag"),
    ({"precomp.gamma_mag": "512"}, "[precomp].gamma_mag"),
    ({"precomp.parb0": "10"}, "[precomp].parb0"),  # below parb_min
    ({"precomp.parb_min": "0"}, "[precomp].parb_min"),
    ({"precomp.parb_max": "40"}, "[precomp].parb_max"),  # not above parb_min
    ({"precomp.parb_max": "20000"}, "[precomp].parb_max"),  # the bit-15 clamp test
    ({"precomp.a_mag": "256"}, "[precomp].a_mag"),
    ({"precomp.a_mag": "0.7"}, "[precomp].a_mag"),  # a word, not the float's a0
    ({"precomp.lam_mag": "0"}, "[precomp].lam_mag"),  # the centred model only
    ({"precomp.vref": "0.0"}, "[precomp].vref"),
    ({"precomp.m": "2"}, "unknown parameter 'm'"),  # m = 4 is the program's
    ({"precomp.gamma_a": "0.1"}, "unknown parameter 'gamma_a'"),  # the pole is fixed
]


@pytest.mark.parametrize(("sets", "field"), BAD)
def test_bad_parameters_exit_2_naming_the_field(sets: dict, field: str, capsys) -> None:
    args = [a for key, v in sets.items() for a in ("--set", f"{key}={v}")]
    assert cli_main(["simulate", str(EXP), *args]) == 2
    assert field in capsys.readouterr().err


def test_registry_entry_face_and_live_preload() -> None:
    e = PRECOMPS["tracking_hc11"]
    p = build_precomp("tracking_hc11", {}, 0.25)
    assert e.twin is not None and p.m == p.lag == 4 and not p.JOIN_HOLD
    assert p.params() == {"gamma_mag": 25, "parb0": 460, "parb_min": 46, "parb_max": 921,
                          "a_mag": 179, "lam_mag": 230, "vref": 10.24}
    assert p.b0 == pytest.approx(1.0, abs=2e-3) and p.bmin == pytest.approx(0.1, abs=1e-3)
    assert p.bmax == pytest.approx(2.0, abs=2e-3) and p.b0 == 460 / 256 / CHIP_GAIN
    assert p.initial_state() == p.initial_state(0.0)
    # a live join preloads x, x0, the delay line with rf0 (its D/A word exactly), y0 = b0 x0 and
    # rprev with rf0 (the raw r before): on a settled loop (r = y = rf0, b0 = 1.0 V/V) rf stays
    # at rf0 within a D/A count
    s = p.initial_state(rf0=3.0)
    t = ffi.new("hc11t_state *")
    ffi.memmove(t, s, len(s))
    rf1 = lib.hc11_get3(ffi.addressof(t.cpu), lib.HC11_RFM)
    assert hc11.mult(rf1, 0x1840)[0] >> 8 == hc11.adc_word(3.0, 10.24)[0]  # = the D/A word of 3 V
    rf = []
    for _ in range(8):
        s, o = p.step(s, 3.0, 3.0)
        rf.append(o["rf"])
    assert max(round(abs(v - 3.0) * 256 / 10.24) for v in rf) <= 1, rf


@pytest.mark.bus
def test_up_lockstep_equals_simulate_bit_for_bit(tmp_path, short_exp) -> None:
    """The chip program as a live service (precomp/precomp over Zenoh) is the simulation's."""
    from conftest import adaptlab

    from services.logger.mcap_io import read_mcap

    exp_path = short_exp("tracking_hc11.toml", loop={"duration": 5.0})  # 20 ticks
    out = tmp_path / "t.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    sim = simulate(load(exp_path))
    root = "adaptlab/tracking_hc11"
    st = {m["k"]: m for m in log[f"{root}/precomp/precomp/state"]}
    rf = {m["k"]: m["rf"] for m in log[f"{root}/precomp/precomp/rf"]}
    n = len(sim.u)
    assert n == 20 and sorted(st) == sorted(rf) == list(range(n))
    assert np.array_equal([rf[k] for k in range(n)], sim.outputs["precomp.rf"])
    for f in ("rf", "bhat", "parb", "cycles", "portc", "rr", "yy"):
        assert np.array_equal([st[k][f] for k in range(n)], sim.outputs[f"precomp.{f}"]), f
