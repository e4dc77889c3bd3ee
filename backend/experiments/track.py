"""Tracking experiments (seed 000, sections 3.2-3.3, Table II): follow a step, sine or triangle
reference for a number of cycles and report the bend error the paper reports.

A ``TrackJob`` runs inside the bench core's process, advanced by the loop's ticks, so the same
code runs a simulated bench on the simulated clock (the CLI, faster than real time) and a served
bench on the wall clock (the REST API). It records every controller period (reference, feedback,
command, ``u_c``, ``u_d``, tendon commands and, on a simulated bench, the twin's true bend) and
every new sample of the feedback estimator, and at the end computes:

- the paper's metric, ``|reference - angle as the feedback reports it|`` at each new feedback
  sample, noise included: ``min/max/mean_error_deg`` (and for the step the 10 % delay and the
  figures ignoring it: ``backend.experiments.metrics``);
- on a simulated bench the same against the twin's true bend on the controller's grid, prefixed
  ``true_``: where the needle really is, which the paper could not measure.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from backend.config import Bench, PidGainsConfig
from backend.control.references import ReferenceSpec
from backend.core.bench import BenchCore, CommandError
from backend.estimation.fused_angle import FusedBendAngle
from backend.experiments import metrics
from backend.experiments.report import write_report
from backend.records import AngleEstimate, ControlRecord

log = logging.getLogger(__name__)

# seed 000 section 2.4: the PID as tuned in simulation and on the bench (P, I, D)
GAIN_PRESETS: dict[str, tuple[float, float, float]] = {
    "sim": (1.2, 5.0, 0.02),
    "bench": (0.45, 0.0075, 0.5),
}
TAIL_S = 0.5  # recorded after the last cycle ends (the reference rests at its offset)
TRUE_GRID_S = 0.01  # the true bend is compared on a 100 Hz grid


class TrackRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"waveform": "sine", "amplitude_deg": 10.0, "period_s": 20.0, "cycles": 3},
                {
                    "waveform": "step",
                    "amplitude_deg": 20.0,
                    "period_s": 20.0,
                    "cycles": 3,
                    "gains": "auto",
                    "observer": True,
                },
            ]
        },
    )

    waveform: Literal["sine", "triangle", "step"]
    amplitude_deg: float = Field(gt=0, le=60, allow_inf_nan=False)
    period_s: float = Field(20.0, gt=0.5, le=600, allow_inf_nan=False)
    cycles: int = Field(3, ge=1, le=100)
    offset_deg: float = Field(0.0, ge=-60, le=60, allow_inf_nan=False)
    gains: Literal["sim", "bench", "auto"] = Field(
        "auto",
        description="sim: the paper's simulation tuning (P 1.2, I 5, D 0.02); bench: its bench "
        "tuning (P 0.45, I 0.0075, D 0.5); auto: this bench file's gains",
    )
    observer: bool | None = Field(None, description="disturbance observer; None: as configured")
    label: str = Field("", max_length=200)

    def reference(self) -> ReferenceSpec:
        return ReferenceSpec(
            waveform=self.waveform,
            amplitude_deg=self.amplitude_deg,
            period_s=self.period_s,
            offset_deg=self.offset_deg,
            cycles=self.cycles,
        )

    @property
    def duration_s(self) -> float:
        return self.cycles * self.period_s


def gains_for(preset: str, bench_gains: PidGainsConfig) -> PidGainsConfig:
    if preset == "auto":
        return bench_gains
    kp, ki, kd = GAIN_PRESETS[preset]
    return bench_gains.model_copy(update={"kp": kp, "ki": ki, "kd": kd})


def tracking_kind(bench: Bench, feedback: str) -> str:
    """``us``, ``em``, ``mri``, ``fbg`` or ``other``: which of Table II's rows this compares with."""
    by_name = {e.name: e for e in bench.file.estimators}
    est = by_name.get(feedback)
    if est is not None and est.kind == "fused_angle":
        est = by_name.get(est.tracker)
    return {
        "ultrasound_angle": "us",
        "em_bend_angle": "em",
        "mri_bend_angle": "mri",
        "fbg_shape": "fbg",
    }.get(est.kind if est is not None else "", "other")


