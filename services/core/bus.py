"""Zenoh sessions for adaptlab: config from file + experiment + flags, open with retry, publishers.

Precedence (lowest first): zenoh defaults, the json5 file (``-c``; ``up`` passes
``deploy/service.json5``), the experiment's ``[bus]`` table, the flags ``-m/-e/-l``.
Secure mode (``--tls-ca/--tls-cert/--tls-key``): mTLS to a router that applies an access control
(services/core/acl.py); client mode only, since peers would talk past the router's checks.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from services.core.codec import ENCODING
from services.core.experiment import Experiment, ExperimentError, disagreeing
from services.core.topics import topic_of

log = logging.getLogger("adaptlab.bus")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"
EXPRESS_ALL_ENV = "ADAPTLAB_EXPRESS_ALL"
REPO_DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def add_bus_flags(p: argparse.ArgumentParser) -> None:
    """The flags every Zenoh example uses, with the same letters."""
    g = p.add_argument_group("Zenoh")
    g.add_argument("-m", "--mode", dest="zmode", choices=("client", "peer", "router"),
                   help="session mode (default: client, through the router)")
    g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default {DEFAULT_ENDPOINT})")
    g.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable")
    g.add_argument("-c", "--config", dest="zconfig", metavar="FILE",
                   help="Zenoh json5 config file (e.g. deploy/service.json5)")
    g.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="give up when the router cannot be reached for this long (default 30 s)")
    g.add_argument("--tls-ca", metavar="CA.pem",
                   help="secure mode: the lab CA (`adaptlab certs`); with --tls-cert/--tls-key, "
                        "mTLS to a tls/ router endpoint, client mode only (docs/deploy.md)")
    g.add_argument("--tls-cert", metavar="ID.pem", help="secure mode: this service's certificate")
    g.add_argument("--tls-key", metavar="ID.key", help="secure mode: this service's private key")


class SecureModeError(ValueError):
    """A secure-mode setting that would open a hole (peer mode, a plain endpoint) or is incomplete."""


class BusFlagError(ValueError):
    """A Zenoh flag the session cannot take: an endpoint not of the form <protocol>/<address>, a
    -c/--config file that is missing or not json5 (a user's mistake: exit 2, one line)."""


ENDPOINT_FORM = "<protocol>/<address>, e.g. tcp/127.0.0.1:7447"


def check_endpoints(eps: list[str], flag: str) -> None:
    for ep in eps:
        proto, _, addr = str(ep).partition("/")
        if not (proto and addr and proto.replace("-", "").isalnum()):
            raise BusFlagError(f"{flag}: {ep!r} is not a Zenoh endpoint (expected {ENDPOINT_FORM})")


@dataclass(frozen=True)
class Tls:
    """mTLS files: the CA that signed every certificate, and this process's own pair."""
    ca: str
    cert: str
    key: str


def tls_from_args(args: argparse.Namespace) -> Tls | None:
    given = [getattr(args, n, None) for n in ("tls_ca", "tls_cert", "tls_key")]
    if not any(given):
        return None
    if not all(given):
        raise SecureModeError("secure mode needs all three of --tls-ca, --tls-cert and --tls-key")
    for f in given:
        if not Path(f).is_file():
            raise SecureModeError(f"secure mode: no such file {f}")
    return Tls(*given)


def _insert_tls(conf: zenoh.Config, tls: Tls) -> None:
    tree = {"root_ca_certificate": tls.ca, "enable_mtls": True,
            "connect_certificate": tls.cert, "connect_private_key": tls.key}
    for name, value in tree.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))


BLOCK_WAIT_US = 60_000_000


