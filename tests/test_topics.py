"""One definition per topic (services/core/topics.py) and per algorithm (registry ``fields``):
the docs table, the payloads, the MCAP schemas and the config replies an outside client reads."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import jsonschema
import msgpack
import pytest
import viewer_rules
from conftest import EXPERIMENTS, adaptlab, client_session, spawn, wait_past_tick
from mcap.reader import make_reader

from services.algorithms import registry
from services.core import messages
from services.core.experiment import load, publishers
from services.core.topics import BY_KEY, Field, topic_of
from services.offline import topics_doc
from services.offline.simulate import simulate_to_mcap
from services.offline.summary import summarize

LAGRANGE = {"plant_num": [0.1175], "plant_den": [1.0, -0.8825], "plant_delay": 5,
            "desired_num": [0.1106], "desired_den": [1.0, -0.7788], "desired_delay": 5,
            "omega": [0.0, 5.0265, 10.0531]}
PARAMS = {"lagrange": LAGRANGE, "afrc": LAGRANGE, "pi": {"ki": 0.5}}


def test_the_docs_tables_are_the_code() -> None:
    text = topics_doc.DOC.read_text()
    assert topics_doc.render(text) == text, "run: python -m services.offline.topics_doc"


def _of_kind(v: object, kind: str) -> bool:
    """Whether ``v`` is a value of a declared kind (services/core/topics.py)."""
    if kind == "bool":
        return isinstance(v, bool)
    if isinstance(v, bool):
        return False
    return isinstance(v, {"int": int, "num": int | float, "str": str}[kind])


def _assert_publishes(out: dict[str, object], declared: tuple[Field, ...], what: str) -> None:
    """``out`` has exactly the ``declared`` fields, each a value of its kind."""
    assert set(out) == {f.name for f in declared}, what
    wrong = {f.name: (f.kind, type(out[f.name]).__name__) for f in declared
             if not _of_kind(out[f.name], f.kind)}
    assert not wrong, (what, wrong)


@pytest.mark.parametrize("entry", list(registry.CONTROLLERS), ids=lambda e: "/".join(e))
def test_every_controller_publishes_what_it_declares(entry: tuple[str, str]) -> None:
    """step and standby_step both publish exactly the declared fields (the state topic's own that
    an algorithm computes, then its own), each of its declared kind."""
    e = registry.CONTROLLERS[entry]
    c = e.build(0.25, PARAMS.get(entry[0], {}))
    st = c.initial_state()
    own = tuple(f for f in BY_KEY["controller/*/state"].fields
                if f.name not in ("k", "t", "active", "rf_used"))
    bands = len(PARAMS.get(entry[0], {}).get("omega", []))
    for active in (True, False):  # standby publishes the same fields
        s2, out = (c.step if active else c.standby_step)(st, 1.0, 0.25)
        _assert_publishes(out, own + e.fields_of(bands), f"{entry} active={active}")
        _, out = (c.step if active else c.standby_step)(s2, 0.5, 0.75)  # a later step too
        _assert_publishes(out, own + e.fields_of(bands), f"{entry} active={active}, 2nd step")
    if any("{k}" in f.name for f in e.fields):
        assert e.bands_in(out) == bands


@pytest.mark.parametrize("entry", list(registry.CONTROLLERS), ids=lambda e: "/".join(e))
def test_every_controller_has_the_whole_shape(entry: tuple[str, str]) -> None:
    """Every hook of shapes.Controller is there (nothing is probed with hasattr), static_gain too:
    a number, nan for a controller with no fixed DC gain (an adaptive one)."""
    import math

    from services.algorithms.shapes import Controller

    c = registry.CONTROLLERS[entry].build(0.25, PARAMS.get(entry[0], {}))
    hooks = {n for n in vars(Controller) if not n.startswith("_")} - {"algorithm"}
    assert hooks >= {"step", "standby_step", "adopt", "static_gain", "params", "with_params"}
    assert all(callable(getattr(c, n, None)) for n in hooks), hooks
    gc = c.static_gain()
    assert isinstance(gc, float)
    if entry[0] in ("mrac", "afrc", "open"):
        assert math.isnan(gc)
    if entry[0] == "p":
        assert gc == c.kp


def test_params_has_one_body() -> None:
    """params() is written once (shapes.Params); an algorithm only says what is no parameter
    (NOT_PARAMS) and whether its values are the file's plain ones (PLAIN_PARAMS)."""
    import ast

    import services.algorithms as algorithms

    root = Path(algorithms.__file__).parent
    found = [f"{path.relative_to(root)}:{node.lineno} {node.name}"
             for path in sorted(root.rglob("*.py")) if path.name != "shapes.py"
             for node in ast.walk(ast.parse(path.read_text()))
             if isinstance(node, ast.FunctionDef) and node.name == "params"]
    assert not found, found


