"""The shapes every algorithm has: pure step functions, no I/O.

A plant model, a controller and a precompensator are immutable parameter objects with an
``initial_state()`` and a ``step``; states are immutable too. The same objects run in unit tests,
in ``adaptlab simulate`` and inside the services, which is what makes a lockstep run bit-identical
to a simulation. They are found by name through services/algorithms/registry.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol


@dataclass(frozen=True)
class Field:
    """One field of a published message: its name, kind ("int" (not bool), "num" (finite int or
    float), "str", "bool") and unit or meaning. Algorithms declare theirs with it (``FIELDS``);
    services/core/topics.py declares every topic's with it."""
    name: str
    kind: str
    doc: str = ""


class PlantModel(Protocol):
    kind: str
    ts: float

    def initial_state(self) -> Any: ...

    def output(self, state: Any, k: int) -> float:
        """Measured output at tick k (noise included)."""

    def step(self, state: Any, u: float, k: int) -> Any:
        """Advance from tick k to k+1 holding ``u`` (zero-order hold)."""

    def truth(self, state: Any) -> dict[str, float]:
        """True parameters at this state, for plots and summaries only."""

    @property
    def input_range(self) -> tuple[float | None, float | None]:
        """The physical input range of what it models (None: unbounded, or for the experiment
        file to say): the actuator never applies beyond it unless [plant] u_min/u_max widen it."""

    def with_params(self, **changes: Any) -> PlantModel: ...

    def params(self) -> dict[str, Any]: ...


class Controller(Protocol):
    algorithm: str

    def initial_state(self) -> Any: ...

    def step(self, state: Any, r: float, y: float) -> tuple[Any, dict[str, Any]]:
        """One sample: next state and outputs; ``outputs["u"]`` is the control."""

    def standby_step(self, state: Any, r: float, y: float) -> tuple[Any, dict[str, Any]]:
        """A sample while another controller drives the actuator (shadow mode)."""

    def adopt(self, state: Any, owner_out: dict[str, Any]) -> Any:
        """Take over at a handover from the previous owner's outputs of the tick before."""

    def static_gain(self) -> float:
        """``G_c(1)``, the DC gain of a fixed linear controller, for the loop's ``b*`` (thesis
        eq. 4.4); ``inf`` with integral action, ``nan`` for one that has none (an adaptive one)."""

    def with_params(self, **changes: Any) -> Controller: ...

    def params(self) -> dict[str, Any]: ...


class Precompensator(Protocol):
    m: int  # look-ahead: step reads r_{t+m}
    # joining a running loop, it holds its estimates (``hold_step``) until the controller uses
    # its rf (services/core/loop.join_state); a chip that starts from its reset does not
    JOIN_HOLD: bool

    def initial_state(self, rf0: float = 0.0) -> Any: ...

    def step(self, state: Any, r_ahead: float, y: float) -> tuple[Any, dict[str, Any]]:
        """One sample: ``r_ahead = r_{t+m}``, ``y = y_t``; ``outputs["rf"]`` is the set-point."""

    def with_params(self, **changes: Any) -> Precompensator: ...

    def params(self) -> dict[str, Any]: ...


class Params:
    """``params()`` and ``with_params()`` of a frozen dataclass: its init fields, less the
    names in ``NOT_PARAMS`` (what the class is, not how it is tuned). With ``PLAIN_PARAMS`` the
    values are what an experiment file holds: tuples as lists of floats, absent (None) values
    left out (TOML has no null)."""

    __slots__ = ()
    NOT_PARAMS: tuple[str, ...] = ("algorithm", "arith")
    PLAIN_PARAMS: bool = False

    def with_params(self, **changes: Any) -> Any:
        return replace(self, **changes)  # type: ignore[type-var]

    def params(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)  # type: ignore[arg-type]
               if f.init and f.name not in self.NOT_PARAMS}
        if not self.PLAIN_PARAMS:
            return out
        return {k: [float(x) for x in v] if isinstance(v, tuple) else v
                for k, v in out.items() if v is not None}


class ControllerBase(Params):
    """Controller defaults: standby is a normal step (a controller with nothing to freeze), a
    take-over keeps the own state (nothing to adopt), and no fixed DC gain (``nan``)."""

    __slots__ = ()

    def standby_step(self, state: Any, r: float, y: float) -> tuple[Any, dict[str, Any]]:
        return self.step(state, r, y)  # type: ignore[attr-defined]

    def adopt(self, state: Any, owner_out: dict[str, Any]) -> Any:
        return state

    def static_gain(self) -> float:
        return math.nan
