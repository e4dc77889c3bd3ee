"""The run engine over REST (issue 9): queue plans, start, pause, resume, stop, abort and
follow runs; their results and files.

A plan is validated here, on the web side, against the served bench (``validate_plan``: every
problem listed) before it is queued; the core parses and expands it again and runs it
(``backend.runs``). A replay has no run engine: these routes answer 409 there.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, HTTPException, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from backend.api.deps import Runtime, RuntimeDep, core_request
from backend.api.experiments import inside
from backend.api.plans import BODY_EXAMPLES as PLAN_EXAMPLES
from backend.api.plans import YAML_BODY, plan_report
from backend.plans import Plan
from backend.plans.model import parse_plan_text

router = APIRouter(tags=["runs"])

COMMAND_TIMEOUT_S = 5.0  # a large plan is parsed and expanded by the core


# -- bodies and answers --------------------------------------------------------------------
class QueueBody(BaseModel):
    plan: Plan = Field(description="as JSON; or send the plan's YAML text as the whole body")


class PauseBody(BaseModel):
    immediate: bool = Field(
        False,
        description="pause now, mid-step, the axes holding; otherwise at the end of the step",
    )


class ConfirmBody(BaseModel):
    run_id: str | None = Field(None, description="the run whose prompt this answers")


class AbortBody(BaseModel):
    reason: str = Field("", max_length=500)


class Interlock(BaseModel):
    name: str = Field(description="estop, a controller fault code, axis_fault, lost_feedback...")
    reason: str


RunStateName = Literal[
    "idle", "running", "pausing", "paused", "resuming", "stopping", "aborting", "halted"
]


class EngineStatus(BaseModel):
    state: RunStateName
    run_id: str | None
    queue_length: int
    prompt: str | None = Field(description="what a wait_operator step asks the operator")
    interlock: Interlock | None = Field(description="what paused or aborted the run")
    allowed: list[str] = Field(description="the requests the present state allows")


class QueueItem(BaseModel):
    id: str
    name: str
    plan: dict[str, Any]
    added_at_epoch_s: float
    step_count: int
    estimated_duration_s: float | None = Field(None, description="at most (see the report)")


class QueueList(BaseModel):
    items: list[QueueItem]
    engine: EngineStatus


class Progress(BaseModel):
    step_index: int = Field(description="the step running (or next), from 0")
    step_count: int
    fraction: float = Field(ge=0, le=1)


class CurrentStep(BaseModel):
    index: int
    path: str = Field(description="where expansion put it: steps[1].repeat(2).steps[0]")
    kind: str
    params: dict[str, float] = Field(description="sweep and repeat values in scope")


Outcome = Literal["completed", "stopped", "aborted", "failed"]


class RunSummary(BaseModel):
    id: str
    queue_id: str | None = Field(None, description="the queue item the run was started from")
    plan_name: str
    state: str = Field(description="the engine's state while active, else 'finished'")
    outcome: Outcome | None
    started_at_epoch_s: float
    finished_at_epoch_s: float | None
    progress: Progress
    current_step: CurrentStep | None
    error: str | None
    session: str | None = Field(description="the recording the run made (its id)")


class RunList(BaseModel):
    engine: EngineStatus
    runs: list[RunSummary] = Field(description="newest last")


class RunEventRow(BaseModel):
    seq: int
    t_s: float = Field(description="the bench clock")
    kind: str
    message: str
    run_id: str | None = None


class ResultRow(BaseModel):
    index: int
    path: str
    kind: str
    params: dict[str, float]
    started_s: float
    ended_s: float | None
    active_s: float = Field(description="time running, pauses left out")
    outcome: str = Field(description="done, or how the run ended during it")
    reference_deg: float | None
    measured_mean_deg: float | None
    error_rms_deg: float | None
    samples: int = Field(description="controller periods measured")
    result: dict[str, Any] | None = Field(
        None, description="what a calibrate step found (a sysid's fitted plant)"
    )


class RunFiles(BaseModel):
    run: str | None = Field(None, description="URL of run.json")
    results: str | None = Field(None, description="URL of results.csv")


class RunDetail(RunSummary):
    plan: dict[str, Any]
    events: list[RunEventRow]
    results: list[ResultRow]
    files: RunFiles


class Refused(BaseModel):
    detail: str


REFUSED: dict[int | str, dict[str, Any]] = {
    409: {"model": Refused, "description": "not possible in the engine's present state"}
}


# -- helpers -------------------------------------------------------------------------------
async def _request(runtime: Runtime, cmd: str, args: dict[str, Any] | None = None) -> Any:
    if runtime.settings.replay is not None:
        raise HTTPException(409, "a replay runs no plans: its drives are recordings")
    return await core_request(runtime, cmd, args or {}, COMMAND_TIMEOUT_S)


def _detail(raw: dict[str, Any]) -> RunDetail:
    files = raw.get("files") or {}
    base = f"/api/runs/{raw['id']}"
    return RunDetail.model_validate(
        raw
        | {
            "files": {
                "run": f"{base}/run.json" if "run" in files else None,
                "results": f"{base}/results.csv" if "results" in files else None,
            }
        }
    )


# -- the queue -----------------------------------------------------------------------------
@router.post(
    "/api/queue",
    status_code=201,
    response_model=QueueItem,
    summary="Add a plan to the queue",
    responses={
        422: {"description": "the plan has problems: detail is {message, report} (every one)"}
    },
    openapi_extra=YAML_BODY,
)
async def add(
    request: Request,
    runtime: RuntimeDep,
    body: Annotated[
        QueueBody | Any,
        Body(
            openapi_examples={
                k: {**v, "value": {"plan": v["value"]}}
                for k, v in PLAN_EXAMPLES.items()
                if k != "invalid"
            }
        ),
    ],
) -> QueueItem:
    """Validate the plan against the bench (every problem listed, as ``POST
    /api/plans/validate`` does) and queue it. ``POST /api/runs/start`` runs the queue."""
    data: Any
    if isinstance(body, bytes):
        data = body
    elif isinstance(body, QueueBody):
        data = body.plan.model_dump(mode="json")
    elif isinstance(body, dict) and "plan" in body:
        data = body["plan"]
    else:
        raise HTTPException(422, 'the body is {"plan": <a plan>}, or the plan\'s YAML text')
    report = await asyncio.to_thread(plan_report, request, data, runtime.bench)
    if not report.ok:
        raise HTTPException(
            422,
            {
                "message": f"the plan has {len(report.problems)} problem(s); nothing was queued",
                "report": report.model_dump(mode="json"),
            },
        )
    plan = (
        Plan.model_validate(parse_plan_text(data.decode(), "body", as_json=False)[0])
        if isinstance(data, bytes)
        else Plan.model_validate(data)
    )
    raw = await _request(
        runtime,
        "queue_add",
        {
            "plan": plan.model_dump(mode="json"),
            "estimated_duration_s": report.estimated_duration_s,
        },
    )
    return QueueItem.model_validate(raw)


@router.get("/api/queue", response_model=QueueList, summary="The queued plans")
async def queue(runtime: RuntimeDep) -> QueueList:
    return QueueList.model_validate(await _request(runtime, "queue_list"))


@router.delete(
    "/api/queue/{item_id}",
    response_model=QueueItem,
    summary="Remove a queued plan",
    responses={404: {"model": Refused, "description": "no such queued plan"}},
)
async def remove(item_id: str, runtime: RuntimeDep) -> QueueItem:
    return QueueItem.model_validate(await _request(runtime, "queue_remove", {"id": item_id}))


# -- the engine ----------------------------------------------------------------------------
@router.post(
    "/api/runs/start", response_model=EngineStatus, summary="Run the queue", responses=REFUSED
)
async def start(runtime: RuntimeDep) -> EngineStatus:
    """Start the queue's first plan; when it completes the next starts, until the queue is
    empty, or a run is stopped, aborted or fails."""
    return EngineStatus.model_validate(await _request(runtime, "run_start"))


@router.post(
    "/api/runs/pause", response_model=EngineStatus, summary="Pause the run", responses=REFUSED
)
async def pause(
    runtime: RuntimeDep,
    body: Annotated[
        PauseBody | None,
        Body(
            openapi_examples={
                "at the step's end": {"value": {"immediate": False}},
                "now": {"value": {"immediate": True}},
            }
        ),
    ] = None,
) -> EngineStatus:
    args = (body or PauseBody()).model_dump()
    return EngineStatus.model_validate(await _request(runtime, "run_pause", args))


@router.post(
    "/api/runs/resume",
    response_model=EngineStatus,
    summary="Resume a paused run",
    responses=REFUSED,
)
async def resume(runtime: RuntimeDep) -> EngineStatus:
    """Refused while the interlock that paused it is still there (a fault not reset)."""
    return EngineStatus.model_validate(await _request(runtime, "run_resume"))


@router.post(
    "/api/runs/stop",
    response_model=EngineStatus,
    summary="Stop after the current step",
    responses=REFUSED,
)
async def stop(runtime: RuntimeDep) -> EngineStatus:
    """The step finishes, then the bench is made safe; the queue waits for the next start."""
    return EngineStatus.model_validate(await _request(runtime, "run_stop"))


@router.post("/api/runs/abort", response_model=EngineStatus, summary="Abort now", responses=REFUSED)
async def abort(
    runtime: RuntimeDep,
    body: Annotated[
        AbortBody | None, Body(openapi_examples={"why": {"value": {"reason": "bubble"}}})
    ] = None,
) -> EngineStatus:
    """The bench is made safe now (within the control period); the engine halts until
    ``POST /api/runs/reset``."""
    args = (body or AbortBody()).model_dump()
    return EngineStatus.model_validate(await _request(runtime, "run_abort", args))


@router.post(
    "/api/runs/reset",
    response_model=EngineStatus,
    summary="Halted back to idle",
    responses=REFUSED,
)
async def reset(runtime: RuntimeDep) -> EngineStatus:
    return EngineStatus.model_validate(await _request(runtime, "run_reset"))


@router.post(
    "/api/runs/confirm",
    response_model=EngineStatus,
    summary="Answer a wait_operator step",
    responses=REFUSED,
)
async def confirm(
    runtime: RuntimeDep,
    body: Annotated[
        ConfirmBody | None, Body(openapi_examples={"any": {"value": {"run_id": None}}})
    ] = None,
) -> EngineStatus:
    args = (body or ConfirmBody()).model_dump()
    return EngineStatus.model_validate(await _request(runtime, "run_confirm", args))


@router.get("/api/runs", response_model=RunList, summary="The engine and the recent runs")
async def runs(runtime: RuntimeDep) -> RunList:
    return RunList.model_validate(await _request(runtime, "run_list"))


@router.get(
    "/api/runs/{run_id}",
    response_model=RunDetail,
    summary="One run: progress, events, results",
    responses={404: {"model": Refused, "description": "no such run"}},
)
async def run(run_id: str, runtime: RuntimeDep) -> RunDetail:
    return _detail(await _request(runtime, "run_status", {"id": run_id}))


RUN_FILES = {"run.json": ("run", "application/json"), "results.csv": ("results", "text/csv")}


@router.get(
    "/api/runs/{run_id}/{name}",
    summary="A finished run's file (run.json, results.csv)",
    response_class=FileResponse,
    responses={
        200: {"content": {"application/json": {}, "text/csv": {}}},
        404: {"model": Refused, "description": "no such run or file (yet)"},
    },
)
async def run_file(
    run_id: str, name: Literal["run.json", "results.csv"], runtime: RuntimeDep
) -> FileResponse:
    raw = await _request(runtime, "run_status", {"id": run_id})
    kind, media = RUN_FILES[name]
    path = (raw.get("files") or {}).get(kind)
    root = runtime.bench.data_path("runs")
    if not path or not Path(path).is_file() or not inside(root, Path(path)):
        raise HTTPException(404, f"run {run_id!r} has no {name} (yet)")
    return FileResponse(path, media_type=media, filename=f"{run_id}-{name}")
