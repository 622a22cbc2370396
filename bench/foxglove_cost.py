"""Foxglove bridge cost: the lockstep loop rate with and without `up --foxglove`, in one run.

Alternated round by round, as bench/loop_rate.py does, so machine noise hits every kind alike:
  A  ``adaptlab up experiments/mrac_demo.toml --set loop.duration=20`` (router, 4 services and
     the logger, lockstep): cycles/s from the plant's own timing (``rate_hz`` of its final
     ``run/status``, read from the bus, docs/topics.md);
  B  the same with ``--foxglove PORT`` and a WebSocket client (a separate process speaking the
     Foxglove protocol) subscribed to every channel the bridge advertises, for the whole run;
  C  the same as B with the client at nice 10 (as the bridge is), to tell the client's share;
  D  the same with the bridge but no client.
``--kinds`` picks among them. ``--timing realtime`` runs the same loop on wall-clock deadlines
(100 Hz): its rate is fixed, so what the bridge could cost is late u, overruns and jitter.
Medians over rounds. Prints progress on stderr and a markdown table on stdout (``--md FILE``).
This is a benchmark, not a test: the numbers depend on the machine and what else runs on it.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import math
import os
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from loop_rate import (  # noqa: E402
    EXP,
    REPO,
    STATUS_WAIT_S,
    cpu_by_role,
    final_status,
    med,
    plant_statuses,
    router,
)

from services.core import bus  # noqa: E402
from services.core.experiment import load  # noqa: E402
from services.core.keys import Keys  # noqa: E402
from services.launcher import free_port  # noqa: E402

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


CODE = [REPO]  # the checkout whose `up` (and bridge) runs: --code measures another side by side


def log(msg: str) -> None:
    print(f"[foxglove_cost] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------- the client (child role)
async def _client(port: int) -> dict[str, Any]:
    """Connect (retrying while the bridge starts), subscribe to every channel as it is
    advertised, count the data frames per topic until SIGTERM."""
    from websockets.asyncio.client import connect

    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    deadline = time.monotonic() + 120.0
    while True:
        try:
            ws = await connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None)
            break
        except OSError:
            if stop.is_set() or time.monotonic() > deadline:
                return {"connected": False}
            await asyncio.sleep(0.02)
    topics: dict[int, str] = {}
    counts: dict[str, int] = {}
    async with ws:
        async def read() -> None:
            async for frame in ws:
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op.get("op") == "advertise":
                        subs = []
                        for ch in op["channels"]:
                            sid = len(topics) + 1
                            topics[sid] = ch["topic"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif frame[0] == 0x01:
                    t = topics.get(struct.unpack_from("<I", frame, 1)[0], "?")
                    counts[t] = counts.get(t, 0) + 1

        reader = asyncio.create_task(read())
        await stop.wait()
        reader.cancel()
    return {"connected": True, "channels": len(topics), "messages": sum(counts.values()),
            "counts": counts}


def role_client(port: int) -> int:
    print(json.dumps(asyncio.run(_client(port))), flush=True)
    return 0


# ---------------------------------------------------------------- the bridge's own Python work
def take_cost(ticks: int = 20000) -> float:
    """µs of CPU per tick that ``Bridge.take`` spends on a lockstep demo tick's five samples
    (y, r, state, u, applied) with the thinning at every 64th tick and no client: the bridge's
    Python side alone, without its Zenoh session (``--take``)."""
    import logging

    import msgpack

    from services.foxglove.bridge import Bridge, LoopClock, Thinning

    class Payload:
        def __init__(self, b: bytes) -> None:
            self.b = b

        def to_bytes(self) -> bytes:
            return self.b

    class Sample:
        def __init__(self, key: str, msg: dict[str, Any]) -> None:
            self.key_expr, self.payload = key, Payload(msgpack.packb(msg))

    class Server:
        def broadcast_time(self, ns: int) -> None:
            pass

    br = Bridge(logging.getLogger("take_cost"))
    br.server, br.loops = Server(), ["mrac"]  # type: ignore[assignment]
    br.clocks, br.thin = {"mrac": LoopClock()}, {"mrac": Thinning(100.0, 25.0)}
    r = "adaptlab/mrac/"
    samples = [s for k in range(ticks) for s in (
        Sample(r + "plant/y", {"k": k, "t": k * 0.01, "y": 0.5, "owner": "mrac", "epoch": 0}),
        Sample(r + "reference/r", {"k": k + 20, "t": k * 0.01 + 0.2, "r": 1.0}),
        Sample(r + "controller/mrac/state", {"k": k, "t": k * 0.01, "u": 0.3, "active": 1, "rf_used": 0,
                                             "theta1": 1.0, "theta2": 0.01, "ym": 0.5, "e": 0.0,
                                             "clamps": 0}),
        Sample(r + "controller/mrac/u", {"k": k, "t": k * 0.01, "u": 0.3, "controller": "mrac", "epoch": 0}),
        Sample(r + "plant/applied", {"k": k, "t": k * 0.01, "u": 0.3, "source": "mrac"}))]
    for s in samples[:5]:  # the channels, made on the first samples
        br.take(s)  # type: ignore[arg-type]
    br.thin["mrac"].stride = 64
    br.thin["mrac"].WINDOW_S = math.inf  # keep the stride
    t0 = time.process_time()
    for s in samples[5:]:
        br.take(s)  # type: ignore[arg-type]
    return 1e6 * (time.process_time() - t0) / (ticks - 1)


# ---------------------------------------------------------------- one run of the loop
def run_up(duration: float, out: Path, foxglove: str, timing: str = "lockstep") -> dict[str, Any]:
    """``up`` on a router of ours; ``foxglove``: "off", "idle" (bridge, no client), "client" or
    "client_nice" (the client at nice 10). Returns the plant's final status (rate_hz), what the
    client received, and the CPU each role used between the plant's start and end (``cpu_s``)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with router() as endpoint, bus.session(bus.make_config(connect=[endpoint]), "foxglove_cost",
                                           10.0) as s:
        sub = s.declare_subscriber(Keys(load(EXP).loop).status)
        argv = [sys.executable, "-m", "services", "up", str(EXP), "--router", endpoint,
                "--out", str(out), "--timing", timing, "--timeout", "600",
                "--set", f"loop.duration={duration}"]
        client = None
        if foxglove != "off":
            port = free_port()
            argv += ["--foxglove", str(port)]
            if foxglove.startswith("client"):
                nice = ["nice", "-n", "10"] if foxglove == "client_nice" else []
                client = subprocess.Popen([*nice, sys.executable, str(Path(__file__).resolve()),
                                           "--role", "client", "--port", str(port)], cwd=REPO,
                                          env=env, stdout=subprocess.PIPE, text=True)
        extra = {client.pid: "client"} if client is not None else {}
        cpu0: dict[str, float] | None = None
        cpu1: dict[str, float] | None = None
        done = None
        up = subprocess.Popen(argv, cwd=CODE[0], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env)
        try:
            while up.poll() is None and done is None:
                for _, st in plant_statuses(sub):
                    if st.get("state") == "running" and st.get("k") == 0:
                        cpu0 = cpu_by_role(endpoint, extra)
                    elif st.get("state") == "done":
                        cpu1 = cpu_by_role(endpoint, extra)
                        done = st
                time.sleep(0.01)
            _, err = up.communicate(timeout=900)
        finally:
            if up.poll() is None:
                up.kill()
            got: dict[str, Any] = {}
            if client is not None:
                client.send_signal(signal.SIGTERM)
                stdout, _ = client.communicate(timeout=30)
                got = json.loads(stdout.strip().splitlines()[-1]) if stdout.strip() else {}
        if up.returncode != 0:
            raise RuntimeError(f"`up` failed ({up.returncode}):\n{err[-3000:]}")
        if done is None:
            done = final_status(sub, time.monotonic() + STATUS_WAIT_S)
    if done is None or "rate_hz" not in done:
        raise RuntimeError(f"no `done` status with rate_hz from the plant:\n{err[-3000:]}")
    if foxglove.startswith("client") and not got.get("connected"):
        raise RuntimeError("the Foxglove client never connected to the bridge")
    cpu = ({r: cpu1.get(r, 0.0) - cpu0.get(r, 0.0) for r in cpu1} if cpu0 and cpu1 else {})
    return {"rate_hz": float(done["rate_hz"]), "ticks": done.get("k"), "client": got, "cpu_s": cpu,
            "done": done}


