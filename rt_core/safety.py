"""Safety limits of the RT daemon and the fault codes its compiled cycle latches.

`SafetyConfig` is frozen and validated (units in the field metadata, defaults documented in
docs/STATE_MACHINE.md). `pack_limits` turns it, with the machine parameters, into the flat vector L
(layout `L_*`) that `rt_core.cycle.rt_cycle` reads; the cycle stores faults as integer codes
(`F_*`) with a joint and a value, and `fault_message` turns those into the text status shows,
e.g. "FOLLOWING_ERROR: joint 2 error 0.0712 rad exceeds 0.0500 rad".

The cycle evaluates its checks root causes first (a dead plant also makes the estimate drift, a
drifting estimate also makes a following error): when several checks trip in the same cycle, the first
one is the fault that is kept. The codes follow that order, except SENSOR_STUCK and SPEED_MISMATCH,
added later with the next free codes so that existing codes keep their meaning: they are evaluated
right after DEADLINE_MISSED (a stuck sensor also makes a following error); and WATCHDOG, the last
code, evaluated first of all: after a stall every other reading is stale, so the stall is the root.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from model.jit import njit, njit_inline
from model.params import ItbotParams, bounded_field, check_field
from rt_core.control import O_DHAT, O_DQHAT, O_INNOV, O_QHAT, O_SAT, O_TAU_RAW
from rt_core.plant import (
    BRAKE_ENGAGED,
    BRAKE_RELEASED,
    EFFORT_CURRENT,
    FAULT_BRAKE,
    SENS_BRAKE1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_FRESH,
    SENS_IMEAN1,
    SENS_Q1,
    SENS_STATUS1,
    SENS_VOLT1,
    STATUS_FAULT,
)
from rt_core.state import (
    BRAKE_ENGAGING,
    BRAKE_RELEASING,
    D_BRAKE_N,
    D_BRAKE_PHASE,
    D_EMF_IPREV,
    D_EMF_NEG,
    D_EMF_POS,
    D_EMF_PREV,
    D_EST_INIT,
    D_HB_ARMED,
    D_HB_DEADLINE,
    D_LIFTED,
    D_MISS_RUN,
    D_QHI,
    D_QLO,
    D_RECOVERY,
    D_REF,
    D_SAT_RUN,
    D_STALE_RUN,
    D_STILL_Q,
    D_STILL_TRAVEL,
    D_TRIP,
)
from rt_core.trajectory import START_TOL
from wire.layout import Field, Layout

# ------------------------------------------------------------------ fault codes (kernel integers)
F_NONE = 0
F_PLANT_FAULT = 1  # SENS_FAULT != 0 or a drive status word with the CiA 402 fault bit
F_PLANT_SILENT = 2  # no fresh sample for silence_cycles consecutive cycles
F_SENSOR_INVALID = 3  # a fresh sample with a non-finite joint angle
F_ESTIMATOR = 4  # non-finite estimate or torque request
F_INNOVATION = 5  # |z - theta_hat-| above innovation_counts hall counts
F_DEADLINE = 6  # missed_deadlines consecutive cycles late by more than one period
F_HEARTBEAT = 7  # the armed HMI deadman was not refreshed in time
F_JOINT_LIMIT = 8  # estimated angle beyond the joint range widened by position_margin
F_VELOCITY = 9  # |dq_hat| above dq_max + velocity_margin
F_FOLLOWING = 10  # |q_ref - q_hat| above following_error
F_SATURATION = 11  # torque saturated for saturation_cycles consecutive cycles
F_SENSOR_STUCK = 12  # a joint's reading unchanged while its reference travelled stuck_travel
F_SPEED_MISMATCH = 13  # the back-EMF says the joint moved emf_travel more than the estimate says
F_WATCHDOG = 14  # the gap between two executed cycles exceeded watchdog_gap while torque was on
F_COUNT = 15

FAULT_NAMES = ("NONE", "PLANT_FAULT", "PLANT_SILENT", "SENSOR_INVALID", "ESTIMATOR_INVALID", "INNOVATION",
               "DEADLINE_MISSED", "HEARTBEAT_LOST", "JOINT_LIMIT", "VELOCITY_LIMIT", "FOLLOWING_ERROR",
               "TORQUE_SATURATION", "SENSOR_STUCK", "SPEED_MISMATCH", "WATCHDOG")
FAULT_CODES = {name: code for code, name in enumerate(FAULT_NAMES)}
TORQUE_CHECKS = frozenset({F_DEADLINE, F_JOINT_LIMIT, F_VELOCITY, F_FOLLOWING, F_SATURATION, F_SENSOR_STUCK,
                           F_SPEED_MISMATCH, F_WATCHDOG})
"""Checks that only run while torque is on (ENABLED, RUNNING, STOPPING, a holding FAULT); the others
always run."""
HOLDABLE = frozenset({F_HEARTBEAT, F_FOLLOWING})
"""Faults that may be answered by a controlled stop instead of an immediate torque off (IEC 60204-1
Category 1 by `category1_faults`, Category 2 by `hold_faults`): when they trip, the sensors, the
estimate and the drives are still trustworthy (the HMI died; the arm was pushed off its path), so the
controller can stop the arm smoothly. Any other fault, during such a stop too, removes the torque in
its cycle (Category 0) and the holding brakes engage."""

FAULT_MEANINGS = {
    F_PLANT_FAULT: "the plant reports a fault: SENS_FAULT != 0 (setpoint rejected, drive, sensor) or a "
                   "drive status word with the fault bit 0x0008",
    F_PLANT_SILENT: "no fresh sample from the plant for `silence_cycles` consecutive cycles",
    F_SENSOR_INVALID: "a fresh sample carries a non-finite joint angle",
    F_ESTIMATOR: "the estimate (angle, velocity, disturbance) or the torque request is not finite",
    F_INNOVATION: "a measured angle differs from the predicted one by more than `innovation_counts` hall "
                  "counts (lost counts, a slipping coupling, a wrong model)",
    F_DEADLINE: "`missed_deadlines` consecutive cycles started more than one period late",
    F_HEARTBEAT: "a client armed the deadman and sent no heartbeat for `heartbeat_timeout`",
    F_JOINT_LIMIT: "estimated angle outside the joint range of the parameters widened by `position_margin`",
    F_VELOCITY: "estimated speed above dq_max of the parameters plus `velocity_margin`",
    F_FOLLOWING: "|q_ref - q_hat| above `following_error`",
    F_SATURATION: "the torque request was limited for `saturation_cycles` consecutive cycles",
    F_SENSOR_STUCK: "a joint's measured angle stayed exactly the same while its reference travelled "
                    "`stuck_travel` (a frozen sensor, or a joint blocked hard)",
    F_SPEED_MISMATCH: "the joint speed by the motor's back-EMF (mean voltage and current of each period), "
                      "integrated where it exceeds the estimated speed by more than `emf_speed_tolerance` "
                      "(plus the resistance uncertainty), reached `emf_travel`: a stuck or slipping "
                      "position sensor, or wrong motor constants; only on plants that report voltages",
    F_WATCHDOG: "the time between two executed cycles exceeded `watchdog_gap` while torque was on: the loop "
                "stalled (a frozen or starved process) and the drives held the last torque meanwhile",
}

# ------------------------------------------------------------------ limits vector L (read by the kernel)
LIMITS = Layout("safety limits L", (
    Field("qmin", 2, "rad", "soft lower joint limits (rad)"),
    Field("qmax", 2, "rad", "soft upper joint limits (rad)"),
    Field("dqmax", 2, "rad/s", "speed limits (rad/s)"),
    Field("follow", 2, "rad", "following-error limits (rad)"),
    Field("innov", 2, "rad", "innovation limits (rad)"),
    Field("sat_n", 1, "cycles", "cycles of sustained saturation"),
    Field("silent_n", 1, "cycles", "consecutive stale cycles"),
    Field("miss_n", 1, "cycles", "consecutive missed deadlines"),
    Field("dt", 1, "s", "RT period (s)"),
    Field("period_ns", 1, "ns", "RT period (ns): a cycle later than this missed its deadline"),
    Field("decel", 1, "rad/s^2", "smooth-stop deceleration limit (rad/s^2)"),
    Field("stop_min", 1, "s", "shortest smooth stop (s)"),
    Field("settle_n", 1, "samples", "fresh samples the estimator needs before enable"),
    Field("alive_n", 1, "samples", "fresh samples since the plant was last silent that make it 'alive' "
          "(enable, reset)"),
    Field("start_tol", 1, "rad", "largest distance (rad) between a task's first sample and the estimate at "
          "start"),
    Field("hold_speed", 1, "rad/s", "enable above this speed (rad/s) first stops smoothly"),
    Field("ramp_n", 1, "cycles", "cycles over which gain changes are ramped (0 = at once)"),
    Field("hb_timeout", 1, "s", "deadman timeout (s)"),
    Field("stuck", 1, "rad", "reference travel (rad) with an unchanged reading that means a stuck sensor"),
    Field("emf_r", 2, "ohm", "motor terminal resistance (ohm), nominal"),
    Field("emf_ind", 2, "H", "motor inductance (H)"),
    Field("emf_k", 2, "V*s/rad", "back-EMF volts per joint rad/s, DIR N ke"),
    Field("emf_tol", 1, "rad/s", "speed difference always tolerated (rad/s, joint)"),
    Field("emf_runc", 1, "-", "relative uncertainty of the resistance: tolerance grows by RUNC R |i| / (N "
          "ke)"),
    Field("emf_travel", 1, "rad", "CUSUM of the speed difference beyond tolerance (rad) that trips "
          "SPEED_MISMATCH"),
    Field("hold_mask", 1, "bitmask", "bitmask (1 << code) of the faults answered by a stop and hold "
          "(hold_faults)"),
    Field("brake_rel_n", 1, "cycles", "cycles from the release command until the brakes are open (no "
          "feedback), 0 = no brake"),
    Field("brake_eng_n", 1, "cycles", "cycles from the engage command until the brakes clamp (no feedback), "
          "0 = no brake"),
    Field("brake_timeout_n", 1, "cycles", "cycles a plant with brake feedback may take to confirm a command "
          "(PLANT_FAULT)"),
    Field("cat1_mask", 1, "bitmask", "bitmask of the faults answered by a stop, then brake, then torque off "
          "(category1_faults)"),
    Field("brake_fitted", 2, "-", "1.0 where the joint has a holding brake (its feedback counts), else 0.0"),
    Field("rec_margin", 1, "rad", "recovery mode: how far (rad) a joint may move beyond where it was, "
          "outward"),
    Field("fd_damp", 1, "1/s", "free-drive: damping as a flat acceleration per joint speed (1/s)"),
    Field("fd_speed", 1, "rad/s", "free-drive: joint speed (rad/s) above which the damping is stronger"),
    Field("fd_wall_k", 1, "N/m", "free-drive: stiffness of the workspace box's virtual walls (N/m)"),
    Field("fd_wall_b", 1, "N s/m", "free-drive: damping inside them (N s/m)"),
    Field("fd_joint_k", 1, "N m/rad", "free-drive: stiffness of the virtual walls at the joint ranges (N "
          "m/rad)"),
    Field("fd_joint_b", 1, "N m s/rad", "free-drive: damping inside them (N m s/rad)"),
    Field("ws", 4, "m", "the workspace box x_min, x_max, y_min, y_max (m)"),
    Field("qrange", 4, "rad", "the joint ranges of the parameters q1_min, q1_max, q2_min, q2_max (rad)"),
    Field("watchdog_ns", 1, "ns", "largest gap (ns) between the starts of two cycles with torque on "
          "(watchdog_gap)"),
))
L_QMIN = LIMITS.offset("qmin")
L_QMAX = LIMITS.offset("qmax")
L_DQMAX = LIMITS.offset("dqmax")
L_FOLLOW = LIMITS.offset("follow")
L_INNOV = LIMITS.offset("innov")
L_SAT_N = LIMITS.offset("sat_n")
L_SILENT_N = LIMITS.offset("silent_n")
L_MISS_N = LIMITS.offset("miss_n")
L_DT = LIMITS.offset("dt")
L_PERIOD_NS = LIMITS.offset("period_ns")
L_DECEL = LIMITS.offset("decel")
L_STOP_MIN = LIMITS.offset("stop_min")
L_SETTLE_N = LIMITS.offset("settle_n")
L_ALIVE_N = LIMITS.offset("alive_n")
L_START_TOL = LIMITS.offset("start_tol")
L_HOLD_SPEED = LIMITS.offset("hold_speed")
L_RAMP_N = LIMITS.offset("ramp_n")
L_HB_TIMEOUT = LIMITS.offset("hb_timeout")
L_STUCK = LIMITS.offset("stuck")
L_EMF_R = LIMITS.offset("emf_r")
L_EMF_IND = LIMITS.offset("emf_ind")
L_EMF_K = LIMITS.offset("emf_k")
L_EMF_TOL = LIMITS.offset("emf_tol")
L_EMF_RUNC = LIMITS.offset("emf_runc")
L_EMF_TRAVEL = LIMITS.offset("emf_travel")
L_HOLD_MASK = LIMITS.offset("hold_mask")
L_BRAKE_REL_N = LIMITS.offset("brake_rel_n")
L_BRAKE_ENG_N = LIMITS.offset("brake_eng_n")
L_BRAKE_TIMEOUT_N = LIMITS.offset("brake_timeout_n")
L_CAT1_MASK = LIMITS.offset("cat1_mask")
L_BRAKE_FITTED = LIMITS.offset("brake_fitted")
L_REC_MARGIN = LIMITS.offset("rec_margin")
L_FD_DAMP = LIMITS.offset("fd_damp")
L_FD_SPEED = LIMITS.offset("fd_speed")
L_FD_WALL_K = LIMITS.offset("fd_wall_k")
L_FD_WALL_B = LIMITS.offset("fd_wall_b")
L_FD_JOINT_K = LIMITS.offset("fd_joint_k")
L_FD_JOINT_B = LIMITS.offset("fd_joint_b")
L_WS = LIMITS.offset("ws")
L_QRANGE = LIMITS.offset("qrange")
L_WATCHDOG_NS = LIMITS.offset("watchdog_ns")
L_SIZE = LIMITS.size

FREE_DRIVE_OVERSPEED_DAMPING = 80.0
"""N m s/rad: free-drive damping of the joint speed above `free_drive_speed`, a torque per rad/s of
excess (in torque, not in flat acceleration, so that the light joint 2 is held back as firmly as
joint 1); see docs/STATE_MACHINE.md "Free-drive" for what it holds."""
WALL_MASS = 2.0
"""kg: the effective handle mass the virtual walls are damped for (critically: b = 2 sqrt(k m)); an
assumption of the order of the arm's apparent mass at the handle (rotor inertia reflected, ~1-3 kg)."""
JOINT_WALL_INERTIA = 0.5
"""kg m^2: the joint inertia the joint walls are damped for (critically), joint 1 with its rotor."""

