"""A sweep's result table on disk: a CSV written a chunk at a time, and its record beside it.

``OUT`` holds one row per run (``sweep_run.run_point``), appended and flushed as chunks finish,
so an interrupted sweep keeps every row done; ``OUT.meta.json`` records what the sweep is (the
experiment's text hash, --set, the space, the bound, the columns). A rerun with the same --out
and the same sweep resumes: it skips the runs in the table. Once every run is in, the table is
rewritten in run order, so a sweep gives the same file however its runs were scheduled.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any


class TableError(ValueError):
    """An --out that this sweep cannot write or resume; the message says why."""


def meta_path(out: Path) -> Path:
    return out.with_name(out.name + ".meta.json")


def parse_cell(text: str) -> Any:
    """A table cell back to int, float (nan included) or the string."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def read_rows(out: str | Path) -> list[dict[str, Any]]:
    with Path(out).open(newline="") as f:
        return [{k: parse_cell(v) for k, v in row.items()} for row in csv.DictReader(f)]


class Table:
    def __init__(self, out: Path, record: dict[str, Any], columns: Sequence[str]) -> None:
        self.out, self.record, self.columns = out, {**record, "columns": list(columns)}, list(columns)
        self.done: set[int] = set()

    def open(self) -> None:
        """Start the table, or find the runs of an earlier, interrupted run of this same sweep."""
        meta = meta_path(self.out)
        if self.out.exists():
            if not meta.exists():
                raise TableError(f"{self.out} exists and has no {meta.name}: not a sweep table "
                                 f"(choose another --out, or remove it)")
            old = json.loads(meta.read_text())
            if old != self.record:
                diff = sorted(k for k in set(old) | set(self.record) if old.get(k) != self.record.get(k))
                raise TableError(f"{self.out} holds a different sweep (it differs in "
                                 f"{', '.join(diff)}); choose another --out, or remove both files")
            self._drop_partial_line()
            with self.out.open(newline="") as f:
                header = next(csv.reader(f), None)
            if header != self.columns:
                raise TableError(f"{self.out}: its columns are not this sweep's")
            self.done = {int(r["run"]) for r in read_rows(self.out)}
            return
        self.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = meta.with_name(meta.name + ".tmp")
        tmp.write_text(json.dumps(self.record, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, meta)
        with self.out.open("w", newline="") as f:
            csv.writer(f).writerow(self.columns)

    def _drop_partial_line(self) -> None:
        """A row cut by a kill mid-write ends without a newline: drop it (it is run again)."""
        data = self.out.read_bytes()
        if data and not data.endswith(b"\n"):
            with self.out.open("r+b") as f:
                f.truncate(data.rfind(b"\n") + 1)

    def append(self, rows: Iterable[dict[str, Any]]) -> None:
        with self.out.open("a", newline="") as f:
            w = csv.DictWriter(f, self.columns, restval="", extrasaction="ignore")
            for row in rows:
                w.writerow(row)  # str(float) is its shortest exact repr: rows read back bit for bit
                self.done.add(int(row["run"]))
            f.flush()

    def finish(self) -> None:
        """Every run is in: rewrite the rows in run order (atomically)."""
        with self.out.open(newline="") as f:
            rows = list(csv.reader(f))
        body = sorted(rows[1:], key=lambda r: int(r[0]))
        tmp = self.out.with_name(self.out.name + ".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(rows[0])
            w.writerows(body)
        os.replace(tmp, self.out)
