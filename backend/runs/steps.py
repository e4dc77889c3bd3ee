"""What each kind of plan step does on the bench, tick by tick.

A ``StepRunner`` is made for one concrete step (``backend.plans.expand``): ``begin`` issues its
commands, ``poll`` says each tick whether it is done (or raises ``StepFailedError``), ``hold`` keeps
the axes where they are for an immediate pause, ``resume`` re-establishes what it needs after
one, and ``cancel`` lets go of what it holds (a stop or an abort). Every action goes through the
core's commands, so that a recorded session has it on its ``commands`` topic and a replay
repeats it. Time is the step's *active* time: what it spent paused does not count.
"""

from __future__ import annotations

import concurrent.futures
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from backend.control.references import ReferenceSpec
from backend.control.states import State
from backend.experiments.identify import (
    ExcitationRecorder,
    Identification,
    IdentificationError,
    SysidPlan,
    conclude,
    excitation,
    measured_estimator,
    to_idle,
)
from backend.plans.model import (
    CalibrateStep,
    EventStep,
    HoldStep,
    HomeStep,
    InsertStep,
    RampStep,
    RecordStartStep,
    RecordStopStep,
    SetReferenceStep,
    SpinStep,
    SysidOptions,
    WaitAngleStep,
    WaitOperatorStep,
)
from backend.plans.validate import ConcreteStep
from backend.records import ControlRecord
from hardware.samples import FbgSample

if TYPE_CHECKING:
    from backend.runs.engine import RunContext

ARRIVED_MM = 0.02  # an insertion axis within this of its target has arrived (encoder: ~1 um)
ARRIVED_DEG = 0.2  # a spin axis, likewise
STILL_PER_S = 0.05  # and moves slower than this (unit/s)
MOVE_MARGIN_S = 5.0  # a move may take its nominal time twice over and this, then it has failed
PACE_EVERY_S = 0.05  # a move at a given speed: its target advanced this often
HOMING_TIMEOUT_S = 60.0


class StepFailedError(Exception):
    """The step cannot complete: the run fails with this message."""


class StepRunner:
    """One concrete step as it runs. ``closed_loop``: it needs the controller running on its
    feedback, so losing the feedback is an interlock during it."""

    closed_loop = False

    def __init__(self, ctx: RunContext, c: ConcreteStep) -> None:
        self.ctx = ctx
        self.c = c
        self.stats = StepStats()

    def begin(self, now: float) -> None:
        """Issue the step's commands."""

    def poll(self, now: float, active_s: float) -> bool:
        """True once the step is done; ``active_s``: its time so far, pauses left out."""
        return True

    def hold(self, now: float) -> None:
        """An immediate pause: keep the axes where they are."""

    def resume(self, now: float) -> None:
        """After a pause: re-issue what the step needs."""

    def cancel(self, now: float) -> None:
        """The run is stopping or aborting: let go of what the step holds."""

    def on_control(self, r: ControlRecord) -> None:
        self.stats.add(r)

    @property
    def prompt(self) -> str | None:
        return None


class StepStats:
    """What the controller measured while a step ran: the results table's columns."""

    def __init__(self) -> None:
        self.n = 0
        self.sum_deg = 0.0
        self.sum_sq_err = 0.0
        self.reference_deg: float | None = None
        self.result: dict[str, Any] | None = None  # what a calibration found

    def add(self, r: ControlRecord) -> None:
        if r.measured_deg is None or not math.isfinite(r.measured_deg):
            return
        self.n += 1
        self.sum_deg += r.measured_deg
        if r.reference_deg is not None:
            self.reference_deg = r.reference_deg
            self.sum_sq_err += (r.measured_deg - r.reference_deg) ** 2

    def row(self) -> dict[str, Any]:
        n = self.n
        return {
            "reference_deg": self.reference_deg,
            "measured_mean_deg": self.sum_deg / n if n else None,
            "error_rms_deg": math.sqrt(self.sum_sq_err / n)
            if n and self.reference_deg is not None
            else None,
            "samples": n,
            "result": self.result,
        }


# -- the controller ------------------------------------------------------------------------
class SetReference(StepRunner):
    closed_loop = True

    def __init__(self, ctx: RunContext, c: ConcreteStep) -> None:
        super().__init__(ctx, c)
        step = c.step
        assert isinstance(step, SetReferenceStep)
        self.spec = ReferenceSpec.model_validate(step.reference.model_dump())
        self.rest_s = self.spec.duration_s  # None: it runs on under the next steps

    def begin(self, now: float) -> None:
        self.ctx.follow(self.spec)

    def poll(self, now: float, active_s: float) -> bool:
        return self.rest_s is None or active_s >= self.rest_s


