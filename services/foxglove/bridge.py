"""``adaptlab foxglove [LOOP]``: a running loop, live, in Foxglove or Lichtblick (docs/foxglove.md).

A Foxglove WebSocket server (the official ``foxglove-sdk``) that bridges every
``adaptlab/<loop>/**`` key of the bus (docs/topics.md):

* one channel per key, the key as its topic (as in the logger's MCAP files, so one layout serves a
  live loop and a recorded run), JSON message encoding and the key's JSON schema
  (``services.core.topics.json_schema``: declared fields, ``required``, one type each as the
  viewers' parser wants);
  non-finite numbers are sent as null, as the logger writes them;
* the loop's time as the message time: ``t`` after a fixed base (``LoopTime``, the logger's
  log_time), and the same clock sent with the ``time`` capability, so a client that stamps
  messages on arrival (Lichtblick does) shows loop time as well;
* the Parameters capability on the services' ``<service>/config`` queryables (``plant.b``,
  ``controller/mrac.gamma``, ...), and per loop a service that hands the actuator to another
  controller (what ``adaptlab set LOOP plant owner=NAME`` does).

It must not slow the loop: samples come through a Rust-side ring (``RingChannel``; a viewer that
falls behind loses its oldest samples instead of back-pressuring the bus, which the logger's
lossless FIFO would do); a loop faster than about ``--max-rate`` ticks per second (or
``--lockstep-rate`` when it runs faster than real time) is thinned to every 2nd, 4th, ... tick
before anything is encoded or sent (a viewer cannot show more, and
every frame costs the client and the 2 cores the loop runs on); and the process lowers its CPU
priority (``--nice``), so on a busy machine the loop's services run first. A payload that does
not decode is counted, never fatal.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import foxglove
import zenoh
from foxglove import (
    MessageSchema,
    Parameter,
    ParameterType,
    Schema,
    Service,
    ServiceRequest,
    ServiceSchema,
    StatusLevel,
)
from foxglove.websocket import Capability, ChannelView, Client, ServerListener, WebSocketServer

from services.core import bus, codec
from services.core.keys import Keys, is_per_tick
from services.core.runtime import Stop, install_stop_handlers, setup_logging
from services.core.topics import json_schema
from services.foxglove.feed import Feed, always, peek_k
from services.logger.mcap_io import LoopTime, encode

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
BACKLOG = 4096  # messages the SDK buffers per client (it drops that client's oldest beyond)
QUERY_TIMEOUT_S = 3.0
BRIDGE_RUNTIME = "(rx: (worker_threads: 1))"  # the bridge's Zenoh runtime, unless ZENOH_RUNTIME says
HORIZON_S = 1e7  # a t beyond this (forged or garbled) keeps the last time (LoopTime)
NEW_RUN_S = 1.0  # plant/y going back by more than this: a new run of the loop
MAX_RATE = 100.0  # ticks per second of wall time forwarded per loop (--max-rate)
LOCKSTEP_RATE = 25.0  # the same for a loop faster than real time (--lockstep-rate)
# topics published only at a change or now and then: a client that subscribes later gets the
# last one at once (a plant/truth sent before it connected would otherwise never show)
LATCHED = ("plant/truth", "run/status", "plant/timing")
SET_OWNER = "plant/set_owner"  # the handover service, under adaptlab/<loop>/

_REQUEST_SCHEMA = {
    "type": "object", "required": ["controller"],
    "properties": {"controller": {"type": "string",
                                  "description": "the controller that gets the actuator"}},
}
_RESPONSE_SCHEMA = {
    "type": "object",
    "properties": {"accepted": {"type": "boolean"}, "owner": {"type": "string"},
                   "loop": {"type": "string"}},
}


class BindError(Exception):
    """The WebSocket server could not listen where it was asked to."""


class Refused(Exception):
    """A service answered a request with an error (its message names the service and field)."""


def port_problem(host: str, port: int) -> str | None:
    """Why the server could not listen on ``host:port`` (in use, say), or None if it can."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            return _bind_message(host, port, exc.strerror or str(exc))
    return None


def _bind_message(host: str, port: int, why: str) -> str:
    if "in use" in why.lower():
        return (f"port {port} on {host} is in use (another bridge or Foxglove server?); "
                "pick another with --port")
    return f"cannot listen on {host}:{port}: {why}"


