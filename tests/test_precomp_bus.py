"""The precompensator as a service (thesis ch. IV): real router and processes.

(a) `up` of section 4.4 equals `simulate` bit for bit and reproduces the thesis's b̂ numbers;
(b) inserted into and removed from a live lockstep loop it removes, then gives back, the
    steady-state error without bumping u; (c) bad [precomp] parameters exit 2 naming the field.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import (
    EXPERIMENTS,
    adaptlab,
    client_session,
    free_port,
    pids_matching,
    spawn,
    wait_for_message,
    wait_past_tick,
    wait_until,
)

from services.algorithms.registry import build_precomp
from services.cli import main as cli_main
from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.metrics import loop_static_gain
from services.offline.simulate import simulate

pytestmark = pytest.mark.bus

ROOT = "adaptlab/precomp"
KP = 1.0


def series(log: dict, key: str, field: str) -> dict[int, float]:
    return {m["k"]: m[field] for m in log[f"{ROOT}/{key}"]}


def arr(d: dict[int, float], ks: range | list[int]) -> np.ndarray:
    return np.array([d[k] for k in ks])


def test_up_section_4_4_matches_simulate_and_the_thesis(tmp_path: Path):
    exp_path = EXPERIMENTS / "precomp_sim.toml"
    out = tmp_path / "pc.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    n = 1000
    ks = range(n)
    sim = simulate(load(exp_path))
    u, rf = series(log, "controller/p/u", "u"), series(log, "precomp/precomp/rf", "rf")
    bhat = series(log, "precomp/precomp/state", "bhat")
    assert sorted(rf) == list(ks)  # one rf per tick, from tick 0
    assert np.array_equal(arr(u, ks), sim.u)
    assert np.array_equal(arr(rf, ks), sim.outputs["precomp.rf"])
    assert np.array_equal(arr(bhat, ks), sim.outputs["precomp.bhat"])
    # the controller ran on rf: u = kp (rf - y) exactly (eq. 4.18 with the set-point rf)
    y = series(log, "plant/y", "y")
    assert np.array_equal(arr(u, ks), KP * (arr(rf, ks) - arr(y, ks)))

    # b* from the plant's own truth (eq. 4.4): 2/3 before the drop, 1/6 after
    sg = series(log, "plant/truth", "static_gain")  # published when it changes: hold it
    held = [sg[max(j for j in sg if j <= k)] for k in ks]
    bstar = np.array([loop_static_gain(KP, g) for g in held])
    assert bstar[0] == pytest.approx(2 / 3) and bstar[-1] == pytest.approx(1 / 6)
    b = arr(bhat, ks)
    last_s_before = slice(480, 500)  # 24.0..24.95 s
    assert np.all(np.abs(b[last_s_before] / bstar[last_s_before] - 1) < 0.02)
    assert abs(b[-1] / bstar[-1] - 1) < 0.05
    print(f"b̂(24.95 s) = {b[499]:.5f} (b* 0.66667), b̂(49.95 s) = {b[-1]:.5f} (b* 0.16667)")


def _settled(err: np.ndarray) -> float:
    return float(np.mean(err[-100:]))


def test_adding_and_removing_the_precompensator_live(tmp_path: Path, short_exp, router: str):
    # the uncompensated loop, constant r = 2 and K = 2 (b* = 2/3), long enough to outlast the test
    exp_path = short_exp("precomp_sim_uncompensated.toml", loop={"duration": 1e5},
                         plant={"events": []},
                         reference={"signal": [{"kind": "constant", "value": 2.0}]})
    out = tmp_path / "live.mcap"
    up = spawn("up", str(exp_path), "--router", router, "--out", str(out),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pre_log = tmp_path / "precomp.log"
    # phases counted in the loop's ticks, not in seconds (a loaded machine runs the lockstep loop
    # several times slower): the P loop settles in ~20 ticks; from the first tick the controller
    # used rf, b̂ brings the mean error of 100 ticks below 1e-3 within 150 ticks (offline); the
    # leave ramp lasts 40
    rf_from: list[int] = []
    on_rf = threading.Event()

    def on_state(sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        if msg.get("rf_used") == 1 and not on_rf.is_set():
            rf_from.append(msg["k"])
            on_rf.set()

    try:
        with client_session(router) as s:
            sub = s.declare_subscriber(f"{ROOT}/controller/p/state", on_state)
            wait_past_tick(s, ROOT, 300, 60)
            with pre_log.open("w") as f:
                pre = spawn("precomp", str(exp_path), "-e", router, stderr=f)
                assert on_rf.wait(60), "the controller never used rf"
                wait_past_tick(s, ROOT, rf_from[0] + 600, 60)
                pre.send_signal(signal.SIGTERM)
                assert pre.wait(15) == 0, pre_log.read_text()
            left = int(re.search(r"last tick (-?\d+)", pre_log.read_text())[1])
            wait_past_tick(s, ROOT, left + 400, 60)
            sub.undeclare()
    finally:
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
    assert up.returncode == 130, err
    log = read_mcap(out)

    u, y = series(log, "controller/p/u", "u"), series(log, "plant/y", "y")
    r = series(log, "reference/r", "r")
    rf = series(log, "precomp/precomp/rf", "rf")
    e_c = series(log, "controller/p/state", "e")
    rf_used = series(log, "controller/p/state", "rf_used")
    ks = sorted(u)
    assert ks == list(range(len(ks)))
    used = [k for k in ks if rf_used[k]]
    kj, kl = used[0], used[-1]
    assert used == list(range(kj, kl + 1)) and kl - kj > 300  # rf used on every tick in between
    # the set-point the controller used (e = sp - y); (sp - y) + y is sp only to rounding, and
    # rf differs from r by ~5 %, so 1e-9 tells them apart without asking for bit equality
    sp = {k: e_c[k] + y[k] for k in ks}
    assert all(abs(sp[k] - rf[k]) < 1e-9 for k in used)  # it was the precompensator's rf_k
    assert all(abs(sp[k] - r[k]) < 1e-9 for k in ks[:kj])  # the raw r before it joined
    err = np.array([r[k] - y[k] for k in ks])

    # steady-state error: r (1 - b*) = 2/3 without (eq. 4.4), ~0 with, 2/3 again after it left
    before, during, after = _settled(err[:kj]), _settled(err[:kl + 1]), _settled(err)
    assert before == pytest.approx(2 / 3, abs=1e-3)
    assert abs(during) < 5e-3
    assert after == pytest.approx(2 / 3, abs=1e-3)
    assert len(ks) - kl > 200  # the 40-tick ramp and the settling are inside "after"

    # no bump: |Δu| per tick around the join and the leave, against the step that switching
    # rf -> r at once would have caused (kp |rf - r| = kp r (1/b̂ - 1) ≈ 1)
    du = np.abs(np.diff(np.array([u[k] for k in ks])))
    join_du = float(du[kj - 5:kj + 200].max())
    leave_du = float(du[kl - 5:kl + 200].max())
    raw_step = KP * abs(rf[kl] - r[kl])
    print(f"joined at tick {kj}, left after {kl}; settled r - y: {before:.4f} / {during:.5f} / "
          f"{after:.4f}; max |Δu| join {join_du:.4f}, leave {leave_du:.4f} (raw switch {raw_step:.3f})")
    assert raw_step > 0.9
    # join: b̂ held at b0 = 1 until the controller uses rf (rf = r), then one normalized-gradient step with
    # e = r (1 - b*) gives rf = r/(1 - γ r e/(1 + r²)) = 2.0548: Δu = 0.055 (offline: 0.0553)
    assert join_du < 0.06
    # leave: the offset rf - r ramps to 0 over --rf-ramp 2 s = 40 ticks: Δu <= raw_step/40
    assert leave_du < raw_step / 40 + 2e-3
    assert du[kj + 200:kl - 5].max() < 1e-3  # and in between, a quiet steady state


BAD = [
    ({"precomp.gamma": "2.5"}, "[precomp].gamma"),
    ({"precomp.gamma": "0"}, "[precomp].gamma"),
    ({"precomp.b0": "0.0"}, "[precomp].b0"),
    ({"precomp.bmin": "2.0"}, "[precomp].bmin"),
    ({"precomp.m": "-1"}, "[precomp].m"),
    ({"precomp.m": "21"}, "[precomp].m"),  # beyond the reference's 20-tick window
]


def test_bad_precomp_parameters_exit_2_naming_the_field(capsys):
    exp = str(EXPERIMENTS / "precomp_sim.toml")
    # the real command lines, as separate processes, for the service and for `up`
    for cmd in ("precomp", "up"):
        p = adaptlab(cmd, exp, "--set", "precomp.gamma=2.5", check=False, timeout=60)
        assert p.returncode == 2, p.stderr
        assert "[precomp].gamma" in p.stderr and "(0, 2)" in p.stderr
    for sets, field in BAD:
        args = [a for key, v in sets.items() for a in ("--set", f"{key}={v}")]
        assert cli_main(["simulate", exp, *args]) == 2
        assert field in capsys.readouterr().err


def test_a_scheduled_leave_equals_simulate_bit_for_bit(tmp_path: Path):
    """[precomp].leave_t: the precompensator stops at 35 s; the controller ramps its set-point from
    the last rf back to r over [precomp].ramp (transitions.setpoint), on the bus as in simulate."""
    exp_path = EXPERIMENTS / "precomp_sim.toml"
    out = tmp_path / "leave.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out), "--set", "precomp.leave_t=35.0")
    log = read_mcap(out)
    exp = load(exp_path, {"precomp.leave_t": 35.0})
    sim = simulate(exp)
    n, leave = exp.ticks, 700  # mid-plateau: r holds over the ramp
    u, y = series(log, "controller/p/u", "u"), series(log, "plant/y", "y")
    rf = series(log, "precomp/precomp/rf", "rf")
    assert sorted(rf) == list(range(leave))  # served up to the leave, not after
    assert np.array_equal(arr(u, range(n)), sim.u)
    # the set-point after the leave, from u = kp (sp - y): r plus the last offset, linearly to 0
    sp = arr(u, range(n)) / KP + arr(y, range(n))
    r = series(log, "reference/r", "r")
    ramp_n = round(exp.precomp.ramp / exp.ts)
    offset = rf[leave - 1] - r[leave - 1]
    assert abs(offset) > 0.1  # there is something to ramp
    for j in range(ramp_n + 5):
        k = leave + j
        want = r[k] + offset * max(ramp_n - 1 - j, 0) / ramp_n
        assert sp[k] == pytest.approx(want, abs=1e-9)
    steps = np.abs(np.diff(sp[leave - 1 : leave + ramp_n]))
    assert steps.max() < abs(offset) / ramp_n + 1e-9  # no step larger than one ramp increment


def test_a_scheduled_join_equals_simulate_bit_for_bit(tmp_path: Path):
    """[precomp].join_t: a live join at a known tick. Before it the controller asks no rf (the
    raw reference); at it the precompensator starts from the loop's set-point (rf0 = r_{k-1}),
    holds b̂ = b0 until its regressor is an rf the controller used (lag ticks), then adapts; on
    the bus as in simulate (services/core/loop.py: precomp_phase, join_state, adapts)."""
    exp_path = EXPERIMENTS / "precomp_sim.toml"
    out = tmp_path / "join.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out), "--set", "precomp.join_t=10.0")
    log = read_mcap(out)
    exp = load(exp_path, {"precomp.join_t": 10.0})
    sim = simulate(exp)
    n, join = exp.ticks, 200
    u, y = series(log, "controller/p/u", "u"), series(log, "plant/y", "y")
    rf = series(log, "precomp/precomp/rf", "rf")
    assert sorted(rf) == list(range(join, n))  # served from the join, not before
    assert np.array_equal(arr(u, range(n)), sim.u)
    assert np.array_equal(arr(y, range(n)), sim.y)
    bhat = series(log, "precomp/precomp/state", "bhat")
    assert np.array_equal(arr(bhat, range(join, n)), sim.outputs["precomp.bhat"][join:])
    # before the join the set-point is r itself (u = kp (r - y)); b̂ held at b0 for lag ticks
    r = series(log, "reference/r", "r")
    sp = arr(u, range(join)) / KP + arr(y, range(join))
    assert np.allclose(sp, arr(r, range(join)), atol=1e-9)
    lag = build_precomp("float64", exp.precomp.params).lag  # max(m, 1), thesis eq. 4.7
    assert [bhat[join + j] for j in range(lag)] == [exp.precomp.params["b0"]] * lag
    assert bhat[join + lag] != exp.precomp.params["b0"]


def test_a_killed_precompensator_is_restarted_and_joins_the_running_loop(tmp_path: Path, short_exp):
    """`up` supervises the precompensator too: killed mid-run (kill -9), the controller ramps
    back to r (its token went), the supervisor restarts it, and it joins the running loop as a
    live join does: from the loop's set-point, b̂ = b0 held until the controller uses its rf,
    then adapting again, with no bump in u. Followed on the bus, stopped with Ctrl-C."""
    exp_path = short_exp("precomp_sim.toml", loop={"duration": 1e5}, plant={"events": []},
                         reference={"signal": [{"kind": "constant", "value": 2.0}]})
    out = tmp_path / "restart.mcap"
    port = free_port()
    up = spawn("up", str(exp_path), "--port", str(port), "--out", str(out), "--backoff", "0.2",
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    plant_log = out.with_suffix(".logs") / "plant.log"
    try:
        wait_until(lambda: plant_log.exists() and "running" in plant_log.read_text(), 120, "plant")
        with client_session(f"tcp/127.0.0.1:{port}") as s:
            wait_past_tick(s, ROOT, 400, 120)
            (pid,) = pids_matching(str(out.with_suffix(".logs")), "services precomp")  # the run's file
            os.kill(pid, signal.SIGKILL)
            back = wait_for_message(s, f"{ROOT}/controller/p/state",
                                    lambda m: m.get("rf_used") == 0, 120)  # it noticed the death
            again = wait_for_message(s, f"{ROOT}/controller/p/state",
                                     lambda m: m.get("rf_used") == 1 and m["k"] > back["k"], 180)
            wait_past_tick(s, ROOT, again["k"] + 300, 120)
    finally:
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
    assert up.returncode == 130, err
    log = read_mcap(out)
    rf_used = series(log, "controller/p/state", "rf_used")
    u, bhat = series(log, "controller/p/u", "u"), series(log, "precomp/precomp/state", "bhat")
    ks = sorted(u)
    assert ks == list(range(len(ks)))  # every tick logged across the death and the restart
    gap = [k for k in ks if k > 400 and not rf_used[k]]
    k_dead, k_back = gap[0], gap[-1] + 1  # r alone between the death and the rejoin
    assert rf_used[k_back] and all(rf_used[k] for k in range(k_back, ks[-1] + 1))
    # the restarted precompensator started from b0 and held it until the controller used its rf
    first = min(k for k in bhat if k > k_dead)
    assert bhat[first] == 1.0 and bhat[k_back] == 1.0
    lag = build_precomp("float64", load(exp_path).precomp.params).lag
    assert bhat[k_back + lag] != 1.0  # then it adapts again
    # b̂ had converged before the death (steady state: r - y = 0 with b̂ = b*) and converges again
    bstar = 2.0 / 3.0  # K kp / (1 + K kp), eq. 4.4
    last_old = max(k for k in bhat if k < k_dead)  # (its state of the death's tick may be lost)
    assert last_old > 300 and bhat[last_old] == pytest.approx(bstar, rel=1e-6)  # offline: 3e-8 by tick 200
    assert bhat[ks[-1]] == pytest.approx(bstar, rel=1e-6)
    # no bump at the rejoin: rf = r/b0 = r there, the set-point the ramp had brought u back to
    du = np.abs(np.diff([u[k] for k in range(k_back - 5, k_back + 5)]))
    assert du.max() < 0.06
