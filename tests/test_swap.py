"""Swapping the controller while the plant runs: scheduled, requested live, and on a crash."""

from __future__ import annotations

import signal
import subprocess
import time
import tomllib
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import EXPERIMENTS, _dump, adaptlab, client_session, spawn, wait_past_tick, wait_until

from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.runs import u_by_controller
from services.offline.simulate import simulate

pytestmark = pytest.mark.bus
ROOT = "adaptlab/mrac_swap"


def by_k(msgs: list[dict], field: str) -> dict[int, object]:
    return {m["k"]: m[field] for m in msgs}


def test_scheduled_handover_is_bumpless_and_equals_simulate(tmp_path: Path, short_exp):
    # mrac_swap.toml shortened: the handover at 15 s, mid-way between two reference steps
    exp_path = short_exp("mrac_swap.toml", loop={"duration": 25.0})
    doc = tomllib.loads(exp_path.read_text())
    doc["plant"]["events"] = [{"t": 15.0, "set": {"owner": "fast"}}]
    exp_path.write_text(_dump(doc))
    out = tmp_path / "swap.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    sim = simulate(load(exp_path))
    n, k_sw = len(sim.u), 1500
    applied = by_k(log[f"{ROOT}/plant/applied"], "u")
    source = by_k(log[f"{ROOT}/plant/applied"], "source")
    assert np.array_equal([applied[k] for k in range(n)], sim.u)
    assert {source[k] for k in range(k_sw)} == {"slow"} and {source[k] for k in range(k_sw, n)} == {"fast"}
    active = by_k(log[f"{ROOT}/controller/fast/state"], "active")
    assert [active[k] for k in (0, k_sw - 1, k_sw, n - 1)] == [0, 0, 1, 1]
    # the standby computed on the live loop the whole time: no bump at the handover
    # (its u differs from the owner's by < 1 mV, against ~1 V steps of the reference)
    u = np.array([applied[k] for k in range(n)])
    assert abs(u[k_sw] - u[k_sw - 1]) < 2e-3
    # and the loop still follows the model after it
    e = np.array([by_k(log[f"{ROOT}/controller/fast/state"], "e")[k] for k in range(k_sw, n)])
    assert np.max(np.abs(e)) < 0.05


def _twins(short_exp, duration: float, mode: str) -> Path:
    doc = tomllib.loads((EXPERIMENTS / "mrac_swap.toml").read_text())
    doc["loop"].update(duration=duration, timing=mode)
    doc["plant"].pop("events")
    for c in doc["controllers"]:
        c["params"]["gamma"] = 1.0
    path = short_exp("mrac_swap.toml")
    path.write_text(_dump(doc))
    return path


def test_owner_killed_mid_run_hands_over_to_the_standby(tmp_path: Path, short_exp, router: str):
    exp_path = _twins(short_exp, 40.0, "lockstep")
    out = tmp_path / "kill.mcap"
    common = [str(exp_path), "-e", router]
    procs = {
        "logger": spawn("logger", *common, "--out", str(out), stderr=subprocess.DEVNULL),
        "slow": spawn("controller", *common, "--name", "slow", stderr=(tmp_path / "slow.log").open("w")),
        "fast": spawn("controller", *common, "--name", "fast", stderr=(tmp_path / "fast.log").open("w")),
        "reference": spawn("reference", *common, stderr=subprocess.DEVNULL),
    }
    plant_err = tmp_path / "plant.log"
    with plant_err.open("w") as f:
        plant = spawn("plant", *common, "--wait-logger", stderr=f)
        try:
            with client_session(router) as s:
                wait_past_tick(s, ROOT, 500, 60)
            procs["slow"].send_signal(signal.SIGKILL)  # the owner dies without a word
            assert plant.wait(120) == 0, plant_err.read_text()
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.terminate()
                p.wait(20)
    assert "slow left the bus" in plant_err.read_text()
    log = read_mcap(out)
    sim = simulate(load(exp_path))
    applied = by_k(log[f"{ROOT}/plant/applied"], "u")
    source = by_k(log[f"{ROOT}/plant/applied"], "source")
    n = len(sim.u)
    assert np.array_equal([applied[k] for k in range(n)], sim.u)  # nothing lost, nothing bumped
    assert source[0] == "slow" and source[n - 1] == "fast"


