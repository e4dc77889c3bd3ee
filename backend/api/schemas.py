"""Response models of the REST API (request bodies live with what they configure)."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import FastAPI
from pydantic import BaseModel, ConfigDict, Field

from backend.config import PidGainsConfig, PlantModelConfig
from backend.experiments.track import TrackRequest


class Health(BaseModel):
    status: str = Field(description="ok, or degraded when the core is silent or gone")
    version: str
    bench: str
    core_alive: bool
    telemetry_age_s: float | None
    telemetry_drops: int
    viser_port: int | None
    viz: dict[str, float] | None = Field(None, description="3D view: update_hz, clients, updates")
    uptime_s: float
    problems: list[str] = []


class DeviceRow(BaseModel):
    name: str
    kind: str
    backend: str
    connected: bool
    rate_hz: float
    drops: int
    count: int
    age_s: float | None
    errors: int
    error: str | None


class Percentiles(BaseModel):
    p50: float
    p99: float
    max: float


class Timing(BaseModel):
    nominal_rate_hz: float
    rate_hz: float
    ticks: int
    overruns: int
    missed_deadlines: int
    window: int
    period_ms: Percentiles
    jitter_ms: Percentiles
    lateness_ms: Percentiles
    cost_ms: Percentiles


class FaultInfo(BaseModel):
    code: str
    message: str
    device: str | None


class ObserverStatus(BaseModel):
    enabled: bool
    cutoff_hz: float = Field(description="cut-off of the Q filter (seed 000 eq. 13), Hz")
    plant: PlantModelConfig | None = Field(
        description="the nominal plant the observer inverts; without one it cannot be enabled"
    )
    u_d_deg: float | None = Field(description="the observer's correction in the latest period")


class ControllerLimits(BaseModel):
    bend_deg: float = Field(description="largest |reference| accepted, deg")
    max_command_deg: float = Field(description="largest bend command the tendons can produce")
    tendon_force_n: float = Field(description="tendon tension that trips a fault, N")


class ControllerStatus(BaseModel):
    t: float = Field(description="bench clock time of this snapshot, s")
    state: str
    actuation: Literal["position", "current"] = Field(
        description="position: angle loop over the drives' position loops (the kinematic "
        "feed-forward); current: the paper's u -> current -> torque chain"
    )
    open_loop: bool = Field(description="the reference is applied as the bend command (excite)")
    reference: dict[str, Any] | None = Field(
        description="the reference followed (a ReferenceSpec; a csv table as its length, "
        "point_count, and duration_s, its points left out)"
    )
    reference_deg: float | None
    measured_deg: float | None
    true_deg: float | None = Field(description="the twin's true bend (simulated benches only)")
    error_deg: float | None
    command_deg: float | None
    u_c_deg: float | None = Field(description="the PID's output (seed 000 eq. 14), deg")
    u_d_deg: float | None = Field(description="the disturbance observer's output, deg")
    tendon_cmd_mm: tuple[float | None, float | None] | None = Field(
        description="commanded tendon displacements [positive, negative], mm"
    )
    tendon_force_n: tuple[float | None, float | None] | None = Field(
        description="estimated tendon tensions [positive, negative], N (when known)"
    )
    gains: PidGainsConfig = Field(description="the PID gains in use")
    observer: ObserverStatus
    limits: ControllerLimits
    feedback: str = Field(description="the estimator whose bend angle closes the loop")
    feedback_options: list[str] = Field(
        description="estimators the loop can close on (switch with PUT /api/controller/feedback)"
    )
    feedback_age_s: float | None
    drives_enabled: bool
    fault: FaultInfo | None
    timing: Timing


class FeedbackRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"estimator": "em_fused"}]}
    )

    estimator: str = Field(description="an estimator listed in feedback_options")


class GainsRequest(BaseModel):
    """New PID gains. A field left out keeps the value in use, so changing one gain never resets
    the others to the defaults of the bench file's schema."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"kp": 1.2, "ki": 5.0, "kd": 0.02},
                {
                    "kp": 0.45,
                    "ki": 0.0075,
                    "kd": 0.5,
                    "derivative_filter_hz": 10.0,
                    "output_limit_deg": 8.0,
                },
            ]
        },
    )

    kp: float | None = Field(None, ge=0, allow_inf_nan=False, description="deg per deg of error")
    ki: float | None = Field(None, ge=0, allow_inf_nan=False, description="per second")
    kd: float | None = Field(None, ge=0, allow_inf_nan=False, description="seconds")
    derivative_filter_hz: float | None = Field(None, gt=0, allow_inf_nan=False)
    output_limit_deg: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="largest correction the PID may add"
    )


class ObserverRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"enabled": True, "cutoff_hz": 2.0}, {"enabled": False}]},
    )

    enabled: bool = Field(strict=True, description="switch the disturbance observer on or off")
    cutoff_hz: float | None = Field(
        None,
        gt=0,
        le=50,
        allow_inf_nan=False,
        description="cut-off of the Q filter, Hz; left out: the present one",
    )


class CommandResult(BaseModel):
    state: str
    drives_enabled: bool


class GainsResult(CommandResult):
    gains: PidGainsConfig = Field(description="the gains now in use")


class ExperimentFiles(BaseModel):
    """Where to fetch the report (written when the run is done)."""

    report: str = Field(description="URL of report.json: the request, the figures, the gains")
    plot: str = Field(description="URL of the Figs 9-10 style PNG")
    table: str = Field(description="URL of the Table II style Markdown table")


class ExperimentStatus(BaseModel):
    id: str
    state: Literal["running", "evaluating", "done", "failed", "aborted"]
    error: str | None = Field(description="why a run failed or was aborted")
    progress: float = Field(ge=0, le=1, description="fraction of the reference's cycles run")
    request: TrackRequest
    summary: dict[str, Any] | None = Field(
        description="when done: the Table II figures (min/max/mean_error_deg, for a step "
        "delay_s and *_ignoring_delay_deg; on a simulated bench the same against the true "
        "angle, prefixed true_), the feedback, its noise and the gains used"
    )
    files: ExperimentFiles | None = Field(
        None, description="report URLs once written (only GET /api/experiments/{id} gives them)"
    )


class ExperimentList(BaseModel):
    experiments: list[ExperimentStatus] = Field(description="the kept runs, oldest first")


class AxisStatus(BaseModel):
    """One drive as it reported itself in the latest period."""

    name: str
    role: str | None = Field(
        description="tendon_positive, tendon_negative, insertion, spin, or none"
    )
    backend: str
    unit: str = Field(description="mm (tendon, insertion) or deg (spin)")
    state: str = Field(description="CiA 402 state, or 'silent' for a node that stopped answering")
    mode: str = Field(description="position, current, profile_position, homing, none")
    enabled: bool
    controlled: bool = Field(description="the bend controller is commanding this drive")
    position: float | None
    velocity: float | None = Field(description="axis unit per second")
    current_a: float | None
    fault: str | None
    fault_code: int | None = Field(description="EPOS4 error code (EMCY), if any")
    homing: str = Field(description="not_homed, homing, homed, or 'failed: why'")
    limits: tuple[float | None, float | None] = Field(description="software limits, axis unit")


class AxisCommandResult(BaseModel):
    state: str = Field(description="the controller's state")
    drives_enabled: bool
    axis: str
    action: str


class JogRequest(BaseModel):
    model_config = {"json_schema_extra": {"examples": [{"distance": 0.5}]}}

    distance: float = Field(description="relative move in the axis unit, at the profile speed")


class MoveRequest(BaseModel):
    model_config = {"json_schema_extra": {"examples": [{"position": 2.0}]}}

    position: float = Field(description="absolute target in the axis unit, at the profile speed")


def document_error_bodies(app: FastAPI) -> None:
    """FastAPI documents every 422 as the request's validation errors (a list). Ours also
    answer a message (a limit broken, a device missing) or an object (a plan's report): the
    document says so, so that a client generated from it reads every answer."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        errors = schema.get("components", {}).get("schemas", {}).get("HTTPValidationError")
        if errors is not None:
            errors["properties"]["detail"] = {
                "title": "Detail",
                "description": "the validation errors; or what is wrong, in words; or an "
                "object saying it (a plan's report)",
                "anyOf": [
                    {"type": "array", "items": {"$ref": "#/components/schemas/ValidationError"}},
                    {"type": "string"},
                    {"type": "object"},
                ],
            }
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
