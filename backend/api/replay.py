"""The replay over REST: where it is, play, pause, seek, rate, loop; and the timeline's series.

A served replay (``needlebench replay FILE``) answers ``/api/replay``; a live bench answers 404
there, saying how to serve one. The series (``/api/replay/series`` for the session being
replayed, ``/api/recordings/{id}/series`` for any finished session, so that a re-run can be
laid over its original) are read on this side, from the file, never through the core: the loop
does not wait for a plot.
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, HTTPException, Query
from pydantic import BaseModel, Field

from backend.api.deps import Runtime, RuntimeDep, core_request
from backend.api.recordings import CatalogDep, SessionId
from backend.recording.reader import SessionReader, SessionReadError

router = APIRouter(tags=["replay"])

READERS_KEPT = 4  # open sessions (their chunk indexes) kept for the timeline
SERIES_KEPT = 64  # series answers kept (a few KB each)
MAX_BINS = 5000


class ReplayEvent(BaseModel):
    t_s: float = Field(description="seconds from the session's start")
    label: str
    note: str


class ReplayStatus(BaseModel):
    file: str
    start_s: float = Field(description="the session's first tick, bench clock of the recording")
    end_s: float
    duration_s: float
    position_s: float = Field(description="seconds from the session's start")
    playing: bool
    at_end: bool
    rate: float | Literal["max"] = Field(description="x real time, or as fast as possible")
    achieved_rate: float = Field(description="the rate the pipeline kept up over the last second")
    loop: bool
    ticks: int = Field(description="loop ticks replayed since the start or the last seek")
    refused_commands: list[str] = Field(description="recorded commands this bench refused")
    seeking: bool = Field(False, description="a seek is queued: the position is the old one")
    events: list[ReplayEvent] = []


class SeekRequest(BaseModel):
    t_s: float | None = Field(None, ge=0, description="seconds from the session's start")
    event: str | int | None = Field(None, description="an event's label, or its index")


class RateRequest(BaseModel):
    rate: float | Literal["max"] = Field(description="0.1 and up (x real time), or 'max'")


class LoopRequest(BaseModel):
    loop: bool


class SeriesOut(BaseModel):
    """A field over time: binned (min, max, last per bin) or at full rate."""

    session: str
    topic: str
    field: str
    start_epoch_s: float = Field(description="the session's start: lines up two sessions")
    start_s: float = Field(description="window start, seconds from the session's start")
    end_s: float
    bin_width_s: float
    full_rate: bool
    samples: int
    t_s: list[float] = Field(description="bin starts (or sample times), from the session's start")
    min: list[float]
    max: list[float]
    last: list[float]


def _not_a_replay(runtime: Runtime) -> Path:
    if runtime.settings.replay is None:
        raise HTTPException(
            404, "this server is not replaying a session: serve one with `needlebench replay FILE`"
        )
    return runtime.settings.replay


async def _command(runtime: Runtime, cmd: str, args: dict[str, Any] | None = None) -> Any:
    _not_a_replay(runtime)
    return await core_request(runtime, cmd, args or {})


@router.get("/api/replay", response_model=ReplayStatus)
async def status(runtime: RuntimeDep) -> Any:
    """The replay's position, rate and state, with the session's event marks."""
    return await _command(runtime, "replay_status")


@router.post("/api/replay/play", response_model=ReplayStatus)
async def play(runtime: RuntimeDep) -> Any:
    """Play on (from the start again when at the end)."""
    return await _command(runtime, "replay_play")


@router.post("/api/replay/pause", response_model=ReplayStatus)
async def pause(runtime: RuntimeDep) -> Any:
    """Hold the session where it is; the console keeps answering."""
    return await _command(runtime, "replay_pause")


@router.post("/api/replay/seek", response_model=ReplayStatus)
async def seek(
    runtime: RuntimeDep,
    body: Annotated[
        SeekRequest,
        Body(
            openapi_examples={
                "time": {"summary": "to 12.5 s", "value": {"t_s": 12.5}},
                "event": {"summary": "to the first 'puncture'", "value": {"event": "puncture"}},
                "index": {"summary": "to the third event", "value": {"event": 2}},
            }
        ),
    ],
) -> Any:
    """Restart at a time or an event: every view shows the latest sample of each topic there,
    and the controller is put through the session's commands up to it."""
    args = body.model_dump(exclude_none=True)
    if len(args) != 1:
        raise HTTPException(422, "give one of 't_s' (seconds) or 'event' (label or index)")
    return await _command(runtime, "replay_seek", args)


@router.post("/api/replay/rate", response_model=ReplayStatus)
async def rate(
    runtime: RuntimeDep,
    body: Annotated[
        RateRequest,
        Body(
            openapi_examples={
                "slow": {"summary": "a tenth of real time", "value": {"rate": 0.1}},
                "fast": {"summary": "ten times real time", "value": {"rate": 10}},
                "max": {"summary": "as fast as the pipeline goes", "value": {"rate": "max"}},
            }
        ),
    ],
) -> Any:
    """How fast the session plays."""
    return await _command(runtime, "replay_rate", {"rate": body.rate})


