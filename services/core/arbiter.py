"""The loop kernel's one helper (services/core/loop.py): the actuator's limits and the small
pure decisions it sequences. Nothing else calls these but the kernel and the experiment loader.

The plant owns the actuator (as a hardware interface does): it applies the ``u`` of the current
owner and epoch only (``reject_u``). When the owner leaves, the fallback policy decides: the
first standby controller, hold the last u, or a safe value (``fallback_owner``, ``idle_u``,
``applied_u``); when controllers come back, ``returning_owner`` gives the actuator back
(docs/architecture.md, docs/topics.md "owner/epoch").
"""

from __future__ import annotations

from dataclasses import dataclass

from services.algorithms.limits import LIMIT_KEYS, Limits

FALLBACKS = ("standby", "hold", "safe")
ACTUATOR_KEYS = LIMIT_KEYS


# The plant's drive: whatever a controller asks, the plant applies at most these limits
# ([plant] u_min, u_max), as a real drive does, and counts it; the same type a controller's
# own saturation uses.
Actuator = Limits


def fallback_owner(policy: str, alive: set[str], leaving: str | None) -> str | None:
    """Who drives after ``leaving`` left: the first standby alive (by name) or nobody."""
    if policy == "standby":
        standby = sorted(alive - {leaving})
        return standby[0] if standby else None
    return None


def returning_owner(policy: str, reclaim: bool, designated: str, owner: str | None,
                    alive: set[str]) -> str | None:
    """Who should drive now that a controller (re)joined the bus, or None for no change.

    Nobody driving (every controller gone, e.g. a router restart): the designated owner (the
    experiment's, or the last one asked for by name) if it is back, else under the ``standby``
    policy the first one alive. A standby driving for a designated owner that came back keeps
    the actuator unless ``reclaim`` ([loop].reclaim: one more bump, the owner's tuning back)."""
    if owner is None:
        if designated in alive:
            return designated
        return fallback_owner(policy, alive, None)
    if reclaim and owner != designated and designated in alive:
        return designated
    return None


def reject_u(controller: str, epoch: int, owner: str | None, current_epoch: int) -> str | None:
    """Why a u is not applied (a reject reason), or None when it comes from the owner's epoch."""
    if controller != owner:
        return "not_owner"
    if epoch != current_epoch:
        return "stale_epoch"
    return None


def idle_u(policy: str, u_hold: float, safe_u: float) -> float:
    """The u applied while nobody drives: the safe value, or the last u held."""
    return safe_u if policy == "safe" else u_hold


def applied_u(got: float | None, owner: str | None, policy: str, u_hold: float,
              safe_u: float) -> tuple[float, bool]:
    """Realtime: the u applied at a deadline, and whether it counts as late.

    ``got`` is the owner's u for this tick if it came in time. Otherwise the last u is held and
    counted late, except that with nobody driving under the ``safe`` policy the safe value is
    applied (not a lateness: no u was expected).
    """
    if got is not None:
        return got, False
    if owner is None and policy == "safe":
        return safe_u, False
    return u_hold, True


@dataclass(frozen=True)
class Silence:
    """Realtime: the deadlines in a row at which nothing at all came from the owner (a late u
    counts as heard: a slow owner is not a frozen one), counted once it was first heard in its
    epoch (a controller still starting up is not silent, it is not there yet)."""

    heard: bool = False
    missed: int = 0

    def after(self, heard: bool) -> Silence:
        if heard:
            return Silence(True, 0)
        return Silence(True, self.missed + 1) if self.heard else self

    def silent(self, max_missed: int) -> bool:
        """Replace it: frozen or cut off, its liveliness lease has not expired yet."""
        return max_missed > 0 and self.missed >= max_missed
