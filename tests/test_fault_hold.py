"""`[safety] hold_faults`: a lost HMI heartbeat or a following error answered by a smooth stop and
hold instead of torque off. On the vertically mounted arm torque off lets it fall with the patient's
forearm on the handle (docs/STATE_MACHINE.md section 6); when the sensors, the estimate and the
drives are still good, holding is the safer answer. Any other fault, or an e-stop, still removes the
torque in its cycle."""

import math

import numpy as np
import pytest
from closed_loop import Loop
from hypothesis import event as note
from hypothesis import given, settings
from hypothesis import strategies as st
from test_cycle import LOOSE, Harness

from model.params import DEFAULT_PARAMS
from rt_core import mailbox as MB
from rt_core import safety as SF
from rt_core import state as ST
from rt_core.plant import SENS_FAULT, SENS_Q1
from rt_core.safety import (
    F_FOLLOWING,
    F_HEARTBEAT,
    F_SENSOR_INVALID,
    L_HOLD_MASK,
    SafetyConfig,
    SafetyConfigError,
    pack_limits,
)
from rt_core.telemetry import T_DDQREF1, T_DQREF1, T_MODE, T_QREF1, T_QTRUE1, T_TAU1
from rtd.config import ConfigError, parse_config
from wire.state import MODE_ENABLED, MODE_ESTOP, MODE_FAULT, MODE_IDLE, MODE_NAMES, MODE_STOPPING

HOLD_HEARTBEAT = SafetyConfig(hold_faults=("HEARTBEAT_LOST",))


def test_hold_faults_accepts_only_faults_that_leave_the_robot_trustworthy():
    assert SafetyConfig().hold_faults == ()
    both = SafetyConfig(hold_faults=["HEARTBEAT_LOST", "FOLLOWING_ERROR", "HEARTBEAT_LOST"])
    assert both.hold_faults == ("FOLLOWING_ERROR", "HEARTBEAT_LOST")
    assert pack_limits(both, DEFAULT_PARAMS)[L_HOLD_MASK] == (1 << F_HEARTBEAT) | (1 << F_FOLLOWING)
    assert pack_limits(SafetyConfig(), DEFAULT_PARAMS)[L_HOLD_MASK] == 0
    for bad, message in ((["PLANT_FAULT"], "cannot be held"), (["SENSOR_STUCK"], "cannot be held"),
                         (["NOPE"], "no fault name"), (["NONE"], "no fault name"), ([7], "no fault name"),
                         ("HEARTBEAT_LOST", "a list")):
        with pytest.raises(SafetyConfigError, match=message):
            SafetyConfig(hold_faults=bad)
    with pytest.raises(ConfigError, match="hold_faults.*cannot be held"):
        parse_config({"safety": {"hold_faults": ["DEADLINE_MISSED"]}})


def lose_heartbeat(loop, after_s=0.02):
    """What `heartbeat {deadman: arm}` does, followed by silence: the deadman trips after `after_s`."""
    loop.b.D[ST.D_HB_DEADLINE] = loop.t + after_s
    loop.b.D[ST.D_HB_ARMED] = 1.0


def run_until(loop, mode, max_cycles):
    for _ in range(max_cycles):
        loop.step()
        if loop.mode == mode:
            return
    raise AssertionError(f"mode {loop.mode}, not {mode}, after {max_cycles} cycles")


def into_move(loop, seconds=0.4):
    """Start the simple task and step `seconds` into its move (the arm moving fast)."""
    table = loop.start("simple", {"move_time": 1.0, "dwell": 0.2})
    loop.step(int(np.argmax(np.abs(table[:, [1, 4]]).max(axis=1) > 0.05)) + int(seconds / 0.001))


