"""The loop kernel: the rules of one tick, pure. Both executors run these and nothing else.

``simulate`` (services/offline/simulate.py) calls them in one process; the plant, controller and
precompensator services call the same functions on what arrives from the bus. Decisions come out
as values (a new ``Drive`` or ``Seat``, a ``Switch``, an ``Action``); no I/O, no Zenoh, no clock.

Plant side (the hardware interface, ros2_control's word): ``Drive`` says who owns the actuator
and in which epoch. ``apply_changes`` takes a tick's scheduled events and config changes,
``check_owner`` what the bus says of the controllers (left, joined, settled, reclaim),
``after_deadline`` a realtime deadline's silence, ``accept`` which u is the owner's, ``actuate``
the actuator's limits. Only ``_switch`` advances the epoch.

Controller side: a ``Seat`` is one controller's place in the loop. ``on_y`` decides what a
``y_k`` asks of it (step, answer again, redo after a handover at a repeated tick, drop),
``adopts_from`` whose state a new owner takes over, ``step`` one step (its own, or the standby's
shadow step), ``setpoint`` what it steps on with a precompensator. The small decisions these
sequence (fallback and returning owners, reject reasons, the idle u) are in
services/core/arbiter.py, the kernel's one helper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from services.algorithms.precomp.transitions import Ramp
from services.algorithms.precomp.transitions import setpoint as _ramped
from services.algorithms.shapes import Controller, Precompensator
from services.core import arbiter
from services.core.arbiter import ACTUATOR_KEYS, Actuator, Silence

# ticks a (re)joined controller shadows the loop before it may be given the actuator: it then
# knows who drove before it, and adopts that one's state
JOIN_SETTLE = 10


# ---- plant side: who drives the actuator ----
@dataclass(frozen=True, slots=True)
class Policy:
    """The fixed rules of a run: the fallback when the owner leaves, whether a returning owner
    reclaims (and after how many ticks), how many silent deadlines replace it, the safe u."""

    fallback: str = "standby"
    reclaim: bool = False
    reclaim_ticks: int = 0
    max_missed: int = 0
    safe_u: float = 0.0


@dataclass(frozen=True, slots=True)
class Drive:
    owner: str | None  # None: nobody drives (idle u)
    epoch: int = 0
    designated: str = ""  # who should drive: the experiment's, or the last asked for by name
    silenced: frozenset[str] = frozenset()  # replaced for silence: never a standby for it again
    settled_at: int | None = None  # a controller joined: decide at this tick who drives
    reclaim_at: int | None = None  # [loop].reclaim: when the returning owner takes over
    silence: Silence = field(default_factory=Silence)
    actuator: Actuator = field(default_factory=Actuator)
    u_hold: float = 0.0  # the last u applied (held while nobody drives, or when u is late)


@dataclass(frozen=True, slots=True)
class Switch:
    """The actuator handed over at tick ``k`` (logged on run/status)."""

    k: int
    previous: str | None
    owner: str | None
    epoch: int
    why: str
    absent: str | None = None  # the controller asked for, not on the bus: the fallback drives


@dataclass(frozen=True, slots=True)
class Notice:
    """A decision that changes nobody's u yet, said to the operator."""

    k: int
    text: str


Decision = Switch | Notice


def start(owner: str, actuator: Actuator, safe_u: float = 0.0) -> Drive:
    return Drive(owner, designated=owner, actuator=actuator, u_hold=float(safe_u))


def actuator_for(explicit: Actuator, declared: tuple[float | None, float | None]) -> Actuator:
    """The actuator's limits: the plant model's declared input range (``input_range``), each
    side replaced where the experiment sets [plant] u_min or u_max (to widen or to narrow it)."""
    lo, hi = declared
    u_min = explicit.u_min if explicit.u_min is not None else lo
    u_max = explicit.u_max if explicit.u_max is not None else hi
    if u_min is not None and u_max is not None and not u_min < u_max:
        raise ValueError(f"[plant] u_min/u_max: {u_min!r} .. {u_max!r} is empty (the model's own "
                         f"input range is {lo!r} .. {hi!r})")
    return Actuator(u_min, u_max)


