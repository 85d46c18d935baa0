"""Simulated CiA 402 drives on any python-can bus, with the iTbot physics behind them.

`VirtualDrives` plays both joint drives: one canopen `LocalNode` per joint (SDO server, NMT slave
and heartbeat producer from canopen) with the object dictionary of the emulated device, the CiA
402 state machine of `cia402`, PDOs mapped however the master configured them by SDO, EMCY on
faults, and ONE `fpga_sim` emulation for both joints (the arm couples them, `SharedPhysics`). Each
SYNC is one RT period: latch the RPDOs (controlword, target torque), sample the TPDOs (statusword,
position actual = hall increments, torque actual from the measured current), then advance
`step_period` with the target torque converted to motor current.

Two devices (`device`):

- `cia402-generic`: our own EDS (itbot_drive.eds); 0x6076 in mN m, limit 0x6072, modes 0 and 10;
- `maxon-epos4`: an EPOS4 Module 50/5 (firmware 0x0150) from the test dictionary
  devices/epos4_module_50_5_fw0150.xdd, written from maxon's XDD: identity 0x000000FB / 0x61500000,
  0x6076 in 0.001 mN m, motor data 0x3001 (current limit 0x3001:02 instead of 0x6072), velocity in
  the unit of 0x60A9, no 0x1006, 0x1005 = 0x80 only, quick stop option 6 only, modes 1/3/6/8/9/10
  (default 1; torque in CST only).

Both enforce what CiA 301 and their dictionary say, as a real drive does (`virtual_bus.Cia301Device`:
SDO aborts, PDO mapping rules, NMT, the heartbeat consumer in every NMT state), and switch the
emulation's holding brake as the device does (docs/CAN.md "Holding brakes"): the generic drive its
"set brake" output 0x60FE:01 (with bit 0 in the mask 0x60FE:02, energised only while operation is
enabled), the EPOS4 an output configured as holding brake (0x3151 = 24) with its state machine and
the rise / fall times of 0x3158. The emulation has one brake line: it opens only when every drive
that drives a brake opens its own.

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

import math
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import can
import numpy as np
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from drivers.can import VIRTUAL_DEVICES
from drivers.can import cia402 as c4
from drivers.can.dictionary import find
from drivers.can.virtual_bus import ABORT_VALUE_RANGE, BusDevices, Cia301Device
from fpga_sim.drive import MEASUREMENT
from model.params import ItbotParams, JointDriveParams

EPOS4_DICTIONARY = Path(__file__).with_name("devices") / "epos4_module_50_5_fw0150.xdd"
# (index, sub) -> attribute of _Axis holding its live value (read by SDO and TPDOs, written by SDO/RPDOs).
_LIVE = {(c4.OD_CONTROLWORD, 0): "controlword", (c4.OD_STATUSWORD, 0): "statusword", (c4.OD_MODES, 0): "mode",
         (c4.OD_MODES_DISPLAY, 0): "mode", (c4.OD_POSITION_ACTUAL, 0): "position",
         (c4.OD_VELOCITY_ACTUAL, 0): "velocity", (c4.OD_TARGET_TORQUE, 0): "target",
         (c4.OD_TORQUE_ACTUAL, 0): "torque", (c4.OD_ERROR_CODE, 0): "error_code",
         (c4.OD_ERROR_REGISTER, 0): "error_register", (c4.OD_QUICK_STOP_OPTION, 0): "quick_stop_option",
         (c4.OD_RATED_TORQUE, 0): "rated_torque", (c4.OD_DIGITAL_OUTPUTS, 1): "outputs"}


class _Axis(Cia301Device):
    """One joint's drive: CiA 402 device control and process data on a CiA 301 node. Subclasses are
    the emulated devices: their dictionary, commissioning and units."""

    DICTIONARY: Path = c4.EDS_PATH
    LIVE = _LIVE
    RATED_TORQUE_UNIT_NM = 1e-3  # N m of one unit of 0x6076
    QUICK_STOP_OPTION = 2
    DEFAULT_MODE = c4.MODE_NONE
    MODES: tuple[int, ...] | None = (c4.MODE_NONE, c4.MODE_CST)  # None: the dictionary's allowed values

    def __init__(self, owner: VirtualDrives, k: int, node_id: int, joint: JointDriveParams) -> None:
        super().__init__(owner, node_id)
        self.k = k
        self.kt = joint.kt  # N m / A of the motor (the emulation's)
        self.state = c4.SWITCH_ON_DISABLED  # transitions 0 and 1 are automatic after power-up
        self.controlword = 0
        self.mode = self.DEFAULT_MODE
        self.target = 0  # per-mille
        self.position = 0  # increments
        self.velocity = 0  # velocity units (motor rpm unless the device says otherwise)
        self.torque = 0  # per-mille
        self.error_code = 0
        self.quick_stop_option = self.QUICK_STOP_OPTION
        self.rated_torque = 0  # 0x6076 in the device's unit (commission)
        self.outputs = 0  # 0x60FE:01 digital outputs (bit 0 set brake)
        self.commands: deque[int] = deque(maxlen=64)  # controlword changes, newest last (tests)
        # Hooks, applied at the next SYNC by the servicing thread.
        self.pending_fault: int | None = None
        self.fault_persists = False
        self.commission(joint)

    def commission(self, joint: JointDriveParams) -> None:
        """What the drive's setup tool would have stored: motor data for this joint's motor."""
        self.rated_torque = round(joint.kt * joint.nominal_current / self.RATED_TORQUE_UNIT_NM)

    @property
    def statusword(self) -> int:
        return c4.statusword_of(self.state)

    def write(self, index: int, sub: int, value: int) -> None:
        """A write to a live CiA 402 object, by SDO or RPDO."""
        if index == c4.OD_CONTROLWORD:
            self.command(value)
        elif index == c4.OD_MODES:
            if self.MODES is not None and value not in self.MODES:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.mode = value
        elif index == c4.OD_TARGET_TORQUE:
            self.target = value
        elif index == c4.OD_QUICK_STOP_OPTION:
            self.quick_stop_option = value
        elif index == c4.OD_RATED_TORQUE:
            if value <= 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.rated_torque = value
        elif index == c4.OD_DIGITAL_OUTPUTS:
            self.outputs = value
        else:
            super().write(index, sub, value)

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
        self.enter(new)

    def enter(self, new: str) -> None:
        """The state a controlword asks for (the EPOS4 puts its brake sequence in between)."""
        self.state = new

    def brake_released(self) -> bool | None:
        """The drive's brake output: True energised (the brake opens after its delay), False off (the
        springs clamp), None when no brake is wired to this drive."""
        return None

    def seconds_to_syncs(self, seconds: float) -> int:
        return math.ceil(seconds / self.owner.params.timing.rt_dt - 1e-9)

    def fault(self, code: int) -> None:
        """Transition 13: fault reaction (torque off at once), 0x603F/0x1001 set, EMCY sent."""
        if self.state in (c4.FAULT, c4.FAULT_REACTION_ACTIVE):
            return
        self.state = c4.FAULT_REACTION_ACTIVE
        self.error_code = code
        self.emergency(code)

    # ---- NMT and heartbeat consumer (CiA 402 reactions)
    def left_operational(self) -> None:
        if self.state in (c4.OPERATION_ENABLED, c4.QUICK_STOP_ACTIVE):
            self.state = c4.SWITCH_ON_DISABLED  # abort connection: torque off

    def reset(self) -> None:
        self.state = c4.SWITCH_ON_DISABLED
        self.error_code = 0

    def heartbeat_lost(self) -> None:
        self.fault(c4.EMCY_HEARTBEAT)

    # ---- one SYNC
    def tick(self) -> None:
        """Automatic transitions, RPDO latch and pending faults at a SYNC."""
        if self.state == c4.FAULT_REACTION_ACTIVE:
            self.state = c4.FAULT  # 14
        elif self.state == c4.QUICK_STOP_ACTIVE and not c4.quick_stop_stays(self.quick_stop_option):
            self.state = c4.SWITCH_ON_DISABLED  # quick stop completed (12, automatic)
        self.latch_rpdos()
        if self.pending_fault is not None:
            code, self.pending_fault = self.pending_fault, None
            self.fault(code)

    def powered(self) -> bool:
        """The power stage applies the setpoint (operation enabled)."""
        return self.state == c4.OPERATION_ENABLED

    def current_setpoint(self) -> float:
        """Motor current (A) for the target torque: only when enabled in CST, within the limit."""
        if not self.powered() or self.mode != c4.MODE_CST:
            return 0.0
        return self.limit_current(self.target / 1000.0 * self.rated_torque * self.RATED_TORQUE_UNIT_NM
                                  / self.drive_kt())

    def drive_kt(self) -> float:
        """The torque constant the drive converts with (N m / A)."""
        return self.kt

    def limit_current(self, amps: float) -> float:
        return amps

    def velocity_units_per_rpm(self) -> float:
        return 1.0

    def sample(self, meas: np.ndarray, dir_n: float) -> None:
        """Process data from the emulation's measurement: halls, current, motor speed."""
        k = self.k
        m = MEASUREMENT.view(meas)
        self.position = int(m.count[k])
        rated_nm = self.rated_torque * self.RATED_TORQUE_UNIT_NM
        self.torque = max(-32768, min(32767, round(m.i[k] * self.drive_kt() * 1000.0 / rated_nm)))
        rpm = dir_n * m.dq[k] * 60.0 / (2.0 * np.pi)
        self.velocity = round(rpm * self.velocity_units_per_rpm())


