"""A logger no input can kill (docs/reliability.md, "Logger"): hostile payloads, many keys,
forged ticks, SIGKILL then ``adaptlab recover``.

One lockstep loop with real processes (router, two loggers, controller, reference, plant) serves
the bus tests: logger A sees the hostile payloads and forged ticks and is stopped cleanly; logger
B (same loop) is killed with SIGKILL mid-run. Then the pure parts without processes.
"""

from __future__ import annotations

import itertools
import json
import math
import signal
import subprocess
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import (
    EXPERIMENTS,
    _dump,
    adaptlab,
    assert_every_tick,
    client_session,
    free_port,
    spawn,
    wait_past_tick,
    wait_until,
)
from mcap.reader import make_reader

from services.core.experiment import ExperimentError, load
from services.logger import mcap_io
from services.logger.export import export_csv
from services.logger.mcap_io import McapLog, Unloggable, encode, read_mcap, scan_mcap
from services.logger.service import MAX_PAYLOAD, own_keys, to_record
from services.offline.simulate import simulate, simulate_to_mcap
from services.offline.summary import summarize, tick_gaps

ROOT = "adaptlab/mrac"
N_JUNK = 5000  # distinct keys, far beyond MAX_KEYS
MAX_KEYS = 64
KILL_AT = 1000  # logger B's SIGKILL, past this tick and
KILL_AFTER_S = 1.5  # this long after the first y: a lockstep loop may pass 1000 ticks in 0.4 s
DURATION = 100.0  # 10000 ticks: the loop still runs at the kill and the hostile burst, at 2600/s
BLOCK = zenoh.CongestionControl.BLOCK  # every hostile payload reaches the logger: exact counts

DEEP_2000 = b"\x81\xa1a" * 2000 + b"\x01"  # {"a": {"a": ... 1}}: beyond msgpack's own 1024
HUGE = msgpack.packb({"k": 1, "blob": b"\x00" * (10 << 20)})  # 10 MiB
INTS = {"k": 2**64 - 1, "neg": -(2**63), "ext": msgpack.ExtType(7, b"xy")}
ODD_KEYS = {"": 1, "ü/\x00*": 2, 7: 3}  # any key: empty, unicode, NUL, an int


def _nested(depth: int) -> dict:
    m: dict = {"x": 1}
    for _ in range(depth - 1):
        m = {"a": m}
    return m


FORGED = [{"k": 2**62, "t": 1e300, "y": 9.0}, {"k": 2**64 - 1, "t": 0.0, "y": 9.0},
          {"k": -5, "t": -0.05, "y": 9.0}, {"k": True, "t": 0.0, "y": 9.0},
          {"k": 1.5, "t": 0.015, "y": 9.0}, {"k": 5, "t": 0.05, "y": 1e6}]  # the last: a repeat


PROBE = f"{ROOT}/probe/ready"  # an undeclared key without a tick: summary ignores it


def _written(path: Path, key: str, pred, n: int = 1) -> bool:
    """Whether the (open, flushed) MCAP at ``path`` holds at least ``n`` messages on ``key`` for
    which ``pred`` holds (not before its header is out)."""
    try:
        log, _ = scan_mcap(path)
    except mcap_io.NotALog:  # not even the header written yet
        return False
    return sum(1 for m in log.get(key, []) if pred(m)) >= n


