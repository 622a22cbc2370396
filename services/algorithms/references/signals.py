"""Reference signals: pure functions of time, summed from components.

Components (``[[reference.signal]]`` tables, summed):

- ``step``: ``initial`` before ``t0``, ``final`` from ``t0`` on
- ``square``: ``high`` for the first ``duty`` fraction of each ``period`` from ``t0``, else ``low``
- ``sine``: ``offset + amplitude sin(2π frequency (t - t0))`` (frequency in Hz)
- ``random``: uniform in ``[low, high]``, a new value every ``hold`` seconds, seeded
- ``constant``: ``value``

The reference does not depend on the plant, so its service may publish ahead of the loop and a
precompensator can read ``r_{k+m}``. Random values are counter-based (segment index + seed), so
any tick can be evaluated in any order with the same result.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

DEFAULT_WINDOW = 20  # ticks the reference service publishes ahead (a precompensator's m <= it)
_EPS = 1e-9  # keeps edges that fall on a tick from flickering with float rounding of k*ts

SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    "step": {"t0": ("nonneg", 0.0), "initial": ("number", 0.0), "final": ("number", 1.0)},
    "square": {"low": ("number", 0.0), "high": ("number", 1.0), "period": ("positive", None),
               "t0": ("nonneg", 0.0), "duty": ("fraction", 0.5)},
    "sine": {"offset": ("number", 0.0), "amplitude": ("number", 1.0),
             "frequency": ("positive", None), "t0": ("number", 0.0)},
    "random": {"low": ("number", 0.0), "high": ("number", 1.0), "hold": ("positive", None),
               "seed": ("int", 0)},
    "constant": {"value": ("number", None)},
}

_FORMS = {"number": "a finite number", "positive": "a positive number",
          "nonneg": "a non-negative number", "fraction": "a number in (0, 1)",
          "int": "an integer"}


def _ok(kind: str, v: Any) -> bool:
    if isinstance(v, bool):
        return False
    if kind == "int":
        return isinstance(v, int)
    if not (isinstance(v, int | float) and math.isfinite(v)):
        return False
    return {"positive": v > 0, "nonneg": v >= 0, "fraction": 0 < v < 1}.get(kind, True)


def validate_components(comps: list[dict[str, Any]] | None) -> list[dict[str, Any]]:
    """Check and fill defaults; raises ValueError('[i].field: expected ..., got ...')."""
    if not isinstance(comps, list) or not comps:
        raise ValueError(": expected a non-empty array of signal tables")
    out = []
    for i, c in enumerate(comps):
        if not isinstance(c, dict):
            raise ValueError(f"[{i}]: expected a table, got {c!r}")
        kind = c.get("kind")
        if kind not in SCHEMA:
            raise ValueError(f"[{i}].kind: expected one of {sorted(SCHEMA)}, got {kind!r}")
        schema = SCHEMA[kind]
        unknown = set(c) - set(schema) - {"kind"}
        if unknown:
            raise ValueError(f"[{i}]: unknown field(s) {sorted(unknown)} for kind {kind!r}; "
                             f"known: {sorted(schema)}")
        filled: dict[str, Any] = {"kind": kind}
        for name, (form, default) in schema.items():
            v = c.get(name, default)
            if v is None or not _ok(form, v):
                raise ValueError(f"[{i}].{name}: expected {_FORMS[form]}, got {v!r}")
            filled[name] = v
        if kind == "random" and filled["low"] > filled["high"]:  # the draw would raise at run time
            raise ValueError(f"[{i}].high: expected at least low ({filled['low']!r}), "
                             f"got {filled['high']!r}")
        out.append(filled)
    return out


def _component(c: dict[str, Any], t: float) -> float:
    kind = c["kind"]
    if kind == "constant":
        return float(c["value"])
    if kind == "step":
        return float(c["final"] if t >= c["t0"] - _EPS else c["initial"])
    if kind == "square":
        if t < c["t0"] - _EPS:
            return float(c["low"])
        phase = (t - c["t0"]) / c["period"] + _EPS
        return float(c["high"] if phase - math.floor(phase) < c["duty"] else c["low"])
    if kind == "sine":
        return c["offset"] + c["amplitude"] * math.sin(2.0 * math.pi * c["frequency"] * (t - c["t0"]))
    if kind == "random":
        seg = math.floor(t / c["hold"] + _EPS)
        return float(np.random.default_rng([c["seed"], seg]).uniform(c["low"], c["high"]))
    raise ValueError(f"unknown signal kind {kind!r}")


def value(comps: list[dict[str, Any]], t: float) -> float:
    """The reference at time t: the sum of its components (validated ones, see validate_components)."""
    return sum(_component(c, t) for c in comps)


class Reference:
    """A reference with scheduled changes; ``at(k)`` is a pure function of the tick."""

    def __init__(self, comps: list[dict[str, Any]], ts: float,
                 events: list[tuple[int, list[dict[str, Any]]]] = ()) -> None:
        self.ts = ts
        self._segments = [(0, validate_components(comps))]
        for k, sig in sorted(events, key=lambda e: e[0]):
            self._segments.append((k, validate_components(sig)))

    def replace_from(self, k: int, comps: list[dict[str, Any]]) -> None:
        """A run-time change: from tick k on, the reference is ``comps``."""
        comps = validate_components(comps)
        self._segments = [s for s in self._segments if s[0] < k] + [(k, comps)]

    def components_at(self, k: int) -> list[dict[str, Any]]:
        current = self._segments[0][1]
        for start, comps in self._segments:
            if start <= k:
                current = comps
        return current

    def at(self, k: int) -> float:
        return value(self.components_at(k), k * self.ts)

    def series(self, n: int) -> np.ndarray:
        """``[at(k) for k in range(n)]`` to the last bit, without a Python call per tick for
        every kind but the sine (``math.sin``, as ``at``: numpy's sin may differ in the last bit)."""
        out = np.empty(n)
        bounds = [min(max(start, 0), n) for start, _ in self._segments[1:]] + [n]
        lo = 0
        for (_, comps), hi in zip(self._segments, bounds, strict=True):
            if hi > lo:
                k = np.arange(lo, hi)
                t = k * self.ts
                acc = np.zeros(hi - lo)  # sum() starts from 0: the same additions, in order
                for c in comps:
                    acc = acc + _component_series(c, t)
                out[lo:hi] = acc
            lo = max(lo, hi)
        return out


def _component_series(c: dict[str, Any], t: np.ndarray) -> np.ndarray:
    """``_component`` over an array of times, the same IEEE operations element by element."""
    kind = c["kind"]
    if kind == "constant":
        return np.full(t.shape, float(c["value"]))
    if kind == "step":
        return np.where(t >= c["t0"] - _EPS, float(c["final"]), float(c["initial"]))
    if kind == "square":
        phase = (t - c["t0"]) / c["period"] + _EPS
        on = np.where(phase - np.floor(phase) < c["duty"], float(c["high"]), float(c["low"]))
        return np.where(t < c["t0"] - _EPS, float(c["low"]), on)
    if kind == "random":
        seg = np.floor(t / c["hold"] + _EPS)
        out = np.empty(t.shape)
        for s in np.unique(seg):  # one draw a segment, as ``_component`` draws it
            out[seg == s] = float(np.random.default_rng([c["seed"], int(s)]).uniform(c["low"], c["high"]))
        return out
    return np.array([_component(c, float(x)) for x in t])
