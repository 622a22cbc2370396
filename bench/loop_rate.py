"""Loop-rate benchmark: the four-process lockstep loop against a bare zenoh-python ping-pong.

In one run, alternating (ABC ABC ...) so machine noise hits every kind alike:
  A  bare ping-pong: two client processes through the embedded router, express publishers,
     ``recv()`` loops; round trips per second (median of a few repetitions);
  B  ``adaptlab up`` lockstep loop with the logger; cycles per second from the plant's own
     timing (``wall_s`` of its final ``run/status``, read from the bus, docs/topics.md),
     cross-checked with the logger's log times;
  C  the same loop without the logger.
Then the realtime loop at 1 kHz (overruns, late samples, period jitter from the final status).

Prints progress on stderr and a markdown table on stdout (and into ``--md FILE`` if given).
This is a benchmark, not a test: numbers depend on the machine and on what else runs on it.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without installing

from services.cliutil import parse_assignments  # noqa: E402
from services.core import bus, codec  # noqa: E402
from services.core.experiment import load  # noqa: E402
from services.core.keys import Keys  # noqa: E402
from services.launcher import free_port  # noqa: E402

EXP = REPO / "experiments" / "mrac_demo.toml"
STATUS_WAIT_S = 10.0  # after `up` returned, how long the plant's final status may still take


def log(msg: str) -> None:
    print(f"[loop_rate] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------- ping-pong (child roles)
def client(endpoint: str, who: str, peer: bool = False) -> Any:
    """A session as the services open one (deploy/service.json5) to ``endpoint``."""
    conf = bus.make_config(file=str(bus.REPO_DEPLOY / "service.json5"), connect=[endpoint],
                           mode="peer" if peer else None)
    return bus.session(conf, who, 10.0)


def _pub(s: Any, key: str, batched: bool) -> Any:
    """The services' publisher, or (``batched``) the same without express, to measure what
    express buys on the loop's round trip."""
    if not batched:
        return bus.publisher(s, key)
    return s.declare_publisher(key, encoding=zenoh.Encoding(codec.ENCODING), express=False,
                               congestion_control=zenoh.CongestionControl.BLOCK)


def role_pong(endpoint: str, peer: bool, batched: bool) -> int:
    with client(endpoint, "pong", peer) as s:
        pub = _pub(s, "bench/pong", batched)
        sub = s.declare_subscriber("bench/ping")
        while True:
            raw = sub.recv().payload.to_bytes()
            if raw == b"quit":
                return 0
            pub.put(raw)


def role_ping(endpoint: str, n: int, reps: int, peer: bool, batched: bool) -> int:
    """Prints one JSON line: round trips per second of each repetition."""
    # about the size of a y_k payload
    payload = codec.encode({"k": 123456, "t": 1234.56, "y": 0.123456789, "owner": "mrac", "epoch": 0})
    with client(endpoint, "ping", peer) as s:
        pub = _pub(s, "bench/ping", batched)
        sub = s.declare_subscriber("bench/pong")
        deadline = time.monotonic() + 10.0
        while True:  # until the pong's subscription has reached the router
            pub.put(payload)
            t = time.monotonic() + 0.1
            got = None
            while got is None and time.monotonic() < t:
                got = sub.try_recv()
                time.sleep(0.001)
            if got is not None:
                break
            if time.monotonic() > deadline:
                raise SystemExit("ping: no pong within 10 s")
        time.sleep(0.2)
        while sub.try_recv() is not None:
            pass
        for _ in range(500):  # warm-up
            pub.put(payload)
            sub.recv()
        rates = []
        for _ in range(reps):
            t0 = time.perf_counter()
            for _ in range(n):
                pub.put(payload)
                sub.recv()
            rates.append(n / (time.perf_counter() - t0))
        pub.put(b"quit")
        time.sleep(0.1)
    print(json.dumps({"rates": rates}), flush=True)
    return 0


SINK_TOKEN = "bench/sink"


def role_sink(endpoint: str, peer: bool) -> int:
    """A subscriber to every key of every loop that drops what it receives: what a second
    process receiving the whole bus costs the loop, without the logger's own work."""
    with client(endpoint, "sink", peer) as s:
        sub = s.declare_subscriber("adaptlab/**", zenoh.handlers.FifoChannel(16384))
        # declared after the subscriber, so it is in place once the token is seen; killed, not stopped
        token = s.liveliness().declare_token(SINK_TOKEN)  # noqa: F841 (dropped, it is undeclared)
        while True:
            sub.recv()


