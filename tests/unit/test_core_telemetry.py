"""The core's telemetry gives way to the control deadline, but never for long."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import zmq

from backend.core.ipc import Endpoints, decode
from backend.core.process import MAX_SNAPSHOT_WAIT_TICKS, SNAPSHOT_BUDGET_S, CoreServer


class FakeLoop:
    def __init__(self) -> None:
        self.left_s = 1.0

    def time_left_s(self) -> float:
        return self.left_s


class FakeCore:
    """What ``CoreServer`` uses of a ``BenchCore``: rates, hook lists, the loop, a snapshot."""

    def __init__(self, rate_hz: float = 500.0, telemetry_hz: float = 100.0) -> None:
        controller = SimpleNamespace(rate_hz=rate_hz, telemetry_hz=telemetry_hz)
        self.bench = SimpleNamespace(file=SimpleNamespace(controller=controller))
        self.before_tick: list[Any] = []
        self.after_tick: list[Any] = []
        self.angle_estimators: dict[str, Any] = {}
        self.loop = FakeLoop()
        self.snapshots = 0

    def snapshot(self, now: float) -> dict[str, Any]:
        self.snapshots += 1
        return {"t": now}


@pytest.fixture
def served(tmp_path: Path) -> Any:
    core = FakeCore()
    endpoints = Endpoints.in_dir(tmp_path)
    server = CoreServer(core, endpoints, parent_pid=None)  # type: ignore[arg-type]
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"telemetry")
    sub.setsockopt(zmq.SUBSCRIBE, b"probe")
    sub.connect(endpoints.telemetry)
    # the subscription has reached the publisher once a probe gets through
    deadline = time.monotonic() + 5.0
    while not sub.poll(10):
        assert time.monotonic() < deadline, "the subscription never reached the publisher"
        server._pub.send_multipart([b"probe", b""])
    while sub.poll(50):
        sub.recv_multipart()  # probes still in flight
    sub.setsockopt(zmq.UNSUBSCRIBE, b"probe")
    yield core, server, sub
    sub.close(0)
    ctx.term()
    server.close()


def received(sub: zmq.Socket) -> list[dict[str, Any]]:
    out = []
    deadline = time.monotonic() + 0.5
    while time.monotonic() < deadline:
        if sub.poll(50):
            _, body = sub.recv_multipart()
            out.append(decode(body))
    return out


def test_a_snapshot_waits_for_a_tick_with_room_and_at_most_a_few(served: Any) -> None:
    core, server, sub = served
    tick = core.after_tick[0]
    # every 5th tick is due (500 / 100 Hz); with room each due tick sends
    for k in range(1, 11):
        tick(k * 0.002)
    assert core.snapshots == 2
    # the 15th is due, but the tick has used its period: the snapshot waits for the next
    core.loop.left_s = SNAPSHOT_BUDGET_S / 2
    for k in range(11, 16):
        tick(k * 0.002)
    assert core.snapshots == 2
    core.loop.left_s = 1.0
    tick(16 * 0.002)
    assert core.snapshots == 3
    # with never any room, it waits MAX_SNAPSHOT_WAIT_TICKS ticks and then goes anyway
    core.loop.left_s = 0.0
    for k in range(17, 21 + MAX_SNAPSHOT_WAIT_TICKS):
        tick(k * 0.002)
    assert core.snapshots == 4
    got = received(sub)
    assert [m["t"] for m in got] == pytest.approx([0.010, 0.020, 0.032, 0.040 + 0.002 * 3])
    assert server.telemetry_deferred == 1 + MAX_SNAPSHOT_WAIT_TICKS
