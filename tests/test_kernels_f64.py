"""The float64 C MRAC kernel performs the same IEEE operations in the same order as the pure
Python step function, so the two agree to the last bit (not to a tolerance)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.algorithms.controllers import mrac
from services.algorithms.plants.first_order import FirstOrderPlant
from services.kernels import ffi, lib
from services.kernels.f64 import mrac_params as c_params

CASES = [
    mrac.MracParams(ts=1e-4, gamma=2.0),
    mrac.MracParams(ts=1e-3, gamma=5.0, normalized=True, alpha=0.5),
    mrac.MracParams(ts=1e-3, gamma=50.0, theta1_bounds=(-0.5, 0.8), theta2_bounds=(-0.2, 0.1)),
]


@pytest.mark.parametrize("params", CASES)
def test_step_and_loop_equal_python_bit_for_bit(params: mrac.MracParams) -> None:
    plant = FirstOrderPlant(ts=params.ts, load=0.05)
    n = 3000
    r = np.where((np.arange(n) // 750) % 2 == 0, 1.0, 2.5)
    # pure Python closed loop
    s, ps = mrac.initial_state(params), plant.initial_state()
    ref = {k: np.empty(n) for k in ("y", "u", "ym", "theta1", "theta2")}
    for k in range(n):
        y = plant.output(ps, k)
        s, out = mrac.step(params, s, float(r[k]), y)
        ref["y"][k], ref["u"][k], ref["ym"][k] = y, out["u"], out["ym"]
        ref["theta1"][k], ref["theta2"][k] = out["theta1"], out["theta2"]
        ps = plant.step(ps, out["u"], k)
    # C step by step
    cp, cs = c_params(params), ffi.new("mrac_f64_state *")
    u, e, ym = ffi.new("double *"), ffi.new("double *"), ffi.new("double *")
    for k in range(n):
        lib.mrac_f64_step(cp, cs, float(r[k]), float(ref["y"][k]), u, e, ym)
        assert (u[0], ym[0], cs.theta1, cs.theta2) == (ref["u"][k], ref["ym"][k],
                                                      ref["theta1"][k], ref["theta2"][k]), k
    assert cs.clamps == s.clamps
    # C batch loop with the plant recurrence inside
    cs = ffi.new("mrac_f64_state *")
    outs = {k: np.empty(n) for k in ref}
    buf = {k: ffi.from_buffer("double[]", v) for k, v in outs.items()}
    yf = lib.mrac_f64_loop(cp, cs, plant.phi, plant.gam, plant.load, 0.0,
                           ffi.from_buffer("double[]", r), n, buf["y"], buf["u"], buf["ym"],
                           buf["theta1"], buf["theta2"])
    for k in ref:
        assert np.array_equal(outs[k], ref[k]), k  # exact equality, not allclose
    assert yf == ps.y
    if params.theta1_bounds[0] > -math.inf:
        assert s.clamps > 0  # the bounded case does exercise the projection


def test_simulate_fast_path_equals_the_step_by_step_loop():
    """`simulate` without a log takes the C batch loop; with a log it steps in Python: same bits."""
    from services.core.experiment import load
    from services.offline.simulate import simulate

    exp = load("experiments/mrac_demo.toml", {"loop.duration": 30.0, "plant.y0": 0.2,
                                              "controller.params.theta1_0": 0.3})
    fast = simulate(exp)
    slow = simulate(exp, log=lambda key, msg: None)
    for f in ("theta1", "theta2", "ym", "e", "u"):
        assert np.array_equal(fast.outputs[f], slow.outputs[f]), f
    assert np.array_equal(fast.y, slow.y) and np.array_equal(fast.r, slow.r)


@pytest.mark.parametrize("m", [0, 2, 5])
def test_precomp_kernel_equals_python_bit_for_bit(m: int):
    from services.algorithms.precomp.static_gain import Precompensator
    from services.kernels.f64 import precomp_run

    rng = np.random.default_rng(m)
    n = 5000
    r_ahead = np.where((np.arange(n) // 400) % 2 == 0, 2.0, 1.0)
    y = 0.7 * np.roll(r_ahead, m + 3) + 0.05 * rng.standard_normal(n)
    pre = Precompensator(gamma=0.3, b0=1.0, bmin=0.1, bmax=2.0, m=m)
    s = pre.initial_state()
    ref = {k: np.empty(n) for k in ("rf", "bhat", "e")}
    for k in range(n):
        s, out = pre.step(s, float(r_ahead[k]), float(y[k]))
        for f in ref:
            ref[f][k] = out[f]
    got = precomp_run(pre, r_ahead, y)
    for f in ref:
        assert np.array_equal(got[f], ref[f]), f
    # an open-loop replay (y ignores rf) drives b̂ down to its bound: the clamp branch ran too
    assert ref["bhat"].min() == pre.bmin
