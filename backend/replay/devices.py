"""Device backends that play a session back: what the player hands them, the core reads.

A replayed drive reports what the recorded drive reported, whatever it is commanded: the
session is sensor data, and a new controller's commands cannot move yesterday's needle (open-
loop replay; its commands are recorded, in the controller's topic, for comparison). The
recorded device's own parameters ride along unvalidated (limits, current limit), for the views
and the controller's limits, as the live bench had them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from pydantic import BaseModel, ConfigDict

from hardware.errors import DeviceIOError
from hardware.protocols import ControlMode, DeviceKind
from hardware.registry import BackendSpec, DeviceContext, Registry, builtin_registry
from hardware.samples import MotorSample, Sample

BACKENDS: dict[DeviceKind, str] = {
    DeviceKind.MOTOR: "replay-motor",
    DeviceKind.POSE_TRACKER: "replay-tracker",
    DeviceKind.FRAME_SOURCE: "replay-frames",
    DeviceKind.FBG_INTERROGATOR: "replay-fbg",
}


class ReplayParams(BaseModel):
    """Whatever the recorded device's parameters were (they are not its backend's any more)."""

    model_config = ConfigDict(extra="allow")


class ReplayDevice:
    """What every replayed device shares: nothing to open (the player reads the session)."""

    def __init__(self, name: str, params: BaseModel, context: DeviceContext) -> None:
        self.name = name
        self.params = params
        self.offered = 0

    def connect(self) -> None:
        """Nothing to open: the player reads the session."""

    def stop(self, success: bool = True) -> None:
        """Nothing moves: a replayed drive is a record."""

    def close(self) -> None:
        """Nothing to release."""


class ReplayMotor(ReplayDevice):
    """A drive as the session recorded it. Commands are taken and kept (the last of each), never
    acted on."""

    def __init__(self, name: str, params: BaseModel, context: DeviceContext) -> None:
        super().__init__(name, params, context)
        self.unit = str(getattr(params, "unit", "mm"))
        self._latest: MotorSample | None = None
        self.last_command: dict[str, Any] = {}

    def offer(self, sample: Sample) -> None:
        if not isinstance(sample, MotorSample):
            raise TypeError(f"{self.name}: a drive replays motor samples, not {sample!r}")
        self.offered += 1
        self._latest = sample
        self.unit = sample.unit

    def read(self) -> MotorSample:
        if self._latest is None:
            raise DeviceIOError("no recorded sample of this drive yet", device=self.name)
        return self._latest

    def _took(self, what: str, value: Any = None) -> None:
        self.last_command[what] = value

    def enable(self, mode: ControlMode = ControlMode.POSITION) -> None:
        self._took("enable", mode.value)

    def disable(self) -> None:
        self._took("disable")

    def command_position(self, position: float) -> None:
        self._took("position", position)

    def command_current(self, current_a: float) -> None:
        self._took("current_a", current_a)

    def reset_fault(self) -> None:
        self._took("reset_fault")

    def move_to(self, position: float) -> None:
        self._took("move_to", position)

    def home(self) -> None:
        self._took("home")

    def quick_stop(self) -> None:
        self._took("quick_stop")


class ReplayStream(ReplayDevice):
    """A tracker, frame source or interrogator: the samples handed over since the last drain."""

    def __init__(self, name: str, params: BaseModel, context: DeviceContext) -> None:
        super().__init__(name, params, context)
        self._pending: list[Sample] = []

    def offer(self, sample: Sample) -> None:
        self.offered += 1
        self._pending.append(sample)

    def drain(self) -> Sequence[Sample]:
        out, self._pending = self._pending, []
        return out


Replayed = ReplayMotor | ReplayStream


def replay_registry() -> Registry:
    """The built-in backends and the replaying ones (a replay bench names only these)."""
    registry = builtin_registry()
    for kind, name in BACKENDS.items():
        cls = "ReplayMotor" if kind is DeviceKind.MOTOR else "ReplayStream"
        registry.register(
            BackendSpec(
                name,
                kind,
                ReplayParams,
                f"backend.replay.devices:{cls}",
                description=f"a {kind.value} played back from a recorded session",
            )
        )
    return registry
