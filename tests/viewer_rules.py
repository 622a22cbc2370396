"""The viewers' rules for a JSON channel schema, in Python: what Lichtblick (and Foxglove, whose
code it forked) accepts before it decodes a ``json`` channel with a ``jsonschema`` schema.

A port (our own code) of lichtblick-suite/lichtblick
``packages/mcap-support/src/parseJsonSchema.ts`` (``addFieldsRecursive``, read at commit
66adecb99, 2026-12), which ``parseChannel`` calls for every such channel; where it throws, the
viewer refuses the channel and shows nothing of it. Its rules, in its order:

* a (nested) schema's ``type`` must be the string ``"object"``; ``properties`` may be absent;
* a property with a ``oneOf`` list is an enum only if every alternative has a numeric ``const``
  (anything else throws), and then its ``type`` is not looked at;
* otherwise the property's ``type`` is switched on as ONE value: ``boolean``; ``string`` (with no
  ``contentEncoding`` or ``base64``); ``number``; ``integer``; ``object`` (recursively);
  ``array``, whose ``items`` must be a map (the TS reads ``items.type`` unguarded: no items is a
  TypeError) whose type is ``boolean``, ``string`` (no contentEncoding), ``number``, ``integer``
  or ``object`` (recursively); anything else, a list like ``["number", "null"]``, ``"null"`` or
  no type at all, throws ``Unsupported type``.
"""

from __future__ import annotations

import json
from typing import Any

_SCALARS = ("boolean", "number", "integer")


class Refused(Exception):
    """The viewer would throw on this schema (and show nothing of the channel)."""


def _js(v: Any) -> str:
    return "undefined" if v is None else json.dumps(v)


def check(schema: Any, type_name: str = "root") -> None:
    """Raise ``Refused`` where parseJsonSchema.ts throws on ``schema``; return if it parses."""
    _object(schema, type_name, [])


def _object(schema: Any, type_name: str, path: list[str]) -> None:
    if not isinstance(schema, dict) or schema.get("type") != "object":
        got = schema.get("type") if isinstance(schema, dict) else schema
        raise Refused(f'Expected "type": "object" for schema {type_name}, got {_js(got)}')
    props = schema.get("properties") or {}
    if not isinstance(props, dict):
        raise Refused(f"{type_name}: properties is no map")
    for name, field in props.items():
        _field(name, field, type_name, path)


def _field(name: str, field: Any, type_name: str, path: list[str]) -> None:
    where = ".".join([*path, name])
    if not isinstance(field, dict):
        raise Refused(f"{where}: a property schema must be a map, got {_js(field)}")
    one_of = field.get("oneOf")
    if isinstance(one_of, list):
        if all(isinstance(a, dict) and _number(a.get("const")) for a in one_of):
            return
        raise Refused(f"Unsupported type for {where}: oneOf alternatives must have number values")
    kind = field.get("type")
    if kind in _SCALARS:
        return
    if kind == "string":
        if field.get("contentEncoding") not in (None, "base64"):
            raise Refused(f"Unsupported contentEncoding {_js(field['contentEncoding'])} in {where}")
        return
    if kind == "object":
        _object(field, f"{type_name}.{name}", [*path, name])
        return
    if kind == "array":
        items = field.get("items")
        if not isinstance(items, dict):  # the TS reads items.type of undefined: a TypeError
            raise Refused(f"{where}: array without an items schema")
        ik = items.get("type")
        if ik in _SCALARS:
            return
        if ik == "string":
            if items.get("contentEncoding") is not None:
                raise Refused(f"Unsupported contentEncoding for array item {where}")
            return
        if ik == "object":
            _object(items, f"{type_name}.{name}", [*path, name])
            return
        raise Refused(f"Unsupported type {_js(ik)} for array item {where}")
    raise Refused(f"Unsupported type {_js(kind)} for {where}")


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def refusals(channels: dict[str, bytes]) -> dict[str, str]:
    """topic -> the viewer's error, for each channel (topic -> schema bytes) it would refuse."""
    out = {}
    for topic, data in channels.items():
        try:
            check(json.loads(data))
        except (Refused, ValueError) as exc:
            out[topic] = str(exc)
    return out