@contextlib.contextmanager
def sink_process(endpoint: str, s: Any, peer: bool) -> Iterator[None]:
    """``role_sink`` running on ``endpoint`` (its subscription in place) while in the block."""
    p = subprocess.Popen(_me("--role", "sink", "--endpoint", endpoint, *(["--peer"] if peer else [])),
                         cwd=REPO)
    try:
        deadline = time.monotonic() + 20.0
        while not any(r.ok is not None for r in s.liveliness().get(SINK_TOKEN, timeout=0.5)):
            if p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the null subscriber did not come up")
            time.sleep(0.05)
        yield
    finally:
        p.kill()
        p.wait()


def _me(*args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *args]


@contextlib.contextmanager
def router() -> Iterator[str]:
    """The services' router (deploy/router.json5, as ``up`` starts it) on a free loopback port;
    yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen(
        [sys.executable, "-m", "services", "router", "-c", str(bus.REPO_DEPLOY / "router.json5"),
         "-l", endpoint], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = p.stdout.readline().decode() if p.stdout else ""
        if not line.startswith("READY"):
            raise RuntimeError(f"router did not start on {endpoint}")
        yield endpoint
    finally:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:  # seen once, under load: say so, do not hang
                log(f"the router on {endpoint} did not stop 10 s after SIGTERM; killed")
                p.kill()
                p.wait()


def pingpong(n: int, reps: int, peer: bool = False, batched: bool = False) -> float:
    """Router + pong + ping, as separate processes; median round trips per second. ``peer``:
    both in peer mode, finding each other through the router and then talking directly."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with router() as endpoint:
        pm = (["--peer"] if peer else []) + (["--batched"] if batched else [])
        pong = subprocess.Popen(_me("--role", "pong", "--endpoint", endpoint, *pm), cwd=REPO, env=env)
        try:
            out = subprocess.run(_me("--role", "ping", "--endpoint", endpoint, "--n", str(n),
                                     "--reps", str(reps), *pm), cwd=REPO, env=env,
                                 capture_output=True, text=True, timeout=120 + n * reps * 0.01)
            if out.returncode != 0:
                raise RuntimeError(f"ping failed:\n{out.stderr[-2000:]}")
            rates = json.loads(out.stdout.strip().splitlines()[-1])["rates"]
            pong.wait(10)
            return float(statistics.median(rates))
        finally:
            if pong.poll() is None:
                pong.terminate()
                pong.wait(10)


# ---------------------------------------------------------------- the real loop
def run_up(sets: list[str], out: Path, *, logger: bool, mode: str = "lockstep",
           peer: bool = False, extra: tuple[str, ...] = (),
           env: dict[str, str] | None = None, sink: bool = False,
           cwd: Path = REPO) -> dict[str, Any]:
    """``adaptlab up`` on a router of ours; returns the plant's final status (``wall_s``,
    ``rate_hz``, timing stats), the ``done`` message on the loop's ``run/status`` (docs/topics.md)
    as this process received it from the bus, plus ``cpu_us_per_tick``: CPU time (user + system,
    /proc) of each process of the loop between 20 % and 80 % of the run, per tick (``sink``: with
    ``role_sink`` on the router too, as role ``sink``; ``cwd``: run the `services` package of
    another tree, e.g. the code before a change)."""
    exp = load(EXP, parse_assignments(sets, "--set"))
    with contextlib.ExitStack() as stack:
        endpoint = stack.enter_context(router())
        s = stack.enter_context(bus.session(bus.make_config(connect=[endpoint]), "loop_rate", 10.0))
        if sink:
            stack.enter_context(sink_process(endpoint, s, peer or "--peer" in extra))
        sub = s.declare_subscriber(Keys(exp.loop).status)
        argv = [sys.executable, "-m", "services", "up", str(EXP), "--router", endpoint,
                "--out", str(out), "--timing", mode, "--timeout", "600"]
        for a in sets:
            argv += ["--set", a]
        if not logger:
            argv.append("--no-logger")
        if peer:
            argv.append("--peer")
        argv += extra
        p = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True, env={**os.environ, **(env or {})})
        err: list[str] = []
        reader = threading.Thread(target=lambda: err.extend(p.stderr or []), daemon=True)
        reader.start()
        done, marks = None, []  # marks: (k, cpu seconds by role) at 20 % and 80 % of the run
        while p.poll() is None:
            for _, st in plant_statuses(sub):
                if st.get("state") == "done":
                    done = st
                elif (len(marks) < 2 and isinstance(st.get("k"), int)
                      and st["k"] >= exp.ticks * (0.8 if marks else 0.2)):
                    marks.append((st["k"], cpu_by_role(endpoint)))
            time.sleep(0.005)
        reader.join(10)
        if p.returncode != 0:
            raise RuntimeError(f"`up` failed ({p.returncode}):\n{''.join(err)[-3000:]}")
        done = done or final_status(sub, time.monotonic() + STATUS_WAIT_S)
    if done is None:
        raise RuntimeError(f"no `done` status from the plant on the bus:\n{''.join(err)[-3000:]}")
    st = {k: v for k, v in done.items() if k not in ("state", "k", "service", "ticks")}
    if "wall_s" not in st:
        raise RuntimeError("the plant's final status has no wall_s (services/plant/service.py)")
    if len(marks) == 2 and marks[1][0] > marks[0][0]:
        (k0, c0), (k1, c1) = marks
        st["cpu_us_per_tick"] = {n: (c1[n] - c0.get(n, 0.0)) / (k1 - k0) * 1e6 for n in c1}
    if logger:
        st["logger_rate_hz"] = logger_rate(out)
    return st