# ---------------------------------------------------------------- the loop's clock
class LoopClock:
    """The message time of one loop's samples: its ``t`` after a fixed base (``LoopTime``), the
    base taken at the first sample so the times start near the wall clock. A new run of the
    loop (its status says running from tick 0 again, or ``plant/y`` goes back) moves the base on
    so the clock never goes back: a client takes a step back for a seek and drops what it holds."""

    def __init__(self) -> None:
        self.time: LoopTime | None = None
        self.last_y_t = -math.inf

    def of(self, rest: str, msg: dict[str, Any]) -> int:
        t = msg.get("t")
        real = isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t)
        new_run = self.last_y_t > -math.inf and (
            (rest == "run/status" and msg.get("state") == "running" and msg.get("k") == 0)
            or (rest == "plant/y" and real and t < self.last_y_t - NEW_RUN_S))
        if self.time is None or new_run:
            base = time.time_ns() - (round(t * 1e9) if real and 0.0 <= t <= HORIZON_S else 0)
            if self.time is not None:
                base = max(base, self.time.last_ns + 1_000_000_000)
            self.time = LoopTime(base, math.nan, HORIZON_S)  # ts: learnt below
            self.last_y_t = -math.inf
        if rest == "plant/y" and real:
            self.last_y_t = t
            k = msg.get("k")
            if math.isnan(self.time.ts) and isinstance(k, int) and k > 0:
                self.time.ts = t / k  # t = k·ts (docs/topics.md), for messages without t
        elif rest == "run/status":
            ts = msg.get("ts")
            if isinstance(ts, float) and math.isfinite(ts) and ts > 0:
                self.time.ts = ts
        return self.time.of(msg)


class Thinning:
    """Which ticks of a loop are forwarded: every ``stride``-th, the smallest power of two that
    keeps them under ``SLACK`` times the budget per second of wall time, the rate measured from
    ``plant/y`` every ``WINDOW_S``. The budget is ``max_rate``, or ``lockstep_rate`` for a loop
    that runs faster than real time (ticks per second above 1.5 / ts): a lockstep loop takes all
    the CPU it gets, so every frame sent slows it, and a viewer sees its run compressed anyway. All
    per-tick topics of a forwarded tick go, so y, y_m and u stay aligned. With the defaults: a
    realtime loop at 100 Hz goes whole (its jitter does not thin it), a lockstep one at 2000
    ticks/s every 64th tick."""

    SLACK = 1.5  # a realtime loop catching up after a stall must not be thinned
    WINDOW_S = 0.5

    def __init__(self, max_rate: float, lockstep_rate: float | None = None) -> None:
        self.max_rate = max_rate
        self.lockstep_rate = max_rate if lockstep_rate is None else lockstep_rate
        self.stride = 1
        self._n = 0
        self._since = time.monotonic()

    def at(self, k: int, ts: float = math.nan) -> None:
        """The plant says it is at tick ``k`` (its run/status, every 0.5 s): the bridge need not
        receive every ``plant/y`` to know the rate (feed.py)."""
        last = getattr(self, "_last_k", None)
        self._last_k = k
        if last is not None and k > last:
            self.tick(ts, k - last)

    def tick(self, ts: float = math.nan, n: int = 1) -> None:
        """``n`` ticks went by (one ``plant/y``); ``ts`` the loop's sample time, if known."""
        self._n += n
        now = time.monotonic()
        if now - self._since >= self.WINDOW_S:
            rate = self._n / (now - self._since)
            budget = self.lockstep_rate if rate * ts > 1.5 else self.max_rate  # nan: False
            over = rate / (self.SLACK * budget) if budget > 0 else 0.0
            self.stride = 1 << max(0, math.ceil(math.log2(over))) if over > 0 else 1
            self._n, self._since = 0, now

    def keeps(self, msg: dict[str, Any]) -> bool:
        k = msg.get("k")
        return self.stride == 1 or not isinstance(k, int) or k % self.stride == 0


