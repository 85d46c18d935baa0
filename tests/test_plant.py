"""Plant registry and the in-process `virtual` plant."""

import math

import numpy as np
import pytest
from allocations import bytes_allocated_by

from drivers import available_plants, open_plant
from model.actuation import pack_actuation, torque_to_current_k
from model.arm import forward_kinematics, gravity, mass_matrix, reflected_inertia, rest_pose
from model.params import DEFAULT_PARAMS, with_overrides
from rt_core.plant import (
    BRAKE_ENGAGED,
    BRAKE_RELEASED,
    EFFORT_CURRENT,
    FAULT_DRIVE,
    FAULT_NONE,
    FAULT_REJECTED,
    SENS_BRAKE1,
    SENS_COUNT1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_FRESH,
    SENS_FX,
    SENS_NAMES,
    SENS_Q1,
    SENS_SIZE,
    SENS_STATUS1,
    SENS_T,
    SENS_TRUE_DQ1,
    SENS_TRUE_Q1,
    STATUS_FAULT,
    STATUS_OPERATION_ENABLED,
    PlantError,
    new_sensors,
    sensors_dict,
)

RPC = DEFAULT_PARAMS.joint1.rad_per_count
BRAKES_OPEN, BRAKES_CLAMPED = 1.0, 0.0  # ACT_BRAKE values
FRICTIONLESS = {"coulomb_friction": 0.0, "viscous_friction": 0.0}


def params(**robot):
    return with_overrides(DEFAULT_PARAMS, {"joint1": FRICTIONLESS, "joint2": FRICTIONLESS, "robot": robot})


def run(plant, tau, n, sensors=None, brakes=BRAKES_OPEN):
    """n exchanges with joint torques `tau`; the holding brakes commanded open unless `brakes` is
    BRAKES_CLAMPED (the plant's physics tests need a free arm)."""
    s = new_sensors() if sensors is None else sensors
    act = np.append(np.asarray(tau, dtype=float), brakes)
    for _ in range(n):
        plant.exchange(act, s)
    return s


@pytest.fixture
def plant():
    p = open_plant("virtual", q0=(0.3, 0.5))  # default params: Coulomb friction stops the small drift

    p.open()
    yield p
    p.close()


# ---------------------------------------------------------------- registry


def test_layout_is_complete():
    assert len(SENS_NAMES) == SENS_SIZE
    s = new_sensors()
    assert s[SENS_FRESH] == 0.0 and s[SENS_FAULT] == FAULT_NONE and math.isnan(s[SENS_Q1])
    assert set(sensors_dict(s)) == set(SENS_NAMES)


def test_registry_lists_kinds():
    assert {"virtual", "fpga"} <= set(available_plants())
    with pytest.raises(PlantError, match="valid kinds: .*virtual.*fpga"):
        open_plant("ethercat")


def test_unknown_option_lists_valid_options():
    with pytest.raises(PlantError) as err:
        open_plant("virtual", qzero=(0, 0))
    msg = str(err.value)
    assert "qzero" in msg and "q0" in msg and "interaction" in msg and "params" in msg
    with pytest.raises(PlantError, match="budget_s"):
        open_plant("fpga", budget=1e-3)


@pytest.mark.parametrize("name, value", [("q0", "up"), ("q0", (0.0, math.nan)), ("q0", (1, 2, 3)),
                                         ("interaction", "wrestler"), ("seed", True), ("params", 3)])
def test_badly_typed_option_lists_valid_options(name, value):
    with pytest.raises(PlantError, match=f"option {name}=.*; default"):
        open_plant("virtual", **{name: value})


def test_fpga_option_checks():
    with pytest.raises(PlantError, match="endpoint"):
        open_plant("fpga", endpoint="localhost:5557")
    with pytest.raises(PlantError, match="budget_s"):
        open_plant("fpga", budget_s=-1.0)
    with pytest.raises(PlantError, match="spawn"):
        open_plant("fpga", config=__file__)


