"""BenchCore: builds a bench from its file and steps it, one control period per tick.

A tick: advance the twin (when the bench has one) to now; read every drive; drain every
streaming device onto the bus and through its estimators; step the controller on the feedback
estimate; apply its output to the drives. Commands (set reference, e-stop, ...) are handled
between ticks on the same thread, and a command that changes the controller's state makes the
drives follow at once, so an e-stop takes effect before the next period starts.

Everything runs on the thread that calls ``tick``; nothing here blocks.
"""

from __future__ import annotations

import gc
import importlib.metadata
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from backend.bus import Bus
from backend.config import (
    Bench,
    EmBendAngleConfig,
    EstimatorConfig,
    FbgShapeEstimatorConfig,
    FusedAngleConfig,
    MriBendAngleConfig,
    PidGainsConfig,
    PlantModelConfig,
    UltrasoundAngleConfig,
)
from backend.control.controller import (
    AngleController,
    ControlStep,
    DriveReadings,
    ReferenceRejectedError,
)
from backend.control.current import AxisCommand
from backend.control.loop import LoopRunner, TimingStats
from backend.control.references import ReferenceSpec
from backend.control.states import DRIVES_ENABLED, Event, State, TransitionError
from backend.core.device_host import IsolatedDevice
from backend.core.emulator_host import IsolatedEmulator
from backend.estimation.em_angle import EmBendAngle
from backend.estimation.fbg_shape import FbgShapeEstimator
from backend.estimation.fused_angle import FusedBendAngle
from backend.recording.writer import Attachment, SessionRecorder
from backend.records import (
    AngleEstimate,
    CommandRecord,
    ControlRecord,
    Fault,
    OperatorEvent,
    PlaneTipEstimate,
    ShapeEstimate,
    TipEstimate,
)
from backend.twin import Twin
from backend.twin.relay import TwinRelay
from hardware.clock import Clock
from hardware.errors import BenchError, DeviceInitError, DevicesInitError, InterlockError
from hardware.protocols import ControlMode, CyclicDevice, DeviceKind, Emulator, MotorAxis
from hardware.registry import DeviceContext, Registry, builtin_registry
from hardware.samples import MotorSample

log = logging.getLogger(__name__)


# the commands that act on the bench, recorded on the ``commands`` topic (and replayed): not
# the queries, not the recording's own (a replay must not start one), not events (their topic)
ACTING_COMMANDS = frozenset(
    {"set_reference", "excite", "set_gains", "set_observer", "axis", "set_feedback"}
    | {e.value for e in Event if e is not Event.FAULT}
)


class CommandError(Exception):
    """A command the core refuses; ``status`` is the HTTP status the API should answer with."""

    def __init__(self, message: str, status: int = 409) -> None:
        self.status = status
        super().__init__(message)


@dataclass
class DeviceHandle:
    name: str
    kind: DeviceKind
    backend: str
    device: Any
    topic: str
    connected: bool = False
    error: str | None = None
    errors: int = 0
    estimators: list[Any] = field(default_factory=list)  # update(sample) -> records


