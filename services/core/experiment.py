"""Experiment files (TOML): load, validate, and name the file, field and expected form on error.

An experiment is one loop: ``[loop]`` (name, sample time, duration, mode), ``[bus]`` (Zenoh
endpoints), ``[plant]``, ``[reference]``, ``[controller]`` (or several ``[[controllers]]``),
``[logger]``, ``[precomp]``, ``[supervise]``. The format is documented in docs/experiments.md;
this module is its checker.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.algorithms.precomp.transitions import RAMP_S
from services.algorithms.references.signals import Reference
from services.core import supervision
from services.core.arbiter import ACTUATOR_KEYS, Actuator
from services.core.keys import Keys
from services.core.loop import actuator_for
from services.core.supervision import Supervision

if TYPE_CHECKING:
    from services.algorithms.registry import Entry


class ExperimentError(ValueError):
    """Invalid experiment file; the CLI prints it and exits with code 2."""


def did_you_mean(word: str, known: Any) -> str:
    close = difflib.get_close_matches(str(word), [str(k) for k in known], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


TABLES = ("loop", "bus", "plant", "reference", "controller", "controllers", "logger", "precomp",
          "supervise")
ROUTERS = ("router", "router2")  # `up --routers N` starts the first N
EXTRA_SERVICES = (*ROUTERS, "foxglove")  # what `up` may also start
LOOP_KEYS = ("name", "ts", "duration", "timing", "owner", "max_missed", "reclaim", "reclaim_after")
MISSED_S = 0.5  # realtime: an owner silent this long (at least 5 deadlines) is replaced
# a returning owner shadows the loop this long before it reclaims the actuator: its model and
# filters (MRAC: a_m/(p+a_m), 1.4 s) start again from zero and must settle first
RECLAIM_AFTER_S = 10.0


MODES = ("lockstep", "realtime")
NAME_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


@dataclass(frozen=True)
class Event:
    t: float
    set: dict[str, Any]


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    algorithm: str
    arith: str
    params: dict[str, Any]


@dataclass(frozen=True)
class PrecompSpec:
    """``[precomp]``: the adaptive static-gain precompensator (docs/precomp.md)."""

    name: str
    enabled: bool  # whether ``up`` and ``simulate`` include it; ``adaptlab precomp`` runs it anyway
    params: dict[str, Any]  # float64: gamma, b0, bmin, bmax, m; hc11: gamma_mag, parb0, vref
    arith: str = "float64"  # "hc11": the 68HC11 program (services/algorithms/chips/hc11_precomp.py)
    leave_t: float | None = None  # stop serving at this time: the controller ramps back to r
    ramp: float = RAMP_S  # seconds of the controller's ramp from the last rf back to r
    join_t: float | None = None  # start serving at this time (a live join, at a known tick)


@dataclass(frozen=True)
class Experiment:
    path: Path
    loop: str
    ts: float
    duration: float
    mode: str
    bus: dict[str, Any]
    plant_model: str
    plant_params: dict[str, Any]
    plant_events: tuple[Event, ...]
    reference: tuple[dict[str, Any], ...]
    reference_events: tuple[Event, ...]
    controllers: tuple[ControllerSpec, ...]
    owner: str
    logger_out: str | None
    raw: dict[str, Any] = field(repr=False)
    precomp: PrecompSpec | None = None
    actuator: Actuator = field(default_factory=Actuator)  # [plant] u_min, u_max
    max_missed_set: int | None = None  # [loop].max_missed as written (None: the default)
    reclaim: bool = False  # [loop].reclaim: the owner takes the actuator back when it returns
    reclaim_after: float = RECLAIM_AFTER_S  # [loop].reclaim_after: s it shadows the loop first

    @property
    def max_missed(self) -> int:
        """Realtime: consecutive deadlines without the owner's u before the plant hands the
        actuator to a standby (0: never; a dead owner's liveliness token is seen at once)."""
        if self.max_missed_set is not None:
            return self.max_missed_set
        return max(5, math.ceil(MISSED_S / self.ts))

    @property
    def services(self) -> list[str]:
        """Every service of the experiment by its liveliness name (``controller/<name>``, ...)."""
        out = ["plant", "reference", "logger"] + [f"controller/{c.name}" for c in self.controllers]
        if self.precomp is not None:
            out.append(f"precomp/{self.precomp.name}")
        return out

    @property
    def supervision(self) -> Supervision:
        """``[supervise]``: what ``up`` does when a service dies (services/core/supervision.py)."""
        return supervision.parse(self.raw.get("supervise", {}), [*self.services, *EXTRA_SERVICES])

    @property
    def precomp_on(self) -> PrecompSpec | None:
        """The precompensator ``up`` and ``simulate`` run, if any."""
        return self.precomp if self.precomp is not None and self.precomp.enabled else None

    @property
    def ticks(self) -> int:
        return int(round(self.duration / self.ts))

    @property
    def controller(self) -> ControllerSpec:
        return next(c for c in self.controllers if c.name == self.owner)

    def digest(self, timing: str | None = None) -> str:
        """The experiment as run, in 16 hex digits: every service of one loop must have the same
        (``up`` hands them one resolved file; a service's own ``--timing`` counts too)."""
        return digest(self.raw, timing or self.mode)

    def event_tick(self, ev: Event) -> int:
        return int(round(ev.t / self.ts))

    def plant_events_by_tick(self) -> dict[int, list[dict[str, Any]]]:
        """The ``[[plant.events]]`` changes by tick, in file order (both executors pop them)."""
        out: dict[int, list[dict[str, Any]]] = {}
        for ev in self.plant_events:
            out.setdefault(self.event_tick(ev), []).append(ev.set)
        return out

    def reference_signal(self) -> Reference:
        """The reference by tick, with its scheduled changes (services/algorithms/references)."""
        return Reference(list(self.reference), self.ts,
                         [(self.event_tick(e), e.set["signal"]) for e in self.reference_events])


class _Checker:
    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, where: str, expected: str, got: Any) -> ExperimentError:
        return ExperimentError(f"{self.path}: {where}: expected {expected}, got {got!r}")

    def missing(self, d: dict, key: str, where: str, expected: str) -> ExperimentError:
        return ExperimentError(f"{self.path}: {where}.{key}: missing (expected {expected})"
                               f"{did_you_mean(key, d)}")

    def only(self, d: dict, known: Any, where: str) -> None:
        """Unknown keys are mistakes (a typo would otherwise run the default silently)."""
        for key in d:
            if key not in known:
                raise ExperimentError(f"{self.path}: {where}: unknown key {key!r}"
                                      f"{did_you_mean(key, known)}; known: {', '.join(sorted(known))}")

    def table(self, d: dict, key: str, where: str, required: bool = True) -> dict:
        v = d.get(key)
        if v is None:
            if required:
                raise ExperimentError(f"{self.path}: {where}: missing (expected a table)"
                                      f"{did_you_mean(key, d)}")
            return {}
        if not isinstance(v, dict):
            raise self.fail(where, "a table", v)
        return v

    def number(self, d: dict, key: str, where: str, default: float | None = None, *,
               positive: bool = False, nonneg: bool = False) -> float:
        if key not in d and default is None:
            form = "a positive number" if positive else "a number"
            raise self.missing(d, key, where, form)
        v = d.get(key, default)
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if ok and positive:
            ok = v > 0
        if ok and nonneg:
            ok = v >= 0
        if not ok:
            form = ("a positive number" if positive else
                    "a non-negative number" if nonneg else "a finite number")
            raise self.fail(f"{where}.{key}", form, v)
        return float(v)

    def string(self, d: dict, key: str, where: str, default: str | None = None,
               choices: tuple[str, ...] | None = None) -> str:
        if key not in d and default is None:
            raise self.missing(d, key, where, f"one of {', '.join(map(repr, choices))}" if choices
                               else "a string")
        v = d.get(key, default)
        if not isinstance(v, str) or (choices and v not in choices):
            form = f"one of {', '.join(map(repr, choices))}" if choices else "a string"
            raise self.fail(f"{where}.{key}", form, v)
        return v

    def name(self, d: dict, key: str, where: str, default: str | None = None) -> str:
        v = self.string(d, key, where, default)
        if not NAME_RE.match(v):
            raise self.fail(f"{where}.{key}", "a name of letters, digits, '_' or '-'", v)
        return v

    def events(self, d: dict, where: str) -> tuple[Event, ...]:
        evs = d.get("events", [])
        if not isinstance(evs, list):
            raise self.fail(f"{where}.events", "an array of tables [[...events]]", evs)
        out = []
        for i, ev in enumerate(evs):
            w = f"{where}.events[{i}]"
            if not isinstance(ev, dict):
                raise self.fail(w, "a table with t and set", ev)
            self.only(ev, ("t", "set"), w)
            t = self.number(ev, "t", w, nonneg=True)
            s = self.table(ev, "set", f"{w}.set")
            out.append(Event(t, dict(s)))
        return tuple(sorted(out, key=lambda e: e.t))


def _check_values(ck: _Checker, params: dict, where: str) -> None:
    """Every parameter value must be a finite number, bool, string, or list of them."""
    for k, v in params.items():
        vals = v if isinstance(v, list) else [v]
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                raise ck.fail(f"{where}.{k}", "a finite number", x)
            if not isinstance(x, int | float | str | bool):
                raise ck.fail(f"{where}.{k}", "a number, boolean, string or array of those", v)


def parse(doc: dict[str, Any], path: Path) -> Experiment:
    ck = _Checker(path)
    ck.only(doc, TABLES, "top level")
    loop, bus = _loop(ck, doc), _bus(ck, doc)  # checked in the file's order: the first error wins
    plant, ref = _plant(ck, doc), _reference(ck, doc)
    ctrls = _controllers(ck, doc)
    names = [c.name for c in ctrls]
    owner = ck.name(doc.get("loop", {}), "owner", "[loop]", names[0])
    if owner not in names:
        raise ck.fail("[loop].owner", f"one of the controller names {names}", owner)
    exp = Experiment(
        path=path, **loop, bus=bus, **plant, **ref,
        controllers=tuple(ctrls), owner=owner, logger_out=_logger(ck, doc), raw=doc,
        precomp=_precomp(ck, doc),
    )
    try:
        exp.supervision  # noqa: B018 (checked at load: a typo must not wait for a death)
    except supervision.SuperviseError as exc:
        raise ExperimentError(f"{path}: {exc}") from None
    _build_check(exp, ck)
    return exp


