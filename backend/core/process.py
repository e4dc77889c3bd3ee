"""The bench core in its own process.

DESIGN.md: a 500 Hz loop sharing an interpreter with one busy Python thread shows ~2 ms p99
jitter (the GIL switch interval), in a process of its own ~0.01-0.5 ms. So the core (clock,
drivers, bus, estimators, controller) runs here, on the main thread, alone; the web process
reaches it only through ``backend.core.ipc``. Commands are polled between ticks without
blocking, telemetry is published without waiting, and the core watches its parent: if the web
process dies, the core makes the drives safe and exits rather than run unattended.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import zmq

from backend.config import ConfigError, load_bench
from backend.control.loop import set_realtime_priority
from backend.core.bench import BenchCore, CommandError
from backend.core.ipc import TELEMETRY_HWM, Endpoints, decode, encode
from hardware.clock import WallClock
from hardware.errors import BenchError

log = logging.getLogger("needlebench.core")

MAX_COMMANDS_PER_TICK = 16
OVERLAY_HZ = 5.0  # ultrasound overlay frames to the web side
SWITCH_INTERVAL_S = 0.0005
DRIVER_THREAD_PRIORITY_BELOW_LOOP = 5
PARENT_CHECK_TICKS = 50
# A telemetry snapshot costs 0.4-1 ms on the loop thread. When the tick has already used more
# of its period than that leaves, the snapshot waits for the next tick rather than push this one
# past its deadline; it waits at most a few ticks, so the web side never goes without.
SNAPSHOT_BUDGET_S = 0.0009
MAX_SNAPSHOT_WAIT_TICKS = 3


class CoreServer:
    """Binds the core's sockets and hooks them into the loop."""

    def __init__(self, core: BenchCore, endpoints: Endpoints, parent_pid: int | None) -> None:
        self.core = core
        self.parent_pid = parent_pid
        self._ctx = zmq.Context()
        self._router = self._ctx.socket(zmq.ROUTER)
        self._router.setsockopt(zmq.LINGER, 0)
        self._router.bind(endpoints.commands)
        self._pub = self._ctx.socket(zmq.PUB)
        self._pub.setsockopt(zmq.SNDHWM, TELEMETRY_HWM)
        self._pub.setsockopt(zmq.LINGER, 0)
        self._pub.bind(endpoints.telemetry)
        rate = core.bench.file.controller.rate_hz
        self._every = max(1, round(rate / core.bench.file.controller.telemetry_hz))
        self._overlay_every = max(1, round(rate / OVERLAY_HZ))
        self._overlay_seqs: dict[str, int] = {}
        self._ticks = 0
        self.telemetry_seq = 0
        self.telemetry_dropped = 0
        self.telemetry_deferred = 0  # snapshots moved to a later tick for the deadline's sake
        self._snapshot_waited = 0
        self._snapshot_due = False
        core.before_tick.append(self._poll_commands)
        core.after_tick.append(self._after_tick)

    def close(self) -> None:
        self._router.close(0)
        self._pub.close(0)
        self._ctx.term()

    def _poll_commands(self, now: float) -> None:
        # asking the socket is a tenth of the cost of a receive that raises zmq.Again, and most
        # ticks have no command
        if not int(self._router.getsockopt(zmq.EVENTS)) & zmq.POLLIN:
            return
        for _ in range(MAX_COMMANDS_PER_TICK):
            try:
                frames = self._router.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            if len(frames) != 3:
                log.warning("dropping a malformed command message (%d frames)", len(frames))
                continue
            ident, req_id, body = frames
            reply = self._handle(body)
            self._router.send_multipart([ident, req_id, encode(reply)], zmq.NOBLOCK)

    def _handle(self, body: bytes) -> dict[str, Any]:
        try:
            msg = decode(body)
            cmd = msg["cmd"]
            args = msg.get("args") or {}
            if not isinstance(cmd, str) or not isinstance(args, dict):
                raise TypeError("cmd must be a string and args an object")
        except (ValueError, KeyError, TypeError) as exc:
            return {"ok": False, "status": 400, "error": f"malformed command: {exc}"}
        try:
            if cmd == "ping":
                return {"ok": True, "result": {"pid": os.getpid(), "t": self.core.clock.now()}}
            if cmd == "shutdown":
                self.core.stop()
                return {"ok": True, "result": {"stopping": True}}
            if cmd == "snapshot":
                return {"ok": True, "result": self._snapshot(self.core.clock.now())}
            return {"ok": True, "result": self.core.command(cmd, args)}
        except CommandError as exc:
            return {"ok": False, "status": exc.status, "error": str(exc)}
        except Exception as exc:  # a bug in a command must not take the loop down
            log.exception("command %r failed", cmd)
            return {"ok": False, "status": 500, "error": f"{cmd} failed: {exc!r}"}

    def _snapshot(self, now: float) -> dict[str, Any]:
        snap = self.core.snapshot(now)
        snap["seq"] = self.telemetry_seq
        snap["core"] = {
            "pid": os.getpid(),
            "telemetry_dropped": self.telemetry_dropped,
            "telemetry_deferred": self.telemetry_deferred,
        }
        return snap

    def _send_overlays(self) -> None:
        """Each ultrasound estimator's newest annotated frame (JPEG, encoded off the loop
        thread by the estimator), when there is a new one: ``[b"overlay", name, jpeg]``."""
        for name, est in self.core.angle_estimators.items():
            latest = getattr(est, "overlay_jpeg", None)
            got = latest() if latest is not None else None
            if got is None or self._overlay_seqs.get(name) == got[0]:
                continue
            self._overlay_seqs[name] = got[0]
            with contextlib.suppress(zmq.Again):
                self._pub.send_multipart([b"overlay", name.encode(), got[1]], zmq.NOBLOCK)

    def _snapshot_may_run(self) -> bool:
        if (
            self._snapshot_waited < MAX_SNAPSHOT_WAIT_TICKS
            and self.core.loop.time_left_s() < SNAPSHOT_BUDGET_S
        ):
            self._snapshot_waited += 1
            self.telemetry_deferred += 1
            return False
        self._snapshot_waited = 0
        return True

    def _after_tick(self, now: float) -> None:
        self._ticks += 1
        if self._ticks % self._every == 0:
            self._snapshot_due = True
        if self._snapshot_due and self._snapshot_may_run():
            self._snapshot_due = False
            self.telemetry_seq += 1
            try:
                self._pub.send_multipart([b"telemetry", encode(self._snapshot(now))], zmq.NOBLOCK)
            except zmq.Again:
                self.telemetry_dropped += 1
        if self._ticks % self._overlay_every == 0:
            self._send_overlays()
        if (
            self.parent_pid is not None
            and self._ticks % PARENT_CHECK_TICKS == 0
            and os.getppid() != self.parent_pid
        ):
            log.error("the web process is gone; making the drives safe and stopping")
            self.core.stop()


