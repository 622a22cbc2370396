"""A logged run as arrays: topics by field, loops in a file, one loop's signals aligned on ticks.

The analysis view of an MCAP log (the file format itself is services/logger/mcap_io.py). Anyone
on the bus can publish a message the logger then keeps, so a message's tick is taken only if it
is one of the run's (``tick_problem``): an int, not a bool, not negative, not far beyond the run;
a tick that comes again is ignored (the first message of a tick is the one read).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from services.core.keys import MAX_TICK, Keys, run_tick_limit
from services.logger.mcap_io import read_mcap
from services.offline.metrics import forward_fill, loop_static_gain


def topic_arrays(
    messages: Iterable[Mapping[str, Any]], field: str, dtype: Any = float
) -> np.ndarray:
    """Column ``field`` of ``messages`` as an array.

    With a float dtype, missing fields, ``None`` (non-finite on disk) and non-numeric values
    become ``nan``; with ``dtype=object`` the raw values are returned (missing -> None).
    """
    if np.dtype(dtype) == np.dtype(object):
        return np.array([m.get(field) for m in messages], dtype=object)
    vals = []
    for m in messages:
        v = m.get(field)
        ok = isinstance(v, int | float) and not isinstance(v, bool)
        vals.append(_float(v) if ok else math.nan)
    return np.asarray(vals, dtype=dtype)


def split_key(key: str) -> tuple[str, str] | None:
    """``adaptlab/<loop>/<rest>`` -> (loop, rest); None for keys outside adaptlab."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != "adaptlab":
        return None
    return parts[1], parts[2]


# aligned-array name -> (topic suffix, field) of the loop's own topics; "*" matches one path
# segment (the name). What an algorithm adds comes from its registry declaration (``_declared``).
_LOOP_SOURCES: dict[str, tuple[str, str]] = {
    "y": ("plant/y", "y"),
    "u": ("controller/*/u", "u"),  # every controller's key, merged (``commanded_u``)
    "u_applied": ("plant/applied", "u"),
    "r": ("reference/r", "r"),
    "rf": ("precomp/*/state", "rf"),
}
# where each kind of algorithm publishes its declared fields, and the prefix a field takes when
# its bare name is already taken (a precompensator's e beside the controller's)
_DECLARED_IN = (("controller/*/state", "CONTROLLERS", "controller."),
                ("precomp/*/state", "PRECOMPS", "precomp."), ("plant/truth", "PLANTS", "truth."))


def _declared(log: dict[str, list[dict[str, Any]]], loop: str, controller: str | None,
              precomp: str | None) -> dict[str, tuple[str, str]]:
    """Aligned-array name -> (topic, field) for every field the registry declares (band
    templates written out for the bands the topic carries) that the log holds."""
    from services.algorithms import registry

    chosen: dict[str, tuple[str, str]] = {}
    for pattern, table, prefix in _DECLARED_IN:
        key = _pick_topic(log, loop, pattern, precomp if table == "PRECOMPS" else controller)
        if not key:
            continue
        present = set().union(*(m.keys() for m in log[key]))
        for entry in getattr(registry, table).values():
            bands = max((entry.bands_in(m) for m in log[key][:1]), default=0)
            for f in entry.fields_of(bands):
                if f.name in present and (key, f.name) not in chosen.values():
                    chosen[f.name if f.name not in chosen else prefix + f.name] = (key, f.name)
    return chosen


def _pick_topic(
    log: dict[str, list[dict[str, Any]]], loop: str, pattern: str, name: str | None
) -> str | None:
    head, _, tail = pattern.partition("/*/")
    if not tail:
        key = f"adaptlab/{loop}/{pattern}"
        return key if log.get(key) else None
    if name is not None:
        key = f"adaptlab/{loop}/{head}/{name}/{tail}"
        return key if log.get(key) else None
    for key, msgs in log.items():  # first such topic in the file
        s = split_key(key)
        if s and s[0] == loop and msgs:
            seg = s[1].split("/")
            if len(seg) == 3 and seg[0] == head and seg[2] == tail:
                return key
    return None


def loops(log: Mapping[str, Any]) -> list[str]:
    """Loop names present in a log, in first-seen order."""
    seen: dict[str, None] = {}
    for key in log:
        s = split_key(key)
        if s:
            seen.setdefault(s[0], None)
    return list(seen)