def _loop(ck: _Checker, doc: dict[str, Any]) -> dict[str, Any]:
    """``[loop]`` as Experiment fields (the owner is checked with the controllers)."""
    loop = ck.table(doc, "loop", "[loop]")
    if "mode" in loop:  # the old spelling: every Zenoh tool means client/peer by "mode"
        raise ExperimentError(f"{ck.path}: [loop].mode is now [loop].timing ({' | '.join(MODES)}); "
                              f"Zenoh's session mode (client | peer) goes in [bus].mode")
    ck.only(loop, LOOP_KEYS, "[loop]")
    name = ck.name(loop, "name", "[loop]")
    ts = ck.number(loop, "ts", "[loop]", positive=True)
    duration = ck.number(loop, "duration", "[loop]", positive=True)
    if duration < ts:
        raise ck.fail("[loop].duration", f"at least one sample time ({ts} s)", duration)
    mode = ck.string(loop, "timing", "[loop]", "lockstep", MODES)
    max_missed = loop.get("max_missed")
    if max_missed is not None and (not isinstance(max_missed, int) or isinstance(max_missed, bool)
                                   or not 0 <= max_missed <= 1_000_000):
        raise ck.fail("[loop].max_missed", "an integer from 0 (never) to 1000000 (deadlines)",
                      max_missed)
    reclaim = loop.get("reclaim", False)
    if not isinstance(reclaim, bool):
        raise ck.fail("[loop].reclaim", "true (the owner takes the actuator back when it returns) "
                      "or false (the standby that took over keeps it)", reclaim)
    reclaim_after = ck.number(loop, "reclaim_after", "[loop]", RECLAIM_AFTER_S, nonneg=True)
    return {"loop": name, "ts": ts, "duration": duration, "mode": mode, "max_missed_set": max_missed,
            "reclaim": reclaim, "reclaim_after": reclaim_after}


