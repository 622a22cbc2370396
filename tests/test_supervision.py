"""The restart policy of `up`, the returning-owner rule and the handover table: pure, no processes
(the processes: tests/test_supervise_bus.py)."""

from __future__ import annotations

import math

import pytest

from services.core.arbiter import returning_owner
from services.core.experiment import ExperimentError, loads
from services.core.supervision import SuperviseError, Supervision, parse, with_flags
from services.offline.handovers import handovers

SERVICES = ["plant", "reference", "logger", "controller/slow", "controller/fast", "router"]


def test_defaults_restart_everything_but_the_plant_with_a_doubling_backoff() -> None:
    sup = parse({}, SERVICES)
    assert sup == Supervision("on-failure", 3, 0.5, {})
    assert [sup.delay("controller/slow", -9, n) for n in range(4)] == [0.5, 1.0, 2.0, None]
    assert sup.delay("logger", 0, 0) is None  # a clean exit is not a failure
    assert sup.delay("plant", 1, 0) is None and sup.policy("plant") == "never"


def test_per_service_policy_and_command_line_flags() -> None:
    sup = parse({"restart": "on-failure", "max_restarts": 1, "backoff": 0.0,
                 "controller/fast": "never"}, SERVICES)
    assert sup.delay("controller/fast", 1, 0) is None and sup.delay("controller/slow", 1, 0) == 0.0
    assert sup.delay("controller/slow", 1, 1) is None
    flags = with_flags(sup, ["never", "logger=on-failure"], SERVICES, max_restarts=5, backoff=2)
    assert flags.policy("controller/fast") == flags.policy("controller/slow") == "never"
    assert flags.delay("logger", 1, 4) == pytest.approx(min(2 * 16, 30.0))
    assert flags.delay("logger", 1, 5) is None


@pytest.mark.parametrize(("table", "needle"), [
    ({"restart": "always"}, "[supervise].restart: expected one of never, on-failure"),
    ({"max_restarts": -1}, "max_restarts: expected an integer"),
    ({"max_restarts": True}, "max_restarts: expected an integer"),
    ({"backoff": float("nan")}, "backoff: expected seconds"),
    ({"controller/slwo": "never"}, "'controller/slwo' is neither"),
    ({"plant": "on-failure"}, "the plant is never restarted"),
    ({"logger": 3}, "[supervise].logger: expected one of"),
])
def test_bad_tables_name_the_field(table: dict, needle: str) -> None:
    with pytest.raises(SuperviseError, match=None) as exc:
        parse(table, SERVICES)
    assert needle in str(exc.value)


def test_a_bad_supervise_table_is_refused_when_the_experiment_loads() -> None:
    text = """
[loop]
name = "x"
ts = 0.01
duration = 1.0
[plant]
model = "first_order"
a = 0.7
b = 1.0
[[reference.signal]]
kind = "constant"
value = 1.0
[controller]
algorithm = "mrac"
[supervise]
"controller/nope" = "never"
"""
    with pytest.raises(ExperimentError, match=r"x.toml: \[supervise\]: 'controller/nope'"):
        loads(text, "x.toml")
    assert loads(text.replace('"controller/nope"', '"controller/mrac"'), "x.toml").supervision \
        .policy("controller/mrac") == "never"


@pytest.mark.parametrize(("policy", "reclaim", "owner", "alive", "expected"), [
    # nobody drives (all gone, e.g. the router restarted): the designated owner first
    ("standby", False, None, {"slow", "fast"}, "slow"),
    ("hold", False, None, {"slow"}, "slow"),
    ("standby", False, None, {"fast"}, "fast"),  # the standby policy takes whoever is there
    ("hold", False, None, {"fast"}, None),  # hold/safe wait for the designated owner
    ("safe", False, None, set(), None),
    # a standby drives and the owner returns: only with reclaim
    ("standby", False, "fast", {"slow", "fast"}, None),
    ("standby", True, "fast", {"slow", "fast"}, "slow"),
    ("standby", True, "slow", {"slow", "fast"}, None),  # the owner drives: nothing to do
    ("standby", True, "fast", {"fast"}, None),  # not back yet
])
def test_returning_owner(policy: str, reclaim: bool, owner: str | None, alive: set[str],
                         expected: str | None) -> None:
    assert returning_owner(policy, reclaim, "slow", owner, alive) == expected


