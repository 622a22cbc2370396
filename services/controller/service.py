"""The controller service: computes ``u_k`` from ``y_k`` and ``r_k`` with a pure algorithm.

Inputs are keyed by tick, so arrival order does not matter: ``r`` runs ahead and is buffered;
each ``y_k`` triggers one step. A repeated ``y_k`` (the plant re-asking) is answered with the
cached ``u_k`` without stepping again; older or garbled ticks are counted and dropped.

With a precompensator on the bus (its token ``alive/precomp/<name>``) the set-point is its
``rf_k`` (``precomp/*/rf``), waited for ``--rf-wait`` s; without one, or when ``rf_k`` does not
come, the raw ``r_k``. When rf stops, the last offset ``rf - r`` is ramped to 0 over
``--rf-ramp`` s, so the precompensator's departure does not step the plant (docs/precomp.md).
Each state says whether the tick's set-point was an rf (``rf_used``): a precompensator joining a
running loop holds b̂ until it sees one.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import zenoh

from services.algorithms.precomp.transitions import RAMP_S, Ramp, ramp_ticks
from services.algorithms.registry import build_controller
from services.controller.inbox import ReferenceBuffer, SetpointBuffer, StateBuffer
from services.core import bus, codec, loop, messages
from services.core.experiment import ControllerSpec, Experiment
from services.core.keys import Keys, run_tick_limit
from services.core.runtime import ConfigEndpoint, Stop, declare_alive, setup_logging

R_WAIT_S = 5.0  # how long a y_k waits for its r_k before the tick is reported stuck
# A new owner adopts its predecessor's state of tick k-1. Lockstep waits for exactly that one
# (it keeps the run = simulate); realtime takes the newest it has: the predecessor published
# k-1 a period ago if it lived, and waiting for a dead one's would miss deadlines (issue 10).
HANDOVER_WAIT_LOCKSTEP_S = 5.0
HISTORY_WAIT_S = 2.0  # the reference's reply with the r a late joiner missed


class ControllerService:
    def __init__(self, exp: Experiment, spec: ControllerSpec, s: zenoh.Session,
                 args: argparse.Namespace, conf: zenoh.Config) -> None:
        self.exp = exp
        self.spec = spec
        self.s = s
        # the reference's history is asked on a session of its own: a late joiner's y queue is
        # full (its receive task waits for room in it), so a reply on the loop's session would
        # wait behind the y's for as long as we wait for the reply
        self.conf = conf
        self.history: zenoh.Session | None = None
        self.log = setup_logging(spec.name[:10], args.verbose)
        self.keys = k = Keys(exp.loop)
        self.ctrl = build_controller(spec.algorithm, exp.ts, spec.params, spec.arith)
        self.rejects = codec.Rejects(self.log)
        self.pub_u = bus.publisher(s, k.u(spec.name))
        self.pub_state = bus.publisher(s, k.state(spec.name))
        self.pub_rejects = bus.publisher(s, k.rejects(f"controller/{spec.name}"))
        self.tick_limit = limit = run_tick_limit(exp.ticks)
        self.y_at = time.monotonic()  # when the last y taken came (loop.y_follows)
        self.refs = ReferenceBuffer(k, self.rejects, limit)
        self.sub_r = s.declare_subscriber(k.r, self.refs.on_sample)
        self.sub_y = s.declare_subscriber(k.y)
        self.rfs = SetpointBuffer(k, self.rejects, limit)
        self.sub_rf = s.declare_subscriber(k.rf(), self.rfs.on_sample)
        self.sub_pre = s.liveliness().declare_subscriber(k.alive("precomp/**"), self.rfs.on_alive,
                                                         history=True)
        self.rf_wait = args.rf_wait if args.rf_wait is not None else (
            R_WAIT_S if exp.mode == "lockstep" else exp.ts / 4)
        ramp_s = args.rf_ramp if args.rf_ramp is not None else (
            exp.precomp.ramp if exp.precomp is not None else RAMP_S)
        self.ramp_n = ramp_ticks(ramp_s, exp.ts)
        self.ramp = Ramp()  # the set-point's way back from rf to r (transitions.py)
        self.join_k = loop.tick_of(exp.precomp.join_t, exp.ts) if exp.precomp is not None else None
        self.config = ConfigEndpoint(s, k.config(f"controller/{spec.name}"),
                                     lambda: self.ctrl.params(), self._validate, self.log)
        # other controllers' states: a handover adopts the previous owner's (handover.py)
        self.peers = StateBuffer(spec.name, {c.name for c in exp.controllers}, self.rejects)
        self.sub_peers = s.declare_subscriber(f"{k.root}/controller/*/state", self.peers.on_sample,
                                              allowed_origin=zenoh.Locality.REMOTE)
        self.exact_handover = exp.mode == "lockstep"
        self.exp_token = bus.announce(s, exp, f"controller/{spec.name}")
        self.token = declare_alive(s, k.alive(f"controller/{spec.name}"))

    def _validate(self, changes: dict[str, Any]) -> dict[str, Any]:
        return self.ctrl.with_params(**changes).params()

    def _setpoint(self, k: int, r: float) -> tuple[float, int]:
        """The tick's set-point (loop.setpoint): rf_k if a live precompensator sends it in time,
        else r_k plus the ramping offset; and whether it was rf_k."""
        if not (self.rfs.alive or self.ramp.left):  # two attribute reads without a precomp
            return r, 0
        if loop.precomp_phase(k, self.join_k, None) == "before":  # a scheduled join: not yet
            return r, 0
        alive = bool(self.rfs.alive)
        rf = self.rfs.get(k, self.rf_wait) if alive else None
        if rf is None and alive and self.rfs.alive:
            self.rejects.add(self.keys.rf(), "no_rf", f"rf_{k} not within {self.rf_wait} s")
        self.ramp, sp, rf_used = loop.setpoint(self.ramp, r, rf, self.ramp_n)
        return sp, rf_used

    def _next_y(self, last_k: int) -> dict[str, Any] | None:
        """The next y from the plant, decoded; None (counted) if garbled or forged."""
        sample = self.sub_y.recv()
        try:
            msg = codec.decode(sample.payload.to_bytes(), codec.Y_FIELDS, codec.Y_OWNER)
        except codec.Reject as r:
            self.rejects.add(self.keys.y, r.reason, str(r))
            return None
        now = time.monotonic()
        if not loop.y_follows(msg["k"], last_k, now - self.y_at, self.tick_limit):
            self.rejects.add(self.keys.y, "future_tick", f"got {msg['k']} after {last_k}")
            return None
        self.y_at = now
        return msg

    def _take_over(self, seat: loop.Seat, previous: str, k: int) -> loop.Seat:
        """Handed the actuator at tick k: adopt ``previous``'s state of tick k-1. Lockstep waits
        for exactly that one (the run = simulate); realtime takes the newest it has."""
        prev = (self.peers.get(previous, k - 1, HANDOVER_WAIT_LOCKSTEP_S)
                if self.exact_handover else self.peers.newest(previous, k - 1))
        if prev is None:
            self.log.warning("tick %d: no state of %s up to tick %d to take over; starting from "
                             "my own", k, previous, k - 1)
        self.log.info("tick %d: driving the actuator (after %s, its state of tick %s)", k,
                      previous, prev["k"] if prev else "-")
        return loop.adopt(self.ctrl, seat, prev)

    def _reference(self, k: int) -> float | None:
        """r_k: from the inbox, else (missed: we joined late, or it was lost) from the
        reference's history; None (counted) if it never comes."""
        r = self.refs.get(k, R_WAIT_S)
        if r is None and self.refs.lost(k) and self._backfill(k):
            r = self.refs.get(k, 0.0)
        if r is None:
            joining = self.refs.first is not None and k < self.refs.first
            self.rejects.add(self.keys.y, "before_join" if joining else "no_reference",
                             f"r_{k} {'was published before we joined' if joining else 'never came'}")
        return r

    def _tick(self, seat: loop.Seat, msg: dict[str, Any]) -> tuple[loop.Seat, bool]:
        """One y_k through the kernel (loop.on_y, adopts_from, step); whether it stepped."""
        k, owner, epoch, name = msg["k"], msg.get("owner"), msg.get("epoch", 0), self.spec.name
        seat, action = loop.on_y(seat, k, owner)
        if action == "resend":  # the plant asks again: same answer, no second step
            self.pub_u.put(codec.encode(messages.u_msg(k, *seat.last_u, name, epoch)))
        if action == "stale":
            self.rejects.add(self.keys.y, "stale_tick", f"got {k} after {seat.last_k}")
        if action != "step":
            return seat, False
        previous = loop.adopts_from(seat, owner)
        if previous is not None:
            seat = self._take_over(seat, previous, k)
        r = self._reference(k)
        if r is None:
            return seat, False
        sp, rf_used = self._setpoint(k, r)
        for ch in self.config.take():
            self.ctrl = self.ctrl.with_params(**ch)
            self.config.applied(k)
            self.log.info("tick %d: parameters changed: %s", k, ch)
        seat, out = loop.step(self.ctrl, seat, k, msg["t"], sp, msg["y"], owner)
        # state first: a standby taking over at k+1 needs this tick's θ even if we die
        self.pub_state.put(codec.encode(messages.state_msg(
            k, msg["t"], loop.state_fields(out, bool(seat.was_active), rf_used))))
        if seat.was_active:
            self.pub_u.put(codec.encode(messages.u_msg(k, msg["t"], out["u"], name, epoch)))
        return seat, True

    def run(self) -> int:
        seat = loop.seat(self.ctrl, self.spec.name)
        steps = 0
        self.log.info("%s (%s, %s) ready", self.spec.name, self.spec.algorithm, self.spec.arith)
        try:
            while True:
                msg = self._next_y(seat.last_k)
                if msg is None:
                    continue
                seat, stepped = self._tick(seat, msg)
                steps += stepped
                if stepped and steps % 1000 == 0 and self.rejects.total:
                    self._publish_rejects(seat.last_k)
        except Stop:
            self._publish_rejects(seat.last_k)
            self.log.info("stopped after %d steps (last tick %d, %d rejected)",
                          steps, seat.last_k, self.rejects.total)
            return 0
        finally:
            if self.history is not None:
                self.history.close()
            # a loop that goes on without us (a standby or a swapped-out controller leaving) fills
            # an unread queue, which blocks Zenoh's receive task and makes the session's close
            # time out: stop receiving y first
            self.sub_y.undeclare()
            self.token.undeclare()

    def _backfill(self, k: int) -> bool:
        """r_k will not come (we joined a running loop, or a router restart lost it): ask the
        reference for it and the ticks after it up to the latest received, the same numbers."""
        last = self.refs.last
        assert last is not None
        try:
            if self.history is None:  # see __init__
                self.history = zenoh.open(self.conf)
            replies = self.history.get(self.keys.r_history, timeout=HISTORY_WAIT_S,
                                       payload=codec.encode({"from": k, "to": last}))
            for reply in replies:
                if reply.ok is None:
                    continue
                msg = codec.decode_any(reply.ok.payload.to_bytes())
                codec.validate(msg, {"from": "int"})
                rs = msg.get("r")
                if isinstance(rs, list) and self.refs.backfill(msg["from"], rs):
                    self.log.info("tick %d: r_%d..r_%d missed (joined late, or lost); from the "
                                  "reference's history", k, msg["from"], msg["from"] + len(rs) - 1)
                    return True
        except codec.Reject as r:
            self.rejects.add(self.keys.r_history, r.reason, str(r))
        return False

    def _publish_rejects(self, k: int) -> None:
        self.pub_rejects.put(codec.encode({"k": max(k, 0), "t": max(k, 0) * self.exp.ts,
                                           **self.rejects.as_dict()}))


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--name", help="which controller of the experiment to run (default: the owner)")
    p.add_argument("--rf-wait", type=float, default=None, metavar="S",
                   help="with a precompensator alive, wait S s for rf_k before using r_k "
                        "(default 5 in lockstep, where it ends at once if the precompensator "
                        "leaves; ts/4 in realtime)")
    p.add_argument("--rf-ramp", type=float, default=None, metavar="S",
                   help="when rf stops, ramp the set-point from rf back to r over S s "
                        "(default: the experiment's [precomp].ramp, 2 s)")


def main(exp: Experiment, args: argparse.Namespace) -> int:
    name = args.name or exp.owner
    specs = {c.name: c for c in exp.controllers}
    if name not in specs:
        raise SystemExit(f"{exp.path}: no controller named {name!r}; have {sorted(specs)}")
    conf = bus.config_from_args(args, exp.bus)
    with bus.session(conf, f"controller {name}", args.connect_timeout) as s:
        return ControllerService(exp, specs[name], s, args, conf).run()