BRAKE_TIMEOUT_MARGIN_S = 0.05
"""A plant reporting its brakes gets twice the parameters' delay plus this (s) to confirm a command
before the cycle calls the brake faulty (PLANT_FAULT, value FAULT_BRAKE)."""


WATCHDOG_MIN_PERIODS = 2  # a cycle after a tolerated late one starts up to two periods after the last
STUCK_MIN_COUNTS = 4  # stuck_travel below this many counts would trip on a healthy arm tracking slowly


class SafetyConfigError(ValueError):
    """A safety configuration that cannot be used; the message names the field, value and rule."""


_f = bounded_field  # the [safety] table below: default, unit, lo, hi, meaning


def _check_flag(key: str) -> Any:
    """The check of a true/false `[safety] key`."""
    def check(value: Any) -> bool:
        if not isinstance(value, bool):
            raise SafetyConfigError(f"[safety] {key} = {value!r}: must be true or false")
        return value
    return check


def _check_fault_list(key: str) -> Any:
    """The check of a list of holdable fault names for `[safety] key`."""
    return lambda value: _check_holdable(key, value)


def _check_holdable(key: str, value: Any) -> tuple[str, ...]:
    """A fault list as a sorted tuple of distinct fault names, each one of HOLDABLE."""
    where = f"[safety] {key} = {value!r}"
    holdable = ", ".join(FAULT_NAMES[c] for c in sorted(HOLDABLE))
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise SafetyConfigError(f"{where}: must be a list of fault names (of {holdable})")
    for name in value:
        if not isinstance(name, str) or name not in FAULT_CODES or name == "NONE":
            raise SafetyConfigError(f"{where}: {name!r} is no fault name; holdable: {holdable}")
        if FAULT_CODES[name] not in HOLDABLE:
            raise SafetyConfigError(f"{where}: {name!r} cannot be held; only {holdable} can (any other fault "
                                    "means the sensors, the estimate or the drives cannot be trusted)")
    return tuple(sorted(set(value)))


