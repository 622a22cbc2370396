"""CSV export of an MCAP log: one file per topic.

Cell format: ints as ints, floats with ``repr`` (shortest exact round trip), bools as
``true``/``false``, ``None`` (a non-finite float on disk) and absent fields as an empty cell,
maps and lists as compact JSON. A file the logger could not close (killed) is exported as far
as it goes, and ``note`` is told where it ends (``mcap_io.Ending.note``).
"""

from __future__ import annotations

import csv
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .mcap_io import scan_mcap

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


def csv_name(topic: str) -> str:
    """``adaptlab/l1/plant/y`` -> ``adaptlab__l1__plant__y.csv`` (other odd chars -> ``_``)."""
    return _UNSAFE.sub("_", topic.replace("/", "__")) + ".csv"


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict | list):
        return json.dumps(v, separators=(",", ":"))
    return v  # csv writes floats with repr


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


def export_csv(mcap_path: str | Path, out_dir: str | Path,
               note: Callable[[str], None] = _stderr) -> list[Path]:
    """Write one CSV per topic into ``out_dir`` (created); returns the paths in topic order.

    Columns are the union of the topic's fields in first-seen order; rows are in log order.
    Topics without messages still get a file (header-less, empty). A truncated file: ``note``
    gets one line saying where it ends (by default on stderr, as ``adaptlab export`` shows it).
    """
    log, end = scan_mcap(mcap_path)
    if not end.complete:
        note(f"adaptlab export: {mcap_path}: {end.note()}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for topic, msgs in log.items():
        cols: dict[str, None] = {}
        for m in msgs:
            for key in m:
                cols.setdefault(key, None)
        path = out / csv_name(topic)
        n = 1
        while path in written:  # two topics sanitized to one name: keep both
            n += 1
            path = out / csv_name(f"{topic}~{n}")
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            if cols:
                w.writerow(cols)
            for m in msgs:
                w.writerow([_cell(m.get(c)) for c in cols])
        written.append(path)
    return written
