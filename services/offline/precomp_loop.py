"""Offline loop: plant + existing controller + optional precompensator, as one pure function.

Per tick k (the lockstep order of the services): read ``y_k``; the precompensator, if any, reads
``r_{k+m}`` and ``y_k`` and gives ``rf_k``; the controller turns the set-point (``rf_k``, or the raw
``r_k`` without precompensator) and ``y_k`` into ``u_k``; plant parameter events scheduled for
tick k are applied; the plant holds ``u_k`` to tick k+1: the order of ``simulate``, which
``section_4_4`` equals bit for bit on experiments/precomp_sim.toml (tests/test_precomp.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from services.algorithms.controllers.pid import PController
from services.algorithms.plants.fopdt import FopdtPlant
from services.algorithms.precomp.static_gain import Precompensator
from services.algorithms.references.signals import Reference as Signal
from services.offline.metrics import loop_static_gain, plateaus

Reference = Callable[[int], float]


def square_wave(
    low: float, high: float, period: float, ts: float, high_first: bool = False
) -> Reference:
    """Square reference by tick: ``low`` for the first half period (``high`` if ``high_first``);
    the reference service's ``square`` (services/algorithms/references/signals.py)."""
    if round(period / (2.0 * ts)) < 1:
        raise ValueError(f"period must span at least 2 samples, got {period!r}")
    first, second = (high, low) if high_first else (low, high)
    return Signal([{"kind": "square", "high": first, "low": second, "period": period}], ts).at


def run_loop(
    plant: Any,
    controller: Any,
    reference: Reference,
    n: int,
    precomp: Precompensator | None = None,
    events: Mapping[int, Mapping[str, Any]] | None = None,
) -> dict[str, np.ndarray]:
    """Run ``n`` ticks; returns arrays ``t r sp y u bhat e bstar``.

    ``sp`` is the controller's set-point (rf, or r); ``bhat``/``e`` are NaN without precompensator,
    ``bstar`` (eq. 4.4) is NaN for a controller without a fixed DC gain (``static_gain()``
    is NaN, services/algorithms/shapes.py).
    """
    events = events or {}
    ps, cs = plant.initial_state(), controller.initial_state()
    qs = precomp.initial_state() if precomp is not None else None
    rec: dict[str, list[float]] = {key: [] for key in ("r", "sp", "y", "u", "bhat", "e", "bstar")}
    for k in range(n):
        if k in events:
            plant = plant.with_params(**events[k])
        y = plant.output(ps, k)
        r = reference(k)
        bhat = e = math.nan
        sp = r
        if precomp is not None:
            qs, qout = precomp.step(qs, reference(k + precomp.m), y)
            sp, bhat, e = qout["rf"], qout["bhat"], qout["e"]
        cs, cout = controller.step(cs, sp, y)
        bstar = loop_static_gain(controller.static_gain(), plant.truth(ps)["static_gain"])
        for key, v in zip(rec, (r, sp, y, cout["u"], bhat, e, bstar), strict=True):
            rec[key].append(v)
        ps = plant.step(ps, cout["u"], k)
    out = {key: np.asarray(v, dtype=float) for key, v in rec.items()}
    out["t"] = np.arange(n) * plant.ts
    return out


def trace_plateaus(trace: Mapping[str, np.ndarray], tail: float = 1.0) -> list[dict[str, float]]:
    """``metrics.plateaus`` of a ``run_loop`` trace, cut where r or b* changes, over the last
    ``tail`` seconds, with ``bstar`` and the tail mean ``bhat_tail`` (NaN without precompensator)."""
    return plateaus(trace["t"], trace["y"], trace["r"], tail_s=tail, cut=trace["bstar"], min_len=1,
                    extra={"bstar": trace["bstar"], "bhat": trace["bhat"]})


