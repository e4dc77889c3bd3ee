"""Session recordings over REST (issue 8): start and stop the recorder, mark events, list the
sessions with their drops, fetch one's summary, download or delete its MCAP file.

The recorder lives in the bench core (``recording_start``, ``recording_stop``,
``recording_status``, ``event``); this router forwards those commands and reads the files the
core wrote under the bench file's ``server.data_dir``/sessions (``backend.api.session_files``).
A session's id is its file name without ``.mcap``. The one being written is described from the
core's live counters, the others from their MCAP summaries; no file outside the sessions
directory is ever read, served or deleted.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, HTTPException, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from backend.api.deps import Runtime, RuntimeDep, core_request
from backend.api.session_files import (
    ID_PATTERN,
    SessionCatalog,
    SessionFile,
    read_events,
    session_id,
)

log = logging.getLogger(__name__)

router = APIRouter(tags=["recordings"])

START_TIMEOUT_S = 5.0  # opens the file, reads and attaches the bench's files
STOP_TIMEOUT_S = 30.0  # the writer drains its queue and writes the summary first
COMMAND_TIMEOUT_S = 2.0
DOWNLOAD_MEDIA_TYPE = "application/octet-stream"

SessionId = Annotated[
    str,
    PathParam(
        pattern=ID_PATTERN,
        description="the session's file name without .mcap",
        examples=["session-20250101-120000"],
    ),
]


# -- bodies --------------------------------------------------------------------------------
class RecordingStart(BaseModel):
    name: str | None = Field(
        None,
        pattern=ID_PATTERN,
        description="the session's id and file name (without .mcap); default "
        "session-YYYYMMDD-HHMMSS. Letters, digits, '.', '_', '-'",
    )
    operator: str = Field("", max_length=200, description="who runs the trial")
    notes: str = Field("", max_length=5000, description="free text stored in the file")


class RecordingStop(BaseModel):
    notes: str = Field("", max_length=5000, description="closing notes, stored in the file")


class EventRequest(BaseModel):
    label: str = Field(
        min_length=1, max_length=200, pattern=r"\S", description="what happened, e.g. puncture"
    )
    note: str = Field("", max_length=2000)


# -- answers -------------------------------------------------------------------------------
class TopicCounts(BaseModel):
    messages: int = Field(description="messages of the topic in the file (written so far)")
    schema_name: str | None = Field(None, description="the channel's schema (finished files)")
    offered: int | None = Field(None, description="samples the recorder was given (live only)")
    sequence_gaps: int | None = Field(
        None, description="samples missing between consecutive sequence numbers"
    )
    backpressure: int | None = Field(
        None, description="samples dropped because the writer had fallen behind"
    )
    errors: int | None = Field(None, description="samples that could not be encoded")


class DropTotals(BaseModel):
    sequence_gaps: int
    backpressure: int
    errors: int


class AttachmentRow(BaseModel):
    name: str = Field(description="role/file name: bench/..., needle/..., calibration/...")
    media_type: str
    size_bytes: int


class EventRow(BaseModel):
    seq: int
    label: str
    note: str
    t_s: float | None = Field(description="from the session's start, s")
    time_epoch_s: float


class RecordingRow(BaseModel):
    id: str
    file: str = Field(description="the MCAP file's name in the sessions directory")
    size_bytes: int
    running: bool = Field(description="being recorded now")
    unfinished: bool = Field(description="no summary section: not recording and never finished")
    problem: str | None = Field(description="what is wrong with an unfinished file, and the fix")
    start_time_epoch_s: float | None
    start_time: str | None = Field(description="the start as ISO 8601, UTC")
    duration_s: float | None
    bench: str | None
    operator: str | None
    notes: str | None
    rerun_of: str | None = Field(
        None, description="the session this one re-ran (`needlebench replay --rerun`)"
    )
    messages: int = Field(description="messages in the file (written so far when running)")
    topics: dict[str, TopicCounts]
    drops: DropTotals | None = Field(
        description="summed over the topics: stored when the session stopped, live while "
        "running; none for a file that never stopped"
    )
    queued: int | None = Field(None, description="samples waiting for the writer (live only)")
    download: str | None = Field(description="URL of the MCAP file (not while recording)")


class RecordingDetail(RecordingRow):
    metadata: dict[str, dict[str, str]] = Field(
        description="the file's metadata records by name: session, drops, session_end, repair"
    )
    attachments: list[AttachmentRow]
    events: list[EventRow] | None = Field(
        description="the operator's marks; None until the session is finished"
    )


class RecordingList(BaseModel):
    sessions_dir: str
    running: str | None = Field(description="the id being recorded, if any")
    recordings: list[RecordingRow] = Field(description="newest first")


class EventMark(BaseModel):
    recording: str
    seq: int
    t: float = Field(description="bench clock time of the mark, s")
    label: str
    recorded: bool


# -- plumbing ------------------------------------------------------------------------------
def sessions_dir(runtime: Runtime) -> Path:
    """Where the core writes sessions: ``data_dir`` is relative to the server's working
    directory, which the core process shares."""
    return runtime.bench.data_path("sessions")


def get_catalog(request: Request, runtime: RuntimeDep) -> SessionCatalog:
    """One catalog per app (its cache outlives a request), made on first use."""
    root = sessions_dir(runtime)
    catalog: SessionCatalog | None = getattr(request.app.state, "recordings", None)
    if catalog is None or catalog.root != root:
        catalog = request.app.state.recordings = SessionCatalog(root)
    return catalog


CatalogDep = Annotated[SessionCatalog, Depends(get_catalog)]


async def _request(
    runtime: Runtime, cmd: str, args: dict[str, Any], timeout_s: float = COMMAND_TIMEOUT_S
) -> dict[str, Any]:
    return await core_request(runtime, cmd, args, timeout_s)


async def _running(runtime: Runtime) -> tuple[str | None, dict[str, Any] | None]:
    """The id of the session the core is recording and its live summary."""
    live = (await _request(runtime, "recording_status", {})).get("recording")
    if not live:
        return None, None
    return session_id(Path(str(live["path"]))), live


def _iso(epoch_s: float | None) -> str | None:
    if epoch_s is None:
        return None
    return datetime.fromtimestamp(epoch_s, UTC).isoformat(timespec="milliseconds")


def _totals(counters: dict[str, dict[str, int]]) -> DropTotals:
    return DropTotals(
        **{k: sum(c.get(k, 0) for c in counters.values()) for k in DropTotals.model_fields}
    )


def _row(s: SessionFile, live: dict[str, Any] | None = None) -> RecordingRow:
    """A session as listed: from the core's counters while it records, else from its file."""
    meta = s.metadata.get("session", {}) if live is None else live["metadata"]
    start = s.start_time_epoch_s if live is None else float(live["start_time_epoch_s"])
    if live is not None:
        counters: dict[str, dict[str, int]] = live["topics"]
        topics = {
            t: TopicCounts(
                messages=c["written"],
                offered=c["offered"],
                **{k: v for k, v in c.items() if k in DropTotals.model_fields},
            )
            for t, c in counters.items()
        }
        drops: DropTotals | None = _totals(counters)
        duration: float | None = float(live["duration_s"])
    else:
        stored = s.drops()
        # a topic the recorder was offered but could not write has counters and no channel
        topics = {
            t: TopicCounts(
                messages=s.message_counts.get(t, 0),
                schema_name=s.schema_names.get(t),
                **{k: v for k, v in stored.get(t, {}).items() if k in DropTotals.model_fields},
            )
            for t in sorted(s.message_counts.keys() | stored.keys())
        }
        drops = _totals(stored) if "drops" in s.metadata else None
        duration = s.duration_s
    return RecordingRow(
        id=s.id,
        file=s.path.name,
        size_bytes=s.size_bytes,
        running=live is not None,
        unfinished=live is None and not s.complete,
        problem=None if live is not None else s.problem,
        start_time_epoch_s=start,
        start_time=_iso(start),
        duration_s=None if duration is None else round(duration, 6),
        bench=meta.get("bench"),
        operator=meta.get("operator"),
        notes=meta.get("notes"),
        rerun_of=meta.get("rerun_of"),
        messages=sum(t.messages for t in topics.values()),
        topics=topics,
        drops=drops,
        queued=None if live is None else int(live["queued"]),
        download=None if live is not None else f"/api/recordings/{s.id}/download",
    )


