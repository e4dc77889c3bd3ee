"""Every request the client makes, and the flows of several (run a plan, wait for a run),
written once for the sync and the async client.

A flow is a generator: it yields an ``Instruction`` (an HTTP ``Request``, or a ``Sleep``
between polls) and is sent back the request's decoded JSON, or has the request's
``BenchError`` thrown into it. ``Bench`` drives flows with ``httpx.Client`` and ``time.sleep``,
``AsyncBench`` with ``httpx.AsyncClient`` and ``asyncio.sleep``; neither holds any logic of its
own, so the two cannot drift apart. ``decode`` turns an HTTP answer into JSON or the error
the status code means (shared by both drivers too).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, TypeVar
from urllib.parse import quote, urlencode

import httpx
from pydantic import BaseModel, ValidationError

from backend.plans import PlanReport
from needlebench.errors import (
    MAX_BODY_ECHO,
    BadResponseError,
    BenchError,
    BenchHTTPError,
    ConflictError,
    EngineHaltedError,
    InvalidRequestError,
    NotFoundError,
    PlanRejectedError,
    RunFailedError,
    RunTimeoutError,
    UnauthorizedError,
)
from needlebench.models import (
    BenchStatus,
    CommandResult,
    EngineStatus,
    EventMark,
    QueueItem,
    QueueState,
    RecordingInfo,
    RecordingList,
    RunList,
    RunResult,
    RunStatus,
    RunSummary,
    Shape,
    Submission,
)
from needlebench.plan_input import PlanBody, with_lines

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)

RECORDING_STOP_TIMEOUT_S = 40.0  # the server waits up to 30 s for the writer to finish the file
FAILED_OUTCOMES = ("aborted", "failed")
IDLE_ENGINE = ("idle", "halted")

ProgressCallback = Callable[[RunStatus], object]


@dataclass(frozen=True)
class Request:
    """One HTTP request; ``body`` is JSON (None: no body); ``timeout_s`` None: the client's."""

    method: str
    path: str
    body: Any = None
    timeout_s: float | None = None


@dataclass(frozen=True)
class Sleep:
    seconds: float


Instruction = Request | Sleep
Flow = Generator[Instruction, Any, T]


@dataclass(frozen=True)
class Deadline:
    """``timeout_s`` from now on the monotonic clock; None never passes."""

    timeout_s: float | None
    start_s: float = field(default_factory=time.monotonic)

    def check(self, what: str, run: RunStatus | None = None) -> None:
        """Raise ``RunTimeoutError`` for ``what`` once the deadline has passed."""
        if self.timeout_s is not None and time.monotonic() - self.start_s > self.timeout_s:
            raise RunTimeoutError(what, self.timeout_s, run)


# -- answers -------------------------------------------------------------------------------
def decode(request: Request, response: httpx.Response) -> Any:
    """The JSON of a 2xx answer (None for an empty one), or the error its status means."""
    if response.is_success:
        if response.status_code == 204 or not response.content:
            return None
        try:
            return response.json()
        except ValueError:
            kind = response.headers.get("content-type", "no content type")
            raise BadResponseError(
                request.method, request.path, f"not JSON ({kind}): {_echo(response)}"
            ) from None
    raise http_error(request, response)


def http_error(request: Request, response: httpx.Response) -> BenchHTTPError:
    """The refusal as its exception: the status code, and the server's ``detail`` as sent."""
    method, path, status = request.method, request.path, response.status_code
    detail = _detail(response)
    if status in (401, 403):
        return UnauthorizedError(method, path, status, detail)
    if status == 404:
        return NotFoundError(method, path, status, detail)
    if status == 409:
        return ConflictError(method, path, status, detail)
    if status == 422:
        if isinstance(detail, dict) and isinstance(detail.get("report"), dict):
            try:
                report = PlanReport.model_validate(detail["report"])
            except ValidationError:
                return InvalidRequestError(method, path, status, detail)
            return PlanRejectedError(method, path, status, detail, report)
        return InvalidRequestError(method, path, status, detail)
    return BenchHTTPError(method, path, status, detail)


def _detail(response: httpx.Response) -> Any:
    try:
        data = response.json()
    except ValueError:
        return _echo(response) or response.reason_phrase or "no reason given"
    return data["detail"] if isinstance(data, dict) and "detail" in data else data


