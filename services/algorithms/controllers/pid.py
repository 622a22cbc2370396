"""The thesis's existing controller ``p`` (``u = K e``, eq. 4.18) and a PI, ``Controller``-shaped.

``e = r - y`` at tick k, and ``u_k`` uses ``e_k`` (the loop's delay is the plant's ZOH, not here).

PI: ``u_k = kp e_k + i_k`` with ``i_k = i_{k-1} + ki ts e_k`` (backward rectangle, so the integral
includes the current error). The state stores the integral *term* ``i``, not ``Σ e``, so
changing ``ki`` while running does not bump ``u``. Output limits are optional (``None`` =
unbounded). Anti-windup by clamping: when ``u`` saturates and integrating ``e_k`` would push it
further into the limit, ``i`` is held instead of integrated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.algorithms.limits import check_limits, clip
from services.algorithms.shapes import ControllerBase, Field

# what the state messages carry besides controller/*/state's own fields (docs/topics.md)
_E = Field("e", "num", "V, r - y")
_SAT = (Field("saturated", "int", "1 when the limits cut u this step"),
        Field("sat_count", "int", "steps the limits cut u, so far"))
P_FIELDS: tuple[Field, ...] = (_E, *_SAT, Field("dc_gain", "num", "V/V, the closed loop's static gain"))
PI_FIELDS: tuple[Field, ...] = (_E, Field("i", "num", "V, the integral term"), *_SAT)


@dataclass(frozen=True, slots=True)
class PState:
    sat_count: int = 0


@dataclass(frozen=True, slots=True)
class PController(ControllerBase):
    ts: float
    kp: float = 1.0
    u_min: float | None = None
    u_max: float | None = None
    algorithm: str = "p"

    def __post_init__(self) -> None:
        if not math.isfinite(self.kp):
            raise ValueError(f"kp must be finite, got {self.kp!r}")
        check_limits(self.u_min, self.u_max)

    def initial_state(self) -> PState:
        return PState()

    def step(self, state: PState, r: float, y: float) -> tuple[PState, dict[str, float]]:
        e = r - y
        v = self.kp * e
        u = clip(v, self.u_min, self.u_max)
        sat = u != v
        nxt = PState(state.sat_count + int(sat))
        # dc_gain lets a log compute the loop's static gain b* = G(1)K/(1 + G(1)K) (eq. 4.4)
        return nxt, {"u": u, "e": e, "saturated": int(sat), "sat_count": nxt.sat_count,
                     "dc_gain": self.kp}

    def static_gain(self) -> float:
        """``G_c(1)``, for ``b*`` (eq. 4.4)."""
        return self.kp




@dataclass(frozen=True, slots=True)
class PiState:
    i: float = 0.0  # integral term ki ts Σ e, already in units of u
    sat_count: int = 0


@dataclass(frozen=True, slots=True)
class PiController(ControllerBase):
    ts: float
    kp: float = 1.0
    ki: float = 1.0
    i0: float = 0.0
    u_min: float | None = None
    u_max: float | None = None
    algorithm: str = "pi"

    def __post_init__(self) -> None:
        if not self.ts > 0.0:
            raise ValueError(f"ts must be > 0, got {self.ts!r}")
        for name in ("kp", "ki", "i0"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        check_limits(self.u_min, self.u_max)

    def initial_state(self) -> PiState:
        return PiState(i=self.i0)

    def step(self, state: PiState, r: float, y: float) -> tuple[PiState, dict[str, float]]:
        e = r - y
        di = self.ki * self.ts * e
        v = self.kp * e + state.i + di
        u = clip(v, self.u_min, self.u_max)
        sat = u != v
        # clamping: integrate only if it does not drive u deeper into the limit it sits on
        winding = (v > u and di > 0.0) or (v < u and di < 0.0)
        i = state.i if winding else state.i + di
        if winding:
            u = clip(self.kp * e + i, self.u_min, self.u_max)
        nxt = PiState(i=i, sat_count=state.sat_count + int(sat))
        return nxt, {"u": u, "e": e, "i": i, "saturated": int(sat), "sat_count": nxt.sat_count}

    def static_gain(self) -> float:
        """``G_c(1)``: infinite with integral action (then ``b* = 1``)."""
        return math.inf if self.ki != 0.0 else self.kp