def _detail(s: SessionFile, live: dict[str, Any] | None = None) -> RecordingDetail:
    events = None if live is not None or not s.complete else read_events(s)
    return RecordingDetail(
        **_row(s, live).model_dump(),
        metadata=s.metadata,
        attachments=[AttachmentRow(**dataclasses.asdict(a)) for a in s.attachments],
        events=None if events is None else [EventRow(**dataclasses.asdict(e)) for e in events],
    )


async def _session(catalog: SessionCatalog, sid: str, writing: bool = False) -> SessionFile:
    s = await asyncio.to_thread(catalog.get, sid, writing)
    if s is None:
        raise HTTPException(404, f"no session {sid!r} in {catalog.root}")
    return s


async def _exists(catalog: SessionCatalog, sid: str) -> None:
    if await asyncio.to_thread(catalog.path_of, sid) is None:
        raise HTTPException(404, f"no session {sid!r} in {catalog.root}")


async def _require_running(runtime: Runtime, catalog: SessionCatalog, sid: str) -> None:
    running, _live = await _running(runtime)
    if running != sid:
        await _exists(catalog, sid)
        now = f"{running!r} is" if running else "nothing is"
        raise HTTPException(409, f"session {sid!r} is not being recorded ({now})")


async def _refuse_running(runtime: Runtime, sid: str, what: str) -> None:
    running, _live = await _running(runtime)
    if running == sid:
        raise HTTPException(409, f"session {sid!r} is being recorded: stop it before {what}")


