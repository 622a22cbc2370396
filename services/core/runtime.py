"""What every service process shares: logging, clean stop on signals, liveliness, run-time config."""

from __future__ import annotations

import difflib
import faulthandler
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from services.core import codec


class Stop(BaseException):
    """Raised in the main thread by SIGTERM/SIGINT so blocking receives unwind cleanly.

    A BaseException, as KeyboardInterrupt is: the signal can land anywhere in the main thread,
    inside an ``except Exception`` that counts garbage too (codec.decode_any), and must not be
    counted as a malformed message there (the handler ignores a second signal, so a swallowed
    Stop left a controller that no SIGTERM could end: CI, stop 15)."""


def setup_logging(name: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
        format=f"%(asctime)s {name:>10} %(levelname)s %(message)s", datefmt="%H:%M:%S",
    )
    return logging.getLogger(f"adaptlab.{name}")


def install_stop_handlers() -> None:
    def _raise(signum: int, _frame: Any) -> None:
        # once: a second signal (Ctrl-C twice, the launcher and PDEATHSIG) must not break the
        # clean-up (closing the Zenoh session, the MCAP file) that the first one started
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        raise Stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, _raise)
    signal.signal(signal.SIGINT, _raise)
    # `kill -USR1 PID`: every thread's stack to the service's log, for a process that hangs
    faulthandler.register(signal.SIGUSR1, all_threads=True)


