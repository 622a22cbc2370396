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
    """The same as ``scipy.signal.cont2discrete(..., method="zoh")`` (what the LTI plant uses
    once), bit for bit: the matrix exponential of ``ts [[-a, b], [0, 0]]`` that cont2discrete
    takes, called directly (scipy.linalg is 0.3 s of import, scipy.signal 1 s: every plant
    process paid it at start). tests/test_plant_reference_codec.py holds the two equal to the bit."""
    from scipy.linalg import expm  # only where a plant is stepped, not checked

    ms = expm(ts * np.array([[-a, b], [0.0, 0.0]]))
    return float(ms[0, 0]), float(ms[0, 1])