def _bus(ck: _Checker, doc: dict[str, Any]) -> dict[str, Any]:
    bus = ck.table(doc, "bus", "[bus]", required=False)
    ck.only(bus, ("connect", "listen", "mode"), "[bus]")
    for key in ("connect", "listen"):
        eps = bus.get(key, [])
        if not (isinstance(eps, list) and all(isinstance(e, str) and "/" in e for e in eps)):
            raise ck.fail(f"[bus].{key}", 'an array of Zenoh endpoints like "tcp/127.0.0.1:7447"', eps)
    if "mode" in bus:
        ck.string(bus, "mode", "[bus]", choices=("client", "peer"))
    return dict(bus)


def _plant(ck: _Checker, doc: dict[str, Any]) -> dict[str, Any]:
    from services.algorithms.registry import PLANTS

    plant = dict(ck.table(doc, "plant", "[plant]"))
    model = ck.string(plant, "model", "[plant]", "first_order", tuple(sorted(PLANTS)))
    plant_events = ck.events(plant, "[plant]")
    pparams = {k: v for k, v in plant.items() if k not in ("model", "events", *ACTUATOR_KEYS)}
    try:
        actuator = Actuator(**{k: plant[k] for k in ACTUATOR_KEYS if k in plant})
    except ValueError as exc:
        raise ExperimentError(f"{ck.path}: [plant].{exc}") from None
    _check_values(ck, pparams, "[plant]")
    return {"plant_model": model, "plant_params": pparams, "plant_events": plant_events,
            "actuator": actuator}


def _reference(ck: _Checker, doc: dict[str, Any]) -> dict[str, Any]:
    from services.algorithms.references.signals import validate_components

    ref = ck.table(doc, "reference", "[reference]")
    ck.only(ref, ("signal", "events"), "[reference]")
    comps = ref.get("signal")
    if not isinstance(comps, list) or not comps:
        raise ck.fail("[reference].signal", "one or more [[reference.signal]] tables", comps)
    try:
        validate_components(comps)
    except ValueError as exc:
        raise ExperimentError(f"{ck.path}: [reference].signal{exc}") from None
    ref_events = ck.events(ref, "[reference]")
    for i, ev in enumerate(ref_events):
        sig = ev.set.get("signal")
        try:
            validate_components(sig if isinstance(sig, list) else None)
        except ValueError as exc:
            raise ExperimentError(f"{ck.path}: [reference].events[{i}].set.signal{exc}") from None
    return {"reference": tuple(comps), "reference_events": ref_events}


def _controllers(ck: _Checker, doc: dict[str, Any]) -> list[ControllerSpec]:
    from services.algorithms.registry import controller_algorithms, controller_ariths

    if "controllers" in doc:
        raw_ctrls = doc["controllers"]
        if not isinstance(raw_ctrls, list) or not raw_ctrls:
            raise ck.fail("[[controllers]]", "one or more tables", raw_ctrls)
        wheres = [f"[[controllers]][{i}]" for i in range(len(raw_ctrls))]
    else:
        raw_ctrls = [ck.table(doc, "controller", "[controller]")]
        wheres = ["[controller]"]
    ctrls = []
    for c, where in zip(raw_ctrls, wheres, strict=True):
        if not isinstance(c, dict):
            raise ck.fail(where, "a table", c)
        ck.only(c, ("name", "algorithm", "arith", "params"), where)
        algorithm = ck.string(c, "algorithm", where, choices=tuple(controller_algorithms()))
        cname = ck.name(c, "name", where, algorithm)
        arith = ck.string(c, "arith", where, "float64", tuple(controller_ariths()))
        params = dict(ck.table(c, "params", f"{where}.params", required=False))
        _check_values(ck, params, f"{where}.params")
        ctrls.append(ControllerSpec(cname, algorithm, arith, params))
    names = [c.name for c in ctrls]
    if len(set(names)) != len(names):
        raise ck.fail("controllers", "distinct names", names)
    return ctrls


def _logger(ck: _Checker, doc: dict[str, Any]) -> str | None:
    """``[logger]``: its ``out`` (the logger reads ``max_keys`` from raw, checked here)."""
    log = ck.table(doc, "logger", "[logger]", required=False)
    ck.only(log, ("out", "max_keys"), "[logger]")
    mk = log.get("max_keys")
    if mk is not None and (not isinstance(mk, int) or isinstance(mk, bool) or not 1 <= mk <= 65535):
        raise ck.fail("[logger].max_keys", "an integer from 1 to 65535 (distinct keys logged)", mk)
    out = log.get("out")
    if out is not None and not isinstance(out, str):
        raise ck.fail("[logger].out", "a file path string", out)
    return out


