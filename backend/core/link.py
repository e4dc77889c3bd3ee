"""The web side of the core boundary: start the core process, talk to it, mirror its telemetry.

``CoreProcess`` spawns the core and waits until it has connected its devices (or reports why it
could not). ``CoreLink`` sends commands and receives telemetry on the web process's asyncio loop;
``TelemetryMirror`` keeps the latest snapshot and a bounded history for the plots, counts the
snapshots lost on the way (sequence gaps) and can be read from other threads (viser's).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import multiprocessing as mp
import os
import shutil
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

import numpy as np
import zmq
import zmq.asyncio

from backend.core.bench import BenchCore
from backend.core.ipc import Endpoints, decode, encode
from backend.core.process import core_main
from backend.twin.fbg_needle import FbgNeedleTruth

log = logging.getLogger(__name__)

HISTORY_S = 30.0
FBG_TRUTH_PERIOD_S = 0.1


class CoreStartError(RuntimeError):
    """The core process could not build or connect the bench."""


class CoreUnavailableError(RuntimeError):
    """The core did not answer (it is starting, stopping or gone)."""


class CoreRefusedError(Exception):
    """The core refused a command; ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int) -> None:
        self.status = status
        super().__init__(message)


class CoreProcess:
    def __init__(
        self,
        bench_path: Path,
        log_level: int = logging.INFO,
        installers: Sequence[Callable[[BenchCore], None]] = (),
        build: Callable[[str], BenchCore] | None = None,
    ) -> None:
        self.bench_path = bench_path
        self.installers = tuple(installers)
        self.build = build  # builds the core from the bench file (default: a live bench)
        self.log_level = log_level
        self._dir: Path | None = None
        self._proc: BaseProcess | None = None
        self.endpoints: Endpoints | None = None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def is_alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self, timeout_s: float = 60.0) -> Endpoints:
        self._dir = Path(tempfile.mkdtemp(prefix="needlebench-"))  # mode 0700: ours only
        self.endpoints = Endpoints.in_dir(self._dir)
        ctx = mp.get_context("spawn")
        recv, send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=core_main,
            args=(
                str(self.bench_path),
                self.endpoints,
                send,
                os.getpid(),
                self.log_level,
                self.installers,
                self.build,
            ),
            name="needlebench-core",
        )
        self._proc.start()
        send.close()
        try:
            if not recv.poll(timeout_s):
                raise CoreStartError(
                    f"the bench core did not report ready within {timeout_s:.0f} s"
                )
            try:
                status = recv.recv()
            except EOFError:
                raise CoreStartError(
                    f"the bench core exited during start-up (exit code {self._proc.exitcode})"
                ) from None
        except CoreStartError:
            self.stop()
            raise
        finally:
            recv.close()
        if not status.get("ok"):
            self.stop()
            raise CoreStartError(status.get("error", "the bench core failed to start"))
        return self.endpoints

    def stop(self, timeout_s: float = 5.0) -> None:
        """Wait for the core to exit (after a shutdown command), then insist."""
        proc = self._proc
        if proc is not None:
            proc.join(timeout_s)
            if proc.is_alive():
                log.warning("bench core still running after %.0f s: terminating it", timeout_s)
                proc.terminate()
                proc.join(timeout_s)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout_s)
            proc.close()
            self._proc = None
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None


