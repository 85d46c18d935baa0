"""The compiled RT cycle in-process, driven with synthetic sensor vectors (plain NumPy, no threads, no
sockets): safety checks, latching, reset rules, smooth stop, e-stop, mailbox semantics."""

import math

import numpy as np
import pytest

from model.params import DEFAULT_PARAMS
from rt_core import cycle as C
from rt_core import mailbox as MB
from rt_core import safety as SF
from rt_core import state as ST
from rt_core.control import K_KP, O_DQHAT, O_QHAT, ControllerConfig
from rt_core.dfk import S_X
from rt_core.plant import (
    EFFORT_CURRENT,
    SENS_COUNT1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_FRESH,
    SENS_IMEAN1,
    SENS_Q1,
    SENS_STATUS1,
    SENS_T,
    SENS_VOLT1,
    STATUS_FAULT,
    STATUS_OPERATION_ENABLED,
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
    FAULT_NAMES,
    SafetyConfig,
    SafetyConfigError,
    fault_message,
    pack_limits,
)
from rt_core.tasks import build_task
from rt_core.telemetry import T_FAULT, T_MODE, T_TAU1
from rt_core.trajectory import min_jerk_joint
from wire.state import MODE_ENABLED, MODE_ESTOP, MODE_FAULT, MODE_IDLE, MODE_RUNNING, MODE_STOPPING

P = DEFAULT_PARAMS
DT = P.timing.rt_dt
RPC = np.array([j.rad_per_count for j in P.joints])
HOME = (0.3, 0.9)  # rad: well inside the limits, gravity-loaded
LOOSE = dict(following_error=1.0, innovation_counts=10000.0, velocity_margin=10.0, position_margin=0.085,
             stuck_travel=1.0, saturation_cycles=100000, silence_cycles=100000, missed_deadlines=100000)


class Harness:
    """One RtBuffers and a synthetic plant: the measured angles are `q` (quantised like hall counts),
    at rest unless a test moves them, or following the reference (`track=True`)."""

    def __init__(self, safety=None, controller=None, q=HOME, lockstep=False):
        self.b = C.RtBuffers(P, controller or ControllerConfig(), safety or SafetyConfig(), lockstep=lockstep)
        self.q = np.array(q, dtype=float)
        self.fresh = True
        self.track = False
        self.late_ns = 0
        self.period_ns = 1_000_000  # time since the previous cycle's start
        self.t = 0.0
        self.override = {}  # sensor slot -> value, applied after the synthetic sample

    @property
    def D(self):
        return self.b.D

    @property
    def mode(self):
        return int(self.D[ST.D_MODE])

    @property
    def seq(self):
        return int(self.D[ST.D_SEQ])

    def fill(self):
        s = self.b.sens
        s[SENS_FRESH] = 1.0 if self.fresh else 0.0
        if self.fresh:
            counts = np.floor(self.q / RPC)
            s[SENS_COUNT1:SENS_COUNT1 + 2] = counts
            s[SENS_Q1:SENS_Q1 + 2] = (counts + 0.5) * RPC
            s[SENS_STATUS1:SENS_STATUS1 + 2] = STATUS_OPERATION_ENABLED
            s[SENS_FAULT] = 0.0
            s[SENS_T] = self.t
        for k, v in self.override.items():
            s[k] = v

    def step(self, n=1, dq=(0.0, 0.0)):
        """n cycles; the synthetic arm moves at dq (rad/s) unless it tracks the reference."""
        for _ in range(n):
            self.fill()
            self.b.cycle(self.t, self.late_ns, self.period_ns, 0)
            self.b.promote()
            self.t += DT
            if self.track:
                self.q = self.D[[ST.D_REF, ST.D_REF + 3]].copy()
            else:
                self.q = self.q + np.asarray(dq) * DT

    def command(self, cmd, arg0=0.0, arg1=0.0):
        cid = self.b.post(cmd, arg0, arg1)
        self.step()
        ack = self.b.ack(cid)
        assert ack is not None
        return ack

    def settle(self):
        self.step(int(self.b.L[SF.L_SETTLE_N]) + 5)

    def enabled(self):
        self.settle()
        assert self.command(MB.CMD_ENABLE).ok and self.mode == MODE_ENABLED
        self.step(int(self.b.L[SF.L_BRAKE_REL_N]) + 5)  # the brakes open after the torque is on
        assert self.D[ST.D_BRAKE_PHASE] == ST.BRAKE_RELEASED_PHASE
        return self

    def start(self, traj, lifted=False):
        serial = self.b.stage_task(traj.ref_array())
        return self.command(MB.CMD_START, serial, float(lifted))

    def ring_row(self, seq):
        slot = seq % self.b.ring.shape[0]
        assert self.b.ring_seq[slot] == seq
        return self.b.ring[slot]

    def fault(self):
        D = self.D
        return (int(D[ST.D_FAULT]), int(D[ST.D_FAULT_JOINT]), float(D[ST.D_FAULT_VALUE]),
                float(D[ST.D_FAULT_LIMIT]))


def run_until_fault(h, max_cycles, dq=(0.0, 0.0)):
    """Step until the mode is FAULT; returns the seq of that cycle, asserting torque was on before."""
    for _ in range(max_cycles):
        seq = h.seq
        h.step(dq=dq)
        if h.mode == MODE_FAULT:
            return seq
        assert np.any(h.b.tau != 0.0), "torque should be on until the fault"
    raise AssertionError(f"no fault within {max_cycles} cycles")


def assert_tripped_with_zero_torque(h, seq, code, joint):
    got = h.fault()
    assert (got[0], got[1]) == (code, joint), FAULT_NAMES[got[0]]
    assert np.all(h.b.tau == 0.0)  # the torque sent at the next exchange
    row = h.ring_row(seq)
    assert row[T_MODE] == MODE_FAULT and row[T_FAULT] == code
    assert row[T_TAU1] == 0.0 and row[T_TAU1 + 1] == 0.0
    assert int(h.D[ST.D_FAULT_SEQ]) == seq


