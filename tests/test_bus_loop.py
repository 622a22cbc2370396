"""The distributed loop with real processes: router, plant, reference, controller, logger."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import (
    REPO,
    adaptlab,
    assert_every_tick,
    client_session,
    free_port,
    have_procs_matching,
    pids_matching,
    spawn,
    wait_past_tick,
    wait_until,
)

from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

pytestmark = pytest.mark.bus


def by_tick(msgs: list[dict], field: str) -> dict[int, float]:
    return {m["k"]: m[field] for m in msgs}


def test_up_lockstep_tracks_model_and_matches_simulate_bit_for_bit(tmp_path: Path, short_exp):
    exp_path = short_exp(loop={"duration": 30.0})
    out = tmp_path / "run.mcap"
    p = adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    assert "IAE of y - y_m" in p.stdout
    log = read_mcap(out)
    root = "adaptlab/mrac"
    y = by_tick(log[f"{root}/plant/y"], "y")
    st = log[f"{root}/controller/mrac/state"]
    assert sorted(y) == list(range(3000))  # every tick, none twice

    # The bus adds no error: the same experiment in one process gives the same bits.
    sim = simulate(load(exp_path))
    assert np.array_equal(np.array([y[k] for k in range(3000)]), sim.y)
    u = by_tick(log[f"{root}/controller/mrac/u"], "u")
    assert np.array_equal(np.array([u[k] for k in range(3000)]), sim.u)
    th1 = by_tick(st, "theta1")
    assert np.array_equal(np.array([th1[k] for k in range(3000)]), sim.outputs["theta1"])
    applied = by_tick(log[f"{root}/plant/applied"], "u")
    assert applied == u  # the plant applied exactly what the controller sent

    # Tracking: from θ = 0 (no control at all) the first square period errs by up to 0.8 V;
    # after it the MIT rule has adapted and |y - y_m| stays a small fraction of the 1.414 V step.
    e = np.array([m["e"] for m in sorted(st, key=lambda m: m["k"])])
    assert np.max(np.abs(e[:2000])) > 0.5
    assert np.max(np.abs(e[2000:])) < 0.08
    assert np.sqrt(np.mean(e[2000:] ** 2)) < 0.03
    assert abs(th1[2999] - 1.0) < 0.02  # θ1 -> b_m/b = 1


def test_two_lockstep_runs_log_identical_numbers(tmp_path: Path, short_exp):
    exp_path = short_exp(loop={"duration": 3.0}, plant={"noise_std": 0.01, "seed": 7})
    logs = []
    for i in range(2):
        out = tmp_path / f"run{i}.mcap"
        adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
        logs.append(read_mcap(out))
    for key in ("plant/y", "controller/mrac/u", "controller/mrac/state"):
        a, b = (sorted(lg[f"adaptlab/mrac/{key}"], key=lambda m: m["k"]) for lg in logs)
        assert a == b, key


def test_realtime_100hz_reports_timing(tmp_path: Path, short_exp):
    exp_path = short_exp(loop={"duration": 2.0, "timing": "realtime"})
    out = tmp_path / "rt.mcap"
    t0 = time.monotonic()
    p = adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    timing = log["adaptlab/mrac/plant/timing"][-1]
    for f in ("overruns", "late", "jitter_p50_us", "jitter_p99_us", "lateness_p99_us"):
        assert f in timing, f
    print("realtime 100 Hz:", {k: timing[k] for k in timing if k not in ("k", "t")})
    assert len(log["adaptlab/mrac/plant/y"]) == 200
    assert time.monotonic() - t0 >= 2.0  # wall-clock paced, not as fast as possible
    assert "late" in p.stderr  # the launcher shows the timing stats
    assert "period jitter p50/p99/max" in p.stdout and "overruns" in p.stdout  # and the summary


def test_standalone_subscriber_sees_the_live_loop(tmp_path: Path, short_exp, router: str):
    exp_path = short_exp(loop={"duration": 5.0})
    sub = subprocess.Popen([sys.executable, str(REPO / "examples" / "subscribe.py"), "-e", router,
                            "--loop", "mrac", "--count", "50"], cwd=tmp_path,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert sub.stderr.readline().startswith("listening on"), "the subscriber did not start"
    adaptlab("up", str(exp_path), "--router", router, "--out", str(tmp_path / "s.mcap"))
    out, err = sub.communicate(timeout=30)
    assert sub.returncode == 0, err
    rows = [ln.split() for ln in out.splitlines() if ln.startswith("k=")]
    assert len(rows) == 50
    ks = [int(r[0].removeprefix("k=")) for r in rows]
    assert ks == sorted(ks) and ks[0] == 0
    assert all(len(r) == 4 for r in rows)  # k, y, u, r on every line


def test_ctrl_c_stops_everything_cleanly(tmp_path: Path, short_exp):
    exp_path = short_exp(loop={"duration": 600.0, "timing": "realtime"})
    out = tmp_path / "int.mcap"
    p = spawn("up", str(exp_path), "--port", "0", "--out", str(out),
              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until(lambda: (tmp_path / "int.logs" / "plant.log").exists()
               and "running" in (tmp_path / "int.logs" / "plant.log").read_text(), 30, "plant running")
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130, err
    assert "interrupted" in err
    # no orphans (every service reads the run's file in int.logs/), no zombie router
    assert have_procs_matching(str(exp_path)) == [] == have_procs_matching(str(tmp_path / "int.logs"))
    log = read_mcap(out)  # the logger closed its file properly
    assert len(log["adaptlab/mrac/plant/y"]) > 10


def test_runtime_set_changes_the_plant(tmp_path: Path, short_exp, router: str):
    # a realtime run that outlasts the test, stopped by the test once the plant applied b = 2.0:
    # each CLI call below is a new Python process, seconds each on a loaded machine
    exp_path = short_exp(loop={"duration": 600.0, "timing": "realtime"})
    out = tmp_path / "set.mcap"
    up = spawn("up", str(exp_path), "--router", router, "--out", str(out),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    applied = threading.Event()

    def on_truth(sample) -> None:
        if msgpack.unpackb(sample.payload.to_bytes()).get("b") == 2.0:
            applied.set()

    try:
        with client_session(router) as s:
            sub = s.declare_subscriber("adaptlab/mrac/plant/truth", on_truth)
            wait_past_tick(s, "adaptlab/mrac", 0, 60)  # the plant is running: its config is up
            got = adaptlab("get", "mrac", "plant", "-e", router)
            assert "b = 1.01" in got.stdout
            bad = adaptlab("set", "mrac", "plant", "b=oops", "-e", router, check=False)
            assert bad.returncode == 2 and "b" in bad.stderr
            ok = adaptlab("set", "mrac", "plant", "b=2.0", "-e", router)
            assert "accepted" in ok.stdout
            assert applied.wait(60), "the plant never published b = 2.0"
            sub.undeclare()
    finally:
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
    assert up.returncode == 130, err
    bs = [m["b"] for m in read_mcap(out)["adaptlab/mrac/plant/truth"]]
    assert bs[0] == 1.01 and bs[-1] == 2.0


def test_peer_mode_loop_equals_simulate(tmp_path: Path, short_exp):
    """`up --peer`: the services find each other through the router and talk directly."""
    exp_path = short_exp(loop={"duration": 5.0})
    out = tmp_path / "peer.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out), "--peer")
    sim = simulate(load(exp_path))
    u = by_tick(read_mcap(out)["adaptlab/mrac/plant/applied"], "u")
    assert np.array_equal([u[k] for k in range(len(sim.u))], sim.u)


def test_logger_loses_nothing_on_a_loaded_machine(tmp_path: Path, short_exp):
    """Two CPU hogs on the two cores while the loop runs: every tick of every loop topic is in
    the log. (The logger loss fixed in services/logger/service.py did not reproduce this way;
    this checks the property, not that bug.)"""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        exp_path = short_exp(loop={"duration": 40.0})
        out = tmp_path / "load.mcap"
        adaptlab("up", str(exp_path), "--port", "0", "--out", str(out), timeout=240)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    log = read_mcap(out)
    for key in ("plant/y", "controller/mrac/u", "plant/applied", "controller/mrac/state"):
        # on the hogged cores a u_k once came later than --resend (a CI run): y_k twice
        assert_every_tick(log[f"adaptlab/mrac/{key}"], 4000, key)
    assert sorted(m["k"] for m in log["adaptlab/mrac/reference/r"])[:4000] == list(range(4000))


def test_aux_nice_and_rt_priority_reach_only_their_services(tmp_path: Path, short_exp):
    """`up --aux-nice 7 --rt-priority 5`: logger and reference at niceness 7 under the normal
    policy; router and controller under SCHED_FIFO 5, the plant at 6, every thread of theirs
    (Zenoh's included) as well, at niceness 0."""
    import os

    exp_path = short_exp(loop={"duration": 600.0})
    port = free_port()
    up = spawn("up", str(exp_path), "--port", str(port), "--out", str(tmp_path / "n.mcap"),
               "--aux-nice", "7", "--rt-priority", "5",
               "--timing", "realtime",  # 100 Hz: a lockstep loop at FIFO would starve other tests
               stdout=subprocess.PIPE,
               stderr=subprocess.PIPE, text=True)
    plant_log = tmp_path / "n.logs" / "plant.log"

    def sched(pid: int) -> tuple[int, set[tuple[int, int]]]:
        """niceness, and the (policy, priority) of each of its threads"""
        got = set()
        for tid in (int(t) for t in os.listdir(f"/proc/{pid}/task")):
            with contextlib.suppress(ProcessLookupError):  # a pool thread that just ended
                got.add((os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority))
        return os.getpriority(os.PRIO_PROCESS, pid), got

    try:
        wait_until(lambda: plant_log.exists() and "running" in plant_log.read_text(), 60, "plant running")
        with client_session(f"tcp/127.0.0.1:{port}") as s:
            wait_past_tick(s, "adaptlab/mrac", 10, 60)  # every service is up
            got = {w: sched(*pids_matching(str(tmp_path / "n.logs"), f"services {w}"))
                   for w in ("logger", "reference", "plant", "controller")}
            (router,) = pids_matching("services router", f"127.0.0.1:{port}")
            got["router"] = sched(router)
    finally:
        up.send_signal(signal.SIGINT)
        up.communicate(timeout=60)
    base = os.getpriority(os.PRIO_PROCESS, 0)  # what `up` inherits from this test
    aux = (min(base + 7, 19), {(os.SCHED_OTHER, 0)})
    fifo = (base, {(os.SCHED_FIFO, 5)})
    assert got == {"logger": aux, "reference": aux, "plant": (base, {(os.SCHED_FIFO, 6)}),
                   "controller": fifo, "router": fifo}, got


def test_rt_priority_out_of_range_is_refused_before_anything_starts(tmp_path: Path, short_exp):
    r = adaptlab("up", str(short_exp()), "--port", str(free_port()), "--out",
                 str(tmp_path / "x.mcap"), "--rt-priority", "99", check=False)
    assert r.returncode != 0 and "--rt-priority 99: expected 1 to 98" in r.stderr, r.stderr
    assert not (tmp_path / "x.logs").exists()