@dataclass(frozen=True)
class SafetyConfig:
    """Every limit the RT cycle enforces (SI units; ranges are what validation accepts)."""

    position_margin: float = _f(0.05, "rad", 0.0, 0.5, "soft joint limits = params range widened by this")
    velocity_margin: float = _f(0.5, "rad/s", 0.0, 10.0, "speed limit = params dq_max plus this")
    following_error: float = _f(0.05, "rad", 0.001, 1.0, "largest |q_ref - q_hat| per joint")
    saturation_cycles: int = _f(200, "cycles", 1, 100000, "torque limited this many cycles in a row",
                                integer=True)
    innovation_counts: float = _f(25.0, "counts", 1.0, 10000.0,
                                  "largest |innovation| in hall counts of the joint")
    silence_cycles: int = _f(20, "cycles", 1, 100000, "consecutive cycles without a fresh sample",
                             integer=True)
    missed_deadlines: int = _f(20, "cycles", 1, 100000, "consecutive missed deadlines (Franka: 20)",
                               integer=True)
    heartbeat_timeout: float = _f(0.5, "s", 0.05, 60.0, "deadman timeout once a client armed it")
    stop_deceleration: float = _f(5.0, "rad/s^2", 0.1, 1000.0, "peak deceleration of a smooth stop")
    stop_min_time: float = _f(0.05, "s", 0.001, 10.0, "shortest smooth stop", lo_open=True)
    settle_time: float = _f(0.1, "s", 0.0, 10.0, "estimator data needed before enable")
    alive_cycles: int = _f(10, "cycles", 1, 10000, "fresh samples since the plant was last silent, "
                           "required by enable and reset", integer=True)
    start_tolerance: float = _f(START_TOL, "rad", 1e-4, 0.1,
                                "largest move between planning a task and starting it")
    hold_speed: float = _f(0.05, "rad/s", 0.0, 10.0, "enable while faster than this stops smoothly first")
    recovery_margin: float = _f(0.02, "rad", 0.001, 0.2, "recovery mode (enable outside the soft limits): "
                                "how far a joint may move outward from the farthest point it came back to")
    free_drive_damping: float = _f(4.0, "1/s", 0.5, 50.0, "free-drive: viscous damping, as the flat "
                                   "acceleration per joint speed (the arm's inertia times this is N m s/rad)")
    free_drive_speed: float = _f(0.8, "rad/s", 0.05, 2.5, "free-drive: joint speed above which a much "
                                 "stronger damping holds the arm back")
    free_drive_wall_stiffness: float = _f(5000.0, "N/m", 100.0, 20000.0, "free-drive: the workspace box's "
                                          "virtual walls (a 5 N push goes 1 mm into them)")
    free_drive_joint_wall_stiffness: float = _f(200.0, "N*m/rad", 10.0, 5000.0, "free-drive: virtual walls "
                                                "at the joint ranges, inside the soft limits")
    gain_ramp_time: float = _f(0.2, "s", 0.0, 10.0, "set_gains / set_controller ramp the gains over this")
    stuck_travel: float = _f(0.02, "rad", 0.0, 1.0, "reference travel with a bit-identical joint reading "
                             "that means a stuck sensor (at least 4 hall counts)", lo_open=True)
    emf_speed_tolerance: float = _f(0.1, "rad/s", 0.01, 10.0, "joint speed difference between back-EMF "
                                    "and estimate always tolerated")
    emf_resistance_uncertainty: float = _f(0.3, "-", 0.0, 1.0, "relative error of the nominal motor "
                                           "resistance (copper: +0.4 %/K): widens the tolerance with current")
    emf_travel: float = _f(0.015, "rad", 0.001, 1.0, "distance the back-EMF speed may run ahead of the "
                           "estimate beyond the tolerance (a CUSUM)")
    watchdog_gap: float = _f(0.05, "s", 0.0, 2.0, "largest time between the starts of two executed cycles "
                             "with torque on (at least 2 periods); a longer stall latches WATCHDOG",
                             lo_open=True)
    watchdog_on_simulated: bool = field(default=False, metadata={
        "unit": "true/false", "check": _check_flag("watchdog_on_simulated"),
        "doc": "apply watchdog_gap on the lockstep simulated plants (virtual, fpga) too; off by default: "
               "their arm stops with the loop, so a stalled desktop or CI machine holds no stale torque"})
    hold_faults: tuple[str, ...] = field(default=(), metadata={
        "unit": "fault names", "check": _check_fault_list("hold_faults"),
        "doc": "faults answered by a smooth stop and hold (torque kept, Category 2) instead of torque off; "
               "only " + ", ".join(FAULT_NAMES[c] for c in sorted(HOLDABLE))})
    category1_faults: tuple[str, ...] = field(default=("FOLLOWING_ERROR", "HEARTBEAT_LOST"), metadata={
        "unit": "fault names", "check": _check_fault_list("category1_faults"),
        "doc": "faults answered by a smooth stop, then the brakes, then torque off (Category 1) instead of "
               "torque off at once; hold_faults wins where a fault is in both; only "
               + ", ".join(FAULT_NAMES[c] for c in sorted(HOLDABLE))})

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            m = f.metadata
            if "check" in m:  # a field that is not a bounded number validates (and normalises) itself
                object.__setattr__(self, f.name, m["check"](value))
                continue
            try:
                object.__setattr__(self, f.name, check_field(f"[safety] {f.name}", value, m))
            except ValueError as exc:
                raise SafetyConfigError(str(exc)) from None

    @classmethod
    def from_mapping(cls, values: dict[str, Any]) -> SafetyConfig:
        """From a TOML [safety] table; unknown keys are an error listing the valid ones."""
        valid = {f.name for f in fields(cls)}
        for key in values:
            if key not in valid:
                raise SafetyConfigError(f"unknown key [safety] {key}; valid: {', '.join(sorted(valid))}")
        return cls(**values)