PRECOMP_NUMBERS = ("gamma", "b0", "bmin", "bmax")


def _precomp(ck: _Checker, doc: dict[str, Any]) -> PrecompSpec | None:
    """``[precomp]``: checked by constructing the Precompensator (or, with ``arith = "hc11"``, the
    chip program), whose ValueError names the field."""
    from services.algorithms.references.signals import DEFAULT_WINDOW
    from services.algorithms.registry import PRECOMPS, build_precomp

    if "precomp" not in doc:
        return None
    t = dict(ck.table(doc, "precomp", "[precomp]"))
    name = ck.name(t, "name", "[precomp]", "precomp")
    enabled = t.get("enabled", True)
    if not isinstance(enabled, bool):
        raise ck.fail("[precomp].enabled", "true or false", enabled)
    arith = ck.string(t, "arith", "[precomp]", "float64", tuple(sorted(PRECOMPS)))
    leave_t = ck.number(t, "leave_t", "[precomp]", nonneg=True) if "leave_t" in t else None
    join_t = ck.number(t, "join_t", "[precomp]", nonneg=True) if "join_t" in t else None
    if join_t is not None and leave_t is not None and not join_t < leave_t:
        raise ck.fail("[precomp].join_t", f"a time before leave_t ({leave_t})", join_t)
    ramp = ck.number(t, "ramp", "[precomp]", RAMP_S, nonneg=True)
    params = {k: v for k, v in t.items()
              if k not in ("name", "enabled", "arith", "leave_t", "join_t", "ramp")}
    m = params.get("m", 0)
    if arith == "float64":
        for key in PRECOMP_NUMBERS:
            if key in params:
                ck.number(params, key, "[precomp]")
        if isinstance(m, bool) or not isinstance(m, int):
            raise ck.fail("[precomp].m", "a whole number of samples >= 0", m)
    spec = PrecompSpec(name, enabled, params, arith, leave_t, ramp, join_t)
    try:
        m = build_precomp(spec.arith, spec.params).m  # hc11: m = 4, the program's SBRCorr
    except TypeError as exc:
        raise ExperimentError(f"{ck.path}: [precomp]: {_clean(exc)}") from None
    except ValueError as exc:
        raise ExperimentError(f"{ck.path}: [precomp].{exc}") from None
    if m > DEFAULT_WINDOW:  # it reads r_{k+m}, which the reference publishes only that far ahead
        raise ck.fail("[precomp].m", f"at most the reference window ({DEFAULT_WINDOW} ticks)", m)
    return spec


def _build_check(exp: Experiment, ck: _Checker) -> None:
    """Construct every algorithm once so a wrong parameter name or value fails here, not mid-run."""
    from services.algorithms.registry import build_controller, build_plant

    names = [c.name for c in exp.controllers]
    where = "[plant]"
    try:
        defaults = build_plant(exp.plant_model, exp.ts, {}).params()
    except (TypeError, ValueError):  # a model that needs parameters: its own checks below
        defaults = {}
    _check_kinds(ck, defaults, exp.plant_params, "[plant]")
    for i, ev in enumerate(exp.plant_events):
        _check_kinds(ck, defaults, ev.set, f"[plant].events[{i}].set")
    try:
        plant = build_plant(exp.plant_model, exp.ts, exp.plant_params)
        act = exp.actuator
        actuator_for(act, plant.input_range)  # [plant] u_min/u_max against the model's own range
        for i, ev in enumerate(exp.plant_events):
            where = f"[plant].events[{i}] (t = {ev.t:g} s)"
            ch = dict(ev.set)
            owner = ch.pop("owner", None)
            if owner is not None and owner not in names:
                raise ck.fail(f"[plant].events[{i}].set.owner", f"one of the controllers {names}", owner)
            act = act.with_changes({k: ch.pop(k) for k in ACTUATOR_KEYS if k in ch})  # checks them
            plant = plant.with_params(**ch)
    except ExperimentError:
        raise  # already says where
    except (TypeError, ValueError) as exc:
        hint = _hint(exc, lambda p: build_plant(exp.plant_model, exp.ts, p), exp.plant_params)
        raise ExperimentError(f"{exp.path}: {where}: {_clean(exc)}{hint}") from None
    for c in exp.controllers:
        try:
            build_controller(c.algorithm, exp.ts, c.params, c.arith)
        except (TypeError, ValueError) as exc:
            hint = _hint(exc, lambda p, c=c: build_controller(c.algorithm, exp.ts, p, c.arith), c.params)
            raise ExperimentError(f"{exp.path}: controller {c.name!r} params: {_clean(exc)}{hint}") from None


