"""The paper's C31 MRAC listing (Figs. 7, 9a, 9b) transliterated to float64.

Same constants, same units, same operation order, same FIX (floor) to integers as the DSP
program; only the arithmetic differs (IEEE double instead of the C3x's truncating 32/40-bit
floats). ``adaptlab compare`` runs it next to ``arith = "c31"`` so the difference it shows is the
chip's arithmetic alone, not the printed constants (those differ from the exact design in
services/algorithms/controllers/mrac.py, which ``compare`` shows separately).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from services.algorithms.shapes import ControllerBase
from services.kernels.c31 import C31MracParams

INT32 = (-(2**31), 2**31 - 1)


class ListingState(NamedTuple):
    sal_ant: float = 0.0  # model output (float)
    amant: float = 0.0  # FTam2: filtered y
    bamant: float = 0.0  # FTam1: filtered ent
    teta1: float = 0.0
    teta2: float = 0.0


def _fix(x: float) -> int:
    """FIX: floor to a 32-bit integer, saturating (as the C3x does)."""
    return int(min(max(math.floor(x), INT32[0]), INT32[1]))


# The printed constants have one home, the kernel's C31MracParams (services/kernels/c31.py)
_PRINTED = C31MracParams()


@dataclass(frozen=True)
class ListingConstants(ControllerBase):
    """What the paper's DSP program holds in its data memory (printed values), and our units."""

    ts: float
    gama: float = _PRINTED.gama
    units_per_volt: float = _PRINTED.ent  # the listing's reference ent = 10000 is 1 V
    const1: float = _PRINTED.const1
    const2: float = _PRINTED.const2
    cam1: float = _PRINTED.cam1
    cam2: float = _PRINTED.cam2
    adc_scale: float = _PRINTED.adc_scale

    def adc_word(self, y: float) -> int:
        """The ADC word whose scaled FIX is y in DSP units, saturated to 32 bits."""
        return min(max(round(y * self.units_per_volt / self.adc_scale), INT32[0]), INT32[1])


@dataclass(frozen=True)
class MracListingF64(ListingConstants):
    algorithm: str = "mrac"
    arith: str = "float64-listing"

    def initial_state(self) -> ListingState:
        return ListingState()

    def step(self, s: ListingState, r: float, y: float) -> tuple[ListingState, dict[str, Any]]:
        ent = r * self.units_per_volt
        word = self.adc_word(y)
        # Fig. 7: the reference model
        sal_ant = self.const2 * s.sal_ant + self.const1 * ent
        sal_act = _fix(sal_ant)
        # Fig. 9a: y, error, FTam2 and θ2
        sal_real = _fix(float(word) * self.adc_scale)
        y_f = float(sal_real)
        error = float(sal_real - sal_act)
        amant = self.cam2 * s.amant + self.cam1 * y_f
        teta2 = amant * error * self.gama + s.teta2
        # Fig. 9b: FTam1, θ1 and u
        bamant = self.cam2 * s.bamant + self.cam1 * ent
        teta1 = -(bamant * error * self.gama) + s.teta1
        u = _fix(teta1 * ent - teta2 * y_f)
        k = self.units_per_volt
        out = {"u": u / k, "theta1": teta1, "theta2": teta2, "ym": sal_act / k, "e": error / k,
               "u_int": u}
        return ListingState(sal_ant, amant, bamant, teta1, teta2), out


