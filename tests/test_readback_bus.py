"""Read-back is the truth (issue 21, item 3): after a set, a scheduled event or a handover, each
service's config reply (what `adaptlab get` prints) is what the loop applies now, a whole number
set into a float parameter reads back as a float, and every applied change is announced on
`<service>/params` (docs/topics.md), which the Foxglove bridge pushes to its clients."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
from pathlib import Path
from typing import Any

import msgpack
import pytest
from conftest import EXPERIMENTS, adaptlab, client_session, spawn, wait_past_tick

pytestmark = pytest.mark.bus


class Announcements:
    """Every `<service>/params` message of a loop, from before the loop starts."""

    def __init__(self, session: Any, loop: str) -> None:
        self.msgs: list[tuple[str, dict[str, Any]]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(f"adaptlab/{loop}/**/params", self._on)

    def _on(self, sample: Any) -> None:
        with self.cond:
            self.msgs.append((str(sample.key_expr), msgpack.unpackb(sample.payload.to_bytes())))
            self.cond.notify_all()

    def wait(self, service: str, pred: Any, what: str, timeout: float = 120.0) -> dict[str, Any]:
        with self.cond:
            ok = self.cond.wait_for(lambda: any(m.get("service") == service and pred(m)
                                                for _, m in self.msgs), timeout)
            assert ok, f"no announcement of {what}; got {self.msgs[-5:]}"
            return next(m for _, m in self.msgs if m.get("service") == service and pred(m))


def _get(router: str, loop: str, service: str) -> dict[str, Any]:
    p = adaptlab("get", loop, service, "--json", "-e", router)
    (params,) = json.loads(p.stdout).values()
    return params


def _up(router: str, name: str, tmp_path: Path) -> subprocess.Popen:
    # no fixed end: the test follows the loop on the bus and stops it (docs/testing.md)
    return spawn("up", str(EXPERIMENTS / f"{name}.toml"), "-e", router, "--no-logger",
                 "--set", "loop.duration=100000", "--out", str(tmp_path / "run.mcap"),
                 stdout=subprocess.DEVNULL, stderr=open(tmp_path / "up.err", "w"))  # noqa: SIM115


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_mrac_get_after_set_reads_what_the_loop_applies(router: str, tmp_path: Path) -> None:
    up = _up(router, "mrac_demo", tmp_path)
    try:
        with client_session(router) as s:
            ann = Announcements(s, "mrac")
            wait_past_tick(s, "adaptlab/mrac", 2, timeout=120.0)
            start = ann.wait("controller/mrac", lambda m: "k" not in m, "the controller's start")
            assert start["gamma"] == _get(router, "mrac", "controller/mrac")["gamma"]
            adaptlab("set", "mrac", "controller/mrac", "gamma=3", "-e", router)
            adaptlab("set", "mrac", "plant", "b=1.5", "-e", router)
            square = '[{kind = "square", low = 0.0, high = 2.0, period = 20.0}]'
            adaptlab("set", "mrac", "reference", f"signal={square}", "-e", router)
            ann.wait("controller/mrac", lambda m: m.get("gamma") == 3.0 and "k" in m, "gamma = 3")
            ann.wait("plant", lambda m: m.get("b") == 1.5 and "k" in m, "b = 1.5")
            ann.wait("reference", lambda m: m["signal"][0].get("high") == 2.0, "the new signal")
            gamma = _get(router, "mrac", "controller/mrac")["gamma"]
            b = _get(router, "mrac", "plant")["b"]
            signal = _get(router, "mrac", "reference")["signal"]
    finally:
        _stop(up)
    assert gamma == 3.0 and isinstance(gamma, float)  # set as the int 3, stored as a float
    assert b == 1.5
    assert signal[0]["kind"] == "square" and signal[0]["high"] == 2.0


def test_p_precomp_and_an_event_read_back(router: str, tmp_path: Path) -> None:
    """precomp_sim: a P loop (kp), its precompensator (gamma), and the plant's scheduled event
    (K = 2 -> 0.2 at t = 25 s) besides a set of T."""
    up = _up(router, "precomp_sim", tmp_path)
    try:
        with client_session(router) as s:
            ann = Announcements(s, "precomp")
            wait_past_tick(s, "adaptlab/precomp", 2, timeout=120.0)
            adaptlab("set", "precomp", "controller/p", "kp=3", "-e", router)
            adaptlab("set", "precomp", "precomp/precomp", "gamma=1", "-e", router)
            adaptlab("set", "precomp", "plant", "T=2", "-e", router)
            ann.wait("controller/p", lambda m: m.get("kp") == 3.0, "kp = 3")
            ann.wait("precomp/precomp", lambda m: m.get("gamma") == 1.0, "gamma = 1")
            ann.wait("plant", lambda m: m.get("T") == 2.0, "T = 2")
            event = ann.wait("plant", lambda m: m.get("K") == 0.2, "the event's K = 0.2")
            got = {svc: _get(router, "precomp", svc) for svc in ("controller/p", "precomp/precomp",
                                                                 "plant")}
    finally:
        _stop(up)
    assert event["k"] == 500  # t = 25 s at ts = 0.05
    assert got["controller/p"]["kp"] == 3.0 and isinstance(got["controller/p"]["kp"], float)
    assert got["precomp/precomp"]["gamma"] == 1.0 and isinstance(got["precomp/precomp"]["gamma"], float)
    assert got["plant"]["T"] == 2.0 and isinstance(got["plant"]["T"], float)
    assert got["plant"]["K"] == 0.2


def test_a_restarted_controller_reads_back_what_it_applies(router: str, tmp_path: Path) -> None:
    """After a set, the controller dies and `up` restarts it: the new process runs the experiment's
    gamma again, says so on controller/mrac/params, and a get reads that, not the old set."""
    import os

    from conftest import pids_matching

    up = _up(router, "mrac_demo", tmp_path)
    run_file = str(tmp_path / "run.logs")  # up's services read the resolved experiment there
    try:
        with client_session(router) as s:
            ann = Announcements(s, "mrac")
            wait_past_tick(s, "adaptlab/mrac", 2, timeout=120.0)
            start = ann.wait("controller/mrac", lambda m: "k" not in m, "the controller's start")
            adaptlab("set", "mrac", "controller/mrac", "gamma=3", "-e", router)
            ann.wait("controller/mrac", lambda m: m.get("gamma") == 3.0, "gamma = 3")
            n = len(ann.msgs)
            (pid,) = pids_matching(run_file, "services controller", "--name mrac")
            os.kill(pid, 9)
            with ann.cond:
                assert ann.cond.wait_for(lambda: any(
                    m.get("service") == "controller/mrac" and "k" not in m for _, m in ann.msgs[n:]),
                    180.0), "the restarted controller never said what it applies"
            gamma = _get(router, "mrac", "controller/mrac")["gamma"]
    finally:
        _stop(up)
    assert gamma == start["gamma"] != 3.0
