"""The thesis's 68HC11 adaptive precompensator (Appendix A) and its 8.8 sign-magnitude arithmetic,
run in C instruction by instruction with Motorola E-cycle timings.

Numbers are packed like the listing's 3 bytes: ``(sign << 16) | magnitude``, sign 0x00 or 0x80,
magnitude 8.8 (value = magnitude / 256). See docs/kernels.md for the OCR repairs and the tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.kernels._ckernels import ffi, lib

NEG = 0x80
E_CLOCK_HZ = 2e6  # 8 MHz crystal / 4 (MC68HC11 EVB)
PERIOD_TICKS: int = lib.HC11_PERIODO  # $F000 E-cycles between TOC1 interrupts = 30.72 ms
PARB_MIN: int = lib.HC11_PARBMIN
PARB_MAX: int = lib.HC11_PARBMAX
AD_FACTOR: int = lib.HC11_AD_FACTOR
DA_FACTOR: int = lib.HC11_DA_FACTOR

ADDR = {"rf1": lib.HC11_RF1, "rf2": lib.HC11_RF2, "rf3": lib.HC11_RF3, "rf4": lib.HC11_RF4,
        "rfm": lib.HC11_RFM, "gamma": lib.HC11_GAMMA, "aux": lib.HC11_AUX, "AA": lib.HC11_AA,
        "BB": lib.HC11_BB, "SalMult": lib.HC11_SALMULT}
ADDR16 = {"ParB": lib.HC11_PARB, "yy": lib.HC11_YY, "Cont": lib.HC11_CONT, "SDA": lib.HC11_SDA,
          "EAD": lib.HC11_EAD}


def pack(negative: bool, magnitude: int) -> int:
    if not 0 <= magnitude <= 0xFFFF:
        raise ValueError("magnitude is 16 bits")
    return (NEG << 16 if negative else 0) | magnitude


def from_value(x: float) -> tuple[int, bool]:
    """Real -> 3-byte number (magnitude truncated to 8.8), and whether it saturated."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"value must be finite, got {x!r}")
    mag = math.floor(abs(x) * 256)
    return pack(x < 0, min(mag, 0xFFFF)), mag > 0xFFFF


def value(n: int) -> float:
    """3-byte number -> real. Negative zero (0x80, 0) is 0.0."""
    mag = (n & 0xFFFF) / 256
    return -mag if (n >> 16) & 0x80 else mag


def _u16(v: int, what: str) -> int:
    if not 0 <= int(v) <= 0xFFFF:
        raise ValueError(f"{what} is a 16-bit word")
    return int(v)


def _n24(v: int) -> int:
    if not 0 <= int(v) <= 0xFFFFFF:
        raise ValueError("a 3-byte number is 24 bits")
    return int(v)


def mult(a: int, b: int) -> tuple[int, int, bool]:
    """SBRMULT: (product, E-cycles without the caller's JSR, saturated)."""
    cyc = ffi.new("long *")
    sat = ffi.new("int *")
    r = lib.hc11_mult(_n24(a), _n24(b), cyc, sat)
    return int(r), int(cyc[0]), bool(sat[0])


def mult_batch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = np.ascontiguousarray(a, dtype=np.uint32)
    b = np.ascontiguousarray(b, dtype=np.uint32)
    if a.shape != b.shape:
        raise ValueError("operand arrays differ in shape")
    out = np.empty_like(a)
    cyc = np.empty(a.shape, dtype=np.int64 if ffi.sizeof("long") == 8 else np.int32)
    sat = np.empty(a.shape, dtype=np.uint8)
    lib.hc11_mult_batch(ffi.from_buffer("uint32_t[]", a), ffi.from_buffer("uint32_t[]", b),
                        ffi.from_buffer("uint32_t[]", out), ffi.from_buffer("long[]", cyc),
                        ffi.from_buffer("uint8_t[]", sat), a.size)
    return out, cyc, sat.astype(bool)


def idiv(d: int, x: int) -> tuple[int, int, bool]:
    """IDIV: (quotient, remainder, C). Division by zero: quotient 0xFFFF, C set."""
    rem = ffi.new("uint16_t *")
    c = ffi.new("int *")
    q = lib.hc11_idiv(_u16(d, "D"), _u16(x, "X"), rem, c)
    return int(q), int(rem[0]), bool(c[0])


def fdiv(d: int, x: int) -> tuple[int, int, bool, bool]:
    """FDIV: (quotient, remainder, V, C). X <= D or X = 0: quotient 0xFFFF."""
    rem = ffi.new("uint16_t *")
    v = ffi.new("int *")
    c = ffi.new("int *")
    q = lib.hc11_fdiv(_u16(d, "D"), _u16(x, "X"), rem, v, c)
    return int(q), int(rem[0]), bool(v[0]), bool(c[0])


def sm_add(a: int, b: int) -> tuple[int, bool]:
    sat = ffi.new("int *")
    return int(lib.hc11_sm_add(_n24(a), _n24(b), sat)), bool(sat[0])


def sm_sub(a: int, b: int) -> tuple[int, bool]:
    sat = ffi.new("int *")
    return int(lib.hc11_sm_sub(_n24(a), _n24(b), sat)), bool(sat[0])


