"""The Lagrange and PT326 experiment files (issue 8, item 5): what docs/lagrange.md reports of them.

Each run is `simulate` of the file as shipped (in one process, lockstep); the expected values are
those written in docs/lagrange.md's experiment table, with tolerances a little wider than the
digits printed there. The bad-input rules of the design and of the PT326 hold for experiment files
as for the CLI: refused at load, exit 2, with a message naming the value and the rule.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, adaptlab

from services.core.experiment import ExperimentError, load
from services.offline.simulate import simulate, simulate_to_mcap
from services.offline.summary import summarize

TS = 0.25


def test_lagrange_2_3_5_summary_has_the_documented_step(tmp_path: Path) -> None:
    """Section 2.3.5 on the FOPDT (Ilustr. 3): y settles at G_d(1) = 0.5, overshoots ~13 % where
    G_d does not, and settles (2 %) in 4.75 s against G_d's 5 s; the summary reports both."""
    exp = load(EXPERIMENTS / "lagrange_2_3_5.toml")
    res = simulate_to_mcap(exp, tmp_path / "l.mcap")
    k_step = round(1.0 / TS)
    assert res.y[k_step + 75] == pytest.approx(0.5, abs=1e-4)  # 19 s after the step
    s = summarize(tmp_path / "l.mcap")
    first = s["steps"][0]
    assert (first["r_from"], first["r_to"]) == (0.0, 1.0)
    assert first["overshoot_y_pct"] == pytest.approx(13.0, abs=0.1)
    assert first["overshoot_ym_pct"] == pytest.approx(0.0, abs=1e-6)
    assert first["settling_y_s"] == pytest.approx(4.75)
    assert first["settling_ym_s"] == pytest.approx(5.0)


def test_pt326_at_calibration_follows_the_fopdt_run() -> None:
    """The same design on the PT326 at 90°, u = 5 V: the 1 V set-point step moves y by ~0.4985 V
    and stays within 0.011 V of the FOPDT run's step over 19 s (the non-linearities)."""
    fopdt = simulate(load(EXPERIMENTS / "lagrange_2_3_5.toml"))
    pt = simulate(load(EXPERIMENTS / "pt326_lagrange_2_3_5.toml"))
    k_f, k_p, n = round(1.0 / TS), round(10.0 / TS), round(19.0 / TS) + 1
    step_f = fopdt.y[k_f : k_f + n]
    step_p = pt.y[k_p : k_p + n] - pt.y[k_p - 1]
    assert pt.y[k_p - 1] == pytest.approx(3.248, abs=1e-3)  # the calibration operating point
    assert step_p[-1] == pytest.approx(0.4985, abs=5e-4)
    diff = float(np.max(np.abs(step_p - step_f)))
    assert 0.005 < diff < 0.012, diff  # close, and not equal: the model is not linear


def _segment(res, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    sel = (res.t >= t0) & (res.t < t1)
    return res.y[sel], np.asarray(res.outputs["ym"])[sel]


def test_thermal_spec_fixed_controller_misses_on_both_throttles() -> None:
    """G_d = 0.02 q^-1/(1 - 0.92 q^-1), Ω = {0, 1, 5, 10}, fixed design, throttle 170° -> 40° ->
    170°; over the last 60 s of the first two segments (40-100 s at 170°, 140-200 s at 40°) y is
    far below G_d r at 170° and nearer, still below, at 40° (docs/lagrange.md)."""
    res = simulate(load(EXPERIMENTS / "pt326_thermal_fixed.toml"))
    assert res.diverged_at is None
    rms = {}
    for throttle, (t0, t1), (ylo, yhi) in ((170, (40.0, 100.0), (0.99, 1.92)),
                                           (40, (140.0, 200.0), (1.63, 3.10))):
        y, ym = _segment(res, t0, t1)
        assert (y.min(), y.max()) == (pytest.approx(ylo, abs=0.01), pytest.approx(yhi, abs=0.01))
        assert (ym.min(), ym.max()) == (pytest.approx(2.26, abs=0.01), pytest.approx(3.54, abs=0.01))
        rms[throttle] = math.sqrt(float(np.mean((y - ym) ** 2)))
    assert rms[170] == pytest.approx(1.41, abs=0.01)
    assert rms[40] == pytest.approx(0.59, abs=0.01)


@pytest.mark.parametrize(("file", "override", "pattern"), [
    ("pt326_lagrange_2_3_5.toml", {"plant.throttle": 180.5},
     r"\[plant\]: throttle must be in \[0, 180\] degrees, got 180\.5"),
    ("pt326_lagrange_2_3_5.toml", {"plant.throttle": -1.0},
     r"throttle must be in \[0, 180\] degrees, got -1\.0"),
    ("pt326_thermal_fixed.toml", {"plant.events.0.set.throttle": 200.0},
     r"toml: \[plant\]\.events\[0\] \(t = 100 s\): throttle must be in \[0, 180\] degrees, got 200\.0"),
    ("pt326_swap.toml", {"plant.events.0.set.owner": "nope"},
     r"^[^:]*toml: \[plant\]\.events\[0\]\.set\.owner: expected one of the controllers "
     r"\['mrac', 'lagrange'\], got 'nope'$"),
    ("pt326_lagrange_2_3_5.toml", {"plant.throttle": math.inf}, r"throttle: expected a finite number"),
    ("lagrange_2_3_5.toml", {"controller.params.omega": [0.5, 5.0]},
     r"omega\[0\] = 0\.5 rad/s: the frequency set must start at 0"),
    ("lagrange_2_3_5.toml", {"controller.params.omega": [0.0, 5.0, 5.0]},
     r"omega\[2\] = 5\.0 repeats omega\[1\]"),
    ("lagrange_2_3_5.toml", {"controller.params.omega": [0.0, math.pi / TS]},
     r"omega\[1\] = 12\.566.* rad/s is >= π/ts"),
    ("lagrange_2_3_5.toml", {"controller.params.omega": [0.0, math.nan]},
     r"omega: expected a finite number"),
    ("lagrange_2_3_5.toml", {"controller.params.plant_num": []}, r"plant_num is empty"),
    ("lagrange_2_3_5.toml", {"controller.params.desired_den": [0.0, 1.0]},
     r"desired_den\[0\] = 0: the leading denominator coefficient must be nonzero"),
    ("lagrange_2_3_5.toml", {"controller.params.mu": 0.0}, r"mu = 0\.0: must be in \(0, 1\]"),
    ("lagrange_2_3_5.toml", {"controller.params.mu": 1.5}, r"mu = 1\.5: must be in \(0, 1\]"),
    ("lagrange_2_3_5.toml", {"controller.params.gain_floor": 0.2},
     r"\|G_p\| = 0\.106 at omega\[1\] = 5\.0265 rad/s is below gain_floor = 0\.2"),
])
def test_experiment_bad_input_refused_at_load(file: str, override: dict, pattern: str) -> None:
    with pytest.raises(ExperimentError, match=pattern):
        load(EXPERIMENTS / file, override)


def test_experiment_bad_throttle_exits_2_from_the_cli() -> None:
    r = adaptlab("simulate", str(EXPERIMENTS / "pt326_lagrange_2_3_5.toml"),
                 "--set", "plant.throttle=190", check=False)
    assert r.returncode == 2, r.stderr
    assert "throttle must be in [0, 180] degrees, got 190.0" in r.stderr
