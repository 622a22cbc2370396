"""The plant service: the loop's timekeeper.

lockstep: publish ``y_k``, wait for ``u_k`` from the owner controller, advance. If ``u_k`` does not
come within ``--resend`` seconds, ``y_k`` is published again (a controller answers a repeated
tick with its cached ``u_k``), so a lost message stalls nothing and changes no number.
realtime: absolute deadlines of ``ts``; at each deadline the last ``u`` received for the previous
tick is applied (zero-order hold of the last good ``u`` when it is late, counted).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections import defaultdict
from typing import Any

import zenoh

from services.algorithms.registry import build_plant
from services.core import arbiter, bus, codec, messages
from services.core.arbiter import ACTUATOR_KEYS
from services.core.clock import Pacer
from services.core.experiment import Experiment
from services.core.keys import LOG_WINDOW, Keys
from services.core.runtime import (
    ConfigEndpoint,
    Stop,
    alive_names,
    declare_alive,
    setup_logging,
    wait_alive,
)

PROGRESS_EVERY_S = 0.5
FIXED = ("ts", "kind")  # structural: the loop's sample time and the model are set at start
CLOCK_EVERY = 10  # ticks between plant/clock messages (the reference runs ahead on them)
WAKE = b"adaptlab-wake"  # attachment of the local sample that wakes a plant waiting for u
# ticks a (re)joined controller shadows the loop before it may be given the actuator: it then
# knows who drove before it, and adopts that one's state (services/controller/service.py)
JOIN_SETTLE = 10
FINAL_RECEIPT_S = 30.0  # at the end, how long to wait for the logger to have written the last tick


class _Resender:
    """Re-publishes the pending ``y_k`` while the plant waits too long for ``u_k``."""

    def __init__(self, pub: zenoh.Publisher, timeout: float) -> None:
        self.pub = pub
        self.timeout = timeout
        self.payload: bytes | None = None
        self.since = 0.0
        self.count = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def arm(self, payload: bytes) -> None:
        self.since = time.monotonic()
        self.payload = payload

    def disarm(self) -> None:
        self.payload = None

    def _run(self) -> None:
        while not self._stop.wait(self.timeout / 4):
            p = self.payload
            if p is not None and time.monotonic() - self.since > self.timeout:
                self.since = time.monotonic()
                self.count += 1
                self.pub.put(p)

    def close(self) -> None:
        self._stop.set()
        self._t.join()


class PlantService:
    def __init__(self, exp: Experiment, s: zenoh.Session, args: argparse.Namespace,
                 via_router: bool = True) -> None:
        self.exp = exp
        self.s = s
        self.via_router = via_router  # client mode: statuses also wait for the router (bus.routed)
        self.hold_until = 0.0  # statuses wait until then: a departure may be a router loss
        self.args = args
        self.log = setup_logging("plant", args.verbose)
        self.keys = Keys(exp.loop)
        self.model = build_plant(exp.plant_model, exp.ts, exp.plant_params)
        # one step thrown away, before tick 0's clock: what a step needs (scipy) is loaded now
        self.model.step(self.model.initial_state(), 0.0, 0)
        self.owner = exp.owner
        self.mode = args.run_mode or exp.mode
        self.rejects = codec.Rejects(self.log)
        self.events: dict[int, list[dict[str, Any]]] = defaultdict(list)
        for ev in exp.plant_events:
            self.events[exp.event_tick(ev)].append(ev.set)
        k = self.keys
        self.pub_y = bus.publisher(s, k.y)
        self.pub_applied = bus.publisher(s, k.applied)
        self.pub_truth = bus.publisher(s, k.truth)
        self.pub_clock = bus.publisher(s, k.clock)
        self.pub_status = bus.publisher(s, k.status)
        self.pub_timing = bus.publisher(s, k.timing)
        self.pub_rejects = bus.publisher(s, k.rejects("plant"))
        self.sub_u = s.declare_subscriber(k.u)
        self.config = ConfigEndpoint(s, k.config("plant"), self._params, self._validate, self.log,
                                     fixed=FIXED)
        self.epoch = 0
        self.joined = threading.Event()  # a controller (re)declared its token: give it back?
        self.settled_at: int | None = None  # the tick at which to decide that
        self.reclaim_at: int | None = None  # [loop].reclaim: when the returning owner takes over
        self.reclaim_ticks = round(exp.reclaim_after / exp.ts)
        self.designated = exp.owner  # who should drive: the experiment's, or the last asked for
        self.reclaim = exp.reclaim
        self.silenced: set[str] = set()  # replaced for silence: no standby for a silence again
        self.alive_ctrls = {n.removeprefix("controller/") for n in
                            alive_names(s, k.alive("controller/*"), f"{k.root}/alive/")}
        self.sub_alive = s.liveliness().declare_subscriber(k.alive("controller/*"), self._on_alive,
                                                           history=True)
        # alive loggers: with --wait-logger, lockstep makes no tick while there is none; events
        # on run/status wait for one (a router restart would otherwise lose the switches it made)
        self.loggers: set[str] = set()
        self.logger_back = threading.Event()
        self.unsent: list[bytes] = []
        self.sub_loggers = s.liveliness().declare_subscriber(k.alive("logger"), self._on_logger,
                                                             history=True)
        # the logger's receipts (logger/written): lockstep keeps at most LOG_WINDOW ticks ahead
        # of what is in the file
        self.last_applied = -1  # a receipt of a later tick is forged (it cannot be written yet)
        self.written = -1
        self.written_ev = threading.Event()
        self.log_waits = 0
        self.sub_written = (s.declare_subscriber(k.written, self._on_written) if args.wait_logger
                            else None)
        self.token = declare_alive(s, k.alive("plant"))
        self.late = 0
        self.silence = arbiter.Silence()
        self.heard = False  # realtime: a u of the owner's epoch came since the last deadline
        self.max_missed = exp.max_missed if args.max_missed is None else args.max_missed
        self.actuator = exp.actuator
        self.saturated = 0  # ticks the actuator's limits cut u
        self.u_hold = float(args.safe_u)

    # ---- run-time configuration ----
    def _params(self) -> dict[str, Any]:
        return {**self.model.params(), "owner": self.owner, "u_min": self.actuator.u_min,
                "u_max": self.actuator.u_max}

    def _validate(self, changes: dict[str, Any]) -> dict[str, Any]:
        ch = dict(changes)
        act = self.actuator.with_changes({k: ch.pop(k) for k in ACTUATOR_KEYS if k in ch})
        owner = ch.pop("owner", None)
        if owner is not None and not isinstance(owner, str):
            raise ValueError(f"owner: expected a controller name, got {owner!r}")
        if owner is not None and owner not in self.alive_ctrls:
            raise ValueError(f"owner: no controller {owner!r} on the bus; alive: "
                             f"{sorted(self.alive_ctrls)}")
        return {**self.model.with_params(**ch).params(), "u_min": act.u_min, "u_max": act.u_max}

    # ---- who drives the actuator ----
    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/controller/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive_ctrls.add(name)
            self.joined.set()
            return
        self.hold_until = time.monotonic() + bus.LOSS_SETTLE_S
        self.alive_ctrls.discard(name)
        self.silenced.discard(name)  # if it comes back it is a new process (or woke up): judged anew
        # Whoever left, not only the owner as this thread sees it: a router restart drops every
        # token at once, and the main thread may be handing the actuator to this very standby
        # right now (it left a standby driving that was gone: 1 in 4 stress runs). The main
        # thread checks the owner against alive_ctrls each tick; this wakes it if it waits for u.
        self.s.put(self.keys.u, b"", attachment=WAKE, allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def _on_logger(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.loggers.add(str(sample.key_expr))
            self.logger_back.set()
        else:
            self.loggers.discard(str(sample.key_expr))

    def _wait_logger(self, k: int) -> None:
        """Lockstep costs nothing to pause: the ticks a restarted logger would miss are kept
        from happening until it is back (or --startup-timeout has passed, then unlogged)."""
        self.logger_back.clear()
        if self.loggers:
            return
        self.log.warning("tick %d: no logger on the bus; pausing until one is back", k)
        self._status("paused", k, why="no logger")
        t0 = time.monotonic()
        while not self.loggers and time.monotonic() - t0 < self.args.startup_timeout:
            self.logger_back.wait(0.1)
            self._drain_u(k)
        if self.loggers:
            self.log.info("tick %d: a logger is back after %.2f s; going on", k, time.monotonic() - t0)
            self._status("running", k, why="logger back")
        else:
            self.log.warning("tick %d: no logger after %.0f s; going on unlogged", k,
                             self.args.startup_timeout)

    def _on_written(self, sample: zenoh.Sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), codec.WRITTEN_FIELDS)
        except codec.Reject as r:
            self.rejects.add(self.keys.written, r.reason, str(r))
            return
        last = self.last_applied
        if not 0 <= msg["k"] <= last:  # not applied yet, so not written
            self.rejects.add(self.keys.written, "future_tick" if msg["k"] > last else "negative_tick",
                             f"got {msg['k']}, last applied {last}")
        elif msg["k"] > self.written:
            self.written = msg["k"]
            self.written_ev.set()

    def _wait_receipt(self, upto: int, timeout: float, at: int) -> bool:
        """Wait until the logger has written plant/applied up to tick ``upto`` (while one is
        alive, for at most ``timeout`` s); whether it has."""
        t0 = time.monotonic()
        while self.written < upto and self.loggers and time.monotonic() - t0 < timeout:
            self.written_ev.clear()
            if self.written < upto:
                self.written_ev.wait(0.1)
                self._drain_u(at)
        return self.written >= upto

    def _keep_pace(self, k: int) -> None:
        """Lockstep never outruns its logger: tick k waits until tick k - LOG_WINDOW is written."""
        if k - self.written <= LOG_WINDOW or not self.loggers:
            return
        self.log_waits += 1
        if not self._wait_receipt(k - LOG_WINDOW, self.args.startup_timeout, k) and self.loggers:
            self.log.warning("tick %d: the logger wrote nothing past tick %d for %.0f s; going on",
                             k, self.written, self.args.startup_timeout)
            self.written = k  # and wait again LOG_WINDOW ticks later

    def _switch(self, k: int, owner: str | None, why: str) -> None:
        if owner is not None and owner not in self.alive_ctrls:
            self.log.warning("tick %d: %s is not on the bus; applying the fallback", k, owner)
            owner = self._fallback_owner()
        self.log.info("tick %d: actuator %s -> %s (%s)", k, self.owner, owner or "(none: "
                      f"{self.args.fallback})", why)
        previous, self.owner = self.owner, owner
        self.epoch += 1
        self.silence = arbiter.Silence()  # the new owner is judged from its first u
        self._status("switch", k, owner=owner or "", epoch=self.epoch, why=why, **{"from": previous or ""})
        self.config.applied(k)

    def _replace_silent(self, k: int) -> None:
        """Frozen (its token stays until the lease ends): a standby drives, if one is left that
        was never silent itself; it is not handed back, so an overloaded loop cannot ping-pong."""
        gone = self.owner
        nxt = arbiter.fallback_owner(self.args.fallback, self.alive_ctrls - self.silenced, gone)
        if gone is None or nxt is None:
            return
        self.silenced.add(gone)
        self._switch(k, nxt, f"{gone} silent for {self.silence.missed} deadlines")

    def _fallback_owner(self) -> str | None:
        return arbiter.fallback_owner(self.args.fallback, self.alive_ctrls, self.owner)

    def _check_owner(self, k: int) -> None:
        if self.unsent:
            self._flush_status()
        if self.owner is not None and self.owner not in self.alive_ctrls:
            self._switch(k, self._fallback_owner(), f"{self.owner} left the bus")
        if self.joined.is_set():
            self.joined.clear()
            self.settled_at = k + JOIN_SETTLE
        if self.settled_at is not None and k >= self.settled_at:
            self.settled_at = None
            back = self._returning()
            if back is not None and self.owner is None:  # anything is better than nobody
                self._switch(k, back, f"{back} is back")
            elif back is not None:  # the standby drives well: no hurry, let it settle first
                self.reclaim_at = k + self.reclaim_ticks
                self.log.info("tick %d: %s is back; it reclaims the actuator at tick %d", k, back,
                              self.reclaim_at)
        if self.reclaim_at is not None and k >= self.reclaim_at:
            self.reclaim_at = None
            back = self._returning()
            if back is not None and self.owner is not None:
                self._switch(k, back, f"{back} reclaims")

    def _returning(self) -> str | None:
        return arbiter.returning_owner(self.args.fallback, self.reclaim, self.designated,
                                       self.owner, self.alive_ctrls - self.silenced)

    def _apply(self, k: int) -> None:
        for ch in self.events.pop(k, []) + self.config.take():
            ch = dict(ch)
            owner = ch.pop("owner", None)
            if owner is not None:
                self.designated = owner  # the one a returning-owner rule gives it back to
            if owner is not None and owner != self.owner:
                self.silenced.discard(owner)  # asked for by name: trusted again
                self._switch(k, owner, "requested")
            self.actuator = self.actuator.with_changes({n: ch.pop(n) for n in ACTUATOR_KEYS if n in ch})
            if ch:
                self.model = self.model.with_params(**ch)
                self.log.info("tick %d: plant parameters changed: %s", k, ch)
            self.config.applied(k)

    # ---- receiving u ----
    def _decode_u(self, sample: zenoh.Sample) -> dict[str, Any] | None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), codec.U_FIELDS)
        except codec.Reject as r:
            self.rejects.add(self.keys.u, r.reason, str(r))
            return None
        why = arbiter.reject_u(msg["controller"], msg["epoch"], self.owner, self.epoch)
        if why is not None:
            detail = msg["controller"] if why == "not_owner" else f"got {msg['epoch']}, at {self.epoch}"
            self.rejects.add(self.keys.u, why, detail)
            return None
        return msg

    def _wait_u(self, k: int, y_of: Any, resender: _Resender) -> float:
        while True:
            if self.owner is None:  # nobody drives: hold the last u, or the safe value
                return arbiter.idle_u(self.args.fallback, self.u_hold, float(self.args.safe_u))
            sample = self.sub_u.recv()
            if sample.attachment is not None and sample.attachment.to_bytes() == WAKE:
                before = (self.owner, self.epoch)
                self._check_owner(k)
                if (self.owner, self.epoch) != before:  # a standby that left changes nothing
                    payload = y_of()  # the same y_k, now naming the new owner
                    resender.arm(payload)
                    self.pub_y.put(payload)
                continue
            msg = self._decode_u(sample)
            if msg is None:
                continue
            if msg["k"] == k:
                return msg["u"]
            self._off_tick(msg, k)

    def _off_tick(self, msg: dict[str, Any], k: int) -> None:
        """Count a u of another tick than k (a resend's late answer, or forged)."""
        self.rejects.add(self.keys.u, "stale_tick" if msg["k"] < k else "future_tick",
                         f"got {msg['k']}, at {k}")

    def _drain_u(self, k: int) -> None:
        """While lockstep waits for the logger before tick k: the u that came meanwhile are
        stale or forged, and counted. Unread, a flood of them fills sub_u's queue, Zenoh's receive
        task then waits for room in it, and the receipt waited for queues behind them (a fuzz
        run stalled 60 s, until the router closed the link)."""
        while (sample := self.sub_u.try_recv()) is not None:
            if sample.attachment is not None and sample.attachment.to_bytes() == WAKE:
                continue  # _check_owner at the top of the tick handles it
            msg = self._decode_u(sample)
            if msg is not None:
                self._off_tick(msg, k)

    def _latest_u(self, k: int) -> float | None:
        """Realtime: the newest u for tick k among those arrived (None if it is late)."""
        got = None
        while (sample := self.sub_u.try_recv()) is not None:
            if sample.attachment is not None and sample.attachment.to_bytes() == WAKE:
                continue  # _check_owner at the top of each tick handles it
            msg = self._decode_u(sample)
            if msg is None:
                continue
            self.heard = True  # the owner answers, if late: slow, not frozen
            if msg["k"] == k:
                got = msg["u"]
            else:
                self._off_tick(msg, k)
        return got

    # ---- the loop ----
    def run(self) -> int:
        exp, keys = self.exp, self.keys
        # every controller of the experiment: a standby that came late would have missed r
        needed = {f"controller/{c.name}" for c in exp.controllers} | {"reference"} | (
            {"logger"} if self.args.wait_logger else set())
        wait_alive(self.s, keys.alive(), f"{keys.root}/alive/", needed, self.log,
                   self.args.startup_timeout)
        # seen by the query above; our subscribers' copies may lag it (the owner is checked
        # against alive_ctrls every tick)
        ctrls = {c.name for c in exp.controllers}
        t0 = time.monotonic()
        while not ctrls <= self.alive_ctrls and time.monotonic() - t0 < 5.0:
            time.sleep(0.01)
        if self.args.wait_logger:
            while not self.loggers and time.monotonic() - t0 < 5.0:
                self.logger_back.wait(0.05)
        n = exp.ticks
        self.log.info("running %d ticks of %g s in %s mode (owner %s)", n, exp.ts, self.mode, self.owner)
        self._status("running", 0, ticks=n, mode=self.mode, ts=exp.ts)
        state = self.model.initial_state()
        resender = _Resender(self.pub_y, self.args.resend) if self.mode == "lockstep" else None
        pacer = (Pacer(exp.ts, self.args.timer, self.args.spin_us * 1e-6)
                 if self.mode == "realtime" else None)
        next_progress = time.monotonic() + PROGRESS_EVERY_S
        last_truth: dict[str, float] | None = None
        k = 0
        t_start = time.monotonic()  # the plant's own timing of the run (bench/loop_rate.py)
        try:
            for k in range(n):
                if resender is not None and self.args.wait_logger:
                    if not self.loggers:
                        self._wait_logger(k)
                    self._keep_pace(k)
                t = k * exp.ts
                self._apply(k)
                self._check_owner(k)
                y = self.model.output(state, k)

                def y_of(k: int = k, t: float = t, y: float = y) -> bytes:
                    return codec.encode(messages.y_msg(k, t, y, self.owner or "", self.epoch))

                if k % CLOCK_EVERY == 0:
                    self.pub_clock.put(codec.encode(messages.clock_msg(k, t, CLOCK_EVERY)))
                payload = y_of()
                self.pub_y.put(payload)
                truth = self.model.truth(state)
                if truth != last_truth:  # on change only: most plants hold their parameters
                    self.pub_truth.put(codec.encode(messages.truth_msg(k, t, truth)))
                    last_truth = truth
                if resender is not None:
                    resender.arm(payload)
                    u = self._wait_u(k, y_of, resender)
                    resender.disarm()
                else:
                    pacer.wait()
                    self.heard = False
                    got = self._latest_u(k) if self.owner is not None else None
                    u, late = arbiter.applied_u(got, self.owner, self.args.fallback, self.u_hold,
                                                float(self.args.safe_u))
                    self.late += int(late)
                    if self.owner is not None:
                        self.silence = self.silence.after(self.heard)
                        if self.silence.silent(self.max_missed):
                            self._replace_silent(k + 1)
                u, cut = self.actuator.apply(u)
                self.saturated += cut
                self.u_hold = u
                self.last_applied = k  # before the put: the logger's receipt of k may come at once
                self.pub_applied.put(codec.encode(messages.applied_msg(k, t, u, self.owner or "")))
                state = self.model.step(state, u, k)
                if time.monotonic() > next_progress:
                    next_progress += PROGRESS_EVERY_S
                    self._status("running", k, ticks=n)
                    self._publish_side(k, pacer)
            k = n
            wall = time.monotonic() - t_start
            if self.sub_written is not None and n and not self._wait_receipt(n - 1, FINAL_RECEIPT_S, n):
                self.log.warning("done, but the logger has written plant/applied only up to tick %d "
                                 "of %d", self.written, n - 1)
            stats = {**self._publish_side(k, pacer), "wall_s": wall, "rate_hz": n / max(wall, 1e-9),
                     "log_waits": self.log_waits}
            self._status("done", n, ticks=n, **stats)
            self.log.info("done: %d ticks; %s", n, stats)
            return 0
        except Stop:
            self._status("stopped", k, ticks=n)
            self.log.info("stopped at tick %d", k)
            return 0
        finally:
            if resender is not None:
                resender.close()
            for payload in self.unsent:  # no logger came back: said anyway, for other listeners
                self.pub_status.put(payload)
            self.token.undeclare()

    def _publish_side(self, k: int, pacer: Pacer | None) -> dict[str, Any]:
        stats: dict[str, Any] = {"rejected": self.rejects.total, "late": self.late,
                                 "saturated": self.saturated}
        if pacer is not None:
            stats.update(pacer.stats())
            self.pub_timing.put(codec.encode({"k": k, "t": k * self.exp.ts, **stats}))
        self.pub_rejects.put(codec.encode({"k": k, "t": k * self.exp.ts, **self.rejects.as_dict()}))
        return stats

    def _status(self, state: str, k: int, **extra: Any) -> None:
        payload = codec.encode({"state": state, "k": k, "service": "plant", **extra})
        if state == "running" and "why" not in extra:  # progress: the next one says the same
            self.pub_status.put(payload)
            return
        self.unsent.append(payload)
        self._flush_status()

    def _flush_status(self) -> None:
        """Put the held statuses (each tick's _check_owner calls again): without a logger to wait
        for at once, else once one is alive; never into a router link that may be gone
        (bus.LOSS_SETTLE_S)."""
        if time.monotonic() < self.hold_until:
            return
        if (self.loggers or not self.args.wait_logger) and (not self.via_router or bus.routed(self.s)):
            for payload in self.unsent:
                self.pub_status.put(payload)
            self.unsent.clear()


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timing", dest="run_mode", choices=("lockstep", "realtime"),
                   help="override the experiment's [loop].timing")
    p.add_argument("--resend", type=float, default=1.0, metavar="S",
                   help="lockstep: re-publish y_k if u_k has not come after S seconds (default 1)")
    p.add_argument("--safe-u", type=float, default=0.0, metavar="U",
                   help="realtime: u applied before the first u arrives (default 0)")
    p.add_argument("--timer", choices=("c", "sleep"), default="c",
                   help="realtime pacing: the C cycle timer (clock_nanosleep on absolute "
                        "deadlines, default) or time.sleep to the same deadlines")
    p.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                   help="realtime, C timer: busy-wait the last US microseconds before each deadline")
    p.add_argument("--fallback", choices=arbiter.FALLBACKS, default="standby",
                   help="when the owner controller leaves the bus: hand the actuator to the first "
                        "standby controller (default), hold the last u, or apply --safe-u")
    p.add_argument("--max-missed", type=int, default=None, metavar="N",
                   help="realtime: hand the actuator on (--fallback) after N deadlines in a row "
                        "with nothing from the owner (0: never; default [loop].max_missed, else 0.5 s)")
    p.add_argument("--wait-logger", action="store_true",
                   help="do not start before a logger is on the bus (`up` sets this)")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="give up if the other services are not on the bus after S seconds")


def main(exp: Experiment, args: argparse.Namespace) -> int:
    conf = bus.config_from_args(args, exp.bus)
    with bus.session(conf, "plant", args.connect_timeout) as s:
        return PlantService(exp, s, args, bus.mode_of(conf) == "client").run()
