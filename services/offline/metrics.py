"""Run metrics, one copy each: forward fill, IAE, overshoot, reference steps, plateaus, b*.

Everything here works on plain arrays (a ``simulate`` result or a log's ``loop_arrays``), so the
summary of a logged run, the sweeps and the precompensator analysis measure the same way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypedDict

import numpy as np


class Step(TypedDict):
    t: float  # time of the first sample at the new reference value
    r_from: float
    r_to: float
    overshoot_pct: float
    settling_s: float  # from t until y stays within SETTLE_BAND of its move around its settled value


SETTLE_BAND = 0.02  # the textbook 2 % band, of the response's own move


def forward_fill(a: np.ndarray) -> np.ndarray:
    """Non-finite samples hold the last finite value before them (leading ones stay as they are)."""
    a = np.asarray(a, dtype=float)
    idx = np.where(np.isfinite(a), np.arange(a.size), 0)
    np.maximum.accumulate(idx, out=idx)
    return a[idx]


def finite_max(vals: Sequence[float]) -> float:
    """Largest finite value of ``vals`` (the worst overshoot over steps, say); nan if none."""
    fin = [float(v) for v in vals if math.isfinite(v)]
    return max(fin) if fin else math.nan


def max_overshoot(steps: Sequence[Step] | Sequence[StepMetrics]) -> float:
    """The largest overshoot over the steps (``step_overshoots``, ``step_metrics``) where y
    moved; nan if it moved in none (summary, sweeps)."""
    return finite_max([s["overshoot_pct"] for s in steps])


def iae(t: np.ndarray, y: np.ndarray, ym: np.ndarray) -> float:
    """Integral of |y - ym| dt by the trapezoid rule over samples where all are finite."""
    t, y, ym = (np.asarray(a, dtype=float) for a in (t, y, ym))
    ok = np.isfinite(t) & np.isfinite(y) & np.isfinite(ym)
    if ok.sum() < 2:
        return math.nan
    e = np.abs(y[ok] - ym[ok])
    return float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(t[ok])))


def overshoot(y: np.ndarray, r_step_from: float, r_step_to: float) -> float:
    """Percent by which ``y`` goes past ``r_step_to``, relative to the step size.

    Works for steps in either direction (a down-step overshoots below). 0 when ``y`` never
    passes the target; nan when ``y`` has no finite sample.
    """
    size = r_step_to - r_step_from
    if size == 0:
        raise ValueError("step of size zero has no overshoot")
    s = (np.asarray(y, dtype=float) - r_step_from) / size  # 0 before, 1 at the target
    s = s[np.isfinite(s)]
    if s.size == 0:
        return math.nan
    return float(max(0.0, s.max() - 1.0) * 100.0)


def changes(r: np.ndarray) -> np.ndarray:
    """Indices where a (forward-filled) reference takes a new value, relative to its scale."""
    r = forward_fill(r)
    if r.size < 2 or not np.isfinite(r).any():
        return np.zeros(0, dtype=int)
    first = int(np.argmax(np.isfinite(r)))
    scale = max(1.0, float(np.nanmax(np.abs(r))))
    return np.flatnonzero(np.abs(np.diff(r[first:])) > 1e-9 * scale) + first + 1


def step_windows(r: np.ndarray, min_hold: int = 3, initial_from: float | None = None
                 ) -> list[tuple[int, int, float]]:
    """(start, end, r_from) of every step of a piecewise-constant ``r``.

    A step is a change of ``r`` that then holds for at least ``min_hold`` samples (so a sampled
    ramp or sine yields none); its window runs to the next change, held or not. With
    ``initial_from``, the start of the record counts as a step from that value when ``r``
    starts elsewhere. Missing samples (nan) hold the previous value.
    """
    rf = forward_fill(r)
    if rf.size == 0 or not np.isfinite(rf).any():
        return []
    first = int(np.argmax(np.isfinite(rf)))
    starts = [int(i) for i in changes(rf)]
    ends = [*starts[1:], rf.size] if starts else []
    out = [(s, e, float(rf[s - 1])) for s, e in zip(starts, ends, strict=True) if e - s >= min_hold]
    if initial_from is not None and rf[first] != initial_from:
        out.insert(0, (first, starts[0] if starts else rf.size, float(initial_from)))
    return out


def settling_time(t: np.ndarray, y: np.ndarray, y_from: float, y_to: float,
                  band: float = SETTLE_BAND) -> float:
    """Time from ``t[0]`` to the first sample after which ``y`` stays within ``band`` of the move
    ``y_to - y_from`` around ``y_to``; nan when ``y`` does not move or is never inside."""
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    size = abs(y_to - y_from)
    if size == 0 or y.size == 0:
        return math.nan
    outside = np.flatnonzero(~(np.abs(y - y_to) <= band * size))  # nan counts as outside
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    return math.nan if last + 1 >= y.size else float(t[last + 1] - t[0])


def step_overshoots(t: np.ndarray, y: np.ndarray, r: np.ndarray, initial_from: float | None = None,
                    min_hold: int = 3) -> list[Step]:
    """Overshoot of ``y`` after every step of ``r`` (``step_windows``), past its own settled value.

    The overshoot is the textbook one of the *response*: how far ``y`` goes past the value it
    settles at within the window (its last finite sample), relative to how far it moved (from
    its value just before the step). A model with DC gain 1.414 answering a unit step settles at
    1.414, not at 1, so comparing with the reference would call a gain an overshoot. nan where
    ``y`` did not move. ``settling_s``: the 2 % settling time of the same move (``settling_time``).
    """
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    rf = forward_fill(r)
    out: list[Step] = []
    for i, end, r_from in step_windows(rf, min_hold, initial_from):
        win = y[i:end]
        fin = win[np.isfinite(win)]
        y_from = float(y[i - 1]) if i > 0 and np.isfinite(y[i - 1]) else r_from
        if fin.size == 0 or fin[-1] == y_from:
            pct = settle = math.nan
        else:
            pct = overshoot(win, y_from, float(fin[-1]))
            settle = settling_time(t[i:end], win, y_from, float(fin[-1]))
        out.append(Step(t=float(t[i]), r_from=r_from, r_to=float(rf[i]), overshoot_pct=pct,
                        settling_s=settle))
    return out


def plateaus(t: np.ndarray, y: np.ndarray, r: np.ndarray, *, tail: float = 0.1,
             tail_s: float | None = None, cut: np.ndarray | None = None, min_len: int = 3,
             extra: dict[str, np.ndarray] | None = None) -> list[dict[str, float]]:
    """Steady state per plateau of a piecewise-constant ``r`` (also cut where ``cut`` changes).

    Per plateau: ``t_start``, ``t_end``, ``r`` and ``e_ss``, the mean of ``r - y`` over the last
    ``tail`` fraction of the plateau (or its last ``tail_s`` seconds), plus the value of every
    array in ``extra`` at the plateau's start (``<name>``) and its tail mean (``<name>_tail``).
    Plateaus shorter than ``min_len`` samples are skipped. The thesis's Ilustr. 23-24 compare
    these errors; eq. 4.5 gives ``e_ss = (1 - b*) r`` without precompensator.
    """
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    rf = forward_fill(r)
    ok = np.isfinite(rf)
    if not ok.any():
        return []
    cuts = set(changes(rf).tolist())
    if cut is not None:
        cuts |= set((np.flatnonzero(np.diff(np.asarray(cut, dtype=float)) != 0) + 1).tolist())
    edges = [int(np.argmax(ok)), *sorted(cuts), rf.size]
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    out = []
    for i, j in zip(edges[:-1], edges[1:], strict=True):
        if j - i < min_len:
            continue
        n_tail = round(tail_s / dt) if tail_s is not None else round(tail * (j - i))
        a = max(i, j - max(1, n_tail))
        e = rf[a:j] - y[a:j]
        e = e[np.isfinite(e)]
        if not e.size:
            continue
        p = {"t_start": float(t[i]), "t_end": float(t[j - 1]), "r": float(rf[i]), "e_ss": float(e.mean())}
        for name, arr in (extra or {}).items():
            p[name] = float(arr[i])
            p[f"{name}_tail"] = float(np.mean(arr[a:j]))
        out.append(p)
    return out


def loop_static_gain(gc: float | np.ndarray, gp: float | np.ndarray) -> float | np.ndarray:
    """``b* = G_c(1) G_p(1)/(1 + G_c(1) G_p(1))`` (thesis eq. 4.4); integral action (G_c(1) = inf)
    gives 1. Elementwise on arrays."""
    gc, gp = np.asarray(gc, dtype=float), np.asarray(gp, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        b = np.where(np.isinf(gc), 1.0, gc * gp / (1.0 + gc * gp))
    return float(b) if b.ndim == 0 else b


def ise(t: np.ndarray, y: np.ndarray, ym: np.ndarray) -> float:
    """Integral of (y - ym)² dt by the trapezoid rule over samples where all are finite."""
    t, y, ym = (np.asarray(a, dtype=float) for a in (t, y, ym))
    ok = np.isfinite(t) & np.isfinite(y) & np.isfinite(ym)
    if ok.sum() < 2:
        return math.nan
    with np.errstate(over="ignore"):  # a diverged run's ISE is inf, said without a warning
        e2 = (y[ok] - ym[ok]) ** 2
        return float(np.sum(0.5 * (e2[1:] + e2[:-1]) * np.diff(t[ok])))


def _crossing(t: np.ndarray, s: np.ndarray, level: float) -> float:
    """Time ``s`` first reaches ``level`` (upwards), linearly interpolated; nan if never."""
    hit = np.flatnonzero(s >= level)  # nan compares False: never a crossing
    if hit.size == 0:
        return math.nan
    i = int(hit[0])
    if i == 0 or not np.isfinite(s[i - 1]):
        return float(t[i])
    return float(t[i - 1] + (level - s[i - 1]) / (s[i] - s[i - 1]) * (t[i] - t[i - 1]))


RISE_BAND = (0.1, 0.9)  # the textbook 10-90 % rise time


def rise_time(t: np.ndarray, y: np.ndarray, y_from: float, y_to: float,
              band: tuple[float, float] = RISE_BAND) -> float:
    """Time ``y`` takes from ``band[0]`` to ``band[1]`` of its move ``y_from -> y_to`` (either
    direction), each crossing the first one, linearly interpolated between samples; nan when
    ``y`` does not move or never reaches ``band[1]``."""
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    size = y_to - y_from
    if size == 0 or y.size == 0:
        return math.nan
    s = (y - y_from) / size  # 0 at the start, 1 at the target
    lo, hi = _crossing(t, s, band[0]), _crossing(t, s, band[1])
    return hi - lo if math.isfinite(lo) and math.isfinite(hi) else math.nan


class StepMetrics(TypedDict):
    t: float  # time of the first sample at the new reference value
    r_from: float
    r_to: float
    y_from: float  # y just before the step
    y_to: float  # y at the end of the step's window (its settled value)
    rise_s: float  # 10-90 % of y_from -> y_to
    settling_s: float  # 2 % band (settling_time)
    overshoot_pct: float  # past y_to, in % of the move (as step_overshoots)
    iae: float  # ∫|error| dt over the window; error = y - ym with a model/desired response, else r - y
    ise: float  # ∫error² dt over the window


def step_metrics(t: np.ndarray, y: np.ndarray, r: np.ndarray, ym: np.ndarray | None = None,
                 initial_from: float | None = None, min_hold: int = 3) -> list[StepMetrics]:
    """Rise time, 2 % settling time, overshoot, IAE and ISE of ``y`` per step of ``r``.

    Steps and the response's own move are those of ``step_overshoots`` (same windows, same
    ``y_from``/``y_to``, its overshoot and settling time). The error integrated over each window is
    ``y - ym`` when ``ym`` (a reference model's or a desired closed loop's response) is given, else
    the tracking error ``r - y``.
    """
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    rf = forward_fill(r)
    target = rf if ym is None else np.asarray(ym, dtype=float)
    wins = step_windows(rf, min_hold, initial_from)
    osh = step_overshoots(t, y, rf, initial_from, min_hold)
    out: list[StepMetrics] = []
    for (i, end, r_from), s in zip(wins, osh, strict=True):
        win = y[i:end]
        fin = win[np.isfinite(win)]
        y_from = float(y[i - 1]) if i > 0 and np.isfinite(y[i - 1]) else r_from
        y_to = float(fin[-1]) if fin.size else math.nan
        moved = fin.size > 0 and y_to != y_from
        out.append(StepMetrics(
            t=s["t"], r_from=s["r_from"], r_to=s["r_to"], y_from=y_from, y_to=y_to,
            rise_s=rise_time(t[i:end], win, y_from, y_to) if moved else math.nan,
            settling_s=s["settling_s"], overshoot_pct=s["overshoot_pct"],
            iae=iae(t[i:end], win, target[i:end]), ise=ise(t[i:end], win, target[i:end])))
    return out