def cpu_by_role(endpoint: str, extra: dict[int, str] | None = None) -> dict[str, float]:
    """CPU seconds used so far by the processes of one run, per role (``plant``, ``controller``,
    ``router``, ``up``, ...: their command lines name the run's router endpoint), and by the
    ``extra`` pids under the given names."""
    extra = extra or {}
    hz = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        pid = int(name)
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            if pid not in extra and endpoint.encode() not in b" ".join(argv):
                continue
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        role = extra.get(pid) or (argv[3].decode() if argv[1:3] == [b"-m", b"services"] else
                                  argv[argv.index(b"--role") + 1].decode() if b"--role" in argv
                                  else "?")
        out[role] = out.get(role, 0.0) + (int(fields[11]) + int(fields[12])) / hz  # utime + stime
    return out


def plant_statuses(sub: Any) -> Iterator[tuple[str, dict[str, Any]]]:
    """(key, message) of each plant ``run/status`` that ``sub`` has received so far."""
    while (sample := sub.try_recv()) is not None:
        try:
            st = codec.decode_any(sample.payload.to_bytes())
        except codec.Reject:
            continue
        if st.get("service") == "plant":
            yield str(sample.key_expr), st


def final_status(sub: Any, deadline: float) -> dict[str, Any] | None:
    """The plant's ``run/status`` with state ``done`` among what ``sub`` received (waiting for
    it until ``deadline``), or None."""
    while True:
        for _, st in plant_statuses(sub):
            if st.get("state") == "done":
                return st
        if time.monotonic() > deadline:
            return None
        time.sleep(0.01)