def make_config(*, file: str | None = None, mode: str | None = None,
                connect: list[str] | None = None, listen: list[str] | None = None,
                bus: dict[str, Any] | None = None, default_mode: str = "client",
                tls: Tls | None = None) -> zenoh.Config:
    try:
        conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    except zenoh.ZError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        why = "no such file" if not Path(file).is_file() else f"not a Zenoh json5 config ({first})"
        raise BusFlagError(f"-c/--config {file}: {why}") from None
    # Zenoh drops a "blocking" message that waited longer than this for room (default 5 s): a
    # logger starved of CPU for 5 s lost 43 ticks that way under load. The loop's messages
    # must block, so the link's lease (deploy/service.json5: 3 s) is what ends a frozen peer.
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                      str(BLOCK_WAIT_US))
    bus = bus or {}
    if not file:
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/timeout_ms", "2000")
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}))
    mode = mode or bus.get("mode") or (None if file else default_mode)
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    connect = connect or bus.get("connect")
    if not connect and not file and mode != "router":
        connect = [DEFAULT_TLS_ENDPOINT if tls else DEFAULT_ENDPOINT]
    if connect:
        check_endpoints(connect, "-e/--connect")
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    listen = listen or (bus.get("listen") if mode == "router" else None)
    if listen:
        check_endpoints(listen, "-l/--listen")
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if tls:
        _check_secure(conf)
        _insert_tls(conf, tls)
    return conf


def mode_of(conf: zenoh.Config) -> str:
    """The session mode a config opens: client, peer or router."""
    return json.loads(conf.get_json("mode"))


def _check_secure(conf: zenoh.Config) -> None:
    """Client mode and tls/ endpoints only: a peer meshes with other peers directly, past the
    router's access control, and a tcp/ link would carry no identity."""
    mode = mode_of(conf)
    if mode != "client":
        raise SecureModeError(f"secure mode is client-only (a {mode} talks to peers directly, past "
                              "the router's access control); drop -m/--mode or [bus] mode")
    for ep in _endpoints(conf, "connect") + _endpoints(conf, "listen"):
        if not str(ep).startswith("tls/"):
            raise SecureModeError(f"secure mode: endpoint {ep} is not tls/ (e.g. tls/127.0.0.1:7447)")


def _endpoints(conf: zenoh.Config, which: str) -> list[str]:
    eps = json.loads(conf.get_json(f"{which}/endpoints"))
    return eps.get("client", []) if isinstance(eps, dict) else eps  # per-mode values are a map


def config_from_args(args: argparse.Namespace, bus: dict[str, Any] | None = None) -> zenoh.Config:
    return make_config(file=args.zconfig, mode=args.zmode, connect=args.connect or None,
                       listen=args.listen or None, bus=bus, tls=tls_from_args(args))


def endpoints_of(conf: zenoh.Config) -> str:
    try:
        return ", ".join(json.loads(conf.get_json("connect/endpoints"))) or "(none)"
    except Exception:
        return "(from config)"


def open_session(conf: zenoh.Config, who: str, timeout: float = 30.0) -> zenoh.Session:
    """Open, retrying with back-off while the router is unreachable; a clear message, not a hang."""
    deadline = time.monotonic() + timeout
    delay = 0.1
    warned = False
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() + delay > deadline:
                raise ConnectionError(
                    f"{who}: cannot reach the Zenoh router at {endpoints_of(conf)} after "
                    f"{timeout:.0f} s ({exc}). Start one with `adaptlab router` or pass -e ENDPOINT."
                ) from None
            if not warned:
                log.warning("%s: Zenoh router at %s not reachable yet; retrying (Ctrl-C to stop)",
                            who, endpoints_of(conf))
                warned = True
            time.sleep(delay)
            delay = min(delay * 2, 2.0)


@contextmanager
def session(conf: zenoh.Config, who: str, timeout: float = 30.0) -> Iterator[zenoh.Session]:
    s = open_session(conf, who, timeout)
    try:
        yield s
    finally:
        s.close()  # an open session at exit can hang the interpreter


