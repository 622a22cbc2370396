"""``[precomp] arith = "hc11"``: the thesis's 68HC11 program (Appendix A) as the precompensator,
run instruction by instruction by the C kernel (csrc/hc11.c, docs/kernels.md §3).

It has the shape of ``Precompensator`` (``initial_state``, ``step(state, r_ahead, y)``, ``m``,
``lag``, ``gamma``, ``b0``, ``bmin``, ``bmax``, ``with_params``, ``params``) so the service and
``simulate`` run it unchanged. What differs:

- **The chip makes its own reference.** SBRBINV computes ``rf1 = level/ParB`` with a square
  ``level`` of 3 and 4 in 8.8 units, toggling every $0100 samples (3 for samples 0..254, then
  256 samples of 4, 256 of 3, ...). ``r_ahead`` is ignored: this is the thesis's experiment 4.6,
  where "the microcontroller generated the square reference".
- **Units are the converters'.** ``y`` [V] enters as ``ADR1 = adc_word(y, vref)``
  (``floor(256 y/vref)``, saturating to 0..255); SBRADIN makes ``yy = 19 ADR1/256`` (``$13``).
  SBRDAOUT writes ``PORTC = floor(24.25 rf1)`` (``$1840/256``) and the D/A gives
  ``rf [V] = PORTC vref/256`` (the inverse of ``adc_word``: a D/A word read back by the A/D is the
  same word). One ``vref`` for both converters, as on the thesis's board.
- **b̂ in loop units.** With ``y = b* rf`` [V/V], ``yy = (19/256)(256/vref) y`` and
  ``rf = (vref/256)(6208/256) rf1``, so the chip sees ``yy = b*_chip rf1`` with
  ``b*_chip = b* (6208/256)(19/256) = 1.7998 b*``: vref cancels. ``bhat = (ParB/256)/CHIP_GAIN``
  is comparable with the loop's b* (eq. 4.4); ``parb`` is the raw word.
- **Order and timing.** The ISR reads y, computes rf1 with the *old* ParB (SBRBINV), outputs it,
  then adapts ParB with the regressor ``rfm`` = rf1 of 4 samples ago (SBRCorr, so ``m = 4``,
  fixed). The ~1 ms between the A/D read and the D/A write is not modelled: rf_k is the set-point
  of tick k. ``cycles`` are the ISR's E-cycles, ``utilization`` their share of the $F000-tick
  TOC1 period (30.72 ms at E = 2 MHz), whatever ``ts`` the experiment runs at.

The state is a ``bytes`` snapshot of the ``hc11_state`` struct (RAM, CPU, counters), so ``step``
is a pure function and a lockstep run equals ``simulate`` bit for bit. ``initial_state(rf0)``
ignores ``rf0``: the chip starts from its own reset (delay line 0, ParB = ``parb0``), so a live
join has no handover (services/precomp/service.py). ``y`` must be finite (the codec rejects
non-finite samples before they reach a precompensator; ``adc_word`` raises on them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from services.algorithms.shapes import Field, Params
from services.kernels import hc11
from services.kernels._ckernels import ffi, lib

M = 4  # SBRCorr: rf1 -> rf2 -> rf3 -> rf4 -> rfm
# y = b* rf [V/V] reads on the chip as yy = CHIP_GAIN b* rf1 (D/A factor x A/D factor, 8.8)
CHIP_GAIN = (hc11.DA_FACTOR / 256) * (hc11.AD_FACTOR / 256)
LEVELS = (3.0, 4.0)  # SBRBINV's square, 8.8 units (Ban = 0, 1)
HALF_PERIOD = lib.HC11_HALF_PERIOD  # samples per level ($0100)
COUNTERS = ("mult_sat", "div_sat", "clamp_min", "clamp_max", "inc_wrap", "div_zero", "fdiv_ovf")

# what the state message carries besides precomp/*/state's own fields (docs/topics.md)
FIELDS: tuple[Field, ...] = (
    Field("bhat", "num", "V/V, ParB in loop units"), Field("e", "num", "V, the chip's prediction error"),
    Field("b_chip", "num", "ParB/256, the chip's own units"), Field("parb", "int", "the raw ParB word"),
    Field("level", "num", "the chip's square reference, 8.8 units"),
    Field("rf1", "int", "the set-point, 8.8 magnitude with its sign in bit 16"),
    Field("yy", "int", "8.8 magnitude of y"),
    Field("adr1", "int", "the A/D word of y"), Field("portc", "int", "the D/A word of rf"),
    Field("cycles", "int", "the ISR's E-cycles"),
    Field("utilization", "num", "cycles as a share of the TOC1 period"),
    *(Field(c, "int", "times the program's arithmetic did this, so far") for c in COUNTERS),
    Field("adc_saturated", "int", "1 when the A/D saturated this step"))


def check_vref(v: object) -> None:
    """One ``vref`` for both converters (A/D VRH, D/A full scale), a positive number of volts."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
        raise ValueError(f"vref: expected a positive number of volts, got {v!r}")