def logger_rate(path: Path) -> float:
    """Cross-check from the log: cycles/s between the logger's receipt of the first and last y
    (publish_time: the wall clock at receipt; log_time is the loop's own time)."""
    from mcap.reader import make_reader

    times = []
    with open(path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            if ch.topic.endswith("/plant/y"):
                times.append(msg.publish_time)
    if len(times) < 2:
        return float("nan")
    return (len(times) - 1) / ((max(times) - min(times)) * 1e-9)


# ---------------------------------------------------------------- how cost grows
SCALE_TOML = """[loop]
name = "{name}"
ts = 0.01
duration = {duration}
timing = "lockstep"
owner = "c0"

[plant]
model = "first_order"
a = 0.7142857142857143
b = 1.01

[[reference.signal]]
kind = "square"
low = 0.0
high = 1.0
period = 20.0
"""
SCALE_CTRL = """
[[controllers]]
name = "c{i}"
algorithm = "mrac"
[controllers.params]
gamma = 1.0
"""


def scale_exp(path: Path, name: str, controllers: int, ticks: int) -> Path:
    """experiments/mrac_demo.toml's loop with ``controllers`` MIT-rule MRACs: c0 drives, the
    others run in standby (each computes and publishes its state every tick, docs/swap.md)."""
    text = SCALE_TOML.format(name=name, duration=ticks * 0.01)
    text += "".join(SCALE_CTRL.format(i=i) for i in range(controllers))
    path.write_text(text)
    return path


def run_many(exps: list[Path], tmp: Path) -> dict[str, dict[str, Any]]:
    """One router, one ``adaptlab up --router`` per experiment, all at once; each loop's final
    plant status (``rate_hz``...) by loop name. Every log is checked whole."""
    names = [load(e).loop for e in exps]
    with router() as endpoint, bus.session(bus.make_config(connect=[endpoint]), "loop_rate",
                                           10.0) as s:
        sub = s.declare_subscriber("adaptlab/*/run/status")
        procs = []
        for e, name in zip(exps, names, strict=True):
            argv = [sys.executable, "-m", "services", "up", str(e), "--router", endpoint,
                    "--out", str(tmp / f"{name}.mcap"), "--timeout", "900"]
            procs.append(subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.PIPE, text=True))
        for p in procs:
            _, err = p.communicate(timeout=1200)
            if p.returncode != 0:
                raise RuntimeError(f"`up` failed ({p.returncode}):\n{err[-3000:]}")
        done: dict[str, dict[str, Any]] = {}
        deadline = time.monotonic() + STATUS_WAIT_S
        while len(done) < len(names) and time.monotonic() < deadline:
            for key, st in plant_statuses(sub):
                if st.get("state") == "done":
                    done[key.split("/")[1]] = st
            time.sleep(0.01)
    if set(done) != set(names):
        raise RuntimeError(f"no final status from {sorted(set(names) - set(done))}")
    for name, e in zip(names, exps, strict=True):  # nothing lost: every tick of every topic
        missing = lost_ticks(tmp / f"{name}.mcap", load(e).ticks)
        if missing:
            raise RuntimeError(f"{name}: ticks missing in the log: {missing}")
    return done


def lost_ticks(path: Path, ticks: int) -> dict[str, int]:
    """Per per-tick topic of the log, how many of the run's ticks it lacks."""
    from services.core.keys import is_per_tick
    from services.logger.mcap_io import read_mcap

    out = {}
    for key, msgs in read_mcap(path).items():
        topic = key.split("/", 2)[-1]
        if is_per_tick(topic) and not topic.startswith("reference"):
            n = ticks - len({m["k"] for m in msgs if isinstance(m.get("k"), int)})
            if n:
                out[key] = n
    return out


