"""CAN plant configuration (`CanConfig`), its TOML file, unit conversions and the bus budget.

Everything a CiA 402 setup can get wrong before a frame is sent is checked here, at construction:
node ids and COB-IDs (unique, 11 bit, outside the CiA 301 restricted set), heartbeat times, the
0x60C2 form of the period, and whether SYNC + RPDOs + TPDOs fit in one cycle at the bit rate with
worst-case bit stuffing (`bus_budget`, formula in docs/CAN.md). Errors name the key and list the
valid keys. No I/O except reading the TOML file.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from can.interfaces import VALID_INTERFACES

from drivers.can import cia402
from model.params import DEFAULT_PARAMS, ItbotParams, read_toml

MAX_BUS_LOAD = 0.80
"""Largest worst-case (fully bit-stuffed) bus load accepted: the rest is left for SDO, EMCY, error
frames and retransmissions, so a disturbed frame still lands inside the cycle."""

MAX_BUDGET_FRACTION = 0.9
"""exchange_budget_s may use at most this share of the period: the controller step and the
telemetry need the rest of the cycle."""

MIN_RECOVERY_CYCLES = 10
"""Fewest cycles a fault recovery may be given: fault reset edges, then shutdown, switch on and
enable, each acknowledged by a TPDO."""

BITRATES = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)  # CiA 301 rates
INT16_MAX = 32767
RPDO_BYTES = 4  # controlword UNSIGNED16 + target torque INTEGER16
TPDO_BYTES = 8  # statusword UNSIGNED16 + position actual INTEGER32 + torque actual INTEGER16
TPDO2_BYTES = 5  # velocity actual INTEGER32 + modes of operation display INTEGER8 (velocity_tpdo)
HEARTBEAT_BYTES = 1


class CanConfigError(ValueError):
    """A CAN configuration that cannot work; the message names the key, the value and what fits."""


# ------------------------------------------------------------------ bus budget


def frame_bits(data_bytes: int) -> tuple[int, int]:
    """(nominal, worst-case) bits of one standard 11-bit data frame with `data_bytes` of data,
    interframe space included: 47 + 8n without stuffing; stuffing can add one bit per 4 of the
    34 + 8n bits from SOF to the CRC (after the first 5), so worst = 47 + 8n + floor((33 + 8n) / 4)."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, got {data_bytes}")
    nominal = 47 + 8 * data_bytes
    return nominal, nominal + (33 + 8 * data_bytes) // 4


@dataclass(frozen=True)
class BusBudget:
    """Bits per cycle of the cyclic frames (plus the heartbeats, averaged per cycle) and the load
    they put on the bus, nominal and with worst-case bit stuffing."""

    bitrate: int
    period_s: float
    frames: tuple[tuple[str, int], ...]  # (name, data bytes) of each frame sent once per cycle
    heartbeats_per_s: float

    @property
    def cycle_bits(self) -> tuple[int, int]:
        """(nominal, worst-case) bits of the frames one exchange puts on the wire."""
        bits = [frame_bits(n) for _, n in self.frames]
        return sum(b[0] for b in bits), sum(b[1] for b in bits)

    @property
    def heartbeat_bits(self) -> float:
        """Worst-case heartbeat bits per cycle, averaged."""
        return self.heartbeats_per_s * self.period_s * frame_bits(HEARTBEAT_BYTES)[1]

    @property
    def load(self) -> tuple[float, float]:
        """(nominal, worst-case) share of the bus used, heartbeats included."""
        capacity = self.bitrate * self.period_s
        nominal, worst = self.cycle_bits
        hb_nominal = self.heartbeats_per_s * self.period_s * frame_bits(HEARTBEAT_BYTES)[0]
        return (nominal + hb_nominal) / capacity, (worst + self.heartbeat_bits) / capacity

    @property
    def wire_time_s(self) -> float:
        """Worst-case time the frames of one exchange occupy the bus (a lower bound on its duration)."""
        return self.cycle_bits[1] / self.bitrate

    def describe(self) -> str:
        nominal, worst = self.cycle_bits
        load_n, load_w = self.load
        names = ", ".join(n for n, _ in self.frames)
        return (f"{len(self.frames)} frames per cycle ({names}): {nominal} bits nominal, {worst} bits "
                f"with worst-case bit stuffing, + {self.heartbeat_bits:.1f} bits of "
                f"heartbeats per cycle; every {self.period_s * 1e3:g} ms at {self.bitrate} bit/s that is "
                f"{100 * load_n:.1f} % nominal, {100 * load_w:.1f} % worst case")


