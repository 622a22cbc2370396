"""The 68HC11 precompensator program (Appendix A) transliterated to float64.

Same ISR order, constants, units and converters as ``arith = "hc11"``
(services/algorithms/chips/hc11_precomp.py): read y (``ADR1 = adc_word(y, vref)``,
``yy = 19 ADR1/256``); SBRBINV with the old b (``rf1 = level/b``, level 3 or 4 toggling every
$0100 samples); SDA = rf1; SBRADAPTA ``b += gamma rfm (yy - rfm b)/(1 + rfm²)`` clamped to
``[$000C, $0200]/256``; SBRCorr (``rfm`` = rf1 of 4 samples ago); SBRDAOUT
``PORTC = min(floor(24.25 rf1), 255)``, ``rf [V] = PORTC vref/256``. The A/D and D/A bytes are
hardware and stay; only the 8.8 sign-magnitude arithmetic (truncating products and divisions,
the dead band, the ``1 + rfm²`` byte wrap, the bit-15 clamp test) is replaced by IEEE double, so
``adaptlab compare`` shows what the chip's arithmetic alone changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from services.algorithms.chips.hc11_precomp import CHIP_GAIN, HALF_PERIOD, LEVELS, ChipFace, M
from services.algorithms.shapes import Params
from services.kernels import hc11


class TwinState(NamedTuple):
    b: float  # ParB, chip units
    line: tuple[float, ...] = (0.0,) * M  # (rf2, rf3, rf4, rfm): rf1 of 1..4 samples ago
    cont: int = 0
    ban: int = 0
    clamps_min: int = 0
    clamps_max: int = 0


@dataclass(frozen=True)
class Hc11PrecompF64(ChipFace, Params):
    JOIN_HOLD = False  # it starts from its reset: nothing to hand over
    NOT_PARAMS = ("arith",)

    gamma_mag: int = 0x0019
    parb0: int = 0x0100
    vref: float = 5.0
    arith: str = "float64-listing"

    def initial_state(self, rf0: float = 0.0) -> TwinState:
        """The chip's reset, in float; ``rf0`` is ignored as on the chip."""
        return TwinState(b=self.parb0 / 256)

    def step(self, s: TwinState, r_ahead: float, y: float) -> tuple[TwinState, dict[str, Any]]:
        adr1, adc_sat = hc11.adc_word(y, self.vref)
        yy = adr1 * hc11.AD_FACTOR / 256  # SBRADIN
        cont, ban = s.cont + 1, s.ban  # SBRBINV: the square's counter, then rf1 with the old b
        if cont == HALF_PERIOD:
            cont, ban = 0, ban ^ 1
        level = LEVELS[ban]
        rf1 = level / s.b
        rfm = s.line[-1]  # SBRADAPTA on rf1 of 4 samples ago
        e = rfm * s.b - yy
        b = s.b - (self.gamma_mag / 256) * rfm * e / (1.0 + rfm * rfm)
        lo, hi = hc11.PARB_MIN / 256, hc11.PARB_MAX / 256
        cmin, cmax = s.clamps_min + int(b < lo), s.clamps_max + int(b > hi)
        b = min(max(b, lo), hi)
        line = (rf1, *s.line[:-1])  # SBRCorr
        portc = min(max(math.floor(rf1 * hc11.DA_FACTOR / 256), 0), 255)  # SBRDAOUT, 8-bit port
        out = {
            "rf": portc * self.vref / 256,
            "bhat": b / CHIP_GAIN,
            "b_chip": b,
            "rf1_value": rf1,
            "yy_value": yy,
            "portc": portc,
            "adr1": adr1,
            "level": level,
            "e": e * self.vref / hc11.AD_FACTOR,
            "adc_saturated": int(adc_sat),
            "clamp_min": cmin,
            "clamp_max": cmax,
        }
        return TwinState(b, line, cont, ban, cmin, cmax), out


