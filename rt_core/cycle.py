"""The RT daemon's 1 ms cycle: one compiled call that takes only preallocated arrays and scalars.

`rt_cycle` runs, in this order: sensor sanity -> measurement (SENS_Q*, never SENS_TRUE_*) -> the
reference of the current mode (hold, task sample, smooth stop; the estimate when torque is off) ->
the therapy mode's law reference (`rt_core.therapy`; the reference itself in passive tracking) ->
`rt_core.control.control_step` -> safety checks (`rt_core.safety`) -> mode transitions (e-stop flag,
task / stop progress, at most one mailbox command) -> torque output (zero in the same cycle a fault or
e-stop is latched; a fault of `hold_faults` instead stops smoothly and holds) -> telemetry row ->
`ring_write_k`. It never allocates, logs or does I/O.

The cycle's pieces live beside what they belong to: the daemon state vector D and the predicates
on it (`rt_core.state`, layout `DAEMON_STATE`), the safety checks beside their limits L and fault
codes (`rt_core.safety`: `run_checks`, `recovery_step`), the smooth-stop planner (`rt_core.stop`),
and the mailbox (`rt_core.mailbox`: command codes, the `CMD_MODES` table, `take_command`). This
module keeps the order of the cycle, the fault latch and the mode transitions, the brakes and the
telemetry row, and `RtBuffers`, which allocates everything and wraps the mailbox handshake for the
daemon and for the tests. docs/STATE_MACHINE.md describes states, transitions and faults.
"""

from __future__ import annotations

import math

import numpy as np

from model.arm import P_SIZE, fk_k, fk_sc_k, jacobian_sc_k, mass_sc_k, solve_mass_k
from model.jit import njit, njit_inline
from model.params import ItbotParams
from rt_core.control import (
    K_FORCE,
    K_KD,
    K_KIND,
    K_KP,
    K_MODEL,
    O_DHAT,
    O_DQHAT,
    O_IREF,
    O_QHAT,
    O_SIZE,
    O_TAU,
    Z_AGE,
    Z_EDGE,
    Z_FX,
    Z_SIZE,
    ControllerConfig,
    control_step,
    hand_torque_k,
    new_controller_state,
    pack_controller,
    torque_onset_k,
)
from rt_core.dfk import S_X
from rt_core.effort import EF_SIZE, W_SIZE, EffortConfig, effort_step_k, pack_effort
from rt_core.mailbox import CMD_START, Ack, fence, take_command
from rt_core.plant import (
    ACT_BRAKE,
    ACT_SIZE,
    BRAKE_ENGAGED,
    BRAKE_RELEASED,
    EFFORT_CURRENT,
    SENS_BRAKE1,
    SENS_DQ1,
    SENS_EDGE_AGE1,
    SENS_EDGE_Q1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_FRESH,
    SENS_FX,
    SENS_Q1,
    SENS_TRUE_Q1,
    new_sensors,
)
from rt_core.safety import (
    FREE_DRIVE_OVERSPEED_DAMPING,
    L_BRAKE_ENG_N,
    L_BRAKE_FITTED,
    L_BRAKE_REL_N,
    L_CAT1_MASK,
    L_DT,
    L_FD_DAMP,
    L_FD_JOINT_B,
    L_FD_JOINT_K,
    L_FD_SPEED,
    L_FD_WALL_B,
    L_FD_WALL_K,
    L_HOLD_MASK,
    L_QRANGE,
    L_SILENT_N,
    L_WS,
    SafetyConfig,
    pack_limits,
    recovery_step,
    run_checks,
)
from rt_core.state import (
    BRAKE_ENGAGED_PHASE,
    BRAKE_ENGAGING,
    BRAKE_RELEASED_PHASE,
    BRAKE_RELEASING,
    D_ACK_CODE,
    D_ACK_ID,
    D_ACK_JOINT,
    D_ACK_LIMIT,
    D_ACK_REASON,
    D_ACK_SEQ,
    D_ACK_VALUE,
    D_ACTIVE,
    D_BRAKE_KEEP,
    D_BRAKE_N,
    D_BRAKE_PHASE,
    D_CMD,
    D_CMD_ARG,
    D_CMD_ID,
    D_DQM,
    D_EFFORT,
    D_EST_INIT,
    D_EST_N,
    D_ESTOP_COUNT,
    D_ESTOP_REQ,
    D_ESTOP_SEQ,
    D_FAULT,
    D_FAULT_CAT1,
    D_FAULT_HOLD,
    D_FAULT_JOINT,
    D_FAULT_LATER,
    D_FAULT_LIMIT,
    D_FAULT_SEEN,
    D_FAULT_SEQ,
    D_FAULT_VALUE,
    D_FAULTS_TOTAL,
    D_FRESH_N,
    D_GAIN_FROM,
    D_GAIN_TO,
    D_HOLD,
    D_LAW,
    D_MODE,
    D_RAMP_K,
    D_RAMP_N,
    D_REF,
    D_REF_IDX,
    D_REF_SEL,
    D_SEQ,
    D_SIZE,
    D_SLOT,
    D_STALE_RUN,
    D_STOP_K,
    D_STOP_N,
    D_T,
    D_TASK,
    D_TH_REQ,
    D_TH_REQ_SET,
    D_THERAPY,
    D_TRIP,
    D_Z,
    disable_tail,
    holding_fault,
    torque_commanded,
    torque_mode,
)
from rt_core.stop import plan_stop, stop_sample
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
from wire.state import (
    MODE_ENABLED,
    MODE_ESTOP,
    MODE_FAULT,
    MODE_FREE_DRIVE,
    MODE_IDLE,
    MODE_RUNNING,
    MODE_STOPPING,
)

