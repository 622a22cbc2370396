"""A bounded actuator by default: every plant model declares its physical input range, and the
loop never applies beyond it unless the experiment's [plant] u_min/u_max say otherwise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import adaptlab

from services.algorithms.plants.first_order import DRIVE_V
from services.algorithms.registry import build_plant
from services.core import loop
from services.core.arbiter import Actuator
from services.core.experiment import ExperimentError, load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

# the motor of the demo, driven open loop (u = r) by a command a forger might send: 1e9 V
RUNAWAY = """
[loop]
name = "runaway"
ts = 0.01
duration = {duration}
[plant]
model = "first_order"
a = 0.7142857142857143
b = 1.01
{limits}
[[reference.signal]]
kind = "constant"
value = 1e9
[controller]
algorithm = "open"
"""


def runaway(tmp_path: Path, duration: float = 20.0, limits: str = "") -> Path:
    p = tmp_path / "runaway.toml"
    p.write_text(RUNAWAY.format(duration=duration, limits=limits))
    return p


def test_each_model_declares_its_input_range() -> None:
    assert build_plant("pt326", 0.25, {}).input_range == (0.0, 10.0)  # the heater's 0-10 V
    assert build_plant("first_order", 0.01, {}).input_range == (-DRIVE_V, DRIVE_V)
    assert build_plant("fopdt", 0.25, {}).input_range == (None, None)  # the file's, if any


def test_the_experiment_widens_or_narrows_one_side() -> None:
    declared = (0.0, 10.0)
    assert loop.actuator_for(Actuator(), declared) == Actuator(0.0, 10.0)
    assert loop.actuator_for(Actuator(u_max=12.0), declared) == Actuator(0.0, 12.0)
    assert loop.actuator_for(Actuator(u_min=2.0), (None, None)) == Actuator(2.0, None)
    with pytest.raises(ValueError, match="empty"):
        loop.actuator_for(Actuator(u_max=-1.0), declared)


def test_a_bad_limit_against_the_models_range_is_refused_at_load(tmp_path: Path) -> None:
    with pytest.raises(ExperimentError, match=r"u_min/u_max: .* is empty"):
        load(runaway(tmp_path, limits="u_max = -200.0"))


def test_a_runaway_command_leaves_y_in_the_plants_range(tmp_path: Path) -> None:
    exp = load(runaway(tmp_path))
    res = simulate(exp)
    a, b = 0.7142857142857143, 1.01
    assert np.all(res.u == DRIVE_V) and res.saturated == exp.ticks  # every tick cut, counted
    y_max = DRIVE_V * b / a  # the steady state of b/(s + a) under the largest u
    assert res.y.max() <= y_max and res.y[-1] == pytest.approx(y_max * (1 - np.exp(-a * res.t[-1])), rel=1e-9)
    # widened explicitly, the same command goes through
    wide = simulate(load(runaway(tmp_path, limits="u_max = 1e10")))
    assert np.all(wide.u == 1e9) and wide.saturated == 0 and wide.y.max() > 1e8


def test_a_runaway_owner_on_the_bus_is_held_by_the_actuator(tmp_path: Path) -> None:
    """The plant service applies the same bound (lockstep: the same bits as simulate), and
    get plant reports the limits in force."""
    exp_path = runaway(tmp_path, duration=5.0)
    out = tmp_path / "run.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    applied = {m["k"]: m["u"] for m in log["adaptlab/runaway/plant/applied"]}
    y = {m["k"]: m["y"] for m in log["adaptlab/runaway/plant/y"]}
    sim = simulate(load(exp_path))
    n = len(sim.y)
    assert sorted(applied) == list(range(n)) and set(applied.values()) == {DRIVE_V}
    assert np.array_equal(np.array([y[k] for k in range(n)]), sim.y)
    done = [m for m in log["adaptlab/runaway/run/status"] if m.get("state") == "done"]
    assert done and done[-1]["saturated"] == n