def test_params_file_option(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[robot]\nmounting = 'horizontal'\n")
    assert open_plant("virtual", params=str(f)).params.robot.mounting == "horizontal"
    f.write_text("[robot]\nm1 = -1.0\n")
    with pytest.raises(PlantError, match="m1"):
        open_plant("virtual", params=str(f))


# ---------------------------------------------------------------- virtual plant


def test_lifecycle():
    p = open_plant("virtual")
    s = new_sensors()
    with pytest.raises(PlantError, match="open"):
        p.exchange(np.zeros(2), s)
    with p:
        p.open()  # idempotent
        assert p.is_open
        p.exchange(np.zeros(2), s)
    assert not p.is_open
    p.close()  # idempotent
    with pytest.raises(PlantError, match="closed"):
        p.open()
    with pytest.raises(PlantError):
        p.exchange(np.zeros(2), s)


def test_holds_still_with_gravity_compensation(plant):
    q0 = np.array([0.3, 0.5])
    tau = gravity(q0, plant.params)
    s = run(plant, tau, 1000)
    assert s[SENS_T] == pytest.approx(1.0)
    assert np.abs(s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2] - q0).max() < 2e-4
    assert np.abs(s[SENS_TRUE_DQ1:SENS_TRUE_DQ1 + 2]).max() < 1e-3
    assert np.abs(s[SENS_Q1:SENS_Q1 + 2] - q0).max() <= RPC
    # Measured currents are the setpoints the torques ask for (steady state of the PI loop).
    i_expected = torque_to_current_k(pack_actuation(plant.params), tau[0], tau[1])
    assert s[SENS_EFFORT1:SENS_EFFORT1 + 2] == pytest.approx(i_expected, rel=1e-3)
    assert s[SENS_EFFORT_KIND] == EFFORT_CURRENT
    assert s[SENS_STATUS1] == STATUS_OPERATION_ENABLED and s[SENS_FAULT] == FAULT_NONE


def test_falls_without_torque_and_brakes(plant):
    s = run(plant, [0.0, 0.0], 200)
    assert s[SENS_TRUE_Q1] > 0.3 + 0.01  # gravity pulls link 1 away from upright (q1 > 0 side)


def test_starts_at_the_rest_pose_with_the_brakes_holding_it():
    """A fresh plant: the arm at the documented rest pose (handle at [robot] rest_x, rest_y, inside
    the workspace), brakes engaged; without torque or a brake command it does not move at all."""
    with open_plant("virtual") as p:
        s = new_sensors()
        for _ in range(2000):
            p.exchange(np.zeros(2), s)
        assert np.all(s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2] == rest_pose())
        assert np.all(s[SENS_BRAKE1:SENS_BRAKE1 + 2] == BRAKE_ENGAGED)
        x, y = forward_kinematics(s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2])
        r = DEFAULT_PARAMS.robot
        assert (x, y) == pytest.approx((r.rest_x, r.rest_y)) and r.ws_y_min < y < r.ws_y_max


def test_brakes_open_after_their_release_delay_and_clamp_after_their_engage_delay():
    j = DEFAULT_PARAMS.joint1
    with open_plant("virtual") as p:
        s = run(p, [0.0, 0.0], 1, brakes=BRAKES_OPEN)
        released_at = 1
        while s[SENS_BRAKE1] == BRAKE_ENGAGED:
            s = run(p, [0.0, 0.0], 1, s)
            released_at += 1
        assert released_at * 1e-3 == pytest.approx(j.brake_release_time, abs=1e-3)
        assert s[SENS_BRAKE1 + 1] == BRAKE_RELEASED
        s = run(p, [0.0, 0.0], 100, s)  # free: the arm falls
        falling = s[SENS_TRUE_DQ1:SENS_TRUE_DQ1 + 2].copy()
        assert np.abs(falling).max() > 0.5
        engaged_at = 0
        while s[SENS_BRAKE1] == BRAKE_RELEASED:
            s = run(p, [0.0, 0.0], 1, s, brakes=BRAKES_CLAMPED)
            engaged_at += 1
        assert engaged_at * 1e-3 == pytest.approx(j.brake_engage_time, abs=1e-3)
        s = run(p, [0.0, 0.0], 200, s, brakes=BRAKES_CLAMPED)  # the brakes stop the falling arm
        assert np.all(s[SENS_TRUE_DQ1:SENS_TRUE_DQ1 + 2] == 0.0)
        held = s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2].copy()
        s = run(p, [0.0, 0.0], 2000, s, brakes=BRAKES_CLAMPED)
        assert np.all(s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2] == held)


