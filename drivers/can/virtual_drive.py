"""Simulated CiA 402 drives on any python-can bus, with the iTbot physics behind them.

`VirtualDrives` plays both joint drives: one canopen `LocalNode` per joint (SDO server, NMT slave
and heartbeat producer from canopen, object dictionary from itbot_drive.eds), the CiA 402
state machine of `cia402`, PDOs mapped however the master configured them by SDO, EMCY on faults,
and ONE `fpga_sim` emulation for both joints (the arm couples them). Each SYNC is one RT period:
latch the RPDOs (controlword, target torque), sample the TPDOs (statusword, position actual =
hall increments, torque actual from the measured current), then advance `step_period` with the
target torque converted to motor current (per-mille of 0x6076 / kt).

Frames are processed in whichever thread calls `service()`: a background thread while the master
configures by SDO (`start_thread`), then synchronously, the master calling `service()` right after
its SYNC (python-can's `virtual` bus lives in one process, and lockstep keeps tests deterministic
on a loaded machine); the heartbeats are sent from there too, when due. Fault hooks
(`inject_fault`, `stop_heartbeat`, `drop_tpdos`, `corrupt_tpdos`, `inject_error_frames`) act at
the next SYNC; a persistent fault survives fault reset edges until `clear_fault`, and
`resume_heartbeat` / `clear_injected` bring back what the hooks took away, so that the master's
recovery can be tested against a cause that persists and one that is gone.
"""

from __future__ import annotations

import struct
import threading
import time
from collections import deque
from collections.abc import Sequence

import can
import canopen
import numpy as np
from canopen.nmt import NMT_STATES
from canopen.sdo import SdoAbortedError

from drivers.can import cia402 as c4
from fpga_sim.drive import M_COUNT1, M_DQ1, M_I1, M_Q1
from fpga_sim.process import Emulation
from rt_core.params import DEFAULT_PARAMS, ItbotParams

_ABORT_VALUE_RANGE = 0x06090030
_SUPPORTED_MODES = (c4.MODE_NONE, c4.MODE_CST)
_NMT_CODES = {name: code for code, name in NMT_STATES.items()}
# Object -> attribute of _Axis holding its live value (read by SDO and TPDOs, written by SDO/RPDOs).
_LIVE = {c4.OD_CONTROLWORD: "controlword", c4.OD_STATUSWORD: "statusword", c4.OD_MODES: "mode",
         c4.OD_MODES_DISPLAY: "mode", c4.OD_POSITION_ACTUAL: "position", c4.OD_VELOCITY_ACTUAL: "velocity",
         c4.OD_TARGET_TORQUE: "target", c4.OD_TORQUE_ACTUAL: "torque", c4.OD_ERROR_CODE: "error_code",
         c4.OD_ERROR_REGISTER: "error_register", c4.OD_MAX_TORQUE: "max_torque",
         c4.OD_QUICK_STOP_OPTION: "quick_stop_option", c4.OD_RATED_TORQUE: "rated_torque"}