def _echo(response: httpx.Response) -> str:
    text = response.text.strip()
    return text if len(text) <= MAX_BODY_ECHO else text[:MAX_BODY_ECHO] + "..."


def parse(model: type[M], data: Any, request: Request) -> M:
    """``data`` as ``model``; an answer that breaks the contract names the fields it broke."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        faults = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(the answer)'}: {e['msg']}"
            for e in exc.errors()[:5]
        )
        more = f" (and {exc.error_count() - 5} more)" if exc.error_count() > 5 else ""
        raise BadResponseError(
            request.method, request.path, f"not a {model.__name__}: {faults}{more}"
        ) from None


def fetch(
    method: str,
    path: str,
    model: type[M],
    body: Any = None,
    timeout_s: float | None = None,
) -> Flow[M]:
    request = Request(method, path, body, timeout_s)
    data = yield request
    return parse(model, data, request)


def _segment(value: str) -> str:
    return quote(value, safe="")


# -- the controller ------------------------------------------------------------------------
def status() -> Flow[BenchStatus]:
    return fetch("GET", "/api/controller", BenchStatus)


def set_reference(spec: dict[str, Any]) -> Flow[CommandResult]:
    return fetch("PUT", "/api/controller/reference", CommandResult, spec)


def controller_command(name: str) -> Flow[CommandResult]:
    return fetch("POST", f"/api/controller/{name}", CommandResult)


def estop() -> Flow[CommandResult]:
    return fetch("POST", "/api/estop", CommandResult)


def shape(estimator: str | None) -> Flow[Shape]:
    query = "" if estimator is None else "?" + urlencode({"estimator": estimator})
    return fetch("GET", f"/api/shape{query}", Shape)


# -- recordings ----------------------------------------------------------------------------
def recording_start(name: str | None, notes: str, operator: str) -> Flow[RecordingInfo]:
    body: dict[str, Any] = {"notes": notes, "operator": operator}
    if name is not None:
        body["name"] = name
    return fetch("POST", "/api/recordings", RecordingInfo, body)


def recording_mark(recording_id: str, label: str, note: str) -> Flow[EventMark]:
    path = f"/api/recordings/{_segment(recording_id)}/events"
    return fetch("POST", path, EventMark, {"label": label, "note": note})


def recording_stop(recording_id: str, notes: str) -> Flow[RecordingInfo]:
    path = f"/api/recordings/{_segment(recording_id)}/stop"
    return fetch("POST", path, RecordingInfo, {"notes": notes}, RECORDING_STOP_TIMEOUT_S)


def recordings() -> Flow[RecordingList]:
    return fetch("GET", "/api/recordings", RecordingList)


# -- plans, the queue, the run engine ------------------------------------------------------
def validate(body: PlanBody) -> Flow[PlanReport]:
    report = yield from fetch("POST", "/api/plans/validate", PlanReport, body.data)
    return with_lines(report, body)


def queue(body: PlanBody) -> Flow[QueueItem]:
    try:
        return (yield from fetch("POST", "/api/queue", QueueItem, {"plan": body.data}))
    except PlanRejectedError as exc:
        raise exc.with_source(body.source, with_lines(exc.report, body)) from None


def queue_state() -> Flow[QueueState]:
    return fetch("GET", "/api/queue", QueueState)


def unqueue(item_id: str) -> Flow[QueueItem]:
    return fetch("DELETE", f"/api/queue/{_segment(item_id)}", QueueItem)


def engine_command(name: str, body: Any = None) -> Flow[EngineStatus]:
    return fetch("POST", f"/api/runs/{name}", EngineStatus, body)


def runs() -> Flow[RunList]:
    return fetch("GET", "/api/runs", RunList)


def run(run_id: str) -> Flow[RunStatus]:
    return fetch("GET", f"/api/runs/{_segment(run_id)}", RunStatus)


def submit(body: PlanBody, deadline: Deadline, poll_s: float, wait: bool) -> Flow[Submission]:
    """Queue the plan and start the engine if it is idle (a run already going on takes ours
    next: the engine runs its queue through). With ``wait``, poll until the engine has started
    our run, so that its id is known; without, look once."""
    before = yield from runs()
    if before.engine.state == "halted":
        raise EngineHaltedError(before.engine.interlock, before.engine.run_id)
    known = {r.id for r in before.runs}
    item = yield from queue(body)
    try:
        yield from engine_command("start")
    except ConflictError as refused:
        engine = (yield from runs()).engine
        if engine.state in IDLE_ENGINE:  # not a run going on: the start itself was refused
            yield from _take_back(item, refused)
            raise refused
        # else a run is active, and ours waits its turn: the engine runs its queue through
    while True:
        listing = yield from runs()
        found = _run_of(item, listing.runs, known)
        if found is not None or not wait:
            return Submission(item=item, run_id=None if found is None else found.id)
        yield from _still_waiting(item, known)
        deadline.check(f"plan {item.name!r} (queue item {item.id}), waiting its turn,")
        yield Sleep(poll_s)


def _take_back(item: QueueItem, refused: BenchError) -> Flow[None]:
    """Leave no plan queued that was not started: it would start by surprise later."""
    try:
        yield from unqueue(item.id)
    except BenchError as exc:
        refused.add_note(f"queue item {item.id} could not be taken off the queue: {exc}")
    else:
        refused.add_note(f"queue item {item.id} was taken off the queue again")


def _still_waiting(item: QueueItem, known: set[str]) -> Flow[None]:
    """Our item is still queued behind a run that goes on; anything else is an error that
    says what became of it."""
    state = yield from queue_state()
    queued = [i.id for i in state.items]
    if item.id not in queued:
        listing = yield from runs()  # it may have started between the two reads
        if _run_of(item, listing.runs, known) is None:
            raise BenchError(
                f"queue item {item.id} ({item.name!r}) left the queue without a run: "
                "someone removed it (DELETE /api/queue/{id})"
            )
        return
    if state.engine.state in IDLE_ENGINE:
        ahead = queued.index(item.id)
        raise BenchError(
            f"the run engine is {state.engine.state} with queue item {item.id} ({item.name!r}) "
            f"still queued, {ahead} item(s) ahead of it: the queue was stopped; start it again "
            "(POST /api/runs/start) or remove the item"
        )


def _run_of(item: QueueItem, listed: tuple[RunSummary, ...], known: set[str]) -> RunSummary | None:
    """The run started from ``item``: by its ``queue_id`` when the server gives one, else the
    first new run of the same plan name started after the item was queued."""
    new = [r for r in listed if r.id not in known]
    if any(r.queue_id is not None for r in new):
        return next((r for r in new if r.queue_id == item.id), None)
    return next(
        (
            r
            for r in new
            if r.plan_name == item.name and r.started_at_epoch_s >= item.added_at_epoch_s
        ),
        None,
    )


def wait_run(
    run_id: str, progress: ProgressCallback | None, deadline: Deadline, poll_s: float
) -> Flow[RunResult]:
    """Poll the run until it ends; ``progress`` hears of every change of state, step or events.
    Aborted and failed runs raise ``RunFailedError`` (with the engine's interlock, when one
    tripped); completed and stopped ones are the result."""
    seen: tuple[Any, ...] | None = None
    while True:
        status_now = yield from run(run_id)
        mark = (
            status_now.state,
            status_now.outcome,
            status_now.progress.step_index,
            None if status_now.current_step is None else status_now.current_step.index,
            len(status_now.events),
        )
        if progress is not None and mark != seen:
            progress(status_now)
        seen = mark
        if status_now.finished:
            break
        deadline.check(f"run {run_id}", status_now)
        yield Sleep(poll_s)
    if status_now.outcome in FAILED_OUTCOMES:
        engine = (yield from runs()).engine
        ours = engine.state == "halted" or engine.run_id == run_id
        raise RunFailedError(status_now, engine.interlock if ours else None)
    return RunResult.of(status_now)


def run_plan(
    body: PlanBody,
    progress: ProgressCallback | None,
    deadline: Deadline,
    poll_s: float,
) -> Flow[RunResult]:
    submitted = yield from submit(body, deadline, poll_s, wait=True)
    assert submitted.run_id is not None  # submit(wait=True) returns once the run has started
    return (yield from wait_run(submitted.run_id, progress, deadline, poll_s))


def reference_body(waveform: str, fields: dict[str, Any]) -> dict[str, Any]:
    """A ``ReferenceSpec`` body with only the fields given: the server's defaults stand for
    the rest, and its validation (and bend limit) judges the whole."""
    return {"waveform": waveform, **{k: v for k, v in fields.items() if v is not None}}
