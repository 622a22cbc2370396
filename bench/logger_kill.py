"""Benchmark (not a test): what a logger SIGKILL costs the log of a run `adaptlab up` runs (the
table "Data lost at a logger SIGKILL" of docs/reliability.md). The logger of `up
experiments/mrac_demo.toml` is SIGKILLed once the loop is past ``--at`` ticks; `up`'s
supervisor starts a new one, which writes the rest into ``<out>.part1.mcap``, and `up` joins the
parts at the end. Counted in the joined file: ticks of plant/y missing among the run's ticks
(realtime: the loop goes on while no logger is there; lockstep pauses for it).

    .venv/bin/python bench/logger_kill.py [--runs 3]
"""

from __future__ import annotations

import argparse
import os
import signal
import tempfile
from pathlib import Path

import zenoh
from _doc import TickWatch, pids, start_up

from services.core import bus
from services.logger.mcap_io import read_mcap

ROOT = "adaptlab/mrac"


def one(tmp: Path, timing: str, ticks: int, at: int) -> dict[str, int]:
    out = tmp / "run.mcap"
    up, endpoints, lines = start_up(["experiments/mrac_demo.toml", "--timing", timing, "--set",
                                     f"loop.duration={ticks * 0.01}", "--port", "0", "--out", str(out)])
    with zenoh.open(bus.make_config(connect=endpoints)) as s:
        watch = TickWatch(s, ROOT)
        watch.past(at, 120)
        (pid,) = pids("services logger", str(out.with_suffix(".logs")))
        k_kill = watch.k
        os.kill(pid, signal.SIGKILL)
        code = up.wait(ticks * 0.01 + 180)
        watch.close()
    assert code == 0, "".join(lines[-20:])
    got = {m["k"] for m in read_mcap(out)[f"{ROOT}/plant/y"] if "owner" in m}
    return {"k_kill": k_kill, "lost": sum(1 for k in range(ticks) if k not in got)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    print("| loop | killed past tick | ticks lost | of |")
    print("|---|---:|---:|---:|")
    for _ in range(args.runs):
        for timing, ticks, at in (("realtime", 1000, 400), ("lockstep", 3000, 1000)):
            with tempfile.TemporaryDirectory(prefix="adaptlab-logger-kill-") as d:
                r = one(Path(d), timing, ticks, at)
            print(f"| {timing} | {r['k_kill']} | {r['lost']} | {ticks} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
