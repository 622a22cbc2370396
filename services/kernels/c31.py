"""TMS320C3x floating point and the paper's C31 MRAC listing (Figs. 7, 9a, 9b), in C.

Words are plain ints: single precision 32 bits, extended (register) 40 bits. Every operation
returns ``(word, flags)`` where flags has ``FLAG_V`` (exponent overflow, saturated) and
``FLAG_UF`` (underflow, flushed to 0); a conversion from IEEE that lost bits also sets
``lib.C31_FLAG_INEXACT``. NaN and inf are rejected with ValueError before they reach a kernel.
See docs/kernels.md for the reading of the TI manual behind each operation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.kernels._ckernels import ffi, lib

FLAG_V: int = lib.C31_FLAG_V
FLAG_UF: int = lib.C31_FLAG_UF
C31_50_CYCLE_S = 40e-9  # TMS320C31-50: 50 MHz CLKIN, H1 = CLKIN/2, one instruction per H1

_OPS = {"mpyf": lib.C31_OP_MPYF, "addf": lib.C31_OP_ADDF, "subf": lib.C31_OP_SUBF,
        "negf": lib.C31_OP_NEGF, "float": lib.C31_OP_FLOAT, "fix": lib.C31_OP_FIX,
        "stf": lib.C31_OP_STF, "ldf": lib.C31_OP_LDF}


def finite(x: float, what: str = "value") -> float:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{what} must be finite, got {x!r}")
    return x


def _mode(nearest: bool) -> int:
    return lib.C31_ROUND_NEAREST if nearest else lib.C31_ROUND_TRUNC


def to_ext(x: float, nearest: bool = False) -> tuple[int, int]:
    """IEEE double -> 40-bit word (exact when representable), and the flags."""
    f = ffi.new("unsigned *")
    return int(lib.c31_x_from_double(finite(x), _mode(nearest), f)), int(f[0])


def to_single(x: float, nearest: bool = False) -> tuple[int, int]:
    f = ffi.new("unsigned *")
    return int(lib.c31_f32_from_double(finite(x), _mode(nearest), f)), int(f[0])


def to_short(x: float, nearest: bool = False) -> tuple[int, int]:
    f = ffi.new("unsigned *")
    return int(lib.c31_f16_from_double(finite(x), _mode(nearest), f)), int(f[0])


def ext_value(w: int) -> float:
    return float(lib.c31_x_to_double(w & 0xFFFFFFFFFF))


def single_value(w: int) -> float:
    return float(lib.c31_f32_to_double(w & 0xFFFFFFFF))


def short_value(w: int) -> float:
    return float(lib.c31_f16_to_double(w & 0xFFFF))


def ldf(w: int) -> int:
    """Single word -> register (LDF)."""
    return int(lib.c31_x_from_f32(w & 0xFFFFFFFF))


def stf(x: int) -> int:
    """Register -> single word (STF): truncates the 8 mantissa LSBs."""
    return int(lib.c31_f32_from_x(x & 0xFFFFFFFFFF))


def _binop(fn: Any, a: int, b: int) -> tuple[int, int]:
    f = ffi.new("unsigned *")
    return int(fn(a & 0xFFFFFFFFFF, b & 0xFFFFFFFFFF, f)), int(f[0])


def mpyf(a: int, b: int) -> tuple[int, int]:
    return _binop(lib.c31_mpyf, a, b)


def addf(a: int, b: int) -> tuple[int, int]:
    return _binop(lib.c31_addf, a, b)


def subf(dst: int, src: int) -> tuple[int, int]:
    """SUBF src, dst: dst - src."""
    return _binop(lib.c31_subf, dst, src)


def negf(a: int) -> tuple[int, int]:
    f = ffi.new("unsigned *")
    return int(lib.c31_negf(a & 0xFFFFFFFFFF, f)), int(f[0])


def float_(i: int) -> int:
    """FLOAT: int32 -> register, exact."""
    if not -(2**31) <= i < 2**31:
        raise ValueError("FLOAT takes a 32-bit signed integer")
    return int(lib.c31_float(i))


def fix(a: int) -> tuple[int, int]:
    """FIX: floor to int32, saturating (FLAG_V on overflow)."""
    f = ffi.new("unsigned *")
    return int(lib.c31_fix(a & 0xFFFFFFFFFF, f)), int(f[0])


def batch(op: str, a: np.ndarray, b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised op over uint64 word arrays: returns (out words, flags). FIX returns int64."""
    a = np.ascontiguousarray(a, dtype=np.uint64)
    b = np.zeros_like(a) if b is None else np.ascontiguousarray(b, dtype=np.uint64)
    if a.shape != b.shape:
        raise ValueError("operand arrays differ in shape")
    out = np.empty_like(a)
    flags = np.empty(a.shape, dtype=np.uintc)
    rc = lib.c31_batch(_OPS[op], ffi.from_buffer("uint64_t[]", a), ffi.from_buffer("uint64_t[]", b),
                       ffi.from_buffer("uint64_t[]", out), ffi.from_buffer("unsigned[]", flags),
                       a.size)
    if rc != 0:
        raise ValueError(op)
    return (out.view(np.int64) if op == "fix" else out), flags


