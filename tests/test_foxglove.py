"""The Foxglove live view (issue 11, item 5; docs/foxglove.md): a real loop, the real bridge
(`adaptlab foxglove`), and a WebSocket client that speaks the Foxglove protocol as its spec
(foxglove/ws-protocol docs/spec.md, subprotocol ``foxglove.websocket.v1``) writes it: JSON ops,
binary frames with little-endian ids and nanosecond timestamps.

The client offers ``foxglove.websocket.v1`` and ``foxglove.sdk.v1``, as Lichtblick does: the
foxglove-sdk server (0.30) accepts only the second name, the same protocol renamed
(docs/foxglove.md, "Clients")."""

from __future__ import annotations

import asyncio
import json
import math
import re
import signal
import socket
import struct
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import pytest
import viewer_rules
from conftest import EXPERIMENTS, REPO, adaptlab, client_session, free_port, spawn, wait_past_tick
from websockets.asyncio.client import ClientConnection, connect

LOOP = "mrac_swap"  # two controllers: "slow" owns the actuator, "fast" stands by
ROOT = f"adaptlab/{LOOP}"
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


def parse(frame: str | bytes) -> dict[str, Any]:
    """One WebSocket message of the protocol, decoded per the spec's tables."""
    if isinstance(frame, str):
        return {"kind": "json", **json.loads(frame)}
    op = frame[0]
    if op == 0x01:  # Message Data: opcode, uint32 subscription id, uint64 timestamp, payload
        sub, ts = struct.unpack_from("<IQ", frame, 1)
        return {"kind": "data", "sub": sub, "ts": ts, "msg": json.loads(frame[13:])}
    if op == 0x02:  # Time: opcode, uint64 timestamp
        return {"kind": "time", "ts": struct.unpack_from("<Q", frame, 1)[0]}
    if op == 0x03:  # Service Call Response: service id, call id, encoding length, encoding, payload
        sid, cid, n = struct.unpack_from("<III", frame, 1)
        return {"kind": "service", "service": sid, "call": cid,
                "encoding": frame[13:13 + n].decode(), "payload": frame[13 + n:]}
    return {"kind": f"binary 0x{op:02x}"}