class _GenericAxis(_Axis):
    """A drive with exactly the objects of our EDS: torque limit 0x6072 (per-mille)."""

    def __init__(self, owner: VirtualDrives, k: int, node_id: int, joint: JointDriveParams) -> None:
        self.max_torque = 32767
        super().__init__(owner, k, node_id, joint)

    def _read(self, index: int, subindex: int, od: object) -> int | None:
        if (index, subindex) == (c4.OD_MAX_TORQUE, 0):
            return self.max_torque
        return super()._read(index, subindex, od)

    def _write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        if (index, subindex) == (c4.OD_MAX_TORQUE, 0):
            self.max_torque = od.decode_raw(data)
        super()._write(index, subindex, od, data)

    def current_setpoint(self) -> float:
        self.target = max(-self.max_torque, min(self.max_torque, self.target))
        return super().current_setpoint()

    def brake_released(self) -> bool | None:
        """CiA 402-2 digital outputs: with bit 0 enabled in the mask 0x60FE:02, the brake output is
        energised only while operation is enabled and "set brake" (0x60FE:01 bit 0) is clear (the
        emulator's reading: a drive without power stage cannot hold, so it lets the brake clamp)."""
        if find(self.od, c4.OD_DIGITAL_OUTPUTS, 2) is None or \
                not self.stored(c4.OD_DIGITAL_OUTPUTS, 2) & c4.DO_SET_BRAKE:
            return None
        return self.state == c4.OPERATION_ENABLED and not self.outputs & c4.DO_SET_BRAKE


