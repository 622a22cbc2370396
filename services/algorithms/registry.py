"""The one registry: every controller, plant model and precompensator by name and arithmetic.

The experiment loader, ``simulate``, ``compare`` and the services find algorithms only here, so
adding one touches this file plus its own. A controller or precompensator that ran on a chip
the C kernels emulate (``arith`` other than float64) names its float64 twin: the same program,
same constants and units, in IEEE double, which ``adaptlab compare`` runs beside it. Builders
import lazily: the chips need the compiled kernels, the loader only the names.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache
from importlib import import_module
from typing import Any

from services.algorithms.shapes import Field

Builder = Callable[[float, dict[str, Any]], Any]  # (ts, params) -> algorithm object


@dataclass(frozen=True)
class Entry:
    build: Builder
    twin: Builder | None = None  # the float64 twin of an emulated program (compare)
    about: str = ""
    # "module:NAME" of what it publishes besides the topic's own fields (services/core/topics.py),
    # declared beside the algorithm with kind and doc: a controller's or precompensator's step
    # outputs, a plant's truth ("{k}" in a name: one per design band k = 0..L); imported when
    # asked for (a chip's module needs the kernels); tests/test_topics.py checks them
    declares: str = ""
    # a C loop that runs a whole experiment of it in one call (``simulate``): "f64" or "c31" on
    # a controller; on a plant model, that those loops can step it (when its ``lti`` holds)
    batch: str = ""

    @property
    def fields(self) -> tuple[Field, ...]:
        """The declared fields, band templates ("A{k}") as written."""
        return _declared(self.declares)

    def fields_of(self, bands: int = 0) -> tuple[Field, ...]:
        """The declared fields with every band template written out for ``bands`` bands."""
        return tuple(Field(f.name.format(k=k), f.kind, f.doc) for f in self.fields
                     for k in (range(bands) if "{k}" in f.name else (0,)))

    def fields_for(self, bands: int = 0) -> set[str]:
        return {f.name for f in self.fields_of(bands)}

    def bands_in(self, msg: Mapping[str, Any]) -> int:
        """How many bands a message of this algorithm carries (its first band template's k's)."""
        for f in self.fields:
            if "{k}" in f.name:
                pat = re.compile(re.escape(f.name).replace(re.escape("{k}"), "([0-9]+)") + "$")
                return len({m.group(1) for n in msg if (m := pat.match(str(n)))})
        return 0


@cache
def _declared(where: str) -> tuple[Field, ...]:
    if not where:
        return ()
    module, _, name = where.partition(":")
    fields = getattr(import_module(module), name)
    assert all(isinstance(f, Field) for f in fields), where
    return tuple(fields)


def _mrac(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.controllers.mrac import MracParams, bounds_as_tuples

    return MracParams(ts=ts, **bounds_as_tuples(p))


def _p(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.controllers.pid import PController

    return PController(ts=ts, **p)


def _pi(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.controllers.pid import PiController

    return PiController(ts=ts, **p)


def _lagrange(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.controllers.lagrange import LagrangeController

    return LagrangeController.from_params(ts, p)


def _afrc(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.controllers.afrc import AfrcController

    return AfrcController.from_params(ts, p)


def _open(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.controllers.open_loop import OpenLoop

    return OpenLoop(ts=ts, **p)


def _mrac_c31(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.chips.c31_mrac import C31MracController

    return C31MracController(ts=ts, **p)


def _mrac_c31_twin(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.chips.c31_mrac_f64 import MracListingF64

    # the twin holds the listing's constants only, not the chip's cycle model
    keep = set(MracListingF64.__dataclass_fields__) - {"ts", "algorithm", "arith"}
    return MracListingF64(ts=ts, **{k: v for k, v in p.items() if k in keep})


# (algorithm, arith) -> Entry
CONTROLLERS: dict[tuple[str, str], Entry] = {
    ("mrac", "float64"): Entry(_mrac, about="MIT-rule MRAC, plain or normalized (paper eqs. 9-26)",
                                declares="services.algorithms.controllers.mrac:FIELDS", batch="f64"),
    ("p", "float64"): Entry(_p, about="proportional controller (thesis ch. IV's existing loop)",
                          declares="services.algorithms.controllers.pid:P_FIELDS"),
    ("pi", "float64"): Entry(_pi, about="PI with clamping anti-windup",
                           declares="services.algorithms.controllers.pid:PI_FIELDS"),
    ("lagrange", "float64"): Entry(_lagrange, about="Lagrange interpolation controller (thesis eq. 2.55)",
                                 declares="services.algorithms.controllers.lagrange:FIELDS"),
    ("afrc", "float64"): Entry(_afrc, about="adaptive frequency-response compensator (thesis 3.3.2)",
                             declares="services.algorithms.controllers.afrc:FIELDS"),
    ("open", "float64"): Entry(_open, about="open loop, u = r (identification runs, thesis 3.4.1)",
                             declares="services.algorithms.controllers.open_loop:FIELDS"),
    ("mrac", "c31"): Entry(_mrac_c31, twin=_mrac_c31_twin,
                           about="the paper's DSP listing on an emulated TMS320C31",
                           declares="services.algorithms.chips.c31_mrac:FIELDS", batch="c31"),
}


def _plant(module: str, cls: str) -> Builder:
    def build(ts: float, p: dict[str, Any]) -> Any:
        from importlib import import_module

        return getattr(import_module(f"services.algorithms.plants.{module}"), cls)(ts=ts, **p)

    return build


PLANTS: dict[str, Entry] = {
    "first_order": Entry(_plant("first_order", "FirstOrderPlant"),
                         about="b/(s+a), optional operating-point nonlinearity (paper eqs. 1, 4-5)",
                         declares="services.algorithms.plants.first_order:FIELDS", batch="lti"),
    "fopdt": Entry(_plant("fopdt", "FopdtPlant"), about="K e^{-τs}/(Ts+1), fractional dead time",
                   declares="services.algorithms.plants.fopdt:FIELDS"),
    "pt326": Entry(_plant("pt326", "Pt326Plant"),
                   about="Feedback PT326 thermal process with throttle (thesis 3.4, docs/pt326.md)",
                   declares="services.algorithms.plants.pt326:FIELDS"),
}


def _precomp_float(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.precomp.static_gain import Precompensator

    return Precompensator(**p)


def _precomp_tracking(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.precomp.tracking import TrackingPrecompensator

    return TrackingPrecompensator(**p)


def _precomp_hc11(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.chips.hc11_precomp import Hc11PrecompAlgo

    return Hc11PrecompAlgo(**p)


def _precomp_hc11_twin(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.chips.hc11_precomp_f64 import Hc11PrecompF64

    return Hc11PrecompF64(**p)


def _precomp_tracking_hc11(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.chips.hc11_tracking import Hc11TrackingAlgo

    return Hc11TrackingAlgo(ts=ts, **p)


def _precomp_tracking_hc11_twin(ts: float, p: dict[str, Any]) -> Any:
    from services.algorithms.chips.hc11_tracking_f64 import Hc11TrackingF64

    return Hc11TrackingF64(ts=ts, **p)


# arith -> Entry
PRECOMPS: dict[str, Entry] = {
    "float64": Entry(_precomp_float, about="normalized-gradient b̂, rf = r_{t+m}/b̂ (thesis eqs. 4.7-4.16)",
                     declares="services.algorithms.precomp.static_gain:FIELDS"),
    "tracking": Entry(_precomp_tracking,
                      about="gain and one pole of the loop, rf = (r_{t+m} - â r_{t+m-1})/b̂ (thesis ch. V)",
                      declares="services.algorithms.precomp.tracking:FIELDS"),
    "hc11": Entry(_precomp_hc11, twin=_precomp_hc11_twin,
                  about="the thesis's Appendix A program on an emulated 68HC11",
                  declares="services.algorithms.chips.hc11_precomp:FIELDS"),
    "tracking_hc11": Entry(_precomp_tracking_hc11, twin=_precomp_tracking_hc11_twin,
                           about="the tracking one (centred, fixed pole) in 8.8 on an emulated 68HC11",
                           declares="services.algorithms.chips.hc11_tracking:FIELDS"),
}


def controller_algorithms() -> list[str]:
    return sorted({a for a, _ in CONTROLLERS})


def controller_ariths() -> list[str]:
    return sorted({m for _, m in CONTROLLERS})


def controller_entry(algorithm: str, arith: str) -> Entry:
    if algorithm not in controller_algorithms():
        raise ValueError(f"unknown controller algorithm {algorithm!r}; known: {controller_algorithms()}")
    entry = CONTROLLERS.get((algorithm, arith))
    if entry is None:
        have = sorted(f"{a}/{m}" for a, m in CONTROLLERS)
        raise ValueError(f"arith {arith!r} is not available for algorithm {algorithm!r} "
                         f"(available: {', '.join(have)})")
    return entry


def build_controller(algorithm: str, ts: float, params: dict[str, Any], arith: str = "float64") -> Any:
    return controller_entry(algorithm, arith).build(ts, params)


def controller_twin(algorithm: str, arith: str, ts: float, params: dict[str, Any]) -> Any | None:
    """The float64 twin of an emulated controller, or None."""
    twin = controller_entry(algorithm, arith).twin
    return None if twin is None else twin(ts, params)


def build_plant(model: str, ts: float, params: dict[str, Any]) -> Any:
    entry = PLANTS.get(model)
    if entry is None:
        raise ValueError(f"unknown plant model {model!r}; known: {sorted(PLANTS)}")
    return entry.build(ts, params)


def build_precomp(arith: str, params: dict[str, Any], ts: float = 0.0) -> Any:
    entry = PRECOMPS.get(arith)
    if entry is None:
        raise ValueError(f"arith: expected one of {', '.join(sorted(PRECOMPS))}, got {arith!r}")
    return entry.build(ts, params)


def precomp_twin(arith: str, params: dict[str, Any], ts: float = 0.0) -> Any | None:
    twin = PRECOMPS[arith].twin
    return None if twin is None else twin(ts, params)


def emulated_paths() -> list[str]:
    """What ``compare`` can compare: algorithm/arith pairs with a twin."""
    return ([f"{a}/{m}" for (a, m), e in CONTROLLERS.items() if e.twin]
            + [f"precomp/{m}" for m, e in PRECOMPS.items() if e.twin])


def markdown_fields() -> str:
    """The per-algorithm fields table of docs/topics.md (between its fields:begin/end markers)."""
    rows = ["| topic | algorithm | arith | fields besides the topic's own |", "| --- | --- | --- | --- |"]

    def fmt(e: Entry) -> str:
        return ", ".join(f"`{f.name}` {f.kind}" + (f" ({f.doc})" if f.doc else "") for f in e.fields)

    for (a, m), e in CONTROLLERS.items():
        rows.append(f"| `controller/<name>/state` | `{a}` | {m} | {fmt(e)} |")
    for m, e in PRECOMPS.items():
        rows.append(f"| `precomp/<name>/state` | precomp | {m} | {fmt(e)} |")
    for name, e in PLANTS.items():
        rows.append(f"| `plant/truth` | `{name}` | | {fmt(e)} |")
    return "\n".join(rows)
