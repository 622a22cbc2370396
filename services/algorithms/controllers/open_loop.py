"""Open loop: the reference is the actuator command, ``u = r`` (for identification runs).

The thesis measures the PT326's static gain over operating ranges with the heater driven directly
by a uniform random signal plus a DC level (section 3.4.1, Ilustr. 9): no feedback, so what the
plant does with u is seen unmixed with a controller's dynamics.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from services.algorithms.shapes import ControllerBase, Field

# what the state message carries besides controller/*/state's own fields (docs/topics.md)
FIELDS: tuple[Field, ...] = (Field("e", "num", "V, r - y"),)


@dataclass(frozen=True, slots=True)
class OpenLoop(ControllerBase):
    ts: float
    algorithm = "open"

    def initial_state(self) -> None:
        return None

    def step(self, state: None, r: float, y: float) -> tuple[None, dict[str, Any]]:
        return None, {"u": r, "e": r - y}
