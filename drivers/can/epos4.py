"""`maxon-epos4`: maxon EPOS4 positioning controllers in cyclic synchronous torque mode.

Every fact here comes from maxon's own object dictionaries (XDD), read in the public copies of
repository eltra-ch/eltra-sdk, folder samples/Maxon/Epos4/EposMasterConsole/xdd/:
EPOS4_0150h_6150h_0000h_0000h.xdd (EPOS4 Module 50/5, firmware 0x0150) and
EPOS4_0160h_6750h_FF00h_00D0h.xdd (EPOS4 IDX56, firmware 0x0160); the file names give firmware,
hardware version, application number and version. Restated in our words, never copied; the table
with each fact's source is in docs/CAN.md ("maxon EPOS4").
"""

from __future__ import annotations

import math

from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

from drivers.can import cia402 as c4
from drivers.can.config import INT16_MAX, CanConfig, JointConfig
from drivers.can.profiles import (
    BRAKE_BY_DRIVE,
    N_PDOS,
    DriveProfile,
    Identity,
    ObjectUse,
    ProfileError,
    Reader,
    SdoWrite,
    brake_ms,
    decode_velocity_unit,
)

VENDOR_MAXON = 0x000000FB  # 0x1018:01 in every EPOS4 XDD
# Hardware versions of the published EPOS4 XDD files; 0x1018:02 = hardware version << 16 | application
# number (0x61500000 for the Module 50/5, 0x6750FF00 for the IDX56).
EPOS4_HARDWARE = (0x6050, 0x6150, 0x6350, 0x6450, 0x6551, 0x6552, 0x6750)
OD_AXIS_CONFIGURATION = 0x3000  # sub 5: main sensor resolution, UNSIGNED32 ro, increments per turn
OD_MOTOR_DATA = 0x3001  # 1 nominal current, 2 output current limit (UNSIGNED32 rw, mA), 5 torque constant
OD_SI_UNIT_VELOCITY = 0x60A9  # UNSIGNED32, default 0x00B44700 = rpm (prefix byte scales by 10^prefix)
MOTOR_NOMINAL_CURRENT, MOTOR_CURRENT_LIMIT, MOTOR_TORQUE_CONSTANT = 1, 2, 5
TORQUE_CONSTANT_UNIT = 1e-6  # N m/A of one unit of 0x3001:05 (XDD: 0.001 mNm/A)
CURRENT_UNIT = 1e-3  # A of one unit of 0x3001:01/02 (XDD: mA)
CURRENT_LIMIT_MAX_MA = 15000  # 0x3001:02 range, Module 50/5 fw 0x0150 (IDX56 fw 0x0160: 0..24000)
MAPPING_ENTRIES = 12  # 0x1600-0x1603 / 0x1A00-0x1A03 sub 0: 0..12
OD_DIGITAL_OUTPUT_CONFIG = 0x3151  # sub n: function of digital output n (UNSIGNED8 enum), rw
DIGITAL_OUTPUT_HOLDING_BRAKE = 24  # XDD enum DOF_HOLDING_BRAKE: the drive's state machine switches it
DIGITAL_OUTPUTS = 3  # 0x3151:01-03 (Module 50/5, fw 0x0150)
OD_HOLDING_BRAKE = 0x3158  # 1 rise time, 2 fall time: UNSIGNED16 rw, ms, 0..5000 (XDD; default 10)
BRAKE_RISE_TIME, BRAKE_FALL_TIME = 1, 2
BRAKE_TIME_MAX_MS = 5000