# ---------------------------------------------------------------- parameters
def to_parameter(name: str, value: Any) -> Parameter:
    """A config value as a Foxglove parameter, keeping floats floats (1.0 is not 1); nil (an
    unbounded limit) is a parameter without value; what the protocol cannot carry goes as JSON."""
    if value is None:
        return Parameter(name)
    if isinstance(value, float):
        return Parameter(name, value=value, type=ParameterType.Float64)
    if (isinstance(value, list) and value and any(isinstance(x, float) for x in value)
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)):
        return Parameter(name, value=[float(x) for x in value], type=ParameterType.Float64Array)
    try:
        return Parameter(name, value=value)
    except Exception:  # e.g. a list holding nil
        return Parameter(name, value=json.dumps(value, default=str))


def _coerce(changes: dict[str, Any], current: dict[str, Any]) -> dict[str, Any]:
    """A whole number sent for a float parameter is that float (JSON does not tell 2 from 2.0)."""
    out = {}
    for name, v in changes.items():
        if (isinstance(current.get(name), float) and isinstance(v, int)
                and not isinstance(v, bool)):
            v = float(v)
        out[name] = v
    return out


@dataclass
class Chan:
    channel: foxglove.Channel
    latched: bool
    last: tuple[bytes, int] | None = None  # the last message and its time, if latched


