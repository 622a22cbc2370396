"""What the benchmarks share: the machine line of a section and putting a section into
docs/benchmarks.md (replacing an older one under the same heading); starting `up`, finding its
processes, and following the loop's tick."""

from __future__ import annotations

import os
import platform
import re
import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "benchmarks.md"


def machine(command: str, load: tuple[float, float]) -> str:
    now = subprocess.run(["date", "-u", "+%Y-%m-%d %H:%M UTC"], capture_output=True, text=True).stdout.strip()
    arch = subprocess.run(["uname", "-m"], capture_output=True, text=True).stdout.strip()
    ncpu = len(os.sched_getaffinity(0))  # not nproc: it obeys OMP_NUM_THREADS, which Dask sets to 1
    return (f"Run {now} with `{command}` on {arch}, {ncpu} CPUs, Python "
            f"{platform.python_version()}, numpy {np.__version__}; load average (1 min) at start / "
            f"end {load[0]:.2f} / {load[1]:.2f}.")


def write_section(heading: str, text: str, path: Path = DOC) -> None:
    doc = path.read_text()
    pat = re.compile(rf"^{re.escape(heading)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pat.search(doc):
        doc = pat.sub(lambda _: text + "\n", doc, count=1)
    else:
        doc = doc.rstrip("\n") + "\n\n" + text
    path.write_text(doc.rstrip("\n") + "\n")


def start_up(args: list[str]) -> tuple[subprocess.Popen, list[str], list[str]]:
    """``adaptlab up ARGS`` as a user runs it: the process, the routers' endpoints it printed,
    and its stderr lines (read on by a thread, for a failure's message)."""
    up = subprocess.Popen([sys.executable, "-m", "services", "up", *args], cwd=REPO,
                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    endpoints: list[str] = []
    lines: list[str] = []
    for line in up.stderr:  # type: ignore[union-attr]
        lines.append(line)
        if m := re.search(r"routers? (.*), logs in", line):
            endpoints = m.group(1).split()
            break
    threading.Thread(target=lambda: lines.extend(up.stderr), daemon=True).start()  # type: ignore[arg-type]
    assert endpoints, "".join(lines)
    return up, endpoints, lines


def pids(*texts: str) -> list[int]:
    """Processes whose command line holds every one of ``texts`` (a service `up` started)."""
    out = []
    for pid in os.listdir("/proc"):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if all(t in cmd for t in texts):
            out.append(int(pid))
    return out


class TickWatch:
    """The newest tick ``k`` of a loop's ``plant/y`` as a session hears it, and a wait until the
    loop is past a tick. Payloads that are not a y are ignored (a flood's junk, say)."""

    def __init__(self, s: zenoh.Session, root: str) -> None:
        self.k = -1
        self._cv = threading.Condition()
        self._sub = s.declare_subscriber(f"{root}/plant/y", self._on_y)

    def _on_y(self, smp: zenoh.Sample) -> None:
        try:
            k = int(msgpack.unpackb(smp.payload.to_bytes())["k"])
        except Exception:
            return
        with self._cv:
            if k > self.k:
                self.k = k
                self._cv.notify_all()

    def past(self, k: int, timeout: float, what: str = "the loop did not start") -> int:
        """Wait until a y of a tick after ``k`` came; the newest tick then."""
        with self._cv:
            assert self._cv.wait_for(lambda: self.k > k, timeout), what
            return self.k

    def close(self) -> None:
        self._sub.undeclare()