class Client:
    """Reads frames and keeps what the server announced (channels, services, statuses)."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self.services: dict[str, dict[str, Any]] = {}
        self.statuses: list[dict[str, Any]] = []
        self.times: list[int] = []
        self.pushes: list[dict[str, Any]] = []  # parameterValues frames no request asked for
        self.subs: dict[int, str] = {}
        self._next_sub = 1

    async def send(self, **op: Any) -> None:
        await self.ws.send(json.dumps(op))

    async def until(self, pred: Callable[[dict[str, Any]], bool], what: str,
                    timeout: float = 20.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out waiting for {what}")
            try:
                f = parse(await asyncio.wait_for(self.ws.recv(), left))
            except TimeoutError:
                continue
            if f["kind"] == "json" and f["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in f["channels"]})
            elif f["kind"] == "json" and f["op"] == "advertiseServices":
                self.services.update({s["name"]: s for s in f["services"]})
            elif f["kind"] == "json" and f["op"] == "status":
                self.statuses.append(f)
                gone = re.search(r"unknown channel\D*(\d+)", f["message"])
                for sid, topic in self.subs.items():  # subscribed before the server knew it
                    if gone and self.channels.get(topic, {}).get("id") == int(gone.group(1)):
                        await self.send(op="subscribe", subscriptions=[{"id": sid,
                                                                        "channelId": int(gone.group(1))}])
            elif f["kind"] == "time":
                self.times.append(f["ts"])
            elif f["kind"] == "json" and f["op"] == "parameterValues" and "id" not in f:
                self.pushes.append(f)
            if pred(f):
                return f

    async def subscribe(self, topic: str) -> int:
        if topic not in self.channels:
            await self.until(lambda f: topic in self.channels, f"the channel {topic}")
        sid = self._next_sub
        self._next_sub += 1
        self.subs[sid] = topic
        # foxglove-sdk 0.30 may refuse a subscription sent the instant a channel is advertised
        # ("attempted to subscribe to unknown channel"): give it a moment, as a person would
        await asyncio.sleep(0.1)
        await self.send(op="subscribe", subscriptions=[{"id": sid, "channelId": self.channels[topic]["id"]}])
        return sid

    async def call(self, name: str, call_id: int, request: dict[str, Any]) -> dict[str, Any]:
        """Service Call Request (opcode 0x02) with a JSON payload; the response or the failure."""
        if name not in self.services:
            await self.until(lambda f: name in self.services, f"the service {name}")
        sid = self.services[name]["id"]
        enc = b"json"
        await self.ws.send(struct.pack("<BIII", 0x02, sid, call_id, len(enc)) + enc
                           + json.dumps(request).encode())
        return await self.until(
            lambda f: (f["kind"] == "service" and f["call"] == call_id)
            or (f["kind"] == "json" and f["op"] == "serviceCallFailure" and f["callId"] == call_id),
            f"the answer to service call {call_id}")


def _params(frame: dict[str, Any]) -> dict[str, Any]:
    return {p["name"]: p.get("value") for p in frame["parameters"]}


async def _session(port: int, endpoint: str) -> dict[str, Any]:
    deadline = time.monotonic() + 30.0
    while True:  # the bridge listens at once, before it found the loop
        try:
            ws = await connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None,
                               open_timeout=5)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    out: dict[str, Any] = {"subprotocol": ws.subprotocol}
    async with ws:
        c = Client(ws)
        info = await c.until(lambda f: f["kind"] == "json", "serverInfo")
        out["info"] = info

        # live samples of plant/y, stamped with the loop's time
        y = await c.subscribe(f"{ROOT}/plant/y")
        ys = []
        while len(ys) < 30:
            ys.append(await c.until(lambda f: f["kind"] == "data" and f["sub"] == y, "plant/y data"))
        out["ys"] = ys
        out["y_channel"] = c.channels[f"{ROOT}/plant/y"]

        # Parameters: read plant.b and every parameter; change plant.b
        await c.send(op="getParameters", parameterNames=["plant.b"], id="get-b")
        out["get_b"] = _params(await c.until(lambda f: f.get("id") == "get-b", "getParameters reply"))
        await c.send(op="getParameters", parameterNames=[], id="get-all")
        out["get_all"] = _params(await c.until(lambda f: f.get("id") == "get-all", "all parameters"))
        await c.send(op="setParameters", parameters=[{"name": "plant.b", "value": 0.6}], id="set-b")
        out["set_b"] = _params(await c.until(lambda f: f.get("id") == "set-b", "setParameters reply"))
        truth = await c.subscribe(f"{ROOT}/plant/truth")  # advertised once it changed
        out["truth"] = (await c.until(
            lambda f: f["kind"] == "data" and f["sub"] == truth and f["msg"].get("b") == 0.6,
            "plant/truth with b = 0.6"))["msg"]
        # a value the controller refuses: an error status, the parameter keeps its value
        await c.send(op="setParameters", parameters=[{"name": "controller/slow.gamma", "value": -1}],
                     id="set-bad")
        out["set_bad"] = _params(await c.until(lambda f: f.get("id") == "set-bad", "refused set"))
        out["statuses"] = list(c.statuses)

        # pushed parameters name the service of their key: a forged <service>/params naming
        # another service is refused; one on its own key goes out (plain mode trusts the bus,
        # secure mode's ACL guards the key). One session's puts arrive in order: once a push of
        # the first valid one shows the subscription is in, the forgery behind it is judged
        # before the second valid one is pushed.
        await c.send(op="subscribeParameterUpdates",
                     parameterNames=["plant.b", "controller/slow.gamma"])

        def pushed(gamma: float) -> Callable[[dict[str, Any]], bool]:
            return lambda f: (f.get("op") == "parameterValues" and "id" not in f
                              and _params(f).get("controller/slow.gamma") == gamma)

        with client_session(endpoint) as zs:
            key = f"{ROOT}/controller/slow/params"
            for _ in range(100):
                zs.put(key, msgpack.packb({"service": "controller/slow", "gamma": 7.0}))
                try:
                    await c.until(pushed(7.0), "a push of gamma 7.0", 0.3)
                    break
                except AssertionError:
                    pass
            c.pushes.clear()
            zs.put(key, msgpack.packb({"service": "plant", "b": 99.0}))
            zs.put(key, msgpack.packb({"service": "controller/slow", "gamma": 7.5}))
            await c.until(pushed(7.5), "the pushed gamma 7.5")
        out["pushes"] = [_params(f) for f in c.pushes]

        # the actuator service: a controller that is not there, then the standby one
        name = f"{ROOT}/plant/set_owner"
        out["call_bad"] = await c.call(name, 1, {"controller": "nope"})
        out["call_fast"] = await c.call(name, 2, {"controller": "fast"})
        out["owner_after"] = (await c.until(
            lambda f: f["kind"] == "data" and f["sub"] == y and f["msg"].get("owner") == "fast",
            "plant/y naming the new owner"))["msg"]

        # bad payloads on the bus: not msgpack (counted), and NaN (sent as null)
        with client_session(endpoint) as zs:
            nan_key = f"{ROOT}/test/nan"
            nan_payload = msgpack.packb({"k": 0, "t": 0.0, "x": math.nan})  # tick 0: never thinned
            zs.put(nan_key, nan_payload)
            while nan_key not in c.channels:
                zs.put(nan_key, nan_payload)
                try:
                    await c.until(lambda f: nan_key in c.channels, "the test/nan channel", 0.3)
                except AssertionError:
                    pass
            nan_sub = await c.subscribe(nan_key)
            for _ in range(100):
                zs.put(nan_key, nan_payload)
                try:
                    out["nan"] = (await c.until(lambda f: f["kind"] == "data" and f["sub"] == nan_sub,
                                                "test/nan data", 0.3))["msg"]
                    break
                except AssertionError:
                    pass
            # the garbage once this session is known to deliver, then a NaN behind it: one
            # session's puts reach a subscriber in order, so the garbage is in when it is. On the
            # watched key: the bridge receives an unwatched key only in its discovery windows
            # (services/foxglove/feed.py)
            zs.put(nan_key, b"\xc1 not msgpack")
            for _ in range(100):
                zs.put(nan_key, nan_payload)
                try:
                    await c.until(lambda f: f["kind"] == "data" and f["sub"] == nan_sub,
                                  "test/nan data after the garbage", 0.3)
                    break
                except AssertionError:
                    pass
        out["times"] = list(c.times)
        out["channels"] = dict(c.channels)
        out["services"] = dict(c.services)
    return out


def _stop(p: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
    if p.poll() is None:
        p.send_signal(sig)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    return p.returncode


@pytest.mark.bus
def test_live_view_over_the_foxglove_protocol(router: str, tmp_path: Path) -> None:
    up = spawn("up", str(EXPERIMENTS / "mrac_swap.toml"), "-e", router, "--timing", "realtime",
               "--no-logger", "--set", "loop.duration=600", "--out", str(tmp_path / "run.mcap"),
               stdout=subprocess.DEVNULL, stderr=open(tmp_path / "up.err", "w"))  # noqa: SIM115
    bridge = None
    try:
        with client_session(router) as s:
            wait_past_tick(s, ROOT, 5, timeout=60.0)
        port = free_port()
        # no LOOP: the bridge finds the running loop by its liveliness tokens
        bridge = spawn("foxglove", "-e", router, "--port", str(port), "--wait", "30",
                       stdout=subprocess.DEVNULL, stderr=open(tmp_path / "bridge.err", "w"))  # noqa: SIM115
        out = asyncio.run(asyncio.wait_for(_session(port, router), 90.0))
        assert bridge.poll() is None, "the bridge died"
        assert _stop(bridge) == 0
        err = (tmp_path / "bridge.err").read_text()
    finally:
        if bridge is not None:
            _stop(bridge, signal.SIGKILL)
        _stop(up)

    assert out["subprotocol"] in SUBPROTOCOLS
    info = out["info"]
    assert info["op"] == "serverInfo"
    assert {"parameters", "services", "time"} <= set(info["capabilities"])
    assert "json" in info["supportedEncodings"]  # service calls in JSON (Lichtblick needs it)

    # one channel per key, JSON with the key's declared schema
    ch = out["y_channel"]
    assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
    schema = json.loads(ch["schema"])
    assert {"k", "t", "y"} <= set(schema["required"])
    assert schema["properties"]["y"]["type"] == "number"  # one type: the viewers' rule
    # every channel advertised passes Lichtblick's parseJsonSchema rules (tests/viewer_rules.py)
    assert viewer_rules.refusals({t: c["schema"] for t, c in out["channels"].items()}) == {}
    assert {f"{ROOT}/plant/applied", f"{ROOT}/controller/slow/state", f"{ROOT}/reference/r"} \
        <= set(out["channels"])

    # live samples: consecutive ticks, the timestamp is the loop's t after a fixed base
    ys = out["ys"]
    ks = [f["msg"]["k"] for f in ys]
    assert ks == sorted(ks) and ks[-1] - ks[0] >= len(ks) - 1
    base = {f["ts"] - round(f["msg"]["t"] * 1e9) for f in ys}
    assert max(base) - min(base) <= 1000, "message time != base + t"
    assert out["times"] and out["times"] == sorted(out["times"])  # the time capability's clock

    # Parameters mapped onto the config queryables
    assert out["get_b"] == {"plant.b": 1.01}
    assert out["get_all"]["controller/slow.gamma"] == 0.5
    assert out["get_all"]["controller/fast.gamma"] == 2.0
    assert out["get_all"]["plant.owner"] == "slow"
    assert out["set_b"] == {"plant.b": 0.6}
    assert out["truth"]["b"] == 0.6  # the plant applied it
    assert out["set_bad"] == {"controller/slow.gamma": 0.5}
    assert any(st["level"] == 2 and "gamma" in st["message"] for st in out["statuses"])

    assert out["pushes"] and not any(p.get("plant.b") == 99.0 for p in out["pushes"]), out["pushes"]
    assert re.search(rf"{ROOT}/controller/slow/params: 1 not_its_key payloads dropped", err), err

    # the actuator service: refused with the plant's reason, then handed over
    bad = out["call_bad"]
    assert bad["kind"] == "json" and bad["op"] == "serviceCallFailure" and "nope" in bad["message"]
    ok = out["call_fast"]
    assert ok["kind"] == "service" and ok["encoding"] == "json"
    assert json.loads(ok["payload"]) == {"accepted": True, "owner": "fast", "loop": LOOP}
    assert out["owner_after"]["owner"] == "fast" and out["owner_after"]["epoch"] >= 1

    # bad payloads counted, never fatal; NaN arrives as null
    assert out["nan"] == {"k": 0, "t": 0.0, "x": None}
    assert re.search(rf"{ROOT}/test/nan: 1 malformed payloads dropped", err), err


@pytest.mark.bus
def test_port_in_use_exits_2_naming_it() -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        p = adaptlab("foxglove", "-e", f"tcp/127.0.0.1:{free_port()}", "--port", str(port),
                     check=False, timeout=60)
    assert p.returncode == 2, p.stderr
    assert f"port {port} on 127.0.0.1 is in use" in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.bus
def test_no_loop_running_says_so_and_exits_2(router: str) -> None:
    p = adaptlab("foxglove", "-e", router, "--port", "0", "--wait", "1", check=False, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "no loop is running on the bus" in p.stderr and "adaptlab up" in p.stderr
    assert "waiting up to 1 s" in p.stderr  # it retried before giving up
    p = adaptlab("foxglove", "nosuch", "-e", router, "--port", "0", "--wait", "0", check=False,
                 timeout=60)
    assert p.returncode == 2, p.stderr
    assert "loop 'nosuch' is not running" in p.stderr
    assert "Traceback" not in p.stderr


def _leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def test_the_layout_is_a_layout_file_of_the_demo_loop() -> None:
    """deploy/foxglove/adaptlab_layout.json: the fields Lichtblick's importer requires
    (validateLayoutData), a mosaic of configured panels, and plot paths that name keys and
    fields the MRAC demo publishes (services/core/topics.py, the registry's fields)."""
    from services.algorithms import registry
    from services.core.experiment import load
    from services.core.topics import topic_of
    from services.foxglove.bridge import SET_OWNER

    doc = json.loads((REPO / "deploy" / "foxglove" / "adaptlab_layout.json").read_text())
    assert isinstance(doc["configById"], dict) and isinstance(doc["globalVariables"], dict)
    assert isinstance(doc["userNodes"], dict) and isinstance(doc["playbackConfig"]["speed"], int | float)
    panels = doc["configById"]
    assert sorted(_leaves(doc["layout"])) == sorted(panels)
    assert {p.split("!")[0] for p in panels} <= {"Plot", "Parameters", "CallService", "RawMessages"}

    root = f"adaptlab/{load(EXPERIMENTS / 'mrac_demo.toml').loop}/"
    mrac = registry.CONTROLLERS[("mrac", "float64")].fields_for()
    plotted = set()
    for pid, cfg in panels.items():
        if not pid.startswith("Plot!"):
            continue
        assert cfg["xAxisVal"] == "timestamp"
        # the whole log on the axis: with a following width Lichtblick's web build drew no
        # curve of runs/demo.mcap in headless Chromium (docs/foxglove.md)
        assert "followingViewWidth" not in cfg, pid
        for path in cfg["paths"]:
            if path["value"].replace(".", "", 1).isdigit():  # a reference line (θ*)
                continue
            key, field = path["value"].rsplit(".", 1)
            assert key.startswith(root), path
            t = topic_of(key.removeprefix(root))
            assert t is not None, key
            declared = {f.name for f in t.fields + t.optional} | (mrac if t.open else set())
            assert field in declared, path
            plotted.add(field)
    assert {"y", "ym", "r", "u", "theta1", "theta2"} <= plotted
    call = panels["CallService!owner"]
    assert call["serviceName"] == root + SET_OWNER
    assert "controller" in json.loads(call["requestPayload"])


def test_the_clock_is_the_loop_time_and_never_goes_back() -> None:
    from services.foxglove.bridge import LoopClock

    c = LoopClock()
    c.of("run/status", {"state": "running", "k": 0, "service": "plant", "ts": 0.01})
    y1 = c.of("plant/y", {"k": 1, "t": 0.01, "y": 0.0})
    y2 = c.of("plant/y", {"k": 101, "t": 1.01, "y": 0.0})
    assert y2 - y1 == 1_000_000_000  # t after a fixed base
    st = c.of("run/status", {"state": "running", "k": 51, "service": "plant"})  # no t: k·ts
    assert st == y1 + 500_000_000
    assert c.of("plant/y", {"k": 102, "t": 1e300, "y": 0.0}) == st  # a garbled t keeps the last
    again = c.of("run/status", {"state": "running", "k": 0, "service": "plant", "ts": 0.01})
    assert again > y2 and c.of("plant/y", {"k": 1, "t": 0.01, "y": 0.0}) > again  # a new run


def test_a_fast_loop_is_thinned_by_whole_ticks() -> None:
    from services.foxglove.bridge import Thinning

    th = Thinning(100.0)
    th._n, th._since = 140, time.monotonic() - 1.0  # a realtime 100 Hz loop catching up: whole
    th.tick()
    assert th.stride == 1 and th.keeps({"k": 7})
    th._n, th._since = 999, time.monotonic() - 1.0  # realtime at 1 kHz (ts = 1 ms)
    th.tick(0.001)
    assert th.stride == 8 and 1000 / th.stride <= 1.5 * 100
    th = Thinning(100.0, 25.0)
    th._n, th._since = 1999, time.monotonic() - 1.0  # lockstep at 2000 ticks/s, ts = 10 ms
    th.tick(0.01)
    assert th.stride == 64 and 2000 / th.stride <= 1.5 * 25
    assert th.keeps({"k": 128}) and not th.keeps({"k": 33}) and th.keeps({"state": "done"})


def test_the_thinning_learns_the_rate_from_the_plants_status() -> None:
    """The bridge no longer receives every plant/y (feed.py): run/status's k gives the rate."""
    from services.foxglove.bridge import Thinning

    th = Thinning(100.0, 25.0)
    th.at(0, 0.01)
    th._since = time.monotonic() - 1.0
    th.at(2000, 0.01)  # 2000 ticks in a second of a 10 ms loop: lockstep
    assert th.stride == 64
    th.at(1000, 0.01)  # a new run from tick 0 counts nothing backwards
    assert th._n == 0


def test_a_tick_is_read_without_decoding_and_odd_payloads_are_left_to_the_decoder() -> None:
    from services.core import messages
    from services.foxglove.feed import always, peek_k

    for k in (0, 5, 127, 128, 300, 70_000, 2**33, 2**64 - 1):
        assert peek_k(msgpack.packb(messages.y_msg(k, 0.1, 0.5, "a", 0))) == k
    for raw in (b"", b"\x81\xa1k\xcd\x01", msgpack.packb({"t": 1, "k": 3}), msgpack.packb({"k": -3}),
                msgpack.packb([1, 2]), b"\xc1 not msgpack"):
        assert peek_k(raw) is None
    assert all(always(r) for r in ("run/status", "plant/truth", "rejects/plant", "controller/a/params"))
    assert not any(always(r) for r in ("plant/y", "controller/a/u", "controller/a/state", "test/nan"))