def adc_word(v: float, vrh: float = 5.0) -> tuple[int, bool]:
    """An 8-bit A/D reading of v volts (0..vrh), saturating like the converter."""
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"A/D input must be finite, got {v!r}")
    w = math.floor(v / vrh * 256)
    return min(max(w, 0), 255), not 0 <= w <= 255


@dataclass(frozen=True, slots=True)
class Hc11Out:
    portc: int  # D/A word written this sample
    rf1: int  # packed 3-byte precompensator output
    parb: int  # 8.8 estimate of the loop's static gain after the update
    yy: int  # 8.8 plant output read this sample
    cycles: int  # E-cycles of the ISR (display excluded)


class Hc11Precomp:
    """The program's RAM and CPU; ``step(adr1)`` is one TOC1 interrupt."""

    def __init__(self, gamma_mag: int = 0x0019, parb0: int = 0x0100, adc_conv_cycles: int = 128,
                 isr_entry_cycles: int = 15, e_clock_hz: float = E_CLOCK_HZ,
                 period_ticks: int = PERIOD_TICKS) -> None:
        self.gamma_mag, self.parb0 = _u16(gamma_mag, "gamma"), _u16(parb0, "ParB")
        self.adc_conv_cycles, self.isr_entry_cycles = int(adc_conv_cycles), int(isr_entry_cycles)
        self.e_clock_hz, self.period_ticks = float(e_clock_hz), int(period_ticks)
        self.reset()

    def reset(self) -> None:
        s = self._s = ffi.new("hc11_state *")
        s.adc_conv_cycles, s.isr_entry_cycles = self.adc_conv_cycles, self.isr_entry_cycles
        lib.hc11_init(s)
        lib.hc11_put3(s, lib.HC11_GAMMA, pack(True, self.gamma_mag))
        lib.hc11_put16(s, lib.HC11_PARB, self.parb0)

    # --- RAM access -------------------------------------------------------------------------
    def get(self, name: str) -> int:
        if name in ADDR:
            return int(lib.hc11_get3(self._s, ADDR[name]))
        if name in ADDR16:
            return int(lib.hc11_get16(self._s, ADDR16[name]))
        if name == "Ban":
            return int(self._s.ram[lib.HC11_BAN])
        raise KeyError(name)

    def set(self, name: str, v: int) -> None:
        if name in ADDR:
            lib.hc11_put3(self._s, ADDR[name], _n24(v))
        elif name in ADDR16:
            lib.hc11_put16(self._s, ADDR16[name], _u16(v, name))
        elif name == "Ban":
            self._s.ram[lib.HC11_BAN] = int(v) & 0xFF
        else:
            raise KeyError(name)

    # --- the program ----------------------------------------------------------------------
    def step(self, adr1: int) -> Hc11Out:
        if not 0 <= int(adr1) <= 255:
            raise ValueError("ADR1 is an 8-bit A/D result")
        cyc = lib.hc11_step(self._s, int(adr1))
        return Hc11Out(portc=int(self._s.portc), rf1=self.get("rf1"), parb=self.get("ParB"),
                       yy=self.get("yy"), cycles=int(cyc))

    def sbrbinv(self) -> int:
        return int(lib.hc11_sbrbinv(self._s))

    def sbradapta(self) -> int:
        return int(lib.hc11_sbradapta(self._s))

    def sbrcorr(self) -> int:
        return int(lib.hc11_sbrcorr(self._s))

    def sbradin(self, adr1: int) -> int:
        if not 0 <= int(adr1) <= 255:
            raise ValueError("ADR1 is an 8-bit A/D result")
        return int(lib.hc11_sbradin(self._s, int(adr1)))

    def sbrdaout(self) -> int:
        out = int(lib.hc11_sbrdaout(self._s))
        return out

    def snapshot(self) -> bytes:
        """A copy of the emulated CPU (the ``hc11_state`` struct: RAM, registers, counters), the
        state a pure step function carries (services/algorithms/chips/hc11_precomp.py)."""
        return bytes(ffi.buffer(self._s))

    @property
    def portc(self) -> int:
        return int(self._s.portc)

    @property
    def parb_value(self) -> float:
        return self.get("ParB") / 256

    @property
    def counters(self) -> dict[str, int]:
        c = self._s.cnt
        return {k: int(getattr(c, k)) for k in ("cycles", "mult_sat", "div_sat", "clamp_min",
                                                   "clamp_max", "inc_wrap", "div_zero", "fdiv_ovf")}

    @property
    def last_cycles(self) -> dict[str, int]:
        """E-cycles of the last sample by routine (each with its JSR) and the whole ISR."""
        s = self._s
        return {"adin": int(s.cyc_adin), "binv": int(s.cyc_binv), "adapta": int(s.cyc_adapta),
                "corr": int(s.cyc_corr), "daout": int(s.cyc_daout), "isr": int(s.cyc_isr)}

    def utilization(self) -> float:
        """Share of the TOC1 period ($F000 E-cycles) the last ISR used (display excluded)."""
        return int(self._s.cyc_isr) / self.period_ticks

    @property
    def period_s(self) -> float:
        return self.period_ticks / self.e_clock_hz

    def state(self) -> dict[str, Any]:
        return {"ParB": self.get("ParB"), "rf1": self.get("rf1"), "rfm": self.get("rfm"),
                "yy": self.get("yy"), "Cont": self.get("Cont"), "Ban": self.get("Ban"),
                "portc": self.portc, **self.counters}