class ChipFace:
    """The Precompensator face of a 68HC11 program, in the loop's units, from its RAM words
    (``gamma_mag``, ``parb0``): its fixed look-ahead M (SBRCorr) and its gain in V/V."""

    gamma_mag: int
    parb0: int

    @property
    def m(self) -> int:
        return M

    @property
    def lag(self) -> int:
        return M

    @property
    def gamma(self) -> float:
        return self.gamma_mag / 256

    @property
    def b0(self) -> float:
        return self.parb0 / 256 / CHIP_GAIN


@dataclass(frozen=True)
class Hc11PrecompAlgo(ChipFace, Params):
    JOIN_HOLD = False  # it starts from its reset: nothing to hand over
    NOT_PARAMS = ("arith",)

    gamma_mag: int = 0x0019  # |gamma| in 8.8: $19/256 = 0.0977 (the listing's "0.1")
    parb0: int = 0x0100  # ParB at reset: 1.0 in chip units
    vref: float = 5.0  # A/D VRH and D/A full scale [V]
    arith: str = "hc11"

    def __post_init__(self) -> None:
        g = self.gamma_mag
        # 0 < gamma < 2 as for the float precompensator (eq. 4.15), gamma = gamma_mag/256
        if isinstance(g, bool) or not isinstance(g, int) or not 0 < g < 0x200:
            raise ValueError(f"gamma_mag: expected a whole number in 1..511 (gamma = gamma_mag/256 "
                             f"in (0, 2)), got {g!r}")
        p = self.parb0
        if isinstance(p, bool) or not isinstance(p, int) or not hc11.PARB_MIN <= p <= hc11.PARB_MAX:
            raise ValueError(f"parb0: expected a whole number in {hc11.PARB_MIN}..{hc11.PARB_MAX} "
                             f"(the SBRADAPTA clamps, 8.8), got {p!r}")
        check_vref(self.vref)

    # --- the Precompensator face, in the loop's units (V/V): ChipFace's, and the clamps ----
    @property
    def bmin(self) -> float:
        return hc11.PARB_MIN / 256 / CHIP_GAIN

    @property
    def bmax(self) -> float:
        return hc11.PARB_MAX / 256 / CHIP_GAIN

    @property
    def period_s(self) -> float:
        return hc11.PERIOD_TICKS / hc11.E_CLOCK_HZ

    def _chip(self) -> hc11.Hc11Precomp:
        return hc11.Hc11Precomp(gamma_mag=self.gamma_mag, parb0=self.parb0)

    def initial_state(self, rf0: float = 0.0) -> bytes:
        """The chip after reset; ``rf0`` is ignored (the delay line starts at 0)."""
        return self._chip().snapshot()

    def step(self, state: bytes, r_ahead: float, y: float) -> tuple[bytes, dict[str, Any]]:
        """One TOC1 interrupt on ``y`` [V]; ``r_ahead`` is ignored (the chip's own square)."""
        s = ffi.new("hc11_state *")
        ffi.memmove(s, state, len(state))
        rfm = hc11.value(lib.hc11_get3(s, lib.HC11_RFM))
        b_old = lib.hc11_get16(s, lib.HC11_PARB) / 256
        # gamma lives in the chip's RAM; rewriting it each sample (a monitor write, no cycles)
        # lets a config change of gamma_mag reach a running chip. parb0 only acts at reset.
        lib.hc11_put3(s, lib.HC11_GAMMA, hc11.pack(True, self.gamma_mag))
        adr1, adc_sat = hc11.adc_word(y, self.vref)
        cycles = int(lib.hc11_step(s, adr1))
        parb = int(lib.hc11_get16(s, lib.HC11_PARB))
        yy = int(lib.hc11_get16(s, lib.HC11_YY))
        c = s.cnt
        level = LEVELS[s.ram[lib.HC11_BAN] & 1]  # the level SBRBINV used this sample
        out: dict[str, Any] = {
            "rf": int(s.portc) * self.vref / 256,  # the D/A's volts
            "bhat": parb / 256 / CHIP_GAIN,  # V/V of the loop, comparable with b* (eq. 4.4)
            "b_chip": parb / 256,
            "parb": parb,
            "rf1": int(lib.hc11_get3(s, lib.HC11_RF1)),  # packed (sign << 16) | 8.8
            "yy": yy,  # 8.8 magnitude word
            "portc": int(s.portc),
            "adr1": adr1,
            "level": level,
            # identification error of this sample (old ParB), in volts of y
            "e": (rfm * b_old - yy / 256) * self.vref / hc11.AD_FACTOR,
            "cycles": cycles,
            "utilization": cycles / hc11.PERIOD_TICKS,
            "adc_saturated": int(adc_sat),
            **{k: int(getattr(c, k)) for k in COUNTERS},
        }
        return bytes(ffi.buffer(s)), out


