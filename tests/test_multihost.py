"""The loop across two hosts: network namespaces joined by a veth pair (made here, torn down).

Host A runs the router, the plant and the logger; host B the controller and the reference, and
reaches A only through the veth link. Needs root and iproute2 (skipped otherwise).
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from services.core.experiment import load
from services.logger.mcap_io import read_mcap
from services.offline.simulate import simulate

pytestmark = pytest.mark.bus

# RFC 2544's benchmarking range, only ever assigned inside the namespaces this test creates
ADDR_A, ADDR_B = "198.18.0.1", "198.18.0.2"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def two_hosts() -> Iterator[tuple[str, str]]:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for network namespaces")
    tag = secrets.token_hex(3)
    a, b, va, vb = f"adlA{tag}", f"adlB{tag}", f"adlvA{tag}", f"adlvB{tag}"
    try:
        _ip("netns", "add", a)
        _ip("netns", "add", b)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"cannot create network namespaces here: {exc.stderr.strip()}")
    try:
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        _ip("link", "set", va, "netns", a)
        _ip("link", "set", vb, "netns", b)
        _ip("-n", a, "addr", "add", f"{ADDR_A}/30", "dev", va)
        _ip("-n", b, "addr", "add", f"{ADDR_B}/30", "dev", vb)
        for ns, dev in ((a, va), (b, vb)):
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        subprocess.run(["ip", "netns", "del", a], capture_output=True)
        subprocess.run(["ip", "netns", "del", b], capture_output=True)


def in_ns(ns: str, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "services", *args],
                            cwd=REPO, stdin=subprocess.DEVNULL, **kw)


def test_lockstep_across_two_hosts_equals_simulate(tmp_path: Path, short_exp, two_hosts):
    a, b = two_hosts
    exp_path = short_exp(loop={"duration": 10.0})
    endpoint = f"tcp/{ADDR_A}:7447"
    out = tmp_path / "two_hosts.mcap"
    router = in_ns(a, "router", "-l", endpoint, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                   text=True)
    procs: list[subprocess.Popen] = []
    try:
        assert router.stdout.readline().startswith("READY"), router.stderr.read()
        common = [str(exp_path), "-e", endpoint]
        logs = {n: open(tmp_path / f"{n}.log", "w") for n in ("logger", "ctrl", "ref", "plant")}  # noqa: SIM115
        procs.append(in_ns(a, "logger", *common, "--out", str(out), stderr=logs["logger"]))
        procs.append(in_ns(b, "controller", *common, stderr=logs["ctrl"]))
        procs.append(in_ns(b, "reference", *common, stderr=logs["ref"]))
        plant = in_ns(a, "plant", *common, "--wait-logger", stderr=logs["plant"])
        assert plant.wait(120) == 0, (tmp_path / "plant.log").read_text()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(20)
        router.terminate()
        router.wait(20)
    log = read_mcap(out)
    sim = simulate(load(exp_path))
    u = {m["k"]: m["u"] for m in log["adaptlab/mrac/plant/applied"]}
    assert np.array_equal([u[k] for k in range(len(sim.u))], sim.u)
    # the controller really ran on host B: its u crossed the veth link to the plant on host A
    assert log["adaptlab/mrac/controller/mrac/u"]
