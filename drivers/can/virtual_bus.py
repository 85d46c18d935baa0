"""What every simulated CANopen device on a python-can bus shares (CiA 301), for the emulated drives
(`virtual_drive`) and the emulated I/O behind the ZB12A8 amplifiers (`virtual_io`).

`Cia301Device` is one node: a canopen `LocalNode` (SDO server, NMT slave, heartbeat producer) with
the device's object dictionary, and what CiA 301 and that dictionary say a real device does: SDO
aborts for an object (0x06020000) or sub-index (0x06090011) that does not exist, a read-only object
(0x06010002), a wrong length (0x06070010), a value outside the dictionary's range or allowed values
(0x06090030); PDO mapping only while the PDO is invalid (COB-ID bit 31) and its count is 0 (else
0x06010000, the code CANopenNode uses), in pre-operational where the dictionary restricts it
(0x08000022), of objects that exist (0x06020000) and are mappable that way (0x06040041), at most 64
bits (0x06040042); no COB-ID change of a valid PDO (0x06090030); no SDO in NMT stopped. PDOs run as
the master mapped them, from NMT start on. The heartbeat consumer (0x1016:01) supervises from the
first heartbeat after it is written, in every NMT state, on wall time (python-can's timestamps).

`BusDevices` is the set of devices on one bus: the bus, canopen's network with periodic frames sent
by whoever services it (`_LockstepNetwork`), servicing from a thread or in lockstep with the
master (`service()` right after its SYNC: deterministic on a loaded machine), SYNC following, and
ONE `fpga_sim` emulation behind all of them (`SharedPhysics`: the arm couples the joints).
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import can
import canopen
import numpy as np
from canopen.nmt import NMT_STATES
from canopen.objectdictionary import NUMBER_TYPES, ODVariable
from canopen.sdo import SdoAbortedError

from drivers.can import cia402 as c4
from drivers.can.dictionary import find, load_dictionary, value_problem
from drivers.can.profiles import PDO_INVALID
from fpga_sim.drive import MEASUREMENT
from fpga_sim.process import Emulation
from model.params import DEFAULT_PARAMS, ItbotParams

ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_READ_ONLY = 0x06010002
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_NOT_IN_OD = 0x06020000
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022
_NMT_CODES = {name: code for code, name in NMT_STATES.items()}
_COMM = (range(0x1400, 0x1600), range(0x1800, 0x1A00))
_MAPPING = {range(0x1600, 0x1800): "rx", range(0x1A00, 0x1C00): "tx"}
Live = dict[tuple[int, int], str]  # (index, sub) -> attribute holding the live value


def _mapping_direction(index: int) -> str | None:
    for indices, direction in _MAPPING.items():
        if index in indices:
            return direction
    return None


def _codec(pdo: canopen.pdo.PdoMap, live: Live) -> tuple[struct.Struct, tuple[tuple[int, int], ...]]:
    """A struct packing the map's byte-aligned variables in order, and their (index, sub)."""
    codes = []
    for var in pdo.map:
        if var.offset % 8 or var.length != len(var.od) or (var.index, var.subindex) not in live:
            raise ValueError(f"PDO 0x{pdo.cob_id:03X}: cannot map 0x{var.index:04X} ({var.length} bits)")
        codes.append(var.od.STRUCT_TYPES[var.od.data_type].format.lstrip("<"))
    return struct.Struct("<" + "".join(codes)), tuple((var.index, var.subindex) for var in pdo.map)


class _Periodic:
    """A periodic frame sent by whoever services the drives, when due (canopen's task interface)."""

    def __init__(self, net: _LockstepNetwork, can_id: int, data: bytes, period: float) -> None:
        self.net, self.period, self.due = net, period, time.perf_counter()
        self.msg = can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False)

    def poll(self, now: float) -> None:
        if now >= self.due:
            self.net.bus.send(self.msg)
            self.due += self.period
            if self.due <= now:  # serviced late: no burst of catch-up frames
                self.due = now + self.period

    def update(self, data: bytes) -> None:
        self.msg.data = bytearray(data)

    def stop(self) -> None:
        if self in self.net.periodic:
            self.net.periodic.remove(self)


