"""Garbage on every key the services subscribe to: counted, dropped, never applied, no crash."""

from __future__ import annotations

import math
import subprocess
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import adaptlab, client_session, spawn, wait_past_tick, wait_until

from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

BLOCK = zenoh.CongestionControl.BLOCK  # counted exactly: Zenoh may drop a default put under load

pytestmark = pytest.mark.bus

GARBAGE = [
    b"",
    b"\xc1",  # a byte msgpack never uses
    b"definitely not msgpack \xff\xfe",
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"t": 0.0}),  # fields missing
]


def bad_maps(field: str, extra: dict) -> list[dict]:
    base = {"k": 0, "t": 0.0, field: 1.0, **extra}
    return [
        {**base, "k": "3"},
        {**base, "k": True},
        {**base, "k": -1},
        {**base, field: math.nan},
        {**base, field: math.inf},
        {**base, field: "1.0"},
        {**base, field: None},
        {**base, "k": 0},  # a stale tick once the loop is past it
    ]


def test_garbage_on_every_key_changes_no_number(tmp_path: Path, short_exp, router: str):
    # 4000 lockstep ticks: >= 1.5 s even at 2600 ticks/s; the garbage below takes ~0.25 s
    exp_path = short_exp(loop={"duration": 40.0})
    out = tmp_path / "bad.mcap"
    up = spawn("up", str(exp_path), "--router", router, "--out", str(out),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    plant_log = tmp_path / "bad.logs" / "plant.log"
    wait_until(lambda: plant_log.exists() and "running" in plant_log.read_text(), 30, "plant running")
    root = "adaptlab/mrac"
    sent: Counter[str] = Counter()  # payloads put, by key
    config_errors = 0
    with client_session(router) as s:
        # A well-formed y_0 that came before the plant's own would be indistinguishable from it,
        # so the garbage starts once the loop is past tick 10: then "k": 0 is a stale tick.
        wait_past_tick(s, root, 10, 30)
        for _ in range(3):
            for key, field, extra in ((f"{root}/controller/mrac/u", "u", {"controller": "mrac", "epoch": 0}),
                                      (f"{root}/plant/y", "y", {}),
                                      (f"{root}/plant/clock", "every", {}),  # 1.0: not an int
                                      (f"{root}/reference/r", "r", {}),
                                      # the controller also listens for rf and its peers' states
                                      (f"{root}/precomp/p/rf", "rf", {}),
                                      (f"{root}/controller/intruder/state", "theta1", {})):
                for raw in GARBAGE + [msgpack.packb(m) for m in bad_maps(field, extra)]:
                    s.put(key, raw, congestion_control=BLOCK)  # a put's default may drop it
                    sent[key] += 1
            # a u from somebody who does not own the actuator, one on its own key claiming to
            # be the owner's (the plant believes the key, not the payload: loop.accept), and one
            # over u_inbox.MAX_U_BYTES (refused unread, a flood of big blobs costs the plant no
            # to_bytes copy and no decode)
            for claims, pad in (("intruder", {}), ("mrac", {}), ("intruder", {"pad": "x" * 5000})):
                s.put(f"{root}/controller/intruder/u", msgpack.packb(
                    {"k": 5, "t": 0.05, "u": 99.0, "controller": claims, "epoch": 0, **pad}),
                    congestion_control=BLOCK)
                sent[f"{root}/controller/intruder/u"] += 1
            for svc in ("plant", "reference", "controller/mrac"):
                for payload in (b"\xc1", msgpack.packb({"nope": 1}), msgpack.packb({"b": math.nan}),
                                msgpack.packb({"gamma": "fast"}), msgpack.packb([1])):
                    for reply in s.get(f"{root}/{svc}/config", payload=payload, timeout=5.0):
                        config_errors += reply.err is not None
            time.sleep(0.05)  # spread over ticks
    stdout, stderr = up.communicate(timeout=600)  # a bound, not a speed: a loaded machine is slow
    assert up.returncode == 0, stderr
    assert config_errors == 3 * 15  # every bad config request got an error reply

    log = read_mcap(out)
    # Nothing the garbage said reached the plant: the run equals the clean simulation bit for bit.
    sim = simulate(load(exp_path))
    # (plant/y itself also carries the garbage, logged as sent; only the services write these)
    applied = {m["k"]: m["u"] for m in log[f"{root}/plant/applied"]}
    state = {m["k"]: m for m in log[f"{root}/controller/mrac/state"]}
    n = len(sim.y)
    assert np.array_equal([applied[k] for k in range(n)], sim.u)
    assert np.array_equal([state[k]["theta1"] for k in range(n)], sim.outputs["theta1"])
    assert np.array_equal([state[k]["e"] for k in range(n)], sim.outputs["e"])

    # each service's final count, by the key it was refused on and the reason
    rejects: dict[str, Counter[tuple[str, str]]] = {}
    for key, msgs in log.items():
        if "/rejects/" in key:
            rejects[key.rsplit("rejects/", 1)[1]] = Counter(
                {tuple(kr.rsplit(":", 1)): c for kr, c in msgs[-1].items() if kr not in ("k", "t")})
    assert set(rejects) == {"plant", "controller/mrac", "reference"}
    by_key: dict[str, Counter[str]] = {svc: Counter() for svc in rejects}
    for svc, counts in rejects.items():
        for (key, _), c in counts.items():
            by_key[svc][key] += c
    u, y, clock = f"{root}/controller/mrac/u", f"{root}/plant/y", f"{root}/plant/clock"
    r, rf, intruder = f"{root}/reference/r", f"{root}/precomp/p/rf", f"{root}/controller/intruder/state"
    forged, u_any = f"{root}/controller/intruder/u", f"{root}/controller/*/u"  # counted under the pattern
    per_round = len(GARBAGE) + len(bad_maps("x", {}))
    assert sent == {u: 3 * per_round, forged: 3 * 3, y: 3 * per_round, clock: 3 * per_round,
                    r: 3 * per_round, rf: 3 * per_round, intruder: 3 * per_round}
    # A y_k the plant re-published (its --resend, when u_k was slow) is answered with u_k again:
    # the extra u_k reaches the plant after it moved on, a stale tick (none for the last tick:
    # the plant is gone by then). Those are the only rejections the loop's own traffic makes.
    plant_y = [m["k"] for m in log[y] if isinstance(m, dict) and "owner" in m]
    resent = len(plant_y) - len(set(plant_y)) - (plant_y.count(n - 1) - 1)
    # Every payload sent is counted exactly once, on the key it came on, by the service that
    # subscribes to it (u under the plant's pattern): decode errors, a stale k = 0, the
    # intruder's u (not the owner; on its own key, claiming to be the owner), a state of a
    # controller not in the experiment. Only rf differs by one: with no precompensator on the
    # bus nobody asks for rf, so the first well-formed rf_0 is buffered (never applied) and its
    # two repeats are counted as duplicates.
    assert by_key["plant"] == {u_any: sent[u] + sent[forged] + resent}, rejects["plant"]
    assert by_key["reference"] == {clock: sent[clock]}, rejects["reference"]  # every clock garbage
    assert by_key["controller/mrac"] == {y: sent[y], r: sent[r], f"{root}/precomp/*/rf": sent[rf] - 1,
                                         intruder: sent[intruder]}, rejects["controller/mrac"]
    assert rejects["plant"][(u_any, "not_owner")] == 3
    assert rejects["plant"][(u_any, "not_its_key")] == 3
    assert rejects["plant"][(u_any, "too_large")] == 3
    assert rejects["plant"][(u_any, "stale_tick")] == 3 + resent
    assert rejects["plant"][(u_any, "non_finite")] == 3 * 2  # u = nan, u = inf
    assert rejects["controller/mrac"][(f"{root}/precomp/*/rf", "duplicate_tick")] == 2
    assert rejects["controller/mrac"][(intruder, "unknown_controller")] == sent[intruder]
    # the logger kept the undecodable payloads instead of dropping them: the three that are no
    # msgpack and the array ([1, 2, 3], no map) on each of the six keys, three rounds
    malformed = {k: len(v) for k, v in log.items() if k.startswith("_malformed/")}
    assert malformed == {f"_malformed/{key}": 3 * 4 for key in sent if key != forged}


def test_invalid_experiment_exits_2_naming_file_and_field(tmp_path: Path):
    cases = {
        'loop = 3': "[loop]",
        '[loop]\nname = "x"\nts = -1\nduration = 1': "[loop].ts",
        '[loop]\nname = "x"\nts = 0.01\nduration = 1\ntiming = "fast"\n[plant]\n'
        '[[reference.signal]]\nkind = "step"\n[controller]\nalgorithm = "mrac"': "[loop].timing",
        '[loop]\nname = "x"\nts = 0.01\nduration = 1\n[plant]\na = "big"\n'
        '[[reference.signal]]\nkind = "step"\n[controller]\nalgorithm = "mrac"': "[plant]",
        '[loop]\nname = "x"\nts = 0.01\nduration = 1\n[plant]\n'
        '[[reference.signal]]\nkind = "square"\n[controller]\nalgorithm = "mrac"':
            "[reference].signal[0].period",
        '[loop]\nname = "x"\nts = 0.01\nduration = 1\n[plant]\n'
        '[[reference.signal]]\nkind = "step"\n[controller]\nalgorithm = "pid9"': "algorithm",
        '[loop]\nname = "x"\nts = 0.01\nduration = 1\n[plant]\n'
        '[[reference.signal]]\nkind = "step"\n[controller]\nalgorithm = "mrac"\n'
        '[controller.params]\ngama = 1': "gama",
        'this is = not toml [': "not valid TOML",
    }
    for i, (text, field) in enumerate(cases.items()):
        path = tmp_path / f"bad{i}.toml"
        path.write_text(text)
        p = adaptlab("simulate", str(path), check=False)
        assert p.returncode == 2, (text, p.stderr)
        assert str(path) in p.stderr and field in p.stderr, (field, p.stderr)


def test_missing_router_is_a_clear_error_not_a_hang(tmp_path: Path):
    from conftest import EXPERIMENTS, free_port

    t0 = time.monotonic()
    p = adaptlab("plant", str(EXPERIMENTS / "mrac_demo.toml"), "-e",
                 f"tcp/127.0.0.1:{free_port()}", "--connect-timeout", "2", check=False, timeout=60)
    assert p.returncode == 3
    assert "cannot reach the Zenoh router" in p.stderr and "adaptlab router" in p.stderr
    assert time.monotonic() - t0 < 120  # a bound on a hang, not a timing: start-up under load is slow


def test_router_on_a_taken_port_says_so(router: str):
    p = adaptlab("router", "-l", router, check=False, timeout=60)
    assert p.returncode == 3
    assert "cannot listen on" in p.stderr and "--port 0" in p.stderr


def test_garbage_reaches_the_precompensator_too_and_changes_no_number(tmp_path: Path, short_exp,
                                                                     router: str):
    exp_path = short_exp("precomp_sim.toml")  # 1000 ticks, >= 0.4 s; the garbage takes ~10 ms
    out = tmp_path / "pc.mcap"
    up = spawn("up", str(exp_path), "--router", router, "--out", str(out),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    root = "adaptlab/precomp"
    with client_session(router) as s:
        wait_past_tick(s, root, 10, 60)
        for key, field in ((f"{root}/plant/y", "y"), (f"{root}/reference/r", "r")):
            for raw in GARBAGE + [msgpack.packb(m) for m in bad_maps(field, {})]:
                s.put(key, raw, congestion_control=BLOCK)
        for payload in (b"\xc1", msgpack.packb({"gamma": 5.0}), msgpack.packb({"m": 7})):
            errs = [reply.err is not None for reply in
                    s.get(f"{root}/precomp/precomp/config", payload=payload, timeout=5.0)]
            assert errs == [True], payload  # refused: malformed, gamma outside (0, 2), m frozen
    _, err = up.communicate(timeout=600)
    assert up.returncode == 0, err
    log = read_mcap(out)
    sim = simulate(load(exp_path))
    st = {m["k"]: m for m in log[f"{root}/precomp/precomp/state"]}
    assert np.array_equal([st[k]["bhat"] for k in range(len(sim.u))], sim.outputs["precomp.bhat"])
    rej = {k: v for k, v in log[f"{root}/rejects/precomp/precomp"][-1].items() if k not in ("k", "t")}
    assert sum(rej.values()) >= len(GARBAGE) + 7, rej


def test_the_reference_tells_its_rejects_while_it_runs(tmp_path: Path, router: str):
    """rejects/reference comes while the reference runs (docs/topics.md: periodically while there
    are any), not only when it stops: a live viewer or a probe sees garbage on plant/clock."""
    from conftest import EXPERIMENTS, terminate_all

    ref = spawn("reference", str(EXPERIMENTS / "mrac_demo.toml"), "-e", router,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    got: list[dict] = []
    try:
        with client_session(router) as s:
            wait_until(lambda: any(r.ok is not None for r in
                                   s.liveliness().get("adaptlab/mrac/alive/reference", timeout=1.0)),
                       60, "the reference on the bus")
            sub = s.declare_subscriber("adaptlab/mrac/rejects/reference",
                                       lambda smp: got.append(msgpack.unpackb(smp.payload.to_bytes())))
            # puts until one is told: a put right after a session opens may be lost under load
            wait_until(lambda: s.put("adaptlab/mrac/plant/clock", b"\xc1") or bool(got), 60,
                       "rejects/reference while it runs")
            assert ref.poll() is None, "told only because it stopped"
            first = sum(got[0][k] for k in got[0] if ":" in k)
            wait_until(lambda: s.put("adaptlab/mrac/plant/clock", b"\xc1") or
                       (len(got) > 1 and sum(got[-1][k] for k in got[-1] if ":" in k) > first),
                       60, "a second rejects/reference with the new count")
            assert ref.poll() is None
            assert got[-1]["adaptlab/mrac/plant/clock:malformed"] > first >= 1
            sub.undeclare()
    finally:
        terminate_all([ref])
