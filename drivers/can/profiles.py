"""Drive profiles: what each supported CANopen device has and how the master sets it up (docs/CAN.md).

A profile names every object the master reads or writes on that device (CiA type, access, PDO use,
unit), states each unit conversion once with its source, turns the configuration and what the drive
reported into the SDO writes of the setup, says how torque limits are set and which quirks apply,
and how the drive's holding brake is driven where the machine parameters fit one (`brake_plan`:
the drive's own brake sequencing on EPOS4, the CiA 402-2 "set brake" output 0x60FE:01 on a generic
drive that has it; a fitted brake the drive cannot drive is refused).

The registry works like python-can's interface registry and `drivers.PLANTS`: name -> (module,
attribute), imported on first use. By default a joint's profile is the first one whose `matches()`
accepts the identity the drive reports (0x1000 device type, 0x1018 vendor id and product code);
`cia402-generic` comes last and takes any CiA 402 drive. A `[jointN] profile` names one instead, and
a drive whose identity contradicts it is refused.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from canopen.objectdictionary import ObjectDictionary
from canopen.objectdictionary import datatypes as dt

from drivers.can import cia402 as c4
from drivers.can.config import CanConfig, JointConfig
from drivers.can.dictionary import (
    TYPE_NAMES,
    absent_why,
    describe,
    find,
    load_dictionary,
    unit_matches,
    value_problem,
)

PROFILES: dict[str, tuple[str, str]] = {
    "maxon-epos4": ("drivers.can.epos4", "EPOS4"),
    "cia402-generic": ("drivers.can.profiles", "GENERIC"),  # last: accepts any CiA 402 drive
}

PDO_INVALID = 0x80000000  # COB-ID bit 31: PDO does not exist (CiA 301)
PDO_NO_RTR = 0x40000000  # COB-ID bit 30 of a TPDO: no remote transmission request
TRANSMISSION_SYNC = 1  # synchronous, every SYNC (CiA 301 transmission type 1)
N_PDOS = 4  # the predefined connection set: RPDO1-4, TPDO1-4


class ProfileError(ValueError):
    """A drive the profile cannot set up as configured; the message names joint, node and object."""


@dataclass(frozen=True)
class ObjectUse:
    """One object the master reads ("r"), writes ("w") or both, as the profile expects it on the drive."""

    index: int
    sub: int
    name: str
    data_type: int
    access: str
    pdo: str = ""  # "rx" / "tx" when the master maps it into an RPDO / TPDO
    unit: tuple[str, float] | None = None  # (label, factor) the dictionary must state if it states one

    @property
    def where(self) -> str:
        return f"0x{self.index:04X}" + (f":{self.sub:02X}" if self.sub else "")


@dataclass(frozen=True)
class Identity:
    """What a node says it is: 0x1000 and 0x1018 sub-indices 1-3."""

    device_type: int
    vendor_id: int
    product_code: int
    revision: int

    def describe(self) -> str:
        return (f"device type 0x{self.device_type:08X}, vendor 0x{self.vendor_id:08X}, product "
                f"0x{self.product_code:08X}, revision 0x{self.revision:08X}")


IDENTITY_OBJECTS = ((c4.OD_DEVICE_TYPE, 0), (c4.OD_IDENTITY, 1), (c4.OD_IDENTITY, 2), (c4.OD_IDENTITY, 3))


@dataclass(frozen=True)
class SdoWrite:
    """One SDO download of the setup, with the reason shown by the dry run."""

    index: int
    sub: int
    value: int
    what: str

    @property
    def where(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X}"


# How the master drives a joint's holding brake (DriveSetup.brake):
BRAKE_NONE = ""  # no brake fitted on this joint (machine parameters: brake_torque = 0)
BRAKE_BY_DRIVE = "drive"  # the drive sequences it with its state machine: the master commands
#   enable operation (release: the drive opens the brake, waits its rise time) or disable operation
#   (engage: the drive closes it, waits its fall time with the torque still on, then disables)
BRAKE_BY_OUTPUT = "output"  # the master sets the drive's CiA 402-2 "set brake" output 0x60FE:01 bit 0


def brake_ms(seconds: float) -> int:
    """A brake delay (s) as a whole number of ms, rounded up: a drive must not start the motion
    before the brake is open, nor drop the torque before it clamps."""
    return math.ceil(seconds * 1e3 - 1e-9)


@dataclass(frozen=True)
class DriveSetup:
    """One joint's drive as found and planned by `DriveProfile.setup` (nothing written yet)."""

    profile: DriveProfile
    identity: Identity
    dictionary: str  # where the objects were checked: the file or the profile's built-in table
    joint: JointConfig  # the configured joint with the drive's own rated torque (exact scaling)
    velocity_rpm_per_unit: float  # motor rpm of one 0x606C unit
    max_permille: int  # |target torque| the master sends at most
    writes: tuple[SdoWrite, ...]  # in order: mode, timing, limits, brake, PDO mapping, heartbeats
    brake: str = BRAKE_NONE  # how the master drives this joint's holding brake (BRAKE_*)