def bus_budget(frames: Sequence[tuple[str, int]], bitrate: int, period_s: float,
               heartbeats_per_s: float = 0.0) -> BusBudget:
    """The budget of `frames` (name, data bytes) sent once per `period_s` at `bitrate`."""
    return BusBudget(bitrate, period_s, tuple(frames), heartbeats_per_s)


# ------------------------------------------------------------------ field checks


def check_number(where: str, value: Any, kind: type, lo: float, hi: float) -> Any:
    """`value` as int or float within [lo, hi], else CanConfigError naming `where`."""
    if isinstance(value, bool) or not isinstance(value, int if kind is int else (int, float)):
        raise CanConfigError(f"{where} = {value!r}: must be {'an integer' if kind is int else 'a number'}")
    if not (math.isfinite(value) and lo <= value <= hi):
        raise CanConfigError(f"{where} = {value!r}: must be in [{lo:g}, {hi:g}]")
    return kind(value)


# CiA 301 restricted CAN-IDs (not usable for PDOs): NMT/SYNC/EMCY range, TIME, SDO, NMT error control.
_RESTRICTED = ((0x000, 0x000), (0x001, 0x07F), (0x101, 0x180), (0x581, 0x5FF), (0x601, 0x67F),
               (0x6E0, 0x6FF), (0x701, 0x77F), (0x780, 0x7FF))


def check_pdo_cob_id(where: str, value: Any) -> int:
    cob = check_number(where, value, int, 0x001, 0x7FF)
    for lo, hi in _RESTRICTED:
        if lo <= cob <= hi:
            raise CanConfigError(f"{where} = 0x{cob:03X}: CiA 301 reserves 0x{lo:03X}-0x{hi:03X} "
                                 "(use 0x181-0x57F for PDOs)")
    return cob


