"""The absolute schedule, the interruptible wait and the jitter statistics."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from mocapstream.replay.pacing import HIST_US, JitterStats, Schedule, wait_until


def test_deadlines_come_from_the_start_not_the_previous_frame():
    s = Schedule(240.0, 1.0, t0_ns=1_000)
    assert s.deadline_ns(0) == 1_000
    assert s.deadline_ns(240) == 1_000 + 1_000_000_000
    # a day at 240 Hz: still exact to the nanosecond (no accumulated rounding)
    n = 240 * 86_400
    assert s.deadline_ns(n) == 1_000 + 86_400 * 1_000_000_000
    assert s.offset_s(120) == pytest.approx(0.5)


def test_speed_scales_the_period():
    s = Schedule(60.0, 2.0, t0_ns=0)
    assert s.deadline_ns(120) == 1_000_000_000
    with pytest.raises(ValueError):
        Schedule(0, 1.0)
    with pytest.raises(ValueError):
        Schedule(60, 0)


def test_wait_until_never_returns_early():
    for k in range(5):
        due = time.perf_counter_ns() + 300_000 * (k + 1)
        assert wait_until(due) >= due


def test_wait_until_is_interrupted_by_stop():
    stop = threading.Event()
    threading.Timer(0.05, stop.set).start()
    due = time.perf_counter_ns() + 60_000_000_000
    reached = wait_until(due, stop)
    assert stop.is_set() and reached < due


def test_jitter_percentiles_and_drift():
    j = JitterStats()
    assert j.as_dict()["p99_us"] is None
    values_us = np.arange(1, 101)  # 1..100 us
    for v in values_us:
        j.add(int(v) * 1000 + 500)
    d = j.as_dict()
    assert d["count"] == 100
    assert d["p50_us"] == 50.0
    assert d["p99_us"] == 99.0
    assert d["max_us"] == 100.5
    assert d["drift_us"] == 100.5  # the last frame's lateness
    j.add(-5)  # early counts as on time
    assert j.hist[0] == 1


def test_jitter_beyond_the_histogram_keeps_an_exact_max():
    j = JitterStats()
    j.add(10 * HIST_US * 1000)
    d = j.as_dict()
    assert d["max_us"] == 10 * HIST_US
    assert d["p50_us"] == HIST_US - 1


def test_trend_is_zero_for_steady_lateness_and_the_overshoot_for_a_growing_one():
    steady, growing = JitterStats(), JitterStats()
    for i in range(100):
        steady.add(50_000 + (i % 3) * 1000)
        growing.add(50_000 + i * 80_000)  # 80 us more every frame: a sleep-after-send loop
    assert abs(steady.trend_ns_per_frame()) < 100
    assert growing.trend_ns_per_frame() == pytest.approx(80_000)
