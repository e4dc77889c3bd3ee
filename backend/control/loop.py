"""A loop paced on monotonic deadlines, with its own timing statistics.

Deadlines are ``t0 + k * period``, never "sleep(dt) after the work", so the work's duration does not
accumulate into drift. When a tick runs past the next deadline, that is an overrun: it is counted
and the missed deadlines are skipped rather than run back to back.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hardware.clock import Clock

log = logging.getLogger(__name__)

TIMING_WINDOW_TICKS = 5000


@dataclass(frozen=True, slots=True)
class Percentiles:
    p50: float
    p99: float
    max: float


@dataclass(frozen=True, slots=True)
class TimingStats:
    """Achieved rate and period jitter (|period - nominal|), lateness (start - deadline) and the
    tick's own cost, over the last ``window`` ticks; times in ms."""

    nominal_rate_hz: float
    rate_hz: float
    ticks: int
    overruns: int
    missed_deadlines: int
    window: int
    period_ms: Percentiles
    jitter_ms: Percentiles
    lateness_ms: Percentiles
    cost_ms: Percentiles


class LoopTiming:
    def __init__(self, period_s: float, window: int = TIMING_WINDOW_TICKS) -> None:
        self.period_s = period_s
        self._period = np.zeros(window)
        self._late = np.zeros(window)
        self._cost = np.zeros(window)
        self._n = 0
        self.ticks = 0
        self.overruns = 0
        self.missed_deadlines = 0

    def record(self, period_s: float | None, lateness_s: float, cost_s: float) -> None:
        i = self.ticks % self._cost.size
        self._late[i] = lateness_s
        self._cost[i] = cost_s
        self._period[i] = self.period_s if period_s is None else period_s
        self.ticks += 1
        self._n = min(self._n + 1, self._cost.size)

    def reset(self) -> None:
        self._n = 0
        self.ticks = 0
        self.overruns = 0
        self.missed_deadlines = 0

    def stats(self) -> TimingStats:
        n = self._n

        def pct(a: np.ndarray) -> Percentiles:
            if n == 0:
                return Percentiles(0.0, 0.0, 0.0)
            # order statistics by partition (a quarter of np.percentile's cost, on the loop
            # thread): the sample at rank q (n - 1), rounded down
            v = a[:n] * 1e3
            k50, k99 = (n - 1) // 2, (99 * (n - 1)) // 100
            part = np.partition(v, (k50, k99))
            return Percentiles(float(part[k50]), float(part[k99]), float(v.max()))

        periods = self._period[:n]
        mean_period = float(periods.mean()) if n else 0.0
        return TimingStats(
            nominal_rate_hz=1.0 / self.period_s,
            rate_hz=1.0 / mean_period if mean_period > 0 else 0.0,
            ticks=self.ticks,
            overruns=self.overruns,
            missed_deadlines=self.missed_deadlines,
            window=n,
            period_ms=pct(self._period),
            jitter_ms=pct(np.abs(self._period - self.period_s)),
            lateness_ms=pct(self._late),
            cost_ms=pct(self._cost),
        )


class LoopRunner:
    """Calls ``tick(now)`` at ``rate_hz`` on ``clock`` until ``stop()`` or ``run(until_s=...)``."""

    def __init__(self, clock: Clock, rate_hz: float, tick: Callable[[float], None]) -> None:
        if rate_hz <= 0:
            raise ValueError(f"loop rate must be positive, got {rate_hz}")
        self.clock = clock
        self.period_s = 1.0 / rate_hz
        self._tick = tick
        self.timing = LoopTiming(self.period_s)
        self._running = False
        self.next_deadline_s = math.inf  # while a tick runs: when the next one is due

    def time_left_s(self) -> float:
        """For work inside a tick that may wait for the next one (telemetry): the time until
        the next tick is due, on the loop's clock."""
        return self.next_deadline_s - self.clock.now()

    def stop(self) -> None:
        self._running = False

    def run(self, until_s: float | None = None, realtime_priority: int = 0) -> None:
        """Tick until ``stop()`` or ``until_s``, at SCHED_FIFO ``realtime_priority`` if given
        (the calling thread's scheduling is put back when it returns)."""
        before = _scheduling() if realtime_priority > 0 else None
        if realtime_priority > 0 and not set_realtime_priority(realtime_priority):
            log.warning(
                "SCHED_FIFO priority %d refused: the loop runs at normal priority",
                realtime_priority,
            )
        try:
            self._run(until_s)
        finally:
            self._running = False
            if before is not None:
                _restore_scheduling(before)

    def _run(self, until_s: float | None) -> None:
        clock, period, timing = self.clock, self.period_s, self.timing
        self._running = True
        t0 = clock.now()
        k = 0
        prev_start: float | None = None
        while self._running:
            deadline = t0 + k * period
            if until_s is not None and deadline > until_s + 1e-12:
                break
            clock.sleep_until(deadline)
            start = clock.now()
            self.next_deadline_s = deadline + period
            self._tick(start)
            end = clock.now()
            timing.record(
                None if prev_start is None else start - prev_start, start - deadline, end - start
            )
            prev_start = start
            k += 1
            next_deadline = t0 + k * period
            if end > next_deadline:
                timing.overruns += 1
                skip = math.floor((end - t0) / period) + 1 - k
                timing.missed_deadlines += skip
                k += skip


def _scheduling() -> tuple[int, os.sched_param] | None:
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):
        return None


def _restore_scheduling(before: tuple[int, os.sched_param] | None) -> None:
    """Back to what the thread had: a caller that ran the loop for a while (a test, a
    headless run) must not keep a real-time thread that starves everything else."""
    if before is None:
        return
    policy = before[0] & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, policy, before[1])
    except (AttributeError, PermissionError, OSError):
        log.warning("could not put the thread's scheduling back after the loop")


def set_realtime_priority(priority: int) -> bool:
    """Ask for SCHED_FIFO for the calling thread. Processes it spawns do not inherit it
    (SCHED_RESET_ON_FORK), and neither do the threads it starts afterwards (Linux resets a new
    thread's policy under that flag too): drivers' threads run at normal priority. False, and
    normal scheduling, if refused."""
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except (AttributeError, PermissionError, OSError):
        return False
    return True