@pytest.mark.parametrize("joint", [0, 1])
def test_a_clamped_brake_holds_up_to_its_holding_torque_and_slips_above_it(joint):
    """Coulomb-like: static up to the holding torque, then slipping against the (lower) kinetic torque
    (horizontal arm: the motor torque is the only load; the other joint keeps its brake, which must
    also take the reaction of the slipping joint through the coupled inertia)."""
    weak = with_overrides(params(mounting="horizontal"), {f"joint{joint + 1}": {"brake_torque": 0.05}})
    j = weak.joints[joint]  # 5 N m at the joint: within the motor's peak torque, so the motor can slip it
    hold, slip = j.brake_holding_torque, j.brake_holding_torque * j.brake_slip_ratio
    with open_plant("virtual", params=weak, q0=(0.0, 1.0)) as p:
        below = np.zeros(2)
        below[joint] = 0.95 * hold
        s = run(p, below, 300, brakes=BRAKES_CLAMPED)
        assert s[SENS_TRUE_DQ1 + joint] == 0.0 and s[SENS_TRUE_Q1 + joint] == (0.0, 1.0)[joint]
        above = np.zeros(2)
        above[joint] = 1.05 * hold
        s = run(p, above, 20, s, brakes=BRAKES_CLAMPED)
        v1 = s[SENS_TRUE_DQ1 + joint]
        s = run(p, above, 20, s, brakes=BRAKES_CLAMPED)
        v2 = s[SENS_TRUE_DQ1 + joint]
        assert v2 > v1 > 0.0 and s[SENS_TRUE_DQ1 + 1 - joint] == 0.0  # slipping; the other joint held
        # accelerated by (torque - kinetic torque) against the joint's inertia (the other one clamped)
        q = s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2]
        inertia = mass_matrix(q, p.params)[joint, joint] + reflected_inertia(p.params)[joint]
        assert (v2 - v1) / 0.020 == pytest.approx((1.05 * hold - slip) / inertia, rel=0.02)


@pytest.mark.parametrize("joint, sign", [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)])
def test_moves_the_right_way(joint, sign):
    with open_plant("virtual", params=params(mounting="horizontal"), q0=(0.0, 0.0)) as p:
        tau = np.zeros(2)
        tau[joint] = 0.3 * sign
        s = run(p, tau, 200)
        assert np.sign(s[SENS_TRUE_DQ1 + joint]) == sign
        assert np.sign(s[SENS_TRUE_Q1 + joint]) == sign
        assert np.sign(s[SENS_Q1 + joint]) == sign


def test_counts_consistent_with_true_q():
    with open_plant("virtual", params=params(mounting="horizontal"), q0=(-0.2, 1.0)) as p:
        s = new_sensors()
        worst = 0.0
        for k in range(600):
            p.exchange(np.array([0.4 * math.sin(k * 0.01), -0.1, BRAKES_OPEN]), s)
            true_q = s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2]
            counts = s[SENS_COUNT1:SENS_COUNT1 + 2]
            assert np.all(counts == np.round(counts))
            assert np.all(np.abs(counts - true_q / RPC) < 1.0)
            worst = max(worst, np.abs(s[SENS_Q1:SENS_Q1 + 2] - true_q).max())
        assert worst <= 0.5 * RPC + 1e-12  # mid-count estimate: half a count at most
        assert abs(s[SENS_TRUE_Q1 + 1] - 1.0) > 0.05  # it did move


def test_close_zeroes_torque(plant):
    run(plant, [2.0, 1.0], 10)
    assert np.all(plant.current_setpoint != 0.0)
    plant.close()
    assert np.all(plant.current_setpoint == 0.0)
    assert not plant.is_open


