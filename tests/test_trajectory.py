"""Trajectory generators and the pre-motion validation (rt_core.trajectory)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from model.arm import forward_kinematics, inverse_kinematics, jacobian
from model.params import DEFAULT_PARAMS as P
from rt_core import trajectory as tr
from rt_core.trajectory import Trajectory, TrajectoryError

DT = P.timing.rt_dt
HOME = inverse_kinematics((0.15, 0.25), 1)  # a reachable start inside the workspace


def min_jerk(s):
    """The textbook normalised minimum-jerk position profile, independent of the module."""
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def assert_derivatives_consistent(traj, rtol=1e-5):
    """Central differences of q and dq match dq and ddq (O(dt^2) error)."""
    fd_v = (traj.q[2:] - traj.q[:-2]) / (2 * DT)
    fd_a = (traj.dq[2:] - traj.dq[:-2]) / (2 * DT)
    scale_v = max(1.0, np.abs(traj.dq).max())
    scale_a = max(1.0, np.abs(traj.ddq).max())
    np.testing.assert_allclose(fd_v, traj.dq[1:-1], atol=rtol * scale_v)
    np.testing.assert_allclose(fd_a, traj.ddq[1:-1], atol=rtol * scale_a)


def test_min_jerk_joint_boundary_conditions_and_profile():
    q1 = HOME + np.array([0.4, -0.3])
    traj = tr.min_jerk_joint(HOME, q1, 2.0, P)
    assert len(traj) == 2001 and traj.t[-1] == pytest.approx(2.0)
    np.testing.assert_allclose(traj.q[0], HOME, atol=1e-15)
    np.testing.assert_allclose(traj.q[-1], q1, atol=1e-12)
    for end in (0, -1):
        np.testing.assert_allclose(traj.dq[end], 0.0, atol=1e-12)
        np.testing.assert_allclose(traj.ddq[end], 0.0, atol=1e-12)
    s = traj.t / 2.0
    np.testing.assert_allclose(traj.q, HOME + np.outer(min_jerk(s), q1 - HOME), atol=1e-12)
    assert_derivatives_consistent(traj)
    assert traj.space == "joint" and traj.xy is None
    tr.validate(traj, P, q_start=HOME)


def test_dwell_holds_the_end_point():
    q1 = HOME + np.array([0.2, 0.1])
    traj = tr.min_jerk_joint(HOME, q1, 1.0, P, dwell=0.5)
    assert traj.duration == pytest.approx(1.5)
    tail = traj.t >= 1.0
    np.testing.assert_allclose(traj.q[tail], np.tile(q1, (tail.sum(), 1)), atol=1e-12)
    assert np.all(traj.dq[tail] == 0.0)
    assert [ph.name for ph in traj.phases] == ["joint-move", "joint-move dwell"]


def test_quintic_meets_a_moving_end_state():
    traj = tr.quintic_joint(HOME, HOME + 0.5, 2.0, P, dq1=(0.3, -0.2), ddq1=(0.1, 0.4))
    np.testing.assert_allclose(traj.q[-1], HOME + 0.5, atol=1e-12)
    np.testing.assert_allclose(traj.dq[-1], [0.3, -0.2], atol=1e-12)
    np.testing.assert_allclose(traj.ddq[-1], [0.1, 0.4], atol=1e-12)
    assert_derivatives_consistent(traj)
    with pytest.raises(TrajectoryError, match="end at rest"):
        tr.validate(traj, P)


def test_cartesian_line_follows_the_planned_line_through_ik():
    a, b = np.array([0.15, 0.25]), np.array([0.35, 0.30])
    traj = tr.min_jerk_cartesian(a, b, 2.0, P, elbow=1)
    planned = a + np.outer(min_jerk(traj.t / 2.0), b - a)
    fk = np.array([forward_kinematics(q) for q in traj.q])
    np.testing.assert_allclose(fk, planned, atol=1e-9)
    np.testing.assert_allclose(traj.xy, planned, atol=1e-12)
    for k in range(0, len(traj), 97):
        np.testing.assert_allclose(jacobian(traj.q[k]) @ traj.dq[k], traj.dxy[k], atol=1e-9)
    assert_derivatives_consistent(traj)
    assert traj.space == "cartesian" and np.all(traj.q[:, 1] > 0)
    tr.validate(traj, P, q_start=traj.q[0])


def test_cartesian_elbow_down_branch_and_dwell_keeps_cartesian_columns():
    traj = tr.min_jerk_cartesian((-0.15, 0.3), (-0.3, 0.3), 1.0, P, elbow=-1, dwell=0.3)
    assert np.all(traj.q[:, 1] < 0)
    np.testing.assert_allclose(traj.xy[-1], [-0.3, 0.3], atol=1e-9)
    assert traj.xy.shape == traj.q.shape and np.all(traj.dxy[-300:] == 0.0)


def test_cartesian_unreachable_point_named():
    with pytest.raises(TrajectoryError, match=r"line: at t = \d+\.\d{3} s point .* unreachable"):
        tr.min_jerk_cartesian((0.3, 0.3), (0.5, 0.5), 1.0, P)


def test_paper_sinusoid_is_analytic_and_lifted():
    traj = tr.paper_sinusoid(20.0, P)
    t = traj.t
    np.testing.assert_allclose(traj.q, np.column_stack([0.2 + 2 * np.sin(t), 0.1 + 2 * np.cos(t)]))
    np.testing.assert_allclose(traj.dq, np.column_stack([2 * np.cos(t), -2 * np.sin(t)]))
    np.testing.assert_allclose(traj.ddq, np.column_stack([-2 * np.sin(t), -2 * np.cos(t)]))
    assert_derivatives_consistent(traj)
    assert traj.limits_lifted and "joint 1" in traj.note and "lifted" in traj.note
    tr.validate(traj, P)
    with pytest.raises(TrajectoryError, match="joint 1 position"):
        tr.validate(replace(traj, limits_lifted=False), P)


def test_joint_limit_violation_names_joint_time_and_value():
    target = np.array([math.radians(95.0), HOME[1]])
    traj = tr.min_jerk_joint(HOME, target, 3.0, P)
    first = int(np.argmax(traj.q[:, 0] > P.robot.q1_max + 1e-9))
    with pytest.raises(TrajectoryError) as exc:
        tr.validate(traj, P)
    msg = str(exc.value)
    assert "joint 1 position +95.000 deg (+1.6581 rad) at t = 3.000 s" in msg
    assert "upper limit +85.000 deg" in msg
    assert f"first beyond it at t = {traj.t[first]:.3f} s" in msg


def test_workspace_violation_named():
    target = np.array([0.0, math.radians(20.0)])  # arm folded: handle at y ~ 0.065 m
    traj = tr.min_jerk_joint(HOME, target, 3.0, P)
    pattern = r"end-effector y \+0\.0\d+ m at t = 3\.000 s exceeds its lower workspace limit \+0\.1000 m"
    with pytest.raises(TrajectoryError, match=pattern):
        tr.validate(traj, P)


def test_velocity_limit_named():
    traj = tr.min_jerk_joint(HOME, HOME + np.array([0.0, 1.2]), 0.5, P)
    pattern = r"joint 2 velocity \+\d\.\d{4} rad/s at t = .* upper limit \+2\.5000 rad/s"
    with pytest.raises(TrajectoryError, match=pattern):
        tr.validate(traj, P)


def test_near_singular_cartesian_line_rejected():
    traj = tr.min_jerk_cartesian((0.25, 0.35), (0.388, 0.389), 2.0, P)  # ends almost stretched
    with pytest.raises(TrajectoryError, match=r"near-singular arm at t = .* \|det J\|"):
        tr.validate(traj, P)


@pytest.mark.parametrize("lifted", [False, True])
def test_nan_rejected_even_with_limits_lifted(lifted):
    good = tr.hold(HOME, 0.01, P)
    dq = good.dq.copy()
    dq[5, 1] = math.nan
    bad = replace(good, dq=dq, limits_lifted=lifted)
    with pytest.raises(TrajectoryError, match=r"non-finite dq joint 2 at t = 0\.005 s"):
        tr.validate(bad, P)


def test_start_away_from_robot_rejected():
    traj = tr.hold(HOME, 0.1, P)
    tr.validate(traj, P, q_start=HOME + 0.005)
    with pytest.raises(TrajectoryError, match="starts with joint 2 .* robot is at"):
        tr.validate(traj, P, q_start=HOME + np.array([0.0, 0.1]))


def test_wrong_time_grid_rejected():
    traj = tr.hold(HOME, 0.01, P)
    with pytest.raises(TrajectoryError, match="samples must be at"):
        tr.validate(replace(traj, t=traj.t * 2), P)


def test_concatenate_joins_and_records_phases():
    a = tr.min_jerk_joint(HOME, HOME + 0.2, 1.0, P, name="a")
    b = tr.min_jerk_cartesian(forward_kinematics(a.q[-1]), (0.3, 0.3), 1.0, P, name="b")
    c = tr.concatenate([a, b], P, "ab")
    assert len(c) == len(a) + len(b) - 1
    np.testing.assert_allclose(c.t, np.arange(len(c)) * DT)
    assert [(ph.name, ph.space, ph.start) for ph in c.phases] == [("a", "joint", 0), ("b", "cartesian", 1000)]
    assert c.space == "cartesian"
    np.testing.assert_allclose(c.xy[:1000], [forward_kinematics(q) for q in a.q[:1000]], atol=1e-12)
    tr.validate(c, P, q_start=HOME)
    with pytest.raises(TrajectoryError, match=r"'a' starts with joint \d position"):
        tr.concatenate([b, a], P, "ba")


def test_ref_array_layout_and_read_only_arrays():
    traj = tr.min_jerk_joint(HOME, HOME + 0.3, 0.5, P)
    ref = traj.ref_array()
    assert ref.dtype == np.float64 and ref.flags.c_contiguous and ref.shape == (len(traj), tr.REF_SIZE)
    np.testing.assert_array_equal(ref[:, tr.REF_Q1], traj.q[:, 0])
    np.testing.assert_array_equal(ref[:, tr.REF_DQ2], traj.dq[:, 1])
    np.testing.assert_array_equal(ref[:, tr.REF_DDQ2], traj.ddq[:, 1])
    with pytest.raises(ValueError):
        traj.q[0, 0] = 1.0


def test_bad_durations_and_shapes_rejected():
    for duration in (math.nan, -1.0, 0.0, tr.MAX_DURATION + 1):
        with pytest.raises(TrajectoryError, match="duration"):
            tr.min_jerk_joint(HOME, HOME, duration, P)
    with pytest.raises(TrajectoryError, match="shape"):
        Trajectory(np.zeros(3), np.zeros((3, 2)), np.zeros((2, 2)), np.zeros((3, 2)), "x", ())


def test_truncated_keeps_the_first_seconds_and_clips_phases():
    traj = tr.concatenate([tr.min_jerk_joint(HOME, HOME + 0.2, 1.0, P, name="a"),
                           tr.hold(HOME + 0.2, 1.0, P, name="b")], P, "ab")
    short = traj.truncated(0.5)
    assert len(short) == 501 and short.t[-1] == pytest.approx(0.5)
    np.testing.assert_array_equal(short.q, traj.q[:501])
    assert [(ph.name, ph.start, ph.stop) for ph in short.phases] == [("a", 0, 501)]
    assert len(traj.truncated(5.0)) == len(traj)


def test_an_inward_move_may_start_outside_the_workspace_and_only_come_back():
    """The handle below the workspace floor (y = 0.05 m at q = 0): a move back up validates, one that
    goes further down is refused naming where it started; the same move outside an inward phase is
    refused as always."""
    below = np.array([0.0, 0.6])
    y0 = forward_kinematics(below)[1]
    assert y0 < P.robot.ws_y_min
    back = tr.approach(below, HOME, P)
    assert back.phases[0].inward
    tr.validate(back, P, q_start=below)
    lower = below + (0.0, -0.2)
    assert forward_kinematics(lower)[1] < y0
    further = "further beyond its lower workspace limit.*where the move starts"
    with pytest.raises(TrajectoryError, match=further):
        tr.validate(tr.approach(below, lower, P), P, q_start=below)
    with pytest.raises(TrajectoryError, match="exceeds its lower workspace limit"):
        tr.validate(tr.min_jerk_joint(below, HOME, 2.0, P), P, q_start=below)  # not an inward phase


def test_an_approach_goes_joint_by_joint_where_the_direct_path_would_leave_the_workspace():
    """From a folded arm swung down (the handle below the floor, y = -0.018 m), the straight joint path
    to the simple task's start sweeps the handle further down; one joint after the other never goes
    lower than where it starts."""
    start = np.array([-0.936, 0.265])
    direct = tr.approach(start, HOME, P)
    with pytest.raises(TrajectoryError, match="further beyond its lower workspace limit"):
        tr.validate(direct, P, q_start=start)
    path = tr.approach_path(start, HOME, P)
    tr.validate(path, P, q_start=start)
    assert len(path.phases) == 2 and all(ph.inward for ph in path.phases)
    assert np.allclose(path.q[-1], HOME) and np.allclose(path.q[0], start)