class BenchCore:
    def __init__(self, bench: Bench, clock: Clock, registry: Registry | None = None) -> None:
        self.bench = bench
        self.clock = clock
        self.registry = registry or builtin_registry()
        cfg = bench.file
        self._needle = bench.needle
        self.twin = Twin(cfg.twin, self._needle, clock) if cfg.twin is not None else None
        self.bus = Bus()
        context = DeviceContext(clock=clock, world=self.twin)
        self.devices: dict[str, DeviceHandle] = {}
        self.emulators: dict[str, Emulator] = {}
        self.relay: TwinRelay | None = None
        failures: list[BenchError] = []
        for dev in cfg.devices:
            try:
                params = bench.device_params[dev.name]
                if dev.emulator is not None:
                    params = self._start_emulator(dev.name, dev.emulator.backend, params, context)
                obj = self._create_device(dev.backend, dev.name, params, context)
            except BenchError as exc:
                failures.append(exc)
                continue
            self.devices[dev.name] = DeviceHandle(
                dev.name, dev.kind, dev.backend, obj, f"devices/{dev.name}"
            )
        if failures:
            self._stop_emulators()
            raise DevicesInitError(failures)
        tendons = cfg.controller.tendons
        self._tendon_names = (tendons.positive, tendons.negative)
        self._current_limits: tuple[float | None, float | None] = tuple(  # type: ignore[assignment]
            getattr(bench.device_params.get(n), "current_limit_a", None) for n in self._tendon_names
        )
        self._build_pipeline()
        self.recorder: SessionRecorder | None = None
        self._finishing: tuple[SessionRecorder, threading.Thread] | None = None
        self._event_seq = 0
        self._command_seq = 0
        self.axis_roles: dict[str, str] = {
            tendons.positive: "tendon_positive",
            tendons.negative: "tendon_negative",
        }
        for role in ("insertion", "spin"):
            device = getattr(cfg.axes, role)
            if device is not None:
                self.axis_roles[device] = role
        self._motors = [h for h in self.devices.values() if h.kind is DeviceKind.MOTOR]
        self._streams = [h for h in self.devices.values() if h.kind is not DeviceKind.MOTOR]
        self._cyclic = [h for h in self._motors if isinstance(h.device, CyclicDevice)]
        self._seq = 0
        self.loop = LoopRunner(clock, cfg.controller.rate_hz, self._loop_tick)
        self.before_tick: list[Callable[[float], None]] = []
        self.after_tick: list[Callable[[float], None]] = []
        # commands that layers above the core add (experiments): name -> handler(now, args)
        self.command_handlers: dict[str, Callable[[float, dict[str, Any]], dict[str, Any]]] = {}
        self._timing_cache: tuple[float, TimingStats] | None = None
        # what layers above the core add to the snapshot (a replay's position): key -> status
        self.snapshot_extras: dict[str, Callable[[], Any]] = {}
        self.on_close: list[Callable[[], None]] = []  # what layers above do before close()
        # who may act now: a guard returns why a command is refused (a run owns the bench)
        self.command_guards: list[Callable[[str, dict[str, Any]], str | None]] = []

    def _build_pipeline(self) -> None:
        """The estimators, the controller and the drives' following state, as the bench file
        describes them (a replay that seeks builds them again: ``restart_pipeline``)."""
        cfg = self.bench.file
        for h in self.devices.values():
            h.estimators.clear()
        self.shape_estimators: list[FbgShapeEstimator] = []
        self.fused_estimators: list[FusedBendAngle] = []
        # estimators doing their work off the loop thread: started, polled each tick, closed
        self._worker_estimators: list[Any] = []
        self.angle_estimators: dict[str, Any] = {}  # every estimator that can close the loop
        for est_cfg in cfg.estimators:
            self._add_estimator(est_cfg)
        self.controller = AngleController(
            cfg.controller, self.bench.needle, self.bench.plant, self._current_limits
        )
        self._axis_modes: dict[str, ControlMode] = {}  # what each tendon drive was enabled in
        self._drive_faults: dict[str, str | None] = {}  # each drive's fault when last read
        self.feedback = cfg.controller.feedback
        self._feedback_topic = f"estimates/{self.feedback}"
        for est in self.shape_estimators:
            est.publish_angle = est.name == self.feedback
        self._drives_enabled = False  # the controller commands the tendon drives
        self._drive_mode = "off"  # see _make_drives_follow
        self._releasing: dict[str, float] = {}  # drive -> home it is paying out to

    def restart_pipeline(self) -> None:
        """Start the estimators, the controller and the bus afresh, as when the bench started
        (a replay's seek: what they held belongs to another time of the session). The bus's
        taps (a recording) carry over; so do the devices."""
        for est in self._worker_estimators:
            est.close()
        taps = self.bus.taps()
        self.bus = Bus()
        for tap in taps:
            self.bus.tap(tap)
        self._build_pipeline()
        for est in self._worker_estimators:
            est.start()
        self._timing_cache = None

    def _add_estimator(self, est_cfg: EstimatorConfig) -> None:
        bench = self.bench
        est: Any
        if isinstance(est_cfg, FusedAngleConfig):
            fused = FusedBendAngle(est_cfg, bench.needle.kinematics, bench.needle.max_bend_rad)
            self.bus.subscribe(
                f"estimates/{est_cfg.tracker}", lambda _topic, rec: fused.on_tracker(rec)
            )
            self.fused_estimators.append(fused)
            self.angle_estimators[fused.name] = fused
            return
        if isinstance(est_cfg, FbgShapeEstimatorConfig):
            est = FbgShapeEstimator(est_cfg, bench.estimator_needles[est_cfg.name])
            self.shape_estimators.append(est)
            self._worker_estimators.append(est)
        elif isinstance(est_cfg, EmBendAngleConfig):
            est = EmBendAngle(est_cfg)
        elif isinstance(est_cfg, UltrasoundAngleConfig):
            from backend.estimation.us_angle import UltrasoundBendAngle

            est = UltrasoundBendAngle(est_cfg, bench.needle)
            # detection on a worker thread (OpenCV releases the interpreter lock); on a
            # simulated clock on the loop's own, so that a run is reproducible
            if not self.clock.is_simulated:
                self._worker_estimators.append(est)
        elif isinstance(est_cfg, MriBendAngleConfig):
            from backend.estimation.mri_tip import MriBendAngle

            est = MriBendAngle(est_cfg)
        else:  # pragma: no cover - the config's union is exhaustive
            raise TypeError(f"no estimator for {type(est_cfg).__name__}")
        self.devices[est_cfg.device].estimators.append(est)
        self.angle_estimators[est.name] = est

    def _create_device(
        self, backend: str, name: str, params: BaseModel, context: DeviceContext
    ) -> Any:
        spec = self.registry.get(backend)
        if spec.isolate and not self.clock.is_simulated and not spec.needs_world:
            return IsolatedDevice(backend, name, params.model_dump_json())
        return self.registry.create(backend, name, params, context)

    def _start_emulator(
        self, device: str, backend: str, params: BaseModel, context: DeviceContext
    ) -> BaseModel:
        """Start a device's emulator and point the driver's parameters at it. An emulator that
        asks for isolation runs in its own process, reading the twin through the relay."""
        emu_params = self.bench.emulator_params[device]
        try:
            spec = self.registry.check_emulator(backend, device, context)
            emu: Emulator
            if spec.isolate and self.twin is not None:
                if self.relay is None:
                    self.relay = TwinRelay(self.twin)
                assert self.bench.file.twin is not None
                emu = IsolatedEmulator(
                    backend,
                    device,
                    emu_params.model_dump_json(),
                    self.relay.name,
                    self.relay.records,
                    self.bench.file.twin,
                    self.bench.needle_config,
                )
            else:
                emu = self.registry.create_emulator(backend, device, emu_params, context)
            overrides = emu.start()
        except BenchError:
            raise
        except Exception as exc:
            raise DeviceInitError(
                f"emulator {backend!r} failed to start: {exc!r}", device=device
            ) from exc
        self.emulators[device] = emu
        return type(params).model_validate({**params.model_dump(), **overrides})

    def _stop_emulators(self) -> None:
        for name, emu in self.emulators.items():
            try:
                emu.stop()
            except Exception:
                log.exception("could not stop the emulator of %s", name)
        self.emulators.clear()
        if self.relay is not None:
            self.relay.close()
            self.relay = None

    # -- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect every device; if any fail, close the others and name every failure."""
        for est in self._worker_estimators:
            est.start()
        failures: list[BenchError] = []
        for h in self.devices.values():
            try:
                h.device.connect()
                h.connected = True
            except BenchError as exc:
                failures.append(exc)
                h.error = str(exc)
            except Exception as exc:  # a driver bug must not leave the others open
                failures.append(BenchError(f"connect failed: {exc!r}", device=h.name))
        if failures:
            self.close()
            raise DevicesInitError(failures)

    def close(self) -> None:
        """Make every drive safe, then release every device. Safe to call twice."""
        hooks, self.on_close = self.on_close, []
        for hook in hooks:  # the layers above first (a run aborts, its session stops)
            try:
                hook()
            except Exception:
                log.exception("a close hook failed")
        if self.recorder is not None:
            try:
                self._stop_recording("the bench closed")
            except Exception:
                log.exception("could not finish the recording")
        self.wait_recording_finished()
        for h in self._motors:
            if h.connected:
                try:
                    h.device.stop(success=False)
                except Exception:
                    log.exception("could not stop %s", h.name)
        for h in self.devices.values():
            if h.connected:
                try:
                    h.device.close()
                except Exception:
                    log.exception("could not close %s", h.name)
                h.connected = False
        for est in self._worker_estimators:
            est.close()
        self._stop_emulators()
        self._drives_enabled = False
        self._drive_mode = "off"
        self._releasing.clear()

    def run(self, until_s: float | None = None) -> None:
        """Run the paced loop (until ``stop()``, or until the clock reaches ``until_s``)."""
        # Everything built so far lives as long as the bench: move it out of the collector's
        # sight so that a full collection during the loop scans only what the loop allocates.
        gc.collect()
        gc.freeze()
        # real-time priority only where the loop sleeps: on a simulated clock it never does
        rt = 0 if self.clock.is_simulated else self.bench.file.controller.realtime_priority
        self.loop.run(until_s, realtime_priority=rt)

    def run_for(self, duration_s: float) -> None:
        self.run(self.clock.now() + duration_s)

    def stop(self) -> None:
        self.loop.stop()

    # -- the tick --------------------------------------------------------------------------
    def _loop_tick(self, now: float) -> None:
        for hook in self.before_tick:
            hook(now)
        self.tick(now)
        for hook in self.after_tick:
            hook(now)

    def tick_with_hooks(self, now: float) -> None:
        """One tick as the loop runs it (commands polled before, telemetry after): for a loop
        other than the core's own (a replay's)."""
        self._loop_tick(now)

    def idle_hooks(self, now: float) -> None:
        """The hooks without the tick: a paused replay still answers and reports."""
        for hook in self.before_tick:
            hook(now)
        for hook in self.after_tick:
            hook(now)

    def tick(self, now: float) -> None:
        if self.twin is not None:
            self.twin.advance_to(now)
            if self.relay is not None:
                self.relay.publish()
        for h in self._motors:
            self._read_motor(h, now)
        if self._releasing:
            self._follow_release()
        if self.fused_estimators:
            self._encoders_to_fusion(now)
        for h in self._streams:
            self._drain(h, now)
        for est in self._worker_estimators:
            for rec in est.poll():
                self._publish_estimate(rec)
        for fused in self.fused_estimators:
            fused_rec = fused.poll(now)
            if fused_rec is not None:
                self._publish_estimate(fused_rec)
        feedback: AngleEstimate | None = self.bus.latest(self._feedback_topic)
        step = self.controller.step(now, feedback, self._drive_readings())
        self._apply(step, now)
        for h in self._cyclic:
            if h.connected:
                try:
                    h.device.end_cycle(now)
                except BenchError as exc:
                    self._device_error(h, exc, now)
        self._seq += 1
        self.bus.publish(
            "controller",
            ControlRecord(
                seq=self._seq,
                host_time_s=now,
                state=step.state.value,
                reference_deg=step.reference_deg,
                measured_deg=step.measured_deg,
                error_deg=step.error_deg,
                command_deg=step.command_deg,
                p=step.pid.p,
                i=step.pid.i,
                d=step.pid.d,
                tendon_cmd_mm=None
                if step.tendons is None
                else (step.tendons.positive_mm, step.tendons.negative_mm),
                u_c_deg=step.u_c_deg,
                u_d_deg=step.u_d_deg,
                tendon_force_n=step.tendon_force_n,
                current_cmd_a=step.current_a,
            ),
        )

    def _drive_readings(self) -> DriveReadings | None:
        pos, neg = (self.bus.latest(self.devices[n].topic) for n in self._tendon_names)
        if pos is None or neg is None:
            return None
        return DriveReadings(
            (pos.position, neg.position), (pos.current_a, neg.current_a), self._current_limits
        )

    def _read_motor(self, h: DeviceHandle, now: float) -> None:
        if not h.connected:
            return
        try:
            sample: MotorSample = h.device.read()
        except BenchError as exc:
            self._device_error(h, exc, now)
            return
        self.bus.publish(h.topic, sample)
        # a drive fault trips the controller when it appears, not for as long as it lasts: after
        # a reset the drive's own fault reset takes a few periods (and a fault that persists
        # refuses the next enable, with its reason)
        seen = self._drive_faults.get(h.name)
        self._drive_faults[h.name] = sample.fault
        if (
            sample.fault is not None
            and sample.fault != seen
            and self.controller.state is not State.FAULTED
        ):
            code = "" if sample.fault_code is None else f" (0x{sample.fault_code:04X})"
            self.controller.trip(
                Fault("axis_fault", f"{h.name}: {sample.fault}{code}", device=h.name, at_s=now)
            )
            self._make_drives_follow()

    def _encoders_to_fusion(self, now: float) -> None:
        pos, neg = (self.bus.latest(self.devices[n].topic) for n in self._tendon_names)
        if pos is None or neg is None:
            return
        for fused in self.fused_estimators:
            fused.on_encoders(now, pos.position, neg.position)

    def _drain(self, h: DeviceHandle, now: float) -> None:
        if not h.connected:
            return
        try:
            samples = h.device.drain()
        except BenchError as exc:
            self._device_error(h, exc, now)
            return
        for s in samples:
            self.bus.publish(h.topic, s)
            for est in h.estimators:
                for rec in est.update(s):
                    self._publish_estimate(rec)

    def _publish_estimate(
        self, rec: AngleEstimate | ShapeEstimate | TipEstimate | PlaneTipEstimate
    ) -> None:
        if isinstance(rec, ShapeEstimate):
            self.bus.publish(f"shapes/{rec.source}", rec)
        elif isinstance(rec, TipEstimate | PlaneTipEstimate):
            # beside the angle, never on its topic: the controller and the fusion read that one
            self.bus.publish(f"estimates/{rec.source}/tip", rec)
        else:
            self.bus.publish(f"estimates/{rec.source}", rec)

    def _device_error(self, h: DeviceHandle, exc: BenchError, now: float) -> None:
        h.errors += 1
        h.error = str(exc)
        if h.name in self._tendon_names and self.controller.state in DRIVES_ENABLED:
            self.controller.trip(Fault("device_error", str(exc), device=h.name, at_s=now))
            self._make_drives_follow()

    def _apply(self, step: ControlStep, now: float) -> None:
        self._make_drives_follow()
        if not self._drives_enabled:
            return
        pos, neg = (self.devices[n].device for n in self._tendon_names)
        try:
            if step.axes is not None:
                for name, cmd in zip(self._tendon_names, step.axes, strict=True):
                    self._command_axis(name, cmd)
            elif step.tendons is not None:
                pos.command_position(step.tendons.positive_mm)
                neg.command_position(step.tendons.negative_mm)
        except BenchError as exc:
            code = getattr(exc, "interlock", "device_error")
            self.controller.trip(Fault(code, str(exc), device=exc.device, at_s=now))
            self._make_drives_follow()

    def _start_recording(self, args: dict[str, Any]) -> dict[str, Any]:
        """Record every topic of the bus into a new session under ``server.data_dir/sessions``
        (relative to the working directory), with the bench, needle and plant files attached."""
        if self.recorder is not None:
            raise CommandError(f"already recording to {self.recorder.path}", status=409)
        name = str(args.get("name") or f"session-{time.strftime('%Y%m%d-%H%M%S')}")
        metadata = {"operator": str(args.get("operator", "")), "notes": str(args.get("notes", ""))}
        return self.start_recording(name, metadata)

    def start_recording(
        self, name: str, metadata: dict[str, str], attachments: Sequence[Attachment] = ()
    ) -> dict[str, Any]:
        """A new session ``name`` under ``server.data_dir/sessions`` (a run's, with its plan
        attached)."""
        if self._finishing is not None and self._finishing[1].is_alive():
            raise CommandError(
                f"the last session ({self._finishing[0].path.name}) is still being written",
                status=409,
            )
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._\-]{0,100}", name):
            raise CommandError(f"session name {name!r}: letters, digits, '.', '_', '-'", 422)
        path = self.bench.data_path("sessions", f"{name}.mcap")
        try:
            return self.record_to(path, metadata, attachments=attachments)
        except FileExistsError:
            raise CommandError(f"a session named {name!r} exists already", status=409) from None

    def record_to(
        self,
        path: Path,
        metadata: dict[str, str],
        epoch_offset_s: float | None = None,
        attachments: Sequence[Attachment] = (),
    ) -> dict[str, Any]:
        """Record every topic of the bus into ``path`` (a new file), with this bench's files
        attached and ``metadata`` besides the bench's own; ``epoch_offset_s``: the epoch clock's
        offset from this core's (a re-run keeps its original session's, so the two line up)."""
        if self.recorder is not None:
            raise CommandError(f"already recording to {self.recorder.path}", status=409)
        metadata = {
            "bench": self.bench.file.name,
            "bench_file": self.bench.path.name,
            "needle": self.bench.needle_config.name,
            "software": f"needlebench {_version()}",
            **metadata,
        }
        attachments = [
            *(
                Attachment(f"{role}/{ref}", "application/yaml", p.read_bytes())
                for role, ref, p in self.bench.referenced_files()
                if p.is_file()
            ),
            *attachments,
        ]
        self.recorder = SessionRecorder(
            path, metadata, attachments, clock=self.clock.now, epoch_offset_s=epoch_offset_s
        )
        self.bus.tap(self.recorder.offer)
        return self.recorder.summary()

    def stop_recording_now(self, notes: str = "") -> dict[str, Any]:
        """Stop recording and wait until the file is complete (a headless run's end)."""
        if self.recorder is None:
            raise CommandError("no recording is running", status=409)
        self._stop_recording(notes)
        self.wait_recording_finished()
        assert self._finishing is not None
        return self._finishing[0].summary()

    def _event(self, now: float, args: dict[str, Any]) -> dict[str, Any]:
        """An operator's mark, on the ``events`` topic (recorded with everything else)."""
        label = args.get("label")
        if not isinstance(label, str) or not label.strip() or len(label) > 200:
            raise CommandError("an event needs a 'label' of 1 to 200 characters", status=422)
        note = args.get("note", "")
        if not isinstance(note, str) or len(note) > 2000:
            raise CommandError("an event's 'note' is text of at most 2000 characters", 422)
        self._event_seq += 1
        ev = OperatorEvent(seq=self._event_seq, host_time_s=now, label=label.strip(), note=note)
        self.bus.publish("events", ev)
        return {"seq": ev.seq, "t": now, "label": ev.label, "recorded": self.recorder is not None}

    def _stop_recording(self, notes: str) -> dict[str, Any]:
        """Stop taking samples now; the writer drains its queue and closes the file on a thread
        of its own (seconds of queue must not hold the loop: the drives' heartbeats would
        lapse). ``recording_status`` says ``finishing`` until the file is complete."""
        rec = self.recorder
        assert rec is not None
        self.bus.untap(rec.offer)
        self.recorder = None
        summary = rec.summary()

        def finish() -> None:
            try:
                rec.stop(notes)
            except Exception:
                log.exception("could not finish the session %s", rec.path)

        thread = threading.Thread(target=finish, name="recording-finish")
        self._finishing = (rec, thread)
        thread.start()
        return {**summary, "finishing": True}

    def wait_recording_finished(self, timeout_s: float | None = None) -> bool:
        """Until the last stopped session's file is complete; whether it is."""
        if self._finishing is None:
            return True
        self._finishing[1].join(timeout_s)
        return not self._finishing[1].is_alive()

    def _reset_drive_faults(self) -> None:
        """The operator's reset clears the tendon drives' faults too (CiA 402 fault reset), as
        the drives' own panels do; one that persists says so when the drives are next enabled."""
        for name in self._tendon_names:
            h = self.devices[name]
            sample: MotorSample | None = self.bus.latest(h.topic)
            if sample is not None and sample.fault is not None:
                self._safely(h, "reset_fault")

    def _command_axis(self, name: str, cmd: AxisCommand) -> None:
        """Current actuation: the pulling drive in current, the antagonist in position; a drive
        whose role changed switches mode under power (the drive holds where it is)."""
        device = self.devices[name].device
        mode = ControlMode(cmd.mode)
        if self._axis_modes.get(name) is not mode:
            device.enable(mode)
            self._axis_modes[name] = mode
        if mode is ControlMode.CURRENT:
            device.command_current(cmd.value)
        else:
            device.command_position(cmd.value)

    def _wanted_drive_mode(self) -> str:
        state = self.controller.state
        if state in DRIVES_ENABLED:
            return "controlled"
        if state is State.FAULTED:
            return "holding" if self.bench.file.controller.on_fault == "hold" else "releasing"
        return "off"

    def _make_drives_follow(self) -> None:
        """Put the tendon drives in what the controller's state asks for:

        controlled  enabled, following the controller (armed, running, paused)
        off         powered off (idle); an e-stop makes them safe at once, outside the period
        holding     after a fault, with ``on_fault: hold``: the drives still healthy stay
                    powered where they are, until the operator resets
        releasing   after a fault, with ``on_fault: release``: the healthy drives pay their
                    tendons out to home (0 mm: needle straight, tendons slack) at their profile
                    speed, then power off
        """
        want = self._wanted_drive_mode()
        if want == self._drive_mode:
            return
        handles = [self.devices[n] for n in self._tendon_names]
        if want == "controlled":
            try:
                for h in handles:
                    h.device.enable(ControlMode.POSITION)
                    self._axis_modes[h.name] = ControlMode.POSITION
            except BenchError as exc:
                for h in handles:
                    self._safely(h, "disable")
                self._drive_mode = "off"
                self.controller.trip(
                    Fault("device_error", f"enable failed: {exc}", device=exc.device)
                )
                self._make_drives_follow()
                return
        elif want == "off":
            estop = self.controller.state is State.ESTOPPED
            for h in handles:
                if estop:
                    self._safely(h, "stop", False)  # safe now, not at the end of the period
                else:
                    self._safely(h, "disable")
            self._releasing.clear()
        elif want == "holding":
            for h in handles:
                self._safely(h, "stop", True)
        else:
            for h in handles:
                sample: MotorSample | None = self.bus.latest(h.topic)
                if sample is None or not sample.enabled or sample.fault is not None:
                    self._safely(h, "disable")
                    continue
                params = self.bench.device_params[h.name]
                lo = getattr(params, "min_position", 0.0)
                hi = getattr(params, "max_position", 0.0)
                home = min(max(0.0, lo), hi)
                if self._safely(h, "move_to", home):
                    self._releasing[h.name] = home
        self._drive_mode = want
        self._drives_enabled = want == "controlled"

    def _follow_release(self) -> None:
        """Power off each releasing drive once it is home (or has stopped being healthy)."""
        for name, home in list(self._releasing.items()):
            h = self.devices[name]
            s: MotorSample | None = self.bus.latest(h.topic)
            if s is None:
                continue
            if s.fault is not None or (abs(s.position - home) < 0.01 and abs(s.velocity) < 0.05):
                self._safely(h, "disable")
                del self._releasing[name]

    def _safely(self, h: DeviceHandle, method: str, *args: object) -> bool:
        """Call a drive's ``method``; a drive that refuses is logged, never fatal here (this is
        how the bench makes drives safe)."""
        if not h.connected:
            return False
        try:
            getattr(h.device, method)(*args)
        except BenchError:
            log.exception("%s: safety action failed", h.name)
            return False
        return True

    # -- commands --------------------------------------------------------------------------
    def command(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
        """Handle one command on the loop thread; raise ``CommandError`` to refuse it. A
        command that acts on the bench goes on the ``commands`` topic, accepted or not."""
        now = self.clock.now()
        if name not in ACTING_COMMANDS:  # handlers above the core act through these
            return self._command(now, name, args)
        try:
            for guard in self.command_guards:
                refusal = guard(name, args)
                if refusal is not None:
                    raise CommandError(refusal)
            result = self._command(now, name, args)
        except CommandError as exc:
            self._publish_command(now, name, args, str(exc))
            raise
        self._publish_command(now, name, args, None)
        return result

    def _publish_command(
        self, now: float, name: str, args: dict[str, Any], error: str | None
    ) -> None:
        self._command_seq += 1
        self.bus.publish(
            "commands",
            CommandRecord(
                seq=self._command_seq,
                host_time_s=now,
                name=name,
                args_json=json.dumps(args, sort_keys=True, default=str),
                ok=error is None,
                error=error or "",
            ),
        )

    def _command(self, now: float, name: str, args: dict[str, Any]) -> dict[str, Any]:
        ctl = self.controller
        try:
            if name == "set_reference":
                try:
                    spec = ReferenceSpec.model_validate(args)
                except ValueError as exc:
                    raise CommandError(str(exc), status=422) from None
                try:
                    ctl.check_reference(spec)
                except ReferenceRejectedError as exc:
                    raise CommandError(str(exc), status=422) from None
                self._require_fresh_feedback(now)
                ctl.set_reference(spec, now)
            elif name == "excite":
                # open loop: the reference is the bend command (system identification)
                try:
                    spec = ReferenceSpec.model_validate(args)
                    ctl.check_reference(spec)
                except ValueError as exc:
                    raise CommandError(str(exc), status=422) from None
                self._require_fresh_feedback(now)
                ctl.set_reference(spec, now, open_loop=True)
            elif name == "set_gains":
                try:
                    ctl.set_gains(PidGainsConfig.model_validate(args))
                except ValueError as exc:
                    raise CommandError(str(exc), status=422) from None
            elif name == "set_observer":
                self._set_observer(args)
            elif name in {e.value for e in Event} and name != Event.FAULT.value:
                ctl.request(Event(name), now, reason=str(args.get("reason", "")))
                if name == Event.RESET.value:
                    self._reset_drive_faults()
            elif name == "axis":
                return self._axis_command(args)
            elif name == "set_feedback":
                self._set_feedback(args.get("estimator"))
            elif name == "reset_timing":
                self.loop.timing.reset()
                self._timing_cache = None
            elif name == "status":
                pass
            elif name == "recording_start":
                return self._start_recording(args)
            elif name == "recording_stop":
                if self.recorder is None:
                    raise CommandError("no recording is running", status=409)
                return self._stop_recording(str(args.get("notes", "")))
            elif name == "recording_status":
                finishing = self._finishing
                return {
                    "recording": None if self.recorder is None else self.recorder.summary(),
                    "finishing": str(finishing[0].path)
                    if finishing is not None and finishing[1].is_alive()
                    else None,
                }
            elif name == "event":
                return self._event(now, args)
            elif name in self.command_handlers:
                return self.command_handlers[name](now, args)
            else:
                raise CommandError(f"unknown command {name!r}", status=400)
        except TransitionError as exc:
            raise CommandError(str(exc)) from None
        self._make_drives_follow()
        return {"state": ctl.state.value, "drives_enabled": self._drives_enabled}

    AXIS_ACTIONS = ("enable", "disable", "jog", "move", "home", "reset", "quick_stop")

    def _axis_command(self, args: dict[str, Any]) -> dict[str, Any]:
        """An operator's command to one drive: enable, disable, jog (by ``distance``), move
        (to ``position``), home, reset (its fault), quick_stop. The controller owns the tendon
        drives while it is armed, running or paused: they take no operator commands then."""
        name, action = args.get("name"), args.get("action")
        h = self.devices.get(name) if isinstance(name, str) else None
        if h is None or h.kind is not DeviceKind.MOTOR:
            motors = ", ".join(m.name for m in self._motors)
            raise CommandError(f"no motor axis named {name!r} (axes: {motors})", status=404)
        if action not in self.AXIS_ACTIONS:
            raise CommandError(
                f"unknown axis action {action!r} (actions: {', '.join(self.AXIS_ACTIONS)})",
                status=400,
            )
        if not h.connected:
            raise CommandError(f"{h.name} is not connected ({h.error or 'no link'})")
        if h.name in self._tendon_names and self._drive_mode == "controlled":
            raise CommandError(
                f"{h.name} is a tendon drive and the controller is {self.controller.state.value}: "
                "stop and disarm before moving it by hand"
            )
        if h.name in self._releasing:
            raise CommandError(f"{h.name} is paying its tendon out after a fault; wait for it")
        device: MotorAxis = h.device
        try:
            if action == "enable":
                device.enable(ControlMode.POSITION)
            elif action == "disable":
                device.disable()
            elif action == "quick_stop":
                device.quick_stop()
            elif action == "reset":
                device.reset_fault()
            elif action == "home":
                device.home()
            else:
                target = self._jog_target(h, args)
                device.move_to(target)
        except InterlockError as exc:
            raise CommandError(str(exc), status=422) from None
        except BenchError as exc:
            raise CommandError(str(exc)) from None
        return {
            "state": self.controller.state.value,
            "drives_enabled": self._drives_enabled,
            "axis": h.name,
            "action": action,
        }

    def _jog_target(self, h: DeviceHandle, args: dict[str, Any]) -> float:
        key = "distance" if args["action"] == "jog" else "position"
        value = args.get(key)
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise CommandError(f"{args['action']} needs a finite number '{key}'", status=422)
        if key == "position":
            return float(value)
        latest: MotorSample | None = self.bus.latest(h.topic)
        if latest is None:
            raise CommandError(f"{h.name} has not reported its position yet")
        return latest.position + float(value)

    def _set_observer(self, args: dict[str, Any]) -> None:
        enabled = args.get("enabled")
        if not isinstance(enabled, bool):
            raise CommandError("set_observer needs 'enabled': true or false", status=422)
        cutoff = args.get("cutoff_hz")
        plant = args.get("plant")
        try:
            self.controller.set_observer(
                enabled,
                None if cutoff is None else float(cutoff),
                None if plant is None else PlantModelConfig.model_validate(plant),
            )
        except (TypeError, ValueError) as exc:
            raise CommandError(str(exc), status=422) from None

    def _set_feedback(self, name: object) -> None:
        """Close the loop on another estimator: only while idle, never under a running loop."""
        if not isinstance(name, str) or name not in self.angle_estimators:
            known = ", ".join(self.angle_estimators) or "none"
            raise CommandError(
                f"no bend-angle estimator named {name!r} (estimators: {known})", status=422
            )
        state = self.controller.state
        if state is not State.IDLE:
            raise CommandError(
                f"the feedback can change only while idle (the controller is {state.value}): "
                "stop, disarm or reset first"
            )
        self.feedback = name
        self._feedback_topic = f"estimates/{name}"
        self.controller.feedback = name
        for est in self.shape_estimators:
            est.publish_angle = est.name == name

    def _require_fresh_feedback(self, now: float) -> None:
        """Closed loop starts only on live feedback: refusing is better than tripping at once."""
        fb: AngleEstimate | None = self.bus.latest(self._feedback_topic)
        limit = self.controller.cfg.limits.stale_feedback_s
        if fb is None or now - fb.host_time_s > limit:
            what = (
                "none received yet"
                if fb is None
                else f"the latest is {now - fb.host_time_s:.2f} s old"
            )
            raise CommandError(
                f"no fresh feedback from {self.feedback!r} ({what}); closed-loop "
                "control cannot start without it"
            )

    # -- telemetry -------------------------------------------------------------------------
    def timing(self, now: float, max_age_s: float = 0.5) -> TimingStats:
        """Loop timing statistics, recomputed at most every ``max_age_s`` (percentiles cost)."""
        cached = self._timing_cache
        if cached is None or now - cached[0] >= max_age_s:
            cached = self._timing_cache = (now, self.loop.timing.stats())
        return cached[1]

    def device_rows(self, now: float) -> list[dict[str, Any]]:
        rows = []
        for h in self.devices.values():
            st = self.bus.topic(h.topic).stats(now)
            rows.append(
                {
                    "name": h.name,
                    "kind": h.kind.value,
                    "backend": h.backend,
                    "connected": h.connected,
                    "rate_hz": round(st.rate_hz, 2),
                    "drops": st.drops,
                    "count": st.count,
                    "age_s": None if st.age_s is None else round(st.age_s, 4),
                    "errors": h.errors,
                    "error": h.error,
                }
            )
        return rows

    def snapshot(self, now: float) -> dict[str, Any]:
        """Everything the web side shows, as plain JSON-ready values."""
        ctl = self.controller
        step = ctl.last
        fb: AngleEstimate | None = self.bus.latest(self._feedback_topic)
        axes = []
        for h in self._motors:
            m: MotorSample | None = self.bus.latest(h.topic)
            if m is not None:
                params = self.bench.device_params.get(h.name)
                axes.append(
                    {
                        "name": h.name,
                        "role": self.axis_roles.get(h.name),
                        "backend": h.backend,
                        "controlled": h.name in self._tendon_names and self._drives_enabled,
                        "limits": [
                            getattr(params, "min_position", None),
                            getattr(params, "max_position", None),
                        ],
                        "homing": m.homing,
                        "state": m.state,
                        "mode": m.mode,
                        "enabled": m.enabled,
                        "position": _f(m.position),
                        "velocity": _f(m.velocity),
                        "unit": m.unit,
                        "current_a": _f(m.current_a),
                        "fault": m.fault,
                        "fault_code": m.fault_code,
                    }
                )
        controller = {
            "state": ctl.state.value,
            "reference": None if ctl.reference is None else _reference_summary(ctl.reference),
            "reference_deg": _f(step.reference_deg) if step else None,
            "measured_deg": _f(step.measured_deg) if step else None,
            "error_deg": _f(step.error_deg) if step else None,
            "command_deg": _f(step.command_deg) if step else None,
            "pid": None
            if step is None
            else {"p": _f(step.pid.p), "i": _f(step.pid.i), "d": _f(step.pid.d)},
            "tendon_cmd_mm": None
            if step is None or step.tendons is None
            else [_f(step.tendons.positive_mm), _f(step.tendons.negative_mm)],
            "feedback": self.feedback,
            "feedback_options": list(self.angle_estimators),
            "feedback_age_s": None if fb is None else _f(now - fb.host_time_s),
            "fault": None
            if ctl.fault is None
            else {
                "code": ctl.fault.code,
                "message": ctl.fault.message,
                "device": ctl.fault.device,
            },
            "drives_enabled": self._drives_enabled,
            "limits": {
                "bend_deg": ctl.cfg.limits.bend_deg,
                "max_command_deg": round(ctl.max_command_deg, 3),
                "tendon_force_n": round(ctl.tendon_force_limit_n, 3),
            },
            "actuation": ctl.cfg.actuation,
            "open_loop": ctl.open_loop,
            "gains": ctl.gains.model_dump(),
            "observer": {
                "enabled": ctl.observer_enabled,
                "cutoff_hz": ctl.observer_cutoff_hz,
                "plant": None if ctl.plant is None else ctl.plant.model_dump(),
                "u_d_deg": _f(step.u_d_deg) if step else None,
            },
            "current_cmd_a": None
            if step is None or step.current_a is None
            else [_f(v) for v in step.current_a],
            "axis_modes": None
            if step is None or step.axes is None
            else [c.mode for c in step.axes],
            "u_c_deg": _f(step.u_c_deg) if step else None,
            "u_d_deg": _f(step.u_d_deg) if step else None,
            "tendon_force_n": None
            if step is None or step.tendon_force_n is None
            else [_f(v) for v in step.tendon_force_n],
        }
        snap: dict[str, Any] = {
            "t": now,
            "controller": controller,
            "timing": _timing_dict(self.timing(now)),
            "devices": self.device_rows(now),
            "axes": axes,
            "truth": None,
            "needle": None,
        }
        if self.twin is not None:
            tr = self.twin.truth()
            pts = self.twin.centerline_mm()
            snap["truth"] = {
                "bend_deg": _f(tr.bend_deg),
                "tendon_force_n": [_f(v) for v in tr.tendon_force_n],
                "nut_mm": [_f(v) for v in tr.nut_mm],
                "motor_current_a": [_f(v) for v in tr.motor_current_a],
                "steering": None
                if tr.insertion_mm is None
                else {
                    "insertion_mm": _f(tr.insertion_mm),
                    "depth_mm": _f(tr.depth_mm),
                    "spin_deg": _f(tr.spin_deg),
                    "tip_mm": [_f(v) for v in tr.steered_tip_mm or ()],
                },
            }
            snap["needle"] = {"points_mm": [[round(float(v), 4) for v in p] for p in pts]}
        elif fb is not None and math.isfinite(fb.angle_deg):
            # no simulated world (a replay): the needle as the feedback measures it
            pts = self._needle.centerline_mm(math.radians(fb.angle_deg))
            snap["needle"] = {
                "points_mm": [[round(float(v), 4) for v in p] for p in pts],
                "measured": True,
            }
        snap["shapes"] = [est.summary(now) for est in self.shape_estimators]
        snap["angles"] = self._angle_rows(now)
        snap["recording"] = None if self.recorder is None else self.recorder.summary()
        for key, status in self.snapshot_extras.items():
            snap[key] = status()
        return snap

    def _angle_rows(self, now: float) -> list[dict[str, Any]]:
        """Every bend-angle estimator's latest estimate, side by side (which one closes the
        loop is the controller's ``feedback``)."""
        rows = []
        for name, est in self.angle_estimators.items():
            rec: AngleEstimate | None = self.bus.latest(f"estimates/{name}")
            row: dict[str, Any] = {
                "name": name,
                "kind": est.cfg.kind,
                "angle_deg": None if rec is None else _f(rec.angle_deg),
                "age_s": None if rec is None else _f(now - rec.host_time_s),
                "quality": None if rec is None else rec.quality.value,
                "rejected": getattr(est, "rejected", None),
                **_tip_fields(self.bus.latest(f"estimates/{name}/tip"), now),
            }
            if isinstance(est, FusedBendAngle):
                row["fusion"] = est.summary()
            rows.append(row)
        return rows


def _tip_fields(tip: TipEstimate | PlaneTipEstimate | None, now: float) -> dict[str, Any]:
    """The tip beside an estimator's angle: a tracker's pose (``tip_mm``, unit ``direction``,
    tracker frame), or ultrasound's needle centre in its image plane (``plane_mm``: lateral,
    depth); None where the estimator gives none."""
    pose = tip if isinstance(tip, TipEstimate) else None
    plane = tip if isinstance(tip, PlaneTipEstimate) else None
    return {
        "tip_mm": None if pose is None else [_f(v) for v in pose.tip_mm],
        "direction": None if pose is None else [_f(v) for v in pose.direction],
        "plane_mm": None if plane is None else [_f(plane.lateral_mm), _f(plane.depth_mm)],
        "tip_age_s": None if tip is None else _f(now - tip.host_time_s),
    }


def _f(x: float | None) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), 6)


def _version() -> str:
    try:
        return importlib.metadata.version("needlebench")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _reference_summary(spec: ReferenceSpec) -> dict[str, Any]:
    """The reference for telemetry: a csv table's points stay out (up to 100,000 of them, 30 times
    a second); its length and duration go in."""
    if spec.points is None:
        return spec.model_dump()
    out = spec.model_dump(exclude={"points"})
    out["points"] = None
    out["point_count"] = len(spec.points)
    out["duration_s"] = spec.duration_s
    return out


def _timing_dict(t: TimingStats) -> dict[str, Any]:
    def pct(p: Any) -> dict[str, float]:
        return {"p50": round(p.p50, 4), "p99": round(p.p99, 4), "max": round(p.max, 4)}

    return {
        "nominal_rate_hz": t.nominal_rate_hz,
        "rate_hz": round(t.rate_hz, 2),
        "ticks": t.ticks,
        "overruns": t.overruns,
        "missed_deadlines": t.missed_deadlines,
        "window": t.window,
        "period_ms": pct(t.period_ms),
        "jitter_ms": pct(t.jitter_ms),
        "lateness_ms": pct(t.lateness_ms),
        "cost_ms": pct(t.cost_ms),
    }
