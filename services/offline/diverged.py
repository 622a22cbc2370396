"""Where a logged run left every sane range (issue 21, item 5): the first tick at which y or u
went non-finite (the plant counts a non-finite u it rejects on rejects/plant), |y| or |u| went
beyond ``bound`` (the sweeps' divergence rule, services/offline/sweep_run.py), or an adapted
parameter (θ1, θ2, b̂) went non-finite or beyond ``theta_bound``."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from services.core.keys import Keys

BOUND = 1e6  # |y| or |u| beyond this: diverged (sweep_run.DEFAULT_BOUND)
THETA_BOUND = 1e6  # |θ| beyond this: the adaptation ran away
ADAPTED = ("theta1", "theta2", "bhat")


def _bad(v: Any, bound: float) -> bool:
    """None is how a log holds a non-finite number (services/logger/mcap_io.py)."""
    if v is None:
        return True
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False  # not a number at all: the analysis's own checks count it
    return not abs(v) <= bound  # nan: beyond


def _first(msgs: Iterable[Mapping[str, Any]], fields: tuple[str, ...], bound: float,
           topic: str) -> tuple[int, float | None, str] | None:
    for m in msgs:
        k = m.get("k")
        if not isinstance(k, int) or isinstance(k, bool) or k < 0:
            continue
        for f in fields:
            if f in m and _bad(m[f], bound):
                v = m[f]
                what = "non-finite" if v is None or not math.isfinite(v) else f"{v:.4g}"
                return k, _t(m), f"{topic}.{f} = {what}"
    return None


def _t(m: Mapping[str, Any]) -> float | None:
    t = m.get("t")
    return float(t) if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t) else None


def divergence(log: Mapping[str, list[dict[str, Any]]], loop: str, ts: float | None = None,
               bound: float = BOUND, theta_bound: float = THETA_BOUND) -> dict[str, Any] | None:
    """``{k, t, why}`` of the first tick that diverged, or None for a sane run."""
    root = f"adaptlab/{loop}/"
    found: list[tuple[int, float | None, str]] = []
    checks = [("plant/y", ("y",), bound), ("plant/applied", ("u",), bound)]
    checks += [(key.removeprefix(root), ADAPTED, theta_bound) for key in log
               if key.startswith(root) and key.endswith("/state")]
    for rest, fields, b in checks:
        hit = _first(log.get(root + rest, []), fields, b, rest)
        if hit is not None:
            found.append(hit)
    u_key = f"{Keys(loop).u()}:non_finite"  # counted under the pattern (plant/u_inbox.py)
    for m in log.get(f"{root}rejects/plant", []):
        n = m.get(u_key)
        if isinstance(n, int) and n > 0 and isinstance(m.get("k"), int):
            found.append((m["k"], _t(m), "a non-finite u rejected by the plant"))
            break
    if not found:
        return None
    k, t, why = min(found, key=lambda f: f[0])
    if t is None and ts is not None:
        t = k * ts
    return {"k": k, "t": t, "why": why}


def headline(d: Mapping[str, Any] | None) -> str:
    """The line that goes on top of a summary or report: ``diverged at tick k (t = … s): why``."""
    if not d:
        return ""
    t = d.get("t")
    when = f" (t = {t:.6g} s)" if isinstance(t, int | float) else ""
    return f"diverged at tick {d.get('k')}{when}: {d.get('why')}"