# ---------------------------------------------------------------- the bridge
class Bridge(ServerListener):
    """Zenoh samples -> Foxglove channels; Foxglove parameters and services -> config queries.
    Created before the server (it is the server's listener), attached to the bus once the
    loops are known."""

    def __init__(self, log: logging.Logger, max_rate: float = MAX_RATE,
                 lockstep_rate: float = LOCKSTEP_RATE) -> None:
        self.log = log
        self.max_rate = max_rate
        self.lockstep_rate = lockstep_rate
        self.thin: dict[str, Thinning] = {}
        self.thinned = 0
        self.ctx = foxglove.Context()
        self.server: WebSocketServer | None = None
        self.s: zenoh.Session | None = None
        self.loops: list[str] = []
        self.clocks: dict[str, LoopClock] = {}
        self.chans: dict[str, Chan | None] = {}  # None: a key whose channel could not be made
        self.by_id: dict[int, Chan] = {}
        self.rejects = codec.Rejects(log)
        self.counts: Counter[str] = Counter()
        self.sent_time = 0
        self.feed: Feed | None = None
        self.sinks: Counter[int] = Counter()  # channel id -> clients subscribed
        self.param_subs: set[str] = set()  # parameter names some client subscribed to

    # ---- set-up
    def start(self, host: str, port: int) -> WebSocketServer:
        try:
            self.server = foxglove.start_server(
                name="adaptlab", host=host, port=port, context=self.ctx, server_listener=self,
                capabilities=[Capability.Parameters, Capability.Services, Capability.Time],
                supported_encodings=["json"], message_backlog_size=BACKLOG)
        except RuntimeError as exc:
            raise BindError(_bind_message(host, port, str(exc))) from None
        return self.server

    def attach(self, s: zenoh.Session, loops: list[str]) -> None:
        self.s = s
        self.loops = loops
        self.clocks = {lp: LoopClock() for lp in loops}
        self.thin = ({lp: Thinning(self.max_rate, self.lockstep_rate) for lp in loops}
                     if self.max_rate > 0 or self.lockstep_rate > 0 else {})
        assert self.server is not None
        self.server.add_services([self._handover_service(lp) for lp in loops])
        # the keys a viewer needs now, not every sample of the loop (feed.py)
        self.feed = Feed(s, [Keys(lp).root for lp in loops])

    # ---- the data path
    def run(self) -> int:
        assert self.feed is not None
        try:
            while True:
                sample = self.feed.recv()
                if sample is not None:
                    self.take(sample)
        except Stop:
            return 0
        finally:
            self.feed.close()
            self.report()

    def take(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        parts = key.split("/", 2)
        if len(parts) < 3 or parts[1] not in self.clocks:
            return
        loop, rest = parts[1], parts[2]
        ch = self.chans.get(key, False)
        if ch is not False and (ch is None or not (ch.latched or always(rest) or ch.channel.has_sinks())):
            return  # a discovery window's sample of a channel nobody watches: not even decoded
        raw = sample.payload.to_bytes()
        thin = self.thin.get(loop)
        if ch and thin is not None and thin.stride > 1 and is_per_tick(rest):
            k = peek_k(raw)  # a tick the thinning drops is not decoded either
            if k is not None and k % thin.stride:
                self.thinned += 1
                return
        try:
            msg = codec.decode_any(raw)
        except codec.Reject as r:
            self.rejects.add(key, r.reason)
            return
        ns = self.clocks[loop].of(rest, msg)
        if rest.endswith("/params"):  # a service applied a change (or started): tell the viewers
            self._push(loop, key, rest.removesuffix("/params"), msg)
        if thin is not None and rest == "run/status" and msg.get("service") == "plant" \
                and isinstance(msg.get("k"), int):
            lt = self.clocks[loop].time
            thin.at(msg["k"], lt.ts if lt is not None else math.nan)
        per_tick = is_per_tick(rest)
        keep = thin is None or not per_tick or thin.keeps(msg)
        # the server's clock: the loop's time of what is forwarded (plant/y comes only while a
        # client watches it, feed.py)
        if keep and per_tick and loop == self.loops[0] and ns > self.sent_time:
            assert self.server is not None
            self.server.broadcast_time(ns)
            self.sent_time = ns
        if ch is False:  # made on the first sample, thinned or not, so clients see it early
            ch = self._channel(key, rest, msg)
        if ch is None:
            return
        if not keep:
            self.thinned += 1
            return
        self.counts[loop] += 1
        sinks = ch.channel.has_sinks()
        if sinks or ch.latched:
            try:
                data = encode(msg)
            except ValueError as exc:  # too deep or too large to encode (mcap_io.Unloggable)
                self.rejects.add(key, "unloggable", str(exc)[:80])
                return
            if ch.latched:
                ch.last = (data, ns)
            if sinks:
                ch.channel.log(data, log_time=ns)

    def _channel(self, key: str, rest: str, msg: dict[str, Any]) -> Chan | None:
        try:
            schema = json.dumps(json_schema(rest, msg), separators=(",", ":")).encode()
            channel = foxglove.Channel(key, schema=Schema(name=key, encoding="jsonschema", data=schema),
                                       message_encoding="json", context=self.ctx)
        except Exception as exc:  # a key or first message the SDK refuses: count, go on
            self.rejects.add(key, "no_channel", str(exc))
            self.chans[key] = None
            return None
        ch = Chan(channel, rest in LATCHED or rest.startswith("rejects/"))
        self.chans[key] = ch
        self.by_id[channel.id()] = ch
        return ch

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self.sinks[channel.id] += 1
        if self.feed is not None and not always(channel.topic.split("/", 2)[-1]):
            self.feed.follow(channel.topic)  # its samples from now on, not only in windows
        ch = self.by_id.get(channel.id)
        if ch is not None and ch.last is not None:
            data, ns = ch.last
            # from another thread: this callback runs inside the server's subscribe handling
            threading.Thread(target=ch.channel.log, args=(data,),
                             kwargs={"log_time": ns, "sink_id": client.id}, daemon=True).start()

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        self.sinks[channel.id] -= 1
        if self.sinks[channel.id] <= 0:
            del self.sinks[channel.id]
            if self.feed is not None:
                self.feed.unfollow(channel.topic)

    # ---- parameters: the services' config queryables
    def _name(self, loop: str, service: str, param: str) -> str:
        return f"{service}.{param}" if len(self.loops) == 1 else f"{loop}/{service}.{param}"

    def _split(self, name: str) -> tuple[str, str, str]:
        """``plant.b`` -> (loop, "plant", "b"); with several loops ``mrac/plant.b``."""
        path, dot, param = name.rpartition(".")
        if not (dot and path and param):
            raise ValueError(f"parameter {name!r}: expected SERVICE.NAME, e.g. plant.b or "
                             "controller/mrac.gamma")
        if len(self.loops) == 1:
            return self.loops[0], path, param
        loop, slash, service = path.partition("/")
        if not slash or loop not in self.loops:
            raise ValueError(f"parameter {name!r}: expected LOOP/SERVICE.NAME with LOOP one of "
                             f"{', '.join(self.loops)}")
        return loop, service, param

    def _query(self, key: str, payload: dict[str, Any] | None
               ) -> list[tuple[str, dict[str, Any] | None, str | None]]:
        """(key, reply map, error) for each queryable answering ``key`` (tools.config_cmd)."""
        assert self.s is not None
        out: list[tuple[str, dict[str, Any] | None, str | None]] = []
        raw = codec.encode(payload) if payload is not None else None
        for reply in self.s.get(key, payload=raw, timeout=QUERY_TIMEOUT_S,
                                target=zenoh.QueryTarget.ALL):
            if reply.ok is not None:
                try:
                    out.append((str(reply.ok.key_expr), codec.decode_any(reply.ok.payload.to_bytes()),
                                None))
                except codec.Reject as r:
                    out.append((str(reply.ok.key_expr), None, f"unreadable reply ({r.reason})"))
                continue
            err = reply.err.payload.to_bytes()
            try:
                m = codec.decode_any(err)
                out.append((str(m.get("key", key)), None, str(m.get("error"))))
            except codec.Reject:
                out.append((key, None, err.decode("utf-8", "replace")))
        return out

    def _read(self, loop: str, services: set[str] | None) -> dict[tuple[str, str], Any]:
        """(service, param) -> value of the loop's services (all of them when None)."""
        k = Keys(loop)
        keys = [f"{k.root}/**/config"] if services is None else [k.config(x) for x in sorted(services)]
        out: dict[tuple[str, str], Any] = {}
        for key in keys:
            for rkey, m, _err in self._query(key, None):
                if m is None:
                    continue
                service = rkey.removeprefix(k.root + "/").removesuffix("/config")
                out.update({(service, str(p)): v for p, v in m.items()})
        return out

    def on_get_parameters(self, client: Client, param_names: list[str],
                          request_id: str | None = None) -> list[Parameter]:
        if self.s is None:
            return []
        try:
            wanted: dict[str, set[str]] = {}
            for name in param_names:
                loop, service, _ = self._split(name)
                wanted.setdefault(loop, set()).add(service)
            values = {}
            for loop in (self.loops if not param_names else sorted(wanted)):
                for (service, p), v in self._read(loop, wanted.get(loop)).items():
                    values[self._name(loop, service, p)] = v
            if param_names:
                values = {n: values[n] for n in param_names if n in values}
            return [to_parameter(n, v) for n, v in sorted(values.items())]
        except Exception as exc:  # never let a request take the bridge down
            self._status(f"getParameters: {exc}")
            return []

    def on_set_parameters(self, client: Client, parameters: list[Parameter],
                          request_id: str | None = None) -> list[Parameter]:
        if self.s is None:
            return []
        out: list[Parameter] = []
        groups: dict[tuple[str, str], dict[str, Any]] = {}
        for p in parameters:
            try:
                loop, service, name = self._split(p.name)
            except ValueError as exc:
                self._status(str(exc))
                continue
            groups.setdefault((loop, service), {})[name] = p.get_value()
        for (loop, service), changes in groups.items():
            try:
                out += self._set(loop, service, changes)
            except Exception as exc:
                self._status(f"{service}: {exc}")
        return out

    def _set(self, loop: str, service: str, changes: dict[str, Any]) -> list[Parameter]:
        current = {p: v for (_, p), v in self._read(loop, {service}).items()}
        changes = _coerce(changes, current)
        key = Keys(loop).config(service)
        replies = self._query(key, changes)
        errors = [f"{k}: {e}" for k, _, e in replies if e is not None]
        accepted = [m for _, m, e in replies if m is not None and e is None]
        if errors or not accepted:
            self._status("; ".join(errors) or f"no service answered on {key}")
            return [to_parameter(self._name(loop, service, n), current.get(n)) for n in changes]
        params = accepted[0].get("params", {})
        self.log.info("%s/%s: set %s", loop, service, changes)
        return [to_parameter(self._name(loop, service, n), params.get(n, v))
                for n, v in changes.items()]

    # ---- parameter updates: what the loop applies now, whoever changed it
    def on_parameters_subscribe(self, param_names: list[str]) -> None:
        self.param_subs.update(param_names)

    def on_parameters_unsubscribe(self, param_names: list[str]) -> None:
        self.param_subs.difference_update(param_names)

    def _push(self, loop: str, key: str, service: str, msg: dict[str, Any]) -> None:
        """A ``<service>/params`` message (core/runtime.ConfigEndpoint.applied): its values go to
        the clients subscribed to them, within the tick the change reached the bus. The service
        is the key's, which the ACL guards in secure mode: a payload naming another one is
        refused (counted), or a controller's certificate could show viewers the plant's b."""
        if msg.get("service") != service:
            self.rejects.add(key, "not_its_key")
            return
        if self.server is None or not self.param_subs:
            return
        values = [to_parameter(self._name(loop, service, str(p)), v) for p, v in msg.items()
                  if p not in ("service", "k") and self._name(loop, service, str(p)) in self.param_subs]
        if values:
            self.server.publish_parameter_values(values)

    def _status(self, message: str) -> None:
        self.log.warning("%s", message)
        if self.server is not None:
            self.server.publish_status(message, StatusLevel.Error)

    # ---- the handover service
    def _handover_service(self, loop: str) -> Service:
        def schema(name: str, body: dict[str, Any]) -> MessageSchema:
            return MessageSchema(encoding="json", schema=Schema(
                name=name, encoding="jsonschema", data=json.dumps(body).encode()))

        return Service(f"{Keys(loop).root}/{SET_OWNER}", handler=self._handover(loop),
                       schema=ServiceSchema("adaptlab/SetOwner",
                                            request=schema("adaptlab/SetOwnerRequest", _REQUEST_SCHEMA),
                                            response=schema("adaptlab/SetOwnerResponse",
                                                            _RESPONSE_SCHEMA)))

    def _handover(self, loop: str) -> Callable[[ServiceRequest], bytes]:
        def handle(req: ServiceRequest) -> bytes:
            try:
                body = json.loads(req.payload.decode("utf-8") or "{}")
            except ValueError:
                body = None
            name = body.get("controller") if isinstance(body, dict) else None
            if not isinstance(name, str) or not name:
                raise Refused('expected a JSON request {"controller": NAME}')
            key = Keys(loop).config("plant")
            replies = self._query(key, {"owner": name})
            errors = [e for _, _, e in replies if e is not None]
            if errors or not replies:
                raise Refused("; ".join(errors) or f"no plant answered on {key}")
            self.log.info("%s: actuator handed to %s", loop, name)
            return json.dumps({"accepted": True, "owner": name, "loop": loop}).encode()

        return handle

    def report(self) -> None:
        n = sum(self.counts.values())
        self.log.info("bridged %d messages on %d topics (%d more thinned out, --max-rate)", n,
                      sum(c is not None for c in self.chans.values()), self.thinned)
        for (key, reason), c in sorted(self.rejects.counts.items()):
            self.log.warning("  %s: %d %s payloads dropped", key, c, reason)


# ---------------------------------------------------------------- finding the loops
def running_loops(s: zenoh.Session, loop: str | None) -> dict[str, set[str]]:
    """loop -> its live services, from the ``adaptlab/<loop>/alive/<service>`` tokens."""
    out: dict[str, set[str]] = {}
    for reply in s.liveliness().get(f"adaptlab/{loop or '*'}/alive/**", timeout=1.0):
        if reply.ok is None:
            continue
        parts = str(reply.ok.key_expr).split("/", 3)
        if len(parts) == 4:
            out.setdefault(parts[1], set()).add(parts[3])
    return out


def wait_for_loops(s: zenoh.Session, loop: str | None, wait: float, where: str) -> list[str] | None:
    """The loops to bridge, waiting up to ``wait`` seconds for one to appear; None if none did."""
    deadline = time.monotonic() + wait
    said = False
    while True:
        found = running_loops(s, loop)
        if found:
            if said:
                print(f"adaptlab foxglove: found {', '.join(sorted(found))}", file=sys.stderr)
            return sorted(found)
        if loop:
            others = sorted(running_loops(s, None))
            what = (f"loop {loop!r} is not running on the bus at {where} (no adaptlab/{loop}/alive/** "
                    "token" + (f"; running: {', '.join(others)}" if others else "") + ")")
        else:
            what = f"no loop is running on the bus at {where} (no adaptlab/*/alive/** token)"
        if time.monotonic() >= deadline:
            print(f"adaptlab foxglove: {what}" + (f" after {wait:g} s" if wait > 0 else "")
                  + "; start one with `adaptlab up EXP.toml` or give a longer --wait", file=sys.stderr)
            return None
        if not said:
            print(f"adaptlab foxglove: {what}; waiting up to {wait:g} s (--wait)", file=sys.stderr)
            said = True
        time.sleep(0.5)


# ---------------------------------------------------------------- command line
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="adaptlab foxglove",
        description="Bridge a running loop's Zenoh keys to a Foxglove WebSocket server: open "
                    "ws://HOST:PORT in Foxglove or Lichtblick (docs/foxglove.md). Parameters "
                    "read and change the services' config (plant.b, controller/NAME.gamma, ...); "
                    f"the service adaptlab/LOOP/{SET_OWNER} hands the actuator to a controller.")
    p.add_argument("loop", nargs="?", metavar="LOOP",
                   help="the loop ([loop].name); default: every loop running on the bus")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"WebSocket port (default {DEFAULT_PORT}, Foxglove's; 0: pick a free one)")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"address to listen on (default {DEFAULT_HOST}; the server has no "
                        "authentication: 0.0.0.0 lets anyone on the network change parameters)")
    p.add_argument("--wait", type=float, default=30.0, metavar="S",
                   help="wait this long for the loop to appear on the bus (default 30 s; 0: look "
                        "once), then exit 2")
    p.add_argument("--max-rate", type=float, default=MAX_RATE, metavar="HZ",
                   help=f"thin a loop that runs faster than about HZ ticks per second to every "
                        f"2nd, 4th, ... tick, all its topics alike (default {MAX_RATE:g}; 0: no limit)")
    p.add_argument("--lockstep-rate", type=float, default=LOCKSTEP_RATE, metavar="HZ",
                   help=f"the same for a loop faster than real time, lockstep (default "
                        f"{LOCKSTEP_RATE:g}; 0: no limit): it takes all the CPU it gets")
    p.add_argument("--nice", type=int, default=10, metavar="N",
                   help="lower the bridge's CPU priority by N (default 10; 0 keeps it) so that on "
                        "a busy machine the loop's services run first")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    bus.add_bus_flags(p)
    return p