# -- endpoints -----------------------------------------------------------------------------
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"description": "no such session"}}


@router.post(
    "/api/recordings",
    status_code=201,
    response_model=RecordingRow,
    responses={
        409: {"description": "a recording runs already, or a session of that name exists"},
        422: {"description": "invalid name or metadata"},
    },
)
async def start(
    body: Annotated[
        RecordingStart,
        Body(
            openapi_examples={
                "trial": {
                    "summary": "a trial with its operator and notes (default name)",
                    "value": {"operator": "ana", "notes": "phantom 3, 10 deg sine"},
                },
                "named": {
                    "summary": "a named session",
                    "value": {
                        "name": "insertion-042",
                        "operator": "ana",
                        "notes": "gelatin 10 %, stylet B",
                    },
                },
                "bare": {"summary": "no metadata", "value": {}},
            }
        ),
    ],
    runtime: RuntimeDep,
    catalog: CatalogDep,
    response: Response,
) -> RecordingRow:
    """Start recording every topic of the bus into a new session, with the bench, needle and
    calibration files attached and the metadata given. Answers with the session's ``id``; the
    live counters follow in ``GET /api/recordings`` and in the telemetry's ``recording``."""
    args = body.model_dump(exclude_none=True)
    live = await _request(runtime, "recording_start", args, timeout_s=START_TIMEOUT_S)
    path = Path(str(live["path"]))
    sid = session_id(path)
    if sid is None or path.resolve().parent != catalog.root:
        # the core and this side read the same bench file in the same working directory: this
        # is a bug, and the recording runs (recording_stop over the link still ends it)
        log.error("the core records to %s, outside %s", path, catalog.root)
        raise HTTPException(500, f"recording to {path}, outside {catalog.root}: not served")
    response.headers["Location"] = f"/api/recordings/{sid}"
    return _row(await _session(catalog, sid, writing=True), live)


@router.post(
    "/api/recordings/{recording_id}/stop",
    response_model=RecordingDetail,
    responses={**NOT_FOUND, 409: {"description": "this session is not being recorded"}},
)
async def stop(
    recording_id: SessionId,
    runtime: RuntimeDep,
    catalog: CatalogDep,
    body: Annotated[
        RecordingStop | None,
        Body(
            openapi_examples={
                "notes": {
                    "summary": "with closing notes",
                    "value": {"notes": "punctured at 42 mm; tip reached the target"},
                },
                "bare": {"summary": "no notes", "value": {}},
            }
        ),
    ] = None,
) -> RecordingDetail:
    """Stop the recording: the writer drains its queue, stores the per-topic drop counters and
    the stop time, and closes the file. Answers with the finished session as read back from
    its file."""
    await _require_running(runtime, catalog, recording_id)
    notes = body.notes if body is not None else ""
    await _request(runtime, "recording_stop", {"notes": notes})
    # the core writes the rest of the queue and the summary off its loop: wait for the file
    deadline = time.monotonic() + STOP_TIMEOUT_S
    while (await _request(runtime, "recording_status", {})).get("finishing"):
        if time.monotonic() > deadline:
            raise HTTPException(
                504, f"{recording_id} is still being written after {STOP_TIMEOUT_S:.0f} s"
            )
        await asyncio.sleep(0.05)
    return await asyncio.to_thread(_detail, await _session(catalog, recording_id))