def test_live_switch_request_and_refusal(tmp_path: Path, short_exp, router: str):
    # a long realtime run, stopped with Ctrl-C once the switch is done (process start-up on a
    # loaded machine takes seconds; the run must outlast the set/get commands)
    exp_path = _twins(short_exp, 600.0, "realtime")
    out = tmp_path / "live.mcap"
    up = spawn("up", str(exp_path), "--router", router, "--out", str(out),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with client_session(router) as s:
            wait_past_tick(s, ROOT, 50, 60)  # slow has driven a while
            bad = adaptlab("set", "mrac_swap", "plant", "owner=nobody", "-e", router, check=False)
            assert bad.returncode == 2 and "no controller 'nobody'" in bad.stderr
            switches: list[dict] = []  # subscribed before the set: its switch cannot pass by
            sub = s.declare_subscriber(f"{ROOT}/run/status", lambda smp: switches.append(m) if (
                m := msgpack.unpackb(smp.payload.to_bytes())).get("state") == "switch" else None)
            adaptlab("set", "mrac_swap", "plant", "owner=fast", "-e", router)
            wait_until(lambda: switches, 60, "the switch on run/status after the set")
            sub.undeclare()
            wait_past_tick(s, ROOT, switches[0]["k"] + 10, 60)  # fast has driven a while
    finally:
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
    assert up.returncode == 130, err
    log = read_mcap(out)
    sources = [m["source"] for m in sorted(log[f"{ROOT}/plant/applied"], key=lambda m: m["k"])]
    first_fast = sources.index("fast")
    assert set(sources[:first_fast]) == {"slow"} and set(sources[first_fast:]) == {"fast"}
    switches = [m for m in log[f"{ROOT}/run/status"] if m.get("state") == "switch"]
    assert len(switches) == 1 and switches[0]["owner"] == "fast" and switches[0]["epoch"] == 1


def _crash_run(tmp_path: Path, short_exp, router: str, sig: signal.Signals, max_missed: int
               ) -> dict[str, object]:
    """A realtime 100 Hz run of mrac_swap (owner slow, γ 0.5; standby fast, γ 2), every service
    its own process; the owner gets ``sig`` once the loop is past tick 300."""
    doc = tomllib.loads((EXPERIMENTS / "mrac_swap.toml").read_text())
    doc["loop"].update(duration=8.0, timing="realtime", max_missed=max_missed)
    doc["plant"].pop("events")
    exp_path = tmp_path / "crash.toml"
    exp_path.write_text(_dump(doc))
    out = tmp_path / "crash.mcap"
    common = [str(exp_path), "-e", router]
    logs = {n: (tmp_path / f"{n}.log").open("w") for n in ("slow", "fast", "plant", "logger")}
    procs = {
        "logger": spawn("logger", *common, "--out", str(out), stderr=logs["logger"]),
        "slow": spawn("controller", *common, "--name", "slow", stderr=logs["slow"]),
        "fast": spawn("controller", *common, "--name", "fast", stderr=logs["fast"]),
        "reference": spawn("reference", *common, stderr=subprocess.DEVNULL),
    }
    try:
        plant = procs["plant"] = spawn("plant", *common, "--wait-logger", stderr=logs["plant"])
        seen = [-1]
        with client_session(router) as s:
            sub = s.declare_subscriber(f"{ROOT}/plant/y", lambda smp: seen.__setitem__(
                0, max(seen[0], msgpack.unpackb(smp.payload.to_bytes())["k"])))
            wait_past_tick(s, ROOT, 300, 60)
            procs["slow"].send_signal(sig)
            k_kill = seen[0]  # the plant's tick when the signal went (its y of that tick is out)
            sub.undeclare()
        assert plant.wait(60) == 0, (tmp_path / "plant.log").read_text()
        procs["logger"].terminate()  # closed before a stopped owner resumes and answers its backlog
        assert procs["logger"].wait(30) == 0
    finally:
        if sig == signal.SIGSTOP:
            procs["slow"].send_signal(signal.SIGCONT)
        for name, p in procs.items():
            if p.poll() is None:
                p.terminate()
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:  # a bug: show where it hangs (runtime.py, SIGUSR1)
                p.send_signal(signal.SIGUSR1)
                time.sleep(1.0)
                p.kill()
                p.wait()
                log_file = tmp_path / f"{name}.log"
                raise AssertionError(f"{name} ignored SIGTERM for 20 s:\n"
                                     f"{log_file.read_text() if log_file.exists() else ''}") from None
    log = read_mcap(out)
    us = {(name, m["k"]): m["u"] for name, msgs in u_by_controller(log, "mrac_swap").items()
          for m in msgs}
    applied = by_k(log[f"{ROOT}/plant/applied"], "u")

    def used(name: str) -> list[int]:  # the ticks whose u from `name` the plant applied, in time
        return [k for k, u in applied.items() if us.get((name, k)) == u]

    k_dead, k_first = max(used("slow")), min(used("fast"))
    slow_states = [m["k"] for m in log[f"{ROOT}/controller/slow/state"]]
    switches = [m for m in log[f"{ROOT}/run/status"] if m.get("state") == "switch"]
    # (the step in u at the handover and how it compares are measured in bench/handover.py)
    return {"k_last_state": max(slow_states), "fast_log": (tmp_path / "fast.log").read_text(),
            "k_first_y": switches[0]["k"] if switches else None,
            "k_kill": k_kill, "k_dead": k_dead, "k_first": k_first,
            "switch": switches,
            "plant_log": (tmp_path / "plant.log").read_text()}


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP])
def test_realtime_crash_handover_adopts_the_newest_state(tmp_path: Path, short_exp, router: str,
                                                         sig: signal.Signals) -> None:
    """Issue 10, item 2, at 100 Hz realtime: a dead owner is seen by its liveliness token (the
    SIGKILL case runs with max_missed = 0, so that is the only way it can be seen), a frozen one
    (SIGSTOP: its token stays) by max_missed deadlines without its u; the standby adopts the
    newest state it has of the owner, which is the last one the owner published (the router
    forwards it to the standby before the plant's y naming the standby), instead of waiting for
    a state of tick k-1 that never comes (the old code waited 1 s, then started from its own θ).
    How many ticks that takes is a benchmark (bench/handover.py, docs/reliability.md): under a
    loaded machine it varies, so it is not asserted here."""
    max_missed = 0 if sig == signal.SIGKILL else 20
    r = _crash_run(tmp_path, short_exp, router, sig, max_missed=max_missed)
    info = {k: v for k, v in r.items() if k not in ("plant_log", "fast_log")}
    print(info)
    (sw,) = r["switch"]
    assert sw["owner"] == "fast" and sw["epoch"] == 1 and sw["from"] == "slow"
    assert ("slow left the bus" if sig == signal.SIGKILL else "slow silent for 20") in sw["why"]
    # adopted: the state of the owner's last published tick, not its own (θ = θ_0) nor a wait
    assert (f"tick {r['k_first_y']}: driving the actuator (after slow, its state of tick "
            f"{r['k_last_state']})") in r["fast_log"], r["fast_log"][-3000:]
    assert "starting from my own" not in r["fast_log"]
