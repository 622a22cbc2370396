"""Thesis section 3.4.1 (Ilustr. 9): the PT326's static gain depends on the operating range.

experiments/pt326_static_gain.toml drives the heater open loop with U[0, 1] + DC levels. Per level
the mean output must be the model's static curve at the mean input, up to the curvature term
½ f''(u) Var(u) of a uniform input of width 1 (Var = 1/12); and the gain must differ by range.
"""

from __future__ import annotations

import numpy as np
from conftest import EXPERIMENTS

from services.algorithms.plants.pt326 import Pt326Plant
from services.core.experiment import load
from services.offline.simulate import simulate

LEVEL_TICKS, SETTLE = 240, 80  # 60 s per DC level, the first 20 s left out


def test_static_gain_over_operating_ranges() -> None:
    exp = load(EXPERIMENTS / "pt326_static_gain.toml")
    res = simulate(exp)
    assert np.array_equal(res.u, res.r)  # open loop: u = r
    plant = Pt326Plant(ts=exp.ts, throttle=90.0)
    secants, slopes, prev = [], [], None
    for i in range(5):
        sl = slice(i * LEVEL_TICKS + SETTLE, (i + 1) * LEVEL_TICKS)
        u, y = float(res.u[sl].mean()), float(res.y[sl].mean())
        h = 0.05  # f'' of the static curve by a central difference
        f2 = (plant.steady_output(u + h) - 2 * plant.steady_output(u) + plant.steady_output(u - h)) / h**2
        jensen = 0.5 * abs(f2) / 12 + 0.005  # + the sample mean's spread over 160 ticks
        assert abs(y - plant.steady_output(u)) < jensen, (i, u, y)
        secants.append(y / u)
        if prev is not None:
            slopes.append((y - prev[1]) / (u - prev[0]))
        prev = (u, y)
    assert max(secants) > 1.5 * min(secants)  # the effect Ilustr. 9 measures
    assert slopes.index(max(slopes)) not in (0, len(slopes) - 1)  # steepest mid-range
