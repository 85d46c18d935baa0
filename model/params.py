"""Every physical parameter of the iTbot in one frozen structure, with unit and source.

This is the "model" half of a MuJoCo-style model/data split: immutable numbers, validated once,
then packed into flat float64 vectors (`model.arm.pack_model`, `fpga_sim.pack_drive`) that the
compiled code reads. Nothing else in the project hard-codes a physical constant.

Sources: "paper" = the FBC + DFK iTbot paper (Tables 1-2, sections 2 and 6); "maxon" / "AMC" =
manufacturer data sheets (part and figure named in each source); "assumption" = not published, chosen by
us and documented in docs/PARAMETERS.md. Override any value from a TOML file (`load_params`).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Collection
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any


def param_field(default: Any, unit: str, source: str) -> Any:
    """A dataclass field carrying its unit and source as metadata."""
    return field(default=default, metadata={"unit": unit, "source": source})


def bounded_field(default: Any, unit: str, lo: float, hi: float, source: str, *, integer: bool = False,
                  lo_open: bool = False) -> Any:
    """A `param_field` with the range a configuration may set: [lo, hi], or (lo, hi] with `lo_open`;
    `integer` for counts (cycles, samples). `check_field` enforces it, with one message format for
    every configuration table ([safety], [therapy], [daemon], [security])."""
    return field(default=default, metadata={"unit": unit, "source": source, "lo": lo, "hi": hi,
                                            "integer": integer, "lo_open": lo_open})


def check_bounded(where: str, value: Any, lo: float, hi: float, unit: str = "", *, integer: bool = False,
                  lo_open: bool = False, bound_name: str = "") -> float | int:
    """`value` as an int (`integer`) or a float inside the range, else ValueError in one line:
    "WHERE = VALUE: must be ..." naming the unit, the range and, with `bound_name`, the setting
    that bounds it. True/False and non-numbers are refused, NaN and infinities too."""
    u = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where} = {value!r}: must be a number" + (f" ({unit})" if unit else ""))
    if not math.isfinite(value):
        raise ValueError(f"{where} = {value!r}: must be a finite number" + (f" ({unit})" if unit else ""))
    if integer and isinstance(value, float) and not value.is_integer():
        raise ValueError(f"{where} = {value!r}: must be a whole number" + (f" of {unit}" if unit else ""))
    if not ((value > lo if lo_open else value >= lo) and value <= hi):
        what = f" ({bound_name})" if bound_name else ""
        raise ValueError(f"{where} = {value!r}: must be in {'(' if lo_open else '['}{lo:g}, {hi:g}]{u}{what}")
    return int(value) if integer else float(value)


def check_field(where: str, value: Any, metadata: Any) -> float | int:
    """`check_bounded` with the range and unit a `bounded_field` declared."""
    return check_bounded(where, value, metadata["lo"], metadata["hi"], metadata["unit"],
                         integer=metadata["integer"], lo_open=metadata["lo_open"])


@dataclass(frozen=True)
class RobotParams:
    """Links, mass properties, mounting, joint ranges and workspace (joint-side quantities)."""

    m1: float = param_field(1.79, "kg", "paper Table 1")
    m2: float = param_field(0.65, "kg", "paper Table 1")
    x1: float = param_field(0.26, "m", "paper Table 1 (CoG of link 1 along x in frame {1})")
    x2: float = param_field(0.15, "m", "paper Table 1 (CoG of link 2 along x in frame {2})")
    z2: float = param_field(0.02, "m", "paper Table 1 (along the joint axis; no planar effect)")
    l1: float = param_field(0.30, "m", "assumption (l1 + l2 = 0.55 m reach, l1 > x1)")
    l2: float = param_field(0.25, "m", "assumption (l1 + l2 = 0.55 m reach)")
    I1: float = param_field(math.nan, "kg*m^2", "assumption: slender rod m1*l1^2/12 when NaN")
    I2: float = param_field(math.nan, "kg*m^2", "assumption: slender rod m2*l2^2/12 when NaN")
    g: float = param_field(9.81, "m/s^2", "standard gravity")
    payload: float = param_field(0.0, "kg", "assumption: nothing carried; a point mass at the handle (the "
                                 "end of link 2, l2 from joint 2), e.g. a hand splint or a load in a sweep")
    mounting: str = param_field("vertical", "-", "assumption (paper: mountable horizontally or vertically)")
    q1_min: float = param_field(math.radians(-85.0), "rad", "paper section 2 (joint 1 range +-85 deg)")
    q1_max: float = param_field(math.radians(85.0), "rad", "paper section 2")
    q2_min: float = param_field(math.radians(-180.0), "rad", "paper section 2 (joint 2 range +-180 deg)")
    q2_max: float = param_field(math.radians(180.0), "rad", "paper section 2")
    q1_mech_min: float = param_field(math.radians(-90.0), "rad", "assumption (hard stop 5 deg beyond "
                                     "the paper's +-85 deg; not published): the limits stay inside")
    q1_mech_max: float = param_field(math.radians(90.0), "rad", "assumption (as q1_mech_min)")
    q2_mech_min: float = param_field(math.radians(-185.0), "rad", "assumption (cable stop 5 deg beyond the "
                                     "paper's +-180 deg; not published)")
    q2_mech_max: float = param_field(math.radians(185.0), "rad", "assumption (as q2_mech_min)")
    dq1_max: float = param_field(2.5, "rad/s",
                                 "assumption (therapy speeds; 2.5 rad/s joint = 2390 rpm motor)")
    dq2_max: float = param_field(2.5, "rad/s", "assumption")
    ws_x_min: float = param_field(-0.55, "m", "paper Fig. 2 (horizontal reach +-0.55 m)")
    ws_x_max: float = param_field(0.55, "m", "paper Fig. 2")
    ws_y_min: float = param_field(0.10, "m", "paper Fig. 2 (vertical +0.10 to +0.55 m)")
    ws_y_max: float = param_field(0.55, "m", "paper Fig. 2")
    rest_x: float = param_field(0.15, "m", "assumption: the rest (home) pose's handle x, the tasks' default "
                                "start point and the patient model's rest posture")
    rest_y: float = param_field(0.25, "m", "assumption: the rest (home) pose's handle y (elbow +1); the "
                                "simulated plants start there")

    @property
    def inertia1(self) -> float:
        """Link-1 inertia about its CoG (kg*m^2), slender rod unless set explicitly."""
        return self.m1 * self.l1**2 / 12.0 if math.isnan(self.I1) else self.I1

    @property
    def inertia2(self) -> float:
        """Link-2 inertia about its CoG (kg*m^2), slender rod unless set explicitly."""
        return self.m2 * self.l2**2 / 12.0 if math.isnan(self.I2) else self.I2

    @property
    def vertical(self) -> bool:
        return self.mounting == "vertical"


@dataclass(frozen=True)
class JointDriveParams:
    """One joint's actuator chain: motor, gearbox, friction and its current limits."""

    kt: float = param_field(0.0369, "N*m/A", "maxon EC 45 flat 70 W 24 V data sheet")
    resistance: float = param_field(0.608, "ohm", "maxon EC 45 flat 70 W (terminal resistance)")
    inductance: float = param_field(0.463e-3, "H", "maxon EC 45 flat 70 W (terminal inductance)")
    rotor_inertia: float = param_field(181e-7, "kg*m^2", "maxon EC 45 flat 70 W (181 g*cm^2)")
    pole_pairs: int = param_field(8, "-", "maxon EC 45 flat")
    nominal_current: float = param_field(3.21, "A", "maxon EC 45 flat 70 W (70 W on joint 1: assumption)")
    gear_ratio: float = param_field(100.0, "-", "paper section 2 (Harmonic Drive 100:1)")
    gear_efficiency: float = param_field(0.7, "-", "assumption (Harmonic Drive typical)")
    viscous_friction: float = param_field(0.02, "N*m*s/rad", "assumption (joint side, small)")
    coulomb_friction: float = param_field(0.03, "N*m", "assumption (joint side, small)")
    current_limit_cont: float = param_field(6.0, "A", "AMC ZB12A8 continuous current")
    current_limit_peak: float = param_field(12.0, "A", "AMC ZB12A8 peak current")
    direction: int = param_field(1, "-", "wiring sign: +1 or -1 (assumption +1)")
    brake_torque: float = param_field(0.35, "N*m", "assumption: spring-applied holding brake on the motor "
                                      "shaft, static holding torque (MOONS M-series 50-100 W servo brake "
                                      "0.35 N m; the paper names no brake); 0 = no brake fitted")
    brake_slip_ratio: float = param_field(0.8, "-", "assumption: kinetic (slipping) / static torque of "
                                          "the brake lining")
    brake_release_time: float = param_field(0.025, "s", "MOONS M-series servo brake: release < 25 ms "
                                            "(assumption for the iTbot)")
    brake_engage_time: float = param_field(0.025, "s", "MOONS M-series servo brake: engage < 25 ms "
                                           "(assumption for the iTbot)")

    @property
    def halls_per_motor_rev(self) -> int:
        """6 hall states per electrical turn times the pole pairs (48 for the EC 45 flat)."""
        return 6 * self.pole_pairs

    @property
    def counts_per_joint_rev(self) -> float:
        return self.halls_per_motor_rev * self.gear_ratio

    @property
    def rad_per_count(self) -> float:
        """Joint angle per hall count (1.309 mrad for 48 x 100)."""
        return 2.0 * math.pi / self.counts_per_joint_rev

    @property
    def reflected_inertia(self) -> float:
        """Rotor inertia seen at the joint, N^2 * J_rotor (kg*m^2)."""
        return self.gear_ratio**2 * self.rotor_inertia

    @property
    def brake_holding_torque(self) -> float:
        """Static holding torque of the brake at the joint, brake_torque * N (N*m); the gearbox
        multiplies a motor-side brake like the motor's own torque."""
        return self.brake_torque * self.gear_ratio

    @property
    def torque_per_amp(self) -> float:
        """Joint torque per motor ampere through gearbox and efficiency (N*m/A)."""
        return self.kt * self.gear_ratio * self.gear_efficiency