# ------------------------------------------------------------------ start-up, estimator, enable


def test_idle_is_torque_free_and_the_filter_starts_from_the_first_fresh_sample():
    h = Harness()
    h.fresh = False
    h.b.sens[SENS_Q1:SENS_Q1 + 2] = math.nan
    h.step(3)
    assert h.D[ST.D_EST_INIT] == 0.0 and np.all(h.b.tau == 0.0) and h.mode == MODE_IDLE
    h.fresh = True
    h.step()
    assert h.D[ST.D_EST_INIT] == 1.0
    assert np.allclose(h.b.out[O_QHAT:O_QHAT + 2], HOME, atol=RPC.max())  # from the sample, not from 0
    h.step(200)
    assert np.all(h.b.tau == 0.0) and h.mode == MODE_IDLE


def test_enable_is_refused_until_the_estimator_settled_then_holds_the_estimate():
    h = Harness(controller=ControllerConfig(kind="fbc"))  # no d_hat: the static arm's "support" not cancelled
    h.step(5)
    ack = h.command(MB.CMD_ENABLE)
    assert (ack.code, ack.reason) == (MB.ACK_REJECTED, MB.R_NOT_SETTLED) and h.mode == MODE_IDLE
    h.settle()
    ack = h.command(MB.CMD_ENABLE)
    assert ack.ok and h.mode == MODE_ENABLED
    assert np.all(h.b.tau == 0.0)  # the enabling cycle itself still ran with torque off, brakes engaged
    hold = h.D[ST.D_HOLD:ST.D_HOLD + 2].copy()
    assert np.allclose(hold, HOME, atol=RPC.max())
    h.step(50)
    assert abs(h.b.tau[0]) > 0.5  # holding against gravity
    assert h.command(MB.CMD_ENABLE).code == MB.ACK_INVALID_STATE  # enable twice


def test_enable_while_moving_decelerates_smoothly_before_holding():
    h = Harness(SafetyConfig(**LOOSE))
    h.settle()
    h.step(300, dq=(0.4, 0.0))
    ack = h.command(MB.CMD_ENABLE)
    assert ack.ok and h.mode == MODE_STOPPING
    h.track = True
    refs = []
    while h.mode == MODE_STOPPING:
        h.step()
        refs.append(h.D[ST.D_REF:ST.D_REF + 6].copy())
    assert h.mode == MODE_ENABLED and abs(refs[-1][1]) < 1e-9
    assert max(abs(r[2]) for r in refs) <= 5.0 * (1 + 1e-6)


def test_enable_outside_the_soft_limits_is_refused():
    h = Harness(q=(P.robot.q1_max + 0.1, 0.9))
    h.settle()
    ack = h.command(MB.CMD_ENABLE)
    assert (ack.code, ack.reason, ack.joint) == (MB.ACK_REJECTED, MB.R_OUT_OF_LIMITS, 1)


# ------------------------------------------------------------------ every safety check


def _ramp(joint, speed):
    dq = [0.0, 0.0]
    dq[joint] = speed
    return tuple(dq)


def test_joint_limit():
    h = Harness(SafetyConfig(**{**LOOSE, "position_margin": 0.05}), q=(P.robot.q1_max - 0.02, 0.9)).enabled()
    seq = run_until_fault(h, 2000, dq=_ramp(0, 0.3))
    assert_tripped_with_zero_torque(h, seq, F_JOINT_LIMIT, 1)
    _, _, value, limit = h.fault()
    assert value > limit == pytest.approx(P.robot.q1_max + 0.05)


def test_velocity_limit():
    h = Harness(SafetyConfig(**{**LOOSE, "velocity_margin": 0.5})).enabled()
    seq = run_until_fault(h, 2000, dq=_ramp(1, -4.0))
    assert_tripped_with_zero_torque(h, seq, F_VELOCITY, 2)
    _, _, value, limit = h.fault()
    assert value < -limit and limit == pytest.approx(P.robot.dq2_max + 0.5)


def test_following_error():
    h = Harness(SafetyConfig(**{**LOOSE, "following_error": 0.05, "category1_faults": ()})).enabled()
    seq = run_until_fault(h, 2000, dq=_ramp(1, 0.3))
    assert_tripped_with_zero_torque(h, seq, F_FOLLOWING, 2)
    msg = fault_message(*h.fault())
    assert msg.startswith("FOLLOWING_ERROR: joint 2 error 0.05") and msg.endswith("exceeds 0.0500 rad")


def test_sustained_torque_saturation():
    h = Harness(SafetyConfig(**{**LOOSE, "saturation_cycles": 50}), ControllerConfig(kind="fbc")).enabled()
    seq = run_until_fault(h, 2000, dq=(2.0, 0.0))  # dragged away: kp e + kd de ~ 100 rad/s^2 x M11 > 31 N m
    assert_tripped_with_zero_torque(h, seq, F_SATURATION, 1)
    assert h.fault()[2] == 50


def _stuck_run(h, traj):
    """Start `traj` with the synthetic arm frozen where it is; step until FAULT. Returns the seq of the
    latching cycle and the reference travel |dq_ref| dt summed over the cycles up to it, computed here
    from the table (the arm never moves, so the reading never changes)."""
    assert h.start(traj).ok
    travel = np.zeros(2)
    for _ in range(len(traj)):
        seq = h.seq
        h.step()
        travel += np.abs(h.D[[ST.D_REF + 1, ST.D_REF + 4]]) * DT
        if h.mode == MODE_FAULT:
            return seq, travel
    raise AssertionError("no fault")


