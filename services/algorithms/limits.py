"""Input limits, one type for a controller's saturation and the plant's actuator.

``u_min``/``u_max``: None is unbounded. A controller (P, PI, Lagrange) clips what it asks for to
its own limits and counts it; the plant's drive (``services/core/arbiter.Actuator``) clips
whatever it is asked to apply, as a real drive does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

LIMIT_KEYS = ("u_min", "u_max")


def check_limits(u_min: Any, u_max: Any) -> None:
    """ValueError naming the field unless each is None or a finite number and u_min < u_max."""
    for name, v in zip(LIMIT_KEYS, (u_min, u_max), strict=True):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not math.isfinite(v)):
            raise ValueError(f"{name}: expected a finite number (or none: unbounded), got {v!r}")
    if u_min is not None and u_max is not None and not u_min < u_max:
        raise ValueError(f"u_min must be < u_max, got u_min={u_min!r}, u_max={u_max!r}")


def clip(v: float, u_min: float | None, u_max: float | None) -> float:
    if u_max is not None and v > u_max:
        return float(u_max)
    if u_min is not None and v < u_min:
        return float(u_min)
    return v


@dataclass(frozen=True, slots=True)
class Limits:
    u_min: float | None = None
    u_max: float | None = None

    def __post_init__(self) -> None:
        check_limits(self.u_min, self.u_max)

    def apply(self, u: float) -> tuple[float, bool]:
        """The u within the limits, and whether they cut it."""
        if self.u_max is not None and u > self.u_max:
            return float(self.u_max), True
        if self.u_min is not None and u < self.u_min:
            return float(self.u_min), True
        return u, False

    def with_changes(self, changes: dict[str, Any]) -> Limits:
        return type(self)(**{k: changes.get(k, getattr(self, k)) for k in LIMIT_KEYS})
