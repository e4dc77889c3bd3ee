"""The EPOS4 CANopen driver, back to back: the same test bodies run against the emulated EPOS4
on a virtual bus (always) and against a real drive (``NEEDLEBENCH_HARDWARE=epos4`` with
``NEEDLEBENCH_EPOS4_BUS=socketcan:can0`` and ``NEEDLEBENCH_EPOS4_NODE=1``; the axis must be
free to move +-2 mm). Fault injection exists only on the emulator; those tests skip on a real
drive."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest

from backend.config import MotorPlantConfig, TwinConfig, load_needle
from backend.twin import Twin
from hardware.clock import Clock, SimClock, WallClock
from hardware.epos4.canopen_driver import CanLink, Epos4Axis
from hardware.epos4.codes import ErrorCode
from hardware.epos4.emulator import Epos4Emulator
from hardware.epos4.params import Epos4EmulatorParams, Epos4Params
from hardware.errors import DeviceFaultError, DeviceInitError, DeviceIOError, InterlockError
from hardware.protocols import ControlMode, CyclicDevice, MotorAxis
from hardware.registry import DeviceContext
from hardware.samples import MotorSample
from tests.conftest import ROOT

FS1 = load_needle(ROOT / "configs/needles/fs1.yaml").design()
DT = 0.002
AXIS = {
    "min_position": -5.0,
    "max_position": 8.0,
    "homing": {
        "method": "current_threshold",
        "direction": "negative",
        "current_threshold_a": 0.15,
        "speed": 1.0,
        "offset": 6.0,
    },
}


@dataclass
class Rig:
    clock: Clock
    axis: Epos4Axis
    advance: Callable[[float], None]
    emulator: Epos4Emulator | None = None
    twin: Twin | None = None

    def tick(self, n: int = 1) -> MotorSample:
        sample = self.axis.read()
        for _ in range(n):
            self.advance(DT)
            sample = self.axis.read()
            self.axis.end_cycle(self.clock.now())
        return sample

    def until(self, done: Callable[[MotorSample], bool], seconds: float) -> MotorSample:
        sample = self.axis.read()
        for _ in range(round(seconds / DT)):
            sample = self.tick()
            if done(sample):
                return sample
        raise AssertionError(f"not reached within {seconds} s; last sample {sample}")

    def inject(self, kind: str) -> None:
        if self.emulator is None:
            pytest.skip("fault injection needs the emulator")
        self.emulator.inject(kind)


def _emulated(**overrides: Any) -> Iterator[Rig]:
    yield from _emulated_on("virtual:test", **overrides)


def _emulated_on(bus: str, **overrides: Any) -> Iterator[Rig]:
    clock = SimClock()
    twin = Twin(TwinConfig(motor=MotorPlantConfig(hard_stops_mm=(-6.0, 9.0))), FS1, clock)
    ctx = DeviceContext(clock=clock, world=twin)
    emu = Epos4Emulator("axis", Epos4EmulatorParams(bus=bus, node_id=3, actuator="tendon_pos"), ctx)
    where = emu.start()
    axis = Epos4Axis("axis", Epos4Params.model_validate({**AXIS, **where, **overrides}), ctx)

    def advance(dt: float) -> None:
        clock.advance(dt)
        twin.advance_to(clock.now())

    try:
        axis.connect()
        yield Rig(clock, axis, advance, emu, twin)
    finally:
        axis.close()
        emu.stop()


def _real(**overrides: Any) -> Iterator[Rig]:
    clock = WallClock()
    bus = os.environ.get("NEEDLEBENCH_EPOS4_BUS", "socketcan:can0")
    node = int(os.environ.get("NEEDLEBENCH_EPOS4_NODE", "1"))
    params = Epos4Params.model_validate({**AXIS, "bus": bus, "node_id": node, **overrides})
    axis = Epos4Axis("axis", params, DeviceContext(clock=clock))

    def advance(dt: float) -> None:
        time.sleep(dt)

    axis.connect()
    try:
        yield Rig(clock, axis, advance)
    finally:
        axis.close()


@pytest.fixture(
    params=[
        "emulator",
        pytest.param("hardware", marks=pytest.mark.hardware("epos4")),
    ]
)
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    yield from (_emulated() if request.param == "emulator" else _real())


def enabled(s: MotorSample) -> bool:
    return s.state == "operation_enabled"


# -- the driver ---------------------------------------------------------------------------
def test_is_a_motor_axis_on_a_cyclic_bus(rig: Rig) -> None:
    assert isinstance(rig.axis, MotorAxis)
    assert isinstance(rig.axis, CyclicDevice)


def test_state_machine_walks_up_and_back(rig: Rig) -> None:
    assert rig.tick().state == "switch_on_disabled"
    rig.axis.enable(ControlMode.POSITION)
    seen = []
    for _ in range(6):
        s = rig.tick()
        if not seen or seen[-1] != s.state:
            seen.append(s.state)
    assert seen == ["switch_on_disabled", "ready_to_switch_on", "operation_enabled"]
    assert s.enabled
    assert s.mode == "position"
    rig.axis.disable()
    assert rig.until(lambda s: s.state == "switch_on_disabled", 0.05).enabled is False
    # quick stop: operation enabled -> quick stop active -> switch on disabled
    rig.axis.enable(ControlMode.POSITION)
    rig.until(enabled, 0.05)
    rig.axis.quick_stop()
    rig.until(lambda s: s.state == "switch_on_disabled", 0.5)


def test_cyclic_synchronous_position_follows_a_ramp(rig: Rig) -> None:
    rig.axis.enable(ControlMode.POSITION)
    start = rig.until(enabled, 0.05).position
    for i in range(1, 501):  # 1 mm in 1 s
        rig.axis.command_position(start + i * 0.002)
        s = rig.tick()
    s = rig.tick(100)
    assert s.position == pytest.approx(start + 1.0, abs=0.002)
    assert abs(s.velocity) < 0.05
    assert s.mode == "position"
    if rig.twin is not None:  # the nut really moved, by the lead screw and gear
        assert rig.twin.actuator("tendon_pos").nut_mm == pytest.approx(start + 1.0, abs=0.002)


def test_cyclic_synchronous_torque_applies_the_current(rig: Rig) -> None:
    rig.axis.enable(ControlMode.CURRENT)
    rig.until(enabled, 0.05)
    with pytest.raises(DeviceIOError, match="not position"):
        rig.axis.command_position(0.0)
    rig.axis.command_current(0.05)
    # the set-point takes effect at the next SYNC and shows in the TPDO after it; later the
    # back-EMF of the free-running motor eats into the 6 V supply and the current falls
    s = rig.tick(3)
    assert s.mode == "current"
    assert s.current_a == pytest.approx(0.05, abs=0.002)
    assert rig.tick(5).velocity > 0  # the nut pulls in
    rig.axis.command_current(0.0)
    rig.tick(5)


def test_profile_position_move(rig: Rig) -> None:
    rig.axis.enable(ControlMode.POSITION)
    start = rig.until(enabled, 0.05).position
    t0 = rig.clock.now()
    rig.axis.move_to(start + 1.5)
    s = rig.until(lambda s: abs(s.position - (start + 1.5)) < 0.002 and abs(s.velocity) < 1e-3, 3)
    assert s.mode == "profile_position"
    # the profile speed is respected: 1.5 mm at 2 mm/s takes at least 0.75 s (more with the
    # ramps up and down)
    assert rig.axis.params.profile_speed == 2.0
    assert rig.clock.now() - t0 >= 0.75 - DT


def test_homing_against_the_hard_stop(rig: Rig) -> None:
    if rig.twin is not None:  # start somewhere arbitrary, as after power-up
        rig.axis.enable(ControlMode.POSITION)
        rig.until(enabled, 0.05)
        rig.axis.move_to(2.0)
        rig.until(lambda s: abs(s.position - 2.0) < 0.002, 3)
    rig.axis.home()
    s = rig.until(lambda s: s.homing != "homing", 20)
    assert s.homing == "homed"
    assert s.position == pytest.approx(0.0, abs=0.002)
    assert rig.tick(3).mode == "position"  # back to cyclic, holding home
    if rig.twin is not None:  # 6 mm back off the stop at -6 mm: the twin's home, to 10 um
        assert rig.twin.actuator("tendon_pos").nut_mm == pytest.approx(0.0, abs=0.01)


def test_homing_on_the_stored_zero() -> None:
    for rig in _emulated(homing={"method": "actual_position", "home_position": 1.25}):
        rig.axis.enable(ControlMode.POSITION)
        rig.until(enabled, 0.05)
        rig.axis.home()
        s = rig.until(lambda s: s.homing != "homing", 0.1)
        assert s.homing == "homed"
        assert s.position == pytest.approx(1.25, abs=1e-4)


def test_limits_are_refused_with_a_clear_error(rig: Rig) -> None:
    rig.axis.enable(ControlMode.POSITION)
    rig.until(enabled, 0.05)
    with pytest.raises(InterlockError, match=r"outside the software limits \[-5.0, 8.0\] mm"):
        rig.axis.command_position(8.5)
    with pytest.raises(InterlockError, match="outside the software limits"):
        rig.axis.move_to(-5.5)
    rig.axis.enable(ControlMode.CURRENT)
    rig.tick(2)
    with pytest.raises(InterlockError, match=r"exceeds the limit 0.3 A") as exc:
        rig.axis.command_current(0.31)
    assert exc.value.interlock == "current_limit"
    assert rig.tick(3).fault is None  # refused before anything reached the drive


@pytest.mark.parametrize(
    ("kind", "code"),
    [
        ("over_current", ErrorCode.OVERCURRENT),
        ("following_error", ErrorCode.FOLLOWING_ERROR),
    ],
)
def test_injected_drive_faults_surface_within_one_period(rig: Rig, kind: str, code: int) -> None:
    rig.axis.enable(ControlMode.POSITION)
    rig.until(enabled, 0.05)
    rig.inject(kind)
    s = rig.tick()
    assert s.state == "fault"
    assert s.fault_code == code
    assert s.fault is not None
    assert "EMCY from node 3" in s.fault
    assert not s.enabled
    with pytest.raises(DeviceFaultError):
        rig.axis.enable(ControlMode.POSITION)
    rig.axis.reset_fault()
    assert rig.until(lambda s: s.state == "switch_on_disabled", 0.05).fault is None
    rig.axis.enable(ControlMode.POSITION)
    rig.until(enabled, 0.05)


def test_a_real_following_error_trips_the_drive(rig: Rig) -> None:
    rig.axis.enable(ControlMode.POSITION)
    start = rig.until(enabled, 0.05).position
    rig.axis.command_position(start + 3.0)  # 3 mm at once: the motor needs ~0.5 s
    s = rig.until(lambda s: s.fault is not None, 0.5)
    assert s.fault_code == ErrorCode.FOLLOWING_ERROR


def test_lost_heartbeat_faults_the_drive(rig: Rig) -> None:
    rig.axis.enable(ControlMode.POSITION)
    rig.until(enabled, 0.05)
    rig.inject("lost_heartbeat")
    assert rig.emulator is not None
    assert rig.emulator.drive is not None
    firmware = rig.emulator.drive.firmware
    limit = 50e-3 * 3  # host heartbeat 50 ms, consumer time 3 periods
    for _ in range(round(2 * limit / DT)):
        s = rig.tick()
        if firmware.state == "fault":
            break
    assert firmware.state == "fault"
    s = rig.tick()  # the host knows within one period of the drive
    assert s.fault_code == ErrorCode.CAN_HEARTBEAT
    rig.emulator.drive.clear_injection()
    rig.axis.reset_fault()
    assert rig.until(lambda s: s.state == "switch_on_disabled", 0.05).fault is None


def test_a_silent_node_is_reported(rig: Rig) -> None:
    rig.axis.enable(ControlMode.POSITION)
    rig.until(enabled, 0.05)
    rig.inject("node_silent")
    rig.tick()  # the reply to this period's SYNC may still be on its way
    s = rig.tick()
    assert s.state == "silent"
    assert s.fault_code == ErrorCode.CAN_HEARTBEAT
    assert s.fault is not None
    assert "node silent" in s.fault


def test_pdo_traffic_every_period(rig: Rig) -> None:
    link = rig.axis.link
    assert link is not None
    rig.tick()
    syncs, sent, received = link.syncs_sent, link.frames_sent, link.frames_received
    rig.tick(100)
    assert link.syncs_sent - syncs == 100
    assert link.frames_sent - sent >= 200  # RPDO1 and SYNC each period, heartbeats
    assert link.frames_received - received >= 200  # TPDO1 and TPDO2 each period


def test_sdo_transport_when_pdos_are_off() -> None:
    for rig in _emulated(use_pdo=False):
        assert rig.axis.transport == "sdo"
        rig.axis.enable(ControlMode.POSITION)
        rig.until(enabled, 0.05)
        rig.axis.command_position(0.02)
        s = rig.tick(50)
        assert s.position == pytest.approx(0.02, abs=0.001)


def test_malformed_frames_are_ignored(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    if rig.emulator is None:
        pytest.skip("needs the emulator's bus")
    link = rig.axis.link
    assert link is not None
    rig.axis.enable(ControlMode.POSITION)
    before = rig.until(enabled, 0.05)
    with caplog.at_level(logging.WARNING):
        link.dispatch_raw(0x180 + 3, b"\x01\x02")  # a truncated TPDO1
        link.dispatch_raw(0x80 + 3, b"\x10")  # a truncated EMCY
    s = rig.tick()
    assert s.state == before.state
    assert "TPDO1 of 2 bytes ignored" in caplog.text


# -- connecting -----------------------------------------------------------------------------
def test_no_boot_up_names_the_node_and_bus() -> None:
    clock = SimClock()
    axis = Epos4Axis(
        "ghost",
        Epos4Params(bus="virtual:nobody", node_id=9, boot_timeout_s=0.05),
        DeviceContext(clock=clock),
    )
    with pytest.raises(DeviceInitError, match="no boot-up from node 9 on virtual:nobody"):
        axis.connect()
    assert "virtual:nobody" not in CanLink._links


def test_an_unknown_interface_is_a_clear_error() -> None:
    axis = Epos4Axis("x", Epos4Params(bus="socketcan:nocan7"), DeviceContext(clock=SimClock()))
    with pytest.raises(DeviceInitError, match="cannot open CAN bus 'socketcan:nocan7'"):
        axis.connect()


def test_bus_specs_are_validated() -> None:
    with pytest.raises(ValueError, match="is not 'interface:channel'"):
        Epos4Params(bus="can0")
    with pytest.raises(ValueError, match="collides"):
        Epos4Params(node_id=127)


def test_a_drive_refusing_the_mapping_is_driven_by_sdo(caplog: pytest.LogCaptureFixture) -> None:
    clock = SimClock()
    twin = Twin(TwinConfig(), FS1, clock)
    ctx = DeviceContext(clock=clock, world=twin)
    emu = Epos4Emulator(
        "axis", Epos4EmulatorParams(bus="virtual:strict", node_id=3, actuator="tendon_pos"), ctx
    )
    where = emu.start()
    assert emu.drive is not None
    emu.drive.od[0x6078].pdo_mappable = False  # a firmware that will not map current actual
    axis = Epos4Axis("axis", Epos4Params.model_validate({**AXIS, **where}), ctx)
    try:
        with caplog.at_level(logging.WARNING):
            axis.connect()
        assert axis.transport == "sdo"
        assert "refused" in caplog.text
        assert "falling back to SDO" in caplog.text
        rig = Rig(
            clock, axis, lambda dt: (clock.advance(dt), twin.advance_to(clock.now())), emu, twin
        )
        axis.enable(ControlMode.POSITION)
        rig.until(enabled, 0.05)
        axis.command_position(0.01)
        assert rig.tick(50).position == pytest.approx(0.01, abs=0.001)
    finally:
        axis.close()
        emu.stop()


def _vcan0() -> bool:
    import can

    try:
        can.Bus(interface="socketcan", channel="vcan0").shutdown()
    except (OSError, can.CanError, ImportError):
        return False
    return True


@pytest.mark.skipif(not _vcan0(), reason="no socketcan vcan0 here (modprobe vcan; ip link add)")
def test_the_emulator_serves_on_socketcan_vcan0() -> None:
    for rig in _emulated_on("socketcan:vcan0"):
        rig.axis.enable(ControlMode.POSITION)
        rig.until(enabled, 0.5)
