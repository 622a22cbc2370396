"""Logger cost: where a logged message's time goes, and the logger's sustained rate on its own.

Part 1, in this process, on the messages of a real run (``adaptlab up`` of
experiments/mrac_demo.toml for ``--ticks`` ticks, read back from its log and packed again as the
services send them): µs per message of each stage of the logger's path, measured over the whole
message list, ``--reps`` times, median:
  decode      msgpack.unpackb
  json.dumps  the standard library's JSON of the same maps (what the logger used before orjson)
  encode      mcap_io.encode, the logger's JSON: orjson for flat maps, bounded conversion otherwise
  mcap bare   mcap's own Writer.add_message of the already encoded bytes (same chunking and
              compression as the logger)
  McapLog     McapLog.write_data (lock, channel, sequence) of the encoded bytes
  logger      LoggerService.write: everything the logger does for one received payload
              (to_record, admission, write, tick bookkeeping, receipts), without the bus

Part 2, processes on loopback: a feeder process puts ``--n`` ``plant/applied`` messages as fast
as the bus takes them (congestion control BLOCK) through the router into a real ``services
logger`` process, and waits for the logger's receipt of the last tick (``logger/written``); the
same into a bare subscriber process that only counts (``recv`` + ``to_bytes``). Messages per
second, for payloads padded to each ``--sizes`` bytes. The ratio logger / bare is the logger's
own cost; the bare rate is the bus's.

Prints progress on stderr and markdown on stdout; ``--doc`` puts it into docs/benchmarks.md.
This is a benchmark, not a test: numbers depend on the machine and on what else runs on it.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without installing
sys.path.insert(0, str(REPO / "bench"))

from _doc import machine, write_section  # noqa: E402
from loop_rate import router  # noqa: E402

from services.core import bus, codec  # noqa: E402
from services.core.experiment import load, publishers  # noqa: E402
from services.core.keys import Keys  # noqa: E402
from services.logger import service as logger_service  # noqa: E402
from services.logger.mcap_io import COMPRESSION, McapLog, encode, read_mcap  # noqa: E402

EXP = REPO / "experiments" / "mrac_demo.toml"
HEADING = "## Logger cost"


def log(msg: str) -> None:
    print(f"[logger_cost] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------- part 1: stages
def run_messages(ticks: int, tmp: Path) -> list[tuple[str, bytes]]:
    """(key, msgpack payload) of every message a real lockstep run logged, in log order."""
    out = tmp / "src.mcap"
    subprocess.run([sys.executable, "-m", "services", "up", str(EXP), "--port", "0", "--out",
                    str(out), "--set", f"loop.duration={ticks * 0.01}"], cwd=REPO, check=True,
                   capture_output=True, timeout=600)
    from mcap.reader import make_reader

    msgs = []
    with out.open("rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            msgs.append((ch.topic, codec.encode(json.loads(m.data))))
    return msgs


def _median_us(fn: Any, n: int, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / n * 1e6


def stages(msgs: list[tuple[str, bytes]], reps: int, tmp: Path) -> dict[str, float]:
    from mcap.writer import Writer

    exp = load(EXP, {"loop.duration": 1e6})  # every tick of the source run is within it
    decoded = [(k, msgpack.unpackb(raw)) for k, raw in msgs]
    encoded = [(k, m, encode(m)) for k, m in decoded]
    n = len(msgs)
    res: dict[str, float] = {}
    res["decode"] = _median_us(lambda: [msgpack.unpackb(raw) for _, raw in msgs], n, reps)
    res["json.dumps"] = _median_us(lambda: [json.dumps(m, separators=(",", ":")).encode()
                                            for _, m in decoded], n, reps)
    res["encode"] = _median_us(lambda: [encode(m) for _, m in decoded], n, reps)

    def bare() -> None:
        w = Writer(io.BytesIO(), chunk_size=1 << 20, compression=COMPRESSION)
        w.start(profile="", library="bench")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        ids: dict[str, int] = {}
        for i, (k, _, data) in enumerate(encoded):
            cid = ids.get(k)
            if cid is None:
                cid = ids[k] = w.register_channel(topic=k, message_encoding="json", schema_id=sid)
            w.add_message(channel_id=cid, log_time=i, data=data, publish_time=i, sequence=i)
        w.finish()

    res["mcap bare"] = _median_us(bare, n, reps)
    pubs = publishers(exp)

    def mcaplog() -> None:
        with McapLog(tmp / "m.mcap", publishers=pubs) as m:
            for i, (k, msg, data) in enumerate(encoded):
                m.write_data(k, data, msg, i, i)

    res["McapLog"] = _median_us(mcaplog, n, reps)
    conf = bus.make_config(mode="peer", connect=[], listen=[])
    conf.insert_json5("connect/endpoints", "[]")
    args = argparse.Namespace(verbose=False, max_keys=None)
    with bus.session(conf, "logger_cost", 10.0) as s:
        def full() -> None:
            svc = logger_service.LoggerService(exp, s, tmp / "l.mcap", args)
            for k, raw in msgs:
                svc.write(k, raw, 0)
            svc.mcap.close()
            svc.sub.undeclare()
            svc.token.undeclare()
            svc.pub_rejects.undeclare()
            svc.pub_written.undeclare()

        res["logger"] = _median_us(full, n, reps)
    return res


# ---------------------------------------------------------------- part 2: processes
def role_sink(endpoint: str, n: int) -> int:
    """The bare subscriber: count n payloads, then say so on bench/got."""
    with bus.session(bus.make_config(connect=[endpoint]), "sink", 10.0) as s:
        sub = s.declare_subscriber("adaptlab/mrac/plant/applied", zenoh.handlers.FifoChannel(16384))
        token = s.liveliness().declare_token("adaptlab/mrac/alive/logger")
        pub = bus.publisher(s, "adaptlab/mrac/logger/written")
        got = 0
        while got < n:
            sub.recv().payload.to_bytes()
            got += 1
        pub.put(codec.encode({"k": n - 1, "t": 0.0}))
        time.sleep(0.5)
        token.undeclare()
    return 0


def feed(endpoint: str, n: int, pad: int) -> float:
    """Put n applied messages (padded to about ``pad`` bytes) once a logger token is up; messages
    per second from the first put to the receipt of the last tick."""
    keys = Keys("mrac")
    with bus.session(bus.make_config(connect=[endpoint]), "feeder", 10.0) as s:
        written = s.declare_subscriber(keys.written, zenoh.handlers.FifoChannel(1024))
        deadline = time.monotonic() + 60
        while not list(s.liveliness().get(keys.alive("logger"), timeout=1.0)):
            if time.monotonic() > deadline:
                raise RuntimeError("no logger token within 60 s")
            time.sleep(0.1)
        pub = bus.publisher(s, keys.applied)
        base = {"k": 0, "t": 0.0, "u": 0.5, "source": "mrac", "epoch": 0}
        filler = "x" * max(0, pad - len(codec.encode(base)) - 8)
        t0 = time.perf_counter()
        for k in range(n):
            msg = {"k": k, "t": k * 0.01, "u": 0.5, "source": "mrac", "epoch": 0}
            if filler:
                msg["pad"] = filler
            pub.put(codec.encode(msg))
        while True:
            raw = written.recv().payload.to_bytes()
            if msgpack.unpackb(raw).get("k") == n - 1:
                return n / (time.perf_counter() - t0)


def sustained(n: int, pad: int, tmp: Path, bare: bool) -> float:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with router() as endpoint:
        if bare:
            argv = [sys.executable, str(Path(__file__).resolve()), "--role", "sink",
                    "--endpoint", endpoint, "--n", str(n)]
        else:
            argv = [sys.executable, "-m", "services", "logger", str(EXP), "-e", endpoint,
                    "--out", str(tmp / f"sus{pad}.mcap"), "--set", f"loop.duration={n * 0.01}"]
        p = subprocess.Popen(argv, cwd=REPO, env=env, stderr=subprocess.DEVNULL)
        try:
            rate = feed(endpoint, n, pad)
        finally:
            p.terminate()
            p.wait(60)
        if not bare:  # nothing lost: every tick is in the log
            got = {m["k"] for m in read_mcap(tmp / f"sus{pad}.mcap")["adaptlab/mrac/plant/applied"]}
            if got != set(range(n)):
                raise RuntimeError(f"the logger lost {n - len(got)} of {n} messages")
    return rate


# ---------------------------------------------------------------- report
def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--ticks", type=int, default=2000, help="ticks of the source run (2000)")
    p.add_argument("--reps", type=int, default=5, help="repetitions of each stage (5)")
    p.add_argument("--n", type=int, default=20000, help="messages per sustained-rate run (20000)")
    p.add_argument("--sizes", default="64,256,1024,4096",
                   help="payload sizes in bytes for the sustained rate (64,256,1024,4096)")
    p.add_argument("--rounds", type=int, default=2, help="alternated rounds of part 2 (2)")
    p.add_argument("--doc", action="store_true", help="write the section into docs/benchmarks.md")
    p.add_argument("--role", choices=("sink",), help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role == "sink":
        return role_sink(args.endpoint, args.n)
    sizes = [int(x) for x in args.sizes.split(",")]
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="logger_cost_") as t:
        tmp = Path(t)
        log(f"a {args.ticks}-tick run for its messages")
        msgs = run_messages(args.ticks, tmp)
        log(f"{len(msgs)} messages; timing the stages")
        st = stages(msgs, args.reps, tmp)
        log(json.dumps({k: round(v, 2) for k, v in st.items()}))
        rates: dict[tuple[int, bool], list[float]] = {}
        for r in range(args.rounds):
            for pad in sizes:
                for bare in (True, False):
                    x = sustained(args.n, pad, tmp, bare)
                    rates.setdefault((pad, bare), []).append(x)
                    log(f"round {r + 1}: {pad} B, {'bare' if bare else 'logger'}: {x:.0f} msg/s")
    load1 = os.getloadavg()[0]
    per_tick = len(msgs) / args.ticks
    lines = [HEADING, "", machine(f"bench/logger_cost.py --ticks {args.ticks} --reps {args.reps} "
                                  f"--n {args.n} --sizes {args.sizes} --rounds {args.rounds}",
                                  (load0, load1)), "",
             f"Part 1: the {len(msgs)} messages of a {args.ticks}-tick lockstep run of "
             f"experiments/mrac_demo.toml ({per_tick:.1f} per tick), each stage over all of them, "
             f"median of {args.reps}:", "",
             "| stage | µs per message | µs per tick |", "| --- | ---: | ---: |"]
    for k, v in st.items():
        lines.append(f"| {k} | {v:.2f} | {v * per_tick:.1f} |")
    lines += ["", f"Part 2: {args.n} `plant/applied` messages put as fast as the bus takes them "
              "(BLOCK) through the router, into a bare subscriber and into the logger process; "
              f"messages/s from the first put to the receipt of the last, median of {args.rounds} "
              "rounds (every tick checked in the log):", "",
              "| payload (bytes) | bare subscriber | logger | logger / bare | logger MB/s |",
              "| ---: | ---: | ---: | ---: | ---: |"]
    for pad in sizes:
        b = statistics.median(rates[(pad, True)])
        lg = statistics.median(rates[(pad, False)])
        lines.append(f"| {pad} | {b:.0f} | {lg:.0f} | {lg / b:.2f} | {lg * pad / 1e6:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.doc:
        write_section(HEADING, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
