"""System identification on a bench: the chirp of seed 000 (section 2.4) run open loop.

The controller applies the excitation itself as the bend command ``u`` (``BenchCore`` command
``excite``: no PID, no observer), about an operating bend at which both tendons are taut; every
applied ``u`` (after the rate limit) and every measurement of the chosen estimator are collected
from the bus and ``backend.control.sysid.fit_second_order`` fits the nominal plant to them.

The measurement is a sensor's own estimate, not a fused one: by default the estimator behind the
feedback, and when the feedback is a ``fused_angle`` estimator, its tracker, because a fused
estimate carries a model of the flexure's dynamics (its prediction between tracker samples) that
the fit would identify instead of the plant. Times are host receive times, so the identified delay
is what the observer meets in the loop: the sensor's latency plus the drive's lag.

The same sequence runs on the simulated clock (faster than real time) and on the wall clock of a
real bench: only ``BenchCore.run_for`` moves time. On a simulated bench the result also holds the
twin's true linearised dynamics (``FlexureBending.linearised``) and the fit's errors against it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from backend.config import Bench, FusedAngleConfig, PlantModelConfig
from backend.control.states import Event, State
from backend.control.sysid import (
    RATE_MARGIN,
    Chirp,
    Envelope,
    IdentificationError,
    PlantFit,
    design_chirp,
    fit_second_order,
)
from backend.core.bench import BenchCore, CommandError
from backend.records import AngleEstimate, ControlRecord
from backend.twin.bending import LinearBending

log = logging.getLogger(__name__)

FRESH_TIMEOUT_S = 15.0  # clock seconds to wait for the first fresh feedback
MIN_MEASUREMENTS_PER_S = 5.0  # fewer than this: the estimator is not really streaming


@dataclass(frozen=True, slots=True)
class SysidPlan:
    """What to excite: a sweep ``start_hz -> end_hz`` over ``duration_s`` about ``offset_deg``
    (``backend.control.sysid.design_chirp``), after ``settle_s`` at the offset; ``tail_s`` more
    is recorded at the sweep's end so that the delayed response of its last cycles is seen.
    ``estimator``: the measurement (default: see the module docstring)."""

    offset_deg: float = 8.0
    start_hz: float = 1.0
    end_hz: float = 12.0
    duration_s: float = 120.0
    amplitude_deg: float | None = None
    envelope: Envelope = "rate"
    method: Literal["linear", "logarithmic"] = "logarithmic"
    margin: float = RATE_MARGIN
    settle_s: float = 2.0
    tail_s: float = 0.5
    estimator: str | None = None


@dataclass(frozen=True)
class Identification:
    """A finished identification: the plan, the excitation, the fit and, on a simulated bench,
    the twin's truth. ``rate_limited_fraction``: the share of the sweep's periods in which the
    controller's rate limit changed the command (should be 0). ``min_tension_n``: the slacker
    tendon's lowest true tension during the sweep (twin only; > 0: both stayed taut)."""

    plan: SysidPlan
    chirp: Chirp
    estimator: str
    feedback: str
    fit: PlantFit
    command_samples: int
    measurement_samples: int
    rate_limited_fraction: float
    clock: Literal["simulated", "wall"]
    truth: LinearBending | None = None
    truth_note: str = ""
    min_tension_n: float | None = None
    errors: dict[str, float] = field(default_factory=dict)

    def plant(
        self, actuation: Literal["position", "current"] = "position", identified: str = ""
    ) -> PlantModelConfig:
        return self.fit.to_plant(actuation, identified or self.describe())

    def describe(self) -> str:
        c = self.chirp
        return (
            f"needlebench sysid: {c.envelope} {c.method} chirp {c.start_hz:g}-{c.end_hz:g} Hz, "
            f"{c.duration_s:g} s, {c.amplitude_deg:.2f} deg about {c.offset_deg:g} deg, "
            f"measured by {self.estimator}, fit {self.fit.fit_percent:.1f} %"
        )

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "estimator": self.estimator,
            "feedback": self.feedback,
            "clock": self.clock,
            "band_hz": [self.chirp.start_hz, self.chirp.end_hz],
            "chirp": self.chirp.summary(),
            "command_samples": self.command_samples,
            "measurement_samples": self.measurement_samples,
            "rate_limited_fraction": self.rate_limited_fraction,
            "fit": self.fit.as_dict(),
        }
        if self.truth is not None:
            out["truth"] = asdict(self.truth)
            out["errors"] = dict(self.errors)
        elif self.truth_note:
            out["truth_note"] = self.truth_note
        if self.min_tension_n is not None:
            out["min_tension_n"] = self.min_tension_n
        return out