_CTYPE = {"d": "double[]", "l": "long[]"}


@dataclass(frozen=True, slots=True)
class C31MracParams:
    """The listing's constants (assembled to single precision, rounded to nearest) and the cycle
    model. Defaults are the paper's printed values (paper eqs. 20-26 print them rounded or wrong; the C31
    path mirrors them on purpose)."""

    gama: float = 3e-14
    ent: float = 10000.0
    const1: float = 0.0001
    const2: float = 0.9999
    cam1: float = 0.0007143
    cam2: float = 0.9999
    adc_scale: float = 0.0000154958
    model_first: bool = True  # Fig. 7 (which sets the data page) opens the sample
    data_wait: int = 0  # wait states per data operand (DSK: all in on-chip RAM)
    prog_wait: int = 0
    overhead: int = 0  # cycles outside the listings (ISR entry/exit), not in the paper
    cycle_s: float = C31_50_CYCLE_S
    period_s: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("gama", "ent", "const1", "const2", "cam1", "cam2", "adc_scale", "cycle_s",
                     "period_s"):
            finite(getattr(self, name), name)


@dataclass(frozen=True, slots=True)
class C31MracOut:
    u: int  # the integer written to @u (DAC word)
    ym: int  # sal_act: fix of the model output
    y: int  # sal_real: fix of the scaled ADC word
    error: float
    theta1: float
    theta2: float
    cycles: int


