"""The Lagrange controller on the bus (thesis ch. II) and the PT326: real router and processes.

(a) Lockstep equals simulate bit for bit with the Lagrange controller in standby, then driving;
(b) the swap MRAC -> Lagrange on the PT326 at 70 s is bumpless: the step in u at the handover
    is a small fraction of u's ordinary tick-to-tick change (the Lagrange controller adopts the
    MRAC's last u as a decaying offset; without it the step is the two controllers' difference).
"""

from __future__ import annotations

import signal
import subprocess
import tomllib
from dataclasses import replace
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
ROOT = "adaptlab/pt326_swap"
K_SWAP = 280  # 70 s / 0.25 s
SWITCH_AFTER = 30  # the live set: asked past tick 30


def test_mrac_to_lagrange_on_the_pt326_equals_simulate_and_is_bumpless(tmp_path: Path):
    exp_path = EXPERIMENTS / "pt326_swap.toml"
    out = tmp_path / "swap.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    exp = load(exp_path)
    sim = simulate(exp)
    n = exp.ticks
    applied = {m["k"]: m for m in log[f"{ROOT}/plant/applied"]}
    u = np.array([applied[k]["u"] for k in range(n)])
    assert np.array_equal(u, sim.u)
    assert {applied[k]["source"] for k in range(K_SWAP)} == {"mrac"}
    assert {applied[k]["source"] for k in range(K_SWAP, n)} == {"lagrange"}
    lag = {m["k"]: m for m in log[f"{ROOT}/controller/lagrange/state"]}
    assert [lag[k]["active"] for k in (0, K_SWAP - 1, K_SWAP, n - 1)] == [0, 0, 1, 1]

    bump = abs(u[K_SWAP] - u[K_SWAP - 1])
    calm = np.percentile(np.abs(np.diff(u[K_SWAP - 80 : K_SWAP - 1])), 99)
    # what the step would be without the adopted offset: the two controllers' u at the swap
    own = lag[K_SWAP - 1]["u"]
    gap = abs(u[K_SWAP - 1] - own)
    print(f"bump {bump:.4f} V, calm p99 |du| {calm:.4f} V, controllers' gap {gap:.4f} V")
    assert gap > 5 * bump  # the adopt hook is what removes the step
    assert bump < 0.25 * calm


def test_a_design_unstable_for_the_plant_is_refused_at_load(tmp_path: Path):
    """Thesis Corollary 2.1: a sparse low-frequency set on this plant gives an unstable loop; the
    experiment is refused with exit 2 and the reason, unless it asks to see the instability."""
    exp_path = EXPERIMENTS / "lagrange_2_3_5.toml"
    bad = ["--set", "controller.params.omega=[0.0, 0.3]"]
    r = adaptlab("simulate", str(exp_path), *bad, check=False)
    assert r.returncode == 2 and "unstable" in r.stderr, r.stderr
    ok = adaptlab("simulate", str(exp_path), *bad, "--set", "controller.params.allow_unstable=true",
                  check=False)
    assert ok.returncode == 0, ok.stderr
    exp = load(exp_path, {"controller.params.omega": [0.0, 0.3],
                          "controller.params.allow_unstable": True})
    y = simulate(replace(exp, duration=200.0)).y
    assert np.max(np.abs(y[-40:])) > 10 * np.max(np.abs(y[:200]))  # it does diverge


def test_live_swap_mrac_to_lagrange_on_the_running_pt326_in_realtime(tmp_path: Path, router: str):
    """`adaptlab set pt326_swap plant owner=lagrange` while a realtime run goes (4 Hz: the
    thesis's Ts); stopped by Ctrl-C once the switch is on the bus. Wherever it lands, the first
    u of the Lagrange controller continues the MRAC's: it adopts the gap between the MRAC's last
    u and its own as an offset, so the step in u at the switch is only its own law's
    tick-to-tick change (when the MRAC's u it adopts is that of the tick before, as the run
    prints), not the gap between the two controllers.

    The two u cross near ticks 8, 22 and 50 (`simulate` of this experiment); the switch is asked
    for past tick 30, so that it lands where they are apart (over 2 V at ticks 26-46), but no
    tick is asserted: how soon a request lands is a speed, measured by bench/handover.py
    (docs/reliability.md, "Handover numbers": 1 tick at 100 Hz)."""
    doc = tomllib.loads((EXPERIMENTS / "pt326_swap.toml").read_text())
    doc["loop"].update(timing="realtime", duration=600.0)
    doc["plant"].pop("events")
    exp_path = tmp_path / "pt326_live.toml"
    exp_path.write_text(_dump(doc))
    out = tmp_path / "live.mcap"
    up = spawn("up", str(exp_path), "--router", router, "--out", str(out),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with client_session(router) as s:
            wait_past_tick(s, ROOT, SWITCH_AFTER, 120)
            set_live(s, "pt326_swap", "plant", owner="lagrange")
            switched = wait_for_message(s, f"{ROOT}/plant/applied",
                                        lambda m: m.get("source") == "lagrange", 120, "the switch")
            wait_past_tick(s, ROOT, switched["k"] + 1, 120)  # its state is out too
    finally:
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
    assert up.returncode == 130, err
    log = read_mcap(out)
    applied = {m["k"]: m for m in log[f"{ROOT}/plant/applied"]}
    ks = sorted(applied)
    first = next(k for k in ks if applied[k]["source"] == "lagrange")
    assert first > SWITCH_AFTER, f"the set took effect at tick {first}, before it was asked"
    assert {applied[k]["source"] for k in ks if k < first} == {"mrac"}
    assert {applied[k]["source"] for k in ks if k >= first} == {"lagrange"}
    lag = {m["k"]: m for m in log[f"{ROOT}/controller/lagrange/state"]}
    bump = applied[first]["u"] - applied[first - 1]["u"]
    gap = applied[first - 1]["u"] - lag[first - 1]["u_own"]
    own_step = lag[first]["u_own"] - lag[first - 1]["u_own"]
    print(f"live switch at tick {first}: bump {bump:.4f} V, controllers' gap {gap:.4f} V")
    assert lag[first - 1]["offset"] == 0.0  # in standby: its own u, no offset
    # the adopted offset is, to the bit, the MRAC's u less its own of the tick before: that of
    # tick first - 1 (realtime takes the newest MRAC state it has, so an older one is allowed)
    mrac_u = {m["k"]: m["u"] for m in log[f"{ROOT}/controller/mrac/state"]}
    offset = lag[first]["offset"]
    adopted = [j for j in range(first - 1, -1, -1)
               if j in mrac_u and offset == mrac_u[j] - lag[first - 1]["u_own"]]
    assert adopted, (offset, gap)
    print(f"adopted the MRAC's u of tick {adopted[0]}; own step {own_step:.4f} V")
    assert applied[first]["u"] == lag[first]["u_own"] + offset  # u = its law + the offset
