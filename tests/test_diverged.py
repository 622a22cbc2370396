"""Say what went wrong in a run (issue 21, item 5): a diverged run is flagged in summary, summary
--json and report; numbers in tables keep a fixed number of significant digits; numpy's
RuntimeWarnings stay off the terminal."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import EXPERIMENTS, adaptlab

from services.core.experiment import load
from services.offline.report import fmt, sig_text
from services.offline.simulate import simulate_to_mcap
from services.offline.summary import summarize

# the MIT rule at γ = 1e5 runs away once the motor drive's ±115 V (the plant model's declared
# input range, which would hold y at 115 b/a) is widened explicitly
WIDE = {"plant.u_min": -1e300, "plant.u_max": 1e300}
SETS = {"controller.params.gamma": 1e5, "loop.duration": 3.0, **WIDE}


@pytest.fixture(scope="module")
def diverged_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("div") / "div.mcap"
    simulate_to_mcap(load(EXPERIMENTS / "mrac_demo.toml", SETS), out)
    return out


def _first_bad_tick(path: Path) -> int:
    """Where y, u or θ first leaves [-1e6, 1e6] or goes non-finite, read from the log directly."""
    from services.logger.mcap_io import read_mcap

    log = read_mcap(path)
    ks = []
    for key, fields in (("plant/y", ("y",)), ("plant/applied", ("u",)),
                        ("controller/mrac/state", ("theta1", "theta2"))):
        for m in log[f"adaptlab/mrac/{key}"]:
            if any(m.get(f) is None or abs(m[f]) > 1e6 for f in fields):
                ks.append(m["k"])
                break
    return min(ks)


def test_a_diverged_run_is_flagged_where_it_left_the_range(diverged_log: Path) -> None:
    d = summarize(diverged_log)["diverged"]
    assert d is not None and d["k"] == _first_bad_tick(diverged_log)
    assert d["t"] == pytest.approx(d["k"] * 0.01)
    p = adaptlab("summary", str(diverged_log))
    assert p.stdout.splitlines()[0].startswith(f"diverged at tick {d['k']} (t = ")
    assert "RuntimeWarning" not in p.stderr and p.stderr == ""
    js = json.loads(adaptlab("summary", str(diverged_log), "--json").stdout)
    assert js["diverged"]["k"] == d["k"]


def test_the_report_says_it_on_top_and_keeps_cells_short(diverged_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.html"
    p = adaptlab("report", str(diverged_log), "-o", str(out))
    assert "RuntimeWarning" not in p.stderr and "diverged at tick" in p.stderr
    html = out.read_text()
    warn = html.index("<div class='warn'>loop mrac: diverged at tick")
    assert warn < html.index("<table")  # above every table
    cells = [c.split("</td>")[0] for c in html.split("<td>")[1:]]
    assert max(len(c) for c in cells) < 200 and not any(c[:1].isdigit() and len(c) > 12 and "e+" not in c
                                                       and " " not in c for c in cells)


def test_a_sane_run_is_not_flagged(tmp_path: Path) -> None:
    out = tmp_path / "ok.mcap"
    simulate_to_mcap(load(EXPERIMENTS / "mrac_demo.toml", {"loop.duration": 3.0}), out)
    assert summarize(out)["diverged"] is None


def test_numbers_keep_four_significant_digits() -> None:
    assert fmt(6.748e281) == "6.748e+281" and fmt(12.3456) == "12.35" and fmt(200000) == "200000"
    assert fmt(None) == "—" and fmt(float("nan")) == "—"
    huge = f"{1e224:.2f}"  # what an f-string cell of a diverged run printed: 227 characters
    assert len(huge) > 200 and sig_text(huge) == "1.000e+224"
    assert fmt(1.0) == "1.000" and fmt(1234.5) == "1234" and fmt(0.5) == "0.5000"
    assert sig_text("θ → (1.00012, -0.000123456) vs (1, 0); eq. 3.4.3, 6000 ticks, 1.5 V") == \
        "θ → (1.000, -0.0001235) vs (1, 0); eq. 3.4.3, 6000 ticks, 1.5 V"


def test_summary_lists_a_rejects_topic_only_when_it_counts_something(tmp_path: Path) -> None:
    """rejects/* is a heartbeat for the plant (docs/topics.md): an empty one is no message."""
    from services.logger.mcap_io import McapLog

    out = tmp_path / "r.mcap"
    with McapLog(out) as m:
        for k in range(3):
            m.write("adaptlab/l/plant/y", {"k": k, "t": k * 0.01, "y": 0.0}, k * 10_000_000)
        m.write("adaptlab/l/rejects/plant", {"k": 1, "t": 0.01}, 10_000_000)
        m.write("adaptlab/l/rejects/reference", {"k": 2, "t": 0.02, "adaptlab/l/plant/clock:malformed": 2},
                20_000_000)
    counts = summarize(out)["counts"]
    assert "adaptlab/l/rejects/reference" in counts and "adaptlab/l/rejects/plant" not in counts


@pytest.mark.bus
def test_up_says_it_in_its_last_line(tmp_path: Path) -> None:
    """A realtime run (the plant holds u when the controller's goes non-finite, so the run ends;
    in lockstep it waits for a finite one): the summary's first line and up's last line name the
    tick, and no RuntimeWarning shows. simulate diverges at 1.6 s; the run lasts 6."""
    out = tmp_path / "div.mcap"
    p = adaptlab("up", str(EXPERIMENTS / "mrac_demo.toml"), "--timing", "realtime", "--port", "0",
                 "--set", "loop.duration=6", "--set", "controller.params.gamma=4e4", "--out", str(out),
                 *(a for key, v in WIDE.items() for a in ("--set", f"{key}={v}")),
                 timeout=300)
    d = summarize(out)["diverged"]
    assert d is not None and d["k"] == _first_bad_tick(out)
    lines = p.stdout.strip().splitlines()
    assert lines[0].startswith(f"diverged at tick {d['k']} (t = ") and lines[-1] == lines[0]
    assert "RuntimeWarning" not in p.stderr


@pytest.mark.bus
def test_lockstep_holds_u_when_the_owners_goes_non_finite(tmp_path: Path) -> None:
    """In lockstep the plant waits for the owner's u_k; once the MIT rule has run away its u is
    non-finite (counted non_finite). The plant applies none of it: it holds the last u, counted
    late, and the run ends instead of waiting for a finite u forever; summary flags it."""
    from services.logger.mcap_io import read_mcap

    out = tmp_path / "div.mcap"
    p = adaptlab("up", str(EXPERIMENTS / "mrac_demo.toml"), "--port", "0", "--out", str(out),
                 *(a for key, v in SETS.items() for a in ("--set", f"{key}={v}")), timeout=300)
    log = read_mcap(out)
    applied = [m["u"] for m in log["adaptlab/mrac/plant/applied"]]
    assert len(applied) == 300 and all(u is not None for u in applied)  # every tick, all finite
    held = [m for m in log["adaptlab/mrac/controller/mrac/u"] if m.get("u") is None]  # NaN/inf as null
    assert held, "the controller's u never went non-finite: the test checks nothing"
    first = min(m["k"] for m in held)
    assert applied[first] == applied[first - 1]  # held, not applied
    done = [m for m in log["adaptlab/mrac/run/status"] if m.get("state") == "done"]
    assert done and done[-1]["late"] >= 300 - first
    d = summarize(out)["diverged"]
    assert d is not None and d["k"] <= first and p.stdout.strip().splitlines()[-1].startswith("diverged")
