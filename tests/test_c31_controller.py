"""``arith = "c31"`` on the bus and in ``compare``: the paper's DSP program as a controller."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, adaptlab, compare_figure_shows

from services.algorithms.chips.c31_mrac_f64 import MracListingF64
from services.algorithms.registry import build_controller
from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate


def test_c31_step_is_pure_and_reports_its_cycle_budget():
    c = build_controller("mrac", 1e-4, {"gama": 3e-14}, "c31")
    s0 = c.initial_state()
    s1, a = c.step(s0, 1.0, 0.3)
    s1b, b = c.step(s0, 1.0, 0.3)  # same state in, same bits out: the state is a snapshot
    assert s1 == s1b and a == b
    assert a["cycles"] == 45  # Figs. 7 + 9a + 9b: 45 single-cycle instructions, no wait states
    assert a["utilization"] == pytest.approx(45 * 40e-9 / 1e-4)  # C31-50: 40 ns per cycle


def test_truncating_arithmetic_biases_the_model_low():
    """The model y_m[n] = 0.9999 y_m[n-1] + 0.0001 ent has its fixed point at ent exactly; the
    C3x truncates every product and sum toward -inf, so its y_m settles below the float64 one."""
    c31 = build_controller("mrac", 1e-4, {"gama": 0.0}, "c31")
    f64 = MracListingF64(ts=1e-4, gama=0.0)
    sc, sf = c31.initial_state(), f64.initial_state()
    for _ in range(150_000):  # 15 time constants of the listing's 1 s model
        sc, oc = c31.step(sc, 1.0, 0.0)
        sf, of = f64.step(sf, 1.0, 0.0)
    assert of["ym"] == pytest.approx(1.0, abs=2e-4)  # 10000 units = 1 V, less one FIX floor
    assert oc["ym"] < of["ym"] - 5e-4  # about 9988 units (docs/kernels.md)


def test_c31_tracks_on_the_bus_bit_for_bit_with_simulate(tmp_path: Path, short_exp):
    exp_path = short_exp("mrac_c31.toml", loop={"duration": 0.3})
    out = tmp_path / "c31.mcap"
    adaptlab("up", str(exp_path), "--port", "0", "--out", str(out))
    log = read_mcap(out)
    sim = simulate(load(exp_path))
    st = {m["k"]: m for m in log["adaptlab/mrac_c31/controller/mrac/state"]}
    n = len(sim.u)
    assert np.array_equal([st[k]["u"] for k in range(n)], sim.u)
    assert np.array_equal([st[k]["theta1"] for k in range(n)], sim.outputs["theta1"])
    assert all(st[k]["cycles"] == 45 for k in range(n))


def test_compare_prints_the_drift_and_refuses_a_float_experiment(tmp_path: Path, short_exp):
    exp_path = short_exp("mrac_c31.toml", loop={"duration": 3.0})
    p = adaptlab("compare", str(exp_path), "--plot", str(tmp_path / "cmp.png"))
    rows = {ln.split()[0]: [float(x) for x in ln.split()[1:]] for ln in p.stdout.splitlines()
            if ln.strip().split(" ")[0] in ("u", "theta1", "theta2")}
    assert set(rows) == {"u", "theta1", "theta2"}
    assert 0 < rows["theta1"][0] < 0.01  # truncation drifts θ, by little
    shown = compare_figure_shows(tmp_path / "cmp.png", exp_path, ("theta1", "theta2"))
    for name in ("theta1", "theta2"):  # the plotted drift is the printed one (4 digits)
        assert shown[name] == pytest.approx(rows[name][0], rel=5e-4), name
    bad = adaptlab("compare", str(EXPERIMENTS / "mrac_demo.toml"), check=False)
    assert bad.returncode == 2 and "emulated path" in bad.stderr
    # --json: the same numbers, one JSON object on stdout (progress stays on stderr)
    got = json.loads(adaptlab("compare", str(exp_path), "--json").stdout)
    assert got["arith"] == "c31" and got["ticks"] == load(exp_path).ticks
    for name in ("u", "theta1", "theta2"):
        assert got["stats"][name]["max_abs"] == pytest.approx(rows[name][0], rel=1e-3), name

