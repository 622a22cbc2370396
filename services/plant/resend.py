"""Lockstep's guard against a lost message: the pending ``y_k`` is published again while the
plant waits too long for ``u_k`` (a controller answers a repeated tick with its cached u)."""

from __future__ import annotations

import threading
import time

import zenoh


class Resender:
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