def _log(applied: list[tuple[int, float]], sent: list[tuple[str, int, float]],
         switches: list[dict]) -> dict[str, list[dict]]:
    root = "adaptlab/l"
    return {f"{root}/plant/applied": [{"k": k, "t": k * 0.01, "u": u} for k, u in applied],
            **{f"{root}/controller/{name}/u": [{"k": k, "controller": c, "u": u}
                                               for c, k, u in sent if c == name]
               for name in {c for c, _, _ in sent}},
            f"{root}/run/status": [{"service": "plant", "state": "switch", **s} for s in switches]}


def test_handovers_count_the_silent_and_the_held_ticks() -> None:
    # slow drives 0..4, dies; u 0.4 held at 5..7; the switch at 7; fast's u first applied at 8
    applied = [(k, 0.1 * k) for k in range(5)] + [(5, 0.4), (6, 0.4), (7, 0.4), (8, 0.9), (9, 1.0)]
    sent = [("slow", k, 0.1 * k) for k in range(5)] + [("fast", 8, 0.9), ("fast", 9, 1.0),
                                                       ("fast", 7, 0.75)]  # 7 came too late
    log = _log(applied, sent, [{"k": 7, "owner": "fast", "from": "slow", "why": "slow left the bus",
                                "epoch": 1}])
    (h,) = handovers(log, "l")
    assert (h["k"], h["from"], h["to"], h["silent"], h["held"]) == (7, "slow", "fast", 2, 1)
    assert h["t"] == pytest.approx(0.07)


def test_handovers_to_nobody_and_forged_switches() -> None:
    applied = [(k, 0.5) for k in range(4)]
    log = _log(applied, [("a", 0, 0.5), ("a", 1, 0.5)],
               [{"k": 2, "owner": "", "from": "a", "why": "a left the bus"},
                {"k": 2**62, "owner": "x"}, {"k": 1, "owner": 5}, {"k": -1, "owner": "a"}])
    log["adaptlab/l/run/status"].append({"service": "ghost", "state": "switch", "k": 1, "owner": "a"})
    (h,) = handovers(log, "l")
    assert (h["to"], h["silent"], h["held"]) == ("", 0, None)


class _Sample:  # what a buffer reads of a zenoh.Sample: its payload's bytes
    def __init__(self, msg: dict) -> None:
        import zenoh

        from services.core import codec
        self.payload = zenoh.ZBytes(codec.encode(msg))


def test_a_lost_r_is_known_at_once_and_backfilled_from_the_history() -> None:
    """One publisher in tick order: once r_12 came, r_10 and r_11 are not coming (a router
    restart dropped them), so the controller does not wait R_WAIT_S for them; the reference's
    history fills them in, and the ticks it already holds are kept, not replaced."""
    import logging
    import time

    from services.controller.inbox import ReferenceBuffer
    from services.core.codec import Rejects
    from services.core.keys import Keys

    buf = ReferenceBuffer(Keys("l"), Rejects(logging.getLogger("t")), 1000)
    for k in (8, 9, 12):
        buf.on_sample(_Sample({"k": k, "t": 0.01 * k, "r": float(k)}))
    assert buf.get(8, 1.0) == 8.0
    t0 = time.monotonic()
    assert buf.lost(10) and buf.get(10, 5.0) is None and time.monotonic() - t0 < 1.0
    assert buf.lost(7)  # before the first one received: we joined after it
    assert not buf.lost(13)  # still to come
    assert buf.backfill(9, [90.0, 10.0, 11.0, 120.0, math.nan]) == 2  # r_10, r_11 only
    assert [buf.get(k, 0.0) for k in (10, 11, 12)] == [10.0, 11.0, 12.0]


def test_a_wait_for_r_ends_when_a_later_burst_shows_it_went_out_before_we_joined() -> None:
    """A restarted controller's first y_672 comes before any r: it waits. The next burst starts at
    r_700, so r_672 went out before the restart; the wait ends there, not after its 60 s, and
    the history fills it in (it waited R_WAIT_S = 5 s and held a realtime loop's actuator for
    ~500 ticks before)."""
    import logging
    import threading

    from services.controller.inbox import ReferenceBuffer
    from services.core.codec import Rejects
    from services.core.keys import Keys

    buf = ReferenceBuffer(Keys("l"), Rejects(logging.getLogger("t")), 10_000)
    got: list[float | None] = []
    waiter = threading.Thread(target=lambda: got.append(buf.get(672, 60.0)), daemon=True)
    waiter.start()
    buf.on_sample(_Sample({"k": 700, "t": 7.0, "r": 1.0}))
    waiter.join(30.0)
    assert not waiter.is_alive() and got == [None]
    assert buf.backfill(672, [0.5] * 28) == 28 and buf.get(672, 0.0) == 0.5


