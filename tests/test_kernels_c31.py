"""C3x float emulation and the paper's C31 MRAC listing, against the manual and an independent
model (tests/models/c31.py: exact dyadic arithmetic from the User's Guide's definitions)."""

from __future__ import annotations

import math
import random
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from models import c31 as M

from services.algorithms.plants.first_order import FirstOrderPlant
from services.kernels import c31 as C


def xw(e: int, s: int, f: int) -> int:
    return ((e & 0xFF) << 32) | (s << 31) | f


def sw(e: int, s: int, f: int) -> int:
    return ((e & 0xFF) << 24) | (s << 23) | f


# --- golden vectors from the User's Guide (§5.3 ranges, Examples 5-1, 5-8 .. 5-15) ---------------

def test_format_examples() -> None:
    assert C.to_single(6.0)[0] == 0x02400000  # Example 5-1
    assert C.single_value(0x02400000) == 6.0
    assert C.to_ext(1.0)[0] == 0
    assert C.to_single(0.0)[0] == 0x80000000 and C.to_single(-0.0)[0] == 0x80000000
    assert C.single_value(sw(127, 0, 0x7FFFFF)) == (2 - 2**-23) * 2.0**127  # most positive
    assert C.single_value(sw(-127, 0, 0)) == 2.0**-127  # least positive
    assert C.single_value(sw(-127, 1, 0x7FFFFF)) == (-1 - 2**-23) * 2.0**-127  # least negative
    assert C.single_value(sw(127, 1, 0)) == -(2.0**128)  # most negative
    assert C.ext_value(xw(-127, 1, 0x7FFFFFFF)) == (-1 - 2**-31) * 2.0**-127
    # e = -128 is zero whatever the other bits
    assert C.ext_value(xw(-128, 1, 12345)) == 0.0
    assert C.short_value(C.to_short(0.5)[0]) == 0.5 and C.to_short(0.0)[0] == 0x8000


def test_multiply_examples() -> None:
    m2, one, onehalf = C.to_ext(-2.0)[0], C.to_ext(1.0)[0], C.to_ext(1.5)[0]
    assert C.mpyf(m2, m2) == (C.to_ext(4.0)[0], 0)  # 5-8: shift right by 2
    assert C.mpyf(onehalf, onehalf) == (C.to_ext(2.25)[0], 0)  # 5-9: shift right by 1
    assert C.mpyf(one, one) == (one, 0)  # 5-10: no shift
    assert C.mpyf(one, m2) == (m2, 0)  # 5-11
    assert C.mpyf(C.to_ext(0.0)[0], m2) == (M.ZERO_X, 0)  # 5-12: s = 0, f = 0, e = -128
    # extended operands are truncated to single precision before the multiply
    a = C.to_ext(1 + 2**-30)[0]
    assert C.mpyf(a, one)[0] == one


def test_add_examples() -> None:
    a = xw(0, 0, 1)  # 01.000...001 x 2^0
    b = xw(0, 0, 0)
    assert C.subf(a, b) == (xw(-31, 0, 0), 0)  # 5-14: left shift of 31
    a = xw(127, 0, 0x7FFFFFFF)  # 01.111...1 x 2^127
    b = xw(127, 1, 0)  # 10.000...0 x 2^127
    assert C.addf(a, b) == (xw(95, 1, 0), 0)  # 5-15: shift of 32, -2 x 2^95
    # alignment truncates toward -inf: 1 + (-tiny) is just below 1
    assert C.ext_value(C.addf(C.to_ext(1.0)[0], C.to_ext(-(2.0**-60))[0])[0]) == 1 - 2.0**-31
    assert C.ext_value(C.addf(C.to_ext(1.0)[0], C.to_ext(2.0**-60)[0])[0]) == 1.0


def test_overflow_underflow_and_fix() -> None:
    big, tiny = C.to_ext(2.0**127)[0], C.to_ext(2.0**-127)[0]
    assert C.mpyf(big, big) == (M.MAXPOS_X, C.FLAG_V)
    assert C.mpyf(big, C.to_ext(-4.0)[0]) == (M.MAXNEG_X, C.FLAG_V)
    assert C.mpyf(tiny, tiny) == (M.ZERO_X, C.FLAG_UF)
    assert C.addf(big, big) == (M.MAXPOS_X, C.FLAG_V)
    assert C.subf(C.to_ext(1.5 * 2.0**-127)[0], tiny) == (M.ZERO_X, C.FLAG_UF)
    assert C.negf(C.to_ext(-(2.0**128))[0]) == (M.MAXPOS_X, C.FLAG_V)  # -(-2 x 2^127)
    assert C.negf(tiny) == (M.ZERO_X, C.FLAG_UF)  # -1 x 2^-127 = -2 x 2^-128
    assert C.negf(C.to_ext(3.0)[0]) == (C.to_ext(-3.0)[0], 0)
    assert C.to_ext(1e39)[1] & C.FLAG_V and C.to_ext(1e-39)[1] & C.FLAG_UF
    for x, want in [(0.5, 0), (-0.5, -1), (-1.0, -1), (2.75, 2), (-2.75, -3), (2.0**31 - 1, 2**31 - 1),
                    (-(2.0**31), -(2**31))]:
        assert C.fix(C.to_ext(x)[0]) == (want, 0), x
    assert C.fix(C.to_ext(2.0**31)[0]) == (2**31 - 1, C.FLAG_V)
    assert C.fix(C.to_ext(-(2.0**31) - 2)[0]) == (-(2**31), C.FLAG_V)
    assert C.ext_value(C.float_(-(2**31))) == -(2.0**31)
    assert C.ext_value(C.float_(2**31 - 1)) == 2.0**31 - 1


