"""WebSocket ``/ws/telemetry``: controller, devices, drives and loop timing at 30 Hz.

Each client gets the latest snapshot when a new one has arrived, never a backlog: a slow client
sees fewer snapshots (the ``seq`` field shows the gaps) and cannot hold up the others or the core.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from backend.api.deps import Runtime

router = APIRouter()

SEND_HZ = 30.0
FIELDS = (
    "seq",
    "t",
    "controller",
    "devices",
    "axes",
    "truth",
    "timing",
    "shapes",
    "angles",
    "recording",
    "replay",
    "run",
)


@router.websocket("/ws/telemetry")
async def telemetry(ws: WebSocket) -> None:
    await ws.accept()
    runtime: Runtime | None = getattr(ws.app.state, "runtime", None)
    if runtime is None:
        await ws.close(code=1013, reason="the bench is starting or stopping")
        return
    last_seq: int | None = None
    period_s = 1.0 / SEND_HZ
    next_s = time.monotonic()
    with contextlib.suppress(WebSocketDisconnect, ConnectionError, RuntimeError):
        while True:
            msg = runtime.mirror.message(FIELDS)
            if msg is not None and msg[0] != last_seq:
                last_seq = msg[0]
                await ws.send_text(msg[1])
            # paced on deadlines (a fixed sleep after the send loses its time every period);
            # behind (a slow client, a busy machine), it skips rather than bursts
            next_s = max(next_s + period_s, time.monotonic())
            await asyncio.sleep(next_s - time.monotonic())