@pytest.mark.slow
def test_a_lost_heartbeat_mid_move_stops_the_vertical_arm_smoothly_and_holds_it():
    """With hold_faults the arm decelerates within the stop limit, stays put for 2 s with the torque on
    and the fault latched, and a reset continues into ENABLED at the same place. As a Category 0
    fault the same event drops the torque at once and the arm coasts until the brakes clamp."""
    falls = Loop("vertical", "none", safety=SafetyConfig(category1_faults=()))
    into_move(falls)
    lose_heartbeat(falls)
    run_until(falls, MODE_FAULT, 100)
    latched = len(falls.rows) - 1
    falls.step(500)
    rows = np.array(falls.rows)
    assert np.all(rows[latched:, T_TAU1:T_TAU1 + 2] == 0.0)
    fall = np.abs(rows[-1, T_QTRUE1:T_QTRUE1 + 2] - rows[latched, T_QTRUE1:T_QTRUE1 + 2]).max()
    assert np.ptp(rows[-300:, T_QTRUE1:T_QTRUE1 + 2], axis=0).max() == 0.0  # then the brakes hold it

    loop = Loop("vertical", "none", safety=HOLD_HEARTBEAT)
    into_move(loop)
    lose_heartbeat(loop)
    run_until(loop, MODE_FAULT, 100)
    D = loop.b.D
    assert int(D[ST.D_FAULT]) == F_HEARTBEAT and D[ST.D_FAULT_HOLD] == 1.0
    latched = len(loop.rows) - 1
    speed_at_fault = np.abs(loop.rows[latched][T_DQREF1:T_DQREF1 + 2]).max()
    loop.step(2000)
    rows = np.array(loop.rows[latched:])
    assert np.all(rows[:, T_MODE] == MODE_FAULT)
    assert np.all(np.abs(rows[:, T_TAU1:T_TAU1 + 2]).max(axis=1) > 0.0)  # torque on from the latch on
    decel = np.abs(rows[:, T_DDQREF1:T_DDQREF1 + 2]).max()
    stop_cycles = int(D[ST.D_STOP_N])
    assert speed_at_fault > 0.2 and decel <= SafetyConfig().stop_deceleration * 1.001
    assert np.all(rows[stop_cycles + 1:, T_DQREF1:T_DQREF1 + 2] == 0.0)  # then the reference stands
    error = np.abs(rows[:, T_QTRUE1:T_QTRUE1 + 2] - rows[:, T_QREF1:T_QREF1 + 2]).max()
    drift = np.ptp(rows[-1000:, T_QTRUE1:T_QTRUE1 + 2], axis=0).max()
    print(f"\n[hold] heartbeat lost at {speed_at_fault:.2f} rad/s: stop in {stop_cycles} cycles, peak "
          f"decel {decel:.2f} rad/s^2, arm at most {error:.4f} rad off the reference, drift in the last "
          f"1 s {drift:.5f} rad; as a Category 0 stop it coasted {fall:.4f} rad before the brakes held")
    assert error < 0.01 and drift < 0.001 and fall > 0.005

    end = rows[-1, T_QREF1:T_QREF1 + 2].copy()
    loop.command(MB.CMD_RESET)
    assert loop.mode == MODE_STOPPING and D[ST.D_FAULT] == 0.0 and D[ST.D_FAULT_HOLD] == 0.0
    loop.step(2)
    assert loop.mode == MODE_ENABLED and np.array_equal(D[ST.D_HOLD:ST.D_HOLD + 2], end)
    loop.step(500)
    assert np.abs(np.array(loop.rows[-500:])[:, T_QTRUE1:T_QTRUE1 + 2] - end).max() < 0.005


