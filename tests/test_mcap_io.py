"""MCAP round trip, schema and robustness tests for services.logger.mcap_io."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from services.logger.mcap_io import McapLog, read_mcap
from services.offline.runs import loop_arrays, topic_arrays

Y = "adaptlab/l1/plant/y"
U = "adaptlab/l1/controller/mit/u"
ST = "adaptlab/l1/controller/mit/state"


def _strict_loads(data: bytes) -> object:
    # json.loads accepts NaN/Infinity by default; a strict reader must not see them
    def refuse(name: str) -> None:
        raise AssertionError(f"non-JSON constant {name} in output")

    return json.loads(data, parse_constant=refuse)


def test_round_trip_types_nan_and_order(tmp_path: Path) -> None:
    p = tmp_path / "rt.mcap"
    sent = [
        {"k": 0, "t": 0.0, "y": 0.1, "ok": True, "name": "mit", "arr": [1, 2.5], "m": {"a": 1}},
        {"k": 1, "t": 0.01, "y": math.nan, "ok": False, "name": "x", "arr": [math.inf], "m": {}},
        {"k": 2, "t": 0.02, "y": -math.inf, "ok": True, "name": "", "arr": [], "m": {"n": -0.0}},
    ]
    with McapLog(p) as log:
        for i, m in enumerate(sent):
            log.write(Y, m, log_time_ns=1000 + i)
            log.write(U, {"k": i, "u": 2**40 + i, "controller": "mit"}, log_time_ns=1000 + i)
    got = read_mcap(p)
    assert set(got) == {Y, U}
    y = got[Y]
    assert [m["k"] for m in y] == [0, 1, 2]
    assert y[0] == sent[0]
    assert y[1]["y"] is None and y[2]["y"] is None and y[1]["arr"] == [None]
    assert y[2]["m"] == {"n": -0.0}
    for m in y:  # ints stay ints, bools stay bools
        assert type(m["k"]) is int and type(m["ok"]) is bool and type(m["t"]) is float
    assert [m["u"] for m in got[U]] == [2**40, 2**40 + 1, 2**40 + 2]
    assert all(type(m["u"]) is int for m in got[U])
    np.testing.assert_array_equal(topic_arrays(y, "y"), [0.1, np.nan, np.nan])


def test_file_opens_with_mcap_reader_and_schema_matches_fields(tmp_path: Path) -> None:
    p = tmp_path / "schema.mcap"
    first = {"k": 3, "t": 0.5, "u": 1.5, "controller": "mit", "epoch": 0, "flag": True,
             "d": {"x": 1}, "l": [1.0]}
    with McapLog(p) as log:
        log.write(U, first, log_time_ns=10)
        log.write(U, dict(first, k=4), log_time_ns=20, publish_time_ns=15)
        log.write(Y, {"k": 3, "t": 0.5, "y": 0.0}, log_time_ns=12)
    with open(p, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 3
        chans = {c.topic: c for c in summary.channels.values()}
        assert set(chans) == {U, Y}
        for c in chans.values():
            assert c.message_encoding == "json"
            schema = summary.schemas[c.schema_id]
            assert schema.encoding == "jsonschema"
        sch = json.loads(summary.schemas[chans[U].schema_id].data)
        # the declared fields of controller/*/u (services/core/topics.py), required, each one type
        # (the viewers' rule; non-finite values are written as null), then the undeclared ones
        # of the first message
        assert sch["required"] == ["k", "t", "u", "controller", "epoch"]
        assert {k: v.get("type") for k, v in sch["properties"].items()} == {
            "k": "integer", "t": "number", "u": "number", "controller": "string",
            "epoch": "integer", "flag": "boolean", "d": "object", "l": "array",
        }
        recs = [(c.topic, m) for _, c, m in reader.iter_messages(log_time_order=True)]
    assert [t for t, _ in recs] == [U, Y, U]  # log-time order: 10, 12, 20
    u_msgs = [m for t, m in recs if t == U]
    assert [m.sequence for m in u_msgs] == [1, 2]  # per-channel sequence numbers
    assert [m.sequence for t, m in recs if t == Y] == [1]
    assert [(m.log_time, m.publish_time) for m in u_msgs] == [(10, 10), (20, 15)]
    assert _strict_loads(u_msgs[1].data) == dict(first, k=4)


def test_nonfinite_bytes_are_strict_json(tmp_path: Path) -> None:
    p = tmp_path / "nan.mcap"
    with McapLog(p) as log:
        log.write(ST, {"k": 0, "theta1": math.nan, "nested": {"a": [math.inf, 1]}}, 1)
        log.write(ST, {"k": 1, "theta1": np.float64("nan"), "n": np.int64(7), "b": b"ab"}, 2)
    with open(p, "rb") as f:
        datas = [m.data for _, _, m in make_reader(f).iter_messages()]
    decoded = [_strict_loads(d) for d in datas]
    assert decoded[0] == {"k": 0, "theta1": None, "nested": {"a": [None, 1]}}
    assert decoded[1] == {"k": 1, "theta1": None, "n": 7, "b": "ab"}


def test_fields_differing_from_schema_still_written(tmp_path: Path) -> None:
    p = tmp_path / "drift.mcap"
    with McapLog(p) as log:
        log.write(ST, {"k": 0, "theta1": 0.0}, 1)
        log.write(ST, {"k": "one", "extra": [1], "theta1": None}, 2)  # type + field drift
        log.write(ST, {}, 3)
    assert read_mcap(p)[ST] == [{"k": 0, "theta1": 0.0}, {"k": "one", "extra": [1],
                                                           "theta1": None}, {}]


def test_truncated_file_keeps_flushed_messages(tmp_path: Path) -> None:
    p = tmp_path / "crash.mcap"
    log = McapLog(p)
    for k in range(100):
        log.write(Y, {"k": k, "y": float(k)}, k)
    log.flush()
    size = p.stat().st_size
    log.write(Y, {"k": 100, "y": 1.0}, 100)
    log.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes()[: size + 5])  # as if killed right after the flush
    assert [m["k"] for m in read_mcap(cut)[Y]] == list(range(100))
    with pytest.raises(ValueError):
        log.write(Y, {"k": 0}, 0)


def test_concurrent_writers_keep_per_channel_sequences(tmp_path: Path) -> None:
    p = tmp_path / "threads.mcap"
    n = 500
    with McapLog(p) as log:
        def run(key: str) -> None:
            for k in range(n):
                log.write(key, {"k": k}, k)

        threads = [threading.Thread(target=run, args=(f"adaptlab/l{i}/plant/y",)) for i in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    with open(p, "rb") as f:
        seqs: dict[int, list[int]] = {}
        for _, c, m in make_reader(f).iter_messages(log_time_order=False):
            seqs.setdefault(c.id, []).append(m.sequence)
    assert len(seqs) == 4
    for s in seqs.values():
        assert s == list(range(1, n + 1))


def test_loop_arrays_aligns_by_tick(tmp_path: Path) -> None:
    p = tmp_path / "loop.mcap"
    dt = 0.01
    with McapLog(p) as log:
        for k in range(10):
            t = k * dt
            if k != 4:  # plant/y lost tick 4
                log.write(Y, {"k": k, "t": t, "y": 2.0 * k}, k)
            log.write(U, {"k": k, "t": t, "u": -1.0 * k, "controller": "mit", "epoch": 0}, k)
            if k % 2 == 0:  # controller state only on even ticks
                log.write(ST, {"k": k, "t": t, "u": -1.0 * k, "theta1": 0.1 * k, "theta2": 1.0,
                               "ym": 3.0 * k, "e": 0.0, "clamps": 0}, k)
        # an unrelated loop and controller must not leak in
        log.write("adaptlab/other/plant/y", {"k": 99, "t": 9.0, "y": 9.0}, 11)
        log.write("adaptlab/l1/controller/zzz/state", {"k": 1, "theta1": 99.0}, 12)
    a = loop_arrays(p)
    np.testing.assert_array_equal(a["k"], np.arange(10))
    np.testing.assert_allclose(a["t"], np.arange(10) * dt)  # tick 4's t comes from the controller's u
    assert np.isnan(a["y"][4]) and a["y"][5] == 10.0
    np.testing.assert_array_equal(a["u"], -np.arange(10.0))
    even = np.arange(10) % 2 == 0
    np.testing.assert_allclose(a["theta1"][even], 0.1 * np.arange(0, 10, 2))
    assert np.isnan(a["theta1"][~even]).all()
    np.testing.assert_array_equal(a["ym"][even], 3.0 * np.arange(0, 10, 2))
    assert "r" not in a and "bhat" not in a
    other = loop_arrays(p, loop="other")
    assert other["k"].tolist() == [99] and other["y"].tolist() == [9.0]