def test_store_truncates_toward_minus_infinity() -> None:
    x = C.to_ext(1 + 2**-24 + 2**-30)[0]
    assert C.single_value(C.stf(x)) == 1.0
    y = C.to_ext(-(1 + 2**-24 + 2**-30))[0]
    assert C.single_value(C.stf(y)) == -(1 + 2**-23)
    assert C.ldf(C.stf(C.to_ext(6.0)[0])) == C.to_ext(6.0)[0]


def test_nan_inf_rejected() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError):
            C.to_ext(bad)
        with pytest.raises(ValueError):
            C.to_single(bad)
        with pytest.raises(ValueError):
            C.C31Mrac().set_reference(bad)
    with pytest.raises(ValueError):
        C.C31MracParams(gama=math.nan)


# --- random operands, bit-exact against the model -------------------------------------------------

def ext_words() -> st.SearchStrategy[int]:
    exps = st.one_of(st.integers(-128, 127), st.integers(-4, 4),
                     st.sampled_from([-128, -127, -126, 126, 127]))
    fracs = st.one_of(st.integers(0, 2**31 - 1), st.sampled_from([0, 1, 2**31 - 1, 2**30]))
    return st.builds(lambda e, s, f: xw(e, s, f), exps, st.integers(0, 1), fracs)


# hypothesis finds the corners; the 100k batch test below carries the volume
@settings(max_examples=600, deadline=None)
@given(ext_words(), ext_words())
def test_binary_ops_match_model(a: int, b: int) -> None:
    assert C.mpyf(a, b) == M.mpyf(a, b)
    assert C.addf(a, b) == M.addf(a, b)
    assert C.subf(a, b) == M.subf(a, b)


@settings(max_examples=400, deadline=None)
@given(ext_words(), st.integers(-(2**31), 2**31 - 1))
def test_unary_ops_match_model(a: int, i: int) -> None:
    assert C.negf(a) == M.negf(a)
    assert C.fix(a) == M.fix(a)
    assert C.stf(a) == M.stf(a)
    assert C.float_(i) == M.float_(i)
    assert C.ldf(C.stf(a)) == M.ldf(M.stf(a))
    d, e = M.decode_x(a)
    if e != -128:  # STF is truncation to 24 mantissa bits
        assert M.value(M.decode_f32(C.stf(a))) == M.value(M.floor_to(d, e - M.SGL_FRAC))


@settings(max_examples=600, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False), st.booleans())
def test_conversion_matches_model(x: float, nearest: bool) -> None:
    assert C.to_ext(x, nearest)[0] == M.from_double(x, nearest)
    assert C.to_single(x, nearest)[0] == M.from_double(x, nearest, M.SGL_FRAC)


@settings(max_examples=300, deadline=None)
@given(ext_words())
def test_conversion_exact_where_representable(w: int) -> None:
    v = C.ext_value(w)
    if M.decode_x(w)[1] != -128:
        assert C.to_ext(v) == (w, 0)  # round trip, no inexact flag
        assert C.to_ext(v, nearest=True)[0] == w
        s = C.stf(w)
        assert C.to_single(C.single_value(s)) == (s, 0)
    assert v == float(M.x_value(w))


def test_100k_random_operands_batch() -> None:
    rng = random.Random(20240)

    def word() -> int:
        e = rng.choice([rng.randrange(-128, 128), rng.randrange(-3, 4), rng.choice([127, -127])])
        return ((e & 0xFF) << 32) | rng.getrandbits(32)

    a = [word() for _ in range(100_000)]
    b = [word() for _ in range(100_000)]
    A, B = np.array(a, dtype=np.uint64), np.array(b, dtype=np.uint64)
    for op, model in [("mpyf", M.mpyf), ("addf", M.addf), ("subf", M.subf)]:
        out, flags = C.batch(op, A, B)
        want = [model(x, y) for x, y in zip(a, b, strict=True)]
        assert out.tolist() == [w for w, _ in want], op
        assert flags.tolist() == [f for _, f in want], op
    a, A = a[:20_000], A[:20_000]
    out, _ = C.batch("negf", A)
    assert out.tolist() == [M.negf(x)[0] for x in a]
    out, _ = C.batch("fix", A)
    assert out.tolist() == [M.fix(x)[0] for x in a]
    ints = [(x & 0xFFFFFFFF) - ((x & 0x80000000) << 1) for x in a]
    out, _ = C.batch("float", A)
    assert out.tolist() == [M.float_(i) for i in ints]


