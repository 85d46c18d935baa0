"""The therapy task registry (rt_core.tasks): every task builds, every bad request is named."""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from model.arm import forward_kinematics, inverse_kinematics
from model.params import DEFAULT_PARAMS as P
from rt_core import trajectory as tr
from rt_core.tasks import TASKS, TaskError, build_task, task_catalog
from rt_core.trajectory import TrajectoryError

HOME = inverse_kinematics((0.15, 0.25), 1)  # the reach tasks' default start point
ELSEWHERE = inverse_kinematics((0.30, 0.40), 1)
NUMERIC = [(task, name) for task, spec in TASKS.items() for name, ps in spec.params.items()
           if ps.type != "choice"]
ALL_PARAMS = [(task, name) for task, spec in TASKS.items() for name in spec.params]


_S = np.linspace(0.0, 1.0, 50)
TAUGHT = (HOME + np.outer(10 * _S**3 - 15 * _S**4 + 6 * _S**5, [0.2, -0.1])).tolist()  # 1 s at 20 ms
REQUIRED = {"replay": {"points": TAUGHT}}  # parameters without a default, given unless a test says otherwise


def build(task, params=None, q_start=HOME):
    if params is None or isinstance(params, dict):  # (a test may send a non-mapping on purpose)
        params = {**REQUIRED.get(task, {}), **(params or {})}
    return build_task(task, params, P, q_start, allow_limits_lifted=True)


@pytest.mark.parametrize("task", list(TASKS))
@pytest.mark.parametrize("q_start", [HOME, ELSEWHERE], ids=["home", "elsewhere"])
def test_every_task_builds_with_defaults_and_validates(task, q_start):
    traj = build(task, q_start=q_start)
    np.testing.assert_allclose(traj.q[0], q_start, atol=1e-12)
    np.testing.assert_array_equal(traj.dq[0], 0.0)
    tr.validate(traj, P, q_start=q_start)
    assert traj.limits_lifted == TASKS[task].limits_lifted
    assert np.abs(np.diff(traj.q, axis=0)).max() <= P.robot.dq1_max * P.timing.rt_dt  # no jumps


def test_task_away_from_its_start_point_gets_an_approach():
    traj = build("simple", q_start=ELSEWHERE)
    assert traj.phases[0].name == "approach"
    assert build("simple").phases[0].name == "out"


def test_simple_task_is_an_out_and_back_line_with_dwell():
    traj = build("simple")
    v = {k: ps.default for k, ps in TASKS["simple"].params.items()}
    assert traj.duration == pytest.approx(2 * (v["move_time"] + v["dwell"]))
    fk = np.array([forward_kinematics(q) for q in traj.q[::50]])
    np.testing.assert_allclose(fk, traj.xy[::50], atol=1e-9)
    np.testing.assert_allclose(fk[:, 1], v["y0"], atol=1e-9)  # the default line is horizontal
    assert fk[:, 0].max() == pytest.approx(v["x1"], abs=1e-9)
    np.testing.assert_allclose(traj.xy[-1], (v["x0"], v["y0"]), atol=1e-9)


def test_repetitive_task_repeats_continuously():
    traj = build("repetitive", {"cycles": 3, "move_time": "1.5"})
    assert traj.duration == pytest.approx(3 * 2 * 1.5)
    assert [ph.name for ph in traj.phases] == ["out", "back"] * 3
    period = int(round(3.0 / P.timing.rt_dt))
    np.testing.assert_allclose(traj.q[period:2 * period], traj.q[:period], atol=1e-12)
    assert np.abs(np.diff(traj.dq, axis=0)).max() < 0.01


def test_reach_goes_to_the_target():
    traj = build("reach", {"x": 0.25, "y": 0.4, "elbow": 1})
    np.testing.assert_allclose(forward_kinematics(traj.q[-1]), [0.25, 0.4], atol=1e-9)
    assert traj.phases[0].name == "reach"


def test_reach_with_the_other_elbow_must_flip_through_a_rejected_posture():
    with pytest.raises(TrajectoryError, match="approach: end-effector y.*other elbow branch"):
        build("reach", {"elbow": "-1"})


def test_joint_move_takes_degrees():
    traj = build("joint-move", {"q1_deg": 10, "q2_deg": "100"})
    np.testing.assert_allclose(traj.q[-1], np.radians([10.0, 100.0]), atol=1e-12)


def test_hold_stays_put():
    traj = build("hold", {"duration": 0.5})
    assert np.all(traj.q == HOME) and traj.duration == pytest.approx(0.5)


