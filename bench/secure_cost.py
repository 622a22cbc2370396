"""What secure mode costs: mTLS + the router's access control against plain TCP, in one run.

Alternating plain / secure (AB AB ...) so machine noise hits both alike:
  RTT   a ping-pong through the router on the loop's own keys (the ping is the plant on
        ``plant/y``, the pong the controller on its ``controller/mrac/u``, so the secure router checks the
        experiment's access control on every message); median round trip in µs;
  loop  ``adaptlab up experiments/mrac_demo.toml`` lockstep with the logger, ``--secure`` or not;
        the plant's own rate (``rate_hz`` of its final status).
Prints a markdown section; ``--write`` puts it into docs/benchmarks.md. A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without installing
sys.path.insert(0, str(REPO / "bench"))

from _doc import machine, write_section  # noqa: E402

from services.core import bus, codec  # noqa: E402
from services.core.experiment import load  # noqa: E402
from services.launcher import free_port  # noqa: E402
from services.secure import tls_of, write_router_config  # noqa: E402

EXP = REPO / "experiments" / "mrac_demo.toml"
HEADING = "## Secure mode cost"
PING, PONG = "adaptlab/mrac/plant/y", "adaptlab/mrac/controller/mrac/u"


def log(msg: str) -> None:
    print(f"[secure_cost] {msg}", file=sys.stderr, flush=True)


def _session(endpoint: str, certs: str | None, ident: str):
    tls = tls_of(Path(certs), ident) if certs else None
    return bus.session(bus.make_config(connect=[endpoint], tls=tls), ident, 10.0)


def role_pong(endpoint: str, certs: str | None) -> int:
    with _session(endpoint, certs, "controller-mrac") as s:
        pub, sub = bus.publisher(s, PONG), s.declare_subscriber(PING)
        while (raw := sub.recv().payload.to_bytes()) != b"quit":
            pub.put(raw)
    return 0


def role_ping(endpoint: str, certs: str | None, n: int) -> int:
    """One JSON line: the round-trip times in µs."""
    payload = codec.encode({"k": 123456, "t": 1234.56, "y": 0.123456789, "owner": "mrac", "epoch": 0})
    with _session(endpoint, certs, "plant") as s:
        pub, sub = bus.publisher(s, PING), s.declare_subscriber(PONG)
        deadline = time.monotonic() + 20.0
        while True:  # until the pong's subscription has reached the router
            pub.put(payload)
            got = _poll(sub, 0.1)
            if got is not None:
                break
            if time.monotonic() > deadline:
                raise SystemExit("ping: no pong within 20 s")
        for _ in range(300):  # warm-up
            pub.put(payload)
            sub.recv()
        rtt = []
        for _ in range(n):
            t0 = time.perf_counter()
            pub.put(payload)
            sub.recv()
            rtt.append((time.perf_counter() - t0) * 1e6)
        pub.put(b"quit")
        time.sleep(0.1)
    print(json.dumps(rtt), flush=True)
    return 0


def _poll(sub, timeout: float):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if (got := sub.try_recv()) is not None:
            return got
        time.sleep(0.001)
    return None


def _me(*args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *args]


@contextlib.contextmanager
def router(certs: Path | None) -> Iterator[str]:
    """Plain: deploy/router.json5 on tcp/; secure: the generated mTLS + ACL config on tls/."""
    if certs:
        endpoint = f"tls/127.0.0.1:{free_port()}"
        conf = write_router_config(certs / "router.json5", load(EXP), certs, [endpoint])
    else:
        endpoint, conf = f"tcp/127.0.0.1:{free_port()}", bus.REPO_DEPLOY / "router.json5"
    p = subprocess.Popen([sys.executable, "-m", "services", "router", "-c", str(conf), "-l", endpoint],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        if not (p.stdout.readline().decode() if p.stdout else "").startswith("READY"):
            raise RuntimeError(f"router did not start on {endpoint}")
        yield endpoint
    finally:
        p.terminate()
        p.wait(10)


def rtt_us(certs: Path | None, n: int) -> float:
    c = ["--certs", str(certs)] if certs else []
    with router(certs) as ep:
        pong = subprocess.Popen(_me("--role", "pong", "--endpoint", ep, *c), cwd=REPO)
        try:
            out = subprocess.run(_me("--role", "ping", "--endpoint", ep, "--n", str(n), *c), cwd=REPO,
                                 capture_output=True, text=True, timeout=300)
            if out.returncode != 0:
                raise RuntimeError(f"ping failed:\n{out.stderr[-2000:]}")
            pong.wait(10)
            return float(statistics.median(json.loads(out.stdout.strip().splitlines()[-1])))
        finally:
            if pong.poll() is None:
                pong.terminate()
                pong.wait(10)


def loop_hz(secure: bool, duration: float, tmp: Path) -> float:
    out = tmp / f"loop-{'s' if secure else 'p'}-{time.monotonic_ns()}.mcap"
    argv = [sys.executable, "-m", "services", "up", str(EXP), "--port", "0", "--out", str(out),
            "--timing", "lockstep", "--set", f"loop.duration={duration}", "--timeout", "600"]
    p = subprocess.run(argv + (["--secure"] if secure else []), cwd=REPO, capture_output=True,
                       text=True, timeout=900)
    done = [ln for ln in p.stderr.splitlines() if ln.startswith("adaptlab: run done")]
    if p.returncode != 0 or not done:
        raise RuntimeError(f"`up` failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return float(json.loads(done[-1].split("  ", 1)[1])["rate_hz"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=("ping", "pong"))
    ap.add_argument("--endpoint")
    ap.add_argument("--certs")
    ap.add_argument("--n", type=int, default=3000, help="round trips per ping-pong run")
    ap.add_argument("--reps", type=int, default=3, help="alternating plain/secure repetitions")
    ap.add_argument("--duration", type=float, default=30.0, help="loop seconds of each `up` run")
    ap.add_argument("--write", action="store_true", help="put the section into docs/benchmarks.md")
    a = ap.parse_args()
    if a.role == "pong":
        return role_pong(a.endpoint, a.certs)
    if a.role == "ping":
        return role_ping(a.endpoint, a.certs, a.n)

    from services.core.acl import identities_of
    from services.core.certs import lab_certs, write_certs

    load0 = os.getloadavg()[0]
    res: dict[str, dict[str, list[float]]] = {"plain": {"rtt": [], "hz": []},
                                              "secure": {"rtt": [], "hz": []}}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        certs = tmp / "certs"
        write_certs(certs, lab_certs(identities_of(load(EXP))))
        for i in range(a.reps):
            for kind in ("plain", "secure"):
                c = certs if kind == "secure" else None
                res[kind]["rtt"].append(rtt_us(c, a.n))
                res[kind]["hz"].append(loop_hz(kind == "secure", a.duration, tmp))
                log(f"rep {i + 1}/{a.reps} {kind}: RTT {res[kind]['rtt'][-1]:.0f} µs, "
                    f"loop {res[kind]['hz'][-1]:.0f} Hz")
    med = {k: {m: statistics.median(v) for m, v in d.items()} for k, d in res.items()}
    cmd = f"python bench/secure_cost.py --reps {a.reps} --n {a.n} --duration {a.duration:g}"
    text = "\n".join([
        HEADING, "",
        machine(cmd, (load0, os.getloadavg()[0])), "",
        f"Plain TCP (deploy/router.json5) against secure mode (mTLS, the access control of "
        f"services/core/acl.py for experiments/mrac_demo.toml), alternating, {a.reps} runs each; "
        f"medians. RTT: median of {a.n} ping-pongs through the router on plant/y and controller/mrac/u "
        f"(the plant's and the controller's certificates). Loop: `adaptlab up` lockstep with the "
        f"logger, {a.duration:g} s of loop, the plant's rate_hz.", "",
        "| | plain TCP | secure | secure / plain |", "| --- | --- | --- | --- |",
        f"| ping-pong RTT (µs) | {med['plain']['rtt']:.0f} | {med['secure']['rtt']:.0f} | "
        f"{med['secure']['rtt'] / med['plain']['rtt']:.2f} |",
        f"| lockstep loop (ticks/s) | {med['plain']['hz']:.0f} | {med['secure']['hz']:.0f} | "
        f"{med['secure']['hz'] / med['plain']['hz']:.2f} |", "",
        "Each run: " + "; ".join(f"{k} RTT {', '.join(f'{x:.0f}' for x in d['rtt'])} µs, loop "
                                 f"{', '.join(f'{x:.0f}' for x in d['hz'])} Hz" for k, d in res.items())
        + " On a shared machine the spread of these runs is the error bar of the medians.", ""])
    print(text)
    if a.write:
        write_section(HEADING, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