@router.get("/api/recordings", response_model=RecordingList)
async def list_recordings(runtime: RuntimeDep, catalog: CatalogDep) -> RecordingList:
    """Every session in the sessions directory, newest first: duration, size, topics with their
    message counts, drops (stored in the file, live for the running one). An ``unfinished``
    file (a crash or a kill) says how to repair it."""
    running, live = await _running(runtime)
    sessions = await asyncio.to_thread(catalog.scan, running)
    return RecordingList(
        sessions_dir=str(catalog.root),
        running=running,
        recordings=[_row(s, live if s.id == running else None) for s in sessions],
    )


@router.get("/api/recordings/{recording_id}", response_model=RecordingDetail, responses=NOT_FOUND)
async def recording(
    recording_id: SessionId, runtime: RuntimeDep, catalog: CatalogDep
) -> RecordingDetail:
    """One session: what the list gives, its metadata records, the names of its attachments
    and, once finished, the operator's events."""
    running, live = await _running(runtime)
    writing = running == recording_id
    s = await _session(catalog, recording_id, writing)
    return await asyncio.to_thread(_detail, s, live if writing else None)


@router.get(
    "/api/recordings/{recording_id}/download",
    response_class=FileResponse,
    responses={
        200: {"content": {DOWNLOAD_MEDIA_TYPE: {}}, "description": "the MCAP file"},
        **NOT_FOUND,
        409: {"description": "the session is being recorded"},
    },
)
async def download(recording_id: SessionId, runtime: RuntimeDep, catalog: CatalogDep) -> Response:
    """The session's MCAP file, as it is (an unfinished one too: repair it where you like)."""
    await _refuse_running(runtime, recording_id, "downloading it")
    path = await asyncio.to_thread(catalog.path_of, recording_id)
    if path is None:
        raise HTTPException(404, f"no session {recording_id!r} in {catalog.root}")
    return FileResponse(path, media_type=DOWNLOAD_MEDIA_TYPE, filename=path.name)


@router.delete(
    "/api/recordings/{recording_id}",
    status_code=204,
    responses={**NOT_FOUND, 409: {"description": "the session is being recorded"}},
)
async def delete(recording_id: SessionId, runtime: RuntimeDep, catalog: CatalogDep) -> Response:
    """Delete the session's file for good (the console asks first)."""
    await _refuse_running(runtime, recording_id, "deleting it")
    path = await asyncio.to_thread(catalog.path_of, recording_id)
    if path is None:
        raise HTTPException(404, f"no session {recording_id!r} in {catalog.root}")
    try:
        await asyncio.to_thread(path.unlink)
    except FileNotFoundError:
        raise HTTPException(404, f"session {recording_id!r} is gone already") from None
    catalog.forget(recording_id)
    log.info("deleted session %s", path)
    return Response(status_code=204)


@router.post(
    "/api/recordings/{recording_id}/events",
    status_code=201,
    response_model=EventMark,
    responses={
        **NOT_FOUND,
        409: {"description": "this session is not being recorded"},
        422: {"description": "no label, or a label or note too long"},
    },
)
async def mark_event(
    recording_id: SessionId,
    body: Annotated[
        EventRequest,
        Body(
            openapi_examples={
                "puncture": {"summary": "the needle went through", "value": {"label": "puncture"}},
                "target": {
                    "summary": "target reached, with a note",
                    "value": {"label": "target reached", "note": "2 mm short, by the US view"},
                },
            }
        ),
    ],
    runtime: RuntimeDep,
    catalog: CatalogDep,
) -> EventMark:
    """Mark an event on the running session's ``events`` channel, at the bench's time."""
    await _require_running(runtime, catalog, recording_id)
    mark = await _request(runtime, "event", body.model_dump())
    if not mark.get("recorded"):
        raise HTTPException(409, f"session {recording_id!r} stopped before the mark was made")
    return EventMark(recording=recording_id, **mark)
