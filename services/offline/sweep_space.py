"""The points of a sweep: grids and Monte Carlo draws over any experiment field (docs/sweeps.md).

``--vary FIELD=SPEC``, FIELD as ``services.core.experiment.apply_override`` addresses it
(``plant.b``, ``controller.mrac.gamma``, ``reference.signal.0.high``), SPEC one of

* grids: ``lin:A:B:N`` (N values, A and B included), ``log:A:B:N`` (geometric), ``range:A:B[:STEP]``
  (integers A, A+STEP, ... below B, as Python's range), ``list:V1,V2,...`` (numbers, true/false or
  words);
* draws, one per Monte Carlo sample (``--samples N``): ``uniform:A:B``, ``loguniform:A:B``,
  ``normal:MU:SIGMA``, ``lognormal:MU:SIGMA`` (of the log).

The points are the product of the grids (the first ``--vary`` varies slowest), each repeated for
samples 0..N-1. Sample j's draws come from a generator seeded by (seed, j, the field's position
among the draws), so they do not depend on the grid: every grid point sees the same draws
(common random numbers), and adding a grid value does not change them.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

GRIDS = ("lin", "log", "range", "list")
DRAWS = ("uniform", "loguniform", "normal", "lognormal")
TAIL_SIGMAS = 6.0  # a normal's values checked against the field at mu ± 6 sigma (p ~ 2e-9)


class SpaceError(ValueError):
    """A --vary, --samples or --seed that describes no sweep; the message names it."""


@dataclass(frozen=True)
class Axis:
    field: str
    kind: str  # one of GRIDS or DRAWS
    args: tuple[Any, ...]
    spec: str  # as written, for messages and the sweep's record

    @property
    def is_draw(self) -> bool:
        return self.kind in DRAWS

    def values(self) -> list[Any]:
        """The grid's values (grids only)."""
        k, a = self.kind, self.args
        if k == "lin":
            return [float(v) for v in np.linspace(a[0], a[1], a[2])]
        if k == "log":
            return [float(v) for v in np.geomspace(a[0], a[1], a[2])]
        if k == "range":
            return list(range(*a))
        if k == "list":
            return list(a)
        raise TypeError(f"{self.field}: a {k} draw has no grid values")

    def draw(self, rng: np.random.Generator) -> float:
        k, a = self.kind, self.args
        if k == "uniform":
            return float(rng.uniform(a[0], a[1]))
        if k == "loguniform":
            return float(math.exp(rng.uniform(math.log(a[0]), math.log(a[1]))))
        if k == "normal":
            return float(rng.normal(a[0], a[1]))
        return float(rng.lognormal(a[0], a[1]))

    def extremes(self) -> list[tuple[Any, str]]:
        """Values that must all be valid for the field, with what they are (the domain check)."""
        k, a = self.kind, self.args
        if k in ("lin", "log"):
            return [(float(a[0]), "the first value"), (float(a[1]), "the last value")]
        if k in ("range", "list"):
            vals = self.values()
            return [(v, f"value {v!r}") for v in (vals if k == "list" else [vals[0], vals[-1]])]
        if k in ("uniform", "loguniform"):
            return [(float(a[0]), "its lower end"), (float(a[1]), "its upper end")]
        lo, hi = a[0] - TAIL_SIGMAS * a[1], a[0] + TAIL_SIGMAS * a[1]
        if k == "lognormal":
            return [(math.exp(lo), "exp(mu - 6 sigma)"), (math.exp(hi), "exp(mu + 6 sigma)")]
        return [(lo, "mu - 6 sigma"), (hi, "mu + 6 sigma")]


def _word(text: str) -> Any:
    from services.cliutil import parse_value

    return parse_value(text)


