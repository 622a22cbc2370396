"""``adaptlab simulate``: the whole loop in one process, no bus; the numerical truth.

It runs the very step functions the services run, in the order the distributed loop runs them
(plant events and output, the precompensator, if ``[precomp]`` is enabled, on ``r_{k+m}`` and
``y_k``, controller step on ``rf_k`` (else ``r_k``) and ``y_k``, plant step with ``u_k``), and
builds the same payloads, so a lockstep log must equal a simulation log to the last bit.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.algorithms.precomp.transitions import Ramp, ramp_ticks
from services.algorithms.registry import (
    PLANTS,
    build_controller,
    build_plant,
    build_precomp,
    controller_entry,
)
from services.core import loop, messages
from services.core.arbiter import Actuator
from services.core.experiment import Experiment, publishers
from services.core.keys import Keys


@dataclass
class SimResult:
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    r: np.ndarray
    outputs: dict[str, np.ndarray]  # controller outputs by field (theta1, ym, ...), precomp.<field>
    truth: dict[str, np.ndarray]
    saturated: int = 0  # ticks whose u the actuator limits clipped
    diverged_at: int | None = None  # the first tick with y or u non-finite or beyond ``bound``


def _beyond(y: float, u: float, bound: float) -> bool:
    return not (abs(y) <= bound and abs(u) <= bound)  # nan compares false: beyond


def simulate(exp: Experiment, log: Callable[[str, dict[str, Any]], None] | None = None,
             progress: Callable[[int, int], None] | None = None,
             controller: Any = None, precomp: Any = None, bound: float | None = None,
             declared_range: bool = True) -> SimResult:
    """``controller`` replaces the experiment's owner controller (``adaptlab compare``);
    ``precomp`` its precompensator (the hc11 twin). ``declared_range=False``: the plant model's
    input range does not limit u, only the experiment's [plant] u_min/u_max (a sweep studies the
    algorithm's own stability).

    ``bound``: a run whose y or u leaves [-bound, bound] or stops being finite stops there
    (``diverged_at``; the arrays end at that tick), so a diverging sweep run costs little.

    Every controller of the experiment steps on every tick, as on the bus: the owner's ``u`` is
    applied, the others run in standby (shadow); a plant event ``set = {owner = "b"}`` hands the
    actuator over at that tick, with a new epoch (services/core/loop.py decides all of it).
    """
    if log is None and controller is None and (fast := _batch(exp, bound, declared_range)):
        return fast
    run = _Run(exp, log, controller, precomp, declared_range)
    n = exp.ticks
    for k in range(n):
        y, u = run.tick(k)
        if progress is not None and k % 1000 == 0:
            progress(k, n)
        if bound is not None and _beyond(y, u, bound):
            return run.result(k + 1, k)
    return run.result(n, None)


class _Run:
    """The one-process executor of the loop kernel: what the plant, controller and
    precompensator services do from bus messages, done here from variables."""

    def __init__(self, exp: Experiment, log: Callable[[str, dict[str, Any]], None] | None,
                 controller: Any, precomp: Any, declared_range: bool = True) -> None:
        self.exp, self.log, self.keys = exp, log, Keys(exp.loop)
        self.plant = build_plant(exp.plant_model, exp.ts, exp.plant_params)
        self.ctrls = {c.name: build_controller(c.algorithm, exp.ts, c.params, c.arith)
                      for c in exp.controllers}
        if controller is not None:
            self.ctrls[exp.owner] = controller
        self.seats = {name: loop.seat(c, name) for name, c in self.ctrls.items()}
        self.alive = frozenset(self.ctrls)  # one process: every controller is always there
        act = loop.actuator_for(exp.actuator, self.plant.input_range if declared_range else (None, None))
        self.drive, self.policy = loop.start(exp.owner, act), loop.Policy()
        self.events = exp.plant_events_by_tick()
        n = exp.ticks
        self.ys, self.us, self.rs = np.empty(n), np.empty(n), np.empty(n)
        self.outs: dict[str, list] = defaultdict(list)
        self.truths: dict[str, list] = defaultdict(list)
        self.ps = self.plant.initial_state()
        self.pspec = pspec = exp.precomp_on
        self.pre = (precomp or build_precomp(pspec.arith, pspec.params, exp.ts)) if pspec else None
        self.qs = self.pre.initial_state() if self.pre is not None else None  # from rest: b̂ = b0
        self.rk = exp.reference_signal().series(n + (self.pre.m if self.pre else 0)).tolist()
        self.join_k = loop.tick_of(pspec.join_t, exp.ts) if pspec is not None else None
        self.leave_k = loop.tick_of(pspec.leave_t, exp.ts) if pspec is not None else None
        self.holding = False  # b̂ held after a scheduled join, until the controller uses rf
        self.ramp, self.ramp_n = Ramp(), ramp_ticks(pspec.ramp, exp.ts) if pspec is not None else 0
        self.qfields: tuple[str, ...] = ()
        self.prev_outs: dict[str, dict[str, Any]] = {}
        self.last_truth: dict[str, float] | None = None
        self.saturated = 0

    def tick(self, k: int) -> tuple[float, float]:
        t = k * self.exp.ts
        self.drive, changes, _ = loop.apply_changes(self.drive, k, self.events.pop(k, []),
                                                    self.alive, self.policy)
        for ch in changes:
            self.plant = self.plant.with_params(**ch)
        y, r, truth = self.plant.output(self.ps, k), self.rk[k], self.plant.truth(self.ps)
        sp, rf_used = self._setpoint(k, t, r, y)
        owner, epoch = self.drive.owner, self.drive.epoch
        step_outs = {name: self._controller(name, k, t, sp, y, owner) for name in self.ctrls}
        self.prev_outs = step_outs
        out = step_outs[owner]
        self.drive, u, clipped = loop.actuate(self.drive, out["u"])
        self.saturated += bool(clipped)
        if self.log is not None:
            self._log(k, t, y, r, truth, out["u"], u, owner, epoch, step_outs, rf_used)
        self.ps = self.plant.step(self.ps, u, k)
        self.ys[k], self.us[k], self.rs[k] = y, u, r
        _record(self.outs, out, k)  # the owner's outputs: after a swap to another algorithm, other fields
        _record(self.truths, truth, k)
        return y, u

    def _controller(self, name: str, k: int, t: float, sp: float, y: float,
                    owner: str) -> dict[str, Any]:
        c = self.ctrls[name]
        s, _ = loop.on_y(self.seats[name], k, owner)  # one process: every y is a new tick
        src = loop.adopts_from(s, owner)
        if src is not None:
            s = loop.adopt(c, s, self.prev_outs.get(src))
        self.seats[name], out = loop.step(c, s, k, t, sp, y, owner)
        return out

    def _setpoint(self, k: int, t: float, r: float, y: float) -> tuple[float, int]:
        pre = self.pre
        phase = loop.precomp_phase(k, self.join_k, self.leave_k)
        if pre is None or phase == "before":
            return r, 0  # no precompensator (yet): the raw reference
        if phase == "after":  # it left: the set-point ramps back to r
            self.ramp, sp, rf_used = loop.setpoint(self.ramp, r, None, self.ramp_n)
            for f in self.qfields:
                self.outs[f"precomp.{f}"].append(math.nan)
            return sp, rf_used
        if k == self.join_k:  # scheduled: the controller uses rf from this very tick
            self.qs, self.holding = loop.join_state(pre, k, self.rk[k - 1])
        if self.holding and loop.adapts(self.holding, k, pre.lag, self.join_k):
            self.holding = False
        self.qs, qout = loop.precomp_step(pre, self.qs, self.rk[k + pre.m], y, self.holding)
        self.ramp, sp, rf_used = loop.setpoint(self.ramp, r, qout["rf"], self.ramp_n)
        if self.log is not None:
            self.log(self.keys.rf(self.pspec.name), messages.rf_msg(k, t, sp))
            self.log(self.keys.precomp_state(self.pspec.name), messages.state_msg(k, t, qout))
        self.qfields = tuple(qout)
        for f, v in qout.items():
            col = self.outs[f"precomp.{f}"]
            col.extend([math.nan] * (k - len(col)))  # nan before a join
            col.append(v)
        return sp, rf_used

    def _log(self, k: int, t: float, y: float, r: float, truth: dict[str, float], u_cmd: float,
             u: float, owner: str, epoch: int, step_outs: dict[str, dict[str, Any]],
             rf_used: int) -> None:
        """The payloads the services publish for tick k, in their order."""
        assert self.log is not None
        keys, log = self.keys, self.log
        log(keys.y, messages.y_msg(k, t, y, owner, epoch))
        if truth != self.last_truth:  # as the plant service: on change only
            log(keys.truth, messages.truth_msg(k, t, truth))
            self.last_truth = truth
        log(keys.r, messages.r_msg(k, t, r))
        log(keys.u(owner), messages.u_msg(k, t, u_cmd, owner, epoch))
        for name, o in step_outs.items():
            log(keys.state(name), messages.state_msg(k, t, loop.state_fields(o, name == owner, rf_used)))
        log(keys.applied, messages.applied_msg(k, t, u, owner))

    def result(self, m: int, stop: int | None) -> SimResult:
        for cols in (self.outs, self.truths):
            for col in cols.values():
                col.extend([math.nan] * (m - len(col)))
        return SimResult(np.arange(m) * self.exp.ts, self.ys[:m], self.us[:m], self.rs[:m],
                         {f: np.asarray(v) for f, v in self.outs.items()},
                         {f: np.asarray(v) for f, v in self.truths.items()}, self.saturated, stop)


def _record(cols: dict[str, list], row: dict[str, Any], k: int) -> None:
    """Append tick k's ``row`` to per-field columns; a field missing at a tick is nan there."""
    for f, v in row.items():
        col = cols[f]
        if len(col) < k:
            col.extend([math.nan] * (k - len(col)))
        col.append(v)
    for f, col in cols.items():
        if len(col) == k and not f.startswith("precomp.") and f not in row:
            col.append(math.nan)