def _switch(d: Drive, k: int, owner: str | None, why: str, alive: frozenset[str] | set[str],
            policy: Policy) -> tuple[Drive, Switch]:
    absent = None
    if owner is not None and owner not in alive:
        absent, owner = owner, arbiter.fallback_owner(policy.fallback, set(alive), d.owner)
    new = replace(d, owner=owner, epoch=d.epoch + 1, silence=Silence())  # judged from its first u
    return new, Switch(k, d.owner, owner, new.epoch, why, absent)


def apply_changes(d: Drive, k: int, changes: list[dict[str, Any]], alive: frozenset[str] | set[str],
                  policy: Policy) -> tuple[Drive, list[dict[str, Any]], list[Switch]]:
    """A tick's scheduled events and config changes, in order: an ``owner`` hands the actuator
    over, ``u_min``/``u_max`` change the actuator; what is left changes the plant model (returned
    in order, for ``model.with_params``)."""
    plant: list[dict[str, Any]] = []
    switches: list[Switch] = []
    for ch in changes:
        ch = dict(ch)
        owner = ch.pop("owner", None)
        if owner is not None:
            d = replace(d, designated=owner)  # the one a returning-owner rule gives it back to
        if owner is not None and owner != d.owner:
            d = replace(d, silenced=d.silenced - {owner})  # asked for by name: trusted again
            d, sw = _switch(d, k, owner, "requested", alive, policy)
            switches.append(sw)
        d = replace(d, actuator=d.actuator.with_changes(
            {n: ch.pop(n) for n in ACTUATOR_KEYS if n in ch}))
        if ch:
            plant.append(ch)
    return d, plant, switches


def left(d: Drive, name: str) -> Drive:
    """A controller's token went away: if it comes back it is a new process, judged anew."""
    return replace(d, silenced=d.silenced - {name})


def check_owner(d: Drive, k: int, alive: frozenset[str] | set[str], joined: bool,
                policy: Policy) -> tuple[Drive, list[Decision]]:
    """At the top of tick k: the owner left (fallback); a controller joined (settle for
    JOIN_SETTLE ticks, then give the actuator to the one that should drive, at once if nobody
    does, else after ``reclaim_ticks``)."""
    out: list[Decision] = []
    if d.owner is not None and d.owner not in alive:
        d, sw = _switch(d, k, arbiter.fallback_owner(policy.fallback, set(alive), d.owner),
                        f"{d.owner} left the bus", alive, policy)
        out.append(sw)
    if joined:
        d = replace(d, settled_at=k + JOIN_SETTLE)
    if d.settled_at is not None and k >= d.settled_at:
        d = replace(d, settled_at=None)
        back = _returning(d, alive, policy)
        if back is not None and d.owner is None:  # anything is better than nobody
            d, sw = _switch(d, k, back, f"{back} is back", alive, policy)
            out.append(sw)
        elif back is not None:  # the standby drives well: no hurry, let it settle first
            d = replace(d, reclaim_at=k + policy.reclaim_ticks)
            out.append(Notice(k, f"{back} is back; it reclaims the actuator at tick {d.reclaim_at}"))
    if d.reclaim_at is not None and k >= d.reclaim_at:
        d = replace(d, reclaim_at=None)
        back = _returning(d, alive, policy)
        if back is not None and d.owner is not None:
            d, sw = _switch(d, k, back, f"{back} reclaims", alive, policy)
            out.append(sw)
    return d, out


def _returning(d: Drive, alive: frozenset[str] | set[str], policy: Policy) -> str | None:
    return arbiter.returning_owner(policy.fallback, policy.reclaim, d.designated, d.owner,
                                   set(alive) - d.silenced)


def after_deadline(d: Drive, k: int, heard: bool, alive: frozenset[str] | set[str],
                   policy: Policy) -> tuple[Drive, list[Switch]]:
    """Realtime, after the deadline of tick k: an owner silent for ``max_missed`` deadlines in a
    row is frozen or cut off (its token stays until the lease ends). A standby that was never
    silent itself drives from tick k + 1; it is not handed back, so an overloaded loop cannot
    ping-pong."""
    if d.owner is None:
        return d, []
    d = replace(d, silence=d.silence.after(heard))
    if not d.silence.silent(policy.max_missed):
        return d, []
    gone = d.owner
    nxt = arbiter.fallback_owner(policy.fallback, set(alive) - d.silenced, gone)
    if nxt is None:
        return d, []
    missed = d.silence.missed
    d = replace(d, silenced=d.silenced | {gone})
    d, sw = _switch(d, k + 1, nxt, f"{gone} silent for {missed} deadlines", alive, policy)
    return d, [sw]


