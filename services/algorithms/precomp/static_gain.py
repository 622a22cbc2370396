"""Adaptive static-gain precompensator (thesis ch. IV, eqs. 4.7-4.16; typos resolved in docs/precomp.md).

An existing stable loop behaves at steady state like ``y_t = b* rf_{t-m}`` (4.3-4.5). The
precompensator estimates ``b*`` by normalized gradient and feeds the loop the inverse::

    ŷ_t     = b̂_t rf_{t-m}                                    (4.8)
    e_t     = ŷ_t - y_t                                        (4.10)
    b̂_{t+1} = clip(b̂_t - γ rf_{t-m} e_t/(1 + rf_{t-m}²), bmin, bmax)   (4.11, 4.16)
    rf_t    = r_{t+m} / b̂_{t+1}                               (4.7, printed ``r_{t,m}``)

Per sample: update b̂ first, then rf (the algorithm of §4.3.3). ``step`` takes ``r_{t+m}`` (the
reference read ``m`` samples ahead) and ``y_t``; the regressor is the rf that entered the loop
``m`` samples ago, kept in a delay line. ``m = 0`` means no look-ahead; since ``y_t`` is measured
before ``rf_t`` exists, the regressor is then ``rf_{t-1}`` (a sampled loop never answers in the
same sample), i.e. the regressor lag is ``max(m, 1)``.

Zero reference (no excitation): ``rf = 0``, so once the zeros reach the end of the delay line the
regressor is 0 and the update term is exactly 0: b̂ freezes at its last value (it does not drift
and does not chase ``y``, whatever the identification error). A non-finite ``e_t`` also holds b̂.

Validation (``ValueError`` naming the field): ``0 < gamma < 2``, ``b0 != 0``, ``bmin < bmax``
with 0 outside ``[bmin, bmax]`` (rf divides by b̂), ``bmin <= b0 <= bmax``, ``m`` whole ``>= 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from services.algorithms.shapes import Field, Params

# what the state message carries besides precomp/*/state's own fields (docs/topics.md)
FIELDS: tuple[Field, ...] = (
    Field("bhat", "num", "V/V, the estimate b̂ of the loop's static gain"),
    Field("yhat", "num", "V, b̂ times the regressor"), Field("e", "num", "V, yhat - y"),
    Field("regressor", "num", "V, the rf of m samples ago"),
    Field("clamped", "int", "1 when b̂ was cut at a bound this step"),
    Field("bound", "int", "-1 cut at bmin, +1 at bmax, 0 inside"),
    Field("clamp_count", "int", "steps b̂ was cut, so far"))


@dataclass(frozen=True, slots=True)
class PrecompState:
    bhat: float  # b̂_t, updated at the next step
    rf_past: tuple[float, ...]  # (rf_{t-1}, ..., rf_{t-L}), L = max(m, 1)
    k: int = 0  # samples done
    clamps: int = 0  # updates the bounds cut


def check_gain_params(gamma: float, b0: float, bmin: float, bmax: float, m: int) -> None:
    """The b̂ estimator's parameters (eqs. 4.7-4.16), shared by every precompensator that has
    one; ValueError naming the field."""
    if not 0.0 < gamma < 2.0:
        raise ValueError(f"gamma must be in (0, 2), got {gamma!r}")
    if not math.isfinite(b0) or b0 == 0.0:
        raise ValueError(f"b0 must be finite and non-zero, got {b0!r}")
    if not (math.isfinite(bmin) and math.isfinite(bmax) and bmin < bmax):
        raise ValueError(f"bmin must be < bmax, got bmin={bmin!r}, bmax={bmax!r}")
    if bmin <= 0.0 <= bmax:
        raise ValueError(f"bmin..bmax must not contain 0 (rf = r/b̂), got [{bmin!r}, {bmax!r}]")
    if not bmin <= b0 <= bmax:
        raise ValueError(f"b0 must lie in [bmin, bmax], got {b0!r}")
    if isinstance(m, bool) or not isinstance(m, int) or m < 0:
        raise ValueError(f"m must be a whole number of samples >= 0, got {m!r}")


@dataclass(frozen=True, slots=True)
class Precompensator(Params):
    JOIN_HOLD = True  # a live join holds the estimates until the controller uses rf
    gamma: float = 0.1
    b0: float = 1.0
    bmin: float = 0.1
    bmax: float = 2.0
    m: int = 0

    def __post_init__(self) -> None:
        check_gain_params(self.gamma, self.b0, self.bmin, self.bmax, self.m)

    @property
    def lag(self) -> int:
        """Samples between an rf leaving and its regressor use: ``max(m, 1)``."""
        return max(self.m, 1)

    def initial_state(self, rf0: float = 0.0) -> PrecompState:
        """``rf0``: what the loop was fed before (0 from rest; the raw r if inserted live)."""
        return PrecompState(bhat=float(self.b0), rf_past=(float(rf0),) * self.lag)

    def hold_step(self, state: PrecompState, r_ahead: float, y: float) -> tuple[PrecompState, dict]:
        """A step without adaptation (b̂ held; services/algorithms/precomp/transitions.py): rf =
        r_{t+m}/b̂, the same outputs as ``step``."""
        reg = state.rf_past[self.lag - 1]
        yhat = state.bhat * reg
        rf = r_ahead / state.bhat
        nxt = replace(state, rf_past=(rf, *state.rf_past)[: self.lag], k=state.k + 1)
        return nxt, {"rf": rf, "bhat": state.bhat, "yhat": yhat, "e": yhat - y, "regressor": reg,
                     "clamped": 0, "bound": 0, "clamp_count": state.clamps}

    def step(self, state: PrecompState, r_ahead: float, y: float) -> tuple[PrecompState, dict]:
        """One sample: ``r_ahead = r_{t+m}``, ``y = y_t`` -> next state, outputs (``rf`` = rf_t)."""
        past = state.rf_past
        if len(past) < self.lag:  # m grew while running: hold the oldest value
            past = past + (past[-1],) * (self.lag - len(past))
        reg = past[self.lag - 1]
        yhat = state.bhat * reg
        e = yhat - y
        b = state.bhat
        if math.isfinite(e):
            b = state.bhat - self.gamma * reg * e / (1.0 + reg * reg)
        bound = -1 if b < self.bmin else (1 if b > self.bmax else 0)
        b = min(max(b, self.bmin), self.bmax)
        rf = r_ahead / b
        nxt = PrecompState(
            bhat=b,
            rf_past=((rf, *past))[: self.lag],
            k=state.k + 1,
            clamps=state.clamps + int(bound != 0),
        )
        out = {
            "rf": rf,
            "bhat": b,  # b̂_{t+1}, the estimate rf_t was computed with
            "yhat": yhat,
            "e": e,
            "regressor": reg,
            "clamped": int(bound != 0),
            "bound": bound,  # -1 cut at bmin, +1 at bmax, 0 inside
            "clamp_count": nxt.clamps,
        }
        return nxt, out
