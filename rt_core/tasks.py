"""The therapy tasks the daemon's `start` command and the HMI (`itbot hmi run TASK --param k=v`) run.

A task is a name, a description, typed parameters with units and ranges, and a builder that turns
checked values into a `Trajectory`. `build_task` is the only way in: it rejects unknown names and
bad values with a `TaskError` that names the offender and lists what is valid, builds the trajectory
from the robot's current position, and runs `trajectory.validate` on it, all before anything moves.

Every task starts exactly at q_start: when the task's first point is elsewhere, a slow joint-space
approach move (`trajectory.approach`) is prepended, so a task can be started from wherever the last
one ended. Parameter values may be numbers or their text (as typed on a command line).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from model.arm import forward_kinematics, rest_pose
from model.params import ItbotParams
from rt_core import trajectory as tr
from rt_core.trajectory import Trajectory, TrajectoryError
from wire.taskspec import MAX_POINTS, ParamSpec, TaskError

_SAME_POINT = 1e-9
"""A task's first sample within this (rad) of q_start needs no approach move."""


Builder = Callable[[dict[str, Any], ItbotParams, np.ndarray], Trajectory]


@dataclass(frozen=True)
class TaskSpec:
    """A task: what it does, its parameters in display order, and how to build it."""

    description: str
    params: Mapping[str, ParamSpec]
    builder: Builder
    limits_lifted: bool = False


# ---------------------------------------------------------------- builders


def _from_start(name: str, q_start: np.ndarray, segments: list[Trajectory], p: ItbotParams) -> Trajectory:
    """The segments, preceded by an approach from rest at q_start to their first state if needed."""
    first = segments[0]
    if np.max(np.abs(first.q[0] - q_start)) > _SAME_POINT or np.any(first.dq[0] != 0.0):
        plan = tr.approach if first.limits_lifted else tr.approach_path  # lifted: no limits to keep
        segments = [plan(q_start, first.q[0], p, first.dq[0], first.ddq[0]), *segments]
    return tr.concatenate(segments, p, name)


def _out_and_back(v: dict[str, Any], p: ItbotParams, q_start: np.ndarray, name: str) -> Trajectory:
    a, b, elbow = (v["x0"], v["y0"]), (v["x1"], v["y1"]), int(v["elbow"])
    out = tr.min_jerk_cartesian(a, b, v["move_time"], p, elbow, v["dwell"], name="out")
    back = tr.min_jerk_cartesian(b, a, v["move_time"], p, elbow, v["dwell"], name="back")
    return _from_start(name, q_start, [out, back] * v.get("cycles", 1), p)


def _reach(v: dict[str, Any], p: ItbotParams, q_start: np.ndarray) -> Trajectory:
    here = forward_kinematics(q_start, p)
    line = tr.min_jerk_cartesian(here, (v["x"], v["y"]), v["move_time"], p, int(v["elbow"]), v["dwell"],
                                 name="reach")
    return _from_start("reach", q_start, [line], p)


def _joint_move(v: dict[str, Any], p: ItbotParams, q_start: np.ndarray) -> Trajectory:
    target = np.radians([v["q1_deg"], v["q2_deg"]])
    return tr.min_jerk_joint(q_start, target, v["move_time"], p, v["dwell"], name="joint-move")


def _hold(v: dict[str, Any], p: ItbotParams, q_start: np.ndarray) -> Trajectory:
    return tr.hold(q_start, v["duration"], p)


def _replay(v: dict[str, Any], p: ItbotParams, q_start: np.ndarray) -> Trajectory:
    taught = tr.spline_joint(v["points"], v["sample_time"], p, name="replay")
    return _from_start("replay", q_start, [taught], p)


def _paper(v: dict[str, Any], p: ItbotParams, q_start: np.ndarray) -> Trajectory:
    return _from_start("paper-sinusoid", q_start, [tr.paper_sinusoid(v["duration"], p)], p)


# ---------------------------------------------------------------- registry

