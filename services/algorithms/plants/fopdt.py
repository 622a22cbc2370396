"""First order plus dead time ``G(s) = K e^{-τ s}/(T s + 1)`` (thesis eq. 2.56), exact ZOH sampling.

Continuous model ``T dy/dt = -y + K u(t - τ) + K load``. Split the dead time as
``τ = d Ts + θ`` with ``d`` whole samples and ``0 <= θ < Ts`` (modified z-transform). Over one
sample ``[k Ts, (k+1) Ts)`` the delayed, zero-order-held input is ``u_{k-d-1}`` for the first
``θ`` seconds and ``u_{k-d}`` for the remaining ``Ts - θ``. Integrating the lag exactly over the
two pieces, with ``φ = e^{-Ts/T}``::

    y_{k+1} = φ y_k + b1 u_{k-d} + b2 u_{k-d-1} + K (1 - φ) load
    b1 = K (1 - e^{-(Ts-θ)/T})                  (the input for the last Ts - θ seconds)
    b2 = K (e^{-(Ts-θ)/T} - e^{-Ts/T})          (the input for the first θ seconds)

``b1 + b2 = K (1 - φ)``, the delay-free ZOH gain; ``θ = 0`` gives ``b2 = 0``, a whole-sample delay.
The sampled transfer function is ``(b1 z + b2) z^{-d-1}/(z - φ)``.

State: ``y`` and the delay line ``(u_{k-1}, ..., u_{k-d-1})`` of inputs already sent. The gain
acts after the dead time and ``load`` (an input disturbance) is not delayed, so a change of ``K``,
``T`` or ``load`` through ``with_params`` keeps the state and is felt from the next sample on; a
change of ``tau`` re-pads or trims the delay line with its oldest value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.algorithms.shapes import Field, Params

# what plant/truth carries besides its own fields (docs/topics.md)
FIELDS: tuple[Field, ...] = (
    Field("K", "num", "V/V, the static gain"), Field("T", "num", "s, the time constant"),
    Field("tau", "num", "s, the dead time"), Field("load", "num", "V, the output disturbance"),
    Field("static_gain", "num", "V/V, K"))


def split_delay(tau: float, ts: float) -> tuple[int, float]:
    """``τ = d Ts + θ`` with whole ``d`` and ``0 <= θ < Ts``; snaps float noise (0.3/0.1 -> 3)."""
    n = tau / ts
    if abs(n - round(n)) < 1e-9:
        return round(n), 0.0
    d = math.floor(n)
    return d, (n - d) * ts


def fopdt_coefficients(
    K: float, T: float, tau: float, ts: float
) -> tuple[float, float, float, int]:
    """``(φ, b1, b2, d)`` of the exact ZOH of ``K e^{-τ s}/(T s + 1)`` (module docstring)."""
    d, theta = split_delay(tau, ts)
    phi = math.exp(-ts / T)
    b1 = -K * math.expm1(-(ts - theta) / T)
    b2 = K * (math.exp(-(ts - theta) / T) - phi)
    return phi, b1, b2, d


@dataclass(frozen=True, slots=True)
class FopdtState:
    y: float = 0.0
    u_past: tuple[float, ...] = ()  # (u_{k-1}, ..., u_{k-d-1})


@dataclass(frozen=True, slots=True)
class FopdtPlant(Params):
    ts: float
    K: float = 1.0
    T: float = 1.0
    tau: float = 0.0
    y0: float = 0.0
    u0: float = 0.0  # input held before t = 0 (fills the delay line)
    load: float = 0.0
    noise_std: float = 0.0
    seed: int = 0
    kind: str = "fopdt"
    _phi: float = field(init=False, repr=False, compare=False)
    _b1: float = field(init=False, repr=False, compare=False)
    _b2: float = field(init=False, repr=False, compare=False)
    _d: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("ts", "T"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not self.tau >= 0.0:
            raise ValueError(f"tau must be >= 0, got {self.tau!r}")
        if not self.noise_std >= 0.0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std!r}")
        phi, b1, b2, d = fopdt_coefficients(self.K, self.T, self.tau, self.ts)
        object.__setattr__(self, "_phi", phi)
        object.__setattr__(self, "_b1", b1)
        object.__setattr__(self, "_b2", b2)
        object.__setattr__(self, "_d", d)

    @property
    def delay_samples(self) -> int:
        return self._d

    def coefficients(self) -> tuple[float, float, float, int]:
        return self._phi, self._b1, self._b2, self._d

    @property
    def input_range(self) -> tuple[float | None, float | None]:
        """A generic FOPDT models no particular actuator: its range is the experiment file's
        ([plant] u_min, u_max), unbounded without them."""
        return None, None

    def initial_state(self) -> FopdtState:
        return FopdtState(self.y0, (float(self.u0),) * (self._d + 1))

    def output(self, state: FopdtState, k: int) -> float:
        if self.noise_std == 0.0:
            return state.y
        # counter-based: the noise of tick k does not depend on how many ticks ran before
        rng = np.random.default_rng([self.seed, k])
        return state.y + self.noise_std * float(rng.standard_normal())

    def step(self, state: FopdtState, u: float, k: int) -> FopdtState:
        line = (float(u), *state.u_past)
        need = self._d + 2  # u_k ... u_{k-d-1}
        if len(line) < need:  # tau grew while running: hold the oldest input
            line = line + (line[-1],) * (need - len(line))
        y = (
            self._phi * state.y
            + self._b1 * line[self._d]
            + self._b2 * line[self._d + 1]
            + (self._b1 + self._b2) * self.load
        )
        return FopdtState(y, line[: self._d + 1])

    def truth(self, state: FopdtState) -> dict[str, float]:
        return {"K": self.K, "T": self.T, "tau": self.tau, "load": self.load, "static_gain": self.K}


