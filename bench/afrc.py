"""Benchmark (not a test): the adaptive frequency-response compensator's per-sample cost against the
number of bands L + 1 = 2, 4, 8, 16, measured side by side (sizes interleaved within every round,
medians over rounds). Plant and spec of thesis section 2.3.5 (eqs. 2.58, 2.59) with equispaced
frequencies ``ω_k = 2πk/(N Ts)`` (Note 2.1), as bench/lagrange.py; the controller drives an FOPDT
with 1.2 times the nominal gain, so the estimates move and it redesigns at every sample. Prints a
markdown section; ``--write`` puts it into docs/benchmarks.md as
``## Adaptive frequency-response compensator cost`` (replacing an older one).

    .venv/bin/python bench/afrc.py [--rounds 5] [--steps 600] [--write]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy
from _doc import write_section

from services.algorithms.controllers.afrc import AfrcController
from services.algorithms.plants.fopdt import FopdtPlant

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "benchmarks.md"
HEADING = "## Adaptive frequency-response compensator cost"
TS = 0.25
PERIOD = 0.25  # s, the thesis's sample time: the budget of one step
EXAMPLE = {"plant_num": [0.1175], "plant_den": [1.0, -0.8825], "plant_delay": 5,
           "desired_num": [0.1106], "desired_den": [1.0, -0.7788], "desired_delay": 5}
SIZES = (2, 4, 8, 16)
WARM = 60  # samples before timing: past the identifier's window fill (N + 1 <= 32)


def omega_for(n_freq: int) -> list[float]:
    N = 2 * (n_freq - 1) + 1
    return [2 * math.pi * k / (N * TS) for k in range(n_freq)]


def loop_cost(ctl: AfrcController, steps: int) -> dict[str, float]:
    """Seconds per ``step`` in the closed loop (wall and this thread's CPU), and what the steps did."""
    plant = FopdtPlant(ts=TS, K=1.2, T=2.0, tau=1.0, y0=0.5, u0=0.5 / 1.2)
    ps, s = plant.initial_state(), ctl.initial_state()
    times, cpu = [], []
    redesigns = 0
    for k in range(WARM + steps):
        y = plant.output(ps, k)
        r = 1.0 + 0.2 * math.sin(0.3 * k * TS)
        c0, t0 = time.thread_time(), time.perf_counter()
        s2, out = ctl.step(s, r, y)
        dt, dc = time.perf_counter() - t0, time.thread_time() - c0
        if k >= WARM:
            times.append(dt)
            cpu.append(dc)
            redesigns += s2.tried != s.tried
        s = s2
        ps = plant.step(ps, out["u"], k)
    return {"step": statistics.median(times), "cpu": statistics.median(cpu),
            "redesigned": redesigns / steps,
            "refused": out["unstable_count"] + out["infeasible_count"], "state": s}


def per_call(fn, min_time: float = 0.05) -> float:
    """CPU seconds of this thread per call of ``fn``, called enough times to use ``min_time``."""
    n = 1
    while True:
        t0 = time.thread_time()
        for _ in range(n):
            fn()
        dt = time.thread_time() - t0
        if dt >= min_time:
            return dt / n
        n *= 2


def measure(rounds: int, steps: int) -> list[dict]:
    ctls = {n: AfrcController(ts=TS, omega=omega_for(n), **EXAMPLE) for n in SIZES}
    res: dict[int, dict[str, list[float]]] = {n: {} for n in SIZES}
    for _ in range(rounds):
        for n in SIZES:  # interleaved: every size sees the same machine state within a round
            ctl, r = ctls[n], res[n]
            got = loop_cost(ctl, steps)
            for key in ("step", "cpu", "redesigned", "refused"):
                r.setdefault(key, []).append(got[key])
            st = got["state"]
            ident = ctl.identifier
            r.setdefault("identify", []).append(per_call(
                lambda ident=ident, st=st: ident.advance(st.ident, 1.0, 0.5)))
            ab = np.array(st.tried)
            r.setdefault("redesign", []).append(per_call(lambda ctl=ctl, ab=ab: ctl.redesign(ab)))
    rows = []
    for n in SIZES:
        rows.append({"n_freq": n, "taps": 2 * n - 1,
                     **{k: statistics.median(v) for k, v in res[n].items()},
                     "step_min": min(res[n]["step"])})
    return rows


def section(rows: list[dict], rounds: int, steps: int, load: tuple[float, float]) -> str:
    now = subprocess.run(["date", "-u", "+%Y-%m-%d %H:%M UTC"], capture_output=True, text=True).stdout.strip()
    arch = subprocess.run(["uname", "-m"], capture_output=True, text=True).stdout.strip()
    ncpu = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    lines = [
        HEADING, "",
        f"Run {now} with `bench/afrc.py --rounds {rounds} --steps {steps}` on {arch}, {ncpu} CPUs "
        f"(nproc), Python {platform.python_version()}, numpy {np.__version__}, scipy "
        f"{scipy.__version__}; load average (1 min) at start / end {load[0]:.2f} / {load[1]:.2f}.",
        "",
        "`AfrcController.step` (services/algorithms/controllers/afrc.py, docs/afrc.md) in a Python "
        f"closed loop on an FOPDT with 1.2 times the nominal gain, {steps} timed samples per round "
        f"after {WARM} of warm-up, medians over {rounds} rounds with the sizes interleaved; plant and "
        "spec of thesis section 2.3.5 with equispaced frequencies (Note 2.1). *identify*: the "
        "identifier's update (eqs. 3.21-3.24) alone; *redesign*: chapter II's `design_lagrange` on "
        "the identified points plus the stability check; *redesigned*: the share of samples whose "
        "clamped estimates changed, so the step redesigned.",
        "",
        "| L+1 | N taps | step CPU µs/sample | step wall µs/sample (min) | CPU % of a 0.25 s period | "
        "identify µs | redesign µs | redesigned | refused designs |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['n_freq']} | {r['taps']} | {r['cpu'] * 1e6:,.0f} | {r['step'] * 1e6:,.0f} "
                     f"({r['step_min'] * 1e6:,.0f}) | {100 * r['cpu'] / PERIOD:.2f} | "
                     f"{r['identify'] * 1e6:,.0f} | {r['redesign'] * 1e6:,.0f} | "
                     f"{100 * r['redesigned']:.0f} % | {r['refused']:.0f} |")
    first, last = rows[0], rows[-1]
    lines += ["", f"From {first['n_freq']} to {last['n_freq']} bands the step's CPU time grows "
              f"{last['cpu'] / first['cpu']:.1f} times, nearly all of it in the redesign (scipy's "
              "`freqz` of the design's responses, the band filters' convolutions and the roots of the "
              "closed-loop polynomial, whose degree grows with N); the identifier's matrix products "
              f"stay small. {last['n_freq']} bands use {100 * last['cpu'] / PERIOD:.1f} % of the thesis's "
              "0.25 s period in CPU time, so the step stays in Python (no C kernel). A load average "
              "above ~0.5 means other work shared "
              "the 2 cores and the wall times wait for it: the CPU time (`time.thread_time`, median "
              "over samples and rounds) is the cost itself, the wall minimum (in parentheses) the "
              "best a loaded machine gave; *identify* and *redesign* are CPU times per call; rerun "
              "`bench/afrc.py --write` to refresh this section.", ""]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--write", action="store_true", help=f"put the section into {DOC.relative_to(REPO)}")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    rows = measure(args.rounds, args.steps)
    text = section(rows, args.rounds, args.steps, (load0, os.getloadavg()[0]))
    print(text)
    if args.write:
        write_section(HEADING, text)
        print(f"wrote {DOC.relative_to(REPO)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