def main(argv: list[str]) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if not 0 <= args.port <= 65535:
        p.error(f"--port: expected 0..65535, got {args.port}")
    if args.max_rate < 0 or args.lockstep_rate < 0:
        p.error("--max-rate, --lockstep-rate: expected a rate >= 0 (0: no limit)")
    if args.wait < 0:
        p.error(f"--wait: expected a number of seconds >= 0, got {args.wait:g}")
    log = setup_logging("foxglove", args.verbose)
    # one Zenoh receive thread instead of two: a sixth less bridge CPU a tick with a client on every
    # channel, in 4 alternated runs (docs/benchmarks.md); read when the session opens, below
    os.environ.setdefault("ZENOH_RUNTIME", BRIDGE_RUNTIME)
    if args.nice > 0:
        try:
            os.nice(args.nice)
        except OSError:
            pass
    install_stop_handlers()
    bridge = Bridge(log, args.max_rate, args.lockstep_rate)
    try:
        server = bridge.start(args.host, args.port)
    except BindError as exc:
        print(f"adaptlab foxglove: {exc}", file=sys.stderr)
        return 2
    try:
        conf = bus.config_from_args(args)
        with bus.session(conf, "foxglove", args.connect_timeout) as s:
            loops = wait_for_loops(s, args.loop, args.wait, bus.endpoints_of(conf))
            if loops is None:
                return 2
            bridge.attach(s, loops)
            url = f"ws://{args.host}:{server.port}"
            log.info("serving %s at %s (Foxglove or Lichtblick: open connection > Foxglove "
                     "WebSocket); actuator service %s", ", ".join(loops), url,
                     ", ".join(f"adaptlab/{lp}/{SET_OWNER}" for lp in loops))
            return bridge.run()
    except ConnectionError as exc:
        print(f"adaptlab foxglove: {exc}", file=sys.stderr)
        return 3
    except (bus.BusFlagError, bus.SecureModeError) as exc:
        print(f"adaptlab foxglove: {exc}", file=sys.stderr)
        return 2
    except Stop:
        return 0
    finally:
        server.stop()
