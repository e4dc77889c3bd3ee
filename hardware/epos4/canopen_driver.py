"""Maxon EPOS4 over CANopen: CiA 402 drive control with ``canopen`` and ``python-can``.

Connecting (on ``canopen``'s blocking SDO client, with a receive thread running only for the
duration): reset the node's communication and wait for its boot-up; check it is a CiA 402
drive; write the axis' limits, motor data, profile and homing parameters; map the PDOs; start
the node. From then on nothing blocks and no thread of ours receives: every control period the
bench core calls ``read()`` (which drains what the bus received: TPDOs, EMCY, heartbeats) and,
after its commands, ``end_cycle()``; when every axis on the bus has staged its RPDOs the bus
sends them and one SYNC, and each drive answers with its TPDOs sampled at that SYNC. So the
loop reads the state of the previous SYNC, one period old, as on any CANopen master.

PDO mapping (all synchronous; RPDO objects in the order the drive must apply them):
    RPDO1 0x200+id: modes of operation 0x6060, target position 0x607A, controlword 0x6040
    RPDO2 0x300+id: target torque 0x6071 (cyclic synchronous torque)
    TPDO1 0x180+id: statusword 0x6041, position actual 0x6064, modes display 0x6061
    TPDO2 0x280+id: velocity actual 0x606C, current actual 0x6078
A drive that refuses the mapping, or a bench file with ``use_pdo: false``, gets the same objects
by SDO every period instead (blocking: a few round trips per axis per period, so a much lower
loop rate; ``bench/epos4.py`` measures the round trip).

The CiA 402 walk is asynchronous: ``enable()`` sets the goal and each period's controlword
moves the drive one transition closer (switch-on disabled -> ready to switch on -> operation
enabled), so it takes two or three periods. Set-points given meanwhile are sent and take effect
once the drive is enabled; the drive starts from where the shaft stands.

Faults: an EMCY from the drive becomes the sample's fault, with the EPOS4's code and text; a
drive that sends no TPDO for ``silent_cycles`` SYNCs is reported as silent (code 0x8130, a
heartbeat error seen from the host). The host produces a heartbeat the drive consumes, so a
host that stops (a hung loop, a pulled cable) faults the drive within
``heartbeat_timeout_factor`` heartbeat periods.
"""

from __future__ import annotations

import contextlib
import logging
import struct
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, ClassVar

import can
import canopen
from canopen.nmt import NmtError
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hardware.clock import Clock
from hardware.epos4 import od
from hardware.epos4.codes import (
    CW_CHANGE_IMMEDIATELY,
    CW_NEW_SETPOINT,
    MODE_NAMES,
    SW_OP_SPECIFIC_12,
    SW_OP_SPECIFIC_13,
    SW_TARGET_REACHED,
    Command,
    DriveState,
    ErrorCode,
    HomingMethod,
    OpMode,
    error_text,
    state_of,
)
from hardware.epos4.params import Epos4Params
from hardware.epos4.vbus import CopyFreeVirtualBus
from hardware.errors import DeviceFaultError, DeviceInitError, DeviceIOError, InterlockError
from hardware.protocols import ControlMode
from hardware.registry import DeviceContext
from hardware.samples import MotorSample, Quality

log = logging.getLogger(__name__)

SYNC_ID = 0x80
RPDO1 = struct.Struct("<biH")  # mode, target position, controlword
RPDO2 = struct.Struct("<h")  # target torque, per mille of rated torque
TPDO1 = struct.Struct("<Hib")  # statusword, position actual, modes display
TPDO2 = struct.Struct("<ih")  # velocity actual (rpm), current actual (per mille of rated)
EMCY = struct.Struct("<HB5s")
ENABLE_TIMEOUT_S = 0.5
NMT_OPERATIONAL = 5

MODE_OF_CONTROL = {
    ControlMode.POSITION: OpMode.CYCLIC_SYNC_POSITION,
    ControlMode.CURRENT: OpMode.CYCLIC_SYNC_TORQUE,
}
RPDO_LAYOUT = (
    (od.MODES_OF_OPERATION, 0, 8),
    (od.TARGET_POSITION, 0, 32),
    (od.CONTROLWORD, 0, 16),
)
RPDO2_LAYOUT = ((od.TARGET_TORQUE, 0, 16),)
TPDO_LAYOUT = ((od.STATUSWORD, 0, 16), (od.POSITION_ACTUAL, 0, 32), (od.MODES_DISPLAY, 0, 8))
TPDO2_LAYOUT = ((od.VELOCITY_ACTUAL, 0, 32), (od.CURRENT_ACTUAL, 0, 16))