def measured_estimator(core: BenchCore, name: str | None = None) -> str:
    """The estimator whose bend the fit uses: ``name``, or the feedback's raw sensor."""
    if name is None:
        name = core.feedback
        cfg = next((e for e in core.bench.file.estimators if e.name == name), None)
        if isinstance(cfg, FusedAngleConfig):
            name = cfg.tracker
    if name not in core.angle_estimators:
        known = ", ".join(core.angle_estimators) or "none"
        raise IdentificationError(f"no bend-angle estimator named {name!r} (estimators: {known})")
    shape = next((e for e in core.shape_estimators if e.name == name), None)
    if shape is not None and name != core.feedback:
        raise IdentificationError(
            f"{name!r} publishes its bend only while it closes the loop: make it the feedback "
            "first (set_feedback) or measure with another estimator"
        )
    return name


def excitation(bench: Bench, plan: SysidPlan) -> Chirp:
    """The excitation ``plan`` asks of ``bench`` (its tendon kinematics and rate limit);
    ``ValueError`` if it cannot be run (see ``design_chirp``) or this bench's observer does not
    take an identified plant."""
    actuation = bench.file.controller.actuation
    if actuation != "position":
        raise IdentificationError(
            f"this bench actuates in {actuation}: its observer inverts the drive train's nominal "
            "plant from current to stroke (backend.control.current); the chirp identifies the "
            "position cascade's, from the bend command to the bend"
        )
    return design_chirp(
        bench.needle.kinematics,
        bench.file.controller.limits.tendon_speed_mm_s,
        plan.offset_deg,
        plan.start_hz,
        plan.end_hz,
        plan.duration_s,
        amplitude_deg=plan.amplitude_deg,
        method=plan.method,
        envelope=plan.envelope,
        margin=plan.margin,
    )


def identify(core: BenchCore, plan: SysidPlan | None = None) -> Identification:
    """Excite ``core``'s plant open loop and fit ``P_n``. The controller must be idle; it is
    idle again afterwards (stopped and disarmed), also when the excitation fails."""
    plan = plan or SysidPlan()
    chirp = excitation(core.bench, plan)
    estimator = measured_estimator(core, plan.estimator)
    if core.controller.state is not State.IDLE:
        raise IdentificationError(
            f"the controller is {core.controller.state.value}: identification starts from idle "
            "(stop and disarm, or reset a fault, first)"
        )
    _until_fresh(core, core.feedback)
    _until_fresh(core, estimator)
    record = ExcitationRecorder(core, estimator)
    try:
        _command(core, "excite", {"waveform": "constant", "offset_deg": plan.offset_deg})
        core.run_for(plan.settle_s)
        _check_running(core, "settling at the operating bend")
        record.start()
        t0 = core.clock.now()
        _command(core, "excite", chirp.command())
        core.run_for(plan.duration_s + plan.tail_s)
        _check_running(core, "the sweep")
    finally:
        record.stop()
        to_idle(core)
    return conclude(core, plan, chirp, estimator, record, t0)


def conclude(
    core: BenchCore,
    plan: SysidPlan,
    chirp: Chirp,
    estimator: str,
    record: ExcitationRecorder,
    t0: float,
) -> Identification:
    """Fit what ``record`` collected from the sweep that began at ``t0`` (the loop's work is
    done: this may run on another thread)."""
    t_u, u, ref = record.commands(t0)
    t_y, y = record.measurements(t0)
    if t_y.size < MIN_MEASUREMENTS_PER_S * plan.duration_s:
        raise IdentificationError(
            f"{estimator!r} gave {t_y.size} estimates in {plan.duration_s:g} s: too few to fit "
            "(is its sensor streaming?)"
        )
    fit = fit_second_order(t_u, u, t_y, y, band_hz=(plan.start_hz, plan.end_hz))
    result = Identification(
        plan=plan,
        chirp=chirp,
        estimator=estimator,
        feedback=core.feedback,
        fit=fit,
        command_samples=int(t_u.size),
        measurement_samples=int(t_y.size),
        rate_limited_fraction=_rate_limited(t_u - t0, u, ref, plan.duration_s),
        clock="simulated" if core.clock.is_simulated else "wall",
        min_tension_n=record.min_tension_n,
    )
    if core.twin is None:
        return result
    return _with_truth(core, result)


def _rate_limited(
    t_s: npt.NDArray[np.float64],
    u: npt.NDArray[np.float64],
    ref: npt.NDArray[np.float64],
    duration_s: float,
) -> float:
    """The share of the sweep's periods whose applied command is not the reference (the rate
    limit at work); the return to rest after a plain chirp is not part of the sweep."""
    during = t_s < duration_s
    if not np.any(during):
        return 0.0
    return float(np.mean(np.abs(u[during] - ref[during]) > 1e-9))