# --- the paper's listing ------------------------------------------------------------------------

# Figs. 7a, 9a, 9b as printed (comment lines dropped), in the order the sample runs them.
FIG7 = """ldp @const1
ldf @const1, r5
ldf @const2, r2
mpyf @ent, r5
mpyf @sal_ant, r2
addf r5, r2
stf r2, @sal_ant
fix r2, r3
sti r3, @sal_act"""
FIG9A = """ldi @S0_rdata,R3
float r3,r2
mpyf 0.0000154958,r2
fix r2,r3
sti r3,@sal_real
ldi @sal_real,r7
float r7,r1
subi @sal_act,r7
float r7,r6
stf r6,@error
ldf @cam1,r5
ldf @cam2,r2
mpyf r1,r5
mpyf @amant,r2
addf r5,r2
stf r2,@amant
mpyf @error,r2
mpyf @gama,r2
addf @teta2ant,r2
stf r2,@teta2ant"""
FIG9B = """ldf @cam1,r5
ldf @cam2,r2
mpyf @ent,r5
mpyf @bamant,r2
addf r5,r2
stf r2,@bamant
mpyf @error,r2
mpyf @gama,r2
negf r2,r2
addf @teta1ant,r2
stf r2,@teta1ant
mpyf @ent,r2
mpyf @teta2ant,r1
subf r1,r2
fix r2,r3
sti r3,@u"""
LISTING = [tuple(re.split(r"[\s,]+", ln.strip())) for ln in
           (FIG7 + "\n" + FIG9A + "\n" + FIG9B).splitlines()]
INT_VARS = {"S0_rdata", "sal_act", "sal_real", "u"}


def _mem_operands(ins: tuple[str, ...]) -> int:
    """Data-memory accesses of one instruction: '@' operands and the float immediate (which the
    16-bit short format cannot hold, so it is a memory word; see docs/kernels.md)."""
    if ins[0] == "ldp":
        return 0
    return sum(1 for op in ins[1:] if op.startswith("@") or re.match(r"^[0-9.]+$", op))


class ListingModel:
    """Interpreter of the printed listing on the model arithmetic."""

    def __init__(self, p: C.C31MracParams) -> None:
        self.mem: dict[str, int] = {k: M.from_double(getattr(p, k), True, M.SGL_FRAC)
                                    for k in ("ent", "const1", "const2", "cam1", "cam2", "gama")}
        self.mem["0.0000154958"] = M.from_double(p.adc_scale, True, M.SGL_FRAC)
        for k in ("sal_ant", "amant", "bamant", "error", "teta1ant", "teta2ant"):
            self.mem[k] = M.ZERO_S
        for k in INT_VARS:
            self.mem[k] = 0
        self.r = [M.ZERO_X] * 8

    def src(self, op: str) -> int:
        return self.r[int(op[1:])] if op[0] in "rR" else M.ldf(self.mem[op.lstrip("@")])

    def low(self, i: int) -> int:
        v = self.r[i] & 0xFFFFFFFF
        return v - (1 << 32) if v & 0x80000000 else v

    def set_low(self, i: int, v: int) -> None:
        self.r[i] = (self.r[i] & ~0xFFFFFFFF) | (v & 0xFFFFFFFF)

    def run(self, s0: int) -> None:
        self.mem["S0_rdata"] = s0
        for ins in LISTING:
            op, args = ins[0], ins[1:]
            d = int(args[-1][1:]) if args and args[-1][0] in "rR" else None
            if op == "ldp":
                continue
            if op == "ldf":
                self.r[d] = self.src(args[0])
            elif op == "mpyf":
                self.r[d] = M.mpyf(self.r[d], self.src(args[0]))[0]
            elif op == "addf":
                self.r[d] = M.addf(self.r[d], self.src(args[0]))[0]
            elif op == "subf":
                self.r[d] = M.subf(self.r[d], self.src(args[0]))[0]
            elif op == "negf":
                self.r[d] = M.negf(self.src(args[0]))[0]
            elif op == "stf":
                self.mem[args[1][1:]] = M.stf(self.r[int(args[0][1:])])
            elif op == "fix":
                self.set_low(d, M.fix(self.src(args[0]))[0])
            elif op == "float":
                self.r[d] = M.float_(self.low(int(args[0][1:])))
            elif op == "ldi":
                self.set_low(d, self.mem[args[0][1:]])
            elif op == "sti":
                self.mem[args[1][1:]] = self.low(int(args[0][1:]))
            elif op == "subi":
                v = (self.low(d) - self.mem[args[0][1:]]) & 0xFFFFFFFF
                self.set_low(d, v - (1 << 32) if v & 0x80000000 else v)
            else:
                raise AssertionError(op)


