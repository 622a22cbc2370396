"""``[precomp] arith = "tracking_hc11"``: the tracking precompensator (precomp/tracking.py,
centred, fixed pole) as a 68HC11 program in the Appendix A style, run instruction by instruction
by the C kernel (csrc/hc11.c, ``hc11t_*``; docs/precomp.md "Tracking on the 68HC11").

The same chip, arithmetic and converters as ``arith = "hc11"`` (hc11_precomp.py): 3-byte 8.8
sign-magnitude numbers, SBRMULT, IDIV + FDIV, ``yy = 19 ADR/256`` from an 8-bit A/D, ``PORTC =
floor(24.25 rf1)`` into an 8-bit D/A, one ``vref`` for both, so ``b_chip = CHIP_GAIN b`` [V/V].
What differs from the static chip program:

- **It follows the loop's reference.** The A/D scans two channels: y on AN0 (``ADR1``), the
  reference ``r_{t+m}`` read ahead on AN1 (``ADR2``), both scaled by ``$13`` (SBRADIN, SBRRADIN).
- **The tracking model, centred, pole fixed** (what experiments/tracking_thermal.toml runs:
  ``gamma_a = 0``, ``center`` on). Per sample, in the float one's order::

      x    = a x + (1 - a) rfm                      SBRFILT   (rfm = rf1 of m = 4 samples ago)
      dx   = x - x0,  yhat = y0 + b dx,  e = yhat - yy
      b   <- clip(b + gamma dx e/(1 + dx^2))         SBRADAPTT (gamma = $80:gamma_mag < 0)
      x0   = lam x0 + (1 - lam) x,  y0 = lam y0 + (1 - lam) yy              SBROPER
      rf1  = x0 + ((rr - a rprev) KInv - y0)/b,  rprev = rr                  SBRINV

  ``a = a_mag/256``, ``1 - a = ($100 - a_mag)/256`` (unit DC gain exactly), ``KInv`` = 8.8 of
  ``1/(1 - a)`` rounded, ``lam = lam_mag/256``. An rf1 < 0 gives the D/A 0 (counted).
- **Words, not floats, as parameters**: ``gamma_mag``, ``parb0``, ``parb_min``, ``parb_max``,
  ``a_mag``, ``lam_mag`` are the RAM's 8.8 words; ``b0``, ``bmin``, ``bmax`` (V/V) derive.
- **Period**: TOC1 with the prescaler at 16 (``TMSK2``), ``Periodo = ts 2 MHz/16`` ticks (0.25 s
  = $7A12); ``utilization`` is the ISR's E-cycles over ``ts x 2 MHz`` (the $F000-tick period of
  the static program when ``ts`` is not given).

The state is a ``bytes`` snapshot of ``hc11t_state`` so ``step`` is pure. ``initial_state(rf0)``
preloads RAM as a monitor would (delay line, x, x0 = rf0's D/A word in chip units, y0 = b0 x0,
rprev = rf0's A/D reading): from rest (rf0 = 0) it is the chip's reset. No hold on a live join
(``JOIN_HOLD = False``, as the static chip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from services.algorithms.chips.hc11_precomp import CHIP_GAIN, COUNTERS, ChipFace, check_vref
from services.algorithms.shapes import Field, Params
from services.kernels import hc11
from services.kernels._ckernels import ffi, lib

OWN_COUNTERS = ("add_sat", "rf_neg")
PARB_LIMIT = 0x4000  # ParB's clamps test bit 15 of ParB - bound: keep the bounds far below $8000
TOC1_PRESCALE = 16

FIELDS: tuple[Field, ...] = (
    Field("bhat", "num", "V/V, ParB in loop units"), Field("ahat", "num", "the fixed pole a_mag/256"),
    Field("yhat", "num", "V, the model's y: y0 + b dx"), Field("e", "num", "V, yhat - y"),
    Field("regressor", "num", "V, x: rf of m samples ago through the pole"),
    Field("b_chip", "num", "ParB/256, the chip's own units"), Field("parb", "int", "the raw ParB word"),
    Field("rf1", "int", "the set-point, 8.8 magnitude with its sign in bit 16"),
    Field("yy", "int", "8.8 magnitude of y"), Field("rr", "int", "8.8 magnitude of r_{t+m}"),
    Field("adr1", "int", "the A/D word of y"), Field("adr2", "int", "the A/D word of r_{t+m}"),
    Field("portc", "int", "the D/A word of rf"), Field("cycles", "int", "the ISR's E-cycles"),
    Field("utilization", "num", "cycles as a share of the sample period"),
    *(Field(c, "int", "times the program's arithmetic did this, so far")
      for c in COUNTERS + OWN_COUNTERS),
    Field("adc_saturated", "int", "1 when an A/D channel saturated this step"))


def kinv_word(a_mag: int) -> int:
    """8.8 of 1/(1 - a_mag/256), rounded to nearest (what an assembler's constant would hold)."""
    return round(65536 / (256 - a_mag))


def _word(name: str, v: object, lo: int, hi: int, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{name}: expected a whole number in {lo}..{hi} ({what}), got {v!r}")
    return v


def rf_word(rf_volts: float, vref: float) -> int:
    """The smallest 8.8 rf1 whose D/A word (SBRDAOUT) is that of ``rf_volts``: a monitor's preload."""
    w = min(max(math.floor(float(rf_volts) * 256 / vref), 0), 255)
    return -(-w * 65536 // hc11.DA_FACTOR)


@dataclass(frozen=True)
class Hc11TrackingAlgo(ChipFace, Params):
    JOIN_HOLD = False  # a monitor preloads it at a live join: no held estimates
    NOT_PARAMS = ("arith", "ts")

    gamma_mag: int = 0x0019  # gamma = 25/256 = 0.0977 (tracking_thermal's 0.1)
    parb0: int = 0x01CC  # 460/256 = 1.797 chip = 0.998 V/V (b0 = 1.0)
    parb_min: int = 0x002E  # 0.180 chip = 0.0998 V/V (bmin = 0.1)
    parb_max: int = 0x0399  # 3.598 chip = 1.999 V/V (bmax = 2.0)
    a_mag: int = 0x00B3  # a = 179/256 = 0.699 (a0 = 0.7)
    lam_mag: int = 0x00E6  # lam = 230/256 = 0.898 (center = 0.9)
    vref: float = 10.24  # A/D VRH and D/A full scale [V]: rf reaches 10.2 V on tracking_thermal
    ts: float = 0.0  # the loop's period (the builder's), for utilization only
    arith: str = "tracking_hc11"

    def __post_init__(self) -> None:
        _word("gamma_mag", self.gamma_mag, 1, 511, "gamma = gamma_mag/256 in (0, 2)")
        _word("parb_min", self.parb_min, 1, PARB_LIMIT - 1, "ParB's lower clamp, 8.8, > 0")
        _word("parb_max", self.parb_max, self.parb_min + 1, PARB_LIMIT,
              "ParB's upper clamp, 8.8, above parb_min")
        _word("parb0", self.parb0, self.parb_min, self.parb_max, "ParB at reset, inside the clamps")
        _word("a_mag", self.a_mag, 0, 255, "the fixed pole a = a_mag/256 in [0, 1)")
        _word("lam_mag", self.lam_mag, 1, 255,
              "the operating point's pole lam = lam_mag/256 in (0, 1): the centred model")
        check_vref(self.vref)
        t = self.ts
        if isinstance(t, bool) or not isinstance(t, int | float) or not (math.isfinite(t) and t >= 0):
            raise ValueError(f"ts: expected a period >= 0 s, got {t!r}")

    # --- the Precompensator face, in the loop's units (V/V): ChipFace's, and the clamps ----
    @property
    def bmin(self) -> float:
        return self.parb_min / 256 / CHIP_GAIN

    @property
    def bmax(self) -> float:
        return self.parb_max / 256 / CHIP_GAIN

    @property
    def kinv(self) -> int:
        return kinv_word(self.a_mag)

    @property
    def period_ecycles(self) -> int:
        """E-cycles per sample: ts at 2 MHz, or the static program's $F000 without a ts."""
        return round(self.ts * hc11.E_CLOCK_HZ) if self.ts > 0 else hc11.PERIOD_TICKS

    @property
    def toc1_ticks(self) -> int:
        """``Periodo`` with the TOC1 prescaler at 16 (must fit 16 bits: ts <= 0.524 s)."""
        return round(self.period_ecycles / TOC1_PRESCALE)

    @property
    def period_s(self) -> float:
        return self.period_ecycles / hc11.E_CLOCK_HZ

    def reset_state(self) -> Any:
        t = ffi.new("hc11t_state *")
        lib.hc11t_init(t, self.gamma_mag, self.parb0, self.parb_min, self.parb_max, self.a_mag,
                       self.kinv, self.lam_mag)
        return t

    def initial_state(self, rf0: float = 0.0) -> bytes:
        t = self.reset_state()
        if rf0:
            s = ffi.addressof(t.cpu)
            x = rf_word(rf0, self.vref)
            for addr in (lib.HC11_RF1, lib.HC11_RF2, lib.HC11_RF3, lib.HC11_RF4, lib.HC11_RFM,
                         lib.HC11T_X, lib.HC11T_X0):
                lib.hc11_put3(s, addr, x)
            lib.hc11_put3(s, lib.HC11T_Y0, min(self.parb0 * x // 256, 0xFFFF))
            lib.hc11_put16(s, lib.HC11T_RPREV, hc11.adc_word(rf0, self.vref)[0] * hc11.AD_FACTOR)
        return bytes(ffi.buffer(t))

    def step(self, state: bytes, r_ahead: float, y: float) -> tuple[bytes, dict[str, Any]]:
        """One TOC1 interrupt on ``y`` [V] and ``r_ahead`` = r_{t+m} [V]."""
        t = ffi.new("hc11t_state *")
        ffi.memmove(t, state, len(state))
        s = ffi.addressof(t.cpu)
        # gamma in RAM, rewritten each sample (a monitor write, no cycles): a config change of
        # gamma_mag reaches a running chip, as with the static program
        lib.hc11_put3(s, lib.HC11_GAMMA, hc11.pack(True, self.gamma_mag))
        adr1, sat1 = hc11.adc_word(y, self.vref)
        adr2, sat2 = hc11.adc_word(r_ahead, self.vref)
        cycles = int(lib.hc11t_step(t, adr1, adr2))
        parb = int(lib.hc11_get16(s, lib.HC11_PARB))
        volts_y = self.vref / hc11.AD_FACTOR  # yy units -> V of y
        volts_rf = hc11.DA_FACTOR / 256 * self.vref / 256  # rf1 units -> V of rf
        c = t.cpu.cnt
        out: dict[str, Any] = {
            "rf": int(t.cpu.portc) * self.vref / 256,
            "bhat": parb / 256 / CHIP_GAIN,
            "ahat": self.a_mag / 256,
            "yhat": hc11.value(lib.hc11_get3(s, lib.HC11T_YHAT)) * volts_y,
            "e": hc11.value(lib.hc11_get3(s, lib.HC11T_ERR)) * volts_y,
            "regressor": hc11.value(lib.hc11_get3(s, lib.HC11T_X)) * volts_rf,
            "b_chip": parb / 256,
            "parb": parb,
            "rf1": int(lib.hc11_get3(s, lib.HC11_RF1)),
            "yy": int(lib.hc11_get16(s, lib.HC11_YY)),
            "rr": int(lib.hc11_get16(s, lib.HC11T_RR)),
            "adr1": adr1,
            "adr2": adr2,
            "portc": int(t.cpu.portc),
            "cycles": cycles,
            "utilization": cycles / self.period_ecycles,
            **{k: int(getattr(c, k)) for k in COUNTERS},
            **{k: int(getattr(t, k)) for k in OWN_COUNTERS},
            "adc_saturated": int(sat1 or sat2),
        }
        return bytes(ffi.buffer(t)), out