def run_ticks(log: Mapping[str, list[dict[str, Any]]], loop: str) -> int | None:
    """The ticks the plant said the run has (``ticks`` of its run/status), None if it never did."""
    got = [m.get("ticks") for m in log.get(f"adaptlab/{loop}/run/status", []) if m.get("service") == "plant"]
    good = [n for n in got if _is_int(n) and 0 < n <= MAX_TICK]
    return max(good) if good else None


def tick_limit(log: Mapping[str, list[dict[str, Any]]], loop: str) -> int:
    """The largest tick read as one of the run's (``keys.run_tick_limit`` of the ticks its plant
    said it has), ``MAX_TICK`` for a log without the plant's status."""
    n = run_ticks(log, loop)
    return MAX_TICK if n is None else run_tick_limit(n)


def tick_problem(k: Any, limit: int = MAX_TICK) -> str | None:
    """Why ``k`` is no tick of a run whose ticks end at ``limit`` (None: it is one)."""
    if not _is_int(k):
        return "not_an_int"  # a bool, a float, a string, absent
    if k < 0:
        return "negative_tick"
    if k > limit:
        return "beyond_run"
    return None


def _sources(log: dict[str, list[dict[str, Any]]], loop: str, controller: str | None,
             precomp: str | None) -> dict[str, tuple[str, str]]:
    """Where each of loop_arrays' outputs is read: (topic, field); the fixed ones first, then
    the fields the loop's algorithms declare."""
    chosen: dict[str, tuple[str, str]] = {}
    for out, (pattern, field) in _LOOP_SOURCES.items():
        name = precomp if pattern.startswith("precomp") else controller
        key = (Keys(loop).u() if out == "u"
               else _pick_topic(log, loop, pattern, name))
        if key and any(field in m for m in log[key]):
            chosen[out] = (key, field)
    chosen.update({n: src for n, src in _declared(log, loop, controller, precomp).items()
                   if n not in chosen})
    return chosen


def loop_arrays(
    path: str | Path | dict[str, list[dict[str, Any]]],
    loop: str | None = None,
    controller: str | None = None,
    precomp: str | None = None,
) -> dict[str, np.ndarray]:
    """Arrays aligned on the sorted union of ticks ``k`` of one loop.

    The ticks are the plant's (those of plant/y; the union of the other topics' only in a log
    without plant/y), each one the ``tick_problem`` rule accepts. Always returns ``k`` (int64)
    and ``t`` (float64, from plant/y, filled from other topics at ticks it lacks); plus, for
    whatever exists, ``y u u_applied r ym e theta1 theta2 bhat rf static_gain`` (float64, ``nan``
    where that topic has no message at a tick). Duplicate ticks: the first message wins (a
    plant's resend repeats it; a later forgery does not replace it). ``loop`` defaults to the
    first loop in the file; ``controller``/``precomp`` to the controller whose u is the last, else
    the first one found.
    """
    log = read_mcap(path) if not isinstance(path, dict) else path
    if loop is None:
        names = loops(log)
        if not names:
            return {"k": np.zeros(0, np.int64), "t": np.zeros(0)}
        loop = names[0]
    u_all = commanded_u(log, loop)
    if controller is None:
        controller = _last_driver(log, loop, u_all)
    log = {**log, Keys(loop).u(): u_all}  # under the pattern, which no one puts on
    chosen = _sources(log, loop, controller, precomp)
    used = {key for key, _ in chosen.values()} | {f"adaptlab/{loop}/plant/y"}
    # the loop's ticks are the plant's; the reference publishes ahead of it, so its last
    # ticks (and anything else past the plant's last y) are not ticks of the run
    limit = tick_limit(log, loop)

    def ticks(key: str) -> set[int]:
        return {m["k"] for m in log.get(key, []) if tick_problem(m.get("k"), limit) is None}

    plant_ks = ticks(f"adaptlab/{loop}/plant/y")
    every = set().union(*(ticks(key) for key in used))
    last = max(plant_ks) if plant_ks else None  # a tick the plant's y lacks (lost) still counts
    ks = sorted(kk for kk in every if last is None or kk <= last)
    k = np.asarray(ks, dtype=np.int64)
    index = {kk: i for i, kk in enumerate(ks)}
    res: dict[str, np.ndarray] = {"k": k, "t": _times(log, loop, used, index)}
    for out, (key, field) in chosen.items():
        arr = np.full(len(k), np.nan)
        _scatter(arr, log[key], field, index)
        if key.endswith("/plant/truth"):  # published on change: holds until the next message
            arr = forward_fill(arr)
        res[out] = arr
    if "static_gain" in res and "dc_gain" in res:
        # the static gain a precompensator estimates: the closed loop's, b* = GK/(1 + GK)
        res["bstar"] = loop_static_gain(res["dc_gain"], res["static_gain"])
    return res


