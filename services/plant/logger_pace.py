"""Lockstep never outruns its logger: the plant waits for a logger to be on the bus, and keeps
at most ``LOG_WINDOW`` ticks ahead of the logger's receipts (``logger/written``).

Lockstep costs nothing to pause: the ticks a restarted logger would miss are kept from happening
until it is back (or ``--startup-timeout`` has passed, then unlogged).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from services.core import codec
from services.core.keys import LOG_WINDOW, Keys
from services.plant.roster import Roster
from services.plant.status import StatusOut

FINAL_RECEIPT_S = 30.0  # at the end, how long to wait for the logger to have written the last tick


class LoggerPace:
    def __init__(self, s: zenoh.Session, keys: Keys, rejects: codec.Rejects, log: logging.Logger,
                 roster: Roster, status: StatusOut, timeout: float, enabled: bool) -> None:
        self.keys, self.rejects, self.log = keys, rejects, log
        self.roster, self.status, self.timeout = roster, status, timeout
        self.last_applied = -1  # a receipt of a later tick is forged (it cannot be written yet)
        self.written = -1
        self.written_ev = threading.Event()
        self.waits = 0
        self.sub = s.declare_subscriber(keys.written, self._on_written) if enabled else None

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

    def before(self, k: int, drain: Callable[[int], None]) -> None:
        """Before tick k: a logger on the bus, and tick k - LOG_WINDOW written."""
        if not self.roster.loggers:
            self._wait_logger(k, drain)
        if k - self.written <= LOG_WINDOW or not self.roster.loggers:
            return
        self.waits += 1
        if not self.wait_receipt(k - LOG_WINDOW, self.timeout, k, drain) and self.roster.loggers:
            self.log.warning("tick %d: the logger wrote nothing past tick %d for %.0f s; going on",
                             k, self.written, self.timeout)
            self.written = k  # and wait again LOG_WINDOW ticks later

    def _wait_logger(self, k: int, drain: Callable[[int], None]) -> None:
        back = self.roster.logger_back
        back.clear()
        if self.roster.loggers:
            return
        self.log.warning("tick %d: no logger on the bus; pausing until one is back", k)
        self.status.say("paused", k, why="no logger")
        t0 = time.monotonic()
        while not self.roster.loggers and time.monotonic() - t0 < self.timeout:
            back.wait(0.1)
            drain(k)
        if self.roster.loggers:
            self.log.info("tick %d: a logger is back after %.2f s; going on", k, time.monotonic() - t0)
            self.status.say("running", k, why="logger back")
        else:
            self.log.warning("tick %d: no logger after %.0f s; going on unlogged", k, self.timeout)

    def wait_receipt(self, upto: int, timeout: float, at: int, drain: Callable[[int], None]) -> bool:
        """Wait until the logger has written plant/applied up to tick ``upto`` (while one is
        alive, for at most ``timeout`` s); whether it has."""
        t0 = time.monotonic()
        while self.written < upto and self.roster.loggers and time.monotonic() - t0 < timeout:
            self.written_ev.clear()
            if self.written < upto:
                self.written_ev.wait(0.1)
                drain(at)
        return self.written >= upto