@dataclass
class C31Mrac:
    """The listing's data memory and registers; ``step`` runs one sample."""

    params: C31MracParams = field(default_factory=C31MracParams)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        p = self.params
        self._m = m = ffi.new("c31_mrac *")  # zeroed: counters, integers
        for name in ("ent", "const1", "const2", "cam1", "cam2", "gama", "adc_scale"):
            setattr(m, name, to_single(getattr(p, name), nearest=True)[0])
        zero = to_single(0.0)[0]
        for name in ("sal_ant", "amant", "bamant", "error", "teta1ant", "teta2ant"):
            setattr(m, name, zero)
        for i in range(8):
            m.r[i] = to_ext(0.0)[0]
        m.model_first = int(p.model_first)
        m.data_wait, m.prog_wait, m.overhead = p.data_wait, p.prog_wait, p.overhead

    def snapshot(self) -> bytes:
        """A copy of the data memory and registers (the ``c31_mrac`` struct), the state a pure
        step function carries (services/algorithms/chips/c31_mrac.py)."""
        return bytes(ffi.buffer(self._m))

    def set_reference(self, ent: float) -> None:
        self._m.ent = to_single(finite(ent, "ent"), nearest=True)[0]

    def step(self, s0_rdata: int, ent: float | None = None) -> C31MracOut:
        if ent is not None:
            self.set_reference(ent)
        s0 = int(s0_rdata)
        if not -(2**31) <= s0 < 2**31:
            raise ValueError("S0_rdata is a 32-bit signed word")
        m = self._m
        cyc = lib.c31_mrac_step(m, s0)
        return C31MracOut(u=m.u, ym=m.sal_act, y=m.sal_real, error=single_value(m.error),
                          theta1=single_value(m.teta1ant), theta2=single_value(m.teta2ant),
                          cycles=int(cyc))

    def loop(self, phi: float, gam: float, ent: np.ndarray, *, y0: float = 0.0, load: float = 0.0,
             u_scale: float = 1.0, adc_gain: float | None = None) -> dict[str, np.ndarray]:
        """Closed loop in C with the sampled plant ``y+ = phi y + gam (u u_scale + load)``.

        ``adc_gain`` maps y to the ADC word; by default ``1/adc_scale`` so that the listing's
        ``sal_real`` is y in the DSP's integer units. ``ent`` is the reference per tick."""
        for name, v in (("phi", phi), ("gam", gam), ("y0", y0), ("load", load),
                        ("u_scale", u_scale)):
            finite(v, name)
        ent = np.asarray(ent, dtype=float)
        if not np.all(np.isfinite(ent)):
            raise ValueError("ent must be finite")
        gain = 1.0 / self.params.adc_scale if adc_gain is None else finite(adc_gain, "adc_gain")
        uniq, inv = np.unique(ent, return_inverse=True)
        table = np.array([to_single(v, nearest=True)[0] for v in uniq], dtype=np.uint32)
        words = np.ascontiguousarray(table[inv.reshape(-1)], dtype=np.uint32)
        n = ent.size
        y = np.empty(n)
        u = np.empty(n, dtype=np.int32)
        ym = np.empty(n, dtype=np.int32)
        th1 = np.empty(n)
        th2 = np.empty(n)
        yf = lib.c31_mrac_loop(self._m, phi, gam, load, y0, u_scale, gain,
                               ffi.from_buffer("uint32_t[]", words), n,
                               ffi.from_buffer("double[]", y), ffi.from_buffer("int32_t[]", u),
                               ffi.from_buffer("int32_t[]", ym), ffi.from_buffer("double[]", th1),
                               ffi.from_buffer("double[]", th2))
        return {"y": y, "u": u, "ym": ym, "theta1": th1, "theta2": th2, "y_final": np.array(yf)}

    def run(self, phi: float, gam: float, r: np.ndarray, *, units_per_volt: float,
            y0: float = 0.0, load: float = 0.0, bound: float | None = None
            ) -> dict[str, np.ndarray] | None:
        """``simulate``'s closed loop on ``y+ = phi y + gam (u + load)`` in C, as its step path
        runs ``C31MracController`` (services/algorithms/chips/c31_mrac.py): ``r`` in volts per
        tick, ent = r * units_per_volt, the ADC word of y, u = u_int / units_per_volt.

        Per tick (integers as C long arrays): y, u_int, sal_act, error, theta1, theta2 (values
        of the single words), cycles, the running overflow / underflow / FIX-saturation counts
        and adc_saturated. ``bound``: the
        loop stops at the first tick whose y or u is beyond [-bound, bound] or non-finite (arrays
        end there). None if a reference or ADC value stops being finite: the step path raises on
        it, so the caller runs that path."""
        for name, v in (("phi", phi), ("gam", gam), ("y0", y0), ("load", load),
                        ("units_per_volt", units_per_volt)):
            finite(v, name)
        if bound is not None and not bound >= 0:
            raise ValueError(f"bound: expected a number >= 0, got {bound}")
        r = np.ascontiguousarray(r, dtype=float)
        n = r.size
        out: dict[str, np.ndarray] = {
            **{f: np.empty(n) for f in ("y", "error", "theta1", "theta2")},
            **{f: np.empty(n, dtype=np.dtype("long")) for f in (
                "u_int", "sal_act", "cycles", "overflows", "underflows", "fix_saturations",
                "adc_saturated")},
        }
        bad = ffi.new("int *")
        c = {f: ffi.from_buffer(_CTYPE[v.dtype.char], v)
             for f, v in out.items()}
        m = lib.c31_mrac_run(self._m, phi, gam, load, y0, units_per_volt,
                             self.params.adc_scale, ffi.from_buffer("double[]", r), n,
                             math.nan if bound is None else float(bound), c["y"], c["u_int"],
                             c["sal_act"], c["error"], c["theta1"], c["theta2"], c["cycles"],
                             c["overflows"], c["underflows"], c["fix_saturations"],
                             c["adc_saturated"], bad)
        if bad[0]:
            return None
        return {f: v[:m] for f, v in out.items()}

    @property
    def cycles(self) -> int:
        """Cycles of the last sample (instructions + wait states + overhead)."""
        return int(self._m.cycles)

    @property
    def instructions(self) -> int:
        return int(self._m.instructions)

    def utilization(self) -> float:
        """Share of the sample period the last sample used on the chip."""
        return self.cycles * self.params.cycle_s / self.params.period_s

    @property
    def counters(self) -> dict[str, int]:
        m = self._m
        return {"overflow": int(m.n_overflow), "underflow": int(m.n_underflow),
                "fix_saturation": int(m.n_fix_sat), "steps": int(m.steps)}

    @property
    def memory(self) -> dict[str, float]:
        m = self._m
        return {"sal_ant": single_value(m.sal_ant), "amant": single_value(m.amant),
                "bamant": single_value(m.bamant), "error": single_value(m.error),
                "teta1ant": single_value(m.teta1ant), "teta2ant": single_value(m.teta2ant),
                "sal_act": float(m.sal_act), "sal_real": float(m.sal_real), "u": float(m.u)}
