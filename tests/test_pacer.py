"""Realtime pacing: absolute deadlines, whole-period skipping after an overrun, both timers."""

from __future__ import annotations

import time

import pytest

from services.core.clock import Pacer


@pytest.mark.parametrize("timer", ["c", "sleep"])
def test_deadlines_are_absolute_and_overruns_skip_whole_periods(timer: str):
    period = 0.002
    p = Pacer(period, timer)
    for _ in range(5):
        p.wait()
    time.sleep(3.5 * period)  # a stalled step: deadlines k+1..k+3 pass
    skipped = p.wait()
    assert skipped >= 3 and p.overruns >= 1
    k_after = p.k
    for _ in range(5):
        p.wait()
    assert p.k >= k_after + 5
    # never early: the k-th wake-up is at or after start + k * period (no drift from relative sleeps)
    assert time.monotonic() >= p.start + p.k * period
    assert min(p.lateness) >= 0
    st = p.stats()
    assert st["skipped"] == p.skipped >= 3 and st["overruns"] == p.overruns
    # the whole run fits in the window: the running maxima equal those of the kept samples
    lat = [x * 1e6 for x in p.lateness]
    assert st["lateness_max_us"] == pytest.approx(max(lat))
    assert st["jitter_max_us"] == pytest.approx(max(abs(b - a) for a, b in zip(lat, lat[1:],
                                                                             strict=False)))


def test_statistics_are_the_percentiles_of_lateness_and_of_its_differences():
    """Lateness T_k = k(k+1)/2 µs for k = 0..100: the period jitter |T_k - T_(k-1)| is k, so
    every percentile is known by hand (numpy's default, linear between order statistics)."""
    p = Pacer(0.01, "sleep")
    for k in range(101):
        p._record(k * (k + 1) / 2 * 1e-6)
    st = p.stats()
    # lateness: 101 sorted samples, the q-th percentile is the one of rank q
    assert st["lateness_p50_us"] == pytest.approx(50 * 51 / 2)
    assert st["lateness_p99_us"] == pytest.approx(99 * 100 / 2)
    assert st["lateness_max_us"] == pytest.approx(100 * 101 / 2)
    # jitter 1..100 µs: rank 0.5 * 99 = 49.5 -> 50.5, rank 0.99 * 99 = 98.01 -> 99.01
    assert st["jitter_p50_us"] == pytest.approx(50.5)
    assert st["jitter_p99_us"] == pytest.approx(99.01)
    assert st["jitter_max_us"] == pytest.approx(100)
    assert st["overruns"] == 0 and st["skipped"] == 0


def test_unknown_timer_is_refused():
    with pytest.raises(ValueError, match="timer"):
        Pacer(0.01, "busy")


def test_statistics_memory_is_bounded_but_maxima_are_whole_run(monkeypatch):
    import services.core.clock as clock

    monkeypatch.setattr(clock, "WINDOW", 5)
    p = Pacer(0.01, "sleep")
    for late in [0.0, 0.009, 0.0] + [0.001] * 20:  # the 9 ms outlier is long out of the window
        p._record(late)
    assert len(p.lateness) == 5
    st = p.stats()
    assert st["lateness_max_us"] == pytest.approx(9000) and st["jitter_max_us"] == pytest.approx(9000)
    assert st["lateness_p99_us"] == pytest.approx(1000)  # the window holds only the recent 1 ms
