"""Reference trajectories: sampled in full before they start, validated before anything moves.

The RT step must not plan: it indexes one row per 1 ms cycle of a precomputed table
(`Trajectory.ref_array()`, layout `REF_*`). Everything that can go wrong with a motion (a joint limit,
a speed, the workspace, a singular arm, a NaN, a start away from the robot) is therefore found here,
by `validate`, while the robot is still standing.

Generators return a frozen `Trajectory` on the grid t = k * params.timing.rt_dt, k = 0..N-1 (both ends
included). Joint-space and Cartesian moves are quintic (minimum-jerk) polynomials; Cartesian ones are
mapped through `model.arm` IK with a fixed elbow branch: q = IK(x), dq = J^-1 dx,
ddq = J^-1 (ddx - dJ dq). `concatenate` joins segments whose position and velocity meet, and keeps
a record of the phases (which samples were planned in which space) for validation and display.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from model.arm import UnreachableError, fk_k, inverse_kinematics, jacobian_k, pack_model
from model.jit import njit
from model.params import ItbotParams
from wire.layout import Field, Layout

# Columns of ref_array(): the per-cycle reference sample the compiled RT step reads, one block of
# three per joint (joint j's starts at 3 j: the cycle and the simulator index it so).
REFERENCE = Layout("reference sample", (
    Field("q1", 1, "rad", "joint-1 angle"),
    Field("dq1", 1, "rad/s", "joint-1 velocity"),
    Field("ddq1", 1, "rad/s^2", "joint-1 acceleration"),
    Field("q2", 1, "rad", "joint-2 angle"),
    Field("dq2", 1, "rad/s", "joint-2 velocity"),
    Field("ddq2", 1, "rad/s^2", "joint-2 acceleration"),
))
REF_Q1 = REFERENCE.offset("q1")
REF_DQ1 = REFERENCE.offset("dq1")
REF_DDQ1 = REFERENCE.offset("ddq1")
REF_Q2 = REFERENCE.offset("q2")
REF_DQ2 = REFERENCE.offset("dq2")
REF_DDQ2 = REFERENCE.offset("ddq2")
REF_SIZE = REFERENCE.size

MAX_DURATION = 900.0
"""Longest trajectory (s): 15 min of therapy, 900k samples, ~80 MB with every array."""
SINGULARITY_RATIO = 0.1
"""Cartesian samples need |det J| >= this * l1 * l2, i.e. |sin q2| >= 0.1 (q2 >= 5.7 deg away from
folded or stretched); closer, J^-1 turns millimetres into large joint motions."""
START_TOL = 0.01
"""Largest distance (rad, per joint; ~8 hall counts) between the first sample and the robot."""
REST_TOL = 1e-6
"""A limit-checked trajectory starts and ends at rest: |dq| <= this (rad/s) at both ends."""
LIMIT_TOL = 1e-9
"""Slack on position, velocity and workspace limits (rad, rad/s, m) for floating-point round-off."""
JOIN_TOL = 1e-9
"""Largest position (rad) / velocity (rad/s) mismatch `concatenate` accepts at a junction."""
APPROACH_SPEED = 0.5
"""Peak joint speed (rad/s) of an automatic approach move to a task's first point."""
APPROACH_MIN_TIME = 1.0
"""Shortest approach move (s)."""
APPROACH = "approach"
"""The name of the phase that brings the arm from where it is to a task's first point."""

JOINT, CARTESIAN = "joint", "cartesian"


class TrajectoryError(ValueError):
    """A trajectory that must not be run; the message names the joint (or axis), time, value, limit."""


@dataclass(frozen=True)
class Phase:
    """Samples [start, stop) of a trajectory, planned in `space` (joint or cartesian). An `inward` phase
    (the approach to a task, and the recovery moves home / move / jog) starts wherever the arm is and
    may begin outside the joint limits or the workspace: `validate` checks it as never further out
    than where it starts, so it can only bring the arm back towards the range."""

    name: str
    space: str
    start: int
    stop: int
    inward: bool = False