def _batch(exp: Experiment, bound: float | None = None, declared_range: bool = True
           ) -> SimResult | None:
    """A C batch loop, for the experiments one covers (registry ``batch``: MRAC in float64 or the
    C31 listing, on an LTI first-order plant), with no events or precompensator. Same bits as the
    step-by-step loop, and it stops at the same tick when y or u leaves ``bound``. The C loops
    know no actuator limits: a run whose u reached them is run again step by step."""
    spec = exp.controller
    kind = controller_entry(spec.algorithm, spec.arith).batch
    if (len(exp.controllers) != 1 or not kind or PLANTS[exp.plant_model].batch != "lti"
            or exp.plant_events or exp.precomp_on is not None):
        return None
    plant = build_plant(exp.plant_model, exp.ts, exp.plant_params)
    if not plant.lti:
        return None
    res = (_batch_c31 if kind == "c31" else _batch_f64)(exp, plant, bound)
    act = loop.actuator_for(exp.actuator, plant.input_range if declared_range else (None, None))
    if res is not None and not _within(res.u, act):
        return None
    return res


def _within(u: np.ndarray, act: Actuator) -> bool:
    """No u the actuator would have cut (a nan is cut by nothing, as in Actuator.apply)."""
    with np.errstate(invalid="ignore"):
        return not ((act.u_max is not None and np.any(u > act.u_max))
                    or (act.u_min is not None and np.any(u < act.u_min)))