def test_a_frozen_reading_trips_sensor_stuck_once_the_reference_travelled_stuck_travel():
    h = Harness(SafetyConfig(**{**LOOSE, "stuck_travel": 0.02})).enabled()
    q0 = h.b.out[O_QHAT:O_QHAT + 2].copy()
    traj = min_jerk_joint(q0, (q0[0] + 0.3, q0[1] + 0.1), 1.0, P)  # joint 1 travels faster: trips first
    seq, travel = _stuck_run(h, traj)
    assert_tripped_with_zero_torque(h, seq, F_SENSOR_STUCK, 1)
    _, _, value, limit = h.fault()
    assert limit == 0.02 and value == pytest.approx(travel[0]) and value >= 0.02
    assert travel[0] - abs(h.D[ST.D_REF + 1]) * DT < 0.02  # one cycle earlier it had not travelled enough
    assert fault_message(*h.fault()).startswith("SENSOR_STUCK: joint 1 reading unchanged while the reference "
                                                f"travelled {value:.4f} rad")


def test_a_tracking_arm_never_trips_sensor_stuck():
    h = Harness(SafetyConfig(stuck_travel=4.1 * max(RPC))).enabled()  # the smallest allowed limit
    h.track = True  # the reading follows the reference, quantised to whole counts
    q0 = h.b.out[O_QHAT:O_QHAT + 2].copy()
    for speed_time in (0.5, 3.0, 20.0):  # fast to very slow: slow moves cross a count only now and then
        traj = min_jerk_joint(q0, (q0[0] + 0.2, q0[1] - 0.1), speed_time, P, dwell=0.1)
        assert h.start(traj).ok
        h.step(len(traj) + 2)
        assert h.mode == MODE_ENABLED and h.fault()[0] == 0
        traj = min_jerk_joint(h.b.out[O_QHAT:O_QHAT + 2].copy(), q0, speed_time, P, dwell=0.1)
        assert h.start(traj).ok
        h.step(len(traj) + 2)
        assert h.mode == MODE_ENABLED and h.fault()[0] == 0


def test_sensor_stuck_travel_restarts_when_the_reading_changes_and_ignores_stale_samples():
    h = Harness(SafetyConfig(**{**LOOSE, "stuck_travel": 0.02, "silence_cycles": 1000})).enabled()
    q0 = h.b.out[O_QHAT:O_QHAT + 2].copy()
    traj = min_jerk_joint(q0, (q0[0] + 0.3, q0[1]), 1.0, P)
    assert h.start(traj).ok
    for _ in range(60):  # the reference travels 0.18 rad; a one-count step every 10 ms restarts the travel
        h.q = h.q + np.array([RPC[0], 0.0])
        h.step(10)
        assert h.mode == MODE_RUNNING and h.D[ST.D_STILL_TRAVEL] < 0.02
    h.fresh = False  # stale: no information, no travel (PLANT_SILENT watches this)
    before = h.D[ST.D_STILL_TRAVEL]
    h.step(50)
    assert h.mode == MODE_RUNNING and h.D[ST.D_STILL_TRAVEL] == before


def test_sensor_stuck_does_not_count_while_the_torque_is_off():
    h = Harness(SafetyConfig(**{**LOOSE, "stuck_travel": 0.02}))
    h.settle()
    h.step(500)
    assert h.mode == MODE_IDLE and h.D[ST.D_STILL_TRAVEL] == 0.0


def test_stuck_travel_below_four_counts_is_refused_with_the_machine_figure():
    with pytest.raises(SafetyConfigError, match=r"stuck_travel = 0\.001: must be at least 4 hall counts"):
        pack_limits(SafetyConfig(stuck_travel=0.001), P)


EMF_K = np.array([j.direction * j.gear_ratio * j.kt for j in P.joints])  # V per joint rad/s
EMF_R = np.array([j.resistance for j in P.joints])


def _emf_sample(h, speed, current=(0.0, 0.0)):
    """Sensor slots of a plant reporting period means: the voltage that a motor turning its joint at
    `speed` (rad/s) draws with a steady `current` (A), so its back-EMF speed is exactly `speed`."""
    speed, current = np.asarray(speed, float), np.asarray(current, float)
    volt = EMF_R * current + EMF_K * speed
    h.override = {SENS_EFFORT_KIND: EFFORT_CURRENT, SENS_EFFORT1: current[0], SENS_EFFORT1 + 1: current[1],
                  SENS_IMEAN1: current[0], SENS_IMEAN1 + 1: current[1], SENS_VOLT1: volt[0],
                  SENS_VOLT1 + 1: volt[1]}


def test_speed_mismatch_trips_once_the_back_emf_ran_emf_travel_ahead_of_the_estimate():
    h = Harness(SafetyConfig(**{**LOOSE, "emf_travel": 0.015, "emf_speed_tolerance": 0.1})).enabled()
    _emf_sample(h, (0.0, 0.0))
    h.step(5)  # consistent: the reading and the back-EMF both say "at rest"
    d = ST.DAEMON_STATE.view(h.D)
    assert np.all(d.emf_pos == 0.0) and np.all(d.emf_neg == 0.0)
    _emf_sample(h, (0.0, -0.5))  # joint 2's motor turns, its reading stands still
    sums = [0.0]
    while h.mode == MODE_ENABLED:
        seq = h.seq
        h.step()
        sums.append(sums[-1] + (0.5 + h.b.out[O_DQHAT + 1] - 0.1) * DT)  # -diff - tol, diff = -0.5 - dq_hat
        assert h.D[ST.D_EMF_NEG + 1] == pytest.approx(sums[-1], abs=1e-12)
    assert_tripped_with_zero_torque(h, seq, F_SPEED_MISMATCH, 2)
    _, _, value, limit = h.fault()
    assert value == pytest.approx(-sums[-1]) and limit == 0.015 and sums[-2] < 0.015 <= sums[-1]
    assert 35 <= len(sums) - 1 <= 40  # 0.015 rad at ~0.4 rad/s beyond the tolerance: ~38 cycles
    assert fault_message(*h.fault()).startswith("SPEED_MISMATCH: joint 2 back-EMF speed ran -0.015")


