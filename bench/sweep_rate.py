"""Benchmark (not a test): sweep runs per second on 1 and 2 local workers and on Dask with 2 worker
processes, and the overhead per run against the bare C kernel, measured side by side (the kinds
alternate within every round; medians over rounds). The sweep: experiments/mrac_demo.toml
(6000 ticks at 100 Hz, the float64 C batch loop) over γ × the reference's amplitude, so some runs
diverge and stop early, as in a real sweep. Prints a markdown section; ``--write`` puts it into
docs/benchmarks.md as ``## Sweep throughput`` (replacing an older one).

    .venv/bin/python bench/sweep_rate.py [--rounds 3] [--runs 2000] [--write]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _doc import REPO, machine, write_section

from services.algorithms.registry import build_controller, build_plant
from services.core.experiment import load
from services.kernels.f64 import mrac_loop
from services.offline.sweep_exec import run_sweep
from services.offline.sweep_run import DEFAULT_BOUND, Job, run_point
from services.offline.sweep_space import Space, parse_axis

HEADING = "## Sweep throughput"
EXP = REPO / "experiments" / "mrac_demo.toml"


def space(runs: int) -> Space:
    n_g = max(1, runs // 4)
    return Space((parse_axis(f"controller.mrac.gamma=log:1:1e5:{n_g}"),
                  parse_axis("reference.signal.0.high=list:0.5,1,2,4")))


def bare_kernel(reps: int = 50) -> float:
    """Seconds per run of the C loop alone, plant and controller built once (the floor)."""
    exp = load(EXP)
    plant = build_plant(exp.plant_model, exp.ts, exp.plant_params)
    ctrl = build_controller("mrac", exp.ts, exp.controller.params)
    ref = exp.reference_signal()
    r = np.array([ref.at(k) for k in range(exp.ticks)])
    t0 = time.perf_counter()
    for _ in range(reps):
        mrac_loop(ctrl, plant.phi, plant.gam, plant.load, plant.y0, r)
    return (time.perf_counter() - t0) / reps


def in_process(sp: Space) -> float:
    """Seconds per run of ``run_point`` (load + simulate + metrics), no table, no pool."""
    job = Job(EXP.read_text(), str(EXP), {}, DEFAULT_BOUND, ())
    pts = sp.points()
    t0 = time.perf_counter()
    for i, p in enumerate(pts):
        run_point(job, i, 0, p)
    return (time.perf_counter() - t0) / len(pts)


def swept(sp: Space, tmp: Path, **kw) -> float:
    out = tmp / f"s{time.monotonic_ns()}.csv"
    t0 = time.perf_counter()
    res = run_sweep(EXP, sp, out, progress=False, **kw)
    dt = time.perf_counter() - t0
    assert res.done == len(sp) and res.errors == 0
    return dt / len(sp)


def measure(rounds: int, runs: int) -> tuple[dict[str, list[float]], float, int]:
    from distributed import LocalCluster

    sp = space(runs)
    res: dict[str, list[float]] = {k: [] for k in ("bare", "in_process", "1 worker", "2 workers",
                                                    "dask 2 workers")}
    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None)
    start = time.perf_counter() - t0
    diverged = 0
    try:
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d)
            # warm: each process imports adaptlab once (the first Dask task pays seconds for it)
            swept(space(8), tmp, dask=cluster.scheduler_address)
            swept(space(8), tmp, workers=2)
            for i in range(rounds):
                res["bare"].append(bare_kernel())
                res["in_process"].append(in_process(sp))
                res["1 worker"].append(swept(sp, tmp, workers=1))
                res["2 workers"].append(swept(sp, tmp, workers=2))
                res["dask 2 workers"].append(swept(sp, tmp, dask=cluster.scheduler_address))
                print(f"round {i + 1}/{rounds}: " + ", ".join(f"{k} {1 / v[-1]:.0f} runs/s"
                                                            for k, v in res.items()), file=sys.stderr)
            out = tmp / "count.csv"
            diverged = run_sweep(EXP, sp, out, progress=False).diverged
    finally:
        cluster.close()
    return res, start, diverged


def section(res: dict[str, list[float]], start: float, diverged: int, rounds: int, runs: int,
            load: tuple[float, float]) -> str:
    med = {k: statistics.median(v) for k, v in res.items()}
    n = len(space(runs))
    lines = [HEADING, "", machine(f"bench/sweep_rate.py --rounds {rounds} --runs {runs}", load), "",
             f"One sweep of {n} runs of `experiments/mrac_demo.toml` (6000 ticks, the float64 C batch "
             f"loop) over γ (log, 1 to 1e5) × amplitude (0.5, 1, 2, 4): {diverged} of them diverge "
             "and stop early. Each round runs every kind once, in the order below; medians over "
             f"{rounds} rounds. *bare kernel*: `mrac_loop` alone, plant and controller built once, "
             "over the 6000-tick run (no divergence stop, so it is the cost of a full run); *run_point*: "
             "what a worker does per run (parse the experiment with the point's values, simulate, "
             "metrics) in this process; the sweeps: `run_sweep` with its table, in this process "
             "(1 worker), on a 2-process pool, and on a Dask `LocalCluster` of 2 worker processes "
             f"on loopback (started once, in {start:.1f} s, and warmed by a small sweep first, neither "
             "counted).", "",
             "| kind | runs/s | ms per run | over the bare kernel, ms per run | vs 1 worker |",
             "|---|---:|---:|---:|---:|"]
    labels = {"bare": "bare kernel", "in_process": "run_point, in process"}
    for k, v in med.items():
        over = f"{(v - med['bare']) * 1e3:+.2f}" if k != "bare" else "-"
        rel = f"{med['1 worker'] / v:.2f}" if k not in ("bare", "in_process") else "-"
        lines.append(f"| {labels.get(k, k)} | {1 / v:,.0f} | {v * 1e3:.2f} | {over} | {rel} |")
    lines += ["", f"A run costs {med['in_process'] / med['bare']:.1f} times the bare kernel: the "
              "parse and validation of the experiment (it builds the plant and controller once to "
              "check them, then `simulate` builds them again), the reference as a vector "
              "(`Reference.series`) and the step metrics, all in Python. On 2 cores the pool gives "
              f"{med['1 worker'] / med['2 workers']:.2f} times one worker and Dask "
              f"{med['1 worker'] / med['dask 2 workers']:.2f}; the parent process (table, progress, "
              "and for Dask the scheduler) shares the same two cores. Rerun "
              "`bench/sweep_rate.py --write` to refresh this section.", ""]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--write", action="store_true", help="put the section into docs/benchmarks.md")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    res, start, diverged = measure(args.rounds, args.runs)
    text = section(res, start, diverged, args.rounds, args.runs, (load0, os.getloadavg()[0]))
    print(text)
    if args.write:
        write_section(HEADING, text)
        print("wrote docs/benchmarks.md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
