"""Every change of the actuator's owner in a log, and what it cost in ticks (docs/reliability.md).

For each ``switch`` on ``run/status`` (services/plant/service.py): the tick, from whom to whom,
why, the epoch; ``silent``: the ticks before it during which the previous owner's u was no longer
applied (how long the plant took to notice a dead or frozen owner); ``held``: the ticks from it
until the new owner's own u was first applied (the standby's first answer). A u "was applied"
when ``plant/applied`` of that tick equals that controller's u (``controller/<name>/u``) of that tick.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from services.offline.runs import tick_limit, tick_problem, u_by_controller

MAX_LISTED = 1000  # forged switches cannot make the summary slow or long


def _ok_str(v: Any) -> bool:
    return isinstance(v, str)


def handovers(log: Mapping[str, list[dict[str, Any]]], loop: str) -> list[dict[str, Any]]:
    root = f"adaptlab/{loop}"
    ok = [m for m in log.get(f"{root}/plant/applied", []) if tick_problem(m.get("k")) is None]
    applied = {m["k"]: m.get("u") for m in ok}
    times = {m["k"]: m.get("t") for m in ok}
    sent: dict[tuple[str, int], Any] = {}
    for name, msgs in u_by_controller(log, loop).items():
        for m in msgs:
            if tick_problem(m.get("k")) is None:
                sent[(name, m["k"])] = m.get("u")

    def used(name: str, k: int) -> bool:
        return k in applied and sent.get((name, k), object()) == applied[k]

    last = max(applied) if applied else -1
    limit = tick_limit(log, loop)
    out: list[dict[str, Any]] = []
    for m in log.get(f"{root}/run/status", []):
        if m.get("state") != "switch" or m.get("service") != "plant" \
                or tick_problem(m.get("k"), limit) is not None:
            continue
        if len(out) == MAX_LISTED:
            break
        k, to, frm = m["k"], m.get("owner"), m.get("from")
        if not _ok_str(to) or not (frm is None or _ok_str(frm)):
            continue
        silent = held = None
        if frm:  # back from the switch to the last tick the old owner's u was applied
            j = k - 1
            while j >= 0 and j in applied and not used(frm, j):
                j -= 1
            silent = k - 1 - j if j >= 0 and j in applied else None
        if to:
            j = k
            while j <= last and not used(to, j):
                j += 1
            held = j - k if j <= last else None
        out.append({"k": k, "t": times.get(k), "from": frm, "to": to, "why": m.get("why"),
                    "epoch": m.get("epoch"), "silent": silent, "held": held})
    return out
