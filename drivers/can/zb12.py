"""`can-zb12`: the paper's AMC ZB12A8 analog amplifiers behind CANopen I/O (docs/CAN.md).

The original iTbot drives its EC 45 flat motors through ZB12A8 amplifiers in current mode: a +-10
V reference commands the motor current (the current loop lives in the amplifier), an enable line
releases it, a fault line reports its faults, and the hall counts go to the FPGA. Here a CiA 401
I/O module carries the analog references (0x6411), the enables (0x6200) and the fault lines
(0x6000) and reads the amplifiers' current monitors (0x6401); one CiA 406 encoder interface per
joint counts the hall edges (0x6004). The 1 kHz cycle therefore sends motor *current*: the joint
torque of the RT loop becomes the motor current through model.actuation (as the `virtual` and
`fpga` plants convert it), then volts through the amplifier's gain (`[amplifier] reference_gain`).

Wiring, fixed (joint k = 0, 1): analog output k + 1 -> amplifier k reference; digital output bit k
-> amplifier k enable; digital output bit 2 + k -> joint k's holding-brake coil (through its relay
or driver; only where the machine parameters fit a brake: high = energised = released, released only
while the amplifiers are enabled and the cycle releases it); digital input bit k <- amplifier k
fault; analog input k + 1 <- amplifier k current monitor; the encoder of joint k is node `[jointN]
node_id`. The I/O module is node
`io_node_id` (10). On a lost heartbeat, or when NMT takes it out of operational, the I/O module
switches its outputs to their error values (0x6206/0x6207, 0x6443/0x6444), which the setup sets to
"enable off, brake coils off, 0 V": the amplifiers drop the torque and the brakes clamp without the
master. The brakes give no feedback (SENS_BRAKE NaN: the RT cycle times them by the parameters'
delays).

One exchange: RPDO to the I/O module (two references INTEGER16, the enable byte), SYNC, three TPDOs
(the I/O module: fault byte and two current monitors; each encoder: its count), so the sample is
the state at the SYNC, one period old, as with CiA 402 CST. Faults (fault line, EMCY, heartbeat,
NMT state, TPDO missing, error frames) latch as `CanFault` and force "enable off, 0 V" until a
recovery: enables low for a few cycles (the ZB12A8 clears its fault on a new enable) then high,
done once every fault line is clear and every device answers.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
from canopen.objectdictionary import ObjectDictionary
from canopen.objectdictionary import datatypes as dt

from drivers import Option, check_params, check_path
from drivers.can import cia402 as c4
from drivers.can.config import (
    INT16_MAX,
    CanConfig,
    CanConfigError,
    JointConfig,
    check_number,
    check_pdo_cob_id,
    load_can_config,
    node_cob_ids,
)
from drivers.can.dictionary import DictionaryError, load_dictionary
from drivers.can.master import (
    BUS_OPTIONS,
    CAN_FAULT_DRIVE,
    CLEAR_INJECTED,
    SIMULATED_START,
    CanMaster,
)
from drivers.can.profiles import (
    DeviceProfile,
    ObjectUse,
    PdoPlan,
    ProfileError,
    SdoWrite,
    heartbeat_writes,
    pdo_writes,
)
from model.actuation import pack_actuation, torque_to_current_k
from model.params import DEFAULT_PARAMS, ItbotParams
from rt_core.plant import (
    BRAKE_RELEASED,
    EFFORT_CURRENT,
    RECOVERY_DONE,
    RECOVERY_FAILED,
    RECOVERY_RUNNING,
    SENS_BRAKE1,
    SENS_COUNT1,
    SENS_EFFORT1,
    SENS_Q1,
    SENS_STATUS1,
    STATUS_FAULT,
    STATUS_OPERATION_ENABLED,
    STATUS_SWITCH_ON_DISABLED,
    Fault,
    Plant,
    PlantError,
    Recovery,
    brake_command,
)

log = logging.getLogger(__name__)

DEVICES = Path(__file__).with_name("devices")
IO_DICTIONARY = DEVICES / "cia401_io.eds"  # our own CiA 401 subset; a module's own EDS is the authority
ENCODER_DICTIONARY = DEVICES / "cia406_encoder.eds"
DEVICE_PROFILE_401 = 0x0191  # CiA 401 generic I/O module
DEVICE_PROFILE_406 = 0x0196  # CiA 406 encoder
OD_DIGITAL_IN = 0x6000  # CiA 401 read input 8-bit, sub 1 (UNSIGNED8)
OD_DIGITAL_OUT = 0x6200  # write output 8-bit, sub 1 (UNSIGNED8)
OD_DIGITAL_ERROR_MODE = 0x6206  # 1 = the output takes its error value on a device failure
OD_DIGITAL_ERROR_VALUE = 0x6207
OD_ANALOG_IN = 0x6401  # read analogue input 16-bit, subs 1-2 (INTEGER16)
OD_ANALOG_OUT = 0x6411  # write analogue output 16-bit, subs 1-2 (INTEGER16)
OD_ANALOG_ERROR_MODE = 0x6443
OD_ANALOG_ERROR_VALUE = 0x6444  # INTEGER32
OD_ENCODER_RESOLUTION = 0x6001  # CiA 406 measuring units per revolution (UNSIGNED32)
OD_ENCODER_POSITION = 0x6004  # position value (UNSIGNED32)
ENABLE_BITS = 0b11  # digital outputs 1-2: the two amplifiers' enables
BRAKE_BIT = 0b100  # digital output 3 + k (bit 2 + k): joint k's holding-brake coil, high = released
RESET_LOW_CYCLES = 3  # a recovery holds the enables low this long: the ZB12A8 resets on a new enable
_RPDO = struct.Struct("<hhB")  # references 1-2, enable byte
_IO_TPDO = struct.Struct("<Bhh")  # fault byte, current monitors 1-2
_ENCODER_TPDO = struct.Struct("<I")  # count (a 32-bit up/down counter: read as two's complement)
_ENABLE_CYCLES = 2  # cycles with the enables high and fresh samples before open() returns


class Cia401Io(DeviceProfile):
    """A CiA 401 I/O module wired to the two ZB12A8 amplifiers (module doc)."""

    name = "cia401-io"
    title = "CiA 401 I/O module: amplifier references, enables, fault lines, current monitors"
    source = "CiA 401 (generic I/O modules); drivers/can/devices/cia401_io.eds (our own subset)"
    device_profile = DEVICE_PROFILE_401

    def dictionary(self) -> ObjectDictionary:
        return load_dictionary(IO_DICTIONARY)

    def dictionary_name(self) -> str:
        return "drivers/can/devices/cia401_io.eds"

    def objects(self, cfg: CanConfig) -> list[ObjectUse]:
        objs = super().objects(cfg) + [
            ObjectUse(OD_DIGITAL_IN, 1, "Read input 1h to 8h", dt.UNSIGNED8, "r", "tx"),
            ObjectUse(OD_DIGITAL_OUT, 1, "Write output 1h to 8h", dt.UNSIGNED8, "w", "rx"),
            ObjectUse(OD_DIGITAL_ERROR_MODE, 1, "Error mode output 1h to 8h", dt.UNSIGNED8, "w"),
            ObjectUse(OD_DIGITAL_ERROR_VALUE, 1, "Error value output 1h to 8h", dt.UNSIGNED8, "w")]
        for ch in (1, 2):
            objs += [ObjectUse(OD_ANALOG_IN, ch, f"Analogue input {ch}", dt.INTEGER16, "r", "tx"),
                     ObjectUse(OD_ANALOG_OUT, ch, f"Analogue output {ch}", dt.INTEGER16, "w", "rx"),
                     ObjectUse(OD_ANALOG_ERROR_MODE, ch, f"Error mode analogue output {ch}", dt.UNSIGNED8,
                               "w"),
                     ObjectUse(OD_ANALOG_ERROR_VALUE, ch, f"Error value analogue output {ch}", dt.INTEGER32,
                               "w")]
        return objs

    def plan(self, cfg: Zb12Config, od: ObjectDictionary) -> tuple[SdoWrite, ...]:
        """SYNC, the safe state on a failure (enables off, 0 V), the PDOs, the heartbeats."""
        wanted: PdoPlan = {
            (0x1400, 0): (cfg.io_rpdo_cob_id, ((OD_ANALOG_OUT, 1, 16), (OD_ANALOG_OUT, 2, 16),
                                               (OD_DIGITAL_OUT, 1, 8))),
            (0x1800, 0): (cfg.io_tpdo_cob_id, ((OD_DIGITAL_IN, 1, 8), (OD_ANALOG_IN, 1, 16),
                                               (OD_ANALOG_IN, 2, 16)))}
        lines = ENABLE_BITS | brake_bits(cfg)
        safe = [SdoWrite(OD_DIGITAL_ERROR_MODE, 1, lines,
                         "enables and brake coils take their error value on a failure"),
                SdoWrite(OD_DIGITAL_ERROR_VALUE, 1, 0, "error value of the enables and brake coils: off")]
        for ch in (1, 2):
            safe += [SdoWrite(OD_ANALOG_ERROR_MODE, ch, 1,
                              f"reference {ch} takes its error value on a failure"),
                     SdoWrite(OD_ANALOG_ERROR_VALUE, ch, 0, f"error value of reference {ch}: 0 V")]
        return (SdoWrite(c4.OD_SYNC_COB_ID, 0, cfg.sync_cob_id, "SYNC COB-ID"), *safe,
                *pdo_writes(cfg.io_node_id, od, wanted), *heartbeat_writes(cfg))


def brake_bits(cfg: CanConfig) -> int:
    """The digital outputs of the brake coils of the joints the machine parameters fit a brake to."""
    return sum(BRAKE_BIT << k for k, j in enumerate(cfg.joints) if j.brake)


class Cia406Encoder(DeviceProfile):
    """A CiA 406 encoder interface counting one motor's hall edges (module doc)."""

    name = "cia406-encoder"
    title = "CiA 406 encoder: the hall edges of one motor, counted"
    source = "CiA 406 (encoders); drivers/can/devices/cia406_encoder.eds (our own subset)"
    device_profile = DEVICE_PROFILE_406

    def dictionary(self) -> ObjectDictionary:
        return load_dictionary(ENCODER_DICTIONARY)

    def dictionary_name(self) -> str:
        return "drivers/can/devices/cia406_encoder.eds"

    def objects(self, cfg: CanConfig) -> list[ObjectUse]:
        return super().objects(cfg) + [
            ObjectUse(OD_ENCODER_RESOLUTION, 0, "Measuring units per revolution", dt.UNSIGNED32, "r"),
            ObjectUse(OD_ENCODER_POSITION, 0, "Position value", dt.UNSIGNED32, "r", "tx")]

    def plan(self, cfg: Zb12Config, joint: JointConfig, od: ObjectDictionary, resolution: int,
             who: str) -> tuple[SdoWrite, ...]:
        """The resolution check, then SYNC, TPDO1 = the count, the heartbeats."""
        if resolution != joint.increments_per_turn:
            raise ProfileError(f"{who} counts 0x6001 = {resolution} units per revolution but "
                               f"increments_per_turn = {joint.increments_per_turn}: positions would be "
                               "scaled wrong")
        wanted: PdoPlan = {(0x1800, 0): (joint.tpdo_cob_id, ((OD_ENCODER_POSITION, 0, 32),))}
        return (SdoWrite(c4.OD_SYNC_COB_ID, 0, cfg.sync_cob_id, "SYNC COB-ID"),
                *pdo_writes(joint.node_id, od, wanted), *heartbeat_writes(cfg))