class _LockstepNetwork(canopen.Network):
    """canopen's Network with periodic frames (the NmtSlave heartbeat producer) sent from
    `service()` instead of a python-can thread, which a busy RT loop can starve of the GIL for over
    100 ms and so fake a heartbeat loss."""

    def __init__(self, bus: can.BusABC) -> None:
        super().__init__(bus)
        self.periodic: list[_Periodic] = []

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> _Periodic:
        task = _Periodic(self, can_id, data, period)
        self.periodic.append(task)
        return task

    def poll(self) -> None:
        now = time.perf_counter()
        for task in tuple(self.periodic):  # a hook may stop one meanwhile
            task.poll(now)


def _error_register(code: int) -> int:
    """0x1001 bits for an EMCY code: generic, plus current / voltage / temperature / communication."""
    return 0x01 | {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10}.get(code >> 12, 0)


class Cia301Device:
    """One simulated CANopen node (module doc). Subclasses name the dictionary and the live objects
    (`LIVE`), apply writes to them (`write`) and react to NMT and heartbeat loss."""

    DICTIONARY: Path
    LIVE: Live = {}

    def __init__(self, owner: BusDevices, node_id: int) -> None:
        self.owner = owner
        self.od = load_dictionary(self.DICTIONARY, node_id)  # an EDS says $NODEID + ...
        self.node = canopen.LocalNode(node_id, self.od)
        serve = self.node.sdo.on_request  # no SDO in NMT stopped (CiA 301): wrapped before the network
        self.node.sdo.on_request = lambda can_id, data, ts: None if self.nmt == c4.HB_STOPPED else \
            serve(can_id, data, ts)
        self.nmt = c4.HB_PRE_OPERATIONAL
        self.error_register = 0
        self.rpdos: list[tuple[canopen.pdo.PdoMap, struct.Struct, tuple[tuple[int, int], ...]]] = []
        self.tpdos: list[tuple[can.Message, struct.Struct, tuple[tuple[int, int], ...]]] = []
        self.consumer: tuple[int, float] | None = None  # (producer node, timeout s) from 0x1016:01
        self.master_seen: float | None = None  # bus timestamp (time.time()) of the last consumed heartbeat
        self.emcy_sent: list[int] = []  # EMCY error codes sent (tests)
        self.heartbeat_stopped = False
        self.drop = 0  # TPDO cycles to drop (-1 = until cleared)
        self.corrupt = 0  # TPDO cycles to send truncated
        self._values: dict[tuple[int, int], int] = {}  # what stored() returns, kept beside canopen's store
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)

    def store(self, index: int, sub: int, value: int) -> None:
        """Put a value into the dictionary as the device's own firmware does (no SDO rules)."""
        self.node.data_store.setdefault(index, {})[sub] = find(self.od, index, sub).encode_raw(value)
        self._values[(index, sub)] = value

    def stored(self, index: int, sub: int) -> int:
        """A stored (not live) value: what was written or commissioned, else the dictionary default."""
        value = self._values.get((index, sub))
        if value is None:
            value = find(self.od, index, sub).decode_raw(self.node.get_data(index, sub))
            self._values[(index, sub)] = value
        return value

    # ---- object access (SDO server callbacks and PDOs)
    def _read(self, index: int, subindex: int, od: object) -> int | None:
        name = self.LIVE.get((index, subindex))
        return None if name is None else getattr(self, name)

    def _write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        """An SDO download: the CiA 301 rules and the dictionary's range first, then the value."""
        value = od.decode_raw(data) if od.data_type in NUMBER_TYPES else data
        if od.data_type in NUMBER_TYPES:
            self.check_write(index, subindex, od, value)
            self._values[(index, subindex)] = value  # canopen stores it once the callbacks return
        if (index, subindex) in self.LIVE:
            self.write(index, subindex, value)
        elif (index, subindex) == (c4.OD_CONSUMER_HEARTBEAT, 1):
            self._arm_consumer(value)

    def write(self, index: int, sub: int, value: int) -> None:
        """A write to a live object, by SDO or RPDO (a device without writable live objects refuses)."""
        raise SdoAbortedError(ABORT_READ_ONLY)

    def check_write(self, index: int, sub: int, var: ODVariable, value: int) -> None:
        """Raise the SDO abort a CiA 301 device answers to this download (module doc)."""
        if value_problem(var, value):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if sub == 1 and any(index in r for r in _COMM):
            old = self.stored(index, 1)
            if not old & PDO_INVALID and not value & PDO_INVALID and (old ^ value) & 0x7FF:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # a valid PDO keeps its COB-ID
            return
        direction = _mapping_direction(index)
        if direction is None:
            return
        if getattr(var, "write_restriction", None) == "PreOP" and self.nmt == c4.HB_OPERATIONAL:
            raise SdoAbortedError(ABORT_DEVICE_STATE)
        if not self.stored(index - 0x200, 1) & PDO_INVALID:
            raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)  # invalidate the PDO first
        if sub:
            if self.stored(index, 0):
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)  # count to 0 first
            if value:
                self._mappable(value, direction)
            return
        bits = 0
        for entry in range(1, value + 1):
            if find(self.od, index, entry) is None:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            bits += self._mappable(self.stored(index, entry), direction)
        if bits > 64:
            raise SdoAbortedError(ABORT_PDO_LENGTH)

    def _mappable(self, entry: int, direction: str) -> int:
        """The bit length of a mapping entry (index << 16 | sub << 8 | bits) after CiA 301's checks."""
        target = find(self.od, entry >> 16, (entry >> 8) & 0xFF)
        if target is None:
            raise SdoAbortedError(ABORT_NOT_IN_OD)
        if getattr(target, "pdo_direction", "") not in (direction, "both") or entry & 0xFF != len(target):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        return entry & 0xFF

    def emergency(self, code: int) -> None:
        """An EMCY with `code` and the matching error register 0x1001."""
        self.error_register = _error_register(code)
        self.emcy_sent.append(code)
        self.node.emcy.send(code, self.error_register)

    # ---- NMT and heartbeat consumer
    def on_nmt(self) -> None:
        """Follow the NmtSlave's state: PDOs from the OD on entering OPERATIONAL, boot-up and
        PRE-OPERATIONAL after a reset (`left_operational` / `reset` for the device's own reaction)."""
        new = _NMT_CODES[self.node.nmt.state]
        if new == self.nmt:
            return
        if self.nmt == c4.HB_OPERATIONAL:
            self.left_operational()
        self.nmt = new
        if new == c4.HB_OPERATIONAL:
            self._start_pdos()
        elif new == c4.HB_BOOTUP:  # reset node / communication
            self.reset()
            self.error_register = 0
            self.node.nmt.send_command(c4.NMT_RESET_NODE)  # boot-up message
            self.node.nmt.send_command(c4.NMT_PRE_OPERATIONAL)  # heartbeat restarts from 0x1017
            self.nmt = c4.HB_PRE_OPERATIONAL

    def left_operational(self) -> None:
        """NMT left OPERATIONAL (its PDOs stop)."""

    def reset(self) -> None:
        """NMT reset node / communication."""

    def _start_pdos(self) -> None:
        self.node.rpdo.read()  # canopen parses the mapping the master downloaded into the OD
        self.node.tpdo.read()
        self.rpdos = [(m, *_codec(m, self.LIVE)) for m in self.node.rpdo.map.values() if m.enabled and m.map]
        self.tpdos = []
        for m in self.node.tpdo.map.values():
            if m.enabled and m.map:
                codec, objects = _codec(m, self.LIVE)
                frame = can.Message(arbitration_id=m.cob_id, data=bytearray(codec.size), is_extended_id=False)
                self.tpdos.append((frame, codec, objects))
        self.owner.follow(self.stored(c4.OD_SYNC_COB_ID, 0) & 0x7FF)

    def _arm_consumer(self, entry: int) -> None:
        """0x1016:01 = producer node << 16 | time ms; 0 (or either field 0) switches it off."""
        producer, ms = entry >> 16 & 0x7F, entry & 0xFFFF
        self.consumer = (producer, ms / 1000.0) if producer and ms else None
        self.master_seen = None  # supervision starts with the first heartbeat
        if self.consumer:
            self.owner.follow_heartbeat(producer, self)

    def on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.consumer and can_id == c4.HEARTBEAT_BASE + self.consumer[0]:
            self.master_seen = timestamp

    def supervise(self, now: float) -> None:
        """The heartbeat consumer: `heartbeat_lost` once the producer is silent too long."""
        if self.consumer and self.master_seen is not None and now - self.master_seen > self.consumer[1]:
            self.master_seen = None
            self.heartbeat_lost()

    def heartbeat_lost(self) -> None:
        self.emergency(c4.EMCY_HEARTBEAT)

    # ---- process data
    def latch_rpdos(self) -> None:
        """At a SYNC: apply what the synchronous RPDOs carried (an invalid value is ignored, as a
        device ignores an invalid RPDO)."""
        if self.nmt != c4.HB_OPERATIONAL:
            return
        for pdo, codec, objects in self.rpdos:
            if len(pdo.data) == codec.size:
                for (index, sub), value in zip(objects, codec.unpack_from(pdo.data), strict=True):
                    try:
                        self.write(index, sub, value)
                    except SdoAbortedError:
                        pass

    def transmit(self, bus: can.BusABC) -> None:
        """At a SYNC: send the TPDOs with the live values (unless a hook drops or truncates them)."""
        if self.nmt != c4.HB_OPERATIONAL:
            return
        if self.drop:
            if self.drop > 0:
                self.drop -= 1
            return
        for msg, codec, objects in self.tpdos:
            codec.pack_into(msg.data, 0, *(getattr(self, self.LIVE[o]) for o in objects))
            if self.corrupt:
                self.corrupt -= 1
                bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data[:-1],
                                     is_extended_id=False))
            else:
                bus.send(msg)


