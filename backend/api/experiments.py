"""Tracking experiments (seed 000 section 3.3, Table II) over REST: start one, follow it, abort
it, fetch its report.

The run itself lives in the bench core (``backend.experiments.track``), advanced by the control
loop on the wall clock; this router forwards the commands and serves the report files the core
wrote under the bench file's ``server.data_dir``. A file is served only from inside that
directory, whatever path the core reports.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException
from fastapi.responses import FileResponse

from backend.api.deps import Runtime, RuntimeDep, core_request
from backend.api.schemas import ExperimentFiles, ExperimentList, ExperimentStatus
from backend.experiments.track import TrackRequest

log = logging.getLogger(__name__)

router = APIRouter(tags=["experiments"])

# URL name -> (the core's file kind, media type)
REPORT_FILES = {
    "report.json": ("report", "application/json"),
    "plot.png": ("plot", "image/png"),
    "table.md": ("table", "text/markdown; charset=utf-8"),
}
COMMAND_TIMEOUT_S = 5.0  # the core may be drawing a report's PNG on its loop thread


def experiments_dir(runtime: Runtime) -> Path:
    """Where the core writes reports: ``data_dir`` is relative to the server's working
    directory, which the core process shares."""
    return runtime.bench.data_path("experiments")


def inside(root: Path, path: Path) -> bool:
    """``path`` resolves (symbolic links followed) to a place under ``root``."""
    return path.resolve().is_relative_to(root.resolve())


async def _request(runtime: Runtime, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
    return await core_request(runtime, cmd, args, COMMAND_TIMEOUT_S)


def _status(raw: dict[str, Any]) -> ExperimentStatus:
    files = raw.get("files")
    base = f"/api/experiments/{raw['id']}"
    return ExperimentStatus(
        id=raw["id"],
        state=raw["state"],
        error=raw["error"],
        progress=raw["progress"],
        request=TrackRequest.model_validate(raw["request"]),
        summary=raw["summary"],
        files=None
        if not files
        else ExperimentFiles(
            report=f"{base}/report.json", plot=f"{base}/plot.png", table=f"{base}/table.md"
        ),
    )


@router.post(
    "/api/experiments/track",
    status_code=202,
    response_model=ExperimentStatus,
    responses={
        409: {"description": "the controller is busy (running, faulted) or an experiment runs"},
        422: {"description": "invalid request, or a reference beyond the bend limit"},
    },
)
async def start_track(
    body: Annotated[
        TrackRequest,
        Body(
            openapi_examples={
                "sine": {
                    "summary": "Table II sine row",
                    "value": {
                        "waveform": "sine",
                        "amplitude_deg": 10.0,
                        "period_s": 20.0,
                        "cycles": 3,
                    },
                },
                "step": {
                    "summary": "step, the paper's bench gains, observer on",
                    "value": {
                        "waveform": "step",
                        "amplitude_deg": 20.0,
                        "period_s": 20.0,
                        "cycles": 3,
                        "gains": "bench",
                        "observer": True,
                        "label": "step, bench gains",
                    },
                },
                "short": {
                    "summary": "a quick check (about 4 s)",
                    "value": {
                        "waveform": "sine",
                        "amplitude_deg": 5.0,
                        "period_s": 2.0,
                        "cycles": 2,
                    },
                },
            }
        ),
    ],
    runtime: RuntimeDep,
) -> ExperimentStatus:
    """Start a tracking experiment: the controller follows the reference for ``cycles`` periods
    on the wall clock, then stops, disarms and writes the report. Answers at once (202) with the
    run's id; follow it with ``GET /api/experiments/{id}``. The controller must be idle or
    armed."""
    if runtime.settings.replay is not None:
        raise HTTPException(409, "a replay runs no experiments: its drives are recordings")
    return _status(await _request(runtime, "experiment_track", body.model_dump()))


@router.get("/api/experiments", response_model=ExperimentList)
async def list_experiments(runtime: RuntimeDep) -> ExperimentList:
    """The runs the core keeps (the latest 20), running or finished; none on a replay."""
    if runtime.settings.replay is not None:
        return ExperimentList(experiments=[])
    raw = await _request(runtime, "experiment_status", {})
    return ExperimentList(experiments=[_status(r) for r in raw["experiments"]])


@router.get(
    "/api/experiments/{experiment_id}",
    response_model=ExperimentStatus,
    responses={404: {"description": "no such experiment"}},
)
async def experiment(experiment_id: str, runtime: RuntimeDep) -> ExperimentStatus:
    """State, progress, and when done the figures and the report's URLs (``files`` comes a
    moment after ``done``: the core writes the report first)."""
    return _status(await _request(runtime, "experiment_status", {"id": experiment_id}))


@router.post(
    "/api/experiments/{experiment_id}/abort",
    response_model=ExperimentStatus,
    responses={
        404: {"description": "no such experiment"},
        409: {"description": "the experiment is not running"},
    },
)
async def abort(experiment_id: str, runtime: RuntimeDep) -> ExperimentStatus:
    """End a running experiment now: the controller stops and disarms, no report is written."""
    raw = await _request(runtime, "experiment_status", {"id": experiment_id})
    if raw["state"] != "running":
        raise HTTPException(409, f"experiment {experiment_id} is {raw['state']}: nothing to abort")
    return _status(await _request(runtime, "experiment_abort", {"id": experiment_id}))


async def _report_file(runtime: Runtime, experiment_id: str, url_name: str) -> FileResponse:
    kind, media = REPORT_FILES[url_name]
    raw = await _request(runtime, "experiment_status", {"id": experiment_id})
    files = raw.get("files") or {}
    if kind not in files:
        why = {
            "running": "it is still running",
            "evaluating": "its figures and report are being written",
        }.get(raw["state"], f"it {raw['state']} (no report)")
        raise HTTPException(404, f"experiment {experiment_id} has no {url_name} yet: {why}")
    path, root = Path(files[kind]), experiments_dir(runtime)
    if not inside(root, path):
        log.warning("refused to serve %s: outside %s", path, root)
        raise HTTPException(404, f"experiment {experiment_id}'s {url_name} is not served")
    if not path.is_file():
        raise HTTPException(404, f"experiment {experiment_id}'s {url_name} is gone")
    return FileResponse(
        path,
        media_type=media,
        filename=f"{experiment_id}-{url_name}",
        content_disposition_type="inline",
    )


def _file_responses(url_name: str) -> dict[int | str, dict[str, Any]]:
    return {
        200: {"content": {REPORT_FILES[url_name][1].split(";")[0]: {}}},
        404: {"description": "no such experiment, or its report is not written (yet)"},
    }


@router.get(
    "/api/experiments/{experiment_id}/plot.png",
    response_class=FileResponse,
    responses=_file_responses("plot.png"),
)
async def plot_png(experiment_id: str, runtime: RuntimeDep) -> FileResponse:
    """Reference, measured (and true) bend, error, controller outputs and tendon commands over
    time, in the style of seed 000 Figs 9-10."""
    return await _report_file(runtime, experiment_id, "plot.png")


@router.get(
    "/api/experiments/{experiment_id}/table.md",
    response_class=FileResponse,
    responses=_file_responses("table.md"),
)
async def table_md(experiment_id: str, runtime: RuntimeDep) -> FileResponse:
    """The run's Table II rows beside the paper's, in Markdown."""
    return await _report_file(runtime, experiment_id, "table.md")


@router.get(
    "/api/experiments/{experiment_id}/report.json",
    response_class=FileResponse,
    responses=_file_responses("report.json"),
)
async def report_json(experiment_id: str, runtime: RuntimeDep) -> FileResponse:
    """The run's summary as written: request, figures, gains, observer, feedback."""
    return await _report_file(runtime, experiment_id, "report.json")
