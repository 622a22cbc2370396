"""offline/runs.loop_arrays reads what an algorithm publishes from its registry declaration."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.algorithms.registry import CONTROLLERS, PLANTS, PRECOMPS
from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.runs import commanded_u, loop_arrays, u_by_controller
from services.offline.simulate import simulate, simulate_to_mcap

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def test_every_declared_field_of_the_loops_algorithms_is_an_array(tmp_path: Path) -> None:
    exp = load(EXPERIMENTS / "precomp_sim.toml")
    out = tmp_path / "run.mcap"
    simulate_to_mcap(exp, out)
    sim = simulate(exp)
    a = loop_arrays(out)
    ctrl = CONTROLLERS[(exp.controller.algorithm, exp.controller.arith)]
    pre = PRECOMPS[exp.precomp.arith]
    for f in ctrl.fields:
        assert np.array_equal(a[f.name], sim.outputs[f.name], equal_nan=True), f.name
    taken = {f.name for f in ctrl.fields}
    for f in pre.fields:  # a name the controller has too (e) takes the precompensator's prefix
        name = f"precomp.{f.name}" if f.name in taken else f.name
        assert np.array_equal(a[name], sim.outputs[f"precomp.{f.name}"], equal_nan=True), name
    assert np.array_equal(a["e"], sim.outputs["e"]) and not np.array_equal(a["e"], a["precomp.e"])
    for f in PLANTS[exp.plant_model].fields:
        assert np.array_equal(a[f.name], sim.truth[f.name], equal_nan=True), f.name


def test_band_templates_are_written_out_for_the_bands_logged(tmp_path: Path) -> None:
    exp = load(EXPERIMENTS / "afrc_pt326_throttle.toml", {"loop.duration": 2.0})
    out = tmp_path / "run.mcap"
    simulate_to_mcap(exp, out)
    a = loop_arrays(out)
    bands = len(exp.controller.params["omega"])
    entry = CONTROLLERS[("afrc", "float64")]
    want = entry.fields_for(bands)
    assert want <= set(a) and f"A{bands}" not in a
    assert {"A0", f"d{bands - 1}"} <= want


def test_u_is_merged_from_every_controllers_key_across_a_handover(tmp_path: Path) -> None:
    """u is on ``controller/<name>/u`` (issue 23): the aligned u spans both owners of a swap,
    and equals what simulate commanded at every tick."""
    exp = load(EXPERIMENTS / "mrac_swap.toml", {"loop.duration": 40.0})  # the handover at 35 s
    out = tmp_path / "run.mcap"
    simulate_to_mcap(exp, out)
    a = loop_arrays(out)
    sim = simulate(exp)
    assert len(a["u"]) == exp.ticks and np.isfinite(a["u"]).all()
    assert np.array_equal(a["u"], sim.outputs["u"])  # the owner's commanded u, tick by tick
    by = u_by_controller(read_mcap(out), exp.loop)
    assert set(by) == {"slow", "fast"} and min(m["k"] for m in by["fast"]) == 3500


def test_a_u_on_another_controllers_key_is_not_that_controllers() -> None:
    """What the plant refuses as ``not_its_key`` is not read back as anyone's u; of two u of
    one tick (a resend across a handover) the one the plant applied wins."""
    root = "adaptlab/l"
    log = {f"{root}/plant/y": [{"k": k, "t": k * 0.1, "y": 0.0} for k in range(3)],
           f"{root}/plant/applied": [{"k": 0, "u": 1.0, "source": "a"}, {"k": 1, "u": 2.0, "source": "b"},
                                     {"k": 2, "u": 3.0, "source": "b"}],
           f"{root}/controller/a/u": [{"k": 0, "u": 1.0, "controller": "a"},
                                      {"k": 1, "u": 9.0, "controller": "a"}],
           f"{root}/controller/b/u": [{"k": 1, "u": 2.0, "controller": "b"},
                                      {"k": 2, "u": 7.0, "controller": "a"},  # forged: b's key
                                      {"k": 2, "u": 3.0, "controller": "b"}]}
    assert [m["u"] for m in commanded_u(log, "l")] == [1.0, 2.0, 3.0]
    assert np.array_equal(loop_arrays(log)["u"], [1.0, 2.0, 3.0])
    assert [m["u"] for m in u_by_controller(log, "l")["b"]] == [2.0, 3.0]