def pack_limits(safety: SafetyConfig, params: ItbotParams, lockstep: bool = False) -> np.ndarray:
    """The limits vector L (layout L_*) of `safety` on the machine `params`; `lockstep`: the plant is
    a simulation in virtual time (`Plant.lockstep`), where the watchdog applies only if asked."""
    r = params.robot
    dt = params.timing.rt_dt
    L = np.zeros(L_SIZE)
    m = safety.position_margin
    L[L_QMIN:L_QMIN + 2] = (r.q1_min - m, r.q2_min - m)
    L[L_QMAX:L_QMAX + 2] = (r.q1_max + m, r.q2_max + m)
    for j in range(2):
        lo, hi = getattr(r, f"q{j + 1}_mech_min"), getattr(r, f"q{j + 1}_mech_max")
        if L[L_QMIN + j] < lo or L[L_QMAX + j] > hi:
            raise SafetyConfigError(
                f"[safety] position_margin = {m!r}: joint {j + 1}'s soft limits {L[L_QMIN + j]:+.4f} .. "
                f"{L[L_QMAX + j]:+.4f} rad reach beyond its mechanical range {lo:+.4f} .. {hi:+.4f} rad "
                f"([robot] q{j + 1}_mech_min/max): the check would trip only after the hard stop")
    L[L_DQMAX:L_DQMAX + 2] = (r.dq1_max + safety.velocity_margin, r.dq2_max + safety.velocity_margin)
    L[L_FOLLOW:L_FOLLOW + 2] = safety.following_error
    L[L_INNOV:L_INNOV + 2] = [safety.innovation_counts * j.rad_per_count for j in params.joints]
    L[L_SAT_N] = safety.saturation_cycles
    L[L_SILENT_N] = safety.silence_cycles
    L[L_MISS_N] = safety.missed_deadlines
    L[L_DT] = dt
    L[L_PERIOD_NS] = round(dt * 1e9)
    L[L_DECEL] = safety.stop_deceleration
    L[L_STOP_MIN] = safety.stop_min_time
    L[L_SETTLE_N] = math.ceil(safety.settle_time / dt)
    L[L_ALIVE_N] = safety.alive_cycles
    L[L_START_TOL] = safety.start_tolerance
    L[L_HOLD_SPEED] = safety.hold_speed
    L[L_RAMP_N] = round(safety.gain_ramp_time / dt)
    L[L_HB_TIMEOUT] = safety.heartbeat_timeout
    coarsest = max(j.rad_per_count for j in params.joints)
    if safety.stuck_travel < STUCK_MIN_COUNTS * coarsest:
        raise SafetyConfigError(
            f"[safety] stuck_travel = {safety.stuck_travel!r}: must be at least {STUCK_MIN_COUNTS} hall "
            f"counts ({STUCK_MIN_COUNTS * coarsest:.5f} rad on this machine): a tracking arm can stay within "
            "one count while the reference wanders inside it")
    L[L_STUCK] = safety.stuck_travel
    for k, j in enumerate(params.joints):
        L[L_EMF_R + k] = j.resistance
        L[L_EMF_IND + k] = j.inductance
        L[L_EMF_K + k] = j.direction * j.gear_ratio * j.kt  # ke = kt in SI units
    L[L_EMF_TOL] = safety.emf_speed_tolerance
    L[L_EMF_RUNC] = safety.emf_resistance_uncertainty
    L[L_EMF_TRAVEL] = safety.emf_travel
    L[L_HOLD_MASK] = sum(1 << FAULT_CODES[name] for name in safety.hold_faults)
    L[L_CAT1_MASK] = sum(1 << FAULT_CODES[name] for name in safety.category1_faults)
    braked = [j for j in params.joints if j.brake_holding_torque > 0.0]
    fitted = [j.brake_holding_torque > 0.0 for j in params.joints]
    release = max((j.brake_release_time for j in braked), default=0.0)
    engage = max((j.brake_engage_time for j in braked), default=0.0)
    # +2 cycles for the release: it goes out with the first torque, one cycle after the enable, and
    # reaches the plant at the next exchange; +1 for the engage (it goes out in the cycle that decides it)
    L[L_BRAKE_REL_N] = math.ceil(release / dt - 1e-9) + 2 if any(fitted) else 0
    L[L_BRAKE_ENG_N] = math.ceil(engage / dt - 1e-9) + 1 if any(fitted) else 0
    L[L_BRAKE_TIMEOUT_N] = math.ceil((2.0 * max(release, engage) + BRAKE_TIMEOUT_MARGIN_S) / dt)
    L[L_BRAKE_FITTED:L_BRAKE_FITTED + 2] = [1.0 if f else 0.0 for f in fitted]
    L[L_REC_MARGIN] = safety.recovery_margin
    L[L_FD_DAMP] = safety.free_drive_damping
    L[L_FD_SPEED] = safety.free_drive_speed
    L[L_FD_WALL_K] = safety.free_drive_wall_stiffness
    L[L_FD_WALL_B] = 2.0 * math.sqrt(safety.free_drive_wall_stiffness * WALL_MASS)
    L[L_FD_JOINT_K] = safety.free_drive_joint_wall_stiffness
    L[L_FD_JOINT_B] = 2.0 * math.sqrt(safety.free_drive_joint_wall_stiffness * JOINT_WALL_INERTIA)
    L[L_WS:L_WS + 4] = (r.ws_x_min, r.ws_x_max, r.ws_y_min, r.ws_y_max)
    L[L_QRANGE:L_QRANGE + 4] = (r.q1_min, r.q1_max, r.q2_min, r.q2_max)
    if safety.watchdog_gap < WATCHDOG_MIN_PERIODS * dt:
        raise SafetyConfigError(
            f"[safety] watchdog_gap = {safety.watchdog_gap!r}: must be at least {WATCHDOG_MIN_PERIODS} "
            f"periods ({WATCHDOG_MIN_PERIODS * dt:g} s with rt_dt = {dt:g} s): every cycle starts one period "
            "after the last")
    watched = safety.watchdog_on_simulated or not lockstep
    L[L_WATCHDOG_NS] = round(safety.watchdog_gap * 1e9) if watched else math.inf
    return L


