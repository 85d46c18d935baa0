"""The cycle's mailbox: command codes, where each is accepted (`CMD_MODES`), and taking one.

The command thread writes a command's arguments (and any staged arrays) into the daemon state,
then `D_CMD_ID`, then `D_CMD` (`rt_core.cycle.RtBuffers.post`); the cycle takes it at its end with
`take_command`, so the mode check and the change are atomic at the cycle boundary, writes the
`D_ACK_*` fields, then `D_ACK_ID`, then clears `D_CMD`.

`CMD_MODES` is the one statement of which modes accept which command: the compiled step looks the
mode up in `CMD_MODE_MASK`, derived from it, and the daemon quotes it in its pre-checks and
refusals; tests/test_cycle.py checks the cycle enforces it and that `wire.protocol.COMMANDS`
expects the same modes (the wire package cannot import this one: the test compares them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import types
from numba.extending import intrinsic

from model.jit import njit
from rt_core.control import K_KD, K_KP, O_DQHAT, O_QHAT
from rt_core.safety import (
    F_DEADLINE,
    F_ESTIMATOR,
    F_INNOVATION,
    L_ALIVE_N,
    L_HOLD_SPEED,
    L_QMAX,
    L_QMIN,
    L_RAMP_N,
    L_SETTLE_N,
    L_START_TOL,
    start_recovery,
)
from rt_core.state import (
    BRAKE_RELEASED_PHASE,
    D_ACK_JOINT,
    D_ACK_LIMIT,
    D_ACK_REASON,
    D_ACK_VALUE,
    D_ACTIVE,
    D_BRAKE_KEEP,
    D_BRAKE_PHASE,
    D_CMD_ARG,
    D_EST_INIT,
    D_EST_N,
    D_FAULT,
    D_FAULT_CAT1,
    D_FAULT_HOLD,
    D_FAULT_JOINT,
    D_FAULT_SEQ,
    D_FAULTS_TOTAL,
    D_FRESH_N,
    D_GAIN_FROM,
    D_GAIN_TO,
    D_HOLD,
    D_LIFTED,
    D_MISS_RUN,
    D_RAMP_K,
    D_RAMP_N,
    D_REF,
    D_REF_IDX,
    D_REF_SEL,
    D_SAT_RUN,
    D_TASK,
    D_TH_REQ,
    D_TH_REQ_SET,
    D_THERAPY,
    torque_mode,
)
from rt_core.stop import plan_stop
from rt_core.therapy import TW_MODE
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

# ------------------------------------------------------------------ commands, acknowledgements, reasons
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
CMD_MODE_MASK = tuple(sum(1 << m for m in CMD_MODES.get(cmd, ())) for cmd in range(max(CMD_MODES) + 1))
"""Per command code, the bitmask (1 << mode) of the modes that accept it: `CMD_MODES` as a constant
tuple the compiled step indexes (0 for the empty mailbox and unknown codes)."""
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


@intrinsic
def fence(typingctx: Any) -> Any:
    """A sequentially consistent fence: the mailbox arguments are read only after D_CMD, and the
    acknowledgement fields are visible before D_ACK_ID (the compiler may not reorder across it)."""

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return types.void(), codegen



@njit
def hold_here(D: np.ndarray, L: np.ndarray, out: np.ndarray) -> int:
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
def take_command(cmd: int, K: np.ndarray, S0: np.ndarray, out: np.ndarray, staged: np.ndarray,
             staged_serial: float, D: np.ndarray, L: np.ndarray, K_staged: np.ndarray, S0_staged: np.ndarray,
             mode: int, seq: int) -> tuple[int, int]:
    """Take one mailbox command at the cycle boundary. Returns (ack code or 0 = leave it pending,
    new mode). Mode checks (the CMD_MODES table) and the change happen here, atomically."""
    D[D_ACK_REASON] = R_NONE
    D[D_ACK_JOINT] = D[D_ACK_VALUE] = D[D_ACK_LIMIT] = 0.0
    if cmd < 1 or cmd >= len(CMD_MODE_MASK) or not (CMD_MODE_MASK[cmd] >> mode) & 1:
        return ACK_INVALID_STATE, mode
    if cmd == CMD_ENABLE:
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
            start_recovery(D, L, out)
        return ACK_OK, hold_here(D, L, out)
    if cmd == CMD_THERAPY:
        _take_therapy(D)
        return ACK_OK, mode
    if cmd == CMD_FREE_DRIVE_ON:
        return ACK_OK, MODE_FREE_DRIVE
    if cmd == CMD_FREE_DRIVE_OFF:
        return ACK_OK, hold_here(D, L, out)
    if cmd == CMD_DISABLE:
        D[D_LIFTED] = 0.0
        D[D_BRAKE_KEEP] = 1.0  # hold with torque until the brakes clamp (_brake_step ends it)
        return ACK_OK, MODE_IDLE
    if cmd == CMD_START:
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
        if mode == MODE_STOPPING:  # already stopping: nothing to plan
            return ACK_OK, mode
        plan_stop(D, L, D[D_REF], D[D_REF + 1], D[D_REF + 2], D[D_REF + 3], D[D_REF + 4], D[D_REF + 5])
        return ACK_OK, MODE_STOPPING
    if cmd == CMD_RESET:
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
        D[D_RAMP_N] = L[L_RAMP_N] if torque_mode(mode) else 0.0
        if D[D_RAMP_N] == 0.0:
            for i in range(2):
                K[K_KP + i] = D[D_GAIN_TO + i]
                K[K_KD + i] = D[D_GAIN_TO + 2 + i]
        return ACK_OK, mode
    return ACK_INVALID_STATE, mode
