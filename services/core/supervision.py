"""What ``adaptlab up`` does when one of its services dies: the restart policy. Pure.

``[supervise]`` in the experiment (docs/experiments.md), ``up --restart`` on the command line:

    [supervise]
    restart = "on-failure"       # never | on-failure (default): every service but the plant
    max_restarts = 3             # per service
    backoff = 0.5                # s before its first restart, doubled before each next one
    "controller/fast" = "never"  # one service's own policy (its name as ``up`` names it)

The plant is never restarted: it is the loop's clock and state, and a new one would start the
run again from tick 0; its death ends the run. Everything else may die without ending it: the
plant's arbiter hands the actuator on (services/core/arbiter.py), a restarted controller rejoins
as a standby, a restarted logger writes the rest of the run into a part file that ``up`` joins
to the log at the end (services/logger/recover.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

POLICIES = ("never", "on-failure")
KEYS = ("restart", "max_restarts", "backoff")
NEVER_RESTARTED = ("plant",)
MAX_BACKOFF_S = 30.0


class SuperviseError(ValueError):
    """A [supervise] table or --restart flag that cannot be obeyed; the message names it."""


@dataclass(frozen=True)
class Supervision:
    restart: str = "on-failure"
    max_restarts: int = 3
    backoff: float = 0.5
    per_service: dict[str, str] = field(default_factory=dict)

    def policy(self, service: str) -> str:
        if service in NEVER_RESTARTED:
            return "never"
        return self.per_service.get(service, self.restart)

    def delay(self, service: str, code: int, restarts: int) -> float | None:
        """Seconds to wait before restarting ``service`` that exited with ``code`` after
        ``restarts`` restarts, or None: not restarted (its policy, a clean exit, or too many)."""
        if code == 0 or self.policy(service) == "never" or restarts >= self.max_restarts:
            return None
        return min(self.backoff * 2.0 ** restarts, MAX_BACKOFF_S)


def _policy(v: Any, where: str) -> str:
    if v not in POLICIES:
        raise SuperviseError(f"{where}: expected one of {', '.join(POLICIES)}, got {v!r}")
    return v


def parse(table: dict[str, Any], services: list[str], where: str = "[supervise]") -> Supervision:
    """The ``[supervise]`` table, its per-service keys checked against ``services``."""
    if not isinstance(table, dict):
        raise SuperviseError(f"{where}: expected a table, got {table!r}")
    restart = _policy(table.get("restart", "on-failure"), f"{where}.restart")
    n = table.get("max_restarts", 3)
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 1000:
        raise SuperviseError(f"{where}.max_restarts: expected an integer from 0 to 1000, got {n!r}")
    b = table.get("backoff", 0.5)
    if isinstance(b, bool) or not isinstance(b, int | float) or not math.isfinite(b) \
            or not 0 <= b <= MAX_BACKOFF_S:
        raise SuperviseError(f"{where}.backoff: expected seconds from 0 to {MAX_BACKOFF_S:g}, got {b!r}")
    per: dict[str, str] = {}
    for key, v in table.items():
        if key in KEYS:
            continue
        if key not in services:
            raise SuperviseError(f"{where}: {key!r} is neither {', '.join(KEYS)} nor a service of "
                                 f"this run ({', '.join(services)})")
        if key in NEVER_RESTARTED and v != "never":
            raise SuperviseError(f"{where}.{key}: the plant is never restarted (a new plant "
                                 "would start the run again from tick 0)")
        per[key] = _policy(v, f"{where}.{key}")
    return Supervision(restart, n, float(b), per)


def with_flags(sup: Supervision, flags: list[str], services: list[str],
               max_restarts: int | None = None, backoff: float | None = None) -> Supervision:
    """``up --restart POLICY`` (every service) or ``--restart SERVICE=POLICY``, repeatable,
    over the experiment's table."""
    table: dict[str, Any] = {"restart": sup.restart, "max_restarts": sup.max_restarts,
                             "backoff": sup.backoff, **sup.per_service}
    for f in flags:
        name, eq, pol = f.rpartition("=")
        if not eq:
            table = {k: v for k, v in table.items() if k in KEYS}  # every service: this one
            table["restart"] = pol
        else:
            table[name] = pol
    if max_restarts is not None:
        table["max_restarts"] = max_restarts
    if backoff is not None:
        table["backoff"] = backoff
    return parse(table, services, "--restart")


def tick_at(clocks: list[tuple[int, float]], t: float) -> int | None:
    """The plant's tick at time ``t`` from its clock messages ``(k, arrival time)``, oldest first:
    between two of them by their pace, after the newest by the pace of the last two (at most one
    clock period on: beyond it the next clock would have come, unless the plant waits); None
    with no clock yet. A death's tick this way is the plant's at the death, not up to the 0.5 s
    of the progress status behind it."""
    if not clocks:
        return None
    before = [c for c in clocks if c[1] <= t]
    after = [c for c in clocks if c[1] > t]
    if not before:
        return clocks[0][0]
    k0, t0 = before[-1]
    if after:
        k1, t1 = after[0]
    elif len(before) >= 2:
        (kp, tp), (k1, t1) = before[-2], before[-1]
        if k1 <= kp or t1 <= tp:
            return k0
        period = k1 - kp
        return k0 + min(period, int((t - t0) * period / (t1 - tp)))
    else:
        return k0
    return k0 + int((t - t0) / (t1 - t0) * (k1 - k0)) if t1 > t0 else k0