Reader = Callable[[int, int], int]  # SDO upload of index:sub, decoded with the joint's dictionary


class DeviceProfile:
    """What the master knows about one kind of CANopen device: identity match, the objects it uses
    (with their CiA 301 part: identity, SYNC, heartbeats, PDO records), the checks against the
    device's dictionary. Subclasses set the class attributes and extend `objects()`."""

    name = ""
    title = ""
    source = ""  # where the facts come from
    device_profile = c4.DEVICE_PROFILE_402  # low word of 0x1000 (CiA 402 drive, 401 I/O, 406 encoder)
    quirks: tuple[str, ...] = ()

    def matches(self, identity: Identity) -> bool:
        """True if a device with this identity is the device this profile describes."""
        return identity.device_type & 0xFFFF == self.device_profile

    def dictionary(self) -> ObjectDictionary:
        """The dictionary used when the configuration names no file."""
        raise NotImplementedError

    def dictionary_name(self) -> str:
        return f"the {self.name} profile's built-in table"

    def objects(self, cfg: CanConfig) -> list[ObjectUse]:
        """Every object the master reads or writes on this device with configuration `cfg`."""
        return [ObjectUse(c4.OD_DEVICE_TYPE, 0, "Device type", dt.UNSIGNED32, "r"),
                ObjectUse(c4.OD_IDENTITY, 1, "Vendor-ID", dt.UNSIGNED32, "r"),
                ObjectUse(c4.OD_IDENTITY, 2, "Product code", dt.UNSIGNED32, "r"),
                ObjectUse(c4.OD_IDENTITY, 3, "Revision number", dt.UNSIGNED32, "r"),
                ObjectUse(c4.OD_SYNC_COB_ID, 0, "COB-ID SYNC", dt.UNSIGNED32, "w"),
                ObjectUse(c4.OD_PRODUCER_HEARTBEAT, 0, "Producer heartbeat time", dt.UNSIGNED16, "w",
                          unit=("ms", 1.0)),
                ObjectUse(c4.OD_CONSUMER_HEARTBEAT, 1, "Consumer heartbeat time 1", dt.UNSIGNED32, "w")]

    def _pdo_objects(self, od: ObjectDictionary) -> list[ObjectUse]:
        """The PDO communication and mapping records the setup writes (as far as the device has them)."""
        objs = []
        for comm, mapping, kind in ((0x1400, 0x1600, "RPDO"), (0x1800, 0x1A00, "TPDO")):
            for n in range(N_PDOS):
                if comm + n not in od:
                    continue
                objs.append(ObjectUse(comm + n, 1, f"COB-ID {kind}{n + 1}", dt.UNSIGNED32, "w"))
                objs.append(ObjectUse(comm + n, 2, f"Transmission type {kind}{n + 1}", dt.UNSIGNED8, "w"))
                objs.append(ObjectUse(mapping + n, 0, f"Mapped objects {kind}{n + 1}", dt.UNSIGNED8, "w"))
        return objs

    # ---- checks against the dictionary
    def check_dictionary(self, od: ObjectDictionary, cfg: CanConfig, who: str, source: str) -> list[str]:
        """One line per object the dictionary lacks or describes differently from this profile."""
        return self.check_uses(od, self.objects(cfg) + self._pdo_objects(od), who, source)

    def check_uses(self, od: ObjectDictionary, uses: list[ObjectUse], who: str, source: str) -> list[str]:
        """One line per object of `uses` the dictionary lacks or describes differently."""
        problems = []
        for use in uses:
            var = find(od, use.index, use.sub)
            head = f"{who} {use.where} {use.name}"
            if var is None:
                problems.append(f"{head}: {absent_why(od, use.index, use.sub, source)}, but the {self.name} "
                                f"profile {'reads' if use.access == 'r' else 'writes'} it")
                continue
            says = f"{source} says {describe(var)}"
            same = var.data_type == use.data_type or not use.pdo and _same_width(var.data_type, use.data_type)
            if not same:
                problems.append(f"{head}: the {self.name} profile expects {TYPE_NAMES.get(use.data_type)}; "
                                f"{says}")
            elif "r" in use.access and not var.readable or "w" in use.access and not var.writable:
                problems.append(f"{head}: the master {'reads' if use.access == 'r' else 'writes'} it; {says}")
            elif use.pdo and getattr(var, "pdo_direction", "") not in (use.pdo, "both"):
                problems.append(f"{head}: the master maps it into a{'n R' if use.pdo == 'rx' else ' T'}PDO; "
                                f"{says}")
            elif use.unit is not None and not unit_matches(var, *use.unit):
                problems.append(f"{head}: the {self.name} profile reads it in {use.unit[1]:g} {use.unit[0]}; "
                                f"{says}")
        return problems

    @staticmethod
    def check_writes(od: ObjectDictionary, writes: tuple[SdoWrite, ...], who: str, source: str) -> list[str]:
        """One line per planned write the dictionary does not allow (missing, read-only, out of range)."""
        problems = []
        for w in writes:
            var = find(od, w.index, w.sub)
            if var is None:
                problems.append(f"{who} {w.where} ({w.what}): {absent_why(od, w.index, w.sub, source)}")
            elif not var.writable:
                problems.append(f"{who} {w.where} ({w.what}): {source} says {describe(var)}")
            else:
                why = value_problem(var, w.value)
                if why:
                    problems.append(f"{who} {w.where} ({w.what}): {why} ({source} says {describe(var)})")
        return problems