def _times(log: dict[str, list[dict[str, Any]]], loop: str, used: set[str],
           index: dict[int, int]) -> np.ndarray:
    """t: plant/y's first (the plant's clock), then other topics fill the ticks it lacks."""
    t = np.full(len(index), np.nan)
    for key in [f"adaptlab/{loop}/plant/y"] + sorted(used - {f"adaptlab/{loop}/plant/y"}):
        _scatter(t, log.get(key, []), "t", index, only_nan=True)
    return t



def u_by_controller(log: Mapping[str, list[dict[str, Any]]], loop: str) -> dict[str, list[dict[str, Any]]]:
    """Each controller's u, from its own key ``controller/<name>/u``. A payload naming another
    controller than its key is a forgery the plant refused (services/core/loop.accept): left out."""
    keys = Keys(loop)
    out: dict[str, list[dict[str, Any]]] = {}
    for key, msgs in log.items():
        if name := keys.u_sender(key):
            out[name] = [m for m in msgs if m.get("controller") == name]
    return out


def commanded_u(log: Mapping[str, list[dict[str, Any]]], loop: str) -> list[dict[str, Any]]:
    """One u message a tick, from whichever controller's key has one: the one the plant applied
    (``plant/applied``'s source) when two answered the same tick (a resend across a handover);
    within a key the first of a tick (a resend repeats it, a later forgery does not replace it)."""
    source = {m["k"]: m.get("source") for m in log.get(f"adaptlab/{loop}/plant/applied", [])
              if _is_int(m.get("k"))}
    first: dict[int, dict[str, Any]] = {}
    for name, msgs in u_by_controller(log, loop).items():
        for m in msgs:
            kk = m.get("k")
            if _is_int(kk) and (kk not in first or (source.get(kk) == name
                                                     and first[kk].get("controller") != name)):
                first[kk] = m
    return [first[kk] for kk in sorted(first)]


def _last_driver(log: dict[str, list[dict[str, Any]]], loop: str,
                 u: list[dict[str, Any]]) -> str | None:
    """The controller whose u (``commanded_u``) is the run's last, if its state is in the log."""
    name = u[-1]["controller"] if u else None
    return name if name and log.get(f"adaptlab/{loop}/controller/{name}/state") else None


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _scatter(
    arr: np.ndarray,
    msgs: list[dict[str, Any]],
    field: str,
    index: dict[int, int],
    only_nan: bool = False,
) -> None:
    """``field`` of ``msgs`` into ``arr`` at their ticks' places; the first message of a tick
    wins (``only_nan``: and a value already there from another topic stays)."""
    taken = np.zeros(len(arr), dtype=bool)
    for m in msgs:
        kk = m.get("k")
        i = index.get(kk) if _is_int(kk) else None
        if i is None or taken[i]:
            continue
        taken[i] = True
        v = m.get(field)
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        if only_nan and not math.isnan(arr[i]):
            continue
        arr[i] = _float(v)


def _float(v: int | float) -> float:
    try:
        return float(v)
    except OverflowError:  # an int no float holds (another writer's file)
        return math.nan


def write_wide_csv(path: str | Path, out: str | Path, loop: str | None = None) -> Path:
    """One time-aligned CSV of a loop (``adaptlab export --wide``): the columns of ``loop_arrays``
    (k, t, y, u, r, ym, θ, b̂, ...) one row per tick; a topic without a message at a tick leaves
    its cell empty (no forward fill: what was logged, nothing more)."""
    import csv

    a = loop_arrays(path, loop=loop)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cols = list(a)
    with out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(a["k"].size):
            w.writerow([int(a[c][i]) if c == "k" else _cell(float(a[c][i])) for c in cols])
    return out


def _cell(v: float) -> str:
    return repr(v) if math.isfinite(v) else ""
