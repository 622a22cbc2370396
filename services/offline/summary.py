"""Run metrics from a log: IAE, step overshoots, final parameters, counts, tick gaps."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.core.keys import is_per_tick
from services.logger.mcap_io import read_mcap
from services.offline.metrics import Step, iae, plateaus, step_overshoots
from services.offline.runs import loop_arrays, loops, split_key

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
    res["missing"] = int(np.sum(np.maximum(np.rint(d / stride).astype(np.int64) - 1, 0)))
    if stride == 1 and res["missing"]:
        gap_at = np.flatnonzero(d > 1)
        listed: list[int] = []
        for i in gap_at:
            listed.extend(range(int(uniq[i]) + 1, int(uniq[i + 1])))
            if len(listed) >= _MAX_LISTED:
                break
        res["missing_ticks"] = listed[:_MAX_LISTED]
    return res


def _last_finite(a: np.ndarray | None) -> float | None:
    if a is None:
        return None
    f = a[np.isfinite(a)]
    return float(f[-1]) if f.size else None


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None  # JSON-safe


def _max_overshoot(steps: list[Step]) -> float | None:
    vals = [s["overshoot_pct"] for s in steps if math.isfinite(s["overshoot_pct"])]
    return max(vals) if vals else None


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


def summarize(path: str | Path, loop: str | None = None) -> dict[str, Any]:
    """JSON-ready summary of one loop of a log (all values None when not computable).

    Keys: loop, n_ticks, duration_s, iae (of y - ym, trapezoid, V*s), overshoot_y_pct,
    overshoot_ym_pct, settling_y_s, settling_ym_s (max over reference steps), steps (per step: t,
    r_from, r_to, overshoot_y_pct, overshoot_ym_pct, settling_y_s, settling_ym_s), final (theta1,
    theta2, bhat, static_gain), counts (messages per topic, whole file) and gaps (tick_gaps per
    tick-keyed topic).
    """
    log = read_mcap(path)
    a = loop_arrays(log, loop=loop)
    names = loops(log)
    t, y, ym, r = a["t"], a.get("y"), a.get("ym"), a.get("r")
    out: dict[str, Any] = {"loop": loop or (names[0] if names else None),
                           "n_ticks": int(a["k"].size)}
    ft = t[np.isfinite(t)]
    out["duration_s"] = float(ft[-1] - ft[0]) if ft.size else None
    out["iae"] = _num(iae(t, y, ym)) if y is not None and ym is not None else None
    steps_y: list[Step] = []
    steps_m: list[Step] = []
    if r is not None and y is not None:
        steps_y = step_overshoots(t, y, r, initial_from=_initial_step(y, r))
    if r is not None and ym is not None:
        steps_m = step_overshoots(t, ym, r, initial_from=_initial_step(ym, r))
    out["overshoot_y_pct"] = _max_overshoot(steps_y)
    out["overshoot_ym_pct"] = _max_overshoot(steps_m)
    by_t = {(s["t"], s["r_to"]): s["overshoot_pct"] for s in steps_m}
    settle_m = {(s["t"], s["r_to"]): s["settling_s"] for s in steps_m}
    out["steps"] = [{"t": s["t"], "r_from": s["r_from"], "r_to": s["r_to"],
                     "overshoot_y_pct": _num(s["overshoot_pct"]),
                     "overshoot_ym_pct": _num(by_t.get((s["t"], s["r_to"]), math.nan)),
                     "settling_y_s": _num(s["settling_s"]),
                     "settling_ym_s": _num(settle_m.get((s["t"], s["r_to"]), math.nan))}
                    for s in steps_y]
    out["settling_y_s"] = _max_of(s["settling_y_s"] for s in out["steps"])
    out["settling_ym_s"] = _max_of(s["settling_ym_s"] for s in out["steps"])
    out["plateaus"] = plateaus(t, y, r) if r is not None and y is not None else []
    out["final"] = {name: _last_finite(a.get(name))
                    for name in ("theta1", "theta2", "bhat", "bstar", "static_gain") if name in a}
    timing = log.get(f"adaptlab/{out['loop']}/plant/timing", [])
    if timing:  # realtime: the plant's last word on its periods
        out["timing"] = {k: v for k, v in timing[-1].items() if k not in ("k", "t")}
    out["counts"] = {key: len(msgs) for key, msgs in log.items()}
    out["gaps"] = {}
    for key, msgs in log.items():
        s = split_key(key)
        if not msgs or (s and not is_per_tick(s[1])):
            continue
        ks = [m.get("k") for m in msgs]
        if all(isinstance(k, int) and not isinstance(k, bool) for k in ks):
            out["gaps"][key] = tick_gaps(ks)  # type: ignore[arg-type]
    return out