def _check_kinds(ck: _Checker, defaults: dict[str, Any], params: dict[str, Any], where: str) -> None:
    """A plant parameter takes the kind of its default: a number for a number (not a bool or a
    string, which numpy would otherwise turn into a cryptic error or a silent 1.0), a boolean for
    a boolean."""
    for key, v in params.items():
        d = defaults.get(key)
        if isinstance(d, bool):
            if not isinstance(v, bool):
                raise ck.fail(f"{where}.{key}", "true or false", v)
        elif isinstance(d, int | float) and (isinstance(v, bool) or not isinstance(v, int | float)):
            raise ck.fail(f"{where}.{key}", "a number", v)


def _hint(exc: Exception, build: Any, params: dict[str, Any]) -> str:
    """For an unknown parameter: the closest known name, from the object built without it."""
    m = re.search(r"unexpected keyword argument '(\w+)'", str(exc))
    if not m:
        return ""
    try:
        known = build({k: v for k, v in params.items() if k != m.group(1)}).params()
    except Exception:  # the rest is wrong too: the first error is enough
        return ""
    return f"{did_you_mean(m.group(1), known)}; known: {', '.join(sorted(known))}"


def _clean(exc: Exception) -> str:
    msg = str(exc)
    m = re.search(r"unexpected keyword argument '(\w+)'", msg)
    return f"unknown parameter {m.group(1)!r}" if m else msg


CONTROLLER_KEYS = ("name", "algorithm", "arith", "params")


def _controller_table(doc: dict[str, Any], name: str) -> dict[str, Any] | None:
    """The controller table named ``name`` ([[controllers]] or the single [controller], whose
    name defaults to its algorithm), or None."""
    tables = doc.get("controllers") if "controllers" in doc else [doc.get("controller")]
    for c in tables if isinstance(tables, list) else []:
        if isinstance(c, dict) and c.get("name", c.get("algorithm")) == name:
            return c
    return None


