"""Benchmark (not a test): Lagrange design time and controller step cost against the number of
frequencies L + 1 = 2, 4, 8, 16, measured side by side (sizes interleaved within every round,
medians over rounds). Plant and spec of thesis section 2.3.5 (eqs. 2.58, 2.59), equispaced
frequencies ``ω_k = 2πk/(N Ts)`` (Note 2.1). Prints a markdown section; ``--write`` puts it into
docs/benchmarks.md as ``## Lagrange design and controller cost`` (replacing an older one).

    .venv/bin/python bench/lagrange.py [--rounds 7] [--steps 20000] [--write]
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
from scipy.signal import lfilter

from services.algorithms.controllers.lagrange import LagrangeController
from services.algorithms.design.lagrange import design_from_params, filter_bank_output

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "benchmarks.md"
HEADING = "## Lagrange design and controller cost"
TS = 0.25
EXAMPLE = {"plant_num": [0.1175], "plant_den": [1.0, -0.8825], "plant_delay": 5,
        "desired_num": [0.1106], "desired_den": [1.0, -0.7788], "desired_delay": 5}
SIZES = (2, 4, 8, 16)


def omega_for(n_freq: int) -> list[float]:
    N = 2 * (n_freq - 1) + 1
    return [2 * math.pi * k / (N * TS) for k in range(n_freq)]


def per_call(fn, min_time: float = 0.05) -> float:
    """Seconds per call of ``fn``, called enough times to last ``min_time``."""
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        dt_ = time.perf_counter() - t0
        if dt_ >= min_time:
            return dt_ / n
        n *= 2


def step_cost(ctl: LagrangeController, e: list[float]) -> float:
    step = ctl.step
    s = ctl.initial_state()
    t0 = time.perf_counter()
    for v in e:
        s, _ = step(s, v, 0.0)
    return (time.perf_counter() - t0) / len(e)


def measure(rounds: int, steps: int) -> list[dict]:
    rng = np.random.default_rng(1)
    e = rng.standard_normal(steps)
    e_list = [float(v) for v in e]
    res: dict[int, dict[str, list[float]]] = {n: {} for n in SIZES}
    ctls = {n: LagrangeController(ts=TS, **EXAMPLE, omega=omega_for(n), allow_unstable=True)
            for n in SIZES}
    for _ in range(rounds):
        for n in SIZES:  # interleaved: every size sees the same machine state within a round
            om = omega_for(n)
            ctl = ctls[n]
            des = ctl.design
            r = res[n]
            r.setdefault("design", []).append(per_call(lambda om=om: design_from_params(TS, **EXAMPLE,
                                                                                        omega=om)))
            r.setdefault("build", []).append(per_call(
                lambda om=om: LagrangeController(ts=TS, **EXAMPLE, omega=om, allow_unstable=True)))
            r.setdefault("step", []).append(step_cost(ctl, e_list))
            r.setdefault("lfilter", []).append(
                per_call(lambda des=des: lfilter(des.controller_num, [1.0], e)) / steps)
            r.setdefault("bank", []).append(per_call(lambda des=des: filter_bank_output(des, e)) / steps)
    rows = []
    for n in SIZES:
        des = ctls[n].design
        rows.append({"n_freq": n, "taps": des.N, "stable": des.stable,
                     **{k: statistics.median(v) for k, v in res[n].items()},
                     **{f"{k}_min": min(v) for k, v in res[n].items()}})
    return rows


def section(rows: list[dict], rounds: int, steps: int, load: tuple[float, float]) -> str:
    now = subprocess.run(["date", "-u", "+%Y-%m-%d %H:%M UTC"], capture_output=True, text=True).stdout.strip()
    arch = subprocess.run(["uname", "-m"], capture_output=True, text=True).stdout.strip()
    ncpu = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    lines = [
        HEADING, "",
        f"Run {now} with `bench/lagrange.py --rounds {rounds} --steps {steps}` on {arch}, "
        f"{ncpu} CPUs (nproc), Python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}; load average (1 min) at start / end {load[0]:.2f} / {load[1]:.2f}.",
        "",
        "Plant and spec of thesis section 2.3.5, equispaced frequencies (Note 2.1). Medians over "
        f"{rounds} rounds, sizes interleaved within each round. *design*: `design_from_params` "
        "(responses, weights eq. 2.29, filters, coefficients, realized polynomial, closed-loop "
        "poles); *build*: `LagrangeController(...)` (validation + design); *step*: "
        f"`LagrangeController.step` in a Python loop over {steps} samples (the realized FIR, "
        "state a tuple); *lfilter*: scipy of the same polynomial on the whole batch; *bank*: the "
        "recursive filter bank of eq. 2.51 with lfilter, on the whole batch.",
        "",
        "| L+1 | N taps | design µs | build µs | step µs/sample (min) | lfilter ns/sample | "
        "bank ns/sample | design stable |",
        "|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(f"| {r['n_freq']} | {r['taps']} | {r['design'] * 1e6:,.0f} | {r['build'] * 1e6:,.0f} | "
                     f"{r['step'] * 1e6:.2f} ({r['step_min'] * 1e6:.2f}) | {r['lfilter'] * 1e9:.1f} | "
                     f"{r['bank'] * 1e9:.1f} | "
                     f"{'yes' if r['stable'] else 'no'} |")
    lines += ["", "The step cost is the per-tick budget on the bus (the controller service calls "
              "`step` once per `y`): a fixed part (the Python call, the new state, the outputs dict) "
              "plus the N-term sum and the N-tuple window, which grow with N; on a loaded machine "
              "the minimum over rounds (in parentheses) is the better estimate of the cost itself. "
              "The design runs once per experiment start and per `adaptlab set` of a design "
              "parameter; about half of it at small N is scipy's `freqz` overhead. A load average "
              "above ~0.5 means other work shared the 2 cores: differences smaller than about 30 % "
              "(e.g. design against build, which includes it) are noise; rerun `bench/lagrange.py "
              "--write` to refresh this section.", ""]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--steps", type=int, default=20000)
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