@dataclass
class Run:
    exp: Path
    log_a: Path  # the logger that saw everything, stopped cleanly
    log_b: Path  # the logger killed with SIGKILL
    stderr_a: str
    rc_a: int
    t_kill: float  # monotonic
    k_hostile_done: int  # the plant's tick when the last hostile payload was out
    y_seen: list[tuple[float, int]] = field(default_factory=list)  # (monotonic, k) of plant/y


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    tmp = tmp_path_factory.mktemp("hostile")
    doc = tomllib.loads((EXPERIMENTS / "mrac_demo.toml").read_text())
    doc["loop"]["duration"] = DURATION
    doc["logger"] = {"out": str(tmp / "a.mcap"), "max_keys": MAX_KEYS}  # A: the experiment's cap
    exp = tmp / "hostile.toml"
    exp.write_text(_dump(doc))
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # as conftest's `router` fixture, for the module
    router = spawn("router", "-l", endpoint, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert router.stdout.readline().startswith("READY"), router.stderr.read()
    common = [str(exp), "-e", endpoint]
    err_a = (tmp / "logger_a.log").open("w+")
    procs = {"a": spawn("logger", *common, stderr=err_a),
             "b": spawn("logger", *common, "--out", str(tmp / "b.mcap"), "--max-keys", str(MAX_KEYS),
                        stderr=(tmp / "logger_b.log").open("w")),
             "controller": spawn("controller", *common, stderr=subprocess.DEVNULL),
             "reference": spawn("reference", *common, stderr=subprocess.DEVNULL)}
    seen: list[tuple[float, int]] = []
    lock = threading.Lock()

    def on_y(sample: zenoh.Sample) -> None:
        m = msgpack.unpackb(sample.payload.to_bytes())
        if isinstance(m, dict) and "owner" in m:  # the plant's (the forgeries carry no owner)
            with lock:
                seen.append((time.monotonic(), m["k"]))

    plant_err = (tmp / "plant.log").open("w")
    try:
        with client_session(endpoint) as s:
            sub = s.declare_subscriber(f"{ROOT}/plant/y", on_y)
            # the plant waits for a logger (its token); this test has two, and both must see tick
            # 0: a probe each has written proves its subscription is at the router, before the
            # plant even starts (a probe put before that is lost, so each poll puts a new one)
            wait_until(lambda: all("logging adaptlab/mrac/**" in (tmp / f"logger_{n}.log").read_text()
                                   for n in "ab"), 120, "both loggers on the bus")
            probes = itertools.count()

            def both_wrote_a_probe() -> bool:
                s.put(PROBE, msgpack.packb({"probe": next(probes)}), congestion_control=BLOCK)
                return all(_written(tmp / f"{n}.mcap", PROBE, lambda m: "probe" in m) for n in "ab")

            wait_until(both_wrote_a_probe, 120, "a probe in both loggers' files")
            plant = procs["plant"] = spawn("plant", *common, "--wait-logger", stderr=plant_err)
            wait_past_tick(s, ROOT, KILL_AT, 120)
            wait_until(lambda: time.monotonic() - seen[0][0] >= KILL_AFTER_S, 60, "the run's age")
            procs["b"].send_signal(signal.SIGKILL)  # mid-run, without a word
            t_kill = time.monotonic()
            assert procs["b"].wait(10) == -signal.SIGKILL
            # into the running loop: what once killed the logger, and more
            s.put(f"{ROOT}/hostile/deep", DEEP_2000, congestion_control=BLOCK)
            s.put(f"{ROOT}/hostile/deep40", msgpack.packb(_nested(40)), congestion_control=BLOCK)
            s.put(f"{ROOT}/hostile/int", msgpack.packb(INTS), congestion_control=BLOCK)
            s.put(f"{ROOT}/hostile/big", HUGE, congestion_control=BLOCK)
            s.put(f"{ROOT}/hostile/odd", msgpack.packb(ODD_KEYS), congestion_control=BLOCK)
            for i in range(N_JUNK):
                s.put(f"{ROOT}/junk/{i}", msgpack.packb({"k": i, "t": 0.0, "v": 1.0}),
                      congestion_control=BLOCK)
            with lock:
                k_hostile_done = seen[-1][1]
            assert plant.wait(600) == 0, (tmp / "plant.log").read_text()  # a bound, not a speed
            sub.undeclare()
            for name in ("controller", "reference"):  # nobody answers the forgeries
                procs[name].terminate()
                procs[name].wait(30)
            for m in FORGED:
                s.put(f"{ROOT}/plant/y", msgpack.packb(m), congestion_control=BLOCK)
            # A stops only once it has them all: every forgery (no owner, unlike the plant's y)
            # in its file, flushed within its FLUSH_S
            wait_until(lambda: _written(tmp / "a.mcap", f"{ROOT}/plant/y", lambda m: "owner" not in m,
                                        len(FORGED)), 120, "the forged ticks in logger A's file")
        assert procs["a"].poll() is None, "logger A died"
        procs["a"].terminate()
        rc_a = procs["a"].wait(60)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(10)
        router.terminate()
        router.wait(10)
    err_a.seek(0)
    return Run(exp, tmp / "a.mcap", tmp / "b.mcap", err_a.read(), rc_a, t_kill, k_hostile_done, seen)


@pytest.mark.bus
def test_the_loop_is_logged_whole_beside_hostile_payloads(run: Run, tmp_path: Path) -> None:
    assert run.rc_a == 0, run.stderr_a
    log = read_mcap(run.log_a)
    sim = simulate(load(run.exp))  # the same loop in one process
    n = len(sim.u)
    print(f"hostile payloads out at tick {run.k_hostile_done} of {n}")
    assert run.k_hostile_done < n - 1  # they came while the loop ran
    assert_every_tick([m for m in log[f"{ROOT}/plant/y"] if "owner" in m], n, "plant/y")
    for key in ("controller/mrac/u", "plant/applied", "controller/mrac/state"):
        assert_every_tick(log[f"{ROOT}/{key}"], n, key)
    assert set(range(n)) <= {m["k"] for m in log[f"{ROOT}/reference/r"]}
    u = {m["k"]: m["u"] for m in log[f"{ROOT}/controller/mrac/u"]}
    assert np.array_equal([u[k] for k in range(n)], sim.u)  # bit for bit
    th = {m["k"]: m["theta1"] for m in log[f"{ROOT}/controller/mrac/state"]}
    assert np.array_equal([th[k] for k in range(n)], sim.outputs["theta1"])
    simulate_to_mcap(load(run.exp, {"loop.duration": 0.2}), tmp_path / "sim.mcap")  # its topics
    sim_log = read_mcap(tmp_path / "sim.mcap")
    assert set(sim_log) <= set(log) and set(sim_log) <= own_keys(load(run.exp))  # every topic


@pytest.mark.bus
def test_hostile_payloads_are_logged_or_counted(run: Run) -> None:
    log = read_mcap(run.log_a)
    (deep,) = log[f"_oversize/{ROOT}/hostile/deep"]
    assert deep["reason"] == "too_deep" and deep["bytes"] == len(DEEP_2000)
    assert log[f"_oversize/{ROOT}/hostile/deep40"][0]["reason"] == "too_deep"
    (big,) = log[f"_oversize/{ROOT}/hostile/big"]
    assert big["reason"] == "too_large" and big["bytes"] == len(HUGE) > MAX_PAYLOAD
    assert len(big["raw_hex"]) == 2 * 4096
    assert log[f"{ROOT}/hostile/int"] == [{"k": 2**64 - 1, "neg": -(2**63), "ext": [7, "xy"]}]
    assert log[f"{ROOT}/hostile/odd"] == [{"": 1, "ü/\x00*": 2, "7": 3}]
    # the cap: the experiment's own keys and the first others, up to max_keys; the rest counted
    junk = [k for k in log if k.startswith(f"{ROOT}/junk/")]
    with run.log_a.open("rb") as f:  # the standard reader opens the file A closed
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.channels) == len(log) <= MAX_KEYS
    assert len(summary.schemas) < 20  # one per shape: the junk channels share theirs
    assert len({summary.channels[c].schema_id for c in summary.channels
                if "/junk/" in summary.channels[c].topic}) == 1
    refused = N_JUNK - len(junk)
    assert refused > N_JUNK - MAX_KEYS
    status = log[f"{ROOT}/rejects/logger"][-1]  # the logger's own count, in its own file
    assert status[f"{ROOT}/**:too_many_keys"] == refused
    assert status[f"{ROOT}/hostile/big:too_large"] == 1
    assert status[f"{ROOT}/hostile/deep:too_deep"] == 1
    assert f"refused (not written): {refused} too_many_keys" in run.stderr_a  # its last word


