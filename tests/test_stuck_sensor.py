"""SENSOR_STUCK and SPEED_MISMATCH in closed loop: the compiled cycle on the emulated robot
(drivers.virtual, fpga_sim physics, patient model), no threads or sockets. A healthy arm with the
strongest patient preset must trip neither; a sensor that freezes mid-move or at rest must be caught
before the real arm is far off (the following-error limit alone let it get 0.30 rad away mid-move,
and nothing caught it at rest: docs/RELIABILITY.md §2)."""

import numpy as np
import pytest
from closed_loop import Loop, run_to_fault

from rt_core import state as ST
from rt_core.safety import F_SENSOR_STUCK, F_SPEED_MISMATCH, FAULT_NAMES, SafetyConfig, fault_message
from rt_core.telemetry import T_DQREF1
from wire.state import MODE_ENABLED, MODE_FAULT, MODE_RUNNING

pytestmark = pytest.mark.slow

@pytest.mark.parametrize("mounting,resistance_scale", [("vertical", 1.0), ("horizontal", 1.0),
                                                       ("vertical", 1.3), ("vertical", 0.8)])
def test_a_healthy_arm_with_the_strongest_patient_preset_trips_neither_check(mounting, resistance_scale):
    """Resisting bursts stall the arm for a while (the worst case for SENSOR_STUCK) and the DFK's
    speed estimate lags them (the worst case for SPEED_MISMATCH); a winding 30 % hot or 20 % cold is
    inside the resistance uncertainty the tolerance allows for."""
    loop = Loop(mounting, "repetitive-task", resistance_scale=resistance_scale)
    table = loop.start("repetitive")
    travel = excess = 0.0
    for _ in range(len(table) + 200):
        loop.step()
        D = loop.b.D
        assert loop.mode != MODE_FAULT, fault_message(int(D[ST.D_FAULT]), int(D[ST.D_FAULT_JOINT]),
                                                      D[ST.D_FAULT_VALUE], D[ST.D_FAULT_LIMIT])
        travel = max(travel, D[ST.D_STILL_TRAVEL], D[ST.D_STILL_TRAVEL + 1])
        excess = max(excess, D[ST.D_EMF_POS:ST.D_EMF_NEG + 2].max())
    assert loop.mode == MODE_ENABLED
    safety = SafetyConfig()
    print(f"\n[stuck] {mounting}, R x{resistance_scale}: largest travel with an unchanged reading "
          f"{travel:.4f} rad (limit {safety.stuck_travel}), largest back-EMF excess {excess:.4f} rad "
          f"(limit {safety.emf_travel})")
    assert travel < 0.8 * safety.stuck_travel  # a healthy arm stays well clear of both limits
    assert excess < 0.8 * safety.emf_travel


@pytest.mark.parametrize("mounting,interaction", [("horizontal", "none"), ("vertical", "repetitive-task")])
@pytest.mark.parametrize("into_move", [0.3, 0.5, 0.7])
def test_a_sensor_frozen_mid_move_is_caught_before_the_arm_is_far_off(mounting, interaction, into_move):
    loop = Loop(mounting, interaction)
    table = loop.start("simple", {"move_time": 1.0, "dwell": 0.2})
    move_start = int(np.argmax(np.abs(table[:, [1, 4]]).max(axis=1) > 0.05))  # after the approach and dwell
    loop.step(move_start + int(into_move / loop.params.timing.rt_dt))
    assert loop.mode == MODE_RUNNING
    loop.plant.inject_sensor_fault("freeze")
    cycles, true_error = run_to_fault(loop, 200)
    code = int(loop.b.D[ST.D_FAULT])
    assert code in (F_SENSOR_STUCK, F_SPEED_MISMATCH), FAULT_NAMES[code]
    print(f"\n[stuck] {mounting}/{interaction} frozen {into_move} s into the move: {FAULT_NAMES[code]} after "
          f"{cycles} cycles, real arm at most {true_error:.4f} rad from the reference")
    assert true_error < 0.03  # the following-error limit is 0.05 rad; it alone let the arm get 0.30 rad off


@pytest.mark.parametrize("mounting,interaction", [("horizontal", "none"), ("vertical", "none"),
                                                  ("vertical", "repetitive-task")])
def test_a_sensor_frozen_while_the_reference_stands_still_trips_speed_mismatch(mounting, interaction):
    """With no reference travel SENSOR_STUCK has nothing to compare the frozen reading with, and the
    DFK's compensation of its residual disturbance estimate moves the real arm on (with a patient
    pushing, 1.6 rad in 0.5 s when nothing stops it). The motor's back-EMF still shows the motion."""
    loop = Loop(mounting, interaction)
    table = loop.start("simple", {"move_time": 1.0, "dwell": 1.0})
    move_end = len(table) - 1 - int(np.argmax(np.abs(table[::-1, [1, 4]]).max(axis=1) > 0.05))
    loop.step(move_end + 300)  # 0.3 s into the final 1 s dwell: the reference is still
    assert loop.mode == MODE_RUNNING
    first = len(loop.rows)
    loop.plant.inject_sensor_fault("freeze")
    cycles, true_error = run_to_fault(loop, 690)
    rows = np.array(loop.rows[first:])
    assert np.all(rows[:, T_DQREF1:T_DQREF1 + 2] == 0.0)  # the reference stood still throughout
    D = loop.b.D
    assert int(D[ST.D_FAULT]) == F_SPEED_MISMATCH, FAULT_NAMES[int(D[ST.D_FAULT])]
    print(f"\n[stuck] {mounting}/{interaction} frozen in a dwell: SPEED_MISMATCH after {cycles} cycles, real "
          f"arm at most {true_error:.4f} rad from the reference")
    assert true_error < 0.1
