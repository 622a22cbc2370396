"""A precompensator joining and leaving a running loop, as pure functions (docs/precomp.md).

Joining live, the precompensator starts from the loop's own set-point (``rf0 = r``) and holds
b̂ = b0 until the controller's state says it used rf (``rf_used``, services/precomp/service.py):
the controller notices it some ticks late, and an rf it never used must not have moved b̂
(``Precompensator.hold_step``). Leaving, the controller's set-point goes from the last rf back
to r without a step: the last offset ``rf - r`` ramps to 0 over n ticks (``setpoint``). The
controller service and ``simulate`` both use these.
"""

from __future__ import annotations

from dataclasses import dataclass

RAMP_S = 2.0  # default length of the ramp back to r (``[precomp] ramp``)


@dataclass(frozen=True, slots=True)
class Ramp:
    offset: float = 0.0  # the last rf - r
    left: int = 0  # ticks still ramping


def setpoint(ramp: Ramp, r: float, rf: float | None, n: int) -> tuple[Ramp, float]:
    """The controller's set-point at one tick: ``rf`` when the precompensator sent it, else ``r``
    plus the last offset ramped linearly to 0 over ``n`` ticks."""
    if rf is not None:
        return Ramp(rf - r, n), rf
    if ramp.left:
        left = ramp.left - 1
        return Ramp(ramp.offset, left), r + ramp.offset * left / n
    return ramp, r


def ramp_ticks(ramp_s: float, ts: float) -> int:
    return max(0, round(ramp_s / ts))