@pytest.mark.bus
def test_forged_ticks_are_ignored_and_counted_by_summary(run: Run, tmp_path: Path) -> None:
    n = load(run.exp).ticks
    s = summarize(run.log_a)
    assert s["n_ticks"] == n and s["truncated"] is None
    assert s["ignored"][f"{ROOT}/plant/y"] == {"beyond_run": 2, "negative_tick": 1, "not_an_int": 2,
                                               "duplicate_tick": 1}
    assert s["gaps"][f"{ROOT}/plant/y"]["missing"] == 0 and s["duration_s"] == pytest.approx(DURATION - 0.01)
    assert s["ignored"][f"{ROOT}/hostile/int"] == {"beyond_run": 1}  # k = 2^64 - 1 there too
    text = adaptlab("summary", str(run.log_a)).stdout  # the command, as a user runs it
    assert "7 messages whose tick is no tick of the run" in text
    assert "plant/y                                2 beyond_run, 1 negative_tick, 2 not_an_int, " \
           "1 duplicate_tick" in text
    notes: list[str] = []
    # one CSV per topic of the file; summary's counts leave out the rejects/* heartbeats that count
    # nothing (docs/topics.md)
    empty = [k for k, msgs in read_mcap(run.log_a).items()
             if "/rejects/" in k and all(set(m) <= {"k", "t"} for m in msgs)]
    assert len(export_csv(run.log_a, tmp_path / "csv", notes.append)) == len(s["counts"]) + len(empty)
    assert notes == []  # a complete file: nothing to say