def test_speed_mismatch_tolerance_grows_with_current_by_the_resistance_uncertainty():
    safety = SafetyConfig(**{**LOOSE, "emf_travel": 0.005, "emf_speed_tolerance": 0.1,
                             "emf_resistance_uncertainty": 0.3})
    current = 4.0  # A: the tolerance on joint 1 becomes 0.1 + 0.3 R 4 / (N ke)
    tol = 0.1 + 0.3 * EMF_R[0] * current / EMF_K[0]
    h = Harness(safety).enabled()
    _emf_sample(h, (0.9 * tol, 0.0), (current, 0.0))
    h.step(500)
    assert h.mode == MODE_ENABLED and h.D[ST.D_EMF_POS] == 0.0
    _emf_sample(h, (1.5 * tol, 0.0), (current, 0.0))
    h.step(500)
    assert h.mode == MODE_FAULT and h.fault()[:2] == (F_SPEED_MISMATCH, 1)


def test_an_oscillating_speed_difference_cancels_a_drift_adds_up():
    """The filter's lag under a patient's bursts swings both ways; a stuck sensor's error does not."""
    h = Harness(SafetyConfig(**{**LOOSE, "emf_travel": 0.015, "emf_speed_tolerance": 0.1})).enabled()
    for k in range(60):  # +-0.5 rad/s in 10-cycle halves, 0.6 s: 0.3 rad of |difference| in all
        _emf_sample(h, (0.5 if k % 2 else -0.5, 0.0))
        h.step(10)
        assert h.mode == MODE_ENABLED and h.D[ST.D_EMF_POS] < 0.006 and h.D[ST.D_EMF_NEG] < 0.006
    _emf_sample(h, (0.5, 0.0))
    h.step(50)
    assert h.mode == MODE_FAULT and h.fault()[:2] == (F_SPEED_MISMATCH, 1)


def test_speed_mismatch_is_off_without_voltages_and_while_the_torque_is_off():
    h = Harness(SafetyConfig(**{**LOOSE, "emf_travel": 0.001}))
    h.settle()
    _emf_sample(h, (2.0, 2.0))
    h.step(50)  # IDLE: a hand-moved or falling arm with the drives off is not a fault
    assert h.mode == MODE_IDLE and not np.any(h.D[ST.D_EMF_POS:ST.D_EMF_NEG + 2])
    h.override = {k: math.nan for k in (SENS_VOLT1, SENS_VOLT1 + 1, SENS_IMEAN1, SENS_IMEAN1 + 1)}  # CAN
    assert h.command(MB.CMD_ENABLE).ok
    h.step(50)
    assert h.mode == MODE_ENABLED and not np.any(h.D[ST.D_EMF_POS:ST.D_EMF_NEG + 2])


def test_non_finite_estimate():
    h = Harness().enabled()
    h.b.S[S_X + 1] = math.nan
    seq = h.seq
    h.step()
    assert_tripped_with_zero_torque(h, seq, F_ESTIMATOR, 1)


def test_innovation_beyond_its_bound_in_counts():
    h = Harness(SafetyConfig(innovation_counts=25)).enabled()
    h.q = h.q + np.array([0.0, 100 * RPC[1]])  # 100 lost hall counts at joint 2
    seq = h.seq
    h.step()
    assert_tripped_with_zero_torque(h, seq, F_INNOVATION, 2)
    assert "INNOVATION: joint 2 innovation +0.13" in fault_message(*h.fault())


def test_plant_silence_trips_at_exactly_silence_cycles():
    h = Harness(SafetyConfig(silence_cycles=20)).enabled()
    h.fresh = False
    h.step(19)
    assert h.mode == MODE_ENABLED  # prediction only, still holding
    seq = h.seq
    h.step()
    assert_tripped_with_zero_torque(h, seq, F_PLANT_SILENT, 0)
    assert h.fault()[2] == 20


@pytest.mark.parametrize("slot,value,joint", [(SENS_FAULT, 2.0, 0),
                                              (SENS_STATUS1 + 1, float(STATUS_FAULT), 2)])
def test_plant_fault(slot, value, joint):
    h = Harness().enabled()
    h.override = {slot: value}
    seq = h.seq
    h.step()
    assert_tripped_with_zero_torque(h, seq, F_PLANT_FAULT, joint)


def test_invalid_sensor_reading():
    h = Harness().enabled()
    h.override = {SENS_Q1: math.nan}
    seq = h.seq
    h.step()
    assert_tripped_with_zero_torque(h, seq, F_SENSOR_INVALID, 1)
    assert np.all(np.isfinite(h.b.S))  # the NaN never reached the filter


def test_consecutive_missed_deadlines():
    h = Harness(SafetyConfig(missed_deadlines=20)).enabled()
    h.late_ns = 2_000_000
    h.step(19)
    h.late_ns = 0
    h.step()  # one on-time cycle resets the run
    h.late_ns = 2_000_000
    h.step(19)
    assert h.mode == MODE_ENABLED
    seq = h.seq
    h.step()
    assert_tripped_with_zero_torque(h, seq, F_DEADLINE, 0)


