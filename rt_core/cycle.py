"""The RT daemon's 1 ms cycle: one compiled call that takes only preallocated arrays and scalars.

`rt_cycle` runs, in this order: sensor sanity -> measurement (SENS_Q*, never SENS_TRUE_*) -> the
reference of the current mode (hold, task sample, smooth stop; the estimate when torque is off) ->
the therapy mode's law reference (`rt_core.therapy`; the reference itself in passive tracking) ->
`rt_core.control.control_step` -> safety checks (`rt_core.safety`) -> mode transitions (e-stop flag,
task / stop progress, at most one mailbox command) -> torque output (zero in the same cycle a fault or
e-stop is latched; a fault of `hold_faults` instead stops smoothly and holds) -> telemetry row ->
`ring_write_k`. It never allocates, logs or does I/O.

All mutable daemon state lives in one float64 vector D (layout `D_*` below); limits in L
(`rt_core.safety.L_*`). Commands reach the cycle through a mailbox inside D: the command thread writes
the arguments (and any staged arrays), then `D_CMD_ID`, then `D_CMD`; the cycle takes the command at
its end (so mode checks and the change are atomic at the cycle boundary), writes the `D_ACK_*` fields,
then `D_ACK_ID`, then clears `D_CMD`. `RtBuffers` allocates everything and wraps that handshake for
the daemon and for the tests. docs/STATE_MACHINE.md describes states, transitions and faults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import types
from numba.extending import intrinsic

from rt_core.control import (
    K_KD,
    K_KIND,
    K_KP,
    K_MODEL,
    O_DHAT,
    O_DQHAT,
    O_INNOV,
    O_IREF,
    O_QHAT,
    O_SAT,
    O_SIZE,
    O_TAU,
    O_TAU_RAW,
    Z_AGE,
    Z_EDGE,
    Z_FX,
    Z_SIZE,
    ControllerConfig,
    control_step,
    new_controller_state,
    pack_controller,
)
from rt_core.dfk import S_X
from rt_core.effort import EF_SIZE, W_SIZE, EffortConfig, effort_step_k, pack_effort
from rt_core.jit import njit
from rt_core.model import P_SIZE, fk_k, jacobian_k, mass_k, solve_mass_k
from rt_core.params import ItbotParams
from rt_core.plant import (
    ACT_BRAKE,
    ACT_SIZE,
    BRAKE_ENGAGED,
    BRAKE_RELEASED,
    EFFORT_CURRENT,
    FAULT_BRAKE,
    SENS_BRAKE1,
    SENS_DQ1,
    SENS_EDGE_AGE1,
    SENS_EDGE_Q1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_FRESH,
    SENS_FX,
    SENS_IMEAN1,
    SENS_Q1,
    SENS_STATUS1,
    SENS_TRUE_Q1,
    SENS_VOLT1,
    STATUS_FAULT,
    new_sensors,
)
from rt_core.protocol import (
    MODE_ENABLED,
    MODE_ESTOP,
    MODE_FAULT,
    MODE_FREE_DRIVE,
    MODE_IDLE,
    MODE_RUNNING,
    MODE_STOPPING,
)
from rt_core.safety import (
    F_DEADLINE,
    F_ESTIMATOR,
    F_FOLLOWING,
    F_HEARTBEAT,
    F_INNOVATION,
    F_JOINT_LIMIT,
    F_PLANT_FAULT,
    F_PLANT_SILENT,
    F_SATURATION,
    F_SENSOR_INVALID,
    F_SENSOR_STUCK,
    F_SPEED_MISMATCH,
    F_VELOCITY,
    F_WATCHDOG,
    FREE_DRIVE_OVERSPEED_DAMPING,
    L_ALIVE_N,
    L_BRAKE_ENG_N,
    L_BRAKE_FITTED,
    L_BRAKE_REL_N,
    L_BRAKE_TIMEOUT_N,
    L_CAT1_MASK,
    L_DECEL,
    L_DQMAX,
    L_DT,
    L_EMF_IND,
    L_EMF_K,
    L_EMF_R,
    L_EMF_RUNC,
    L_EMF_TOL,
    L_EMF_TRAVEL,
    L_FD_DAMP,
    L_FD_JOINT_B,
    L_FD_JOINT_K,
    L_FD_SPEED,
    L_FD_WALL_B,
    L_FD_WALL_K,
    L_FOLLOW,
    L_HB_TIMEOUT,
    L_HOLD_MASK,
    L_HOLD_SPEED,
    L_INNOV,
    L_MISS_N,
    L_PERIOD_NS,
    L_QMAX,
    L_QMIN,
    L_QRANGE,
    L_RAMP_N,
    L_REC_MARGIN,
    L_SAT_N,
    L_SETTLE_N,
    L_SILENT_N,
    L_START_TOL,
    L_STOP_MIN,
    L_STUCK,
    L_WATCHDOG_NS,
    L_WS,
    SafetyConfig,
    pack_limits,
)
from rt_core.telemetry import (
    DEFAULT_SLOTS,
    T_DDQREF1,
    T_DHAT1,
    T_DQHAT1,
    T_DQREF1,
    T_EXEC_US,
    T_FAULT,
    T_FX,
    T_IMEAS1,
    T_IREF1,
    T_LATE_US,
    T_MODE,
    T_PERIOD_US,
    T_Q1,
    T_QHAT1,
    T_QREF1,
    T_QTRUE1,
    T_SLOT,
    T_T,
    T_TAU1,
    T_TAUP1,
    T_THERAPY,
    T_X,
    T_XREF,
    new_ring,
    new_row,
    ring_write_k,
)
from rt_core.therapy import (
    TW_ASSIST,
    TW_ERROR,
    TW_MODE,
    TW_RESIST,
    TW_SIZE,
    TherapyConfig,
    new_therapy_state,
    pack_therapy,
    therapy_law_k,
)
from rt_core.trajectory import REF_SIZE

# ------------------------------------------------------------------ daemon state vector D (float64)
D_MODE = 0  # protocol MODE_* code
D_SEQ = 1  # cycles run = seq of the next cycle
D_T = 2  # daemon time of the last cycle (s)
D_FAULT = 3  # latched fault code (rt_core.safety.F_*), 0 = none; kept until reset
D_FAULT_JOINT = 4  # its joint (1, 2; 0 = not joint-specific)
D_FAULT_VALUE = 5  # the offending value (unit of the check)
D_FAULT_LIMIT = 6  # the limit it broke
D_FAULT_SEQ = 7  # cycle that latched it
D_FAULT_LATER = 8  # later fault events (a check going from clear to tripped) since the latch
D_FAULT_SEEN = 9  # bitmask (1 << code) of every code seen since the latch
D_ACTIVE = 10  # bitmask of the checks tripping in the last cycle (for edge detection)
D_FAULTS_TOTAL = 11  # faults latched since start
D_ESTOP_REQ = 12  # set to 1 by the command thread; the next cycle latches ESTOP and clears it
D_ESTOP_SEQ = 13  # cycle that took the last e-stop request
D_ESTOP_COUNT = 14  # e-stop requests taken
D_CMD = 15  # mailbox: pending command (CMD_*), 0 = empty
D_CMD_ID = 16  # its id (increasing)
D_CMD_ARG = 17  # 2 arguments
D_ACK_ID = 19  # id of the last command taken (written after the other D_ACK_* fields)
D_ACK_CODE = 20  # ACK_*
D_ACK_REASON = 21  # R_* when rejected
D_ACK_JOINT = 22  # joint the reason is about (0 = none)
D_ACK_VALUE = 23  # value the reason is about
D_ACK_LIMIT = 24  # limit the reason is about
D_ACK_SEQ = 25  # cycle that took the command
D_HB_ARMED = 26  # 1 while the deadman is armed (command thread arms, the cycle disarms when it trips)
D_HB_DEADLINE = 27  # daemon time (s) by which the next heartbeat is due
D_EST_INIT = 28  # 1 once the filter was started from a fresh measurement
D_EST_N = 29  # fresh samples since then
D_STALE_RUN = 30  # consecutive cycles without a fresh sample
D_FRESH_N = 31  # fresh samples since the plant was last silent for silence_cycles (liveness)
D_SAT_RUN = 32  # 2: consecutive saturated cycles per joint
D_MISS_RUN = 34  # consecutive missed deadlines
D_HOLD = 35  # 2: position held in ENABLED (rad)
D_REF_IDX = 37  # row of the active table used in the next RUNNING cycle
D_REF_SEL = 38  # 1: the cycle took the staged table; the caller makes it the active one (promote)
D_TASK = 39  # 1 while a task (or the smooth stop that ends it) is running
D_LIFTED = 40  # 1 while the running task has its limits lifted (no soft-limit check)
D_STOP_K = 41  # cycle index (1..N) of the smooth stop used in the next STOPPING cycle
D_STOP_N = 42  # cycles of the smooth stop
D_STOP_C = 43  # 10: quartic coefficients c0..c4 per joint
D_RAMP_K = 53  # gain ramp: cycles done
D_RAMP_N = 54  # gain ramp: cycles in total
D_GAIN_FROM = 55  # 4: kp1, kp2, kd1, kd2 at the start of the ramp
D_GAIN_TO = 59  # 4: kp1, kp2, kd1, kd2 at its end
D_REF = 63  # 6: reference of the last cycle [q1, dq1, ddq1, q2, dq2, ddq2] (control_step's ref)
D_Z = 69  # Z_SIZE: measurement record fed to the filter in the last cycle (rt_core.control Z_*)
D_DQM = 77  # 2: control_step's dq_meas: SENS_DQ* of a valid sample (NaN unless the plant measures speed)
D_TRIP = 79  # scratch of the checks: first code, joint, value, limit, bitmask of this cycle
D_STILL_Q = 84  # 2: last measured angle per joint that differed from the one before (rad)
D_STILL_TRAVEL = 86  # 2: reference travel since that reading changed, while torque is on (rad)
D_EMF_IPREV = 88  # 2: motor current at the end of the previous period (A), for L di/dt
D_EMF_PREV = 90  # 1 if the previous cycle delivered a fresh current sample (D_EMF_IPREV is its end value)
D_EMF_POS = 91  # 2: CUSUM of (back-EMF speed - estimate - tolerance) dt, clipped at 0 (rad)
D_EMF_NEG = 93  # 2: the same for the other sign
D_FAULT_HOLD = 95  # 1 while a latched fault of hold_faults keeps the torque on: its smooth stop, then holding
D_BRAKE_PHASE = 96  # BRAKE_* below: where the holding brakes are in their release / engage sequence
D_BRAKE_N = 97  # cycles since that phase began
D_BRAKE_KEEP = 98  # 1 while IDLE keeps the torque after `disable` until the brakes clamp (then 0)
D_FAULT_CAT1 = 99  # 1 when the held fault's stop ends with the brakes, then torque off (Category 1)
D_RECOVERY = 100  # 1 while enabled in recovery mode (a joint was outside its soft limits at enable)
D_QLO = 101  # 2: recovery mode: the lower joint bounds in force (rad), ratcheting in towards the soft limit
D_QHI = 103  # 2: recovery mode: the upper joint bounds in force (rad)
D_SLOT = 105  # scheduled cycle (grid slot) of this cycle, set before the call: slot - seq = cycles skipped
D_EFFORT = 106  # W_SIZE: the patient-effort estimate's smoothing state (rt_core.effort W_* layout)
D_THERAPY = D_EFFORT + W_SIZE  # TW_SIZE: the therapy mode in force and its law's state (rt_core.therapy TW_*)
D_TH_REQ = D_THERAPY + TW_SIZE  # 4: a therapy request (mode code, bound, damping, force) for CMD_THERAPY
D_TH_REQ_SET = D_TH_REQ + 4  # 1: the next CMD_START takes the request in D_TH_REQ too (a task's mode)
D_LAW = D_TH_REQ_SET + 1  # 6: the reference handed to the FBC law, shaped by the therapy mode
D_SIZE = D_LAW + REF_SIZE

# holding-brake sequence (D_BRAKE_PHASE): released only while the drives hold torque, engaged before
# the torque is dropped (except Category 0 stops, which drop it at once and let the brakes catch up)
BRAKE_ENGAGED_PHASE, BRAKE_RELEASING, BRAKE_RELEASED_PHASE, BRAKE_ENGAGING = range(4)
BRAKE_PHASE_NAMES = ("engaged", "releasing", "released", "engaging")

# mailbox commands, acknowledgements and rejection reasons
CMD_ENABLE, CMD_DISABLE, CMD_START, CMD_STOP, CMD_RESET, CMD_SET_GAINS, CMD_SET_CONTROLLER = range(1, 8)
CMD_FREE_DRIVE_ON, CMD_FREE_DRIVE_OFF = 8, 9
CMD_THERAPY = 10
CMD_MODES = {  # where the cycle accepts each command (the protocol's expectation, enforced here)
    CMD_ENABLE: (MODE_IDLE,), CMD_DISABLE: (MODE_ENABLED,), CMD_START: (MODE_ENABLED,),
    CMD_STOP: (MODE_RUNNING, MODE_STOPPING), CMD_RESET: (MODE_FAULT, MODE_ESTOP),
    CMD_SET_GAINS: (MODE_IDLE, MODE_ENABLED, MODE_RUNNING), CMD_SET_CONTROLLER: (MODE_IDLE, MODE_ENABLED),
    CMD_FREE_DRIVE_ON: (MODE_ENABLED,), CMD_FREE_DRIVE_OFF: (MODE_FREE_DRIVE,),
    CMD_THERAPY: (MODE_IDLE, MODE_ENABLED, MODE_RUNNING, MODE_STOPPING),
}
TORQUE_MODES = (MODE_ENABLED, MODE_RUNNING, MODE_STOPPING, MODE_FREE_DRIVE)  # torque commanded (also in a
# holding FAULT and the tail of a disable)
ACK_OK, ACK_INVALID_STATE, ACK_REJECTED = 1, 2, 3
R_NONE = 0
R_NOT_SETTLED = 1  # enable: the estimator has not seen settle_time of data yet
R_PLANT_NOT_ALIVE = 2  # enable / reset: fewer than alive_cycles fresh samples since the plant was silent
R_CAUSE_PERSISTS = 3  # reset: an always-on check (value = its code) still trips in this cycle
R_JUST_LATCHED = 4  # reset: the fault was latched in the very cycle that took the reset
R_LATE = 5  # reset of DEADLINE_MISSED: the loop is still missing its deadlines
R_OUT_OF_LIMITS = 6  # enable: a joint is outside its soft limits
R_MOVED = 7  # start: the robot moved away from where the task was planned
R_BAD_TABLE = 8  # start: the staged table is empty or malformed
_RESET_CLEARS = (1 << F_ESTIMATOR) | (1 << F_INNOVATION)  # reset restarts the filter: not a persisting cause

@intrinsic
def _fence(typingctx: Any) -> Any:
    """A sequentially consistent fence: the mailbox arguments are read only after D_CMD, and the
    acknowledgement fields are visible before D_ACK_ID (the compiler may not reorder across it)."""

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return types.void(), codegen


# ------------------------------------------------------------------ smooth stop (free-end quartic)


@njit
def _peak_accel(a0: float, c3: float, c4: float, T: float) -> float:
    """max |a(t)| on [0, T] of a(t) = a0 + 6 c3 t + 12 c4 t^2 (a(T) = 0 by construction)."""
    peak = abs(a0)
    if c4 != 0.0:
        ts = -c3 / (4.0 * c4)
        if 0.0 < ts < T:
            peak = max(peak, abs(a0 + 6.0 * c3 * ts + 12.0 * c4 * ts * ts))
    return peak


@njit
def _quartic(p0: float, v0: float, a0: float, T: float) -> tuple[float, float, float, float, float]:
    """Coefficients of the minimum-jerk stop with a free end: p, v, a given at 0, v = a = 0 at T.

    Minimising the integrated squared jerk with the end position free gives p^(5)(T) = 0, i.e. a
    quartic: c0 = p0, c1 = v0, c2 = a0/2, c3 = -(2 a0/(3T) + v0/T^2), c4 = (v0 + a0 T/2)/(2 T^3).
    From rest at a0 = 0 it travels v0 T/2 with peak deceleration 1.5 |v0| / T.
    """
    return (p0, v0, 0.5 * a0, -(2.0 * a0 / (3.0 * T) + v0 / (T * T)), (v0 + 0.5 * a0 * T) / (2.0 * T ** 3))


@njit
def plan_stop(D: np.ndarray, L: np.ndarray, p1: float, v1: float, a1: float, p2: float, v2: float,
              a2: float) -> None:
    """Plan a smooth stop of both joints from (p, v, a) to rest, one duration for both (the path keeps
    its shape): the shortest whole number of periods, at least stop_min_time, whose peak deceleration
    stays within stop_deceleration (or within the starting |a| if that is larger already)."""
    dt = L[L_DT]
    decel = L[L_DECEL]
    T = max(L[L_STOP_MIN], 1.5 * max(abs(v1), abs(v2)) / decel, dt)
    n = 1
    for _ in range(200):
        n = max(1, int(math.ceil(T / dt - 1e-9)))
        Tn = n * dt
        c1 = _quartic(p1, v1, a1, Tn)
        c2 = _quartic(p2, v2, a2, Tn)
        ok1 = _peak_accel(a1, c1[3], c1[4], Tn) <= max(decel, abs(a1)) * (1.0 + 1e-9)
        ok2 = _peak_accel(a2, c2[3], c2[4], Tn) <= max(decel, abs(a2)) * (1.0 + 1e-9)
        if ok1 and ok2:
            break
        T = Tn * 1.1
    Tn = n * dt
    for j in range(2):
        c = _quartic(p1, v1, a1, Tn) if j == 0 else _quartic(p2, v2, a2, Tn)
        for i in range(5):
            D[D_STOP_C + 5 * j + i] = c[i]
    D[D_STOP_N] = n
    D[D_STOP_K] = 1


@njit
def stop_sample(D: np.ndarray, j: int, t: float) -> tuple[float, float, float]:
    """Position, velocity and acceleration of joint j's planned stop at time t from its start."""
    o = D_STOP_C + 5 * j
    c0, c1, c2, c3, c4 = D[o], D[o + 1], D[o + 2], D[o + 3], D[o + 4]
    p = c0 + t * (c1 + t * (c2 + t * (c3 + t * c4)))
    v = c1 + t * (2.0 * c2 + t * (3.0 * c3 + t * 4.0 * c4))
    a = 2.0 * c2 + t * (6.0 * c3 + t * 12.0 * c4)
    return p, v, a


# ------------------------------------------------------------------ pieces of the cycle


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
def _popcount(x: int) -> int:
    n = 0
    while x:
        x &= x - 1
        n += 1
    return n


@njit
def _torque_mode(mode: int) -> bool:
    return mode == MODE_ENABLED or mode == MODE_RUNNING or mode == MODE_STOPPING or mode == MODE_FREE_DRIVE


@njit
def _holding(D: np.ndarray, mode: int) -> bool:
    """A latched fault of hold_faults: its smooth stop, then its end point, torque on."""
    return mode == MODE_FAULT and D[D_FAULT_HOLD] != 0.0


@njit
def _disable_tail(D: np.ndarray, mode: int) -> bool:
    """IDLE after `disable`, still holding with torque until the brakes have clamped."""
    return mode == MODE_IDLE and D[D_BRAKE_KEEP] != 0.0


@njit
def _torque_on(D: np.ndarray, mode: int) -> bool:
    """Torque is commanded in the torque modes, in a FAULT that holds and in the tail of a disable."""
    return _torque_mode(mode) or _holding(D, mode) or _disable_tail(D, mode)


@njit
def _init_filter(S: np.ndarray, S0: np.ndarray, z1: float, z2: float) -> None:
    """Start the estimate from a measurement: the configured prior S0, angles = z, speed and d = 0."""
    for i in range(S.shape[0]):
        S[i] = S0[i]
    S[S_X] = z1
    S[S_X + 2] = z2


