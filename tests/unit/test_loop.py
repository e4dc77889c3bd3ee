"""Loop pacing on deadlines and its timing statistics."""

from __future__ import annotations

import numpy as np
import pytest

from backend.control.loop import LoopRunner, LoopTiming
from hardware.clock import SimClock, WallClock


def test_sim_clock_loop_runs_exactly_on_its_deadlines() -> None:
    clock = SimClock()
    seen: list[float] = []
    runner = LoopRunner(clock, 500.0, seen.append)
    runner.run(until_s=1.0)
    assert len(seen) == 501  # t = 0, 0.002, ..., 1.000
    assert seen[1] - seen[0] == pytest.approx(0.002)
    stats = runner.timing.stats()
    assert stats.rate_hz == pytest.approx(500.0)
    assert stats.jitter_ms.max == pytest.approx(0.0, abs=1e-9)
    assert stats.overruns == 0


def test_overruns_are_counted_and_missed_deadlines_skipped() -> None:
    clock = SimClock()
    starts: list[float] = []

    def tick(now: float) -> None:
        starts.append(now)
        if len(starts) == 3:
            clock.advance(0.0075)  # this tick takes 7.5 ms of a 2 ms period

    runner = LoopRunner(clock, 500.0, tick)
    runner.run(until_s=0.02)
    stats = runner.timing.stats()
    assert stats.overruns == 1
    assert stats.missed_deadlines == 3  # deadlines at 6, 8 and 10 ms were skipped
    assert starts[3] == pytest.approx(0.0115 + 0.0005)  # next deadline on the grid: 12 ms
    assert stats.cost_ms.max == pytest.approx(7.5)
    assert stats.period_ms.max == pytest.approx(8.0)
    assert stats.jitter_ms.max == pytest.approx(6.0)


def test_timing_percentiles_and_reset() -> None:
    t = LoopTiming(0.002, window=100)
    for k in range(200):
        t.record(0.002 + (0.001 if k % 100 == 0 else 0.0), 0.0, 0.0001)
    s = t.stats()
    assert s.window == 100
    assert s.ticks == 200
    assert s.jitter_ms.max == pytest.approx(1.0)
    assert s.jitter_ms.p50 == pytest.approx(0.0)
    t.reset()
    assert t.stats().ticks == 0


def test_timing_percentiles_are_order_statistics_of_the_window() -> None:
    t = LoopTiming(0.002, window=100)
    for k in np.random.default_rng(3).permutation(100):
        t.record(0.002, 0.0, (k + 1) * 1e-3)  # costs 1..100 ms in shuffled order
    cost = t.stats().cost_ms
    assert (cost.p50, cost.p99, cost.max) == pytest.approx((50.0, 99.0, 100.0))


def test_wall_clock_loop_keeps_its_rate() -> None:
    clock = WallClock()
    runner = LoopRunner(clock, 200.0, lambda now: None)
    runner.run(until_s=clock.now() + 0.5)
    stats = runner.timing.stats()
    # every period of the half second is either run or counted as missed (skipped, never
    # bunched up): on a loaded machine some are missed, but none goes unaccounted
    assert 95 <= stats.ticks + stats.missed_deadlines <= 101
    assert stats.ticks <= 101
    assert stats.ticks >= 20


def test_rate_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        LoopRunner(SimClock(), 0.0, lambda now: None)