@pytest.mark.parametrize("gap", [0.05, 0.2])
def test_one_stall_beyond_the_watchdog_gap_faults_in_the_first_cycle_after_it(gap):
    """One long gap between two cycles (a frozen process: one late cycle, far below missed_deadlines)
    latches WATCHDOG in the cycle that follows the gap, with zero torque; a gap just inside does not."""
    h = Harness(SafetyConfig(watchdog_gap=gap)).enabled()
    h.period_ns = round(gap * 1e9)  # exactly at the bound: tolerated
    h.late_ns = h.period_ns - 1_000_000
    h.step()
    assert h.mode == MODE_ENABLED
    h.period_ns, h.late_ns = 1_000_000, 0
    h.step(3)
    h.period_ns = round(gap * 1e9) + 1
    h.late_ns = h.period_ns - 1_000_000
    seq = h.seq
    h.step()
    assert_tripped_with_zero_torque(h, seq, F_WATCHDOG, 0)
    assert h.fault()[2:] == pytest.approx((gap + 1e-9, gap))
    assert fault_message(*h.fault()).startswith(f"WATCHDOG: {gap * 1e3:.1f} ms between two cycles")


def test_the_watchdog_is_the_root_cause_recorded_and_does_not_run_with_torque_off():
    h = Harness(SafetyConfig(watchdog_gap=0.05))
    h.settle()
    h.period_ns = 2_000_000_000  # a 2 s stall while IDLE: nothing is commanded, nothing to hold
    h.step()
    assert h.mode == MODE_IDLE and h.D[ST.D_FAULT] == 0
    h.period_ns = 1_000_000
    assert h.command(MB.CMD_ENABLE).ok
    h.step(5)
    h.q = h.q + np.array([0.0, 100 * RPC[1]])  # the arm moved during the stall: the innovation trips too
    h.period_ns = 300_000_000
    seq = h.seq
    h.step()
    assert_tripped_with_zero_torque(h, seq, F_WATCHDOG, 0)
    assert int(h.D[ST.D_FAULT_SEEN]) == (1 << F_WATCHDOG) | (1 << F_INNOVATION)
    h.period_ns = 1_000_000
    h.q = h.D[[ST.D_Z, ST.D_Z + 1]].copy()
    h.step(2)
    assert h.command(MB.CMD_RESET).ok and h.mode == MODE_IDLE  # a stall leaves no persisting cause


@pytest.mark.parametrize("on_simulated", [False, True])
def test_a_lockstep_plant_has_the_watchdog_only_when_asked(on_simulated):
    """A simulation in virtual time stops with the loop: a 2 s gap holds no stale torque there, so the
    watchdog is off for it unless watchdog_on_simulated; every other check still runs."""
    h = Harness(SafetyConfig(watchdog_gap=0.05, watchdog_on_simulated=on_simulated), lockstep=True).enabled()
    h.period_ns = 2_000_000_000
    h.late_ns = h.period_ns - 1_000_000
    seq = h.seq
    h.step()
    if on_simulated:
        assert_tripped_with_zero_torque(h, seq, F_WATCHDOG, 0)
    else:
        assert h.mode == MODE_ENABLED and h.D[ST.D_FAULT] == 0
        h.period_ns, h.late_ns = 1_000_000, 0
        h.step(3)
        h.q = h.q + np.array([0.0, 100 * RPC[1]])  # a sensor jump still trips its own check
        seq = h.seq
        h.step()
        assert_tripped_with_zero_torque(h, seq, F_INNOVATION, 2)
    with pytest.raises(SafetyConfigError, match="watchdog_on_simulated = 1: must be true or false"):
        SafetyConfig(watchdog_on_simulated=1)


def test_watchdog_gap_below_two_periods_is_refused():
    with pytest.raises(SafetyConfigError, match=r"watchdog_gap = 0.0015: must be at least 2 periods"):
        pack_limits(SafetyConfig(watchdog_gap=0.0015), P)


def test_heartbeat_deadman():
    h = Harness(SafetyConfig(heartbeat_timeout=0.1, category1_faults=())).enabled()
    h.D[ST.D_HB_DEADLINE] = h.t + 0.1
    h.D[ST.D_HB_ARMED] = 1.0
    h.step(95)
    assert h.mode == MODE_ENABLED
    h.D[ST.D_HB_DEADLINE] = h.t + 0.1  # refreshed in time
    h.step(95)
    assert h.mode == MODE_ENABLED
    seq = run_until_fault(h, 20)
    assert_tripped_with_zero_torque(h, seq, F_HEARTBEAT, 0)
    assert h.D[ST.D_HB_ARMED] == 0.0


def test_torque_checks_do_not_run_while_torque_is_off():
    h = Harness(SafetyConfig(following_error=0.01, missed_deadlines=5))
    h.settle()
    h.late_ns = 5_000_000
    h.step(100, dq=(0.5, 0.0))  # falling and late, but drives are off
    assert h.mode == MODE_IDLE and h.D[ST.D_FAULT] == 0


# ------------------------------------------------------------------ latching and reset


def test_faults_latch_the_first_is_kept_later_ones_are_counted():
    h = Harness(SafetyConfig(**{**LOOSE, "following_error": 0.05, "silence_cycles": 10})).enabled()
    seq = run_until_fault(h, 2000, dq=_ramp(0, 0.5))
    first = h.fault()
    h.q = np.array(HOME)
    h.step(500)  # the cause is gone: still latched, torque off
    assert h.mode == MODE_FAULT and h.fault() == first and np.all(h.b.tau == 0.0)
    h.fresh = False
    h.step(20)  # a later fault: counted, the first kept
    assert h.fault() == first and h.D[ST.D_FAULT_SEQ] == seq
    assert h.D[ST.D_FAULT_LATER] == 1 and int(h.D[ST.D_FAULT_SEEN]) & (1 << F_PLANT_SILENT)


