"""What the bench answers, as typed, frozen records (pydantic), units in the field names.

The client reads tolerantly: fields the server adds later are ignored, so an older client keeps
working against a newer bench; a field the client needs that is missing or of the wrong type is
a ``BadResponseError`` naming it. The server's few unit-less names are renamed here (``t`` ->
``t_s``). Plan validation reports are the bench's own ``backend.plans.PlanReport``.

Times: ``*_epoch_s`` are the server's wall clock (Unix seconds); a run's ``t_s``, ``started_s``
and ``ended_s`` are seconds from the run's start, on the bench's clock.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Record(BaseModel):
    model_config = ConfigDict(frozen=True, extra="ignore", populate_by_name=True)


# -- the controller ------------------------------------------------------------------------
class CommandResult(_Record):
    """The controller after a command: its state and whether the drives are powered."""

    state: str
    drives_enabled: bool


class Limits(_Record):
    bend_deg: float = Field(description="largest |reference| the bench accepts, deg")
    max_command_deg: float
    tendon_force_n: float


class Fault(_Record):
    code: str
    message: str
    device: str | None = None


class BenchStatus(_Record):
    """The controller's latest snapshot (``GET /api/controller``), the loop's timing left out."""

    t_s: float = Field(alias="t", description="bench clock time of the snapshot")
    state: str = Field(description="idle, armed, running, paused, faulted or estopped")
    reference_deg: float | None
    measured_deg: float | None
    true_deg: float | None = Field(None, description="the twin's true bend (simulated bench)")
    error_deg: float | None
    feedback: str = Field(description="the estimator whose angle closes the loop")
    feedback_age_s: float | None
    drives_enabled: bool
    fault: Fault | None
    limits: Limits


# -- recordings ----------------------------------------------------------------------------
class RecordingInfo(_Record):
    """A recorded session as the bench lists it."""

    id: str
    file: str
    running: bool
    start_time_epoch_s: float | None = None
    duration_s: float | None = None
    messages: int = 0
    notes: str | None = None
    download: str | None = Field(None, description="URL path of the MCAP file, once finished")


class RecordingList(_Record):
    sessions_dir: str
    running: str | None = Field(description="the id being recorded, if any")
    recordings: tuple[RecordingInfo, ...] = Field(description="newest first")

    def get(self, recording_id: str) -> RecordingInfo | None:
        return next((r for r in self.recordings if r.id == recording_id), None)


class EventMark(_Record):
    recording: str
    seq: int
    t_s: float = Field(alias="t", description="bench clock time of the mark")
    label: str
    recorded: bool


# -- the shape -----------------------------------------------------------------------------
class Shape(_Record):
    """The latest live needle shape from an FBG estimator: entry at the origin, along +z, mm."""

    name: str
    points_mm: tuple[tuple[float, float, float], ...]
    tip_mm: tuple[float, float, float] | None = None
    tip_bend_deg: float | None = None
    insertion_depth_mm: float | None = None
    age_s: float | None = Field(None, description="since the solved interrogator sample")
    received: int = 0
    solved: int = 0
    skipped: int = 0
    truth_points_mm: tuple[tuple[float, float, float], ...] | None = Field(
        None, description="the twin's true shape (simulated bench only)"
    )


# -- the run engine (issue 9) --------------------------------------------------------------
class Interlock(_Record):
    name: str
    reason: str


class EngineStatus(_Record):
    """The run engine: ``state`` is idle, running, pausing, paused, resuming, stopping,
    aborting or halted (aborted or failed, the bench safe: ``reset_engine()``)."""

    state: str
    run_id: str | None = None
    queue_length: int = 0
    prompt: str | None = Field(None, description="a wait_operator step's question")
    interlock: Interlock | None = None
    allowed: tuple[str, ...] = Field((), description="the transitions allowed now")


class QueueItem(_Record):
    id: str
    name: str
    plan: dict[str, Any]
    added_at_epoch_s: float
    step_count: int
    estimated_duration_s: float | None = Field(None, description="an upper bound")


class QueueState(_Record):
    items: tuple[QueueItem, ...]
    engine: EngineStatus


class Progress(_Record):
    step_index: int
    step_count: int
    fraction: float


class CurrentStep(_Record):
    index: int
    path: str
    kind: str
    params: dict[str, Any] = Field(default_factory=dict)


class RunEvent(_Record):
    t_s: float = Field(description="the bench clock")
    kind: str
    message: str
    seq: int | None = None


class StepResult(_Record):
    """One concrete step of a run and what it measured (holds: the mean bend and the RMS error
    against the reference over the hold)."""

    index: int
    path: str
    kind: str
    params: dict[str, Any] = Field(default_factory=dict, description="sweep/repeat values")
    started_s: float
    ended_s: float | None
    active_s: float | None = Field(None, description="time running, pauses left out")
    outcome: str = Field(description="done, or how the run ended during it")
    reference_deg: float | None = None
    measured_mean_deg: float | None = None
    error_rms_deg: float | None = None
    samples: int = Field(0, description="controller periods measured")
    result: dict[str, Any] | None = Field(None, description="what a calibrate step found")


class RunFiles(_Record):
    """Where to fetch a finished run's files (URL paths on the bench; None until written)."""

    run: str | None = Field(None, description="run.json: the plan, events and results")
    results: str | None = Field(None, description="results.csv: a row per step")


