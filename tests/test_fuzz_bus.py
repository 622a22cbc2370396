"""10,205 hostile payloads, seeded, on every key the services subscribe to and on every config
endpoint while a lockstep loop runs (issue 10): no service crashes, nothing is applied (the run
is `simulate`'s bit for bit), every payload is counted once by the service that subscribes to
it, and the logger keeps every one (as sent, or under _malformed/ or _oversize/)."""

from __future__ import annotations

import math
import random
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from conftest import client_session, spawn, wait_past_tick, wait_until

from services.core import codec
from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

pytestmark = pytest.mark.bus
ROOT = "adaptlab/mrac"
PER_KEY = 1415
CONFIG_QUERIES = 100  # per endpoint
WRONG = {"num": ["1.0", None, [1.0], {"v": 1}, True, b"\x01"],
         "int": [1.5, "3", None, True, [1], {"k": 1}],
         "str": [1, None, ["mrac"], True, 2**64 - 1]}


def _nest(depth: int) -> Any:
    v: Any = 0
    for i in range(depth):
        v = [v] if i % 2 else {"n": v}
    return v


def hostile(rng: random.Random, i: int, fields: dict[str, str], base: dict[str, Any],
            far_ks: list[int]) -> bytes:
    """A payload no service may apply, by construction: undecodable, not a map, or a map with
    at least one required field missing, of a wrong kind, non-finite or a tick out of reach."""
    kind = rng.randrange(7)
    if kind == 0:
        return b"\xc1" + rng.randbytes(rng.randrange(64))  # 0xc1: a byte msgpack never uses
    if kind == 1:
        return msgpack.packb(rng.choice([None, 1, -2**63, 2**64 - 1, 1.5, "s", b"b", [1, [2]], True]))
    msg = {**base, "fuzz": i}
    name = rng.choice(sorted(fields))
    if kind in (2, 6):
        del msg[name]
        if kind == 6:  # and deep enough for the logger's _oversize/
            msg["deep"] = _nest(rng.randrange(40, 300))
    elif kind == 3:
        msg[name] = rng.choice(WRONG[fields[name]])
    elif kind == 4 and any(v == "num" for v in fields.values()):
        msg[rng.choice([n for n, v in fields.items() if v == "num"])] = rng.choice(
            [math.nan, math.inf, -math.inf])
    else:
        msg["k"] = rng.choice(far_ks)
    return msgpack.packb(msg)