def test_reset_rules():
    h = Harness(SafetyConfig(silence_cycles=10, alive_cycles=10)).enabled()
    assert h.command(MB.CMD_RESET).code == MB.ACK_INVALID_STATE  # nothing to reset
    h.fresh = False
    h.step(15)
    assert h.mode == MODE_FAULT
    ack = h.command(MB.CMD_RESET)
    assert (ack.code, ack.reason, int(ack.value)) == (MB.ACK_REJECTED, MB.R_CAUSE_PERSISTS, F_PLANT_SILENT)
    h.fresh = True
    h.step(3)
    ack = h.command(MB.CMD_RESET)  # fresh again, but not for alive_cycles yet
    assert (ack.code, ack.reason) == (MB.ACK_REJECTED, MB.R_PLANT_NOT_ALIVE)
    h.step(10)
    ack = h.command(MB.CMD_RESET)
    assert ack.ok and h.mode == MODE_IDLE and h.D[ST.D_FAULT] == 0
    h.step()
    assert h.D[ST.D_EST_N] == 1  # the filter restarted from a fresh sample
    assert h.command(MB.CMD_ENABLE).reason == MB.R_NOT_SETTLED


def test_reset_in_the_cycle_a_fault_latches_is_refused():
    h = Harness(SafetyConfig(silence_cycles=5)).enabled()
    h.step()
    h.fresh = False
    h.step(4)
    h.D[ST.D_MODE] = MODE_FAULT  # a reset already queued for an earlier fault ...
    h.D[ST.D_FAULT] = 0
    ack = h.command(MB.CMD_RESET)  # ... meets a new one latched in the same cycle
    assert (ack.code, ack.reason) == (MB.ACK_REJECTED, MB.R_JUST_LATCHED)
    assert h.D[ST.D_FAULT] == F_PLANT_SILENT


def test_a_fault_during_a_task_ends_it():
    h = Harness(SafetyConfig(silence_cycles=5)).enabled()
    h.track = True
    assert h.start(min_jerk_joint(h.b.out[O_QHAT:O_QHAT + 2], (0.5, 1.2), 1.0, P)).ok
    h.step(100)
    h.fresh = False
    h.step(5)
    assert h.mode == MODE_FAULT and h.D[ST.D_TASK] == 0 and np.all(h.b.tau == 0.0)


# ------------------------------------------------------------------ tasks, smooth stop, e-stop


def test_task_runs_and_ends_holding_its_last_point():
    h = Harness().enabled()
    h.track = True
    q0 = h.b.out[O_QHAT:O_QHAT + 2].copy()
    traj = min_jerk_joint(q0, (0.45, 1.1), 0.5, P, dwell=0.1)
    assert h.start(traj).ok and h.mode == MODE_RUNNING
    h.step(len(traj) - 1)
    assert h.mode == MODE_RUNNING
    h.step()
    assert h.mode == MODE_ENABLED and np.allclose(h.D[ST.D_HOLD:ST.D_HOLD + 2], traj.q[-1], atol=0)
    h.step(10)
    assert np.allclose(h.D[[ST.D_REF, ST.D_REF + 3]], traj.q[-1])


def test_a_task_ending_with_a_move_holds_its_last_point_without_stopping():
    """The repetitive task ends with a Cartesian move and no dwell: its last row is exactly at rest
    (it was 3.3e-15 rad/s, which the cycle took for motion and stopped over 50 cycles of STOPPING)."""
    h = Harness().enabled()
    h.track = True
    traj = build_task("repetitive", {"cycles": 1}, P, h.b.out[O_QHAT:O_QHAT + 2].copy())
    assert np.all(traj.ref_array()[-1, [1, 2, 4, 5]] == 0.0)
    assert h.start(traj).ok
    modes = []
    for _ in range(len(traj) + 5):
        h.step()
        modes.append(h.mode)
    assert MODE_STOPPING not in modes and modes[-1] == MODE_ENABLED
    assert modes.index(MODE_ENABLED) == len(traj) - 1  # the cycle that runs the last row holds it


def test_start_checks_mode_and_that_the_robot_has_not_moved():
    h = Harness()
    h.settle()
    traj = min_jerk_joint(HOME, (0.45, 1.1), 0.5, P)
    assert h.start(traj).code == MB.ACK_INVALID_STATE
    h.command(MB.CMD_ENABLE)
    h.step(int(h.b.L[SF.L_BRAKE_REL_N]))
    far = min_jerk_joint((0.35, 0.9), (0.45, 1.1), 0.5, P)
    ack = h.start(far)
    assert (ack.code, ack.reason, ack.joint) == (MB.ACK_REJECTED, MB.R_MOVED, 1) and h.mode == MODE_ENABLED


def test_start_waits_for_its_own_table():
    h = Harness().enabled()
    traj = min_jerk_joint(h.b.out[O_QHAT:O_QHAT + 2], (0.45, 1.1), 0.5, P)
    h.b.stage_task(traj.ref_array())
    cid = h.b.post(MB.CMD_START, h.b.staged[0] + 1.0)  # names a table the cycle has not been handed
    h.step(3)
    assert h.b.ack(cid) is None and h.mode == MODE_ENABLED
    h.b.cancel()


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.8])
def test_smooth_stop_never_jumps(fraction):
    h = Harness().enabled()
    h.track = True
    q0 = h.b.out[O_QHAT:O_QHAT + 2].copy()
    traj = min_jerk_joint(q0, (q0[0] + 0.8, q0[1] - 0.6), 1.5, P)
    assert h.start(traj).ok
    refs = []
    for _ in range(int(fraction * len(traj))):
        h.step()
        refs.append(h.D[ST.D_REF:ST.D_REF + 6].copy())
    stop_at = len(refs)
    assert h.command(MB.CMD_STOP).ok and h.mode == MODE_STOPPING
    refs.append(h.D[ST.D_REF:ST.D_REF + 6].copy())
    assert h.command(MB.CMD_STOP).ok and h.mode == MODE_STOPPING  # stop while stopping: a no-op
    refs.append(h.D[ST.D_REF:ST.D_REF + 6].copy())
    while h.mode == MODE_STOPPING:
        h.step()
        refs.append(h.D[ST.D_REF:ST.D_REF + 6].copy())
    assert h.mode == MODE_ENABLED
    h.step(5)
    refs.append(h.D[ST.D_REF:ST.D_REF + 6].copy())
    r = np.array(refs)
    q, dq, ddq = r[:, [0, 3]], r[:, [1, 4]], r[:, [2, 5]]
    a_max = max(5.0, np.abs(ddq[stop_at]).max())
    # continuous position and velocity: one period's worth of change at most, never a jump
    assert np.all(np.abs(np.diff(q, axis=0)) <= np.abs(dq[:-1]) * DT + a_max * DT**2 + 1e-12)
    assert np.all(np.abs(np.diff(dq, axis=0)) <= a_max * DT * 1.001 + 1e-6)
    assert np.abs(ddq[stop_at:]).max() <= a_max * (1 + 1e-6)  # within the deceleration limit
    assert np.all(np.abs(dq[-1]) < 1e-9) and np.all(np.abs(dq[stop_at]) > 0.05)  # was moving, now rests


