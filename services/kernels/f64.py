"""float64 batch kernels: a whole closed loop stepped in C over numpy arrays (``simulate``).

The C performs the same IEEE operations in the same order as the pure-Python step functions
(tests/test_kernels_f64.py checks equality to the last bit), so the fast path changes no number.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.kernels._ckernels import ffi, lib


def mrac_params(p: Any):
    """The C struct of an MRAC's parameters (services/algorithms/controllers/mrac.py: MracParams)."""
    cp = ffi.new("mrac_f64_params *")
    cp.ts, cp.gamma, cp.alpha, cp.p, cp.km, cp.g = p.ts, p.gamma, p.alpha, p.p, p.km, p.g
    cp.normalized = int(p.normalized)
    cp.th1_lo, cp.th1_hi = p.theta1_bounds
    cp.th2_lo, cp.th2_hi = p.theta2_bounds
    return cp


def mrac_loop(p: Any, phi: float, gam: float, load: float, y0: float,
              r: np.ndarray, bound: float | None = None) -> dict[str, np.ndarray]:
    """MRAC on ``y+ = phi y + gam (u + load)``: per-tick y, u, ym, e, theta1, theta2 and clamps
    (the projection's running count, as the Python step reports it).

    ``bound``: the loop stops at the first tick whose y or u is non-finite or beyond
    [-bound, bound]; the arrays end at that tick (``len(out["y"]) < len(r)`` tells it stopped
    early, or it stopped on the last tick: check that tick)."""
    r = np.ascontiguousarray(r, dtype=float)
    if not np.all(np.isfinite(r)):
        raise ValueError("the reference must be finite")
    if bound is not None and not bound >= 0:
        raise ValueError(f"bound: expected a number >= 0, got {bound}")
    n = r.size
    cs = ffi.new("mrac_f64_state *")
    cs.theta1, cs.theta2 = p.theta1_0, p.theta2_0
    out = {k: np.empty(n) for k in ("y", "u", "ym", "theta1", "theta2", "clamps")}
    buf = {k: ffi.from_buffer("double[]", v) for k, v in out.items()}
    m = lib.mrac_f64_run(mrac_params(p), cs, phi, gam, load, y0, ffi.from_buffer("double[]", r),
                         n, math.nan if bound is None else float(bound), buf["y"], buf["u"],
                         buf["ym"], buf["theta1"], buf["theta2"], buf["clamps"])
    out = {k: v[:m] for k, v in out.items()}
    out["clamps"] = out["clamps"].astype(np.int64)
    out["e"] = out["y"] - out["ym"]
    return out


def precomp_run(pre, r_ahead: np.ndarray, y: np.ndarray, rf0: float = 0.0
                ) -> dict[str, np.ndarray]:
    """A ``Precompensator`` over arrays of r_{t+m} and y_t (a replay): rf, bhat, e per sample."""
    r_ahead = np.ascontiguousarray(r_ahead, dtype=float)
    y = np.ascontiguousarray(y, dtype=float)
    if r_ahead.shape != y.shape:
        raise ValueError("r_ahead and y must have the same length")
    cp = ffi.new("precomp_f64_params *")
    cp.gamma, cp.bmin, cp.bmax, cp.lag = pre.gamma, pre.bmin, pre.bmax, pre.lag
    cs = ffi.new("precomp_f64_state *")
    lib.precomp_f64_init(cp, cs, float(pre.b0), float(rf0))
    out = {k: np.empty(y.size) for k in ("rf", "bhat", "e")}
    if lib.precomp_f64_run(cp, cs, ffi.from_buffer("double[]", r_ahead),
                           ffi.from_buffer("double[]", y), y.size,
                           *(ffi.from_buffer("double[]", out[k]) for k in ("rf", "bhat", "e"))):
        raise ValueError(f"lag {pre.lag} outside 1..64")
    return out
