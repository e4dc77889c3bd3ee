"""An emulated EPOS4 on a CAN bus: a ``canopen.LocalNode`` serving ``hardware.epos4.od``, with
the drive's PDO, SYNC, NMT, heartbeat and EMCY behaviour, powering one of the twin's actuators
through ``hardware.epos4.firmware``.

The LocalNode gives the SDO server, the NMT slave and the EMCY producer; the PDOs a real drive
builds from its mapping objects are built here the same way, from what the host wrote into
0x1400-0x1A03, when the node enters operational. Synchronous RPDOs (type 0-240) are latched and
applied at the next SYNC; then every synchronous TPDO is sampled and sent, so the host reads
the state of the instant it sent SYNC.

Emulators on the same channel share one bus connection and one receive thread (``_Hub``). In a
simulated bench the channel name is made unique per twin, so benches in one process never hear
each other. Injected faults: ``over_current``, ``following_error``, ``lost_heartbeat`` (the
drive stops hearing the host's heartbeat and faults when its consumer time runs out) and
``node_silent`` (the node stops sending and answering anything).
"""

from __future__ import annotations

import logging
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import can
import canopen
from can.interfaces.virtual import channels_lock as virtual_channels_lock
from canopen.sdo import SdoAbortedError

from hardware.clock import Clock
from hardware.epos4 import od
from hardware.epos4.firmware import Firmware, SdoAbort
from hardware.epos4.od import N_PDO as PDO_SLOTS
from hardware.epos4.od import split_mapping
from hardware.epos4.params import Epos4EmulatorParams
from hardware.epos4.vbus import CopyFreeVirtualBus
from hardware.errors import DeviceInitError
from hardware.registry import DeviceContext
from hardware.world import Actuator

log = logging.getLogger(__name__)

SYNC_ID = 0x80
NMT_ID = 0x000
HEARTBEAT_BASE = 0x700
FORMATS = {8: "b", 16: "h", 32: "i"}  # signed; unsigned objects are packed from their value
UNSIGNED = {8: "B", 16: "H", 32: "I"}
FAULTS = ("over_current", "following_error", "lost_heartbeat", "node_silent")


@dataclass
class _Pdo:
    cob_id: int
    transmission: int
    objects: list[tuple[int, int, str]]  # (index, subindex, struct code)
    layout: struct.Struct


class _DeliveringBus(CopyFreeVirtualBus):
    """A python-can virtual bus whose frames are handed to the emulator in the sender's thread
    instead of queued for a receive thread.

    In one process a receive thread of the emulator would compete with the control loop for the
    interpreter lock, and its replies would come late whenever it lost. Delivered this way, a
    drive answers a SYNC before the host's ``send`` returns, as fast as a real one on the wire,
    and a run does not depend on thread scheduling. The host's side of the bus is a virtual bus
    with its queue (``CopyFreeVirtualBus`` too)."""

    def __init__(self, channel: str, deliver: Callable[[can.Message], None]) -> None:
        super().__init__(channel=channel, receive_own_messages=False)
        inbox = _Inbox(deliver)
        with virtual_channels_lock:
            self.channel[self.channel.index(self.queue)] = inbox  # type: ignore[call-overload]
            self.queue = inbox  # type: ignore[assignment]


class _Inbox:
    def __init__(self, deliver: Callable[[can.Message], None]) -> None:
        self._deliver = deliver

    def put(self, msg: can.Message, block: bool = True, timeout: float | None = None) -> None:
        try:
            self._deliver(msg)
        except Exception:  # an emulator bug must not surface as the sender's bus error
            log.exception("emulated EPOS4 failed on frame 0x%03X", msg.arbitration_id)


class _Hub:
    """One bus connection shared by the emulated nodes on a channel: on a virtual bus frames
    are delivered in the sender's thread (``_DeliveringBus``); on a real interface (socketcan
    vcan0, for a second process to talk to) a receive thread hands them over."""

    _hubs: ClassVar[dict[str, _Hub]] = {}
    _lock = threading.Lock()

    def __init__(self, interface: str, channel: str) -> None:
        self.key = f"{interface}:{channel}"
        try:
            if interface == "virtual":
                self.bus: can.BusABC = _DeliveringBus(channel, self._deliver)
            else:
                self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceInitError(f"cannot open CAN bus {self.key}: {exc}") from exc
        self.network = canopen.Network(self.bus)
        if interface != "virtual":
            self.network.NOTIFIER_CYCLE = 0.05
            self.network.connect()  # starts the notifier on the bus passed in
        self.users = 0

    def _deliver(self, msg: can.Message) -> None:
        if not msg.is_error_frame and not msg.is_remote_frame:
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    @classmethod
    def acquire(cls, interface: str, channel: str) -> _Hub:
        with cls._lock:
            hub = cls._hubs.get(f"{interface}:{channel}")
            if hub is None:
                hub = cls._hubs[f"{interface}:{channel}"] = _Hub(interface, channel)
            hub.users += 1
            return hub

    def release(self) -> None:
        with _Hub._lock:
            self.users -= 1
            if self.users > 0:
                return
            del _Hub._hubs[self.key]
        if self.network.notifier is not None:
            self.network.disconnect()
        else:
            self.bus.shutdown()