class Ramp(StepRunner):
    closed_loop = True

    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, RampStep)
        start = self.ctx.reference_now(now)
        self.duration_s = float(step.duration_s)
        spec = ReferenceSpec(
            waveform="csv", points=((0.0, start), (self.duration_s, float(step.to_deg)))
        )
        self.ctx.follow(spec)

    def poll(self, now: float, active_s: float) -> bool:
        return active_s >= self.duration_s


class Hold(StepRunner):
    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, HoldStep)
        self.duration_s = float(step.duration_s)
        self.closed_loop = self.ctx.controller_state() is State.RUNNING

    def poll(self, now: float, active_s: float) -> bool:
        return active_s >= self.duration_s


class WaitAngle(StepRunner):
    closed_loop = True

    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, WaitAngleStep)
        self.tolerance_deg = float(step.tolerance_deg)
        self.timeout_s = float(step.timeout_s)
        self.settle_s = float(step.settle_s)
        self._within_since: float | None = None
        self._last_error: float | None = None
        if self.ctx.controller_state() is not State.RUNNING:
            raise StepFailedError(
                "wait_angle needs the controller running on a reference (set_reference or "
                f"ramp first); it is {self.ctx.controller_state().value}"
            )

    def on_control(self, r: ControlRecord) -> None:
        super().on_control(r)
        if r.error_deg is not None:
            self._last_error = r.error_deg

    def poll(self, now: float, active_s: float) -> bool:
        err = self._last_error
        if err is not None and abs(err) <= self.tolerance_deg:
            if self._within_since is None:
                self._within_since = active_s
            if active_s - self._within_since >= self.settle_s:
                return True
        else:
            self._within_since = None
        if active_s >= self.timeout_s:
            last = "no measurement" if err is None else f"the last error {err:+.2f} deg"
            raise StepFailedError(
                f"the bend did not settle within {self.tolerance_deg:g} deg of the reference "
                f"in {self.timeout_s:g} s ({last})"
            )
        return False

    def resume(self, now: float) -> None:
        self._within_since = None


# -- the axes ------------------------------------------------------------------------------
class Move(StepRunner):
    """The insertion or spin axis to a target, at the drive's profile speed or a given one
    (then by a target advanced along the way every ``PACE_EVERY_S``)."""

    def __init__(self, ctx: RunContext, c: ConcreteStep) -> None:
        super().__init__(ctx, c)
        step = c.step
        if isinstance(step, InsertStep):
            self.role, self.target = "insertion", float(step.depth_mm)
            speed, self.arrived = step.speed_mm_s, ARRIVED_MM
        else:
            assert isinstance(step, SpinStep)
            self.role, self.target = "spin", float(step.angle_deg)
            speed, self.arrived = step.speed_deg_s, ARRIVED_DEG
        self.speed = None if speed is None else float(speed)
        self.axis = ctx.axis_of(self.role)
        self._from = 0.0  # where the paced move (re)started, and when (active time)
        self._t0: float | None = None
        self._aim: float | None = None
        self._paced_at = -math.inf

    def begin(self, now: float) -> None:
        m = self.ctx.motor(self.axis)
        self._from = m.position
        profile = self.ctx.profile_speed(self.axis)
        speed = self.speed or profile
        self.limit_s = (
            2.0 * abs(self.target - m.position) / speed + MOVE_MARGIN_S if speed else math.inf
        )
        if not m.enabled:
            self.ctx.axis(self.axis, "enable")
        if self.speed is None:
            self._aim_at(self.target)

    def _aim_at(self, aim: float) -> None:
        if aim != self._aim:
            self.ctx.axis(self.axis, "move", position=aim)
            self._aim = aim

    def _pace(self, active_s: float) -> None:
        """A move at ``speed``: the target so far along from where it (re)started."""
        if self._t0 is None:
            self._t0, self._from = active_s, self.ctx.motor(self.axis).position
        if active_s - self._paced_at < PACE_EVERY_S and self._aim is not None:
            return
        self._paced_at = active_s
        dist = self.target - self._from
        assert self.speed is not None
        done = min(abs(dist), self.speed * (active_s - self._t0))
        self._aim_at(self._from + math.copysign(done, dist))

    def poll(self, now: float, active_s: float) -> bool:
        m = self.ctx.motor(self.axis)
        if m.fault is not None:
            raise StepFailedError(f"{self.axis} faulted during the move: {m.fault}")
        if self.speed is not None and self._aim != self.target:
            self._pace(active_s)
            return False
        if abs(m.position - self.target) <= self.arrived and abs(m.velocity) < STILL_PER_S:
            return True
        if active_s > self.limit_s:
            raise StepFailedError(
                f"{self.axis} did not reach {self.target:g} {m.unit} in {self.limit_s:.1f} s "
                f"(it is at {m.position:.3f} {m.unit})"
            )
        return False

    def hold(self, now: float) -> None:
        m = self.ctx.motor(self.axis)
        self.ctx.axis(self.axis, "move", position=m.position)  # hold where it is
        self._aim = m.position

    def resume(self, now: float) -> None:
        m = self.ctx.motor(self.axis)
        if not m.enabled:
            self.ctx.axis(self.axis, "enable")
        self._aim = None
        if self.speed is None:
            self._aim_at(self.target)
        else:  # on from where it held, at the same speed
            self._t0, self._paced_at = None, -math.inf

    def cancel(self, now: float) -> None:
        m = self.ctx.bus_motor(self.axis)
        if m is not None and m.enabled:
            self.ctx.axis(self.axis, "quick_stop", check=False)