def test_task_that_ends_moving_is_stopped_smoothly():
    h = Harness().enabled()
    h.track = True
    q0 = h.b.out[O_QHAT:O_QHAT + 2].copy()
    traj = min_jerk_joint(q0, (q0[0] + 0.5, q0[1]), 1.0, P).truncated(0.5)  # ends at full speed
    assert h.start(traj, lifted=False).ok
    h.step(len(traj))
    assert h.mode == MODE_STOPPING
    while h.mode == MODE_STOPPING:
        h.step()
    assert h.mode == MODE_ENABLED and h.D[ST.D_HOLD] > traj.q[-1, 0]


def _in_mode(mode):
    h = Harness(SafetyConfig(silence_cycles=5))
    if mode == MODE_IDLE:
        h.settle()
        return h
    h.enabled()
    if mode in (MODE_RUNNING, MODE_STOPPING):
        h.track = True
        q0 = h.b.out[O_QHAT:O_QHAT + 2].copy()
        assert h.start(min_jerk_joint(q0, (q0[0] + 0.5, q0[1]), 1.0, P)).ok
        h.step(300)
        if mode == MODE_STOPPING:
            assert h.command(MB.CMD_STOP).ok
    if mode == MODE_FAULT:
        h.fresh = False
        h.step(5)
        h.fresh = True
    assert h.mode == mode
    return h


@pytest.mark.parametrize("mode", [MODE_IDLE, MODE_ENABLED, MODE_RUNNING, MODE_STOPPING, MODE_FAULT])
def test_estop_from_every_mode_zero_torque_in_the_same_cycle(mode):
    h = _in_mode(mode)
    fault_before = h.fault()
    received = h.seq
    h.D[ST.D_ESTOP_REQ] = 1.0
    h.step()
    assert h.mode == MODE_ESTOP and h.D[ST.D_ESTOP_SEQ] == received
    assert np.all(h.b.tau == 0.0) and h.ring_row(received)[T_MODE] == MODE_ESTOP
    assert h.ring_row(received)[T_TAU1] == 0.0 and h.fault() == fault_before  # a fault is kept
    h.D[ST.D_ESTOP_REQ] = 1.0  # again: a no-op
    h.step(20)
    assert h.mode == MODE_ESTOP and h.D[ST.D_ESTOP_COUNT] == 2
    assert h.command(MB.CMD_ENABLE).code == MB.ACK_INVALID_STATE
    assert h.command(MB.CMD_RESET).ok and h.mode == MODE_IDLE


def test_estop_wins_over_a_command_in_the_same_cycle():
    h = Harness()
    h.settle()
    h.D[ST.D_ESTOP_REQ] = 1.0
    assert h.command(MB.CMD_ENABLE).ok  # taken, then overridden by the e-stop of the same cycle
    assert h.mode == MODE_ESTOP and np.all(h.b.tau == 0.0)


# ------------------------------------------------------------------ gains, allocation, configuration