class DriveProfile(DeviceProfile):
    """Base of a CiA 402 drive profile (module doc). Subclasses set the class attributes and extend
    `objects()`, `_check_drive()` and `_device_writes()`."""

    rated_torque_unit_nm = 1e-3  # N m of one unit of 0x6076
    rated_torque_unit = ("mNm", 1.0)  # the unit as a dictionary states it: (label, factor)
    limit_method = ""  # how max_torque_nm reaches the drive (docs, `itbot params`)
    brake_method = ""  # how a fitted holding brake is driven, with the source (docs, `itbot params`)

    # ---- objects
    def objects(self, cfg: CanConfig) -> list[ObjectUse]:
        objs = super().objects(cfg) + [
                ObjectUse(c4.OD_SUPPORTED_MODES, 0, "Supported drive modes", dt.UNSIGNED32, "r"),
                ObjectUse(c4.OD_RATED_TORQUE, 0, "Motor rated torque", dt.UNSIGNED32, "r",
                          unit=self.rated_torque_unit),
                ObjectUse(c4.OD_MODES, 0, "Modes of operation", dt.INTEGER8, "w"),
                ObjectUse(c4.OD_MODES_DISPLAY, 0, "Modes of operation display", dt.INTEGER8, "r",
                          "tx" if cfg.velocity_tpdo else ""),
                ObjectUse(c4.OD_INTERPOLATION_PERIOD, 1, "Interpolation time period value", dt.UNSIGNED8,
                          "w"),
                ObjectUse(c4.OD_INTERPOLATION_PERIOD, 2, "Interpolation time index", dt.INTEGER8, "w"),
                ObjectUse(c4.OD_CONTROLWORD, 0, "Controlword", dt.UNSIGNED16, "w", "rx"),
                ObjectUse(c4.OD_TARGET_TORQUE, 0, "Target torque", dt.INTEGER16, "w", "rx", ("%", 0.1)),
                ObjectUse(c4.OD_STATUSWORD, 0, "Statusword", dt.UNSIGNED16, "r", "tx"),
                ObjectUse(c4.OD_POSITION_ACTUAL, 0, "Position actual value", dt.INTEGER32, "r", "tx"),
                ObjectUse(c4.OD_TORQUE_ACTUAL, 0, "Torque actual value", dt.INTEGER16, "r", "tx", ("%", 0.1))]
        if cfg.velocity_tpdo:
            objs.append(ObjectUse(c4.OD_VELOCITY_ACTUAL, 0, "Velocity actual value", dt.INTEGER32, "r", "tx"))
        return objs

    # ---- setup
    def rated_torque_counts(self, joint: JointConfig) -> int:
        """The 0x6076 value a drive commissioned for this joint's motor reports."""
        return round(joint.rated_torque_mnm * 1e-3 / self.rated_torque_unit_nm)

    def setup(self, cfg: CanConfig, k: int, identity: Identity, read: Reader, od: ObjectDictionary,
              source: str) -> DriveSetup:
        """Check what the drive reports and plan every SDO write for joint k (raises ProfileError)."""
        j = cfg.joints[k]
        who = f"joint{k + 1} (node {j.node_id})"
        modes = read(c4.OD_SUPPORTED_MODES, 0)
        if not modes & c4.SUPPORTED_MODE_CST:
            raise ProfileError(f"{who} does not support cyclic synchronous torque (0x6502 = 0x{modes:08X})")
        rated = read(c4.OD_RATED_TORQUE, 0)
        expected = self.rated_torque_counts(j)
        unit = f"{self.rated_torque_unit[1]:g} {self.rated_torque_unit[0]}"
        if rated != expected:
            mnm = rated * self.rated_torque_unit_nm * 1e3
            raise ProfileError(
                f"{who} reports motor rated torque 0x6076 = {rated} x {unit} = {mnm:g} mN m but "
                f"[joint{k + 1}] rated_torque_mnm = {j.rated_torque_mnm:g} ({expected} x {unit}): torques "
                "would be scaled wrong; fix the configuration or the drive's motor data")
        joint = replace(j, rated_torque_mnm=rated * self.rated_torque_unit_nm * 1e3)
        velocity, limit_writes, max_permille = self._check_drive(cfg, k, joint, read, who)
        brake, brake_uses, brake_writes = self.brake_plan(joint, od, who, source) if joint.brake else \
            (BRAKE_NONE, [], [])
        problems = self.check_uses(od, brake_uses, who, source)
        if problems:
            raise ProfileError("; ".join(problems))
        value, index = c4.interpolation_period(cfg.period_s)
        writes = [SdoWrite(c4.OD_MODES, 0, c4.MODE_CST, "modes of operation: cyclic synchronous torque"),
                  SdoWrite(c4.OD_INTERPOLATION_PERIOD, 1, value,
                           f"interpolation period {value} x 10^{index} s"),
                  SdoWrite(c4.OD_INTERPOLATION_PERIOD, 2, index, "interpolation period exponent"),
                  *self._device_writes(cfg, joint),
                  SdoWrite(c4.OD_SYNC_COB_ID, 0, cfg.sync_cob_id, "SYNC COB-ID (the drive consumes SYNC)"),
                  *limit_writes, *brake_writes,
                  *pdo_writes(joint.node_id, od, drive_pdos(cfg, joint, brake == BRAKE_BY_OUTPUT)),
                  *heartbeat_writes(cfg)]
        writes = tuple(writes)
        problems = self.check_writes(od, writes, who, source)
        if problems:
            raise ProfileError("; ".join(problems))
        return DriveSetup(self, identity, source, joint, velocity, max_permille, writes, brake)

    def brake_plan(self, joint: JointConfig, od: ObjectDictionary, who: str,
                   source: str) -> tuple[str, list[ObjectUse], list[SdoWrite]]:
        """For a joint with a holding brake: how it is driven (BRAKE_*), the objects that takes
        (checked against the dictionary) and the setup writes; ProfileError if this drive cannot."""
        return self.brake_by_output(joint, od, who, source)

    def brake_by_output(self, joint: JointConfig, od: ObjectDictionary, who: str,
                        source: str) -> tuple[str, list[ObjectUse], list[SdoWrite]]:
        """CiA 402-2 digital outputs: 0x60FE:01 bit 0 "set brake" (1 = applied), mapped into RPDO2
        and sent when the cycle's command changes; the bit mask 0x60FE:02 enables bit 0 where the
        drive has one. Refused where the dictionary has no 0x60FE:01."""
        if find(od, c4.OD_DIGITAL_OUTPUTS, 1) is None:
            raise ProfileError(
                f"{who}: a holding brake is fitted (the machine parameters' brake_torque > 0) but {source} "
                f"has no 0x60FE:01 digital outputs, so the {self.name} profile cannot set it and the arm "
                "would fall whenever the torque is off; wire the brake to an output the drive has, or, "
                "if the joint really has no brake, set its brake_torque = 0 in the machine parameters")
        uses = [ObjectUse(c4.OD_DIGITAL_OUTPUTS, 1, "Physical outputs", dt.UNSIGNED32, "w", "rx")]
        writes = [SdoWrite(c4.OD_DIGITAL_OUTPUTS, 1, c4.DO_SET_BRAKE, "digital outputs: set brake (clamped "
                           "until the cycle releases it)")]
        if find(od, c4.OD_DIGITAL_OUTPUTS, 2) is not None:
            uses.append(ObjectUse(c4.OD_DIGITAL_OUTPUTS, 2, "Bit mask", dt.UNSIGNED32, "w"))
            writes.insert(0, SdoWrite(c4.OD_DIGITAL_OUTPUTS, 2, c4.DO_SET_BRAKE,
                                      "digital outputs bit mask: set brake enabled"))
        return BRAKE_BY_OUTPUT, uses, writes

    def _check_drive(self, cfg: CanConfig, k: int, joint: JointConfig, read: Reader,
                     who: str) -> tuple[float, list[SdoWrite], int]:
        """Device checks: (motor rpm per velocity unit, the limit writes, the per-mille limit)."""
        raise NotImplementedError

    def _device_writes(self, cfg: CanConfig, joint: JointConfig) -> list[SdoWrite]:
        """Writes only this device needs between the interpolation period and the SYNC COB-ID."""
        return []

    def describe(self) -> str:
        """Multi-line description for `itbot params` and docs: units, limits, quirks, brake."""
        lines = [f"{self.name}: {self.title}", f"  source: {self.source}",
                 f"  rated torque 0x6076 unit: {self.rated_torque_unit[1]:g} {self.rated_torque_unit[0]}",
                 f"  torque limit: {self.limit_method}"]
        lines += [f"  quirk: {q}" for q in self.quirks]
        if self.brake_method:
            lines.append(f"  holding brake: {self.brake_method}")
        return "\n".join(lines)


