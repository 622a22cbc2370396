"""Run metrics from a log: IAE, ISE, per reference step rise time, settling time, overshoot, IAE
and ISE, final parameters, counts, tick gaps; where a log the logger could not close ends;
messages whose ticks are no ticks of the run (ignored, counted)."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.core.keys import MAX_TICK, is_per_tick
from services.core.topics import topic_of
from services.logger.mcap_io import scan_mcap
from services.offline.diverged import BOUND, THETA_BOUND, divergence
from services.offline.handovers import handovers
from services.offline.metrics import Step, iae, ise, max_overshoot, plateaus, step_metrics, step_overshoots
from services.offline.runs import loop_arrays, loops, split_key, tick_limit, tick_problem

_MAX_LISTED = 1000  # cap on listed missing ticks so a dead topic cannot bloat the summary


def tick_gaps(ks: Sequence[int]) -> dict[str, Any]:
    """Ticks missing between the first and last k of one topic.

    The stride is the median spacing of distinct ticks (1 for per-tick topics, N for topics
    decimated by N); each spacing d counts round(d/stride) - 1 missing ticks.
    """
    arr = np.asarray(ks, dtype=np.int64)
    uniq = np.unique(arr)
    res: dict[str, Any] = {"first_k": None, "last_k": None, "stride": None, "missing": 0,
                           "missing_ticks": [], "duplicates": int(arr.size - uniq.size),
                           "out_of_order": int(np.sum(np.diff(arr) < 0))}
    if uniq.size == 0:
        return res
    res["first_k"], res["last_k"] = int(uniq[0]), int(uniq[-1])
    if uniq.size < 2:
        return res
    d = np.diff(uniq)
    stride = max(1, int(round(float(np.median(d)))))
    res["stride"] = stride
    per_gap = np.maximum((d + stride // 2) // stride - 1, 0)  # exact integers, even for 2^62
    res["missing"] = sum(int(m) for m in per_gap[per_gap > 0])  # a Python int cannot overflow
    if stride == 1 and res["missing"]:
        gap_at = np.flatnonzero(d > 1)
        listed: list[int] = []
        for i in gap_at:  # never more than the cap: a gap can be 2^62 ticks wide
            lo, hi = int(uniq[i]) + 1, int(uniq[i + 1])
            listed.extend(range(lo, min(hi, lo + _MAX_LISTED - len(listed))))
            if len(listed) >= _MAX_LISTED:
                break
        res["missing_ticks"] = listed[:_MAX_LISTED]
    return res


def _empty_rejects(key: str, msgs: Sequence[dict[str, Any]]) -> bool:
    """A ``rejects/*`` key (docs/topics.md) all of whose messages count no rejection."""
    s = split_key(key)
    if s is None or not s[1].startswith("rejects/"):
        return False
    return not any(isinstance(v, int) and not isinstance(v, bool) and v > 0
                   for m in msgs for n, v in m.items() if n not in ("k", "t"))


def _last_finite(a: np.ndarray | None) -> float | None:
    if a is None:
        return None
    f = a[np.isfinite(a)]
    return float(f[-1]) if f.size else None


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None  # JSON-safe


def _max_of(vals: Any) -> float | None:
    got = [v for v in vals if v is not None]
    return max(got) if got else None


def _initial_step(resp: np.ndarray, r: np.ndarray) -> float | None:
    """Start value of the response when it starts away from r (>1% of max |r|)."""
    fy, fr = resp[np.isfinite(resp)], r[np.isfinite(r)]
    if not fy.size or not fr.size:
        return None
    tol = 0.01 * max(float(np.max(np.abs(fr))), 1e-12)
    return float(fy[0]) if abs(fy[0] - fr[0]) > tol else None


def _steps(t: np.ndarray, y: np.ndarray | None, ym: np.ndarray | None,
           r: np.ndarray | None) -> dict[str, Any]:
    """Per reference step: overshoot, settling and rise of y (and of y_m), IAE and ISE; and the
    worst of each over the steps."""
    out: dict[str, Any] = {}
    steps_y: list[Step] = []
    steps_m: list[Step] = []
    per_step = []
    if r is not None and y is not None:
        steps_y = step_overshoots(t, y, r, initial_from=_initial_step(y, r))
        per_step = step_metrics(t, y, r, ym, initial_from=_initial_step(y, r))  # same windows
    if r is not None and ym is not None:
        steps_m = step_overshoots(t, ym, r, initial_from=_initial_step(ym, r))
    out["overshoot_y_pct"] = _num(max_overshoot(steps_y))
    out["overshoot_ym_pct"] = _num(max_overshoot(steps_m))
    by_t = {(s["t"], s["r_to"]): s["overshoot_pct"] for s in steps_m}
    settle_m = {(s["t"], s["r_to"]): s["settling_s"] for s in steps_m}
    out["steps"] = [{"t": s["t"], "r_from": s["r_from"], "r_to": s["r_to"],
                     "overshoot_y_pct": _num(s["overshoot_pct"]),
                     "overshoot_ym_pct": _num(by_t.get((s["t"], s["r_to"]), math.nan)),
                     "settling_y_s": _num(s["settling_s"]),
                     "settling_ym_s": _num(settle_m.get((s["t"], s["r_to"]), math.nan)),
                     "rise_y_s": _num(m["rise_s"]), "iae": _num(m["iae"]), "ise": _num(m["ise"])}
                    for s, m in zip(steps_y, per_step, strict=True)]
    out["settling_y_s"] = _max_of(s["settling_y_s"] for s in out["steps"])
    out["settling_ym_s"] = _max_of(s["settling_ym_s"] for s in out["steps"])
    out["rise_y_s"] = _max_of(s["rise_y_s"] for s in out["steps"])
    return out


def _tick_checks(log: dict[str, list[dict[str, Any]]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Per tick-keyed topic: its gaps over the run's ticks, and the messages not read (a tick
    that is no tick of the run, by reason, and ``duplicate_tick``)."""
    out: dict[str, Any] = {"gaps": {}, "ignored": {}}
    limits: dict[str, int] = {}
    for key, msgs in log.items():
        s = split_key(key)
        if not msgs or (s and not is_per_tick(s[1])):
            continue
        if s is None:  # another writer's topic: ticks only where every message has one
            if not all(tick_problem(m.get("k")) is None for m in msgs):
                continue
            limit = MAX_TICK
        else:
            limit = limits[s[0]] = limits.get(s[0]) or tick_limit(log, s[0])
        ks, bad = [], Counter[str]()
        declared = s is not None and topic_of(s[1]) is not None
        for m in msgs:
            why = tick_problem(m.get("k"), limit)
            if why is None:
                ks.append(m["k"])
            elif declared or "k" in m:  # an undeclared key's message without k: no tick at all
                bad[why] += 1
        if ks:
            out["gaps"][key] = g = tick_gaps(ks)
            if g["duplicates"]:
                bad["duplicate_tick"] = g["duplicates"]
        if bad:
            out["ignored"][key] = dict(bad)
    return out["gaps"], out["ignored"]


def summarize(path: str | Path, loop: str | None = None, bound: float = BOUND,
              theta_bound: float = THETA_BOUND) -> dict[str, Any]:
    """JSON-ready summary of one loop of a log (all values None when not computable).

    Keys: loop, n_ticks, duration_s, iae (of y - ym, trapezoid, V*s), ise (of y - ym, V²*s),
    overshoot_y_pct, overshoot_ym_pct, settling_y_s, settling_ym_s, rise_y_s (max over reference
    steps), steps (per step: t, r_from, r_to, overshoot_y_pct, overshoot_ym_pct, settling_y_s,
    settling_ym_s, rise_y_s (10-90 %), iae and ise over the step's window, of y - ym, else of
    r - y: ``metrics.step_metrics``), final (theta1,
    theta2, bhat, static_gain), diverged (None, or the first tick that left every sane range:
    {k, t, why}, services/offline/diverged.py: y or u beyond ``bound``, an adapted parameter beyond
    ``theta_bound``, a non-finite value, a non-finite u the plant rejected), handovers
    (services/offline/handovers.py), supervisor (the run/supervisor events of `up`: deaths and
    restarts), counts (messages per topic, whole file;
    a rejects/* topic only when it counts a rejection),
    gaps (tick_gaps per tick-keyed topic, over the ticks of the run), ignored (per tick-keyed topic,
    the messages whose tick is no tick of the run, by ``runs.tick_problem`` reason, and
    ``duplicate_tick``: a tick that came again; none of them is read) and truncated (None, or where
    a file the logger could not close ends: last_k, last_t, messages, end_byte, size, note).
    """
    log, end = scan_mcap(path)
    a = loop_arrays(log, loop=loop)
    names = loops(log)
    t, y, ym, r = a["t"], a.get("y"), a.get("ym"), a.get("r")
    out: dict[str, Any] = {"loop": loop or (names[0] if names else None),
                           "n_ticks": int(a["k"].size)}
    ft = t[np.isfinite(t)]
    out["duration_s"] = float(ft[-1] - ft[0]) if ft.size else None
    out["iae"] = _num(iae(t, y, ym)) if y is not None and ym is not None else None
    out["ise"] = _num(ise(t, y, ym)) if y is not None and ym is not None else None
    out.update(_steps(t, y, ym, r))
    out["plateaus"] = plateaus(t, y, r) if r is not None and y is not None else []
    out["final"] = {name: _last_finite(a.get(name))
                    for name in ("theta1", "theta2", "bhat", "bstar", "static_gain") if name in a}
    out["handovers"] = handovers(log, out["loop"]) if out["loop"] else []
    out["supervisor"] = log.get(f"adaptlab/{out['loop']}/run/supervisor", [])[:1000]
    timing = log.get(f"adaptlab/{out['loop']}/plant/timing", [])
    if timing:  # realtime: the plant's last word on its periods
        out["timing"] = {k: v for k, v in timing[-1].items() if k not in ("k", "t")}
    # a rejects/* key whose messages count nothing is a service's final word "none": not listed
    out["counts"] = {key: len(msgs) for key, msgs in log.items() if not _empty_rejects(key, msgs)}
    out["gaps"], out["ignored"] = _tick_checks(log)
    out["diverged"] = divergence(log, out["loop"], None, bound, theta_bound) if out["loop"] else None
    out["truncated"] = None if end.complete else {
        "last_k": end.last_k, "last_t": end.last_t, "messages": end.messages,
        "end_byte": end.end_byte, "size": end.size, "note": end.note()}
    return out