def test_ten_thousand_hostile_payloads_are_counted_and_change_nothing(tmp_path: Path, short_exp,
                                                                      router: str) -> None:
    exp_path = short_exp(loop={"duration": 200.0})  # 20,000 ticks: it outlasts the fuzz
    out = tmp_path / "fuzz.mcap"
    up = spawn("up", str(exp_path), "--router", router, "--out", str(out),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    plant_log = tmp_path / "fuzz.logs" / "plant.log"
    wait_until(lambda: plant_log.exists() and "running" in plant_log.read_text(), 60, "plant running")
    rng = random.Random(20261216)
    huge = [2**62, 2**64 - 1, 10**15]
    targets = {  # key -> (its fields, a well-formed base, ticks out of reach)
        f"{ROOT}/controller/mrac/u": (codec.U_FIELDS, {"k": 1, "t": 0.0, "u": 0.5, "controller": "mrac",
                                             "epoch": 0}, [-1, -2**63, 0, *huge]),
        f"{ROOT}/plant/y": (codec.Y_FIELDS, {"k": 1, "t": 0.0, "y": 0.5}, [-1, 0, *huge]),
        f"{ROOT}/reference/r": (codec.R_FIELDS, {"k": 1, "t": 0.0, "r": 0.5}, [-1, 0, *huge]),
        f"{ROOT}/plant/clock": (codec.CLOCK_FIELDS, {"k": 1, "t": 0.0, "every": 10}, [-1, -2**63]),
        f"{ROOT}/precomp/p/rf": (codec.RF_FIELDS, {"k": 1, "t": 0.0, "rf": 0.5}, [-1, *huge]),
        # the logger's receipt, forged: the plant keeps pace with it (never of a tick not yet made)
        f"{ROOT}/logger/written": (codec.WRITTEN_FIELDS, {"k": 1, "t": 0.0}, [-1, -2**63, *huge]),
        # a controller the experiment does not have: refused by name, whatever the payload
        f"{ROOT}/controller/intruder/state": ({"k": "int", "t": "num", "theta1": "num"},
                                              {"k": 1, "t": 0.0, "theta1": 0.5}, [-1, *huge]),
    }
    sent: Counter[str] = Counter()
    config_errors = config_queries = 0
    config_other: list[str] = []  # an ok reply, or none at all (svc, payload)
    with client_session(router) as s:
        wait_past_tick(s, ROOT, 10, 60)  # from here on, k = 0 is a stale tick everywhere
        pubs = {key: s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                for key in targets}
        i = 0
        for _ in range(PER_KEY):
            for key, (fields, base, far) in targets.items():
                pubs[key].put(hostile(rng, i, fields, base, far))
                sent[key] += 1
                i += 1
        for svc, known in (("plant", "b"), ("reference", "window"), ("controller/mrac", "gamma")):
            for _ in range(CONFIG_QUERIES):
                payload = rng.choice([
                    b"\xc1" + rng.randbytes(8), msgpack.packb([1, 2]), msgpack.packb({"nope": 1}),
                    msgpack.packb({known: rng.choice(["x", None, math.nan, [1], 2**64 - 1])}),
                    msgpack.packb({"ts": 0.5})])
                config_queries += 1
                # a bound, not a speed. Once a plant stalled behind its unread u queue (fixed:
                # PlantService._drain_u) and left 12-65 of these without an answer
                replies = list(s.get(f"{ROOT}/{svc}/config", payload=payload, timeout=60.0))
                errs = sum(reply.err is not None for reply in replies)
                config_errors += errs
                if not errs:
                    config_other.append(f"{svc} {payload!r}: {len(replies)} ok replies")
        # the loop was still running when the last payload had been put: all of them were heard
        got: list[int] = []
        sub = s.declare_subscriber(f"{ROOT}/plant/y", lambda smp: got.append(1))
        wait_until(lambda: len(got) > 50, 60, "the loop still running after the fuzz")
        sub.undeclare()
    stdout, stderr = up.communicate(timeout=600)
    assert up.returncode == 0, stderr
    assert sum(sent.values()) + config_queries == 10_205
    assert config_errors == config_queries, config_other[:5]  # every one refused, saying why

    log = read_mcap(out)
    sim = simulate(load(exp_path))
    n = len(sim.u)
    applied = {m["k"]: m["u"] for m in log[f"{ROOT}/plant/applied"]}
    theta = {m["k"]: m["theta1"] for m in log[f"{ROOT}/controller/mrac/state"]}
    # Nothing was applied: every logged tick is simulate's (one forged u would change every tick
    # after it). And nothing is missing from the log: the lockstep plant keeps within 400 ticks
    # of the logger's receipts, whatever else floods the bus (docs/reliability.md, "Logger").
    ks = sorted(set(applied) & set(theta))
    assert ks == list(range(n)), f"{n - len(ks)} ticks missing from the log"
    assert all(applied[k] == sim.u[k] and theta[k] == sim.outputs["theta1"][k] for k in ks)

    counted: dict[str, Counter[str]] = {}
    for key, msgs in log.items():
        if "/rejects/" in key:
            c: Counter[str] = Counter()
            for kr, v in msgs[-1].items():
                if kr not in ("k", "t"):
                    c[kr.rsplit(":", 1)[0]] += v
            counted[key.rsplit("rejects/", 1)[1]] = c
    u, y, r, clock, rf, written, intruder = targets
    # the plant's own resends of y_k are answered again: stale u's the loop itself makes (one
    # that comes after the plant's last report is not in it)
    plant_y = [m["k"] for m in log[y] if "fuzz" not in m and "owner" in m]
    resent = len(plant_y) - len(set(plant_y))
    u_any = f"{ROOT}/controller/*/u"  # the plant counts u under the pattern (plant/u_inbox.py)
    assert set(counted["plant"]) == {u_any, written}
    assert sent[u] <= counted["plant"][u_any] <= sent[u] + resent
    assert counted["plant"][written] == sent[written]
    assert counted["reference"] == {clock: sent[clock]}
    assert counted["controller/mrac"] == {y: sent[y], r: sent[r], f"{ROOT}/precomp/*/rf": sent[rf],
                                          intruder: sent[intruder]}
    # the logger kept each one: as sent, or as undecodable, or as too deep
    for key in targets:
        kept = (sum(1 for m in log.get(key, []) if "fuzz" in m) + len(log.get(f"_malformed/{key}", []))
                + len(log.get(f"_oversize/{key}", [])))
        assert kept == sent[key], (key, kept)