class SharedPhysics:
    """ONE fpga_sim emulation behind all the simulated devices on a bus (the arm couples the
    joints): the true state at the last SYNC, and one RT period per `step(currents)`."""

    def __init__(self, params: ItbotParams, q0: Sequence[float], dq0: Sequence[float]) -> None:
        self.params = params
        # spring-applied brakes clamp at power-on; the devices that switch them open them
        self.emulation = Emulation(params, q0, dq0, brakes_engaged=True)
        self.true_state = np.zeros(4)  # q1, q2, dq1, dq2 at the last SYNC (metrics and tests only)
        self.dir_n = [j.direction * j.gear_ratio for j in params.joints]

    @property
    def meas(self) -> np.ndarray:
        return self.emulation.meas

    def latch(self) -> np.ndarray:
        """The measurement at this SYNC (what the devices sample), with the true state copied."""
        m = self.emulation.meas
        true = MEASUREMENT.view(m)
        self.true_state[:] = (*true.q, *true.dq)
        return m

    def step(self) -> None:
        self.emulation.step()

    @property
    def current_setpoint(self) -> np.ndarray:
        """Motor currents (A) the devices command in the current period."""
        return self.emulation.i_ref.copy()


class BusDevices:
    """What every simulated device set on one bus shares: the bus, canopen's lockstep network,
    servicing (thread or lockstep), SYNC following and the physics. Subclasses add the devices and
    what happens at a SYNC (`_on_sync`)."""

    def __init__(self, params: ItbotParams | None, q0: Sequence[float], dq0: Sequence[float], interface: str,
                 channel: str, bitrate: int) -> None:
        self.params = params or DEFAULT_PARAMS
        self.physics = SharedPhysics(self.params, q0, dq0)
        self.emulation = self.physics.emulation
        self.true_state = self.physics.true_state
        self._bus = can.Bus(interface=interface, channel=channel, bitrate=bitrate)
        self._net = _LockstepNetwork(self._bus)
        self.devices: list[Cia301Device] = []
        self._watched: set[tuple[int, int]] = set()
        self._syncs: set[int] = set()
        self.syncs = 0  # SYNCs handled so far
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ---- servicing
    def service(self, wait_sync: float = 0.0) -> None:
        """Process every frame waiting on the bus; with `wait_sync` > 0 keep waiting up to that
        long until a SYNC has been handled (a kernel bus such as vcan may deliver it a little later)."""
        target = self.syncs + 1
        deadline = time.perf_counter() + wait_sync
        self._net.poll()
        try:
            while True:
                msg = self._bus.recv(0.0)
                if msg is None:
                    remaining = deadline - time.perf_counter()
                    if self.syncs >= target or remaining <= 0.0:
                        return
                    msg = self._bus.recv(remaining)
                    if msg is None:
                        return
                self._dispatch(msg)
        finally:
            self._supervise()

    def add(self, device: Cia301Device) -> None:
        """Put a device on the network; it announces itself with a boot-up message."""
        if self.devices:
            self._net.unsubscribe(c4.NMT_COB_ID, self._on_nmt)
        self._net[device.node.id] = device.node
        self._net.subscribe(c4.NMT_COB_ID, self._on_nmt)  # last: after each NmtSlave has updated its state
        self.devices.append(device)
        device.node.nmt.send_command(c4.NMT_RESET_NODE)  # boot-up message
        device.node.nmt.send_command(c4.NMT_PRE_OPERATIONAL)

    def _supervise(self) -> None:
        """Time-driven checks once the frames waiting have been seen (the heartbeat consumers)."""
        now = time.time()  # python-can's clock of message timestamps
        for device in self.devices:
            device.supervise(now)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        for device in self.devices:
            device.on_nmt()

    def follow_heartbeat(self, producer: int, device: Cia301Device) -> None:
        """Deliver `producer`'s heartbeats to `device` (its consumer was armed)."""
        key = (producer, device.node.id)
        if key not in self._watched:
            self._watched.add(key)
            self._net.subscribe(c4.HEARTBEAT_BASE + producer, device.on_heartbeat)

    def _dispatch(self, msg: can.Message) -> None:
        if not (msg.is_error_frame or msg.is_remote_frame):
            self._net.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def start_thread(self) -> None:
        """Serve frames from a background thread (SDO configuration needs answers while the
        master blocks); `stop_thread()` returns to synchronous `service()` calls."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._serve, name="itbot-virtual-drives", daemon=True)
            self._thread.start()

    @property
    def serving(self) -> bool:
        """True while the devices serve from their own thread (between `start_thread` and `stop_thread`)."""
        return self._thread is not None and self._thread.is_alive()

    def stop_thread(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None

    def _serve(self) -> None:
        while not self._stop.is_set():
            msg = self._bus.recv(0.005)
            while msg is not None:  # everything queued first: supervision judges the newest frames
                self._dispatch(msg)
                msg = self._bus.recv(0.0)
            self._net.poll()
            self._supervise()

    def close(self) -> None:
        """Stop serving, stop the heartbeats, release the bus. Idempotent."""
        self.stop_thread()
        for device in self.devices:
            device.node.nmt.stop_heartbeat()
        self._bus.shutdown()

    def follow(self, sync_cob_id: int) -> None:
        """Listen to this SYNC COB-ID (every device takes its period from SYNC); the devices' own
        SYNC COB-ID from the start, in any NMT state."""
        if sync_cob_id not in self._syncs:
            self._syncs.add(sync_cob_id)
            self._net.subscribe(sync_cob_id, self._on_sync)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """One RT period: latch, sample, transmit, advance the physics (the subclass's devices)."""
        raise NotImplementedError

    def stop_heartbeat(self, device: Cia301Device) -> None:
        """`device` stops producing its heartbeat (until `resume_heartbeat`)."""
        device.heartbeat_stopped = True
        device.node.nmt.stop_heartbeat()

    def resume_heartbeat(self, device: Cia301Device) -> None:
        """`device`'s heartbeat producer runs again with its 0x1017 period (the first one at once)."""
        device.heartbeat_stopped = False
        device.node.nmt.start_heartbeat(device.stored(c4.OD_PRODUCER_HEARTBEAT, 0))

    @property
    def current_setpoint(self) -> np.ndarray:
        """Motor currents (A) commanded in the current period."""
        return self.physics.current_setpoint
