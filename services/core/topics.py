"""Every topic's fields, declared once: the codec's checks, the MCAP schemas and the table of
docs/topics.md all come from here (tests/test_topics.py keeps the doc and the payloads in step).

A topic is a key under ``adaptlab/<loop>/`` (``*`` stands for a controller's or precompensator's
name). ``fields`` are required; ``optional`` may be present; an ``open`` topic also carries fields
that depend on the algorithm (a controller's internals, a plant's true parameters), which the
algorithms declare themselves (``FIELDS`` beside each algorithm, exposed by
services/algorithms/registry.py): given them (the logger knows which algorithm publishes on a
key), ``json_schema`` lists those as required too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from services.algorithms.shapes import Field  # its kinds: "int", "num", "str", "bool"


@dataclass(frozen=True)
class Topic:
    key: str  # relative to adaptlab/<loop>/
    publisher: str
    fields: tuple[Field, ...]
    when: str
    optional: tuple[Field, ...] = ()
    open: str = ""  # what else it carries, when it is open to algorithm-specific fields
    extra: str = ""  # the kind of every field it may carry besides the declared ones (rejects/*)
    # sent at once (Zenoh express) only where a service waits on it within a tick; the rest may
    # share a batch: a tenth less CPU per tick, 9 % more cycles/s (docs/benchmarks.md, "Express or batched")
    express: bool = False

    def kinds(self, optional: bool = False) -> dict[str, str]:
        """name -> kind of the required (or the optional) fields, as ``codec.decode`` takes them."""
        return {f.name: f.kind for f in (self.optional if optional else self.fields)}


K = Field("k", "int", "tick, 0-based")
# the realtime pacer's figures (plant/timing, and the plant's final run/status)
TIMING = (Field("overruns", "int"), Field("skipped", "int"),
          *(Field(f"{w}_{p}_us", "num", "µs") for w in ("lateness", "jitter") for p in ("p50", "p99", "max")))
T = Field("t", "num", "s, k·ts (virtual time in lockstep)")

TOPICS: tuple[Topic, ...] = (
    Topic("plant/y", "plant", (K, T, Field("y", "num", "V, measured (noise included)")),
          "every tick, first", express=True,
          optional=(Field("owner", "str", "the controller whose u_k will be applied; empty: none"),
                    Field("epoch", "int", "incremented at every handover"))),
    Topic("controller/*/u", "controller <name>, while it owns the actuator",
          (K, T, Field("u", "num", "V"), Field("controller", "str", "its name"),
           Field("epoch", "int", "the epoch of the y_k it answers")), "once per y_k", express=True),
    Topic("plant/applied", "plant",
          (K, T, Field("u", "num", "V actually applied over [k, k+1)"),
           Field("source", "str", "the owner it came from; empty: a fallback")), "every tick"),
    Topic("plant/truth", "plant", (K, T), "at tick 0 and whenever a value changes (hold it)",
          open="the model's true parameters (below)"),
    Topic("plant/clock", "plant", (K, T, Field("every", "int", "ticks between clock messages")),
          "every `every` ticks, before y_k: the reference paces itself on it", express=True),
    Topic("plant/timing", "plant (realtime)", (K, T),
          "every 0.5 s and at the end",
          optional=(*TIMING[:2], Field("late", "int"),
                    Field("rejected", "int"), Field("saturated", "int", "ticks the u_min/u_max limits cut u"),
                    *TIMING[2:])),
    Topic("reference/r", "reference", (K, T, Field("r", "num", "V")),
          "in bursts on each plant/clock, up to the window ahead of the plant"),
    Topic("controller/*/state", "controller <name>",
          (K, T, Field("u", "num", "V, its own u (applied only while it owns the actuator)"),
           Field("active", "int", "1 while it owns the actuator, 0 in standby"),
           Field("rf_used", "int", "1 when the set-point was a precompensator's rf_k")),
          "once per step, before u", open="the algorithm's internals (below)"),
    Topic("precomp/*/rf", "precompensator <name>",
          (K, T, Field("rf", "num", "V, the set-point r_{k+m}/b̂ for the existing loop (eq. 4.7)")),
          "once per y_k it serves", express=True),
    Topic("precomp/*/state", "precompensator <name>", (K, T, Field("rf", "num", "V")),
          "once per rf", open="the algorithm's internals (below)"),
    Topic("run/status", "plant",
          (Field("state", "str", "running, switch, paused, done, stopped"), Field("k", "int"),
           Field("service", "str")),
          "start, every 0.5 s, at a switch, at the end",
          optional=(Field("ticks", "int"), Field("mode", "str", "lockstep or realtime"),
                    Field("ts", "num", "s"), Field("owner", "str", "switch: the new owner"),
                    Field("epoch", "int", "switch"), Field("why", "str", "switch, paused, a run going on"),
                    Field("from", "str", "switch: the previous owner; empty: none"),
                    Field("late", "int", "done"), Field("rejected", "int", "done"),
                    Field("saturated", "int", "done: ticks the actuator limits cut u"),
                    Field("wall_s", "num", "done"), Field("rate_hz", "num", "done"),
                    Field("log_waits", "int", "done: times lockstep waited for the logger to catch up"),
                    *(Field(f.name, f.kind, "done, realtime" + (f": {f.doc}" if f.doc else ""))
                      for f in TIMING))),
    Topic("run/supervisor", "`adaptlab up`", (Field("state", "str", "died, restart, not_restarted"),
                                              Field("service", "str", "as `up` names it"),
                                              Field("k", "int", "the plant's last tick seen")),
          "when a service `up` started dies, and when it is started again",
          optional=(Field("code", "int", "died: its exit code (-N: signal N)"),
                    Field("restart", "int", "restart: how many so far"),
                    Field("delay", "num", "restart: s waited before it"),
                    Field("why", "str", "not_restarted: its policy or the limit"))),
    Topic("logger/written", "logger", (Field("k", "int", "the last plant/applied tick it wrote"), T),
          "every 50 ticks of plant/applied written and at the run's last; not in the log itself "
          "(a lockstep plant keeps at most 400 ticks ahead of it, docs/reliability.md)", express=True),
    Topic("rejects/*", "each service", (K, T),
          "the plant's every 0.5 s (a heartbeat: `k`, `t` alone while it rejected nothing), the others' "
          "while new ones come (at most every 2 s); each service's once at the end with its totals. "
          "`summary` does not list a rejects topic that counts nothing",
          open="one int per `<key>:<reason>` counted", extra="int"),
    # what each service applies now (core/runtime.ConfigEndpoint): the bridge pushes it to viewers
    *(Topic(f"{svc}/params", name,
            (Field("service", "str", "whose parameters: plant, controller/<name>, ..."),),
            "at its first tick (a start or a restart) and whenever the loop applies a change (a set, "
            "an event, a handover)",
            optional=(Field("k", "int", "the tick it took effect; absent: at start"),),
            open="every parameter, as `get` returns it")
      for svc, name in (("plant", "plant"), ("reference", "reference"),
                        ("controller/*", "controller <name>"), ("precomp/*", "precompensator <name>"))),
)

BY_KEY = {t.key: t for t in TOPICS}


def topic_of(rest: str) -> Topic | None:
    """The definition of key ``adaptlab/<loop>/<rest>`` (names match ``*`` segments)."""
    if rest in BY_KEY:
        return BY_KEY[rest]
    parts = rest.split("/")
    for t in TOPICS:
        tp = t.key.split("/")
        if t.key == "rejects/*" and parts[0] == "rejects":
            return t
        if len(tp) == len(parts) and all(a in ("*", b) for a, b in zip(tp, parts, strict=True)):
            return t
    return None


_JSON = {"int": "integer", "num": "number", "str": "string", "bool": "boolean"}


def json_schema(rest: str, first: dict[str, Any], declared: tuple[Field, ...] = ()) -> dict[str, Any]:
    """The MCAP and live-bridge channel schema of a key: its declared fields (``required`` ones
    listed), for an open topic the fields ``declared`` by the algorithm that publishes on it
    (required as well), and the other fields of its first message (typed as they come: an unknown
    algorithm's, an undeclared key's).

    Shaped for the viewers' parser (Lichtblick ``packages/mcap-support/src/parseJsonSchema.ts``,
    the same in Foxglove): root ``"type": "object"`` and every property ONE type string
    (boolean, string, number, integer, object, or array of one of those); a type list such as
    ``["number", "null"]`` or ``"null"`` makes it refuse the whole channel. So a number is
    ``"number"`` although non-finite values go out as JSON null (a viewer shows a gap there), and
    a first-message field whose type the parser has no word for (nil, a list of lists or of mixed
    kinds) is left out of the schema (the message still carries it)."""
    t = topic_of(rest)
    props: dict[str, Any] = {}
    own = (t.fields + t.optional) if t is not None else ()
    for f in own + declared:
        props[f.name] = _prop(f.kind, f.doc)
    required = list(dict.fromkeys(f.name for f in (t.fields if t is not None else ()) + declared))
    for name, v in first.items():
        if str(name) not in props:
            p = _prop(t.extra, "") if t is not None and t.extra else _prop_of(v)
            if p is not None:
                props[str(name)] = p
    out = {"type": "object", "properties": props, "required": required,
           "description": (f"adaptlab {t.key}: published by {t.publisher}, {t.when}"
                           if t else "adaptlab message") + "; non-finite numbers are null"}
    if t is not None and t.extra:  # fields named at run time (rejects/*: one per key and reason)
        out["additionalProperties"] = _prop(t.extra, "")
    return out


def _prop(kind: str, doc: str) -> dict[str, Any]:
    p: dict[str, Any] = {"type": _JSON.get(kind, kind)}
    if doc:
        p["description"] = doc
    return p


def _scalar_kind(v: Any) -> str | None:
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, int):
        return "int"
    if isinstance(v, float):
        return "num"
    if isinstance(v, str | bytes):
        return "str"
    return None


def _prop_of(v: Any) -> dict[str, Any] | None:
    """The schema of an undeclared field from its first value, or None when the viewers' parser
    has no type for it (nil, an empty list, a list of lists or of mixed kinds)."""
    kind = _scalar_kind(v)
    if kind is not None:
        return _prop(kind, "")
    if isinstance(v, dict):
        return {"type": "object"}  # its fields are not listed: the parser reads it as empty
    if isinstance(v, list | tuple) and v:
        if all(isinstance(x, dict) for x in v):
            return {"type": "array", "items": {"type": "object"}}
        kinds = {_scalar_kind(x) for x in v}
        if kinds == {"int", "num"}:
            kinds = {"num"}
        if len(kinds) == 1 and None not in kinds:
            return {"type": "array", "items": _prop(kinds.pop(), "")}
    return None


def markdown_table() -> str:
    """The table of docs/topics.md (between its topics:begin/end markers)."""
    rows = ["| key | publisher | fields | optional fields | when | express |",
            "| --- | --- | --- | --- | --- | --- |"]

    def fmt(fs: tuple[Field, ...]) -> str:
        return ", ".join(f"`{f.name}` {f.kind}" + (f" ({f.doc})" if f.doc else "") for f in fs)

    for t in TOPICS:
        opt = fmt(t.optional) + ("; " if t.optional and t.open else "") + (t.open if t.open else "")
        rows.append(f"| `{t.key}` | {t.publisher} | {fmt(t.fields)} | {opt or '-'} | {t.when} | "
                    f"{'yes' if t.express else 'no'} |")
    return "\n".join(rows)
