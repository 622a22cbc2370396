"""MIT-rule model-reference adaptive control of a first-order plant (paper eqs. 9, 14-17).

Continuous design: plant ``b/(s+a)``, model ``b_m/(s+a_m)``, law ``u = θ1 uc - θ2 y``,
``dθ1/dt = -γ (a_m/(p+a_m) uc) e`` and ``dθ2/dt = +γ (a_m/(p+a_m) y) e`` (the sign of eq. 15 is a
typo: eq. 17 and the DSP listing agree on +γ). Discretized exactly at the loop's sample time:
the model and both sensitivity filters are zero-order-hold first-order sections, the θ
integrators are forward Euler.

Timing follows the sampled loop: at tick k the plant has already integrated ``u_{k-1}``, so the
model output ``y_m[k]`` (compared to ``y[k]``) is built from ``uc`` up to ``k-1``, and so are the
sensitivities. With that alignment the discrete perfect-following parameters are exact (see
``discrete_ideal``), not just O(T) close.

The normalized MIT rule divides the update by ``α + φᵀφ`` with ``φ = (F1, F2)``, which removes
the paper's dependence of the right γ on the reference amplitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from services.algorithms.discretize import zoh_first_order
from services.algorithms.shapes import ControllerBase, Field

# what the state message carries besides controller/*/state's own fields (docs/topics.md)
FIELDS: tuple[Field, ...] = (
    Field("theta1", "num", "feedforward gain θ1 (V/V)"), Field("theta2", "num", "feedback gain θ2 (V/V)"),
    Field("ym", "num", "V, the reference model's output"), Field("e", "num", "V, y - ym"),
    Field("clamps", "int", "times a θ was projected onto its bounds, so far"))


@dataclass(frozen=True, slots=True)
class MracParams(ControllerBase):
    """The MRAC's parameters, and the controller itself (the shape of services/algorithms/shapes.py):
    its methods are the module's functions below, which keep the paper's notation."""

    ts: float
    am: float = 1.0 / 1.4
    bm: float = 1.01
    gamma: float = 1.0
    normalized: bool = False
    alpha: float = 1.0
    theta1_0: float = 0.0
    theta2_0: float = 0.0
    theta1_bounds: tuple[float, float] = (-math.inf, math.inf)
    theta2_bounds: tuple[float, float] = (-math.inf, math.inf)
    # derived (exact ZOH of am/(s+am) and bm/(s+am))
    p: float = field(init=False)
    km: float = field(init=False)
    g: float = field(init=False)

    algorithm = "mrac"

    def __post_init__(self) -> None:
        for name in ("ts", "am", "bm", "gamma", "alpha", "theta1_0", "theta2_0"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        if self.ts <= 0 or self.am <= 0:
            raise ValueError(f"{'ts' if self.ts <= 0 else 'am'}: expected a positive number "
                             f"(am > 0: a stable reference model), got {min(self.ts, self.am)!r}")
        if self.gamma < 0:
            raise ValueError(f"gamma: expected >= 0 (the MIT rule's adaptation gain; 0 freezes "
                             f"θ), got {self.gamma!r}")
        if self.normalized and self.alpha <= 0:
            raise ValueError(f"alpha: expected > 0 (the normalized rule divides by alpha + φᵀφ), "
                             f"got {self.alpha!r}")
        for name in ("theta1_bounds", "theta2_bounds"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"{name}: expected [low, high] with low <= high, got [{lo}, {hi}]")
        p, g = zoh_first_order(self.am, self.am, self.ts)
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "g", g)
        object.__setattr__(self, "km", zoh_first_order(self.am, self.bm, self.ts)[1])

    def initial_state(self) -> MracState:
        return initial_state(self)

    def step(self, state: MracState, r: float, y: float) -> tuple[MracState, dict]:
        return step(self, state, r, y)

    def standby_step(self, state: MracState, r: float, y: float) -> tuple[MracState, dict]:
        return step(self, state, r, y, adapt=False)

    def adopt(self, state: MracState, owner_out: dict[str, Any]) -> MracState:
        if "theta1" in owner_out and "theta2" in owner_out:
            return adopt(state, owner_out["theta1"], owner_out["theta2"])
        return state

    def with_params(self, **changes: Any) -> MracParams:
        return replace(self, **bounds_as_tuples(changes))


def bounds_as_tuples(d: dict[str, Any]) -> dict[str, Any]:
    """TOML and msgpack give lists; bounds are stored as tuples, and ±inf where unbounded (None)."""
    out = {}
    for k, v in d.items():
        if k.endswith("_bounds"):
            lo, hi = v
            v = (-math.inf if lo is None else float(lo), math.inf if hi is None else float(hi))
        out[k] = v
    return out


@dataclass(frozen=True, slots=True)
class MracState:
    theta1: float
    theta2: float
    ym: float = 0.0  # model output at the current tick
    f1: float = 0.0  # a_m/(p+a_m) uc at the current tick
    f2: float = 0.0  # a_m/(p+a_m) y at the current tick
    clamps: int = 0  # how often projection bit


def initial_state(params: MracParams) -> MracState:
    return MracState(theta1=params.theta1_0, theta2=params.theta2_0)


def _clip(x: float, bounds: tuple[float, float]) -> tuple[float, bool]:
    lo, hi = bounds
    if x < lo:
        return lo, True
    if x > hi:
        return hi, True
    return x, False


def step(params: MracParams, s: MracState, uc: float, y: float,
         adapt: bool = True) -> tuple[MracState, dict]:
    """One sample: returns the next state and the outputs for tick k (``u`` and the internals).

    ``adapt=False`` is standby: the model and the sensitivity filters follow the live signals
    (they do not depend on θ), θ stays. Adapting while another controller drives would wind θ
    up: the MIT rule would keep pushing on an error its own u does not act on.
    """
    e = y - s.ym
    if not adapt:
        scale = 0.0
    elif params.normalized:
        scale = params.gamma * params.ts / (params.alpha + s.f1 * s.f1 + s.f2 * s.f2)
    else:
        scale = params.gamma * params.ts
    theta1, c1 = _clip(s.theta1 - scale * s.f1 * e, params.theta1_bounds)
    theta2, c2 = _clip(s.theta2 + scale * s.f2 * e, params.theta2_bounds)
    u = theta1 * uc - theta2 * y
    nxt = MracState(
        theta1=theta1,
        theta2=theta2,
        ym=params.p * s.ym + params.km * uc,
        f1=params.p * s.f1 + params.g * uc,
        f2=params.p * s.f2 + params.g * y,
        clamps=s.clamps + int(c1) + int(c2),
    )
    out = {"u": u, "theta1": theta1, "theta2": theta2, "ym": s.ym, "e": e, "clamps": nxt.clamps}
    return nxt, out


def continuous_ideal(a: float, b: float, am: float, bm: float) -> tuple[float, float]:
    """Perfect-following parameters of the continuous design: (b_m/b, (a_m - a)/b)."""
    return bm / b, (am - a) / b


def discrete_ideal(a: float, b: float, params: MracParams) -> tuple[float, float]:
    """Parameters that make the ZOH-sampled loop equal the sampled model exactly.

    Plant ``y+ = φ y + Γ u``; with ``u = θ1 uc - θ2 y`` the loop is ``y+ = (φ - Γθ2) y + Γθ1 uc``,
    equal to ``y_m+ = p y_m + k_m uc`` when ``θ1 = k_m/Γ`` and ``θ2 = (φ - p)/Γ``.
    """
    phi, gam = zoh_first_order(a, b, params.ts)
    return params.km / gam, (phi - params.p) / gam


def adopt(s: MracState, theta1: float, theta2: float) -> MracState:
    """Take over another MRAC's parameters at a handover, so u does not jump."""
    return MracState(theta1=theta1, theta2=theta2, ym=s.ym, f1=s.f1, f2=s.f2, clamps=s.clamps)
