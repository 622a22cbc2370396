"""The tracking precompensator (thesis ch. V) as the live add-on: ``[precomp] arith = "tracking"``
runs in the existing precompensator service, built from the registry; `up` equals `simulate`
bit for bit (real router and processes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, adaptlab

from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

pytestmark = pytest.mark.bus

ROOT = "adaptlab/tracking_thermal"


def test_up_of_the_tracking_run_matches_simulate(tmp_path: Path) -> None:
    exp_path = EXPERIMENTS / "tracking_thermal.toml"
    out = tmp_path / "tr.mcap"
    over = ("--set", "loop.duration=10")
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out), *over)
    log = read_mcap(out)
    sim = simulate(load(exp_path, {"loop.duration": 10.0}))
    n = sim.t.size
    state = {m["k"]: m for m in log[f"{ROOT}/precomp/precomp/state"]}
    rf = {m["k"]: m["rf"] for m in log[f"{ROOT}/precomp/precomp/rf"]}
    assert sorted(rf) == list(range(n))
    for name in ("ahat", "bhat"):
        assert np.array_equal([state[k][name] for k in range(n)], sim.outputs[f"precomp.{name}"])
    assert np.array_equal([rf[k] for k in range(n)], sim.outputs["precomp.rf"])
    assert max(state[k]["ahat"] for k in range(n)) > 0.0  # the pole was adapted on the bus
