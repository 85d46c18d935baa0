"""Every safety check of the compiled cycle at its bound, per joint and per direction: just inside
does not trip, just outside trips and latches FAULT in that cycle; and the packed limits vector L
holds exactly the configured limits, each in its own joint's slot.

The bounds are computed here from the configuration (SafetyConfig, ItbotParams), never read back from
L, so a packing slip (joint 1's lower limit taken from joint 2's slot, an innovation bound three
times too wide) fails a test. The machine used has different limits per joint wherever the check is
per joint, so that reading the other joint's slot matters. `_checks` and `_latch` are the cycle's own
compiled steps; tests/test_cycle.py drives whole cycles (zero torque in the latching cycle)."""

import math

import numpy as np
import pytest

from model.params import DEFAULT_PARAMS, with_overrides
from rt_core import cycle as C
from rt_core import safety as SF
from rt_core import state as ST
from rt_core.control import O_DQHAT, O_INNOV, O_QHAT, O_SAT, O_SIZE
from rt_core.plant import SENS_FAULT, SENS_FRESH, SENS_Q1, SENS_STATUS1, STATUS_OPERATION_ENABLED, new_sensors
from rt_core.safety import (
    F_DEADLINE,
    F_FOLLOWING,
    F_HEARTBEAT,
    F_INNOVATION,
    F_JOINT_LIMIT,
    F_PLANT_SILENT,
    F_SATURATION,
    F_SENSOR_STUCK,
    F_SPEED_MISMATCH,
    F_VELOCITY,
    F_WATCHDOG,
    FAULT_NAMES,
    L_DQMAX,
    L_DT,
    L_EMF_TRAVEL,
    L_FOLLOW,
    L_HB_TIMEOUT,
    L_INNOV,
    L_MISS_N,
    L_PERIOD_NS,
    L_QMAX,
    L_QMIN,
    L_SAT_N,
    L_SILENT_N,
    L_STUCK,
    L_WATCHDOG_NS,
    SafetyConfig,
    pack_limits,
)
from wire.state import MODE_ENABLED, MODE_FAULT

P = with_overrides(DEFAULT_PARAMS, {"robot": {"dq1_max": 2.5, "dq2_max": 2.0}})  # per-joint speed limits
S = SafetyConfig(position_margin=0.05, velocity_margin=0.4, following_error=0.05, innovation_counts=25,
                 saturation_cycles=7, silence_cycles=9, missed_deadlines=11, heartbeat_timeout=0.5,
                 stuck_travel=0.02, emf_travel=0.015, watchdog_gap=0.05)
L = pack_limits(S, P)
R = P.robot
RPC = [j.rad_per_count for j in P.joints]
EPS = 1e-9
T = 100.0  # daemon time of the checked cycle (s)


def check(setup, torque_on=True):
    """One cycle's checks (and latch) on a healthy state changed by `setup(sens, D, out)`: the
    first fault's (code, joint) and the mode after the latch, (0, 0) and ENABLED if nothing tripped."""
    sens = new_sensors()
    sens[SENS_FRESH], sens[SENS_FAULT] = 1.0, 0.0
    sens[SENS_Q1:SENS_Q1 + 2] = (0.3, 0.9)
    sens[SENS_STATUS1:SENS_STATUS1 + 2] = STATUS_OPERATION_ENABLED
    D = C.new_daemon_state()
    D[ST.D_MODE] = MODE_ENABLED
    D[ST.D_EST_INIT] = 1.0
    D[ST.D_STILL_Q:ST.D_STILL_Q + 2] = math.nan  # the reading just changed: no stuck travel
    out = np.zeros(O_SIZE)
    out[O_QHAT:O_QHAT + 2] = (0.3, 0.9)
    D[ST.D_REF], D[ST.D_REF + 3] = 0.3, 0.9
    args = {"late_ns": 0, "period_ns": 1_000_000, "t": T}
    setup(sens, D, out, args)
    SF.run_checks(sens, D, L, out, True, torque_on, args["t"], args["late_ns"], args["period_ns"])
    mode = C._latch(D, L, MODE_ENABLED, 1)
    return (int(D[ST.D_TRIP]), int(D[ST.D_TRIP + 1])), mode


def estimate(j, value):
    def setup(sens, D, out, args):
        out[O_QHAT + j] = value
        D[ST.D_REF + 3 * j] = value  # no following error
    return setup


def output(slot):
    """Cases of a check fed by the controller's output `slot` (one entry per joint)."""
    def make(j, value):
        def setup(sens, D, out, args):
            out[slot + j] = value
        return setup
    return make


speed, innovation = output(O_DQHAT), output(O_INNOV)


def error(j, value):
    def setup(sens, D, out, args):
        D[ST.D_REF + 3 * j] = out[O_QHAT + j] + value
    return setup


def saturated(j, previous):
    def setup(sens, D, out, args):
        D[ST.D_SAT_RUN + j] = previous
        out[O_SAT + j] = 1.0
    return setup


def still(j, travel):
    def setup(sens, D, out, args):
        D[ST.D_STILL_Q + j] = sens[SENS_Q1 + j]  # the reading did not change ...
        D[ST.D_STILL_TRAVEL + j] = travel  # ... while the reference travelled this far (dq_ref 0 now)
    return setup


def emf(j, excess):
    def setup(sens, D, out, args):
        D[(ST.D_EMF_POS if excess > 0 else ST.D_EMF_NEG) + j] = abs(excess)
    return setup


def counter(slot, previous, **now):
    def setup(sens, D, out, args):
        D[slot] = previous
        args.update(now)
        if slot == ST.D_STALE_RUN:
            sens[SENS_FRESH] = 0.0
    return setup


def deadman(late_by):
    def setup(sens, D, out, args):
        D[ST.D_HB_ARMED] = 1.0
        D[ST.D_HB_DEADLINE] = T - late_by
    return setup


