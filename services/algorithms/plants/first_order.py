"""First-order plant ``dy/dt = -a y + b (u + load)``, sampled exactly with a zero-order hold.

Paper defaults: ``G(s) = 1.01*1.4/(1.4 s + 1)``, i.e. ``a = 1/1.4``, ``b = 1.01`` (eq. 1).

Operating-point nonlinearity (paper Fig. 1, whose curve is lost in the OCR). The motor with its
non-linear speed sensor behaves like a first-order system whose gain and pole depend on where it
runs. We choose a smooth, monotone map of the operating point ``y``::

    a(y) = a (1 + nl_ka * y / nl_yref)        pole grows with speed (more friction)
    b(y) = b (1 - nl_kb * tanh(y / nl_yref))  gain falls with speed (saturating sensor)

clipped below at 10% of nominal. The static curve ``y = b(y) u / a(y)`` is then concave, as in
Fig. 1. Within one sample the parameters are frozen at ``y_k`` and the section is sampled exactly,
so the model is the exact ZOH of its local linearization.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.algorithms.discretize import zoh_first_order, zoh_first_order_scipy
from services.algorithms.shapes import Field, Params

# what plant/truth carries besides its own fields (docs/topics.md)
FIELDS: tuple[Field, ...] = (
    Field("a", "num", "1/s, the pole at the present operating point"),
    Field("b", "num", "1/s, the input gain there"), Field("load", "num", "V, the output disturbance"),
    Field("static_gain", "num", "V/V, b/a (inf when a = 0)"))


DRIVE_V = 115.0  # V, the motor drive's rating (paper §II)


@dataclass(frozen=True, slots=True)
class FirstOrderState:
    y: float = 0.0


@dataclass(frozen=True, slots=True)
class FirstOrderPlant(Params):
    ts: float
    a: float = 1.0 / 1.4
    b: float = 1.01
    y0: float = 0.0
    load: float = 0.0
    noise_std: float = 0.0
    seed: int = 0
    nonlinear: bool = False
    nl_ka: float = 0.5
    nl_kb: float = 0.3
    nl_yref: float = 2.0
    kind: str = "first_order"

    # The LTI coefficients come from scipy (cached per (a, b, ts)); the nonlinear path recomputes
    # them per sample. Asked on first use, not at construction: every service builds the plant to
    # check the experiment, and only the plant service and simulate step it (scipy.signal is 0.8 s
    # of import in each of the others).
    @property
    def phi(self) -> float:
        return zoh_first_order_scipy(self.a, self.b, self.ts)[0]

    @property
    def gam(self) -> float:
        return zoh_first_order_scipy(self.a, self.b, self.ts)[1]

    @property
    def input_range(self) -> tuple[float | None, float | None]:
        """The drive's rated ±115 V (paper §II: the Baldor motor takes up to 115 V), symmetric
        as the paper's linear model; wide of every experiment's u (|u| < 16 V)."""
        return -DRIVE_V, DRIVE_V

    @property
    def lti(self) -> bool:
        """Linear, noise-free: the C batch loops step it with (phi, gam) (registry ``batch``)."""
        return not self.nonlinear and self.noise_std == 0.0

    def initial_state(self) -> FirstOrderState:
        return FirstOrderState(self.y0)

    def local_params(self, y: float) -> tuple[float, float]:
        if not self.nonlinear:
            return self.a, self.b
        a = self.a * max(0.1, 1.0 + self.nl_ka * y / self.nl_yref)
        b = self.b * max(0.1, 1.0 - self.nl_kb * math.tanh(y / self.nl_yref))
        return a, b

    def output(self, state: FirstOrderState, k: int) -> float:
        if self.noise_std == 0.0:
            return state.y
        # counter-based: the noise of tick k does not depend on how many ticks ran before
        return state.y + self.noise_std * float(np.random.default_rng([self.seed, k]).standard_normal())

    def step(self, state: FirstOrderState, u: float, k: int) -> FirstOrderState:
        if self.nonlinear:
            phi, gam = zoh_first_order(*self.local_params(state.y), self.ts)
        else:
            phi, gam = zoh_first_order_scipy(self.a, self.b, self.ts)
        return FirstOrderState(phi * state.y + gam * (u + self.load))

    def truth(self, state: FirstOrderState) -> dict[str, float]:
        a, b = self.local_params(state.y)
        return {"a": a, "b": b, "load": self.load, "static_gain": b / a if a else math.inf}


