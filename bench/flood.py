"""Benchmark (not a test): what a flood of junk on the loop's own keys costs a realtime loop run by
`adaptlab up` (issue 23, item 5: "1000 msg/s of junk, 1 MiB blobs and deep maps on the u, r and
config keys cost 4 late u in 1200: keep it so").

Each run is `up experiments/mrac_demo.toml --timing realtime` at 100 Hz for ``--ticks`` ticks;
in a flooded run, once the loop is past tick 50, a client puts ``--rate`` payloads a second, in
turn on the owner's u key (``controller/mrac/u``), on ``reference/r`` and on ``plant/config``
(and every tenth a query to the plant's config queryable, its reply not awaited): random bytes,
a 1 MiB blob, a map nested 500 deep, a well-formed u of a tick long past, and one of the live
tick with a wrong epoch. Clean and flooded runs alternate, so both see the same machine; the
figure is the plant's own count of late u (its final ``run/status``), beside the clean runs'.

    .venv/bin/python bench/flood.py [--runs 2] [--ticks 1200] [--rate 1000]
"""

from __future__ import annotations

import argparse
import random
import signal
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import zenoh
from _doc import TickWatch, start_up

from services.core import bus
from services.logger.mcap_io import read_mcap

ROOT = "adaptlab/mrac"
START = 50  # the flood starts once the loop is past this tick


def _deep(n: int) -> bytes:
    """A msgpack map nested ``n`` deep (built as bytes: msgpack-python refuses to pack it)."""
    return b"\x81\xa1a" * n + b"\xc0"


BLOB, DEEP = b"\x00" * (1 << 20), _deep(500)  # made once: the flooder's own CPU is not the figure
STALE = msgpack.packb({"k": 1, "t": 0.01, "u": 9.0, "controller": "mrac", "epoch": 0})


def _payloads(rng: random.Random, k: int) -> list[bytes]:
    return [rng.randbytes(rng.randint(1, 64)), BLOB, DEEP, STALE,
            msgpack.packb({"k": k + 1, "t": 0.0, "u": 9.0, "controller": "mrac", "epoch": 7})]


def _flood(s: zenoh.Session, rate: float, stop: threading.Event, watch: TickWatch,
           sent: list[int]) -> None:
    rng = random.Random(20261223)
    keys = [f"{ROOT}/controller/mrac/u", f"{ROOT}/reference/r", f"{ROOT}/plant/config"]
    pubs = [s.declare_publisher(k) for k in keys]
    period, i, t_next = 1.0 / rate, 0, time.monotonic()
    while not stop.is_set():
        for raw in _payloads(rng, watch.k):
            pubs[i % 3].put(raw)
            if i % 10 == 0:
                s.get(f"{ROOT}/plant/config", payload=raw, timeout=0.5)  # the reply not awaited
            i += 1
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
    sent[0] = i


def one(tmp: Path, ticks: int, rate: float | None) -> dict[str, Any]:
    out = tmp / "run.mcap"
    up, endpoints, lines = start_up(["experiments/mrac_demo.toml", "--timing", "realtime", "--set",
                                     f"loop.duration={ticks * 0.01}", "--port", "0", "--out", str(out)])
    sent, stop = [0], threading.Event()
    with zenoh.open(bus.make_config(connect=endpoints)) as s:
        watch = TickWatch(s, ROOT)
        watch.past(START, 120)
        flooder = threading.Thread(target=_flood, args=(s, rate, stop, watch, sent)) if rate else None
        if flooder is not None:
            flooder.start()
        code = up.wait(ticks * 0.01 + 120)
        stop.set()
        if flooder is not None:
            flooder.join()
        watch.close()
    assert code == 0, "".join(lines[-20:])
    log = read_mcap(out)
    done = [m for m in log[f"{ROOT}/run/status"] if m.get("state") == "done" and m.get("service") == "plant"]
    rej = log.get(f"{ROOT}/rejects/plant", [{}])[-1]
    return {"late": done[-1]["late"], "ticks": done[-1]["ticks"], "sent": sent[0],
            "rejected": sum(v for n, v in rej.items() if n not in ("k", "t"))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=2, help="pairs of runs (clean, flooded)")
    ap.add_argument("--ticks", type=int, default=1200)
    ap.add_argument("--rate", type=float, default=1000.0, help="junk payloads per second")
    args = ap.parse_args()
    print("| run | late u / ticks | junk sent | rejected by the plant |")
    print("|---|---:|---:|---:|")
    for i in range(args.runs):
        for rate in (None, args.rate):
            with tempfile.TemporaryDirectory(prefix="adaptlab-flood-") as d:
                r = one(Path(d), args.ticks, rate)
            what = f"flooded, {args.rate:.0f}/s" if rate else "clean"
            print(f"| {i + 1}, {what} | {r['late']} / {r['ticks']} ({100 * r['late'] / r['ticks']:.2f} %) "
                  f"| {r['sent']} | {r['rejected']} |", flush=True)
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.default_int_handler)
    raise SystemExit(main())
