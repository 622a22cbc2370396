"""Benchmark (not a test): faults injected into a whole loop run by `adaptlab up` itself, the way a
user runs it (issue 23): the owner SIGKILLed under `up --timing realtime` (the controllers learn
the timing from the resolved experiment, or wait the lockstep 5 s for the dead owner's state),
and one of two meshed routers SIGKILLed under `up --routers 2` (every service moves to the other;
the supervisor restarts the killed one). Prints one markdown row per run.

    .venv/bin/python bench/up_faults.py owner [--runs N]
    .venv/bin/python bench/up_faults.py router1|router2|router1+router2 [--runs N] [--secure]
    .venv/bin/python bench/up_faults.py single [--runs N]   # the one router of `up`, for comparison

From the run's MCAP, after the fault (the plant's tick when the signal went out): *held* = the
longest run of ticks whose applied u was not a controller's own u of that tick (held or safe u;
unlogged ticks count as such, the loop was not seen to close);
*bump* = the largest |Δu| per tick over the 50 ticks after the fault, beside *calm*, the largest
over the 200 before; *unlogged* = ticks missing from the log's plant/y; *died at* = the
supervisor's tick for each death, beside the plant's own switch ticks.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh
from _doc import REPO, TickWatch, pids, start_up

from services.core import bus
from services.logger.mcap_io import read_mcap
from services.offline.runs import u_by_controller
from services.secure import tls_of

ROOT = "adaptlab/mrac_swap"
AT = 300  # the fault once the loop is past this tick
HELD_MAX = 50  # the bump is the largest |Δu| per tick in this many ticks from the fault
AFTER = 500  # ticks the run goes on after the fault (and after the restart, for a router)


def _client(endpoints: list[str], certs: Path | None) -> zenoh.Session:
    tls = tls_of(certs, "operator") if certs else None
    return zenoh.open(bus.make_config(file=str(REPO / "deploy" / "service.json5"),
                                      connect=endpoints, tls=tls))


def one(tmp: Path, kind: str, secure: bool) -> list[dict[str, Any]]:
    out = tmp / f"{kind}.mcap"
    certs = tmp / "certs" if secure else None
    if certs is not None:
        subprocess.run([sys.executable, "-m", "services", "certs", str(certs), "--experiment",
                        "experiments/mrac_swap.toml"], cwd=REPO, check=True, capture_output=True)
    up, endpoints, _ = start_up(
        ["experiments/mrac_swap.toml", "--timing", "realtime", "--set", "loop.duration=600", "--set",
         "plant.events=[]", "--port", "0", "--out", str(out)]
        + (["--routers", "2"] if "router" in kind else [])
        + (["--secure", "--certs", str(certs)] if certs else []))
    events: list[dict[str, Any]] = []
    restarted = threading.Event()
    with _client(endpoints, certs) as s:
        def on_sup(smp: zenoh.Sample) -> None:
            ev = msgpack.unpackb(smp.payload.to_bytes())
            events.append(ev)
            if ev.get("state") == "restart":
                restarted.set()

        sup = s.declare_subscriber(f"{ROOT}/run/supervisor", on_sup)
        watch = TickWatch(s, ROOT)
        watch.past(AT, 180)
        logs = str(out.with_suffix(".logs"))
        k_sigs = []
        for fault in kind.split("+"):  # router1+router2: the second once the first is back
            k_sigs.append(watch.k)
            if fault in ("owner", "single"):
                fault = "slow" if fault == "owner" else "router"
            if fault == "slow":
                (pid,) = pids("controller", "--name slow", logs)
            else:
                ep = endpoints[0 if fault in ("router", "router1") else 1]
                name = "router" if ep == endpoints[0] else "router2"
                (pid,) = pids("services router", f"{logs}/{name}.json5" if secure else f"-l {ep}")
            restarted.clear()
            os.kill(pid, signal.SIGKILL)
            assert restarted.wait(60), events
            watch.past(watch.k + AFTER, 120, "the loop did not go on")
        watch.close()
        sup.undeclare()
    up.send_signal(signal.SIGINT)
    up.wait(120)
    log = read_mcap(out)
    applied = {m["k"]: m["u"] for m in log[f"{ROOT}/plant/applied"]}
    src = {m["k"]: m["source"] for m in log[f"{ROOT}/plant/applied"]}
    us = {(name, m["k"]): m["u"] for name, msgs in u_by_controller(log, "mrac_swap").items()
          for m in msgs}
    ks = sorted(applied)
    u = np.array([applied[k] for k in ks])
    ys = {m["k"] for m in log[f"{ROOT}/plant/y"]}
    switches = [(m["k"], m.get("why")) for m in log[f"{ROOT}/run/status"] if m.get("state") == "switch"]
    died = [e["k"] for e in events if e.get("state") == "died"]
    rows = []
    for fault, k_sig in zip(kind.split("+"), k_sigs, strict=True):
        i0 = ks.index(next(k for k in ks if k >= k_sig))
        held = run = 0  # ticks in a row whose applied u is no controller's own u of the tick
        for k in range(k_sig, k_sig + AFTER):
            run = 0 if k in src and us.get((src[k], k)) == applied[k] else run + 1
            held = max(held, run)
        rows.append({"kind": fault, "k_sig": k_sig, "held": held,
                     "bump": float(np.abs(np.diff(u[i0:i0 + HELD_MAX])).max()),
                     "calm": float(np.abs(np.diff(u[i0 - 200:i0])).max()),
                     "unlogged": sum(1 for k in range(k_sig, k_sig + AFTER) if k not in ys),
                     "died_at": died, "switches": [w for w in switches if k_sig <= w[0] < k_sig + AFTER]})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("kind", choices=("owner", "single", "router1", "router2", "router1+router2"))
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--secure", action="store_true", help="up --secure (certificates of `adaptlab certs`)")
    args = ap.parse_args()
    print("| fault | tick | held | bump V | calm V/tick | unlogged | died at | switches |")
    print("|---|---:|---:|---:|---:|---:|---|---|")
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="adaptlab-up-faults-",
                                         dir=os.environ.get("UP_FAULTS_DIR")) as d:
            for r in one(Path(d), args.kind, args.secure):
                print(f"| {r['kind']} | {r['k_sig']} | {r['held']} | {r['bump']:.4f} | "
                      f"{r['calm']:.4f} | {r['unlogged']} | {r['died_at']} | {r['switches']} |",
                      flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