def _numbers(field: str, spec: str, parts: Sequence[str], n: int) -> list[float]:
    if len(parts) != n:
        raise SpaceError(f"--vary {field}={spec}: expected {n} numbers after the kind, "
                         f"got {len(parts)}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise SpaceError(f"--vary {field}={spec}: {parts} are not all numbers") from None
    if not all(math.isfinite(v) for v in vals):
        raise SpaceError(f"--vary {field}={spec}: the numbers must be finite")
    return vals


def parse_axis(text: str) -> Axis:
    """``FIELD=KIND:ARGS`` -> Axis; SpaceError naming what is wrong."""
    field, sep, spec = text.partition("=")
    field, spec = field.strip(), spec.strip()
    if not sep or not field or not spec:
        raise SpaceError(f"--vary: expected FIELD=SPEC like plant.b=lin:0.3:4:50, got {text!r}")
    kind, _, rest = spec.partition(":")
    if kind not in GRIDS + DRAWS:
        raise SpaceError(f"--vary {field}={spec}: unknown kind {kind!r}; one of "
                         f"{', '.join(GRIDS + DRAWS)}")
    parts = rest.split(":") if rest else []
    if kind == "list":
        items = [v.strip() for v in rest.split(",")] if rest.strip() else []
        if not items or not all(items):
            raise SpaceError(f"--vary {field}={spec}: list needs values like list:1,2.5,4")
        return Axis(field, kind, tuple(_word(v) for v in items), spec)
    if kind == "range":
        if len(parts) not in (2, 3) or not all(p.strip().lstrip("-").isdigit() for p in parts):
            raise SpaceError(f"--vary {field}={spec}: range needs integers A:B or A:B:STEP")
        ints = tuple(int(p) for p in parts)
        if len(ints) == 3 and ints[2] == 0:
            raise SpaceError(f"--vary {field}={spec}: a range's step cannot be 0")
        if not range(*ints):
            raise SpaceError(f"--vary {field}={spec}: the range is empty")
        return Axis(field, kind, ints, spec)
    if kind in ("lin", "log"):
        if len(parts) != 3:
            raise SpaceError(f"--vary {field}={spec}: {kind} needs A:B:N")
        a, b = _numbers(field, spec, parts[:2], 2)
        if not parts[2].strip().isdigit() or int(parts[2]) < 1:
            raise SpaceError(f"--vary {field}={spec}: N must be a positive integer, got {parts[2]!r}")
        n = int(parts[2])
        if kind == "log" and not (a > 0 and b > 0):
            raise SpaceError(f"--vary {field}={spec}: a log grid needs positive ends")
        if n == 1 and a != b:
            raise SpaceError(f"--vary {field}={spec}: one value from {a:g} to {b:g} is ambiguous")
        return Axis(field, kind, (a, b, n), spec)
    a, b = _numbers(field, spec, parts, 2)
    if kind in ("uniform", "loguniform") and not a < b:
        raise SpaceError(f"--vary {field}={spec}: {kind} needs A < B")
    if kind == "loguniform" and a <= 0:
        raise SpaceError(f"--vary {field}={spec}: loguniform needs 0 < A")
    if kind in ("normal", "lognormal") and not b > 0:
        raise SpaceError(f"--vary {field}={spec}: sigma must be positive")
    return Axis(field, kind, (a, b), spec)


@dataclass(frozen=True)
class Space:
    axes: tuple[Axis, ...]
    samples: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.axes:
            raise SpaceError("nothing to vary: give one or more --vary FIELD=SPEC")
        fields = [a.field for a in self.axes]
        dup = sorted({f for f in fields if fields.count(f) > 1})
        if dup:
            raise SpaceError(f"--vary: {', '.join(dup)} given more than once")
        if self.samples < 1:
            raise SpaceError(f"--samples: expected a positive integer, got {self.samples}")
        if not 0 <= self.seed < 2**63:
            raise SpaceError(f"--seed: expected an integer from 0 to 2^63 - 1, got {self.seed}")

    @property
    def grids(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if not a.is_draw)

    @property
    def draws(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if a.is_draw)

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(a.field for a in self.axes)

    def __len__(self) -> int:
        return math.prod(len(a.values()) for a in self.grids) * self.samples

    def sample_draws(self, j: int) -> dict[str, float]:
        out = {}
        for i, ax in enumerate(self.draws):
            out[ax.field] = ax.draw(np.random.default_rng([self.seed, j, i]))
        return out

    def points(self) -> list[dict[str, Any]]:
        """Every point, in run order: {field: value} in the order of the --vary options."""
        grid = list(itertools.product(*(a.values() for a in self.grids)))
        draws = [self.sample_draws(j) for j in range(self.samples)]
        out = []
        for combo in grid:
            g = dict(zip((a.field for a in self.grids), combo, strict=True))
            for d in draws:
                out.append({f: (g[f] if f in g else d[f]) for f in self.fields})
        return out

    def record(self) -> dict[str, Any]:
        """What identifies the sweep (kept beside its table, checked on resume)."""
        return {"vary": [f"{a.field}={a.spec}" for a in self.axes], "samples": self.samples,
                "seed": self.seed}
