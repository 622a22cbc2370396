"""``adaptlab router``: an embedded Zenoh router (a Python session in router mode).

Services connect to it as clients. A stock ``zenohd`` with deploy/router.json5 works the same.
``-e ENDPOINT`` meshes it with another router (``up --routers 2``, deploy/router2.json5): it dials
that one and dials again whenever the link is lost, so either may be restarted.
"""

from __future__ import annotations

import argparse
import json
import time

import zenoh

from services.core import bus
from services.core.runtime import Stop, install_stop_handlers, setup_logging


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default {bus.DEFAULT_ENDPOINT})")
    p.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to mesh with, repeatable (dialled again after a loss)")
    p.add_argument("-c", "--config", dest="zconfig", metavar="FILE",
                   help="Zenoh json5 config (e.g. deploy/router.json5); -l overrides its endpoints")
    p.add_argument("-v", "--verbose", action="store_true")


def main(args: argparse.Namespace) -> int:
    log = setup_logging("router", args.verbose)
    install_stop_handlers()
    listen = args.listen or (None if args.zconfig else [bus.DEFAULT_ENDPOINT])
    conf = bus.make_config(file=args.zconfig, mode="router", listen=listen, connect=args.connect or None)
    if args.connect:
        bus.mesh_retry(conf)
    eps = json.loads(conf.get_json("listen/endpoints"))
    eps = eps.get("router", []) if isinstance(eps, dict) else eps
    if json.loads(conf.get_json("access_control/enabled")) and not all(e.startswith("tls/") for e in eps):
        # identities come from the TLS handshake: a tcp/ listener would let anyone in as "everyone"
        log.error("access control needs tls/ listen endpoints only, got %s", ", ".join(eps))
        return 2
    try:
        s = zenoh.open(conf)
    except zenoh.ZError as exc:
        log.error("cannot listen on %s (%s); is another router there? Pick another endpoint "
                  "(-l) or let `adaptlab up --port 0` choose a free port.", ", ".join(eps), exc)
        return 3
    with s:
        log.info("Zenoh router %s listening on %s", s.zid(), ", ".join(eps))
        print(f"READY {' '.join(eps)}", flush=True)  # the launcher waits for this line
        try:
            # timed, not Event().wait(): a SIGTERM the kernel hands to one of Zenoh's threads
            # only flags Python's handler, which runs once the main thread wakes (a router
            # blocked forever in an untimed wait once ignored the launcher's stop)
            while True:
                time.sleep(0.2)
        except Stop:
            log.info("router stopping")
    return 0
