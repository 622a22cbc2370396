"""Key expressions of one loop; every key lives under ``adaptlab/<loop>/`` (docs/topics.md)."""

from __future__ import annotations

from dataclasses import dataclass

# keys (after ``adaptlab/<loop>/``) that carry k but are not published once per tick: tick-gap
# counts (logger, summary) skip them, and every ``rejects/...`` and ``<service>/params`` key
SPARSE = ("plant/truth", "plant/clock", "plant/timing", "run/status", "run/supervisor",
          "logger/written")


MAX_TICK = 2**53  # the largest tick read as one (exact in a float64 and in any JSON reader)
BEYOND_MIN = 1000  # ticks past the run's end still read as the run's (the reference runs ahead)
# lockstep keeps pace with its logger: the logger says every WRITTEN_EVERY ticks (and at the last)
# which plant/applied it wrote; the plant makes no tick more than LOG_WINDOW ahead of that
WRITTEN_EVERY = 50
LOG_WINDOW = 400


def run_tick_limit(ticks: int) -> int:
    """The largest tick a run of ``ticks`` ticks may carry (the reference publishes a window
    past the end); a larger one is forged, whoever reads it (services, logger, summary)."""
    return min(ticks + max(ticks, BEYOND_MIN), MAX_TICK)


def is_per_tick(rest: str) -> bool:
    """Whether the key ``adaptlab/<loop>/<rest>`` is published once per tick."""
    # ``<service>/params``: at start and at a change only (core/runtime.ConfigEndpoint.applied)
    return rest not in SPARSE and not rest.startswith("rejects/") and not rest.endswith("/params")


@dataclass(frozen=True)
class Keys:
    loop: str

    @property
    def root(self) -> str:
        return f"adaptlab/{self.loop}"

    @property
    def all(self) -> str:
        return f"{self.root}/**"

    @property
    def y(self) -> str:
        return f"{self.root}/plant/y"

    def u(self, controller: str = "*") -> str:
        """Controller ``<name>``'s u, on a key of its own: the router's ACL lets only its
        certificate put there, and the plant takes u only from its owner's key (docs/topics.md)."""
        return f"{self.root}/controller/{controller}/u"

    def u_sender(self, key: str) -> str:
        """The controller a u key belongs to (``controller/<name>/u`` -> ``name``); "" for any
        other key, a pattern among them."""
        head, tail = f"{self.root}/controller/", "/u"
        name = key[len(head):-len(tail)] if key.startswith(head) and key.endswith(tail) else ""
        return name if name and "/" not in name and "*" not in name else ""

    @property
    def clock(self) -> str:
        return f"{self.root}/plant/clock"

    @property
    def applied(self) -> str:
        return f"{self.root}/plant/applied"

    @property
    def truth(self) -> str:
        return f"{self.root}/plant/truth"

    @property
    def timing(self) -> str:
        return f"{self.root}/plant/timing"

    @property
    def r(self) -> str:
        return f"{self.root}/reference/r"

    @property
    def r_history(self) -> str:
        """The reference's queryable for r it already published (a controller joining late)."""
        return f"{self.root}/reference/history"

    @property
    def written(self) -> str:
        """The logger's receipt: the last plant/applied tick it wrote (lockstep keeps pace with it)."""
        return f"{self.root}/logger/written"

    @property
    def status(self) -> str:
        return f"{self.root}/run/status"

    @property
    def supervisor(self) -> str:
        return f"{self.root}/run/supervisor"

    def state(self, controller: str) -> str:
        return f"{self.root}/controller/{controller}/state"

    def rf(self, precomp: str = "*") -> str:
        """A precompensator's set-point for the existing controller (``*``: any of them)."""
        return f"{self.root}/precomp/{precomp}/rf"

    def precomp_state(self, precomp: str) -> str:
        return f"{self.root}/precomp/{precomp}/state"

    def rejects(self, service: str) -> str:
        return f"{self.root}/rejects/{service}"

    def config(self, service: str) -> str:
        """``plant``, ``reference``, ``controller/<name>`` or ``precomp/<name>``."""
        return f"{self.root}/{service}/config"

    def alive(self, service: str = "**") -> str:
        return f"{self.root}/alive/{service}"