def _frozen(a: ArrayLike | None, shape: tuple[int, ...], what: str) -> np.ndarray | None:
    if a is None:
        return None
    arr = np.array(a, dtype=np.float64)
    if arr.shape != shape:
        raise TrajectoryError(f"{what} must have shape {shape}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A sampled reference: t (N,) s; q, dq, ddq (N, 2) rad, rad/s, rad/s^2; xy, dxy (N, 2) m, m/s
    for trajectories with a Cartesian part. Arrays are read-only copies."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    name: str
    phases: tuple[Phase, ...]
    xy: np.ndarray | None = None
    dxy: np.ndarray | None = None
    limits_lifted: bool = False
    note: str = ""

    def __post_init__(self) -> None:
        n = np.shape(self.t)[0] if np.ndim(self.t) == 1 else -1
        if n < 1:
            raise TrajectoryError(f"t must be a non-empty 1-D array, got shape {np.shape(self.t)}")
        for name, shape in (("t", (n,)), ("q", (n, 2)), ("dq", (n, 2)), ("ddq", (n, 2)),
                            ("xy", (n, 2)), ("dxy", (n, 2))):
            object.__setattr__(self, name, _frozen(getattr(self, name), shape, name))
        if (self.xy is None) != (self.dxy is None):
            raise TrajectoryError("xy and dxy must be given together")

    @property
    def space(self) -> str:
        """CARTESIAN if any phase was planned in Cartesian space, else JOINT (sets the checks)."""
        return CARTESIAN if any(ph.space == CARTESIAN for ph in self.phases) else JOINT

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def __len__(self) -> int:
        return self.t.shape[0]

    def truncated(self, duration: float) -> Trajectory:
        """The samples with t <= duration (a shorter simulation); phases are clipped. The result may
        end in motion, so it is for simulation, not for `validate`."""
        n = max(1, int(np.searchsorted(self.t, duration + 1e-9, side="right")))
        cut = tuple(replace(ph, stop=min(ph.stop, n)) for ph in self.phases if ph.start < n)
        xy, dxy = (None, None) if self.xy is None else (self.xy[:n], self.dxy[:n])
        return Trajectory(self.t[:n], self.q[:n], self.dq[:n], self.ddq[:n], self.name, cut, xy, dxy,
                          self.limits_lifted, self.note)

    def ref_array(self, out: np.ndarray | None = None) -> np.ndarray:
        """Contiguous float64 (N, 6) [q1, dq1, ddq1, q2, dq2, ddq2]: the table the RT step indexes;
        written into `out` (N, 6) when given (the task builder's shared buffer)."""
        if out is None:
            out = np.empty((len(self), REF_SIZE))
        for j, (q, dq, ddq) in enumerate(((REF_Q1, REF_DQ1, REF_DDQ1), (REF_Q2, REF_DQ2, REF_DDQ2))):
            out[:, q] = self.q[:, j]
            out[:, dq] = self.dq[:, j]
            out[:, ddq] = self.ddq[:, j]
        return out


# ---------------------------------------------------------------- compiled loops over samples


@njit
def _cartesian_k(P: np.ndarray, q: np.ndarray, dq: np.ndarray, xy: np.ndarray, dxy: np.ndarray,
                 det: np.ndarray) -> None:
    """Per sample: xy = FK(q), dxy = J dq, det = det J."""
    for k in range(q.shape[0]):
        x, y = fk_k(P, q[k, 0], q[k, 1])
        j11, j12, j21, j22 = jacobian_k(P, q[k, 0], q[k, 1])
        xy[k, 0], xy[k, 1] = x, y
        dxy[k, 0] = j11 * dq[k, 0] + j12 * dq[k, 1]
        dxy[k, 1] = j21 * dq[k, 0] + j22 * dq[k, 1]
        det[k] = j11 * j22 - j12 * j21


@njit
def _joint_rates_k(P: np.ndarray, q: np.ndarray, dxy: np.ndarray, ddxy: np.ndarray, dq: np.ndarray,
                   ddq: np.ndarray) -> None:
    """Per sample: dq = J^-1 dx and ddq = J^-1 (ddx - dJ dq); NaN where J is exactly singular.

    dJ dq is the centripetal part of the handle acceleration, -(w1^2 p1 + w12^2 p2), with p1, p2 the
    link vectors read off the Jacobian columns (J[:, 1] = p2 rotated by +90 deg, J[:, 0] - J[:, 1] = p1
    rotated by +90 deg) and w1 = dq1, w12 = dq1 + dq2 their angular rates.
    """
    for k in range(q.shape[0]):
        j11, j12, j21, j22 = jacobian_k(P, q[k, 0], q[k, 1])
        det = j11 * j22 - j12 * j21
        inv = 1.0 / det if det != 0.0 else math.nan
        v1 = (j22 * dxy[k, 0] - j12 * dxy[k, 1]) * inv
        v2 = (j11 * dxy[k, 1] - j21 * dxy[k, 0]) * inv
        w1s = v1 * v1
        w12s = (v1 + v2) * (v1 + v2)
        ax = ddxy[k, 0] + w1s * (j21 - j22) + w12s * j22
        ay = ddxy[k, 1] - w1s * (j11 - j12) - w12s * j12
        dq[k, 0], dq[k, 1] = v1, v2
        ddq[k, 0] = (j22 * ax - j12 * ay) * inv
        ddq[k, 1] = (j11 * ay - j21 * ax) * inv


def _cartesian_of(q: np.ndarray, dq: np.ndarray, params: ItbotParams) -> tuple[np.ndarray, ...]:
    xy, dxy, det = np.empty_like(q), np.empty_like(q), np.empty(q.shape[0])
    _cartesian_k(pack_model(params), np.ascontiguousarray(q), np.ascontiguousarray(dq), xy, dxy, det)
    return xy, dxy, det


# ---------------------------------------------------------------- generators


def _grid(duration: float, params: ItbotParams, what: str, moving: bool) -> tuple[np.ndarray, float]:
    """Sample times 0, dt, ..., T with T the duration rounded to whole periods; T > 0 for a move."""
    dt = params.timing.rt_dt
    if not (isinstance(duration, (int, float)) and math.isfinite(duration)):
        raise TrajectoryError(f"{what}: duration {duration!r} s is not a finite number")
    n = int(round(duration / dt))
    if duration < 0 or (moving and n < 1) or duration > MAX_DURATION:
        lower = f"at least {dt} s" if moving else ">= 0 s"
        raise TrajectoryError(f"{what}: duration {duration} s must be {lower} and at most {MAX_DURATION} s")
    return np.arange(n + 1) * dt, n * dt


def _quintic(t: np.ndarray, T: float, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, p1: np.ndarray,
             v1: np.ndarray, a1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration (N, k) of the quintic meeting (p, v, a) at t = 0 and t = T.

    With v = a = 0 at both ends this is the minimum-jerk profile p0 + (p1 - p0)(10s^3 - 15s^4 + 6s^5).
    The sample at t = T is the end state exactly: evaluating the polynomial there leaves about 1e-15,
    and a task ending with such a move would not end at rest (the cycle then stops it smoothly,
    50 cycles of STOPPING, instead of holding its last point).
    """
    h = p1 - p0
    c = np.array([p0, v0, 0.5 * a0,
                  (20 * h - (8 * v1 + 12 * v0) * T - (3 * a0 - a1) * T**2) / (2 * T**3),
                  (-30 * h + (14 * v1 + 16 * v0) * T + (3 * a0 - 2 * a1) * T**2) / (2 * T**4),
                  (12 * h - 6 * (v1 + v0) * T + (a1 - a0) * T**2) / (2 * T**5)])
    tt = t[:, None]
    pos = c[0] + tt * (c[1] + tt * (c[2] + tt * (c[3] + tt * (c[4] + tt * c[5]))))
    vel = c[1] + tt * (2 * c[2] + tt * (3 * c[3] + tt * (4 * c[4] + tt * 5 * c[5])))
    acc = 2 * c[2] + tt * (6 * c[3] + tt * (12 * c[4] + tt * 20 * c[5]))
    if t.shape[0] and math.isclose(t[-1], T, rel_tol=0.0, abs_tol=1e-12):
        pos[-1], vel[-1], acc[-1] = p1, v1, a1
    return pos, vel, acc


def _pair(v: ArrayLike, what: str) -> np.ndarray:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise TrajectoryError(f"{what} must be two finite numbers, got {v!r}")
    return arr


def _single(name: str, space: str, t: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
            xy: np.ndarray | None = None, dxy: np.ndarray | None = None, limits_lifted: bool = False,
            note: str = "") -> Trajectory:
    return Trajectory(t, q, dq, ddq, name, (Phase(name, space, 0, t.shape[0]),), xy, dxy,
                      limits_lifted, note)


def hold(q: ArrayLike, duration: float, params: ItbotParams, name: str = "hold") -> Trajectory:
    """Stand still at q (rad) for `duration` seconds."""
    t, _ = _grid(duration, params, name, moving=False)
    zeros = np.zeros((t.shape[0], 2))
    return _single(name, JOINT, t, np.tile(_pair(q, f"{name}: q"), (t.shape[0], 1)), zeros, zeros)


def _with_dwell(move: Trajectory, dwell: float, params: ItbotParams) -> Trajectory:
    if dwell == 0:
        return move
    return concatenate([move, hold(move.q[-1], dwell, params, name=f"{move.name} dwell")], params,
                       move.name)


def quintic_joint(q0: ArrayLike, q1: ArrayLike, duration: float, params: ItbotParams,
                  dq1: ArrayLike = (0.0, 0.0), ddq1: ArrayLike = (0.0, 0.0),
                  name: str = "joint-move") -> Trajectory:
    """From rest at q0 to (q1, dq1, ddq1) in joint space; minimum jerk when dq1 = ddq1 = 0."""
    t, T = _grid(duration, params, name, moving=True)
    zero = np.zeros(2)
    q, dq, ddq = _quintic(t, T, _pair(q0, f"{name}: q0"), zero, zero, _pair(q1, f"{name}: q1"),
                          _pair(dq1, f"{name}: dq1"), _pair(ddq1, f"{name}: ddq1"))
    return _single(name, JOINT, t, q, dq, ddq)


def min_jerk_joint(q0: ArrayLike, q1: ArrayLike, duration: float, params: ItbotParams,
                   dwell: float = 0.0, name: str = "joint-move") -> Trajectory:
    """Rest-to-rest minimum-jerk move q0 -> q1 (rad) over `duration` s, then hold for `dwell` s."""
    return _with_dwell(quintic_joint(q0, q1, duration, params, name=name), dwell, params)


def min_jerk_cartesian(xy0: ArrayLike, xy1: ArrayLike, duration: float, params: ItbotParams,
                       elbow: int = 1, dwell: float = 0.0, name: str = "line") -> Trajectory:
    """Rest-to-rest minimum-jerk straight line xy0 -> xy1 (m) of the handle, then hold for `dwell` s.

    elbow selects the IK branch (+1: q2 in [0, pi], -1: q2 in [-pi, 0]) for the whole line.
    """
    t, T = _grid(duration, params, name, moving=True)
    zero = np.zeros(2)
    xy, dxy, ddxy = _quintic(t, T, _pair(xy0, f"{name}: xy0"), zero, zero, _pair(xy1, f"{name}: xy1"),
                             zero, zero)
    q = np.empty_like(xy)
    for k in range(t.shape[0]):
        try:
            q[k] = inverse_kinematics(xy[k], elbow, params)
        except UnreachableError as exc:
            raise TrajectoryError(f"{name}: at t = {t[k]:.3f} s {exc}") from None
    dq, ddq = np.empty_like(q), np.empty_like(q)
    _joint_rates_k(pack_model(params), q, dxy, ddxy, dq, ddq)
    return _with_dwell(_single(name, CARTESIAN, t, q, dq, ddq, xy, dxy), dwell, params)


def approach(q_from: ArrayLike, q_to: ArrayLike, params: ItbotParams, dq_to: ArrayLike = (0.0, 0.0),
             ddq_to: ArrayLike = (0.0, 0.0), name: str = APPROACH,
             speed: float = APPROACH_SPEED) -> Trajectory:
    """A joint-space move from rest at q_from to the state (q_to, dq_to, ddq_to), slow enough that a
    rest-to-rest move would peak at `speed` (rad/s), and at least APPROACH_MIN_TIME long. An inward
    phase: it may start outside the limits, and may not go further out."""
    gap = float(np.max(np.abs(_pair(q_to, f"{name}: q_to") - _pair(q_from, f"{name}: q_from"))))
    return inward(quintic_joint(q_from, q_to, peak_speed_time(gap, speed, params), params, dq_to, ddq_to,
                                name))


def inward(traj: Trajectory) -> Trajectory:
    """`traj` with every phase marked inward (checked as never further outside the limits than where
    it starts): for moves that begin wherever the arm is."""
    return Trajectory(traj.t, traj.q, traj.dq, traj.ddq, traj.name,
                      tuple(replace(ph, inward=True) for ph in traj.phases), traj.xy, traj.dxy,
                      traj.limits_lifted, traj.note)


def peak_speed_time(distance: float, speed: float, params: ItbotParams) -> float:
    """The duration (s, whole periods, at least APPROACH_MIN_TIME) of a rest-to-rest minimum-jerk move
    over `distance` whose speed peaks at `speed` (1.875 distance / T)."""
    dt = params.timing.rt_dt
    return math.ceil(max(APPROACH_MIN_TIME, 1.875 * distance / speed) / dt - 1e-9) * dt


def _clamped_spline_moments(y: np.ndarray, h: float) -> np.ndarray:
    """Second derivatives at the knots of the cubic spline through y (N, k) on a uniform grid of step
    h with zero slope at both ends (clamped), by the tridiagonal (Thomas) solve."""
    n = y.shape[0]
    diag = np.full(n, 4.0)
    diag[0] = diag[-1] = 2.0
    rhs = np.empty_like(y)
    rhs[1:-1] = 6.0 * (y[2:] - 2.0 * y[1:-1] + y[:-2]) / h**2
    rhs[0] = 6.0 * (y[1] - y[0]) / h**2  # slope 0 at the start
    rhs[-1] = -6.0 * (y[-1] - y[-2]) / h**2  # and at the end
    c = np.empty(n)
    d = np.empty_like(y)
    c[0] = 1.0 / diag[0]
    d[0] = rhs[0] / diag[0]
    for i in range(1, n):
        m = diag[i] - c[i - 1]
        c[i] = 1.0 / m
        d[i] = (rhs[i] - d[i - 1]) / m
    out = np.empty_like(y)
    out[-1] = d[-1]
    for i in range(n - 2, -1, -1):
        out[i] = d[i] - c[i] * out[i + 1]
    return out


def spline_joint(points: ArrayLike, sample_time: float, params: ItbotParams,
                 name: str = "replay") -> Trajectory:
    """A joint-space path through waypoints (N, 2) rad taken every `sample_time` s (a taught motion),
    as the clamped cubic spline through them sampled every RT period: continuous position, velocity
    and acceleration, at rest at both ends."""
    q = np.asarray(points, dtype=np.float64)
    if q.ndim != 2 or q.shape[0] < 2 or q.shape[1] != 2 or not np.all(np.isfinite(q)):
        raise TrajectoryError(f"{name}: waypoints must be finite joint angles of shape (N >= 2, 2), "
                              f"got {q.shape}")
    h = float(sample_time)
    t, T = _grid((q.shape[0] - 1) * h, params, name, moving=True)
    m = _clamped_spline_moments(q, h)
    k = np.minimum((t / h).astype(int), q.shape[0] - 2)
    u = (t - k * h)[:, None]
    w = h - u
    a, b, ma, mb = q[k], q[k + 1], m[k], m[k + 1]
    pos = (ma * w**3 + mb * u**3) / (6.0 * h) + (a / h - ma * h / 6.0) * w + (b / h - mb * h / 6.0) * u
    vel = (-ma * w**2 + mb * u**2) / (2.0 * h) - (a / h - ma * h / 6.0) + (b / h - mb * h / 6.0)
    acc = (ma * w + mb * u) / h
    vel[0] = vel[-1] = 0.0  # clamped: exactly at rest at both ends (the formula gives round-off)
    return _single(name, JOINT, t, pos, vel, acc)


def paper_sinusoid(duration: float, params: ItbotParams) -> Trajectory:
    """The paper's simulation reference theta_d(t) = [0.2 + 2 sin t, 0.1 + 2 cos t] rad.

    Joint 1 sweeps -1.8..2.2 rad (-103..126 deg), beyond its +-85 deg range, so the trajectory is
    marked limits_lifted: it is for simulation (paper scenarios S1-S3) only.
    """
    t, _ = _grid(duration, params, "paper-sinusoid", moving=False)
    s, c = np.sin(t), np.cos(t)
    q = np.column_stack([0.2 + 2.0 * s, 0.1 + 2.0 * c])
    dq = np.column_stack([2.0 * c, -2.0 * s])
    ddq = np.column_stack([-2.0 * s, -2.0 * c])
    note = ("joint 1 spans 0.2 +- 2 rad (-103..126 deg), outside its +-85 deg range: joint limits are "
            "lifted, simulation only (paper section 5)")
    return _single("paper-sinusoid", JOINT, t, q, dq, ddq, limits_lifted=True, note=note)


def concatenate(segments: Sequence[Trajectory], params: ItbotParams, name: str) -> Trajectory:
    """Join segments end to start: each must begin at the position and velocity where the previous
    one ends (the shared sample is kept once). Cartesian columns are filled in by FK for joint-space
    segments when any segment has them. Limits are lifted if they are lifted on any segment."""
    if not segments:
        raise TrajectoryError(f"{name}: nothing to concatenate")
    for a, b in zip(segments, segments[1:], strict=False):
        for what, end, start in (("position", a.q[-1], b.q[0]), ("velocity", a.dq[-1], b.dq[0])):
            j = int(np.argmax(np.abs(end - start)))
            if not abs(end[j] - start[j]) <= JOIN_TOL:
                raise TrajectoryError(
                    f"{name}: '{b.name}' starts with joint {j + 1} {what} {start[j]:.6f} but '{a.name}' "
                    f"ends at {end[j]:.6f} (t = {a.duration:.3f} s of '{a.name}')")
    total = 1 + sum(len(s) - 1 for s in segments)
    if (total - 1) * params.timing.rt_dt > MAX_DURATION + LIMIT_TOL:
        raise TrajectoryError(f"{name}: total duration {(total - 1) * params.timing.rt_dt:.3f} s exceeds "
                              f"{MAX_DURATION} s")
    parts = [(s, slice(0 if i == 0 else 1, None)) for i, s in enumerate(segments)]
    q = np.concatenate([s.q[sl] for s, sl in parts])
    dq = np.concatenate([s.dq[sl] for s, sl in parts])
    ddq = np.concatenate([s.ddq[sl] for s, sl in parts])
    xy = dxy = None
    if any(s.xy is not None for s in segments):
        own = [(s.xy, s.dxy) if s.xy is not None else _cartesian_of(s.q, s.dq, params)[:2]
               for s in segments]
        xy = np.concatenate([c[0][sl] for c, (_, sl) in zip(own, parts, strict=True)])
        dxy = np.concatenate([c[1][sl] for c, (_, sl) in zip(own, parts, strict=True)])
    phases, offset = [], 0
    for s in segments:
        phases += [replace(ph, start=ph.start + offset, stop=ph.stop + offset) for ph in s.phases]
        offset += len(s) - 1
    notes = "; ".join(dict.fromkeys(s.note for s in segments if s.note))
    return Trajectory(np.arange(total) * params.timing.rt_dt, q, dq, ddq, name, tuple(phases), xy, dxy,
                      any(s.limits_lifted for s in segments), notes)


# ---------------------------------------------------------------- validation


def _deg(v: float) -> str:
    return f"{math.degrees(v):+.3f} deg ({v:+.4f} rad)"


def _check_finite(traj: Trajectory, names: Sequence[str]) -> None:
    for name in names:
        arr = getattr(traj, name)
        if arr is None or np.all(np.isfinite(arr)):
            continue
        k, *rest = np.argwhere(~np.isfinite(arr))[0]
        axis = "" if not rest else (f" axis {'xy'[rest[0]]}" if name in ("xy", "dxy") else
                                    f" joint {rest[0] + 1}")
        when = f"sample {k}" if name == "t" else f"t = {traj.t[k]:.3f} s"
        raise TrajectoryError(f"{traj.name}: non-finite {name}{axis} at {when}: {arr[tuple([k, *rest])]}")


def _allowed_excess(traj: Trajectory, excess: np.ndarray) -> np.ndarray:
    """Per sample, how far beyond the limit it may be: 0, except in inward phases, which may be as far
    out as they start (never further)."""
    allowed = np.zeros_like(excess)
    for ph in traj.phases:
        if ph.inward:
            allowed[ph.start:ph.stop] = max(0.0, float(excess[ph.start]))
    return allowed


def _check_bound(traj: Trajectory, values: np.ndarray, lo: float, hi: float, what: str, limit: str,
                 show: Callable[[float], str]) -> None:
    """Raise if values leaves [lo, hi] (an inward phase: goes further out than it starts), naming the
    worst sample and when the excursion began."""
    excess = np.maximum(values - hi, lo - values)
    allowed = _allowed_excess(traj, excess)
    bad = np.flatnonzero(excess - allowed > LIMIT_TOL)
    if not bad.size:
        return
    k = int(bad[np.argmax(excess[bad])])
    v = float(values[k])
    side, lim = ("upper", hi) if v > hi else ("lower", lo)
    if allowed[k] > 0.0:
        start = float(values[next(ph.start for ph in traj.phases if ph.start <= k < ph.stop)])
        raise TrajectoryError(f"{traj.name}: {what} {show(v)} at t = {traj.t[k]:.3f} s goes further beyond "
                              f"its {side} {limit} {show(lim)} than where the move starts ({show(start)}); "
                              "a move from outside the range may only come back towards it")
    raise TrajectoryError(f"{traj.name}: {what} {show(v)} at t = {traj.t[k]:.3f} s exceeds its "
                          f"{side} {limit} {show(lim)} (first beyond it at t = {traj.t[bad[0]]:.3f} s)")


def _check_limits(traj: Trajectory, params: ItbotParams, xy: np.ndarray | None = None) -> None:
    """Joint positions and speeds within the parameters' limits, the handle inside the workspace box
    (inward phases: no further out than they start)."""
    r = params.robot
    if xy is None:
        xy = _cartesian_of(traj.q, traj.dq, params)[0]
    for j, (lo, hi, vmax) in enumerate(((r.q1_min, r.q1_max, r.dq1_max), (r.q2_min, r.q2_max, r.dq2_max))):
        _check_bound(traj, traj.q[:, j], lo, hi, f"joint {j + 1} position", "limit", _deg)
        _check_bound(traj, traj.dq[:, j], -vmax, vmax, f"joint {j + 1} velocity", "limit",
                     lambda v: f"{v:+.4f} rad/s")
    for i, (axis, lo, hi) in enumerate((("x", r.ws_x_min, r.ws_x_max), ("y", r.ws_y_min, r.ws_y_max))):
        _check_bound(traj, xy[:, i], lo, hi, f"end-effector {axis}", "workspace limit",
                     lambda v: f"{v:+.4f} m")


def approach_path(q_from: ArrayLike, q_to: ArrayLike, params: ItbotParams, dq_to: ArrayLike = (0.0, 0.0),
                  ddq_to: ArrayLike = (0.0, 0.0), name: str = APPROACH,
                  speed: float = APPROACH_SPEED) -> Trajectory:
    """The approach from q_from to (q_to, dq_to, ddq_to) that stays inside the limits and the
    workspace (inward: no further out than it starts): the direct joint-space move, or, where that
    would leave them (a straight joint path can sweep the handle below the floor), one joint after
    the other (joint 2 first, then joint 1, or the reverse). Raises the direct move's TrajectoryError
    when none fits."""
    a, b = _pair(q_from, f"{name}: q_from"), _pair(q_to, f"{name}: q_to")
    direct = approach(a, b, params, dq_to, ddq_to, name, speed)
    try:
        _check_limits(direct, params)
        return direct
    except TrajectoryError as exc:
        first_error = exc
    for j in (1, 0):  # the joint that moves first
        corner = a.copy()
        corner[j] = b[j]
        legs = [approach(a, corner, params, name=name, speed=speed),
                approach(corner, b, params, dq_to, ddq_to, name, speed)]
        path = inward(concatenate(legs, params, name))
        try:
            _check_limits(path, params)
            return path
        except TrajectoryError:
            continue
    if a[1] * b[1] < 0.0:
        raise TrajectoryError(
            f"{first_error}: the arm is on the other elbow branch (joint 2 {_deg(a[1])}, the target "
            f"{_deg(b[1])}), and every way across passes the folded arm, outside the workspace; use a "
            "target on the arm's branch (tasks: -p elbow=-1)")
    raise TrajectoryError(f"{first_error} (joint by joint it leaves them too)")


def validate(traj: Trajectory, params: ItbotParams, q_start: ArrayLike | None = None,
             start_tol: float = START_TOL) -> None:
    """Raise TrajectoryError if `traj` must not run on the robot described by `params`.

    Always: finite numbers everywhere, the RT time grid, and (with q_start) a first sample within
    start_tol rad of the robot. Unless traj.limits_lifted: joint position and velocity limits, the
    workspace box on the handle (FK of q), |det J| >= SINGULARITY_RATIO * l1 * l2 on Cartesian phases,
    and rest (|dq| <= REST_TOL) at both ends. Inward phases (the approach, recovery moves) may start
    outside the position limits and the workspace, and may not go further out than they start.
    """
    r, dt = params.robot, params.timing.rt_dt
    _check_finite(traj, ("t", "q"))
    steps = np.diff(traj.t)
    if traj.t[0] != 0.0 or np.any(np.abs(steps - dt) > 1e-9 * max(1.0, traj.duration)):
        raise TrajectoryError(f"{traj.name}: samples must be at t = k * {dt} s from t = 0")
    xy, _, det = _cartesian_of(traj.q, traj.dq, params)
    if not traj.limits_lifted:
        det_min = SINGULARITY_RATIO * r.l1 * r.l2
        for ph in traj.phases:
            if ph.space != CARTESIAN:
                continue
            bad = np.flatnonzero(np.abs(det[ph.start:ph.stop]) < det_min)
            if bad.size:
                k = ph.start + bad[0]
                raise TrajectoryError(
                    f"{traj.name}: near-singular arm at t = {traj.t[k]:.3f} s in '{ph.name}': |det J| = "
                    f"{abs(det[k]):.5f} m^2 < {det_min:.5f} m^2 (joint 2 at {_deg(traj.q[k, 1])}, "
                    "the arm is almost folded or stretched)")
    _check_finite(traj, ("dq", "ddq", "xy", "dxy"))
    if q_start is not None:
        q0 = _pair(q_start, "q_start")
        j = int(np.argmax(np.abs(traj.q[0] - q0)))
        if abs(traj.q[0, j] - q0[j]) > start_tol:
            raise TrajectoryError(
                f"{traj.name}: starts with joint {j + 1} at {_deg(traj.q[0, j])} at t = 0.000 s but the "
                f"robot is at {_deg(q0[j])} (tolerance {start_tol} rad)")
    if traj.limits_lifted:
        return
    _check_limits(traj, params, xy)
    for k, when in ((0, "start"), (len(traj) - 1, "end")):
        j = int(np.argmax(np.abs(traj.dq[k])))
        if abs(traj.dq[k, j]) > REST_TOL:
            raise TrajectoryError(f"{traj.name}: joint {j + 1} velocity {traj.dq[k, j]:+.4f} rad/s at "
                                  f"t = {traj.t[k]:.3f} s: a trajectory must {when} at rest")
