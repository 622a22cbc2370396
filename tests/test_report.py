"""The report and the seeds' reproductions (services/offline/report.py, reproduce.py) and the two step
metrics they add to services/offline/metrics.py (rise time, ISE), each against first principles.

The browser half (the page in a real headless chromium) is tests/test_report_browser.py.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, adaptlab

from services.algorithms.controllers.mrac import continuous_ideal
from services.core.experiment import load
from services.logger.mcap_io import McapLog
from services.offline import report, reproduce
from services.offline.metrics import ise, rise_time, step_metrics
from services.offline.simulate import simulate, simulate_to_mcap

TAU = 1.4  # the paper's motor, eq. 1


# ------------------------------------------------------------------------------ metrics

def test_rise_time_of_a_first_order_step_is_tau_ln_9() -> None:
    """y = 1 - e^{-t/τ} crosses 10 % at τ ln(10/9) and 90 % at τ ln 10: rise time τ ln 9, up and down."""
    t = np.arange(0.0, 10 * TAU, 0.01)
    up = 1.0 - np.exp(-t / TAU)
    assert rise_time(t, up, 0.0, 1.0) == pytest.approx(TAU * math.log(9), abs=1e-4)
    assert rise_time(t, 3.0 - 2.0 * up, 3.0, 1.0) == pytest.approx(TAU * math.log(9), abs=1e-4)
    assert math.isnan(rise_time(t, 0.5 * up, 0.0, 1.0))  # never reaches 90 % of the move
    assert math.isnan(rise_time(t, up, 1.0, 1.0))  # no move


def test_ise_of_an_exponential_error_is_tau_over_2() -> None:
    """∫_0^∞ (e^{-t/τ})² dt = τ/2 (and the trapezoid rule skips non-finite samples)."""
    t = np.arange(0.0, 30 * TAU, 0.001)
    e = np.exp(-t / TAU)
    assert ise(t, e, np.zeros_like(e)) == pytest.approx(TAU / 2, rel=1e-6)
    e_gap = e.copy()
    e_gap[5000] = np.nan
    assert ise(t, e_gap, np.zeros_like(e)) == pytest.approx(TAU / 2, rel=1e-4)


def test_step_metrics_of_a_first_order_loop() -> None:
    """A unit-gain first-order response to a 0 -> 1 -> 0 square: per step rise τ ln 9, 2 % settling
    τ ln 50, no overshoot, IAE of r - y = τ, ISE = τ/2; against a model equal to y: zero errors."""
    ts, half = 0.001, 15 * TAU
    t = np.arange(0.0, 2 * half, ts)
    r = (t < half - 1e-12).astype(float)
    s = 1.0 - np.exp(-t / TAU)
    y = np.where(r > 0, s, 0.0)
    i = int(np.argmax(r == 0))
    y[i:] = y[i - 1] * np.exp(-(t[i:] - t[i - 1]) / TAU)  # the decay from where it was
    steps = step_metrics(t, y, r, initial_from=0.0)
    assert len(steps) == 2
    for st in steps:
        assert st["rise_s"] == pytest.approx(TAU * math.log(9), abs=2e-3)
        assert st["settling_s"] == pytest.approx(TAU * math.log(50), abs=2e-3)
        assert st["overshoot_pct"] == pytest.approx(0.0, abs=1e-9)
        assert st["iae"] == pytest.approx(TAU, rel=2e-3)
        assert st["ise"] == pytest.approx(TAU / 2, rel=2e-3)
    assert all(st["iae"] == 0.0 and st["ise"] == 0.0 for st in step_metrics(t, y, r, ym=y, initial_from=0.0))


# ------------------------------------------------------------------------------ report helpers

def test_decimate_keeps_extremes_and_order() -> None:
    x = np.linspace(0.0, 100.0, 50001)
    y = np.sin(x) + (x > 70) * 5.0
    y[12345] = 40.0  # a one-sample spike
    dx, dy = report.decimate(x, y, 1200)
    assert dx.size <= 1250 and np.all(np.diff(dx) > 0)
    assert dy.max() == 40.0 and dy.min() == y.min() and dx[-1] == x[-1]
    short = np.arange(10.0)
    assert np.array_equal(report.decimate(short, short, 1200)[1], short)


def test_reference_model_fit_gives_theta_star() -> None:
    """From r and y_m alone the fit recovers the model of the run, so θ* of eq. 8 is known from a log."""
    exp = load(EXPERIMENTS / "mrac_tau_2p4.toml", {"loop.duration": 30.0})
    res = simulate(exp)
    am, bm = report.fit_reference_model(exp.ts, res.r, res.outputs["ym"])
    assert am == pytest.approx(exp.controller.params["am"], rel=1e-9)
    assert bm == pytest.approx(exp.controller.params["bm"], rel=1e-9)
    assert report.fit_reference_model(exp.ts, res.r, res.y) is None  # y is not that model's output


# ------------------------------------------------------------------------------ the registry

def test_registry_entries_are_complete_and_their_files_load() -> None:
    entries, skipped = reproduce.registry()
    names = [e.name for e in entries]
    assert len(names) == len(set(names))
    figures = {e.figure for e in entries}
    for fig in ("Fig. 10", "Fig. 11", "Fig. 12", "Fig. 13", "Fig. 14", "Fig. 15", "table 2.3.5", "Ilustr. 3",
                "Ilustr. 9", "Ilustr. 23", "Ilustr. 24", "Ilustr. 27", "Ilustr. 28", "Ilustr. 29"):
        assert fig in figures
    for e in entries:
        assert e.claim and e.measure and e.source, e.name
        # the claim or its source names the seed's figure, table, section or equation
        assert re.search(r"(Fig\.|Ilustr\.|eq\.|section|table|Figure)", e.claim + e.source), e.name
        for run in e.runs:
            assert (EXPERIMENTS / run.file).exists(), run.file
            load(EXPERIMENTS / run.file, dict(run.overrides))
    for s in skipped:  # anything that cannot run says why
        assert s.verdict == report.SKIPPED and s.reason


# regression pins: the verdicts of docs/report.md as measured when each entry was written; a
# change here is a change of a reproduced result, to be looked at before the pin is moved
EXPECTED = {
    "paper-fig10": report.REPRODUCED, "paper-fig11": report.PARTLY, "paper-fig12": report.REPRODUCED,
    "paper-fig7-9": report.REPRODUCED, "paper-fig13": report.REPRODUCED, "paper-bm-range": report.PARTLY,
    "paper-fig14": report.REPRODUCED, "paper-fig15": report.PARTLY, "paper-large-steps": report.PARTLY,
    "paper-normalized": report.REPRODUCED, "thesis-table-2.3.5": report.REPRODUCED,
    "thesis-ilustr3": report.REPRODUCED, "thesis-ilustr9": report.REPRODUCED,
    "thesis-ilustr23": report.REPRODUCED, "thesis-ilustr24": report.REPRODUCED,
    "thesis-ilustr27": report.REPRODUCED, "thesis-ilustr28": report.REPRODUCED,
    "thesis-ilustr29": report.REPRODUCED,
}


def test_every_reproduction_runs_to_its_verdict(tmp_path: Path) -> None:
    entries, _ = reproduce.registry()
    chosen = [e for e in entries if e.name in EXPECTED]
    assert len(chosen) == len(EXPECTED)
    path, sections = reproduce.reproduce(chosen, tmp_path)
    got = {s.anchor: s.verdict for s in sections}
    assert got == EXPECTED, {k: (v, EXPECTED[k]) for k, v in got.items() if v != EXPECTED[k]}
    doc = json.loads((tmp_path / "reproduce.json").read_text())
    assert [d["name"] for d in doc] == list(got)
    by_name = {d["name"]: d for d in doc}
    # the headlines carry the numbers their entries measure. Derived: the listing's share of
    # T = 100 µs, 45 single-cycle instructions (Figs. 7 + 9, counted in tests/test_kernels_c31.py)
    # at 40 ns; the 2.3.5 loop's overshoot, 13.04 % from its difference equations
    # (tests/test_lagrange_experiments.py). A regression pin, measured 2026-12-16: Fig. 13's
    # overshoot, an adaptive transient with no closed form (docs/experiments.md quotes it).
    assert f"{100 * 45 * 40e-9 / 100e-6:.1f} %" in by_name["paper-fig7-9"]["headline"]
    assert "13.0 %" in by_name["thesis-ilustr3"]["headline"]
    assert "14.7 %" in by_name["paper-fig13"]["headline"]  # regression pin
    text = path.read_text()
    assert text.count("<section id=") == len(chosen)
    assert text.count("class='plot'") == len(chosen)  # one interactive plot per figure


def test_page_is_self_contained(tmp_path: Path) -> None:
    entries = {e.name: e for e in reproduce.registry()[0]}
    path, _ = reproduce.reproduce([entries["thesis-table-2.3.5"], entries["thesis-ilustr3"]], tmp_path)
    text = path.read_text()
    assert not re.search(r"<(script|link|img|iframe)[^>]+(src|href)\s*=\s*['\"]?(https?:)?//", text, re.I)
    assert "<link" not in text
    assert text.count("Plotly.newPlot") == 1  # one render loop over every figure
    assert len(text) > 3_000_000  # plotly.js is inside the page
    assert "“" in text and "thesis (seed 001)" in text and "reproduced" in text


def test_with_overrides_shortens_every_run() -> None:
    entries = {e.name: e for e in reproduce.registry()[0]}
    short = entries["paper-fig13"].with_overrides(**{"loop.duration": 20.0})
    assert all(dict(r.overrides)["loop.duration"] == 20.0 for r in short.runs)
    assert short.claim == entries["paper-fig13"].claim


def test_reproduce_cli_list_and_bad_only(capsys: pytest.CaptureFixture[str]) -> None:
    assert reproduce.main(["--list"]) == 0
    assert "thesis-ilustr23" in capsys.readouterr().out
    assert reproduce.main(["--only", "paper-fig99"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "paper-fig99" in err[0] and "paper-fig10" in err[0]


# ------------------------------------------------------------------------------ one logged run

@pytest.fixture(scope="module")
def mrac_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "good.mcap"
    simulate_to_mcap(load(EXPERIMENTS / "mrac_gamma_good.toml", {"loop.duration": 40.0}), path)
    return path


def test_run_report_has_step_metrics_and_theta_star(mrac_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.html"
    assert report.main([str(mrac_log), "-o", str(out)]) == 0
    text = out.read_text()
    assert "θ1* = b_m/b" in text and "step metrics per reference step" in text
    assert "rise 10-90 %" in text and "ISE of y - y_m" in text
    [sec] = report.run_sections(mrac_log)
    th1, th2 = continuous_ideal(1 / 1.4, 1.01, 1 / 1.4, 1.01)
    rows = {q: (m, e) for q, m, e in sec.measured}
    # the ideal values, to the table's 4 significant digits (θ2* = 0 comes out as ~1e-14)
    assert float(rows["final theta1"][1].split()[0]) == pytest.approx(th1, rel=1e-3, abs=1e-6)
    assert float(rows["final theta2"][1].split()[0]) == pytest.approx(th2, rel=1e-3, abs=1e-6)
    assert len(sec.steps[0].steps) == 4  # the start from rest and three edges of the 0/1 square in 40 s


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_report_bad_input_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "missing.mcap"
    assert report.main([str(missing)]) == 2
    assert "does not exist" in _one_line(capsys)
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not a log\n")
    assert report.main([str(text)]) == 2
    assert "not an MCAP file" in _one_line(capsys)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert report.main([str(empty)]) == 2
    assert "empty" in _one_line(capsys)
    assert report.main([str(tmp_path)]) == 2
    assert "directory" in _one_line(capsys)
    foreign = tmp_path / "foreign.mcap"
    with McapLog(foreign) as m:
        m.write("/camera/info", {"k": 1, "fps": 30}, 1)
    assert report.main([str(foreign)]) == 2
    assert "no adaptlab" in _one_line(capsys)


def test_truncated_log_says_where_it_ends(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A logger killed mid-chunk: the page is written from the complete chunks, says where they end,
    and the command still exits 2 (the input is damaged) with one line saying the same."""
    full = tmp_path / "full.mcap"
    exp = load(EXPERIMENTS / "mrac_gamma_good.toml", {"loop.duration": 30.0})
    with McapLog(full, chunk_size=4096) as m:
        seq = [0]

        def log(key: str, msg: dict) -> None:
            seq[0] += 1
            m.write(key, msg, seq[0])

        simulate(exp, log)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    chk = report.check_mcap(cut)
    assert not chk.complete and chk.messages > 0 and 0 < chk.end_byte <= len(data) * 6 // 10
    assert chk.last_k is not None and 0 < chk.last_k < exp.ticks
    out = tmp_path / "cut.html"
    assert report.main([str(cut), "-o", str(out)]) == 2
    line = _one_line(capsys)
    assert "truncated" in line and f"byte {chk.end_byte}" in line and f"k = {chk.last_k}" in line
    assert f"wrote {out}" in line
    page = out.read_text()
    assert "is truncated" in page and f"k = {chk.last_k}" in page
    assert report.check_mcap(full).complete


def test_report_cli_entry_point_no_traceback(tmp_path: Path) -> None:
    """Through the real ``adaptlab`` command in its own process, as a user would run it."""
    bad = tmp_path / "x.mcap"
    bad.write_text("{}")
    p = adaptlab("report", str(bad), "-o", str(tmp_path / "x.html"), check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "not an MCAP file" in p.stderr


def test_cli_dispatches_reproduce(capsys: pytest.CaptureFixture[str]) -> None:
    from services import cli

    assert cli.main(["reproduce", "--list"]) == 0
    assert "paper-fig10" in capsys.readouterr().out
    assert cli.main(["report", str(EXPERIMENTS / "mrac_demo.toml")]) == 2
    assert "not an MCAP file" in _one_line(capsys)