@pytest.mark.bus
def test_sigkill_loses_at_most_the_last_second_and_recover_completes_the_file(run: Run,
                                                                             tmp_path: Path) -> None:
    with run.log_b.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - any refusal
        make_reader(f).get_summary()  # no footer: the standard reader refuses the killed file
    out = tmp_path / "rec.mcap"
    p = adaptlab("recover", str(run.log_b), "-o", str(out))
    assert "truncated after tick" in p.stderr and "complete" in p.stdout
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        msgs = [(c.topic, json.loads(m.data)) for _, c, m in reader.iter_messages()]
    assert len(msgs) == summary.statistics.message_count
    ks = sorted(m["k"] for t, m in msgs if t == f"{ROOT}/plant/y")
    assert ks == list(range(len(ks)))
    k_kill = max(k for t, k in run.y_seen if t <= run.t_kill)
    assert k_kill < load(run.exp).ticks - 1  # killed while the loop ran
    before = [k for t, k in run.y_seen if t <= run.t_kill - 1.0]  # published over 1 s before
    assert before and max(before) <= ks[-1] <= k_kill
    lost_s = run.t_kill - max(t for t, k in run.y_seen if k <= ks[-1])
    print(f"logger SIGKILL at tick {k_kill}: recovered up to {ks[-1]}, {k_kill - ks[-1]} ticks "
          f"({lost_s:.3f} s of the run) lost")


@pytest.mark.bus
def test_summary_and_export_say_where_the_killed_file_ends(run: Run, tmp_path: Path) -> None:
    log, end = scan_mcap(run.log_b)
    last = max(m["k"] for m in log[f"{ROOT}/plant/y"])
    assert not end.complete and end.last_k == last
    s = summarize(run.log_b)
    assert s["truncated"]["last_k"] == last and s["n_ticks"] == last + 1
    text = adaptlab("summary", str(run.log_b)).stdout
    assert text.startswith(f"log truncated after tick {last} / t = {last * 0.01:.3f} s: "
                           f"{end.messages} messages recovered")
    p = adaptlab("export", str(run.log_b), "--csv", str(tmp_path / "csv"))
    assert f"truncated after tick {last}" in p.stderr
    rows = (tmp_path / "csv" / "adaptlab__mrac__plant__y.csv").read_text().splitlines()
    assert len(rows) == 1 + last + 1


# ---- the pure parts, without processes ----

def test_no_payload_raises_and_each_lands_where_it_says() -> None:
    cases = {DEEP_2000: ("_oversize", "too_deep"), msgpack.packb(_nested(33)): ("_oversize", "too_deep"),
             HUGE: ("_oversize", "too_large"),  # bytes, and values (120 kB of msgpack, 120k values):
             msgpack.packb({"v": [0] * 120_000}): ("_oversize", "too_large"),
             b"\xc1": ("_malformed", "malformed"), b"": ("_malformed", "malformed"),
             msgpack.packb([1, 2]): ("_malformed", "not_a_map"),
             msgpack.packb({(1, 2): 1}): ("_malformed", "malformed")}  # an array as a key
    for raw, (prefix, reason) in cases.items():
        topic, msg, data, why = to_record("adaptlab/l/x", raw)
        assert (topic, why) == (f"{prefix}/adaptlab/l/x", reason), raw[:20]
        assert json.loads(data) == msg and msg["bytes"] == len(raw)
    topic, msg, data, why = to_record("adaptlab/l/x", msgpack.packb(_nested(32)))
    assert why == "" and json.loads(data) == msg  # as deep as allowed: logged as sent


