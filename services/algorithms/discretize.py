"""Exact zero-order-hold sampling, shared by the plants and the controllers' reference models."""

from __future__ import annotations

import functools
import math

import numpy as np


def zoh_first_order(a: float, b: float, ts: float) -> tuple[float, float]:
    """Exact ZOH of ``b/(s+a)``: ``y+ = φ y + Γ u`` (closed form; equals scipy's cont2discrete)."""
    if a == 0.0:
        return 1.0, b * ts
    return math.exp(-a * ts), -b / a * math.expm1(-a * ts)


@functools.lru_cache(maxsize=4096)  # a pure function, ~1 ms of scipy a call: a sweep asks it often
def zoh_first_order_scipy(a: float, b: float, ts: float) -> tuple[float, float]:
    """The same through ``scipy.signal.cont2discrete`` (what the LTI plant uses once)."""
    from scipy import signal  # 0.8 s to import: only where a plant is stepped, not checked

    ad, bd, _, _, _ = signal.cont2discrete(
        (np.array([[-a]]), np.array([[b]]), np.eye(1), np.zeros((1, 1))), ts, method="zoh"
    )
    return float(ad[0, 0]), float(bd[0, 0])
