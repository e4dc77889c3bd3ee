"""The run engine (issue 9): a queue of validated plans, executed step by step on the bench
core's loop thread, with pause, resume, stop and abort, and interlocks that suspend a run.

It lives in the core process and acts only through the core's commands (``BenchCore.command``),
so a recorded session carries everything it did. Each tick (after the controller's) it checks
the interlocks, then advances the current step (``backend.runs.steps``). The states and their
transitions are ``backend.runs.states``.

Interlocks, checked every tick while a run is active:

    estop          the controller was e-stopped: the run aborts, whatever the plan says
    <fault code>   the controller tripped (``stale_feedback``, ``tendon_force``,
                   ``current_limit``, ``bend_limit``, ``device_error``...): the core has made
                   the drives safe already; the run pauses or aborts (the plan's
                   ``on_interlock``). Resuming needs the fault reset first, and re-sets the
                   reference the plan was following (a resting one starts over)
    axis_fault     a drive the plan uses reports a fault
    lost_feedback  a closed-loop step's feedback is older than ``stale_feedback_s``
    controller     a closed-loop step found the controller no longer running (an operator
                   stopped it by hand)
    watchdog       the control lock holder's heartbeat lapsed (``halt_motion``)

Every run ends with the bench made safe (controller stopped and disarmed: the tendon drives
powered off, their self-locking lead screws holding the tendons; insertion and spin stopped),
and a recording the run started stopped, so its session is complete. What the run did is kept
(plan, events, a results row per step) and written to ``data_dir/runs/<id>/``.
"""

from __future__ import annotations

import csv
import functools
import itertools
import json
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from backend.control.references import ReferenceSpec
from backend.control.states import Event, State
from backend.core.bench import BenchCore, CommandError
from backend.plans import ConcreteStep, Plan, expand
from backend.plans.validate import PlanError
from backend.recording.writer import Attachment
from backend.records import ControlRecord
from backend.runs.states import (
    ACTIVE,
    RunEvent,
    RunState,
    RunTransitionError,
    allowed_events,
    next_state,
)
from backend.runs.steps import StepFailedError, StepRunner, runner_for
from hardware.samples import MotorSample

log = logging.getLogger(__name__)

KEEP_RUNS = 50  # finished runs kept in memory (their files stay on disk)
TELEMETRY_EVENTS = 20
MAX_QUEUE = 100


RUN_OWNS = frozenset(
    {"set_reference", "excite", "set_gains", "set_observer", "set_feedback", "axis"}
)