class Home(StepRunner):
    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, HomeStep)
        self.axes = list(step.axes)
        self._current: str | None = None
        self._seen_homing = False
        self._started_s = 0.0

    def poll(self, now: float, active_s: float) -> bool:
        if self._current is None:
            if not self.axes:
                return True
            self._current = self.axes.pop(0)
            self.ctx.axis(self._current, "home")
            self._seen_homing = False
            self._started_s = active_s
            return False
        m = self.ctx.motor(self._current)
        if m.homing.startswith("failed"):
            raise StepFailedError(f"homing {self._current}: {m.homing}")
        if m.homing == "homing":
            self._seen_homing = True
        elif m.homing == "homed" and (self._seen_homing or active_s - self._started_s > 1.0):
            self._current = None
            return not self.axes
        if active_s - self._started_s > HOMING_TIMEOUT_S:
            raise StepFailedError(f"{self._current} did not home within {HOMING_TIMEOUT_S:g} s")
        return False

    def hold(self, now: float) -> None:
        if self._current is not None:
            self.ctx.axis(self._current, "quick_stop", check=False)

    def resume(self, now: float) -> None:
        if self._current is not None:  # homing starts over
            self.axes.insert(0, self._current)
            self._current = None

    cancel = hold


# -- the session ---------------------------------------------------------------------------
class RecordStart(StepRunner):
    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, RecordStartStep)
        self.ctx.start_recording(step.name, step.notes)


class RecordStop(StepRunner):
    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, RecordStopStep)
        self.ctx.stop_recording(step.notes)


class Mark(StepRunner):
    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, EventStep)
        params = ", ".join(f"{k}={v:g}" for k, v in self.c.params.items())
        note = "; ".join(x for x in (step.note, params) if x)
        self.ctx.command("event", {"label": step.label, "note": note})


class WaitOperator(StepRunner):
    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, WaitOperatorStep)
        self.text = step.prompt
        self.timeout_s = None if step.timeout_s is None else float(step.timeout_s)
        self.confirmed = False

    @property
    def prompt(self) -> str | None:
        return None if self.confirmed else self.text

    def poll(self, now: float, active_s: float) -> bool:
        if self.confirmed:
            return True
        if self.timeout_s is not None and active_s >= self.timeout_s:
            raise StepFailedError(
                f"no operator confirmed {self.text!r} within {self.timeout_s:g} s"
            )
        return False


class FbgBaseline(StepRunner):
    """The FBG needle's unstrained reference peaks: the mean of every peak set over
    ``duration_s`` (seed 001: the shifts are measured from these), given to the estimator."""

    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, CalibrateStep)
        self.estimator = self.ctx.fbg_estimator(step.estimator)
        self.duration_s = float(step.measuring_s)
        self.topic = self.ctx.fbg_topic(self.estimator)
        self._sum: list[np.ndarray] | None = None
        self._n = 0
        self.ctx.subscribe(self.topic, self._on_fbg)

    def _on_fbg(self, _topic: str, s: FbgSample) -> None:
        chans = [np.asarray(c, dtype=np.float64) for c in s.wavelengths_nm]
        if self._sum is None:
            self._sum = [c.copy() for c in chans]
        elif [c.shape for c in chans] == [c.shape for c in self._sum]:
            for i, c in enumerate(chans):
                self._sum[i] += c
        else:
            return  # a peak set with other counts: not averaged with the rest
        self._n += 1

    def poll(self, now: float, active_s: float) -> bool:
        if active_s < self.duration_s:
            return False
        self.ctx.unsubscribe(self.topic, self._on_fbg)
        if self._sum is None or self._n == 0:
            raise StepFailedError(f"no FBG peaks on {self.topic} in {self.duration_s:g} s")
        reference = [(acc / self._n).tolist() for acc in self._sum]
        self.ctx.set_fbg_reference(self.estimator, reference)
        self.stats.n = self._n
        return True

    def cancel(self, now: float) -> None:
        self.ctx.unsubscribe(self.topic, self._on_fbg)