def apply_override(doc: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``dotted`` in the raw document: ``plant.b``, ``controller.params.gamma`` (the single
    [controller]), ``controller.NAME.gamma`` or ``controller.NAME.params.gamma`` (a controller by
    name; a bare parameter goes into its params), ``reference.signal.0.high`` (an index into an
    array of tables). New keys are created; whether they mean anything is for ``parse`` to say."""
    parts = dotted.split(".")
    if not all(parts):
        raise ExperimentError(f"{dotted!r}: not a dotted field name like plant.b")
    if parts[0] in ("controller", "controllers") and len(parts) >= 3:
        table = _controller_table(doc, parts[1])
        if table is not None:
            rest = parts[2:]
            if rest[0] not in CONTROLLER_KEYS:
                rest = ["params", *rest]
            _set_path(table, rest, value, dotted)
            return
        if parts[0] == "controllers" or parts[1] != "params":
            names = [c.get("name", c.get("algorithm")) for c in
                     (doc.get("controllers") or [doc.get("controller")]) if isinstance(c, dict)]
            raise ExperimentError(f"{dotted}: no controller named {parts[1]!r} (the experiment "
                                  f"has {', '.join(map(str, names)) or 'none'})")
    _set_path(doc, parts, value, dotted)


def _set_path(node: Any, parts: list[str], value: Any, dotted: str) -> None:
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ExperimentError(f"{dotted}: {'.'.join(parts[:i]) or 'the array'} has "
                                      f"{len(node)} entries, no index {part!r}")
            if last:
                node[int(part)] = value
            else:
                node = node[int(part)]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                node = node.setdefault(part, {})
        else:
            raise ExperimentError(f"{dotted}: {'.'.join(parts[:i])} is a value, not a table")


def loads(text: str, path: str | Path, overrides: dict[str, Any] | None = None) -> Experiment:
    """``load`` of an experiment's text; ``path`` names it in messages."""
    p = Path(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{p}: not valid TOML: {exc}") from None
    for dotted, value in (overrides or {}).items():
        apply_override(doc, dotted, value)
    return parse(doc, p)


def load(path: str | Path, overrides: dict[str, Any] | None = None) -> Experiment:
    """Read and validate an experiment file. ``overrides`` maps dotted keys (``apply_override``)
    to values."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ExperimentError(f"{p}: cannot read: {exc.strerror}") from None
    return loads(text, p, overrides)


def publishers(exp: Experiment) -> dict[str, Entry]:
    """Key -> the entry of the algorithm that publishes its open fields in ``exp``: every
    controller's ``controller/<name>/state``, the precompensator's ``precomp/<name>/state`` (when
    there is one), the plant model's ``plant/truth``; names the registry does not know are left out."""
    from services.algorithms.registry import CONTROLLERS, PLANTS, PRECOMPS

    keys = Keys(exp.loop)
    out = {keys.state(c.name): CONTROLLERS[(c.algorithm, c.arith)] for c in exp.controllers
           if (c.algorithm, c.arith) in CONTROLLERS}
    if exp.precomp is not None and exp.precomp.arith in PRECOMPS:
        out[keys.precomp_state(exp.precomp.name)] = PRECOMPS[exp.precomp.arith]
    if exp.plant_model in PLANTS:
        out[keys.truth] = PLANTS[exp.plant_model]
    return out


# ---- one resolved experiment for every service of a loop (``up`` writes it next to the log) ----
DIGEST_CHARS = 16
BARE_KEY = re.compile(r"^[A-Za-z0-9_\-]+$")


def digest(doc: dict[str, Any], timing: str) -> str:
    """The document's hash, with [loop].timing made explicit (absent means lockstep)."""
    d = {**doc, "loop": {**doc.get("loop", {}), "timing": timing}}
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:DIGEST_CHARS]


def resolved(exp: Experiment, timing: str | None = None, out: str | None = None) -> dict[str, Any]:
    """The experiment's document after ``up``'s flags: its --set are in ``raw`` already; --timing
    and --out become [loop].timing and [logger].out."""
    doc = {**exp.raw, "loop": {**exp.raw.get("loop", {}), "timing": timing or exp.mode}}
    if out is not None:
        doc["logger"] = {**doc.get("logger", {}), "out": out}
    return doc


def disagreeing(own: str, announced: dict[str, set[str]], needed: set[str]) -> str | None:
    """Why a loop must not start: a needed service announced no experiment, or another one than
    ``own`` (the plant's); None when every one runs the same."""
    bad = []
    for svc in sorted(needed):
        got = announced.get(svc, set())
        if got != {own}:
            bad.append(f"{svc} runs {', '.join(sorted(got)) or 'no announced experiment'}")
    if not bad:
        return None
    return (f"refused: the plant runs experiment {own}, but {'; '.join(bad)} (start every service "
            "from the same file and --set, or with `adaptlab up`)")


def _toml_key(k: str) -> str:
    return k if BARE_KEY.match(k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v) if isinstance(v, int) or math.isfinite(v) else (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)  # JSON's escapes are TOML's basic-string escapes
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise ExperimentError(f"cannot write {v!r} into an experiment file")


def _is_tables(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dumps(doc: dict[str, Any]) -> str:
    """An experiment document as TOML that ``tomllib`` reads back equal (what ``up`` writes)."""
    lines: list[str] = []

    def table(prefix: str, d: dict[str, Any]) -> None:
        subs = {k: v for k, v in d.items() if isinstance(v, dict) or _is_tables(v)}
        lines.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in d.items() if k not in subs)
        for k, v in subs.items():
            name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
            if isinstance(v, dict):
                lines.append(f"\n[{name}]")
                table(name, v)
            else:
                for item in v:  # nested tables of an array element go inline
                    lines.append(f"\n[[{name}]]")
                    lines.extend(f"{_toml_key(a)} = {_toml_value(b)}" for a, b in item.items())

    table("", doc)
    return "\n".join(lines).lstrip("\n") + "\n"
