"""The adaptive frequency-response compensator (thesis 3.3.2) on the bus, on the PT326 model.

(a) Lockstep equals simulate bit for bit, through a throttle change (experiments/
    afrc_pt326_throttle.toml, shortened); (b) a live swap Lagrange -> afrc on the running PT326 in
    realtime: in standby the afrc (estimates frozen at the nominal plant) computes the fixed
    design's u, so the switch is bumpless; it identifies from the switch on.
"""

from __future__ import annotations

import signal
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    EXPERIMENTS,
    _dump,
    adaptlab,
    client_session,
    set_live,
    spawn,
    wait_for_message,
    wait_past_tick,
)

from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

pytestmark = pytest.mark.bus


def test_afrc_lockstep_equals_simulate_through_a_throttle_change(tmp_path: Path) -> None:
    exp_path = EXPERIMENTS / "afrc_pt326_throttle.toml"
    sets = {"loop.duration": 120.0}  # the throttle closes at 100 s
    out = tmp_path / "afrc.mcap"
    adaptlab("up", str(exp_path), "--set", "loop.duration=120.0", "--port", "0", "--out", str(out))
    sim = simulate(load(exp_path, sets))
    log = read_mcap(out)
    root = "adaptlab/afrc_throttle"
    u = {m["k"]: m["u"] for m in log[f"{root}/plant/applied"]}
    assert np.array_equal([u[k] for k in range(len(sim.u))], sim.u)
    st = {m["k"]: m for m in log[f"{root}/controller/afrc/state"]}
    a0 = np.array([st[k]["A0"] for k in range(len(sim.u))])
    assert np.array_equal(a0, sim.outputs["A0"])
    assert np.ptp(a0) > 0.05  # it did adapt: the static-gain estimate moved


def test_live_swap_lagrange_to_afrc_on_the_running_pt326(tmp_path: Path, router: str) -> None:
    base = tomllib.loads((EXPERIMENTS / "afrc_pt326_throttle.toml").read_text())
    doc = {k: v for k, v in base.items() if k not in ("controller", "logger")}
    doc["loop"].update(name="afrc_swap", timing="realtime", duration=600.0, owner="fixed")
    doc["plant"].pop("events")
    afrc = dict(base["controller"], name="afrc")
    fixed = {"name": "fixed", "algorithm": "lagrange",
             "params": {k: afrc["params"][k] for k in ("plant_num", "plant_den", "plant_delay",
                                                       "desired_num", "desired_den", "desired_delay",
                                                       "omega", "u_min", "u_max")}}
    doc["controllers"] = [fixed, afrc]
    exp_path = tmp_path / "afrc_swap.toml"
    exp_path.write_text(_dump(doc))
    out = tmp_path / "swap.mcap"
    root = "adaptlab/afrc_swap"
    up = spawn("up", str(exp_path), "--router", router, "--out", str(out),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with client_session(router) as s:
            wait_past_tick(s, root, 40, 120)  # 10 s: past the controllers' start-up transient
            set_live(s, "afrc_swap", "plant", owner="afrc")
            # until the afrc, driving, has updated its estimates (once its regressor window holds
            # only inputs it applied)
            wait_for_message(s, f"{root}/controller/afrc/state",
                             lambda m: m.get("active") == 1 and m.get("identified") == 1.0, 120)
    finally:
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
    assert up.returncode == 130, err
    log = read_mcap(out)
    applied = {m["k"]: m for m in log[f"{root}/plant/applied"]}
    ks = sorted(applied)
    first = next(k for k in ks if applied[k]["source"] == "afrc")
    assert {applied[k]["source"] for k in ks if k < first} == {"fixed"}
    st = {m["k"]: m for m in log[f"{root}/controller/afrc/state"]}
    bump = abs(applied[first]["u"] - applied[first - 1]["u"])
    gap = abs(applied[first - 1]["u"] - st[first - 1]["u_own"])
    calm = np.percentile(np.abs(np.diff([applied[k]["u"] for k in ks if first - 30 <= k < first])), 99)
    print(f"switch at tick {first}: bump {bump:.4f} V, gap {gap:.4f} V, calm p99 |du| {calm:.4f} V")
    # frozen at the nominal estimates (eq. 2.58) the afrc's design is the fixed Lagrange design,
    # and its error history is the live one: its own u is the fixed controller's, to rounding
    assert gap < 1e-9
    assert bump <= 2 * calm + 1e-3  # no step beyond the loop's own motion
    # frozen in standby, identifying once it drives
    a0 = [st[k]["A0"] for k in sorted(st)]
    before = [st[k]["A0"] for k in sorted(st) if k < first]
    assert len(set(before)) == 1 and len(set(a0)) > 1