@njit
def _sense(sens: np.ndarray, S: np.ndarray, S0: np.ndarray, D: np.ndarray, L: np.ndarray) -> bool:
    """Freshness counters, filter start, and the measurement z for the filter (D_Z). A stale or
    invalid sample feeds the filter its own prediction (zero innovation: prediction only).
    Returns whether this cycle has a valid fresh measurement."""
    fresh = sens[SENS_FRESH] > 0.5
    z1 = sens[SENS_Q1]
    z2 = sens[SENS_Q1 + 1]
    valid = fresh and math.isfinite(z1) and math.isfinite(z2)
    if fresh:
        D[D_STALE_RUN] = 0.0
        D[D_FRESH_N] += 1.0
    else:
        D[D_STALE_RUN] += 1.0
        if D[D_STALE_RUN] >= L[L_SILENT_N]:
            D[D_FRESH_N] = 0.0
    if valid and D[D_EST_INIT] == 0.0:
        _init_filter(S, S0, z1, z2)
        D[D_EST_INIT] = 1.0
        D[D_EST_N] = 0.0
    if valid:
        D[D_EST_N] += 1.0
        D[D_Z] = z1
        D[D_Z + 1] = z2
    else:
        D[D_Z] = S[S_X]
        D[D_Z + 1] = S[S_X + 2]
    for j in range(2):  # "edges" measurement and force_comp (rt_core.control): a stale sample has neither
        D[D_DQM + j] = sens[SENS_DQ1 + j] if valid else math.nan  # exact speeds: the ideal plant only
        D[D_Z + Z_EDGE + j] = sens[SENS_EDGE_Q1 + j] if valid else math.nan
        D[D_Z + Z_AGE + j] = sens[SENS_EDGE_AGE1 + j] if valid else math.nan
        f = sens[SENS_FX + j]
        D[D_Z + Z_FX + j] = f if valid and math.isfinite(f) else 0.0
    return valid


@njit
def _ramp_gains(K: np.ndarray, D: np.ndarray) -> None:
    """Advance a gain ramp by one cycle (linear from D_GAIN_FROM to D_GAIN_TO)."""
    n = D[D_RAMP_N]
    if D[D_RAMP_K] >= n:
        return
    D[D_RAMP_K] += 1.0
    f = D[D_RAMP_K] / n
    for i in range(2):
        K[K_KP + i] = D[D_GAIN_FROM + i] + f * (D[D_GAIN_TO + i] - D[D_GAIN_FROM + i])
        K[K_KD + i] = D[D_GAIN_FROM + 2 + i] + f * (D[D_GAIN_TO + 2 + i] - D[D_GAIN_FROM + 2 + i])


@njit
def _set_ref(D: np.ndarray, q1: float, dq1: float, ddq1: float, q2: float, dq2: float, ddq2: float) -> None:
    D[D_REF] = q1
    D[D_REF + 1] = dq1
    D[D_REF + 2] = ddq1
    D[D_REF + 3] = q2
    D[D_REF + 4] = dq2
    D[D_REF + 5] = ddq2


@njit
def _wall(p: float, v: float, lo: float, hi: float, k: float, b: float) -> float:
    """The force (or torque) of a virtual spring-damper wall on coordinate p beyond [lo, hi]."""
    if p < lo:
        return k * (lo - p) - b * v
    if p > hi:
        return -k * (p - hi) - b * v
    return 0.0


@njit
def _overspeed(v: float, limit: float) -> float:
    """The damping torque (N m) of the speed beyond `limit`."""
    excess = abs(v) - limit
    return -math.copysign(FREE_DRIVE_OVERSPEED_DAMPING * excess, v) if excess > 0.0 else 0.0


@njit
def _free_drive_reference(D: np.ndarray, L: np.ndarray, K: np.ndarray, S: np.ndarray) -> None:
    """Free-drive: a reference that makes the FBC law a gravity- and friction-compensated damper.

    The reference is the arm's own predicted state (position and speed: no stiffness, and the
    friction feed-forward at the arm's speed); its acceleration asks for viscous damping
    (-free_drive_damping dq) plus, through M^-1, the torques of a strong damper on the speed above
    free_drive_speed and of the virtual walls of the joint ranges and the workspace box
    (spring-dampers, through J^T for the box), and cancels the
    law's compensation of the estimated disturbance (fbc_dfk): the hand's force is that disturbance,
    and the arm must yield to it, not reject it. Torque = M a + C dq + G + friction(dq)."""
    P = K[K_MODEL:K_MODEL + P_SIZE]
    q1, dq1, q2, dq2 = S[S_X], S[S_X + 1], S[S_X + 2], S[S_X + 3]
    comp = K[K_KIND] > 0.5
    damp = L[L_FD_DAMP]
    a1 = -damp * dq1 + (S[S_X + 4] if comp else 0.0)
    a2 = -damp * dq2 + (S[S_X + 6] if comp else 0.0)
    t1 = _overspeed(dq1, L[L_FD_SPEED]) + _wall(q1, dq1, L[L_QRANGE], L[L_QRANGE + 1], L[L_FD_JOINT_K],
                                                 L[L_FD_JOINT_B])
    t2 = _overspeed(dq2, L[L_FD_SPEED]) + _wall(q2, dq2, L[L_QRANGE + 2], L[L_QRANGE + 3], L[L_FD_JOINT_K],
                                                 L[L_FD_JOINT_B])
    x, y = fk_k(P, q1, q2)
    j11, j12, j21, j22 = jacobian_k(P, q1, q2)
    fx = _wall(x, j11 * dq1 + j12 * dq2, L[L_WS], L[L_WS + 1], L[L_FD_WALL_K], L[L_FD_WALL_B])
    fy = _wall(y, j21 * dq1 + j22 * dq2, L[L_WS + 2], L[L_WS + 3], L[L_FD_WALL_K], L[L_FD_WALL_B])
    t1 += j11 * fx + j21 * fy
    t2 += j12 * fx + j22 * fy
    m11, m12, m22 = mass_k(P, q2)
    w1, w2 = solve_mass_k(m11, m12, m22, t1, t2)
    _set_ref(D, q1, dq1, a1 + w1, q2, dq2, a2 + w2)


@njit
def _reference(D: np.ndarray, L: np.ndarray, K: np.ndarray, S: np.ndarray, ref: np.ndarray,
               mode: int) -> None:
    """The reference sample of this cycle into D_REF, by mode."""
    if mode == MODE_ENABLED or _disable_tail(D, mode):
        _set_ref(D, D[D_HOLD], 0.0, 0.0, D[D_HOLD + 1], 0.0, 0.0)
    elif mode == MODE_FREE_DRIVE:
        _free_drive_reference(D, L, K, S)
    elif mode == MODE_RUNNING:
        k = min(int(D[D_REF_IDX]), ref.shape[0] - 1)
        for c in range(REF_SIZE):
            D[D_REF + c] = ref[k, c]
    elif mode == MODE_STOPPING or _holding(D, mode):
        t = min(D[D_STOP_K], D[D_STOP_N]) * L[L_DT]
        p1, v1, a1 = stop_sample(D, 0, t)
        p2, v2, a2 = stop_sample(D, 1, t)
        if D[D_STOP_K] >= D[D_STOP_N]:  # the stop is over: at rest at its end point, exactly
            v1 = a1 = v2 = a2 = 0.0
        _set_ref(D, p1, v1, a1, p2, v2, a2)
    else:  # torque off: irrelevant to the plant; the prediction keeps telemetry and errors meaningful
        _set_ref(D, S[S_X], 0.0, 0.0, S[S_X + 2], 0.0, 0.0)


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


@njit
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
def _start_recovery(D: np.ndarray, L: np.ndarray, out: np.ndarray) -> None:
    """Recovery mode: the joint bounds start at the soft limits widened to where the arm is plus the
    margin, so that the arm may only move back towards the range."""
    D[D_RECOVERY] = 1.0
    for j in range(2):
        q = out[O_QHAT + j]
        D[D_QLO + j] = min(L[L_QMIN + j], q - L[L_REC_MARGIN])
        D[D_QHI + j] = max(L[L_QMAX + j], q + L[L_REC_MARGIN])


@njit
def _recovery_step(D: np.ndarray, L: np.ndarray, out: np.ndarray, torque_on: bool) -> None:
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


@njit
def _checks(sens: np.ndarray, D: np.ndarray, L: np.ndarray, out: np.ndarray, valid: bool, torque_on: bool,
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


@njit
def _latch(D: np.ndarray, L: np.ndarray, mode: int, seq: int) -> int:
    """Keep the first fault (code, joint, value, limit, seq), count later ones; returns the mode.

    A first fault whose checks are all in hold_faults, latched while torque was on, plans a smooth
    stop from the current reference and keeps the torque on (D_FAULT_HOLD); any other fault, then or
    later, ends the hold in the same cycle."""
    active = int(D[D_TRIP + 4])
    prev = int(D[D_ACTIVE])
    D[D_ACTIVE] = active
    if active == 0:
        return mode
    holdable = (active & ~int(L[L_HOLD_MASK])) == 0  # Category 2: stop, then hold
    stoppable = (active & ~(int(L[L_HOLD_MASK]) | int(L[L_CAT1_MASK]))) == 0  # Category 1 or 2
    if not stoppable:
        D[D_FAULT_HOLD] = 0.0
    elif not holdable:
        D[D_FAULT_CAT1] = 1.0  # a Category 1 fault during a hold: the hold ends with the brakes
    if D[D_FAULT] == 0.0:
        if stoppable and _torque_mode(mode):
            D[D_FAULT_HOLD] = 1.0
            D[D_FAULT_CAT1] = 0.0 if holdable else 1.0
            free = mode == MODE_FREE_DRIVE  # its reference acceleration is a damper's, not a path's
            plan_stop(D, L, D[D_REF], D[D_REF + 1], 0.0 if free else D[D_REF + 2], D[D_REF + 3], D[D_REF + 4],
                      0.0 if free else D[D_REF + 5])
            D[D_STOP_K] = 0.0  # _progress advances it to the stop's first sample in this cycle
        D[D_FAULT] = D[D_TRIP]
        D[D_FAULT_JOINT] = D[D_TRIP + 1]
        D[D_FAULT_VALUE] = D[D_TRIP + 2]
        D[D_FAULT_LIMIT] = D[D_TRIP + 3]
        D[D_FAULT_SEQ] = seq
        D[D_FAULT_LATER] = _popcount(active) - 1
        D[D_FAULT_SEEN] = active
        D[D_FAULTS_TOTAL] += 1.0
    else:
        D[D_FAULT_LATER] += _popcount(active & ~prev)
        D[D_FAULT_SEEN] = float(int(D[D_FAULT_SEEN]) | active)
    D[D_TASK] = 0.0
    return mode if mode == MODE_ESTOP else MODE_FAULT


@njit
def _progress(D: np.ndarray, ref: np.ndarray, L: np.ndarray, mode: int) -> int:
    """Advance a running task or smooth stop by one cycle; returns the mode for the next cycle."""
    if mode == MODE_RUNNING:
        k = int(D[D_REF_IDX]) + 1
        if k < ref.shape[0]:
            D[D_REF_IDX] = k
            return mode
        last = ref.shape[0] - 1  # the task's last point: hold it, or stop smoothly if still moving
        if abs(ref[last, 1]) + abs(ref[last, 2]) + abs(ref[last, 4]) + abs(ref[last, 5]) == 0.0:
            D[D_HOLD] = ref[last, 0]
            D[D_HOLD + 1] = ref[last, 3]
            D[D_TASK] = 0.0
            return MODE_ENABLED
        plan_stop(D, L, ref[last, 0], ref[last, 1], ref[last, 2], ref[last, 3], ref[last, 4], ref[last, 5])
        return MODE_STOPPING
    if _holding(D, mode):
        if D[D_STOP_K] < D[D_STOP_N]:
            D[D_STOP_K] += 1.0  # the hold's stop, then its end point for as long as the hold lasts
        return mode
    if mode == MODE_STOPPING:
        if D[D_STOP_K] < D[D_STOP_N]:
            D[D_STOP_K] += 1.0
            return mode
        T = D[D_STOP_N] * L[L_DT]
        D[D_HOLD] = stop_sample(D, 0, T)[0]
        D[D_HOLD + 1] = stop_sample(D, 1, T)[0]
        D[D_TASK] = 0.0
        return MODE_ENABLED
    return mode


@njit
def _hold_here(D: np.ndarray, L: np.ndarray, out: np.ndarray) -> int:
    """Hold where the estimate is (ENABLED), or, if it moves faster than hold_speed, stop smoothly
    from its position and speed first (STOPPING): enable, and the end of free-drive."""
    if max(abs(out[O_DQHAT]), abs(out[O_DQHAT + 1])) > L[L_HOLD_SPEED]:
        plan_stop(D, L, out[O_QHAT], out[O_DQHAT], 0.0, out[O_QHAT + 1], out[O_DQHAT + 1], 0.0)
        return MODE_STOPPING
    D[D_HOLD] = out[O_QHAT]
    D[D_HOLD + 1] = out[O_QHAT + 1]
    return MODE_ENABLED


@njit
def _take_therapy(D: np.ndarray) -> None:
    """The requested therapy mode and settings come into force; the law moves its assistance and
    resistance towards the new mode's at the transfer rate (bumpless)."""
    for i in range(4):
        D[D_THERAPY + TW_MODE + i] = D[D_TH_REQ + i]


@njit
def _therapy(TH: np.ndarray, K: np.ndarray, S: np.ndarray, D: np.ndarray, mode: int) -> None:
    """The law reference D_LAW of this cycle: shaped by the therapy mode where the reference is a hold,
    a task or a stop (ENABLED, RUNNING, STOPPING); moving back to passive in a held fault's stop and
    a disable's tail; the reference itself, at full assistance, everywhere else (free-drive has its
    own law, and with the torque off nothing is applied)."""
    W = D[D_THERAPY:D_THERAPY + TW_SIZE]
    shaped = mode == MODE_ENABLED or mode == MODE_RUNNING or mode == MODE_STOPPING
    if shaped or _holding(D, mode) or _disable_tail(D, mode):
        therapy_law_k(TH, W, K[K_MODEL:K_MODEL + P_SIZE], S[S_X:S_X + 8], D[D_REF:D_REF + REF_SIZE],
                      K[K_KIND] > 0.5, shaped, D[D_LAW:D_LAW + REF_SIZE])
        return
    W[TW_ASSIST] = 1.0
    W[TW_RESIST] = 0.0
    W[TW_ERROR] = math.nan
    for i in range(REF_SIZE):
        D[D_LAW + i] = D[D_REF + i]


@njit
def _reject(D: np.ndarray, reason: int, joint: int, value: float, limit: float) -> int:
    D[D_ACK_REASON] = reason
    D[D_ACK_JOINT] = joint
    D[D_ACK_VALUE] = value
    D[D_ACK_LIMIT] = limit
    return ACK_REJECTED


@njit
def _lowest_bit(x: int) -> int:
    code = 0
    while x and not (x >> code) & 1:
        code += 1
    return code


@njit
def _command(cmd: int, K: np.ndarray, S0: np.ndarray, out: np.ndarray, staged: np.ndarray,
             staged_serial: float, D: np.ndarray, L: np.ndarray, K_staged: np.ndarray, S0_staged: np.ndarray,
             mode: int, seq: int) -> tuple[int, int]:
    """Take one mailbox command at the cycle boundary. Returns (ack code or 0 = leave it pending,
    new mode). Mode checks and the change happen here, atomically."""
    D[D_ACK_REASON] = R_NONE
    D[D_ACK_JOINT] = D[D_ACK_VALUE] = D[D_ACK_LIMIT] = 0.0
    if cmd == CMD_ENABLE:
        if mode != MODE_IDLE:
            return ACK_INVALID_STATE, mode
        if D[D_EST_INIT] == 0.0 or D[D_EST_N] < L[L_SETTLE_N]:
            return _reject(D, R_NOT_SETTLED, 0, D[D_EST_N], L[L_SETTLE_N]), mode
        if D[D_FRESH_N] < L[L_ALIVE_N]:
            return _reject(D, R_PLANT_NOT_ALIVE, 0, D[D_FRESH_N], L[L_ALIVE_N]), mode
        outside = False
        for j in range(2):
            q = out[O_QHAT + j]
            if q < L[L_QMIN + j] or q > L[L_QMAX + j]:
                if D[D_CMD_ARG] == 0.0:  # not asked for recovery mode
                    lim = L[L_QMIN + j] if q < L[L_QMIN + j] else L[L_QMAX + j]
                    return _reject(D, R_OUT_OF_LIMITS, j + 1, q, lim), mode
                outside = True
        if outside:
            _start_recovery(D, L, out)
        return ACK_OK, _hold_here(D, L, out)
    if cmd == CMD_THERAPY:
        if not (mode == MODE_IDLE or mode == MODE_ENABLED or mode == MODE_RUNNING or mode == MODE_STOPPING):
            return ACK_INVALID_STATE, mode
        _take_therapy(D)
        return ACK_OK, mode
    if cmd == CMD_FREE_DRIVE_ON:
        if mode != MODE_ENABLED:
            return ACK_INVALID_STATE, mode
        return ACK_OK, MODE_FREE_DRIVE
    if cmd == CMD_FREE_DRIVE_OFF:
        if mode != MODE_FREE_DRIVE:
            return ACK_INVALID_STATE, mode
        return ACK_OK, _hold_here(D, L, out)
    if cmd == CMD_DISABLE:
        if mode != MODE_ENABLED:
            return ACK_INVALID_STATE, mode
        D[D_LIFTED] = 0.0
        D[D_BRAKE_KEEP] = 1.0  # hold with torque until the brakes clamp (_brake_step ends it)
        return ACK_OK, MODE_IDLE
    if cmd == CMD_START:
        if mode != MODE_ENABLED:
            return ACK_INVALID_STATE, mode
        if D[D_CMD_ARG] != staged_serial or D[D_BRAKE_PHASE] != BRAKE_RELEASED_PHASE:
            return 0, mode  # the caller has not handed this cycle the staged table yet, or the brakes
            # are still opening after enable: the command waits in the mailbox (within ack_timeout_s)
        if staged.shape[0] < 1 or staged.shape[1] != REF_SIZE:
            return _reject(D, R_BAD_TABLE, 0, staged.shape[0], 0.0), mode
        for j in range(2):
            d = staged[0, 3 * j] - out[O_QHAT + j]
            if not abs(d) <= L[L_START_TOL]:
                return _reject(D, R_MOVED, j + 1, d, L[L_START_TOL]), mode
        D[D_REF_SEL] = 1.0
        D[D_REF_IDX] = 0.0
        D[D_TASK] = 1.0
        D[D_LIFTED] = 1.0 if D[D_CMD_ARG + 1] != 0.0 else 0.0
        if D[D_TH_REQ_SET] != 0.0:  # the task's own therapy mode
            _take_therapy(D)
        return ACK_OK, MODE_RUNNING
    if cmd == CMD_STOP:
        if mode == MODE_STOPPING:
            return ACK_OK, mode
        if mode != MODE_RUNNING:
            return ACK_INVALID_STATE, mode
        plan_stop(D, L, D[D_REF], D[D_REF + 1], D[D_REF + 2], D[D_REF + 3], D[D_REF + 4], D[D_REF + 5])
        return ACK_OK, MODE_STOPPING
    if cmd == CMD_RESET:
        if mode != MODE_FAULT and mode != MODE_ESTOP:
            return ACK_INVALID_STATE, mode
        if D[D_FAULT] != 0.0 and D[D_FAULT_SEQ] == seq:
            return _reject(D, R_JUST_LATCHED, int(D[D_FAULT_JOINT]), D[D_FAULT], 0.0), mode
        persisting = int(D[D_ACTIVE]) & ~_RESET_CLEARS
        if persisting:
            return _reject(D, R_CAUSE_PERSISTS, 0, _lowest_bit(persisting), 0.0), mode
        if D[D_FRESH_N] < L[L_ALIVE_N]:
            return _reject(D, R_PLANT_NOT_ALIVE, 0, D[D_FRESH_N], L[L_ALIVE_N]), mode
        if D[D_FAULT] == F_DEADLINE and D[D_MISS_RUN] > 0.0:
            return _reject(D, R_LATE, 0, D[D_MISS_RUN], 0.0), mode
        for i in range(D_FAULT, D_FAULTS_TOTAL):  # the fault record and edge detector
            D[i] = 0.0
        D[D_TASK] = D[D_LIFTED] = 0.0
        D[D_SAT_RUN] = D[D_SAT_RUN + 1] = 0.0
        D[D_FAULT_CAT1] = 0.0
        if D[D_FAULT_HOLD] != 0.0:  # keep holding: finish the stop, then ENABLED at its end point
            D[D_FAULT_HOLD] = 0.0  # (a held fault never doubts the estimate: the filter runs on)
            return ACK_OK, MODE_STOPPING
        D[D_EST_INIT] = 0.0  # the filter restarts from the next fresh measurement
        return ACK_OK, MODE_IDLE
    if cmd == CMD_SET_GAINS or cmd == CMD_SET_CONTROLLER:
        allowed = mode == MODE_IDLE or mode == MODE_ENABLED or (cmd == CMD_SET_GAINS and mode == MODE_RUNNING)
        if not allowed:
            return ACK_INVALID_STATE, mode
        for i in range(2):  # ramp from the gains in force now to the staged ones
            D[D_GAIN_FROM + i] = K[K_KP + i]
            D[D_GAIN_FROM + 2 + i] = K[K_KD + i]
            D[D_GAIN_TO + i] = K_staged[K_KP + i]
            D[D_GAIN_TO + 2 + i] = K_staged[K_KD + i]
        for i in range(K.shape[0]):
            if i != K_KP and i != K_KP + 1 and i != K_KD and i != K_KD + 1:
                K[i] = K_staged[i]
        for i in range(S0.shape[0]):
            S0[i] = S0_staged[i]
        D[D_RAMP_K] = 0.0
        D[D_RAMP_N] = L[L_RAMP_N] if _torque_mode(mode) else 0.0
        if D[D_RAMP_N] == 0.0:
            for i in range(2):
                K[K_KP + i] = D[D_GAIN_TO + i]
                K[K_KD + i] = D[D_GAIN_TO + 2 + i]
        return ACK_OK, mode
    return ACK_INVALID_STATE, mode


@njit
def _release_wanted(D: np.ndarray, mode: int) -> bool:
    """The brakes may be open while the drives hold torque: the torque modes, and a held fault until
    its Category 1 stop has come to rest."""
    if _torque_mode(mode):
        return True
    return _holding(D, mode) and not (D[D_FAULT_CAT1] != 0.0 and D[D_STOP_K] >= D[D_STOP_N])


@njit
def _brakes_confirm(sens: np.ndarray, D: np.ndarray, L: np.ndarray, state: float, delay_n: float) -> bool:
    """Whether the brakes have reached `state`: as a plant with brake feedback reports it in a fresh
    sample (every fitted brake in that state), or, for a plant without feedback (NaN), once the
    parameters' delay has passed. A stale sample confirms nothing."""
    b1 = sens[SENS_BRAKE1]
    b2 = sens[SENS_BRAKE1 + 1]
    if not (math.isfinite(b1) and math.isfinite(b2)):
        return D[D_BRAKE_N] >= delay_n
    if sens[SENS_FRESH] < 0.5:
        return False
    return (L[L_BRAKE_FITTED] == 0.0 or b1 == state) and (L[L_BRAKE_FITTED + 1] == 0.0 or b2 == state)


@njit
def _brake_towards(sens: np.ndarray, D: np.ndarray, L: np.ndarray, moving: int, done: int, state: float,
                   delay_n: float) -> int:
    """One cycle of the brakes towards open or clamped: a new command starts the `moving` phase and
    its count; it becomes `done` once the brakes confirm `state` (the plant's report, or delay_n)."""
    phase = int(D[D_BRAKE_PHASE])
    if phase != moving and phase != done:
        phase = moving
        D[D_BRAKE_N] = 0.0
    else:
        D[D_BRAKE_N] += 1.0
    if phase == moving and _brakes_confirm(sens, D, L, state, delay_n):
        phase = done
    return phase


@njit
def _brake_step(sens: np.ndarray, D: np.ndarray, L: np.ndarray, mode: int) -> None:
    """Advance the brake sequence after this cycle's transitions.

    Release (enable, reset into a hold's stop): the drives hold torque first, the brakes open after
    their delay (or when the plant reports them open); ENABLED waits for that before a task starts.
    Engage: a disable's tail and a Category 1 fault keep the torque until the brakes clamp; any other
    torque-off (Category 0: e-stop, faults) has dropped the torque already and the brakes follow."""
    if _release_wanted(D, mode):
        phase = _brake_towards(sens, D, L, BRAKE_RELEASING, BRAKE_RELEASED_PHASE, BRAKE_RELEASED,
                               L[L_BRAKE_REL_N])
        D[D_BRAKE_KEEP] = 0.0
    else:
        phase = _brake_towards(sens, D, L, BRAKE_ENGAGING, BRAKE_ENGAGED_PHASE, BRAKE_ENGAGED,
                               L[L_BRAKE_ENG_N])
        if phase == BRAKE_ENGAGED_PHASE:  # clamped: the torque that waited for it goes now
            D[D_BRAKE_KEEP] = 0.0
            if _holding(D, mode) and D[D_FAULT_CAT1] != 0.0:
                D[D_FAULT_HOLD] = 0.0
    D[D_BRAKE_PHASE] = phase


@njit
def _torque_onset(S: np.ndarray) -> None:
    """The torque comes on (enable): forget the disturbance the filter learnt with the drives off.
    While the brakes held the arm against gravity, the filter explained the missing fall as a
    disturbance equal to gravity; compensating it would cancel the gravity feed-forward exactly when
    the brakes open."""
    for i in range(4, 8):
        S[S_X + i] = 0.0


@njit
def _telemetry(sens: np.ndarray, K: np.ndarray, out: np.ndarray, D: np.ndarray, tau: np.ndarray,
               row: np.ndarray, t: float, mode: int, on: bool, late_ns: int, period_ns: int,
               exec_ns: int) -> None:
    P = K[K_MODEL:K_MODEL + P_SIZE]
    current = sens[SENS_EFFORT_KIND] == EFFORT_CURRENT
    row[T_T] = t
    row[T_MODE] = mode
    for j in range(2):
        row[T_Q1 + j] = sens[SENS_Q1 + j]
        row[T_QTRUE1 + j] = sens[SENS_TRUE_Q1 + j]
        row[T_QREF1 + j] = D[D_REF + 3 * j]
        row[T_DQREF1 + j] = D[D_REF + 3 * j + 1]
        row[T_DDQREF1 + j] = D[D_REF + 3 * j + 2]
        row[T_QHAT1 + j] = out[O_QHAT + j]
        row[T_DQHAT1 + j] = out[O_DQHAT + j]
        row[T_DHAT1 + j] = out[O_DHAT + j]
        row[T_TAU1 + j] = tau[j]
        row[T_IREF1 + j] = out[O_IREF + j] if on else 0.0
        row[T_IMEAS1 + j] = sens[SENS_EFFORT1 + j] if current else math.nan
        row[T_FX + j] = sens[SENS_FX + j]
    x, y = fk_k(P, sens[SENS_Q1], sens[SENS_Q1 + 1])
    row[T_X] = x
    row[T_X + 1] = y
    xr, yr = fk_k(P, D[D_REF], D[D_REF + 3])
    row[T_XREF] = xr
    row[T_XREF + 1] = yr
    row[T_FAULT] = D[D_FAULT]
    row[T_LATE_US] = late_ns * 1e-3
    row[T_PERIOD_US] = period_ns * 1e-3
    row[T_EXEC_US] = exec_ns * 1e-3
    row[T_SLOT] = D[D_SLOT]
    row[T_THERAPY] = D[D_THERAPY + TW_MODE]
    row[T_THERAPY + 1] = D[D_THERAPY + TW_ASSIST]
    row[T_THERAPY + 2] = D[D_THERAPY + TW_RESIST]
    row[T_THERAPY + 3] = D[D_THERAPY + TW_ERROR]


@njit
def rt_cycle(sens: np.ndarray, K: np.ndarray, S: np.ndarray, S0: np.ndarray, out: np.ndarray, ref: np.ndarray,
             staged: np.ndarray, staged_serial: float, D: np.ndarray, L: np.ndarray, K_staged: np.ndarray,
             S0_staged: np.ndarray, ring: np.ndarray, ring_seq: np.ndarray, row: np.ndarray, tau: np.ndarray,
             E: np.ndarray, TH: np.ndarray, t: float, late_ns: int, period_ns: int, exec_ns: int) -> None:
    """One RT cycle (see the module docstring). In: the sensor vector of this cycle's exchange, the
    active reference table `ref` and the `staged` one (with its serial), the patient-effort constants
    E (rt_core.effort), the therapy law's constants TH (rt_core.therapy), the daemon time t (s) and
    this cycle's lateness, the previous period and its work time (ns).
    Out: `tau`, the joint torque for the next exchange; D, S, K, S0 (commands), the
    telemetry ring."""
    seq = int(D[D_SEQ])
    mode = int(D[D_MODE])
    torque_on = _torque_on(D, mode)
    valid = _sense(sens, S, S0, D, L)
    _ramp_gains(K, D)
    _reference(D, L, K, S, ref, mode)
    _therapy(TH, K, S, D, mode)
    control_step(K, S, D[D_Z:D_Z + Z_SIZE], D[D_DQM:D_DQM + 2], D[D_LAW:D_LAW + REF_SIZE], torque_on, out)
    effort_step_k(E, S, out, D[D_EFFORT:D_EFFORT + W_SIZE], row[T_TAUP1:T_TAUP1 + EF_SIZE],
                  D[D_EST_INIT] != 0.0)
    _recovery_step(D, L, out, torque_on)
    _checks(sens, D, L, out, valid, torque_on, t, late_ns, period_ns)
    mode = _latch(D, L, mode, seq)
    mode = _progress(D, ref, L, mode)
    cmd = int(D[D_CMD])
    if cmd != 0:
        _fence()
        ack, mode = _command(cmd, K, S0, out, staged, staged_serial, D, L, K_staged, S0_staged, mode, seq)
        if ack != 0 and cmd == CMD_START:
            D[D_TH_REQ_SET] = 0.0  # a request rides on one start only
        if ack != 0:
            D[D_ACK_CODE] = ack
            D[D_ACK_SEQ] = seq
            _fence()
            D[D_ACK_ID] = D[D_CMD_ID]
            D[D_CMD] = 0.0
    if D[D_ESTOP_REQ] != 0.0:  # last: an e-stop wins over anything a command did in this cycle
        D[D_ESTOP_REQ] = 0.0
        D[D_ESTOP_SEQ] = seq
        D[D_ESTOP_COUNT] += 1.0
        D[D_TASK] = 0.0
        D[D_FAULT_HOLD] = 0.0  # an e-stop is always Category 0, a hold included
        mode = MODE_ESTOP
    _brake_step(sens, D, L, mode)
    if not torque_on and _torque_on(D, mode):
        _torque_onset(S)
    on = torque_on and _torque_on(D, mode)
    tau[0] = out[O_TAU] if on else 0.0
    tau[1] = out[O_TAU + 1] if on else 0.0
    phase = D[D_BRAKE_PHASE]  # the release goes out with the torque, never before it
    tau[ACT_BRAKE] = 1.0 if on and (phase == BRAKE_RELEASING or phase == BRAKE_RELEASED_PHASE) else 0.0
    _telemetry(sens, K, out, D, tau, row, t, mode, on, late_ns, period_ns, exec_ns)
    ring_write_k(ring, ring_seq, seq, row)
    D[D_MODE] = mode
    D[D_T] = t
    D[D_SEQ] = seq + 1


# ------------------------------------------------------------------ Python side: buffers and handshake

_EMPTY_TABLE = np.zeros((1, REF_SIZE))


def new_daemon_state(therapy: TherapyConfig | None = None) -> np.ndarray:
    """D at start-up: IDLE, no fault, filter not started, empty mailbox, passive therapy mode with
    the defaults of `therapy`."""
    D = np.zeros(D_SIZE)
    D[D_MODE] = MODE_IDLE
    D[D_DQM:D_DQM + 2] = math.nan
    D[D_THERAPY:D_THERAPY + TW_SIZE] = new_therapy_state(therapy or TherapyConfig())
    return D


@dataclass(frozen=True)
class Ack:
    """What the cycle answered to one mailbox command."""

    code: int  # ACK_*
    reason: int  # R_*
    joint: int
    value: float
    limit: float
    seq: int  # cycle that took it
    mode: int  # mode right after that cycle

    @property
    def ok(self) -> bool:
        return self.code == ACK_OK


class RtBuffers:
    """Every array the cycle touches, allocated once, plus the command-thread side of the mailbox.

    The RT thread calls `cycle()` then `promote()`; the command thread uses `post()`, `ack()`,
    `cancel()`, `stage_task()` and `stage_controller()`. Not for two command threads at once.
    """

    def __init__(self, params: ItbotParams, controller: ControllerConfig, safety: SafetyConfig,
                 ring_slots: int = DEFAULT_SLOTS, lockstep: bool = False,
                 effort: EffortConfig | None = None, therapy: TherapyConfig | None = None) -> None:
        self.params = params
        self.E = pack_effort(params, effort)
        self.therapy = therapy or TherapyConfig()
        self.TH = pack_therapy(self.therapy, params)
        self.K = pack_controller(controller, params)
        self.S0 = new_controller_state(controller, (0.0, 0.0))
        self.S = self.S0.copy()
        self.out = np.zeros(O_SIZE)
        self.D = new_daemon_state(self.therapy)
        self.L = pack_limits(safety, params, lockstep)
        self.K_staged = self.K.copy()
        self.S0_staged = self.S0.copy()
        self.sens = new_sensors()
        self.tau = np.zeros(ACT_SIZE)  # the actuation vector: torques and the brake command
        self.ring, self.ring_seq = new_ring(ring_slots)
        self.row = new_row()
        self.active: tuple[float, np.ndarray] = (0.0, _EMPTY_TABLE)
        self.staged: tuple[float, np.ndarray] = (0.0, _EMPTY_TABLE)
        self._next_id = 0.0

    # ---------------------------------------------------------------- RT thread

    def cycle(self, t: float, late_ns: int = 0, period_ns: int = 0, exec_ns: int = 0,
              slot: int | None = None) -> None:
        """Run one compiled cycle on the current sensor vector; `slot` is its scheduled cycle (the
        pacer's grid index; None: the cycle counter, nothing skipped)."""
        self.D[D_SLOT] = self.D[D_SEQ] if slot is None else slot
        serial, staged = self.staged
        rt_cycle(self.sens, self.K, self.S, self.S0, self.out, self.active[1], staged, serial, self.D,
                 self.L, self.K_staged, self.S0_staged, self.ring, self.ring_seq, self.row, self.tau,
                 self.E, self.TH, t, late_ns, period_ns, exec_ns)

    def promote(self) -> bool:
        """Between cycles: if the cycle took the staged table, make it the active one."""
        if self.D[D_REF_SEL] == 0.0:
            return False
        self.active = self.staged
        self.D[D_REF_SEL] = 0.0
        return True

    # ---------------------------------------------------------------- command thread

    def stage_task(self, table: np.ndarray) -> float:
        """Hand a reference table (N, 6) to the next CMD_START; returns its serial (the command's arg)."""
        table = np.ascontiguousarray(table, dtype=np.float64)
        if table.ndim != 2 or table.shape[1] != REF_SIZE or table.shape[0] < 1:
            raise ValueError(f"reference table must have shape (N >= 1, {REF_SIZE}), got {table.shape}")
        serial = self.staged[0] + 1.0
        self.staged = (serial, table)
        return serial

    def stage_controller(self, config: ControllerConfig) -> None:
        """Pack `config` for the next CMD_SET_GAINS / CMD_SET_CONTROLLER (only while no command is
        pending: the cycle reads these arrays when it takes the command)."""
        self.K_staged[:] = pack_controller(config, self.params)
        self.S0_staged[:] = new_controller_state(config, (0.0, 0.0))

    def stage_therapy(self, settings: tuple[int, float, float, float] | None,
                      with_start: bool = False) -> None:
        """The therapy request (mode code, bound m, damping N s/m, force N; `TherapyConfig.settings`)
        for the next CMD_THERAPY, or with `with_start` for the next CMD_START (a task's own mode);
        None: the next start keeps the mode in force. Only while no command is pending."""
        D = self.D
        if settings is not None:
            D[D_TH_REQ:D_TH_REQ + 4] = settings
        D[D_TH_REQ_SET] = 1.0 if settings is not None and with_start else 0.0

    def post(self, cmd: int, arg0: float = 0.0, arg1: float = 0.0) -> float:
        """Put a command in the mailbox (which must be empty); returns its id."""
        D = self.D
        if D[D_CMD] != 0.0:
            raise RuntimeError("mailbox busy")
        self._next_id += 1.0
        D[D_CMD_ARG] = arg0
        D[D_CMD_ARG + 1] = arg1
        D[D_CMD_ID] = self._next_id
        D[D_CMD] = float(cmd)
        return self._next_id

    def ack(self, cmd_id: float) -> Ack | None:
        """The cycle's answer to command `cmd_id`, or None while it is pending."""
        D = self.D
        if D[D_ACK_ID] != cmd_id:
            return None
        return Ack(int(D[D_ACK_CODE]), int(D[D_ACK_REASON]), int(D[D_ACK_JOINT]), float(D[D_ACK_VALUE]),
                   float(D[D_ACK_LIMIT]), int(D[D_ACK_SEQ]), int(D[D_MODE]))

    def cancel(self) -> None:
        """Withdraw a pending command (after a timeout). The cycle may still be taking it right now:
        the caller treats the outcome as unknown."""
        self.D[D_CMD] = 0.0

    @property
    def mailbox_empty(self) -> bool:
        return self.D[D_CMD] == 0.0


def warm_up(buffers: RtBuffers, cycles: int = 5) -> None:
    """Compile (or load) the cycle and run it a few times on scratch copies of `buffers`' arrays, with
    a synthetic fresh sample; the real state is untouched."""
    sens = new_sensors()
    sens[SENS_Q1:SENS_Q1 + 2] = 0.0
    sens[SENS_FRESH] = 1.0
    sens[SENS_FAULT] = 0.0
    ring, ring_seq = new_ring(2)
    b = buffers
    D, K, S, S0 = b.D.copy(), b.K.copy(), b.S.copy(), b.S0.copy()
    for k in range(cycles):
        rt_cycle(sens, K, S, S0, np.zeros(O_SIZE), _EMPTY_TABLE, _EMPTY_TABLE, 0.0, D, b.L, b.K_staged.copy(),
                 b.S0_staged.copy(), ring, ring_seq, new_row(), np.zeros(ACT_SIZE), b.E, b.TH, k * 1e-3,
                 0, 0, 0)
