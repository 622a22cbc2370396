"""The reference service: publishes ``r_k`` at least ``window`` ticks ahead of the plant.

It follows the plant's ``plant/clock`` (a tick every ``every`` ticks), publishing up to
``k + window + every`` on each, so it never runs away from a slow loop, wakes only once per
``every`` ticks, and a precompensator can read ``r_{k+m}`` for ``m <= window``. The signal can
be replaced while running: a config put ``{"signal": [...]}`` takes effect from the first tick
not yet published. A query on ``reference/history`` with ``{"from": K, "to": J}`` answers
``{"from": K, "r": [r_K, ...]}`` for the ticks of [K, J) already published (at most
``HISTORY_MAX``): what a controller restarted mid-run missed, the same numbers as on the bus.
With ``--state FILE`` (``up`` gives one in the run's logs) a restarted reference goes on where the
dead one stopped: from the first tick it had not published, with the signals replaced at run time.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from services.algorithms.references.signals import DEFAULT_WINDOW, validate_components
from services.core import bus, codec, messages
from services.core.experiment import Experiment, ExperimentError
from services.core.keys import Keys
from services.core.runtime import ConfigEndpoint, Stop, declare_alive, setup_logging

MAX_EVERY = 1000  # a clock claiming more would make us publish far ahead for nothing
HISTORY_MAX = 4096  # r values in one history reply
REJECTS_S = 2.0  # rejects/reference at most this often while new ones come (and at the end)


class State:
    """``--state FILE``: its first line holds the first tick not yet published and the last tick
    of the burst under way (rewritten in place before each r is put), the next lines each signal
    replaced at run time (JSON, appended). Plain syscalls, no buffer: what was written survives a
    SIGKILL. A restarted reference never puts an r twice; one put between the write and the death is
    lost, and a controller asks the history for it. Without it a restarted reference reverted a
    replaced signal and published again the ~30 r the dead one had sent ahead."""

    WIDTH = 48

    def __init__(self, path: str | None) -> None:
        self.path = Path(path) if path else None
        self.fd: int | None = None

    def load(self) -> tuple[int, int, list[tuple[int, list[Any]]]]:
        """(first tick not published, last of its burst, [(from tick, signal), ...]) of a
        previous process; (0, -1, []) without one."""
        if self.path is None or not self.path.exists():
            return 0, -1, []
        first, *rest = self.path.read_text().splitlines() or ["0 -1"]
        try:
            next_k, upto = (int(x) for x in first.split())
            done = [json.loads(line) for line in rest if line.strip()]
            return next_k, upto, [(int(d["from"]), d["signal"]) for d in done]
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"--state {self.path}: not a reference state file ({exc}); remove it "
                             "to start from tick 0 with the experiment's signal") from None

    def open(self, next_k: int, upto: int) -> None:
        if self.path is not None:
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            self.save(next_k, upto)

    def save(self, next_k: int, upto: int) -> None:
        if self.fd is not None:
            os.pwrite(self.fd, f"{next_k} {upto}".ljust(self.WIDTH - 1).encode() + b"\n", 0)

    def replaced(self, k: int, signal: list[Any]) -> None:
        if self.fd is not None:
            os.lseek(self.fd, 0, os.SEEK_END)
            os.write(self.fd, (json.dumps({"from": k, "signal": signal}) + "\n").encode())

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)


class ReferenceService:
    def __init__(self, exp: Experiment, s: zenoh.Session, args: argparse.Namespace) -> None:
        self.exp = exp
        self.log = setup_logging("reference", args.verbose)
        self.keys = k = Keys(exp.loop)
        self.window = args.window
        self.ref = exp.reference_signal()
        self.rejects = codec.Rejects(self.log)
        self.state = State(args.state)
        self.next_k, self.upto, replaced = self.state.load()
        self.replayed = len(replaced)
        for k0, signal in replaced:  # a previous process's run-time changes, in order
            self.ref.replace_from(k0, signal)
        if self.next_k or replaced:
            self.log.info("going on from %s: r_%d next, %d signal(s) replaced at run time",
                          args.state, self.next_k, len(replaced))
        self.state.open(self.next_k, self.upto)
        self.clocked = False  # a clock came: from then on we know where the loop is
        self._told = (0, -REJECTS_S)  # (rejects.total, monotonic time) of the last rejects/reference
        self.pub_r = bus.publisher(s, k.r)
        self.pub_rejects = bus.publisher(s, k.rejects("reference"))
        self.sub_clock = s.declare_subscriber(k.clock)
        self.config = ConfigEndpoint(s, k.config("reference"), self._params, self._validate, self.log)
        self.lock = threading.Lock()  # the signal's schedule: replaced here, read by history
        self.history = s.declare_queryable(k.r_history, self._on_history)
        self.exp_token = bus.announce(s, exp, "reference")
        self.token = declare_alive(s, k.alive("reference"))

    def _params(self) -> dict[str, Any]:
        return {"signal": self.ref.components_at(self.next_k), "window": self.window}

    def _validate(self, changes: dict[str, Any]) -> dict[str, Any]:
        if set(changes) != {"signal"}:
            raise ValueError('expected {"signal": [ {kind: ...}, ... ]}')
        try:
            validate_components(changes["signal"])
        except ValueError as exc:
            raise ValueError(f"signal{exc}") from None
        return {"signal": changes["signal"], "window": self.window}

    def _on_history(self, query: zenoh.Query) -> None:
        key = self.keys.r_history
        try:
            req = codec.decode(query.payload.to_bytes() if query.payload else b"",
                               {"from": "int", "to": "int"})
            lo, hi = req["from"], min(req["to"], self.next_k, req["from"] + HISTORY_MAX)
            if lo < 0:
                raise codec.Reject("negative_tick", str(lo))
            with self.lock:
                rs = [self.ref.at(j) for j in range(lo, max(lo, hi))]
            query.reply(key, codec.encode({"from": lo, "r": rs}),
                        encoding=zenoh.Encoding(codec.ENCODING))
        except codec.Reject as r:
            self.rejects.add(key, r.reason, str(r))
            query.reply_err(codec.encode({"error": f"{r.reason}: {r}", "key": key}),
                            encoding=zenoh.Encoding(codec.ENCODING))

    def _publish_rejects(self, final: bool = False) -> None:
        """rejects/reference: at the end, and while new rejections come at most every REJECTS_S
        (docs/topics.md: periodically while there are any), so a live viewer sees them."""
        total, now = self.rejects.total, time.monotonic()
        if not final and (total == self._told[0] or now - self._told[1] < REJECTS_S):
            return
        self._told = (total, now)
        self.pub_rejects.put(codec.encode({"k": self.next_k, "t": self.next_k * self.exp.ts,
                                           **self.rejects.as_dict()}))

    def _publish_upto(self, upto: int) -> None:
        self.upto = upto
        while self.next_k <= upto:
            j = self.next_k
            self.state.save(j + 1, upto)  # before the put: a death between loses r_j, never repeats it
            self.pub_r.put(codec.encode(messages.r_msg(j, j * self.exp.ts, self.ref.at(j))))
            self.next_k += 1

    def run(self) -> int:
        last = self.exp.ticks + self.window
        try:
            if self.replayed:  # say what is in force again: the replaced signal, not the file's
                self.config.applied(self.next_k)
            if self.next_k and self.exp.mode == "lockstep":
                # a lockstep plant may wait for an r past the dead one's last (it stood at tick
                # 241 with r up to 240), and sends no clock until it has it: one window now.
                # (Realtime goes on, and its next clock comes within CLOCK_EVERY ticks.)
                self._publish_upto(min(max(self.upto, self.next_k + self.window), last))
            while self.next_k <= last:
                self._publish_rejects()
                sample = self.sub_clock.recv()
                try:
                    clock = codec.decode(sample.payload.to_bytes(), codec.CLOCK_FIELDS)
                except codec.Reject as r:
                    self.rejects.add(self.keys.clock, r.reason, str(r))
                    continue
                if not 1 <= clock["every"] <= MAX_EVERY:
                    self.rejects.add(self.keys.clock, "bad_every", str(clock["every"]))
                    continue
                if not self.clocked and 0 < clock["k"] <= self.exp.ticks:
                    # restarted in a running loop: what came before was published by the one
                    # that died (a controller that lacks some asks our history for it), up to
                    # the tick its --state says
                    self.next_k = max(self.next_k, clock["k"])
                    self.log.info("joined a running loop at tick %d; r_%d next", clock["k"],
                                  self.next_k)
                self.clocked = True
                for ch in self.config.take():
                    with self.lock:
                        self.ref.replace_from(self.next_k, ch["signal"])
                    self.state.replaced(self.next_k, ch["signal"])
                    self.log.info("signal replaced from tick %d", self.next_k)
                    self.config.applied(self.next_k)
                self._publish_upto(min(clock["k"] + self.window + clock["every"], last))
            self.log.info("published r_0..r_%d", self.next_k - 1)
            # stay on the bus until stopped, so late config queries get answers
            while True:
                self._publish_rejects()
                self.sub_clock.recv()
        except Stop:
            return 0
        finally:
            self._publish_rejects(final=True)
            self.state.close()
            self.token.undeclare()


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--window", type=int, default=DEFAULT_WINDOW, metavar="N",
                   help=f"publish up to N ticks ahead of the plant (default {DEFAULT_WINDOW})")
    p.add_argument("--state", metavar="FILE",
                   help="keep the first tick not yet published and the signals replaced at run "
                        "time in FILE, and go on from it when started again (`up` passes one)")


def main(exp: Experiment, args: argparse.Namespace) -> int:
    try:
        State(args.state).load()
    except ValueError as exc:
        raise ExperimentError(str(exc)) from None
    conf = bus.config_from_args(args, exp.bus)
    with bus.session(conf, "reference", args.connect_timeout) as s:
        return ReferenceService(exp, s, args).run()
