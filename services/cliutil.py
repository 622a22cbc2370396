"""What the command line shares and nothing else imports from the CLI: KEY=VALUE parsing and progress."""

from __future__ import annotations

import contextlib
import sys
import tomllib
import warnings
from collections.abc import Iterator
from typing import Any


def parse_value(text: str) -> Any:
    """``1.5`` -> float, ``true`` -> bool, ``[1, 2]`` -> list, anything else -> the string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def usage_error(message: str) -> SystemExit:
    """A bad argument: its one line on stderr and exit status 2, as argparse does (no traceback)."""
    print(f"adaptlab: {message}", file=sys.stderr)
    return SystemExit(2)


def parse_assignments(items: list[str], what: str) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise usage_error(f"{what}: expected KEY=VALUE, got {item!r}")
        out[key.strip()] = parse_value(value.strip())
    return out


def progress_printer(label: str):
    """Progress of a long one-process run on stderr: one updating line on a terminal, a line
    every 10% otherwise (logs, CI)."""
    last = [-1]
    tty = sys.stderr.isatty()

    def show(k: int, n: int) -> None:
        pct = int(100 * k / max(n, 1))
        if pct // 10 != last[0]:
            last[0] = pct // 10
            print(f"{chr(13) if tty else ''}{label}: {pct:3d}% ({k}/{n} ticks)",
                  end="" if tty else "\n", file=sys.stderr, flush=True)
        if k + 1000 >= n and tty:
            print(file=sys.stderr)

    return show


@contextlib.contextmanager
def quiet_numpy() -> Iterator[None]:
    """numpy's RuntimeWarnings (overflow in a diverged run, the mean of an empty slice) stay off
    the user's terminal: the analysis says what went wrong itself (``diverged at tick k``)."""
    import numpy as np

    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield
