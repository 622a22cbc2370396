"""The live bridge through the official Foxglove client, `@foxglove/ws-protocol` from npm
(tests/node, installed by ./lab setup): an outside program's rules, not ours (issue 21, item 3).

It decodes plant/y, every advertised schema passes the viewers' parser rules, getParameters reads
what the loop applies, and parameter changes made elsewhere (a config query on the bus, as
`adaptlab set` sends, and a handover) are pushed to a client subscribed to those parameters."""

from __future__ import annotations

import json
import queue
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import viewer_rules
from conftest import EXPERIMENTS, REPO, client_session, free_port, set_live, spawn, wait_past_tick

pytestmark = pytest.mark.bus
LOOP = "mrac_swap"
ROOT = f"adaptlab/{LOOP}"
NODE_DIR = REPO / "tests" / "node"


class NodeClient:
    """tests/node/foxglove_client.cjs: commands on stdin, the client's events on stdout."""

    def __init__(self, url: str, protocols: list[str]) -> None:
        node = shutil.which("node")
        assert node is not None, "node is missing: ./lab setup installs it (as root)"
        assert (NODE_DIR / "node_modules" / "@foxglove" / "ws-protocol").is_dir(), \
            "@foxglove/ws-protocol is missing: ./lab setup installs it (npm ci in tests/node)"
        self.p = subprocess.Popen([node, "foxglove_client.cjs", url, ",".join(protocols)], cwd=NODE_DIR,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self.seen: list[dict[str, Any]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.events.put(json.loads(line))

    def send(self, **cmd: Any) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(json.dumps(cmd) + "\n")
        self.p.stdin.flush()

    def until(self, pred: Any, what: str, timeout: float = 60.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out waiting for {what}; last events {self.seen[-5:]}")
            try:
                ev = self.events.get(timeout=left)
            except queue.Empty:
                continue
            self.seen.append(ev)
            if pred(ev):
                return ev

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()


def _params(ev: dict[str, Any]) -> dict[str, Any]:
    return {p["name"]: p.get("value") for p in ev["parameters"]}


def _stop(p: subprocess.Popen, sig: int = signal.SIGINT) -> None:
    if p.poll() is None:
        p.send_signal(sig)
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _connect(port: int, protocols: list[str]) -> NodeClient:
    """The bridge listens once it started: retry a refused connection (not a 400) until then."""
    deadline = time.monotonic() + 60.0
    while True:
        c = NodeClient(f"ws://127.0.0.1:{port}", protocols)
        ev = c.until(lambda e: e["ev"] in ("open", "refused", "close"), "open, refused or close")
        if ev["ev"] != "close" or time.monotonic() > deadline:
            return c
        c.close()


def test_the_official_client_reads_and_is_told_of_changes(router: str, tmp_path: Path) -> None:
    up = spawn("up", str(EXPERIMENTS / f"{LOOP}.toml"), "-e", router, "--timing", "realtime",
               "--no-logger", "--set", "loop.duration=600",
               # no scheduled handover (t = 35 s): on a slow machine it came first, the test's own
               # then changed nothing, and no change was pushed
               "--set", "plant.events=[]", "--out", str(tmp_path / "run.mcap"),
               stdout=subprocess.DEVNULL, stderr=open(tmp_path / "up.err", "w"))  # noqa: SIM115
    bridge = client = old = None
    try:
        with client_session(router) as s:
            wait_past_tick(s, ROOT, 5, timeout=60.0)
            port = free_port()
            bridge = spawn("foxglove", LOOP, "-e", router, "--port", str(port), "--wait", "30",
                           stdout=subprocess.DEVNULL, stderr=open(tmp_path / "bridge.err", "w"))  # noqa: SIM115
            # as Lichtblick does: the protocol's name and its new one (docs/foxglove.md, "Clients")
            client = _connect(port, ["foxglove.websocket.v1", "foxglove.sdk.v1"])
            assert client.seen[-1]["ev"] == "open", client.seen
            info = client.until(lambda e: e["ev"] == "serverInfo", "serverInfo")
            channels: dict[str, dict[str, Any]] = {}

            def advertised(e: dict[str, Any], want: str) -> bool:
                if e["ev"] == "advertise":
                    channels.update({c["topic"]: c for c in e["channels"]})
                return want in channels

            for want in (f"{ROOT}/plant/y", f"{ROOT}/controller/slow/state"):
                if want not in channels:  # one advertise may carry both: do not wait for another
                    client.until(lambda e, want=want: advertised(e, want), f"{want} advertised")
            client.send(op="subscribe", topic=f"{ROOT}/plant/y")
            ys = [client.until(lambda e: e["ev"] == "message" and e["topic"].endswith("/plant/y"), "y")
                  for _ in range(10)]

            client.send(op="subscribeParameterUpdates", names=["controller/slow.gamma", "plant.owner"])
            client.send(op="getParameters", names=["controller/slow.gamma"], id="before")
            before = _params(client.until(lambda e: e["ev"] == "parameterValues" and e["id"] == "before",
                                          "getParameters reply"))
            set_live(s, LOOP, "controller/slow", gamma=3)  # what `adaptlab set` sends
            pushed = client.until(lambda e: e["ev"] == "parameterValues" and e["id"] is None
                                  and _params(e).get("controller/slow.gamma") == 3.0, "gamma pushed")
            for e in client.seen:  # the change's own channel: advertised at its first message
                advertised(e, "")
            if f"{ROOT}/controller/slow/params" not in channels:
                client.until(lambda e: advertised(e, f"{ROOT}/controller/slow/params"), "params channel")
            client.send(op="getParameters", names=["controller/slow.gamma"], id="after")
            after = _params(client.until(lambda e: e["ev"] == "parameterValues" and e["id"] == "after",
                                         "getParameters reply after the set"))
            set_live(s, LOOP, "plant", owner="fast")  # a handover
            owner = client.until(lambda e: e["ev"] == "parameterValues" and e["id"] is None
                                 and _params(e).get("plant.owner") == "fast", "the new owner pushed")
            # a client offering only the protocol's first name (the official client's default)
            old = _connect(port, ["foxglove.websocket.v1"])
            refused = old.seen[-1]
    finally:
        for c in (client, old):
            if c is not None:
                c.close()
        if bridge is not None:
            _stop(bridge)
        _stop(up)

    assert {"parameters", "parametersSubscribe", "time"} <= set(info["capabilities"])
    assert all(isinstance(e["data"]["y"], float) for e in ys)
    assert [e["data"]["k"] for e in ys] == sorted(e["data"]["k"] for e in ys)
    for e in client.seen:  # every channel advertised over the session
        advertised(e, "")
    assert viewer_rules.refusals({t: c["schema"] for t, c in channels.items()}) == {}
    assert {f"{ROOT}/{k}" for k in ("controller/slow/u", "reference/r", "run/status",
                                    "controller/slow/params")} - set(channels) == set(), sorted(channels)
    assert before == {"controller/slow.gamma": 0.5}
    assert _params(pushed)["controller/slow.gamma"] == 3.0 and after == {"controller/slow.gamma": 3.0}
    assert _params(owner)["plant.owner"] == "fast"
    # foxglove-sdk 0.30 accepts foxglove.sdk.v1 only (docs/foxglove.md): the old name alone is an
    # HTTP 400; this fails, and tells, the day the SDK accepts it
    assert refused == {"ev": "refused", "status": 400}
