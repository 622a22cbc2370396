"""The loop kernel's rules, one by one, without a bus (services/core/loop.py).

Each rule is checked against what docs/topics.md and docs/reliability.md promise of the loop:
the epoch moves exactly at a handover, a u of another owner or epoch is never applied, a
returning owner waits JOIN_SETTLE (+ reclaim_after) ticks, a frozen owner is replaced after
max_missed deadlines and never handed back, a repeated y_k is answered without a second step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pytest

from services.core import loop
from services.core.arbiter import Actuator

ALIVE = frozenset({"fast", "slow"})


def test_a_requested_owner_gets_a_new_epoch_and_an_unknown_one_the_fallback() -> None:
    d = loop.start("slow", Actuator())
    d, plant, sw = loop.apply_changes(d, 5, [{"owner": "fast", "b": 0.6}], ALIVE, loop.Policy())
    assert (d.owner, d.epoch, d.designated) == ("fast", 1, "fast")
    assert plant == [{"b": 0.6}] and sw == [loop.Switch(5, "slow", "fast", 1, "requested")]
    d, _, sw = loop.apply_changes(d, 6, [{"owner": "fast"}], ALIVE, loop.Policy())
    assert sw == [] and d.epoch == 1  # already the owner: no handover, no new epoch
    d, _, sw = loop.apply_changes(d, 7, [{"owner": "ghost"}], ALIVE, loop.Policy())
    assert sw[0].absent == "ghost" and d.owner == "slow" and d.epoch == 2  # first standby by name


def test_only_the_owners_u_of_its_epoch_is_accepted() -> None:
    d = loop.start("slow", Actuator())
    assert loop.accept(d, "slow", "slow", 0) is None
    assert loop.accept(d, "fast", "fast", 0) == "not_owner"
    # on the standby's own key, naming the owner: the key is what the router vouches for
    assert loop.accept(d, "fast", "slow", 0) == "not_its_key"
    assert loop.accept(d, "", "slow", 0) == "not_its_key"  # on no controller's key at all
    d, _, _ = loop.apply_changes(d, 1, [{"owner": "fast"}], ALIVE, loop.Policy())
    assert loop.accept(d, "fast", "fast", 0) == "stale_epoch"  # sent before the handover
    assert loop.accept(d, "fast", "fast", 1) is None
    assert loop.accept(d, "slow", "fast", 1) == "not_its_key"


@pytest.mark.parametrize("fallback,owner,u", [("standby", "fast", None), ("hold", None, 2.5),
                                               ("safe", None, -1.0)])
def test_the_owner_leaving_applies_the_fallback(fallback: str, owner: str | None,
                                                 u: float | None) -> None:
    pol = loop.Policy(fallback=fallback, safe_u=-1.0)
    d, applied, _ = loop.actuate(loop.start("slow", Actuator()), 2.5)
    d, out = loop.check_owner(d, 9, frozenset({"fast"}), False, pol)
    assert d.owner == owner and d.epoch == 1
    assert out == [loop.Switch(9, "slow", owner, 1, "slow left the bus")]
    if u is not None:
        assert loop.idle_u(d, pol) == u


def test_a_returning_owner_waits_settle_then_reclaim_ticks() -> None:
    pol = loop.Policy(reclaim=True, reclaim_ticks=30)
    d = loop.start("slow", Actuator())
    d, _ = loop.check_owner(d, 0, frozenset({"fast"}), False, pol)  # slow died: fast drives
    d, out = loop.check_owner(d, 100, ALIVE, True, pol)  # slow is back
    assert out == [] and d.owner == "fast"
    settle = 100 + loop.JOIN_SETTLE
    for k in range(101, settle + 30):
        d, out = loop.check_owner(d, k, ALIVE, False, pol)
        assert d.owner == "fast", k
        if k == settle:
            assert out == [loop.Notice(k, f"slow is back; it reclaims the actuator at tick {k + 30}")]
    d, out = loop.check_owner(d, settle + 30, ALIVE, False, pol)
    assert (d.owner, d.epoch) == ("slow", 2) and out[0].why == "slow reclaims"
    # without reclaim the standby keeps the actuator
    d2, _ = loop.check_owner(loop.start("slow", Actuator()), 0, frozenset({"fast"}), False, loop.Policy())
    d2, _ = loop.check_owner(d2, 1, ALIVE, True, loop.Policy())
    for k in range(2, 200):
        d2, _ = loop.check_owner(d2, k, ALIVE, False, loop.Policy())
    assert d2.owner == "fast"


def test_a_silent_owner_is_replaced_after_max_missed_deadlines_and_not_handed_back() -> None:
    pol = loop.Policy(max_missed=3)
    d = loop.start("slow", Actuator())
    for k in range(5):  # still starting up: not heard yet, so not silent
        d, sw = loop.after_deadline(d, k, False, ALIVE, pol)
        assert sw == []
    d, _ = loop.after_deadline(d, 5, True, ALIVE, pol)
    d, sw1 = loop.after_deadline(d, 6, False, ALIVE, pol)
    d, sw2 = loop.after_deadline(d, 7, False, ALIVE, pol)
    assert sw1 == sw2 == [] and d.owner == "slow"
    d, sw = loop.after_deadline(d, 8, False, ALIVE, pol)
    assert sw == [loop.Switch(9, "slow", "fast", 1, "slow silent for 3 deadlines")]  # from k + 1
    assert "slow" in d.silenced
    for k in range(9, 20):  # fast freezes too: no ping-pong back to the silenced slow
        d, sw = loop.after_deadline(d, k, k == 9, ALIVE, pol)
        assert d.owner == "fast" and sw == []
    d = loop.left(d, "slow")  # its token went: a new process next time, judged anew
    assert "slow" not in d.silenced


def test_the_actuator_limits_cut_and_the_cut_u_is_held() -> None:
    d = loop.start("slow", Actuator(0.0, 10.0))
    d, u, cut = loop.actuate(d, 12.0)
    assert (u, cut, d.u_hold) == (10.0, True, 10.0)
    assert loop.u_at_deadline(d, None, loop.Policy()) == (10.0, True)  # late: the last u, counted
    d, _, _ = loop.apply_changes(d, 3, [{"u_max": 20.0}], ALIVE, loop.Policy())
    assert loop.actuate(d, 12.0)[1:] == (12.0, False)


@dataclass(frozen=True)
class Counter:
    """A controller whose state counts its own steps and whose u says which step it took."""

    def initial_state(self) -> int:
        return 0

    def step(self, s: int, r: float, y: float) -> tuple[int, dict[str, Any]]:
        return s + 1, {"u": float(s + 1), "n": s + 1}

    def standby_step(self, s: int, r: float, y: float) -> tuple[int, dict[str, Any]]:
        return s, {"u": float(s), "n": s}

    def adopt(self, s: int, owner_out: dict[str, Any]) -> int:
        return owner_out["n"]


def test_a_seat_answers_a_repeated_tick_and_redoes_it_when_handed_the_actuator() -> None:
    c = Counter()
    a = loop.seat(c, "a")
    a, act = loop.on_y(a, 0, "a")
    a, out = loop.step(c, a, 0, 0.0, 1.0, 0.0, "a")
    assert act == "step" and out["u"] == 1.0
    assert loop.on_y(a, 0, "a")[1] == "resend" and a.last_u == (0.0, 1.0)  # no second step
    assert loop.on_y(a, -1, "a")[1] == "stale"
    assert loop.on_y(a, 0, "b")[1] == "ignore"
    b = loop.seat(c, "b")
    b, _ = loop.step(c, b, 0, 0.0, 1.0, 0.0, "a")  # b in standby at tick 0
    b2, act = loop.on_y(b, 0, "b")  # the owner died after tick 0: y_0 again, naming b
    assert act == "step" and b2.state == b.before and b2.prev_owner is None
    b, _ = loop.step(c, b, 1, 0.1, 1.0, 0.0, "a")
    b, act = loop.on_y(b, 2, "b")
    assert act == "step" and loop.adopts_from(b, "b") == "a"
    b = loop.adopt(c, b, {"n": 7})
    b, out = loop.step(c, b, 2, 0.2, 1.0, 0.0, "b")
    assert out["u"] == 8.0  # went on from the predecessor's state, not its own
    assert loop.on_y(b, 1, "b")[1] == "stale"
    assert loop.adopts_from(loop.seat(c, "x"), "") is None and loop.adopts_from(b, "b") is None


def test_the_precompensator_schedule() -> None:
    assert [loop.precomp_phase(k, 3, 6) for k in (2, 3, 5, 6)] == ["before", "serve", "serve", "after"]
    assert loop.precomp_phase(0, None, None) == "serve"
    assert loop.tick_of(0.35, 0.05) == 7 and loop.tick_of(None, 0.05) is None
    assert loop.adapts(False, 0, 2, None)
    assert not loop.adapts(True, 11, 2, 10) and loop.adapts(True, 12, 2, 10)
    ramp, sp, used = loop.setpoint(loop.Ramp(), 1.0, 1.5, 4)
    assert (sp, used) == (1.5, 1)
    sps = []
    for _ in range(5):
        ramp, sp, used = loop.setpoint(ramp, 1.0, None, 4)
        sps.append(sp)
    assert sps == [1.375, 1.25, 1.125, 1.0, 1.0] and used == 0


def test_a_far_ahead_y_is_the_plants_only_after_a_silence() -> None:
    """A router restart at 1 kHz cuts a controller off for ~1500 ticks: its next y is far ahead
    and must be taken (else the loop never closes again); while y's keep coming, one that far
    ahead is forged, and beyond the run's ticks it is forged whatever the silence."""
    limit = 10_000
    assert loop.y_follows(5, -1, 0.0, limit)  # the first y heard: anything
    assert loop.y_follows(300 + loop.Y_AHEAD, 300, 0.001, limit)
    assert not loop.y_follows(301 + loop.Y_AHEAD, 300, 0.001, limit)  # y's coming: forged
    assert not loop.y_follows(1859, 305, loop.Y_SILENCE_S / 2, limit)
    assert loop.y_follows(1859, 305, loop.Y_SILENCE_S, limit)  # after the router's return
    assert not loop.y_follows(limit + 1, 305, 60.0, limit)  # no tick of the run


def test_a_u_key_names_one_controller_and_only_its_own_loop() -> None:
    """Keys.u_sender, what the plant's inbox and the run views read a u's sender from: the
    name of ``controller/<name>/u`` of this loop; nothing for the pattern, a deeper key, an
    empty name, another loop or another topic (a u judged by it is then not_its_key)."""
    from services.core.keys import Keys

    k = Keys("l")
    assert k.u_sender(k.u("slow")) == "slow"
    assert [k.u_sender(key) for key in (k.u(), "adaptlab/l/controller/a/b/u", "adaptlab/l/controller//u",
                                        Keys("m").u("slow"), k.state("slow"))] == [""] * 5