# -- the bus -----------------------------------------------------------------------------
class CanLink:
    """One connection per bus in this process, shared by the axes on it; it sends their
    RPDOs and one SYNC per control period, and the host heartbeat."""

    _links: ClassVar[dict[str, CanLink]] = {}
    _registry_lock = threading.Lock()

    def __init__(self, spec: str, bitrate: int, clock: Clock) -> None:
        self.spec = spec
        self.clock = clock
        interface, _, channel = spec.partition(":")
        kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
        if interface != "virtual":
            kwargs["bitrate"] = bitrate
        try:
            # a virtual channel (the simulated bench) without python-can's per-frame deepcopy
            self.bus = (
                CopyFreeVirtualBus(channel=channel) if interface == "virtual" else can.Bus(**kwargs)
            )
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            hint = {
                "socketcan": "is the interface up (ip link set can0 up type can bitrate 1000000)?",
                "pcan": "is PEAK's PCAN-Basic library installed and the adapter plugged in?",
            }.get(interface, "check the bus spec in the bench file")
            raise DeviceInitError(f"cannot open CAN bus {spec!r}: {exc}; {hint}") from exc
        self.network = canopen.Network(self.bus)
        self.axes: list[Epos4Axis] = []
        self.fast: dict[int, Callable[[bytes, float], None]] = {}
        self.users = 0
        self.sync_index = 0
        self.syncs_sent = 0
        self.frames_sent = 0
        self.frames_received = 0
        self._staged: dict[Epos4Axis, list[tuple[int, bytes]]] = {}
        self._stage_t: float | None = None
        self._threaded = 0
        self._notifier: can.Notifier | None = None
        self._threaded_lock = threading.Lock()
        self._last_heartbeat: float | None = None

    @classmethod
    def acquire(cls, spec: str, bitrate: int, clock: Clock) -> CanLink:
        with cls._registry_lock:
            link = cls._links.get(spec)
            if link is None:
                link = cls._links[spec] = CanLink(spec, bitrate, clock)
            link.users += 1
            return link

    def release(self) -> None:
        with CanLink._registry_lock:
            self.users -= 1
            if self.users > 0:
                return
            del CanLink._links[self.spec]
        self._stop_notifier()
        self.bus.shutdown()

    # -- receiving ------------------------------------------------------------------------
    def dispatch(self, msg: can.Message) -> None:
        self.frames_received += 1
        handler = self.fast.get(msg.arbitration_id)
        if handler is not None:
            handler(bytes(msg.data), msg.timestamp)
        else:
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def dispatch_raw(self, can_id: int, data: bytes) -> None:
        """Handle one frame as if received (tests feed malformed ones through here)."""
        self.dispatch(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def pump(self) -> None:
        """Hand over everything received since the last call (no-op while a receive thread
        runs)."""
        if self._threaded:
            return
        recv = self.bus.recv
        while (msg := recv(0.0)) is not None:
            if not msg.is_error_frame:
                self.dispatch(msg)

    def wait_for(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Receive until ``done()`` or the timeout (simulated benches wait for the drives'
        replies so that a run does not depend on thread scheduling)."""
        deadline = time.monotonic() + timeout_s
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            msg = self.bus.recv(min(remaining, 0.01))
            if msg is not None and not msg.is_error_frame:
                self.dispatch(msg)
        return True

    @contextlib.contextmanager
    def threaded(self) -> Iterator[None]:
        """A receive thread for the duration (blocking SDO transfers need one)."""
        with self._threaded_lock:
            self._threaded += 1
            if self._notifier is None:
                self.pump()
                self._notifier = can.Notifier(self.bus, [_Listener(self)], timeout=0.02)
        try:
            yield
        finally:
            with self._threaded_lock:
                self._threaded -= 1
                if self._threaded == 0:
                    self._stop_notifier()

    def _stop_notifier(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None

    # -- sending --------------------------------------------------------------------------
    def send(self, can_id: int, data: bytes) -> None:
        self.frames_sent += 1
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def stage(self, axis: Epos4Axis, now: float, frames: list[tuple[int, bytes]]) -> None:
        """Queue one axis' frames for this period; the last axis to stage sends them all,
        then SYNC."""
        if self._stage_t is not None and now != self._stage_t and self._staged:
            self._flush(self._stage_t)  # an axis missed the last period: do not hold the rest
        self._stage_t = now
        self._staged[axis] = frames
        cyclic = [a for a in self.axes if a.connected]
        if all(a in self._staged for a in cyclic):
            self._flush(now)

    def _flush(self, now: float) -> None:
        staged, self._staged = self._staged, {}
        self._stage_t = None
        try:
            for frames in staged.values():
                for can_id, data in frames:
                    self.send(can_id, data)
            self._heartbeat(now)
            if any(a.params.produce_sync for a in staged):
                self.sync_index += 1
                self.syncs_sent += 1
                self.send(SYNC_ID, b"")
        except can.CanError as exc:
            for axis in staged:
                axis.bus_error(f"cannot send on {self.spec}: {exc}")
            return
        if self.clock.is_simulated:
            pdo_axes = [a for a in staged if a.transport == "pdo" and not a.silent_fault]
            self.wait_for(
                lambda: all(a.tpdo_sync == self.sync_index for a in pdo_axes),
                max((a.params.sdo_timeout_s for a in pdo_axes), default=0.0),
            )

    def _heartbeat(self, now: float) -> None:
        periods = [a.params.host_heartbeat_ms for a in self.axes if a.params.host_heartbeat_ms]
        if not periods:
            return
        if self._last_heartbeat is None or now - self._last_heartbeat >= min(periods) * 1e-3:
            self._last_heartbeat = now
            host = self.axes[0].params.host_node_id
            self.send(0x700 + host, bytes([NMT_OPERATIONAL]))


class _Listener(can.Listener):
    def __init__(self, link: CanLink) -> None:
        self.link = link

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame:
            self.link.dispatch(msg)


# -- one axis ----------------------------------------------------------------------------
class Epos4Axis:
    """A ``MotorAxis`` on one EPOS4 node."""

    def __init__(self, name: str, params: Epos4Params, context: DeviceContext) -> None:
        self.name = name
        self.params = params
        self.unit = params.unit
        self.geometry = params.geometry
        self.clock = context.clock
        self.link: CanLink | None = None
        self.node: canopen.RemoteNode | None = None
        self.connected = False
        self.transport = "pdo" if params.use_pdo else "sdo"
        self._od = od.object_dictionary(params.node_id)
        nid = params.node_id
        self._cob = {
            "rpdo1": 0x200 + nid,
            "rpdo2": 0x300 + nid,
            "tpdo1": 0x180 + nid,
            "tpdo2": 0x280 + nid,
            "emcy": 0x80 + nid,
            "heartbeat": 0x700 + nid,
        }
        # what the drive last told us
        self.statusword = 0
        self.position_counts = 0
        self.mode_display = 0
        self.velocity_rpm = 0
        self.current_permille = 0
        self.tpdo_sync = 0  # link.sync_index of the SYNC the last TPDO1 answered
        self._tpdo_count = 0
        self._emcy: tuple[int, str] | None = None
        self._host_fault: tuple[int | None, str] | None = None
        self.silent_fault = False
        self._heartbeat_t: float | None = None
        # what we ask of it
        self._goal = "disabled"  # disabled | enabled | quick_stop
        self._mode = OpMode.CYCLIC_SYNC_POSITION
        self._control = ControlMode.POSITION
        self._target_counts = 0
        self._target_torque = 0
        self._setpoint_edge = False  # profile position: raise bit 4 this period
        self._homing = "not_homed"  # not_homed | homing | homed | failed: ...
        self._homing_started: float | None = None
        self._fault_reset_cycles = 0
        self._walk_started: float | None = None
        self._last_cw = 0
        self._seq = 0
        self._silence_from = 0  # SYNC index from which silence counts (connect, fault reset)
        self._sdo_receiver: contextlib.ExitStack | None = None

    # -- lifecycle ------------------------------------------------------------------------
    def connect(self) -> None:
        p = self.params
        link = CanLink.acquire(p.bus, p.bitrate, self.clock)
        try:
            node = canopen.RemoteNode(p.node_id, self._od)
            node.sdo.RESPONSE_TIMEOUT = p.sdo_timeout_s
            link.network.add_node(node)
            self.link, self.node = link, node
            link.network.subscribe(self._cob["heartbeat"], self._on_heartbeat)
            with link.threaded():
                self._configure(node)
            if self.transport == "pdo":
                link.fast[self._cob["tpdo1"]] = self._on_tpdo1
                link.fast[self._cob["tpdo2"]] = self._on_tpdo2
            link.fast[self._cob["emcy"]] = self._on_emcy
            link.axes.append(self)
            if self.transport == "sdo":
                self._sdo_receiver = contextlib.ExitStack()
                self._sdo_receiver.enter_context(link.threaded())
            self._silence_from = link.sync_index
            self.connected = True
        except BaseException:
            self._detach()
            raise

    def _configure(self, node: canopen.RemoteNode) -> None:
        p, g = self.params, self.geometry
        where = f"node {p.node_id} on {p.bus}"
        node.nmt.send_command(0x82)  # reset communication: PDO mapping back to defaults
        try:
            node.nmt.wait_for_bootup(p.boot_timeout_s)
        except NmtError:
            raise DeviceInitError(
                f"no boot-up from {where} within {p.boot_timeout_s} s: is the drive powered, "
                "is the node id right, does the bitrate match?",
                device=self.name,
            ) from None
        device_type = self._upload(od.DEVICE_TYPE)
        if device_type & 0xFFFF != 402:
            raise DeviceInitError(
                f"{where} is not a CiA 402 drive (device type 0x{device_type:08X})",
                device=self.name,
            )
        vendor = self._upload(od.IDENTITY, 1)
        if vendor != od.MAXON_VENDOR_ID:
            log.warning("%s: vendor id 0x%08X is not maxon's; carrying on", self.name, vendor)
        rated_ma = round(p.nominal_current_a * 1000)
        rpm = g.rpm_from_speed
        homing = p.homing
        if homing.method == "actual_position":
            method = HomingMethod.ACTUAL_POSITION
        elif homing.direction == "positive":
            method = HomingMethod.CURRENT_THRESHOLD_POSITIVE
        else:
            method = HomingMethod.CURRENT_THRESHOLD_NEGATIVE
        host_timeout_ms = round(p.host_heartbeat_ms * p.heartbeat_timeout_factor)
        settings: list[tuple[int, int, int]] = [
            (od.RATED_CURRENT, 0, rated_ma),
            (od.RATED_TORQUE, 0, round(p.torque_constant_mnm_per_a * p.nominal_current_a * 1000)),
            (od.MAX_CURRENT, 0, round(p.current_limit_a / p.nominal_current_a * 1000)),
            (od.MAX_MOTOR_SPEED, 0, round(p.max_motor_speed_rpm)),
            (od.SOFTWARE_LIMITS, 1, g.to_counts(p.min_position)),
            (od.SOFTWARE_LIMITS, 2, g.to_counts(p.max_position)),
            (od.FOLLOWING_ERROR_WINDOW, 0, round(p.following_error_limit * g.counts_per_unit)),
            (od.FOLLOWING_ERROR_TIMEOUT, 0, round(p.following_error_time_s * 1000)),
            (od.PROFILE_VELOCITY, 0, round(rpm(p.profile_speed))),
            (od.PROFILE_ACCELERATION, 0, round(rpm(p.profile_acceleration))),
            (od.PROFILE_DECELERATION, 0, round(rpm(p.profile_acceleration))),
            (od.QUICK_STOP_DECELERATION, 0, round(rpm(p.profile_acceleration * 5))),
            (od.HOMING_METHOD, 0, int(method)),
            (od.HOMING_SPEEDS, 1, max(1, round(rpm(homing.speed)))),
            (od.HOMING_SPEEDS, 2, max(1, round(rpm(homing.speed)))),
            (od.HOMING_ACCELERATION, 0, round(rpm(p.profile_acceleration))),
            (od.HOME_POSITION, 0, g.to_counts(homing.home_position)),
            (od.HOME_OFFSET_MOVE, 0, g.to_counts(homing.offset)),
            (od.HOMING_CURRENT_THRESHOLD, 0, round(homing.current_threshold_a * 1000)),
            (od.PRODUCER_HEARTBEAT, 0, p.drive_heartbeat_ms),
            (
                od.CONSUMER_HEARTBEAT,
                1,
                (p.host_node_id << 16) | host_timeout_ms if p.host_heartbeat_ms else 0,
            ),
        ]
        for index, sub, value in settings:
            self._download(index, sub, value)
        if self.transport == "pdo":
            try:
                self._map_pdos()
            except DeviceInitError as exc:
                log.warning("%s: %s; falling back to SDO every period", self.name, exc)
                self.transport = "sdo"
                self._unmap_pdos()
        self._download(od.CONTROLWORD, 0, Command.DISABLE_VOLTAGE)
        self.statusword = self._upload(od.STATUSWORD)
        self.position_counts = self._upload(od.POSITION_ACTUAL)
        self.mode_display = self._upload(od.MODES_DISPLAY)
        self._target_counts = self.position_counts
        if state_of(self.statusword) is DriveState.FAULT:
            code = self._upload(od.ERROR_CODE)
            self._emcy = (code, error_text(code))
        node.nmt.send_command(0x01)  # operational: PDOs live

    def _map_pdos(self) -> None:
        nid = self.params.node_id
        maps = (
            (od.RPDO_COMM, od.RPDO_MAP, 0x200 + nid, RPDO_LAYOUT),
            (od.RPDO_COMM + 1, od.RPDO_MAP + 1, 0x300 + nid, RPDO2_LAYOUT),
            (od.TPDO_COMM, od.TPDO_MAP, 0x180 + nid, TPDO_LAYOUT),
            (od.TPDO_COMM + 1, od.TPDO_MAP + 1, 0x280 + nid, TPDO2_LAYOUT),
        )
        for comm, mapping, cob_id, layout in maps:
            self._download(comm, 1, od.PDO_DISABLED | cob_id)
            self._download(comm, 2, 1)  # synchronous, every SYNC
            self._download(mapping, 0, 0)
            for i, (index, sub, bits) in enumerate(layout, start=1):
                self._download(mapping, i, od.mapping_entry(index, sub, bits))
            self._download(mapping, 0, len(layout))
            self._download(comm, 1, cob_id)

    def _unmap_pdos(self) -> None:
        """Switch every PDO of ours off again, so that a half-mapped drive sends nothing."""
        nid = self.params.node_id
        for comm, cob_id in (
            (od.RPDO_COMM, 0x200 + nid),
            (od.RPDO_COMM + 1, 0x300 + nid),
            (od.TPDO_COMM, 0x180 + nid),
            (od.TPDO_COMM + 1, 0x280 + nid),
        ):
            self._download(comm, 1, od.PDO_DISABLED | cob_id)

    def close(self) -> None:
        if not self.connected:
            self._detach()
            return
        self.connected = False
        link, node = self.link, self.node
        assert link is not None
        assert node is not None
        if not self.silent_fault:
            try:
                with link.threaded():
                    self._download(od.CONTROLWORD, 0, Command.DISABLE_VOLTAGE)
                    self._download(od.CONSUMER_HEARTBEAT, 1, 0)  # we stop beating: not a fault
                    node.nmt.send_command(0x80)  # pre-operational: no more PDOs
            except (DeviceIOError, DeviceInitError) as exc:
                log.warning("%s: could not power down cleanly: %s", self.name, exc)
        self._detach()

    def _detach(self) -> None:
        link = self.link
        if link is None:
            return
        if self._sdo_receiver is not None:
            self._sdo_receiver.close()
            self._sdo_receiver = None
        for key in ("tpdo1", "tpdo2", "emcy"):
            link.fast.pop(self._cob[key], None)
        if self in link.axes:
            link.axes.remove(self)
        subs = link.network.subscribers.get(self._cob["heartbeat"], [])
        if self._on_heartbeat in subs:
            link.network.unsubscribe(self._cob["heartbeat"], self._on_heartbeat)
        if self.node is not None and self.params.node_id in link.network:
            del link.network[self.params.node_id]
        self.node = None
        self.link = None
        link.release()

    def stop(self, success: bool = True) -> None:
        if not self.connected:
            return
        if success and state_of(self.statusword) is DriveState.OPERATION_ENABLED:
            self._target_counts = self.position_counts  # hold here
            if self._mode is not OpMode.CYCLIC_SYNC_POSITION:
                self._mode = OpMode.CYCLIC_SYNC_POSITION
        else:
            self.disable()
        if self.transport == "sdo" or not success:
            self._send_now()

    # -- CiA 402 --------------------------------------------------------------------------
    def enable(self, mode: ControlMode = ControlMode.POSITION) -> None:
        self._require()
        fault = self._fault()
        if fault is not None:
            raise DeviceFaultError(
                f"cannot enable while faulted ({fault[1]}); reset the fault first",
                device=self.name,
                code=fault[0],
            )
        self._control = mode
        self._mode = MODE_OF_CONTROL[mode]
        self._target_counts = self.position_counts
        self._target_torque = 0
        if self._goal != "enabled":
            self._walk_started = None
        self._goal = "enabled"

    def disable(self) -> None:
        self._goal = "disabled"
        if self._homing == "homing":
            self._homing = "not_homed"

    def quick_stop(self) -> None:
        """CiA 402 quick stop: brake on the quick-stop ramp, then power off."""
        self._require()
        self._goal = "quick_stop"
        if self._homing == "homing":
            self._end_homing("not_homed")

    def reset_fault(self) -> None:
        self._require()
        self._host_fault = None
        self.silent_fault = False
        self._silence_from = self.link.sync_index if self.link is not None else 0
        if self._emcy is not None or state_of(self.statusword) is DriveState.FAULT:
            self._fault_reset_cycles = 2  # bit 7 high one period, then low
        self._goal = "disabled"

    # -- set-points -----------------------------------------------------------------------
    def command_position(self, position: float) -> None:
        self._require_mode(ControlMode.POSITION)
        self._check_limits(position)
        self._target_counts = self.geometry.to_counts(position)

    def command_current(self, current_a: float) -> None:
        self._require_mode(ControlMode.CURRENT)
        p = self.params
        if abs(current_a) > p.current_limit_a:
            raise InterlockError(
                f"current set-point {current_a:.3f} A exceeds the limit {p.current_limit_a} A",
                device=self.name,
                interlock="current_limit",
            )
        self._target_torque = round(current_a / p.nominal_current_a * 1000)

    def move_to(self, position: float) -> None:
        """A profile-position move at ``profile_speed`` (jogging). The axis must be enabled."""
        self._require()
        self._check_limits(position)
        if self._goal != "enabled":
            raise DeviceIOError("enable the axis before moving it", device=self.name)
        self._mode = OpMode.PROFILE_POSITION
        self._target_counts = self.geometry.to_counts(position)
        self._setpoint_edge = True

    def home(self) -> None:
        """Start homing as configured; ``read().homing`` follows it."""
        self._require()
        fault = self._fault()
        if fault is not None:
            raise DeviceFaultError(
                f"cannot home while faulted ({fault[1]})", device=self.name, code=fault[0]
            )
        self._goal = "enabled"
        self._walk_started = None
        self._mode = OpMode.HOMING
        self._homing = "homing"
        self._homing_started = self.clock.now()

    def _check_limits(self, position: float) -> None:
        p = self.params
        if not p.min_position <= position <= p.max_position:
            raise InterlockError(
                f"position {position:.4f} {self.unit} is outside the software limits "
                f"[{p.min_position}, {p.max_position}] {self.unit}",
                device=self.name,
                interlock="position_limit",
            )

    # -- the period -----------------------------------------------------------------------
    def read(self) -> MotorSample:
        link = self._require()
        if self.transport == "sdo":
            self._poll_sdo()
        else:
            link.pump()
            self._check_silent(link)
        now = self.clock.now()
        self._follow_homing(now)
        state = state_of(self.statusword)
        fault = self._fault()
        g = self.geometry
        self._seq += 1
        return MotorSample(
            seq=self._seq,
            host_time_s=now,
            device_time_s=None,
            quality=Quality.OK if fault is None else Quality.INVALID,
            position=g.from_counts(self.position_counts),
            velocity=g.speed_from_rpm(self.velocity_rpm),
            current_a=self.current_permille / 1000.0 * self.params.nominal_current_a,
            unit=self.unit,
            state=state.value if not self.silent_fault else "silent",
            mode=MODE_NAMES.get(self.mode_display, f"mode_{self.mode_display}"),
            enabled=state is DriveState.OPERATION_ENABLED and not self.silent_fault,
            fault_code=None if fault is None else fault[0],
            fault=None if fault is None else fault[1],
            homing=self._homing,
        )

    def end_cycle(self, now: float) -> None:
        """Stage this period's RPDOs; the bus sends them and SYNC once every axis has."""
        if not self.connected or self.link is None:
            return
        cw = self._controlword(now)
        if self.transport == "sdo":
            self._send_sdo(cw)
            return
        frames = [(self._cob["rpdo1"], RPDO1.pack(self._mode, self._target_counts, cw))]
        if self._mode is OpMode.CYCLIC_SYNC_TORQUE:
            frames.append((self._cob["rpdo2"], RPDO2.pack(self._target_torque)))
        self.link.stage(self, now, frames)

    def _send_now(self) -> None:
        """Send this axis' controlword at once, outside the period (a safe stop at close)."""
        if self.link is None:
            return
        cw = self._controlword(self.clock.now())
        if self.transport == "sdo":
            self._send_sdo(cw)
        else:
            try:
                self.link.send(self._cob["rpdo1"], RPDO1.pack(self._mode, self._target_counts, cw))
                self.link.send(SYNC_ID, b"")
            except can.CanError as exc:
                log.warning("%s: could not send the stop: %s", self.name, exc)

    def _controlword(self, now: float) -> int:
        """One step of the CiA 402 walk toward the goal."""
        if self._fault_reset_cycles:
            self._fault_reset_cycles -= 1
            cw = int(Command.FAULT_RESET) if self._fault_reset_cycles else 0
            self._last_cw = cw
            return cw
        state = state_of(self.statusword)
        goal = self._goal
        if goal == "quick_stop":
            cw = int(Command.QUICK_STOP)
            if state is DriveState.SWITCH_ON_DISABLED:
                self._goal = "disabled"
        elif goal == "disabled" or state is DriveState.FAULT:
            cw = int(Command.DISABLE_VOLTAGE)
        elif state is DriveState.SWITCH_ON_DISABLED:
            cw = int(Command.SHUTDOWN)
        elif state is DriveState.QUICK_STOP_ACTIVE:
            cw = int(Command.QUICK_STOP)  # let it finish braking, then walk up again
        else:
            cw = int(Command.ENABLE_OPERATION)  # 3 + 4 from ready to switch on, or stay
            if state is DriveState.OPERATION_ENABLED and self.mode_display == self._mode:
                if self._mode is OpMode.PROFILE_POSITION and self._setpoint_edge:
                    cw |= CW_NEW_SETPOINT | CW_CHANGE_IMMEDIATELY
                    self._setpoint_edge = False
                elif self._mode is OpMode.HOMING and self._homing == "homing":
                    cw |= CW_NEW_SETPOINT  # held high while homing: dropping it aborts
        if goal == "enabled" and state is not DriveState.OPERATION_ENABLED:
            if self._walk_started is None:
                self._walk_started = now
            elif now - self._walk_started > ENABLE_TIMEOUT_S and self._host_fault is None:
                self._host_fault = (
                    None,
                    f"the drive did not reach operation enabled within {ENABLE_TIMEOUT_S} s "
                    f"(it stays {state.value})",
                )
                self._goal = "disabled"
        self._last_cw = cw
        return cw

    def _follow_homing(self, now: float) -> None:
        if self._homing != "homing":
            return
        sw = self.statusword
        in_homing = (
            self.mode_display == OpMode.HOMING
            and state_of(sw) is DriveState.OPERATION_ENABLED
            and self._last_cw & CW_NEW_SETPOINT
        )
        if in_homing and sw & SW_OP_SPECIFIC_13:
            self._end_homing("failed: the drive reports a homing error")
        elif in_homing and sw & SW_OP_SPECIFIC_12 and sw & SW_TARGET_REACHED:
            self._end_homing("homed")
        elif self._fault() is not None:
            self._end_homing("failed: the drive faulted while homing")
        elif (
            self._homing_started is not None
            and now - self._homing_started > self.params.homing.timeout_s
        ):
            self._end_homing(f"failed: not homed within {self.params.homing.timeout_s} s")

    def _end_homing(self, outcome: str) -> None:
        self._homing = outcome
        self._homing_started = None
        self._mode = MODE_OF_CONTROL[self._control]
        self._target_counts = self.position_counts  # hold where homing ended
        self._target_torque = 0

    def _check_silent(self, link: CanLink) -> None:
        if self.silent_fault or link.sync_index == 0:
            return
        missed = link.sync_index - max(self.tpdo_sync, self._silence_from)
        # on a real bus the TPDO answering the latest SYNC may still be on its way; a simulated
        # bench has waited for it
        in_flight = 0 if self.clock.is_simulated else 1
        if missed - in_flight >= self.params.silent_cycles:
            self.silent_fault = True
            self._host_fault = (
                int(ErrorCode.CAN_HEARTBEAT),
                f"node silent: no PDO from node {self.params.node_id} for {missed - in_flight} "
                f"control period(s) (detected by the host)",
            )

    def _fault(self) -> tuple[int | None, str] | None:
        if self._host_fault is not None:
            return self._host_fault
        if state_of(self.statusword) in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            if self._emcy is not None:
                return self._emcy
            return (None, "the drive is in fault (no EMCY received)")
        return None

    def bus_error(self, message: str) -> None:
        self._host_fault = (None, message)

    # -- received frames ------------------------------------------------------------------
    def _on_tpdo1(self, data: bytes, timestamp: float) -> None:
        if len(data) < TPDO1.size:
            log.warning("%s: TPDO1 of %d bytes ignored", self.name, len(data))
            return
        self.statusword, self.position_counts, self.mode_display = TPDO1.unpack_from(data)
        assert self.link is not None
        self.tpdo_sync = self.link.sync_index
        self._tpdo_count += 1

    def _on_tpdo2(self, data: bytes, timestamp: float) -> None:
        if len(data) < TPDO2.size:
            log.warning("%s: TPDO2 of %d bytes ignored", self.name, len(data))
            return
        self.velocity_rpm, self.current_permille = TPDO2.unpack_from(data)

    def _on_emcy(self, data: bytes, timestamp: float) -> None:
        if len(data) < 3:
            log.warning("%s: EMCY of %d bytes ignored", self.name, len(data))
            return
        code, _register, _ = EMCY.unpack_from(data.ljust(8, b"\0"))
        if code == 0:
            self._emcy = None  # error reset
        else:
            self._emcy = (
                code,
                f"{error_text(code)} (EMCY from node {self.params.node_id})",
            )
            if self.transport == "pdo":
                self.statusword = (self.statusword & ~0x4F) | 0x08  # fault, ahead of the TPDO

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._heartbeat_t = timestamp

    # -- SDO transport --------------------------------------------------------------------
    def _poll_sdo(self) -> None:
        try:
            self.statusword = self._upload(od.STATUSWORD)
            self.position_counts = self._upload(od.POSITION_ACTUAL)
            self.mode_display = self._upload(od.MODES_DISPLAY)
            self.velocity_rpm = self._upload(od.VELOCITY_ACTUAL)
            self.current_permille = self._upload(od.CURRENT_ACTUAL)
        except DeviceIOError as exc:
            self._host_fault = (None, str(exc))

    def _send_sdo(self, cw: int) -> None:
        try:
            self._download(od.MODES_OF_OPERATION, 0, int(self._mode))
            if self._mode is OpMode.CYCLIC_SYNC_TORQUE:
                self._download(od.TARGET_TORQUE, 0, self._target_torque)
            else:
                self._download(od.TARGET_POSITION, 0, self._target_counts)
            self._download(od.CONTROLWORD, 0, cw)
            if self.params.produce_sync and self.link is not None:
                self.link.send(SYNC_ID, b"")  # CSP and CST still apply set-points at SYNC
        except (DeviceIOError, can.CanError) as exc:
            self._host_fault = (None, str(exc))

    def _upload(self, index: int, sub: int = 0) -> int:
        assert self.node is not None
        var = self._variable(index, sub)
        try:
            raw = self.node.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            raise DeviceIOError(
                f"node {self.params.node_id} refused to read {var.name} (0x{index:04X}:{sub}): "
                f"{exc}",
                device=self.name,
            ) from None
        except SdoCommunicationError as exc:
            raise DeviceIOError(
                f"no answer from node {self.params.node_id} reading {var.name} "
                f"(0x{index:04X}:{sub}): {exc}",
                device=self.name,
            ) from None
        value = var.decode_raw(raw)
        if not isinstance(value, int):
            raise DeviceIOError(f"{var.name} is not a number: {value!r}", device=self.name)
        return value

    def _download(self, index: int, sub: int, value: int) -> None:
        assert self.node is not None
        var = self._variable(index, sub)
        try:
            self.node.sdo.download(index, sub, var.encode_raw(value))
        except SdoAbortedError as exc:
            raise DeviceInitError(
                f"node {self.params.node_id} refused {var.name} (0x{index:04X}:{sub}) = "
                f"{value}: {exc}",
                device=self.name,
            ) from None
        except SdoCommunicationError as exc:
            raise DeviceIOError(
                f"no answer from node {self.params.node_id} writing {var.name} "
                f"(0x{index:04X}:{sub}): {exc}",
                device=self.name,
            ) from None
        except (struct.error, OverflowError) as exc:
            raise DeviceInitError(
                f"{var.name} (0x{index:04X}:{sub}) cannot hold {value}: {exc}", device=self.name
            ) from None

    def _variable(self, index: int, sub: int) -> canopen.objectdictionary.ODVariable:
        obj = self._od[index]
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            return obj
        var: canopen.objectdictionary.ODVariable = obj[sub]
        return var

    # -- guards ---------------------------------------------------------------------------
    def _require(self) -> CanLink:
        if not self.connected or self.link is None:
            raise DeviceIOError("not connected", device=self.name)
        return self.link

    def _require_mode(self, mode: ControlMode) -> None:
        self._require()
        if self._goal != "enabled":
            raise DeviceIOError("the drive is not enabled", device=self.name)
        if self._control is not mode or self._mode is not MODE_OF_CONTROL[mode]:
            raise DeviceIOError(
                f"the drive is in {MODE_NAMES.get(self._mode, str(self._mode))} mode, "
                f"not {mode.value}",
                device=self.name,
            )