IO, ENCODER = Cia401Io(), Cia406Encoder()


@dataclass(frozen=True)
class Zb12Config(CanConfig):
    """`CanConfig` for the ZB12A8 setup: the same bus, cycle and supervision keys, the joints'
    scaling and encoder nodes ([jointN] node_id, tpdo_cob_id), plus the I/O module."""

    io_node_id: int = 10
    io_rpdo_cob_id: int | None = None  # None -> 0x200 + io_node_id
    io_tpdo_cob_id: int | None = None  # None -> 0x180 + io_node_id
    analog_counts_per_volt: float = 3276.7  # assumption: +-32767 = +-10 V (CiA 401 leaves it to the maker)
    io_dictionary: str | None = None  # the I/O module's own EDS/XDD; None: our CiA 401 subset

    def _check_fields(self) -> None:
        super()._check_fields()
        put = object.__setattr__
        node = check_number("io_node_id", self.io_node_id, int, 1, 127)
        put(self, "io_node_id", node)
        rpdo, tpdo = self.io_rpdo_cob_id, self.io_tpdo_cob_id
        rpdo = c4.RPDO1_BASE + node if rpdo is None else rpdo
        tpdo = c4.TPDO1_BASE + node if tpdo is None else tpdo
        put(self, "io_rpdo_cob_id", check_pdo_cob_id("io_rpdo_cob_id", rpdo))
        put(self, "io_tpdo_cob_id", check_pdo_cob_id("io_tpdo_cob_id", tpdo))
        counts = check_number("analog_counts_per_volt", self.analog_counts_per_volt, float, 1.0, 1e6)
        put(self, "analog_counts_per_volt", counts)
        if self.io_dictionary is not None and (not isinstance(self.io_dictionary, str)
                                               or not Path(self.io_dictionary).is_file()):
            raise CanConfigError(f"io_dictionary = {self.io_dictionary!r}: no such EDS/DCF/XDD file")

    def _check_ids(self) -> None:
        if self.io_node_id in [j.node_id for j in self.joints] + [self.master_node_id]:
            raise CanConfigError(f"io_node_id = {self.io_node_id}: an encoder or the master uses this "
                                 "node id")
        super()._check_ids()

    def _cob_ids(self) -> list[tuple[int, str]]:
        # the encoders send TPDOs only: the joints' rpdo_cob_id are unused here
        ids = [(cob, owner) for cob, owner in super()._cob_ids() if "rpdo" not in owner]
        return ids + node_cob_ids(self.io_node_id, "the I/O module") + [
            (self.io_rpdo_cob_id, "io_rpdo_cob_id"), (self.io_tpdo_cob_id, "io_tpdo_cob_id")]

    def cycle_frames(self) -> list[tuple[str, int]]:
        return [("RPDO I/O", _RPDO.size), ("SYNC", 0), ("TPDO I/O", _IO_TPDO.size),
                ("TPDO encoder 1", _ENCODER_TPDO.size), ("TPDO encoder 2", _ENCODER_TPDO.size)]

    def heartbeats_per_s(self) -> float:
        devices = 3 * 1000.0 / self.drive_heartbeat_ms if self.drive_heartbeat_ms else 0.0
        return devices + (1000.0 / self.master_heartbeat_ms if self.master_heartbeat_ms else 0.0)


