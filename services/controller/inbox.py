"""What the controller and precompensator services receive, by tick: r, rf and peers' states.

Filled from Zenoh's threads, read by the service loop; everything arriving is decoded and
validated here (services/core/codec.py), and refusals are counted per key and reason.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import zenoh

from services.core import codec
from services.core.keys import Keys

CAP = 4096  # ticks buffered at most (the reference sends ~30 ahead; a flood of forged ones is cut)


class ReferenceBuffer:
    """r values by tick, filled from Zenoh's thread, read by the loop."""

    def __init__(self, keys: Keys, rejects: codec.Rejects, limit: int, key: str | None = None,
                 fields: codec.Fields = codec.R_FIELDS, field: str = "r") -> None:
        self._r: dict[int, float] = {}
        self._limit = limit  # the run's last tick and the reference's window (keys.run_tick_limit)
        self._cv = threading.Condition()
        self._key = key or keys.r
        self._fields = fields
        self._field = field
        self._rejects = rejects
        self.floor = 0  # ticks below this are no longer needed
        self.first: int | None = None  # the first tick received: earlier ones were never ours
        self.last: int | None = None  # the latest tick received: a missing earlier one was lost

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), self._fields)
        except codec.Reject as r:
            self._rejects.add(self._key, r.reason, str(r))
            return
        with self._cv:
            if msg["k"] < self.floor:
                self._rejects.add(self._key, "stale_tick", str(msg["k"]))
                return
            if msg["k"] in self._r:
                self._rejects.add(self._key, "duplicate_tick", str(msg["k"]))
                return
            if msg["k"] > self._limit:  # no tick of this run: forged
                self._rejects.add(self._key, "beyond_run", str(msg["k"]))
                return
            if len(self._r) >= CAP:  # flooded: the ticks needed soonest stay, the farthest goes
                far = max(self._r)
                if msg["k"] > far:
                    self._rejects.add(self._key, "overflow", str(msg["k"]))
                    # it came and had no room: ``lost`` says so, and the controller asks the
                    # reference's history for it when it gets there, instead of waiting for it
                    # (a restarted controller behind a free-running lockstep plant waited for
                    # every such tick, R_WAIT_S each, and never caught up)
                    self.last = msg["k"] if self.last is None else max(self.last, msg["k"])
                    return
                del self._r[far]
                self._rejects.add(self._key, "overflow", str(far))
            self._r[msg["k"]] = msg[self._field]
            if self.first is None:
                self.first = msg["k"]
            if self.last is None or msg["k"] > self.last:
                self.last = msg["k"]
            self._cv.notify_all()

    def lost(self, k: int) -> bool:
        """Whether ``k`` will not come: it was published before we joined, or a later tick came
        (a router restart drops what was sent while it was down). The reference's history has it."""
        return (self.first is not None and k < self.first) or (self.last is not None and k < self.last
                                                                 and self._lossy)

    _lossy = True  # r has one publisher, in tick order; rf (several precompensators) may not

    def backfill(self, start: int, values: list[Any]) -> int:
        """r of ticks [start, start + len) from the reference's history (they will not come on
        the bus): those not held already. Returns how many were new."""
        with self._cv:
            end = start + len(values)
            new = 0
            for j in range(max(start, self.floor), end):
                v = values[j - start]
                if j not in self._r and isinstance(v, int | float) and not isinstance(v, bool) \
                        and math.isfinite(v):
                    self._r[j] = float(v)
                    new += 1
            if new and self.first is not None:
                self.first = min(self.first, start)
            self._cv.notify_all()
            return new

    # a missed r_k may still come late and is kept; a missed rf_k is abandoned (the controller
    # has fallen back to r for that tick)
    forget_missed = False

    def _gave_up(self) -> bool:
        """While waiting: stop early (no sender is left)."""
        return False

    def get(self, k: int, timeout: float) -> float | None:
        with self._cv:
            if k not in self._r and self.lost(k):
                return None  # before we joined, or a later tick came: this one is not coming
            if k not in self._r:  # ends as soon as k is known lost: a restarted controller's
                # first y names a tick whose r went out before it joined, and the first burst
                # it hears says so (it backfills at once instead of after ``timeout``)
                self._cv.wait_for(lambda: k in self._r or self._gave_up() or self.lost(k), timeout)
            v = self._r.get(k)
            if v is not None or self.forget_missed:
                self.floor = k
                for old in [j for j in self._r if j < k]:
                    del self._r[old]
            return v


class SetpointBuffer(ReferenceBuffer):
    """rf_k from precompensators; knows which are alive, and a wait ends when the last leaves."""

    def __init__(self, keys: Keys, rejects: codec.Rejects, limit: int) -> None:
        super().__init__(keys, rejects, limit, keys.rf(), codec.RF_FIELDS, "rf")
        self.alive: set[str] = set()

    def on_alive(self, sample: zenoh.Sample) -> None:
        with self._cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(str(sample.key_expr))
            else:
                self.alive.discard(str(sample.key_expr))
            self._cv.notify_all()

    forget_missed = True
    _lossy = False

    def _gave_up(self) -> bool:
        return not self.alive


class StateBuffer:
    """The last few ticks of the other controllers' published states, by name and tick. Only the
    experiment's controllers are kept; a state with a non-finite number is refused (a handover
    would adopt it)."""

    KEEP = 8

    def __init__(self, me: str, peers: set[str], rejects: codec.Rejects) -> None:
        self._me = me
        self._peers = peers - {me}
        self._rejects = rejects
        self._s: dict[str, dict[int, dict[str, Any]]] = {}
        self._cv = threading.Condition()

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        name = key.rsplit("/", 2)[-2]
        if name == self._me:
            return
        if name not in self._peers:
            self._rejects.add(key, "unknown_controller", name)
            return
        try:
            msg = codec.decode_any(sample.payload.to_bytes())
            k = codec.validate(msg, {"k": "int", "t": "num"})["k"]
            for field, v in msg.items():  # a handover adopts these numbers: nothing else passes
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise codec.Reject("wrong_type", f"{field}={v!r}"[:80])
                if not math.isfinite(v):
                    raise codec.Reject("non_finite", field)
        except codec.Reject as r:
            self._rejects.add(key, r.reason, str(r))
            return
        with self._cv:
            ticks = self._s.setdefault(name, {})
            ticks[k] = msg
            for old in [j for j in ticks if j <= k - self.KEEP]:
                del ticks[old]
            self._cv.notify_all()

    def get(self, name: str, k: int, timeout: float) -> dict[str, Any] | None:
        with self._cv:
            self._cv.wait_for(lambda: k in self._s.get(name, {}), timeout)
            return self._s.get(name, {}).get(k)

    def newest(self, name: str, k: int) -> dict[str, Any] | None:
        """``name``'s state of the latest tick up to ``k`` that came, without waiting (a dead
        owner's k never comes: realtime adopts what it has)."""
        with self._cv:
            ticks = [j for j in self._s.get(name, {}) if j <= k]
            return self._s[name][max(ticks)] if ticks else None
