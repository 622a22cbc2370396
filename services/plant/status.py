"""The plant's run/status messages, held across a router loss.

Progress goes out at once (the next one says the same). What must reach the log (a switch, a
pause, the end) waits until a logger is alive (when the plant waits for one) and the router is
there (``bus.routed``), and for ``bus.LOSS_SETTLE_S`` after any departure: a departure may be a
router loss whose tokens vanish in any order (docs/reliability.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import zenoh

from services.core import bus, codec


class StatusOut:
    def __init__(self, s: zenoh.Session, pub: zenoh.Publisher, has_logger: Callable[[], bool],
                 wait_logger: bool, via_router: bool) -> None:
        self.s = s
        self.pub = pub
        self.has_logger = has_logger
        self.wait_logger = wait_logger
        self.via_router = via_router  # client mode: statuses also wait for the router
        self.hold_until = 0.0
        self.unsent: list[bytes] = []

    def hold(self) -> None:
        """Something left the bus: hold what must reach the log until the loss has settled."""
        self.hold_until = time.monotonic() + bus.LOSS_SETTLE_S

    def say(self, state: str, k: int, **extra: Any) -> None:
        payload = codec.encode({"state": state, "k": k, "service": "plant", **extra})
        if state == "running" and "why" not in extra:  # progress
            self.pub.put(payload)
            return
        self.unsent.append(payload)
        self.flush()

    def flush(self) -> None:
        if not self.unsent or time.monotonic() < self.hold_until:
            return
        if ((not self.wait_logger or self.has_logger())
                and (not self.via_router or bus.routed(self.s))):
            for payload in self.unsent:
                self.pub.put(payload)
            self.unsent.clear()

    def close(self) -> None:
        """No logger came back: said anyway, for other listeners."""
        for payload in self.unsent:
            self.pub.put(payload)
        self.unsent.clear()
