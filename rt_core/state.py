"""The RT daemon's state vector D: all mutable state of the 1 ms cycle in one float64 vector.

`DAEMON_STATE` declares it once (name, width, unit, meaning; offsets derived by `wire.layout`); the
`D_*` constants below are those offsets as module-level ints, which the compiled cycle reads as
compile-time constants. Python readers use `DAEMON_STATE.view(D)` (e.g. `.mode`, `.fault`,
`.hold`) rather than importing slots. The mailbox inside D (`cmd`, `cmd_id`, `cmd_arg`, `ack_*`) is
described in `rt_core.mailbox`; docs/STATE_MACHINE.md describes the modes and faults.
"""

from __future__ import annotations

import numpy as np

from model.jit import njit
from rt_core.control import Z_SIZE
from rt_core.effort import W_SIZE
from rt_core.therapy import TW_SIZE
from rt_core.trajectory import REF_SIZE
from wire.layout import Field, Layout
from wire.state import MODE_ENABLED, MODE_FAULT, MODE_FREE_DRIVE, MODE_IDLE, MODE_RUNNING, MODE_STOPPING

DAEMON_STATE = Layout("daemon state D", (
    Field("mode", 1, "-", "protocol MODE_* code"),
    Field("seq", 1, "-", "cycles run = seq of the next cycle"),
    Field("t", 1, "s", "daemon time of the last cycle"),
    Field("fault", 1, "-", "latched fault code (rt_core.safety F_*), 0 = none; kept until reset"),
    Field("fault_joint", 1, "-", "its joint (1, 2; 0 = not joint-specific)"),
    Field("fault_value", 1, "check", "the offending value (unit of the check)"),
    Field("fault_limit", 1, "check", "the limit it broke"),
    Field("fault_seq", 1, "cycle", "cycle that latched it"),
    Field("fault_later", 1, "-", "later fault events (a check going from clear to tripped) since the latch"),
    Field("fault_seen", 1, "bitmask", "bitmask (1 << code) of every code seen since the latch"),
    Field("active", 1, "bitmask", "bitmask of the checks tripping in the last cycle (for edge detection)"),
    Field("faults_total", 1, "-", "faults latched since start"),
    Field("estop_req", 1, "-", "set to 1 by the command thread; the next cycle latches ESTOP and clears it"),
    Field("estop_seq", 1, "cycle", "cycle that took the last e-stop request"),
    Field("estop_count", 1, "-", "e-stop requests taken"),
    Field("cmd", 1, "-", "mailbox: pending command (CMD_*), 0 = empty"),
    Field("cmd_id", 1, "-", "its id (increasing)"),
    Field("cmd_arg", 2, "-", "its two arguments"),
    Field("ack_id", 1, "-", "id of the last command taken (written after the other ack_* fields)"),
    Field("ack_code", 1, "-", "ACK_*"),
    Field("ack_reason", 1, "-", "R_* when rejected"),
    Field("ack_joint", 1, "-", "joint the reason is about (0 = none)"),
    Field("ack_value", 1, "check", "value the reason is about"),
    Field("ack_limit", 1, "check", "limit the reason is about"),
    Field("ack_seq", 1, "cycle", "cycle that took the command"),
    Field("hb_armed", 1, "-", "1 while the deadman is armed (command thread arms, the cycle disarms when it "
          "trips)"),
    Field("hb_deadline", 1, "s", "daemon time by which the next heartbeat is due"),
    Field("est_init", 1, "-", "1 once the filter was started from a fresh measurement"),
    Field("est_n", 1, "-", "fresh samples since then"),
    Field("stale_run", 1, "cycles", "consecutive cycles without a fresh sample"),
    Field("fresh_n", 1, "-", "fresh samples since the plant was last silent for silence_cycles (liveness)"),
    Field("sat_run", 2, "cycles", "consecutive saturated cycles per joint"),
    Field("miss_run", 1, "cycles", "consecutive missed deadlines"),
    Field("hold", 2, "rad", "position held in ENABLED"),
    Field("ref_idx", 1, "-", "row of the active table used in the next RUNNING cycle"),
    Field("ref_sel", 1, "-", "1: the cycle took the staged table; the caller makes it the active one "
          "(promote)"),
    Field("task", 1, "-", "1 while a task (or the smooth stop that ends it) is running"),
    Field("lifted", 1, "-", "1 while the running task has its limits lifted (no soft-limit check)"),
    Field("stop_k", 1, "-", "cycle index (1..N) of the smooth stop used in the next STOPPING cycle"),
    Field("stop_n", 1, "cycles", "cycles of the smooth stop"),
    Field("stop_c", 10, "rad, rad/s^k", "quartic coefficients c0..c4 per joint (rt_core.stop)"),
    Field("ramp_k", 1, "cycles", "gain ramp: cycles done"),
    Field("ramp_n", 1, "cycles", "gain ramp: cycles in total"),
    Field("gain_from", 4, "1/s^2, 1/s", "kp1, kp2, kd1, kd2 at the start of the ramp"),
    Field("gain_to", 4, "1/s^2, 1/s", "kp1, kp2, kd1, kd2 at its end"),
    Field("ref", REF_SIZE, "rad, rad/s, rad/s^2",
          "reference of the last cycle [q1, dq1, ddq1, q2, dq2, ddq2] (control_step's ref)"),
    Field("z", Z_SIZE, "rad, s, N", "measurement record fed to the filter in the last cycle "
          "(rt_core.control Z_*)"),
    Field("dqm", 2, "rad/s", "control_step's dq_meas: SENS_DQ* of a valid sample (NaN unless the plant "
          "measures speed)"),
    Field("trip", 5, "-", "scratch of the checks: first code, joint, value, limit, bitmask of this cycle"),
    Field("still_q", 2, "rad", "last measured angle per joint that differed from the one before"),
    Field("still_travel", 2, "rad", "reference travel since that reading changed, while torque is on"),
    Field("emf_iprev", 2, "A", "motor current at the end of the previous period, for L di/dt"),
    Field("emf_prev", 1, "-", "1 if the previous cycle delivered a fresh current sample (emf_iprev is its "
          "end value)"),
    Field("emf_pos", 2, "rad", "CUSUM of (back-EMF speed - estimate - tolerance) dt, clipped at 0"),
    Field("emf_neg", 2, "rad", "the same for the other sign"),
    Field("fault_hold", 1, "-", "1 while a latched fault of hold_faults keeps the torque on: its smooth "
          "stop, "
          "then holding"),
    Field("brake_phase", 1, "-", "BRAKE_* below: where the holding brakes are in their release / engage "
          "sequence"),
    Field("brake_n", 1, "cycles", "cycles since that phase began"),
    Field("brake_keep", 1, "-", "1 while IDLE keeps the torque after `disable` until the brakes clamp (then "
          "0)"),
    Field("fault_cat1", 1, "-", "1 when the held fault's stop ends with the brakes, then torque off "
          "(Category 1)"),
    Field("recovery", 1, "-", "1 while enabled in recovery mode (a joint was outside its soft limits at "
          "enable)"),
    Field("qlo", 2, "rad", "recovery mode: the lower joint bounds in force, ratcheting in towards the soft "
          "limit"),
    Field("qhi", 2, "rad", "recovery mode: the upper joint bounds in force"),
    Field("slot", 1, "cycle", "scheduled cycle (grid slot) of this cycle, set before the call: slot - seq = "
          "cycles skipped"),
    Field("effort", W_SIZE, "N*m", "the patient-effort estimate's smoothing state (rt_core.effort W_* "
          "layout)"),
    Field("therapy", TW_SIZE, "-", "the therapy mode in force and its law's state (rt_core.therapy TW_*)"),
    Field("th_req", 4, "-, m, N*s/m, N", "a therapy request (mode code, bound, damping, force) for "
          "CMD_THERAPY"),
    Field("th_req_set", 1, "-", "1: the next CMD_START takes the request in th_req too (a task's mode)"),
    Field("law", REF_SIZE, "rad, rad/s, rad/s^2", "the reference handed to the FBC law, shaped by the "
          "therapy mode"),
))
D_MODE = DAEMON_STATE.offset("mode")
D_SEQ = DAEMON_STATE.offset("seq")
D_T = DAEMON_STATE.offset("t")
D_FAULT = DAEMON_STATE.offset("fault")
D_FAULT_JOINT = DAEMON_STATE.offset("fault_joint")
D_FAULT_VALUE = DAEMON_STATE.offset("fault_value")
D_FAULT_LIMIT = DAEMON_STATE.offset("fault_limit")
D_FAULT_SEQ = DAEMON_STATE.offset("fault_seq")
D_FAULT_LATER = DAEMON_STATE.offset("fault_later")
D_FAULT_SEEN = DAEMON_STATE.offset("fault_seen")
D_ACTIVE = DAEMON_STATE.offset("active")
D_FAULTS_TOTAL = DAEMON_STATE.offset("faults_total")
D_ESTOP_REQ = DAEMON_STATE.offset("estop_req")
D_ESTOP_SEQ = DAEMON_STATE.offset("estop_seq")
D_ESTOP_COUNT = DAEMON_STATE.offset("estop_count")
D_CMD = DAEMON_STATE.offset("cmd")
D_CMD_ID = DAEMON_STATE.offset("cmd_id")
D_CMD_ARG = DAEMON_STATE.offset("cmd_arg")
D_ACK_ID = DAEMON_STATE.offset("ack_id")
D_ACK_CODE = DAEMON_STATE.offset("ack_code")
D_ACK_REASON = DAEMON_STATE.offset("ack_reason")
D_ACK_JOINT = DAEMON_STATE.offset("ack_joint")
D_ACK_VALUE = DAEMON_STATE.offset("ack_value")
D_ACK_LIMIT = DAEMON_STATE.offset("ack_limit")
D_ACK_SEQ = DAEMON_STATE.offset("ack_seq")
D_HB_ARMED = DAEMON_STATE.offset("hb_armed")
D_HB_DEADLINE = DAEMON_STATE.offset("hb_deadline")
D_EST_INIT = DAEMON_STATE.offset("est_init")
D_EST_N = DAEMON_STATE.offset("est_n")
D_STALE_RUN = DAEMON_STATE.offset("stale_run")
D_FRESH_N = DAEMON_STATE.offset("fresh_n")
D_SAT_RUN = DAEMON_STATE.offset("sat_run")
D_MISS_RUN = DAEMON_STATE.offset("miss_run")
D_HOLD = DAEMON_STATE.offset("hold")
D_REF_IDX = DAEMON_STATE.offset("ref_idx")
D_REF_SEL = DAEMON_STATE.offset("ref_sel")
D_TASK = DAEMON_STATE.offset("task")
D_LIFTED = DAEMON_STATE.offset("lifted")
D_STOP_K = DAEMON_STATE.offset("stop_k")
D_STOP_N = DAEMON_STATE.offset("stop_n")
D_STOP_C = DAEMON_STATE.offset("stop_c")
D_RAMP_K = DAEMON_STATE.offset("ramp_k")
D_RAMP_N = DAEMON_STATE.offset("ramp_n")
D_GAIN_FROM = DAEMON_STATE.offset("gain_from")
D_GAIN_TO = DAEMON_STATE.offset("gain_to")
D_REF = DAEMON_STATE.offset("ref")
D_Z = DAEMON_STATE.offset("z")
D_DQM = DAEMON_STATE.offset("dqm")
D_TRIP = DAEMON_STATE.offset("trip")
D_STILL_Q = DAEMON_STATE.offset("still_q")
D_STILL_TRAVEL = DAEMON_STATE.offset("still_travel")
D_EMF_IPREV = DAEMON_STATE.offset("emf_iprev")
D_EMF_PREV = DAEMON_STATE.offset("emf_prev")
D_EMF_POS = DAEMON_STATE.offset("emf_pos")
D_EMF_NEG = DAEMON_STATE.offset("emf_neg")
D_FAULT_HOLD = DAEMON_STATE.offset("fault_hold")
D_BRAKE_PHASE = DAEMON_STATE.offset("brake_phase")
D_BRAKE_N = DAEMON_STATE.offset("brake_n")
D_BRAKE_KEEP = DAEMON_STATE.offset("brake_keep")
D_FAULT_CAT1 = DAEMON_STATE.offset("fault_cat1")
D_RECOVERY = DAEMON_STATE.offset("recovery")
D_QLO = DAEMON_STATE.offset("qlo")
D_QHI = DAEMON_STATE.offset("qhi")
D_SLOT = DAEMON_STATE.offset("slot")
D_EFFORT = DAEMON_STATE.offset("effort")
D_THERAPY = DAEMON_STATE.offset("therapy")
D_TH_REQ = DAEMON_STATE.offset("th_req")
D_TH_REQ_SET = DAEMON_STATE.offset("th_req_set")
D_LAW = DAEMON_STATE.offset("law")
D_SIZE = DAEMON_STATE.size