JOINT2_DEFAULTS = dict(
    kt=0.051,  # derived from maxon 339281 data, see _JOINT2_SOURCES
    resistance=4.8,
    inductance=2.0e-3,
    rotor_inertia=92.5e-7,
    nominal_current=1.01,
    current_limit_cont=1.01,
    current_limit_peak=4.97,
    brake_torque=0.1,
)
_JOINT2_SOURCES = {
    "kt": "derived from maxon EC 45 flat 30 W 24 V (339281)",
    "resistance": "derived from maxon 339281",
    "inductance": "assumption (not verified)",
    "rotor_inertia": "assumption (92.5 g*cm^2, unverified)",
    "nominal_current": "maxon 339281",
    "current_limit_cont": "motor nominal current (protects the 30 W motor; amplifier allows 6 A)",
    "current_limit_peak": "motor stall current 4.97 A (amplifier allows 12 A)",
    "brake_torque": "assumption: a smaller holding brake for the 30 W joint-2 motor (10 N m at the joint, "
                    "about twice its worst gravity and patient load); 0 = no brake fitted",
}


@dataclass(frozen=True)
class AmplifierParams:
    """The ZB12A8 amplifier and the FPGA current loop that commands it."""

    bus_voltage: float = param_field(24.0, "V",
                                     "assumption: a 24 V supply, inside the AMC ZB12A8 data sheet's 20-80 V")
    peak_time: float = param_field(2.0, "s", "AMC ZB12A8 (peak current for 2 s, then fold back)")
    current_loop_bandwidth: float = param_field(500.0, "Hz",
                                                "assumption (PI designed by pole-zero cancellation)")
    current_noise: float = param_field(0.0, "A", "assumption: std of measured-current noise (0 = exact)")
    reference_gain: float = param_field(
        1.2, "A/V", "assumption: current-mode gain, +-10 V reference = +-12 A (the ZB12A8's peak current); "
                    "set on the amplifier, measure it (can-zb12 plant)")
    current_monitor_gain: float = param_field(
        1.2, "A/V", "assumption: motor current per volt of the ZB12A8's current monitor output (can-zb12)")