def _same_width(a: int, b: int) -> bool:
    """Two integer types of one width (a bit struct read as UNSIGNED32, an enum as UNSIGNED8, ...)."""
    widths = {dt.UNSIGNED8: 8, dt.INTEGER8: 8, dt.UNSIGNED16: 16, dt.INTEGER16: 16, dt.UNSIGNED32: 32,
              dt.INTEGER32: 32}
    return a in widths and widths.get(a) == widths.get(b)


PdoPlan = dict[tuple[int, int], tuple[int, tuple[tuple[int, int, int], ...]]]
"""(communication record base 0x1400 / 0x1800, PDO number from 0) -> (COB-ID, mapped (index, sub, bits))."""


def pdo_writes(node_id: int, od: ObjectDictionary, wanted: PdoPlan) -> list[SdoWrite]:
    """The CiA 301 PDO sequence for every PDO the device has: a wanted one is invalidated (COB-ID
    bit 31), given transmission type 1 (every SYNC), its mapping cleared (sub 0 = 0), filled,
    counted and validated again; any other only invalidated, so nothing unplanned loads the bus."""
    writes = []
    for comm, predefined, kind, rtr in ((0x1400, c4.RPDO1_BASE, "RPDO", 0),
                                        (0x1800, c4.TPDO1_BASE, "TPDO", PDO_NO_RTR)):
        for n in range(N_PDOS):
            if comm + n not in od:
                continue
            name = f"{kind}{n + 1}"
            cob, entries = wanted.get((comm, n), (predefined + 0x100 * n + node_id, ()))
            writes.append(SdoWrite(comm + n, 1, cob | PDO_INVALID | rtr,
                                   f"{name} COB-ID 0x{cob:03X} invalid"))
            if not entries:
                continue
            mapping = comm + 0x200 + n
            writes.append(SdoWrite(comm + n, 2, TRANSMISSION_SYNC, f"{name} transmission type: every SYNC"))
            writes.append(SdoWrite(mapping, 0, 0, f"{name} mapping cleared"))
            for i, (index, sub, bits) in enumerate(entries, start=1):
                writes.append(SdoWrite(mapping, i, index << 16 | sub << 8 | bits,
                                       f"{name} entry {i}: 0x{index:04X}:{sub:02X} {bits} bit"))
            writes.append(SdoWrite(mapping, 0, len(entries), f"{name} mapping: {len(entries)} objects"))
            writes.append(SdoWrite(comm + n, 1, cob | rtr, f"{name} COB-ID 0x{cob:03X} valid"))
    return writes


