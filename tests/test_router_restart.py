"""The router killed (SIGKILL) and started again on the same endpoint while a realtime loop runs
(issue 10, item 4): every service reconnects by itself (deploy/service.json5), the owner gets
the actuator back, the gap is in the log and counted, and the switches the plant made while the
router was down reach the log once a logger hears again. How fast: bench/handover.py."""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

import pytest
from conftest import (
    EXPERIMENTS,
    REPO,
    _dump,
    client_session,
    free_port,
    spawn,
    start_router,
    terminate_all,
    wait_past_tick,
    wait_until,
)

from services.core import bus
from services.logger.mcap_io import read_mcap
from services.offline.summary import summarize

pytestmark = pytest.mark.bus
ROOT = "adaptlab/mrac_swap"
DOWN_S = 1.0


def test_the_loop_survives_a_router_restart(tmp_path: Path) -> None:
    doc = tomllib.loads((EXPERIMENTS / "mrac_swap.toml").read_text())
    doc["loop"].update(duration=12.0, timing="realtime")
    doc["plant"].pop("events")
    exp_path = tmp_path / "rr.toml"
    exp_path.write_text(_dump(doc))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "rr.mcap"
    common = [str(exp_path), "-c", str(REPO / "deploy" / "service.json5"), "-e", endpoint]
    router = start_router(endpoint)
    logs = {n: (tmp_path / f"{n}.log").open("w") for n in ("slow", "fast", "plant", "logger", "ref")}
    procs = {
        "logger": spawn("logger", *common, "--out", str(out), stderr=logs["logger"]),
        "slow": spawn("controller", *common, "--name", "slow", stderr=logs["slow"]),
        "fast": spawn("controller", *common, "--name", "fast", stderr=logs["fast"]),
        "reference": spawn("reference", *common, stderr=logs["ref"]),
    }
    try:
        plant = procs["plant"] = spawn("plant", *common, "--wait-logger", stderr=logs["plant"])
        with client_session(endpoint) as s:
            wait_past_tick(s, ROOT, 300, 60)
        router.kill()
        router.wait(10)
        time.sleep(DOWN_S)
        router = start_router(endpoint)
        assert plant.wait(120) == 0, (tmp_path / "plant.log").read_text()
    finally:
        terminate_all([*procs.values(), router])
    assert all(p.returncode == 0 for p in procs.values()), {n: p.returncode for n, p in procs.items()}
    log = read_mcap(out)
    switches = [(m.get("from"), m["owner"], m["why"]) for m in log[f"{ROOT}/run/status"]
                if m.get("state") == "switch"]
    # while it was down every controller left the plant's view, and the owner came back
    assert switches and switches[-1] == ("", "slow", "slow is back"), switches
    assert any(why == "slow left the bus" for _, _, why in switches), switches
    applied = sorted(log[f"{ROOT}/plant/applied"], key=lambda m: m["k"])
    assert applied[-1]["source"] == "slow" and applied[-1]["k"] == 1199
    # the ticks of the outage are not in the log, and the summary counts them
    s = summarize(out)
    missing = s["gaps"][f"{ROOT}/plant/y"]["missing"]
    assert missing > 0.5 * DOWN_S / 0.01, s["gaps"][f"{ROOT}/plant/y"]
    for name in ("slow", "fast", "plant", "logger", "ref"):
        assert "Traceback" not in (tmp_path / f"{name}.log").read_text(), name


def test_a_router_loss_is_complete_within_the_settle_time() -> None:
    """What the plant and the supervisor rely on to hold what they say while the router is gone
    (bus.LOSS_SETTLE_S): the DELETEs of a router loss come in any order, and the session may
    still list its router at the first of them, but within the settle time of the first every
    token's DELETE has come and the session lists no router."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = bus.make_config(file=str(REPO / "deploy" / "service.json5"), connect=[endpoint])
    router = start_router(endpoint)
    try:
        with bus.session(conf, "watcher", 10.0) as a, bus.session(conf, "tokens", 10.0) as b:
            tokens = [b.liveliness().declare_token(f"test/alive/{i}") for i in range(8)]
            deletes: list[float] = []  # monotonic time of each DELETE
            puts: set[str] = set()  # the tokens the watcher has heard declared

            def on(sample: object) -> None:
                if "DELETE" in str(sample.kind):  # type: ignore[attr-defined]
                    deletes.append(time.monotonic())
                else:
                    puts.add(str(sample.key_expr))  # type: ignore[attr-defined]

            sub = a.liveliness().declare_subscriber("test/alive/*", on, history=True)
            wait_until(lambda: bus.routed(a), 10, "the watcher's router")
            wait_until(lambda: len(puts) == len(tokens), 10, "every token's PUT")
            router.kill()
            router.wait(10)
            t0 = time.monotonic()
            unrouted = None  # when the watcher first listed no router
            while (unrouted is None or len(deletes) < len(tokens)) and time.monotonic() - t0 < 20:
                if unrouted is None and not bus.routed(a):
                    unrouted = time.monotonic()
                time.sleep(0.001)
            assert len(deletes) == len(tokens) and unrouted is not None, (deletes, unrouted)
            first = min(deletes)
            assert max(deletes) - first <= bus.LOSS_SETTLE_S, [d - first for d in deletes]
            assert unrouted - first <= bus.LOSS_SETTLE_S, unrouted - first
            router = start_router(endpoint)
            wait_until(lambda: bus.routed(a), 10, "the router back")
            sub.undeclare()
    finally:
        terminate_all([router])
