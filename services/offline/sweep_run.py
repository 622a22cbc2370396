"""One sweep run: the experiment with a point's values, ``simulate`` and the row of metrics.

Pure of I/O and picklable by reference, so the same function runs in a local process pool and on
a Dask worker (docs/sweeps.md). The experiment travels as its TOML text: a worker on another host
needs no file of ours, only adaptlab installed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.core.experiment import Experiment, loads
from services.offline.compare import twin_of
from services.offline.metrics import iae, ise, max_overshoot, step_metrics
from services.offline.simulate import SimResult, simulate

DEFAULT_BOUND = 1e6  # |y| or |u| beyond this (or non-finite): diverged, the run stops there

# the metric columns, in table order (docs/sweeps.md says what each is)
METRICS = ("diverged", "diverged_at_s", "overshoot_pct", "overshoot_last_pct", "rise_s",
           "settling_s", "iae", "ise", "y_peak", "u_peak", "saturated")


@dataclass(frozen=True)
class Job:
    """What a worker needs: the base experiment and the points to run."""
    text: str  # the experiment file's TOML
    path: str  # its name, for messages
    base: dict[str, Any]  # --set overrides of every run
    bound: float
    points: tuple[tuple[int, int, dict[str, Any]], ...]  # (run, sample, {field: value})
    twin: bool = False  # run the emulated chip's float64 twin instead (as ``adaptlab compare``)


def _worst(vals: Sequence[float]) -> float:
    """Largest of ``vals``; nan if any is nan (a step that never settles is the worst)."""
    return float(max(vals)) if vals and not any(math.isnan(v) for v in vals) else math.nan


def metrics_of(exp: Experiment, res: SimResult) -> dict[str, Any]:
    """The metric columns and ``final.<output>`` of one finished (or stopped) run.

    Steps are those of the reference (``metrics.step_metrics``, the start not counted as one);
    overshoot is past y's own settled value; ``iae``/``ise`` of y - y_m where the controller has a
    model output ``ym``, else of r - y, over the whole run. A diverged run keeps its peaks and
    saturation count; its other metrics and finals are nan (numbers of a blow-up mean nothing)."""
    diverged = res.diverged_at is not None
    row: dict[str, Any] = {
        "diverged": int(diverged),
        "diverged_at_s": res.diverged_at * exp.ts if diverged else math.nan,
        "y_peak": float(np.max(np.abs(res.y))) if res.y.size else math.nan,
        "u_peak": float(np.max(np.abs(res.u))) if res.u.size else math.nan,
        "saturated": res.saturated,
    }
    outs = {f: v for f, v in res.outputs.items() if np.asarray(v).dtype.kind in "fiub"}
    if diverged:
        row.update({m: math.nan for m in METRICS if m not in row})
        row.update({f"final.{f}": math.nan for f in outs})
        return row
    target = res.outputs.get("ym")
    steps = step_metrics(res.t, res.y, res.r, target)
    err_ref = res.r if target is None else target
    row.update({
        "overshoot_pct": max_overshoot(steps),
        "overshoot_last_pct": steps[-1]["overshoot_pct"] if steps else math.nan,
        "rise_s": _worst([s["rise_s"] for s in steps]),
        "settling_s": _worst([s["settling_s"] for s in steps]),
        "iae": iae(res.t, res.y, err_ref),
        "ise": ise(res.t, res.y, err_ref),
    })
    row.update({f"final.{f}": float(np.asarray(v)[-1]) for f, v in outs.items()})
    return row


def run_point(job: Job, run: int, sample: int, point: dict[str, Any]) -> dict[str, Any]:
    """One row: run index, sample, the point's values, then metrics; ``error`` if it raised."""
    row: dict[str, Any] = {"run": run, "sample": sample, **point}
    try:
        exp = loads(job.text, job.path, {**job.base, **point})
        twin = twin_of(exp) if job.twin else {}
        row.update(metrics_of(exp, simulate(exp, bound=job.bound, declared_range=False, **twin)))
        row["error"] = ""
    except Exception as exc:  # noqa: BLE001 - a run that raises is a row, not a dead sweep
        row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return row


def run_chunk(job: Job) -> list[dict[str, Any]]:
    """Every point of ``job``, in order (the unit a pool or Dask worker gets)."""
    return [run_point(job, run, sample, point) for run, sample, point in job.points]
