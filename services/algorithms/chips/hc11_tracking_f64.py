"""The 68HC11 tracking program (hc11_tracking.py) transliterated to float64.

Same ISR order, constants (the RAM's words over 256: a, 1 - a, KInv, lam, 1 - lam, gamma, the
clamps), units and converters as ``arith = "tracking_hc11"``: ``ADR = adc_word(., vref)``,
``yy = 19 ADR1/256``, ``rr = 19 ADR2/256``; SBRFILT, SBRADAPTT, SBROPER, SBRINV; ``SDA =
max(rf1, 0)``; SBRCorr (m = 4); ``PORTC = min(floor(24.25 SDA), 255)``, ``rf = PORTC vref/256``.
The A/D and D/A bytes are hardware and stay; only the 8.8 sign-magnitude arithmetic (truncating
products and divisions, saturations, the ``1 + dx^2`` byte wrap, the bit-15 clamp test) becomes
IEEE double, so ``adaptlab compare`` shows what the chip's arithmetic alone changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from services.algorithms.chips.hc11_precomp import CHIP_GAIN, ChipFace, M
from services.algorithms.chips.hc11_tracking import kinv_word, rf_word
from services.algorithms.shapes import Params
from services.kernels import hc11


class TwinState(NamedTuple):
    b: float  # ParB, chip units
    line: tuple[float, ...] = (0.0,) * M  # (rf2, rf3, rf4, rfm): rf1 of 1..4 samples ago
    x: float = 0.0
    x0: float = 0.0
    y0: float = 0.0
    rprev: float = 0.0
    clamps_min: int = 0
    clamps_max: int = 0


@dataclass(frozen=True)
class Hc11TrackingF64(ChipFace, Params):
    JOIN_HOLD = False
    NOT_PARAMS = ("arith", "ts")

    gamma_mag: int = 0x0019
    parb0: int = 0x01CC
    parb_min: int = 0x002E
    parb_max: int = 0x0399
    a_mag: int = 0x00B3
    lam_mag: int = 0x00E6
    vref: float = 10.24
    ts: float = 0.0
    arith: str = "float64-listing"

    def initial_state(self, rf0: float = 0.0) -> TwinState:
        """The chip's reset, or the monitor's preload for ``rf0`` (in the chip's own words)."""
        b = self.parb0 / 256
        if not rf0:
            return TwinState(b=b)
        x = rf_word(rf0, self.vref) / 256
        return TwinState(b, (x,) * M, x, x, b * x,
                         hc11.adc_word(rf0, self.vref)[0] * hc11.AD_FACTOR / 256)

    def step(self, s: TwinState, r_ahead: float, y: float) -> tuple[TwinState, dict[str, Any]]:
        adr1, sat1 = hc11.adc_word(y, self.vref)
        adr2, sat2 = hc11.adc_word(r_ahead, self.vref)
        yy, rr = adr1 * hc11.AD_FACTOR / 256, adr2 * hc11.AD_FACTOR / 256
        a, lam = self.a_mag / 256, self.lam_mag / 256
        a1, lam1 = (256 - self.a_mag) / 256, (256 - self.lam_mag) / 256
        x = a * s.x + a1 * s.line[-1]  # SBRFILT
        dx = x - s.x0  # SBRADAPTT
        yhat = s.y0 + s.b * dx
        e = yhat - yy
        b = s.b - (self.gamma_mag / 256) * dx * e / (1.0 + dx * dx)
        lo, hi = self.parb_min / 256, self.parb_max / 256
        cmin, cmax = s.clamps_min + int(b < lo), s.clamps_max + int(b > hi)
        b = min(max(b, lo), hi)
        x0, y0 = lam * s.x0 + lam1 * x, lam * s.y0 + lam1 * yy  # SBROPER
        rf1 = x0 + ((rr - a * s.rprev) * kinv_word(self.a_mag) / 256 - y0) / b  # SBRINV
        sda = max(rf1, 0.0)
        portc = min(math.floor(sda * hc11.DA_FACTOR / 256), 255)  # SBRDAOUT
        volts_y = self.vref / hc11.AD_FACTOR
        out = {
            "rf": portc * self.vref / 256,
            "bhat": b / CHIP_GAIN,
            "ahat": a,
            "yhat": yhat * volts_y,
            "e": e * volts_y,
            "regressor": x * hc11.DA_FACTOR / 256 * self.vref / 256,
            "b_chip": b,
            "rf1_value": rf1,
            "portc": portc,
            "adr1": adr1,
            "adr2": adr2,
            "adc_saturated": int(sat1 or sat2),
            "clamp_min": cmin,
            "clamp_max": cmax,
        }
        return TwinState(b, (rf1, *s.line[:-1]), x, x0, y0, rr, cmin, cmax), out