_X = dict(type="float", unit="m", min=-0.55, max=0.55)
_Y = dict(type="float", unit="m", min=0.10, max=0.55)
_ELBOW = ParamSpec("choice", "+1", choices=("+1", "-1"),
                   help="IK branch: +1 gives q2 in [0, 180] deg (elbow counter-clockwise of the "
                        "base-to-handle line, above it for x > 0), -1 the mirror image")


def _time(default: float, what: str) -> ParamSpec:
    return ParamSpec("float", default, "s", 0.5, 60.0, f"duration of {what} (minimum jerk)")


def _dwell(default: float) -> ParamSpec:
    return ParamSpec("float", default, "s", 0.0, 60.0, "pause at rest after each move")


def _reach_params(move_time: float, dwell: float) -> dict[str, ParamSpec]:
    return {
        "x0": ParamSpec(default=0.15, help="start/return point x (near the patient)", **_X),
        "y0": ParamSpec(default=0.25, help="start/return point y", **_Y),
        "x1": ParamSpec(default=0.35, help="far point x (arm extended)", **_X),
        "y1": ParamSpec(default=0.25, help="far point y", **_Y),
        "elbow": _ELBOW,
        "move_time": _time(move_time, "each one-way move"),
        "dwell": _dwell(dwell),
    }


def _spec(description: str, params: dict[str, ParamSpec], builder: Builder,
          limits_lifted: bool = False) -> TaskSpec:
    return TaskSpec(description, MappingProxyType(params), builder, limits_lifted)


TASKS: Mapping[str, TaskSpec] = MappingProxyType({
    "simple": _spec(
        "guided flexion/extension: one straight out-and-back reach (x0,y0) -> (x1,y1) -> (x0,y0) of "
        "the handle, minimum jerk, with a dwell at each end (paper section 6, scenario 1)",
        _reach_params(3.0, 1.0), lambda v, p, q: _out_and_back(v, p, q, "simple")),
    "repetitive": _spec(
        "the simple task's reach repeated for `cycles` continuous cycles (paper section 6, scenario 2)",
        {**_reach_params(2.0, 0.0),
         "cycles": ParamSpec("int", 5, "-", 1, 100, "number of out-and-back cycles")},
        lambda v, p, q: _out_and_back(v, p, q, "repetitive")),
    "reach": _spec(
        "straight line of the handle from where it is to the target (x, y), minimum jerk, then hold",
        {"x": ParamSpec(default=0.30, help="target x", **_X),
         "y": ParamSpec(default=0.35, help="target y", **_Y),
         "elbow": _ELBOW, "move_time": _time(2.5, "the reach"), "dwell": _dwell(1.0)},
        _reach),
    "joint-move": _spec(
        "minimum-jerk move in joint space to (q1_deg, q2_deg), given in degrees, then hold",
        {"q1_deg": ParamSpec("float", 0.0, "deg", -85.0, 85.0, "joint 1 target"),
         "q2_deg": ParamSpec("float", 90.0, "deg", -180.0, 180.0, "joint 2 target"),
         "move_time": _time(3.0, "the move"), "dwell": _dwell(0.5)},
        _joint_move),
    "hold": _spec(
        "stand still where the robot is",
        {"duration": ParamSpec("float", 5.0, "s", 0.0, 600.0, "how long to hold")},
        _hold),
    "replay": _spec(
        "replay a taught motion (itbot hmi teach): the clamped cubic spline through joint waypoints taken "
        "every sample_time s, after an approach to its first point",
        {"points": ParamSpec("points", [], "rad", -4.0, 4.0, "joint waypoints [[q1, q2], ...], 2 to "
                             f"{MAX_POINTS}", required=True),
         "sample_time": ParamSpec("float", 0.02, "s", 0.005, 0.1, "time between two waypoints")},
        _replay),
    "paper-sinusoid": _spec(
        "the paper's simulation reference [0.2 + 2 sin t, 0.1 + 2 cos t] rad after an approach move; "
        "joint 1 leaves its +-85 deg range: simulation only, needs allow_limits_lifted",
        {"duration": ParamSpec("float", 20.0, "s", 1.0, 120.0, "length of the sinusoid")},
        _paper, limits_lifted=True),
})