class _Epos4Axis(_Axis):
    """An EPOS4 Module 50/5 (module doc): motor data in 0x3001, no 0x6072, velocity unit 0x60A9."""

    DICTIONARY = EPOS4_DICTIONARY
    RATED_TORQUE_UNIT_NM = 1e-6  # XDD: 0x6076 in mNm x 0.001
    QUICK_STOP_OPTION = 6  # the only value the XDD allows
    DEFAULT_MODE = 1  # profile position, the XDD's default of 0x6060 / 0x6061
    MODES = None  # the XDD's list; torque only in CST
    SUPPORTED_MODES = 0x000003A5  # pp, pv, hm, csp, csv, cst: the modes 0x6060 accepts (CiA 402 bits)

    def __init__(self, owner: VirtualDrives, k: int, node_id: int, joint: JointDriveParams) -> None:
        self.brake_open = False  # the holding-brake output energised
        self.sequence_to: str | None = None  # the state a brake delay under way leads to
        self.sequence_left = 0  # SYNCs left of it
        super().__init__(owner, k, node_id, joint)

    def commission(self, joint: JointDriveParams) -> None:
        """EPOS Studio's motor data for this joint's maxon EC 45 flat: nominal current, current limit
        (the motor's peak, within the 15 A of the Module 50/5), pole pairs, torque constant, the rated
        torque kt x I_nominal, halls (6 x pole pairs increments per turn) as the main sensor."""
        super().commission(joint)
        node_id = self.node.id
        self.store(c4.OD_IDENTITY, 4, 0x20000 + node_id)  # a serial number
        self.store(0x1014, 0, c4.EMCY_BASE + node_id)
        self.store(c4.OD_SUPPORTED_MODES, 0, self.SUPPORTED_MODES)
        self.store(0x3000, 5, joint.halls_per_motor_rev)
        self.store(0x3001, 1, round(joint.nominal_current * 1000))
        self.store(0x3001, 2, min(15000, round(joint.current_limit_peak * 1000)))
        self.store(0x3001, 3, joint.pole_pairs)
        self.store(0x3001, 5, round(joint.kt * 1e6))
        for n in range(4):  # the predefined connection set: the XDD's COB-IDs plus the node id
            self.store(0x1400 + n, 1, self.stored(0x1400 + n, 1) + node_id)
            self.store(0x1800 + n, 1, self.stored(0x1800 + n, 1) + node_id)

    # ---- the holding brake, switched by the device state machine (docs/CAN.md "Holding brakes")
    def has_brake(self) -> bool:
        """A digital output is configured as holding brake (0x3151:0n = 24)."""
        return any(self.stored(0x3151, n) == 24 for n in (1, 2, 3))

    def brake_released(self) -> bool | None:
        return self.brake_open if self.has_brake() else None

    def enter(self, new: str) -> None:
        """With a holding brake: enable operation energises the brake output and reports operation
        enabled after the rise time 0x3158:01 (the setpoint applies from the command on); disable
        operation and shutdown switch the output off and keep the torque for the fall time 0x3158:02
        before the power stage goes; quick stop, disable voltage and faults switch it off at once."""
        if not self.has_brake():
            super().enter(new)
            return
        enabled = c4.OPERATION_ENABLED
        if self.sequence_to is not None:  # a delay under way
            if new == self.sequence_to:
                return  # the same command again: the delay runs on
            closing = self.sequence_to != enabled
            self.sequence_to = None
            if closing and new == enabled:  # closing withdrawn before the fall time ran out
                self.brake_open = True
                return
        if new == enabled and self.state != enabled:
            self.brake_open = True
            self._delay(enabled, self.stored(0x3158, 1))
        elif self.state == enabled and new in (c4.SWITCHED_ON, c4.READY_TO_SWITCH_ON):
            self.brake_open = False
            self._delay(new, self.stored(0x3158, 2))
        else:
            self.brake_open = self.brake_open and new == enabled
            self.state = new

    def _delay(self, state: str, ms: int) -> None:
        """Enter `state` after `ms` (at once if 0)."""
        self.sequence_to, self.sequence_left = state, self.seconds_to_syncs(ms * 1e-3)
        if self.sequence_left <= 0:
            self.state, self.sequence_to = state, None

    def powered(self) -> bool:
        """Enabled, or opening the brake (the power stage on), or closing it (the torque kept)."""
        return self.state == c4.OPERATION_ENABLED or self.sequence_to == c4.OPERATION_ENABLED

    def tick(self) -> None:
        if self.sequence_to is not None:
            self.sequence_left -= 1
            if self.sequence_left <= 0:
                self.state, self.sequence_to = self.sequence_to, None
        super().tick()

    def fault(self, code: int) -> None:
        self.sequence_to, self.brake_open = None, False
        super().fault(code)

    def left_operational(self) -> None:
        self.sequence_to, self.brake_open = None, False
        super().left_operational()

    def reset(self) -> None:
        self.sequence_to, self.brake_open = None, False
        super().reset()

    def check_write(self, index: int, sub: int, var: ODVariable, value: int) -> None:
        super().check_write(index, sub, var, value)
        if (index, sub) == (c4.OD_TARGET_TORQUE, 0) and abs(value) > self._permille_range():
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # XDD: +-1000 x 0x3001:02 / 0x3001:01

    def _permille_range(self) -> int:
        return 1000 * self.stored(0x3001, 2) // max(1, self.stored(0x3001, 1))

    def drive_kt(self) -> float:
        return self.stored(0x3001, 5) * 1e-6  # XDD: 0.001 mNm/A

    def limit_current(self, amps: float) -> float:
        limit = self.stored(0x3001, 2) * 1e-3  # output current limit, mA
        return max(-limit, min(limit, amps))

    def velocity_units_per_rpm(self) -> float:
        prefix = self.stored(0x60A9, 0) >> 24 & 0xFF
        return 10.0 ** -(prefix - 256 if prefix > 127 else prefix)