class EngineError(Exception):
    """A request the engine refuses; ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int = 409) -> None:
        self.status = status
        super().__init__(message)


@dataclass
class QueueItem:
    id: str
    plan: Plan
    steps: list[ConcreteStep]
    added_at_epoch_s: float
    estimated_duration_s: float | None = None  # the validation's upper bound

    def summary(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.plan.name,
            "plan": self.plan.model_dump(mode="json"),
            "added_at_epoch_s": self.added_at_epoch_s,
            "step_count": len(self.steps),
            "estimated_duration_s": self.estimated_duration_s,
        }


@dataclass
class Run:
    id: str
    item: QueueItem
    started_s: float
    started_at_epoch_s: float = field(default_factory=time.time)
    finished_at_epoch_s: float | None = None
    outcome: str | None = None  # completed | stopped | aborted | failed
    error: str | None = None
    index: int = 0  # the step running (or next)
    events: list[dict[str, Any]] = field(default_factory=list)
    results: list[dict[str, Any]] = field(default_factory=list)
    session: str | None = None
    files: dict[str, str] = field(default_factory=dict)

    @property
    def steps(self) -> list[ConcreteStep]:
        return self.item.steps


class RunContext:
    """What a step may do to the bench: the core's commands and readings, failures as
    ``StepFailedError``. One per engine; the steps of every run share it."""

    def __init__(self, core: BenchCore, engine: RunEngine) -> None:
        self.core = core
        self.engine = engine

    def command(self, name: str, args: dict[str, Any], check: bool = True) -> dict[str, Any]:
        self.engine.acting = True
        try:
            return self.core.command(name, args)
        except CommandError as exc:
            if not check:
                log.warning("run: %s refused: %s", name, exc)
                return {}
            raise StepFailedError(f"the bench refused {name}: {exc}") from None
        finally:
            self.engine.acting = False

    def follow(self, spec: ReferenceSpec) -> None:
        """Close the loop on ``spec`` (arming and starting the controller as needed)."""
        self.command("set_reference", spec.model_dump(mode="json"))
        self.engine.reference = spec

    def reference_now(self, now: float) -> float:
        """Where the reference is now; without one, the measured bend (else 0)."""
        ctl = self.core.controller
        value = ctl.reference_at(now)
        if value is None and ctl.last is not None and ctl.last.measured_deg is not None:
            value = ctl.last.measured_deg
        return float(value) if value is not None and math.isfinite(value) else 0.0

    def controller_state(self) -> State:
        return self.core.controller.state

    def axis_of(self, role: str) -> str:
        name = getattr(self.core.bench.file.axes, role)
        if name is None:
            raise StepFailedError(f"this bench has no {role} axis")
        return str(name)

    def bus_motor(self, name: str) -> MotorSample | None:
        handle = self.core.devices.get(name)
        return None if handle is None else self.core.bus.latest(handle.topic)

    def motor(self, name: str) -> MotorSample:
        m = self.bus_motor(name)
        if m is None:
            raise StepFailedError(f"{name} has not reported its state")
        return m

    def profile_speed(self, name: str) -> float | None:
        v = getattr(self.core.bench.device_params.get(name), "profile_speed", None)
        return float(v) if v else None

    def axis(self, name: str, action: str, check: bool = True, **extra: float) -> None:
        self.command("axis", {"name": name, "action": action, **extra}, check=check)

    def start_recording(self, name: str | None, notes: str) -> None:
        self.engine.start_recording(name, notes)

    def stop_recording(self, notes: str) -> None:
        self.engine.stop_recording(notes)

    def fbg_estimator(self, name: str | None) -> str:
        shapes = {e.name: e for e in self.core.shape_estimators}
        if name is None and len(shapes) == 1:
            return next(iter(shapes))
        if name not in shapes:
            raise StepFailedError(
                f"no FBG shape estimator {name!r} (estimators: {', '.join(shapes)})"
            )
        return str(name)

    def fbg_topic(self, estimator: str) -> str:
        for h in self.core.devices.values():
            if any(getattr(e, "name", None) == estimator for e in h.estimators):
                return h.topic
        raise StepFailedError(f"no device feeds the FBG estimator {estimator!r}")

    def set_fbg_reference(self, estimator: str, reference_nm: list[list[float]]) -> None:
        est = next(e for e in self.core.shape_estimators if e.name == estimator)
        try:
            est.set_reference(reference_nm)
        except ValueError as exc:
            raise StepFailedError(str(exc)) from None

    def subscribe(self, topic: str, callback: Callable[[str, Any], None]) -> None:
        self.core.bus.subscribe(topic, callback)

    def unsubscribe(self, topic: str, callback: Callable[[str, Any], None]) -> None:
        self.core.bus.unsubscribe(topic, callback)


class RunEngine:
    """The queue and the run of one bench core. Its methods run on the loop thread (as the
    core's command handlers and after-tick hook)."""

    def __init__(self, core: BenchCore, out_dir: Path | None) -> None:
        self.core = core
        self.out_dir = out_dir
        self.ctx = RunContext(core, self)
        self.state = RunState.IDLE
        self.queue: list[QueueItem] = []
        self.runs: dict[str, Run] = {}
        self.run: Run | None = None
        self.runner: StepRunner | None = None
        self.reference: ReferenceSpec | None = None  # what the plan has the controller follow
        self.interlock: dict[str, str] | None = None
        self._processing = False  # go on with the queue after a run completes
        self._active_s = 0.0  # the current step's time, pauses left out
        self._step_started_s = 0.0
        self._prev_now: float | None = None
        self._paused_controller = False
        self._recording: str | None = None  # the session this run started
        self._events: deque[dict[str, Any]] = deque(maxlen=TELEMETRY_EVENTS)
        self._event_seq = itertools.count(1)
        self._queue_ids = itertools.count(1)
        self._run_ids = itertools.count(1)
        self._writers: list[threading.Thread] = []
        self.acting = False  # the engine's own command is under way
        core.bus.subscribe("controller", self._on_control)
        core.command_guards.append(self._guard)

    def _guard(self, name: str, args: dict[str, Any]) -> str | None:
        """While a run is active it owns the bench: an operator may stop, pause or e-stop the
        controller (interlocks the run answers), not set references, gains or move axes."""
        if self.acting or self.state not in ACTIVE or name not in RUN_OWNS:
            return None
        assert self.run is not None
        return (
            f"run {self.run.id} ({self.run.item.plan.name!r}) is {self.state.value} and owns the "
            f"bench: {name} is refused until it ends (pause, stop or abort it)"
        )

    # -- the queue -------------------------------------------------------------------------
    def add(self, args: dict[str, Any]) -> dict[str, Any]:
        """Queue a plan (already validated against this bench by the web side; parsed and
        expanded again here, so that nothing unchecked runs)."""
        if len(self.queue) >= MAX_QUEUE:
            raise EngineError(f"the queue is full ({MAX_QUEUE} plans)")
        try:
            plan = Plan.model_validate(args.get("plan"))
            steps = expand(plan)
        except ValidationError as exc:
            raise EngineError(f"not a plan: {exc.errors()[0]['msg']}", status=422) from None
        except PlanError as exc:
            raise EngineError(str(exc), status=422) from None
        estimate = args.get("estimated_duration_s")
        item = QueueItem(
            f"q-{next(self._queue_ids)}",
            plan,
            steps,
            time.time(),
            float(estimate) if isinstance(estimate, int | float) else None,
        )
        self.queue.append(item)
        return item.summary()

    def remove(self, item_id: object) -> dict[str, Any]:
        for i, item in enumerate(self.queue):
            if item.id == item_id:
                del self.queue[i]
                return item.summary()
        raise EngineError(f"no queued plan {item_id!r}", status=404)

    def queue_status(self) -> dict[str, Any]:
        return {"items": [q.summary() for q in self.queue], "engine": self.status()}

    # -- requests --------------------------------------------------------------------------
    def request(self, now: float, event: RunEvent, args: dict[str, Any]) -> dict[str, Any]:
        try:
            if event is RunEvent.START:
                self._start(now)
            elif event in (RunEvent.PAUSE, RunEvent.PAUSE_NOW):
                self._pause(now, event, None)
            elif event is RunEvent.RESUME:
                self._resume(now)
            elif event is RunEvent.STOP:
                self._stop(now)
            elif event is RunEvent.ABORT:
                self._abort(now, "aborted", str(args.get("reason") or "aborted by the operator"))
            elif event is RunEvent.RESET:
                self._fire(RunEvent.RESET)
                self.interlock = None
                self._note(now, "reset", "the engine is idle again")
        except RunTransitionError as exc:
            raise EngineError(str(exc)) from None
        return self.status()

    def confirm(self, now: float, args: dict[str, Any]) -> dict[str, Any]:
        run, runner = self.run, self.runner
        wanted = args.get("run_id")
        if run is None or runner is None or runner.prompt is None:
            raise EngineError("no step is waiting for an operator")
        if wanted is not None and wanted != run.id:
            raise EngineError(f"run {wanted!r} is not the one waiting (that is {run.id})")
        self._note(now, "confirmed", f"the operator confirmed {runner.prompt!r}")
        runner.confirmed = True  # type: ignore[attr-defined]
        return self.status()

    def halt_motion(self, now: float, reason: str) -> dict[str, Any]:
        """The watchdog's action (the control lock's heartbeat lapsed): motion stops now."""
        if self.state in (RunState.RUNNING, RunState.PAUSING, RunState.RESUMING):
            self._pause(now, RunEvent.PAUSE_NOW, {"name": "watchdog", "reason": reason})
        elif self.core.controller.state is State.RUNNING:
            self.ctx.command(Event.PAUSE.value, {}, check=False)
        for role in ("insertion", "spin"):
            name = getattr(self.core.bench.file.axes, role)
            m = None if name is None else self.ctx.bus_motor(name)
            if m is not None and m.enabled and abs(m.velocity) > 0:
                self.ctx.axis(name, "move", check=False, position=m.position)
        return self.status()

    def _start(self, now: float) -> None:
        if self.state is not RunState.IDLE:
            raise RunTransitionError(self.state, RunEvent.START)
        if not self.queue:
            raise EngineError("the queue is empty: add a plan first")
        ctl = self.core.controller
        if ctl.state in (State.FAULTED, State.ESTOPPED):
            raise EngineError(f"the controller is {ctl.state.value}: reset it before a run")
        self._processing = True
        self._begin_run(now)

    def _begin_run(self, now: float) -> None:
        item = self.queue.pop(0)
        run_id = f"run-{time.strftime('%Y%m%d-%H%M%S')}-{next(self._run_ids)}"
        self.run = Run(run_id, item, started_s=now)
        self.runs[run_id] = self.run
        while len(self.runs) > KEEP_RUNS:
            del self.runs[next(iter(self.runs))]
        self.runner, self.reference, self.interlock = None, None, None
        self._paused_controller = False
        self._recording = None
        self._fire(RunEvent.START)
        self._note(now, "started", f"{item.plan.name!r}: {len(item.steps)} steps")

    def _pause(self, now: float, event: RunEvent, interlock: dict[str, str] | None) -> None:
        self._fire(event)
        if interlock is not None:
            self.interlock = interlock
        if self.state is RunState.PAUSED:
            self._hold(now)
            why = f" by {interlock['name']}: {interlock['reason']}" if interlock else ""
            self._note(now, "paused", f"paused mid-step, the axes holding{why}")
        else:
            self._note(now, "pausing", "pausing at the end of the step")

    def _hold(self, now: float) -> None:
        if self.runner is not None:
            try:
                self.runner.hold(now)
            except StepFailedError as exc:
                log.warning("run: holding the step: %s", exc)
        if self.core.controller.state is State.RUNNING:
            self.ctx.command(Event.PAUSE.value, {}, check=False)
            self._paused_controller = self.core.controller.state is State.PAUSED

    def _resume(self, now: float) -> None:
        if self.state is RunState.PAUSING:
            self._fire(RunEvent.RESUME)
            self._note(now, "resumed", "the pause was called off before the step ended")
            return
        if self.state is not RunState.PAUSED:
            raise RunTransitionError(self.state, RunEvent.RESUME)
        ctl = self.core.controller
        if ctl.state in (State.FAULTED, State.ESTOPPED):
            what = f" ({ctl.fault.code}: {ctl.fault.message})" if ctl.fault else ""
            raise EngineError(
                f"the controller is {ctl.state.value}{what}: reset it before resuming"
            )
        faulted = self._axis_faults()
        if faulted:
            raise EngineError(f"{faulted}: reset the drive before resuming")
        self._fire(RunEvent.RESUME)
        self.interlock = None
        try:
            if ctl.state is State.PAUSED and self._paused_controller:
                self.ctx.command(Event.RESUME.value, {})
            elif self.reference is not None and ctl.state in (State.IDLE, State.ARMED):
                self.ctx.follow(self.reference)  # after a fault and its reset: start over
            self._paused_controller = False
            if self.runner is not None:
                self.runner.resume(now)
        except StepFailedError as exc:
            self._fail(now, f"resuming: {exc}")
            return
        self._note(now, "resuming", "re-establishing the step")

    def _stop(self, now: float) -> None:
        before = self.state
        self._fire(RunEvent.STOP)
        self._processing = False
        if before is RunState.PAUSED or self.runner is None:
            self._finish(now, "stopped", None)  # nothing left to finish
        else:
            self._note(now, "stopping", "stopping at the end of the step")

    def _abort(self, now: float, outcome: str, error: str) -> None:
        self._fire(RunEvent.ABORT)
        self._processing = False
        assert self.run is not None
        self.run.outcome, self.run.error = outcome, error
        self._make_safe(now)  # safe now: not at the end of the step, not at the next tick
        self._note(now, "aborting", error)

    def _fail(self, now: float, error: str) -> None:
        log.warning("run %s failed: %s", self.run.id if self.run else "?", error)
        self._abort(now, "failed", error)

    # -- the tick --------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        prev, self._prev_now = self._prev_now, now
        if self.run is None:
            if self.state is RunState.IDLE and self._processing and self.queue:
                self._begin_run(now)
            elif not self.queue:
                self._processing = False
            return
        if self.state is RunState.ABORTING:
            if self._safe():
                self._fire(RunEvent.SAFE)
                assert self.run.outcome is not None
                self._end(now, self.run.outcome, self.run.error)
            return
        self._check_interlocks(now)
        if self.state in (RunState.RUNNING, RunState.PAUSING, RunState.STOPPING):
            if prev is not None and self.runner is not None:
                self._active_s += now - prev
            try:
                self._advance(now)
            except StepFailedError as exc:
                self._fail(now, f"step {self._step_label()}: {exc}")
        elif self.state is RunState.RESUMING and self._resumed(now):
            self._fire(RunEvent.RESUMED)
            self._note(now, "running", "resumed")

    def _advance(self, now: float) -> None:
        run = self.run
        assert run is not None
        if self.runner is None:
            if run.index >= len(run.steps):
                self._finish(now, "completed", None)
                return
            self._begin_step(now)
        assert self.runner is not None
        if not self.runner.poll(now, self._active_s):
            return
        self._end_step(now, "done")
        run.index += 1
        if self.state is RunState.STOPPING:
            self._finish(now, "stopped", None)
        elif run.index >= len(run.steps):
            self._finish(now, "completed", None)
        elif self.state is RunState.PAUSING:
            self._fire(RunEvent.BOUNDARY)
            self._hold(now)
            self._note(now, "paused", f"paused before step {run.index + 1}")
        else:
            self._begin_step(now)

    def _begin_step(self, now: float) -> None:
        run = self.run
        assert run is not None
        c = run.steps[run.index]
        self._active_s = 0.0
        self._step_started_s = now
        self.runner = runner_for(self.ctx, c)
        self._note(now, "step", f"{self._step_label()} {c.step.step} ({c.path})", quiet=True)
        self.runner.begin(now)

    def _end_step(self, now: float, outcome: str) -> None:
        run, runner = self.run, self.runner
        if run is None or runner is None:
            return
        c = runner.c
        run.results.append(
            {
                "index": run.index,
                "path": c.path,
                "kind": c.step.step,
                "params": dict(c.params),
                "started_s": self._step_started_s,
                "ended_s": now,
                "active_s": self._active_s,
                "outcome": outcome,
                **runner.stats.row(),
            }
        )
        self.runner = None

    def _step_label(self) -> str:
        run = self.run
        return "-" if run is None else f"{run.index + 1}/{len(run.steps)}"

    def _resumed(self, now: float) -> bool:
        runner = self.runner
        needs_loop = self.reference is not None or (runner is not None and runner.closed_loop)
        if not needs_loop:
            return True
        if self.core.controller.state is not State.RUNNING:
            return False
        return self._feedback_age(now) is not None

    def _finish(self, now: float, outcome: str, error: str | None) -> None:
        """The run ended of itself or by a stop: the bench is made safe, the run is over."""
        if self.state in (RunState.RUNNING, RunState.PAUSING, RunState.STOPPING):
            self._make_safe(now)
            self._fire(RunEvent.FINISHED)
        self._end(now, outcome, error)

    def _end(self, now: float, outcome: str, error: str | None) -> None:
        run = self.run
        assert run is not None
        if self.runner is not None:
            self.runner.cancel(now)
            self._end_step(now, outcome)
        run.outcome, run.error = outcome, error
        run.finished_at_epoch_s = time.time()
        self._note(now, outcome, error or f"{len(run.results)} of {len(run.steps)} steps done")
        if self._recording is not None:
            self.stop_recording(f"run {run.id} {outcome}" + (f": {error}" if error else ""))
        self._write_files(run)
        self.run = None
        self.reference = None
        if outcome != "completed":
            self._processing = False

    def _make_safe(self, now: float) -> None:
        """Stop the run's motion now: the step let go of, the controller stopped and disarmed
        (the core powers the tendon drives off in the same call), insertion and spin stopped."""
        if self.runner is not None:
            try:
                self.runner.cancel(now)
            except StepFailedError as exc:
                log.warning("run: cancelling the step: %s", exc)
        for event in (Event.STOP, Event.DISARM):
            if self.core.controller.sm.can(event):
                self.ctx.command(event.value, {}, check=False)
        for role in ("insertion", "spin"):
            name = getattr(self.core.bench.file.axes, role)
            m = None if name is None else self.ctx.bus_motor(name)
            if name is not None and m is not None and m.enabled:
                self.ctx.axis(name, "quick_stop", check=False)
        self.reference = None
        self._paused_controller = False

    def _safe(self) -> bool:
        return self.core.controller.state not in (State.RUNNING, State.PAUSED, State.ARMED)

    # -- interlocks ------------------------------------------------------------------------
    def _check_interlocks(self, now: float) -> None:
        if self.state not in ACTIVE or self.run is None:
            return
        found = self._interlock(now)
        if found is None:
            return
        name, reason = found
        if self.state is RunState.PAUSED and name != "estop":
            return  # already holding; the operator sees it on resume
        self._note(now, "interlock", f"{name}: {reason}")
        if name == "estop" or self.run.item.plan.on_interlock == "abort":
            self.interlock = {"name": name, "reason": reason}
            self._abort(now, "aborted", f"interlock {name}: {reason}")
        elif self.state is not RunState.STOPPING:
            self._pause(now, RunEvent.PAUSE_NOW, {"name": name, "reason": reason})
        else:
            self._abort(now, "aborted", f"interlock {name} while stopping: {reason}")

    def _interlock(self, now: float) -> tuple[str, str] | None:
        ctl = self.core.controller
        if ctl.state is State.ESTOPPED:
            return "estop", ctl.fault.message if ctl.fault else "emergency stop"
        if ctl.state is State.FAULTED:
            fault = ctl.fault
            return (fault.code, fault.message) if fault else ("fault", "the controller faulted")
        faulted = self._axis_faults()
        if faulted:
            return "axis_fault", faulted
        runner = self.runner
        if (
            runner is not None
            and runner.closed_loop
            and self.state in (RunState.RUNNING, RunState.PAUSING, RunState.STOPPING)
        ):
            if ctl.state is not State.RUNNING:
                return "controller", f"the controller is {ctl.state.value}, not running"
            age = self._feedback_age(now)
            limit = self.core.bench.file.controller.limits.stale_feedback_s
            if age is None or age > limit:
                seen = "none" if age is None else f"{age:.2f} s old"
                return "lost_feedback", f"feedback {self.core.feedback!r}: {seen}"
        return None

    def _axis_faults(self) -> str | None:
        names = [*self.core.axis_roles]
        for name in names:
            m = self.ctx.bus_motor(name)
            if m is not None and m.fault is not None:
                return f"{name}: {m.fault}"
        return None

    def _feedback_age(self, now: float) -> float | None:
        fb = self.core.bus.latest(f"estimates/{self.core.feedback}")
        return None if fb is None else now - fb.host_time_s

    # -- recording -------------------------------------------------------------------------
    def start_recording(self, name: str | None, notes: str) -> None:
        run = self.run
        assert run is not None
        session = name or f"{run.id}-{_slug(run.item.plan.name)}"
        plan_json = run.item.plan.model_dump_json(indent=2).encode()
        try:
            self.core.start_recording(
                session,
                {"notes": notes, "run": run.id, "plan": run.item.plan.name},
                [
                    Attachment(
                        f"plan/{_slug(run.item.plan.name)}.json", "application/json", plan_json
                    )
                ],
            )
        except CommandError as exc:
            raise StepFailedError(f"recording {session!r}: {exc}") from None
        self._recording = run.session = session

    def stop_recording(self, notes: str) -> None:
        if self.core.recorder is None:
            self._recording = None
            raise StepFailedError("no recording is running to stop")
        try:
            self.core.command("recording_stop", {"notes": notes})
        except CommandError as exc:
            raise StepFailedError(f"stopping the recording: {exc}") from None
        finally:
            self._recording = None

    # -- records and status ----------------------------------------------------------------
    def _on_control(self, _topic: str, r: ControlRecord) -> None:
        if self.runner is not None and self.state in (
            RunState.RUNNING,
            RunState.PAUSING,
            RunState.STOPPING,
        ):
            self.runner.on_control(r)

    def _fire(self, event: RunEvent) -> None:
        self.state = next_state(self.state, event)

    def _note(self, now: float, kind: str, message: str, quiet: bool = False) -> None:
        """A run event: in the run's list, on the telemetry, and (unless ``quiet``) on the
        ``events`` topic, so that a recorded session has it."""
        run = self.run
        ev = {"seq": next(self._event_seq), "t_s": now, "kind": kind, "message": message}
        if run is not None:
            ev["run_id"] = run.id
            run.events.append(ev)
        self._events.append(ev)
        if not quiet:
            log.info("run %s: %s: %s", run.id if run else "-", kind, message)
        if self.core.recorder is not None:
            label = f"run {kind}"
            self.ctx.command("event", {"label": label, "note": message[:2000]}, check=False)

    def status(self) -> dict[str, Any]:
        runner = self.runner
        return {
            "state": self.state.value,
            "run_id": None if self.run is None else self.run.id,
            "queue_length": len(self.queue),
            "prompt": None if runner is None else runner.prompt,
            "interlock": self.interlock,
            "allowed": [e.value for e in allowed_events(self.state)],
        }

    def summary(self, run: Run) -> dict[str, Any]:
        n = len(run.steps)
        active = run is self.run
        current = None
        if active and self.runner is not None:
            c = self.runner.c
            current = {"index": run.index, "path": c.path, "kind": c.step.step, "params": c.params}
        return {
            "id": run.id,
            "queue_id": run.item.id,
            "plan_name": run.item.plan.name,
            "state": self.state.value if active else "finished",
            "outcome": run.outcome if not active else None,
            "started_at_epoch_s": run.started_at_epoch_s,
            "finished_at_epoch_s": run.finished_at_epoch_s,
            "progress": {
                "step_index": run.index,
                "step_count": n,
                "fraction": round(min(run.index, n) / n, 4) if n else 1.0,
            },
            "current_step": current,
            "error": run.error,
            "session": run.session,
        }

    def detail(self, run_id: object) -> dict[str, Any]:
        run = self.runs.get(run_id) if isinstance(run_id, str) else None
        if run is None:
            raise EngineError(f"no run {run_id!r}", status=404)
        return self.summary(run) | {
            "plan": run.item.plan.model_dump(mode="json"),
            "events": list(run.events),
            "results": list(run.results),
            "files": dict(run.files),
        }

    def list_runs(self) -> dict[str, Any]:
        return {"engine": self.status(), "runs": [self.summary(r) for r in self.runs.values()]}

    def telemetry(self) -> dict[str, Any]:
        run = self.run
        extra: dict[str, Any] = {"plan_name": None, "progress": None, "current_step": None}
        if run is not None:
            s = self.summary(run)
            extra = {k: s[k] for k in ("plan_name", "progress", "current_step")}
        return self.status() | extra | {"events": list(self._events)}

    def _write_files(self, run: Run) -> None:
        if self.out_dir is None:
            return
        out = self.out_dir / run.id
        run.files = {"run": str(out / "run.json"), "results": str(out / "results.csv")}
        record = self.detail(run.id) | {"state": "finished", "outcome": run.outcome}
        thread = threading.Thread(
            target=_write_run, args=(out, record), name=f"run-files-{run.id}", daemon=True
        )
        thread.start()
        self._writers = [t for t in self._writers if t.is_alive()] + [thread]

    def wait_written(self, timeout_s: float) -> bool:
        """Wait until the finished runs' files are written; False if they are not yet."""
        deadline = time.monotonic() + timeout_s
        for t in self._writers:
            t.join(max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in self._writers)

    def close(self, now: float) -> None:
        """The core is shutting down: an active run aborts (the bench made safe)."""
        if self.run is not None and self.state in ACTIVE:
            self._abort(now, "aborted", "the bench server shut down")
            self._fire(RunEvent.SAFE)
            self._end(now, "aborted", "the bench server shut down")
        for t in self._writers:
            t.join(5.0)


RESULT_COLUMNS = (
    "index",
    "path",
    "kind",
    "params",
    "started_s",
    "ended_s",
    "active_s",
    "outcome",
    "reference_deg",
    "measured_mean_deg",
    "error_rms_deg",
    "samples",
)


def _write_run(out: Path, record: dict[str, Any]) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "run.json").write_text(json.dumps(record, indent=2, default=str))
        params = sorted({k for row in record["results"] for k in row["params"]})
        with (out / "results.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow([c for c in RESULT_COLUMNS if c != "params"] + params)
            for row in record["results"]:
                w.writerow(
                    [_cell(row[c]) for c in RESULT_COLUMNS if c != "params"]
                    + [_cell(row["params"].get(p)) for p in params]
                )
    except OSError:
        log.exception("could not write the run's files under %s", out)


def _cell(value: object) -> object:
    if isinstance(value, float):
        return f"{value:.6g}"
    return "" if value is None else value


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.")[:60] or "plan"


REQUESTS = {
    "run_start": RunEvent.START,
    "run_resume": RunEvent.RESUME,
    "run_stop": RunEvent.STOP,
    "run_abort": RunEvent.ABORT,
    "run_reset": RunEvent.RESET,
}


def _request(
    engine: RunEngine, event: RunEvent, now: float, args: dict[str, Any]
) -> dict[str, Any]:
    return engine.request(now, event, args)


def install(core: BenchCore) -> None:
    """Give a core the run engine: its commands, its tick, its telemetry."""
    engine = RunEngine(core, core.bench.data_path("runs"))

    def guarded(
        fn: Callable[[float, dict[str, Any]], dict[str, Any]],
    ) -> Callable[[float, dict[str, Any]], dict[str, Any]]:
        def handler(now: float, args: dict[str, Any]) -> dict[str, Any]:
            try:
                return fn(now, args)
            except EngineError as exc:
                raise CommandError(str(exc), status=exc.status) from None

        return handler

    def pause(now: float, args: dict[str, Any]) -> dict[str, Any]:
        event = RunEvent.PAUSE_NOW if args.get("immediate") else RunEvent.PAUSE
        return engine.request(now, event, args)

    handlers: dict[str, Callable[[float, dict[str, Any]], dict[str, Any]]] = {
        "queue_add": lambda _now, a: engine.add(a),
        "queue_list": lambda _now, _a: engine.queue_status(),
        "queue_remove": lambda _now, a: engine.remove(a.get("id")),
        "run_pause": pause,
        "run_confirm": engine.confirm,
        "run_status": lambda _now, a: engine.detail(a.get("id")),
        "run_list": lambda _now, _a: engine.list_runs(),
        "halt_motion": lambda now, a: engine.halt_motion(now, str(a.get("reason", ""))),
    }
    for name, event in REQUESTS.items():
        handlers[name] = functools.partial(_request, engine, event)
    core.command_handlers.update({k: guarded(v) for k, v in handlers.items()})
    core.after_tick.append(engine.tick)
    core.snapshot_extras["run"] = engine.telemetry
    core.on_close.append(lambda: engine.close(core.clock.now()))
    core.run_engine = engine  # type: ignore[attr-defined]
