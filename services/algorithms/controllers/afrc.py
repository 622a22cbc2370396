"""Adaptive frequency-response compensator (thesis section 3.3.2), ``Controller``-shaped.

Every sample (section 3.3.2, steps 1-3):

1. identify: the frequency-response identifier of section 3.2 (eqs. 3.21-3.24, 3.5;
   services/algorithms/identification/frequency.py) takes the pair ``(u_{k-1}, y_{k-1})``. A pair
   needs ``u_t``, which is computed only after ``y_t`` arrives, so the identifier runs one sample
   behind the loop (``y_k`` enters at tick k + 1);
2. clamp ``A(k)``, ``B(k)`` to the a-priori bounds (eqs. 3.29, 3.30); ``B(0) = 0``;
3. redesign the Lagrange controller of chapter II (``design_lagrange``, thesis section 2.3.4.1:
   ``C + jD = G_o/(A + jB)``, eqs. 2.34, 2.37, the realized FIR) and control, ``u_k = G_c(q) e_k``.

The design takes the response at Ω only; it is run on the nominal structure through the
identified points, ``G_pts(q) = q^-n B̂(q^-1)/A_nom(q^-1)`` with the nominal denominator and delay
(``plant_den``, ``plant_delay``) and ``B̂`` the N-tap Lagrange interpolant (Proposition 2.1) of
``z_k^n A_nom(z_k) (A(k) + jB(k))``, so ``G_pts(z_k) = A(k) + jB(k)`` exactly and the controller is
the one chapter II designs for those points. The closed loop's stability (Corollary 2.1) needs a
whole plant model, which the identifier does not give; ``stability_model`` says which one:

* ``"nominal"`` (default): the nominal plant scaled to the identified static gain,
  ``(A(0)/G_nom(1)) G_nom``. Band 0 is the one band the loop's input always excites; the closed-loop
  input of the thesis's experiments (section 3.4) has hardly any energy at the other bands, whose
  estimates wander (docs/afrc.md);
* ``"identified"``: ``G_pts`` itself (certainty equivalence through all points). On the PT326 runs
  it calls almost every redesign unstable, while applying them keeps the real loop stable.

A redesign that is unstable on that model, or infeasible (``|A + jB|`` below ``gain_floor``:
``C + jD`` would be huge), is not applied: the last stable controller stays and
``unstable_count`` / ``infeasible_count`` count the samples at which that happened. The initial
estimates are the nominal plant's response at Ω (eq. 2.17), so the loop starts as the fixed
Lagrange controller of the same nominal model; zero estimates would make ``C + jD = G_o/0`` (no
initial controller at all).

Swapping (services/core/arbiter.py). In standby the applied u is the owner's, which this
controller does not see (only ``adopt`` gets the owner's last outputs): so in standby the
identifier keeps filtering the live y but pushes its own u marked "not applied" and does not
update; the estimates and the controller are frozen, the FIR runs on the live error. ``adopt``
records the owner's u of the tick before as applied and carries ``u_owner - u_own`` as a decaying
offset (as the Lagrange controller does); updates resume once the identifier's regressor window
(N + 1 inputs) holds only applied inputs. The same holds at the start of a run: the plant is at
an unknown steady state, so the first N + 1 samples only fill the windows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from services.algorithms.controllers import fir_law
from services.algorithms.controllers.lagrange import FIELDS as LAGRANGE_FIELDS
from services.algorithms.design.lagrange import (
    DEFAULT_GAIN_FLOOR,
    DiscreteTF,
    LagrangeDesign,
    closed_loop,
    design_lagrange,
)
from services.algorithms.identification.frequency import (
    ROBUST_OPTIONS,
    FrequencyIdentifier,
    IdentifierState,
    interpolation_taps,
)
from services.algorithms.limits import check_limits, clip
from services.algorithms.shapes import ControllerBase, Field

# what the state message carries besides controller/*/state's own fields (docs/topics.md):
# Lagrange's, then the adaptation's; "{k}" is one field per band k = 0..L; counts are floats
FIELDS: tuple[Field, ...] = (
    *LAGRANGE_FIELDS,
    Field("pole_radius", "num", "the redesigned loop's largest pole modulus"),
    Field("clamped", "num", "estimate components at their bounds this step (eq. 3.30)"),
    Field("clamp_hits", "num", "bound hits summed over steps and components, so far"),
    Field("unstable_count", "num", "steps whose redesign was unstable and not applied, so far"),
    Field("infeasible_count", "num", "steps whose redesign was refused, so far"),
    Field("identified", "num", "1.0 when the identifier updated this step"),
    Field("A{k}", "num", "Re of the plant's response at omega[k], clamped, as designed with"),
    Field("B{k}", "num", "Im of the plant's response at omega[k], clamped, as designed with"),
    Field("Af{k}", "num", "Re at omega[k], the identifier's own (eq. 3.30)"),
    Field("Bf{k}", "num", "Im at omega[k], the identifier's own (eq. 3.30)"),
    Field("c{k}", "num", "the identifier's cosine coefficient ζ at omega[k]"),
    Field("d{k}", "num", "the identifier's sine coefficient ζ at omega[k]"))

_LISTS = ("plant_num", "plant_den", "desired_num", "desired_den", "omega")
_BOUNDS = ("A_min", "A_max", "B_min", "B_max")
_ROBUST_LISTS = ("gamma", "dead_zone", "excitation_min", "excitation_share", "normalization",
                 "m0", "bandpass", "probe_amplitude")
OK, UNSTABLE, INFEASIBLE = 0, 1, 2  # verdicts of a redesign
STABILITY_MODELS = ("nominal", "identified")


@dataclass(frozen=True, slots=True)
class AfrcState:
    ident: IdentifierState
    pend: tuple[float, float, bool] | None  # (u_{k-1}, y_{k-1}, u applied?) for the identifier
    taps: tuple[float, ...]  # the applied controller G_c(q)
    radius: float  # its closed-loop pole radius on the check model
    tried: tuple[float, ...]  # clamped (A_0..A_L, B_0..B_L) of the last redesign attempt
    verdict: int  # of that attempt: OK, UNSTABLE or INFEASIBLE
    key: tuple  # the design parameters ``taps`` were made with (a change forces a redesign)
    ident_key: tuple  # (ts, omega, mu) of the identifier's filters (a change restarts it)
    e_past: tuple[float, ...] = ()  # (e_{k-1}, ..., e_{k-N+1})
    offset: float = 0.0  # take-over offset added to u, decaying
    u_own: float = 0.0  # G_c e of the last tick, without offset or limits
    sat_count: int = 0
    clamp_hits: int = 0  # bound hits summed over samples and components (eq. 3.30)
    unstable_count: int = 0  # samples whose redesign was unstable and not applied
    infeasible_count: int = 0  # samples whose redesign was refused (|A + jB| < gain_floor, ...)
    r_past: tuple[float, ...] = ()
    ym_past: tuple[float, ...] = ()
    tick: int = 0  # samples stepped, the probing sines' time base


def _bound_list(v: Any, name: str, n: int, what: str) -> tuple[float, ...] | None:
    if v is None:
        return None
    if isinstance(v, (str, bytes)) or not isinstance(v, (list, tuple, np.ndarray)):
        raise ValueError(f"{name} = {v!r}: must be a list of {n} numbers ({what})")
    if len(v) != n:
        raise ValueError(f"{name} has {len(v)} values but needs {n} ({what})")
    out = []
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
            raise ValueError(f"{name}[{i}] = {x!r}: must be a number")
        if not math.isfinite(float(x)):
            raise ValueError(f"{name}[{i}] = {x!r}: must be finite (leave the list out for no bound)")
        out.append(float(x))
    return tuple(out)


@dataclass(frozen=True, slots=True)
class AfrcController(ControllerBase):
    """Parameters as in the experiment file; docs/afrc.md has the method and the defaults.

    ``plant_*``: the nominal model (initial estimates and the check model's structure);
    ``desired_*``, ``omega``, ``mu``, ``gain_floor``: the chapter II design; ``gamma``: γ(k), one
    number or one per band; ``A_min``/``A_max`` (L + 1 values, k = 0..L) and ``B_min``/``B_max``
    (L values, k = 1..L; B(0) = 0): the a-priori bounds of eq. 3.29, each pair optional.
    ``dead_zone``, ``noise_std``, ``leakage``, ``leak_to``, ``excitation_window``, ``excitation_min``,
    ``excitation_share``, ``normalization``, ``m0``, ``prefilter``, ``bandpass``, ``lag0``: the
    identifier's robust options (thesis ch. V; FrequencyIdentifier, docs/afrc.md), all off by default;
    ``probe_amplitude``: V of a sine at each ``omega[k]``, k >= 1 (one number or L), added to u
    while active (0: none).
    ``with_params`` re-validates; the state carries over (other bands restart the estimates).
    """

    PLAIN_PARAMS = True  # params(): lists, absent bounds left out (services/algorithms/shapes.py)

    ts: float
    plant_num: Sequence[float]
    plant_den: Sequence[float]
    desired_num: Sequence[float]
    desired_den: Sequence[float]
    omega: Sequence[float]
    plant_delay: int = 0
    desired_delay: int = 0
    gamma: float | Sequence[float] = 0.1
    A_min: Sequence[float] | None = None
    A_max: Sequence[float] | None = None
    B_min: Sequence[float] | None = None
    B_max: Sequence[float] | None = None
    mu: float = 1.0
    gain_floor: float = DEFAULT_GAIN_FLOOR
    stability_model: str = "nominal"  # what a redesign's stability is checked on (module docstring)
    bumpless_tau: float = 1.0  # s, decay time of the take-over offset
    u_min: float | None = None
    u_max: float | None = None
    # robust identification (thesis ch. V; identification/frequency.py, docs/afrc.md), off by default
    dead_zone: float | Sequence[float] = 0.0
    noise_std: float = 0.0
    leakage: float = 0.0
    leak_to: str = "initial"
    excitation_window: int = 0
    excitation_min: float | Sequence[float] = 0.0
    excitation_share: float | Sequence[float] = 0.0
    normalization: float | Sequence[float] = 0.0
    m0: float | Sequence[float] = 1.0
    prefilter: float = 0.0
    bandpass: float | Sequence[float] = 0.0  # ρ: band k's regression through a resonator at ω_k
    lag0: int = 0  # δ samples: band 0's regressor H_0 u_{t-δ} (frequency.py)
    probe_amplitude: float | Sequence[float] = 0.0  # V, a sine at each omega[k], k >= 1, added to u
    algorithm: str = "afrc"
    identifier: FrequencyIdentifier = field(init=False, repr=False, compare=False)
    initial_design: LagrangeDesign = field(init=False, repr=False, compare=False)
    _desired: DiscreteTF = field(init=False, repr=False, compare=False)
    _nominal: DiscreteTF = field(init=False, repr=False, compare=False)
    _initial_radius: float = field(init=False, repr=False, compare=False)
    _lo: np.ndarray = field(init=False, repr=False, compare=False)
    _hi: np.ndarray = field(init=False, repr=False, compare=False)
    _shift: np.ndarray = field(init=False, repr=False, compare=False)  # z_k^n A_nom(z_k)
    _key: tuple = field(init=False, repr=False, compare=False)
    _ident_key: tuple = field(init=False, repr=False, compare=False)
    _decay: float = field(init=False, repr=False, compare=False)
    _gd: tuple[tuple[float, ...], tuple[float, ...]] = field(init=False, repr=False, compare=False)
    _probe: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in (*_LISTS, *_BOUNDS, *_ROBUST_LISTS):  # TOML and msgpack give lists; store tuples
            v = getattr(self, name)
            if isinstance(v, list):
                object.__setattr__(self, name, tuple(v))
        if self.stability_model not in STABILITY_MODELS:
            raise ValueError(f"stability_model = {self.stability_model!r}: must be one of "
                             f"{', '.join(STABILITY_MODELS)}")
        decay = fir_law.offset_decay(self.ts, self.bumpless_tau)
        check_limits(self.u_min, self.u_max)
        ident = FrequencyIdentifier(self.ts, self.omega, self.gamma, self.mu,
                                    **{n: getattr(self, n) for n in ROBUST_OPTIONS})
        n_b = ident.n_bands
        probe = _bound_list(self.probe_amplitude if isinstance(self.probe_amplitude, tuple)
                            else (self.probe_amplitude,) * (n_b - 1), "probe_amplitude", n_b - 1,
                            "one amplitude in V per band k = 1..L, or one number for all")
        if any(a < 0 for a in probe):
            raise ValueError(f"probe_amplitude = {self.probe_amplitude!r}: amplitudes must be >= 0 V")
        object.__setattr__(self, "_probe", np.array(probe))
        nominal = DiscreteTF(self.plant_num, self.plant_den, self.plant_delay, "plant")
        if len(nominal.den) > 1 and float(np.max(np.abs(np.roots(nominal.den)))) >= 1.0:
            raise ValueError(f"plant_den = {list(nominal.den)}: the nominal plant must be asymptotically "
                             f"stable (thesis eq. 3.1: the identifier assumes a stable plant)")
        desired = DiscreteTF(self.desired_num, self.desired_den, self.desired_delay, "desired")
        g0 = nominal.response(ident.filters.theta)
        g0[0] = g0[0].real
        lo, hi = self._bounds(n_b, g0)
        th = ident.filters.theta
        zk = np.exp(1j * th)
        shift = zk ** nominal.delay * np.polyval(np.asarray(nominal.den)[::-1], 1.0 / zk)
        for name, v in (("identifier", ident), ("_desired", desired), ("_nominal", nominal),
                        ("_lo", lo), ("_hi", hi), ("_shift", shift)):
            object.__setattr__(self, name, v)
        des, radius = self.redesign(np.concatenate([g0.real, g0.imag]))
        if not radius < 1.0:
            raise ValueError(
                f"the initial design (on the nominal plant) is unstable: closed-loop pole radius "
                f"{radius:.4g} >= 1 (thesis Corollary 2.1: omega = {list(des.omega)} is "
                f"too sparse for this plant); add design frequencies or change the specification")
        object.__setattr__(self, "initial_design", des)
        object.__setattr__(self, "_initial_radius", radius)
        object.__setattr__(self, "_ident_key", (float(self.ts), ident.filters.omega, ident.filters.mu))
        object.__setattr__(self, "_key", (*self._ident_key, nominal.den, nominal.delay, desired.num,
                                          desired.den, desired.delay, float(self.gain_floor),
                                          nominal.num, self.stability_model))
        object.__setattr__(self, "_decay", decay)
        a0 = float(desired.den[0])
        num = (0.0,) * desired.delay + tuple(b / a0 for b in desired.num)
        object.__setattr__(self, "_gd", (num, tuple(a / a0 for a in desired.den[1:])))

    def _bounds(self, n_b: int, g0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 3.29's bounds as arrays over (A_0..A_L, B_0..B_L); B(0) is pinned to 0."""
        L = n_b - 1
        lists = {}
        for name in _BOUNDS:
            n, what = (n_b, "k = 0..L") if name[0] == "A" else (L, "k = 1..L; B(0) = 0 needs none")
            lists[name] = _bound_list(getattr(self, name), name, n, f"one per band {what}")
        lo = np.concatenate([np.full(n_b, -np.inf), [0.0], np.full(L, -np.inf)])
        hi = np.concatenate([np.full(n_b, np.inf), [0.0], np.full(L, np.inf)])
        for name, arr, off in (("A_min", lo, 0), ("A_max", hi, 0), ("B_min", lo, n_b + 1),
                               ("B_max", hi, n_b + 1)):
            if lists[name] is not None:
                arr[off: off + len(lists[name])] = lists[name]
        init = np.concatenate([g0.real, g0.imag])
        for i in range(2 * n_b):
            ab, k = ("A", i) if i < n_b else ("B", i - n_b)
            j = k if ab == "A" else k - 1  # B bounds list bands 1..L
            if lo[i] > hi[i]:
                raise ValueError(f"{ab}_min[{j}] = {lo[i]:g} > {ab}_max[{j}] = {hi[i]:g}: the bounds "
                                 f"of band {k} are empty (thesis eq. 3.29 needs min <= max)")
            if not lo[i] <= init[i] <= hi[i]:
                raise ValueError(f"{ab}({k}) = {init[i]:.6g} of the initial estimate (the nominal plant's "
                                 f"response at omega[{k}], eq. 2.17) is outside [{ab}_min[{j}], "
                                 f"{ab}_max[{j}]] = [{lo[i]:g}, {hi[i]:g}]: the a-priori bounds (eq. "
                                 f"3.29) must contain it")
        return lo, hi

    def redesign(self, ab: np.ndarray) -> tuple[LagrangeDesign, float]:
        """Chapter II's design for the response ``A + jB`` at Ω and its closed-loop pole radius on
        the stability model (module docstring). ValueError when the design is infeasible."""
        n_b = self.identifier.n_bands
        g = ab[:n_b] + 1j * ab[n_b:]
        num = interpolation_taps(g * self._shift, self.identifier.filters)
        # the nominal structure through the points: its response at Ω is exactly A + jB
        model = DiscreteTF(tuple(num.tolist()), self._nominal.den, self._nominal.delay, "plant")
        des = design_lagrange(model, self._desired, self.omega, self.ts, mu=self.mu,
                              gain_floor=self.gain_floor)
        if self.stability_model == "identified":
            return des, des.max_pole_radius
        nom = self._nominal
        scale = ab[0] * sum(nom.den) / sum(nom.num)  # A(0)/G_nom(1)
        if scale == 0.0:  # no loop gain at all: the loop's poles are the plant's
            return des, float(np.max(np.abs(np.roots(nom.den)))) if len(nom.den) > 1 else 0.0
        check = DiscreteTF(tuple(scale * b for b in nom.num), nom.den, nom.delay, "plant")
        _, poles = closed_loop(check, des.controller_num)
        return des, float(np.max(np.abs(poles))) if poles.size else 0.0

    @classmethod
    def from_params(cls, ts: float, params: dict[str, Any]) -> AfrcController:
        """Build from the experiment's ``ts`` and ``[[controllers]]`` params; missing keys: ValueError."""
        missing = [k for k in _LISTS if k not in params]
        if missing:
            raise ValueError(f"afrc needs {', '.join(missing)} (nominal plant model, desired closed "
                             f"loop and design frequencies)")
        return cls(ts=ts, **params)

    @property
    def n_bands(self) -> int:
        return self.identifier.n_bands

    def initial_state(self) -> AfrcState:
        des = self.initial_design
        g0 = des.plant_response
        num, den = self._gd
        return AfrcState(
            ident=self.identifier.initial_state(g0, at_rest=False), pend=None,
            taps=tuple(des.controller_num.tolist()), radius=self._initial_radius,
            tried=tuple(np.concatenate([g0.real, g0.imag]).tolist()), verdict=OK, key=self._key,
            ident_key=self._ident_key,
            e_past=(0.0,) * (des.N - 1), r_past=(0.0,) * len(num), ym_past=(0.0,) * len(den))

    # ---- the sample ----
    def _identify(self, state: AfrcState) -> IdentifierState:
        """Step 1 on the pair of the tick before."""
        ident = state.ident
        if state.ident_key != self._ident_key:
            # re-parametrized with other bands or filters: restart from the nominal response
            ident = self.identifier.initial_state(self.initial_design.plant_response, at_rest=False)
        if state.pend is not None:
            u, y, applied = state.pend
            ident = self.identifier.advance(ident, u, y, applied)
        return ident

    def _adapt(self, state: AfrcState, ident: IdentifierState) -> tuple[AfrcState, np.ndarray, int]:
        """Steps 2 and 3: clamp (eq. 3.30) and, when the clamped estimates changed, redesign; an
        unstable or infeasible design is not applied. Returns the state, the raw estimates and
        the number of clamped components."""
        a, b = self.identifier.response(ident)
        raw = np.concatenate([a, b])
        ab = np.minimum(np.maximum(raw, self._lo), self._hi)
        clamped = int(np.count_nonzero(ab != raw))
        tried = tuple(ab.tolist())
        taps, radius, verdict = state.taps, state.radius, state.verdict
        if tried != state.tried or state.key != self._key:
            try:
                des, rad = self.redesign(ab)
            except ValueError:  # |A + jB| below gain_floor, an ill-posed loop
                verdict = INFEASIBLE
            else:
                verdict = OK if rad < 1.0 else UNSTABLE
                if verdict == OK:
                    taps, radius = tuple(des.controller_num.tolist()), rad
        new = replace(state, ident=ident, ident_key=self._ident_key, taps=taps, radius=radius,
                      tried=tried, verdict=verdict,
                      key=self._key if verdict == OK else state.key,
                      clamp_hits=state.clamp_hits + clamped,
                      unstable_count=state.unstable_count + (verdict == UNSTABLE),
                      infeasible_count=state.infeasible_count + (verdict == INFEASIBLE))
        return new, raw, clamped

    def _step(self, state: AfrcState, r: float, y: float,
              active: bool) -> tuple[AfrcState, dict[str, float]]:
        ident = self._identify(state)
        s, raw, clamped = self._adapt(state, ident)
        e = r - y
        window = fir_law.error_window(s.e_past, e, len(s.taps))
        u_own = fir_law.fir(s.taps, window)
        offset = s.offset if active else 0.0
        probe = self.probe(state.tick) if active else 0.0
        v = u_own + offset
        if probe:
            v += probe
        u = clip(v, self.u_min, self.u_max)
        sat = u != v
        ym, r_past, ym_past = fir_law.desired(*self._gd, s.r_past, s.ym_past, r)
        # the pair the identifier takes next tick: in standby u is not what the plant got
        s = replace(s, pend=(u, float(y), active), e_past=window[:-1], offset=offset * self._decay,
                    u_own=u_own, sat_count=s.sat_count + int(sat), r_past=r_past, ym_past=ym_past,
                    tick=state.tick + 1)
        out: dict[str, float] = {
            "u": u, "e": e, "ym": ym, "u_own": u_own, "offset": offset, "saturated": float(sat),
            "sat_count": float(s.sat_count), "dc_gain": float(sum(s.taps)), "pole_radius": s.radius,
            "clamped": float(clamped), "clamp_hits": float(s.clamp_hits),
            "unstable_count": float(s.unstable_count), "infeasible_count": float(s.infeasible_count),
            "identified": float(ident.updates != state.ident.updates)}
        n_b, ab = self.n_bands, s.tried
        for k in range(n_b):  # the clamped estimates the design used (eq. 3.30)
            out[f"A{k}"], out[f"B{k}"] = ab[k], ab[n_b + k] + 0.0
        for k in range(n_b):  # the identifier's own: A_f(k), B_f(k) of eq. 3.30 and ζ(k)
            out[f"Af{k}"], out[f"Bf{k}"] = float(raw[k]), float(raw[n_b + k]) + 0.0
            out[f"c{k}"], out[f"d{k}"] = ident.c[k], ident.d[k] + 0.0
        return s, out

    def probe(self, tick: int) -> float:
        """The probing excitation at a tick: ``Σ_{k>=1} a_k sin(ω_k Ts tick)`` (V; 0 when off)."""
        if not self._probe.any():
            return 0.0
        th = self.identifier.filters.theta[1:]
        return float(np.dot(self._probe, np.sin(th * tick)))

    def step(self, state: AfrcState, r: float, y: float) -> tuple[AfrcState, dict[str, float]]:
        return self._step(state, r, y, True)

    def standby_step(self, state: AfrcState, r: float, y: float) -> tuple[AfrcState, dict[str, float]]:
        """While another controller drives: estimates frozen (the applied u is unknown), the
        identifier's windows and the FIR run on the live y and error, no offset."""
        return self._step(state, r, y, False)

    def adopt(self, state: AfrcState, owner_out: dict[str, Any]) -> AfrcState:
        """Take over bumplessly: the owner's u of the tick before becomes the identifier's applied
        input for that tick, and ``u_owner - u_own`` a decaying offset."""
        u = owner_out.get("u")
        if isinstance(u, bool) or not isinstance(u, int | float) or not math.isfinite(u):
            return state
        pend = None if state.pend is None else (float(u), state.pend[1], True)
        offset = fir_law.takeover_offset(owner_out, state.u_own, self._decay)
        return replace(state, pend=pend, offset=0.0 if offset is None else offset)

    def estimates(self, state: AfrcState) -> np.ndarray:
        """The identifier's present ``A(k) + jB(k)`` (unclamped)."""
        a, b = self.identifier.response(state.ident)
        return a + 1j * b