def _codec(pdo: canopen.pdo.PdoMap) -> tuple[struct.Struct, tuple[int, ...]]:
    """A struct packing the map's byte-aligned variables in order, and their object indices."""
    codes = []
    for var in pdo.map:
        if var.offset % 8 or var.length != len(var.od) or var.index not in _LIVE:
            raise ValueError(f"PDO 0x{pdo.cob_id:03X}: cannot map 0x{var.index:04X} ({var.length} bits)")
        codes.append(var.od.STRUCT_TYPES[var.od.data_type].format.lstrip("<"))
    return struct.Struct("<" + "".join(codes)), tuple(var.index for var in pdo.map)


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
    `VirtualDrives.service` instead of a python-can thread, which a busy RT loop can starve of the
    GIL for over 100 ms and so fake a heartbeat loss."""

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


class _Axis:
    """One joint's drive: its LocalNode, CiA 402 device control and process data (drive units)."""

    def __init__(self, owner: VirtualDrives, k: int, node_id: int, rated_mnm: int, kt: float) -> None:
        self.owner = owner
        self.k = k
        self.kt = kt
        self.node = canopen.LocalNode(node_id, str(c4.EDS_PATH))
        self.state = c4.SWITCH_ON_DISABLED  # transitions 0 and 1 are automatic after power-up
        self.controlword = 0
        self.mode = c4.MODE_NONE
        self.target = 0  # per-mille
        self.position = 0  # increments
        self.velocity = 0  # motor rpm
        self.torque = 0  # per-mille
        self.error_code = 0
        self.error_register = 0
        self.max_torque = 32767
        self.quick_stop_option = 2
        self.rated_torque = rated_mnm
        self.nmt = c4.HB_PRE_OPERATIONAL
        self.rpdos: list[tuple[canopen.pdo.PdoMap, struct.Struct, tuple[int, ...]]] = []
        self.tpdos: list[tuple[can.Message, struct.Struct, tuple[int, ...]]] = []
        self.consumer: tuple[int, float] | None = None  # (producer node, timeout s) from 0x1016
        self.master_seen: float | None = None  # bus timestamp of the last consumed heartbeat
        self.commands: deque[int] = deque(maxlen=64)  # controlword changes, newest last (tests)
        # Hooks, applied at the next SYNC by the servicing thread.
        self.pending_fault: int | None = None
        self.fault_persists = False
        self.heartbeat_stopped = False
        self.drop = 0  # TPDO cycles to drop (-1 = until cleared)
        self.corrupt = 0  # TPDO cycles to send truncated
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)

    @property
    def statusword(self) -> int:
        return c4.statusword_of(self.state)

    # ---- object access (SDO server callbacks and PDOs)
    def _read(self, index: int, subindex: int, od: object) -> int | None:
        name = _LIVE.get(index) if subindex == 0 else None
        return None if name is None else getattr(self, name)

    def _write(self, index: int, subindex: int, od: canopen.objectdictionary.ODVariable, data: bytes) -> None:
        if subindex == 0 and index in _LIVE:
            self.write(index, od.decode_raw(data))

    def write(self, index: int, value: int) -> None:
        """A write to a live object, by SDO or RPDO; an unusable value is an SDO abort."""
        if index == c4.OD_CONTROLWORD:
            self.command(value)
        elif index == c4.OD_MODES:
            if value not in _SUPPORTED_MODES:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)
            self.mode = value
        elif index == c4.OD_TARGET_TORQUE:
            self.target = value
        elif index == c4.OD_MAX_TORQUE:
            self.max_torque = value
        elif index == c4.OD_QUICK_STOP_OPTION:
            self.quick_stop_option = value
        elif index == c4.OD_RATED_TORQUE:
            if value <= 0:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)
            self.rated_torque = value
        else:
            raise SdoAbortedError(0x06010002)  # read-only object

    def command(self, controlword: int) -> None:
        """Apply a controlword: CiA 402 transition, fault reset on the rising edge of bit 7."""
        new = c4.transition(self.state, controlword, self.controlword, self.quick_stop_option)
        if self.state == c4.FAULT and new != c4.FAULT:
            if self.fault_persists:
                new = c4.FAULT  # the cause is still there: the reset does not take
            else:
                self.error_code = self.error_register = 0
                self.node.emcy.reset()
        if controlword != self.controlword:
            self.commands.append(controlword)
        self.controlword = controlword
        self.state = new

    def fault(self, code: int) -> None:
        """Transition 13: fault reaction (torque off at once), 0x603F/0x1001 set, EMCY sent."""
        if self.state in (c4.FAULT, c4.FAULT_REACTION_ACTIVE):
            return
        self.state = c4.FAULT_REACTION_ACTIVE
        self.error_code = code
        self.error_register = _error_register(code)
        self.node.emcy.send(code, self.error_register)

    # ---- NMT
    def on_nmt(self) -> None:
        """Follow the NmtSlave's state: PDOs from the OD on entering OPERATIONAL, torque off when
        leaving it (abort connection), boot-up and PRE-OPERATIONAL after a reset."""
        new = _NMT_CODES[self.node.nmt.state]
        if new == self.nmt:
            return
        if self.nmt == c4.HB_OPERATIONAL and self.state in (c4.OPERATION_ENABLED, c4.QUICK_STOP_ACTIVE):
            self.state = c4.SWITCH_ON_DISABLED
        self.nmt = new
        if new == c4.HB_OPERATIONAL:
            self._start_pdos()
        elif new == c4.HB_BOOTUP:  # reset node / communication
            self.state = c4.SWITCH_ON_DISABLED
            self.error_code = self.error_register = 0
            self.node.nmt.send_command(c4.NMT_RESET_NODE)  # boot-up message
            self.node.nmt.send_command(c4.NMT_PRE_OPERATIONAL)  # heartbeat restarts from 0x1017
            self.nmt = c4.HB_PRE_OPERATIONAL

    def _start_pdos(self) -> None:
        self.node.rpdo.read()  # canopen parses the mapping the master downloaded into the OD
        self.node.tpdo.read()
        self.rpdos = [(m, *_codec(m)) for m in self.node.rpdo.map.values() if m.enabled and m.map]
        self.tpdos = []
        for m in self.node.tpdo.map.values():
            if m.enabled and m.map:
                codec, indices = _codec(m)
                frame = can.Message(arbitration_id=m.cob_id, data=bytearray(codec.size), is_extended_id=False)
                self.tpdos.append((frame, codec, indices))
        entry = self.node.sdo[c4.OD_CONSUMER_HEARTBEAT][1].raw
        producer, ms = entry >> 16 & 0x7F, entry & 0xFFFF
        self.consumer = (producer, ms / 1000.0) if producer and ms else None
        self.master_seen = None
        self.owner.follow(self.node.sdo[c4.OD_SYNC_COB_ID].raw & 0x7FF, self.consumer)

    def on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.consumer and can_id == c4.HEARTBEAT_BASE + self.consumer[0]:
            self.master_seen = timestamp

    # ---- one SYNC
    def tick(self, timestamp: float) -> None:
        """Automatic transitions, RPDO latch, pending and supervision faults at a SYNC."""
        if self.state == c4.FAULT_REACTION_ACTIVE:
            self.state = c4.FAULT  # 14
        elif self.state == c4.QUICK_STOP_ACTIVE and not c4.quick_stop_stays(self.quick_stop_option):
            self.state = c4.SWITCH_ON_DISABLED  # quick stop completed (12, automatic)
        if self.nmt == c4.HB_OPERATIONAL:
            for pdo, codec, indices in self.rpdos:
                if len(pdo.data) == codec.size:
                    for index, value in zip(indices, codec.unpack_from(pdo.data), strict=True):
                        try:
                            self.write(index, value)
                        except SdoAbortedError:
                            pass  # a bad mapped value is ignored, as a drive ignores an invalid RPDO
        if self.pending_fault is not None:
            code, self.pending_fault = self.pending_fault, None
            self.fault(code)
        elif self.consumer and self.master_seen is not None and \
                timestamp - self.master_seen > self.consumer[1]:
            self.master_seen = None
            self.fault(c4.EMCY_HEARTBEAT)

    def current_setpoint(self) -> float:
        """Motor current (A) for the target torque: only when enabled in CST, within 0x6072."""
        if self.state != c4.OPERATION_ENABLED or self.mode != c4.MODE_CST:
            return 0.0
        permille = max(-self.max_torque, min(self.max_torque, self.target))
        return permille * self.rated_torque * 1e-6 / self.kt

    def sample(self, meas: np.ndarray, dir_n: float) -> None:
        """Process data from the emulation's measurement: halls, current, motor speed."""
        k = self.k
        self.position = int(meas[M_COUNT1 + k])
        self.torque = max(-32768, min(32767, round(meas[M_I1 + k] * self.kt * 1e6 / self.rated_torque)))
        self.velocity = round(dir_n * meas[M_DQ1 + k] * 60.0 / (2.0 * np.pi))

    def transmit(self, bus: can.BusABC) -> None:
        if self.nmt != c4.HB_OPERATIONAL:
            return
        if self.drop:
            if self.drop > 0:
                self.drop -= 1
            return
        for msg, codec, indices in self.tpdos:
            codec.pack_into(msg.data, 0, *(getattr(self, _LIVE[i]) for i in indices))
            if self.corrupt:
                self.corrupt -= 1
                bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data[:-1],
                                     is_extended_id=False))
            else:
                bus.send(msg)