def test_ints_nan_and_keys_of_any_size_are_written_as_json() -> None:
    assert json.loads(encode({"k": 2**64 - 1, "n": -(2**63)})) == {"k": 2**64 - 1, "n": -(2**63)}
    wide = json.loads(encode({"a": 2**70, "b": [10**5000], "c": {1: math.nan}}))
    assert wide["a"] == str(2**70) and wide["b"] == ["<int of 16610 bits>"] and wide["c"] == {"1": None}
    with pytest.raises(Unloggable, match="too_deep"):
        encode(_nested(mcap_io.MAX_DEPTH + 1))


def test_channels_of_one_shape_share_one_schema_and_the_mcap_limit_holds(tmp_path: Path,
                                                                        monkeypatch) -> None:
    p = tmp_path / "s.mcap"
    monkeypatch.setattr(mcap_io, "MAX_CHANNELS", 5)
    with McapLog(p) as log:
        for i in range(4):
            log.write(f"adaptlab/l/junk/{i}", {"k": i}, i)
        log.write("adaptlab/l/controller/a/state", {"k": 0, "t": 0.0, "u": 0.0, "active": 1}, 0)
        with pytest.raises(Unloggable, match="too_many_keys"):
            log.write("adaptlab/l/controller/b/state", {"k": 0, "t": 0.0, "u": 0.0, "active": 1}, 0)
    with p.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.channels) == 5 and len(summary.schemas) == 2
    names = {s.name for s in summary.schemas.values()}
    assert names == {"adaptlab/undeclared", "adaptlab/controller/*/state"}


def test_the_flusher_writes_a_chunk_every_period(tmp_path: Path) -> None:
    p = tmp_path / "f.mcap"
    log = McapLog(p, flush_s=0.1)
    log.write("adaptlab/l/plant/y", {"k": 0, "t": 0.0, "y": 1.0}, 0)
    time.sleep(0.5)  # no further message, no close: the chunk is on disk anyway
    log2, end = scan_mcap(p)
    assert log2["adaptlab/l/plant/y"] == [{"k": 0, "t": 0.0, "y": 1.0}] and not end.complete
    assert end.last_k == 0 and "truncated after tick 0 / t = 0.000 s: 1 messages" in end.note()
    log.close()
    assert scan_mcap(p)[1].complete


def test_a_gap_of_2_62_ticks_lists_at_most_the_cap() -> None:
    g = tick_gaps([*range(10), 2**62])  # once a MemoryError: the whole gap was listed
    assert g["missing"] == 2**62 - 10 and len(g["missing_ticks"]) == 1000


def test_forged_ticks_in_a_log_without_status(tmp_path: Path) -> None:
    p = tmp_path / "f.mcap"
    with McapLog(p) as log:
        for k in range(50):
            log.write("adaptlab/l/plant/y", {"k": k, "t": k * 0.01, "y": 1.0}, k)
        for m in FORGED + [{"k": "7"}, {"y": 3.0}]:
            log.write("adaptlab/l/plant/y", m, 99)
    s = summarize(p)
    assert s["ignored"]["adaptlab/l/plant/y"] == {"beyond_run": 2, "negative_tick": 1, "not_an_int": 4,
                                                 "duplicate_tick": 1}
    assert s["n_ticks"] == 50 and s["duration_s"] == pytest.approx(0.49)


def test_experiment_max_keys_is_checked() -> None:
    exp = EXPERIMENTS / "mrac_demo.toml"
    assert load(exp, {"logger.max_keys": 100}).raw["logger"]["max_keys"] == 100
    for bad in (0, 70000, "many", True, 1.5):
        with pytest.raises(ExperimentError, match=r"\[logger\].max_keys"):
            load(exp, {"logger.max_keys": bad})
    with pytest.raises(ExperimentError, match="unknown key 'max_key'"):
        load(exp, {"logger.max_key": 100})