def gap(ns):
    def setup(sens, D, out, args):
        args["period_ns"] = ns
    return setup


q_lo = [R.q1_min - S.position_margin, R.q2_min - S.position_margin]
q_hi = [R.q1_max + S.position_margin, R.q2_max + S.position_margin]
dq_max = [R.dq1_max + S.velocity_margin, R.dq2_max + S.velocity_margin]
innov = [S.innovation_counts * RPC[j] for j in range(2)]
def per_joint(what, make, bounds, code, signs=(1, -1)):
    """Cases for both joints and each sign: `make(joint, value)` just inside and just outside bound."""
    return [(f"joint {j + 1} {what} {sign:+d}", make(j, sign * (bounds[j] - EPS)),
             make(j, sign * (bounds[j] + EPS)), code, j + 1) for j in range(2) for sign in signs]


BOUNDS = [  # (name, setup just inside, setup just outside, code, joint)
    *[(f"joint {j + 1} lower limit", estimate(j, q_lo[j] + EPS), estimate(j, q_lo[j] - EPS), F_JOINT_LIMIT,
       j + 1) for j in range(2)],
    *[(f"joint {j + 1} upper limit", estimate(j, q_hi[j] - EPS), estimate(j, q_hi[j] + EPS), F_JOINT_LIMIT,
       j + 1) for j in range(2)],
    *per_joint("speed", speed, dq_max, F_VELOCITY),
    *per_joint("following error", error, [S.following_error] * 2, F_FOLLOWING),
    *per_joint("innovation", innovation, innov, F_INNOVATION),
    *[(f"joint {j + 1} saturation", saturated(j, S.saturation_cycles - 2),
       saturated(j, S.saturation_cycles - 1), F_SATURATION, j + 1) for j in range(2)],
    *[(f"joint {j + 1} stuck", still(j, S.stuck_travel - EPS), still(j, S.stuck_travel), F_SENSOR_STUCK,
       j + 1) for j in range(2)],
    *[(f"joint {j + 1} back-EMF {sign:+d}", emf(j, sign * (S.emf_travel - EPS)), emf(j, sign * S.emf_travel),
       F_SPEED_MISMATCH, j + 1) for j in range(2) for sign in (1, -1)],
    ("plant silence", counter(ST.D_STALE_RUN, S.silence_cycles - 1),
     counter(ST.D_STALE_RUN, S.silence_cycles),
     F_PLANT_SILENT, 0),
    ("missed deadlines", counter(ST.D_MISS_RUN, S.missed_deadlines - 2, late_ns=1_000_001),
     counter(ST.D_MISS_RUN, S.missed_deadlines - 1, late_ns=1_000_001), F_DEADLINE, 0),
    ("a late cycle is one beyond a period", counter(ST.D_MISS_RUN, S.missed_deadlines - 1, late_ns=1_000_000),
     counter(ST.D_MISS_RUN, S.missed_deadlines - 1, late_ns=1_000_001), F_DEADLINE, 0),
    ("deadman", deadman(0.0), deadman(1e-6), F_HEARTBEAT, 0),
    ("watchdog", gap(round(S.watchdog_gap * 1e9)), gap(round(S.watchdog_gap * 1e9) + 1), F_WATCHDOG, 0),
]
IDS = [b[0] for b in BOUNDS]
TORQUE_CHECKS = [b for b in BOUNDS if b[3] not in (F_PLANT_SILENT, F_INNOVATION, F_HEARTBEAT)]


@pytest.mark.parametrize("name, inside, outside, code, joint", BOUNDS, ids=IDS)
def test_each_check_trips_just_outside_its_bound_and_not_just_inside(name, inside, outside, code, joint):
    assert check(inside) == ((0, 0), MODE_ENABLED)
    tripped, mode = check(outside)
    assert tripped == (code, joint), (name, FAULT_NAMES[tripped[0]])
    assert mode == MODE_FAULT  # latched in that cycle


@pytest.mark.parametrize("name, inside, outside, code, joint", TORQUE_CHECKS,
                         ids=[b[0] for b in TORQUE_CHECKS])
def test_torque_checks_do_not_trip_with_the_torque_off(name, inside, outside, code, joint):
    assert check(outside, torque_on=False)[0] == (0, 0)


def test_the_packed_limits_are_the_configured_ones_in_their_own_joints_slot():
    """L entry by entry against the configuration (the checks above use the configuration, so a slot
    mix-up that both pack_limits and the kernel agreed on would still be caught here)."""
    expected = {
        L_QMIN: q_lo[0], L_QMIN + 1: q_lo[1], L_QMAX: q_hi[0], L_QMAX + 1: q_hi[1],
        L_DQMAX: dq_max[0], L_DQMAX + 1: dq_max[1],
        L_FOLLOW: S.following_error, L_FOLLOW + 1: S.following_error,
        L_INNOV: innov[0], L_INNOV + 1: innov[1], L_SAT_N: S.saturation_cycles, L_SILENT_N: S.silence_cycles,
        L_MISS_N: S.missed_deadlines, L_DT: P.timing.rt_dt, L_PERIOD_NS: 1_000_000,
        L_HB_TIMEOUT: S.heartbeat_timeout, L_STUCK: S.stuck_travel, L_EMF_TRAVEL: S.emf_travel,
        L_WATCHDOG_NS: 50_000_000,
    }
    for slot, value in expected.items():
        assert L[slot] == value, slot
    assert innov[0] == pytest.approx(25 * 2 * math.pi / 4800)  # 25 hall counts of 1.309 mrad
    assert q_lo[0] == pytest.approx(math.radians(-85) - 0.05) and q_hi[1] == pytest.approx(math.pi + 0.05)