# ------------------------------------------------------------------ pieces of the cycle


@njit
def _popcount(x: int) -> int:
    n = 0
    while x:
        x &= x - 1
        n += 1
    return n


@njit
def _init_filter(S: np.ndarray, S0: np.ndarray, z1: float, z2: float) -> None:
    """Start the estimate from a measurement: the configured prior S0, angles = z, speed and d = 0."""
    for i in range(S.shape[0]):
        S[i] = S0[i]
    S[S_X] = z1
    S[S_X + 2] = z2


@njit_inline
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
    (spring-dampers, through J^T for the box), and cancels the law's compensation of the estimated
    disturbance (fbc_dfk). Torque = M a + C dq + G + friction(dq). The hand must be yielded to, not
    rejected: unmeasured (no force_comp), it is that disturbance; measured (force_comp), it is an
    intended, known input: its acceleration M^-1 J^T f joins the reference, which undoes the law's
    cancellation of the push in the torque while the filter's input holds it, so the estimate stays
    right under a pushing hand (docs/CONTROL.md "Smooth hold")."""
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
    s1, c1, s2, c2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)  # once for x, J and M
    x, y = fk_sc_k(P, s1, c1, s2, c2)
    j11, j12, j21, j22 = jacobian_sc_k(P, s1, c1, s2, c2)
    fx = _wall(x, j11 * dq1 + j12 * dq2, L[L_WS], L[L_WS + 1], L[L_FD_WALL_K], L[L_FD_WALL_B])
    fy = _wall(y, j21 * dq1 + j22 * dq2, L[L_WS + 2], L[L_WS + 3], L[L_FD_WALL_K], L[L_FD_WALL_B])
    t1 += j11 * fx + j21 * fy
    t2 += j12 * fx + j22 * fy
    if K[K_FORCE] > 0.5:
        h1, h2 = hand_torque_k(K, D[D_Z:D_Z + Z_SIZE], s1, c1, s2, c2)
        t1 += h1
        t2 += h2
    m11, m12, m22 = mass_sc_k(P, c2)
    w1, w2 = solve_mass_k(m11, m12, m22, t1, t2)
    _set_ref(D, q1, dq1, a1 + w1, q2, dq2, a2 + w2)


@njit_inline
def _reference(D: np.ndarray, L: np.ndarray, K: np.ndarray, S: np.ndarray, ref: np.ndarray,
               mode: int) -> None:
    """The reference sample of this cycle into D_REF, by mode."""
    if mode == MODE_ENABLED or disable_tail(D, mode):
        _set_ref(D, D[D_HOLD], 0.0, 0.0, D[D_HOLD + 1], 0.0, 0.0)
    elif mode == MODE_FREE_DRIVE:
        _free_drive_reference(D, L, K, S)
    elif mode == MODE_RUNNING:
        k = min(int(D[D_REF_IDX]), ref.shape[0] - 1)
        for c in range(REF_SIZE):
            D[D_REF + c] = ref[k, c]
    elif mode == MODE_STOPPING or holding_fault(D, mode):
        t = min(D[D_STOP_K], D[D_STOP_N]) * L[L_DT]
        p1, v1, a1 = stop_sample(D, 0, t)
        p2, v2, a2 = stop_sample(D, 1, t)
        if D[D_STOP_K] >= D[D_STOP_N]:  # the stop is over: at rest at its end point, exactly
            v1 = a1 = v2 = a2 = 0.0
        _set_ref(D, p1, v1, a1, p2, v2, a2)
    else:  # torque off: irrelevant to the plant; the prediction keeps telemetry and errors meaningful
        _set_ref(D, S[S_X], 0.0, 0.0, S[S_X + 2], 0.0, 0.0)


@njit_inline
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
        if stoppable and torque_mode(mode):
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


@njit_inline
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
    if holding_fault(D, mode):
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


@njit_inline
def _therapy(TH: np.ndarray, K: np.ndarray, S: np.ndarray, D: np.ndarray,
             mode: int) -> tuple[float, float]:
    """The law reference D_LAW of this cycle: shaped by the therapy mode where the reference is a hold,
    a task or a stop (ENABLED, RUNNING, STOPPING); moving back to passive in a held fault's stop and
    a disable's tail; the reference itself, at full assistance, everywhere else (free-drive has its
    own law, and with the torque off nothing is applied). Returns the handle position of the
    reference D_REF on the controller's model (m), for the telemetry row."""
    W = D[D_THERAPY:D_THERAPY + TW_SIZE]
    P = K[K_MODEL:K_MODEL + P_SIZE]
    shaped = mode == MODE_ENABLED or mode == MODE_RUNNING or mode == MODE_STOPPING
    if shaped or holding_fault(D, mode) or disable_tail(D, mode):
        return therapy_law_k(TH, W, P, S[S_X:S_X + 8], D[D_REF:D_REF + REF_SIZE], K[K_KIND] > 0.5, shaped,
                             D[D_LAW:D_LAW + REF_SIZE])
    W[TW_ASSIST] = 1.0
    W[TW_RESIST] = 0.0
    W[TW_ERROR] = math.nan
    for i in range(REF_SIZE):
        D[D_LAW + i] = D[D_REF + i]
    return fk_k(P, D[D_REF], D[D_REF + 3])


@njit
def _release_wanted(D: np.ndarray, mode: int) -> bool:
    """The brakes may be open while the drives hold torque: the torque modes, and a held fault until
    its Category 1 stop has come to rest."""
    if torque_mode(mode):
        return True
    return holding_fault(D, mode) and not (D[D_FAULT_CAT1] != 0.0 and D[D_STOP_K] >= D[D_STOP_N])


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


@njit_inline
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
            if holding_fault(D, mode) and D[D_FAULT_CAT1] != 0.0:
                D[D_FAULT_HOLD] = 0.0
    D[D_BRAKE_PHASE] = phase


@njit
def _telemetry(sens: np.ndarray, K: np.ndarray, out: np.ndarray, D: np.ndarray, tau: np.ndarray,
               row: np.ndarray, t: float, mode: int, on: bool, late_ns: int, period_ns: int,
               exec_ns: int, xr: float, yr: float) -> None:
    """The telemetry row of this cycle; (xr, yr): the handle position of the reference D_REF on the
    controller's model K, as the therapy law computed it."""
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


@njit_inline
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
    torque_on = torque_commanded(D, mode)
    valid = _sense(sens, S, S0, D, L)
    _ramp_gains(K, D)
    _reference(D, L, K, S, ref, mode)
    xr, yr = _therapy(TH, K, S, D, mode)
    control_step(K, S, D[D_Z:D_Z + Z_SIZE], D[D_DQM:D_DQM + 2], D[D_LAW:D_LAW + REF_SIZE], torque_on, out)
    effort_step_k(E, S, out, D[D_EFFORT:D_EFFORT + W_SIZE], row[T_TAUP1:T_TAUP1 + EF_SIZE],
                  D[D_EST_INIT] != 0.0)
    recovery_step(D, L, out, torque_on)
    run_checks(sens, D, L, out, valid, torque_on, t, late_ns, period_ns)
    mode = _latch(D, L, mode, seq)
    mode = _progress(D, ref, L, mode)
    cmd = int(D[D_CMD])
    if cmd != 0:
        fence()
        ack, mode = take_command(cmd, K, S0, out, staged, staged_serial, D, L, K_staged, S0_staged, mode, seq)
        # a command may have changed the model in K (set_controller): the row's reference position on it
        xr, yr = fk_k(K[K_MODEL:K_MODEL + P_SIZE], D[D_REF], D[D_REF + 3])
        if ack != 0 and cmd == CMD_START:
            D[D_TH_REQ_SET] = 0.0  # a request rides on one start only
        if ack != 0:
            D[D_ACK_CODE] = ack
            D[D_ACK_SEQ] = seq
            fence()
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
    if not torque_on and torque_commanded(D, mode):
        torque_onset_k(K, S, S0)
    on = torque_on and torque_commanded(D, mode)
    tau[0] = out[O_TAU] if on else 0.0
    tau[1] = out[O_TAU + 1] if on else 0.0
    phase = D[D_BRAKE_PHASE]  # the release goes out with the torque, never before it
    tau[ACT_BRAKE] = 1.0 if on and (phase == BRAKE_RELEASING or phase == BRAKE_RELEASED_PHASE) else 0.0
    _telemetry(sens, K, out, D, tau, row, t, mode, on, late_ns, period_ns, exec_ns, xr, yr)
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
