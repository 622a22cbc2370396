"""The FIR control law the Lagrange controller and the adaptive compensator share.

``u_k = clip(Σ_i g_i e_{k-i} + offset_k)`` (thesis eq. 2.55, the realized ``G_c(q)``), the
desired output ``y_m = G_d(q) r`` for comparison, and the bumpless take-over: at a handover the
difference between the previous owner's u and this controller's own ``G_c e`` becomes an offset
that decays by ``e^{-ts/bumpless_tau}`` per tick (``bumpless_tau = 0``: none, u may jump).
Pure functions; each controller holds its own state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from operator import mul
from typing import Any


def offset_decay(ts: float, bumpless_tau: Any) -> float:
    """The take-over offset's factor per tick; ValueError naming ``bumpless_tau``."""
    tau = bumpless_tau
    if isinstance(tau, bool) or not isinstance(tau, int | float) or not math.isfinite(tau) or tau < 0:
        raise ValueError(f"bumpless_tau = {tau!r}: must be a finite number of seconds >= 0")
    return math.exp(-ts / tau) if tau > 0 else 0.0


def error_window(past: tuple[float, ...], e: float, n_taps: int) -> tuple[float, ...]:
    """``(e_k, e_{k-1}, ..., e_{k-N+1})``; after a re-design with another N the oldest error is
    held (or dropped) so the window fits the new taps."""
    need = n_taps - 1
    if len(past) != need:
        past = past[:need] + (past[-1] if past else 0.0,) * max(0, need - len(past))
    return (e, *past)


def fir(taps: Sequence[float], window: Sequence[float]) -> float:
    """``G_c e``: the taps times the error window."""
    return sum(map(mul, taps, window))


def desired(num: Sequence[float], den: Sequence[float], r_past: tuple[float, ...],
            ym_past: tuple[float, ...], r: float) -> tuple[float, tuple, tuple]:
    """``ym_k = G_d(q) r_k`` (``num`` with the delay's zeros in front, ``den`` without its
    leading 1) and the histories for the next tick."""
    rs = (r, *r_past)[: len(num)]
    rs = rs + (0.0,) * (len(num) - len(rs))
    ys = ym_past[: len(den)] + (0.0,) * max(0, len(den) - len(ym_past))
    ym = sum(map(mul, num, rs)) - sum(map(mul, den, ys))
    return ym, rs, (ym, *ys)[: len(den)]


def takeover_offset(owner_out: dict[str, Any], u_own: float, decay: float) -> float | None:
    """The offset that makes the first u after a take-over the previous owner's last one; None
    when there is none to carry (no decay, or no finite u in what the owner published)."""
    u = owner_out.get("u")
    if decay == 0.0 or isinstance(u, bool) or not isinstance(u, int | float) or not math.isfinite(u):
        return None
    return float(u) - u_own