def build_task(name: str, params: Mapping[str, Any] | None, robot_params: ItbotParams, q_start: ArrayLike,
               allow_limits_lifted: bool = False) -> Trajectory:
    """The validated trajectory of task `name` with `params` (missing ones take their defaults),
    starting from the robot's position q_start (rad). Raises TaskError for the request,
    TrajectoryError for a motion that the robot cannot or must not make."""
    spec = TASKS.get(name) if isinstance(name, str) else None
    if spec is None:
        raise TaskError(f"unknown task {name!r}; valid: {', '.join(TASKS)}")
    if spec.limits_lifted and not allow_limits_lifted:
        raise TaskError(f"task '{name}' leaves the joint limits and is for simulation only; "
                        "it must be allowed explicitly (allow_limits_lifted)")
    params = {} if params is None else params
    if not isinstance(params, Mapping):
        raise TaskError(f"task '{name}': parameters must be a mapping of name -> value, got {params!r}")
    for key in params:
        if key not in spec.params:
            raise TaskError(f"task '{name}': unknown parameter {key!r}; valid: {', '.join(spec.params)}")
    given = {k: spec.params[k].coerce(v, f"task '{name}' parameter '{k}'") for k, v in params.items()}
    for k, ps in spec.params.items():
        if ps.required and k not in given:
            raise TaskError(f"task '{name}': parameter '{k}' is required ({ps.help})")
    values = {k: given[k] if k in given else ps.coerce(ps.default, f"task '{name}' parameter '{k}'")
              for k, ps in spec.params.items()}
    q0 = np.asarray(q_start, dtype=np.float64)
    if q0.shape != (2,) or not np.all(np.isfinite(q0)):
        raise TaskError(f"task '{name}': q_start must be two finite joint angles (rad), got {q_start!r}")
    try:
        traj = spec.builder(values, robot_params, q0)
    except TrajectoryError as exc:
        raise TrajectoryError(f"task '{name}': {exc}") from None
    tr.validate(traj, robot_params, q_start=q0)
    return traj


# ---------------------------------------------------------------- recovery and positioning moves

MOVE_SPEED_MAX = 1.0
"""rad/s: the fastest peak joint speed home / move / jog accept (the default is APPROACH_SPEED)."""
CARTESIAN_SPEED = 0.1
"""m/s: the default peak handle speed of a Cartesian move or jog."""
CARTESIAN_SPEED_MAX = 0.25
"""m/s: the fastest peak handle speed a Cartesian move or jog accepts."""
JOG_MAX = {"q1": 0.35, "q2": 0.35, "x": 0.1, "y": 0.1}
"""The largest single jog per axis: rad for joints (20 deg), m for the handle."""
JOG_AXES = tuple(JOG_MAX)


def _speed(value: float | None, default: float, limit: float, unit: str, what: str) -> float:
    if value is None:
        return default
    if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 < value <= limit):
        raise TaskError(f"{what}: speed {value!r} {unit} must be in (0, {limit:g}] {unit}")
    return float(value)


def _checked(traj: Trajectory, params: ItbotParams, q0: np.ndarray) -> Trajectory:
    try:
        tr.validate(traj, params, q_start=q0)
    except TrajectoryError as exc:
        raise TrajectoryError(f"{exc}; try another path: itbot hmi home moves in joint space") from None
    return traj


def _start_of(q_start: ArrayLike, what: str) -> np.ndarray:
    q0 = np.asarray(q_start, dtype=np.float64)
    if q0.shape != (2,) or not np.all(np.isfinite(q0)):
        raise TaskError(f"{what}: q_start must be two finite joint angles (rad), got {q_start!r}")
    return q0