@pytest.mark.parametrize("arith", list(registry.PRECOMPS))
def test_every_precompensator_publishes_what_it_declares(arith: str) -> None:
    e = registry.PRECOMPS[arith]
    p = e.build(0.05, {})
    own = tuple(f for f in BY_KEY["precomp/*/state"].fields if f.name not in ("k", "t"))
    st, out = p.step(p.initial_state(), 1.0, 0.5)
    _assert_publishes(out, own + e.fields_of(), arith)
    _, out = p.step(st, 2.0, 0.25)
    _assert_publishes(out, own + e.fields_of(), f"{arith}, 2nd step")


@pytest.mark.parametrize("model", list(registry.PLANTS))
def test_every_plant_tells_the_truth_it_declares(model: str) -> None:
    e = registry.PLANTS[model]
    p = e.build(0.25, {})
    _assert_publishes(p.truth(p.initial_state()), e.fields_of(), model)


def test_the_payload_builders_match_the_closed_topics() -> None:
    built = {"plant/y": messages.y_msg(3, 0.03, 1.0, "mrac", 0),
             "controller/*/u": messages.u_msg(3, 0.03, 1.0, "mrac", 0),
             "plant/applied": messages.applied_msg(3, 0.03, 1.0, "mrac"),
             "plant/clock": messages.clock_msg(10, 0.1, 10),
             "reference/r": messages.r_msg(3, 0.03, 1.0),
             "precomp/*/rf": messages.rf_msg(3, 0.03, 1.0)}
    for key, msg in built.items():
        t = BY_KEY[key]
        assert set(msg) == {f.name for f in t.fields + t.optional}, key


def test_mcap_schemas_list_required_fields_and_type_numbers_once(tmp_path: Path) -> None:
    """Read with the mcap reader (not ours): every channel's schema names its required fields,
    every message has them, and a number is typed "number" alone (the viewers refuse a type list
    such as ["number", "null"]; a non-finite value is written as null all the same)."""
    out = tmp_path / "s.mcap"
    simulate_to_mcap(load(EXPERIMENTS / "mrac_demo.toml", {"loop.duration": 2.0}), out)
    seen = set()
    with out.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            sch = json.loads(schema.data)
            rest = channel.topic.split("/", 2)[2]
            t = topic_of(rest)
            assert t is not None, channel.topic
            own = [fd.name for fd in t.fields]  # then, on an open topic, the algorithm's (below)
            assert sch["required"][:len(own)] == own and (t.open or sch["required"] == own)
            msg = json.loads(message.data)
            assert set(sch["required"]) <= set(msg), channel.topic
            for name, prop in sch["properties"].items():
                if name in msg and isinstance(msg[name], float):
                    assert prop["type"] == "number", (channel.topic, name)
            seen.add(t.key)
    assert {"plant/y", "controller/*/u", "reference/r", "controller/*/state", "run/status"} <= seen


@pytest.mark.parametrize(("name", "duration"), [
    ("mrac_demo", 2.0), ("mrac_c31", 0.05), ("lagrange_2_3_5", 2.0), ("afrc_pt326_throttle", 4.0),
    ("precomp_sim", 2.0), ("precomp_hc11", 2.0), ("pt326_static_gain", 2.0)])
def test_mcap_schemas_require_the_algorithms_fields(tmp_path: Path, name: str, duration: float) -> None:
    """A `simulate` log: the channel of each key an algorithm of the experiment publishes on
    requires the topic's fields and the algorithm's declared ones, typed as declared; every
    message validates against its channel's schema (the jsonschema package, not our code)."""
    exp = load(EXPERIMENTS / f"{name}.toml", {"loop.duration": duration})
    out = tmp_path / f"{name}.mcap"
    simulate_to_mcap(exp, out)
    pubs = publishers(exp)
    assert pubs  # the experiment's algorithms are all registered
    checked: set[str] = set()
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    n = 0
    with out.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            sch = json.loads(schema.data)
            if schema.id not in validators:
                jsonschema.Draft202012Validator.check_schema(sch)
                validators[schema.id] = jsonschema.Draft202012Validator(sch)
            msg = json.loads(message.data)
            validators[schema.id].validate(msg)  # raises with the field and the message
            n += 1
            entry = pubs.get(channel.topic)
            if entry is None or channel.topic in checked:
                continue
            checked.add(channel.topic)
            t = topic_of(channel.topic.split("/", 2)[2])
            assert t is not None
            declared = entry.fields_of(entry.bands_in(msg))
            assert sch["required"] == [fd.name for fd in t.fields + declared], channel.topic
            for fd in declared:
                want = {"int": "integer", "num": "number", "str": "string"}[fd.kind]
                assert sch["properties"][fd.name]["type"] == want, (channel.topic, fd.name)
                assert sch["properties"][fd.name]["description"] == fd.doc
    assert n > 0
    assert checked == set(pubs), set(pubs) - checked  # every controller, precompensator, the plant