@dataclass(frozen=True)
class JointConfig:
    """One joint's drive: CANopen node, PDO COB-IDs (None = the CiA 301 predefined ones) and the
    scaling from drive units (per-mille of rated torque, increments, motor rpm) to joint units."""

    node_id: int = 1
    rpdo_cob_id: int | None = None  # None -> 0x200 + node_id
    tpdo_cob_id: int | None = None  # None -> 0x180 + node_id
    tpdo2_cob_id: int | None = None  # None -> 0x280 + node_id (used with velocity_tpdo only)
    rated_torque_mnm: float = 118.449  # motor rated torque (mN m); the drive's 0x6076 must say the same
    increments_per_turn: int = 48  # position increments per motor turn (halls: 6 x pole pairs)
    gear_ratio: float = 100.0
    gear_efficiency: float = 0.7
    direction: int = 1  # +1: drive-positive torque/position is joint-positive
    offset_rad: float | None = None  # joint angle at position actual 0; None = half an increment (see check)
    max_torque_nm: float | None = None  # joint-side limit, set as the profile says; None leaves the drive's
    profile: str | None = None  # drive profile (drivers.can.profiles); None: found from the drive's identity
    dictionary: str | None = None  # the drive's EDS/DCF/XDD file; None: the profile's built-in table
    rpdo2_cob_id: int | None = None  # None -> 0x300 + node_id (cia402-generic: the brake output 0x60FE:01)
    brake_output: int = 1  # maxon-epos4: the digital output wired to the holding brake (0x3151:<n>)
    # The holding brake as the machine parameters describe it ([jointN] brake_torque > 0,
    # brake_release_time, brake_engage_time): copied by joint_from_params, never set in a CAN file.
    brake: bool = False
    brake_release_s: float = 0.0
    brake_engage_s: float = 0.0

    def check(self, name: str) -> JointConfig:
        """A copy with defaults resolved and every field checked; `name` is the TOML table."""
        w = f"[{name}]"
        node = check_number(f"{w} node_id", self.node_id, int, 1, 127)
        if self.direction not in (1, -1) or isinstance(self.direction, bool):
            raise CanConfigError(f"{w} direction = {self.direction!r}: must be +1 or -1")
        increments = check_number(f"{w} increments_per_turn", self.increments_per_turn, int, 1, 2**31 - 1)
        ratio = check_number(f"{w} gear_ratio", self.gear_ratio, float, 1e-3, 1e6)
        # A counter reading n means "between edge n and n + 1": the middle of that interval is the
        # unbiased angle (as the virtual and fpga plants read halls), so the default offset is half
        # an increment; homing on a real robot replaces it.
        offset = self.offset_rad
        if offset is None:
            offset = math.pi * self.direction / (increments * ratio)
        limit = self.max_torque_nm
        if limit is not None:
            limit = check_number(f"{w} max_torque_nm", limit, float, 1e-6, 1e6)
        if self.profile is not None:
            from drivers.can.profiles import PROFILES  # the registry imports this module

            if self.profile not in PROFILES:
                raise CanConfigError(f"{w} profile = {self.profile!r}: unknown drive profile; valid: "
                                     f"{', '.join(PROFILES)}")
        if self.dictionary is not None and (not isinstance(self.dictionary, str) or
                                            not Path(self.dictionary).is_file()):
            raise CanConfigError(f"{w} dictionary = {self.dictionary!r}: no such EDS/DCF/XDD file")

        def cob(key: str, base: int) -> int:
            value = getattr(self, key)
            return check_pdo_cob_id(f"{w} {key}", base + node if value is None else value)

        return replace(
            self, node_id=node, rpdo_cob_id=cob("rpdo_cob_id", cia402.RPDO1_BASE),
            tpdo_cob_id=cob("tpdo_cob_id", cia402.TPDO1_BASE),
            tpdo2_cob_id=cob("tpdo2_cob_id", cia402.TPDO2_BASE),
            rpdo2_cob_id=cob("rpdo2_cob_id", cia402.RPDO2_BASE),
            brake_output=check_number(f"{w} brake_output", self.brake_output, int, 1, 254),
            rated_torque_mnm=check_number(f"{w} rated_torque_mnm", self.rated_torque_mnm, float, 1e-3, 1e7),
            increments_per_turn=increments, gear_ratio=ratio,
            gear_efficiency=check_number(f"{w} gear_efficiency", self.gear_efficiency, float, 0.01, 1.0),
            offset_rad=check_number(f"{w} offset_rad", offset, float, -100.0, 100.0), max_torque_nm=limit)

    # ---- units: drive side (per-mille, increments, rpm) <-> joint side (N m, rad, rad/s)
    @property
    def nm_per_permille(self) -> float:
        """Joint torque (N m) of one per-mille of rated motor torque, through gear, efficiency, sign."""
        return self.direction * self.gear_ratio * self.gear_efficiency * self.rated_torque_mnm * 1e-6

    @property
    def rad_per_increment(self) -> float:
        return self.direction * 2.0 * math.pi / (self.increments_per_turn * self.gear_ratio)

    @property
    def rad_s_per_rpm(self) -> float:
        return self.direction * 2.0 * math.pi / (60.0 * self.gear_ratio)

    @property
    def max_permille(self) -> int:
        """Target torque limit (per-mille): max_torque_nm converted, or the INTEGER16 range."""
        if self.max_torque_nm is None:
            return INT16_MAX
        return min(INT16_MAX, int(self.max_torque_nm / abs(self.nm_per_permille)))

    def torque_to_permille(self, tau: float) -> int:
        """Target torque 0x6071 for a joint torque (N m), rounded and clamped at max_permille."""
        lim = self.max_permille
        return max(-lim, min(lim, round(tau / self.nm_per_permille)))

    def permille_to_torque(self, permille: int) -> float:
        return permille * self.nm_per_permille

    def increments_to_rad(self, increments: int) -> float:
        return increments * self.rad_per_increment + self.offset_rad

    def rad_to_increments(self, q: float) -> int:
        return round((q - self.offset_rad) / self.rad_per_increment)


