"""Sleep policies and timing statistics (target.clock, target.stats)."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from target.clock import RealTimeClock, VirtualClock, apply_rt_policy
from target.stats import HIST_MAX_US, Histogram, TimingStats


def test_histogram_percentiles_match_numpy_to_one_bin():
    # Reference: numpy.percentile of the same values ("higher" method), to the bin
    # the histogram resolves (1 µs below 256 µs, 10 µs to 2.56 ms, 100 µs beyond).
    rng = np.random.default_rng(1)
    values = np.concatenate([rng.gamma(2.0, 15.0, 20000), rng.uniform(300, 9000, 300)])
    h = Histogram()
    for v in values:
        h.add(float(v))
    for q in (50, 99, 99.9):
        ref = np.percentile(values, q, method="higher")
        width = 1.0 if ref < 256 else 10.0 if ref < 2560 else 100.0
        assert ref <= h.percentile(q) <= ref + width
    assert h.max_us == values.max()
    assert h.count == len(values)
    assert h.percentiles((99.9, 50)) == [h.percentile(99.9), h.percentile(50)]


def test_histogram_overflow_reports_the_exact_maximum():
    h = Histogram()
    for _ in range(98):
        h.add(10.0)
    h.add(HIST_MAX_US + 500.0)
    h.add(HIST_MAX_US * 3.0)
    assert h.percentile(50) == 11.0
    assert h.percentile(99.5) == HIST_MAX_US * 3.0
    h.add(-4.0)  # counted in bin 0
    assert h.count == 101
    assert Histogram().percentile(50) == 0.0


def test_timing_summary_shape():
    st = TimingStats()
    st.add(12.3, 0.4)
    st.add_overruns(2)
    s = st.summary()
    assert set(s) == {"ticks", "overruns", "lateness_us", "tet_us"}
    assert s["ticks"] == 1 and s["overruns"] == 2
    assert set(s["tet_us"]) == {"p50", "p99", "max"}
    assert s["tet_us"]["max"] == 12.3


def test_virtual_tick_stats_equal_zero_lateness():
    """add_tet (virtual clock) reports what add(tet, 0.0) does, status for status."""
    rng = np.random.default_rng(1)
    tets = rng.gamma(2.0, 3.0, 5000)
    full, virtual = TimingStats(), TimingStats()
    for t in tets:
        full.add(float(t), 0.0)
        virtual.add_tet(float(t))
    assert virtual.summary() == full.summary()
    assert virtual.summary()["lateness_us"] == {"p50": 0.0, "p99": 0.0, "max": 0.0}


def test_virtual_clock_advances_one_period_without_waiting():
    clock = VirtualClock(1e-3)
    clock.start()
    t0 = time.perf_counter()
    for _ in range(10000):
        assert clock.wait_next() == (0.0, 0)
    assert time.perf_counter() - t0 < 0.5  # 10 s of virtual time
    assert clock.now_s() == pytest.approx(10.0)


def test_real_time_clock_has_no_drift_and_skips_late_ticks():
    period = 2e-3
    clock = RealTimeClock(period, spin_s=300e-6)
    clock.start()
    lates = []
    for _ in range(100):
        late, skipped = clock.wait_next()
        lates.append(late)
        assert skipped == 0 or len(lates) > 1
    # Absolute deadlines: tick k ends at t0 + k * period, not k * (period + overhead).
    elapsed = time.monotonic() - clock.t0_monotonic_s
    assert elapsed == pytest.approx(clock.tick * period, abs=5e-3)
    # A stall of 5.5 periods: the next wait skips the 5 deadlines already past,
    # counts them, and does not run them in a burst.
    time.sleep(5.5 * period)
    tick_before = clock.tick
    called = time.monotonic()
    late, skipped = clock.wait_next()
    woke = time.monotonic()
    assert skipped >= 5  # more if the machine was busy
    assert clock.tick == tick_before + 1 + skipped
    deadline = clock.t0_monotonic_s + clock.tick * period
    assert called <= deadline <= woke  # the next future deadline, no burst of old ones


def test_rt_policy_reports_instead_of_failing():
    """On a thread of its own: the policy is per thread, and this test process must not
    go on as SCHED_FIFO pinned to one CPU (its later tests would starve each other)."""
    out: dict = {}

    def apply() -> None:
        out["report"] = apply_rt_policy(priority=1, cpus=[0])
        out["policy"] = os.sched_getscheduler(0)
        out["cpus"] = os.sched_getaffinity(0)

    main_policy, main_cpus = os.sched_getscheduler(0), os.sched_getaffinity(0)
    worker = threading.Thread(target=apply)
    worker.start()
    worker.join()
    report = out["report"]
    assert set(report) >= {"sched_fifo", "notes", "cpus"}
    if report["sched_fifo"]:
        assert out["policy"] == os.SCHED_FIFO and report["priority"] == 1
    else:
        assert any("SCHED_FIFO" in n for n in report["notes"])
    if report["cpus"] is not None:
        assert out["cpus"] == {0} == set(report["cpus"])
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == (main_policy, main_cpus)


def test_real_time_clock_primes_only_before_deadlines_it_has_time_for():
    # The prime hook runs between the sleep and the spin when >= prime_margin_s remain:
    # with a 400 us spin nearly always (a loaded VM wakes a sleep late now and then),
    # with a 50 us spin never (the sleep ends at most 50 us before the deadline).
    for spin_s, expect_some in ((400e-6, True), (50e-6, False)):
        clock = RealTimeClock(2e-3, spin_s=spin_s, prime_margin_s=100e-6)
        left_s: list[float] = []
        clock.prime = lambda c=clock, out=left_s: out.append(
            c.t0_monotonic_s + c.tick * c.period_s - time.monotonic()
        )
        clock.start()
        for _ in range(50):
            clock.wait_next()
        if expect_some:
            assert len(left_s) >= 10
            assert sorted(left_s)[len(left_s) // 2] > 50e-6  # primed well before
        else:
            assert left_s == []