# holding-brake sequence (D_BRAKE_PHASE): released only while the drives hold torque, engaged before
# the torque is dropped (except Category 0 stops, which drop it at once and let the brakes catch up)
BRAKE_ENGAGED_PHASE, BRAKE_RELEASING, BRAKE_RELEASED_PHASE, BRAKE_ENGAGING = range(4)
BRAKE_PHASE_NAMES = ("engaged", "releasing", "released", "engaging")

# ------------------------------------------------------------------ what the state says about the torque
TORQUE_MODES = (MODE_ENABLED, MODE_RUNNING, MODE_STOPPING, MODE_FREE_DRIVE)  # torque commanded (also in a
# holding FAULT and the tail of a disable)


@njit
def torque_mode(mode: int) -> bool:
    return mode == MODE_ENABLED or mode == MODE_RUNNING or mode == MODE_STOPPING or mode == MODE_FREE_DRIVE


@njit
def holding_fault(D: np.ndarray, mode: int) -> bool:
    """A latched fault of hold_faults: its smooth stop, then its end point, torque on."""
    return mode == MODE_FAULT and D[D_FAULT_HOLD] != 0.0


@njit
def disable_tail(D: np.ndarray, mode: int) -> bool:
    """IDLE after `disable`, still holding with torque until the brakes have clamped."""
    return mode == MODE_IDLE and D[D_BRAKE_KEEP] != 0.0


@njit
def torque_commanded(D: np.ndarray, mode: int) -> bool:
    """Torque is commanded in the torque modes, in a FAULT that holds and in the tail of a disable."""
    return torque_mode(mode) or holding_fault(D, mode) or disable_tail(D, mode)
