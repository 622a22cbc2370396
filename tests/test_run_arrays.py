"""offline/runs.loop_arrays reads what an algorithm publishes from its registry declaration."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.algorithms.registry import CONTROLLERS, PLANTS, PRECOMPS
from services.core.experiment import load
from services.offline.runs import loop_arrays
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