@router.post("/api/replay/loop", response_model=ReplayStatus)
async def set_loop(
    runtime: RuntimeDep,
    body: Annotated[
        LoopRequest, Body(openapi_examples={"on": {"summary": "loop", "value": {"loop": True}}})
    ],
) -> Any:
    """At the end, start again."""
    return await _command(runtime, "replay_loop", {"loop": body.loop})


# -- series --------------------------------------------------------------------------------
class _Readers:
    """The last few sessions opened for series (opening reads the chunk index), and the last
    series answered: a whole hour's series reads every chunk of the topic (seconds), and the
    console asks for the same one again at every zoom reset and field change."""

    def __init__(self) -> None:
        self._open: OrderedDict[tuple[Path, int, int], SessionReader] = OrderedDict()
        self._answers: OrderedDict[tuple[Any, ...], SeriesOut] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def key(path: Path) -> tuple[Path, int, int]:
        st = path.stat()  # a file that changes (repaired, re-written) is another file
        return (path.resolve(), st.st_size, st.st_mtime_ns)

    def get(self, key: tuple[Path, int, int]) -> SessionReader:
        with self._lock:
            reader = self._open.get(key)
            if reader is not None:
                self._open.move_to_end(key)
                return reader
        reader = SessionReader(key[0])
        with self._lock:
            self._open[key] = reader
            while len(self._open) > READERS_KEPT:
                _key, old = self._open.popitem(last=False)
                old.close()
        return reader

    def answer(self, key: tuple[Any, ...]) -> SeriesOut | None:
        with self._lock:
            got = self._answers.get(key)
            if got is not None:
                self._answers.move_to_end(key)
            return got

    def keep(self, key: tuple[Any, ...], out: SeriesOut) -> None:
        with self._lock:
            self._answers[key] = out
            while len(self._answers) > SERIES_KEPT:
                self._answers.popitem(last=False)


_readers = _Readers()


def _series(path: Path, topic: str, field: str, start: float | None, end: float | None,
            bins: int) -> SeriesOut:  # fmt: skip
    try:
        file_key = _readers.key(path)
        asked = (file_key, topic, field, start, end, bins)
        kept = _readers.answer(asked)
        if kept is not None:
            return kept
        reader = _readers.get(file_key)
        t0 = reader.start_s
        s = reader.series(
            topic,
            field,
            None if start is None else t0 + start,
            None if end is None else t0 + end,
            bins,
        )
    except FileNotFoundError:
        raise HTTPException(404, f"{path.name}: no such session") from None
    except SessionReadError as exc:
        raise HTTPException(409, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None

    def rel(values: Any) -> list[float]:
        return [round(float(v) - t0, 6) for v in values]

    def plain(values: Any) -> list[float]:
        return [float(v) if math.isfinite(v) else 0.0 for v in values]

    out = SeriesOut(
        session=path.name,
        topic=topic,
        field=field,
        start_epoch_s=reader.start_epoch_s,
        start_s=s.start_s - t0,
        end_s=s.end_s - t0,
        bin_width_s=s.bin_width_s,
        full_rate=s.full_rate,
        samples=s.samples,
        t_s=rel(s.t_s),
        min=plain(s.min),
        max=plain(s.max),
        last=plain(s.last),
    )
    _readers.keep(asked, out)
    return out


TopicQ = Annotated[str, Query(description="e.g. controller, devices/em, estimates/em_angle")]
FieldQ = Annotated[
    str, Query(description="a numeric field, dotted: measured_deg, tools.0.position_mm.2")
]
StartQ = Annotated[float | None, Query(ge=0, description="window start, s from the start")]
EndQ = Annotated[float | None, Query(gt=0, description="window end, s from the start")]
BinsQ = Annotated[int, Query(ge=1, le=MAX_BINS, description="bins across the window")]


@router.get("/api/replay/series", response_model=SeriesOut)
async def replay_series(
    runtime: RuntimeDep,
    topic: TopicQ,
    field: FieldQ,
    start_s: StartQ = None,
    end_s: EndQ = None,
    bins: BinsQ = 1000,
) -> SeriesOut:
    """A field of the session being replayed, the whole session or a window: min/max per bin,
    full rate when the window is short enough."""
    path = _not_a_replay(runtime)
    return await asyncio.to_thread(_series, path, topic, field, start_s, end_s, bins)


@router.get("/api/recordings/{recording_id}/series", response_model=SeriesOut)
async def recording_series(
    recording_id: SessionId,
    catalog: CatalogDep,
    topic: TopicQ,
    field: FieldQ,
    start_s: StartQ = None,
    end_s: EndQ = None,
    bins: BinsQ = 1000,
) -> SeriesOut:
    """The same of a finished recording (an original and its re-run, side by side)."""
    path = catalog.path_of(recording_id)
    if path is None:
        raise HTTPException(404, f"no recording {recording_id!r}")
    return await asyncio.to_thread(_series, path, topic, field, start_s, end_s, bins)