def _where(joint: int) -> str:
    return f"joint {joint} " if joint else ""


def fault_message(code: int, joint: int, value: float, limit: float) -> str:
    """The status text of a fault the cycle latched: name, joint and value against the limit."""
    name = FAULT_NAMES[code] if 0 <= code < F_COUNT else f"FAULT_{code}"
    j = _where(joint)
    if code == F_PLANT_FAULT and joint and value == FAULT_BRAKE:  # no status word: it lacks the fault bit
        detail = (f"{j}holding brake did not {'open' if limit else 'clamp'} in time: the plant still reports "
                  f"it {'engaged' if limit else 'released'}")
    elif code == F_PLANT_FAULT:
        detail = (f"{j}drive status word 0x{int(value):04x} has the fault bit 0x0008" if joint
                  else f"plant fault code {value:g} (1 setpoint rejected, 2 drive, 3 sensor)")
    elif code == F_PLANT_SILENT:
        detail = f"no fresh sample from the plant for {value:.0f} consecutive cycles (limit {limit:.0f})"
    elif code == F_SENSOR_INVALID:
        detail = f"{j}angle reading {value} is not finite"
    elif code == F_ESTIMATOR:
        detail = f"{j}estimate or torque request is not finite ({value})"
    elif code == F_INNOVATION:
        detail = f"{j}innovation {value:+.4f} rad exceeds {limit:.4f} rad"
    elif code == F_WATCHDOG:
        detail = (f"{value * 1e3:.1f} ms between two cycles with torque on (limit {limit * 1e3:.1f} ms): "
                  "the loop stalled")
    elif code == F_DEADLINE:
        detail = f"{value:.0f} consecutive missed deadlines (limit {limit:.0f})"
    elif code == F_HEARTBEAT:
        detail = f"no heartbeat for {value:.3f} s (deadman {limit:.3f} s)"
    elif code == F_JOINT_LIMIT:
        detail = f"{j}position {value:+.4f} rad beyond its soft limit {limit:+.4f} rad"
    elif code == F_VELOCITY:
        detail = f"{j}velocity {value:+.4f} rad/s exceeds {limit:.4f} rad/s"
    elif code == F_FOLLOWING:
        detail = f"{j}error {abs(value):.4f} rad exceeds {limit:.4f} rad"
    elif code == F_SATURATION:
        detail = f"{j}torque saturated for {value:.0f} consecutive cycles (limit {limit:.0f})"
    elif code == F_SENSOR_STUCK:
        detail = (f"{j}reading unchanged while the reference travelled {value:.4f} rad "
                  f"(limit {limit:.4f} rad): a stuck sensor or a blocked joint")
    elif code == F_SPEED_MISMATCH:
        detail = (f"{j}back-EMF speed ran {value:+.4f} rad ahead of the estimate beyond its tolerance "
                  f"(limit {limit:.4f} rad): a stuck or slipping position sensor, or wrong motor constants")
    else:
        detail = f"{j}value {value} limit {limit}"
    return f"{name}: {detail}"