def test_non_finite_torque_is_refused(plant):
    s = run(plant, [0.0, 0.0], 3)
    t = s[SENS_T]
    plant.exchange(np.array([np.nan, 0.0]), s)
    assert s[SENS_FRESH] == 0.0 and s[SENS_FAULT] == FAULT_REJECTED and s[SENS_T] == t
    s = run(plant, [0.0, 0.0], 1, s)
    assert s[SENS_FRESH] == 1.0 and s[SENS_FAULT] == FAULT_NONE and np.isfinite(s[SENS_TRUE_Q1])


def test_disturbance_injection(plant):
    q0 = np.array([0.3, 0.5])
    tau = gravity(q0, plant.params)
    plant.inject_disturbance([0.5, 0.0])
    s = run(plant, tau, 200)
    assert s[SENS_TRUE_Q1] > q0[0] + 1e-3
    plant.inject_disturbance(np.zeros((DEFAULT_PARAMS.timing.substeps, 2)))
    plant.inject_disturbance(None)
    with pytest.raises(PlantError, match="shape"):
        plant.inject_disturbance([1.0, 2.0, 3.0])


def test_sensor_fault_injection():
    with open_plant("virtual", params=params(mounting="horizontal")) as p:
        tau = np.array([0.3, 0.0])
        s = run(p, tau, 100)
        p.inject_sensor_fault("freeze", joint=0)
        frozen = s[SENS_COUNT1]
        s = run(p, tau, 100, s)
        assert s[SENS_COUNT1] == frozen and s[SENS_TRUE_Q1] / RPC > frozen + 5
        p.inject_sensor_fault("none")
        s = run(p, tau, 1, s)
        assert abs(s[SENS_COUNT1] - s[SENS_TRUE_Q1] / RPC) < 1

        p.inject_sensor_fault("jump", joint=1, counts=40)
        s = run(p, [0.0, 0.0], 1, s)
        assert s[SENS_COUNT1 + 1] - s[SENS_TRUE_Q1 + 1] / RPC == pytest.approx(40, abs=1)

        p.inject_sensor_fault("nan")
        s = run(p, [0.0, 0.0], 1, s)
        assert np.all(np.isnan(s[SENS_Q1:SENS_Q1 + 2])) and np.isfinite(s[SENS_TRUE_Q1])

        p.inject_sensor_fault("none")
        p.inject_sensor_fault("stale")
        t_before = s[SENS_T]
        s = run(p, [0.0, 0.0], 5, s)
        assert s[SENS_FRESH] == 0.0 and s[SENS_T] == t_before  # old sample left in place
        p.inject_sensor_fault("none")
        s = run(p, [0.0, 0.0], 1, s)
        assert s[SENS_FRESH] == 1.0 and s[SENS_T] == pytest.approx(t_before + 0.006)

        p.inject_sensor_fault("drive_fault")
        s = run(p, [3.0, 3.0], 5, s)
        assert s[SENS_FAULT] == FAULT_DRIVE and s[SENS_STATUS1] == STATUS_FAULT
        assert np.all(p.current_setpoint == 0.0)
        with pytest.raises(PlantError, match="valid"):
            p.inject_sensor_fault("smoke")
        with pytest.raises(PlantError, match="joint"):
            p.inject_sensor_fault("nan", joint=2)


def test_exchange_does_not_allocate(plant):
    s = new_sensors()
    tau = gravity([0.3, 0.5], plant.params)
    run(plant, tau, 50, s)
    assert bytes_allocated_by(lambda: run(plant, tau, 5000, s)) < 4096


def test_interaction_preset_pushes_the_handle():
    with open_plant("virtual", q0=(0.3, 0.5), interaction="repetitive-task") as p:
        s = run(p, gravity([0.3, 0.5]), 300)
        f = s[SENS_FX:SENS_FX + 2]
        assert np.all(np.isfinite(f)) and np.hypot(*f) > 0.1
    with open_plant("virtual", q0=(0.3, 0.5)) as p:
        s = run(p, gravity([0.3, 0.5]), 10)
        assert np.all(s[SENS_FX:SENS_FX + 2] == 0.0)