def test_an_unknown_publisher_keeps_the_guessed_schema() -> None:
    """A state key of a controller the writer was not told about: its open fields come from the
    first message, none of them required (the logger only requires what it knows)."""
    from services.logger.mcap_io import schema_of

    first = {"k": 0, "t": 0.0, "u": 1.0, "active": 1, "rf_used": 0, "theta1": 0.5, "clamps": 0}
    _, guessed = schema_of("adaptlab/l/controller/x/state", first)
    sch = json.loads(guessed)
    assert sch["required"] == ["k", "t", "u", "active", "rf_used"]
    assert sch["properties"]["clamps"] == {"type": "integer"}
    _, known = schema_of("adaptlab/l/controller/x/state", first, registry.CONTROLLERS[("mrac", "float64")])
    assert json.loads(known)["required"] == sch["required"] + ["theta1", "theta2", "ym", "e", "clamps"]


@pytest.mark.bus
def test_config_replies_keep_types_and_round_trip(tmp_path: Path, short_exp, router: str) -> None:
    """`get --json` gives numbers as numbers; every parameter read (msgpack) can be written back
    as read; a wildcard get answers once per service on its own key; errors are msgpack maps."""
    exp_path = short_exp(loop={"duration": 600.0, "timing": "realtime"})
    up = spawn("up", str(exp_path), "--router", router, "--out", str(tmp_path / "cfg.mcap"),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    key = "adaptlab/mrac/controller/mrac/config"
    try:
        with client_session(router) as s:  # the plant runs: it and all it waited for answer
            wait_past_tick(s, "adaptlab/mrac", 0, 60)
        got = json.loads(adaptlab("get", "mrac", "controller/mrac", "-e", router, "--json").stdout)
        params = got[key]
        assert isinstance(params["gamma"], float) and isinstance(params["ts"], float)
        assert params["theta1_bounds"] == [None, None]  # unbounded, as nil
        every = json.loads(adaptlab("get", "mrac", "*", "-e", router, "--json").stdout)
        assert {"adaptlab/mrac/plant/config", "adaptlab/mrac/reference/config"} <= set(every)
        assert every["adaptlab/mrac/plant/config"]["b"] == 1.01
        with client_session(router) as s:
            (r,) = list(s.get(key, timeout=5.0))
            raw = msgpack.unpackb(r.ok.payload.to_bytes())
            tunable = {k: v for k, v in raw.items() if k != "ts"}  # ts is set at start only
            (back,) = list(s.get(key, payload=msgpack.packb(tunable), timeout=5.0))  # as read
            assert back.ok is not None, back.err and msgpack.unpackb(back.err.payload.to_bytes())
            assert msgpack.unpackb(back.ok.payload.to_bytes())["params"] == raw
            (ts,) = list(s.get(key, payload=msgpack.packb({"ts": raw["ts"]}), timeout=5.0))
            assert ts.err is not None and b"cannot change while running" in ts.err.payload.to_bytes()
            (bad,) = list(s.get("adaptlab/mrac/plant/config", payload=msgpack.packb({"b": "x"}),
                                timeout=5.0))
        assert bad.err is not None and str(bad.err.encoding).startswith("application/msgpack")
        err = msgpack.unpackb(bad.err.payload.to_bytes())
        assert err["key"] == "adaptlab/mrac/plant/config" and "b" in err["error"]
    finally:
        up.send_signal(signal.SIGINT)
        up.communicate(timeout=60)


def _span_s(path: Path) -> tuple[float, float]:
    """(message_end - message_start, publish span) in s, read with the mcap package's reader."""
    with path.open("rb") as f:
        reader = make_reader(f)
        st = reader.get_summary().statistics
        pubs = [m.publish_time for _, _, m in reader.iter_messages()]
    return (st.message_end_time - st.message_start_time) / 1e9, (max(pubs) - min(pubs)) / 1e9


def test_a_simulate_file_spans_the_run_in_a_viewer(tmp_path: Path) -> None:
    """log_time is the loop's time: a 20 s run spans 20 s (it ran in milliseconds)."""
    exp = load(EXPERIMENTS / "mrac_demo.toml", {"loop.duration": 20.0})
    out = tmp_path / "sim.mcap"
    simulate_to_mcap(exp, out)
    span, _ = _span_s(out)
    assert span == pytest.approx(exp.duration, abs=1e-6)  # t = 0 .. the final status at t = 20 s


@pytest.mark.bus
def test_a_lockstep_log_spans_the_run_and_keeps_the_wall_clock(tmp_path: Path) -> None:
    """In lockstep log_time is the loop's time: it spans the loop's 20 s (plus the reference's
    look-ahead) and puts tick k at k ts after tick 0, however fast the loop ran; publish_time is
    the wall clock: every message's lies within the `up` call. (How fast lockstep runs is
    bench/loop_rate.py's, docs/benchmarks.md.)"""
    exp = load(EXPERIMENTS / "mrac_demo.toml", {"loop.duration": 20.0})
    out = tmp_path / "ls.mcap"
    before = time.time_ns()
    adaptlab("up", str(EXPERIMENTS / "mrac_demo.toml"), "--set", "loop.duration=20.0", "--port", "0",
             "--out", str(out))
    after = time.time_ns()
    span, _ = _span_s(out)
    ahead = 40 * exp.ts  # the reference publishes up to window + every ticks ahead
    assert exp.duration - exp.ts <= span <= exp.duration + ahead
    with out.open("rb") as f:
        msgs = [(c.topic, m.log_time, m.publish_time, json.loads(m.data))
                for _, c, m in make_reader(f).iter_messages()]
    assert all(before <= pub <= after for _, _, pub, _ in msgs)  # the wall clock of the run
    y_log = {d["k"]: log for topic, log, _, d in msgs if topic == "adaptlab/mrac/plant/y"}
    assert sorted(y_log) == list(range(exp.ticks))
    assert all(y_log[k] - y_log[0] == round(k * exp.ts * 1e9) for k in y_log)  # the loop's time
    # and the summary counts the run's ticks and steps, not the reference's look-ahead
    sim = tmp_path / "sim.mcap"
    simulate_to_mcap(exp, sim)
    bus_s, sim_s = summarize(out), summarize(sim)
    assert bus_s["n_ticks"] == sim_s["n_ticks"] == exp.ticks
    assert len(bus_s["steps"]) == len(sim_s["steps"]) and bus_s["iae"] == sim_s["iae"]
    # and every channel of the bus run's log passes the viewers' rules (tests/viewer_rules.py)
    from test_viewer_schemas import channel_schemas
    chans = channel_schemas(out)
    assert len(chans) >= 7 and viewer_rules.refusals(chans) == {}


def test_schemas_name_the_fields_that_come_later() -> None:
    """A channel's schema is written from its first message: run/status must still declare what
    the plant's final status carries in realtime (its pacer's figures), and rejects/* type the
    `<key>:<reason>` counts that appear later as integers."""
    from services.core.clock import Pacer
    from services.core.topics import json_schema

    pacer = Pacer(period=0.001, timer="sleep")
    for _ in range(3):
        pacer.wait()
    done = {"state": "done", "k": 3, "service": "plant", "ticks": 3, "late": 0, "rejected": 0,
            "saturated": 0, "wall_s": 0.01, "rate_hz": 300.0, **pacer.stats()}
    sch = json_schema("run/status", {"state": "running", "k": 0, "service": "plant"})
    kinds = {"integer": int, "number": float, "string": str}
    for name, v in done.items():
        assert name in sch["properties"], name
        t = sch["properties"][name]["type"]
        assert isinstance(v, kinds[t]), (name, v, t)
    rej = json_schema("rejects/plant", {"k": 1, "t": 0.01, "adaptlab/l/controller/*/u:stale_tick": 2})
    assert rej["additionalProperties"] == {"type": "integer"}
    assert rej["required"] == ["k", "t"]


def test_only_what_a_tick_waits_on_is_express(monkeypatch: pytest.MonkeyPatch) -> None:
    """y, u, rf, clock and the logger's receipts go out at once; what only the logger reads, or
    a service reads ahead (r) or at a handover (state), may share a batch (docs/topics.md)."""
    from services.core import bus

    root = "adaptlab/mrac"
    at_once = ["plant/y", "controller/a/u", "plant/clock", "precomp/pc/rf", "logger/written"]
    batched = ["plant/applied", "plant/truth", "plant/timing", "reference/r", "controller/a/state",
               "precomp/pc/state", "run/status", "rejects/plant"]
    monkeypatch.delenv(bus.EXPRESS_ALL_ENV, raising=False)
    assert [k for k in at_once if not bus.express(f"{root}/{k}")] == []
    assert [k for k in batched if bus.express(f"{root}/{k}")] == []
    assert bus.express("bench/ping") and bus.express(f"{root}/not/a/topic")
    monkeypatch.setenv(bus.EXPRESS_ALL_ENV, "1")
    assert all(bus.express(f"{root}/{k}") for k in batched)