def express(key: str) -> bool:
    """Whether ``key`` is sent at once: a loop topic as its table says (services/core/topics.py,
    docs/topics.md), any other key (a benchmark's, a test's) always; every key with
    ``ADAPTLAB_EXPRESS_ALL=1`` in the environment (the A/B of bench/loop_rate.py --express-ab)."""
    if os.environ.get(EXPRESS_ALL_ENV) == "1":
        return True
    parts = key.split("/", 2)
    t = topic_of(parts[2]) if len(parts) == 3 and parts[0] == "adaptlab" else None
    return t is None or t.express


# A router loss drops every liveliness token at once. The DELETEs come in any order (a
# controller's can make the plant switch before the logger's says that nobody listens), and the
# session may still list its router at the first of them (2 of 3 stress runs). All of it came
# within 1 ms in a probe. What must reach the log (the plant's switches, the supervisor's events)
# waits this long after a departure, then for a logger and the router (``routed``).
LOSS_SETTLE_S = 0.5


def routed(s: zenoh.Session) -> bool:
    """Whether a client session has its router now (a put made without it is lost)."""
    return any(True for _ in s.info.routers_zid())


def publisher(s: zenoh.Session, key: str) -> zenoh.Publisher:
    """Loop publishers block rather than drop under congestion; express (unbatched) where
    ``express`` says."""
    return s.declare_publisher(key, encoding=zenoh.Encoding(ENCODING), express=express(key),
                               congestion_control=zenoh.CongestionControl.BLOCK)


# ---- the experiment every service runs (services/core/experiment.py: digest, disagreeing) ----
ANNOUNCE_WAIT_S = 5.0  # a service declares its experiment before its alive token: at once, really


def _experiment_keys(exp: Experiment) -> str:
    return f"adaptlab/{exp.loop}/experiment"


def announce(s: zenoh.Session, exp: Experiment, service: str,
             timing: str | None = None) -> zenoh.LivelinessToken:
    """Say which experiment this service runs (a liveliness token ``experiment/<service>/<hash>``,
    declared before its alive token, so whoever sees it alive can check it), and log the hash."""
    d = exp.digest(timing)
    log.info("experiment %s: %s, loop %r, %s, ts %g s, %d ticks", d, exp.path, exp.loop,
             timing or exp.mode, exp.ts, exp.ticks)
    return s.liveliness().declare_token(f"{_experiment_keys(exp)}/{service}/{d}")


def announced(s: zenoh.Session, exp: Experiment) -> dict[str, set[str]]:
    """Service -> the experiment hashes it announced (more than one: two processes of one name)."""
    prefix = _experiment_keys(exp) + "/"
    out: dict[str, set[str]] = {}
    for reply in s.liveliness().get(prefix + "**", timeout=1.0):
        if reply.ok is not None:
            svc, _, d = str(reply.ok.key_expr).removeprefix(prefix).rpartition("/")
            out.setdefault(svc, set()).add(d)
    return out


def check_experiment(s: zenoh.Session, exp: Experiment, needed: set[str], own: str) -> None:
    """Refuse (ExperimentError, one line) a loop whose needed services run another experiment."""
    deadline = time.monotonic() + ANNOUNCE_WAIT_S
    while True:
        got = announced(s, exp)
        why = disagreeing(own, got, needed)
        if why is None:
            return
        if time.monotonic() > deadline or all(svc in got for svc in needed):
            raise ExperimentError(why)
        time.sleep(0.05)


MESH_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}


def mesh_retry(conf: zenoh.Config) -> None:
    """A router that dials another (a mesh): open at once even if that one is down, and dial it
    again every 0.1-0.5 s for as long as it is gone (a restarted peer router rejoins)."""
    conf.insert_json5("connect/timeout_ms", "0")
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("connect/retry", json.dumps(MESH_RETRY))


def check_loop(s: zenoh.Session, exp: Experiment, timing: str, logger: bool) -> None:
    """The plant's check before tick 0: every controller, the reference and (``logger``) the
    logger run the plant's experiment, with the plant's ``timing``."""
    needed = {f"controller/{c.name}" for c in exp.controllers} | {"reference"} | (
        {"logger"} if logger else set())
    check_experiment(s, exp, needed, exp.digest(timing))
