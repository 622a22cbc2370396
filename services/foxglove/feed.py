"""What the bridge takes from the bus, and no more (docs/foxglove.md, "Not slowing the loop").

Receiving a sample costs the bridge's Zenoh session far more CPU than anything the bridge does
with it (bench/foxglove_cost.py: the Python side is ~3 µs of a sample, the session's share tens),
and a lockstep loop sends ~6 samples a tick of which the thinning keeps one tick in 64 (with no
client, none). So the bridge subscribes to:

* always: the sparse keys (``run/**``: the plant's status every 0.5 s gives the loop's rate for
  the thinning; ``plant/truth``, ``plant/timing``, ``rejects/**``: latched for late clients;
  ``**/params``: parameter pushes), a few samples a second;
* every other key only while a client subscribes to its channel (``follow``/``unfollow``);
* everything (``<loop>/**``) in discovery windows: ``FIRST_S`` from the first sample, then
  ``WINDOW_S`` every ``EVERY_S``, so each key gets its channel from a first sample (a key
  published once a tick shows in any window; one published rarely outside the sparse keys may
  wait for a window that sees it).

Each subscription's samples wait in a Rust-side ring that drops the oldest (a viewer that falls
behind loses samples, it does not back-pressure the bus)."""

from __future__ import annotations

import collections
import math
import threading
import time
from typing import Any

import zenoh

QUEUE = 8192  # samples per subscription between Zenoh and the bridge; when full, the oldest go
ALWAYS = ("run/**", "plant/truth", "plant/timing", "rejects/**", "**/params")
FIRST_S = 1.0  # the first discovery window lasts this long after its first sample
EVERY_S = 5.0  # then one window every EVERY_S
DRAIN = 256  # samples taken from one ring per sweep (the others wait no longer than that)
WINDOW_S = 0.3  # of this length after its first sample: a lockstep loop makes hundreds of ticks in
# it, a 100 Hz one 30; a window that sees nothing (no loop running yet) stays open, at no cost


def always(rest: str) -> bool:
    """Whether key ``adaptlab/<loop>/<rest>`` comes through the fixed subscriptions."""
    return (rest in ("plant/truth", "plant/timing") or rest.startswith(("run/", "rejects/"))
            or rest.endswith("/params"))


class Feed:
    """The subscriptions, each with its own Rust-side ring (``RingChannel``: a sample becomes a
    Python object only when taken, and the oldest go when a ring is full; a Python callback per
    sample cost the bridge more than the samples it spared), polled in turn."""

    IDLE_S = 0.002  # the poll's pause when every ring is empty (a 100 Hz tick is 10 ms)

    def __init__(self, s: zenoh.Session, roots: list[str]) -> None:
        self.s = s
        self.roots = roots
        self.lock = threading.Lock()  # follow/unfollow come from the server's threads
        self.fixed = [self._sub(f"{r}/{rest}") for r in roots for rest in ALWAYS]
        self.followed: dict[str, Any] = {}
        self.discover: list[Any] = []
        self.subs: list[Any] = list(self.fixed)  # what recv polls, rebuilt at every change
        self.ready: collections.deque[zenoh.Sample] = collections.deque()  # taken, not yet given
        self.next_window = math.inf  # the window in progress ends once it has seen samples
        self.window_s = FIRST_S
        self._open()
        self.windows = 1

    def _sub(self, key: str) -> Any:
        return self.s.declare_subscriber(key, zenoh.handlers.RingChannel(QUEUE))

    def _rebuild(self) -> None:
        with self.lock:
            self.subs = self.fixed + list(self.followed.values()) + self.discover

    def _open(self) -> None:
        self.discover = [self._sub(f"{r}/**") for r in self.roots]
        self._rebuild()

    def discovering(self) -> bool:
        return bool(self.discover)

    def _schedule(self) -> None:
        now = time.monotonic()
        if now < self.next_window:
            return
        if self.discover:  # the window ends
            gone, self.discover = self.discover, []
            self._rebuild()
            for sub in gone:
                sub.undeclare()
            self.next_window = now + EVERY_S - WINDOW_S
        else:
            self._open()
            self.windows += 1
            self.window_s = WINDOW_S
            self.next_window = math.inf

    def _poll(self) -> zenoh.Sample | None:
        """The next sample: from what the last sweep over the rings took, else a new sweep that
        empties each ring (one empty try per ring per sweep, not per sample)."""
        if self.ready:
            return self.ready.popleft()
        for sub in self.subs:
            window = sub in self.discover
            for _ in range(DRAIN):
                try:
                    sample = sub.try_recv()
                except Exception:  # undeclared meanwhile (unfollow)
                    break
                if sample is None:
                    break
                if window:
                    if self.next_window == math.inf:  # its first sample: the window runs from here
                        self.next_window = time.monotonic() + self.window_s
                    if self._duplicate(sample):
                        continue
                self.ready.append(sample)
        return self.ready.popleft() if self.ready else None

    def _duplicate(self, sample: zenoh.Sample) -> bool:
        """A window's sample that a fixed or followed subscription delivers as well."""
        key = str(sample.key_expr)
        return always(key.split("/", 2)[-1]) or key in self.followed

    def recv(self, timeout: float = 0.25) -> zenoh.Sample | None:
        """The next sample, or None after ``timeout`` s without one (the windows move on)."""
        deadline = time.monotonic() + timeout
        while True:
            self._schedule()
            sample = self._poll()
            if sample is not None or time.monotonic() >= deadline:
                return sample
            time.sleep(self.IDLE_S)

    def follow(self, key: str) -> None:
        with self.lock:
            if key in self.followed:
                return
            self.followed[key] = self._sub(key)
        self._rebuild()

    def unfollow(self, key: str) -> None:
        with self.lock:
            sub = self.followed.pop(key, None)
        self._rebuild()
        if sub is not None:
            sub.undeclare()

    def close(self) -> None:
        for sub in self.fixed + self.discover + list(self.followed.values()):
            try:
                sub.undeclare()
            except Exception:  # the session may be closing already
                pass


def peek_k(raw: bytes) -> int | None:
    """The tick of a loop message without decoding it: our payloads are msgpack maps whose first
    entry is ``k`` (core/messages.py), a fixmap then the fixstr "k" then an unsigned int. None
    when the payload is shaped otherwise (it is then decoded as usual)."""
    if len(raw) < 4 or not 0x80 <= raw[0] <= 0x8F or raw[1] != 0xA1 or raw[2] != 0x6B:
        return None
    b = raw[3]
    if b < 0x80:
        return b
    size = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}.get(b)
    if size is None or len(raw) < 4 + size:
        return None
    return int.from_bytes(raw[4:4 + size], "big")