def scaling(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """Loop rate against controllers in the loop and against loops sharing one router."""
    ctrls = [int(x) for x in args.scale_controllers.split(",")]
    loops = [int(x) for x in args.scale_loops.split(",")]
    res: dict[str, Any] = {"controllers": {n: [] for n in ctrls}, "loops": {n: [] for n in loops}}
    for r in range(args.rounds):
        for n in ctrls:
            e = scale_exp(tmp / f"c{n}.toml", "scale", n, args.scale_ticks)
            st = run_many([e], tmp)["scale"]
            res["controllers"][n].append(st["rate_hz"])
            log(f"round {r + 1}: {n} controllers: {st['rate_hz']:.0f} cycles/s")
        for n in loops:
            es = [scale_exp(tmp / f"l{n}_{j}.toml", f"scale{j}", 1, args.scale_ticks) for j in range(n)]
            done = run_many(es, tmp)
            rates = [done[f"scale{j}"]["rate_hz"] for j in range(n)]
            res["loops"][n].append(rates)
            log(f"round {r + 1}: {n} loops on one router: " + ", ".join(f"{x:.0f}" for x in rates))
    return res


def scaling_table(sc: dict[str, Any], ticks: int) -> str:
    lines = ["", f"How the lockstep loop's rate grows ({ticks} ticks a run, with the logger; medians "
             "over rounds; every tick of every per-tick topic checked in each log):", "",
             "| controllers in the loop (1 owner + standbys) | cycles/s | µs per cycle | "
             "µs per cycle beyond 1 controller |", "| ---: | ---: | ---: | ---: |"]
    base = None
    for n, xs in sc["controllers"].items():
        m = med(xs)
        base = base or 1e6 / m
        lines.append(f"| {n} | {m:.0f} | {1e6 / m:.0f} | {1e6 / m - base:.0f} |")
    lines += ["", "| loops sharing one router | cycles/s of each loop (median) | all loops together "
              "| µs per cycle, all loops |", "| ---: | ---: | ---: | ---: |"]
    for n, rounds in sc["loops"].items():
        each = med([x for rr in rounds for x in rr])
        total = med([sum(rr) for rr in rounds])
        lines.append(f"| {n} | {each:.0f} | {total:.0f} | {1e6 / total:.0f} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- report
@dataclass(frozen=True)
class Variant:
    """A loop run beside the plain one: its label, extra `up` arguments, extra environment,
    whether it has its logger; ``sink``: ``role_sink`` on the bus instead of the logger (a peer
    too when ``--peer`` is among the `up` arguments)."""
    label: str
    extra: tuple[str, ...] = ()
    env: dict[str, str] = field(default_factory=dict)
    sink: bool = False
    with_logger: bool = True
    cwd: Path = REPO  # the tree whose `services` runs

    @property
    def logger(self) -> bool:
        return self.with_logger and not self.sink

    @property
    def peer(self) -> bool:
        return "--peer" in self.extra


def variants(args: argparse.Namespace) -> list[Variant]:
    out = []
    if args.nice_ab:
        out.append(Variant(f"`up --aux-nice {args.nice_ab}`", ("--aux-nice", str(args.nice_ab))))
    if args.express_ab:
        out.append(Variant("every publisher express", env={bus.EXPRESS_ALL_ENV: "1"}))
    if args.sink_ab:
        out.append(Variant("no logger; a null subscriber to every key instead", sink=True))
    if args.sink_ab and args.peer:  # the peer loop with the logger is --peer's own row
        out.append(Variant("peer mode, no logger", ("--peer",), with_logger=False))
        out.append(Variant("peer mode, no logger; a null peer subscriber to every key instead",
                           ("--peer",), sink=True))
    out += [Variant(f"`up {v}`", tuple(v.split())) for v in args.variant]
    if args.tree_ab:
        tree = Path(args.tree_ab).resolve()
        out.append(Variant(f"the tree at {tree}", env={"PYTHONPATH": str(tree)}, cwd=tree))
    return out


def machine() -> dict[str, str]:
    model = ""
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        model = next((ln.split(":", 1)[1].strip() for ln in lscpu.splitlines()
                      if ln.startswith("Model name")), "")
    except OSError:
        pass
    from importlib.metadata import version

    return {"cpu": model or "?", "nproc": str(os.cpu_count()),
            "date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
            "python": sys.version.split()[0], "zenoh": version("eclipse-zenoh")}


def med(xs: list[float]) -> float:
    return float(statistics.median(xs)) if xs else float("nan")


def table(res: dict[str, Any], args: argparse.Namespace) -> str:
    mc = res["machine"]
    pp, on, off = res["pingpong"], res["loop_logger"], res["loop_nologger"]
    lg = res["logger_view"]
    f = ", ".join
    lines = [
        f"Machine: {mc['cpu']}, {mc['nproc']} vCPUs; Python {mc['python']}, "
        f"eclipse-zenoh {mc['zenoh']}; {mc['date']}.",
        f"Command: `.venv/bin/python bench/loop_rate.py {' '.join(sys.argv[1:])}`. "
        f"{args.rounds} rounds, measurements alternated "
        "(ping-pong, loop with logger, loop without) within each round; medians over rounds. "
        f"Load average (1 min) at start / end: {res['load'][0]:.2f} / {res['load'][1]:.2f}"
        " (anything above ~0.5 means other work shared the 2 cores).",
        "",
        "| measured | median | per round | µs per cycle |",
        "| --- | ---: | --- | ---: |",
        f"| bare ping-pong, 2 client processes via the router (round trips/s, median of "
        f"{args.ping_reps}x{args.pings}) | {med(pp):.0f} | {f(f'{x:.0f}' for x in pp)} "
        f"| {1e6 / med(pp):.0f} |",
        f"| lockstep loop, 4 services + logger ({args.ticks} ticks; cycles/s, plant's timing) "
        f"| {med(on):.0f} | {f(f'{x:.0f}' for x in on)} | {1e6 / med(on):.0f} |",
        f"| same, logger's view (first to last `plant/y` log time) | {med(lg):.0f} "
        f"| {f(f'{x:.0f}' for x in lg)} | {1e6 / med(lg):.0f} |",
        f"| lockstep loop, 4 services, no logger | {med(off):.0f} "
        f"| {f(f'{x:.0f}' for x in off)} | {1e6 / med(off):.0f} |",
        f"| **ratio loop / ping-pong**, with logger | **{med(on) / med(pp):.2f}** | "
        f"{f(f'{a / b:.2f}' for a, b in zip(on, pp, strict=True))} | |",
        f"| **ratio loop / ping-pong**, no logger | **{med(off) / med(pp):.2f}** | "
        f"{f(f'{a / b:.2f}' for a, b in zip(off, pp, strict=True))} | |",
    ]
    by_label = {v.label: v for v in variants(args)}
    unlogged = {v.label for v in variants(args) if not v.logger}  # their labels say so
    for label, nn in res["loop_variants"].items():
        bare = label in unlogged
        peer = by_label[label].peer and res.get("peer_pingpong")  # against the same mode's
        lines.append(f"| lockstep loop{'' if bare else ' + logger'}, {label} | {med(nn):.0f} "
                     f"| {f(f'{x:.0f}' for x in nn)} | {1e6 / med(nn):.0f} |")
        lines.append(f"| ratio loop / {'peer ' if peer else ''}ping-pong, "
                     f"{'' if bare else 'with logger, '}{label} | "
                     f"{med(nn) / med(res['peer_pingpong'] if peer else pp):.2f} | | |")
    bpp = res.get("batched_pingpong")
    if bpp:
        lines.append(f"| ping-pong without express (batching on), client mode | {med(bpp):.0f} "
                     f"| {f(f'{x:.0f}' for x in bpp)} | {1e6 / med(bpp):.0f} |")
    ppp, pl = res.get("peer_pingpong"), res.get("peer_loop")
    if ppp:
        lines += [
            f"| peer mode: bare ping-pong (round trips/s) | {med(ppp):.0f} "
            f"| {f(f'{x:.0f}' for x in ppp)} | {1e6 / med(ppp):.0f} |",
            f"| peer mode: lockstep loop + logger (`up --peer`) | {med(pl):.0f} "
            f"| {f(f'{x:.0f}' for x in pl)} | {1e6 / med(pl):.0f} |",
            f"| **ratio peer loop / peer ping-pong** | **{med(pl) / med(ppp):.2f}** | "
            f"{f(f'{a / b:.2f}' for a, b in zip(pl, ppp, strict=True))} | |",
            f"| ratio peer loop / client ping-pong | {med(pl) / med(pp):.2f} | | |",
        ]
    if any(res["cpu_logger"]):
        cols = {"with logger": res["cpu_logger"],
                **{label if label in unlogged else f"with logger, {label}": c
                   for label, c in res["cpu_variants"].items()},
                "without": res["cpu_nologger"]}
        roles = sorted({r for c in cols.values() for d in c for r in d},
                       key=lambda r: -med([d.get(r, 0.0) for d in res["cpu_logger"]]))
        lines += ["", "CPU per tick of each process of the lockstep loop (user + system from /proc, "
                  "between 20 % and 80 % of the run; medians over rounds; µs per tick):", "",
                  "| process | " + " | ".join(cols) + " |", "| --- |" + " ---: |" * len(cols)]
        tot = [0.0] * len(cols)
        for r in roles:
            vals = [med([d[r] for d in c if r in d]) for c in cols.values()]
            tot = [a + (v if v == v else 0.0) for a, v in zip(tot, vals, strict=True)]
            lines.append(f"| {r} | " + " | ".join("-" if v != v else f"{v:.0f}" for v in vals) + " |")
        lines.append(f"| all (on {mc['nproc']} CPUs) | " + " | ".join(f"{v:.0f}" for v in tot) + " |")
    if res.get("realtime"):
        lines += [
            "",
            f"Realtime loop with the logger (`--timing realtime --set loop.ts=1/HZ`, "
            f"{args.rt_seconds:g} s at each rate, {args.rt_rounds} alternated round(s); medians, "
            "then each round's value):",
            "",
            "| rate | variant | overruns (%) | late u (%) | lateness p99 (µs) | period jitter p99 "
            "(µs) | jitter p50 / max (µs), medians | ticks missing in the log |",
            "| ---: | --- | --- | --- | --- | --- | --- | ---: |",
        ]
        groups: dict[tuple[float, str], list[dict[str, Any]]] = {}
        for rt in res["realtime"]:
            groups.setdefault((rt["hz"], rt["variant"]), []).append(rt)

        def col(runs: list[dict[str, Any]], of: Any, fmt: str) -> str:
            xs = [of(rt) for rt in runs]
            each = f" ({', '.join(format(x, fmt) for x in xs)})" if len(xs) > 1 else ""
            return f"{format(med(xs), fmt)}{each}"

        for (hz, label), runs in groups.items():
            lines.append(
                f"| {hz:g} Hz | {label} | "
                f"{col(runs, lambda rt: 100 * rt['overruns'] / rt['ticks'], '.2f')} | "
                f"{col(runs, lambda rt: 100 * rt['late'] / rt['ticks'], '.2f')} | "
                f"{col(runs, lambda rt: rt['lateness_p99_us'], '.0f')} | "
                f"{col(runs, lambda rt: rt['jitter_p99_us'], '.0f')} | "
                f"{med([rt['jitter_p50_us'] for rt in runs]):.0f} / "
                f"{med([rt['jitter_max_us'] for rt in runs]):.0f} | "
                f"{sum(sum(rt['lost'].values()) for rt in runs)} |")
    if res.get("scale"):
        lines.append(scaling_table(res["scale"], args.scale_ticks).rstrip("\n"))
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--ticks", type=int, default=10000, help="lockstep ticks per loop run (10000)")
    p.add_argument("--rounds", type=int, default=3, help="alternated rounds (3)")
    p.add_argument("--pings", type=int, default=5000, help="round trips per ping-pong rep (5000)")
    p.add_argument("--ping-reps", type=int, default=3, help="ping-pong reps per round (3)")
    p.add_argument("--rt-seconds", type=float, default=5.0,
                   help="realtime 1 kHz run length in s (5; 0 skips it)")
    p.add_argument("--peer", action="store_true",
                   help="also measure peer mode (ping-pong and the loop with logger, `up --peer`)")
    p.add_argument("--batched", action="store_true",
                   help="also measure the ping-pong without express publishers (batching on)")
    p.add_argument("--scale", action="store_true",
                   help="also measure how the rate grows with controllers and with loops per router")
    p.add_argument("--scale-controllers", default="1,2,4,8", metavar="N,N,...",
                   help="controllers in the loop for --scale (1,2,4,8)")
    p.add_argument("--scale-loops", default="1,2,4", metavar="N,N,...",
                   help="loops sharing one router for --scale (1,2,4)")
    p.add_argument("--scale-ticks", type=int, default=5000, help="ticks per --scale run (5000)")
    p.add_argument("--rt-hz", default="1000", metavar="HZ,HZ,...",
                   help="realtime rates measured, --rt-seconds each (1000)")
    p.add_argument("--rt-rounds", type=int, default=1, metavar="N",
                   help="realtime rounds, alternated over rates and variants (1)")
    p.add_argument("--nice-ab", type=int, default=0, metavar="N",
                   help="also run each loop with `up --aux-nice N` (logger, reference niced), "
                        "side by side with --aux-nice 0")
    p.add_argument("--express-ab", action="store_true",
                   help="also run each loop with every publisher express (ADAPTLAB_EXPRESS_ALL=1, "
                        "as before issue 12), side by side with the topics' own setting")
    p.add_argument("--sink-ab", action="store_true",
                   help="also run each loop without its logger and with a subscriber to every "
                        "key that drops what it gets: what Zenoh's delivery to a second process "
                        "costs, apart from the logger's own work")
    p.add_argument("--variant", action="append", default=[], metavar="'UP FLAGS'",
                   help="also run each loop with these `up` flags, side by side (repeatable; "
                        "e.g. '--rt-priority 20 --spin-us 50')")
    p.add_argument("--tree-ab", metavar="DIR",
                   help="also run each loop from another checkout (e.g. `git worktree add DIR "
                        "COMMIT`, with services/kernels/_ckernels*.so copied in), side by side: "
                        "the code before a change against the code after it")
    p.add_argument("--md", metavar="FILE", help="also write the markdown table to FILE")
    p.add_argument("--json", metavar="FILE", help="also write the raw numbers as JSON")
    # child roles of the ping-pong (internal)
    p.add_argument("--role", choices=("ping", "pong", "sink"), help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, default=5000, help=argparse.SUPPRESS)
    p.add_argument("--reps", type=int, default=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role == "pong":
        return role_pong(args.endpoint, args.peer, args.batched)
    if args.role == "sink":
        return role_sink(args.endpoint, args.peer)
    if args.role == "ping":
        return role_ping(args.endpoint, args.n, args.reps, args.peer, args.batched)

    ts = 0.01  # mrac_demo's sample time; the lockstep loop ignores it for pacing
    sets = [f"loop.duration={args.ticks * ts}"]
    res: dict[str, Any] = {"machine": machine(), "pingpong": [], "loop_logger": [],
                           "loop_nologger": [], "logger_view": [], "load": [os.getloadavg()[0]],
                           "peer_pingpong": [], "peer_loop": [], "batched_pingpong": [],
                           "cpu_logger": [], "cpu_nologger": [],
                           "loop_variants": {v.label: [] for v in variants(args)},
                           "cpu_variants": {v.label: [] for v in variants(args)}}
    with tempfile.TemporaryDirectory(prefix="loop_rate_") as tmp:
        for r in range(args.rounds):
            x = pingpong(args.pings, args.ping_reps)
            res["pingpong"].append(x)
            if args.batched:
                res["batched_pingpong"].append(pingpong(args.pings, args.ping_reps, batched=True))
                log(f"round {r + 1}/{args.rounds}: ping-pong without express "
                    f"{res['batched_pingpong'][-1]:.0f} round trips/s")
            log(f"round {r + 1}/{args.rounds}: ping-pong {x:.0f} round trips/s")
            st = run_up(sets, Path(tmp) / f"on{r}.mcap", logger=True)
            res["loop_logger"].append(st["rate_hz"])
            res["cpu_logger"].append(st.get("cpu_us_per_tick", {}))
            res["logger_view"].append(st["logger_rate_hz"])
            log(f"round {r + 1}/{args.rounds}: loop with logger {st['rate_hz']:.0f} cycles/s "
                f"(logger's view {st['logger_rate_hz']:.0f})")
            for i, v in enumerate(variants(args)):
                st = run_up(sets, Path(tmp) / f"var{i}-{r}.mcap", logger=v.logger, extra=v.extra,
                            env=v.env, sink=v.sink, cwd=v.cwd)
                res["loop_variants"][v.label].append(st["rate_hz"])
                res["cpu_variants"][v.label].append(st.get("cpu_us_per_tick", {}))
                log(f"round {r + 1}/{args.rounds}: loop, {v.label}: {st['rate_hz']:.0f} cycles/s")
            st = run_up(sets, Path(tmp) / f"off{r}.mcap", logger=False)
            res["loop_nologger"].append(st["rate_hz"])
            res["cpu_nologger"].append(st.get("cpu_us_per_tick", {}))
            log(f"round {r + 1}/{args.rounds}: loop without logger {st['rate_hz']:.0f} cycles/s")
            if args.peer:
                res["peer_pingpong"].append(pingpong(args.pings, args.ping_reps, peer=True))
                st = run_up(sets, Path(tmp) / f"peer{r}.mcap", logger=True, peer=True)
                res["peer_loop"].append(st["rate_hz"])
                log(f"round {r + 1}/{args.rounds}: peer mode: ping-pong "
                    f"{res['peer_pingpong'][-1]:.0f}, loop with logger {st['rate_hz']:.0f}")
        res["realtime"] = []
        rates = [float(x) for x in args.rt_hz.split(",")] if args.rt_seconds > 0 else []
        for hz in (hz for _ in range(args.rt_rounds) for hz in rates):
            n = round(args.rt_seconds * hz)
            log(f"realtime {hz:g} Hz for {args.rt_seconds:g} s")
            out = Path(tmp) / f"rt{hz:g}.mcap"
            # each run's log is checked for lost ticks: the variants without a logger are left out
            for v in [Variant("as is"), *(v for v in variants(args) if v.logger)]:
                st = run_up([f"loop.ts={1 / hz!r}", f"loop.duration={n / hz!r}"], out,
                            logger=True, mode="realtime", extra=v.extra, env=v.env, cwd=v.cwd)
                res["realtime"].append({**st, "ticks": n, "hz": hz, "variant": v.label,
                                        "lost": lost_ticks(out, n)})
                log(f"realtime {hz:g} Hz, {v.label}: {st}")
        if args.scale:
            res["scale"] = scaling(args, Path(tmp))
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