def plan_joint_move(name: str, q_start: ArrayLike, target: ArrayLike, params: ItbotParams,
                    speed: float | None = None) -> Trajectory:
    """A rest-to-rest minimum-jerk move in joint space to `target` (rad), peak joint speed `speed`
    (rad/s, default APPROACH_SPEED): an inward move, validated (limits, workspace: it may start
    outside them and come back, never go further out)."""
    q0 = _start_of(q_start, name)
    v = _speed(speed, tr.APPROACH_SPEED, MOVE_SPEED_MAX, "rad/s", name)
    goal = np.asarray(target, dtype=np.float64)
    if goal.shape != (2,) or not np.all(np.isfinite(goal)):
        raise TaskError(f"{name}: target must be two finite joint angles (rad), got {target!r}")
    duration = tr.peak_speed_time(float(np.max(np.abs(goal - q0))), v, params)
    return _checked(tr.inward(tr.min_jerk_joint(q0, goal, duration, params, name=name)), params, q0)


def plan_cartesian_move(name: str, q_start: ArrayLike, target: ArrayLike, params: ItbotParams,
                        speed: float | None = None) -> Trajectory:
    """A straight minimum-jerk line of the handle from where it is to `target` (x, y in m), peak
    handle speed `speed` (m/s, default CARTESIAN_SPEED), on the arm's present elbow branch."""
    q0 = _start_of(q_start, name)
    v = _speed(speed, CARTESIAN_SPEED, CARTESIAN_SPEED_MAX, "m/s", name)
    here = forward_kinematics(q0, params)
    goal = np.asarray(target, dtype=np.float64)
    if goal.shape != (2,) or not np.all(np.isfinite(goal)):
        raise TaskError(f"{name}: target must be two finite coordinates (m), got {target!r}")
    elbow = 1 if q0[1] >= 0.0 else -1
    duration = tr.peak_speed_time(float(np.hypot(*(goal - here))), v, params)
    line = tr.min_jerk_cartesian(here, goal, duration, params, elbow, name=name)
    return _checked(tr.inward(line), params, q0)


def plan_home(q_start: ArrayLike, params: ItbotParams, speed: float | None = None) -> Trajectory:
    """Back to the rest (home) pose, in joint space: the recovery move of choice (no Cartesian path
    through a folded or stretched arm)."""
    return plan_joint_move("home", q_start, rest_pose(params), params, speed)


def plan_jog(q_start: ArrayLike, axis: str, delta: float, params: ItbotParams,
             speed: float | None = None) -> Trajectory:
    """A small relative move: joint `q1`/`q2` by `delta` rad, or the handle along `x`/`y` by `delta`
    m (a straight line), at most JOG_MAX per jog."""
    if axis not in JOG_MAX:
        raise TaskError(f"jog: unknown axis {axis!r}; valid: {', '.join(JOG_AXES)}")
    limit = JOG_MAX[axis]
    unit = "rad" if axis.startswith("q") else "m"
    if not (isinstance(delta, (int, float)) and math.isfinite(delta) and 0.0 < abs(delta) <= limit):
        raise TaskError(f"jog: delta {delta!r} {unit} must be non-zero and at most {limit:g} {unit} in size")
    q0 = _start_of(q_start, "jog")
    if unit == "rad":
        target = q0.copy()
        target[int(axis[1]) - 1] += delta
        return plan_joint_move("jog", q0, target, params, speed)
    target = forward_kinematics(q0, params)
    target["xy".index(axis)] += delta
    return plan_cartesian_move("jog", q0, target, params, speed)


def task_catalog() -> dict[str, Any]:
    """Every task and parameter, and the validation rules, as plain JSON (get_config, HMI help)."""
    return {
        "tasks": {name: {"description": s.description, "limits_lifted": s.limits_lifted,
                         "params": {k: ps.to_json() for k, ps in s.params.items()}}
                  for name, s in TASKS.items()},
        "rules": {"start_tol_rad": tr.START_TOL, "rest_tol_rad_s": tr.REST_TOL,
                  "singularity_ratio": tr.SINGULARITY_RATIO, "max_duration_s": tr.MAX_DURATION,
                  "approach_speed_rad_s": tr.APPROACH_SPEED, "approach_min_time_s": tr.APPROACH_MIN_TIME},
    }
