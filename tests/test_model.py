"""Physics properties every robot model must have (model/arm.py; docs/CONTROL.md section 2)."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from model import arm as model
from model.params import DEFAULT_PARAMS

angle = st.floats(-math.pi, math.pi, allow_nan=False)
speed = st.floats(-5.0, 5.0, allow_nan=False)
HORIZONTAL = replace(DEFAULT_PARAMS, robot=replace(DEFAULT_PARAMS.robot, mounting="horizontal"))


@given(angle, angle)
def test_mass_matrix_symmetric_positive_definite(q1, q2):
    M = model.mass_matrix([q1, q2])
    assert M[0, 1] == M[1, 0]
    assert np.all(np.linalg.eigvalsh(M) > 0.0)


def test_mass_matrix_matches_textbook_two_link_arm():
    """Independent check at theta2 = pi (stretched arm): M11 = I1 + I2 + m1 x1^2 + m2 (l1 + x2)^2."""
    r = DEFAULT_PARAMS.robot
    M = model.mass_matrix([0.3, math.pi])
    assert M[0, 0] == pytest.approx(r.inertia1 + r.inertia2 + r.m1 * r.x1**2 + r.m2 * (r.l1 + r.x2) ** 2)
    assert M[1, 1] == pytest.approx(r.inertia2 + r.m2 * r.x2**2)


@given(angle, angle, speed, speed)
def test_mdot_minus_2c_is_skew_symmetric(q1, q2, dq1, dq2):
    q, dq = np.array([q1, q2]), np.array([dq1, dq2])
    h = 1e-6
    Mdot = (model.mass_matrix(q + h * dq) - model.mass_matrix(q - h * dq)) / (2 * h)
    N = Mdot - 2.0 * model.coriolis_matrix(q, dq)
    np.testing.assert_allclose(N + N.T, 0.0, atol=1e-7)
    np.testing.assert_allclose(model.coriolis_matrix(q, dq) @ dq, model.coriolis(q, dq), atol=1e-12)


@given(angle, angle)
def test_jacobian_equals_finite_differences_of_fk(q1, q2):
    q = np.array([q1, q2])
    h = 1e-7
    fk = model.forward_kinematics
    fd = np.column_stack([(fk(q + h * e) - fk(q - h * e)) / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(model.jacobian(q), fd, atol=1e-7)


def test_fk_follows_the_dh_table():
    """theta = 0: link 1 straight up (phi1 = pi/2), link 2 folded back (phi2 = pi)."""
    r = DEFAULT_PARAMS.robot
    np.testing.assert_allclose(model.forward_kinematics([0.0, 0.0]), [0.0, r.l1 - r.l2], atol=1e-15)
    np.testing.assert_allclose(model.forward_kinematics([-math.pi / 2, math.pi]), [r.l1 + r.l2, 0.0],
                               atol=1e-15)


@given(st.floats(-1.4, 1.4), st.floats(0.05, math.pi - 0.05), st.sampled_from([1, -1]))
def test_ik_of_fk_is_identity_on_both_branches(q1, q2_abs, elbow):
    q = np.array([q1, elbow * q2_abs])
    xy = model.forward_kinematics(q)
    np.testing.assert_allclose(model.inverse_kinematics(xy, elbow), q, atol=1e-9)
    other = model.inverse_kinematics(xy, -elbow)
    np.testing.assert_allclose(model.forward_kinematics(other), xy, atol=1e-12)
    assert np.sign(other[1]) == -elbow


@pytest.mark.parametrize("xy", [(0.6, 0.1), (0.0, 0.01), (math.nan, 0.2)])
def test_ik_unreachable_is_a_clear_error(xy):
    with pytest.raises(model.UnreachableError, match="unreachable"):
        model.inverse_kinematics(xy, 1)


@given(angle, angle, speed, speed, st.floats(-20, 20), st.floats(-20, 20))
def test_forward_and_inverse_dynamics_round_trip(q1, q2, dq1, dq2, a1, a2):
    q, dq, ddq = [q1, q2], [dq1, dq2], np.array([a1, a2])
    tau = model.inverse_dynamics(q, dq, ddq)
    np.testing.assert_allclose(model.forward_dynamics(q, dq, tau), ddq, atol=1e-9)


def test_gravity_is_the_gradient_of_potential_energy():
    q = np.array([0.4, -1.1])
    h = 1e-6
    grad = [(model.energy(q + h * e, [0, 0]) - model.energy(q - h * e, [0, 0])) / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(model.gravity(q), grad, atol=1e-7)
    np.testing.assert_allclose(model.gravity(q, HORIZONTAL), 0.0)


def test_gravity_torque_with_arm_horizontal_matches_statics():
    """Arm stretched along +x: joint 1 carries both links' weight moments, joint 2 its own."""
    r = DEFAULT_PARAMS.robot
    G = model.gravity([-math.pi / 2, math.pi])
    assert G[0] == pytest.approx(r.g * (r.m1 * r.x1 + r.m2 * (r.l1 + r.x2)))
    assert G[1] == pytest.approx(r.g * r.m2 * r.x2)


