"""Steady-state error per plateau and the loop's b* from logged truth (thesis eq. 4.4)."""

from __future__ import annotations

import numpy as np
import pytest

from services.logger.mcap_io import McapLog
from services.offline.metrics import plateaus
from services.offline.runs import loop_arrays


def test_plateau_error_is_the_settled_offset_of_a_first_order_response():
    # P loop on K/(Ts+1): y settles at b* r with b* = K kp/(1 + K kp), so e_ss = (1 - b*) r
    ts, K, kp, T = 0.01, 2.0, 1.0, 1.0
    t = np.arange(4000) * ts
    r = np.where((t % 20) < 10, 2.0, 1.0)
    bstar = K * kp / (1 + K * kp)
    y = np.empty_like(t)
    y[0] = 0.0
    a = np.exp(-(1 + K * kp) / T * ts)  # the closed loop's pole
    for k in range(1, t.size):
        y[k] = a * y[k - 1] + (1 - a) * bstar * r[k - 1]
    plats = plateaus(t, y, r)
    assert [p["r"] for p in plats] == [2.0, 1.0, 2.0, 1.0]
    for p in plats:
        assert p["e_ss"] == pytest.approx((1 - bstar) * p["r"], rel=1e-6)


def test_loop_arrays_derive_bstar_from_plant_gain_and_controller_dc_gain(tmp_path):
    path = tmp_path / "l.mcap"
    with McapLog(path) as m:
        for k in range(10):
            K = 2.0 if k < 5 else 0.2
            m.write("adaptlab/x/plant/y", {"k": k, "t": k * 0.1, "y": 0.0}, k)
            m.write("adaptlab/x/plant/truth", {"k": k, "t": k * 0.1, "static_gain": K}, k)
            m.write("adaptlab/x/controller/p/state", {"k": k, "t": k * 0.1, "u": 0.0,
                                                      "dc_gain": 1.0}, k)
    a = loop_arrays(path)
    assert a["bstar"][:5] == pytest.approx(2 / 3) and a["bstar"][5:] == pytest.approx(1 / 6)
