"""The plant's one way of receiving u: decoded, judged by the loop kernel (the key it came on,
owner and epoch), and counted when refused or of another tick.

Every controller puts u on its own key, ``controller/<name>/u``; the inbox listens on
``controller/*/u`` and the kernel (``loop.accept``) takes a u only when the key's name is the
payload's and the owner's. Rejects are counted under the pattern, not the key: a forger cannot
grow the counters by inventing names.

A liveliness callback (Zenoh's thread) must be able to wake the main thread blocked in
``recv``: it puts a local sample on the u key (``wake``), which never leaves this process. A
Python queue fed by a callback subscriber would not need it, but costs every u a callback and a
hand-over between threads (DESIGN.md: a ``recv()`` loop is 25-45 µs faster a message).
"""

from __future__ import annotations

import math
from typing import Any, Final

import zenoh

from services.core import codec, loop
from services.core.keys import Keys

_NOT_U = {k: v for k, v in codec.U_FIELDS.items() if k != "u"}
_WAKE = b"adaptlab-wake"  # attachment of the local sample that wakes a plant waiting for u
# a u is five fields (~50 bytes and the controller's name): anything much larger is refused
# unread, so a flood of big blobs on a u key costs the plant no copy and no decode
MAX_U_BYTES = 4096


class Woken:
    """What ``take`` gives when the liveliness callback woke it (the owner may be gone)."""


WOKEN: Final = Woken()


class UInbox:
    def __init__(self, s: zenoh.Session, keys: Keys, rejects: codec.Rejects) -> None:
        self.s = s
        self.keys = keys
        self.key = keys.u()  # the pattern: counted under it
        self._wake_key = keys.u("_wake")
        self.rejects = rejects
        self.sub = s.declare_subscriber(self.key)
        self.heard = False  # realtime: a u of the owner's epoch came (cleared at each deadline)

    def wake(self) -> None:
        self.s.put(self._wake_key, b"", attachment=_WAKE,
                   allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def take(self, want: int | None, now: int, drive: loop.Drive,
             block: bool) -> float | Woken | None:
        """The owner's ``u_want``; ``WOKEN``; or None when nothing is left (``block=False``).
        ``want=None``: no u is wanted yet (every u is of another tick than ``now``)."""
        while True:
            sample = self.sub.recv() if block else self.sub.try_recv()
            if sample is None:
                return None
            if sample.attachment is not None and sample.attachment.to_bytes() == _WAKE:
                if block:
                    return WOKEN
                continue  # the owner check at the top of each tick handles it
            msg = self._owners(sample, drive)
            if msg is None:
                continue
            self.heard = True  # the owner answers, if late: slow, not frozen
            if msg["k"] == want:
                return msg["u"]
            if not math.isnan(msg["u"]):  # a non-finite one is counted once, as non_finite
                self.rejects.add(self.key, "stale_tick" if msg["k"] < now else "future_tick",
                                 f"got {msg['k']}, at {now}")

    def latest(self, k: int, drive: loop.Drive) -> float | None:
        """Realtime: the newest u for tick k among those arrived (None: late)."""
        got = None
        while (u := self.take(k, k, drive, block=False)) is not None:
            got = u  # type: ignore[assignment]
        return got

    def drain(self, k: int, drive: loop.Drive) -> None:
        """While lockstep waits before tick k (for the logger), what comes is stale or forged,
        and counted. Unread, a flood of it fills the queue, Zenoh's receive task then waits for
        room, and the receipt waited for queues behind it (a fuzz run stalled 60 s)."""
        while self.take(None, k, drive, block=False) is not None:
            pass

    def _owners(self, sample: zenoh.Sample, drive: loop.Drive) -> dict[str, Any] | None:
        if len(sample.payload) > MAX_U_BYTES:
            self.rejects.add(self.key, "too_large", f"{len(sample.payload)} bytes")
            return None
        raw = sample.payload.to_bytes()
        sender = self.keys.u_sender(str(sample.key_expr))
        try:
            msg = codec.decode(raw, codec.U_FIELDS)
        except codec.Reject as r:
            self.rejects.add(self.key, r.reason, str(r))
            if r.reason != "non_finite":
                return None
            try:  # a non-finite u that is the owner's answer to the tick: the plant holds u
                msg = {**codec.validate(codec.decode_any(raw), _NOT_U), "u": math.nan}
            except codec.Reject:
                return None
            ok = loop.accept(drive, sender, msg["controller"], msg["epoch"]) is None
            return msg if ok else None  # counted once, as non_finite
        why = loop.accept(drive, sender, msg["controller"], msg["epoch"])
        if why is not None:
            detail = {"not_owner": msg["controller"], "not_its_key": f"{msg['controller']!r} on "
                      f"{sender!r}'s key"}.get(why, f"got {msg['epoch']}, at {drive.epoch}")
            self.rejects.add(self.key, why, detail)
            return None
        return msg