@dataclass(frozen=True)
class TimingParams:
    """Loop periods of the FPGA and RT tiers."""

    fpga_dt: float = param_field(50e-6, "s", "paper section 6 (FPGA current loop every 50 us)")
    rt_dt: float = param_field(1e-3, "s", "paper (RT loop 1 kHz)")
    fpga_clock: float = param_field(40e6, "Hz", "NI CompactRIO FPGA top-level clock (40 MHz default): "
                                    "the resolution of the hall-edge timestamps")

    @property
    def substeps(self) -> int:
        """FPGA substeps per RT period (20)."""
        return int(round(self.rt_dt / self.fpga_dt))


@dataclass(frozen=True)
class ItbotParams:
    """The whole machine. Immutable; derive variants with `dataclasses.replace` or a TOML file."""

    robot: RobotParams = field(default_factory=RobotParams)
    joint1: JointDriveParams = field(default_factory=JointDriveParams)
    joint2: JointDriveParams = field(default_factory=lambda: JointDriveParams(**JOINT2_DEFAULTS))
    amplifier: AmplifierParams = field(default_factory=AmplifierParams)
    timing: TimingParams = field(default_factory=TimingParams)

    @property
    def joints(self) -> tuple[JointDriveParams, JointDriveParams]:
        return (self.joint1, self.joint2)

    def __post_init__(self) -> None:
        validate_params(self)


