"""What a user's mistakes get: exit 2 with the file, the field and the expected form (and the
closest known name), never a traceback; a closed pipe is quiet; the Zenoh flags mean Zenoh's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, REPO, adaptlab

DEMO = str(EXPERIMENTS / "mrac_demo.toml")


@pytest.mark.parametrize(("sets", "says"), [
    (["loop.duraton=5"], "[loop]: unknown key 'duraton' (did you mean 'duration'?)"),
    (["logger.colour=1"], "[logger]: unknown key 'colour'"),
    (["extra.x=1"], "top level: unknown key 'extra'"),
    (["controller.params.gama=3"], "unknown parameter 'gama' (did you mean 'gamma'?)"),
    (["controller.params.gamma=-1"], "gamma: expected >= 0"),
    (["plant.bb=2"], "unknown parameter 'bb' (did you mean 'b'?)"),
    (["controller.params.theta1_bounds=[2.0, 1.0]"], "theta1_bounds: expected [low, high]"),
    (['plant.b="x"'], "[plant].b: expected a number, got 'x'"),
    (["plant.b=true"], "[plant].b: expected a number, got True"),
    (["plant.nonlinear=1"], "[plant].nonlinear: expected true or false, got 1"),
])
def test_mistakes_in_experiments_exit_2_naming_them(sets: list[str], says: str) -> None:
    args = [a for s in sets for a in ("--set", s)]
    r = adaptlab("simulate", DEMO, *args, check=False)
    assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_missing_key_says_missing(tmp_path: Path) -> None:
    text = (EXPERIMENTS / "mrac_demo.toml").read_text().replace("duration = 60.0\n", "")
    (tmp_path / "e.toml").write_text(text)
    r = adaptlab("simulate", str(tmp_path / "e.toml"), check=False)
    assert r.returncode == 2 and "[loop].duration: missing" in r.stderr, r.stderr


@pytest.mark.parametrize("cmd", [["summary"], ["export", "--csv", "CSV"], ["plot", "-o", "P.png"]])
def test_analysis_of_a_non_log_exits_2_in_one_line(tmp_path: Path, cmd: list[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a log")
    for path, says in ((junk, "not an MCAP file"), (tmp_path / "nope.mcap", "No such file")):
        args = [a.replace("CSV", str(tmp_path / "csv")).replace("P.png", str(tmp_path / "p.png"))
                for a in cmd]
        r = adaptlab(args[0], str(path), *args[1:], check=False)
        assert r.returncode == 2 and says in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "p.png").exists()


def test_a_closed_pipe_is_quiet_and_json_is_json(tmp_path: Path) -> None:
    out = tmp_path / "s.mcap"
    adaptlab("simulate", DEMO, "--set", "loop.duration=2.0", "--out", str(out))
    s = json.loads(adaptlab("summary", str(out), "--json").stdout)
    assert s["n_ticks"] == 200 and s["iae"] > 0
    p = subprocess.Popen([sys.executable, "-m", "services", "summary", str(out)], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.readline()
    p.stdout.close()  # `| head -1`
    _, err = p.communicate(timeout=60)
    assert b"Broken pipe" not in err and b"Traceback" not in err, err


def test_up_mode_is_zenohs_and_the_timing_has_its_own_flag() -> None:
    r = adaptlab("up", DEMO, "--mode", "realtime", check=False)
    assert r.returncode == 2 and "--timing realtime" in r.stderr, r.stderr
    assert "--timing" in adaptlab("up", "--help").stdout


def test_simulate_plot_without_out_still_plots(tmp_path: Path, monkeypatch) -> None:
    """The CLI draws the run from a log it writes beside the figure; its PNG is, pixel for pixel,
    plot_run's figure of that log, whose panels, labels and lines are the run's own arrays."""
    from matplotlib.image import imread

    from services.core.experiment import load
    from services.offline import plot
    from services.offline.simulate import simulate

    png = tmp_path / "fig.png"
    adaptlab("simulate", DEMO, "--set", "loop.duration=2.0", "--plot", str(png))
    figs = []
    save = plot._save
    monkeypatch.setattr(plot, "_save", lambda fig, out: (figs.append(fig), save(fig, out))[1])
    again = plot.plot_run(png.with_suffix(".mcap"), tmp_path / "again.png", title="mrac_demo")
    (fig,) = figs
    assert np.array_equal(imread(png), imread(again))  # what the CLI wrote is this figure
    assert imread(png).shape[:2] == (round(fig.get_figheight() * 120), round(fig.get_figwidth() * 120))
    assert fig.get_suptitle() == "mrac_demo"
    assert [ax.get_ylabel() for ax in fig.axes] == ["output [V]", "control $u$ [V]",
                                                    r"parameters $\theta$ [-]"]  # no b̂: no 4th
    assert fig.axes[-1].get_xlabel() == "time $t$ [s]"
    sim = simulate(load(EXPERIMENTS / "mrac_demo.toml", {"loop.duration": 2.0}))
    lines = {ln.get_label(): ln for ax in fig.axes for ln in ax.get_lines()}
    for label, data in (("reference $r$", sim.r), ("reference model $y_m$", sim.outputs["ym"]),
                        ("plant output $y$", sim.y), ("commanded $u$", sim.u),
                        (r"$\theta_1$", sim.outputs["theta1"]), (r"$\theta_2$", sim.outputs["theta2"])):
        assert np.array_equal(lines[label].get_xdata(), sim.t), label
        assert np.array_equal(lines[label].get_ydata(), data), label


def test_export_wide_is_one_time_aligned_table(tmp_path: Path) -> None:
    """`export --wide`: one row per tick, the loop's signals side by side, equal to the log's."""
    import csv

    from services.offline.runs import loop_arrays

    out = tmp_path / "s.mcap"
    adaptlab("simulate", DEMO, "--set", "loop.duration=2.0", "--out", str(out))
    wide = tmp_path / "w.csv"
    adaptlab("export", str(out), "--wide", str(wide))
    rows = list(csv.DictReader(wide.open()))
    a = loop_arrays(out)
    assert [int(r["k"]) for r in rows] == list(range(200))
    assert [float(r["y"]) for r in rows] == list(a["y"])
    assert [float(r["theta1"]) for r in rows] == list(a["theta1"])
    assert adaptlab("export", str(out), check=False).returncode == 2  # --csv or --wide


@pytest.mark.parametrize("cmd", [
    ["plant", DEMO, "-e", "notanendpoint"],
    ["get", "mrac", "plant", "-e", "notanendpoint"],
    ["router", "-l", "notanendpoint"],
    ["up", DEMO, "-l", "notanendpoint"],
    ["up", DEMO, "-e", "notanendpoint"],
    ["foxglove", "-e", "notanendpoint", "--port", "0"],
])
def test_a_bad_endpoint_exits_2_naming_the_flag(cmd: list[str]) -> None:
    r = adaptlab(*cmd, check=False, timeout=60)
    assert r.returncode == 2 and "'notanendpoint' is not a Zenoh endpoint" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr, r.stderr


def test_a_missing_or_broken_zenoh_config_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{bad")
    for conf, says in ((tmp_path / "nope.json5", "no such file"), (bad, "not a Zenoh json5 config")):
        r = adaptlab("plant", DEMO, "-c", str(conf), check=False, timeout=60)
        assert r.returncode == 2 and says in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_an_output_that_cannot_be_written_exits_2_in_one_line(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    log = tmp_path / "s.mcap"
    adaptlab("simulate", DEMO, "--set", "loop.duration=1.0", "--out", str(log))
    for cmd in (["simulate", DEMO, "--set", "loop.duration=1.0", "--out", str(blocker / "x.mcap")],
                ["export", str(log), "--wide", str(blocker / "w.csv")],
                ["plot", str(log), "-o", str(blocker / "p.png")]):
        r = adaptlab(*cmd, check=False)
        assert r.returncode == 2 and str(blocker) in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_live_set_of_an_unknown_parameter_names_the_closest() -> None:
    """`adaptlab set LOOP plant bb=2` (checked by every config queryable, runtime.check_changes)."""
    from services.core.runtime import check_changes

    with pytest.raises(ValueError, match=r"unknown parameter 'bb' \(did you mean 'b'\?\)"):
        check_changes({"a": 0.7, "b": 1.01, "load": 0.0}, {"bb": 2.0})
    with pytest.raises(ValueError, match=r"unknown parameter 'zzz'; known"):
        check_changes({"a": 0.7, "b": 1.01}, {"zzz": 2.0})
