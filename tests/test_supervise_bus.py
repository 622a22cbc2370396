"""`adaptlab up` supervising its services (issue 10, item 3), real processes on loopback: a killed
owner is restarted and reclaims the actuator; a killed logger is restarted and its log joined."""

from __future__ import annotations

import os
import signal
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    EXPERIMENTS,
    _dump,
    client_session,
    free_port,
    pids_matching,
    spawn,
    wait_for_message,
    wait_past_tick,
    wait_until,
)

from services.core.experiment import load
from services.logger.mcap_io import read_mcap, scan_mcap
from services.offline.simulate import simulate
from services.offline.summary import summarize
from services.tools import format_summary

pytestmark = pytest.mark.bus
ROOT = "adaptlab/mrac_swap"


def _twins(tmp_path: Path, duration: float, **loop: object) -> Path:
    """mrac_swap without its scheduled handover and both γ = 1: any handover changes no number,
    so the run must equal `simulate` of the same file wherever the owner had its own state."""
    doc = tomllib.loads((EXPERIMENTS / "mrac_swap.toml").read_text())
    doc["loop"].update(duration=duration, timing="lockstep", **loop)
    doc["plant"].pop("events")
    for c in doc["controllers"]:
        c["params"]["gamma"] = 1.0
    path = tmp_path / "sup.toml"
    path.write_text(_dump(doc))
    return path


def _wait_running(out: Path) -> None:
    plant_log = out.with_suffix(".logs") / "plant.log"
    wait_until(lambda: plant_log.exists() and "running" in plant_log.read_text(), 120, "plant running")