class ParamError(ValueError):
    """A parameter set or parameter file that cannot describe a real machine."""


_SECTIONS = ("robot", "joint1", "joint2", "amplifier", "timing")
_NONNEGATIVE = {"viscous_friction", "coulomb_friction", "current_noise", "z2", "payload", "brake_torque",
                "brake_release_time", "brake_engage_time"}
_ANY_SIGN = {"q1_min", "q1_max", "q2_min", "q2_max", "ws_x_min", "ws_x_max", "ws_y_min", "ws_y_max",
             "rest_x", "rest_y", "q1_mech_min", "q1_mech_max", "q2_mech_min", "q2_mech_max"}

# ------------------------------------------------------------------ physical bounds of a configuration
# The hardware's ratings are not parameters a file can raise: a larger limit than the hardware's would
# only switch a check off. Each bound names its source in the refusal.
AMPLIFIER_PEAK_CURRENT = 12.0  # A: AMC ZB12A8 data sheet, peak current (2 s)
AMPLIFIER_CONTINUOUS_CURRENT = 6.0  # A: AMC ZB12A8 data sheet, continuous current
AMPLIFIER_SUPPLY = (20.0, 80.0)  # V: AMC ZB12A8 data sheet, DC supply range
MECHANICAL_TURN = 2.0 * math.pi  # rad: a cabled joint's stop lies within one turn each way (assumption)
RT_DT_MAX = 10e-3  # s: see _check_timing (the shortest period is the daemon's: rtd.config)
GRAVITY_RANGE = (9.77, 9.84)  # m/s^2: Earth's surface, 9.780 (equator) to 9.832 (poles) in WGS 84 normal
# gravity, about 0.003 less per km of altitude; the model is for a machine on Earth


def validate_params(p: ItbotParams) -> None:
    """Raise ParamError naming the section, field and value of the first impossible entry."""
    for section in _SECTIONS:
        obj = getattr(p, section)
        for f in fields(obj):
            value = getattr(obj, f.name)
            where = f"[{section}] {f.name} = {value!r}"
            if f.name == "mounting":
                if value not in ("vertical", "horizontal"):
                    raise ParamError(f"{where}: must be 'vertical' or 'horizontal'")
                continue
            if f.name == "direction":
                if value not in (1, -1):
                    raise ParamError(f"{where}: must be +1 or -1")
                continue
            if f.name in ("I1", "I2") and isinstance(value, float) and math.isnan(value):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParamError(f"{where}: must be a number")
            if not math.isfinite(value):
                raise ParamError(f"{where}: must be finite")
            if f.name in _ANY_SIGN:
                continue
            if f.name in _NONNEGATIVE:
                if value < 0:
                    raise ParamError(f"{where}: must be >= 0")
            elif value <= 0:
                raise ParamError(f"{where}: must be > 0")
    r = p.robot
    if not (r.q1_min < r.q1_max and r.q2_min < r.q2_max):
        raise ParamError("[robot] joint limits: each q_min must be below its q_max")
    if not (r.ws_x_min < r.ws_x_max and r.ws_y_min < r.ws_y_max):
        raise ParamError("[robot] workspace: each minimum must be below its maximum")
    if not (r.ws_x_min <= r.rest_x <= r.ws_x_max and r.ws_y_min <= r.rest_y <= r.ws_y_max):
        raise ParamError(f"[robot] rest pose ({r.rest_x}, {r.rest_y}) m: must lie inside the workspace box")
    if not abs(r.l1 - r.l2) < math.hypot(r.rest_x, r.rest_y) < r.l1 + r.l2:
        raise ParamError(f"[robot] rest pose ({r.rest_x}, {r.rest_y}) m: out of the links' reach "
                         f"({abs(r.l1 - r.l2):.3f} .. {r.l1 + r.l2:.3f} m from the base, exclusive)")
    for name in ("joint1", "joint2"):
        j = getattr(p, name)
        if not 0.0 < j.brake_slip_ratio <= 1.0:
            raise ParamError(f"[{name}] brake_slip_ratio = {j.brake_slip_ratio}: must be in (0, 1]")
        if j.brake_release_time > 1.0 or j.brake_engage_time > 1.0:
            raise ParamError(f"[{name}] brake release / engage time: must be at most 1 s")
        if j.gear_efficiency > 1.0:
            raise ParamError(f"[{name}] gear_efficiency = {j.gear_efficiency}: must be <= 1")
        if j.current_limit_peak < j.current_limit_cont:
            raise ParamError(f"[{name}] current_limit_peak must be >= current_limit_cont")
    ratio = p.timing.rt_dt / p.timing.fpga_dt
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ParamError(f"[timing] rt_dt / fpga_dt = {ratio}: must be a whole number >= 1")
    _check_physical_bounds(p)