def _check_config(value: Any) -> Zb12Config | str:
    """A Zb12Config, or a TOML file (read when the plant is built)."""
    return value if isinstance(value, Zb12Config) else check_path(value)


class Zb12Plant(CanMaster, Plant):
    """Both joints on ZB12A8 amplifiers behind a CiA 401 I/O module and CiA 406 encoders (module doc)."""

    kind = "can-zb12"
    summary = "ZB12A8 analog amplifiers behind a CiA 401 I/O module and CiA 406 encoders over CAN"
    OPTIONS = {
        "config": Option(None, "Zb12Config or TOML file: CanConfig keys plus io_node_id, "
                         "analog_counts_per_volt, io_dictionary (docs/CAN.md); none: the defaults",
                         "can config", optional=True, check=_check_config, flag="--can-config",
                         metavar="FILE"),
        **BUS_OPTIONS,
        "virtual_drive": Option(False, "simulated I/O module, encoders and ZB12A8 amplifiers (fpga_sim "
                                "physics) on the same bus; the bare flag: true", "bool",
                                flag="--virtual-drive", flag_const=True),
        "params": Option(None, "ItbotParams or TOML overrides: amplifier gains, scaling, simulated physics; "
                         "none: the defaults (itbot rt: the controller's)", "parameters", check=check_params),
        "q0": SIMULATED_START,
    }
    FAULTS = {
        "none": CLEAR_INJECTED,
        "drive_fault": Fault("the joint's amplifier raises its fault line; the cause persists until none",
                             ("joint",)),
        "heartbeat": Fault("the joint's encoder stops its heartbeat until none", ("joint",)),
        "tpdo_drop": Fault("the I/O module's TPDOs are lost for `cycles` SYNCs (without cycles: until none)",
                           ("cycles",)),
    }

    def injectable_faults(self) -> dict[str, Fault]:
        """FAULTS with the simulated devices, none on a real bus."""
        return self.FAULTS if self._virtual else {}

    def __init__(self, config: Zb12Config | str | None = None, interface: str | None = None,
                 channel: str | None = None, bitrate: int | None = None, virtual_drive: bool = False,
                 params: ItbotParams | None = None, q0: tuple[float, float] = (0.0, 0.0),
                 drives: Any = None) -> None:
        """`drives`: simulated devices the caller owns (a `virtual_io.Zb12Rig`), as in CanPlant."""
        super().__init__()
        self.params = params or DEFAULT_PARAMS
        overrides = {k: v for k, v in (("interface", interface), ("channel", channel), ("bitrate", bitrate))
                     if v is not None}
        try:
            base = config if isinstance(config, Zb12Config) else \
                load_can_config(config, self.params, Zb12Config)
            cfg = base.with_changes(**overrides)
        except CanConfigError as exc:
            raise PlantError(f"can-zb12 plant: {exc}") from None
        if abs(cfg.period_s - self.params.timing.rt_dt) > 1e-12:
            raise PlantError(f"can-zb12 plant: period_s = {cfg.period_s:g} differs from the RT period "
                             f"[timing] rt_dt = {self.params.timing.rt_dt:g}")
        self._virtual = virtual_drive
        self._q0 = q0
        files = [cfg.io_dictionary] + [j.dictionary for j in cfg.joints]
        self._dictionaries: list[ObjectDictionary | None] = []
        wheres = ("io_dictionary", "[joint1] dictionary", "[joint2] dictionary")
        for where, path in zip(wheres, files, strict=True):
            try:
                self._dictionaries.append(None if path is None else load_dictionary(path))
            except DictionaryError as exc:
                raise PlantError(f"can-zb12 plant: {where}: {exc}") from None
        self._sources = [path or profile.dictionary_name()
                         for path, profile in zip(files, (IO, ENCODER, ENCODER), strict=True)]
        joints = cfg.joints
        # units: 0 = I/O module, 1 / 2 = the joints' encoders; slots in the same order
        slots = [(cfg.io_tpdo_cob_id, _IO_TPDO)] + [(j.tpdo_cob_id, _ENCODER_TPDO) for j in joints]
        self._init_master(cfg, [cfg.io_node_id] + [j.node_id for j in joints], drives, slots, [[0], [1], [2]],
                          [cfg.io_rpdo_cob_id], [_RPDO.size])
        amp = self.params.amplifier
        self._A = pack_actuation(self.params)  # joint torque -> motor current, as the fpga plant commands it
        self._counts_per_amp = cfg.analog_counts_per_volt / amp.reference_gain
        self._amp_per_count = amp.current_monitor_gain / cfg.analog_counts_per_volt
        self._scaled_joints = tuple(joints)  # increments -> rad (JointConfig.increments_to_rad)
        self._references = [0, 0]
        self._enables = 0
        self._brake_bits = brake_bits(cfg)
        self._open_brakes = False  # the cycle's brake command (engaged at power-on)
        self._enabled = False  # the enables are on (running, no fault)
        self.writes: list[tuple[SdoWrite, ...]] = []  # per unit, what the setup wrote (inspect: would write)

    def _who(self, k: int) -> str:
        if k == 0:
            return f"the I/O module (node {self.config.io_node_id})"
        return f"joint{k} encoder (node {self.config.joints[k - 1].node_id})"

    def _make_devices(self) -> Any:
        if not self._virtual:
            return None
        from drivers.can.virtual_io import Zb12Rig  # loads numba: only when asked for

        cfg = self.config
        return Zb12Rig([j.node_id for j in cfg.joints], cfg.io_node_id, self.params, self._q0,
                       interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate,
                       counts_per_volt=cfg.analog_counts_per_volt)

    # ------------------------------------------------------------------ setup
    def _plan(self, k: int) -> tuple[SdoWrite, ...]:
        """Unit k's identity, dictionary check and plan (nothing written)."""
        cfg = self.config
        profile = IO if k == 0 else ENCODER
        identity = self._identity(k)
        who = self._who(k)
        if not profile.matches(identity):
            raise PlantError(f"can-zb12 plant: {who} is not a {profile.title.split(':')[0]} "
                             f"({identity.describe()})")
        od = self._dictionaries[k] or profile.dictionary()
        self._ods[k] = od
        source = self._sources[k]
        problems = profile.check_dictionary(od, cfg, who, source)
        if not problems:
            if k == 0:
                writes = IO.plan(cfg, od)
            else:
                try:
                    resolution = self._sdo(k, OD_ENCODER_RESOLUTION, 0, od=od)
                    writes = ENCODER.plan(cfg, cfg.joints[k - 1], od, resolution, who)
                except ProfileError as exc:
                    raise PlantError(f"can-zb12 plant: {exc}") from None
            problems = profile.check_writes(od, writes, who, source)
        if problems:
            raise PlantError("can-zb12 plant: " + "; ".join(problems))
        return writes

    def _plan_all(self) -> list[tuple[SdoWrite, ...]]:
        self.writes = [self._plan(k) for k in range(3)]
        return self.writes

    def _planned_writes(self) -> list[tuple[SdoWrite, ...]]:
        return self.writes

    def _enable(self) -> None:
        """Fresh samples with the enables off, every fault line clear; then the enables on."""
        cfg = self.config
        deadline = time.perf_counter() + cfg.enable_timeout_s
        good = 0
        while good < _ENABLE_CYCLES:
            start = time.perf_counter()
            enables = ENABLE_BITS if good else 0
            fresh = self._step(enables, start + self._budget)
            faults = self._raw[0][0] & ENABLE_BITS
            good = good + 1 if fresh and not faults else 0
            if time.perf_counter() > deadline:
                what = (f"fault line(s) 0x{faults:02X} active" if fresh else
                        "no TPDO from " + ", ".join(self._who(k) for k in range(3) if not self._got[k]))
                raise PlantError(f"can-zb12 plant: amplifiers not enabled within {cfg.enable_timeout_s:g} s: "
                                 f"{what}; EMCYs: {'; '.join(str(e) for _, e in self.emcy_log) or 'none'}")
            time.sleep(max(0.0, start + cfg.period_s - time.perf_counter()))
        now = time.perf_counter()
        self._hb_seen = [now] * 3
        self._missing = [0] * 3
        self._error_cycles = 0
        self._enabled = True
        self._running = True

    # ------------------------------------------------------------------ the cycle
    def _step(self, enables: int, deadline: float) -> bool:
        """One exchange with these enables and the last references (zero unless enabled); the brake
        coils energised only with both amplifiers enabled and the cycle releasing them."""
        if not enables:
            self._references[0] = self._references[1] = 0
        coils = self._brake_bits if self._open_brakes and enables == ENABLE_BITS else 0
        _RPDO.pack_into(self._rpdo_msgs[0].data, 0, self._references[0], self._references[1], enables | coils)
        self._enables = enables
        return self._transfer(deadline)

    def exchange(self, tau: np.ndarray, sensors: np.ndarray) -> None:
        start = self._begin()
        release = brake_command(tau)
        if release is not None:
            self._open_brakes = release
        rejected = False
        enables = 0
        if self.fault is None:
            enables = ENABLE_BITS
            i1, i2 = torque_to_current_k(self._A, tau[0], tau[1])
            for k, amps in enumerate((i1, i2)):
                if math.isfinite(amps):
                    self._references[k] = max(-INT16_MAX, min(INT16_MAX, round(amps * self._counts_per_amp)))
                else:
                    rejected = True
                    self._references[k] = 0
        elif self._recovery.state == RECOVERY_RUNNING and self._recovery_cycles >= RESET_LOW_CYCLES:
            enables = ENABLE_BITS  # the new enable edge resets the amplifiers (zero reference)
            self._references[0] = self._references[1] = 0
        self._finish(self._step(enables, start + self._budget), rejected, sensors)

    def _store(self, sensors: np.ndarray) -> None:
        """TPDO values -> joint units; an active fault line latches."""
        faults, monitor1, monitor2 = self._raw[0]
        for k, monitor in enumerate((monitor1, monitor2)):
            count = self._raw[1 + k][0]
            count = count - (1 << 32) if count & 0x80000000 else count  # a 32-bit up/down counter
            sensors[SENS_Q1 + k] = self._scaled_joints[k].increments_to_rad(count)
            sensors[SENS_COUNT1 + k] = count
            sensors[SENS_EFFORT1 + k] = monitor * self._amp_per_count
            fault = faults >> k & 1
            on = self._enables >> k & 1
            sensors[SENS_STATUS1 + k] = (STATUS_FAULT if fault else STATUS_OPERATION_ENABLED if on
                                         else STATUS_SWITCH_ON_DISABLED)
            sensors[SENS_BRAKE1 + k] = math.nan if self._brake_bits & BRAKE_BIT << k else BRAKE_RELEASED
            if fault and self._running and self.fault is None:
                self._latch(CAN_FAULT_DRIVE, 1 + k, f"joint{k + 1} amplifier fault line (digital input "
                                                    f"{k + 1} of {self._who(0)})")
        self._sample_common(sensors, EFFORT_CURRENT)

    # ------------------------------------------------------------------ recovery
    def request_recovery(self) -> Recovery:
        """Start a reset (module doc): enables low for RESET_LOW_CYCLES, then high with zero
        reference until every fault line is clear and every device answers operational."""
        self._require_open()
        if self.fault is None:
            return Recovery()
        if self._recovery.state == RECOVERY_RUNNING:
            return self.recovery()
        if self._bus_off or any(self._booted):
            self._counts["recovery_failures"] += 1
            self._recovery = Recovery(RECOVERY_FAILED, f"can-zb12 plant: {self.fault.name} cannot be "
                                      "recovered: bus-off or a device restarted; restart the daemon")
            return self._recovery
        for k, state in enumerate(self._nmt_state):
            if state != c4.HB_OPERATIONAL:
                self._bus.send(self._nmt_start_frame(k))
        self._recovery_cycles = 0
        self._recovery = Recovery(RECOVERY_RUNNING, f"can-zb12 plant: recovering from {self.fault.name}",
                                  max_cycles=self.config.recovery_cycles)
        return self.recovery()

    def _nmt_start_frame(self, k: int) -> can.Message:
        return can.Message(arbitration_id=c4.NMT_COB_ID, data=[c4.NMT_START, self._node_ids[k]],
                           is_extended_id=False)

    def _recover_step(self) -> None:
        self._recovery_cycles += 1
        cycles, limit = self._recovery_cycles, self._recovery.max_cycles
        missing = self._not_recovered() if cycles > RESET_LOW_CYCLES + 1 else ["the reset is under way"]
        if not missing:
            name = self.fault.name
            self.fault = None
            self._missing = [0] * 3
            self._error_cycles = 0
            self._counts["recoveries"] += 1
            self._recovery = Recovery(RECOVERY_DONE, f"can-zb12 plant: recovered from {name} in {cycles} "
                                      "cycles", cycles, limit)
        elif cycles >= limit:
            self._counts["recovery_failures"] += 1
            self._recovery = Recovery(RECOVERY_FAILED, f"can-zb12 plant: {self.fault.name} not recovered "
                                      f"within {cycles} cycles: {'; '.join(missing)}", cycles, limit)

    def _not_recovered(self) -> list[str]:
        cfg = self.config
        now = time.perf_counter()
        reasons = [f"no TPDO from {self._who(k)}" for k in range(3) if not self._got[k]]
        if self._got[0]:
            faults = self._raw[0][0] & ENABLE_BITS
            reasons += [f"joint{k + 1} amplifier still reports a fault" for k in (0, 1) if faults >> k & 1]
        for k in range(3):
            if cfg.drive_heartbeat_ms and now - self._hb_seen[k] > cfg.heartbeat_timeout_ms * 1e-3:
                reasons.append(f"no heartbeat from {self._who(k)} within {cfg.heartbeat_timeout_ms} ms")
            elif self._nmt_state[k] != c4.HB_OPERATIONAL:
                reasons.append(f"{self._who(k)} heartbeat reports "
                               f"{c4.NMT_STATE_NAMES.get(self._nmt_state[k], 'another state')}")
        if self._error_cycles:
            reasons.append(f"error frames on the bus in each of the last {self._error_cycles} cycles")
        return reasons

    # ------------------------------------------------------------------ close
    def _stop_outputs(self) -> None:
        """Enables and brake coils off, 0 V, acknowledged by fresh samples."""
        self._open_brakes = False
        for _ in range(3):
            start = time.perf_counter()
            self._step(0, start + self._budget)
            time.sleep(max(0.0, start + self.config.period_s - time.perf_counter()))

    def inject_fault(self, fault: str, joint: int | None = None, counts: int = 0,
                     cycles: int | None = None, force: tuple[float, float] | None = None) -> None:
        """Plant interface to the simulated devices' hooks (what each does: FAULTS)."""
        rig = self.virtual_drives
        if rig is None:
            raise PlantError("can-zb12 plant: fault injection needs the simulated devices "
                             "(virtual_drive=true)")
        k = joint or 0
        if fault == "none":
            rig.clear_injected()
        elif fault == "drive_fault":
            rig.inject_amplifier_fault(k, persistent=True)
        elif fault == "heartbeat":
            rig.stop_heartbeat(rig.encoders[k])
        elif fault == "tpdo_drop":
            rig.io.drop = -1 if cycles is None else cycles
        else:
            raise PlantError(f"can-zb12 plant: unknown fault {fault!r}; valid: {', '.join(self.FAULTS)}")


__all__ = ["ENCODER", "IO", "Cia401Io", "Cia406Encoder", "Zb12Config", "Zb12Plant"]