def accept(d: Drive, sender: str, controller: str, epoch: int) -> str | None:
    """Why a u is not applied (a reject reason), or None: it is the owner's, of this epoch.
    ``sender`` is the name in the key it came on (``controller/<sender>/u``), which the router's
    ACL vouches for in secure mode; the name in the payload is only what the sender claims."""
    if sender != controller:
        return "not_its_key"
    return arbiter.reject_u(controller, epoch, d.owner, d.epoch)


def idle_u(d: Drive, policy: Policy) -> float:
    """The u applied while nobody drives."""
    return arbiter.idle_u(policy.fallback, d.u_hold, policy.safe_u)


def u_at_deadline(d: Drive, got: float | None, policy: Policy) -> tuple[float, bool]:
    """The u applied for a tick (``got``: the owner's u of the tick, if it came in time), and
    whether it counts as late. A non-finite u is never applied: it counts as none (the owner's
    algorithm diverged; the plant holds the last u, and the run goes on to be flagged)."""
    if got is not None and not math.isfinite(got):
        got = None
    return arbiter.applied_u(got, d.owner, policy.fallback, d.u_hold, policy.safe_u)


def actuate(d: Drive, u: float) -> tuple[Drive, float, bool]:
    """The u the plant integrates (the actuator's limits), and whether they cut it."""
    applied, cut = d.actuator.apply(u)
    # every tick: the constructor, not dataclasses.replace (a third of the cost)
    return Drive(d.owner, d.epoch, d.designated, d.silenced, d.settled_at, d.reclaim_at, d.silence,
                 d.actuator, applied), applied, cut


# ---- controller side: one controller's seat in the loop ----
Action = Literal["step", "resend", "ignore", "stale"]


@dataclass(frozen=True, slots=True)
class Seat:
    name: str
    state: Any  # the algorithm's state
    before: Any = None  # the state before last_k's step: a handover at a repeated tick redoes it
    last_k: int = -1
    last_u: tuple[float, float] = (0.0, 0.0)  # (t, u) of last_k, to answer a repeated y_k
    was_active: bool | None = None
    prev_owner: str | None = None  # the owner named by the previous tick's y
    owner_before: str | None = None  # prev_owner as it was before last_k's step


def seat(ctrl: Controller, name: str) -> Seat:
    return Seat(name, ctrl.initial_state())


def drives(s: Seat, owner: str | None) -> bool:
    """A plant that names no owner (an older plant, a stock tool) is driven by whoever steps."""
    return owner is None or owner == s.name


Y_AHEAD = 1000  # ticks: a y further past the last one than this, while y's keep coming, is forged
Y_SILENCE_S = 0.25  # s without a y after which the plant's clock may have run on without us


def y_follows(k: int, last_k: int, quiet_s: float, limit: int) -> bool:
    """Whether ``y_k`` can be the plant's next after ``y_{last_k}``, the last one heard
    ``quiet_s`` s ago: within ``Y_AHEAD`` ticks of it; or, after a silence (a router restart cut
    us off while the plant's clock ran on: 1.5 s is 1500 ticks at 1 kHz), any tick of the run up
    to ``limit``. A forged far-ahead y taken while the plant's y keep coming would make every real
    one after it stale and stall the loop; a forger cannot make the plant fall silent."""
    if last_k < 0 or k <= last_k + Y_AHEAD:
        return True
    return quiet_s >= Y_SILENCE_S and k <= limit


def on_y(s: Seat, k: int, owner: str | None) -> tuple[Seat, Action]:
    """What ``y_k`` naming ``owner`` asks of this seat.

    A repeated y_k is the plant asking again: the owner answers with its cached u and does not
    step twice; a standby stays silent; a controller handed the actuator at this very tick (the
    owner died after its step) redoes the tick from the state before it, as owner."""
    active = drives(s, owner)
    if k == s.last_k:
        if active and s.was_active:
            return s, "resend"
        if not active:
            return s, "ignore"
        s = replace(s, state=s.before, prev_owner=s.owner_before)
    elif k < s.last_k:
        return s, "stale"
    return s, "step"


