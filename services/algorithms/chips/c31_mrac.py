"""``algorithm = "mrac"``, ``arith = "c31"``: the paper's TMS320C31 listing (Figs. 7, 9a, 9b) as
a controller on the bus, run instruction by instruction by the C kernel (csrc/c31_mrac.c).

Units: the DSP worked in integers. ``units_per_volt`` (default 10000, so the listing's
``ent = 10000`` is a 1 V reference) converts: ``ent = r * units_per_volt``; the ADC word is
``round(y * units_per_volt / adc_scale)`` (so ``fix(word * adc_scale)`` is y in DSP units);
``u [V] = u_int / units_per_volt``. The listing's constants are the printed ones (a model of
time constant 1.0 s and DC gain 1.0 at T = 100 µs, docs/kernels.md), so this path is meant for
``ts = 1e-4``; the cycle count of each sample is published with the share of ``ts`` it uses on
a TMS320C31-50.

The state is a snapshot of the emulated data memory and registers (bytes), so the step stays a
pure function and a lockstep run equals ``simulate`` bit for bit on this path too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from services.algorithms.chips.c31_mrac_f64 import INT32, ListingConstants
from services.algorithms.controllers.mrac import FIELDS as MRAC_FIELDS
from services.algorithms.shapes import Field
from services.kernels import c31
from services.kernels._ckernels import ffi, lib

# what the state message carries besides controller/*/state's own fields (docs/topics.md)
FIELDS: tuple[Field, ...] = (
    *(f for f in MRAC_FIELDS if f.name != "clamps"),
    Field("u_int", "int", "the D/A word the listing wrote"),
    Field("cycles", "int", "the step's C31 cycles"),
    Field("utilization", "num", "cycles as a share of ts"),
    Field("overflows", "int", "float overflows, so far"),
    Field("underflows", "int", "float underflows, so far"),
    Field("fix_saturations", "int", "float-to-int conversions saturated, so far"),
    Field("adc_saturated", "int", "1 when the A/D saturated this step"))


@dataclass(frozen=True)
class C31MracController(ListingConstants):
    data_wait: int = 0
    prog_wait: int = 0
    overhead: int = 0
    cycle_s: float = c31.C31_50_CYCLE_S
    algorithm: str = "mrac"
    arith: str = "c31"

    def __post_init__(self) -> None:
        if self.units_per_volt <= 0:
            raise ValueError(f"units_per_volt: expected a positive number, got {self.units_per_volt}")
        self.kernel()  # validates the constants (finite) once

    def kernel(self) -> c31.C31Mrac:
        return c31.C31Mrac(c31.C31MracParams(
            gama=self.gama, ent=self.units_per_volt, const1=self.const1, const2=self.const2,
            cam1=self.cam1, cam2=self.cam2, adc_scale=self.adc_scale, data_wait=self.data_wait,
            prog_wait=self.prog_wait, overhead=self.overhead, cycle_s=self.cycle_s,
            period_s=self.ts))

    def initial_state(self) -> bytes:
        return self.kernel().snapshot()

    def step(self, state: bytes, r: float, y: float) -> tuple[bytes, dict[str, Any]]:
        m = ffi.new("c31_mrac *")
        ffi.memmove(m, state, len(state))
        m.ent = c31.to_single(r * self.units_per_volt, nearest=True)[0]
        word = self.adc_word(y)
        adc_sat = word in INT32  # at a bound of the 32-bit word: the ADC saturated
        cycles = lib.c31_mrac_step(m, word)
        k = self.units_per_volt
        out = {
            "u": m.u / k,
            "theta1": c31.single_value(m.teta1ant),
            "theta2": c31.single_value(m.teta2ant),
            "ym": m.sal_act / k,
            "e": c31.single_value(m.error) / k,
            "u_int": int(m.u),
            "cycles": int(cycles),
            "utilization": cycles * self.cycle_s / self.ts,
            "overflows": int(m.n_overflow),
            "underflows": int(m.n_underflow),
            "fix_saturations": int(m.n_fix_sat),
            "adc_saturated": int(adc_sat),
        }
        return bytes(ffi.buffer(m)), out