def joint_from_params(params: ItbotParams, k: int) -> JointConfig:
    """Joint k's drive scaling from the machine parameters (node id k + 1): rated torque
    kt * nominal current, hall increments 6 x pole pairs, gear ratio, efficiency, wiring sign."""
    j = params.joints[k]
    return JointConfig(node_id=k + 1, rated_torque_mnm=j.kt * j.nominal_current * 1000.0,
                       increments_per_turn=j.halls_per_motor_rev, gear_ratio=j.gear_ratio,
                       gear_efficiency=j.gear_efficiency, direction=j.direction, brake=j.brake_torque > 0.0,
                       brake_release_s=j.brake_release_time, brake_engage_s=j.brake_engage_time)


@dataclass(frozen=True)
class CanConfig:
    """The whole CAN setup: bus, cycle, supervision limits and both joints' drives (immutable,
    validated at construction; `bus_budget()` must fit under MAX_BUS_LOAD)."""

    interface: str = "virtual"  # python-can interface: virtual, socketcan, pcan, kvaser, ...
    channel: str = "itbot-can"  # e.g. can0 (socketcan), PCAN_USBBUS1 (pcan), any name (virtual)
    bitrate: int = 1_000_000
    period_s: float = 1e-3  # SYNC period = RT period; written to 0x60C2 and 0x1006
    exchange_budget_s: float | None = None  # longest wait for the TPDOs in one exchange; None = 0.8 period
    tpdo_missing_limit: int = 3  # consecutive cycles without a joint's TPDO -> fault
    error_frame_limit: int = 3  # consecutive cycles with error frames -> fault (bus-off: at once)
    sync_cob_id: int = 0x080
    master_node_id: int = 0x7F  # our own heartbeat COB-ID is 0x700 + this
    master_heartbeat_ms: int = 50  # our heartbeat period; 0 = none
    drive_consumer_ms: int = 150  # 0x1016 on the drives: they fault without our heartbeat for this long
    drive_heartbeat_ms: int = 50  # 0x1017 on the drives; 0 = none
    heartbeat_timeout_ms: int = 150  # we fault without a drive heartbeat for this long
    velocity_tpdo: bool = False  # second TPDO per joint with velocity actual 0x606C + mode display 0x6061
    enable_timeout_s: float = 2.0  # longest CiA 402 enable sequence in open()
    recovery_timeout_s: float = 0.2  # longest fault recovery after a reset (counted in cycles)
    sdo_timeout_s: float = 0.3  # per SDO request during setup
    joints: tuple[JointConfig, JointConfig] = (JointConfig(node_id=1), JointConfig(node_id=2))

    def __post_init__(self) -> None:
        self._check_fields()
        self._check_ids()
        self._check_timing()

    def _check_fields(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)
        for name in ("interface", "channel"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise CanConfigError(f"{name} = {value!r}: must be a non-empty string")
        if self.interface not in VALID_INTERFACES:
            raise CanConfigError(f"interface = {self.interface!r}: not a python-can interface; valid: "
                                 f"{', '.join(sorted(VALID_INTERFACES))}")
        if self.bitrate not in BITRATES or isinstance(self.bitrate, bool):
            rates = ", ".join(map(str, BITRATES))
            raise CanConfigError(f"bitrate = {self.bitrate!r}: must be one of {rates}")
        put("period_s", check_number("period_s", self.period_s, float, 1e-3, 0.1))
        try:
            cia402.interpolation_period(self.period_s)
        except ValueError as exc:
            raise CanConfigError(f"period_s = {self.period_s!r}: {exc} (0x60C2)") from None
        budget = 0.8 * self.period_s if self.exchange_budget_s is None else self.exchange_budget_s
        put("exchange_budget_s", check_number("exchange_budget_s", budget, float, 1e-6, 1.0))
        for name in ("tpdo_missing_limit", "error_frame_limit"):
            put(name, check_number(name, getattr(self, name), int, 1, 10_000))
        for name in ("master_heartbeat_ms", "drive_consumer_ms", "drive_heartbeat_ms",
                     "heartbeat_timeout_ms"):
            put(name, check_number(name, getattr(self, name), int, 0, 65_535))
        put("master_node_id", check_number("master_node_id", self.master_node_id, int, 1, 127))
        put("sync_cob_id", check_number("sync_cob_id", self.sync_cob_id, int, 0x001, 0x7FF))
        if not isinstance(self.velocity_tpdo, bool):
            raise CanConfigError(f"velocity_tpdo = {self.velocity_tpdo!r}: must be true or false")
        put("enable_timeout_s", check_number("enable_timeout_s", self.enable_timeout_s, float, 0.01, 60.0))
        put("recovery_timeout_s", check_number("recovery_timeout_s", self.recovery_timeout_s, float, 0.001,
                                               60.0))
        put("sdo_timeout_s", check_number("sdo_timeout_s", self.sdo_timeout_s, float, 0.001, 10.0))
        if not isinstance(self.joints, (tuple, list)) or len(self.joints) != 2 or \
                not all(isinstance(j, JointConfig) for j in self.joints):
            raise CanConfigError("joints must be two JointConfig ([joint1] and [joint2])")
        put("joints", tuple(j.check(f"joint{k + 1}") for k, j in enumerate(self.joints)))

    def _check_ids(self) -> None:
        nodes = [j.node_id for j in self.joints]
        if nodes[0] == nodes[1]:
            raise CanConfigError(f"[joint1] and [joint2] node_id = {nodes[0]}: "
                                 "each drive needs its own node id")
        if self.master_node_id in nodes:
            raise CanConfigError(f"master_node_id = {self.master_node_id}: a drive uses this node id")
        used: dict[int, str] = {}  # every COB-ID on the bus -> its owner, to find collisions
        for cob, owner in self._cob_ids():
            if cob in used:
                raise CanConfigError(f"COB-ID 0x{cob:03X} of {owner} is already used by {used[cob]}")
            used[cob] = owner

    def _cob_ids(self) -> list[tuple[int, str]]:
        """(COB-ID, owner) of every frame this configuration puts on the bus."""
        ids = [(cia402.NMT_COB_ID, "NMT"), (self.sync_cob_id, "sync_cob_id"),
               (cia402.HEARTBEAT_BASE + self.master_node_id, "the master heartbeat")]
        for k, j in enumerate(self.joints):
            w = f"[joint{k + 1}]"
            ids += node_cob_ids(j.node_id, w)
            ids += [(j.rpdo_cob_id, f"{w} rpdo_cob_id"), (j.tpdo_cob_id, f"{w} tpdo_cob_id")]
            if self.velocity_tpdo:
                ids.append((j.tpdo2_cob_id, f"{w} tpdo2_cob_id"))
            if j.brake:
                ids.append((j.rpdo2_cob_id, f"{w} rpdo2_cob_id"))
        return ids

    def _check_timing(self) -> None:
        if self.drive_heartbeat_ms and self.heartbeat_timeout_ms <= self.drive_heartbeat_ms:
            raise CanConfigError(f"heartbeat_timeout_ms = {self.heartbeat_timeout_ms} must exceed "
                                 f"drive_heartbeat_ms = {self.drive_heartbeat_ms} (2-3x is usual)")
        if self.drive_consumer_ms and self.drive_consumer_ms <= self.master_heartbeat_ms:
            raise CanConfigError(f"drive_consumer_ms = {self.drive_consumer_ms} must exceed "
                                 f"master_heartbeat_ms = {self.master_heartbeat_ms} (2-3x is usual)")
        if self.drive_consumer_ms and not self.master_heartbeat_ms:
            raise CanConfigError("drive_consumer_ms > 0 needs master_heartbeat_ms > 0 "
                                 "(the drives would fault)")
        if self.recovery_cycles < MIN_RECOVERY_CYCLES:
            raise CanConfigError(f"recovery_timeout_s = {self.recovery_timeout_s:g} is "
                                 f"{self.recovery_cycles} cycles of period_s = {self.period_s:g}; the fault "
                                 f"reset and enable sequence needs at least {MIN_RECOVERY_CYCLES}")
        if self.drive_heartbeat_ms and self.recovery_timeout_s < 2e-3 * self.drive_heartbeat_ms:
            raise CanConfigError(f"recovery_timeout_s = {self.recovery_timeout_s:g} must be at least twice "
                                 f"drive_heartbeat_ms = {self.drive_heartbeat_ms} (a recovery waits for the "
                                 "drives' heartbeats)")
        budget = self.bus_budget()
        load_nominal, load_worst = budget.load
        if load_worst > MAX_BUS_LOAD:
            raise CanConfigError(
                f"CAN bus budget exceeded: {budget.describe()}; at most {100 * MAX_BUS_LOAD:.0f} % "
                f"is allowed. {self._fix_hint()}")
        wire = budget.wire_time_s
        if not wire < self.exchange_budget_s <= MAX_BUDGET_FRACTION * self.period_s:
            raise CanConfigError(
                f"exchange_budget_s = {self.exchange_budget_s:g}: must be longer than the "
                f"{wire * 1e3:.3f} ms the frames of one exchange take on the wire at {self.bitrate} bit/s "
                f"and at most {MAX_BUDGET_FRACTION:g} x period_s = "
                f"{MAX_BUDGET_FRACTION * self.period_s * 1e3:g} ms")

    def _fix_hint(self) -> str:
        """What would fit: the lowest CiA 301 bit rate and the shortest whole-ms period."""
        def fits(bitrate: int, period: float) -> bool:
            return replace_budget(self, bitrate, period).load[1] <= MAX_BUS_LOAD
        rates = [b for b in BITRATES if fits(b, self.period_s)]
        periods = [p * 1e-3 for p in range(1, 101) if fits(self.bitrate, p * 1e-3)]
        hints = []
        if rates:
            load = replace_budget(self, rates[0], self.period_s).load[1]
            hints.append(f"bitrate = {rates[0]} ({100 * load:.1f} %)")
        if periods:
            hints.append(f"period_s = {periods[0]:g}")
        if self.velocity_tpdo:
            hints.append("velocity_tpdo = false")
        return "Fits with " + " or ".join(hints) + "." if hints else ""

    # ---- derived
    @property
    def recovery_cycles(self) -> int:
        """recovery_timeout_s in whole cycles (rounded up): the bound of a fault recovery."""
        return math.ceil(self.recovery_timeout_s / self.period_s - 1e-9)

    def cycle_frames(self) -> list[tuple[str, int]]:
        """(name, data bytes) of the frames one exchange sends and expects, in order on the wire."""
        frames = [(f"RPDO{k + 1}", RPDO_BYTES) for k in range(2)] + [("SYNC", 0)]
        frames += [(f"TPDO{k + 1}", TPDO_BYTES) for k in range(2)]
        if self.velocity_tpdo:
            frames += [(f"TPDO{k + 1}b", TPDO2_BYTES) for k in range(2)]
        return frames

    def heartbeats_per_s(self) -> float:
        return sum(1000.0 / ms for ms in (self.master_heartbeat_ms, self.drive_heartbeat_ms,
                                          self.drive_heartbeat_ms) if ms)

    def bus_budget(self) -> BusBudget:
        return bus_budget(self.cycle_frames(), self.bitrate, self.period_s, self.heartbeats_per_s())

    def with_changes(self, **changes: Any) -> CanConfig:
        """A validated copy with top-level keys changed (unknown keys are a CanConfigError)."""
        _check_keys(changes, (*top_keys(type(self)), "joints"), type(self).__name__)
        if "period_s" in changes:
            changes.setdefault("exchange_budget_s", None)  # follows the new period unless given
        return replace(self, **changes)


def node_cob_ids(node: int, owner: str) -> list[tuple[int, str]]:
    """The COB-IDs a CANopen node always uses: EMCY, SDO both ways, heartbeat."""
    return [(base + node, f"{owner} {what}") for base, what in (
        (cia402.EMCY_BASE, "EMCY"), (cia402.SDO_TX_BASE, "SDO tx"), (cia402.SDO_RX_BASE, "SDO rx"),
        (cia402.HEARTBEAT_BASE, "heartbeat"))]


def replace_budget(config: CanConfig, bitrate: int, period_s: float) -> BusBudget:
    """The budget of `config`'s frames at another bit rate and period (no validation)."""
    return bus_budget(config.cycle_frames(), bitrate, period_s, config.heartbeats_per_s())


def top_keys(cls: type[CanConfig]) -> tuple[str, ...]:
    """The TOML top-level keys of a configuration class (its fields but the joints)."""
    return tuple(f.name for f in fields(cls) if f.name != "joints")


_FROM_PARAMS = ("brake", "brake_release_s", "brake_engage_s")  # the machine parameters' (docs/PARAMETERS.md)
_JOINT_KEYS = tuple(f.name for f in fields(JointConfig) if f.name not in _FROM_PARAMS)
_TABLES = ("joint1", "joint2")


def _check_keys(values: dict[str, Any], valid: Sequence[str], where: str) -> None:
    for key in values:
        if key not in valid:
            raise CanConfigError(f"unknown key {key!r} in {where}; valid keys: {', '.join(valid)}")


def default_can_config(params: ItbotParams | None = None, cls: type[CanConfig] = CanConfig) -> CanConfig:
    """Defaults with both joints' scaling and the period taken from the machine parameters."""
    p = params or DEFAULT_PARAMS
    return cls(period_s=p.timing.rt_dt, joints=(joint_from_params(p, 0), joint_from_params(p, 1)))


def can_config_from_dict(data: dict[str, Any], params: ItbotParams | None = None,
                         cls: type[CanConfig] = CanConfig) -> CanConfig:
    """`default_can_config(params)` with `data` applied: top-level keys and [joint1]/[joint2] tables.
    Values derived from others (COB-IDs from node_id, the offset from the scaling) follow them
    unless given."""
    p = params or DEFAULT_PARAMS
    _check_keys(data, (*top_keys(cls), *_TABLES), "the CAN configuration")
    joints = []
    for k, table in enumerate(_TABLES):
        values = data.get(table, {})
        if not isinstance(values, dict):
            raise CanConfigError(f"[{table}] must be a table of key = value")
        _check_keys(values, _JOINT_KEYS, f"[{table}]")
        joints.append(replace(joint_from_params(p, k), **values))
    return default_can_config(p, cls).with_changes(
        **{key: value for key, value in data.items() if key not in _TABLES}, joints=tuple(joints))


def load_can_config(path: str | Path | None = None, params: ItbotParams | None = None,
                    cls: type[CanConfig] = CanConfig) -> CanConfig:
    """The configuration in a TOML file (keys as in CanConfig, [joint1]/[joint2] tables as in
    JointConfig) over the defaults for `params`; None gives the defaults."""
    if path is None:
        return default_can_config(params, cls)
    data = read_toml(path, "CAN configuration", CanConfigError)
    for values, key in [*((data.get(t), "dictionary") for t in _TABLES), (data, "io_dictionary")]:
        if isinstance(values, dict) and isinstance(values.get(key), str):  # relative to the file
            values[key] = str(Path(path).parent / Path(values[key]).expanduser())
    try:
        return can_config_from_dict(data, params, cls)
    except CanConfigError as exc:
        raise CanConfigError(f"{path}: {exc}") from None


__all__ = ["BITRATES", "MAX_BUS_LOAD", "BusBudget", "CanConfig", "CanConfigError", "JointConfig",
           "bus_budget", "can_config_from_dict", "default_can_config", "frame_bits", "joint_from_params",
           "check_number", "check_pdo_cob_id", "load_can_config", "node_cob_ids", "top_keys"]
