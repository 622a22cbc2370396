"""The reproduction page and a run report in a real headless browser (Debian's chromium).

Checks, per page: it loads with no console error (chromium's console log on stderr, and the page's
own record of every error event, rejected promise and console.error), every figure renders (each
plot div holds plotly's SVG with drawn traces after the scripts ran), nothing is fetched from the
network (the page is self-contained; chromium's resolver and proxy lead nowhere, so a fetch would
fail loudly), and a screenshot is kept under the test's temporary directory (not blank).

Never skipped: without chromium the test fails and says how to get it (``./lab setup``).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest
from conftest import EXPERIMENTS

from services.core.experiment import load
from services.offline import report, reproduce
from services.offline.simulate import simulate_to_mcap

QUICK = ("paper-fig12", "thesis-table-2.3.5", "thesis-ilustr23")  # MRAC with θ*, a design, precomp
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-logging=stderr", "--v=0", "--host-resolver-rules=MAP * ~NOTFOUND",
         "--proxy-server=127.0.0.1:9", "--virtual-time-budget=15000", "--window-size=1280,2600")
CONSOLE_ERROR = re.compile(r"CONSOLE.*(Uncaught|Error|error|Failed|Refused)|ERR_", re.S)


def chromium() -> str:
    exe = shutil.which("chromium")
    if exe is None:
        pytest.fail("chromium is not installed: `./lab setup` installs Debian's chromium package "
                    "(apt-get install chromium), which this browser test needs")
    return exe


class PlotScan(HTMLParser):
    """For every <div class="plot" id=...>: whether plotly's main SVG and drawn traces are inside."""

    def __init__(self) -> None:
        super().__init__()
        self.plots: dict[str, dict[str, int]] = {}
        self.stack: list[str | None] = []  # the plot id each open div belongs to
        self.status: dict[str, str] = {}

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        owner = self.stack[-1] if self.stack else None
        if tag == "div":
            if "plot" in a.get("class", "").split():
                owner = a.get("id", "")
                self.plots[owner] = {"svg": 0, "traces": 0}
            if a.get("id") == "js-status":
                self.status = a
            self.stack.append(owner)
        if owner is None:
            return
        classes = a.get("class", "").split()
        if tag == "svg" and "main-svg" in classes:
            self.plots[owner]["svg"] += 1
        if tag == "path" and ("js-line" in classes or "point" in classes):
            self.plots[owner]["traces"] += 1

    def handle_endtag(self, tag: str) -> None:
        if tag == "div" and self.stack:
            self.stack.pop()


def open_in_browser(page: Path, tmp_path: Path, name: str) -> tuple[PlotScan, str, Path]:
    shot = tmp_path / f"{name}.png"
    profile = tmp_path / f"chromium-profile-{name}"
    p = subprocess.run([chromium(), *FLAGS, f"--user-data-dir={profile}", f"--screenshot={shot}",
                        "--dump-dom", page.resolve().as_uri()], capture_output=True, text=True, timeout=180)
    shutil.rmtree(profile, ignore_errors=True)  # keep the screenshot, not the browser's profile
    assert p.returncode == 0, f"chromium exited {p.returncode}:\n{p.stderr[-3000:]}"
    scan = PlotScan()
    scan.feed(p.stdout)
    return scan, p.stderr, shot


def check_page(page: Path, tmp_path: Path, name: str) -> PlotScan:
    source = page.read_text()
    n_plots = source.count("<div class='plot'")
    assert n_plots > 0
    assert not re.search(r"<(script|link|img|iframe)[^>]+(src|href)\s*=\s*['\"]?(https?:)?//", source, re.I)
    scan, log, shot = open_in_browser(page, tmp_path, name)
    console = [line for line in log.splitlines() if "CONSOLE" in line or "ERR_" in line]
    bad = [line for line in console if CONSOLE_ERROR.search(line)]
    assert not bad, "console errors:\n" + "\n".join(bad)
    assert scan.status, "the page's status element is missing from the rendered DOM"
    assert scan.status.get("data-errors") == "0", scan.status
    assert scan.status.get("data-figures") == str(n_plots)
    assert scan.status.get("data-rendered") == str(n_plots), scan.status
    assert len(scan.plots) == n_plots
    for pid, got in scan.plots.items():
        assert got["svg"] >= 1, f"figure {pid} has no plotly SVG"
        assert got["traces"] >= 1, f"figure {pid} drew no trace"
    assert shot.exists() and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image  # matplotlib's dependency

    with Image.open(shot) as im:
        assert im.size == (1280, 2600)
        colours = im.convert("RGB").getcolors(maxcolors=1 << 20)
        assert colours is not None and len(colours) > 50, "the screenshot is blank"
    return scan


def test_reproduce_page_in_chromium(tmp_path: Path) -> None:
    entries = {e.name: e for e in reproduce.registry()[0]}
    page, sections = reproduce.reproduce([entries[n] for n in QUICK], tmp_path / "out")
    assert all(s.verdict != report.ERROR for s in sections)
    scan = check_page(page, tmp_path, "reproduce")
    assert len(scan.plots) == len(QUICK)


def test_run_report_in_chromium(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    simulate_to_mcap(load(EXPERIMENTS / "mrac_tau_0p4.toml", {"loop.duration": 40.0}), log)
    page = tmp_path / "run.html"
    assert report.main([str(log), "-o", str(page)]) == 0
    check_page(page, tmp_path, "run")
