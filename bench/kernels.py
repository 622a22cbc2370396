"""Benchmark of the C kernels (not a test): float64 MRAC loop throughput against the pure-Python
loop, python-control and a plain -O2 C loop; emulated-chip throughput; cycle-timer jitter at
1 kHz and 10 kHz against time.sleep pacing. Writes the ``## C kernels`` section of
docs/benchmarks.md (other sections are left as they are).

    .venv/bin/python bench/kernels.py [--quick]
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from services.algorithms.controllers import mrac
from services.algorithms.plants.first_order import FirstOrderPlant
from services.kernels import c31, ffi, lib
from services.kernels.timer import CycleTimer

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "benchmarks.md"
TS = 1e-4
PARAMS = mrac.MracParams(ts=TS, gamma=2.0)
PLANT = FirstOrderPlant(ts=TS)

# The float64 loop of csrc/mrac_f64.c (same operations, projection included), standalone and
# calling nothing: the speed limit.
PLAIN_C = r"""#define _POSIX_C_SOURCE 200809L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
int main(int argc, char **argv) {
    long n = atol(argv[1]);
    double ts = %(ts).17g, gamma = %(gamma).17g, p = %(p).17g, km = %(km).17g, g = %(g).17g;
    double phi = %(phi).17g, gam = %(gam).17g;
    double th1 = 0, th2 = 0, ym = 0, f1 = 0, f2 = 0, y = 0, acc = 0;
    double *r = malloc(sizeof(double) * n), *o[5];
    for (int i = 0; i < 5; ++i) o[i] = calloc(n, sizeof(double)); /* like the kernel's arrays */
    for (long k = 0; k < n; ++k) {
        r[k] = ((k / 10000) %% 2) ? 2.5 : 1.0;
        for (int i = 0; i < 5; ++i) o[i][k] = 1; /* touch the pages before timing */
    }
    double lo = -1.0 / 0.0, hi = 1.0 / 0.0; /* the kernel's default projection bounds */
    double best = 1e30;
    for (int rep = 0; rep < 3; ++rep) {
    th1 = th2 = ym = f1 = f2 = y = 0;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; ++k) {
        double uc = r[k], e = y - ym, sc = gamma * ts;
        th1 = th1 - sc * f1 * e;
        th1 = th1 < lo ? lo : th1 > hi ? hi : th1; /* same projection, inline */
        th2 = th2 + sc * f2 * e;
        th2 = th2 < lo ? lo : th2 > hi ? hi : th2;
        double u = th1 * uc - th2 * y;
        o[0][k] = y; o[1][k] = u; o[2][k] = ym; o[3][k] = th1; o[4][k] = th2;
        ym = p * ym + km * uc; f1 = p * f1 + g * uc; f2 = p * f2 + g * y;
        y = phi * y + gam * u;
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double s = (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
    if (s < best) best = s;
    }
    for (long k = 0; k < n; k += 9973) acc += o[1][k] + o[4][k];
    printf("%%.6f %%.17g\n", best, y + acc);
    return 0;
}
"""


def best_of(fn, reps: int = 3) -> float:
    return min(fn() for _ in range(reps))


def f64_batch(n: int) -> float:
    cp = ffi.new("mrac_f64_params *")
    cp.ts, cp.gamma, cp.alpha, cp.p, cp.km, cp.g = TS, PARAMS.gamma, 1.0, PARAMS.p, PARAMS.km, PARAMS.g
    cp.th1_lo = cp.th2_lo = -math.inf
    cp.th1_hi = cp.th2_hi = math.inf
    r = np.where((np.arange(n) // 10000) % 2 == 1, 2.5, 1.0)
    bufs = [np.empty(n) for _ in range(5)]
    ptr = [ffi.from_buffer("double[]", b) for b in bufs]

    def once() -> float:
        cs = ffi.new("mrac_f64_state *")
        t0 = time.perf_counter()
        lib.mrac_f64_loop(cp, cs, PLANT.phi, PLANT.gam, 0.0, 0.0, ffi.from_buffer("double[]", r),
                          n, *ptr)
        return time.perf_counter() - t0

    return n / best_of(once)


def python_loop(n: int) -> float:
    def once() -> float:
        s, ps = mrac.initial_state(PARAMS), PLANT.initial_state()
        t0 = time.perf_counter()
        for k in range(n):
            s, out = mrac.step(PARAMS, s, 1.0 if (k // 10000) % 2 == 0 else 2.5, ps.y)
            ps = PLANT.step(ps, out["u"], k)
        return time.perf_counter() - t0

    return n / best_of(once, 2)


def python_control(n: int) -> float:
    import control

    p = PARAMS

    def upd(t, x, u, params):
        y, th1, th2, ym, f1, f2 = x
        uc = u[0]
        e = y - ym
        sc = p.gamma * p.ts
        th1n, th2n = th1 - sc * f1 * e, th2 + sc * f2 * e
        un = th1n * uc - th2n * y
        return [PLANT.phi * y + PLANT.gam * un, th1n, th2n, p.p * ym + p.km * uc,
                p.p * f1 + p.g * uc, p.p * f2 + p.g * y]

    sys_ = control.nlsys(upd, lambda t, x, u, params: x[0], inputs=1, outputs=1, states=6, dt=TS,
                         name="mrac_loop")
    t = np.arange(n) * TS
    uc = np.where((np.arange(n) // 10000) % 2 == 1, 2.5, 1.0)

    def once() -> float:
        t0 = time.perf_counter()
        control.input_output_response(sys_, t, uc, np.zeros(6))
        return time.perf_counter() - t0

    return n / best_of(once, 2)


def plain_c(n: int) -> tuple[float, str]:
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return math.nan, "no C compiler"
    with tempfile.TemporaryDirectory() as d:
        src = Path(d) / "loop.c"
        src.write_text(PLAIN_C % {"ts": TS, "gamma": PARAMS.gamma, "p": PARAMS.p, "km": PARAMS.km,
                                  "g": PARAMS.g, "phi": PLANT.phi, "gam": PLANT.gam})
        exe = Path(d) / "loop"
        flags = ["-std=c99", "-O2", "-fno-fast-math", "-ffp-contract=off"]
        subprocess.run([cc, *flags, str(src), "-o", str(exe)], check=True)
        secs = min(float(subprocess.run([str(exe), str(n)], capture_output=True, text=True,
                                        check=True).stdout.split()[0]) for _ in range(3))
        ver = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    return n / secs, f"{ver}, {' '.join(flags)}"


def c31_loop(n: int) -> float:
    m = c31.C31Mrac()
    ent = np.full(n, 10000.0)
    t0 = time.perf_counter()
    m.loop(PLANT.phi, PLANT.gam, ent, u_scale=1e-4, adc_gain=1e4 / m.params.adc_scale)
    return n / (time.perf_counter() - t0)


def hc11_steps(n: int) -> float:
    st = ffi.new("hc11_state *")
    lib.hc11_init(st)
    t0 = time.perf_counter()
    for k in range(n):
        lib.hc11_step(st, 40 + (k >> 8) % 16)
    return n / (time.perf_counter() - t0)


def jitter(period: float, n: int) -> dict[str, list[float]]:
    """Lateness past each deadline and the interval error between wakes, for three pacers, µs.

    All wake on the grid t0 + k T, so wake-to-wake minus its whole periods is the difference of
    consecutive latenesses: that is the period jitter reported."""

    def stats(late: np.ndarray, skipped: int) -> list[float]:
        iv = np.abs(np.diff(late))
        return [*np.percentile(late, [50, 99]).tolist(), float(late.max()),
                *np.percentile(iv, [50, 99]).tolist(), float(iv.max()), float(skipped)]

    out: dict[str, list[float]] = {}
    t = CycleTimer(period)  # (1) back-to-back waits inside C
    late, skipped = t.run(n)
    out["CycleTimer.run (C loop)"] = stats(late, skipped)
    t = CycleTimer(period, spin_s=min(50e-6, period / 4))  # (1b) with a short spin
    late, skipped = t.run(n)
    out[f"CycleTimer.run, spin {min(50e-6, period / 4) * 1e6:.0f} µs"] = stats(late, skipped)
    t = CycleTimer(period)  # (2) the C timer from a Python loop (the realtime plant's usage)
    lates = np.empty(n)
    for i in range(n):
        lates[i] = t.wait()[1]
    out["CycleTimer.wait (Python loop)"] = stats(lates, t.skipped)
    # (3) time.sleep to the same absolute deadlines with the same skipping rule
    t0 = time.monotonic()
    lates, skipped, k = np.empty(n), 0, 1
    for i in range(n):
        now = time.monotonic()
        if now > t0 + k * period:
            s = int((now - (t0 + k * period)) // period) + 1
            k, skipped = k + s, skipped + s
        time.sleep(max(0.0, t0 + k * period - time.monotonic()))
        lates[i] = time.monotonic() - (t0 + k * period)
        k += 1
    out["time.sleep (Python loop)"] = stats(lates, skipped)
    return {k: [x * 1e6 if j < 6 else x for j, x in enumerate(v)] for k, v in out.items()}


def machine() -> str:
    try:
        model = next(ln.split(":", 1)[1].strip() for ln in
                     subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()
                     if ln.startswith("Model name"))
    except (StopIteration, OSError):
        model = platform.processor() or "unknown CPU"
    nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    la = Path("/proc/loadavg")
    load = la.read_text().split()[0] if la.exists() else "?"
    return (f"{model}, {nproc} CPUs (nproc), {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, numpy {np.__version__}, load average {load} "
            "at start")


def write_section(text: str) -> None:
    DOC.parent.mkdir(exist_ok=True)
    doc = DOC.read_text() if DOC.exists() else "# Benchmarks\n"
    section = "## C kernels\n\n" + text.strip() + "\n"
    pat = re.compile(r"^## C kernels\n.*?(?=^## |\Z)", re.S | re.M)
    if pat.search(doc):
        doc = pat.sub(lambda _: section + "\n", doc, count=1)
    else:
        doc = doc.rstrip() + "\n\n" + section
    DOC.write_text(doc.rstrip() + "\n")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller runs (a smoke run)")
    ap.add_argument("--no-write", action="store_true")
    a = ap.parse_args()
    q = 10 if a.quick else 1
    when = dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    mach = machine()
    n_c = 2_000_000 // q
    batch = f64_batch(n_c)
    plain, cc = plain_c(n_c)
    py = python_loop(50_000 // q)
    pc = python_control(20_000 // q)
    c31_rate = c31_loop(500_000 // q)
    hc11_rate = hc11_steps(100_000 // q)
    jit = {hz: jitter(1.0 / hz, (3000 if hz == 1000 else 20000) // q) for hz in (1000, 10000)}

    lines = [f"Run {when} with `bench/kernels.py` on {mach}.", "",
             "### float64 MRAC closed loop (plant + controller), steps per second", "",
             "| implementation | steps/s | vs C kernel |", "|---|---:|---:|"]
    rows = [("C batch kernel `mrac_f64_loop` (cffi, one call)", batch),
            (f"plain C loop, no calls (limit; {cc})", plain),
            ("pure Python `mrac.step` + `FirstOrderPlant.step`", py),
            ("python-control `nlsys` + `input_output_response`", pc)]
    for name, v in rows:
        lines.append(f"| {name} | {v:,.0f} | {batch / v:,.2f}x |")
    lines += ["", f"Kernel / plain C = **{batch / plain:.2f}** (target >= 0.5); kernel / "
              f"python-control = **{batch / pc:,.0f}x** (target >= 100x); kernel / pure Python = "
              f"{batch / py:,.0f}x.", "",
              "### Emulated chips (host time, not chip time)", "",
              f"- C31 listing loop (`C31Mrac.loop`, 45 emulated instructions + plant per step): "
              f"{c31_rate:,.0f} steps/s",
              f"- HC11 ISR (`hc11_step` via cffi from a Python loop, ~1,900 emulated E-cycles): "
              f"{hc11_rate:,.0f} steps/s", "",
              "### Cycle timer jitter", "",
              "Lateness = wake time - deadline; interval error = |wake-to-wake - period|; µs. "
              "All three pacers aim at the same absolute deadlines and skip missed periods the "
              "same way (skipped = count).", "",
              "| rate | pacer | late p50 | late p99 | late max | interval p50 | interval p99 | "
              "interval max | skipped |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for hz, res in jit.items():
        for name, v in res.items():
            lines.append(f"| {hz // 1000} kHz | {name} | " + " | ".join(f"{x:,.1f}" for x in v[:6])
                         + f" | {int(v[6])} |")
    lines += ["", "Numbers from a shared 2-CPU VM vary run to run with the load (others' services "
              "ran during this run); rerun `bench/kernels.py` to refresh this section."]
    text = "\n".join(lines)
    print(text)
    if not a.no_write:
        write_section(text)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