def drive_pdos(cfg: CanConfig, joint: JointConfig, brake_output: bool = False) -> PdoPlan:
    """A CiA 402 drive's PDOs: RPDO1 = controlword + target torque, TPDO1 = statusword + position +
    torque actual (+ TPDO2 = velocity actual + mode display with velocity_tpdo; + RPDO2 = the
    digital outputs 0x60FE:01 with the set-brake bit, `brake_output`)."""
    wanted = {(0x1400, 0): (joint.rpdo_cob_id, ((c4.OD_CONTROLWORD, 0, 16), (c4.OD_TARGET_TORQUE, 0, 16))),
              (0x1800, 0): (joint.tpdo_cob_id, ((c4.OD_STATUSWORD, 0, 16), (c4.OD_POSITION_ACTUAL, 0, 32),
                                                (c4.OD_TORQUE_ACTUAL, 0, 16)))}
    if cfg.velocity_tpdo:
        wanted[(0x1800, 1)] = (joint.tpdo2_cob_id, ((c4.OD_VELOCITY_ACTUAL, 0, 32),
                                                    (c4.OD_MODES_DISPLAY, 0, 8)))
    if brake_output:
        wanted[(0x1400, 1)] = (joint.rpdo2_cob_id, ((c4.OD_DIGITAL_OUTPUTS, 1, 32),))
    return wanted