def test_cycle_count_from_the_printed_listing() -> None:
    n_ins = len(LISTING)
    n_mem = sum(_mem_operands(i) for i in LISTING)
    assert (n_ins, n_mem) == (45, 32)  # count of the figures as printed
    for dw, pw, ov in [(0, 0, 0), (1, 0, 0), (2, 1, 7)]:
        m = C.C31Mrac(C.C31MracParams(data_wait=dw, prog_wait=pw, overhead=ov))
        assert m.step(123456).cycles == n_ins * (1 + pw) + dw * n_mem + ov
        assert m.instructions == n_ins
    m = C.C31Mrac()
    m.step(0)
    assert m.utilization() == pytest.approx(45 * 40e-9 / 100e-6)  # 1.8 % at 40 ns per cycle


def test_listing_matches_interpreted_model() -> None:
    p = C.C31MracParams(gama=3e-12)  # larger gamma: parameters move a lot in few steps
    chip, model = C.C31Mrac(p), ListingModel(p)
    rng = random.Random(7)
    y = 0.0
    for k in range(600):
        # a crude plant in DSP units so the signals look like a loop, plus ADC noise
        s0 = int(y / p.adc_scale) + rng.randrange(-20000, 20000)
        chip.step(s0)
        model.run(s0)
        mm = chip._m
        for name in ("sal_ant", "amant", "bamant", "error", "teta1ant", "teta2ant"):
            assert getattr(mm, name) == model.mem[name], (k, name)
        for name in INT_VARS - {"S0_rdata"}:
            assert getattr(mm, name) == model.mem[name], (k, name)
        assert [int(mm.r[i]) for i in range(8)] == model.r, k
        y += 1e-3 * (1.414 * model.mem["u"] - y)


def _paper_units(plant: FirstOrderPlant) -> dict[str, float]:
    # one DSP integer unit = 1e-4 plant units: ent = 10000 is a unit step
    return {"u_scale": 1e-4, "adc_gain": 1e4 / C.C31MracParams().adc_scale}


def test_c_loop_equals_python_loop_with_first_order_plant() -> None:
    plant = FirstOrderPlant(ts=1e-4)
    sc = _paper_units(plant)
    n = 20_000
    ent = np.where(np.arange(n) < 10_000, 10000.0, 6000.0)
    fast = C.C31Mrac().loop(plant.phi, plant.gam, ent, **sc)
    chip, state, us = C.C31Mrac(), plant.initial_state(), []
    for k in range(n):
        y = plant.output(state, k)
        out = chip.step(int(np.rint(y * sc["adc_gain"])), ent=float(ent[k]))
        us.append(out.u)
        state = plant.step(state, out.u * sc["u_scale"], k)
    assert np.array_equal(fast["u"], np.array(us, dtype=np.int32))
    assert fast["y_final"] == state.y


def test_listing_tracks_reference_model_on_the_motor() -> None:
    """Paper's gamma 3e-14 in its integer units on the identified motor 1.414/(1.4 s + 1):
    after two reference periods the plant follows the listing's own model output."""
    plant = FirstOrderPlant(ts=1e-4)
    n = 400_000  # 40 s, square 10000/5000 with a 20 s period
    ent = np.where((np.arange(n) // 100_000) % 2 == 0, 10000.0, 5000.0)
    chip = C.C31Mrac()
    r = chip.loop(plant.phi, plant.gam, ent, **_paper_units(plant))
    err = np.abs(r["y"] * 1e4 - r["ym"])
    assert err[:1000].max() > 300  # it starts far away (theta = 0)
    late = slice(200_000, n)
    assert err[late].max() < 0.15 * 10000
    for end in (300_000, 400_000):  # last 2 s of each half period
        assert err[end - 20_000:end].max() < 0.05 * 10000
    # the listing's model itself: DC gain 1 (const1 / (1 - const2) = 0.0001 / 0.0001), minus
    # the truncation drift of STF/FIX, never above the exact value
    assert 9950 <= r["ym"][299_999] <= 10000
    assert chip.counters["overflow"] == chip.counters["underflow"] == 0
    # without adaptation nothing tracks
    frozen = C.C31Mrac(C.C31MracParams(gama=0.0)).loop(plant.phi, plant.gam, ent[:50_000],
                                                       **_paper_units(plant))
    assert np.abs(frozen["y"][-1] * 1e4 - frozen["ym"][-1]) > 9000
