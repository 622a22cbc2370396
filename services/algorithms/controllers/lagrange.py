"""The Lagrange interpolation controller (thesis eq. 2.55), ``Controller``-shaped.

``e_k = r_k - y_k`` and ``u_k = G_c(q) e_k`` with ``u_k`` using ``e_k`` (the loop's delay is in the
plant model, as for the P and PI controllers). The controller is designed once, at construction,
from the experiment's plant model and specification by ``services.algorithms.design.lagrange``
(thesis section 2.3.4.1; derivations in docs/lagrange.md).

Realization: the step runs the realized polynomial ``G_c(q) = G^I(q/μ) = Σ_i g_i μ^i q^-i`` (an FIR
of N = 2L + 1 taps) in direct form, not the recursive filter bank of eq. 2.51. Both are the same
transfer function (the bank's poles are cancelled exactly by its comb); the polynomial has no
modes on or near the unit circle whose rounding errors could drift at μ = 1, and its state is
just the last N - 1 errors. ``filter_bank_output`` in the design module runs the bank, and the
tests check that both agree.

Swapping (services/core/arbiter.py): ``standby_step`` runs the same FIR on the live ``r`` and
``y`` (so the error history is always the live one) but outputs the controller's own ``u``
without any take-over offset. ``adopt`` at a take-over stores ``offset = u_owner - u_own`` from the
tick before, so the first ``u`` continues the previous owner's; the offset then decays by
``e^{-ts/bumpless_tau}`` per tick (``bumpless_tau = 0``: no offset, ``u`` may jump). An FIR has no
integrator that could wind up, so saturation (``u_min``/``u_max``) only clips.

An unstable design (closed-loop pole radius >= 1, thesis Corollary 2.1) raises ValueError unless
``allow_unstable`` is set, so an experiment with one is refused at load.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from services.algorithms.controllers import fir_law
from services.algorithms.design.lagrange import (
    DEFAULT_GAIN_FLOOR,
    LagrangeDesign,
    design_from_params,
)
from services.algorithms.limits import check_limits, clip
from services.algorithms.shapes import ControllerBase, Field

# what the state message carries besides controller/*/state's own fields (docs/topics.md);
# counts are sent as floats
FIELDS: tuple[Field, ...] = (
    Field("e", "num", "V, r - y"), Field("ym", "num", "V, the desired model's output"),
    Field("u_own", "num", "V, the law's u before the handover offset"),
    Field("offset", "num", "V, the decaying handover offset added to u_own"),
    Field("saturated", "num", "1.0 when the limits cut u this step"),
    Field("sat_count", "num", "steps the limits cut u, so far"),
    Field("dc_gain", "num", "V/V, the sum of the law's taps"))

_LISTS = ("plant_num", "plant_den", "desired_num", "desired_den", "omega")


@dataclass(frozen=True, slots=True)
class LagrangeState:
    e_past: tuple[float, ...] = ()  # (e_{k-1}, ..., e_{k-N+1})
    offset: float = 0.0  # take-over offset added to u, decaying
    u_own: float = 0.0  # G_c e of the last tick, without offset or limits
    sat_count: int = 0
    r_past: tuple[float, ...] = ()  # (r_{k-1}, ...) for the desired response
    ym_past: tuple[float, ...] = ()  # (ym_{k-1}, ...)


@dataclass(frozen=True, slots=True)
class LagrangeController(ControllerBase):
    """Parameters as in the experiment file; see docs/lagrange.md for the design method.
    ``with_params`` re-designs; the state (the error history) carries over."""

    PLAIN_PARAMS = True  # params(): lists, absent limits left out (services/algorithms/shapes.py)

    ts: float
    plant_num: Sequence[float]
    plant_den: Sequence[float]
    desired_num: Sequence[float]
    desired_den: Sequence[float]
    omega: Sequence[float]
    plant_delay: int = 0
    desired_delay: int = 0
    mu: float = 1.0
    convention: str = "first-principles"
    gain_floor: float = DEFAULT_GAIN_FLOOR
    allow_unstable: bool = False
    bumpless_tau: float = 1.0  # s, decay time of the take-over offset
    u_min: float | None = None
    u_max: float | None = None
    algorithm: str = "lagrange"
    design: LagrangeDesign = field(init=False, repr=False, compare=False)
    _taps: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _decay: float = field(init=False, repr=False, compare=False)
    _dc: float = field(init=False, repr=False, compare=False)
    _gd: tuple[tuple[float, ...], tuple[float, ...]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in _LISTS:  # TOML and msgpack give lists; store hashable tuples
            v = getattr(self, name)
            if isinstance(v, (list, tuple)):
                object.__setattr__(self, name, tuple(v))
        if not isinstance(self.allow_unstable, bool):
            raise ValueError(f"allow_unstable = {self.allow_unstable!r}: must be true or false")
        decay = fir_law.offset_decay(self.ts, self.bumpless_tau)
        check_limits(self.u_min, self.u_max)
        des = design_from_params(self.ts, self.plant_num, self.plant_den, self.desired_num,
                                 self.desired_den, self.omega, self.plant_delay, self.desired_delay,
                                 self.mu, self.convention, self.gain_floor)
        if not des.stable and not self.allow_unstable:
            raise ValueError(
                f"the design is unstable: closed-loop pole radius {des.max_pole_radius:.4g} >= 1 "
                f"(thesis Corollary 2.1: omega = {list(des.omega)} is too sparse for this plant); "
                f"add design frequencies, or set allow_unstable = true to run it anyway")
        object.__setattr__(self, "design", des)
        object.__setattr__(self, "_taps", tuple(float(g) for g in des.controller_num))
        object.__setattr__(self, "_decay", decay)
        object.__setattr__(self, "_dc", float(sum(self._taps)))
        a0 = float(self.desired_den[0])
        num = (0.0,) * int(self.desired_delay) + tuple(float(b) / a0 for b in self.desired_num)
        object.__setattr__(self, "_gd", (num, tuple(float(a) / a0 for a in self.desired_den[1:])))

    @classmethod
    def from_params(cls, ts: float, params: dict[str, Any]) -> LagrangeController:
        """Build from the experiment's ``ts`` and ``[[controllers]]`` params; missing keys: ValueError."""
        missing = [k for k in _LISTS if k not in params]
        if missing:
            raise ValueError(f"lagrange needs {', '.join(missing)} (plant model, desired closed "
                             f"loop and design frequencies)")
        return cls(ts=ts, **params)

    @property
    def taps(self) -> tuple[float, ...]:
        """The realized ``G_c(q)`` taps ``g_0 .. g_{N-1}`` (ascending powers of q^-1)."""
        return self._taps

    def initial_state(self) -> LagrangeState:
        num, den = self._gd
        return LagrangeState(e_past=(0.0,) * (len(self._taps) - 1), r_past=(0.0,) * len(num),
                             ym_past=(0.0,) * len(den))

    def _step(self, state: LagrangeState, r: float, y: float,
              offset: float) -> tuple[LagrangeState, dict[str, float]]:
        e = r - y
        window = fir_law.error_window(state.e_past, e, len(self._taps))
        u_own = fir_law.fir(self._taps, window)
        v = u_own + offset
        u = clip(v, self.u_min, self.u_max)
        sat = u != v
        ym, r_past, ym_past = fir_law.desired(*self._gd, state.r_past, state.ym_past, r)
        nxt = LagrangeState(window[:-1], offset * self._decay, u_own, state.sat_count + int(sat),
                            r_past, ym_past)
        return nxt, {"u": u, "e": e, "ym": ym, "u_own": u_own, "offset": offset,
                     "saturated": float(sat), "sat_count": float(nxt.sat_count), "dc_gain": self._dc}

    def step(self, state: LagrangeState, r: float, y: float) -> tuple[LagrangeState, dict[str, float]]:
        return self._step(state, r, y, state.offset)

    def standby_step(self, state: LagrangeState, r: float,
                     y: float) -> tuple[LagrangeState, dict[str, float]]:
        """While another controller drives: the FIR runs on the live error, no offset."""
        return self._step(state, r, y, 0.0)

    def adopt(self, state: LagrangeState, owner_out: dict[str, Any]) -> LagrangeState:
        """Take over bumplessly: carry ``u_owner - u_own`` of the tick before as a decaying offset."""
        offset = fir_law.takeover_offset(owner_out, state.u_own, self._decay)
        return state if offset is None else replace(state, offset=offset)

    def static_gain(self) -> float:
        """``G_c(1)`` of the realized controller (``C(0)`` exactly when μ = 1), for ``b*`` (eq. 4.4)."""
        return self._dc

