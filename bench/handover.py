"""Benchmark (not a test): how fast and how bumpless the actuator changes hands, for a requested
handover (`adaptlab set ... owner=fast`), the owner SIGKILLed (its liveliness token goes) and the
owner SIGSTOPped (frozen: realtime sees it by ``max_missed`` deadlines with nothing from it,
lockstep only when its lease ends), and the router killed and started again (every service
reconnects, the owner gets the actuator back), at 100 Hz and 1 kHz realtime and in lockstep. Every service
is its own process on a loopback router (experiments/mrac_swap.toml: owner slow, γ 0.5; standby
fast, γ 2). Prints a markdown section; ``--write`` puts it into docs/reliability.md as
``## Handover numbers`` (replacing an older one).

    .venv/bin/python bench/handover.py [--missed-s 0.05] [--write]

Measures, from the run's MCAP: *handover* = ticks from the plant's tick when the signal (or the
request) went out to the first tick whose applied u is the new owner's, and the same in ms of
wall time from the signal to that u's arrival in the log; *jump* = |Δu| at that tick; *calm* =
the largest |Δu| per tick over the 200 ticks before; *own gap* = how far the standby's own u was
from the applied one (what a handover without adoption would jump).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh
from _doc import REPO, TickWatch, machine

from services.core import bus
from services.logger.mcap_io import read_mcap
from services.offline.runs import u_by_controller

HEADING = "## Handover numbers"
DOC = REPO / "docs" / "reliability.md"
ROOT = "adaptlab/mrac_swap"
AT = 300  # the fault or request once the loop is past this tick
DOWN_S = 1.0  # kind "router": how long the router stays down before it is started again
SERVICE_CONF = str(REPO / "deploy" / "service.json5")  # fast reconnects, 3 s lease


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(*args: str, log: Path | None = None) -> subprocess.Popen:
    err = log.open("w") if log else subprocess.DEVNULL
    return subprocess.Popen([sys.executable, "-m", "services", *args], cwd=REPO,
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)


sys.path.insert(0, str(REPO / "tests"))
from conftest import _dump, start_router, terminate_all  # noqa: E402 (the tests' helpers: one copy)


def one(tmp: Path, timing: str, ts: float, kind: str, max_missed: int) -> dict[str, Any]:
    doc = tomllib.loads((REPO / "experiments" / "mrac_swap.toml").read_text())
    ticks = AT + 500 + (round((DOWN_S + 3.0) / ts) if kind == "router" else 0)  # outlasts the outage
    doc["loop"].update(ts=ts, duration=ticks * ts, timing=timing, max_missed=max_missed)
    doc["plant"].pop("events")
    exp = tmp / f"{timing}_{ts}_{kind}.toml"
    exp.write_text(_dump(doc))
    out = exp.with_suffix(".mcap")
    ep = f"tcp/127.0.0.1:{_port()}"
    router = start_router(ep)
    common = [str(exp), "-c", SERVICE_CONF, "-e", ep]
    procs = {"logger": _spawn("logger", *common, "--out", str(out)),
             "slow": _spawn("controller", *common, "--name", "slow"),
             "fast": _spawn("controller", *common, "--name", "fast"),
             "reference": _spawn("reference", *common)}
    k_sig = -1
    try:
        procs["plant"] = plant = _spawn("plant", *common, "--wait-logger", log=tmp / "plant.log")
        with zenoh.open(bus.make_config(connect=[ep])) as s:
            watch = TickWatch(s, ROOT)
            k_sig = watch.past(AT, 120)
            if kind == "requested":
                (reply,) = list(s.get(f"{ROOT}/plant/config", payload=msgpack.packb({"owner": "fast"}),
                                      timeout=5.0))
                assert reply.ok is not None
            elif kind in ("SIGKILL", "SIGSTOP"):
                procs["slow"].send_signal(signal.SIGKILL if kind == "SIGKILL" else signal.SIGSTOP)
            watch.close()
        down_s = 0.0
        if kind == "router":  # killed, and on the same endpoint again DOWN_S later
            router.kill()
            router.wait(10)
            t_down = time.monotonic()
            time.sleep(DOWN_S)
            router = start_router(ep)
            down_s = time.monotonic() - t_down
        assert plant.wait(600) == 0, (tmp / "plant.log").read_text()
        procs["logger"].terminate()
        procs["logger"].wait(60)
    finally:
        if kind == "SIGSTOP":
            procs["slow"].send_signal(signal.SIGCONT)
        terminate_all([*procs.values(), router])
    log = read_mcap(out)
    us = {(name, m["k"]): m["u"] for name, msgs in u_by_controller(log, "mrac_swap").items()
          for m in msgs}
    applied = {m["k"]: m["u"] for m in log[f"{ROOT}/plant/applied"]}
    if kind == "router":  # the owner's own u again, after the ticks it had none applied
        def fresh(k: int) -> bool:
            return k in applied and us.get(("slow", k)) == applied[k]
        k_back = next((m["k"] for m in log[f"{ROOT}/run/status"]  # the plant gave it back here
                       if m.get("state") == "switch" and str(m.get("why")).endswith("is back")),
                      k_sig)  # (or it never took it away: the owner's token outlived the outage)
        k_first = next((k for k in range(k_back, max(applied) + 1) if fresh(k)), None)
        if k_first is None:  # its u never came in time again
            return {"timing": timing, "rate": round(1 / ts), "kind": kind, "ticks": math.nan,
                    "ms": math.nan, "jump": math.nan, "calm": math.nan, "own_gap": math.nan,
                    "down_s": down_s, "missing": sum(1 for k in range(k_sig, max(applied))
                                                     if k not in applied),
                    "why": [m.get("why") for m in log[f"{ROOT}/run/status"]
                            if m.get("state") == "switch"]}
    else:
        k_first = min(k for k, u in applied.items() if us.get(("fast", k)) == u and k > k_sig - 5)
    u = np.array([applied[k] for k in sorted(applied)])
    calm = np.abs(np.diff(u[k_sig - 200:k_sig]))
    own = {m["k"]: m["u"] for m in log[f"{ROOT}/controller/fast/state"]}
    why = [m.get("why") for m in log[f"{ROOT}/run/status"] if m.get("state") == "switch"]
    ms = (k_first - k_sig) * ts * 1e3 - down_s * 1e3 if timing == "realtime" else math.nan
    return {"timing": timing, "rate": round(1 / ts), "kind": kind, "max_missed": max_missed,
            "ticks": k_first - k_sig,
            "ms": ms if not ms < 0 else math.nan,  # < 0: the plant skipped periods (loop time lags)
            "jump": abs(applied[k_first] - applied[k_first - 1]) if k_first - 1 in applied else math.nan,
            "calm": float(calm.max()),
            "own_gap": abs(own[k_first - 1] - u[k_first - 1]) if kind != "router" else math.nan,
            "down_s": down_s, "missing": sum(1 for k in range(k_sig, k_first) if k not in applied),
            "why": why}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--missed-s", type=float, default=0.05,
                    help="[loop].max_missed as this much loop time (default 0.05 s: 5 ticks at "
                         "100 Hz, 50 at 1 kHz)")
    ap.add_argument("--write", action="store_true", help="put the section into docs/reliability.md")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for timing, ts in (("realtime", 0.01), ("realtime", 0.001), ("lockstep", 0.01)):
            for kind in ("requested", "SIGKILL", "SIGSTOP", "router"):
                r = one(tmp, timing, ts, kind, max(1, round(args.missed_s / ts)))
                rows.append(r)
                print(r, file=sys.stderr)
    lines = [HEADING, "", machine(f"bench/handover.py --missed-s {args.missed_s:g}",
                                  (load0, os.getloadavg()[0])), "",
             f"experiments/mrac_swap.toml without its scheduled handover, every service its own "
             f"process on a loopback router; the fault or request once the loop is past tick {AT}; "
             f"`[loop].max_missed` = {args.missed_s:g} s of deadlines. *handover*: ticks from the "
             "plant's tick at the signal (or request) to the first tick whose applied u is the "
             "standby's (realtime: also in ms of loop time); *jump*: |Δu| there; *calm*: the "
             "largest |Δu| per tick over the 200 ticks before; *own gap*: |the standby's own u − "
             "the applied u| just before, the jump a handover without adoption would make.", "",
             "| timing | rate | handover | ticks | ms | jump V | calm V/tick | own gap V | why |",
             "|---|---:|---|---:|---:|---:|---:|---:|---|"]
    def f(v: float, fmt: str) -> str:
        return format(v, fmt) if math.isfinite(v) else "-"

    for r in (r for r in rows if r["kind"] != "router"):
        lines.append(f"| {r['timing']} | {r['rate']} Hz | {r['kind']} | {r['ticks']} | "
                     f"{f(r['ms'], '.0f')} | {f(r['jump'], '.4f')} | {r['calm']:.4f} | "
                     f"{f(r['own_gap'], '.3f')} | {'; '.join(w for w in r['why'] if w)} |")
    lines += ["", f"**Router restart.** The router SIGKILLed once the loop is past tick {AT} and "
              f"started again on the same endpoint {DOWN_S:g} s later; every service with "
              "deploy/service.json5 (reconnect every 0.1-0.5 s, 3 s lease). *recovery*: from the "
              "router's return to the first tick whose applied u is the owner's own again (realtime; "
              "lockstep pauses without a logger); *ticks*: from the kill to that tick; *not "
              "logged*: ticks of that stretch missing from the log (counted by `summary` as gaps). "
              "Lockstep pauses while no logger is on the bus; what it loses is what was in flight in "
              "the dying router, and it holds the ticks the returning owner shadows before the "
              "plant gives it the actuator back (`JOIN_SETTLE`, services/core/loop.py); "
              "at 1 kHz the plant skips the periods it cannot keep (docs/benchmarks.md, issue 12), "
              "so loop time lags wall time and recovery ms is left out (\"-\"). The owner's u comes "
              "again at 1 kHz too: it used to never, as each controller refused the plant's y, 1500 "
              "ticks past its last, as forged (now taken after a silence: "
              "`services/core/loop.y_follows`).",
              "", "| timing | rate | down s | ticks | recovery ms | not logged | jump V | switches |",
              "|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in (r for r in rows if r["kind"] == "router"):
        lines.append(f"| {r['timing']} | {r['rate']} Hz | {r['down_s']:.2f} | {f(r['ticks'], '.0f')} | "
                     f"{f(r['ms'], '.0f')} | {r['missing']} | {f(r['jump'], '.4f')} | "
                     f"{'; '.join(w for w in r['why'] if w)} |")
    lines += ["", "Lockstep has no deadline: a frozen owner holds the loop until its liveliness "
              "lease ends (`transport/link/tx/lease` in deploy/service.json5: 3 s now, 1 s when "
              "this was measured), "
              "then the standby takes the same tick; nothing is lost and no tick is held. Rerun "
              "`bench/handover.py --write` to refresh this section.", ""]
    text = "\n".join(lines)
    print(text)
    if args.write:
        from _doc import write_section

        write_section(HEADING, text, DOC)
        print(f"wrote {DOC.relative_to(REPO)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