def test_paper_sinusoid_needs_explicit_permission():
    with pytest.raises(TaskError, match="allow_limits_lifted"):
        build_task("paper-sinusoid", {}, P, HOME)
    traj = build("paper-sinusoid", {"duration": 2})
    assert traj.limits_lifted and "joint 1" in traj.note
    assert traj.phases[-1].name == "paper-sinusoid"


def test_unknown_task_and_parameter_list_the_valid_names():
    with pytest.raises(TaskError, match="unknown task 'dance'; valid: simple, repetitive, reach"):
        build("dance")
    with pytest.raises(TaskError, match="unknown parameter 'speed'; valid: x0, y0, x1, y1, elbow"):
        build("simple", {"speed": 1})
    with pytest.raises(TaskError, match="mapping"):
        build("simple", ["x0", 1])


def test_bad_q_start_rejected():
    for q in ([0.0], [math.nan, 0.0]):
        with pytest.raises(TaskError, match="q_start"):
            build("hold", q_start=q)


@pytest.mark.parametrize(("task", "name"), NUMERIC)
def test_invalid_numeric_values_named(task, name):
    ps = TASKS[task].params[name]
    for bad in ("abc", math.nan, math.inf, -math.inf, None, True, [1], {"a": 1}, ps.min - 1, ps.max + 1):
        with pytest.raises(TaskError, match=f"task '{task}' parameter '{name}'"):
            build(task, {name: bad})


def test_int_and_choice_coercion():
    with pytest.raises(TaskError, match="'cycles' = 2.5: must be a whole number"):
        build("repetitive", {"cycles": 2.5})
    assert build("repetitive", {"cycles": "2"}).duration == build("repetitive", {"cycles": 2.0}).duration
    for ok in ("+1", "1", 1, " -1 "):
        spec = TASKS["reach"].params["elbow"]
        assert spec.coerce(ok, "elbow") in ("+1", "-1")
    for bad in ("up", 0, 2, True, None, 1.0):
        with pytest.raises(TaskError, match="'elbow' = .* must be one of \\+1, -1"):
            build("reach", {"elbow": bad})


garbage = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.text(max_size=8),
                    st.floats(allow_nan=True, allow_infinity=True), st.lists(st.integers(), max_size=2),
                    st.sampled_from(["+1", "-1", "1e400", "0x10", "nan", "3"]))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(ALL_PARAMS), garbage)
def test_any_value_builds_or_is_named(task_param, value):
    """Whatever arrives over the wire: a valid trajectory, a TaskError naming the parameter, or a
    TrajectoryError for an in-range value the robot cannot follow, and never anything else."""
    task, name = task_param
    try:
        traj = build(task, {name: value})
    except TaskError as exc:
        assert f"parameter '{name}'" in str(exc)
    except TrajectoryError as exc:
        assert task in str(exc)
    else:
        tr.validate(traj, P, q_start=HOME)


def test_catalog_is_plain_json_and_matches_the_registry():
    catalog = json.loads(json.dumps(task_catalog()))
    assert list(catalog["tasks"]) == list(TASKS)
    for task, spec in TASKS.items():
        entry = catalog["tasks"][task]
        assert entry["limits_lifted"] == spec.limits_lifted
        for name, ps in spec.params.items():
            assert entry["params"][name]["default"] == ps.default
            assert entry["params"][name]["unit"] == ps.unit
    assert catalog["rules"]["start_tol_rad"] == tr.START_TOL


def test_replay_takes_waypoints_as_a_list_or_as_json_text_and_refuses_bad_ones():
    from wire.taskspec import MAX_POINTS

    points = TAUGHT
    a = build("replay", {"points": points, "sample_time": 0.02})
    b = build("replay", {"points": json.dumps(points), "sample_time": "0.02"})
    assert np.array_equal(a.q, b.q) and a.phases[-1].name == "replay"
    np.testing.assert_allclose(a.q[-1], points[-1], atol=1e-12)
    assert np.all(a.dq[-1] == 0.0) and np.all(a.dq[0] == 0.0)
    bad_points = (([[0.1, 0.2]], "2 to"), ([[0.1, 0.2], [0.1]], "pair"), ("[[0.1, nan]]", "JSON"),
                  ([[0.1, 0.2], [0.1, float("inf")]], "finite"), ([[0.1, 0.2], [9.0, 0.0]], "in \\[-4.0"),
                  ([[0.0, 0.0]] * (MAX_POINTS + 1), "2 to"))
    for bad, message in bad_points:
        with pytest.raises(TaskError, match=message):
            build("replay", {"points": bad})
    with pytest.raises(TaskError, match="parameter 'points' is required"):
        build_task("replay", {"sample_time": 0.02}, P, HOME)
