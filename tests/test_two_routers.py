"""No single router (issue 23): `up --routers 2` starts two meshed routers and gives every service
both endpoints. Each router is SIGKILLed in turn while a realtime loop runs, the second once the
supervisor has restarted the first: the services move to the live one, the loop goes on, and the
second kill shows that the restarted router rejoined (everything then runs through it). How many
ticks that holds and loses: bench/up_faults.py, docs/reliability.md."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
from pathlib import Path

import pytest
from conftest import adaptlab, client_session, pids_matching, spawn, wait_for_message

from services.core import bus
from services.logger.mcap_io import read_mcap
from services.offline.runs import u_by_controller
from services.secure import tls_of

pytestmark = pytest.mark.bus
ROOT = "adaptlab/mrac_swap"
AFTER = 200  # ticks the loop must go on after each restart


def _open(endpoints: list[str], certs: Path | None):
    if certs is None:
        return client_session(endpoints[0]) if len(endpoints) == 1 else bus.open_session(
            bus.make_config(connect=endpoints), "test", 60)
    return bus.open_session(bus.make_config(connect=endpoints, tls=tls_of(certs, "operator")),
                            "test", 60)


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_either_of_two_routers_may_die(tmp_path: Path, short_exp, secure: bool) -> None:
    exp_path = short_exp("mrac_swap.toml", loop={"duration": 600.0, "timing": "realtime"},
                         plant={"events": []})
    out = tmp_path / "run.mcap"
    certs = tmp_path / "certs" if secure else None
    extra = []
    if certs is not None:
        adaptlab("certs", str(certs), "--experiment", str(exp_path))
        extra = ["--secure", "--certs", str(certs)]
    up = spawn("up", str(exp_path), "--routers", "2", "--port", "0", "--out", str(out), *extra,
               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    said: list[str] = []
    for line in up.stderr:  # the line that names the routers
        said.append(line)
        if m := re.search(r"routers (\S+) (\S+), logs in", line):
            break
    threading.Thread(target=lambda: said.extend(up.stderr), daemon=True).start()
    assert m, "".join(said)
    endpoints = [m.group(1), m.group(2)]
    logs = out.with_suffix(".logs")
    try:
        with _open(endpoints, certs) as s:
            k = wait_for_message(s, f"{ROOT}/plant/y", lambda y: y["k"] > 100, 120)["k"]
            for name, ep in zip(("router", "router2"), endpoints, strict=True):
                which = str(logs / f"{name}.json5") if secure else f"-l {ep}"
                (pid,) = pids_matching("services router", which)
                os.kill(pid, signal.SIGKILL)
                wait_for_message(s, f"{ROOT}/run/supervisor",
                                 lambda e, n=name: e.get("state") == "restart" and e["service"] == n,
                                 120, f"{name} was not restarted")
                k = wait_for_message(s, f"{ROOT}/plant/y", lambda y, k=k: y["k"] > k + AFTER, 120,
                                     f"the loop stopped after {name} died")["k"]
    finally:
        up.send_signal(signal.SIGINT)
        rc = up.wait(120)
    assert rc == 130, "".join(said)
    log = read_mcap(out)
    events = [(e["state"], e["service"]) for e in log[f"{ROOT}/run/supervisor"]]
    assert events == [("died", "router"), ("restart", "router"), ("died", "router2"),
                      ("restart", "router2")], events
    # after the second kill, through the restarted first router, a controller drives again: an
    # applied u that is its source's own u of the tick (the owner's, or the standby's if the
    # plant saw the owner's token go first; a late u is held, so not every tick need be one)
    applied = {a["k"]: a for a in log[f"{ROOT}/plant/applied"]}
    us = {(name, m["k"]): m["u"] for name, msgs in u_by_controller(log, "mrac_swap").items() for m in msgs}
    after = [applied[j] for j in range(k - AFTER, k) if j in applied]
    assert any(us.get((a["source"], a["k"])) == a["u"] for a in after), after[-5:]
    ys = {y["k"] for y in log[f"{ROOT}/plant/y"]}
    assert set(range(k - 50, k)) <= ys  # logged again, through the restarted router
    assert "Traceback" not in "".join(f.read_text() for f in logs.glob("*.log"))


def test_the_deploy_configs_of_two_routers_mesh(tmp_path: Path) -> None:
    """deploy/router2.json5 meshes with deploy/router.json5, and deploy/service-two-routers.json5
    lists both (on free ports here): a client of each router hears the other's, also after the
    first router is killed and started again (the second dials it again)."""
    import zenoh
    from conftest import REPO, free_port, terminate_all, wait_until

    p1, p2 = free_port(), free_port()
    files = {}
    for name in ("router.json5", "router2.json5", "service-two-routers.json5"):
        text = (REPO / "deploy" / name).read_text()
        files[name] = tmp_path / name
        files[name].write_text(text.replace(":7447", f":{p1}").replace(":7448", f":{p2}"))

    def start(name: str) -> subprocess.Popen:
        r = spawn("router", "-c", str(files[name]), stdout=subprocess.PIPE, text=True)
        assert r.stdout is not None and r.stdout.readline().startswith("READY")
        return r

    r1, r2 = start("router.json5"), start("router2.json5")
    svc = zenoh.Config.from_file(str(files["service-two-routers.json5"]))
    assert f":{p1}" in svc.get_json("connect/endpoints") and f":{p2}" in svc.get_json("connect/endpoints")
    try:
        with client_session(f"tcp/127.0.0.1:{p1}") as a, client_session(f"tcp/127.0.0.1:{p2}") as b:
            def heard() -> None:  # a puts until b has one (readiness is the message itself)
                got: list[bytes] = []
                sub = b.declare_subscriber("test/mesh", lambda smp: got.append(smp.payload.to_bytes()))
                wait_until(lambda: (a.put("test/mesh", b"x"), bool(got))[1], 30, "a put through the mesh")
                sub.undeclare()

            heard()
            r1.kill()
            r1.wait(10)
            r1 = start("router.json5")
            wait_until(lambda: bus.routed(a), 30, "the client back on router 1")
            heard()  # router 2 dialled the restarted router 1 again
    finally:
        terminate_all([r1, r2])


@pytest.mark.parametrize(("flags", "needle"), [
    (["--routers", "3"], "up --routers: expected 1 or 2, got 3"),
    (["--routers", "2", "--router", "tcp/127.0.0.1:9"], "up --routers 2 starts both routers itself"),
])
def test_two_routers_bad_flags_are_one_line(flags: list[str], needle: str) -> None:
    r = adaptlab("up", "experiments/mrac_demo.toml", *flags, check=False, timeout=60)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_certs_writes_two_secure_routers_that_mesh(tmp_path: Path) -> None:
    """`adaptlab certs --experiment EXP --second-router ENDPOINT` (a hand-run secure lab with two
    routers): the second router's config dials the first over mTLS, and what the plant's identity
    puts through router 1 reaches a subscriber of router 2 through the access control of both."""
    from conftest import EXPERIMENTS, free_port, terminate_all, wait_until

    ep1, ep2 = f"tls/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    certs = tmp_path / "certs"
    adaptlab("certs", str(certs), "--experiment", str(EXPERIMENTS / "mrac_demo.toml"),
             "--host", "127.0.0.1", "--listen", ep1, "--second-router", ep2)
    routers = []
    try:
        for name in ("router.json5", "router2.json5"):
            r = spawn("router", "-c", str(certs / name), stdout=subprocess.PIPE, text=True)
            routers.append(r)
            assert r.stdout is not None and r.stdout.readline().startswith("READY")

        def open_as(ep: str, ident: str):
            return bus.open_session(bus.make_config(connect=[ep], tls=tls_of(certs, ident)), ident, 30)

        with open_as(ep1, "plant") as plant, open_as(ep2, "operator") as op:
            got: list[bytes] = []
            sub = op.declare_subscriber("adaptlab/mrac/plant/y", lambda smp: got.append(b"y"))
            pub = plant.declare_publisher("adaptlab/mrac/plant/y")
            wait_until(lambda: (pub.put(b"\x80"), bool(got))[1], 30, "plant/y through both routers")
            sub.undeclare()
    finally:
        terminate_all(routers)
