"""The plant service: the loop's timekeeper, and the hardware interface that owns the actuator.

lockstep: publish ``y_k``, wait for ``u_k`` from the owner controller, advance; a ``y_k`` whose
``u_k`` is late by ``--resend`` s goes out again (the controller answers with its cached ``u_k``),
so a lost message stalls nothing and changes no number. realtime: absolute deadlines of ``ts``;
at each one the last ``u`` received for the tick is applied (the last good ``u`` held when late).

The loop kernel (services/core/loop.py) decides who drives and which u applies; this file carries
its decisions to and from the bus. Its other jobs are the modules beside it.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import zenoh

from services.algorithms.registry import build_plant
from services.core import bus, codec, loop, messages
from services.core.arbiter import ACTUATOR_KEYS
from services.core.clock import Pacer
from services.core.experiment import Experiment
from services.core.keys import Keys
from services.core.runtime import ConfigEndpoint, Stop, declare_alive, setup_logging
from services.plant.logger_pace import FINAL_RECEIPT_S, LoggerPace
from services.plant.options import PlantOptions, add_args
from services.plant.resend import Resender
from services.plant.roster import Roster
from services.plant.status import StatusOut
from services.plant.u_inbox import WOKEN, UInbox

__all__ = ["PlantService", "add_args", "main"]

PROGRESS_EVERY_S = 0.5
FIXED = ("ts", "kind")  # structural: the loop's sample time and the model are set at start
CLOCK_EVERY = 10  # ticks between plant/clock messages (the reference runs ahead on them)


class PlantService:
    def __init__(self, exp: Experiment, s: zenoh.Session, opts: PlantOptions,
                 via_router: bool = True) -> None:
        self.exp, self.s, self.opts = exp, s, opts
        self.log = setup_logging("plant", opts.verbose)
        self.keys = k = Keys(exp.loop)
        self.model = build_plant(exp.plant_model, exp.ts, exp.plant_params)
        # one step thrown away, before tick 0's clock: what a step needs (scipy) is loaded now
        self.model.step(self.model.initial_state(), 0.0, 0)
        self.policy = opts.policy(exp)
        self.drive = loop.start(exp.owner, loop.actuator_for(exp.actuator, self.model.input_range),
                                opts.safe_u)
        self.rejects = codec.Rejects(self.log)
        self.events = exp.plant_events_by_tick()
        self.pub_y, self.pub_applied, self.pub_truth, self.pub_clock, self.pub_timing = (
            bus.publisher(s, key) for key in (k.y, k.applied, k.truth, k.clock, k.timing))
        self.pub_rejects = bus.publisher(s, k.rejects("plant"))
        self.inbox = UInbox(s, k, self.rejects)
        self.config = ConfigEndpoint(s, k.config("plant"), self._params, self._validate, self.log,
                                     fixed=FIXED)
        self.status = StatusOut(s, bus.publisher(s, k.status), lambda: bool(self.roster.loggers),
                                opts.wait_logger, via_router)
        self.roster = Roster(s, k, self._on_departure)
        self.pace = LoggerPace(s, k, self.rejects, self.log, self.roster, self.status,
                               opts.startup_timeout, opts.wait_logger)
        self.exp_token = bus.announce(s, exp, "plant", opts.mode)
        self.token = declare_alive(s, k.alive("plant"))
        self.late, self.saturated = 0, 0  # u late; ticks the actuator's limits cut u
        self.last_truth: dict[str, float] | None = None

    def _on_departure(self) -> None:  # Zenoh's thread: a router loss may follow; wake the tick
        self.status.hold()
        self.inbox.wake()

    def _params(self) -> dict[str, Any]:
        act = self.drive.actuator
        return {**self.model.params(), "owner": self.drive.owner, "u_min": act.u_min,
                "u_max": act.u_max}

    def _validate(self, changes: dict[str, Any]) -> dict[str, Any]:
        ch = dict(changes)
        act = self.drive.actuator.with_changes({k: ch.pop(k) for k in ACTUATOR_KEYS if k in ch})
        owner = ch.pop("owner", None)
        if owner is not None and not isinstance(owner, str):
            raise ValueError(f"owner: expected a controller name, got {owner!r}")
        if owner is not None and owner not in self.roster.alive:
            raise ValueError(f"owner: no controller {owner!r} on the bus; alive: "
                             f"{sorted(self.roster.alive)}")
        return {**self.model.with_params(**ch).params(), "u_min": act.u_min, "u_max": act.u_max}

    # ---- the kernel's decisions, carried out ----
    def _said(self, decisions: list[loop.Switch] | list[loop.Decision]) -> None:
        for d in decisions:
            if isinstance(d, loop.Notice):
                self.log.info("tick %d: %s", d.k, d.text)
                continue
            if d.absent is not None:
                self.log.warning("tick %d: %s is not on the bus; applying the fallback", d.k, d.absent)
            self.log.info("tick %d: actuator %s -> %s (%s)", d.k, d.previous,
                          d.owner or f"(none: {self.policy.fallback})", d.why)
            self.status.say("switch", d.k, owner=d.owner or "", epoch=d.epoch, why=d.why,
                            **{"from": d.previous or ""})
            self.config.applied(d.k)

    def _apply(self, k: int) -> None:
        """Tick k's scheduled events and config changes (loop.apply_changes)."""
        for name in self.roster.take_left():
            self.drive = loop.left(self.drive, name)
        changes = self.events.pop(k, []) + self.config.take()
        self.drive, plant, switches = loop.apply_changes(self.drive, k, changes,
                                                         self.roster.alive, self.policy)
        self._said(switches)
        for ch in plant:
            self.model = self.model.with_params(**ch)
            self.log.info("tick %d: plant parameters changed: %s", k, ch)
        if changes:
            self.config.applied(k)

    def _check_owner(self, k: int) -> None:
        self.status.flush()
        self.drive, decisions = loop.check_owner(self.drive, k, self.roster.alive,
                                                 self.roster.take_joined(), self.policy)
        self._said(decisions)

    def _lockstep_u(self, k: int, y_of: Callable[[], bytes], resender: Resender) -> float:
        while True:
            if self.drive.owner is None:  # nobody drives: hold the last u, or the safe value
                return loop.idle_u(self.drive, self.policy)
            got = self.inbox.take(k, k, self.drive, block=True)
            if got is not WOKEN:  # a non-finite one is held instead (loop.u_at_deadline)
                u, held = loop.u_at_deadline(self.drive, got, self.policy)  # type: ignore[arg-type]
                self.late += int(held)
                return u
            before = (self.drive.owner, self.drive.epoch)
            self._check_owner(k)
            if (self.drive.owner, self.drive.epoch) != before:  # a standby leaving changes nothing
                payload = y_of()  # the same y_k, now naming the new owner
                resender.arm(payload)
                self.pub_y.put(payload)

    def _realtime_u(self, k: int, pacer: Pacer) -> float:
        pacer.wait()
        self.inbox.heard = False
        got = self.inbox.latest(k, self.drive) if self.drive.owner is not None else None
        u, late = loop.u_at_deadline(self.drive, got, self.policy)
        self.late += int(late)
        self.drive, switches = loop.after_deadline(self.drive, k, self.inbox.heard,
                                                   self.roster.alive, self.policy)
        self._said(switches)
        return u

    def _drain(self, k: int) -> None:  # while lockstep waits for the logger
        self.inbox.drain(k, self.drive)

    def _tick(self, k: int, state: Any, resender: Resender | None, pacer: Pacer | None) -> Any:
        if resender is not None and self.opts.wait_logger:
            self.pace.before(k, self._drain)
        t = k * self.exp.ts
        self._apply(k)
        self._check_owner(k)
        y = self.model.output(state, k)

        def y_of() -> bytes:  # names the owner as it is when sent
            return codec.encode(messages.y_msg(k, t, y, self.drive.owner or "", self.drive.epoch))

        if k % CLOCK_EVERY == 0:
            self.pub_clock.put(codec.encode(messages.clock_msg(k, t, CLOCK_EVERY)))
        payload = y_of()
        self.pub_y.put(payload)
        truth = self.model.truth(state)
        if truth != self.last_truth:  # on change only: most plants hold their parameters
            self.pub_truth.put(codec.encode(messages.truth_msg(k, t, truth)))
            self.last_truth = truth
        if resender is not None:
            resender.arm(payload)
            u = self._lockstep_u(k, y_of, resender)
            resender.disarm()
        else:
            assert pacer is not None
            u = self._realtime_u(k, pacer)
        self.drive, u, cut = loop.actuate(self.drive, u)
        self.saturated += cut
        self.pace.last_applied = k  # before the put: the logger's receipt of k may come at once
        self.pub_applied.put(codec.encode(messages.applied_msg(k, t, u, self.drive.owner or "")))
        return self.model.step(state, u, k)

    def run(self) -> int:
        exp, opts = self.exp, self.opts
        # every controller of the experiment: a standby that came late would have missed r
        self.roster.wait_for({c.name for c in exp.controllers}, opts.wait_logger, self.log,
                             opts.startup_timeout)
        bus.check_loop(self.s, exp, opts.mode, opts.wait_logger)
        n = exp.ticks
        self.log.info("running %d ticks of %g s in %s mode (owner %s)", n, exp.ts, opts.mode,
                      self.drive.owner)
        self.status.say("running", 0, ticks=n, mode=opts.mode, ts=exp.ts)
        state = self.model.initial_state()
        lockstep = opts.mode == "lockstep"
        resender = Resender(self.pub_y, opts.resend) if lockstep else None
        pacer = None if lockstep else Pacer(exp.ts, opts.timer, opts.spin_us * 1e-6)
        next_progress = time.monotonic() + PROGRESS_EVERY_S
        k = 0
        t_start = time.monotonic()  # the plant's own timing of the run (bench/loop_rate.py)
        try:
            for k in range(n):
                state = self._tick(k, state, resender, pacer)
                if time.monotonic() > next_progress:
                    next_progress += PROGRESS_EVERY_S
                    self.status.say("running", k, ticks=n)
                    self._publish_side(k, pacer)
            k = n
            self._finish(n, time.monotonic() - t_start, pacer)
            return 0
        except Stop:
            self.status.say("stopped", k, ticks=n)
            self.log.info("stopped at tick %d", k)
            return 0
        finally:
            if resender is not None:
                resender.close()
            self.status.close()
            self.token.undeclare()

    def _finish(self, n: int, wall: float, pacer: Pacer | None) -> None:
        if self.pace.sub is not None and n and not self.pace.wait_receipt(
                n - 1, FINAL_RECEIPT_S, n, self._drain):
            self.log.warning("done, but the logger has written plant/applied only up to tick %d "
                             "of %d", self.pace.written, n - 1)
        stats = {**self._publish_side(n, pacer), "wall_s": wall, "rate_hz": n / max(wall, 1e-9),
                 "log_waits": self.pace.waits}
        self.status.say("done", n, ticks=n, **stats)
        self.log.info("done: %d ticks; %s", n, stats)

    def _publish_side(self, k: int, pacer: Pacer | None) -> dict[str, Any]:
        stats: dict[str, Any] = {"rejected": self.rejects.total, "late": self.late,
                                 "saturated": self.saturated}
        if pacer is not None:
            stats.update(pacer.stats())
            self.pub_timing.put(codec.encode({"k": k, "t": k * self.exp.ts, **stats}))
        self.pub_rejects.put(codec.encode({"k": k, "t": k * self.exp.ts, **self.rejects.as_dict()}))
        return stats


def main(exp: Experiment, args: argparse.Namespace) -> int:
    conf = bus.config_from_args(args, exp.bus)
    with bus.session(conf, "plant", args.connect_timeout) as s:
        return PlantService(exp, s, PlantOptions.of(exp, args), bus.mode_of(conf) == "client").run()