class RunSummary(_Record):
    id: str
    plan_name: str
    state: str = Field(description="the engine's state while active, else finished")
    outcome: str | None = Field(description="completed, stopped, aborted or failed; None: active")
    started_at_epoch_s: float
    finished_at_epoch_s: float | None = None
    progress: Progress
    current_step: CurrentStep | None = None
    error: str | None = None
    session: str | None = Field(None, description="the recorded session's id")
    queue_id: str | None = Field(None, description="the queue item the run was started from")

    @property
    def finished(self) -> bool:
        return self.outcome is not None or self.state == "finished"


class RunStatus(RunSummary):
    plan: dict[str, Any] = Field(default_factory=dict)
    events: tuple[RunEvent, ...] = ()
    results: tuple[StepResult, ...] = ()
    files: RunFiles = RunFiles()


class RunList(_Record):
    engine: EngineStatus
    runs: tuple[RunSummary, ...] = Field(description="oldest first")


class Submission(_Record):
    """A plan handed to the engine without waiting (``run_plan(..., wait=False)``): its queue
    item, and its run's id once the engine started it (None while it waits its turn)."""

    item: QueueItem
    run_id: str | None


CSV_FIELDS = (
    "index",
    "path",
    "kind",
    "outcome",
    "started_s",
    "ended_s",
    "reference_deg",
    "measured_mean_deg",
    "error_rms_deg",
    "samples",
)


class RunResult(_Record):
    """A finished run: its outcome (completed or stopped; aborted and failed runs raise
    ``RunFailedError``), a row per concrete step, the recorded session and the server's files."""

    run_id: str
    plan_name: str
    outcome: str = Field(description="completed or stopped")
    results: tuple[StepResult, ...]
    session: str | None
    files: RunFiles
    started_at_epoch_s: float
    finished_at_epoch_s: float | None
    events: tuple[RunEvent, ...]

    @classmethod
    def of(cls, run: RunStatus) -> RunResult:
        return cls(
            run_id=run.id,
            plan_name=run.plan_name,
            outcome=run.outcome or run.state,
            results=run.results,
            session=run.session,
            files=run.files,
            started_at_epoch_s=run.started_at_epoch_s,
            finished_at_epoch_s=run.finished_at_epoch_s,
            events=run.events,
        )

    def rows(self, kind: str | None = None) -> tuple[StepResult, ...]:
        """The result rows, of one step kind (``"hold"``) or all."""
        return tuple(r for r in self.results if kind is None or r.kind == kind)

    def write_csv(self, path: Path | str, kind: str | None = None) -> Path:
        """The rows as CSV, a column per sweep/repeat parameter (``param_angle``...)."""
        rows = self.rows(kind)
        params = sorted({k for r in rows for k in r.params})
        out = Path(path)
        with out.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow([*CSV_FIELDS[:3], *(f"param_{p}" for p in params), *CSV_FIELDS[3:]])
            for r in rows:
                values = [getattr(r, name) for name in CSV_FIELDS]
                w.writerow(
                    [
                        *("" if v is None else v for v in values[:3]),
                        *(r.params.get(p, "") for p in params),
                        *("" if v is None else v for v in values[3:]),
                    ]
                )
        return out