def no_load_speed(p: ItbotParams, joint: JointDriveParams) -> float:
    """Joint speed (rad/s) at which the motor's back-EMF equals the bus voltage, V / (N ke) with
    ke = kt in SI units: the fastest the drive can move the joint itself."""
    return p.amplifier.bus_voltage / (joint.gear_ratio * joint.kt)


def _refuse(section: str, name: str, value: float, bound: str) -> ParamError:
    return ParamError(f"[{section}] {name} = {value!r}: {bound}")


def _check_physical_bounds(p: ItbotParams) -> None:
    """Bounds from the machine, not from the float range (issue 14: q limits of +-100 rad, 1e6 rad/s,
    1e9 A, a 10 s period and g = 1e6 were accepted): the first value out of them, with the bound and
    where it comes from."""
    r, amp = p.robot, p.amplifier
    lo_v, hi_v = AMPLIFIER_SUPPLY
    if not lo_v <= amp.bus_voltage <= hi_v:
        raise _refuse("amplifier", "bus_voltage", amp.bus_voltage, f"outside the AMC ZB12A8 supply range "
                      f"{lo_v:g}..{hi_v:g} V (data sheet)")
    for k, joint in ((1, p.joint1), (2, p.joint2)):
        mech_lo, mech_hi = getattr(r, f"q{k}_mech_min"), getattr(r, f"q{k}_mech_max")
        for name, value in ((f"q{k}_mech_min", mech_lo), (f"q{k}_mech_max", mech_hi)):
            if abs(value) > MECHANICAL_TURN:
                raise _refuse("robot", name, value, f"beyond one turn ({MECHANICAL_TURN:.4f} rad), which "
                              "no stop of a cabled joint allows (assumption)")
        if not mech_lo < mech_hi:
            raise ParamError(f"[robot] q{k}_mech_min must be below q{k}_mech_max")
        q_lo, q_hi = getattr(r, f"q{k}_min"), getattr(r, f"q{k}_max")
        stop = "assumption: a stop 5 deg beyond the paper's range"
        if q_lo < mech_lo:
            raise _refuse("robot", f"q{k}_min", q_lo, f"beyond the mechanical range: at least {mech_lo:+.4f} "
                          f"rad ([robot] q{k}_mech_min, {stop})")
        if q_hi > mech_hi:
            raise _refuse("robot", f"q{k}_max", q_hi, f"beyond the mechanical range: at most {mech_hi:+.4f} "
                          f"rad ([robot] q{k}_mech_max, {stop})")
        speed = no_load_speed(p, joint)
        dq_max = getattr(r, f"dq{k}_max")
        if dq_max > speed:
            raise _refuse("robot", f"dq{k}_max", dq_max, f"above the drive's no-load speed {speed:.3f} "
                          f"rad/s = bus_voltage / (gear_ratio kt) = {amp.bus_voltage:g} V / "
                          f"({joint.gear_ratio:g} x {joint.kt:g} V s/rad) ([amplifier], [joint{k}]; the "
                          "motor cannot go faster)")
        for name, rating, what in (("current_limit_peak", AMPLIFIER_PEAK_CURRENT, "peak"),
                                   ("current_limit_cont", AMPLIFIER_CONTINUOUS_CURRENT, "continuous")):
            value = getattr(joint, name)
            if value > rating:
                raise _refuse(f"joint{k}", name, value, f"above the amplifier's {what} current {rating:g} "
                              "A (AMC ZB12A8 data sheet)")
    _check_timing(p.timing.rt_dt)
    lo_g, hi_g = GRAVITY_RANGE
    if not lo_g <= r.g <= hi_g:
        raise _refuse("robot", "g", r.g, f"outside {lo_g:g}..{hi_g:g} m/s^2: Earth's surface gravity (WGS 84 "
                      "normal gravity 9.780 at the equator to 9.832 at the poles, less at altitude)")


