"""``adaptlab up``'s supervisor: notices a dead child, restarts it by its policy, says so.

The policy is services/core/supervision.py (pure); this side owns the processes. Each death and
restart is printed, published on ``run/supervisor`` (so it is in the log), and listed at the end.
A restarted logger writes into ``<out>.partN.mcap``; ``join_parts`` makes one log again.
"""

from __future__ import annotations

import sys
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import zenoh

from services.core import bus, codec
from services.core.supervision import Supervision, tick_at

# without these the loop cannot go on: not restarting them ends the run (with two routers,
# either one alone is not vital)
VITAL = ("reference", "router")
CLOCKS_KEPT = 4  # the plant's newest clock messages, to date a death


class Supervisor:
    def __init__(self, sup: Supervision, kids: Any, out: Path,
                 vital: tuple[str, ...] = VITAL) -> None:
        self.sup = sup
        self.vital = vital
        self.clocks: deque[tuple[int, float]] = deque(maxlen=CLOCKS_KEPT)
        self.left: dict[str, float] = {}  # service -> when its token went (its death, if it died)
        self.kids = kids
        self.out = out
        self.restarts: Counter[str] = Counter()
        self.handled: set[int] = set()  # pids whose death was dealt with
        self.pending: dict[str, tuple[float, float]] = {}  # name -> (due, delay)
        self.events: list[dict[str, Any]] = []
        self.parts: list[Path] = []  # the logger's part files, in order
        self.pub: zenoh.Publisher | None = None
        self.session: zenoh.Session | None = None  # pub's: events also wait for its router
        self.hold_until = 0.0  # events wait until then: a death may come with a router loss
        self.loggers: set[str] = set()  # alive (their tokens): events wait for one to log them
        self.unsent: list[dict[str, Any]] = []

    def on_alive(self, sample: zenoh.Sample) -> None:
        """Every service's token (Zenoh's thread): when one left, and which loggers are alive."""
        key = str(sample.key_expr)
        name = key.split("/alive/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.left.pop(name, None)
            if name == "logger":
                self.loggers.add(key)
            return
        self.left[name] = time.monotonic()
        if name == "logger":
            self.hold_until = time.monotonic() + bus.LOSS_SETTLE_S
            self.loggers.discard(key)

    def on_clock(self, sample: zenoh.Sample) -> None:
        """The plant's clock (Zenoh's thread), every 10 ticks: what dates a death."""
        try:
            k = codec.decode(sample.payload.to_bytes(), codec.CLOCK_FIELDS)["k"]
        except codec.Reject:
            return
        self.clocks.append((k, time.monotonic()))

    def death_tick(self, name: str, now: float, fallback: int) -> int:
        """The plant's tick when ``name`` died: when its token went (a SIGKILL's is seen in
        milliseconds), else now (its exit noticed by the poll), by the plant's clock."""
        t = self.left.pop(name, now)
        k = tick_at(list(self.clocks), t if now - t < 1.0 else now)
        return fallback if k is None else k

    def _flush(self) -> None:
        """Events are kept until a logger is on the bus (a logger's own death and restart are
        published once the next one listens)."""
        if time.monotonic() < self.hold_until:
            return
        if self.pub is not None and self.loggers and self.session and bus.routed(self.session):
            for ev in self.unsent:
                self.pub.put(codec.encode(ev))
            self.unsent.clear()

    def drain(self) -> None:
        """At the run's end, while the logger still runs: the events held for a departure's
        settle time."""
        wait = self.hold_until - time.monotonic()
        if self.unsent and wait > 0:
            time.sleep(wait)
        self._flush()

    def _event(self, state: str, service: str, k: int, **extra: Any) -> None:
        ev = {"state": state, "service": service, "k": k, **extra}
        self.events.append(ev)
        self.unsent.append(ev)
        self._flush()

    def check(self, k: int) -> str | None:
        """Deal with children that died since the last call and restarts that are due; returns
        why the run must end, or None."""
        now = time.monotonic()
        for name, p in list(self.kids.procs.items()):
            code = p.poll()
            if code is None or p.pid in self.handled or name == "plant":
                continue
            self.handled.add(p.pid)
            self.hold_until = now + bus.LOSS_SETTLE_S  # the router's death, or with the router's
            if name.startswith("precomp/") and code == 0:
                continue  # a precompensator that left on schedule ([precomp].leave_t)
            at = self.death_tick(name, now, k)
            delay = self.sup.delay(name, code, self.restarts[name])
            if name == "logger":  # its token may not be gone yet: this event waits for the next
                self.loggers.clear()
            self._event("died", name, at, code=code)
            if delay is None:
                why = ("it exited cleanly" if code == 0 else
                       f"its policy is {self.sup.policy(name)}" if self.sup.policy(name) == "never"
                       else f"it was restarted {self.restarts[name]} times already (max_restarts)")
                self._event("not_restarted", name, at, why=why)
                msg = f"adaptlab: {name} exited with code {code}; not restarted: {why}"
                if name in self.vital:
                    return f"{msg}; the loop cannot go on without it:\n{self.kids.tail(name)}"
                print(f"{msg}; the run goes on without it", file=sys.stderr)
                continue
            print(f"adaptlab: {name} exited with code {code} at tick {at}; restarting it in "
                  f"{delay:g} s ({self.restarts[name] + 1} of {self.sup.max_restarts})",
                  file=sys.stderr)
            self.pending[name] = (now + delay, delay)
        for name, (due, delay) in list(self.pending.items()):
            if now >= due:
                del self.pending[name]
                at = tick_at(list(self.clocks), now)
                self._restart(name, k if at is None else at, delay)
        self._flush()
        return None

    def _restart(self, name: str, k: int, delay: float) -> None:
        argv, stdout = self.kids.argv[name]
        if name == "logger":  # never over the file it left: a part, joined at the end
            part = self.out.with_name(f"{self.out.stem}.part{len(self.parts) + 1}{self.out.suffix}")
            self.parts.append(part)
            argv = [*argv[:argv.index("--out") + 1], str(part), *argv[argv.index("--out") + 2:]]
        self.restarts[name] += 1
        self.kids.start(name, argv, stdout=stdout)
        self._event("restart", name, k, restart=self.restarts[name], delay=delay)

    def report(self) -> str:
        """One line per death, for the end of the run."""
        lines = []
        for ev in self.events:
            if ev["state"] == "died":
                lines.append(f"  {ev['service']:<22} died at tick {ev['k']} (code {ev['code']})")
            elif ev["state"] == "restart":
                lines.append(f"  {ev['service']:<22} restarted at tick {ev['k']} after "
                             f"{ev['delay']:g} s ({ev['restart']} of {self.sup.max_restarts})")
            else:
                lines.append(f"  {ev['service']:<22} not restarted: {ev['why']}")
        return "supervision:\n" + "\n".join(lines) if lines else ""


def join_parts(out: Path, parts: list[Path]) -> str:
    """The log and the parts a restarted logger wrote, as one complete file at ``out``."""
    from services.logger.recover import join

    existing = [p for p in [out, *parts] if p.exists()]
    tmp = out.with_name(f"{out.stem}.joined{out.suffix}")
    ends, _ = join(existing, tmp)
    tmp.replace(out)
    for p in parts:
        p.unlink(missing_ok=True)
    cut = [f"{p.name} {e.note()}" for p, e in zip(existing, ends, strict=True) if not e.complete]
    return (f"log: joined {len(existing)} parts written by {len(existing)} loggers" +
            (f"; {'; '.join(cut)}" if cut else ""))