def test_a_late_joiner_takes_r_of_any_tick_of_the_run_and_refuses_forged_ones() -> None:
    """Restarted at tick 7216, the first r it hears is r_7241 (the old rule, "4096 past a floor
    of 0", refused it and the restarted controller stalled the loop); a tick past the run, or a
    flood past the buffer, is refused and counted, and the farthest tick gives way first."""
    import logging

    from services.controller.inbox import CAP, ReferenceBuffer
    from services.core.codec import Rejects
    from services.core.keys import Keys, run_tick_limit

    rejects = Rejects(logging.getLogger("t"))
    limit = run_tick_limit(12_000)
    buf = ReferenceBuffer(Keys("l"), rejects, limit)
    for k in (7241, 7242, limit + 1, 2**62):
        buf.on_sample(_Sample({"k": k, "t": 0.01 * k, "r": 1.0}))
    assert buf.first == 7241 and buf.last == 7242
    assert dict(rejects.counts) == {("adaptlab/l/reference/r", "beyond_run"): 2}
    assert buf.lost(7216)  # before it joined: asked from the history
    assert buf.backfill(7216, [0.5] * 25) == 25 and buf.get(7216, 0.0) == 0.5
    for k in range(limit - CAP, limit + 1):  # a flood of forged far ticks inside the run
        buf.on_sample(_Sample({"k": k, "t": 0.0, "r": 9.0}))
    assert buf.get(7242, 0.0) == 1.0  # the tick needed next is still there
    assert rejects.counts[("adaptlab/l/reference/r", "overflow")] > 0


def test_an_r_refused_for_room_is_lost_not_waited_for() -> None:
    """A restarted controller behind a free-running lockstep plant: its buffer full of ticks it is
    still working through, r_k after them refused for room. Reaching k it must ask the
    reference's history at once (lost), not wait R_WAIT_S for an r_k that already came."""
    import logging
    import time

    from services.controller.inbox import CAP, ReferenceBuffer
    from services.core.codec import Rejects
    from services.core.keys import Keys

    rejects = Rejects(logging.getLogger("t"))
    buf = ReferenceBuffer(Keys("l"), rejects, 100_000)
    for k in range(22_000, 22_000 + CAP + 30):
        buf.on_sample(_Sample({"k": k, "t": 0.01 * k, "r": 1.0}))
    k_refused = 22_000 + CAP
    assert rejects.counts[("adaptlab/l/reference/r", "overflow")] == 30
    assert buf.get(k_refused - 1, 0.0) == 1.0  # worked through what it kept
    t0 = time.monotonic()
    assert buf.lost(k_refused) and buf.get(k_refused, 5.0) is None
    assert time.monotonic() - t0 < 1.0
    assert buf.last == k_refused + 29  # the history is asked up to the last one that came


def test_a_death_is_dated_by_the_plant_clock_not_the_lagging_status() -> None:
    """The supervisor's "died at tick N" (issue 23): the plant's tick when the token went, from
    its clock messages (every 10 ticks), not the progress status up to 0.5 s behind."""
    from services.core.supervision import tick_at

    clocks = [(480, 10.0), (490, 10.1), (500, 10.2)]  # 100 Hz
    assert tick_at([], 5.0) is None
    assert tick_at(clocks, 10.15) == 495  # between two clocks: by their pace
    assert tick_at(clocks, 10.27) == 507  # after the newest: the pace of the last two...
    assert tick_at(clocks, 13.0) == 510  # ...for one clock period at most (the plant may wait)
    assert tick_at(clocks, 9.0) == 480  # before the first known: the first
    assert tick_at([(500, 10.2)], 10.5) == 500
    assert tick_at([(500, 10.2), (500, 10.3)], 10.5) == 500  # a repeated clock: no pace


def test_a_restarted_reference_goes_on_from_its_state_file(tmp_path) -> None:
    """What a restarted reference reads (services/reference/service.py, --state): the first tick
    the dead one had not published, the end of its burst, and its run-time signals in order;
    garbage is one line."""
    from services.reference.service import State

    path = tmp_path / "ref.state"
    st = State(str(path))
    assert st.load() == (0, -1, [])
    st.open(0, -1)
    st.save(41, 60)
    st.replaced(35, [{"kind": "constant", "value": 2.0}])
    st.save(1234, 1250)  # rewritten in place, longer than before
    st.replaced(900, [{"kind": "constant", "value": -1.0}])
    st.close()
    assert State(str(path)).load() == (1234, 1250, [(35, [{"kind": "constant", "value": 2.0}]),
                                                   (900, [{"kind": "constant", "value": -1.0}])])
    path.write_text("junk\n")
    with pytest.raises(ValueError, match="not a reference state file"):
        State(str(path)).load()