def _batch_f64(exp: Experiment, plant: Any, bound: float | None) -> SimResult | None:
    from services.kernels.f64 import mrac_loop

    spec = exp.controller
    ctrl = build_controller(spec.algorithm, exp.ts, spec.params)
    r = exp.reference_signal().series(exp.ticks)
    o = mrac_loop(ctrl, plant.phi, plant.gam, plant.load, plant.y0, r, bound)
    m = len(o["y"])
    stop = m - 1 if bound is not None and m and _beyond(o["y"][-1], o["u"][-1], bound) else None
    truth = plant.truth(plant.initial_state())
    return SimResult(np.arange(m) * exp.ts, o["y"], o["u"], r[:m],
                     {f: o[f] for f in ("u", "theta1", "theta2", "ym", "e", "clamps")},
                     {f: np.full(m, v) for f, v in truth.items()}, 0, stop)


def _batch_c31(exp: Experiment, plant: Any, bound: float | None) -> SimResult | None:
    """The paper's C31 listing (``arith = "c31"``) in the C loop ``c31_mrac_run``: the outputs
    ``C31MracController.step`` publishes, tick by tick, with the same bits; None (the step path
    runs) where that path would raise on a non-finite ADC or reference value."""
    from services.algorithms.chips.c31_mrac import C31MracController

    spec = exp.controller
    ctrl = build_controller(spec.algorithm, exp.ts, spec.params, spec.arith)
    if not isinstance(ctrl, C31MracController):
        return None
    r = exp.reference_signal().series(exp.ticks)
    k = ctrl.units_per_volt
    o = ctrl.kernel().run(plant.phi, plant.gam, r, units_per_volt=k, y0=plant.y0,
                           load=plant.load, bound=bound)
    if o is None:
        return None
    m = len(o["y"])
    u = o["u_int"] / k  # as the step: u_int / units_per_volt, in IEEE double
    stop = m - 1 if bound is not None and m and _beyond(o["y"][-1], u[-1], bound) else None
    # C long arrays: int64 here (LP64), as np.asarray makes the step path's Python ints
    i64 = {f: o[f] if o[f].dtype == np.int64 else o[f].astype(np.int64)
           for f in ("u_int", "cycles", "overflows", "underflows", "fix_saturations",
                     "adc_saturated")}
    outs = {"u": u, "theta1": o["theta1"], "theta2": o["theta2"], "ym": o["sal_act"] / k,
            "e": o["error"] / k, "u_int": i64["u_int"], "cycles": i64["cycles"],
            "utilization": i64["cycles"] * ctrl.cycle_s / ctrl.ts,
            **{f: i64[f] for f in ("overflows", "underflows", "fix_saturations",
                                   "adc_saturated")}}
    truth = plant.truth(plant.initial_state())
    return SimResult(np.arange(m) * exp.ts, o["y"], u, r[:m], outs,
                     {f: np.full(m, v) for f, v in truth.items()}, 0, stop)


def simulate_to_mcap(exp: Experiment, out: Path, progress: Callable[[int, int], None] | None = None
                     ) -> SimResult:
    """``simulate`` writing the log the bus run would: log_time is the loop's time after the
    wall clock at the start (services/logger/mcap_io.LoopTime), as the logger writes it."""
    from services.logger.mcap_io import LoopTime, McapLog

    out.parent.mkdir(parents=True, exist_ok=True)
    clock = LoopTime(time.time_ns(), exp.ts, exp.duration + 3600.0)
    with McapLog(out, publishers=publishers(exp)) as m:

        def log(key: str, msg: dict[str, Any]) -> None:
            m.write(key, msg, clock.of(msg))

        res = simulate(exp, log, progress)
        done = {"state": "done", "k": exp.ticks, "service": "simulate"}
        m.write(Keys(exp.loop).status, done, clock.of(done))
    return res
