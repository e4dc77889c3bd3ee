"""Topics: the latest value, a bounded history, and rate and drop counters.

Devices publish their samples here and the estimators, the controller, the recorder and the
telemetry read them. The bus belongs to the bench core's loop thread: publishing is a few list
operations, never a wait, and subscribers are called synchronously, so they must only hand the
sample on (to a bounded queue, say). A gap in a topic's sequence numbers is counted as drops; a
sequence number that goes backwards (a device restarted) is counted as a reset.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

RATE_WINDOW_S = 1.0


class Sequenced(Protocol):
    @property
    def seq(self) -> int: ...

    @property
    def host_time_s(self) -> float: ...


@dataclass(frozen=True, slots=True)
class TopicStats:
    name: str
    count: int
    drops: int
    resets: int
    rate_hz: float
    age_s: float | None  # since the latest sample, None if there was none


class Topic:
    def __init__(self, name: str, history: int = 256) -> None:
        self.name = name
        self.history: deque[Any] = deque(maxlen=history)
        self.latest: Any = None
        self.count = 0
        self.drops = 0
        self.resets = 0
        self._last_seq: int | None = None
        self._times: deque[float] = deque()
        self._first_time: float | None = None
        self._subscribers: list[Callable[[str, Any], None]] = []

    def publish(self, sample: Sequenced) -> None:
        seq = sample.seq
        last = self._last_seq
        if last is not None:
            if seq > last + 1:
                self.drops += seq - last - 1
            elif seq <= last:
                self.resets += 1
        self._last_seq = seq
        self.latest = sample
        self.history.append(sample)
        self.count += 1
        t = sample.host_time_s
        if self._first_time is None:
            self._first_time = t
        times = self._times
        times.append(t)
        while times and times[0] <= t - RATE_WINDOW_S:
            times.popleft()
        for callback in self._subscribers:
            callback(self.name, sample)

    def subscribe(self, callback: Callable[[str, Any], None]) -> None:
        self._subscribers.append(callback)

    def unsubscribe(self, callback: Callable[[str, Any], None]) -> None:
        if callback in self._subscribers:
            self._subscribers.remove(callback)

    def stats(self, now_s: float) -> TopicStats:
        times = self._times
        while times and times[0] <= now_s - RATE_WINDOW_S:
            times.popleft()
        n = len(times)
        if self._first_time is not None and now_s - self._first_time < RATE_WINDOW_S and n >= 2:
            rate = (n - 1) / max(times[-1] - times[0], 1e-9)  # younger than the window
        else:
            rate = n / RATE_WINDOW_S  # a silent device's rate falls to zero as samples age out
        age = None if self.latest is None else max(0.0, now_s - self.latest.host_time_s)
        return TopicStats(self.name, self.count, self.drops, self.resets, rate, age)


class Bus:
    def __init__(self) -> None:
        self._topics: dict[str, Topic] = {}
        self._taps: list[Callable[[str, Any], None]] = []  # every topic, present and future

    def topic(self, name: str, history: int = 256) -> Topic:
        t = self._topics.get(name)
        if t is None:
            t = self._topics[name] = Topic(name, history)
            for tap in self._taps:
                t.subscribe(tap)
        return t

    def publish(self, name: str, sample: Sequenced) -> None:
        self.topic(name).publish(sample)

    def latest(self, name: str) -> Any:
        t = self._topics.get(name)
        return None if t is None else t.latest

    def subscribe(self, name: str, callback: Callable[[str, Any], None]) -> None:
        self.topic(name).subscribe(callback)

    def unsubscribe(self, name: str, callback: Callable[[str, Any], None]) -> None:
        self.topic(name).unsubscribe(callback)

    def tap(self, callback: Callable[[str, Any], None]) -> None:
        """``callback`` on every sample of every topic, those that appear later too (the
        recorder)."""
        self._taps.append(callback)
        for t in self._topics.values():
            t.subscribe(callback)

    def taps(self) -> list[Callable[[str, Any], None]]:
        return list(self._taps)

    def untap(self, callback: Callable[[str, Any], None]) -> None:
        if callback in self._taps:
            self._taps.remove(callback)
        for t in self._topics.values():
            t.unsubscribe(callback)

    def names(self) -> list[str]:
        return list(self._topics)

    def stats(self, now_s: float) -> dict[str, TopicStats]:
        return {name: t.stats(now_s) for name, t in self._topics.items()}