class EmulatedEpos4:
    """One node: the CAN-side behaviour of an EPOS4 around its firmware."""

    def __init__(
        self,
        params: Epos4EmulatorParams,
        clock: Clock,
        actuator: Actuator | None,
        host_node_id: int = 127,
    ) -> None:
        self.params = params
        self.clock = clock
        self.node_id = params.node_id
        self.host_node_id = host_node_id
        self.od = od.object_dictionary(params.node_id, params.product)
        self.node = canopen.LocalNode(params.node_id, self.od)
        defaults = {}
        for obj in self.od.values():
            members = obj.values() if hasattr(obj, "values") else [obj]
            for var in members:
                if isinstance(var.default, int):
                    defaults[(var.index, var.subindex)] = var.default
        self.firmware = Firmware(
            clock, actuator, params.encoder_counts_per_turn, params.servo, self._emcy, defaults
        )
        self.actuator = actuator
        self.silent = False
        self.nmt_state = "INITIALISING"
        self._rpdos: dict[int, _Pdo] = {}
        self._tpdos: list[_Pdo] = []
        self._latched: list[tuple[_Pdo, bytes]] = []
        self._hub: _Hub | None = None
        self._sync_count = 0
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.frames_in = 0
        self.frames_out = 0

    # -- lifecycle ------------------------------------------------------------------------
    def attach(self, hub: _Hub) -> None:
        self._hub = hub
        net = hub.network
        net.add_node(self.node)
        net.unsubscribe(NMT_ID, self.node.nmt.on_command)  # NMT handled here, with resets
        net.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        net.subscribe(self.node.sdo.rx_cobid, self._on_sdo)
        net.subscribe(NMT_ID, self._on_nmt)
        net.subscribe(SYNC_ID, self._on_sync)
        net.subscribe(HEARTBEAT_BASE + self.host_node_id, self._on_host_heartbeat)
        if self.actuator is not None:
            self.actuator.attach_drive(self.firmware)
        self._boot()

    def detach(self) -> None:
        if self._hub is None:
            return
        net = self._hub.network
        self.node.nmt.stop_heartbeat()
        for can_id, cb in (
            (self.node.sdo.rx_cobid, self._on_sdo),
            (NMT_ID, self._on_nmt),
            (SYNC_ID, self._on_sync),
            (HEARTBEAT_BASE + self.host_node_id, self._on_host_heartbeat),
        ):
            if callback_subscribed(net, can_id, cb):
                net.unsubscribe(can_id, cb)
        for pdo in self._rpdos.values():
            if callback_subscribed(net, pdo.cob_id, self._on_rpdo):
                net.unsubscribe(pdo.cob_id, self._on_rpdo)
        self._rpdos.clear()
        # hand back what LocalNode subscribed, so that it can unsubscribe it itself
        net.subscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        net.subscribe(NMT_ID, self.node.nmt.on_command)
        del net[self.node_id]
        if self.actuator is not None:
            self.actuator.attach_drive(None)
        self._hub = None

    def inject(self, kind: str) -> None:
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r} (known: {', '.join(FAULTS)})")
        if kind == "node_silent":
            self.silent = True
            self.node.nmt.stop_heartbeat()
        else:
            self.firmware.inject(kind)

    def clear_injection(self) -> None:
        """Undo ``lost_heartbeat`` and ``node_silent`` (a reconnected cable)."""
        self.firmware.drop_heartbeats = False
        if self.silent:
            self.silent = False
            self._start_heartbeat()

    # -- frames in ------------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> None:
        if self.silent or self._hub is None:
            return
        self.frames_out += 1
        self._hub.network.send_message(can_id, data)

    def _boot(self) -> None:
        self.nmt_state = "PRE-OPERATIONAL"
        self._send(HEARTBEAT_BASE + self.node_id, b"\x00")  # boot-up
        self.node.nmt._state = 127
        self._start_heartbeat()

    def _start_heartbeat(self) -> None:
        period = self.firmware.values[(od.PRODUCER_HEARTBEAT, 0)]
        if period > 0 and not self.silent:
            self.node.nmt.start_heartbeat(period)
        else:
            self.node.nmt.stop_heartbeat()

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.silent or len(data) < 2:
            return
        command, target = data[0], data[1]
        if target not in (0, self.node_id):
            return
        self.frames_in += 1
        if command in (0x81, 0x82):  # reset node / reset communication
            self._disable_pdos()
            if command == 0x81:
                self.firmware.reset()
            else:
                self.firmware.reset_communication()
            self.node.nmt.stop_heartbeat()
            self._boot()
        elif command == 0x01:
            self._build_pdos()
            self.nmt_state = "OPERATIONAL"
            self.node.nmt._state = 5
            self.node.nmt.update_heartbeat()
        elif command == 0x02:
            self._disable_pdos()
            self.nmt_state = "STOPPED"
            self.node.nmt._state = 4
            self.node.nmt.update_heartbeat()
        elif command == 0x80:
            self._disable_pdos()
            self.nmt_state = "PRE-OPERATIONAL"
            self.node.nmt._state = 127
            self.node.nmt.update_heartbeat()

    def _on_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.silent or self.nmt_state == "STOPPED":
            return
        self.frames_in += 1
        self.node.sdo.on_request(can_id, data, timestamp)

    def _on_host_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.firmware.host_heartbeat(self.clock.now())

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.silent or self.nmt_state != "OPERATIONAL":
            return
        pdo = self._rpdos.get(can_id)
        if pdo is None:
            return
        self.frames_in += 1
        if len(data) < pdo.layout.size:
            self._emcy(0x8210, 0x11)  # CAN PDO length error: the drive reports, ignores it
            return
        if pdo.transmission <= 240:
            self._latched.append((pdo, bytes(data)))
        else:
            self._apply(pdo, bytes(data))

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.silent:
            return
        now = self.clock.now()
        self.firmware.supervise_heartbeat(now, self.host_node_id)
        if self.nmt_state != "OPERATIONAL":
            return
        latched, self._latched = self._latched, []
        for pdo, payload in latched:
            self._apply(pdo, payload)
        self.firmware.sync(now)
        self._sync_count += 1
        for pdo in self._tpdos:
            every = pdo.transmission
            if 1 <= every <= 240 and self._sync_count % every == 0:
                self._send(pdo.cob_id, self._sample(pdo))

    def tick(self) -> None:
        """Periodic supervision for a standalone emulator, where no SYNC may come."""
        if not self.silent:
            self.firmware.supervise_heartbeat(self.clock.now(), self.host_node_id)

    # -- PDOs -----------------------------------------------------------------------------
    def _apply(self, pdo: _Pdo, payload: bytes) -> None:
        values = pdo.layout.unpack_from(payload)
        for (index, sub, _), value in zip(pdo.objects, values, strict=True):
            try:
                self.firmware.write(index, sub, value)
            except SdoAbort as exc:
                log.info("node %d: RPDO write to 0x%04X refused: %s", self.node_id, index, exc)

    def _sample(self, pdo: _Pdo) -> bytes:
        fw = self.firmware
        with fw.lock:
            values = [fw.read(index, sub) for index, sub, _ in pdo.objects]
        return pdo.layout.pack(*values)

    def _compile(self, comm: int, mapping: int) -> _Pdo | None:
        values = self.firmware.values
        cob_id = values[(comm, 1)]
        if cob_id & od.PDO_DISABLED:
            return None
        count = values[(mapping, 0)]
        objects = []
        for i in range(1, count + 1):
            index, sub, bits = od.split_mapping(values[(mapping, i)])
            var = self._variable(index, sub)
            signed = var.data_type in (od.I8, od.I16, od.I32)
            code = (FORMATS if signed else UNSIGNED).get(bits)
            if code is None or len(var) != bits:
                raise SdoAbort(0x06040042, f"mapping 0x{index:04X}:{sub} with {bits} bits")
            objects.append((index, sub, code))
        layout = struct.Struct("<" + "".join(c for _, _, c in objects))
        return _Pdo(cob_id & 0x7FF, values[(comm, 2)], objects, layout)

    def _variable(self, index: int, sub: int) -> canopen.objectdictionary.ODVariable:
        obj = self.od[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
        if not var.pdo_mappable:
            raise SdoAbort(0x06040041, f"0x{index:04X}:{sub} cannot be mapped to a PDO")
        return var

    def _build_pdos(self) -> None:
        self._disable_pdos()
        assert self._hub is not None
        for n in range(od.N_PDO):
            try:
                rpdo = self._compile(od.RPDO_COMM + n, od.RPDO_MAP + n)
                tpdo = self._compile(od.TPDO_COMM + n, od.TPDO_MAP + n)
            except SdoAbort as exc:
                log.warning("node %d: PDO %d not built: %s", self.node_id, n + 1, exc)
                continue
            if rpdo is not None:
                self._rpdos[rpdo.cob_id] = rpdo
                self._hub.network.subscribe(rpdo.cob_id, self._on_rpdo)
            if tpdo is not None:
                self._tpdos.append(tpdo)

    def _disable_pdos(self) -> None:
        if self._hub is not None:
            for cob_id in self._rpdos:
                if callback_subscribed(self._hub.network, cob_id, self._on_rpdo):
                    self._hub.network.unsubscribe(cob_id, self._on_rpdo)
        self._rpdos.clear()
        self._tpdos.clear()
        self._latched.clear()

    # -- object access from the SDO server ------------------------------------------------
    def _on_read(
        self, index: int, subindex: int, od: canopen.objectdictionary.ODVariable
    ) -> int | str | None:
        if od.data_type == canopen.objectdictionary.VISIBLE_STRING:
            return None  # served from the dictionary's default
        try:
            return self.firmware.read(index, subindex)
        except KeyError:
            return None

    def _on_write(
        self, index: int, subindex: int, od: canopen.objectdictionary.ODVariable, data: bytes
    ) -> None:
        value = od.decode_raw(data)
        if not isinstance(value, int):
            return
        is_mapping = 0x1600 <= index < 0x1600 + PDO_SLOTS or 0x1A00 <= index < 0x1A00 + PDO_SLOTS
        if is_mapping and subindex > 0 and value != 0:
            mapped, sub, bits = split_mapping(value)
            try:
                var = self._variable(mapped, sub)
            except (KeyError, SdoAbort):
                raise SdoAbortedError(0x06040041) from None  # object cannot be mapped
            if len(var) != bits:
                raise SdoAbortedError(0x06040042) from None  # mapping exceeds the PDO length
        try:
            self.firmware.write(index, subindex, value)
        except SdoAbort as exc:
            raise SdoAbortedError(exc.code) from None
        if index == 0x1017:
            self._start_heartbeat()

    def _emcy(self, code: int, register: int) -> None:
        self._send(0x80 + self.node_id, struct.pack("<HB5x", code, register))


def callback_subscribed(network: canopen.Network, can_id: int, cb: Callable[..., None]) -> bool:
    return cb in network.subscribers.get(can_id, [])


def split_bus(spec: str) -> tuple[str, str]:
    interface, _, channel = spec.partition(":")
    return interface, channel


class Epos4Emulator:
    """The ``Emulator`` a bench starts for one EPOS4 device: one emulated node on the bus."""

    def __init__(
        self,
        name: str,
        params: Epos4EmulatorParams,
        context: DeviceContext,
        private_channel: bool = True,
    ) -> None:
        """``private_channel``: inside a simulated bench a virtual channel is made unique to
        the bench's twin; a standalone emulator serves the channel exactly as named."""
        self.name = name
        self.params = params
        self.context = context
        self.private_channel = private_channel
        self.drive: EmulatedEpos4 | None = None
        self._hub: _Hub | None = None

    def start(self) -> dict[str, object]:
        interface, channel = split_bus(self.params.bus)
        world = self.context.world
        actuator = None
        if world is not None:
            try:
                actuator = world.actuator(self.params.actuator)
            except KeyError:
                raise DeviceInitError(
                    f"the twin has no actuator named {self.params.actuator!r}", device=self.name
                ) from None
            if interface == "virtual" and self.private_channel:
                channel = f"{channel}@{id(world):x}"  # one bus per bench in this process
        hub = _Hub.acquire(interface, channel)
        drive = EmulatedEpos4(self.params, self.context.clock, actuator)
        try:
            drive.attach(hub)
        except Exception:
            hub.release()
            raise
        self._hub, self.drive = hub, drive
        return {"bus": f"{interface}:{channel}", "node_id": self.params.node_id}

    def inject(self, kind: str) -> None:
        if self.drive is None:
            raise RuntimeError("the emulator is not running")
        self.drive.inject(kind)

    def stop(self) -> None:
        if self.drive is not None:
            self.drive.detach()
            self.drive = None
        if self._hub is not None:
            self._hub.release()
            self._hub = None
