"""Swapping the controller while the plant runs: scheduled, requested live, and on a crash."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import adaptlab, client_session, spawn, wait_past_tick, wait_until

from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

pytestmark = pytest.mark.bus
ROOT = "adaptlab/mrac_swap"


def by_k(msgs: list[dict], field: str) -> dict[int, object]:
    return {m["k"]: m[field] for m in msgs}


def test_scheduled_handover_is_bumpless_and_equals_simulate(tmp_path: Path, short_exp):
    exp_path = short_exp("mrac_swap.toml")
    out = tmp_path / "swap.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    sim = simulate(load(exp_path))
    n, k_sw = len(sim.u), 3500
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
    import tomllib

    from conftest import EXPERIMENTS, _dump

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
        wait_until(lambda: adaptlab("get", "mrac_swap", "plant", "-e", router,
                                    check=False).returncode == 0, 60, "the plant on the bus")
        time.sleep(1.0)
        bad = adaptlab("set", "mrac_swap", "plant", "owner=nobody", "-e", router, check=False)
        assert bad.returncode == 2 and "no controller 'nobody'" in bad.stderr
        adaptlab("set", "mrac_swap", "plant", "owner=fast", "-e", router)
        time.sleep(1.0)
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