def test_by_default_a_lost_heartbeat_is_a_category_1_stop_smooth_stop_then_brakes_then_torque_off():
    """IEC 60204-1 Category 1 (the default for the faults that leave the sensors trustworthy): the arm
    is decelerated along the smooth stop with the torque on, the brakes are engaged once it is at
    rest, and the torque goes only once they clamp; from then on the brakes hold the vertical arm."""
    loop = Loop("vertical", "none")
    into_move(loop)
    lose_heartbeat(loop)
    run_until(loop, MODE_FAULT, 100)
    D = loop.b.D
    assert int(D[ST.D_FAULT]) == F_HEARTBEAT and D[ST.D_FAULT_HOLD] == 1.0 and D[ST.D_FAULT_CAT1] == 1.0
    latched = len(loop.rows) - 1
    stop_cycles = int(D[ST.D_STOP_N])
    loop.step(stop_cycles + int(loop.b.L[SF.L_BRAKE_ENG_N]) + 1000)
    rows = np.array(loop.rows[latched:])
    on = np.abs(rows[:, T_TAU1:T_TAU1 + 2]).max(axis=1) > 0.0
    torque_cycles = int(np.argmin(on))  # torque on from the latch until the brakes had clamped
    assert np.all(on[:torque_cycles]) and not np.any(on[torque_cycles:])
    engage = round(DEFAULT_PARAMS.joint1.brake_engage_time / 1e-3)  # the plant reports them clamped
    assert stop_cycles + engage - 2 <= torque_cycles <= stop_cycles + engage + 2
    assert D[ST.D_FAULT_HOLD] == 0.0 and D[ST.D_BRAKE_PHASE] == ST.BRAKE_ENGAGED_PHASE
    assert np.abs(rows[:, T_DDQREF1:T_DDQREF1 + 2]).max() <= SafetyConfig().stop_deceleration * 1.001
    settled = rows[torque_cycles:, T_QTRUE1:T_QTRUE1 + 2]
    error = np.abs(rows[:stop_cycles, T_QTRUE1:T_QTRUE1 + 2] - rows[:stop_cycles, T_QREF1:T_QREF1 + 2]).max()
    print(f"\n[category 1] heartbeat lost mid-move: stopped in {stop_cycles} cycles (arm within {error:.4f} "
          f"rad of the stop), torque off after {torque_cycles} cycles, drift on the brakes "
          f"{np.ptp(settled, axis=0).max():.5f} rad")
    assert error < 0.01 and np.ptp(settled, axis=0).max() < 1e-5  # micro-radians as the brakes take over
    loop.command(MB.CMD_RESET)
    assert loop.mode == MODE_IDLE and D[ST.D_FAULT_CAT1] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("event", ["sensor_nan", "estop"])
def test_any_other_fault_or_an_estop_during_a_hold_removes_the_torque_in_its_cycle(event):
    loop = Loop("vertical", "none", safety=HOLD_HEARTBEAT)
    into_move(loop)
    lose_heartbeat(loop)
    run_until(loop, MODE_FAULT, 100)
    loop.step(300)
    assert loop.b.D[ST.D_FAULT_HOLD] == 1.0 and np.abs(loop.b.tau).max() > 0.0
    if event == "sensor_nan":
        loop.plant.inject_sensor_fault("nan")
        loop.step()  # the next exchange delivers it
        D = loop.b.D
        assert int(D[ST.D_FAULT]) == F_HEARTBEAT and int(D[ST.D_FAULT_SEEN]) >> F_SENSOR_INVALID & 1
        assert loop.mode == MODE_FAULT
    else:
        loop.b.D[ST.D_ESTOP_REQ] = 1.0
        loop.step()
        assert loop.mode == MODE_ESTOP
    last = loop.rows[-1]
    assert loop.b.D[ST.D_FAULT_HOLD] == 0.0 and np.all(loop.b.tau == 0.0)
    assert np.all(last[T_TAU1:T_TAU1 + 2] == 0.0)  # in the very cycle the event arrived
    assert np.abs(loop.rows[-2][T_TAU1:T_TAU1 + 2]).max() > 0.0  # and not before


