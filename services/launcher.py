"""``adaptlab up``: router + every service as child processes, progress, clean stop, summary.

Children run in their own sessions (Ctrl-C reaches only the launcher, which then stops them in
order: plant, controllers and reference, logger last so it drains, router after everything) and
die with the launcher if it is killed (PR_SET_PDEATHSIG). Their logs go to ``<out>.logs/``.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

import zenoh

from services import secure
from services.core import bus, codec
from services.core.acl import identities_of
from services.core.certs import CA, OPERATOR, ROUTER, SUPERVISOR, identity, lab_certs, write_certs
from services.core.experiment import (
    EXTRA_SERVICES,
    ROUTERS,
    Experiment,
    ExperimentError,
    digest,
    dumps,
    load,
    resolved,
)
from services.core.keys import Keys
from services.core.runtime import Stop, alive_names, install_stop_handlers
from services.core.supervision import SuperviseError, with_flags
from services.logger.service import output_path
from services.supervisor import VITAL, Supervisor, join_parts

DEPLOY = bus.REPO_DEPLOY
STOP_TIMEOUT_S = 10.0
RESOLVED = "experiment.toml"  # in <out>.logs/: the experiment every service of the run reads
REFERENCE_STATE = "reference.state"  # in <out>.logs/: where a restarted reference goes on from


AUX = ("logger", "reference", "foxglove")  # off the critical path: buffered, paced ahead
AUX_NICE = 0
PLANT_FIRST = 1  # with --rt-priority P the plant runs at P + 1: its deadline preempts the rest


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timing", dest="run_mode", choices=("lockstep", "realtime"),
                   help="override the experiment's loop timing ([loop].timing): lockstep (virtual "
                        "time, as fast as the bus allows) or realtime (wall-clock deadlines)")
    p.add_argument("--out", metavar="RUN.mcap", help="log file (default [logger].out or runs/<loop>.mcap)")
    p.add_argument("--plot", metavar="FIG.png", help="plot the run at the end")
    g = p.add_argument_group("Zenoh (the same flags as every Zenoh tool and adaptlab service)")
    g.add_argument("-e", "--connect", "--router", dest="router", metavar="ENDPOINT",
                   help="use a running router (e.g. tcp/127.0.0.1:7447) instead of starting one")
    g.add_argument("-l", "--listen", dest="listen", metavar="ENDPOINT",
                   help="the embedded router's endpoint (default tcp/127.0.0.1:<--port>)")
    g.add_argument("-m", "--mode", dest="zmode", default="client",
                   help="the services' Zenoh mode: client (through the router, default) or peer "
                        "(same as --peer)")
    g.add_argument("-c", "--config", dest="zconfig", metavar="FILE",
                   help="the services' Zenoh json5 config (default deploy/service.json5)")
    p.add_argument("--routers", type=int, default=1, metavar="N",
                   help="1 (default) or 2: two meshed embedded routers, every service given both "
                        "endpoints; one killed, the services move to the other and the supervisor "
                        "restarts it (docs/reliability.md, two routers)")
    p.add_argument("--port", type=int, default=None,
                   help="port of the embedded router on 127.0.0.1 (0 = pick a free one; "
                        "default: the experiment's [bus].listen, else 7447)")
    p.add_argument("--secure", action="store_true",
                   help="mTLS and the router's access control (docs/deploy.md): certificates in "
                        "<out>.logs/certs/ (or --certs), a tls/ router, every service its own identity")
    p.add_argument("--certs", metavar="DIR",
                   help="with --secure: use the certificates of `adaptlab certs DIR --experiment EXP`")
    p.add_argument("--no-logger", action="store_true", help="run without the logger")
    p.add_argument("--foxglove", nargs="?", type=int, const=8765, metavar="PORT",
                   help="also start the live view, `adaptlab foxglove`, on ws://127.0.0.1:PORT "
                        "(default 8765) for Foxglove or Lichtblick (docs/foxglove.md)")
    p.add_argument("--peer", action="store_true",
                   help="services in Zenoh peer mode: they find each other through the router "
                        "and then talk directly (lower latency; the router no longer sees the data)")
    p.add_argument("--timer", choices=("c", "sleep"), default="c",
                   help="realtime pacing of the plant: C cycle timer (default) or time.sleep")
    p.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                   help="realtime, C timer: spin the last US µs before each deadline")
    p.add_argument("--aux-nice", type=int, default=AUX_NICE, metavar="N",
                   help=f"niceness of the services off the loop's critical path ({', '.join(AUX)}): "
                        f"the plant, controllers and router get the CPU first when both cores are "
                        f"busy (default {AUX_NICE}; 0 = all alike; docs/benchmarks.md)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="P",
                   help="run the router, controllers and precompensator under SCHED_FIFO at "
                        f"priority P and the plant at P+{PLANT_FIRST}, so their wake-ups preempt "
                        f"everything else ({', '.join(AUX)} stay normal); 1-98, needs root or an "
                        "rtprio limit (ulimit -r); Zenoh's threads inherit it (default 0: off; "
                        "docs/benchmarks.md)")
    p.add_argument("--verbose", "-v", action="store_true", help="show the services' logs live")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="abort if the run takes longer than S seconds of wall time")
    _supervise_args(p)


def _supervise_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("supervision (the experiment's [supervise], docs/reliability.md)")
    g.add_argument("--restart", action="append", default=[], metavar="[SERVICE=]POLICY",
                   help="never | on-failure: for every service (POLICY) or one (e.g. "
                        "controller/slow=never); repeatable. A dead controller or logger never "
                        "ends the run; the plant's death always does (default: on-failure)")
    g.add_argument("--max-restarts", type=int, default=None, metavar="N",
                   help="restarts per service at most (default [supervise].max_restarts, else 3)")
    g.add_argument("--backoff", type=float, default=None, metavar="S",
                   help="wait S s before a service's first restart, doubled before each next "
                        "(default [supervise].backoff, else 0.5)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def check_rt_priority(prio: int) -> None:
    """Refuse --rt-priority at once, with the reason, where the host does not allow it (tried on
    ourselves and undone: a child's refusal would only show in its log)."""
    if prio == 0:
        return
    top = os.sched_get_priority_max(os.SCHED_FIFO) - PLANT_FIRST
    if not 1 <= prio <= top:
        raise ExperimentError(f"--rt-priority {prio}: expected 1 to {top} (the plant runs at "
                              f"P+{PLANT_FIRST})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except PermissionError:
        raise ExperimentError(f"--rt-priority {prio}: SCHED_FIFO refused; it needs root, "
                              "CAP_SYS_NICE or an rtprio limit (ulimit -r)") from None
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class Children:
    def __init__(self, logdir: Path, verbose: bool, aux_nice: int = 0, rt_priority: int = 0) -> None:
        self.aux_nice = aux_nice
        self.rt_priority = rt_priority
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, tuple[list[str], int | None]] = {}  # how each was started
        self.logdir = logdir
        self.verbose = verbose
        self._files: list[IO] = []
        logdir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, argv: list[str], stdout: int | None = None) -> subprocess.Popen:
        err: IO | None = None
        if not self.verbose:  # a restart appends: the log of the death stays above it
            err = open(self.logdir / f"{name.replace('/', '_')}.log",  # noqa: SIM115
                       "a" if name in self.procs else "w")
            self._files.append(err)
        self.argv[name] = (argv, stdout)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        nice = self.aux_nice if name in AUX else 0
        fifo = 0 if name in AUX or not self.rt_priority else (
            self.rt_priority + (PLANT_FIRST if name == "plant" else 0))

        def pre() -> None:
            _die_with_parent()
            if nice:
                os.nice(nice)
            if fifo:  # before exec: every thread the service (and Zenoh) starts inherits it
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))

        p = subprocess.Popen([sys.executable, "-m", "services", *argv], stdout=stdout,
                             stderr=err, stdin=subprocess.DEVNULL, start_new_session=True,
                             preexec_fn=pre, env=env)
        self.procs[name] = p
        return p

    def dead(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def stop(self, names: list[str]) -> None:
        live = [n for n in names if n in self.procs and self.procs[n].poll() is None]
        for n in live:
            self.procs[n].send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for n in live:
            try:
                self.procs[n].wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                print(f"adaptlab: {n} did not stop in {STOP_TIMEOUT_S:.0f} s; killing it",
                      file=sys.stderr)
                self.procs[n].kill()
                self.procs[n].wait()

    def tail(self, name: str, lines: int = 15) -> str:
        f = self.logdir / f"{name.replace('/', '_')}.log"
        return "".join(f.read_text().splitlines(True)[-lines:]) if f.exists() else ""

    def close(self) -> None:
        for f in self._files:
            f.close()


def _progress(done: int, total: int, t0: float, last: list[Any]) -> None:
    now = time.monotonic()
    if len(last) < 3:
        last.append(collections.deque())  # (time, tick) of the last second: the current rate
    hist = last[2]
    hist.append((now, done))
    while now - hist[0][0] > 1.0:
        hist.popleft()
    if now - last[0] < 0.2 and done < total:
        return
    last[0] = now
    frac = done / max(total, 1)
    bar = "#" * int(30 * frac)
    t_a, d_a = hist[0]
    rate = (done - d_a) / (now - t_a) if now > t_a else done / max(now - t0, 1e-9)
    end = "\n" if done >= total else ""
    if sys.stderr.isatty() or done >= total or int(frac * 10) != int(last[1] * 10):
        print(f"\r[{bar:<30}] {100 * frac:5.1f}%  tick {done}/{total}  {rate:8.0f} ticks/s",
              end=end if sys.stderr.isatty() else "\n", file=sys.stderr, flush=True)
    last[1] = frac


def _check_args(args: argparse.Namespace) -> None:
    """Refuse flags that cannot go together, before anything starts (one line each)."""
    if args.zmode in ("lockstep", "realtime"):
        raise ExperimentError(f"up: -m/--mode is Zenoh's session mode (client or peer), as in "
                              f"every Zenoh tool; the loop's timing is --timing {args.zmode}")
    if args.zmode not in ("client", "peer"):
        raise ExperimentError(f"up: -m/--mode: expected client or peer, got {args.zmode!r}")
    for ep, flag in ((args.router, "-e/--connect"), (args.listen, "-l/--listen")):
        if ep:  # before anything starts: a router spawned on a bad endpoint would only die
            bus.check_endpoints([ep], f"up {flag}")
    args.peer = args.peer or args.zmode == "peer"
    if args.secure and args.peer:
        raise ExperimentError("up --secure is client-only: peers talk to each other directly, past "
                              "the router's access control (docs/deploy.md)")
    if args.certs and not args.secure:
        raise ExperimentError("up --certs DIR goes with --secure")
    if args.secure and args.router and not args.certs:
        raise ExperimentError("up --secure --router ENDPOINT: pass --certs DIR, the certificates "
                              "that router trusts (fresh ones would come from another CA)")
    if args.routers not in (1, 2):
        raise ExperimentError(f"up --routers: expected 1 or 2, got {args.routers}")
    if args.routers == 2 and (args.router or args.listen):
        raise ExperimentError("up --routers 2 starts both routers itself; for routers of your own "
                              "give the services both endpoints (docs/deploy.md, two routers)")
    if args.foxglove is not None:
        from services.foxglove.bridge import port_problem
        if why := port_problem("127.0.0.1", args.foxglove):
            raise ExperimentError(f"up --foxglove: {why}")
    check_rt_priority(args.rt_priority)


def write_resolved(exp: Experiment, args: argparse.Namespace, out: Path, logdir: Path) -> Path:
    """The experiment after every flag of `up` that changes it (--set, --timing, --out), once, in
    one file that every service of the run reads: they cannot disagree (services/core/bus.py
    checks it at the plant)."""
    doc = resolved(exp, args.run_mode, str(out))
    logdir.mkdir(parents=True, exist_ok=True)
    path = logdir / RESOLVED
    flags = [*(f"--set {s}" for s in args.set or []),
             *([f"--timing {args.run_mode}"] if args.run_mode else []), f"--out {out}"]
    path.write_text(f"# {exp.path} as `adaptlab up` runs it ({' '.join(flags)}); every service of "
                    f"the run reads this file.\n# experiment {digest(doc, doc['loop']['timing'])}\n"
                    + dumps(doc))
    return path


def main(exp: Experiment, args: argparse.Namespace) -> int:
    _check_args(args)
    install_stop_handlers()
    out = output_path(exp, args.out)
    logdir = out.with_suffix(".logs")
    kids = Children(logdir, args.verbose, args.aux_nice, args.rt_priority)
    run_file = write_resolved(exp, args, out, logdir)
    exp = replace(load(run_file), path=exp.path)  # what the services read, named as the user did
    try:
        sup = Supervisor(with_flags(exp.supervision, args.restart, [*exp.services, *EXTRA_SERVICES],
                                    args.max_restarts, args.backoff), kids, out,
                         vital=VITAL if args.routers == 1 else ("reference",))
    except SuperviseError as exc:
        raise ExperimentError(f"up: {exc}") from None
    certs = _certs(exp, args, logdir) if args.secure else None
    rc = 1
    try:
        endpoints = _start_routers(exp, args, kids, logdir, certs)
        if endpoints is None:
            return 1
        rc = _run(exp, args, kids, sup, endpoints, certs, [str(run_file)], logdir)
    except (Stop, KeyboardInterrupt):
        print("\nadaptlab: interrupted; stopping the services", file=sys.stderr)
        rc = 130
    finally:
        _stop_all(kids)
    return _finish(exp, args, sup, out, rc)


def _start_routers(exp: Experiment, args: argparse.Namespace, kids: Children, logdir: Path,
                   certs: Path | None) -> list[str] | None:
    """The endpoints the services connect to: a running router's, or the embedded ones (the
    second meshed with the first), once each says READY; None if one did not start."""
    if args.router:
        return [args.router]
    port = args.port if args.port is not None else _exp_port(exp)
    scheme = "tls" if certs else "tcp"
    first = args.listen or f"{scheme}/127.0.0.1:{port or free_port()}"
    endpoints = [first] + [f"{scheme}/127.0.0.1:{free_port()}" for _ in range(args.routers - 1)]
    plain = ["-c", str(DEPLOY / "router.json5")] if (DEPLOY / "router.json5").exists() else []
    for i, ep in enumerate(endpoints):
        name, mesh = ROUTERS[i], endpoints[:i]  # each dials the ones before it, and again after a loss
        if certs:
            conf = secure.write_router_config(logdir / f"{name}.json5", exp, certs, [ep], mesh)
            argv = ["router", "-c", str(conf)]
        else:
            argv = ["router", *plain, "-l", ep, *(a for m in mesh for a in ("-e", m))]
        r = kids.start(name, argv, stdout=subprocess.PIPE)
        line = r.stdout.readline().decode() if r.stdout else ""
        if not line.startswith("READY"):
            r.wait(5)
            print(f"adaptlab: the router did not start on {ep}:\n{kids.tail(name)}", file=sys.stderr)
            return None
    return endpoints


def _run(exp: Experiment, args: argparse.Namespace, kids: Children, sup: Supervisor,
         endpoints: list[str], certs: Path | None, exp_args: list[str], logdir: Path) -> int:
    """Start the services (the plant last: it starts the loop once the others are on the bus),
    then watch the run."""
    svc_file = args.zconfig or (str(DEPLOY / "service.json5") if (DEPLOY / "service.json5").exists()
                                else None)
    common = (["-c", svc_file] if svc_file else []) + [a for ep in endpoints for a in ("-e", ep)] \
        + (["-m", "peer"] if args.peer else [])

    def bus_args(service: str) -> list[str]:  # secure: each service with its own identity
        return common + (secure.tls_flags(certs, identity(service)) if certs else [])

    me = secure.tls_of(certs, SUPERVISOR) if certs else None  # the launcher's own sessions
    keys = Keys(exp.loop)
    if not args.no_logger:
        kids.start("logger", ["logger", *exp_args, *bus_args("logger"), "--out", str(sup.out)])
    if args.foxglove is not None:
        kids.start("foxglove", ["foxglove", exp.loop, *bus_args(OPERATOR),
                                "--port", str(args.foxglove), "--wait", "120"])
    for c in exp.controllers:
        svc = f"controller/{c.name}"
        kids.start(svc, ["controller", *exp_args, *bus_args(svc), "--name", c.name])
    state = logdir / REFERENCE_STATE  # what a restarted reference goes on from
    state.unlink(missing_ok=True)
    kids.start("reference", ["reference", *exp_args, *bus_args("reference"), "--state", str(state)])
    pre = exp.precomp_on
    if pre is not None:
        svc = f"precomp/{pre.name}"
        kids.start(svc, ["precomp", *exp_args, *bus_args(svc)])
        # before the plant's tick 0, so the controller uses rf from the first tick (simulate)
        if not _wait_token(kids, endpoints, keys, svc, me):
            return kids.dead().get(svc) or 1  # 2: bad [precomp] for the bus
    plant_args = ["plant", *exp_args, *bus_args("plant"), *(() if args.no_logger else ("--wait-logger",)),
                  "--timer", args.timer, "--spin-us", str(args.spin_us)]
    kids.start("plant", plant_args)
    print(f"adaptlab: loop {exp.loop!r}, {exp.ticks} ticks of {exp.ts} s, {exp.mode} mode, "
          f"experiment {exp.digest()}, router{'s' if len(endpoints) > 1 else ''} "
          f"{' '.join(endpoints)}, logs in {logdir}/", file=sys.stderr)
    return _watch(exp, kids, endpoints, keys, args, me, sup)


def _stop_all(kids: Children) -> None:
    """In order: the plant, controllers and reference, the logger last so it drains, then the
    routers; a second Ctrl-C meanwhile must not orphan children."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    kids.stop(["plant"])
    kids.stop([n for n in kids.procs if n.startswith(("controller/", "precomp/"))] + ["reference"])
    time.sleep(0.2)  # let the last in-flight messages reach the logger before it drains
    kids.stop(["logger", "foxglove"])
    kids.stop(list(ROUTERS))
    kids.close()
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _finish(exp: Experiment, args: argparse.Namespace, sup: Supervisor, out: Path, rc: int) -> int:
    """Join the logger's parts, say what the supervisor did, print the summary (and plot)."""
    if sup.parts and not args.no_logger:
        print(join_parts(out, sup.parts), file=sys.stderr)
    if report := sup.report():
        print(report, file=sys.stderr)
    if rc == 0 and not args.no_logger:
        from services.offline.summary import summarize
        from services.tools import format_summary

        summ = summarize(out)
        print(format_summary(summ))
        print(f"log: {out}")
        if args.plot:
            from services.offline.plot import plot_run
            plot_run(out, Path(args.plot), title=exp.path.stem)
            print(f"plot: {args.plot}")
        if summ.get("diverged"):  # said last too: what a glance at the terminal must not miss
            from services.offline.diverged import headline
            print(headline(summ["diverged"]))
    return rc


def _certs(exp: Experiment, args: argparse.Namespace, logdir: Path) -> Path:
    """The run's certificates: --certs DIR as given (checked), else a fresh lab CA in the logs."""
    if args.certs:
        d = Path(args.certs)
        missing = [f"{i}.{x}" for i in [ROUTER, *identities_of(exp)] for x in ("pem", "key")
                   if not (d / f"{i}.{x}").is_file()]
        if missing or not (d / f"{CA}.pem").is_file():
            raise ExperimentError(f"up --certs {d}: missing {', '.join(missing) or 'ca.pem'}; "
                                  f"write them with `adaptlab certs {d} --experiment {exp.path}`")
        return d
    d = logdir / "certs"
    write_certs(d, lab_certs(identities_of(exp)))
    return d


def _wait_token(kids: Children, endpoints: list[str], keys: Keys, service: str,
                tls: bus.Tls | None) -> bool:
    with bus.session(bus.make_config(connect=endpoints, tls=tls), "launcher", 10.0) as s:
        deadline = time.monotonic() + 60.0
        while service not in alive_names(s, keys.alive(), f"{keys.root}/alive/"):
            if service in kids.dead() or time.monotonic() > deadline:
                print(f"adaptlab: {service} never came up:\n{kids.tail(service)}", file=sys.stderr)
                return False
            time.sleep(0.05)
    return True


def _exp_port(exp: Experiment) -> int | None:
    for ep in exp.bus.get("listen", []):
        if ep.startswith("tcp/") and ":" in ep:
            return int(ep.rsplit(":", 1)[1])
    return None


def _watch(exp: Experiment, kids: Children, endpoints: list[str], keys: Keys,
           args: argparse.Namespace, tls: bus.Tls | None, sup: Supervisor) -> int:
    """Follow the run's status until the plant is done; a dead service is the supervisor's."""
    conf = bus.make_config(connect=endpoints, tls=tls)
    t0 = time.monotonic()
    last = [0.0, 0.0]
    k = 0
    with bus.session(conf, "launcher", 10.0) as s:
        sub = s.declare_subscriber(keys.status)
        sup.pub = s.declare_publisher(keys.supervisor, encoding=zenoh.Encoding(codec.ENCODING))
        sup.session = s
        # every token: the logger's (events wait for one), and when a service left (its death's tick)
        alive = s.liveliness().declare_subscriber(keys.alive(), sup.on_alive, history=True)
        clock = s.declare_subscriber(keys.clock, sup.on_clock)  # the plant's tick, every 10
        try:
            while True:
                while (sample := sub.try_recv()) is not None:
                    try:
                        st = codec.decode_any(sample.payload.to_bytes())
                    except codec.Reject:
                        continue
                    if st.get("service") == "plant" and isinstance(st.get("k"), int):
                        k = st["k"]
                        _progress(k, exp.ticks, t0, last)
                        if st.get("state") == "done":
                            extra = {n: v for n, v in st.items()
                                     if n not in ("state", "k", "service", "ticks")}
                            print(f"adaptlab: run done in {time.monotonic() - t0:.2f} s  "
                                  f"{json.dumps(extra)}", file=sys.stderr)
                code = kids.procs["plant"].poll()
                if code is not None:
                    if code == 0:
                        return 0
                    print(f"adaptlab: the plant exited with {code}:\n{kids.tail('plant')}",
                          file=sys.stderr)
                    return 1
                if (why := sup.check(k)) is not None:
                    print(why, file=sys.stderr)
                    return 1
                if args.timeout and time.monotonic() - t0 > args.timeout:
                    print(f"adaptlab: run exceeded --timeout {args.timeout} s", file=sys.stderr)
                    return 1
                time.sleep(0.05)
        finally:
            sup.drain()
            sup.pub, sup.session = None, None
            alive.undeclare()
            clock.undeclare()