class Sysid(StepRunner):
    """A system identification inside a plan (seed 000 section 2.4, ``needlebench sysid``'s
    procedure): the bend command held at the offset for ``settle_s``, then the chirp, open loop,
    recorded; then the controller idle again, the second-order plant fitted off the loop's
    thread and given to the disturbance observer as its nominal plant. Paused mid-sweep, it
    starts over on resume (a sweep with a gap in it identifies nothing)."""

    def begin(self, now: float) -> None:
        step = self.c.step
        assert isinstance(step, CalibrateStep)
        o = step.sysid or SysidOptions()
        self.plan = SysidPlan(
            offset_deg=float(o.offset_deg),
            start_hz=float(o.start_hz),
            end_hz=float(o.end_hz),
            duration_s=float(step.measuring_s),
            amplitude_deg=None if o.amplitude_deg is None else float(o.amplitude_deg),
            envelope=o.envelope,
            method=o.method,
            settle_s=float(o.settle_s),
            estimator=step.estimator,
        )
        core = self.ctx.core
        try:
            self.chirp = excitation(core.bench, self.plan)
            self.estimator = measured_estimator(core, self.plan.estimator)
        except (IdentificationError, ValueError) as exc:
            raise StepFailedError(str(exc)) from None
        state = self.ctx.controller_state()
        if state is not State.IDLE:
            raise StepFailedError(
                f"an identification starts from idle; the controller is {state.value}"
            )
        self.record = ExcitationRecorder(core, self.estimator)
        self._restart(0.0)

    def _restart(self, active_s: float) -> None:
        self.record.stop()
        self.record = ExcitationRecorder(self.ctx.core, self.estimator)
        self._phase, self._since = "settle", active_s
        self._pending_restart = False
        self.ctx.command("excite", {"waveform": "constant", "offset_deg": self.plan.offset_deg})
        self._fit: concurrent.futures.Future[Identification] | None = None

    def poll(self, now: float, active_s: float) -> bool:
        if self._pending_restart:
            self._restart(active_s)
        p = self.plan
        if self._phase == "settle" and active_s - self._since >= p.settle_s:
            self.record.start()
            self._t0 = now
            self.ctx.command("excite", self.chirp.command())
            self._phase, self._since = "sweep", active_s
        elif self._phase == "sweep" and active_s - self._since >= p.duration_s + p.tail_s:
            self.record.stop()
            to_idle(self.ctx.core)
            pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sysid-fit")
            self._fit = pool.submit(
                conclude, self.ctx.core, p, self.chirp, self.estimator, self.record, self._t0
            )
            pool.shutdown(wait=False)
            self._phase = "fit"
        elif self._phase == "fit" and self._fit is not None and self._fit.done():
            try:
                result = self._fit.result()
            except (IdentificationError, ValueError) as exc:
                raise StepFailedError(f"the fit: {exc}") from None
            ctl = self.ctx.core.controller
            plant = result.plant(identified=f"{result.describe()} (run step {self.c.path})")
            self.ctx.command(
                "set_observer",
                {"enabled": ctl.observer_enabled, "plant": plant.model_dump(mode="json")},
            )
            self.stats.result = result.fit.as_dict()
            return True
        return False

    def resume(self, now: float) -> None:
        if self._phase != "fit":
            self._pending_restart = True

    def cancel(self, now: float) -> None:
        self.record.stop()


RUNNERS: dict[str, Callable[[RunContext, ConcreteStep], StepRunner]] = {
    "set_reference": SetReference,
    "ramp": Ramp,
    "hold": Hold,
    "wait_angle": WaitAngle,
    "insert": Move,
    "spin": Move,
    "home": Home,
    "record_start": RecordStart,
    "record_stop": RecordStop,
    "event": Mark,
    "wait_operator": WaitOperator,
}


def runner_for(ctx: RunContext, c: ConcreteStep) -> StepRunner:
    step = c.step
    if isinstance(step, CalibrateStep):
        return FbgBaseline(ctx, c) if step.what == "fbg_baseline" else Sysid(ctx, c)
    return RUNNERS[step.step](ctx, c)