# ------------------------------------------------------------------ the checks the cycle runs (compiled)


@njit
def _trip(D: np.ndarray, code: int, joint: int, value: float, limit: float) -> None:
    """A check fired this cycle: mark its bit; the first one in evaluation order is recorded."""
    if D[D_TRIP] == 0.0:
        D[D_TRIP] = code
        D[D_TRIP + 1] = joint
        D[D_TRIP + 2] = value
        D[D_TRIP + 3] = limit
    D[D_TRIP + 4] = float(int(D[D_TRIP + 4]) | (1 << code))


@njit
def _stuck_travel(sens: np.ndarray, D: np.ndarray, L: np.ndarray, valid: bool, torque_on: bool) -> None:
    """How far each joint's reference travelled since its reading last changed. A hall reading
    changes at every count edge, so a tracking arm changes it within a few counts of reference
    travel; a frozen sensor never does, and the filter would explain the missing motion as a growing
    disturbance (innovation small) while the real arm runs away. Only fresh valid samples count
    (silence has its own check); the travel restarts whenever the torque is off."""
    for j in range(2):
        z = sens[SENS_Q1 + j]
        if not torque_on:
            D[D_STILL_TRAVEL + j] = 0.0
        elif valid and z == D[D_STILL_Q + j]:
            D[D_STILL_TRAVEL + j] += abs(D[D_REF + 3 * j + 1]) * L[L_DT]
        elif valid:
            D[D_STILL_TRAVEL + j] = 0.0
        if valid:
            D[D_STILL_Q + j] = z