class Epos4(DriveProfile):
    """maxon EPOS4 (module doc): torque per-mille of 0x6076 in µN m, limits through motor data 0x3001."""

    name = "maxon-epos4"
    title = "maxon EPOS4 positioning controller (CiA 402 CST), firmware 0x0150-0x0160"
    source = ("maxon EPOS4 XDD (eltra-ch/eltra-sdk samples/Maxon/Epos4/EposMasterConsole/xdd/, "
              "EPOS4 Module 50/5 fw 0x0150 and EPOS4 IDX56 fw 0x0160)")
    rated_torque_unit_nm = 1e-6  # XDD unit of 0x6076: mNm x 0.001
    rated_torque_unit = ("mNm", 0.001)
    limit_method = ("0x3001:02 output current limit (mA) = max_torque_nm / (0x3001:05 torque constant x "
                    "gear ratio x efficiency); the target torque range is then +-1000 x 0x3001:02 / "
                    "0x3001:01, and every setpoint is clamped to it (EPOS4 has no 0x6072)")
    quirks = ("no 0x1006: the master produces SYNC; the period goes to 0x60C2 only (0x60C2:01 0..100)",
              "0x1005 SYNC COB-ID accepts 0x080 only",
              "0x6076 motor rated torque in 0.001 mN m; 0x3001:05 torque constant in 0.001 mN m/A",
              "0x605A quick stop option code: 6 only (fw 0x0150), i.e. stay in QUICK STOP ACTIVE; the "
              "master leaves it through disable voltage",
              "0x6060 / 0x6061 default 1 (profile position) until the master writes 10",
              "velocity 0x606C in the unit of 0x60A9 (default 0x00B44700: rpm)",
              "PDO mapping 0x1600-0x1603 / 0x1A00-0x1A03 writable in pre-operational only, 0..12 entries; "
              "RPDO records have sub-indices 1-2, TPDO records 1-3 (no event timer)",
              "main sensor resolution 0x3000:05 (increments per turn) must equal increments_per_turn")
    brake_method = ("the drive's own: digital output [jointN] brake_output configured as holding brake "
                    "(0x3151:0n = 24), rise time 0x3158:01 = brake_release_time, fall time 0x3158:02 = "
                    "brake_engage_time (ms, rounded up); the master commands enable operation to release "
                    "(the drive opens the brake and waits the rise time) and disable operation to engage "
                    "(the drive closes it and waits the fall time before it disables the power stage), so "
                    "the drive is SWITCHED ON while the brake holds; released is reported once the drive "
                    "says operation enabled and the rise time has passed, engaged once it has left it and "
                    "the fall time has passed (XDD fw 0x0150: 0x3151 function 24 = holding brake, 0x3158 "
                    "UNSIGNED16 ms 0..5000)")

    # What the device accepts, for the built-in table (the vendor's XDD states it too), so that a value
    # out of range is refused before the first write: 0x1005, 0x60C2:01, the output current limit (the
    # Module 50/5's 0..15000 mA, the smallest of the published files: an IDX56 allows 24000, name its
    # XDD as the joint's dictionary to use that) and the brake times.
    ranges = {(c4.OD_SYNC_COB_ID, 0): (0x80, 0x80), (c4.OD_INTERPOLATION_PERIOD, 1): (0, 100),
              (OD_MOTOR_DATA, MOTOR_CURRENT_LIMIT): (0, CURRENT_LIMIT_MAX_MA),
              (OD_HOLDING_BRAKE, BRAKE_RISE_TIME): (0, BRAKE_TIME_MAX_MS),
              (OD_HOLDING_BRAKE, BRAKE_FALL_TIME): (0, BRAKE_TIME_MAX_MS)}

    def matches(self, identity: Identity) -> bool:
        return (super().matches(identity) and identity.vendor_id == VENDOR_MAXON
                and identity.product_code >> 16 in EPOS4_HARDWARE)

    def objects(self, cfg: CanConfig) -> list[ObjectUse]:
        limit = "rw" if any(j.max_torque_nm is not None for j in cfg.joints) else "r"
        return super().objects(cfg) + [
            ObjectUse(OD_AXIS_CONFIGURATION, 5, "Main sensor resolution", dt.UNSIGNED32, "r"),
            ObjectUse(OD_MOTOR_DATA, MOTOR_NOMINAL_CURRENT, "Nominal current", dt.UNSIGNED32, "r",
                      unit=("mA", 1.0)),
            ObjectUse(OD_MOTOR_DATA, MOTOR_CURRENT_LIMIT, "Output current limit", dt.UNSIGNED32, limit,
                      unit=("mA", 1.0)),
            ObjectUse(OD_MOTOR_DATA, MOTOR_TORQUE_CONSTANT, "Torque constant", dt.UNSIGNED32, "r",
                      unit=("mNm/A", 0.001)),
            ObjectUse(OD_SI_UNIT_VELOCITY, 0, "SI unit velocity", dt.UNSIGNED32, "r")]

    @staticmethod
    def _brake_uses(output: int) -> list[ObjectUse]:
        return [ObjectUse(OD_DIGITAL_OUTPUT_CONFIG, output, f"Digital output {output} configuration",
                          dt.UNSIGNED8, "w"),
                ObjectUse(OD_HOLDING_BRAKE, BRAKE_RISE_TIME, "Holding brake rise time", dt.UNSIGNED16, "w",
                          unit=("ms", 1.0)),
                ObjectUse(OD_HOLDING_BRAKE, BRAKE_FALL_TIME, "Holding brake fall time", dt.UNSIGNED16, "w",
                          unit=("ms", 1.0))]

    def brake_plan(self, joint: JointConfig, od: ObjectDictionary, who: str,
                   source: str) -> tuple[str, list[ObjectUse], list[SdoWrite]]:
        """EPOS4 sequences the brake itself (`brake_method`): the output's function and both delays."""
        n = joint.brake_output
        rise, fall = brake_ms(joint.brake_release_s), brake_ms(joint.brake_engage_s)
        return BRAKE_BY_DRIVE, self._brake_uses(n), [
            SdoWrite(OD_DIGITAL_OUTPUT_CONFIG, n, DIGITAL_OUTPUT_HOLDING_BRAKE,
                     f"digital output {n}: holding brake (the drive switches it)"),
            SdoWrite(OD_HOLDING_BRAKE, BRAKE_RISE_TIME, rise, f"holding brake rise time {rise} ms"),
            SdoWrite(OD_HOLDING_BRAKE, BRAKE_FALL_TIME, fall, f"holding brake fall time {fall} ms")]

    def dictionary(self) -> ObjectDictionary:
        """The objects of `objects()` for every configuration, with the EPOS4 PDO records and the
        holding-brake objects of every digital output."""
        od = ObjectDictionary()
        everything = CanConfig(velocity_tpdo=True, joints=(JointConfig(node_id=1, max_torque_nm=1.0),
                                                           JointConfig(node_id=2)))
        brake = {(u.index, u.sub): u for n in range(1, DIGITAL_OUTPUTS + 1) for u in self._brake_uses(n)}
        for use in self.objects(everything) + list(brake.values()):
            var = ODVariable(use.name, use.index, use.sub)
            var.data_type = use.data_type
            var.access_type = "rw" if "w" in use.access else "ro"
            var.pdo_direction = use.pdo
            var.pdo_mappable = bool(use.pdo)
            var.write_restriction = None
            if use.unit:
                var.unit, var.factor = use.unit
            var.min, var.max = self.ranges.get((use.index, use.sub), (None, None))
            _add(od, var)
        for comm, mapping, subs in ((0x1400, 0x1600, 2), (0x1800, 0x1A00, 3)):
            for n in range(N_PDOS):
                for sub, name, code in ((1, "COB-ID", dt.UNSIGNED32), (2, "Transmission type", dt.UNSIGNED8),
                                        (3, "Inhibit time", dt.UNSIGNED16))[:subs]:
                    _add(od, _rw(comm + n, sub, name, code))
                for sub in range(MAPPING_ENTRIES + 1):
                    _add(od, _rw(mapping + n, sub, "Number of mapped objects" if sub == 0 else f"Entry {sub}",
                                 dt.UNSIGNED8 if sub == 0 else dt.UNSIGNED32, "PreOP"))
        return od

    def _check_drive(self, cfg: CanConfig, k: int, joint: JointConfig, read: Reader,
                     who: str) -> tuple[float, list[SdoWrite], int]:
        resolution = read(OD_AXIS_CONFIGURATION, 5)
        if resolution != joint.increments_per_turn:
            raise ProfileError(f"{who} main sensor resolution 0x3000:05 = {resolution} increments per turn "
                               f"but [joint{k + 1}] increments_per_turn = {joint.increments_per_turn}: "
                               "positions would be scaled wrong")
        nominal = read(OD_MOTOR_DATA, MOTOR_NOMINAL_CURRENT)
        limit = read(OD_MOTOR_DATA, MOTOR_CURRENT_LIMIT)
        kt_units = read(OD_MOTOR_DATA, MOTOR_TORQUE_CONSTANT)
        if not nominal or not kt_units:
            raise ProfileError(f"{who} motor data not commissioned (0x3001:01 nominal current = {nominal} "
                               f"mA, 0x3001:05 torque constant = {kt_units} x 0.001 mN m/A): set them with "
                               "EPOS Studio")
        unit = read(OD_SI_UNIT_VELOCITY, 0)
        rpm_per_unit = decode_velocity_unit(unit)
        if rpm_per_unit is None:
            raise ProfileError(f"{who} SI unit velocity 0x60A9 = 0x{unit:08X} is not revolutions per minute "
                               "(0x..B447..): set it to 0x00B44700 (rpm)")
        writes = []
        if joint.max_torque_nm is not None:
            joint_nm_per_amp = kt_units * TORQUE_CONSTANT_UNIT * joint.gear_ratio * joint.gear_efficiency
            limit = math.floor(joint.max_torque_nm / joint_nm_per_amp / CURRENT_UNIT)
            if limit < 1:
                raise ProfileError(f"{who} max_torque_nm = {joint.max_torque_nm:g} is less than 1 mA of "
                                   "motor current")
            writes.append(SdoWrite(OD_MOTOR_DATA, MOTOR_CURRENT_LIMIT, limit,
                                   f"output current limit {limit} mA = {joint.max_torque_nm:g} N m at the "
                                   "joint"))
        drive_range = 1000 * limit // nominal  # 0x6071 range in the XDD: +-1000 x 0x3001:02 / 0x3001:01
        return rpm_per_unit, writes, min(joint.max_permille, drive_range, INT16_MAX)


def _rw(index: int, sub: int, name: str, code: int, restriction: str | None = None) -> ODVariable:
    var = ODVariable(name, index, sub)
    var.data_type = code
    var.access_type = "rw"
    var.pdo_direction = ""
    var.write_restriction = restriction
    return var


def _add(od: ObjectDictionary, var: ODVariable) -> None:
    """Put `var` into `od`, inside a record unless it is a plain sub-index-0 object."""
    index = var.index
    if var.subindex == 0 and index not in od and index not in _RECORDS:
        od.add_object(var)
        return
    if index not in od:
        od.add_object(ODRecord(f"0x{index:04X}", index))
    od[index].add_member(var)


_RECORDS = {c4.OD_IDENTITY, c4.OD_CONSUMER_HEARTBEAT, c4.OD_INTERPOLATION_PERIOD, OD_AXIS_CONFIGURATION,
            OD_MOTOR_DATA, OD_DIGITAL_OUTPUT_CONFIG, OD_HOLDING_BRAKE,
            *range(0x1400, 0x1404), *range(0x1600, 0x1604), *range(0x1800, 0x1804),
            *range(0x1A00, 0x1A04)}

EPOS4 = Epos4()