_DEVICES = {"cia402-generic": _GenericAxis, "maxon-epos4": _Epos4Axis}
assert tuple(_DEVICES) == VIRTUAL_DEVICES
__all__ = ["EPOS4_DICTIONARY", "VirtualDrives"]


class VirtualDrives(BusDevices):
    """Both joints' simulated drives on one python-can bus (see the module docstring)."""

    def __init__(self, node_ids: Sequence[int] = (1, 2), params: ItbotParams | None = None,
                 q0: Sequence[float] = (0.0, 0.0), dq0: Sequence[float] = (0.0, 0.0),
                 interface: str = "virtual", channel: str = "itbot-can", bitrate: int = 1_000_000,
                 device: str = VIRTUAL_DEVICES[0]) -> None:
        if device not in _DEVICES:
            raise ValueError(f"unknown emulated device {device!r}; valid: {', '.join(_DEVICES)}")
        super().__init__(params, q0, dq0, interface, channel, bitrate)
        self.device = device
        self.axes = [_DEVICES[device](self, k, node_id, self.params.joints[k])
                     for k, node_id in enumerate(node_ids)]
        for axis in self.axes:
            self.add(axis)
        self.follow(self.axes[0].stored(c4.OD_SYNC_COB_ID, 0) & 0x7FF)  # the clock in any NMT state
        self._error_frames = 0

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.syncs += 1
        m = self.physics.latch()
        em = self.emulation
        for axis in self.axes:
            axis.tick()
            axis.sample(m, self.physics.dir_n[axis.k])
            axis.transmit(self._bus)
            em.i_ref[axis.k] = axis.current_setpoint()
        wired = [out for out in (axis.brake_released() for axis in self.axes) if out is not None]
        if wired:  # one brake line for both joints in the emulation: open only if every drive opens its own
            em.release_brakes(all(wired))
        if self._error_frames:
            self._error_frames -= 1
            self._bus.send(can.Message(arbitration_id=c4.CAN_ERR_PROT, is_error_frame=True, data=bytes(8)))
        self.physics.step()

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
        super().stop_heartbeat(self.axes[joint])

    def resume_heartbeat(self, joint: int) -> None:
        """`joint`'s heartbeat producer runs again with its 0x1017 period (the first one at once)."""
        super().resume_heartbeat(self.axes[joint])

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