def _check_timing(rt_dt: float) -> None:
    """The longest RT period the kernels support, 10 ms: there the shipped gains still satisfy the
    sampled loop's bounds (kd rt_dt <= 1, sqrt(kp) rt_dt <= 0.1: `ControllerConfig.check_period`,
    applied to every configured and every commanded gain) and the cycle-counted limits (20 cycles of
    silence, of missed deadlines) stay inside the 0.5 s deadman. The shortest is one FPGA substep for
    the emulation (above), 0.25 ms for the daemon (`rtd.config.MIN_DAEMON_PERIOD`)."""
    if rt_dt > RT_DT_MAX:
        raise _refuse("timing", "rt_dt", rt_dt, f"above {RT_DT_MAX:g} s, the longest period the RT kernels "
                      "support (the sampled controller's stability bounds; docs/PARAMETERS.md)")


def check_table(section: str, values: Any, valid: Collection[str], error: type[Exception]) -> None:
    """Raise `error` unless `values` is a TOML table whose keys are all in `valid`: the one wording of
    this check for every configuration section (parameters, daemon), so a typo reads the same
    everywhere."""
    if not isinstance(values, dict):
        raise error(f"[{section}] must be a table of key = value")
    for key in values:
        if key not in valid:
            raise error(f"unknown key [{section}] {key}; valid: {', '.join(sorted(valid))}")


def read_toml(path: str | Path, what: str, error: type[Exception]) -> dict[str, Any]:
    """The TOML document at `path`; an unreadable or malformed file raises `error` naming `what` and
    the file, as every configuration loader (parameters, daemon, CAN) reports it."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{what} {path} is not valid TOML: {exc}") from None


def with_overrides(base: ItbotParams, overrides: dict[str, dict[str, Any]]) -> ItbotParams:
    """Return `base` with `{section: {field: value}}` applied; unknown names are a ParamError."""
    sections = {}
    for section, values in overrides.items():
        if section not in _SECTIONS:
            raise ParamError(f"unknown section [{section}]; valid: {', '.join(_SECTIONS)}")
        obj = getattr(base, section)
        valid = {f.name: f for f in fields(obj)}
        check_table(section, values, valid, ParamError)
        for key, value in values.items():
            default = valid[key].default
            if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
                values = {**values, key: float(value)}
        sections[section] = replace(obj, **values)
    return replace(base, **sections)


def load_params(path: str | Path | None = None, base: ItbotParams | None = None) -> ItbotParams:
    """Parameters from a TOML file of overrides (sections as in `ItbotParams`), or the defaults."""
    base = base or ItbotParams()
    if path is None:
        return base
    data = read_toml(path, "parameter file", ParamError)
    try:
        return with_overrides(base, data)
    except TypeError as exc:
        raise ParamError(f"parameter file {path}: {exc}") from None


def describe_params(p: ItbotParams | None = None) -> list[tuple[str, str, Any, str, str]]:
    """Rows (section, name, value, unit, source) for documentation and `itbot params`."""
    p = p or ItbotParams()
    rows = []
    for section in _SECTIONS:
        rows += describe_fields(section, getattr(p, section),
                                _JOINT2_SOURCES if section == "joint2" else None)
    return rows


def describe_fields(section: str, obj: Any, sources: dict[str, str] | None = None
                    ) -> list[tuple[str, str, Any, str, str]]:
    """Rows (section, name, value, unit, source) of any dataclass built with `param_field` (the
    patient model, the effort estimate), `sources` replacing some fields' sources."""
    return [(section, f.name, getattr(obj, f.name), f.metadata.get("unit", ""),
             (sources or {}).get(f.name, f.metadata.get("source", ""))) for f in fields(obj)]


DEFAULT_PARAMS = ItbotParams()