@njit_inline
def _emf_mismatch(sens: np.ndarray, D: np.ndarray, L: np.ndarray, out: np.ndarray, valid: bool,
                  torque_on: bool) -> None:
    """Accumulate how far the motor's back-EMF says the joint moved beyond what the estimate says.

    Over one period of held voltage the R-L electrics integrate exactly to
    ke N DIR mean(dq) = mean(v) - R mean(i) - L (i_end - i_start) / T, so a plant that reports the
    period's mean voltage and current gives the joint speed without the position counts: a frozen
    or slipping count stream shows as a speed difference while the arm moves, even when the reference
    stands still (where SENSOR_STUCK has nothing to compare with). A two-sided CUSUM of the difference
    beyond a tolerance, which grows with the current by the resistance's uncertainty (a hot winding),
    turns it into a distance: the filter's lag under a patient's bursts is oscillatory and cancels,
    a drift adds up. Off (sums at zero) when the plant reports no voltage, measures torque instead of
    current, or the torque is off."""
    fresh_current = (valid and sens[SENS_EFFORT_KIND] == EFFORT_CURRENT and math.isfinite(sens[SENS_EFFORT1])
                     and math.isfinite(sens[SENS_EFFORT1 + 1]))
    for j in range(2):
        v = sens[SENS_VOLT1 + j]
        im = sens[SENS_IMEAN1 + j]
        i_end = sens[SENS_EFFORT1 + j]
        usable = (torque_on and fresh_current and D[D_EMF_PREV] != 0.0 and math.isfinite(v)
                  and math.isfinite(im))
        if usable:
            r = L[L_EMF_R + j]
            speed = (v - r * im - L[L_EMF_IND + j] * (i_end - D[D_EMF_IPREV + j]) / L[L_DT]) / L[L_EMF_K + j]
            diff = speed - out[O_DQHAT + j]
            tol = L[L_EMF_TOL] + L[L_EMF_RUNC] * r * abs(im) / abs(L[L_EMF_K + j])
            D[D_EMF_POS + j] = max(0.0, D[D_EMF_POS + j] + (diff - tol) * L[L_DT])
            D[D_EMF_NEG + j] = max(0.0, D[D_EMF_NEG + j] + (-diff - tol) * L[L_DT])
        elif not torque_on:
            D[D_EMF_POS + j] = D[D_EMF_NEG + j] = 0.0
        D[D_EMF_IPREV + j] = i_end
    D[D_EMF_PREV] = 1.0 if fresh_current else 0.0


@njit
def start_recovery(D: np.ndarray, L: np.ndarray, out: np.ndarray) -> None:
    """Recovery mode: the joint bounds start at the soft limits widened to where the arm is plus the
    margin, so that the arm may only move back towards the range."""
    D[D_RECOVERY] = 1.0
    for j in range(2):
        q = out[O_QHAT + j]
        D[D_QLO + j] = min(L[L_QMIN + j], q - L[L_REC_MARGIN])
        D[D_QHI + j] = max(L[L_QMAX + j], q + L[L_REC_MARGIN])


@njit
def recovery_step(D: np.ndarray, L: np.ndarray, out: np.ndarray, torque_on: bool) -> None:
    """Ratchet the recovery bounds in behind the arm (never out again, never inside the soft limits);
    recovery mode ends once both joints are inside their soft limits, or when the torque goes."""
    if D[D_RECOVERY] == 0.0:
        return
    if not torque_on:
        D[D_RECOVERY] = 0.0
        return
    inside = True
    for j in range(2):
        q = out[O_QHAT + j]
        D[D_QLO + j] = max(D[D_QLO + j], min(L[L_QMIN + j], q - L[L_REC_MARGIN]))
        D[D_QHI + j] = min(D[D_QHI + j], max(L[L_QMAX + j], q + L[L_REC_MARGIN]))
        inside = inside and L[L_QMIN + j] <= q <= L[L_QMAX + j]
    if inside:
        D[D_RECOVERY] = 0.0


@njit
def _brake_check(sens: np.ndarray, D: np.ndarray, L: np.ndarray) -> None:
    """PLANT_FAULT (value FAULT_BRAKE) when a plant that reports its brakes has not confirmed the
    command of a release or engage within the timeout: a brake that stays clamped would fight the
    motors, one that stays open would let the arm fall once the torque goes."""
    phase = D[D_BRAKE_PHASE]
    if (phase != BRAKE_RELEASING and phase != BRAKE_ENGAGING) or D[D_BRAKE_N] < L[L_BRAKE_TIMEOUT_N] or (
            sens[SENS_FRESH] < 0.5):  # a silent plant has its own check
        return
    releasing = phase == BRAKE_RELEASING
    want = BRAKE_RELEASED if releasing else BRAKE_ENGAGED
    for j in range(2):
        b = sens[SENS_BRAKE1 + j]
        if L[L_BRAKE_FITTED + j] != 0.0 and math.isfinite(b) and b != want:
            _trip(D, F_PLANT_FAULT, j + 1, FAULT_BRAKE, 1.0 if releasing else 0.0)


