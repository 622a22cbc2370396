"""The precompensator service: ``rf_k = r_{k+m}/b̂`` for an existing, unchanged controller.

It sits between the reference and the loop's controller (thesis ch. IV). Per ``y_k``: read
``r_{k+m}`` (the reference service runs up to ``--window`` ticks ahead), step the pure
``Precompensator`` (update b̂, then rf) and publish ``precomp/<name>/rf`` and ``.../state``. The
controller uses ``rf_k`` as its set-point while this service's liveliness token is on the bus.

Joining a running loop: it missed the ``r`` already published, so it serves from the first tick
``k`` for which it holds ``r_{k-1}`` (what the loop was last fed) and ``r_{k+m}``, skipping the
ticks queued while it started (the loop has passed them); it starts there with b̂ = b0 and its
delay line full of ``r_{k-1}`` (``initial_state(rf0=r_{k-1})``), and publishes
``rf = r_{k+m}/b0`` without adapting (with ``b0 = 1``: the raw reference) until a controller's
state says it used an rf (``rf_used``) ``lag`` ticks back, so however many ticks the controller
takes to notice the token, b̂ adapts only on ticks whose regressor the loop was really fed.
With ``arith = "hc11"`` (the 68HC11 program, which makes its own square reference and starts
from its reset) there is no handover: it serves from that tick with the chip's
``rf = level/ParB0`` at once, a step in the set-point unless the loop's reference already was
the chip's square.
Only once it can serve does it declare ``alive/precomp/<name>``, so the controller never waits
for ticks it cannot serve. From the start of a run (no plant on the bus yet) it declares the token at once and
starts from rest (delay line 0), as ``simulate`` does. Leaving: the token goes away and the
controller ramps back to the raw reference (services/controller/service.py).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from typing import Any

import zenoh

from services.algorithms.registry import build_precomp
from services.controller.inbox import ReferenceBuffer
from services.core import bus, codec, loop, messages
from services.core.experiment import NAME_RE, Experiment, ExperimentError, PrecompSpec
from services.core.keys import Keys, run_tick_limit
from services.core.runtime import ConfigEndpoint, Stop, alive_names, declare_alive, setup_logging, wait_alive

R_WAIT_S = 5.0  # how long y_k waits for r_{k+m} before the tick is reported stuck


class PrecompService:
    def __init__(self, exp: Experiment, spec: PrecompSpec, s: zenoh.Session,
                 args: argparse.Namespace) -> None:
        self.exp = exp
        self.spec = spec
        self.s = s
        self.log = setup_logging(spec.name[:10], args.verbose)
        self.keys = k = Keys(exp.loop)
        self.pre = build_precomp(spec.arith, spec.params, exp.ts)  # float64 or the hc11 program
        self.rejects = codec.Rejects(self.log)
        self.pub_rf = bus.publisher(s, k.rf(spec.name))
        self.pub_state = bus.publisher(s, k.precomp_state(spec.name))
        self.pub_rejects = bus.publisher(s, k.rejects(f"precomp/{spec.name}"))
        # subscribe before anything else, so a loop started after us is seen from r_0 and y_0
        self.refs = ReferenceBuffer(k, self.rejects, run_tick_limit(exp.ticks))
        self.sub_r = s.declare_subscriber(k.r, self.refs.on_sample)
        self.sub_y = s.declare_subscriber(k.y)
        self.config = ConfigEndpoint(s, k.config(f"precomp/{spec.name}"), lambda: self.pre.params(),
                                     self._validate, self.log)
        self.token: zenoh.LivelinessToken | None = None
        self.handover = False  # holding b̂ = b0 after a live join, until the controller uses rf
        self.first_served: int | None = None
        self.rf_from: int | None = None  # the first tick >= first_served a controller used rf
        self.bhat = self.pre.b0
        self.warmup = 0  # ticks seen but not served while joining (their r was published before us)
        self.join_k = loop.tick_of(spec.join_t, exp.ts)
        self.leave_k = loop.tick_of(spec.leave_t, exp.ts)
        self.exp_token = bus.announce(s, exp, f"precomp/{spec.name}")
        self.joined_live = "plant" in alive_names(s, k.alive(), f"{k.root}/alive/")
        if self.joined_live:
            self.sub_states = s.declare_subscriber(f"{k.root}/controller/*/state", self._on_state)
        if not self.joined_live:
            self.token = declare_alive(s, k.alive(f"precomp/{spec.name}"))
        self._check_window(args.startup_timeout)

    def _on_state(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: the first controller state at or after our first tick that used rf."""
        first = self.first_served
        if first is None or self.rf_from is not None:
            return
        try:
            msg = codec.decode_any(sample.payload.to_bytes())
        except codec.Reject:
            return  # the controller's own garbled output is not ours to count
        k = msg.get("k")
        if msg.get("rf_used") == 1 and isinstance(k, int) and k >= first:
            self.rf_from = k

    def _validate(self, changes: dict[str, Any]) -> dict[str, Any]:
        if "m" in changes and changes["m"] != self.pre.m:
            # r_{k+m} is read from a buffer pruned below k+m: a smaller m would need r already gone
            raise ValueError("m: cannot change while running (restart the precompensator)")
        return self.pre.with_params(**changes).params()

    def _check_window(self, timeout: float) -> None:
        """m <= the reference service's window, asked from the running reference itself."""
        k = self.keys
        wait_alive(self.s, k.alive(), f"{k.root}/alive/", {"reference"}, self.log, timeout)
        window = None
        for reply in self.s.get(k.config("reference"), timeout=5.0):
            if reply.ok is not None:
                window = codec.decode_any(reply.ok.payload.to_bytes()).get("window")
        if not isinstance(window, int):
            self.log.warning("the reference did not say its window; assuming m = %d fits", self.pre.m)
        elif self.pre.m > window:
            raise ExperimentError(f"{self.exp.path}: [precomp].m: expected at most the reference "
                                  f"service's window ({window} ticks), got {self.pre.m}")

    def _start(self, k: int) -> Any:
        """Initial state for the first tick served (loop.join_state), or None if ``k`` cannot be
        served yet (joined live and missed r_{k-1}: wait for a tick whose r we have seen)."""
        r_last = self.refs.get(k - 1, 0.0) if k else 0.0
        if r_last is None:
            self.warmup += 1
            return None
        state, self.handover = loop.join_state(self.pre, k, r_last)
        self.first_served = k
        if self.join_k is not None:  # scheduled: the controller uses rf from that very tick
            self.rf_from = self.join_k
        return state

    def _next_y(self, catch_up: bool) -> dict[str, Any] | None:
        """The next y, decoded; None (counted) if garbled. ``catch_up``: joining, the y queued
        while we started up (seconds on a loaded machine, hundreds of lockstep ticks) belong to
        ticks the loop has passed without us; serving them would announce us far behind the
        loop and adapt b̂ on ticks whose set-point was never ours. Serve the newest tick."""
        sample = self.sub_y.recv()
        while catch_up and (newer := self.sub_y.try_recv()) is not None:
            sample = newer
        try:
            return codec.decode(sample.payload.to_bytes(), codec.Y_FIELDS)
        except codec.Reject as r:
            self.rejects.add(self.keys.y, r.reason, str(r))
            return None

    def _serve(self, state: Any, msg: dict[str, Any]) -> Any:
        """Tick k: rf_k from r_{k+m} and y_k (loop.precomp_step), published; the new state, or
        None when r_{k+m} never came (counted)."""
        k = msg["k"]
        r_ahead = self.refs.get(k + self.pre.m, R_WAIT_S)
        if r_ahead is None:
            self.rejects.add(self.keys.y, "no_reference", f"r_{k + self.pre.m} never came")
            return None
        for ch in self.config.take():
            self.pre = self.pre.with_params(**ch)
            self.config.applied(k)
            self.log.info("tick %d: parameters changed: %s", k, ch)
        if self.handover and loop.adapts(self.handover, k, self.pre.lag, self.rf_from):
            self.handover = False
            self.log.info("tick %d: adapting (the controller uses rf since tick %d)", k, self.rf_from)
        state, out = loop.precomp_step(self.pre, state, r_ahead, msg["y"], self.handover)
        self.bhat = out["bhat"]
        if self.token is None:  # joined live: announce only once ticks can be served
            self.token = declare_alive(self.s, self.keys.alive(f"precomp/{self.spec.name}"))
        self.pub_rf.put(codec.encode(messages.rf_msg(k, msg["t"], out["rf"])))
        self.pub_state.put(codec.encode(messages.state_msg(k, msg["t"], out)))
        return state

    def run(self) -> int:
        state: Any = None  # PrecompState, or the hc11 chip's bytes snapshot
        last_k = -1
        steps = 0
        self.log.info("%s ready (gamma %g, b0 %g, [%g, %g], m %d)%s", self.spec.name, self.pre.gamma,
                      self.pre.b0, self.pre.bmin, self.pre.bmax, self.pre.m,
                      "; joining a running loop" if self.joined_live else "")
        try:
            while True:
                msg = self._next_y(self.joined_live and (state is None or self.handover))
                if msg is None:
                    continue
                k = msg["k"]
                if k <= last_k:  # the plant asking again (the controller has rf_k) or stale
                    if k < last_k:
                        self.rejects.add(self.keys.y, "stale_tick", f"got {k} after {last_k}")
                    continue
                phase = loop.precomp_phase(k, self.join_k, self.leave_k)
                if phase == "before":  # keep r pruned to the loop's tick until the join
                    self.refs.get(k - 1, 0.0)
                    continue
                if phase == "after":
                    self.log.info("tick %d: leaving as scheduled ([precomp].leave_t)", k)
                    break
                if state is None:
                    state = self._start(k)
                    if state is None:
                        continue
                    self.log.info("serving from tick %d (b̂ = %g, after %d warm-up ticks)",
                                  k, self.pre.b0, self.warmup)
                served = self._serve(state, msg)
                if served is None:
                    continue
                state, last_k, steps = served, k, steps + 1
                if steps % 1000 == 0 and self.rejects.total:
                    self._publish_rejects(k)
        except Stop:
            pass
        finally:
            # stop receiving y first: the loop goes on without us, and a full, unread queue blocks
            # Zenoh's receive task, so closing the session would time out (10 s, then exit 1)
            self.sub_y.undeclare()
            if self.token is not None:
                self.token.undeclare()  # the controller sees it go and ramps back to r
            self._publish_rejects(last_k)
            time.sleep(0.05)  # let the token's withdrawal and the last messages leave
        self.log.info("leaving after %d steps (last tick %d, b̂ = %s, %d rejected)", steps,
                      last_k, f"{self.bhat:.6g}" if state is not None else "-", self.rejects.total)
        return 0

    def _publish_rejects(self, k: int) -> None:
        self.pub_rejects.put(codec.encode({"k": max(k, 0), "t": max(k, 0) * self.exp.ts,
                                           **self.rejects.as_dict()}))


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--name", help="topic name precomp/<NAME>/... (default: [precomp].name)")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="give up if the reference is not on the bus after S seconds")


def main(exp: Experiment, args: argparse.Namespace) -> int:
    if exp.precomp is None:
        raise ExperimentError(f"{exp.path}: [precomp]: expected a table (gamma, b0, bmin, bmax, m)")
    spec = exp.precomp
    if args.name:
        if not NAME_RE.match(args.name):
            raise ExperimentError(f"--name: expected letters, digits, '_' or '-', got {args.name!r}")
        spec = replace(spec, name=args.name)
    conf = bus.config_from_args(args, exp.bus)
    with bus.session(conf, f"precomp {spec.name}", args.connect_timeout) as s:
        return PrecompService(exp, spec, s, args).run()
