"""Running a sweep: the points in chunks on a local process pool or a Dask cluster, one code path.

Both are ``concurrent.futures`` executors (Dask's through ``Client.get_executor``), so the chunks,
the table, the progress bar and Ctrl-C are the same whichever runs them. ``workers=1`` without
Dask runs in this process: the serial reference the pool and Dask must equal.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import signal
import sys
import time
from collections.abc import Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from services.core.experiment import ExperimentError, loads
from services.offline.compare import twin_of
from services.offline.simulate import simulate
from services.offline.sweep_run import DEFAULT_BOUND, METRICS, Job, run_chunk
from services.offline.sweep_space import Space, SpaceError
from services.offline.sweep_table import Table


@dataclass
class Outcome:
    runs: int  # in the sweep
    done: int  # in the table now
    ran: int  # by this call
    seconds: float
    diverged: int  # among the rows this call ran
    errors: int
    interrupted: bool
    workers: int
    first_error: str = ""  # run N: the message, of the first run this call saw raise


def check_domains(text: str, path: str, base: dict[str, Any], space: Space) -> None:
    """Each axis's extreme values (``Axis.extremes``), one at a time on the base experiment, must
    load: an unknown field, or a range or distribution reaching outside the field's domain (a
    negative time constant), is refused before any run, naming it."""
    for ax in space.axes:
        for value, what in ax.extremes():
            try:
                loads(text, path, {**base, ax.field: value})
            except ExperimentError as exc:
                raise SpaceError(f"--vary {ax.field}={ax.spec}: {what} ({value!r}) is refused: "
                                 f"{exc}") from None


def columns_for(text: str, path: str, base: dict[str, Any], space: Space, twin: bool) -> list[str]:
    """The table's columns; the ``final.*`` ones from a two-tick run of the first point."""
    first = space.points()[0]
    try:
        exp = loads(text, path, {**base, **first})
        exp = replace(exp, duration=2 * exp.ts)
        finals = [f"final.{f}" for f in simulate(exp, **(twin_of(exp) if twin else {})).outputs]
    except Exception:  # noqa: BLE001 - the runs themselves report it, row by row
        finals = []
    return ["run", "sample", *space.fields, *METRICS, *finals, "error"]


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle


@contextmanager
def executor_for(workers: int, dask: str | None) -> Iterator[tuple[Executor | None, int]]:
    """(executor, worker count); (None, 1) for the serial in-process path."""
    if dask is not None:
        from distributed import Client

        try:
            # how long it tries: Dask's distributed.comm.timeouts.connect (30 s unless configured,
            # e.g. DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=5s; docs/sweeps.md)
            client = Client(dask)
        except OSError as exc:
            raise SpaceError(f"--dask {dask}: cannot reach the scheduler: {exc}") from None
        try:
            n = max(1, sum(client.nthreads().values()))
            with client.get_executor() as ex:
                yield ex, n
        finally:
            client.close()
        return
    if workers == 1:
        yield None, 1
        return
    ex = ProcessPoolExecutor(max_workers=workers, initializer=_ignore_sigint)
    try:
        yield ex, workers
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


TASK_S = 0.25  # a task's target length: long beside a pool's or Dask's per-task cost (~1-10 ms)


def chunk_size(run_s: float, n: int, workers: int) -> int:
    """Runs per task: about TASK_S of work, but at least 4 tasks per worker (balance, progress)."""
    by_time = math.ceil(TASK_S / run_s) if run_s > 0 else 64
    return max(1, min(by_time, math.ceil(n / (4 * workers)) if n else 1))


def chunked(job: Job, todo: list[tuple[int, int, dict[str, Any]]], size: int) -> list[Job]:
    return [replace(job, points=tuple(todo[i:i + size])) for i in range(0, len(todo), size)]


def _checked(exp_path: str | Path, space: Space, base: dict[str, Any], bound: float,
             twin: bool) -> str:
    """The experiment's text, once the base experiment, the bound and every domain are good."""
    path = str(exp_path)
    try:
        text = Path(exp_path).read_text()
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read: {exc.strerror}") from None
    base_exp = loads(text, path, base)  # the base experiment itself, before anything else
    if twin:
        twin_of(base_exp)  # ValueError: no emulated path
    if not (bound > 0 and not math.isnan(bound)):
        raise SpaceError(f"--bound: expected a positive number, got {bound}")
    check_domains(text, path, base, space)
    return text


def run_sweep(exp_path: str | Path, space: Space, out: Path, *, base: dict[str, Any] | None = None,
              bound: float = DEFAULT_BOUND, workers: int = 1, dask: str | None = None,
              chunk: int | None = None, progress: bool = True, twin: bool = False) -> Outcome:
    """Run every point of ``space`` not yet in ``out``; rows land in ``out`` as chunks finish.
    KeyboardInterrupt stops it cleanly: the rows done stay, ``interrupted`` is set."""
    path = str(exp_path)
    base = dict(base or {})
    text = _checked(exp_path, space, base, bound, twin)
    record = {"experiment": path, "experiment_sha256": hashlib.sha256(text.encode()).hexdigest(),
              "set": base, "bound": bound, "twin": twin, **space.record()}
    columns = columns_for(text, path, base, space, twin)
    # the executor first: a Dask scheduler out of reach exits before the table or its meta
    # file is written
    with executor_for(workers, dask) as (ex, n_workers):
        table = Table(out, record, columns)
        table.open()
        pts = space.points()
        todo = [(i, i % space.samples, p) for i, p in enumerate(pts) if i not in table.done]
        already = len(pts) - len(todo)
        if already and progress:
            print(f"resuming {out}: {already} of {len(pts)} runs already done", file=sys.stderr)
        job = Job(text, path, base, bound, (), twin)
        t0 = time.monotonic()
        ran = diverged = errors = 0
        first_error = ""
        interrupted = False
        bar = _bar(len(pts), already, progress)
        try:
            first: list[list[dict[str, Any]]] = []
            if chunk is None and ex is not None and todo:  # time one run here to size the tasks
                t1 = time.perf_counter()
                rows = run_chunk(replace(job, points=(todo[0],)))
                size = chunk_size(time.perf_counter() - t1, len(todo) - 1, n_workers)
                first, todo = [rows], todo[1:]
            else:
                size = chunk or chunk_size(0.0, len(todo), n_workers)
            for rows in itertools.chain(first, _results(ex, chunked(job, todo, size))):
                table.append(rows)
                ran += len(rows)
                diverged += sum(r.get("diverged") == 1 for r in rows)
                errors += sum(bool(r.get("error")) for r in rows)
                first_error = first_error or next(
                    (f"run {r['run']}: {r['error']}" for r in rows if r.get("error")), "")
                bar.update(len(rows))
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    if len(table.done) == len(pts):
        table.finish()
    return Outcome(len(pts), len(table.done), ran, time.monotonic() - t0, diverged, errors,
                   interrupted, n_workers, first_error)


def _results(ex: Executor | None, jobs: list[Job]) -> Iterator[list[dict[str, Any]]]:
    if ex is None:
        for j in jobs:
            yield run_chunk(j)
        return
    futs: list[Future] = [ex.submit(run_chunk, j) for j in jobs]
    try:
        for f in as_completed(futs):
            yield f.result()
    finally:
        for f in futs:
            f.cancel()  # on Ctrl-C: what has not started never will


def _bar(total: int, initial: int, show: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="run", file=sys.stderr, disable=not show,
                dynamic_ncols=True, mininterval=0.5)
