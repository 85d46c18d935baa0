"""Packed constants, state and measurement layouts of the FPGA tier (the "model" and "data" halves).

`pack_drive` turns the actuator parameters into the flat vector D the kernels read, with every
derived quantity (discretised electrics, exact discrete PI gains, the I^2 t budget) computed once
here rather than per substep. `new_state` makes the mutable vector X. The `D_*`, `X_*` and `M_*`
indices are compile-time constants in `fpga_sim.kernel`. Per-joint entries come in pairs: joint 2
sits at the joint-1 index + 1, so kernels address them as `D[D_KP1 + k]`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from model.params import DEFAULT_PARAMS, ItbotParams

FRICTION_V_EPS = 1e-3
"""Coulomb regularisation speed (rad/s, joint side); see `D_VEPS`. Not a machine parameter: a
numerical choice, small enough that friction reaches 99.5 % of its level at 10 mrad/s (under one
hall count per ms) and large enough that its slope Fc / v_eps stays far inside the explicit
stability limit 2 M / fpga_dt (30 N m s/rad against > 4000)."""

# ---- D: drive constants. Per joint (joint 1 at the index, joint 2 at index + 1):
D_KP1 = 0  # PI proportional gain (V/A): u = KP e + s, s += KI h e (+ anti-windup); see _pi_gains
D_KP2 = 1
D_KI1 = 2  # PI integral gain (V/(A s))
D_KI2 = 3
D_AD1 = 4  # exact ZOH pole of the R-L electrics over one substep, exp(-R h / L)
D_AD2 = 5
D_AVG1 = 6  # mean over a substep of the decaying part of the current, (1 - AD) L / (R h)
D_AVG2 = 7
D_INVR1 = 8  # 1 / R (1/ohm)
D_INVR2 = 9
D_KE1 = 10  # back-EMF constant (V s/rad), equal to kt in SI units
D_KE2 = 11
D_KT1 = 12  # motor torque constant (N m/A)
D_KT2 = 13
D_N1 = 14  # gear ratio (motor turns per joint turn)
D_N2 = 15
D_ETA1 = 16  # constant gear efficiency: joint torque = DIR eta N kt i whichever way power flows
D_ETA2 = 17
D_ICONT1 = 18  # continuous current limit (A)
D_ICONT2 = 19
D_IPEAK1 = 20  # peak current limit (A), available until the I^2 t budget is spent
D_IPEAK2 = 21
D_I2T1 = 22  # I^2 t budget (IPEAK^2 - ICONT^2) peak_time (A^2 s): peak_time at the peak from cold
D_I2T2 = 23
D_BV1 = 24  # viscous friction, joint side (N m s/rad)
D_BV2 = 25
D_FC1 = 26  # Coulomb friction level, joint side (N m)
D_FC2 = 27
D_DIR1 = 28  # wiring direction +1 / -1: motor angle = DIR N q, joint torque = DIR eta N kt i
D_DIR2 = 29
D_RES1 = 30  # joint angle per hall count, 2 pi / (6 pole_pairs N) (rad)
D_RES2 = 31
# ---- shared:
D_VBUS = 32  # bus voltage; the applied voltage is clipped to +-VBUS (V)
D_VEPS = 33  # Coulomb regularisation speed FRICTION_V_EPS (rad/s)
D_NOISE = 34  # std of the measured-current noise (A); 0 = exact samples
D_DT = 35  # FPGA substep fpga_dt (s)
D_NSUB = 36  # substeps per RT period (whole number)
# ---- holding brakes, per joint as above (0 holding torque = no brake fitted):
D_BRAKE_HOLD1 = 37  # static holding torque at the joint (N m): a stuck joint stays stuck up to this
D_BRAKE_HOLD2 = 38
D_BRAKE_SLIP1 = 39  # kinetic torque while the joint slips against the engaged brake (N m)
D_BRAKE_SLIP2 = 40
D_BRAKE_REL1 = 41  # release delay: coil energised -> brake open (s)
D_BRAKE_REL2 = 42
D_BRAKE_ENG1 = 43  # engage delay: coil off -> springs clamp (s)
D_BRAKE_ENG2 = 44
D_CLOCK = 45  # FPGA clock that timestamps the hall edges (Hz); edge times are whole ticks of it
D_SIZE = 46

# ---- X: mutable state (float64). Per joint as above:
X_Q1 = 0  # joint angles (rad), controller coordinates
X_Q2 = 1
X_DQ1 = 2  # joint velocities (rad/s)
X_DQ2 = 3
X_I1 = 4  # motor currents (A, motor sign)
X_I2 = 5
X_S1 = 6  # PI integrator (V), bounded by +-VBUS
X_S2 = 7
X_I2T1 = 8  # I^2 t used, integral of (i_sp^2 - ICONT^2) dt kept >= 0 (A^2 s); folded back at D_I2T
X_I2T2 = 9
X_NSTEP = 10  # substeps done since new_state (whole number; virtual time = NSTEP * DT exactly)
X_DT = 11  # fpga_dt (s), kept in the state for ideal_step_period, which receives no D
X_BRAKE_CMD = 12  # input register: 1.0 = release the brakes (coil energised), 0.0 = engage (spring)
X_BRAKE_LATCH = 13  # the command seen in the previous period (a change restarts the timer)
X_BRAKE_TIMER = 14  # time since the command last changed (s)
X_BRAKE1 = 15  # 1.0 while joint 1's brake is engaged (clamping), 0.0 released
X_BRAKE2 = 16
# Hall counting (docs/FPGA.md "Halls"), per joint:
X_BIN1 = 17  # the hall bin the motor angle is in, floor(DIR q / RES) (whole number): what edges change
X_BIN2 = 18
X_OFFSET1 = 19  # counts the counter is off the bin by, from edges it missed (hall fault "missing")
X_OFFSET2 = 20
X_EDGE_T1 = 21  # FPGA time of the last counted edge (s, whole clock ticks); NaN before the first
X_EDGE_T2 = 22
X_EDGE_B1 = 23  # the count boundary that edge crossed, in counts of DIR q / RES (counter's view)
X_EDGE_B2 = 24
X_EDGE_NEW1 = 25  # 1.0 if that edge was counted in the last period (what `sense` reports), else 0.0
X_EDGE_NEW2 = 26
# Fault and timing registers, written by whoever drives the emulation (the offline simulator's sweeps):
X_MISS1 = 27  # the next X_MISS edges are not counted (a missing count each; whole number, counts down)
X_MISS2 = 28
X_HOLD1 = 29  # 1.0: the count and edge registers read frozen (a stuck count); 0.0 reads them live
X_HOLD2 = 30
X_LATE = 31  # substeps of the next period during which the previous setpoint still applies (RT jitter)
X_IREF_OLD1 = 32  # the setpoints of the last period (A), applied during the late substeps
X_IREF_OLD2 = 33
X_PATIENT_T0 = 34  # virtual time (s) at which the patient model's clock reads 0 (its hand joined then)
X_SIZE = 35

# ---- M: measurement written at the end of each period.
M_COUNT1 = 0  # hall counts since homing at q = 0: X_BIN + X_OFFSET (floor(DIR q / RES) with no missed edge)
M_COUNT2 = 1
M_I1 = 2  # measured motor current at the end of the period (A, motor sign, noise included)
M_I2 = 3
M_V1 = 4  # voltage applied during the last substep (V)
M_V2 = 5
M_FX = 6  # handle force sensor, base frame (N) = f_ext
M_FY = 7
M_VSAT1 = 8  # 1.0 if the voltage saturated at +-VBUS in any substep of the period
M_VSAT2 = 9
M_ISAT1 = 10  # 1.0 if the current setpoint was clamped (peak or folded-back limit) in the period
M_ISAT2 = 11
M_FOLD1 = 12  # 1.0 if the current limit is folded back to continuous (I^2 t budget spent)
M_FOLD2 = 13
M_Q1 = 14  # true joint angles (rad): logging and metrics only, never feedback
M_Q2 = 15
M_DQ1 = 16  # true joint velocities (rad/s): logging and metrics only
M_DQ2 = 17
M_T = 18  # virtual time at the end of the period (s)
M_VMEAN1 = 19  # mean applied voltage over the period (V): what the PWM duty accumulator of an FPGA holds
M_VMEAN2 = 20
M_IMEAN1 = 21  # mean motor current over the period (A, exact: the sum of the substeps' exact means)
M_IMEAN2 = 22
M_BRAKE1 = 23  # 1.0 if the joint's brake is engaged at the end of the period, else 0.0
M_BRAKE2 = 24
M_EDGE_Q1 = 25  # angle of the last hall edge counted in this period (rad, the boundary it crossed); NaN: none
M_EDGE_Q2 = 26
M_EDGE_AGE1 = 27  # time from that edge to the end of the period (s, FPGA clock resolution); NaN: none
M_EDGE_AGE2 = 28
M_SIZE = 29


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
    D = np.zeros(D_SIZE)
    for k, j in enumerate(p.joints):
        one_minus_a = -math.expm1(-j.resistance * h / j.inductance)
        D[D_KP1 + k], D[D_KI1 + k] = _pi_gains(j.resistance, j.inductance, amp.current_loop_bandwidth, h)
        D[D_AD1 + k] = 1.0 - one_minus_a
        D[D_AVG1 + k] = one_minus_a * j.inductance / (j.resistance * h)
        D[D_INVR1 + k] = 1.0 / j.resistance
        D[D_KE1 + k] = j.kt
        D[D_KT1 + k] = j.kt
        D[D_N1 + k] = j.gear_ratio
        D[D_ETA1 + k] = j.gear_efficiency
        D[D_ICONT1 + k] = j.current_limit_cont
        D[D_IPEAK1 + k] = j.current_limit_peak
        D[D_I2T1 + k] = (j.current_limit_peak**2 - j.current_limit_cont**2) * amp.peak_time
        D[D_BV1 + k] = j.viscous_friction
        D[D_FC1 + k] = j.coulomb_friction
        D[D_DIR1 + k] = j.direction
        D[D_RES1 + k] = j.rad_per_count
        D[D_BRAKE_HOLD1 + k] = j.brake_holding_torque
        D[D_BRAKE_SLIP1 + k] = j.brake_holding_torque * j.brake_slip_ratio
        D[D_BRAKE_REL1 + k] = j.brake_release_time
        D[D_BRAKE_ENG1 + k] = j.brake_engage_time
    D[D_VBUS] = amp.bus_voltage
    D[D_VEPS] = FRICTION_V_EPS
    D[D_NOISE] = amp.current_noise
    D[D_DT] = h
    D[D_NSUB] = p.timing.substeps
    D[D_CLOCK] = p.timing.fpga_clock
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


__all__ = [name for name in tuple(globals()) if name[:2] in ("D_", "X_", "M_")] + [
    "FRICTION_V_EPS", "new_measurement", "new_state", "pack_drive"]