def declare_alive(s: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    return s.liveliness().declare_token(key)


def alive_names(s: zenoh.Session, key: str, prefix: str) -> set[str]:
    """Services currently alive under ``key`` (``.../alive/**``), as paths relative to ``prefix``."""
    names = set()
    for reply in s.liveliness().get(key, timeout=1.0):
        if reply.ok is not None:
            names.add(str(reply.ok.key_expr).removeprefix(prefix))
    return names


def wait_alive(s: zenoh.Session, key: str, prefix: str, needed: set[str], log: logging.Logger,
               timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    shown = None
    while True:
        missing = needed - alive_names(s, key, prefix)
        if not missing:
            return
        if missing != shown:
            log.info("waiting for %s", ", ".join(sorted(missing)))
            shown = missing
        if time.monotonic() > deadline:
            raise TimeoutError(f"services never appeared on the bus: {', '.join(sorted(missing))}")
        time.sleep(0.05)


class ConfigEndpoint:
    """Queryable ``<service>/config``: a get returns the parameters; a get with a msgpack map as
    payload asks to change them. ``validate(changes) -> params`` runs in Zenoh's thread and raises
    on bad input (the reply is then an error naming it); accepted changes wait in ``pending`` until
    the main loop applies them at a tick boundary.

    Read-back is the truth: ``current`` is called at every get, so it must read what the loop
    applies now (pass ``lambda: self.ctrl.params()``, not the bound method of the object built at
    start). A whole number sent for a float parameter is stored as that float. The service calls
    ``applied(k)`` after it changed a parameter (a set, an event, a handover); the parameters are
    then published on ``<service>/params`` (docs/topics.md), as they are at the first ``take``
    (a start or a restart), so a viewer learns of every change without asking."""

    def __init__(self, s: zenoh.Session, key: str, current: Callable[[], dict[str, Any]],
                 validate: Callable[[dict[str, Any]], dict[str, Any]], log: logging.Logger,
                 fixed: tuple[str, ...] = ("ts",)) -> None:
        self._fixed = fixed  # structural parameters (the loop's sample time): set at start only
        self._current = current
        self._validate = validate
        self._log = log
        self._lock = threading.Lock()
        self._pending: list[dict[str, Any]] = []
        self.rejected = 0
        self._key = key
        self._q = s.declare_queryable(key, self._on_query)
        self.service = key.split("/", 2)[-1].removesuffix("/config")  # plant, controller/<name>
        # what the loop applies, announced: not express, it may share a batch (core/topics.py)
        self._pub = s.declare_publisher(key.removesuffix("/config") + "/params",
                                        encoding=zenoh.Encoding(codec.ENCODING))
        self._announced: dict[str, Any] | None = None

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            # replies on our own key: a wildcard get must tell the services apart
            if query.payload is None or len(query.payload.to_bytes()) == 0:
                query.reply(self._key, codec.encode(plain(self._current())),
                            encoding=zenoh.Encoding(codec.ENCODING))
                return
            changes = codec.decode_any(query.payload.to_bytes())
            for name in self._fixed:
                if name in changes:
                    raise ValueError(f"{name}: cannot change while running (restart the service)")
            current = self._current()
            check_changes(current, changes)
            changes = as_floats(changes, current)
            new = self._validate(changes)
            with self._lock:
                self._pending.append(changes)
            self._log.info("config change accepted: %s", changes)
            query.reply(self._key, codec.encode({"accepted": changes, "params": plain(new)}),
                        encoding=zenoh.Encoding(codec.ENCODING))
        except Exception as exc:  # never let a bad request kill the service
            self.rejected += 1
            self._log.warning("config change rejected: %s", exc)
            query.reply_err(codec.encode({"error": str(exc), "key": self._key}),
                            encoding=zenoh.Encoding(codec.ENCODING))

    def applied(self, k: int | None = None) -> None:
        """The loop changed a parameter at tick ``k``: publish the parameters now in force (once
        per change: a call that changes nothing sends nothing)."""
        now = plain(self._current())
        if now == self._announced:
            return
        self._announced = now
        msg = {**now, "service": self.service}
        if k is not None:
            msg["k"] = k
        try:
            self._pub.put(codec.encode(msg))
        except Exception as exc:  # a parameter msgpack cannot carry must not stop the loop
            self._log.warning("parameters not announced: %s", exc)

    def take(self) -> list[dict[str, Any]]:
        if not self._pending:  # cheap check on the hot path; the lock guards the swap
            if self._announced is None:  # the first tick: what this process starts with
                self.applied()
            return []
        with self._lock:
            out, self._pending = self._pending, []
        return out

    def undeclare(self) -> None:
        self._q.undeclare()
        self._pub.undeclare()


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int | float):
        return "number"
    if isinstance(v, list | tuple):
        return "array"
    return type(v).__name__


def check_changes(current: dict[str, Any], changes: dict[str, Any]) -> None:
    """Unknown names, wrong kinds and NaN/inf are refused before any algorithm sees them."""
    for key, v in changes.items():
        if key not in current:
            close = difflib.get_close_matches(str(key), [str(k) for k in current], n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"unknown parameter {key!r}{hint}; known: {sorted(current)}")
        vals = v if isinstance(v, list) else [v]
        if any(isinstance(x, float) and not math.isfinite(x) for x in vals):
            raise ValueError(f"{key}: expected a finite value, got {v!r}")
        was = current[key]
        for x in vals:  # an int that no float (or int64) holds exactly is no parameter value
            if isinstance(x, int) and not isinstance(x, bool):
                limit = 2**53 if isinstance(was, float | list | tuple) else 2**63
                if not -limit <= x < limit:
                    raise ValueError(f"{key}: {x} does not fit (|value| < 2^{limit.bit_length() - 1})")
        if current[key] is not None and _kind(v) != _kind(current[key]):
            raise ValueError(f"{key}: expected a {_kind(current[key])}, got {v!r}")


def as_floats(changes: dict[str, Any], current: dict[str, Any]) -> dict[str, Any]:
    """A whole number sent for a float parameter (or into a list of floats) is that float: a set of
    ``gamma=3`` stores 3.0, and a get reads back the type the parameter has."""
    def conv(v: Any, was: Any) -> Any:
        if isinstance(v, int) and not isinstance(v, bool) and isinstance(was, float):
            return float(v)
        return v

    out = {}
    for key, v in changes.items():
        was = current.get(key)
        if isinstance(v, list) and isinstance(was, list | tuple):
            floats = any(isinstance(x, float) for x in was)
            v = [float(x) if floats and isinstance(x, int) and not isinstance(x, bool) else x for x in v]
        out[key] = conv(v, was)
    return out


def plain(d: dict[str, Any]) -> dict[str, Any]:
    """msgpack-safe copy that keeps the types: tuples become lists, and a non-finite number
    (an unbounded limit) becomes nil, which the parameters read back as unbounded, so a value
    read with ``get`` can be written back with ``set``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, tuple | list):
            v = [_num(x) for x in v]
        out[k] = _num(v)
    return out


def _num(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