def heartbeat_writes(cfg: CanConfig) -> list[SdoWrite]:
    """The drive's heartbeat producer, and its consumer of ours (it faults by itself if we stop)."""
    consumer = (cfg.master_node_id << 16) | cfg.drive_consumer_ms if cfg.drive_consumer_ms else 0
    return [SdoWrite(c4.OD_PRODUCER_HEARTBEAT, 0, cfg.drive_heartbeat_ms,
                     f"producer heartbeat every {cfg.drive_heartbeat_ms} ms"),
            SdoWrite(c4.OD_CONSUMER_HEARTBEAT, 1, consumer,
                     f"consume node {cfg.master_node_id}'s heartbeat, {cfg.drive_consumer_ms} ms timeout"
                     if consumer else "no heartbeat consumer")]


CONSUMER_DISARM = SdoWrite(c4.OD_CONSUMER_HEARTBEAT, 1, 0, "heartbeat consumer off (close)")


class GenericCia402(DriveProfile):
    """Any CiA 402 drive with the objects of our own EDS (itbot_drive.eds): today's behaviour."""

    name = "cia402-generic"
    title = "generic CiA 402 servo drive in CST (the objects of drivers/can/itbot_drive.eds)"
    source = "CiA 301 / CiA 402; drivers/can/itbot_drive.eds (our own EDS)"
    rated_torque_unit_nm = 1e-3
    rated_torque_unit = ("mNm", 1.0)
    limit_method = "0x6072 max torque (per-mille of 0x6076), and every setpoint clamped to it"
    quirks = ("0x1006 communication cycle period written with the SYNC period (us)",
              "velocity actual 0x606C read as motor rpm")
    brake_method = ("0x60FE:01 digital outputs bit 0 \"set brake\" (CiA 402-2; 1 = applied), mapped into "
                    "RPDO2 and sent when the cycle's command changes, 0x60FE:02 bit mask = 1 where the drive "
                    "has it; only where the drive's dictionary has 0x60FE, a fitted brake is refused "
                    "otherwise; no brake feedback (the cycle times it by the parameters' delays)")

    def dictionary(self) -> ObjectDictionary:
        return load_dictionary(c4.EDS_PATH)

    def dictionary_name(self) -> str:
        return "drivers/can/itbot_drive.eds"

    def objects(self, cfg: CanConfig) -> list[ObjectUse]:
        objs = super().objects(cfg)
        objs.append(ObjectUse(c4.OD_CYCLE_PERIOD, 0, "Communication cycle period", dt.UNSIGNED32, "w"))
        if any(j.max_torque_nm is not None for j in cfg.joints):
            objs.append(ObjectUse(c4.OD_MAX_TORQUE, 0, "Max torque", dt.UNSIGNED16, "w"))
        return objs

    def _device_writes(self, cfg: CanConfig, joint: JointConfig) -> list[SdoWrite]:
        return [SdoWrite(c4.OD_CYCLE_PERIOD, 0, round(cfg.period_s * 1e6), "communication cycle period (us)")]

    def _check_drive(self, cfg: CanConfig, k: int, joint: JointConfig, read: Reader,
                     who: str) -> tuple[float, list[SdoWrite], int]:
        limit = joint.max_permille
        writes = [] if joint.max_torque_nm is None else [
            SdoWrite(c4.OD_MAX_TORQUE, 0, limit, f"max torque {limit} per-mille = {joint.max_torque_nm:g} "
                     "N m")]
        return 1.0, writes, limit