def core_main(
    bench_path: str,
    endpoints: Endpoints,
    ready: Connection,
    parent_pid: int,
    log_level: int = logging.INFO,
    installers: Sequence[Callable[[BenchCore], None]] = (),
    build: Callable[[str], BenchCore] | None = None,
) -> None:
    """Entry point of the core process. ``installers`` add what the layers above the core run
    inside the loop's process (experiments): each is called with the connected core. ``build``
    makes the core from the bench file's path instead of a live bench on the wall clock (a
    replay: its own registry, clock and loop)."""
    logging.basicConfig(level=log_level, format="%(asctime)s core %(levelname)s %(message)s")
    # canopen narrates every SDO transfer and NMT command at INFO
    logging.getLogger("canopen").setLevel(max(log_level, logging.WARNING))
    # Driver and emulator threads share this interpreter with the loop. A thread that wants the
    # interpreter lock waits up to the switch interval for the holder to let go: 5 ms by default,
    # a few control periods. 0.5 ms bounds what the loop can lose to them to a quarter period.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    core: BenchCore | None = None
    server: CoreServer | None = None
    try:
        try:
            core = build(bench_path) if build is not None else _live_core(bench_path)
            core.connect()
            for install in installers:
                install(core)
            server = CoreServer(core, endpoints, parent_pid)
        except (ConfigError, BenchError, zmq.ZMQError, ValueError) as exc:
            ready.send({"ok": False, "error": str(exc)})
            return
        stop_core = core.stop

        def on_signal(signum: int, _frame: Any) -> None:
            log.info("signal %d: stopping", signum)
            stop_core()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        ready.send({"ok": True, "pid": os.getpid()})
        core.run()
    finally:
        if core is not None:
            core.close()
        if server is not None:
            server.close()
        ready.close()


def _live_core(bench_path: str) -> BenchCore:
    bench = load_bench(bench_path)
    # Driver threads hold the interpreter lock for short spells; if a busy process (the shape
    # solver, the web side) kept them off the CPU while they held it, the loop would wait on
    # them. Real-time priority below the loop's, inherited by every thread the drivers start
    # from here on, keeps them running; spawned processes reset to normal.
    prio = bench.file.controller.realtime_priority
    if prio > 1:
        set_realtime_priority(max(1, prio - DRIVER_THREAD_PRIORITY_BELOW_LOOP))
    return BenchCore(bench, WallClock())