# ---------------------------------------------------------------- report
def machine() -> dict[str, str]:
    from importlib.metadata import version

    date = subprocess.run(["date"], capture_output=True, text=True).stdout.strip()
    return {"arch": platform.machine(), "nproc": str(os.cpu_count()), "python": sys.version.split()[0],
            "zenoh": version("eclipse-zenoh"), "foxglove": version("foxglove-sdk"), "date": date,
            "when": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")}


def _ratio(xs: list[float], base: list[float]) -> str:
    """The ratios of each round's run to the same round's run without the bridge, and their
    median: less sensitive than the ratio of medians to load that drifts from round to round."""
    rs = [x / b for x, b in zip(xs, base, strict=True)]
    return f"{med(rs):.2f} ({', '.join(f'{r:.2f}' for r in rs)})"


def table(res: dict[str, Any], args: argparse.Namespace) -> str:
    mc = res["machine"]
    off, on, idle, nice = res["off"], res["client"], res["idle"], res["client_nice"]
    f = ", ".join
    clients = [r["client"] for r in res["runs"] if r["kind"] == "client"]
    msgs = [c.get("messages", 0) for c in clients]
    chans = [c.get("channels", 0) for c in clients]
    lines = [
        f"Machine: `uname -m` {mc['arch']}, `nproc` {mc['nproc']}, Python {mc['python']}, "
        f"eclipse-zenoh {mc['zenoh']}, foxglove-sdk {mc['foxglove']}; `date`: {mc['date']}.",
        f"Command: `.venv/bin/python bench/foxglove_cost.py --rounds {args.rounds} --duration "
        f"{args.duration:g} --kinds {args.kinds} --timing {args.timing}`: "
        "`adaptlab up experiments/mrac_demo.toml "
        f"--set loop.duration={args.duration:g}` ({args.timing}, {round(args.duration / 0.01)} ticks, "
        "with the logger), "
        f"{args.rounds} rounds alternating the kinds below; medians over rounds. Load average "
        f"(1 min) at start / end: {res['load'][0]:.2f} / {res['load'][1]:.2f}.",
        "",
        "| run | cycles/s (median) | per round | median / without | per-round ratio (median) |",
        "| --- | ---: | --- | ---: | ---: |",
        f"| without `--foxglove` | {med(off):.0f} | {f(f'{x:.0f}' for x in off)} | 1.00 | |",
        f"| `--foxglove`, a client subscribed to every channel | {med(on):.0f} "
        f"| {f(f'{x:.0f}' for x in on)} | **{med(on) / med(off):.2f}** | {_ratio(on, off)} |",
    ]
    if nice:
        lines.append(f"| the same, the client at nice 10 | {med(nice):.0f} "
                     f"| {f(f'{x:.0f}' for x in nice)} | {med(nice) / med(off):.2f} "
                     f"| {_ratio(nice, off)} |")
    if idle:
        lines.append(f"| `--foxglove`, no client connected | {med(idle):.0f} "
                     f"| {f(f'{x:.0f}' for x in idle)} | {med(idle) / med(off):.2f} "
                     f"| {_ratio(idle, off)} |")
    ticks = round(args.duration / 0.01)
    names = {"off": "without `--foxglove`", "client": "`--foxglove`, a client on every channel",
             "client_nice": "the same, the client at nice 10", "idle": "`--foxglove`, no client"}
    lines += ["", "CPU time between the plant's start and its end (from /proc, utime + stime; less "
              "sensitive to other load than the rate), µs per tick, medians over rounds:", "",
              "| run | router, services, logger, launcher | bridge | client |",
              "| --- | ---: | ---: | ---: |"]
    for kind in ("off", "client", "client_nice", "idle"):
        runs = [r["cpu_s"] for r in res["runs"] if r["kind"] == kind and r.get("cpu_s")]
        if not runs:
            continue
        loop = med([sum(v for k, v in c.items() if k not in ("foxglove", "client")) for c in runs])
        fox = med([c.get("foxglove", 0.0) for c in runs])
        cli = med([c.get("client", 0.0) for c in runs])
        lines.append(f"| {names[kind]} | {1e6 * loop / ticks:.0f} | "
                     f"{1e6 * fox / ticks:.0f} | {1e6 * cli / ticks:.0f} |")
    if args.timing == "realtime":
        lines += ["", "Realtime deadlines (from the plant's final `run/status`), medians over rounds:", "",
                  "| run | late u | overruns | lateness p99 µs | jitter p99 µs | jitter max µs |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]
        for kind in ("off", "client", "client_nice", "idle"):
            dones = [r["done"] for r in res["runs"] if r["kind"] == kind]
            if dones:
                cols = [med([float(d.get(c, math.nan)) for d in dones]) for c in
                        ("late", "overruns", "lateness_p99_us", "jitter_p99_us", "jitter_max_us")]
                lines.append(f"| {names[kind]} | " + " | ".join(f"{c:.0f}" for c in cols) + " |")
    lines += ["", f"The client (not niced) subscribed to {f(str(c) for c in chans)} channels and "
              f"received {f(str(m) for m in msgs)} messages per run (data frames, all topics)."]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--rounds", type=int, default=5, help="alternated rounds (5)")
    p.add_argument("--duration", type=float, default=20.0, help="loop.duration in s (20)")
    p.add_argument("--kinds", default="off,client,client_nice,idle",
                   help="the runs of a round, from off, client, client_nice, idle (all four)")
    p.add_argument("--timing", choices=("lockstep", "realtime"), default="lockstep",
                   help="the loop's timing (lockstep: as fast as it goes; realtime: 100 Hz deadlines)")
    p.add_argument("--md", metavar="FILE", help="also write the markdown table to FILE")
    p.add_argument("--json", metavar="FILE", help="also write the raw numbers as JSON")
    p.add_argument("--code", metavar="DIR", type=Path,
                   help="run `up` from this checkout instead (another commit with its C kernels built, "
                        "e.g. `git archive main | tar -x -C DIR` plus services/kernels/*.so), to put "
                        "its numbers beside these")
    p.add_argument("--take", action="store_true",
                   help="only the bridge's Python work per tick, in this process (Bridge.take on recorded "
                        "samples, no bus)")
    p.add_argument("--role", choices=("client",), help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role == "client":
        return role_client(args.port)
    if args.code is not None:
        CODE[0] = args.code.resolve()
    if args.take:
        print(f"Bridge.take: {take_cost():.1f} µs of CPU per tick (5 samples, every 64th tick kept, "
              "no client)")
        return 0

    kinds = args.kinds.split(",")
    if not {"off", "client"} <= set(kinds) <= {"off", "client", "client_nice", "idle"}:
        p.error(f"--kinds: expected off, client and any of client_nice, idle; got {args.kinds}")
    res: dict[str, Any] = {"machine": machine(), "off": [], "client": [], "client_nice": [],
                           "idle": [], "runs": [], "load": [os.getloadavg()[0]]}
    with tempfile.TemporaryDirectory(prefix="foxglove_cost_") as tmp:
        for r in range(args.rounds):
            for kind in kinds:
                st = run_up(args.duration, Path(tmp) / f"{kind}{r}.mcap", kind, args.timing)
                res[kind].append(st["rate_hz"])
                res["runs"].append({"round": r, "kind": kind, **st})
                cpu = ", ".join(f"{k} {v:.2f}" for k, v in sorted(st["cpu_s"].items()))
                extra = (f", client got {st['client'].get('messages')} messages on "
                         f"{st['client'].get('channels')} channels" if st["client"] else "")
                extra += f"; CPU s: {cpu}"
                log(f"round {r + 1}/{args.rounds}: {kind:11} {st['rate_hz']:.0f} cycles/s{extra}")
    res["load"].append(os.getloadavg()[0])
    md = table(res, args)
    print(md)
    if args.md:
        Path(args.md).write_text(md)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