@settings(max_examples=10, deadline=None)
@given(angle, angle, speed, speed)
def test_energy_is_conserved_in_free_frictionless_motion(q1, q2, dq1, dq2):
    """RK4 at 0.1 ms for 1 s: energy drift is integration error only (< 1e-6 of the scale)."""
    x = np.array([q1, q2, dq1, dq2])

    def f(s):
        return np.concatenate([s[2:], model.forward_dynamics(s[:2], s[2:], [0.0, 0.0])])

    e0 = model.energy(x[:2], x[2:])
    h = 1e-4
    for _ in range(10000):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    scale = 1.0 + abs(e0) + 10.0
    assert abs(model.energy(x[:2], x[2:]) - e0) < 1e-6 * scale


def test_reflected_rotor_inertia_dominates_joint1_as_documented():
    Jr = model.reflected_inertia()
    assert Jr[0] == pytest.approx(100**2 * 181e-7)
    P = model.pack_model(include_rotor=True)
    m11, _, m22 = model.mass_k(P, 0.3)
    M = model.mass_matrix([0.0, 0.3])
    assert m11 == pytest.approx(M[0, 0] + Jr[0]) and m22 == pytest.approx(M[1, 1] + Jr[1])


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="shape"):
        model.forward_kinematics([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="elbow"):
        model.inverse_kinematics([0.3, 0.3], elbow=0)


def test_a_payload_is_a_point_mass_at_the_end_of_link_2():
    """The same arm built the textbook way: link 2 and the point mass mp at l2 merged into one body
    (mass m2 + mp, centre of mass and inertia by the parallel-axis theorem)."""
    r = DEFAULT_PARAMS.robot
    mp = 0.5
    loaded = replace(DEFAULT_PARAMS, robot=replace(r, payload=mp))
    m = r.m2 + mp
    x = (r.m2 * r.x2 + mp * r.l2) / m
    inertia = r.inertia2 + r.m2 * (r.x2 - x) ** 2 + mp * (r.l2 - x) ** 2
    merged = replace(DEFAULT_PARAMS, robot=replace(r, m2=m, x2=x, I2=inertia, I1=r.inertia1))
    np.testing.assert_allclose(model.pack_model(loaded), model.pack_model(merged), rtol=1e-14)
    # and the handle's weight shows in the holding torque: g mp (l1 sin phi1 + l2 sin(phi1 + phi2))
    q = np.array([0.4, 1.1])
    extra = model.gravity(q, loaded) - model.gravity(q)
    phi1, phi12 = q[0] + math.pi / 2, q[0] + q[1] + 3 * math.pi / 2
    lever = np.array([r.l1 * math.cos(phi1) + r.l2 * math.cos(phi12), r.l2 * math.cos(phi12)])
    np.testing.assert_allclose(extra, r.g * mp * lever, atol=1e-12)