def test_gain_change_ramps_while_torque_is_on_and_is_immediate_when_off():
    h = Harness().enabled()
    h.b.stage_controller(ControllerConfig(kp=(200.0, 100.0)))
    assert h.command(MB.CMD_SET_GAINS).ok
    n = int(h.b.L[SF.L_RAMP_N])
    seen = []
    for _ in range(n + 5):
        h.step()
        seen.append(h.b.K[K_KP])
    assert seen[0] == pytest.approx(100.0 + 100.0 / n) and seen[n // 2 - 1] == pytest.approx(150.0)
    assert seen[-1] == 200.0 and np.all(np.diff(seen) >= 0)
    assert h.command(MB.CMD_DISABLE).ok and h.mode == MODE_IDLE
    h.b.stage_controller(ControllerConfig(kp=(50.0, 50.0)))
    assert h.command(MB.CMD_SET_CONTROLLER).ok and h.b.K[K_KP] == 50.0


def test_set_controller_is_refused_while_running():
    h = _in_mode(MODE_RUNNING)
    h.b.stage_controller(ControllerConfig(kind="fbc"))
    assert h.command(MB.CMD_SET_CONTROLLER).code == MB.ACK_INVALID_STATE
    assert h.command(MB.CMD_SET_GAINS).ok


def test_the_cycle_does_not_allocate():
    """The kernels compile without Numba's runtime (model.jit): a call from Python boxes no MemInfo
    and nothing inside the cycle can allocate, so the runtime's allocation count stays still through
    600 cycles, a command, a smooth-stop plan, the stop and the hold."""
    from numba.core.runtime import _nrt_python, rtsys

    h = Harness().enabled()
    h.track = True
    q0 = h.b.out[O_QHAT:O_QHAT + 2].copy()
    assert h.start(min_jerk_joint(q0, (q0[0] + 0.5, q0[1]), 1.0, P)).ok
    h.step(10)
    _nrt_python.memsys_enable_stats()
    try:
        before = rtsys.get_allocation_stats().alloc
        h.step(300)
        assert h.command(MB.CMD_STOP).ok  # a command, a smooth-stop plan, the stop, the hold
        h.step(300)
        allocated = rtsys.get_allocation_stats().alloc - before
    finally:
        _nrt_python.memsys_disable_stats()
    assert h.mode == MODE_ENABLED
    assert allocated == 0


def test_estimate_velocity_comes_from_the_filter_not_the_true_state():
    h = Harness(SafetyConfig(**LOOSE))
    h.settle()
    h.b.sens[14:18] = 123.0  # SENS_TRUE_*: must be ignored
    h.step(200, dq=(0.5, -0.5))
    assert h.b.out[O_DQHAT:O_DQHAT + 2] == pytest.approx([0.5, -0.5], abs=0.05)


@pytest.mark.parametrize("kw,text", [
    ({"following_error": -1.0}, "[safety] following_error = -1.0: must be in [0.001, 1] rad"),
    ({"saturation_cycles": 2.5}, "must be a whole number"),
    ({"silence_cycles": True}, "must be a number"),
    ({"stop_deceleration": math.nan}, "stop_deceleration = nan"),
])
def test_safety_config_rejects_bad_values(kw, text):
    with pytest.raises(SafetyConfigError, match=None) as info:
        SafetyConfig(**kw)
    assert text in str(info.value)


def test_safety_config_unknown_key():
    with pytest.raises(SafetyConfigError, match="unknown key \\[safety\\] folowing_error"):
        SafetyConfig.from_mapping({"folowing_error": 0.1})


def _in_mode(mode):
    """A harness in `mode` (IDLE, ENABLED, RUNNING, STOPPING, FAULT, ESTOP, FREE_DRIVE), at rest."""
    from wire.state import MODE_FREE_DRIVE

    h = Harness(SafetyConfig(**LOOSE))
    h.settle()
    if mode == MODE_IDLE:
        return h
    if mode == MODE_ESTOP:
        h.D[ST.D_ESTOP_REQ] = 1.0
        h.step()
        return h
    if mode == MODE_FAULT:
        h.override[SENS_FAULT] = 2.0  # a plant fault, for one cycle
        h.step()
        h.override.clear()
        return h
    h.enabled()
    if mode == MODE_FREE_DRIVE:
        assert h.command(MB.CMD_FREE_DRIVE_ON).ok
    elif mode in (MODE_RUNNING, MODE_STOPPING):
        h.track = True
        assert h.start(min_jerk_joint(h.b.out[O_QHAT:O_QHAT + 2], (0.5, 1.2), 2.0, P)).ok
        h.step(200)
        if mode == MODE_STOPPING:
            assert h.command(MB.CMD_STOP).ok
    assert h.mode == mode
    return h


def test_the_command_mode_table_is_what_the_cycle_enforces():
    """CMD_MODES (which the daemon quotes in refusals) against the cycle itself: every command in
    every mode is refused with INVALID_STATE exactly where the table says it is not accepted."""
    from wire.state import MODE_FREE_DRIVE, MODE_NAMES

    modes = (MODE_IDLE, MODE_ENABLED, MODE_RUNNING, MODE_STOPPING, MODE_FAULT, MODE_ESTOP, MODE_FREE_DRIVE)
    assert set(modes) == set(MODE_NAMES)
    for cmd, accepted in MB.CMD_MODES.items():
        for mode in modes:
            h = _in_mode(mode)
            arg0 = 0.0
            if cmd == MB.CMD_START:
                move = min_jerk_joint(h.b.out[O_QHAT:O_QHAT + 2], (0.5, 1.2), 2.0, P)
                arg0 = h.b.stage_task(move.ref_array())
            cid = h.b.post(cmd, arg0)
            h.step()
            ack = h.b.ack(cid)
            assert ack is not None, (cmd, MODE_NAMES[mode])
            refused = ack.code == MB.ACK_INVALID_STATE
            assert refused == (mode not in accepted), (cmd, MODE_NAMES[mode], ack)
    for unknown in (len(MB.CMD_MODE_MASK), 99):  # a code outside the table is refused in every mode
        h = _in_mode(MODE_ENABLED)
        ack = _post_and_step(h, unknown)
        assert ack.code == MB.ACK_INVALID_STATE and h.mode == MODE_ENABLED


def _post_and_step(h, cmd):
    cid = h.b.post(cmd)
    h.step()
    return h.b.ack(cid)


def test_the_protocol_expects_the_modes_the_mailbox_accepts():
    """wire.protocol's CommandSpec modes (what clients and the HMI pre-check) are the union of
    CMD_MODES over the mailbox commands each protocol command posts, plus what the daemon answers
    itself; the wire package cannot import rt_core, so this test is where the two statements meet."""
    from rtd.commands import DAEMON_ONLY_MODES, MAILBOX_COMMANDS
    from wire.protocol import COMMANDS
    from wire.state import ANY_MODE

    for name, spec in COMMANDS.items():
        if name not in MAILBOX_COMMANDS:
            assert spec.modes == ANY_MODE, name  # status, estop, heartbeat ...: no mode rule
            continue
        accepted = {m for cmd in MAILBOX_COMMANDS[name] for m in MB.CMD_MODES[cmd]}
        assert set(spec.modes) == accepted | set(DAEMON_ONLY_MODES.get(name, ())), name
    assert set(MAILBOX_COMMANDS) <= set(COMMANDS)
    assert {c for codes in MAILBOX_COMMANDS.values() for c in codes} == set(MB.CMD_MODES)
    assert MB.CMD_MODE_MASK[MB.CMD_START] == 1 << MODE_ENABLED and MB.CMD_MODE_MASK[0] == 0
