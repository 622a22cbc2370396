"""``simulate``'s C batch loop for the paper's C31 listing (``c31_mrac_run``) against its step path
(``C31MracController.step`` tick by tick through cffi): the same bits in every array the step
path's state messages carry, the same stopping tick at divergence."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from conftest import EXPERIMENTS

from services.algorithms.registry import build_controller, build_plant
from services.core.experiment import Experiment, load
from services.offline.simulate import SimResult, _batch, simulate

C31 = str(EXPERIMENTS / "mrac_c31.toml")
# the fields C31MracController.step publishes (services/algorithms/chips/c31_mrac.py)
FIELDS = ["adc_saturated", "cycles", "e", "fix_saturations", "overflows", "theta1", "theta2", "u",
          "u_int", "underflows", "utilization", "ym"]


def _step_path(exp: Experiment, bound: float | None) -> SimResult:
    """The step-by-step loop: an owner controller passed in bypasses the batch loop."""
    spec = exp.controller
    ctrl = build_controller(spec.algorithm, exp.ts, spec.params, spec.arith)
    return simulate(exp, controller=ctrl, bound=bound, declared_range=False)


def _bits(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    return a.view(np.uint64) if a.dtype == np.float64 else a


def _same(fast: SimResult, slow: SimResult) -> None:
    assert sorted(fast.outputs) == sorted(slow.outputs) == FIELDS
    for f in FIELDS:
        a, b = np.asarray(fast.outputs[f]), np.asarray(slow.outputs[f])
        assert a.dtype == b.dtype and a.shape == b.shape, (f, a.dtype, b.dtype, a.shape, b.shape)
        assert np.array_equal(_bits(a), _bits(b)), f
    for f in ("t", "y", "u", "r"):
        assert np.array_equal(_bits(getattr(fast, f)), _bits(getattr(slow, f))), f
    assert sorted(fast.truth) == sorted(slow.truth)
    for f in fast.truth:
        assert np.array_equal(_bits(fast.truth[f]), _bits(slow.truth[f])), f
    assert (fast.diverged_at, fast.saturated) == (slow.diverged_at, slow.saturated)


CASES: list[tuple[str, dict[str, Any], float | None, str]] = [
    ("printed", {"loop.duration": 1.5}, None, "plain"),
    # large gama with the sweeps' C31 bound: diverges, stops early
    ("diverging", {"loop.duration": 4.0, "controller.params.gama": 1e-4}, 1e4, "diverged"),
    ("diverging, inf bound", {"loop.duration": 3.0, "controller.params.gama": 1e-4}, math.inf,
     "saturates"),
    ("no bound", {"loop.duration": 3.0, "controller.params.gama": 1e-4}, None, "saturates"),
    ("overflow", {"loop.duration": 0.3, "controller.params.gama": 1e35}, None, "overflow"),
    ("offsets, wait states", {"loop.duration": 1.0, "plant.y0": 0.4, "plant.load": -0.1,
                              "reference.signal.0.low": -0.5, "controller.params.gama": 1e-9,
                              "controller.params.data_wait": 1, "controller.params.prog_wait": 2,
                              "controller.params.overhead": 7}, 1e6, "waits"),
    ("other units, 100 Hz", {"loop.ts": 0.01, "loop.duration": 40.0,
                             "controller.params.units_per_volt": 3000.0,
                             "controller.params.gama": 3e-11}, 1e6, "plain"),
]


@pytest.mark.parametrize(("over", "bound", "kind"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_c31_batch_loop_equals_the_step_path_bit_for_bit(over: dict[str, Any],
                                                         bound: float | None, kind: str) -> None:
    exp = load(C31, over)
    # the listing's own arithmetic, diverging or not: the motor drive's ±115 V left out, as a
    # sweep leaves it (simulate's declared_range)
    assert _batch(exp, bound, declared_range=False) is not None  # the fast path does cover it
    fast, slow = simulate(exp, bound=bound, declared_range=False), _step_path(exp, bound)
    _same(fast, slow)
    o = fast.outputs
    if kind == "diverged":  # stopped at the first tick beyond the bound, well before the end
        assert fast.diverged_at is not None and len(fast.y) == fast.diverged_at + 1 < exp.ticks
        assert not (abs(fast.y[-1]) <= bound and abs(fast.u[-1]) <= bound)
    else:
        assert fast.diverged_at is None and len(fast.y) == exp.ticks
    if kind == "saturates":  # u at the int32 limit and the ADC word pinned: the counters count
        assert o["fix_saturations"][-1] > 0 and o["adc_saturated"].sum() > 0
    if kind == "overflow":
        assert o["overflows"][-1] > 0
    if kind == "waits":  # 45 (1 + prog_wait) + 32 data_wait + overhead (docs/kernels.md)
        assert set(o["cycles"].tolist()) == {45 * 3 + 32 + 7}
    else:
        assert set(o["cycles"].tolist()) == {45}


def test_a_non_finite_adc_value_leaves_the_c_loop_to_the_step_path() -> None:
    """An unstable plant with no bound runs y past what the ADC word can take: the step path
    raises there (round of inf), and the batch loop hands the run to it rather than guess."""
    exp = load(C31, {"plant.a": -60.0, "loop.ts": 0.01, "loop.duration": 20.0,
                     "plant.y0": 0.1, "controller.params.gama": 0.0})
    spec = exp.controller
    plant = build_plant(exp.plant_model, exp.ts, exp.plant_params)
    ctrl = build_controller(spec.algorithm, exp.ts, spec.params, spec.arith)
    r = exp.reference_signal().series(exp.ticks)
    assert ctrl.kernel().run(plant.phi, plant.gam, r, units_per_volt=ctrl.units_per_volt, y0=plant.y0,
                              bound=math.inf) is None
    with pytest.raises(OverflowError):
        _step_path(exp, math.inf)
    with pytest.raises(OverflowError):
        simulate(exp, bound=math.inf, declared_range=False)
    # with a finite bound it stops first, on both paths alike
    _same(simulate(exp, bound=1e6, declared_range=False), _step_path(exp, 1e6))
