"""msgpack payloads: encode, and decode with validation into counted rejections.

Every loop payload is a msgpack map carrying the tick ``k`` (int) and time ``t`` (s). A payload
that is not msgpack, not a map, lacks a field, has a field of the wrong type, or carries NaN/inf
is rejected with a reason; the caller counts it (``Rejects``) and never applies it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from typing import Any

import msgpack

from services.core.topics import BY_KEY

ENCODING = "application/msgpack"

# field kinds: "int" (not bool), "num" (finite int or float, returned as float), "str", "bool"
Fields = dict[str, str]

# the fields each received topic must have (services/core/topics.py declares them)
Y_FIELDS: Fields = BY_KEY["plant/y"].kinds()
Y_OWNER: Fields = BY_KEY["plant/y"].kinds(optional=True)  # who drives the actuator at this tick
U_FIELDS: Fields = BY_KEY["controller/*/u"].kinds()
R_FIELDS: Fields = BY_KEY["reference/r"].kinds()
CLOCK_FIELDS: Fields = BY_KEY["plant/clock"].kinds()
RF_FIELDS: Fields = BY_KEY["precomp/*/rf"].kinds()
WRITTEN_FIELDS: Fields = BY_KEY["logger/written"].kinds()


class Reject(ValueError):
    """A payload that must not be applied; ``reason`` is a short stable label for counting."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encode(msg: dict[str, Any]) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


def decode_any(raw: bytes) -> dict[str, Any]:
    """Decode a msgpack map without a field schema (logger, tools)."""
    try:
        msg = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise Reject("malformed", type(exc).__name__) from None
    if not isinstance(msg, dict):
        raise Reject("not_a_map", type(msg).__name__)
    return msg


def decode(raw: bytes, fields: Fields, optional: Fields | None = None) -> dict[str, Any]:
    """Required ``fields`` and, when present, ``optional`` ones, each checked for its kind."""
    return validate(decode_any(raw), fields, optional)


def validate(msg: dict[str, Any], fields: Fields, optional: Fields | None = None) -> dict[str, Any]:
    """The checked fields of an already decoded map (see ``decode``)."""
    out: dict[str, Any] = {}
    wanted = fields if not optional else {**fields, **{k: v for k, v in optional.items() if k in msg}}
    for name, kind in wanted.items():
        if name not in msg:
            raise Reject("missing_field", name)
        v = msg[name]
        if kind == "num":
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise Reject("wrong_type", f"{name}={v!r}")
            v = float(v)
            if not math.isfinite(v):
                raise Reject("non_finite", name)
        elif kind == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                raise Reject("wrong_type", f"{name}={v!r}")
            if name == "k" and v < 0:
                raise Reject("negative_tick", str(v))
        elif kind == "str":
            if not isinstance(v, str):
                raise Reject("wrong_type", f"{name}={v!r}")
        elif kind == "bool" and not isinstance(v, bool):
            raise Reject("wrong_type", f"{name}={v!r}")
        out[name] = v
    return out


class Rejects:
    """Counts rejections per (key, reason) and warns at most once per ``every`` seconds per key."""

    def __init__(self, log: logging.Logger, every: float = 2.0) -> None:
        self.counts: Counter[tuple[str, str]] = Counter()
        self._lock = threading.Lock()  # subscriber callbacks count from Zenoh's threads
        self._log = log
        self._every = every
        self._last_warn: dict[str, float] = {}

    def add(self, key: str, reason: str, detail: str = "") -> None:
        with self._lock:
            self.counts[(key, reason)] += 1
        now = time.monotonic()
        if now - self._last_warn.get(key, -math.inf) >= self._every:
            self._last_warn[key] = now
            with self._lock:
                n = sum(c for (k, _), c in self.counts.items() if k == key)
            self._log.warning("rejected message on %s: %s %s (%d rejected on this key so far)",
                              key, reason, detail, n)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return {f"{k}:{r}": c for (k, r), c in sorted(self.counts.items())}