class TelemetryMirror:
    """Latest snapshot, plot history, and counts; safe to read from any thread."""

    def __init__(
        self, history_s: float = HISTORY_S, fbg_truth: FbgNeedleTruth | None = None
    ) -> None:
        self._lock = threading.Lock()
        # the twin's FBG needle is a function of time alone: its true shape for the view is
        # computed here, on the web side, not in the control loop
        self._fbg_truth = fbg_truth
        self._fbg_truth_cache: tuple[float, list[list[float]]] | None = None
        self.history_s = history_s
        self.latest: dict[str, Any] | None = None
        self.received_at: float | None = None  # time.monotonic() of the latest snapshot
        self.count = 0
        self.drops = 0
        self._last_seq: int | None = None
        # (t, reference, measured, true) per snapshot, for the plots
        self._history: deque[tuple[float, float | None, float | None, float | None]] = deque()
        self._tip_trail: deque[tuple[float, float, float]] = deque(maxlen=600)
        self._encoded: tuple[int | None, str] | None = None
        # estimator -> (time.monotonic() received, JPEG): the ultrasound overlay frames
        self._overlays: dict[str, tuple[float, bytes]] = {}

    def update_overlay(self, name: str, jpeg: bytes) -> None:
        with self._lock:
            self._overlays[name] = (time.monotonic(), jpeg)

    def overlay(self, name: str) -> tuple[float, bytes] | None:
        """The newest overlay frame of an estimator: (age in s, JPEG bytes), or None."""
        with self._lock:
            got = self._overlays.get(name)
        return None if got is None else (time.monotonic() - got[0], got[1])

    def overlay_names(self) -> list[str]:
        with self._lock:
            return sorted(self._overlays)

    def update(self, snap: dict[str, Any]) -> None:
        if self._fbg_truth is not None and snap.get("truth") is not None:
            t = float(snap.get("t", 0.0))
            cached = self._fbg_truth_cache
            if cached is None or abs(t - cached[0]) >= FBG_TRUTH_PERIOD_S:
                full = self._fbg_truth.shape_mm(t)
                pts = np.concatenate([full[:-1:3], full[-1:]])  # every 3 mm, and the tip
                cached = self._fbg_truth_cache = (t, pts.round(4).tolist())
            snap["truth"]["fbg_points_mm"] = cached[1]
        with self._lock:
            seq = snap.get("seq")
            if isinstance(seq, int):
                if self._last_seq is not None and seq > self._last_seq + 1:
                    self.drops += seq - self._last_seq - 1
                self._last_seq = seq
            self.latest = snap
            self.received_at = time.monotonic()
            self.count += 1
            ctl = snap.get("controller") or {}
            truth = snap.get("truth") or {}
            t = float(snap.get("t", 0.0))
            self._history.append(
                (t, ctl.get("reference_deg"), ctl.get("measured_deg"), truth.get("bend_deg"))
            )
            while self._history and self._history[0][0] < t - self.history_s:
                self._history.popleft()
            needle = snap.get("needle")
            if needle and needle.get("points_mm"):
                tip = needle["points_mm"][-1]
                self._tip_trail.append((tip[0], tip[1], tip[2]))

    def message(self, fields: tuple[str, ...]) -> tuple[int | None, str] | None:
        """The latest snapshot's ``fields`` as JSON text, encoded once per snapshot however many
        WebSocket clients send it."""
        with self._lock:
            snap = self.latest
            if snap is None:
                return None
            seq = snap.get("seq")
            if self._encoded is None or self._encoded[0] != seq:
                body: dict[str, Any] = {"type": "telemetry", **{k: snap.get(k) for k in fields}}
                shapes = body.get("shapes")
                if shapes:
                    # the console shows counts and parameters; the points go to viser and /api/shape
                    body["shapes"] = [
                        {k: v for k, v in sh.items() if k not in ("points_mm", "markers_mm")}
                        for sh in shapes
                    ]
                self._encoded = (seq, encode(body).decode())
            return self._encoded

    def age_s(self) -> float | None:
        return None if self.received_at is None else time.monotonic() - self.received_at

    def history(
        self, window_s: float | None = None
    ) -> list[tuple[float, float | None, float | None, float | None]]:
        with self._lock:
            rows = list(self._history)
        if window_s is not None and rows:
            t_end = rows[-1][0]
            rows = [r for r in rows if r[0] >= t_end - window_s]
        return rows

    def tip_trail(self) -> list[tuple[float, float, float]]:
        with self._lock:
            return list(self._tip_trail)


class CoreLink:
    """Commands and telemetry over the core's sockets, on one asyncio loop."""

    def __init__(self, endpoints: Endpoints, mirror: TelemetryMirror) -> None:
        self.endpoints = endpoints
        self.mirror = mirror
        self._ctx = zmq.asyncio.Context()
        self._dealer = self._ctx.socket(zmq.DEALER)
        self._dealer.setsockopt(zmq.LINGER, 0)
        self._sub = self._ctx.socket(zmq.SUB)
        self._sub.setsockopt(zmq.LINGER, 0)
        self._sub.setsockopt(zmq.SUBSCRIBE, b"")
        self._pending: dict[bytes, asyncio.Future[dict[str, Any]]] = {}
        self._ids = itertools.count(1)
        self._tasks: list[asyncio.Task[None]] = []

    async def start(self) -> None:
        self._dealer.connect(self.endpoints.commands)
        self._sub.connect(self.endpoints.telemetry)
        self._tasks = [
            asyncio.create_task(self._replies(), name="core-replies"),
            asyncio.create_task(self._telemetry(), name="core-telemetry"),
        ]

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(CoreUnavailableError("the link to the bench core closed"))
        self._pending.clear()
        self._dealer.close(0)
        self._sub.close(0)
        self._ctx.term()

    async def request(
        self, cmd: str, args: dict[str, Any] | None = None, timeout_s: float = 2.0
    ) -> dict[str, Any]:
        """Send a command; return its result or raise ``CoreRefusedError`` / ``CoreUnavailableError``."""
        req_id = str(next(self._ids)).encode()
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending[req_id] = fut
        try:
            await self._dealer.send_multipart([req_id, encode({"cmd": cmd, "args": args or {}})])
            reply = await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            raise CoreUnavailableError(
                f"the bench core did not answer {cmd!r} within {timeout_s:g} s"
            ) from None
        finally:
            self._pending.pop(req_id, None)
        if not reply.get("ok"):
            raise CoreRefusedError(
                str(reply.get("error", "refused")), int(reply.get("status", 409))
            )
        result: dict[str, Any] = reply.get("result") or {}
        return result

    async def _replies(self) -> None:
        while True:
            frames = await self._dealer.recv_multipart()
            if len(frames) != 2:
                continue
            fut = self._pending.get(frames[0])
            if fut is not None and not fut.done():
                try:
                    fut.set_result(decode(frames[1]))
                except ValueError as exc:
                    fut.set_exception(
                        CoreUnavailableError(f"unreadable reply from the core: {exc}")
                    )

    async def _telemetry(self) -> None:
        while True:
            frames = await self._sub.recv_multipart()
            if len(frames) == 3 and frames[0] == b"overlay":
                self.mirror.update_overlay(frames[1].decode(errors="replace"), frames[2])
                continue
            if len(frames) == 2 and frames[0] == b"telemetry":
                try:
                    self.mirror.update(decode(frames[1]))
                except (ValueError, TypeError, KeyError):
                    log.warning("dropping an unreadable telemetry message")