def _with_truth(core: BenchCore, result: Identification) -> Identification:
    """Add the twin's linearisation about the plan's operating bend and the fit's errors."""
    assert core.twin is not None
    allocator = core.controller.allocator

    def nuts_mm(u_rad: float) -> tuple[float, float]:
        cmd = allocator.allocate(u_rad)
        return cmd.positive_mm, cmd.negative_mm

    try:
        truth = core.twin.bending.linearised(nuts_mm, math.radians(result.plan.offset_deg))
    except ValueError as exc:
        return replace(result, truth_note=f"no linearisation of the twin: {exc}")
    fit = result.fit
    errors = {
        "gain": fit.gain / truth.gain - 1.0,
        "natural_frequency": fit.natural_frequency_hz / truth.natural_frequency_hz - 1.0,
        "damping_ratio": fit.damping_ratio / truth.damping_ratio - 1.0,
    }
    return replace(result, truth=truth, errors=errors)


class ExcitationRecorder:
    """Collects the applied command and the measurement from the bus while started."""

    def __init__(self, core: BenchCore, estimator: str) -> None:
        self._core = core
        self._topic = f"estimates/{estimator}"
        self._u: list[tuple[float, float, float]] = []
        self._y: list[tuple[float, float]] = []
        self._on = False
        self.min_tension_n: float | None = None

    def start(self) -> None:
        self._core.bus.subscribe("controller", self._on_control)
        self._core.bus.subscribe(self._topic, self._on_estimate)
        self._on = True

    def stop(self) -> None:
        if self._on:
            self._core.bus.unsubscribe("controller", self._on_control)
            self._core.bus.unsubscribe(self._topic, self._on_estimate)
            self._on = False

    def _on_control(self, _topic: str, rec: ControlRecord) -> None:
        if rec.command_deg is None or rec.reference_deg is None:
            return
        self._u.append((rec.host_time_s, rec.command_deg, rec.reference_deg))
        twin = self._core.twin
        if twin is not None:
            slack = min(twin.bending.forces_n)
            if self.min_tension_n is None or slack < self.min_tension_n:
                self.min_tension_n = slack

    def _on_estimate(self, _topic: str, rec: AngleEstimate) -> None:
        self._y.append((rec.host_time_s, rec.angle_deg))

    def commands(
        self, t0_s: float
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        a = _increasing(np.array(self._u, dtype=float).reshape(-1, 3), t0_s)
        return a[:, 0], a[:, 1], a[:, 2]

    def measurements(self, t0_s: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        a = _increasing(np.array(self._y, dtype=float).reshape(-1, 2), t0_s)
        return a[:, 0], a[:, 1]


def _increasing(rows: npt.NDArray[np.float64], t0_s: float) -> npt.NDArray[np.float64]:
    """Rows from ``t0_s`` on, one per time: a loop that is started again ticks twice at the
    instant it stopped, and the later record is the one that was applied."""
    rows = rows[rows[:, 0] >= t0_s]
    if rows.shape[0] == 0:
        return rows
    keep = np.append(np.diff(rows[:, 0]) > 0, True)
    return rows[keep]


def _command(core: BenchCore, name: str, args: dict[str, Any]) -> None:
    try:
        core.command(name, args)
    except CommandError as exc:
        raise IdentificationError(f"the bench refused {name!r}: {exc}") from None


def _check_running(core: BenchCore, during: str) -> None:
    ctl = core.controller
    if ctl.state is State.RUNNING:
        return
    why = f" ({ctl.fault.code}: {ctl.fault.message})" if ctl.fault is not None else ""
    raise IdentificationError(
        f"the controller left running during {during}: {ctl.state.value}{why}"
    )


def to_idle(core: BenchCore) -> None:
    """Stop and disarm whatever state the excitation left (a fault stays for the operator)."""
    for event in (Event.STOP, Event.DISARM):
        if core.controller.sm.can(event):
            try:
                core.command(event.value, {})
            except CommandError as exc:
                log.warning("after the identification, %s was refused: %s", event.value, exc)


def _until_fresh(core: BenchCore, estimator: str, timeout_s: float = FRESH_TIMEOUT_S) -> None:
    """Run the loop until ``estimator`` has a fresh estimate (trackers take a moment)."""
    limit = core.bench.file.controller.limits.stale_feedback_s
    start = core.clock.now()
    while True:
        est: AngleEstimate | None = core.bus.latest(f"estimates/{estimator}")
        now = core.clock.now()
        if est is not None and now - est.host_time_s <= limit:
            return
        if now - start > timeout_s:
            raise IdentificationError(
                f"no fresh estimate from {estimator!r} within {timeout_s:g} s of running the loop"
            )
        core.run_for(0.1)