def adopts_from(s: Seat, owner: str | None) -> str | None:
    """Whose state of the tick before a new owner takes over ("" named nobody driving)."""
    if drives(s, owner) and s.prev_owner not in (None, "", s.name):
        return s.prev_owner
    return None


def adopt(ctrl: Controller, s: Seat, previous_owner_out: dict[str, Any] | None) -> Seat:
    """A new owner starts from the previous owner's last outputs (``Controller.adopt``), so u
    does not jump; with none to be had, from its own state."""
    if previous_owner_out is None:
        return s
    return replace(s, state=ctrl.adopt(s.state, previous_owner_out))


def step(ctrl: Controller, s: Seat, k: int, t: float, r: float, y: float,
         owner: str | None) -> tuple[Seat, dict[str, Any]]:
    """One tick: the algorithm's step when it drives, else its standby (shadow) step."""
    active = drives(s, owner)
    state, out = (ctrl.step(s.state, r, y) if active else ctrl.standby_step(s.state, r, y))
    return Seat(s.name, state, s.state, k, (t, out["u"]), active, owner, s.prev_owner), out


def state_fields(out: dict[str, Any], active: bool, rf_used: int) -> dict[str, Any]:
    """What a controller's state message carries of a tick (adopt reads it back)."""
    return {**out, "active": int(active), "rf_used": rf_used}


# ---- the set-point, with a precompensator ----
def setpoint(ramp: Ramp, r: float, rf: float | None, ramp_n: int) -> tuple[Ramp, float, int]:
    """A controller's set-point: the precompensator's ``rf_k`` when it came, else ``r_k`` plus
    the last offset ramping to 0 over ``ramp_n`` ticks (docs/precomp.md); and whether it was rf."""
    ramp, sp = _ramped(ramp, r, rf, ramp_n)
    return ramp, sp, int(rf is not None)


def tick_of(t: float | None, ts: float) -> int | None:
    """The tick of a scheduled time ([precomp].join_t, leave_t), None when not scheduled."""
    return None if t is None else round(t / ts)


def precomp_phase(k: int, join_k: int | None, leave_k: int | None) -> Literal["before", "serve", "after"]:
    """Where tick k is in a precompensator's schedule: before its scheduled join (the controller
    asks no rf yet, so a scheduled join is as deterministic as a leave), serving, or after its
    scheduled leave (the controller ramps back to r)."""
    if join_k is not None and k < join_k:
        return "before"
    return "after" if leave_k is not None and k >= leave_k else "serve"


def join_state(pre: Precompensator, k: int, r_before: float) -> tuple[Any, bool]:
    """A precompensator's state at the first tick it serves, and whether it holds b̂ there.
    From the run's start: from rest. Joining a running loop: from the loop's own set-point
    (``rf0 = r_{k-1}``), b̂ = b0 held until the controller uses its rf (``adapts``), where it
    hands over (``JOIN_HOLD``; the 68HC11 program makes its own reference and starts from its
    reset: nothing to hand over)."""
    if k == 0:
        return pre.initial_state(), False
    return pre.initial_state(rf0=r_before), pre.JOIN_HOLD


def adapts(holding: bool, k: int, lag: int, rf_from: int | None) -> bool:
    """A precompensator that joined live holds b̂ until its regressor ``rf_{k-lag}`` is an rf the
    controller used (its state's ``rf_used`` from tick ``rf_from``)."""
    return not holding or (rf_from is not None and k - lag >= rf_from)


def precomp_step(pre: Precompensator, state: Any, r_ahead: float, y: float,
                 holding: bool) -> tuple[Any, dict[str, Any]]:
    """One precompensator tick: b̂ held (``hold_step``, only a float64 one joining live holds) or
    adapted (thesis eqs. 4.7-4.16)."""
    if holding:
        return pre.hold_step(state, r_ahead, y)  # type: ignore[attr-defined]
    return pre.step(state, r_ahead, y)

