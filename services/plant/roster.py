"""Who is on the bus for the plant: controllers and loggers, from their liveliness tokens.

Filled from Zenoh's thread; the tick loop reads it at the top of each tick (what left, whether
one joined), so the loop kernel's decisions are taken on one thread only.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from services.core.keys import Keys
from services.core.runtime import alive_names, wait_alive


class Roster:
    def __init__(self, s: zenoh.Session, keys: Keys, on_departure: Callable[[], None]) -> None:
        self.s, self.keys = s, keys
        self.alive = {n.removeprefix("controller/") for n in
                      alive_names(s, keys.alive("controller/*"), f"{keys.root}/alive/")}
        self._joined = threading.Event()  # a controller (re)declared its token: give it back?
        self._left: set[str] = set()
        self._lock = threading.Lock()
        self._on_departure = on_departure
        self.loggers: set[str] = set()
        self.logger_back = threading.Event()
        self.sub_ctrl = s.liveliness().declare_subscriber(keys.alive("controller/*"),
                                                          self._on_controller, history=True)
        self.sub_loggers = s.liveliness().declare_subscriber(keys.alive("logger"), self._on_logger,
                                                             history=True)

    def _on_controller(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/controller/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.add(name)
            self._joined.set()
            return
        with self._lock:
            self._left.add(name)
        self.alive.discard(name)
        # Whoever left, not only the owner as this thread sees it: a router restart drops every
        # token at once, and the main thread may be handing the actuator to this very standby
        # right now (it left a standby driving that was gone: 1 in 4 stress runs). The tick
        # loop checks the owner against ``alive`` each tick; this wakes it if it waits for u.
        self._on_departure()

    def _on_logger(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.loggers.add(str(sample.key_expr))
            self.logger_back.set()
        else:
            self.loggers.discard(str(sample.key_expr))

    def take_left(self) -> set[str]:
        """The controllers whose token went away since the last call."""
        with self._lock:
            gone, self._left = self._left, set()
        return gone

    def take_joined(self) -> bool:
        if not self._joined.is_set():
            return False
        self._joined.clear()
        return True

    def wait_for(self, ctrls: set[str], logger: bool, log: logging.Logger, timeout: float) -> None:
        """Until the controllers, the reference and (``logger``) a logger are on the bus."""
        keys = self.keys
        needed = {f"controller/{c}" for c in ctrls} | {"reference"} | ({"logger"} if logger else set())
        wait_alive(self.s, keys.alive(), f"{keys.root}/alive/", needed, log, timeout)
        # seen by the query above; our subscribers' copies may lag it (the owner is checked
        # against ``alive`` every tick)
        t0 = time.monotonic()
        while not ctrls <= self.alive and time.monotonic() - t0 < 5.0:
            time.sleep(0.01)
        while logger and not self.loggers and time.monotonic() - t0 < 5.0:
            self.logger_back.wait(0.05)