class TrackJob:
    """One experiment on ``core``; ``start`` it, the core's ticks advance it."""

    def __init__(self, core: BenchCore, request: TrackRequest, job_id: str) -> None:
        self.core = core
        self.request = request
        self.id = job_id
        self.state: Literal["running", "evaluating", "done", "failed", "aborted"] = "running"
        self.error: str | None = None
        # called on the worker thread with the figures: writes the report, returns its files
        self.on_evaluated: (
            Callable[[TrackJob, dict[str, Any], dict[str, np.ndarray]], dict[str, str]] | None
        ) = None
        self.files: dict[str, str] | None = None
        self._context: dict[str, Any] = {}
        self.summary: dict[str, Any] | None = None
        self.trace: dict[str, np.ndarray] | None = None
        self.wall_s = 0.0
        self._rows: list[tuple[float, ...]] = []
        self._samples: list[tuple[float, float]] = []
        self._t0 = math.nan
        self._saved: tuple[PidGainsConfig, bool] | None = None
        self._wall0 = time.monotonic()
        self._feedback = core.feedback
        self._truth = core.twin
        # a fused feedback: the raw tracker behind it is scored too (what the paper's bench fed)
        est = core.angle_estimators.get(self._feedback)
        self._tracker: str | None = est.cfg.tracker if isinstance(est, FusedBendAngle) else None
        self._tracker_samples: list[tuple[float, float]] = []

    # -- life --------------------------------------------------------------------------
    def start(self, now: float) -> None:
        ctl = self.core.controller
        if ctl.state.value not in ("idle", "armed"):
            raise CommandError(
                f"the controller is {ctl.state.value}: stop (and reset a fault) before an "
                "experiment"
            )
        self._saved = (ctl.gains, ctl.observer_enabled)
        self.gains = gains_for(self.request.gains, ctl.gains)
        # through the core's commands, so that a session records (and a replay repeats) them
        try:
            self.core.command("set_gains", self.gains.model_dump())
            if self.request.observer is not None:
                self.core.command("set_observer", {"enabled": self.request.observer})
        except CommandError:
            self._restore()
            raise
        bus = self.core.bus
        bus.subscribe("controller", self._on_control)
        bus.subscribe(f"estimates/{self._feedback}", self._on_feedback)
        if self._tracker is not None:
            bus.subscribe(f"estimates/{self._tracker}", self._on_tracker)
        try:
            self.core.command("set_reference", self.request.reference().model_dump())
        except CommandError:
            self._detach()
            self._restore()
            raise
        self._t0 = now

    def _on_control(self, _topic: str, r: ControlRecord) -> None:
        truth = self._truth.truth().bend_deg if self._truth is not None else math.nan
        tendons = r.tendon_cmd_mm or (math.nan, math.nan)
        self._rows.append(
            (
                r.host_time_s,
                _nan(r.reference_deg),
                _nan(r.measured_deg),
                truth,
                _nan(r.u_c_deg),
                _nan(r.u_d_deg),
                tendons[0],
                tendons[1],
            )
        )
        if self.state != "running":
            return
        state = r.state
        if state in ("faulted", "estopped"):
            fault = self.core.controller.fault
            self._finish(f"the controller {state}: {fault.message if fault else 'no reason'}")
        elif state != "running":
            self._finish(f"the run was ended from outside (controller {state})")
        elif r.host_time_s >= self._t0 + self.request.duration_s + TAIL_S:
            self._finish(None)

    def _on_feedback(self, _topic: str, e: AngleEstimate) -> None:
        self._samples.append((e.host_time_s, e.angle_deg))

    def _on_tracker(self, _topic: str, e: AngleEstimate) -> None:
        self._tracker_samples.append((e.host_time_s, e.angle_deg))

    def abort(self) -> None:
        if self.state == "running":
            self._finish("aborted by the operator", aborted=True)

    def _finish(self, error: str | None, aborted: bool = False) -> None:
        self._detach()
        ctl = self.core.controller
        for cmd in ("stop", "disarm"):
            try:
                if ctl.state.value in ("running", "paused") or (
                    cmd == "disarm" and ctl.state.value == "armed"
                ):
                    self.core.command(cmd, {})
            except CommandError as exc:
                log.warning("experiment %s: %s failed: %s", self.id, cmd, exc)
        self._restore()
        self.wall_s = time.monotonic() - self._wall0
        if error is not None:
            self.state = "aborted" if aborted else "failed"
            self.error = error
            return
        # the figures and the report take tens to hundreds of milliseconds: never on the loop's
        # thread (an e-stop would wait behind them)
        self._context = self._bench_context()
        self.state = "evaluating"
        self._worker = threading.Thread(
            target=self._evaluate_in_background, name=f"experiment-{self.id}", daemon=True
        )
        self._worker.start()

    def _evaluate_in_background(self) -> None:
        try:
            summary, trace = self._evaluate()
            if self.on_evaluated is not None:
                self.files = self.on_evaluated(self, summary, trace)
            self.summary, self.trace = summary, trace
            self.state = "done"
        except ValueError as exc:
            self.state = "failed"
            self.error = f"the run recorded too little to evaluate: {exc}"
        except Exception as exc:  # a bug here must not leave the job "evaluating" for ever
            log.exception("experiment %s: evaluation failed", self.id)
            self.state = "failed"
            self.error = f"evaluating the run failed: {exc!r}"

    def wait(self, timeout_s: float | None = None) -> None:
        """Until the figures (and the report, when one is written) are done."""
        worker = getattr(self, "_worker", None)
        if worker is not None:
            worker.join(timeout_s)

    def _bench_context(self) -> dict[str, Any]:
        """What the summary says of the bench, read on the loop's thread at the end of the run."""
        bench = self.core.bench
        ctl = self.core.controller
        return {
            "bench": bench.file.name,
            "bench_file": str(bench.path),
            "tracking": tracking_kind(bench, self._feedback),
            "feedback_noise_deg": self._feedback_noise_deg(),
            "observer": bool(self.request.observer)
            if self.request.observer is not None
            else ctl.observer_enabled,
            "observer_cutoff_hz": ctl.observer_cutoff_hz,
            "plant": None if ctl.plant is None else ctl.plant.model_dump(),
            "actuation": ctl.cfg.actuation,
        }

    def _detach(self) -> None:
        self.core.bus.unsubscribe("controller", self._on_control)
        self.core.bus.unsubscribe(f"estimates/{self._feedback}", self._on_feedback)
        if self._tracker is not None:
            self.core.bus.unsubscribe(f"estimates/{self._tracker}", self._on_tracker)

    def _restore(self) -> None:
        if self._saved is None:
            return
        gains, observer = self._saved
        self._saved = None
        self.core.command("set_gains", gains.model_dump())
        if observer != self.core.controller.observer_enabled:
            self.core.command("set_observer", {"enabled": observer})

    # -- results -----------------------------------------------------------------------
    def _evaluate(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        req = self.request
        spec = req.reference()
        rows = np.array(self._rows, dtype=float).reshape(-1, 8)
        samples = np.array(self._samples, dtype=float).reshape(-1, 2)
        end = self._t0 + req.duration_s
        samples = samples[(samples[:, 0] >= self._t0) & (samples[:, 0] < end)]
        t_fb = samples[:, 0]
        ref_fb = np.array([spec.value_deg(t - self._t0) for t in t_fb])
        kw: dict[str, Any] = {
            "waveform": req.waveform,
            "period_s": req.period_s,
            "amplitude_deg": req.amplitude_deg,
            "offset_deg": req.offset_deg,
            "cycles": req.cycles,
            "t0_s": self._t0,
        }
        figures = metrics.tracking_errors(t_fb, ref_fb, samples[:, 1], **kw)
        ctx = self._context
        summary: dict[str, Any] = {
            "id": self.id,
            "label": req.label,
            "bench": ctx["bench"],
            "bench_file": ctx["bench_file"],
            "feedback": self._feedback,
            "tracking": ctx["tracking"],
            "feedback_noise_deg": ctx["feedback_noise_deg"],
            "waveform": req.waveform,
            "amplitude_deg": req.amplitude_deg,
            "period_s": req.period_s,
            "cycles": req.cycles,
            "offset_deg": req.offset_deg,
            "gains_preset": req.gains,
            "gains": self.gains.model_dump(),
            "observer": ctx["observer"],
            "observer_cutoff_hz": ctx["observer_cutoff_hz"],
            "plant": ctx["plant"],
            "actuation": ctx["actuation"],
            "simulated": self._truth is not None,
            "wall_s": round(self.wall_s, 3),
            **figures,
        }
        if self._tracker is not None:
            raw = np.array(self._tracker_samples, dtype=float).reshape(-1, 2)
            raw = raw[(raw[:, 0] >= self._t0) & (raw[:, 0] < end)]
            if len(raw) >= 2:
                ref_raw = np.array([spec.value_deg(t - self._t0) for t in raw[:, 0]])
                summary["tracker"] = self._tracker
                summary.update(
                    metrics.prefixed(
                        metrics.tracking_errors(raw[:, 0], ref_raw, raw[:, 1], **kw), "tracker_"
                    )
                )
        rows = rows[(rows[:, 0] >= self._t0) & (rows[:, 0] < end + TAIL_S)]
        if self._truth is not None and len(rows) > 2:
            grid = np.arange(self._t0, end, TRUE_GRID_S)
            true_deg = np.interp(grid, rows[:, 0], rows[:, 3])
            ref_grid = np.array([spec.value_deg(t - self._t0) for t in grid])
            summary.update(
                metrics.prefixed(metrics.tracking_errors(grid, ref_grid, true_deg, **kw), "true_")
            )
        trace = {
            "t_s": rows[:, 0] - self._t0,
            "reference_deg": rows[:, 1],
            "measured_deg": rows[:, 2],
            "true_deg": rows[:, 3],
            "u_c_deg": rows[:, 4],
            "u_d_deg": rows[:, 5],
            "tendon_pos_mm": rows[:, 6],
            "tendon_neg_mm": rows[:, 7],
        }
        return summary, trace

    def _feedback_noise_deg(self) -> float | None:
        """The standard deviation of the feedback's noise: a fused estimator's configured
        tracker noise, else the tracker emulator's figure where the bench file states one."""
        est = self.core.angle_estimators.get(self._feedback)
        if isinstance(est, FusedBendAngle):
            return float(est.cfg.tracker_noise_deg)
        return None

    def status(self) -> dict[str, Any]:
        now = self.core.clock.now()
        progress = 0.0 if math.isnan(self._t0) else (now - self._t0) / self.request.duration_s
        return {
            "id": self.id,
            "state": self.state,
            "error": self.error,
            "progress": round(min(max(progress, 0.0), 1.0), 4),
            "request": self.request.model_dump(),
            "summary": self.summary,
        }


def _nan(v: float | None) -> float:
    return math.nan if v is None else v


class Experiments:
    """The experiments of one bench core: at most one running; finished ones kept (their
    reports written under ``out_dir`` when given)."""

    KEEP = 20

    def __init__(self, core: BenchCore, out_dir: Path | None) -> None:
        self.core = core
        self.out_dir = out_dir
        self.jobs: dict[str, TrackJob] = {}
        self._ids = itertools.count(1)

    def start_track(self, now: float, args: dict[str, Any]) -> dict[str, Any]:
        try:
            request = TrackRequest.model_validate(args)
        except ValidationError as exc:
            raise CommandError(_validation_text(exc), status=422) from None
        if any(j.state in ("running", "evaluating") for j in self.jobs.values()):
            raise CommandError("an experiment is running; wait for it or abort it")
        job = TrackJob(
            self.core, request, f"track-{time.strftime('%Y%m%d-%H%M%S')}-{next(self._ids)}"
        )
        if self.out_dir is not None:
            out_dir = self.out_dir
            job.on_evaluated = lambda j, summary, trace: self._write(out_dir / j.id, summary, trace)
        job.start(now)
        self.jobs[job.id] = job
        while len(self.jobs) > self.KEEP:
            del self.jobs[next(iter(self.jobs))]
        return job.status()

    @staticmethod
    def _write(
        out_dir: Path, summary: dict[str, Any], trace: dict[str, np.ndarray]
    ) -> dict[str, str]:
        paths = write_report(out_dir, summary, trace)
        return {k: str(v) for k, v in paths.items()}

    def write(self, job: TrackJob, out_dir: Path) -> dict[str, str]:
        assert job.summary is not None
        assert job.trace is not None
        return self._write(out_dir, job.summary, job.trace)

    def status(self, job_id: str | None) -> dict[str, Any]:
        if job_id is None:
            return {"experiments": [j.status() | {"files": j.files} for j in self.jobs.values()]}
        job = self.jobs.get(job_id)
        if job is None:
            raise CommandError(f"no experiment {job_id!r}", status=404)
        return job.status() | {"files": job.files}

    def abort(self, job_id: str | None) -> dict[str, Any]:
        for job in self.jobs.values():
            if job.state == "running" and job_id in (None, job.id):
                job.abort()
                return job.status()
        raise CommandError("no experiment is running", status=404)


def install(core: BenchCore) -> None:
    """Give a core the experiment commands (the served bench: reports under its data_dir)."""
    exps = Experiments(core, core.bench.data_path("experiments"))
    handlers: dict[str, Callable[[float, dict[str, Any]], dict[str, Any]]] = {
        "experiment_track": exps.start_track,
        "experiment_status": lambda _now, a: exps.status(a.get("id")),
        "experiment_abort": lambda _now, a: exps.abort(a.get("id")),
    }
    core.command_handlers.update(handlers)
    core.experiments = exps  # type: ignore[attr-defined]


def _validation_text(exc: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}" for e in exc.errors()
    )
