"""Put cost and delivery latency of express and batched Zenoh publishers (issue 12).

Part 1, in this process: the time a ``put`` holds the caller, for a y-sized msgpack payload into
one remote subscriber through the embedded router, express or not, put back to back or spaced
like a loop's messages (one every ``--spacing-us``). What a service pays on its own thread.

Part 2, across processes: a sender puts one express and one batched message every period (the
loop's mix: ``plant/y`` then ``plant/applied``); a receiver process takes the send time out of
each payload (CLOCK_MONOTONIC is one clock for the whole host) and reports the delivery latency
of each kind, with both publishers on one session and on two. DESIGN.md measured a p99 of
~3.5 ms for batched publishers sharing a session with express ones; this checks it here.

Prints a markdown table (and ``--md FILE``). A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import statistics
import struct
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import msgpack
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))  # loop_rate puts the checkout itself on the path
from loop_rate import client, router  # noqa: E402

PAYLOAD = msgpack.packb({"k": 123456, "t": 1234.56, "u": 0.5, "controller": "mrac", "epoch": 1})
END = b"end"


def _spin_until(t: float) -> None:
    while time.monotonic() < t:
        pass


def put_cost(endpoint: str, n: int, spacing_us: float) -> dict[str, float]:
    """µs a put holds the caller: (express|batched) x (back to back|spaced), median of 3 reps."""
    out: dict[str, float] = {}
    with client(endpoint, "put_cost tx") as tx, client(endpoint, "put_cost rx") as rx:
        rx.declare_subscriber("bench/put", lambda _s: None)
        time.sleep(0.3)
        for express in (True, False):
            pub = tx.declare_publisher("bench/put", express=express,
                                       congestion_control=zenoh.CongestionControl.BLOCK)
            for spaced in (False, True):
                reps = []
                for _ in range(3):
                    busy = 0.0
                    for _ in range(n):
                        if spaced:
                            _spin_until(time.monotonic() + spacing_us * 1e-6)
                        t0 = time.perf_counter()
                        pub.put(PAYLOAD)
                        busy += time.perf_counter() - t0
                    reps.append(busy / n * 1e6)
                out[f"{'express' if express else 'batched'}, "
                    f"{f'one every {spacing_us:g} µs' if spaced else 'back to back'}"] = (
                    statistics.median(reps))
            pub.undeclare()
    return out


def role_rx(endpoint: str) -> int:
    with client(endpoint, "put_cost rx") as s:
        sub = s.declare_subscriber("bench/lat/**")
        print("ready", flush=True)
        lat: dict[str, list[float]] = {}
        while True:
            smp = sub.recv()
            now = time.monotonic()
            raw = smp.payload.to_bytes()
            if raw == END:
                break
            lat.setdefault(str(smp.key_expr).rsplit("/", 1)[-1], []).append(
                (now - struct.unpack("d", raw[:8])[0]) * 1e6)
        for kind, xs in sorted(lat.items()):
            xs.sort()
            print(f"{kind} {len(xs)} {xs[len(xs) // 2]:.0f} {xs[int(len(xs) * 0.99)]:.0f} "
                  f"{xs[-1]:.0f}", flush=True)
    return 0


def latency(endpoint: str, seconds: float, period_us: float, sessions: int) -> dict[str, list[str]]:
    """kind -> [count, p50, p99, max] (µs) of express and batched messages, one pair a period."""
    rx = subprocess.Popen([sys.executable, __file__, "--role", "rx", "--endpoint", endpoint],
                          cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert rx.stdout is not None
    rx.stdout.readline()
    with contextlib.ExitStack() as st:
        a = st.enter_context(client(endpoint, "put_cost tx"))
        b = st.enter_context(client(endpoint, "put_cost tx2")) if sessions == 2 else a
        block = zenoh.CongestionControl.BLOCK
        pe = a.declare_publisher("bench/lat/express", express=True, congestion_control=block)
        pb = b.declare_publisher("bench/lat/batched", express=False, congestion_control=block)
        time.sleep(0.5)
        pad = PAYLOAD[8:]
        t = time.monotonic()
        for _ in range(round(seconds / (period_us * 1e-6))):
            t += period_us * 1e-6
            _spin_until(t)
            pe.put(struct.pack("d", time.monotonic()) + pad)
            pb.put(struct.pack("d", time.monotonic()) + pad)
        time.sleep(0.3)
        pe.put(END)
    got = rx.communicate(timeout=30)[0].split("\n")
    return {line.split()[0]: line.split()[1:] for line in got if line.strip()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--n", type=int, default=3000, help="puts per repetition in part 1 (3000)")
    p.add_argument("--spacing-us", type=float, default=500.0,
                   help="part 1: spacing of the spaced puts, µs (500: a loop's message rate)")
    p.add_argument("--seconds", type=float, default=5.0, help="part 2: length of each run (5)")
    p.add_argument("--period-us", type=float, default=1000.0,
                   help="part 2: one express + one batched message every period, µs (1000)")
    p.add_argument("--md", metavar="FILE", help="also write the tables to FILE")
    p.add_argument("--role", choices=("rx",), help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role == "rx":
        return role_rx(args.endpoint)
    load0 = os.getloadavg()[0]
    with router() as endpoint:
        print("[put_cost] part 1", file=sys.stderr)
        cost = put_cost(endpoint, args.n, args.spacing_us)
        lat = {}
        for sessions in (1, 2):
            print(f"[put_cost] part 2, {sessions} session(s)", file=sys.stderr)
            lat[sessions] = latency(endpoint, args.seconds, args.period_us, sessions)
    zv = version("eclipse-zenoh")
    lines = [f"Run {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, `bench/put_cost.py "
             f"{' '.join(sys.argv[1:])}`, {os.cpu_count()} CPUs, eclipse-zenoh {zv}; load "
             f"average (1 min) at start / end {load0:.2f} / {os.getloadavg()[0]:.2f}.", "",
             f"Part 1: µs a `put` of {len(PAYLOAD)} bytes holds the caller (median of 3 x {args.n}):",
             "", "| publisher, pace | µs per put |", "| --- | ---: |"]
    lines += [f"| {k} | {v:.1f} |" for k, v in cost.items()]
    lines += ["", f"Part 2: delivery latency through the router to another process, one express "
              f"and one batched message every {args.period_us:g} µs for {args.seconds:g} s:", "",
              "| publishers | kind | received | p50 (µs) | p99 (µs) | max (µs) |",
              "| --- | --- | ---: | ---: | ---: | ---: |"]
    for sessions, kinds in lat.items():
        for kind, (count, p50, p99, mx) in kinds.items():
            lines.append(f"| {'one session' if sessions == 1 else 'a session each'} | {kind} | "
                         f"{count} | {p50} | {p99} | {mx} |")
    md = "\n".join(lines) + "\n"
    print(md)
    if args.md:
        Path(args.md).write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