def _up_and_kill(tmp_path: Path, exp_path: Path, who: list[str], past: int, *flags: str
                 ) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path / "sup.mcap"
    port = free_port()
    up = spawn("up", str(exp_path), "--port", str(port), "--out", str(out), "--backoff", "0.2",
               *flags, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_running(out)
        with client_session(f"tcp/127.0.0.1:{port}") as s:
            wait_past_tick(s, ROOT, past, 120)
        (pid,) = pids_matching(str(out.with_suffix(".logs")), *who)  # the run's own file
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = up.communicate(timeout=300)
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            up.communicate(timeout=60)
    return subprocess.CompletedProcess(up.args, up.returncode, stdout, stderr), out


def test_a_killed_owner_is_restarted_and_reclaims_the_actuator(tmp_path: Path) -> None:
    # The run outlasts the test: how many ticks pass while the killed owner restarts depends on
    # the machine (a restart is a new Python process), so the test follows the run on the bus
    # until the restarted owner has reclaimed and driven 500 ticks, then stops it with Ctrl-C.
    exp_path = _twins(tmp_path, 3000.0, reclaim=True)  # reclaims 10 s (1000 ticks) after its join
    out = tmp_path / "sup.mcap"
    port = free_port()
    up = spawn("up", str(exp_path), "--port", str(port), "--out", str(out), "--backoff", "0.2",
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_running(out)
        with client_session(f"tcp/127.0.0.1:{port}") as s:
            wait_past_tick(s, ROOT, 1500, 120)
            (pid,) = pids_matching(str(out.with_suffix(".logs")), "services controller", "--name slow")
            os.kill(pid, signal.SIGKILL)
            back = wait_for_message(s, f"{ROOT}/run/status", lambda m: m.get("state") == "switch"
                                    and m.get("why") == "slow reclaims", 300)
            wait_past_tick(s, ROOT, back["k"] + 500, 120)
    finally:
        up.send_signal(signal.SIGINT)
        _, stderr = up.communicate(timeout=60)
    assert up.returncode == 130, stderr
    assert "controller/slow exited with code -9" in stderr and "restarting it in 0.2 s" in stderr
    log = read_mcap(out)
    switches = [(m["from"], m["owner"], m["why"], m["k"]) for m in log[f"{ROOT}/run/status"]
                if m.get("state") == "switch"]
    assert [s[:3] for s in switches] == [("slow", "fast", "slow left the bus"),
                                         ("fast", "slow", "slow reclaims")], switches
    k_back = switches[1][3]
    assert k_back == back["k"]
    sup = [(m["state"], m["service"]) for m in log[f"{ROOT}/run/supervisor"]]
    assert sup == [("died", "controller/slow"), ("restart", "controller/slow")]
    # the restarted slow joined late: the reference sent it the r it had missed
    assert "from the reference's history" in (out.with_suffix(".logs") / "controller_slow.log").read_text()
    applied = {m["k"]: m["u"] for m in log[f"{ROOT}/plant/applied"]}
    n = max(applied) + 1
    assert n > k_back + 500 and sorted(applied) == list(range(n))  # lockstep: not one tick lost
    doc = tomllib.loads(exp_path.read_text())
    doc["loop"]["duration"] = n * doc["loop"]["ts"]  # simulate is causal: its first n ticks
    exp_path.write_text(_dump(doc))
    sim = simulate(load(exp_path))
    u = np.array([applied[k] for k in range(n)])
    # up to the reclaim every number is simulate's (the handover to the standby adopted slow's θ)
    assert np.array_equal(u[:k_back], sim.u[:k_back])
    # after it the restarted slow drives from fast's θ (adopted), with its own model and filters
    # restarted at its join: within a few mV of simulate, not the 1 V of starting from θ = 0
    assert np.max(np.abs(u[k_back:] - sim.u[k_back:])) < 0.01
    text = format_summary(summarize(out))
    assert "handovers           2" in text and "slow reclaims" in text


def test_a_killed_logger_is_restarted_and_nothing_after_its_death_is_lost(tmp_path: Path) -> None:
    exp_path = _twins(tmp_path, 80.0)
    r, out = _up_and_kill(tmp_path, exp_path, ["services logger"], 2000)
    assert r.returncode == 0, r.stderr
    assert "logger exited with code -9" in r.stderr and "log: joined 2 parts" in r.stderr
    assert not list(tmp_path.glob("sup.part*.mcap"))  # joined into sup.mcap, then removed
    log, end = scan_mcap(out)
    assert end.complete  # one complete file (summary and footer): any MCAP reader opens it
    from mcap.reader import make_reader  # the standard reader, which seeks to the summary
    with out.open("rb") as f:
        assert make_reader(f).get_summary() is not None
    n = int(round(80.0 / 0.01))
    ks = sorted(m["k"] for m in log[f"{ROOT}/plant/y"])
    missing = sorted(set(range(n)) - set(ks))
    # lost: only what the dead logger had not flushed, one stretch before its death; the plant
    # paused (lockstep) until the new logger was on the bus, so every tick after is there
    assert missing and missing == list(range(missing[0], missing[-1] + 1)), missing[:5]
    assert missing[0] > 0 and ks[-1] == n - 1
    assert "no logger on the bus; pausing" in (out.with_suffix(".logs") / "plant.log").read_text()
    sup = [(m["state"], m["service"]) for m in log[f"{ROOT}/run/supervisor"]]
    assert sup == [("died", "logger"), ("restart", "logger")]  # kept until the new logger listened
    sim = simulate(load(exp_path))
    y = {m["k"]: m["y"] for m in log[f"{ROOT}/plant/y"]}
    assert all(y[k] == sim.y[k] for k in ks)



def test_with_no_controller_left_lockstep_runs_open_loop_and_logs_every_tick(tmp_path: Path) -> None:
    """The owner dies and is not restarted (`--restart controller/mrac=never`): nobody drives, the
    plant holds the last u and runs open loop, as fast as it can and faster than a logger writes;
    it keeps pace with the logger's receipts (logger/written), so every tick is in the log."""
    doc = tomllib.loads((EXPERIMENTS / "mrac_demo.toml").read_text())
    doc["loop"].update(duration=300.0, timing="lockstep")  # 30,000 ticks, most of them open loop
    exp_path = tmp_path / "sup.toml"
    exp_path.write_text(_dump(doc))
    root = f"adaptlab/{doc['loop']['name']}"
    out = tmp_path / "sup.mcap"
    port = free_port()
    up = spawn("up", str(exp_path), "--port", str(port), "--out", str(out),
               "--restart", "controller/mrac=never", stdout=subprocess.PIPE, stderr=subprocess.PIPE,
               text=True)
    try:
        _wait_running(out)
        with client_session(f"tcp/127.0.0.1:{port}") as s:
            wait_past_tick(s, root, 1000, 120)
        (pid,) = pids_matching(str(out.with_suffix(".logs")), "services controller")
        os.kill(pid, signal.SIGKILL)
        _, stderr = up.communicate(timeout=600)
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            up.communicate(timeout=60)
    assert up.returncode == 0, stderr
    assert "not restarted: its policy is never; the run goes on without it" in stderr
    log = read_mcap(out)
    n = 30_000
    for key in ("plant/y", "plant/applied"):  # (y_k comes twice at the switch: it names the new owner)
        assert sorted({m["k"] for m in log[f"{root}/{key}"]}) == list(range(n)), key
    (sw,) = [m for m in log[f"{root}/run/status"] if m.get("state") == "switch"]
    assert (sw["from"], sw["owner"], sw["why"]) == ("mrac", "", "mrac left the bus")
    held = {m["u"] for m in log[f"{root}/plant/applied"] if m["k"] >= sw["k"]}
    assert len(held) == 1 and all(m["source"] == "" for m in log[f"{root}/plant/applied"]
                                  if m["k"] >= sw["k"])
    (done,) = [m for m in log[f"{root}/run/status"] if m.get("state") == "done"]
    print(f"open loop: {done['rate_hz']:.0f} ticks/s, waited for the logger {done['log_waits']} times")


def test_a_restarted_reference_keeps_the_replaced_signal_and_repeats_no_r(tmp_path: Path, short_exp) -> None:
    """The reference's signal replaced at run time, then the reference SIGKILLed and restarted
    by `up` (issue 23): it goes on with the replaced signal, from the first tick the dead one had
    not published (its --state file in the run's logs), so no r is sent twice (it used to revert to
    the experiment's signal and send about 40 r again)."""
    from conftest import set_live

    exp_path = short_exp(loop={"duration": 600.0})  # mrac_demo, lockstep, no fixed end here
    root, out, port = "adaptlab/mrac", tmp_path / "ref.mcap", free_port()
    up = spawn("up", str(exp_path), "--port", str(port), "--out", str(out), "--backoff", "0.2",
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    new = [{"kind": "constant", "value": 0.625}]  # a value the square reference never takes
    try:
        _wait_running(out)
        with client_session(f"tcp/127.0.0.1:{port}") as s:
            wait_past_tick(s, root, 200, 120)
            set_live(s, "mrac", "reference", signal=new)
            wait_for_message(s, f"{root}/reference/r", lambda m: m["r"] == 0.625, 60, "no new r")
            (pid,) = pids_matching(str(out.with_suffix(".logs")), "services reference")
            os.kill(pid, signal.SIGKILL)
            wait_for_message(s, f"{root}/run/supervisor", lambda e: e.get("state") == "restart"
                             and e["service"] == "reference", 120, "the reference was not restarted")
            k = wait_for_message(s, f"{root}/plant/y", lambda m: True, 60)["k"]
            wait_past_tick(s, root, k + 300, 120)  # on r of the restarted reference only
    finally:
        up.send_signal(signal.SIGINT)
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 130, stderr
    rs = read_mcap(out)[f"{root}/reference/r"]
    ks = [m["k"] for m in rs]
    assert len(ks) == len(set(ks)), sorted(k for k in set(ks) if ks.count(k) > 1)[:50]
    first = min(m["k"] for m in rs if m["r"] == 0.625)
    assert max(ks) > k + 300 and all(m["r"] == 0.625 for m in rs if m["k"] >= first)
    assert "going on from" in (out.with_suffix(".logs") / "reference.log").read_text()
