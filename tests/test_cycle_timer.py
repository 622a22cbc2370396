"""Cycle timer: deadlines on the grid t0 + k T, ros2_control-style skipping, the GIL released.

Assertions are about the grid and the counts, which hold under any machine load; the jitter
numbers are the benchmark's business (bench/kernels.py)."""

from __future__ import annotations

import math
import sys
import threading
import time

import pytest

from services.kernels.timer import CycleTimer


def passed(t: CycleTimer, when: float, first: int) -> int:
    """How many deadlines t0 + j T, j >= first, lie before the instant ``when``."""
    return max(0, math.ceil((when - t.t0) / t.period_s) - first)


def test_wakes_on_the_grid_never_early() -> None:
    period = 2e-3
    t = CycleTimer(period)
    ks = []
    due = 1  # the index of the next deadline: 1 after the reset
    for i in range(50):
        if i % 10 == 9:
            time.sleep(2.5 * period)  # a stalled caller: at least two deadlines pass
        before = CycleTimer.now()
        k, late, skipped = t.wait()
        now = CycleTimer.now()
        assert now >= t.t0 + k * period - 1e-9  # absolute deadline: never before it
        assert late >= 0
        # every deadline already passed when wait() was called is skipped, none replayed
        # (1 ns of slack for the float seconds)
        assert skipped >= passed(t, before - 1e-9, due), (i, k, due)
        if i % 10 == 9:
            assert skipped >= 2
        ks.append((k, skipped))
        due = k + 1
    # consecutive indices, except where whole periods were skipped (and then exactly those)
    for (k0, _), (k1, s1) in zip(ks, ks[1:], strict=False):
        assert k1 - k0 == 1 + s1
    assert t.skipped == sum(s for _, s in ks[1:]) + ks[0][1]


def test_overrun_skips_whole_periods_and_stays_on_the_grid() -> None:
    period = 0.02
    t = CycleTimer(period)
    k0, _, _ = t.wait()
    time.sleep(5.5 * period)  # the work overran by five and a half periods
    before = CycleTimer.now()
    k1, late, skipped = t.wait()
    after = CycleTimer.now()
    assert skipped >= 5 and k1 - k0 == skipped + 1
    assert t.t0 + k1 * period > before  # the first deadline still ahead when it was called
    assert t.t0 + (k1 - 1) * period <= after  # ... and the one before it had passed
    assert t.overruns >= 1 and t.skipped >= skipped
    assert late >= 0


def test_rate_follows_the_period() -> None:
    period = 5e-3
    t = CycleTimer(period)
    start = t.t0
    for _ in range(40):
        k, _, _ = t.wait()
    elapsed = CycleTimer.now() - start
    assert elapsed >= k * period  # k periods have passed on the monotonic clock
    # (how soon after the deadline it woke is a benchmark, bench/kernels.py, not a test)


def test_spin_mode_and_batch_run() -> None:
    period = 1e-3
    t = CycleTimer(period, spin_s=2e-4)
    time.sleep(3.5 * period)  # deadlines 1..3 pass before the run starts
    before = CycleTimer.now()
    late, skipped = t.run(100)
    assert late.min() >= 0 and len(late) == 100
    # the run's first wait skips the deadlines passed before it (at least 3), and the run's count
    # is the sum over its waits: the grid index after it is 1 + 100 waits + every skipped period
    assert skipped >= passed(t, before - 1e-9, 1) >= 3
    k, _, s_next = t.wait()
    assert k == 1 + 100 + skipped + s_next
    assert t.skipped == skipped + s_next


def gil_released_by(block, max_calls: int) -> int:
    """Calls of ``block`` until another Python thread has run during one (at most ``max_calls``);
    returns how many it took, or 0 if it never ran.

    The switch interval is set far beyond the test, so the interpreter never takes the GIL from
    a running thread: the other thread, each time it wakes from a short sleep, waits for the GIL
    until this one gives it up, which here only ``block`` can do. A count, not a speed: with the
    GIL held in ``block`` it stays 0 however long it runs; released, it moves within a few calls
    (bounded only by a hang)."""
    count = 0
    stop = threading.Event()

    def other() -> None:
        nonlocal count
        while not stop.is_set():
            count += 1
            time.sleep(1e-4)  # gives the GIL back; to run again it needs the main thread's

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e6)
    th = threading.Thread(target=other)
    try:
        th.start()
        c0 = count
        for i in range(1, max_calls + 1):
            block()
            if count != c0:
                return i
        return 0
    finally:
        stop.set()
        th.join()
        sys.setswitchinterval(old)


def test_wait_releases_the_gil() -> None:
    t = CycleTimer(0.01)
    assert gil_released_by(t.wait, max_calls=6000) > 0  # 60 s of waits: only a hang reaches it


def test_a_wait_that_holds_the_gil_is_caught() -> None:
    """The check above can fail: a busy wait in Python (the GIL held) lets the other thread run
    during none of its calls."""

    def busy(period: float = 0.01) -> None:
        end = time.monotonic() + period
        while time.monotonic() < end:
            pass

    assert gil_released_by(busy, max_calls=50) == 0


def test_bad_arguments() -> None:
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            CycleTimer(bad)
    with pytest.raises(ValueError):
        CycleTimer(1e-3, spin_s=-1e-6)
    with pytest.raises(ValueError):
        CycleTimer(1e-3, spin_s=math.nan)