@pytest.mark.slow
def test_a_following_error_is_held_while_it_lasts_and_reset_once_it_is_gone():
    """A following-error limit below the tracking error of a fast move (a patient pulling, in
    effect): the hold keeps the torque on while the error stays above the limit (the same fault,
    still holdable); once it has gone, reset continues into ENABLED."""
    safety = SafetyConfig(hold_faults=("FOLLOWING_ERROR",), following_error=0.001)
    loop = Loop("horizontal", "none", safety=safety)
    into_move(loop, 0.0)
    run_until(loop, MODE_FAULT, 1000)
    D = loop.b.D
    assert int(D[ST.D_FAULT]) == F_FOLLOWING and D[ST.D_FAULT_HOLD] == 1.0
    tripping = 0
    for _ in range(1000):
        loop.step()
        assert loop.mode == MODE_FAULT and np.abs(loop.b.tau).max() > 0.0  # held throughout
        tripping += int(D[ST.D_ACTIVE]) == 1 << F_FOLLOWING
    print(f"\n[hold] following error held; it went on tripping in {tripping} cycles of the hold")
    assert tripping > 0 and D[ST.D_FAULT_HOLD] == 1.0 and int(D[ST.D_ACTIVE]) == 0
    loop.command(MB.CMD_RESET)
    loop.step(int(D[ST.D_STOP_N]) + 2)
    assert loop.mode == MODE_ENABLED


EVENT_NAMES = ["deadman", "plant_fault", "sensor_nan", "estop", "reset", "enable"]
EVENTS = st.lists(st.tuples(st.sampled_from(EVENT_NAMES), st.integers(0, 40)), min_size=1, max_size=12)


@settings(max_examples=300, deadline=None)
@given(events=EVENTS)
def test_whatever_happens_a_hold_keeps_torque_only_for_held_faults_and_no_fault_or_estop_is_lost(events):
    """Random sequences of deadman expiries, plant faults, NaN readings, e-stops, resets and enables on
    the synthetic arm, with hold_faults = HEARTBEAT_LOST. After every cycle: no torque in IDLE or
    ESTOP; torque in FAULT only while holding, and holding only while every code seen since the latch
    is held; once anything else was seen, no torque until an accepted reset; the fault record and an
    e-stop survive everything but an accepted reset."""
    h = Harness(SafetyConfig(**LOOSE, hold_faults=("HEARTBEAT_LOST",))).enabled()
    D = h.D
    held = 1 << F_HEARTBEAT
    dropped = False  # a fault other than a held one was seen since the last accepted reset
    for event, cycles in events:
        reset_ok = False
        if event == "deadman":
            D[ST.D_HB_DEADLINE], D[ST.D_HB_ARMED] = h.t - 1e-3, 1.0
        elif event == "plant_fault":
            h.override[SENS_FAULT] = 2.0
        elif event == "sensor_nan":
            h.override[SENS_Q1] = math.nan
        elif event == "estop":
            D[ST.D_ESTOP_REQ] = 1.0
        elif event in ("reset", "enable"):
            cid = h.b.post(MB.CMD_RESET if event == "reset" else MB.CMD_ENABLE)
        for k in range(cycles + 1):
            record, estop_req = D[ST.D_FAULT], D[ST.D_ESTOP_REQ]
            h.step()
            if k == 0 and event in ("reset", "enable"):
                ack = h.b.ack(cid)
                reset_ok = event == "reset" and ack is not None and ack.ok
            h.override.clear()  # a plant fault or a NaN reading lasts one cycle
            mode, tau = h.mode, h.b.tau
            seen = int(D[ST.D_FAULT_SEEN])
            if reset_ok and k == 0:
                note(f"reset to {MODE_NAMES[mode]}")
                dropped = False
                assert D[ST.D_FAULT] == 0.0
                assert mode == MODE_IDLE or (mode == MODE_STOPPING and np.any(tau != 0.0))  # a hold goes on
            elif record:
                assert D[ST.D_FAULT] == record  # the first fault is kept until an accepted reset
            if estop_req:
                assert mode == MODE_ESTOP and np.all(tau == 0.0)
            dropped = dropped or bool(seen & ~held) or mode == MODE_ESTOP
            if mode in (MODE_IDLE, MODE_ESTOP) or (mode == MODE_FAULT and dropped):
                assert np.all(tau == 0.0), (event, k, mode, seen)
            if mode == MODE_FAULT and np.any(tau != 0.0):
                note("held")
                assert D[ST.D_FAULT_HOLD] == 1.0 and int(D[ST.D_FAULT]) == F_HEARTBEAT and not seen & ~held
