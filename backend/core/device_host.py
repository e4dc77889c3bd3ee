"""Streaming drivers in processes of their own.

A driver that receives on its own threads (the Hyperion client's event loop, at 1 kHz) would
hold the interpreter lock the control loop needs, however little work each wake-up does:
measured on the served bench, the Hyperion driver alone took the loop's p99 period jitter from
0.1 ms to 1.3-1.8 ms. A backend that asks for isolation therefore runs in a host process; the
core's ``IsolatedDevice`` has the same ``connect``/``drain``/``stop``/``close`` and receives the
samples in batches every few milliseconds, packed as arrays, so a drain costs one small read.

Host messages: ``{"ok"}`` / ``{"error"}`` once after connecting, then batches
``("fbg", seq, device_time, host_time, quality, wavelengths)`` or ``("samples", [Sample, ...])``,
and ``("error", text)`` when the driver raised while draining. The core sends ``"stop"``.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import socket
import time
from collections import deque
from collections.abc import Sequence
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from hardware.clock import WallClock
from hardware.errors import BenchError, DeviceInitError, DeviceIOError
from hardware.registry import DeviceContext, builtin_registry
from hardware.samples import FbgSample, Quality, Sample

log = logging.getLogger(__name__)

BATCH_S = 0.005
# A frame source's message is a whole image (300 kB at 640 x 480): with the default socket
# buffer (~200 kB) the host's send stops half-way until the core has read the first part, and the
# core, woken by the first bytes, waits inside recv() for a process at normal priority to write
# the rest: 0.5-1 ms on the loop thread, 30 times a second. With room for several messages the
# send completes at once and the core's receive never waits.
SOCKET_BUFFER_BYTES = 4 * 1024 * 1024
MAX_PENDING_ERRORS = 16
CONNECT_TIMEOUT_S = 30.0


def _pack(samples: Sequence[Sample]) -> tuple[Any, ...]:
    if samples and all(isinstance(s, FbgSample) for s in samples):
        counts = {s.peak_counts for s in samples}  # type: ignore[attr-defined]
        if len(counts) == 1:
            (shape,) = counts
            width = max(shape) if shape else 0
            lam = np.full((len(samples), len(shape), width), np.nan)
            for i, s in enumerate(samples):
                for c, arr in enumerate(s.wavelengths_nm):  # type: ignore[attr-defined]
                    lam[i, c, : arr.size] = arr
            return (
                "fbg",
                shape,
                np.array([s.seq for s in samples], dtype=np.int64),
                np.array([np.nan if s.device_time_s is None else s.device_time_s for s in samples]),
                np.array([s.host_time_s for s in samples]),
                [s.quality.value for s in samples],
                lam,
            )
    return ("samples", list(samples))


def _unpack(msg: tuple[Any, ...]) -> list[Sample]:
    if msg[0] == "samples":
        return list(msg[1])
    _, shape, seq, dev_t, host_t, quality, lam = msg
    lam.flags.writeable = False
    out: list[Sample] = []
    for i in range(seq.size):
        chans = tuple(lam[i, c, :n] for c, n in enumerate(shape))
        out.append(
            FbgSample(
                seq=int(seq[i]),
                host_time_s=float(host_t[i]),
                device_time_s=None if math.isnan(dev_t[i]) else float(dev_t[i]),
                quality=Quality(quality[i]),
                wavelengths_nm=chans,
            )
        )
    return out


def widen_buffers(conn: Connection) -> None:
    """Room for a few whole messages in the pipe's socket (see SOCKET_BUFFER_BYTES); the
    kernel caps it at net.core.wmem_max / rmem_max, and a refusal leaves the default."""
    try:
        with socket.socket(fileno=os.dup(conn.fileno())) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
    except OSError as exc:
        log.debug("socket buffers left at their default: %s", exc)


def host_main(
    conn: Connection, backend: str, device: str, params_json: str, parent_pid: int
) -> None:
    widen_buffers(conn)
    registry = builtin_registry()
    spec = registry.get(backend)
    dev = None
    try:
        try:
            params = spec.params_model.model_validate_json(params_json)
            dev = registry.create(backend, device, params, DeviceContext(WallClock()))
            dev.connect()
        except Exception as exc:
            conn.send({"error": str(exc)})
            return
        conn.send({"ok": True})
        next_t = time.monotonic()
        while True:
            next_t += BATCH_S
            try:
                samples = dev.drain()
            except BenchError as exc:
                conn.send(("error", exc.message))
                samples = []
            if samples:
                conn.send(_pack(samples))
            wait = next_t - time.monotonic()
            if wait < 0:
                next_t = time.monotonic()
                wait = 0.0
            if conn.poll(wait):
                try:
                    if conn.recv() == "stop":
                        return
                except EOFError:
                    return
            if os.getppid() != parent_pid:
                return
    finally:
        if dev is not None:
            try:
                dev.stop(success=False)
            finally:
                dev.close()
        conn.close()


class IsolatedDevice:
    """A streaming device whose driver runs in a host process."""

    def __init__(self, backend: str, name: str, params_json: str) -> None:
        self.name = name
        self._args = (backend, name, params_json)
        self._proc: BaseProcess | None = None
        self._conn: Connection | None = None
        # driver errors that arrived with samples: raised by the next drains, one each, so
        # that none is lost behind a stream that keeps flowing (beyond the bound, counted)
        self._errors: deque[str] = deque(maxlen=MAX_PENDING_ERRORS)
        self.errors_dropped = 0

    def connect(self) -> None:
        ctx = mp.get_context("spawn")
        here, there = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=host_main, args=(there, *self._args, os.getpid()), name=f"device-{self.name}"
        )
        self._proc.start()
        there.close()
        widen_buffers(here)
        self._conn = here
        if not here.poll(CONNECT_TIMEOUT_S):
            self.close()
            raise DeviceInitError(
                f"the driver's host did not answer within {CONNECT_TIMEOUT_S:.0f} s",
                device=self.name,
            )
        try:
            reply = here.recv()
        except EOFError:
            self.close()
            raise DeviceInitError(
                "the driver's host exited while connecting", device=self.name
            ) from None
        if "error" in reply:
            self.close()
            raise DeviceInitError(str(reply["error"]), device=self.name)

    def drain(self) -> list[Sample]:
        conn = self._conn
        if conn is None:
            return []
        if self._errors:
            raise DeviceIOError(self._errors.popleft(), device=self.name)
        out: list[Sample] = []
        try:
            while conn.poll():
                msg = conn.recv()
                if msg[0] == "error":
                    if len(self._errors) == self._errors.maxlen:
                        self.errors_dropped += 1
                    self._errors.append(str(msg[1]).removeprefix(f"{self.name}: "))
                else:
                    out.extend(_unpack(msg))
        except (EOFError, OSError):
            self._conn = None
            raise DeviceIOError("the driver's host process is gone", device=self.name) from None
        if self._errors and not out:
            raise DeviceIOError(self._errors.popleft(), device=self.name)
        return out

    def stop(self, success: bool = True) -> None:
        """The host makes its driver safe when it stops; a stream has nothing else to stop."""

    def close(self) -> None:
        end_host(self._proc, self._conn, f"the host of {self.name}")
        self._proc = self._conn = None


def end_host(proc: BaseProcess | None, conn: Connection | None, what: str) -> None:
    """Ask a host process to stop, wait for it (terminate it if it will not), close its pipe.
    Shared by the device and the emulator hosts; safe with either already gone."""
    if conn is not None:
        try:
            conn.send("stop")
        except (BrokenPipeError, OSError):
            log.warning("%s was already gone", what)
    if proc is not None:
        proc.join(10.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(5.0)
    if conn is not None:
        conn.close()
