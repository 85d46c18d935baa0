"""Packed constants, state and measurement layouts of the FPGA tier (the "model" and "data" halves).

`pack_drive` turns the actuator parameters into the flat vector D the kernels read, with every
derived quantity (discretised electrics, exact discrete PI gains, the I^2 t budget) computed once
here rather than per substep. `new_state` makes the mutable vector X. The `DRV_*`, `X_*` and `M_*`
indices are compile-time constants in `fpga_sim.kernel`. Per-joint entries come in pairs: joint 2
sits at the joint-1 index + 1, so kernels address them as `D[DRV_KP1 + k]`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from model.params import DEFAULT_PARAMS, ItbotParams
from wire.layout import Field, Layout

FRICTION_V_EPS = 1e-3
"""Coulomb regularisation speed (rad/s, joint side); see `DRV_VEPS`. Not a machine parameter: a
numerical choice, small enough that friction reaches 99.5 % of its level at 10 mrad/s (under one
hall count per ms) and large enough that its slope Fc / v_eps stays far inside the explicit
stability limit 2 M / fpga_dt (30 N m s/rad against > 4000)."""

# ---- D: drive constants. Per joint (joint 1 at the index, joint 2 at index + 1):
DRIVE = Layout("drive constants DRV", (
    Field("kp", 2, "V/A", "PI proportional gain (V/A): u = KP e + s, s += KI h e (+ anti-windup); see "
          "_pi_gains"),
    Field("ki", 2, "V/(A s)", "PI integral gain"),
    Field("ad", 2, "-", "exact ZOH pole of the R-L electrics over one substep, exp(-R h / L)"),
    Field("avg", 2, "-", "mean over a substep of the decaying part of the current, (1 - AD) L / (R h)"),
    Field("invr", 2, "1/ohm", "1 / R"),
    Field("ke", 2, "V s/rad", "back-EMF constant, equal to kt in SI units"),
    Field("kt", 2, "N m/A", "motor torque constant"),
    Field("n", 2, "-", "gear ratio (motor turns per joint turn)"),
    Field("eta", 2, "-", "constant gear efficiency: joint torque = DIR eta N kt i whichever way power flows"),
    Field("icont", 2, "A", "continuous current limit"),
    Field("ipeak", 2, "A", "peak current limit, available until the I^2 t budget is spent"),
    Field("i2t", 2, "A^2 s", "I^2 t budget (IPEAK^2 - ICONT^2) peak_time: peak_time at the peak from cold"),
    Field("bv", 2, "N m s/rad", "viscous friction, joint side"),
    Field("fc", 2, "N m", "Coulomb friction level, joint side"),
    Field("dir", 2, "-", "wiring direction +1 / -1: motor angle = DIR N q, joint torque = DIR eta N kt i"),
    Field("res", 2, "rad", "joint angle per hall count, 2 pi / (6 pole_pairs N)"),
    # shared:
    Field("vbus", 1, "V", "bus voltage; the applied voltage is clipped to +-VBUS"),
    Field("veps", 1, "rad/s", "Coulomb regularisation speed FRICTION_V_EPS"),
    Field("noise", 1, "A", "std of the measured-current noise; 0 = exact samples"),
    Field("dt", 1, "s", "FPGA substep fpga_dt"),
    Field("nsub", 1, "-", "substeps per RT period (whole number)"),
    # holding brakes, per joint as above (0 holding torque = no brake fitted):
    Field("brake_hold", 2, "N m", "static holding torque at the joint: a stuck joint stays stuck up to this"),
    Field("brake_slip", 2, "N m", "kinetic torque while the joint slips against the engaged brake"),
    Field("brake_rel", 2, "s", "release delay: coil energised -> brake open"),
    Field("brake_eng", 2, "s", "engage delay: coil off -> springs clamp"),
    Field("clock", 1, "Hz", "FPGA clock that timestamps the hall edges; edge times are whole ticks of it"),
))
DRV_KP1 = DRIVE.offset("kp")
DRV_KP2 = DRV_KP1 + 1
DRV_KI1 = DRIVE.offset("ki")
DRV_KI2 = DRV_KI1 + 1
DRV_AD1 = DRIVE.offset("ad")
DRV_AD2 = DRV_AD1 + 1
DRV_AVG1 = DRIVE.offset("avg")
DRV_AVG2 = DRV_AVG1 + 1
DRV_INVR1 = DRIVE.offset("invr")
DRV_INVR2 = DRV_INVR1 + 1
DRV_KE1 = DRIVE.offset("ke")
DRV_KE2 = DRV_KE1 + 1
DRV_KT1 = DRIVE.offset("kt")
DRV_KT2 = DRV_KT1 + 1
DRV_N1 = DRIVE.offset("n")
DRV_N2 = DRV_N1 + 1
DRV_ETA1 = DRIVE.offset("eta")
DRV_ETA2 = DRV_ETA1 + 1
DRV_ICONT1 = DRIVE.offset("icont")
DRV_ICONT2 = DRV_ICONT1 + 1
DRV_IPEAK1 = DRIVE.offset("ipeak")
DRV_IPEAK2 = DRV_IPEAK1 + 1
DRV_I2T1 = DRIVE.offset("i2t")
DRV_I2T2 = DRV_I2T1 + 1
DRV_BV1 = DRIVE.offset("bv")
DRV_BV2 = DRV_BV1 + 1
DRV_FC1 = DRIVE.offset("fc")
DRV_FC2 = DRV_FC1 + 1
DRV_DIR1 = DRIVE.offset("dir")
DRV_DIR2 = DRV_DIR1 + 1
DRV_RES1 = DRIVE.offset("res")
DRV_RES2 = DRV_RES1 + 1
DRV_VBUS = DRIVE.offset("vbus")
DRV_VEPS = DRIVE.offset("veps")
DRV_NOISE = DRIVE.offset("noise")
DRV_DT = DRIVE.offset("dt")
DRV_NSUB = DRIVE.offset("nsub")
DRV_BRAKE_HOLD1 = DRIVE.offset("brake_hold")
DRV_BRAKE_HOLD2 = DRV_BRAKE_HOLD1 + 1
DRV_BRAKE_SLIP1 = DRIVE.offset("brake_slip")
DRV_BRAKE_SLIP2 = DRV_BRAKE_SLIP1 + 1
DRV_BRAKE_REL1 = DRIVE.offset("brake_rel")
DRV_BRAKE_REL2 = DRV_BRAKE_REL1 + 1
DRV_BRAKE_ENG1 = DRIVE.offset("brake_eng")
DRV_BRAKE_ENG2 = DRV_BRAKE_ENG1 + 1
DRV_CLOCK = DRIVE.offset("clock")
DRV_SIZE = DRIVE.size

# ---- X: mutable state (float64). Per joint as above:
FPGA_STATE = Layout("FPGA emulation state X", (
    Field("q", 2, "rad", "joint angles, controller coordinates"),
    Field("dq", 2, "rad/s", "joint velocities"),
    Field("i", 2, "A", "motor currents (A, motor sign)"),
    Field("s", 2, "V", "PI integrator, bounded by +-VBUS"),
    Field("i2t", 2, "A^2 s", "I^2 t used, integral of (i_sp^2 - ICONT^2) dt kept >= 0; folded back at "
          "DRV_I2T"),
    Field("nstep", 1, "-", "substeps done since new_state (whole number; virtual time = NSTEP * DT exactly)"),
    Field("dt", 1, "s", "fpga_dt, kept in the state for ideal_step_period, which receives no D"),
    Field("brake_cmd", 1, "-", "input register: 1.0 = release the brakes (coil energised), 0.0 = engage "
          "(spring)"),
    Field("brake_latch", 1, "-", "the command seen in the previous period (a change restarts the timer)"),
    Field("brake_timer", 1, "s", "time since the command last changed"),
    Field("brake", 2, "-", "1.0 while joint 1's brake is engaged (clamping), 0.0 released"),
    # Hall counting (docs/FPGA.md "Halls"), per joint:
    Field("bin", 2, "-", "the hall bin the motor angle is in, floor(DIR q / RES) (whole number): what edges "
          "change"),
    Field("offset", 2, "-", "counts the counter is off the bin by, from edges it missed (hall fault "
          "'missing')"),
    Field("edge_t", 2, "s", "FPGA time of the last counted edge (s, whole clock ticks); NaN before the "
          "first"),
    Field("edge_b", 2, "-", "the count boundary that edge crossed, in counts of DIR q / RES (counter's "
          "view)"),
    Field("edge_new", 2, "-", "1.0 if that edge was counted in the last period (what `sense` reports), else "
          "0.0"),
    # Fault and timing registers, written by whoever drives the emulation (the offline simulator's sweeps):
    Field("miss", 2, "-", "the next X_MISS edges are not counted (a missing count each; whole number, "
          "counts down)"),
    Field("hold", 2, "-", "1.0: the count and edge registers read frozen (a stuck count); 0.0 reads them "
          "live"),
    Field("late", 1, "-", "substeps of the next period during which the previous setpoint still applies (RT "
          "jitter)"),
    Field("iref_old", 2, "A", "the setpoints of the last period, applied during the late substeps"),
    Field("patient_t0", 1, "s", "virtual time at which the patient model's clock reads 0 (its hand joined "
          "then)"),
))
X_Q1 = FPGA_STATE.offset("q")
X_Q2 = X_Q1 + 1
X_DQ1 = FPGA_STATE.offset("dq")
X_DQ2 = X_DQ1 + 1
X_I1 = FPGA_STATE.offset("i")
X_I2 = X_I1 + 1
X_S1 = FPGA_STATE.offset("s")
X_S2 = X_S1 + 1
X_I2T1 = FPGA_STATE.offset("i2t")
X_I2T2 = X_I2T1 + 1
X_NSTEP = FPGA_STATE.offset("nstep")
X_DT = FPGA_STATE.offset("dt")
X_BRAKE_CMD = FPGA_STATE.offset("brake_cmd")
X_BRAKE_LATCH = FPGA_STATE.offset("brake_latch")
X_BRAKE_TIMER = FPGA_STATE.offset("brake_timer")
X_BRAKE1 = FPGA_STATE.offset("brake")
X_BRAKE2 = X_BRAKE1 + 1
X_BIN1 = FPGA_STATE.offset("bin")
X_BIN2 = X_BIN1 + 1
X_OFFSET1 = FPGA_STATE.offset("offset")
X_OFFSET2 = X_OFFSET1 + 1
X_EDGE_T1 = FPGA_STATE.offset("edge_t")
X_EDGE_T2 = X_EDGE_T1 + 1
X_EDGE_B1 = FPGA_STATE.offset("edge_b")
X_EDGE_B2 = X_EDGE_B1 + 1
X_EDGE_NEW1 = FPGA_STATE.offset("edge_new")
X_EDGE_NEW2 = X_EDGE_NEW1 + 1
X_MISS1 = FPGA_STATE.offset("miss")
X_MISS2 = X_MISS1 + 1
X_HOLD1 = FPGA_STATE.offset("hold")
X_HOLD2 = X_HOLD1 + 1
X_LATE = FPGA_STATE.offset("late")
X_IREF_OLD1 = FPGA_STATE.offset("iref_old")
X_IREF_OLD2 = X_IREF_OLD1 + 1
X_PATIENT_T0 = FPGA_STATE.offset("patient_t0")
X_SIZE = FPGA_STATE.size

# ---- M: measurement written at the end of each period.
MEASUREMENT = Layout("FPGA measurement M", (
    Field("count", 2, "-", "hall counts since homing at q = 0: X_BIN + X_OFFSET (floor(DIR q / RES) with no "
          "missed edge)"),
    Field("i", 2, "A", "measured motor current at the end of the period (A, motor sign, noise included)"),
    Field("v", 2, "V", "voltage applied during the last substep"),
    Field("fx", 1, "N", "handle force sensor, base frame = f_ext, x"),
    Field("fy", 1, "N", "handle force sensor, base frame = f_ext, y"),
    Field("vsat", 2, "-", "1.0 if the voltage saturated at +-VBUS in any substep of the period"),
    Field("isat", 2, "-", "1.0 if the current setpoint was clamped (peak or folded-back limit) in the "
          "period"),
    Field("fold", 2, "-", "1.0 if the current limit is folded back to continuous (I^2 t budget spent)"),
    Field("q", 2, "rad", "true joint angles: logging and metrics only, never feedback"),
    Field("dq", 2, "rad/s", "true joint velocities: logging and metrics only"),
    Field("t", 1, "s", "virtual time at the end of the period"),
    Field("vmean", 2, "V", "mean applied voltage over the period: what the PWM duty accumulator of an FPGA "
          "holds"),
    Field("imean", 2, "A", "mean motor current over the period (A, exact: the sum of the substeps' exact "
          "means)"),
    Field("brake", 2, "-", "1.0 if the joint's brake is engaged at the end of the period, else 0.0"),
    Field("edge_q", 2, "rad", "angle of the last hall edge counted in this period (rad, the boundary it "
          "crossed); NaN: none"),
    Field("edge_age", 2, "s", "time from that edge to the end of the period (s, FPGA clock resolution); "
          "NaN: none"),
))
M_COUNT1 = MEASUREMENT.offset("count")
M_COUNT2 = M_COUNT1 + 1
M_I1 = MEASUREMENT.offset("i")
M_I2 = M_I1 + 1
M_V1 = MEASUREMENT.offset("v")
M_V2 = M_V1 + 1
M_FX = MEASUREMENT.offset("fx")
M_FY = MEASUREMENT.offset("fy")
M_VSAT1 = MEASUREMENT.offset("vsat")
M_VSAT2 = M_VSAT1 + 1
M_ISAT1 = MEASUREMENT.offset("isat")
M_ISAT2 = M_ISAT1 + 1
M_FOLD1 = MEASUREMENT.offset("fold")
M_FOLD2 = M_FOLD1 + 1
M_Q1 = MEASUREMENT.offset("q")
M_Q2 = M_Q1 + 1
M_DQ1 = MEASUREMENT.offset("dq")
M_DQ2 = M_DQ1 + 1
M_T = MEASUREMENT.offset("t")
M_VMEAN1 = MEASUREMENT.offset("vmean")
M_VMEAN2 = M_VMEAN1 + 1
M_IMEAN1 = MEASUREMENT.offset("imean")
M_IMEAN2 = M_IMEAN1 + 1
M_BRAKE1 = MEASUREMENT.offset("brake")
M_BRAKE2 = M_BRAKE1 + 1
M_EDGE_Q1 = MEASUREMENT.offset("edge_q")
M_EDGE_Q2 = M_EDGE_Q1 + 1
M_EDGE_AGE1 = MEASUREMENT.offset("edge_age")
M_EDGE_AGE2 = M_EDGE_AGE1 + 1
M_SIZE = MEASUREMENT.size


def _pi_gains(resistance: float, inductance: float, bandwidth: float, h: float) -> tuple[float, float]:
    """(KP, KI) of the current PI: pole-zero cancellation, done exactly in discrete time.

    The continuous design Kp = 2 pi f L, Ki = 2 pi f R cancels the R-L pole and leaves a first-order
    loop of bandwidth f; run as-is at 20 kHz it comes out 8 % fast at 500 Hz. Here the PI zero sits
    on the sampled plant pole exp(-R h / L) and the closed-loop pole on exp(-2 pi f h), so the step
    response is 1 - exp(-2 pi f t) at every sample. Both gains tend to 2 pi f L and 2 pi f R as h -> 0.
    """
    one_minus_p = -math.expm1(-2.0 * math.pi * bandwidth * h)
    one_minus_a = -math.expm1(-resistance * h / inductance)
    return resistance * one_minus_p / one_minus_a, resistance * one_minus_p / h


def pack_drive(params: ItbotParams | None = None) -> np.ndarray:
    """The actuator chain of both joints as the flat vector D that `step_period` reads."""
    p = params or DEFAULT_PARAMS
    h = p.timing.fpga_dt
    amp = p.amplifier
    D = np.zeros(DRV_SIZE)
    for k, j in enumerate(p.joints):
        one_minus_a = -math.expm1(-j.resistance * h / j.inductance)
        D[DRV_KP1 + k], D[DRV_KI1 + k] = _pi_gains(j.resistance, j.inductance, amp.current_loop_bandwidth, h)
        D[DRV_AD1 + k] = 1.0 - one_minus_a
        D[DRV_AVG1 + k] = one_minus_a * j.inductance / (j.resistance * h)
        D[DRV_INVR1 + k] = 1.0 / j.resistance
        D[DRV_KE1 + k] = j.kt
        D[DRV_KT1 + k] = j.kt
        D[DRV_N1 + k] = j.gear_ratio
        D[DRV_ETA1 + k] = j.gear_efficiency
        D[DRV_ICONT1 + k] = j.current_limit_cont
        D[DRV_IPEAK1 + k] = j.current_limit_peak
        D[DRV_I2T1 + k] = (j.current_limit_peak**2 - j.current_limit_cont**2) * amp.peak_time
        D[DRV_BV1 + k] = j.viscous_friction
        D[DRV_FC1 + k] = j.coulomb_friction
        D[DRV_DIR1 + k] = j.direction
        D[DRV_RES1 + k] = j.rad_per_count
        D[DRV_BRAKE_HOLD1 + k] = j.brake_holding_torque
        D[DRV_BRAKE_SLIP1 + k] = j.brake_holding_torque * j.brake_slip_ratio
        D[DRV_BRAKE_REL1 + k] = j.brake_release_time
        D[DRV_BRAKE_ENG1 + k] = j.brake_engage_time
    D[DRV_VBUS] = amp.bus_voltage
    D[DRV_VEPS] = FRICTION_V_EPS
    D[DRV_NOISE] = amp.current_noise
    D[DRV_DT] = h
    D[DRV_NSUB] = p.timing.substeps
    D[DRV_CLOCK] = p.timing.fpga_clock
    return D


def new_state(params: ItbotParams | None = None, q0: Sequence[float] = (0.0, 0.0),
              dq0: Sequence[float] = (0.0, 0.0), brakes_engaged: bool = False) -> np.ndarray:
    """A fresh state X: at (q0, dq0), currents and integrators zero, I^2 t budget unused (cold).

    Brakes: released and commanded released by default (a drive already in operation: the offline
    simulator and anything that never commands them see no brake at all); `brakes_engaged` gives the
    power-on state of a spring-applied brake instead, engaged and commanded engaged."""
    p = params or DEFAULT_PARAMS
    q = np.asarray(q0, dtype=float)
    dq = np.asarray(dq0, dtype=float)
    if q.shape != (2,) or dq.shape != (2,):
        raise ValueError(f"q0 and dq0 must have shape (2,), got {q.shape} and {dq.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
        raise ValueError("q0 and dq0 must be finite")
    X = np.zeros(X_SIZE)
    X[X_Q1:X_Q2 + 1] = q
    X[X_DQ1:X_DQ2 + 1] = dq
    X[X_DT] = p.timing.fpga_dt
    for k, j in enumerate(p.joints):
        X[X_BIN1 + k] = math.floor(j.direction * q[k] / j.rad_per_count)
        X[X_EDGE_T1 + k] = X[X_EDGE_B1 + k] = math.nan
    engaged = 1.0 if brakes_engaged else 0.0
    X[X_BRAKE_CMD] = X[X_BRAKE_LATCH] = 1.0 - engaged
    X[X_BRAKE1] = X[X_BRAKE2] = engaged
    X[X_BRAKE_TIMER] = 1.0  # long since the last change: nothing pending
    return X


def new_measurement() -> np.ndarray:
    """A zeroed measurement vector `meas` of length M_SIZE."""
    return np.zeros(M_SIZE)


__all__ = [name for name in tuple(globals()) if name.startswith(("DRV_", "X_", "M_"))] + [
    "DRIVE", "FPGA_STATE", "MEASUREMENT", "FRICTION_V_EPS", "new_measurement", "new_state", "pack_drive"]
