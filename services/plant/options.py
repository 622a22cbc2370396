"""The plant service's options: its flags, read once into a frozen dataclass."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from services.core import arbiter
from services.core.experiment import Experiment
from services.core.loop import Policy


@dataclass(frozen=True, slots=True)
class PlantOptions:
    mode: str  # lockstep | realtime
    resend: float = 1.0
    safe_u: float = 0.0
    timer: str = "c"
    spin_us: float = 0.0
    fallback: str = "standby"
    max_missed: int = 0
    wait_logger: bool = False
    startup_timeout: float = 60.0
    verbose: bool = False

    @classmethod
    def of(cls, exp: Experiment, args: argparse.Namespace) -> PlantOptions:
        return cls(args.run_mode or exp.mode, args.resend, float(args.safe_u), args.timer,
                   args.spin_us, args.fallback,
                   exp.max_missed if args.max_missed is None else args.max_missed,
                   args.wait_logger, args.startup_timeout, args.verbose)

    def policy(self, exp: Experiment) -> Policy:
        return Policy(self.fallback, exp.reclaim, round(exp.reclaim_after / exp.ts),
                      self.max_missed, self.safe_u)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timing", dest="run_mode", choices=("lockstep", "realtime"),
                   help="override the experiment's [loop].timing")
    p.add_argument("--resend", type=float, default=1.0, metavar="S",
                   help="lockstep: re-publish y_k if u_k has not come after S seconds (default 1)")
    p.add_argument("--safe-u", type=float, default=0.0, metavar="U",
                   help="realtime: u applied before the first u arrives (default 0)")
    p.add_argument("--timer", choices=("c", "sleep"), default="c",
                   help="realtime pacing: the C cycle timer (clock_nanosleep on absolute "
                        "deadlines, default) or time.sleep to the same deadlines")
    p.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                   help="realtime, C timer: busy-wait the last US microseconds before each deadline")
    p.add_argument("--fallback", choices=arbiter.FALLBACKS, default="standby",
                   help="when the owner controller leaves the bus: hand the actuator to the first "
                        "standby controller (default), hold the last u, or apply --safe-u")
    p.add_argument("--max-missed", type=int, default=None, metavar="N",
                   help="realtime: hand the actuator on (--fallback) after N deadlines in a row "
                        "with nothing from the owner (0: never; default [loop].max_missed, else 0.5 s)")
    p.add_argument("--wait-logger", action="store_true",
                   help="do not start before a logger is on the bus (`up` sets this)")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="give up if the other services are not on the bus after S seconds")