class VirtualDrives:
    """Both joints' simulated drives on one python-can bus (see the module docstring)."""

    def __init__(self, node_ids: Sequence[int] = (1, 2), params: ItbotParams | None = None,
                 q0: Sequence[float] = (0.0, 0.0), dq0: Sequence[float] = (0.0, 0.0),
                 interface: str = "virtual", channel: str = "itbot-can", bitrate: int = 1_000_000) -> None:
        self.params = params or DEFAULT_PARAMS
        self.emulation = Emulation(self.params, q0, dq0)
        self.true_state = np.zeros(4)  # q1, q2, dq1, dq2 at the last SYNC (metrics and tests only)
        self._dir_n = [j.direction * j.gear_ratio for j in self.params.joints]
        self._bus = can.Bus(interface=interface, channel=channel, bitrate=bitrate)
        self._net = _LockstepNetwork(self._bus)
        self.axes = []
        for k, node_id in enumerate(node_ids):
            j = self.params.joints[k]
            axis = _Axis(self, k, node_id, round(j.kt * j.nominal_current * 1000.0), j.kt)
            self._net[node_id] = axis.node
            self.axes.append(axis)
        self._net.subscribe(c4.NMT_COB_ID, self._on_nmt)  # after each NmtSlave has updated its state
        self._syncs: set[int] = set()
        self.follow(self.axes[0].node.sdo[c4.OD_SYNC_COB_ID].raw & 0x7FF, None)  # the clock in any NMT state
        self._error_frames = 0
        self.syncs = 0  # SYNCs handled so far
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        for axis in self.axes:
            axis.node.nmt.send_command(c4.NMT_RESET_NODE)  # boot-up message
            axis.node.nmt.send_command(c4.NMT_PRE_OPERATIONAL)

    # ---- servicing
    def service(self, wait_sync: float = 0.0) -> None:
        """Process every frame waiting on the bus; with `wait_sync` > 0 keep waiting up to that
        long until a SYNC has been handled (a kernel bus such as vcan may deliver it a little later)."""
        target = self.syncs + 1
        deadline = time.perf_counter() + wait_sync
        self._net.poll()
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

    def stop_thread(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None

    def _serve(self) -> None:
        while not self._stop.is_set():
            msg = self._bus.recv(0.005)
            if msg is not None:
                self._dispatch(msg)
            self._net.poll()

    def close(self) -> None:
        """Stop serving, stop the heartbeats, release the bus. Idempotent."""
        self.stop_thread()
        for axis in self.axes:
            axis.node.nmt.stop_heartbeat()
        self._bus.shutdown()

    # ---- callbacks
    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        for axis in self.axes:
            axis.on_nmt()

    def follow(self, sync_cob_id: int, consumer: tuple[int, float] | None) -> None:
        """Listen to this SYNC COB-ID and the consumed heartbeat (an axis entered OPERATIONAL)."""
        if sync_cob_id not in self._syncs:
            self._syncs.add(sync_cob_id)
            self._net.subscribe(sync_cob_id, self._on_sync)
        if consumer:
            for axis in self.axes:
                self._net.subscribe(c4.HEARTBEAT_BASE + consumer[0], axis.on_heartbeat)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.syncs += 1
        em = self.emulation
        m = em.meas
        self.true_state[:] = (m[M_Q1], m[M_Q1 + 1], m[M_DQ1], m[M_DQ1 + 1])
        for axis in self.axes:
            axis.tick(timestamp)
            axis.sample(m, self._dir_n[axis.k])
            axis.transmit(self._bus)
            em.i_ref[axis.k] = axis.current_setpoint()
        if self._error_frames:
            self._error_frames -= 1
            self._bus.send(can.Message(arbitration_id=c4.CAN_ERR_PROT, is_error_frame=True, data=bytes(8)))
        em.step()

    # ---- test hooks (thread-safe: they take effect at the next SYNC)
    def inject_fault(self, joint: int, code: int = c4.EMCY_OVERCURRENT, persistent: bool = False) -> None:
        """Drive fault on `joint` (0 or 1) with EMCY `code`; `persistent` keeps fault reset from
        clearing it until `clear_fault`."""
        self.axes[joint].fault_persists = persistent
        self.axes[joint].pending_fault = code

    def clear_fault(self, joint: int) -> None:
        """The cause of a persistent fault is gone: the next fault reset edge works."""
        self.axes[joint].fault_persists = False

    def stop_heartbeat(self, joint: int) -> None:
        """`joint`'s drive stops producing its heartbeat (until `resume_heartbeat`)."""
        self.axes[joint].heartbeat_stopped = True
        self.axes[joint].node.nmt.stop_heartbeat()

    def resume_heartbeat(self, joint: int) -> None:
        """`joint`'s heartbeat producer runs again with its 0x1017 period (the first one at once)."""
        axis = self.axes[joint]
        axis.heartbeat_stopped = False
        axis.node.nmt.start_heartbeat(axis.node.sdo[c4.OD_PRODUCER_HEARTBEAT].raw)

    def clear_injected(self) -> None:
        """Every injected cause is gone on both drives: persistent faults give way to the next fault
        reset edge, heartbeats run, TPDOs are sent whole, no more error frames. A drive in FAULT
        stays there until the master resets it, as a real one does."""
        for k, axis in enumerate(self.axes):
            self.clear_fault(k)
            axis.drop = axis.corrupt = 0
            if axis.heartbeat_stopped:
                self.resume_heartbeat(k)
        self._error_frames = 0

    def drop_tpdos(self, joint: int, cycles: int | None = None) -> None:
        """Send no TPDO of `joint` for `cycles` SYNCs (None: until called again with 0)."""
        self.axes[joint].drop = -1 if cycles is None else cycles

    def corrupt_tpdos(self, joint: int, cycles: int = 1) -> None:
        """Send `joint`'s TPDOs one byte short (a wrong DLC) for `cycles` SYNCs."""
        self.axes[joint].corrupt = cycles

    def inject_error_frames(self, cycles: int = 1, bus_off: bool = False) -> None:
        """Put an error frame on the bus at each of the next `cycles` SYNCs, or one bus-off
        error frame now (what socketcan reports when the controller leaves the bus)."""
        if bus_off:
            self._bus.send(can.Message(arbitration_id=c4.CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
        else:
            self._error_frames = cycles

    def state(self, joint: int) -> str:
        """CiA 402 state of `joint`'s drive."""
        return self.axes[joint].state

    @property
    def current_setpoint(self) -> np.ndarray:
        """Motor currents (A) the drives command in the current period."""
        return self.emulation.i_ref.copy()
