"""Every channel schema we emit passes the viewers' own rules (issue 21; tests/viewer_rules.py is
a port of Lichtblick's parseJsonSchema.ts): the logs `simulate` writes for every experiment here,
an `up` run's log (tests/test_topics.py) and the live bridge's channels (tests/test_foxglove.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import viewer_rules
from conftest import EXPERIMENTS
from mcap.reader import make_reader

from services.core.experiment import load
from services.core.topics import TOPICS, json_schema
from services.offline.simulate import simulate_to_mcap

MAX_TICKS = 20_000  # mrac_c31 runs 200,000 ticks at 10 kHz: its first 2 s carry every channel


def channel_schemas(path: Path) -> dict[str, bytes]:
    """topic -> schema bytes of every JSON channel of an MCAP file."""
    with path.open("rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None
    return {c.topic: s.schemas[c.schema_id].data for c in s.channels.values()
            if c.message_encoding == "json"}


def test_the_rules_refuse_what_the_viewer_refuses() -> None:
    """The port throws where parseJsonSchema.ts throws (so the tests below can fail)."""
    bad = [{"type": "object", "properties": {"y": {"type": ["number", "null"]}}},
           {"type": "object", "properties": {"y": {"type": "null"}}},
           {"type": "object", "properties": {"y": {}}},
           {"type": "object", "properties": {"y": {"type": "array"}}},
           {"type": "object", "properties": {"y": {"type": "array", "items": {"type": "array"}}}},
           {"type": "object", "properties": {"y": {"oneOf": [{"const": "a"}]}}},
           {"type": "object", "properties": {"o": {"type": "object", "properties": {
               "z": {"type": ["integer", "null"]}}}}},
           {"type": ["object", "null"], "properties": {}}]
    for schema in bad:
        with pytest.raises(viewer_rules.Refused):
            viewer_rules.check(schema)
    viewer_rules.check({"type": "object", "properties": {
        "a": {"type": "number"}, "b": {"type": "integer", "minimum": 0}, "c": {"type": "string"},
        "d": {"type": "boolean"}, "e": {"type": "array", "items": {"type": "number"}},
        "f": {"type": "object", "properties": {"g": {"type": "string"}}},
        "h": {"oneOf": [{"title": "A", "const": 1}, {"title": "B", "const": 2}]}}})


def test_every_declared_topic_and_odd_first_messages_pass() -> None:
    """Each topic's schema from its declaration, and undeclared fields of every shape a first
    message can bring (nil, empty and mixed lists, nested maps) on an undeclared key."""
    for t in TOPICS:
        viewer_rules.check(json_schema(t.key.replace("*", "x"), {}))
    odd = {"k": 1, "t": None, "n": None, "e": [], "m": [1, "a"], "l": [[1.0]], "f": [1, 2.5],
           "s": ["a"], "o": {"x": 1}, "lo": [{"x": 1}], "b": b"\x00", "x": float("nan")}
    sch = json_schema("some/thing", odd)
    viewer_rules.check(sch)
    assert sch["properties"]["f"] == {"type": "array", "items": {"type": "number"}}
    assert sch["properties"]["x"] == {"type": "number"}
    assert not {"n", "e", "m", "l"} & set(sch["properties"])  # no viewer type for them


@pytest.mark.parametrize("path", sorted(EXPERIMENTS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_simulate_log_opens_in_the_viewer(path: Path, tmp_path: Path) -> None:
    exp = load(path)
    if exp.ticks > MAX_TICKS:
        exp = load(path, {"loop.duration": MAX_TICKS * exp.ts})
    out = tmp_path / "run.mcap"
    simulate_to_mcap(exp, out)
    chans = channel_schemas(out)
    assert len(chans) >= 7, sorted(chans)  # y, u, applied, truth, r, a state, run/status
    assert viewer_rules.refusals(chans) == {}
    for data in chans.values():  # and no number may be null-typed anywhere
        assert '"null"' not in json.dumps(json.loads(data))
