"""`can`: CiA 402 drives in cyclic synchronous torque mode, set up with canopen, cycled on raw python-can.

open(): python-can bus, our heartbeat (send_periodic), then canopen's SDO client (notifier
running) for what may block: per drive the identity (0x1000, 0x1018), its drive profile
(drivers.can.profiles: found from the identity or named in the configuration, and then checked
against it), every object the master will read or write checked against the drive's dictionary
(the vendor's EDS/XDD, or the profile's table), the profile's reads (0x6502, 0x6076, motor data)
and its plan of SDO writes (CST mode, 0x60C2, SYNC, limits, PDO mapping, heartbeats), every value
checked before the first write; then NMT pre-operational and the writes. Then the notifier is
stopped and everything is raw frames on the same bus: NMT start, and the CiA 402 enable sequence
carried by the cyclic RPDO controlword (shutdown, switch on, enable; fault reset on a 0 -> 0x80
edge), one SYNC per step. `inspect()` does the same up to the plan and writes nothing.

exchange(): drain what arrived since the last cycle (late TPDOs are stale, EMCY, heartbeats,
error frames), send one RPDO per joint (controlword, target torque per-mille of 0x6076) and the
SYNC, then wait for the TPDOs up to `exchange_budget_s` and convert them to joint units. Every
fault (statusword, EMCY, heartbeat lost or NMT state, TPDO missing N cycles, bus-off or error
frames, send failure) is latched as a `CanFault`, reported as SENS_FAULT = FAULT_DRIVE, and from
then on the RPDOs carry quick stop with zero torque.

request_recovery() (the RT daemon's reset): no blocking call; the following exchanges carry the
CiA 402 fault reset (a 0 -> 0x80 edge), then shutdown, switch on, enable operation, with zero torque
(NMT start first for a drive whose heartbeat reported another NMT state). The latch clears once
every drive reports operation enabled in a fresh TPDO, with a live operational heartbeat and no
error frames; if that does not happen within `recovery_timeout_s` (counted in cycles) the fault
stays latched and recovery() names what is missing. Bus-off and a drive that restarted (its SDO
configuration is gone) are not recovered in operation: the plant must be opened again.

Holding brakes (the RT cycle's command `tau[ACT_BRAKE]`, docs/CAN.md "Holding brakes"): on a drive
that sequences its brake itself (EPOS4, `BRAKE_BY_DRIVE`) the command is the controlword: enable
operation releases (the drive opens the brake, waits its rise time), disable operation engages (it
closes the brake, waits its fall time with the torque on, then disables), so such a drive is enabled
to SWITCHED ON, not OPERATION ENABLED, while the brake holds; its brake is reported released once the
drive says operation enabled and the rise time has passed since the command, engaged once it has
left operation enabled and the fall time has passed. On a generic drive with 0x60FE
(`BRAKE_BY_OUTPUT`) the master sends RPDO2 with the "set brake" bit whenever the command changes
(set while a fault is latched); no feedback (NaN: the cycle times it). A joint without a brake
reports released.

close(): quick stop, disable voltage, the heartbeat consumers we armed disarmed (0x1016:01 = 0, so
no drive faults once our heartbeat stops), NMT pre-operational, bus shut down; idempotent,
registered with atexit, and also run when open() fails half-way.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from typing import Any

import can
import numpy as np
from canopen.objectdictionary import ObjectDictionary

from drivers import Option, check_params, check_path
from drivers.can import VIRTUAL_DEVICES
from drivers.can import cia402 as c4
from drivers.can.config import (
    CanConfig,
    CanConfigError,
    JointConfig,
    load_can_config,
)
from drivers.can.dictionary import DictionaryError, load_dictionary
from drivers.can.master import (  # noqa: F401 - the fault codes are part of this module's interface
    BUS_OPTIONS,
    CAN_FAULT_BUS_ERROR,
    CAN_FAULT_BUS_OFF,
    CAN_FAULT_DRIVE,
    CAN_FAULT_EMCY,
    CAN_FAULT_HEARTBEAT,
    CAN_FAULT_NMT,
    CAN_FAULT_STATE,
    CAN_FAULT_TPDO_MISSING,
    CLEAR_INJECTED,
    FAULT_NAMES,
    SIMULATED_START,
    CanFault,
    CanMaster,
)
from drivers.can.profiles import (
    BRAKE_BY_DRIVE,
    BRAKE_BY_OUTPUT,
    BRAKE_NONE,
    DriveSetup,
    ProfileError,
    SdoWrite,
    resolve,
)
from model.params import DEFAULT_PARAMS, ItbotParams
from rt_core.plant import (
    BRAKE_ENGAGED,
    BRAKE_RELEASED,
    EFFORT_TORQUE,
    RECOVERY_DONE,
    RECOVERY_FAILED,
    RECOVERY_RUNNING,
    SENS_BRAKE1,
    SENS_COUNT1,
    SENS_EFFORT1,
    SENS_Q1,
    SENS_STATUS1,
    Fault,
    Plant,
    PlantError,
    Recovery,
    brake_command,
)

log = logging.getLogger(__name__)

_RPDO = struct.Struct("<Hh")  # controlword, target torque
_TPDO = struct.Struct("<Hih")  # statusword, position actual, torque actual
_TPDO2 = struct.Struct("<ib")  # velocity actual, modes of operation display
_RPDO2 = struct.Struct("<I")  # digital outputs 0x60FE:01 (the set-brake bit)
_CLOSE_CYCLES = 20  # per close step: quick stop, then disable voltage
_MODE_RETRIES = 10


def _check_config(value: Any) -> CanConfig | str:
    """A CanConfig, or a TOML file (read when the plant is built)."""
    return value if isinstance(value, CanConfig) else check_path(value)


def _check_virtual_drive(value: Any) -> str | None:
    """False/None (no simulated drives), True (the generic one) or the name of an emulated device."""
    if value is None or value is False:
        return None
    if value is True:
        return VIRTUAL_DEVICES[0]
    if value not in VIRTUAL_DEVICES:
        raise ValueError(f"expected true, false or an emulated device: {', '.join(VIRTUAL_DEVICES)}")
    return value


class CanPlant(CanMaster, Plant):
    """Both joints on CiA 402 drives over CAN (see the module docstring). One RT loop, not thread-safe."""

    kind = "can"
    summary = "CiA 402 drives (maxon EPOS4, generic) over CAN in cyclic synchronous torque mode"
    OPTIONS = {
        "config": Option(None, "CAN configuration: CanConfig or TOML file of its keys, [joint1]/[joint2] "
                         "tables (docs/CAN.md); none: the defaults", "can config", optional=True,
                         check=_check_config, flag="--can-config",
                         metavar="FILE"),
        **BUS_OPTIONS,
        "virtual_drive": Option(False, "simulated drives (fpga_sim physics) on the same bus: true (= "
                                f"{VIRTUAL_DEVICES[0]}, our EDS) or maxon-epos4 (maxon's dictionary facts); "
                                "the bare flag: true", "device", choices=(False, True, *VIRTUAL_DEVICES),
                                check=_check_virtual_drive, flag="--virtual-drive", flag_const=True),
        "params": Option(None, "ItbotParams or TOML overrides: default drive scaling, virtual drive physics; "
                         "none: the defaults (itbot rt: the controller's)", "parameters", check=check_params),
        "q0": SIMULATED_START,
    }
    FAULTS = {
        "none": CLEAR_INJECTED,
        "drive_fault": Fault("the joint's drive sends an EMCY over-current whose cause persists until none "
                             "(a fault reset does not take)", ("joint",)),
        "heartbeat": Fault("the joint's drive stops its heartbeat until none", ("joint",)),
        "tpdo_drop": Fault("the joint's TPDOs are lost for `cycles` SYNCs (without cycles: until none)",
                           ("joint", "cycles")),
        "tpdo_corrupt": Fault("the joint's TPDOs arrive with a wrong DLC for `cycles` SYNCs (default 1)",
                              ("joint", "cycles")),
        "error_frames": Fault("error frames on the bus in `cycles` SYNCs (default 1)", ("cycles",)),
        "bus_off": Fault("the controller goes bus-off"),
    }

    def injectable_faults(self) -> dict[str, Fault]:
        """FAULTS with the virtual drives, none on a real bus (nothing there to break on purpose)."""
        return self.FAULTS if self._virtual_drive else {}

    def __init__(self, config: CanConfig | str | None = None, interface: str | None = None,
                 channel: str | None = None, bitrate: int | None = None, virtual_drive: str | None = None,
                 params: ItbotParams | None = None, q0: tuple[float, float] = (0.0, 0.0),
                 drives: Any = None) -> None:
        """`drives`: simulated drives the caller owns (a `VirtualDrives` on this channel), serviced in
        lockstep while the plant is open and handed back to their own thread at close (tests of what
        the drives do after the master has gone)."""
        super().__init__()
        self.params = params or DEFAULT_PARAMS
        overrides = {k: v for k, v in (("interface", interface), ("channel", channel), ("bitrate", bitrate))
                     if v is not None}
        try:
            base = config if isinstance(config, CanConfig) else load_can_config(config, self.params)
            self.config: CanConfig = base.with_changes(**overrides)
        except CanConfigError as exc:
            raise PlantError(f"can plant: {exc}") from None
        if abs(self.config.period_s - self.params.timing.rt_dt) > 1e-12:
            raise PlantError(f"can plant: period_s = {self.config.period_s:g} differs from the RT period "
                             f"[timing] rt_dt = {self.params.timing.rt_dt:g}; one SYNC per RT cycle needs "
                             "both equal")
        self._virtual_drive = _check_virtual_drive(virtual_drive)
        self._q0 = q0
        self._dictionaries: list[tuple[ObjectDictionary, str] | None] = []
        for k, j in enumerate(self.config.joints):
            try:
                self._dictionaries.append(None if j.dictionary is None else (load_dictionary(j.dictionary),
                                                                             j.dictionary))
            except DictionaryError as exc:
                raise PlantError(f"can plant: [joint{k + 1}] dictionary: {exc}") from None
        cfg = self.config
        joints = cfg.joints
        # TPDO slots: 0, 1 = TPDO1 of each joint; 2, 3 = TPDO2 (velocity_tpdo)
        slots = [(j.tpdo_cob_id, _TPDO) for j in joints]
        units = [[0], [1]]
        if cfg.velocity_tpdo:
            slots += [(j.tpdo2_cob_id, _TPDO2) for j in joints]
            units = [[0, 2], [1, 3]]
        self._init_master(cfg, [j.node_id for j in joints], drives, slots, units,
                          [j.rpdo_cob_id for j in joints], [_RPDO.size] * 2)
        self.setups: list[DriveSetup] = []  # per joint: profile, identity, scaling, SDO plan (open/inspect)
        self.velocity_actual = np.full(2, math.nan)  # joint rad/s from 0x606C (velocity_tpdo only)
        self._set_scaling(joints, [1.0, 1.0], [j.max_permille for j in joints])
        self._cw_enable = [c4.CW_ENABLE_OPERATION] * 2
        self._cw_stop = [c4.CW_QUICK_STOP] * 2
        self._zero = [0, 0]
        self._permille = [0, 0]
        # Recovery from a latched fault (request_recovery), and what decides whether it is possible.
        self._nmt_start = [can.Message(arbitration_id=c4.NMT_COB_ID, data=[c4.NMT_START, j.node_id],
                                       is_extended_id=False) for j in joints]
        self._recovery_cw = [c4.CW_DISABLE_VOLTAGE] * 2
        # Holding brakes (module doc): how each is driven (set up by open()), the command, its progress.
        self._brake = [BRAKE_NONE] * 2
        self._open_brakes = False  # the cycle's command: True release, False engage (the state at power-on)
        self._brake_n = [0, 0]  # exchanges since joint k's brake began its last change
        self._rise_n = [math.ceil(j.brake_release_s / cfg.period_s - 1e-9) for j in joints]
        self._fall_n = [math.ceil(j.brake_engage_s / cfg.period_s - 1e-9) for j in joints]
        self._brake_state = [BRAKE_RELEASED] * 2  # as reported in SENS_BRAKE1/2 (BRAKE_* or NaN)
        self._was_enabled = [False, False]  # joint k's drive said operation enabled in the last sample
        self._brake_msgs = [can.Message(arbitration_id=j.rpdo2_cob_id, data=bytearray(_RPDO2.size),
                                        is_extended_id=False) for j in joints]
        self._set_brake_sent: list[bool | None] = [None, None]  # the set-brake bit last sent (None: not yet)

    def _set_scaling(self, joints: tuple[JointConfig, ...] | list[JointConfig], rpm_per_unit: list[float],
                     max_permille: list[int]) -> None:
        """Drive units -> joint units for the cycle, from each joint's (drive-confirmed) scaling."""
        self._nm_per_permille = [j.nm_per_permille for j in joints]
        self._permille_per_nm = [1.0 / j.nm_per_permille for j in joints]
        self._max_permille = list(max_permille)
        self._scaled_joints = tuple(joints)  # increments -> rad (JointConfig.increments_to_rad)
        self._rad_s_per_unit = [j.rad_s_per_rpm * r for j, r in zip(joints, rpm_per_unit, strict=True)]

    # ------------------------------------------------------------------ open
    def _make_devices(self) -> Any:
        if not self._virtual_drive:
            return None
        from drivers.can.virtual_drive import VirtualDrives  # loads numba: only when asked for

        cfg = self.config
        return VirtualDrives([j.node_id for j in cfg.joints], self.params, self._q0, interface=cfg.interface,
                             channel=cfg.channel, bitrate=cfg.bitrate, device=self._virtual_drive)

    def _who(self, k: int) -> str:
        return f"joint{k + 1} (node {self.config.joints[k].node_id})"

    def _setup_drive(self, k: int) -> DriveSetup:
        """Joint k's profile, dictionary check, reads and SDO plan (nothing written)."""
        cfg, who = self.config, self._who(k)
        identity = self._identity(k)
        try:
            profile = resolve(cfg.joints[k].profile, identity, who)
            od, source = self._dictionaries[k] or (profile.dictionary(), profile.dictionary_name())
            self._ods[k] = od
            problems = profile.check_dictionary(od, cfg, who, source)
            if problems:
                raise ProfileError("; ".join(problems))
            return profile.setup(cfg, k, identity, lambda index, sub: self._sdo(k, index, sub, od=od), od,
                                 source)
        except ProfileError as exc:
            raise PlantError(f"can plant: {exc}") from None

    def _plan_all(self) -> list[DriveSetup]:
        self.setups = [self._setup_drive(k) for k in (0, 1)]
        return self.setups

    def _planned_writes(self) -> list[tuple[SdoWrite, ...]]:
        return [setup.writes for setup in self.setups]

    def _after_write(self, k: int, write: SdoWrite) -> None:
        if (write.index, write.sub) == (c4.OD_MODES, 0):
            self._wait_for_cst(k, self._ods[k])

    def _configured(self) -> None:
        self._set_scaling([s.joint for s in self.setups], [s.velocity_rpm_per_unit for s in self.setups],
                          [s.max_permille for s in self.setups])
        self._brake = [s.brake for s in self.setups]
        self._brake_state = [BRAKE_ENGAGED if b == BRAKE_BY_DRIVE else math.nan if b == BRAKE_BY_OUTPUT
                             else BRAKE_RELEASED for b in self._brake]
        self._set_brake(False)

    # ------------------------------------------------------------------ holding brakes
    def _target(self, k: int) -> str:
        """The CiA 402 state joint k's drive is kept in: SWITCHED ON while a drive that sequences its
        own brake must keep it clamped, else OPERATION ENABLED (zero torque when the cycle says so)."""
        return c4.SWITCHED_ON if self._brake[k] == BRAKE_BY_DRIVE and not self._open_brakes else \
            c4.OPERATION_ENABLED

    def _set_brake(self, release: bool) -> None:
        """The cycle's brake command: the controlwords of the drives that switch their own brake, and
        each brake's change counted from here."""
        if release != self._open_brakes:
            self._open_brakes = release
            self._brake_n[0] = self._brake_n[1] = 0
        for k in (0, 1):
            self._cw_enable[k] = c4.CW_SWITCH_ON if self._target(k) == c4.SWITCHED_ON else \
                c4.CW_ENABLE_OPERATION

    def _queue_brake_outputs(self) -> None:
        """RPDO2 (0x60FE:01) for each drive whose set-brake bit must change: set unless the cycle
        releases and no fault is latched."""
        applied = not self._open_brakes or self.fault is not None
        for k in (0, 1):
            if self._brake[k] == BRAKE_BY_OUTPUT and self._set_brake_sent[k] is not applied:
                _RPDO2.pack_into(self._brake_msgs[k].data, 0, c4.DO_SET_BRAKE if applied else 0)
                self._once.append(self._brake_msgs[k])
                self._set_brake_sent[k] = applied

    def _brake_report(self, k: int, word: int) -> float:
        """Joint k's brake as SENS_BRAKE reports it (module doc), from a fresh statusword."""
        if self._brake[k] != BRAKE_BY_DRIVE:
            return self._brake_state[k]
        enabled = c4.state_of(word) == c4.OPERATION_ENABLED
        if self._was_enabled[k] and not enabled and self._open_brakes:
            self._brake_n[k] = 0  # left operation enabled by itself (fault): the brake closes from now
        self._was_enabled[k] = enabled
        if enabled and self._open_brakes and self._brake_n[k] >= self._rise_n[k]:
            self._brake_state[k] = BRAKE_RELEASED
        elif not enabled and self._brake_n[k] >= self._fall_n[k]:
            self._brake_state[k] = BRAKE_ENGAGED
        return self._brake_state[k]

    def _wait_for_cst(self, k: int, od: ObjectDictionary) -> None:
        for _ in range(_MODE_RETRIES):
            if self._sdo(k, c4.OD_MODES_DISPLAY, 0, od=od) == c4.MODE_CST:
                return
            time.sleep(0.01)
        raise PlantError(f"can plant: {self._who(k)} does not enter CST mode (0x6061 != 10)")

    def _enable(self) -> None:
        """CiA 402 state machine to OPERATION ENABLED on every drive, over the cyclic RPDOs."""
        cfg = self.config
        self._running = False
        controlwords = [c4.CW_DISABLE_VOLTAGE] * 2
        deadline = time.perf_counter() + cfg.enable_timeout_s
        words: list[int | None] = [None, None]
        while True:
            start = time.perf_counter()
            if self._cycle(controlwords, self._zero, start + self._budget):
                words = [self._raw[k][0] for k in (0, 1)]
                if all(c4.state_of(w) == self._target(k) for k, w in enumerate(words)):
                    break
                controlwords = [c4.next_controlword(w, cw, self._target(k))
                                for k, (w, cw) in enumerate(zip(words, controlwords, strict=True))]
            if time.perf_counter() > deadline:
                states = ", ".join(f"{self._who(k)}: "
                                   + ("no TPDO" if w is None else f"{c4.state_of(w)} (0x{w:04X})")
                                   for k, w in enumerate(words))
                emcy = "; ".join(f"joint{k + 1} EMCY {e}" for k, e in self.emcy_log) or "no EMCY"
                raise PlantError(f"can plant: drives not enabled within {cfg.enable_timeout_s:g} s: "
                                 f"{states}; {emcy}")
            time.sleep(max(0.0, start + cfg.period_s - time.perf_counter()))
        now = time.perf_counter()
        self._hb_seen = [now, now]
        self._missing = [0, 0]
        self._error_cycles = 0
        self._running = True

    # ------------------------------------------------------------------ the cycle
    def _cycle(self, controlwords: list[int], permille: list[int], deadline: float) -> bool:
        """One exchange on the wire with these controlwords and target torques (`_transfer`), and
        the brake outputs that change."""
        self._queue_brake_outputs()
        for k in (0, 1):
            _RPDO.pack_into(self._rpdo_msgs[k].data, 0, controlwords[k], permille[k])
        return self._transfer(deadline)

    def exchange(self, tau: np.ndarray, sensors: np.ndarray) -> None:
        start = self._begin()
        release = brake_command(tau)
        if release is not None and release != self._open_brakes:
            self._set_brake(release)
        for k in (0, 1):
            self._brake_n[k] += 1
        rejected = False
        permille = self._permille
        if self.fault is None:
            controlwords = self._cw_enable
            for k in (0, 1):
                value = tau[k]
                if math.isfinite(value):
                    lim = self._max_permille[k]
                    permille[k] = max(-lim, min(lim, round(value * self._permille_per_nm[k])))
                else:
                    rejected = True
                    permille[k] = 0
        else:  # latched: zero torque, quick stop or the recovery sequence
            permille[0] = permille[1] = 0
            recovering = self._recovery.state == RECOVERY_RUNNING
            controlwords = self._recovery_cw if recovering else self._cw_stop
            if recovering and (self._nmt_start_due[0] or self._nmt_start_due[1]):
                self._start_nodes()
        self._finish(self._cycle(controlwords, permille, start + self._budget), rejected, sensors)

    def _store(self, sensors: np.ndarray) -> None:
        """TPDO values -> joint units, with the statusword checks of an enabled drive."""
        check = self._running and self.fault is None
        for k in (0, 1):
            word, position, torque = self._raw[k]
            sensors[SENS_Q1 + k] = self._scaled_joints[k].increments_to_rad(position)
            sensors[SENS_COUNT1 + k] = position
            sensors[SENS_EFFORT1 + k] = torque * self._nm_per_permille[k]
            sensors[SENS_STATUS1 + k] = word
            sensors[SENS_BRAKE1 + k] = self._brake_report(k, word)
            if check and word & c4.SW_STATE_MASK != 0x27 and not self._brake_moving(k, word):
                if word & c4.SW_FAULT:
                    self._latch(CAN_FAULT_DRIVE, k, f"{self._who(k)} statusword 0x{word:04X}: fault bit set")
                else:
                    self._latch(CAN_FAULT_STATE, k, f"{self._who(k)} left operation enabled: statusword "
                                                    f"0x{word:04X} ({c4.state_of(word)})")
        if len(self._raw) > 2:
            for k in (0, 1):
                velocity, mode = self._raw[2 + k]
                self.velocity_actual[k] = velocity * self._rad_s_per_unit[k]
                if check and mode != c4.MODE_CST:
                    self._latch(CAN_FAULT_STATE, k, f"{self._who(k)} mode display 0x6061 = {mode}, "
                                                    "not 10 (CST)")
        self._sample_common(sensors, EFFORT_TORQUE)

    def _brake_moving(self, k: int, word: int) -> bool:
        """SWITCHED ON is expected of a drive that sequences its brake while it holds the brake, or
        has not yet opened it after the release (the cycle's brake timeout bounds that)."""
        return self._brake[k] == BRAKE_BY_DRIVE and c4.state_of(word) == c4.SWITCHED_ON and \
            (not self._open_brakes or self._brake_state[k] == BRAKE_ENGAGED)

    # ------------------------------------------------------------------ recovery from a latched fault
    def request_recovery(self) -> Recovery:
        """Start the recovery from the latched fault (module docstring); the exchanges that follow
        carry it out. Returns at once: RUNNING, FAILED when the fault cannot be recovered in
        operation, or nothing to recover; while one runs, that one's progress."""
        self._require_open()
        fault = self.fault
        if fault is None:
            return Recovery()
        if self._recovery.state == RECOVERY_RUNNING:
            return self.recovery()
        what = self._what(fault)
        blocker = self._restart_required()
        if blocker:
            self._counts["recovery_failures"] += 1
            self._recovery = Recovery(RECOVERY_FAILED, f"can plant: {what} cannot be recovered: {blocker}")
            return self._recovery
        # The drives have been sent quick stop since the latch: the next controlword follows from
        # each drive's last statusword (FAULT -> the 0x80 edge), 0 (disable voltage) if it has none.
        self._recovery_cw = [c4.next_controlword(self._raw[k][0], c4.CW_QUICK_STOP, self._target(k))
                             if self._got[k] else c4.CW_DISABLE_VOLTAGE for k in (0, 1)]
        self._nmt_start_due = [state != c4.HB_OPERATIONAL for state in self._nmt_state]
        self._recovery_cycles = 0
        self._recovery = Recovery(RECOVERY_RUNNING, f"can plant: recovering from {what}",
                                  max_cycles=self.config.recovery_cycles)
        return self.recovery()

    def _what(self, fault: CanFault) -> str:
        return fault.name if fault.joint is None else f"{fault.name} on {self._who(fault.joint)}"

    def _restart_required(self) -> str:
        """Why the latched fault cannot be recovered in operation ("" if it can)."""
        if self._bus_off:
            return ("the CAN controller reported bus-off, which this plant does not recover from in "
                    "operation; fix the bus (wiring, termination, bit rate), then restart the daemon")
        booted = " and ".join(self._who(k) for k in (0, 1) if self._booted[k])
        if booted:
            return (f"{booted} restarted (boot-up) and lost the SDO configuration made at start-up; restart "
                    "the daemon")
        return ""

    def _start_nodes(self) -> None:
        """NMT start, once per such heartbeat, for each drive that reported a state other than
        operational (a drive that left OPERATIONAL by itself or by another master's command)."""
        for k in (0, 1):
            if self._nmt_start_due[k]:
                self._nmt_start_due[k] = False
                try:
                    self._bus.send(self._nmt_start[k])
                except can.CanError as exc:
                    self._counts["send_errors"] += 1
                    self._latch(CAN_FAULT_BUS_ERROR, k, f"sending NMT start to {self._who(k)} failed: {exc}")

    def _recover_step(self) -> None:
        """After one exchange of the recovery: each drive's next controlword from its TPDO, then
        done (latch cleared), failed (bound reached, or restart required) or on."""
        self._recovery_cycles += 1
        cycles, limit = self._recovery_cycles, self._recovery.max_cycles
        for k in (0, 1):
            if self._got[k]:
                self._recovery_cw[k] = c4.next_controlword(self._raw[k][0], self._recovery_cw[k],
                                                           self._target(k))
        blocker = self._restart_required()
        missing = [blocker] if blocker else self._not_recovered()
        if not missing:
            what = self._what(self.fault)
            self.fault = None
            self._missing = [0, 0]
            self._error_cycles = 0
            self._counts["recoveries"] += 1
            self._recovery = Recovery(RECOVERY_DONE, f"can plant: recovered from {what} in {cycles} cycles",
                                      cycles, limit)
        elif blocker or cycles >= limit:
            self._counts["recovery_failures"] += 1
            self._recovery = Recovery(RECOVERY_FAILED, f"can plant: {self._what(self.fault)} not recovered "
                                      f"within {cycles} cycles: {'; '.join(missing)}", cycles, limit)

    def _not_recovered(self) -> list[str]:
        """What still keeps the plant from working, per drive and for the bus ([] = recovered):
        a fresh TPDO saying operation enabled (and CST), a live operational heartbeat, no error frames."""
        cfg = self.config
        now = time.perf_counter()
        two = len(self._got) > 2
        reasons = []
        for k in (0, 1):
            who = self._who(k)
            if not (self._got[k] and (not two or self._got[2 + k])):
                reasons.append(f"no TPDO from {who}")
            else:
                word = self._raw[k][0]
                state = c4.state_of(word)
                if word & c4.SW_FAULT:
                    reasons.append(f"{who} still reports a fault: statusword 0x{word:04X} ({state})"
                                   f"{self._last_emcy(k)}")
                elif state != self._target(k):
                    reasons.append(f"{who} not {self._target(k).lower()}: statusword 0x{word:04X} ({state})")
                elif two and self._raw[2 + k][1] != c4.MODE_CST:
                    reasons.append(f"{who} mode display 0x6061 = {self._raw[2 + k][1]}, not 10 (CST)")
            if cfg.drive_heartbeat_ms:
                seen = self._hb_seen[k]
                if not math.isfinite(seen) or now - seen > cfg.heartbeat_timeout_ms * 1e-3:
                    reasons.append(f"no heartbeat from {who} within {cfg.heartbeat_timeout_ms} ms")
                elif self._nmt_state[k] != c4.HB_OPERATIONAL:
                    state = c4.NMT_STATE_NAMES.get(self._nmt_state[k], f"state 0x{self._nmt_state[k]:02X}")
                    reasons.append(f"{who} heartbeat reports {state}")
        if self._error_cycles:
            reasons.append(f"error frames on the bus in each of the last {self._error_cycles} cycles")
        return reasons

    def _last_emcy(self, k: int) -> str:
        """", last EMCY <code and class>" of joint k's newest EMCY with an error code ("" if none)."""
        for joint, entry in reversed(self.emcy_log):
            if joint == k and entry.code & 0xFF00:
                return f", last EMCY {entry}"
        return ""

    # ------------------------------------------------------------------ close
    def _stop_outputs(self) -> None:
        """Quick stop, then disable voltage (zero torque, one SYNC per period, until acknowledged);
        the brakes engage (a drive that sequences its own closes it on leaving operation enabled)."""
        self._set_brake(False)
        self._step_until(c4.CW_QUICK_STOP, (c4.SWITCH_ON_DISABLED, c4.QUICK_STOP_ACTIVE, c4.FAULT))
        self._step_until(c4.CW_DISABLE_VOLTAGE, (c4.SWITCH_ON_DISABLED, c4.FAULT))

    def _step_until(self, controlword: int, states: tuple[str, ...]) -> None:
        """Send `controlword` with zero torque, one SYNC per period, until every drive reports
        one of `states` (or _CLOSE_CYCLES periods passed)."""
        for _ in range(_CLOSE_CYCLES):
            start = time.perf_counter()
            if self._cycle([controlword] * 2, self._zero, start + self._budget) and \
                    all(c4.state_of(self._raw[k][0]) in states for k in (0, 1)):
                return
            time.sleep(max(0.0, start + self.config.period_s - time.perf_counter()))

    def inject_fault(self, fault: str, joint: int | None = None, counts: int = 0,
                     cycles: int | None = None, force: tuple[float, float] | None = None) -> None:
        """Plant interface to the virtual drives' fault hooks (only with virtual_drive=True; what
        each does: FAULTS)."""
        vd = self.virtual_drives
        if vd is None:
            raise PlantError("can plant: fault injection needs the virtual drives (virtual_drive=true)")
        k = joint or 0
        if fault == "none":
            vd.clear_injected()
        elif fault == "drive_fault":
            vd.inject_fault(k, persistent=True)
        elif fault == "heartbeat":
            vd.stop_heartbeat(k)
        elif fault == "tpdo_drop":
            vd.drop_tpdos(k, cycles)
        elif fault == "tpdo_corrupt":
            vd.corrupt_tpdos(k, cycles or 1)
        elif fault == "error_frames":
            vd.inject_error_frames(cycles or 1)
        elif fault == "bus_off":
            vd.inject_error_frames(bus_off=True)
        else:
            raise PlantError(f"can plant: unknown fault {fault!r}; valid: {', '.join(self.FAULTS)}")

