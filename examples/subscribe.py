#!/usr/bin/env python3
"""Standalone adaptlab client: prints live y, u and r of a loop.

Needs only the `zenoh` (eclipse-zenoh) and `msgpack` packages, nothing of adaptlab:

    python examples/subscribe.py -e tcp/127.0.0.1:7447 --loop mrac
"""

import argparse
import json
import sys
import threading

import msgpack
import zenoh


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-e", "--connect", default="tcp/127.0.0.1:7447", help="router endpoint")
    ap.add_argument("--loop", default="mrac", help="loop name ([loop].name of the experiment)")
    ap.add_argument("--count", type=int, default=0, help="stop after this many ticks (0 = forever)")
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")

    latest: dict[int, dict[str, float]] = {}
    printed = 0
    done = threading.Event()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        nonlocal printed
        msg = msgpack.unpackb(sample.payload.to_bytes())
        field = str(sample.key_expr).rsplit("/", 1)[-1]  # y, u or r
        with lock:
            row = latest.setdefault(msg["k"], {})
            row[field] = msg[field]
            if len(row) == 3 and not done.is_set():  # y, u and r of this tick are in
                print(f"k={msg['k']} y={row['y']:.6f} u={row['u']:.6f} r={row['r']:.6f}", flush=True)
                del latest[msg["k"]]
                printed += 1
                if args.count and printed >= args.count:
                    done.set()

    with zenoh.open(conf) as session:
        root = f"adaptlab/{args.loop}"
        subs = [session.declare_subscriber(f"{root}/{key}", on_sample)
                for key in ("plant/y", "controller/*/u", "reference/r")]
        print(f"listening on {root}/{{plant/y, controller/*/u, reference/r}}", file=sys.stderr, flush=True)
        try:
            done.wait()
        except KeyboardInterrupt:
            pass
        for s in subs:
            s.undeclare()


if __name__ == "__main__":
    main()