GENERIC = GenericCia402()


def available_profiles() -> tuple[str, ...]:
    return tuple(PROFILES)


def get_profile(name: str) -> DriveProfile:
    """The registered profile `name` (imports its module); ProfileError listing the names if unknown."""
    if name not in PROFILES:
        raise ProfileError(f"unknown drive profile {name!r}; valid: {', '.join(PROFILES)}")
    module, attribute = PROFILES[name]
    return getattr(importlib.import_module(module), attribute)


def profile_for(identity: Identity) -> DriveProfile | None:
    """The first registered profile that accepts this identity (None: not a CiA 402 drive)."""
    for name in PROFILES:
        profile = get_profile(name)
        if profile.matches(identity):
            return profile
    return None


def resolve(named: str | None, identity: Identity, who: str) -> DriveProfile:
    """The joint's profile, found from the identity; a profile named in the configuration must be
    that one (an EPOS4 configured as cia402-generic is refused too: the generic profile would write
    objects the EPOS4 does not have)."""
    found = profile_for(identity)
    if named is not None and (found is None or found.name != named):
        raise ProfileError(f"{who} is configured as {named} but reports {identity.describe()}"
                           + (f", which is {found.name}" if found else ", not a CiA 402 drive"))
    if found is None:
        raise ProfileError(f"{who} is not a CiA 402 drive ({identity.describe()})")
    return found


def decode_velocity_unit(value: int) -> float | None:
    """Motor rpm per unit of a CiA 402 SI unit velocity word (0x60A9: prefix, numerator
    revolution 0xB4, denominator minute 0x47); None if it is not revolutions per minute."""
    if (value >> 16) & 0xFF != 0xB4 or (value >> 8) & 0xFF != 0x47:
        return None
    prefix = (value >> 24) & 0xFF
    return math.pow(10.0, prefix - 256 if prefix > 127 else prefix)


__all__ = ["BRAKE_BY_DRIVE", "BRAKE_BY_OUTPUT", "BRAKE_NONE", "GENERIC", "PROFILES", "DeviceProfile",
           "DriveProfile", "DriveSetup", "Identity", "ObjectUse", "ProfileError", "SdoWrite",
           "available_profiles", "brake_ms", "drive_pdos", "get_profile", "heartbeat_writes", "pdo_writes",
           "profile_for", "resolve"]
