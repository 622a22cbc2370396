"""A tracking precompensator: the static-gain one of thesis ch. IV extended by one pole (ch. V, second item).

The static precompensator (static_gain.py, eqs. 4.7-4.16) models the existing loop by its static
gain only, ``y_t = b* rf_{t-m}`` (eqs. 4.3-4.5), so it corrects plateaus but a moving reference
still meets the loop's lag. Here the loop is modelled by its static gain and one pole::

    y_t = a y_{t-1} + (1 - a) b rf_{t-m}              G(q) = (1 - a) b q^-m / (1 - a q^-1)

Both are identified with the normalized gradient and projection of eqs. 4.10-4.16, each on its
own regressor so that neither waits for the other (a joint gradient on ``[y_{t-1}, rf_{t-m}]``
hardly moves ``a``: the two are nearly collinear under a slow reference)::

    x_t   = â x_{t-1} + (1 - â) rf_{t-m}                 rf through the model's unit-gain pole
    e_t   = b̂ x_t - y_t,   b̂ <- clip(b̂ - γ x_t e_t/(1 + x_t²), bmin, bmax)         (4.8-4.16 on x)
    w_t   = y_{t-1} - b̂ rf_{t-m},   v_t = y_t - b̂ rf_{t-m}          the loop's deviation from rest
    â     <- clip(â - γ_a w_t (â w_t - v_t)/(δ + w_t²), amin, amax)
    rf_t  = (r_{t+m} - â r_{t+m-1}) / ((1 - â) b̂)                   the model's inverse

The set-point is the model inverted on the reference read m samples ahead: were the model exact,
``y_{t+m} - r_{t+m} = a (y_{t+m-1} - r_{t+m-1})``, so y follows any reference with an error that
decays by ``a`` per sample (``|a| < 1`` by the projection), not only the plateaus. At ``â = 0`` this
is the static precompensator exactly (``x = rf_{t-m}``, ``rf = r_{t+m}/b̂``), so with ``a0 = 0`` and
``gamma_a = 0`` it is eqs. 4.7-4.16 bit for bit (tested). In steady state ``rf = r/b̂``; the inverse
is an FIR of the reference, stable for any estimate. ``δ`` (V²) keeps the pole's gradient finite
while the loop is at rest (``w = 0``: no information on the pole, and no update).

**Around the operating point** (``center = λ`` in (0, 1); 0, the default, is all of the above).
A loop with a non-linear static curve (the PT326's heater and thermistor) has no single ``b`` for
a moving reference: ``y/rf`` (the secant, what the model above identifies) changes with the level,
so b̂ must chase it along the reference and lags it. The tangent does not: with the operating
point ``(x°, y°)``, ``x`` and ``y`` through the same unit-gain low-pass ``(1 - λ)/(1 - λ q^-1)``,
the model is ``y - y° = b (x - x°)``, affine, ``y = b x + c`` with ``c = y° - b x°``::

    e_t   = y°_{t-1} + b̂ (x_t - x°_{t-1}) - y_t,  b̂ <- clip(b̂ - γ (x_t - x°) e_t/(1 + (x_t - x°)²))
    x°_t  = λ x°_{t-1} + (1 - λ) x_t,     y°_t = λ y°_{t-1} + (1 - λ) y_t
    rf_t  = x°_t + ((r_{t+m} - â r_{t+m-1})/(1 - â) - y°_t)/b̂

The regressor is the deviation from the operating point, so b̂ converges to the loop's incremental
(small-signal) gain from the reference's own swing, and the inverse is exact for an affine loop
whatever x°, y° are (``y° = b x° + c`` then). Under a constant reference x - x° -> 0 and b̂ holds;
rf's fixed point has ``y = r`` for any b̂ (``rf = rf + (r - y)/b̂``): the operating point is an
integral action, stable around a loop of incremental gain B while ``0 < B/b̂ < 2`` (the feedback
through x° is ``(1 - B/b̂)`` times a unit-gain low-pass and the delay). The pole's update takes
the deviations too (``w, v`` above measured from ``y° + b̂ (rf_{t-m} - x°)``).

Per sample, as §4.3.3: update the estimates first, then rf. The regressor lag is ``max(m, 1)``
(static_gain.py). A non-finite ``e_t`` holds the estimates. Validation (ValueError naming the
field): ``0 < gamma < 2``, ``0 <= gamma_a < 2``, ``delta > 0``; ``bmin < bmax`` with 0 outside (rf
divides by b̂); ``b0`` inside; ``-1 < amin <= a0 <= amax < 1`` (a stable pole); ``m`` whole ``>= 0``;
``0 <= center < 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from services.algorithms.precomp.static_gain import check_gain_params
from services.algorithms.shapes import Field, Params

FIELDS: tuple[Field, ...] = (
    Field("bhat", "num", "V/V, b̂: the loop model's static gain"),
    Field("ahat", "num", "â: the loop model's pole"),
    Field("yhat", "num", "V, the model's y: b̂ x_t, or centred y° + b̂ (x_t - x°)"),
    Field("e", "num", "V, yhat - y"),
    Field("regressor", "num", "V, x_t: the rf of m samples ago through the model's pole"),
    Field("clamped", "int", "1 when â or b̂ was cut at a bound this step"),
    Field("bound", "int", "-1 cut at a lower bound, +1 at an upper one, 0 inside (b̂ first)"),
    Field("clamp_count", "int", "steps an estimate was cut, so far"))


@dataclass(frozen=True, slots=True)
class TrackingState:
    ahat: float
    bhat: float
    rf_past: tuple[float, ...]  # (rf_{t-1}, ..., rf_{t-L}), L = max(m, 1)
    y_prev: float  # y_{t-1}
    r_prev: float  # r_{t+m-1}, the reference the last rf inverted
    x: float  # x_{t-1}, rf_{t-m-1} through the unit-gain pole
    k: int = 0
    clamps: int = 0
    x0: float = 0.0  # x°: the operating point's x (``center`` only)
    y0: float = 0.0  # y°: the operating point's y


def _number(name: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return float(v)


@dataclass(frozen=True, slots=True)
class TrackingPrecompensator(Params):
    JOIN_HOLD = True  # a live join holds the estimates until the controller uses rf
    gamma: float = 0.1
    b0: float = 1.0
    bmin: float = 0.1
    bmax: float = 2.0
    a0: float = 0.0
    amin: float = 0.0
    amax: float = 0.95
    gamma_a: float = 0.1
    delta: float = 0.01
    m: int = 0
    center: float = 0.0

    def __post_init__(self) -> None:
        for name in ("gamma", "b0", "bmin", "bmax", "a0", "amin", "amax", "gamma_a", "delta", "center"):
            _number(name, getattr(self, name))
        check_gain_params(self.gamma, self.b0, self.bmin, self.bmax, self.m)
        if not 0.0 <= self.gamma_a < 2.0:
            raise ValueError(f"gamma_a must be in [0, 2) (0: the pole is not adapted), got "
                             f"{self.gamma_a!r}")
        if not self.delta > 0.0:
            raise ValueError(f"delta must be > 0 V², got {self.delta!r}")
        if not -1.0 < self.amin <= self.amax < 1.0:
            raise ValueError(f"amin, amax must satisfy -1 < amin <= amax < 1 (a stable pole), got "
                             f"amin={self.amin!r}, amax={self.amax!r}")
        if not self.amin <= self.a0 <= self.amax:
            raise ValueError(f"a0 must lie in [amin, amax], got {self.a0!r}")
        if not 0.0 <= self.center < 1.0:
            raise ValueError(f"center must be in [0, 1) (the operating point's low-pass pole; 0: "
                             f"the secant model), got {self.center!r}")

    @property
    def lag(self) -> int:
        """Samples between an rf leaving and its regressor use: ``max(m, 1)``."""
        return max(self.m, 1)

    def initial_state(self, rf0: float = 0.0) -> TrackingState:
        """``rf0``: what the loop was fed before (0 from rest; the raw r if inserted live), taken
        also as the reference before the first sample and, times b0, as y_{-1} (at rest); with
        ``center`` the operating point starts there, ``(rf0, b0 rf0)``."""
        rf0 = float(rf0)
        return TrackingState(float(self.a0), float(self.b0), (rf0,) * self.lag, rf0 * self.b0, rf0,
                             rf0, x0=rf0, y0=rf0 * self.b0)

    def _rf(self, a: float, b: float, r_ahead: float, r_prev: float, x0: float, y0: float) -> float:
        if self.center > 0.0:
            return x0 + ((r_ahead - a * r_prev) / (1.0 - a) - y0) / b
        if a == 0.0:  # the static precompensator's rf = r/b̂, to the bit
            return r_ahead / b
        return (r_ahead - a * r_prev) / ((1.0 - a) * b)

    def _centre(self, state: TrackingState, x: float, y: float) -> tuple[float, float]:
        if self.center == 0.0:
            return 0.0, 0.0
        lam = self.center
        return lam * state.x0 + (1.0 - lam) * x, lam * state.y0 + (1.0 - lam) * y

    def hold_step(self, state: TrackingState, r_ahead: float, y: float) -> tuple[TrackingState, dict]:
        """A step without adaptation (estimates held, as static_gain.py's ``hold_step``; the
        operating point follows the loop)."""
        a, b = state.ahat, state.bhat
        reg = state.rf_past[self.lag - 1]
        x = reg if a == 0.0 else a * state.x + (1.0 - a) * reg
        yhat = state.y0 + b * (x - state.x0) if self.center > 0.0 else b * x
        x0, y0 = self._centre(state, x, float(y))
        rf = self._rf(a, b, r_ahead, state.r_prev, x0, y0)
        nxt = replace(state, rf_past=(rf, *state.rf_past)[: self.lag], y_prev=float(y),
                      r_prev=float(r_ahead), x=x, k=state.k + 1, x0=x0, y0=y0)
        return nxt, self._out(rf, a, b, yhat, y, x, 0, state.clamps)

    def step(self, state: TrackingState, r_ahead: float, y: float) -> tuple[TrackingState, dict]:
        """One sample: ``r_ahead = r_{t+m}``, ``y = y_t`` -> next state, outputs (``rf`` = rf_t)."""
        past = state.rf_past
        if len(past) < self.lag:  # m grew while running: hold the oldest value
            past = past + (past[-1],) * (self.lag - len(past))
        reg = past[self.lag - 1]
        a, b = state.ahat, state.bhat
        x = reg if a == 0.0 else a * state.x + (1.0 - a) * reg
        centred = self.center > 0.0
        dx = x - state.x0 if centred else x  # the regressor: x, or its deviation from x°
        base = state.y0 if centred else 0.0
        yhat = base + b * dx
        e = yhat - y
        if math.isfinite(e):
            b = b - self.gamma * dx * e / (1.0 + dx * dx)
            if self.gamma_a > 0.0:
                ss = base + state.bhat * ((reg - state.x0) if centred else reg)
                w, v = state.y_prev - ss, y - ss
                a = a - self.gamma_a * w * (a * w - v) / (self.delta + w * w)
        bound = -1 if b < self.bmin else (1 if b > self.bmax else 0)
        if bound == 0:
            bound = -1 if a < self.amin else (1 if a > self.amax else 0)
        a, b = min(max(a, self.amin), self.amax), min(max(b, self.bmin), self.bmax)
        x0, y0 = self._centre(state, x, float(y))
        rf = self._rf(a, b, r_ahead, state.r_prev, x0, y0)
        clamps = state.clamps + int(bound != 0)
        nxt = TrackingState(a, b, (rf, *past)[: self.lag], float(y), float(r_ahead), x,
                            state.k + 1, clamps, x0, y0)
        return nxt, self._out(rf, a, b, yhat, y, x, bound, clamps)

    @staticmethod
    def _out(rf: float, a: float, b: float, yhat: float, y: float, reg: float, bound: int,
             clamps: int) -> dict:
        return {"rf": rf, "bhat": b, "ahat": a, "yhat": yhat, "e": yhat - y, "regressor": reg,
                "clamped": int(bound != 0), "bound": bound, "clamp_count": clamps}