@njit
def _watchdog(D: np.ndarray, L: np.ndarray, torque_on: bool, period_ns: int) -> None:
    """A time-based watchdog: the drives hold the last torque until the next exchange, so a gap between
    two cycles beyond the bound (a frozen, starved or stopped process: whatever its length, one stall
    counts once as a missed deadline) latches WATCHDOG in the first cycle after it."""
    if torque_on and period_ns > L[L_WATCHDOG_NS]:
        _trip(D, F_WATCHDOG, 0, period_ns * 1e-9, L[L_WATCHDOG_NS] * 1e-9)


@njit_inline
def run_checks(sens: np.ndarray, D: np.ndarray, L: np.ndarray, out: np.ndarray, valid: bool, torque_on: bool,
            t: float, late_ns: int, period_ns: int) -> None:
    """Every safety check of this cycle, root causes first (see rt_core.safety)."""
    for i in range(5):
        D[D_TRIP + i] = 0.0
    _watchdog(D, L, torque_on, period_ns)
    sf = sens[SENS_FAULT]
    if sf != 0.0:  # NaN included
        _trip(D, F_PLANT_FAULT, 0, sf, 0.0)
    for j in range(2):
        st = sens[SENS_STATUS1 + j]
        if math.isfinite(st) and (int(st) & STATUS_FAULT) != 0:
            _trip(D, F_PLANT_FAULT, j + 1, st, 0.0)
    if D[D_STALE_RUN] >= L[L_SILENT_N]:
        _trip(D, F_PLANT_SILENT, 0, D[D_STALE_RUN], L[L_SILENT_N])
    if sens[SENS_FRESH] > 0.5:
        for j in range(2):
            if not math.isfinite(sens[SENS_Q1 + j]):
                _trip(D, F_SENSOR_INVALID, j + 1, sens[SENS_Q1 + j], 0.0)
    if D[D_EST_INIT] != 0.0:
        for j in range(2):
            v = out[O_QHAT + j] + out[O_DQHAT + j] + out[O_DHAT + j] + out[O_TAU_RAW + j]
            if not math.isfinite(v):
                _trip(D, F_ESTIMATOR, j + 1, v, 0.0)
        if valid:
            for j in range(2):
                if abs(out[O_INNOV + j]) > L[L_INNOV + j]:
                    _trip(D, F_INNOVATION, j + 1, out[O_INNOV + j], L[L_INNOV + j])
    _brake_check(sens, D, L)
    if D[D_HB_ARMED] != 0.0 and t > D[D_HB_DEADLINE]:
        D[D_HB_ARMED] = 0.0  # tripped once; a new heartbeat with deadman=arm re-arms it
        _trip(D, F_HEARTBEAT, 0, t - D[D_HB_DEADLINE] + L[L_HB_TIMEOUT], L[L_HB_TIMEOUT])
    if late_ns > L[L_PERIOD_NS]:
        D[D_MISS_RUN] += 1.0
    else:
        D[D_MISS_RUN] = 0.0
    _stuck_travel(sens, D, L, valid, torque_on)
    _emf_mismatch(sens, D, L, out, valid, torque_on)
    if not torque_on:
        D[D_SAT_RUN] = D[D_SAT_RUN + 1] = 0.0
        return
    if D[D_MISS_RUN] >= L[L_MISS_N]:
        _trip(D, F_DEADLINE, 0, D[D_MISS_RUN], L[L_MISS_N])
    for j in range(2):
        if D[D_STILL_TRAVEL + j] >= L[L_STUCK]:
            _trip(D, F_SENSOR_STUCK, j + 1, D[D_STILL_TRAVEL + j], L[L_STUCK])
    for j in range(2):
        if D[D_EMF_POS + j] >= L[L_EMF_TRAVEL]:
            _trip(D, F_SPEED_MISMATCH, j + 1, D[D_EMF_POS + j], L[L_EMF_TRAVEL])
        elif D[D_EMF_NEG + j] >= L[L_EMF_TRAVEL]:
            _trip(D, F_SPEED_MISMATCH, j + 1, -D[D_EMF_NEG + j], L[L_EMF_TRAVEL])
    if D[D_LIFTED] == 0.0:
        recovering = D[D_RECOVERY] != 0.0  # the bounds ratcheting in from where the arm was
        for j in range(2):
            q = out[O_QHAT + j]
            lo = D[D_QLO + j] if recovering else L[L_QMIN + j]
            hi = D[D_QHI + j] if recovering else L[L_QMAX + j]
            if q < lo:
                _trip(D, F_JOINT_LIMIT, j + 1, q, lo)
            elif q > hi:
                _trip(D, F_JOINT_LIMIT, j + 1, q, hi)
    for j in range(2):
        if abs(out[O_DQHAT + j]) > L[L_DQMAX + j]:
            _trip(D, F_VELOCITY, j + 1, out[O_DQHAT + j], L[L_DQMAX + j])
    for j in range(2):
        e = D[D_REF + 3 * j] - out[O_QHAT + j]
        if abs(e) > L[L_FOLLOW + j]:
            _trip(D, F_FOLLOWING, j + 1, e, L[L_FOLLOW + j])
    for j in range(2):
        if out[O_SAT + j] > 0.5:
            D[D_SAT_RUN + j] += 1.0
        else:
            D[D_SAT_RUN + j] = 0.0
        if D[D_SAT_RUN + j] >= L[L_SAT_N]:
            _trip(D, F_SATURATION, j + 1, D[D_SAT_RUN + j], L[L_SAT_N])
