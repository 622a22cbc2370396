"""Secure mode (docs/deploy.md): mTLS to a router with the experiment's access control.

Real router and service processes on loopback; every intrusion is judged at the plant (what it
applied, its parameters, its view of the controllers), never by what the intruder's calls say.
"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import EXPERIMENTS, REPO, adaptlab, free_port, spawn, wait_past_tick

from services.core import bus
from services.core.certs import Pem, issue, lab_certs, write_certs
from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate
from services.secure import tls_flags, tls_of

pytestmark = pytest.mark.bus
INTRUDER_U = 9.875  # a u no controller of the run sends


def open_as(endpoint: str, certs: Path, ident: str, timeout: float = 10.0):
    return bus.open_session(bus.make_config(connect=[endpoint], tls=tls_of(certs, ident)), ident, timeout)


def test_secure_lockstep_loop_equals_simulate(tmp_path: Path, short_exp):
    exp_path = short_exp(loop={"duration": 5.0})
    out = tmp_path / "secure.mcap"
    adaptlab("up", str(exp_path), "--secure", "--port", "0", "--out", str(out))
    sim = simulate(load(exp_path))
    log = read_mcap(out)
    u = {m["k"]: m["u"] for m in log["adaptlab/mrac/plant/applied"]}
    y = {m["k"]: m["y"] for m in log["adaptlab/mrac/plant/y"]}
    assert np.array_equal([u[k] for k in range(len(sim.u))], sim.u)
    assert np.array_equal([y[k] for k in range(len(sim.y))], sim.y)
    assert (tmp_path / "secure.logs" / "certs" / "plant.key").stat().st_mode & 0o077 == 0


def test_secure_precomp_reads_the_reference_window(tmp_path: Path, short_exp):
    """The precompensator's one query (the reference's window) passes the access control."""
    exp_path = short_exp("precomp_sim.toml", loop={"duration": 10.0})
    out = tmp_path / "pre.mcap"
    adaptlab("up", str(exp_path), "--secure", "--port", "0", "--out", str(out))
    sim = simulate(load(exp_path))
    u = {m["k"]: m["u"] for m in read_mcap(out)["adaptlab/precomp/plant/applied"]}
    assert np.array_equal([u[k] for k in range(len(sim.u))], sim.u)
    assert "did not say its window" not in (tmp_path / "pre.logs" / "precomp_precomp.log").read_text()


def test_secure_mode_is_client_only(tmp_path: Path):
    exp = "experiments/mrac_demo.toml"
    adaptlab("certs", str(tmp_path), "--services", "plant")
    p = adaptlab("plant", exp, "-m", "peer", *tls_flags(tmp_path, "plant"), check=False, timeout=60)
    assert p.returncode == 2 and "client-only" in p.stderr
    p = adaptlab("plant", exp, "-e", "tcp/127.0.0.1:7447", *tls_flags(tmp_path, "plant"), check=False)
    assert p.returncode == 2 and "not tls/" in p.stderr
    p = adaptlab("up", exp, "--secure", "--peer", check=False)
    assert p.returncode == 2 and "client-only" in p.stderr


def _intruder_certs(certs: Path, into: Path) -> None:
    """A valid certificate of the lab's own CA for a name the experiment does not have, and a
    `plant` certificate from another CA."""
    ca = Pem((certs / "ca.pem").read_bytes(), (certs / "ca.key").read_bytes())
    ghost = issue(ca, "controller-ghost")
    write_certs(into, {"controller-ghost": ghost})
    rogue = lab_certs(["plant"])
    write_certs(into / "rogue", {"plant": rogue["plant"]})
    (into / "ca.pem").write_bytes(ca.cert)
    (into / "rogue" / "ca.pem").write_bytes(ca.cert)  # it trusts the router; the router not it


def test_intruders_cannot_drive_configure_or_impersonate(tmp_path: Path, short_exp):
    # two controllers: "slow" owns the actuator, "fast" is the standby whose identity we misuse
    exp_path = short_exp("mrac_swap.toml", loop={"duration": 600.0, "timing": "realtime"},
                         plant={"events": []})
    certs, bad = tmp_path / "certs", tmp_path / "intruders"
    adaptlab("certs", str(certs), "--experiment", str(exp_path))
    _intruder_certs(certs, bad)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    out = tmp_path / "run.mcap"
    up = spawn("up", str(exp_path), "--secure", "--certs", str(certs), "--listen", endpoint,
               "--out", str(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    op = ["-e", endpoint, *tls_flags(certs, "operator")]
    try:
        with open_as(endpoint, certs, "operator", 60) as s:
            wait_past_tick(s, "adaptlab/mrac_swap", 10, 60)

            # no certificate (it trusts the router), or a `plant` one the lab CA did not sign
            no_cert = bus.make_config(connect=[endpoint])
            no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
            rogue = bus.make_config(connect=[endpoint], tls=tls_of(bad / "rogue", "plant"))
            for conf in (no_cert, rogue):
                with pytest.raises(ConnectionError):
                    bus.open_session(conf, "intruder", 2.0).close()

            with open_as(endpoint, bad, "controller-ghost") as ghost, \
                    open_as(endpoint, certs, "controller-fast") as fast:
                # u for the owner's name and the live epoch, for 50 ticks, as soon as each y_k
                # comes: on the owner's key from the ghost and from the standby's certificate
                # (the ACL stops both), and from the standby on its own key (the plant stops it)
                sent = threading.Event()
                n = [0]

                def answer(sample) -> None:
                    y = msgpack.unpackb(sample.payload.to_bytes())
                    forged = msgpack.packb({"k": y["k"], "t": y["t"], "u": INTRUDER_U,
                                            "controller": "slow", "epoch": y.get("epoch", 0)})
                    for who, key in ((ghost, "slow"), (fast, "slow"), (fast, "fast")):
                        who.put(f"adaptlab/mrac_swap/controller/{key}/u", forged)
                    n[0] += 1
                    if n[0] >= 50:
                        sent.set()

                sub = ghost.declare_subscriber("adaptlab/mrac_swap/plant/y", answer)
                assert sent.wait(30), "the intruder never saw y (everyone may subscribe)"
                sub.undeclare()

                # config changes through the plant's and the owner's queryables (judged below at
                # the services; that no reply came is checked last)
                answered = []
                for who in (ghost, fast):
                    for key, change in (("plant/config", {"b": 2.5}), ("controller/slow/config",
                                                                        {"gamma": 9.0})):
                        replies = list(who.get(f"adaptlab/mrac_swap/{key}", payload=msgpack.packb(change),
                                               timeout=1.0))
                        answered += [r for r in replies if r.ok is not None]

                # tokens of controllers that do not exist; the intruders' own liveliness queries
                # come after them through the same router, so they have been routed (or dropped)
                tokens = [ghost.liveliness().declare_token("adaptlab/mrac_swap/alive/controller/ghost"),
                          fast.liveliness().declare_token("adaptlab/mrac_swap/alive/controller/impostor")]
                for who in (ghost, fast):
                    list(who.liveliness().get("adaptlab/mrac_swap/alive/**", timeout=1.0))

                # the plant's view: its parameters, and the controllers it would hand the actuator to
                got = adaptlab("get", "mrac_swap", "plant", "--json", *op)
                params = next(iter(json.loads(got.stdout).values()))
                assert params["b"] == 1.01 and params["owner"] == "slow"
                gamma = adaptlab("get", "mrac_swap", "controller/slow", "--json", *op).stdout
                assert '"gamma": 0.5' in gamma
                for name in ("ghost", "impostor"):
                    p = adaptlab("set", "mrac_swap", "plant", f"owner={name}", *op, check=False)
                    assert p.returncode == 2 and "['fast', 'slow']" in p.stderr, p.stderr
                for t in tokens:
                    t.undeclare()
            # the operator may change the plant (so the refusals above are the ACL's, not a bug)
            ok = adaptlab("set", "mrac_swap", "plant", "load=0.0", *op)
            assert "accepted" in ok.stdout
    finally:
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
    assert up.returncode == 130, err
    log = read_mcap(out)
    applied = log["adaptlab/mrac_swap/plant/applied"]
    assert applied and all(m["u"] != INTRUDER_U for m in applied)
    assert {m["source"] for m in applied} <= {"slow", ""}
    # the owner still drove, never replaced: each tick applied its own u of the tick, or (its u
    # came after the realtime deadline) held the u applied before
    slow_u = {m["k"]: m["u"] for m in log["adaptlab/mrac_swap/controller/slow/u"]}
    assert all(m["u"] != INTRUDER_U for m in log["adaptlab/mrac_swap/controller/slow/u"])
    by_k = sorted(applied, key=lambda m: m["k"])
    assert all(m["u"] in (slow_u.get(m["k"]), before["u"]) for before, m in zip(by_k, by_k[1:], strict=False))
    # and it still drove after the forgeries: its own u applied in the run's second half (a
    # share would depend on the machine's load, which decides how many u come late)
    assert any(m["u"] == slow_u.get(m["k"]) for m in by_k[len(by_k) // 2:])
    assert not [m for m in log["adaptlab/mrac_swap/run/status"] if m.get("state") == "switch"]
    # what the standby put on its own key reached the plant and was refused there, by the key
    # (loop.accept), every one of them; the puts on the owner's key never got past the router
    final = log["adaptlab/mrac_swap/rejects/plant"][-1]
    assert final["adaptlab/mrac_swap/controller/*/u:not_its_key"] == n[0]
    assert len(log["adaptlab/mrac_swap/controller/fast/u"]) == n[0]
    assert all(m["b"] == 1.01 for m in log["adaptlab/mrac_swap/plant/truth"])
    assert not answered


def test_deploy_example_has_the_generated_access_control():
    """deploy/secure/router.json5 is an example of what `adaptlab certs --experiment` writes."""
    from services.core.acl import acl_for

    text = (REPO / "deploy" / "secure" / "router.json5").read_text()
    doc = json.loads("\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//")))
    assert doc["access_control"] == acl_for(load(EXPERIMENTS / "mrac_demo.toml")), \
        "regenerate deploy/secure/router.json5 (its header says how)"