# Section 4.4 (eqs. 4.17-4.20). The square's period is not given in the thesis: we take 20 s
# (10 s plateaus, high first like the reference service's square), so the gain drop at 25 s falls
# mid-plateau and every plateau after it outlasts the adaptation's ringing (docs/precomp.md);
# m = τ/Ts = 2 (thesis eq. 4.7).
SECTION_4_4: dict[str, Any] = {
    "ts": 0.05,
    "K_before": 2.0,
    "K_after": 0.2,
    "t_switch": 25.0,
    "T": 1.0,
    "tau": 0.1,
    "kp": 1.0,
    "low": 1.0,
    "high": 2.0,
    "period": 20.0,
    "high_first": True,
    "duration": 50.0,
    "gamma": 0.1,
    "b0": 1.0,
    "bmin": 0.1,
    "bmax": 2.0,
    "m": 2,
}


def section_4_4(with_precomp: bool = True, **overrides: Any) -> dict[str, np.ndarray]:
    """The thesis's simulation, with or without the precompensator; ``overrides`` any key above."""
    c = {**SECTION_4_4, **overrides}
    ts = c["ts"]
    plant = FopdtPlant(ts=ts, K=c["K_before"], T=c["T"], tau=c["tau"])
    ctl = PController(ts=ts, kp=c["kp"])
    pre = None
    if with_precomp:
        pre = Precompensator(gamma=c["gamma"], b0=c["b0"], bmin=c["bmin"], bmax=c["bmax"], m=c["m"])
    ref = square_wave(c["low"], c["high"], c["period"], ts, c["high_first"])
    n = round(c["duration"] / ts)
    events = {round(c["t_switch"] / ts): {"K": c["K_after"]}}
    return run_loop(plant, ctl, ref, n, pre, events)


# ------------------------------------------------------------------ what no precompensator can do

def replay(model: str, ts: float, params: Mapping[str, Any], u: np.ndarray,
            events: Mapping[int, Mapping[str, Any]]) -> np.ndarray:
    """y_k of the plant fed ``u`` (ticks 0..n-1) with ``events`` (tick -> parameter changes)."""
    from services.algorithms.registry import build_plant

    plant = build_plant(model, ts, dict(params))
    s, ys = plant.initial_state(), []
    for k in range(u.size):
        if k in events:
            plant = plant.with_params(**events[k])
        ys.append(plant.output(s, k))
        s = plant.step(s, float(u[k]), k)
    return np.asarray(ys)


def start_bound(model: str, ts: float, params: Mapping[str, Any], r: np.ndarray, u_max: float) -> float:
    """``Σ (r - y)² ts`` [V²s] that every loop with ``u <= u_max`` has at least, from the plant's
    initial state: the heater's power is monotone in u and the thermal dynamics are positive, so
    no admissible u makes y rise faster than ``u = u_max`` from t = 0 does (while ``y_max < r``)."""
    y = replay(model, ts, params, np.full(r.size, float(u_max)), {})
    short = np.maximum(r - y, 0.0)
    return float(np.sum(short ** 2) * ts)


def step_bound(model: str, ts: float, params: Mapping[str, Any], u: np.ndarray,
               events: Mapping[int, Mapping[str, Any]]) -> list[tuple[int, float]]:
    """Per plant event at tick k0: ``Σ Δ² ts`` over the ticks k0 .. k0 + d + 1 (d the plant's dead
    time in samples after the event), Δ the event's own effect on y with the logged ``u`` (the run
    replayed with and without it). A causal precompensator first sees the event in y_{k0+1}; its
    answer rf_{k0+1} reaches y at k0 + d + 2 at the earliest, so before that its error is r - y
    with y shifted by Δ: were it tracking exactly before, Σ Δ² ts is what it must lose."""
    from services.algorithms.registry import build_plant

    ticks, out = sorted(events), []
    full = replay(model, ts, params, u, events)
    for i, k0 in enumerate(ticks):
        without = replay(model, ts, params, u, {k: events[k] for k in ticks[:i]})
        after = dict(params)
        for k in ticks[: i + 1]:
            after.update(events[k])
        d = int(build_plant(model, ts, after).delay_samples)
        delta = (without - full)[k0: k0 + d + 2]
        out.append((k0, float(np.sum(delta ** 2) * ts)))
    return out
