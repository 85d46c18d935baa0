"""Teach and replay: record a motion guided by hand in free-drive, and turn it into a task spec that
the daemon's `replay` task runs (`itbot hmi teach FILE`, then `itbot hmi run --spec FILE`).

The recording is the measured joint angle `q` of every telemetry sample (1 kHz) while the mode is
FREE_DRIVE: on the hall-count plants the centre of the count's bin, so the arm was within half a
count of it at that sample's time. Fed back as it is, that staircase is a reference of 1.31 mrad
steps, and a mean of it (the estimate, a boxcar) is off the real motion by up to a count wherever the
arm is slow. So the recording is *conditioned* (`condition`): the smoothing spline of the samples
(cubic, knots every `sample_time` s, at rest at both ends) that stays inside every sample's bin,
i.e. within half the measurement's resolution of each sample (the stated tolerance); where the arm
crosses a count edge between two samples, the curve crosses it there too, so where the arm moves it
follows the edges, not the bin centres. Its knot values are the spec's waypoints, and the `replay`
task's clamped cubic spline through them (`rt_core.trajectory.spline_joint`) is this same curve:
the reference's velocity and acceleration are the fit's own derivatives, not differences of samples.
Samples lost on the way (gaps) constrain nothing; the timing is the samples' own (their times `t`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from hmi.client import Client
from hmi.telemetry import TelemetrySubscriber
from wire.state import MODE_CODES
from wire.taskspec import MAX_POINTS

FREE_DRIVE = MODE_CODES["FREE_DRIVE"]
DEFAULT_SAMPLE_TIME = 0.02  # s between waypoints: 60 s of teaching fit one request (MAX_POINTS)


class TeachError(RuntimeError):
    """Teaching could not record a usable motion; the message says why."""


# ---------------------------------------------------------------- conditioning: the bounded-error fit

_PIN = 1e6
"""Weight of the rest conditions at both ends (per tolerance squared; the jerk and each sample's pull
towards its bin centre weigh 1): the end slopes are zero within ~1e-6 of a tolerance per step."""
_RHO = 10.0
"""ADMM penalty on the distance between the curve and its values clipped into the bins (per
tolerance squared): large enough to close that distance in tens of passes, small enough for the
curve to stay smooth between them."""
_RELAX = 1.6
"""ADMM over-relaxation (the usual 1.5-1.8): about half the passes of the plain method here."""
_STOP = 1e-3
"""ADMM ends when the curve is within this (in tolerances) of its clipped values and those moved
less than this over the last pass (primal and dual residuals)."""
_MAX_PASSES = 3000
"""ADMM passes at most; a taught motion takes 50 to 400 (under 2 s for 60 s of teaching)."""
REST_SPEED = 0.03
"""A taught motion must start and end at rest: its speed over the first and the last REST_WINDOW
below this (rad/s, assumption: the replay stops it within the last waypoint step, about 1.5 rad/s^2
from 0.03 rad/s, like the guided motion's own accelerations; a recording cut mid-motion gave 43)."""
REST_WINDOW = 0.1
"""Seconds at each end of a recording over which its speed is measured (two counts in 0.1 s is
0.026 rad/s: the counts resolve REST_SPEED)."""
MIN_TOLERANCE = 0.05e-3
"""The narrowest default tolerance (rad, assumption): a measurement finer than 0.1 mrad (an encoder, a
filtered position) is kept to within 0.05 mrad, so the path does not follow its last digits."""


@dataclass(frozen=True)
class Conditioned:
    """A taught motion as a trajectory: the knot values `points` (M, 2) rad every `sample_time` s of a
    cubic spline at rest at both ends, the per-joint `tolerance` (rad) it keeps to the samples, the
    largest distance (rad) it is outside it at a sample (where the motion has more in it than a
    spline with that knot spacing can follow; 0 when every sample is inside); and, for a figure, the
    samples it was fitted to, t (N,) s and `measured` (N, 2) rad, with the curve at their times
    `path` (N, 2) rad."""

    points: list[list[float]]
    sample_time: float
    tolerance: tuple[float, float]
    outside: float
    t: np.ndarray
    measured: np.ndarray
    path: np.ndarray


def _quantum(q: np.ndarray) -> float:
    """The measurement's resolution (rad): the smallest step between two successive samples (one hall
    count), 0 when the joint never moved."""
    steps = np.abs(np.diff(q))
    steps = steps[steps > 1e-12]
    return float(steps.min()) if steps.size else 0.0


def _band_add(band: np.ndarray, rhs: np.ndarray, first: np.ndarray, rows: np.ndarray, weight: np.ndarray,
              target: np.ndarray) -> None:
    """H += sum weight r r^T and g += sum weight r target, for rows r of 4 consecutive coefficients
    starting at `first`; H in lower band storage band[d, j] = H[j + d, j]."""
    for a in range(4):
        np.add.at(rhs, first + a, weight * rows[:, a] * target)
        for b in range(a + 1):
            np.add.at(band[a - b], first + b, weight * rows[:, a] * rows[:, b])


def _cholesky_banded(band: np.ndarray) -> list[list[float]]:
    """The band Cholesky factor low[d][j] = L[j + d, j] of the symmetric positive definite H of
    bandwidth 3 in lower band storage (numpy has no banded solver; scipy is not a dependency)."""
    n = band.shape[1]
    h = [list(map(float, band[d])) for d in range(4)]
    low = [[0.0] * n for _ in range(4)]
    for j in range(n):
        s = h[0][j] - sum(low[j - k][k] ** 2 for k in range(max(0, j - 3), j))
        if not s > 0.0:
            raise TeachError("the taught motion cannot be conditioned (a singular fit)")
        low[0][j] = math.sqrt(s)
        for i in range(j + 1, min(j + 4, n)):
            s = h[i - j][j] - sum(low[i - k][k] * low[j - k][k] for k in range(max(0, i - 3), j))
            low[i - j][j] = s / low[0][j]
    return low


def _solve_factored(low: list[list[float]], rhs: np.ndarray) -> np.ndarray:
    """x with L L^T x = rhs, L from `_cholesky_banded` (the loops written out for the bandwidth of 3,
    with 3 zeros of padding: this is where conditioning spends its time)."""
    d0, d1, d2, d3 = low
    n = len(d0)
    b = rhs.tolist()
    l1, l2, l3 = [0.0] * 3 + d1, [0.0] * 3 + d2, [0.0] * 3 + d3
    y = [0.0] * 3
    for i in range(n):
        y.append((b[i] - l1[i + 2] * y[i + 2] - l2[i + 1] * y[i + 1] - l3[i] * y[i]) / d0[i])
    y = y[3:]
    x = [0.0] * (n + 3)
    for i in range(n - 1, -1, -1):
        x[i] = (y[i] - d1[i] * x[i + 1] - d2[i] * x[i + 2] - d3[i] * x[i + 3]) / d0[i]
    return np.array(x[:n])


def _fit_joint(first: np.ndarray, rows: np.ndarray, m: np.ndarray, tol: float, n: int) -> np.ndarray:
    """B-spline coefficients (n,) rad of one joint's curve: the smoothing spline of the samples m (its
    jerk against its distance to each sample, both per tolerance), at rest at both ends, kept within
    `tol` of every sample. The bounds by ADMM (the alternating direction method of multipliers): the
    curve, its values at the samples clipped into their bins, and the running sum of the difference,
    until the curve is inside every bin within 0.1 % of the tolerance. `first`, `rows`: per sample,
    the first of its 4 coefficients and their weights."""
    band = np.zeros((4, n))
    rhs = np.zeros(n)
    segs = np.arange(n - 3)  # the jerk of segment i: -c[i] + 3 c[i + 1] - 3 c[i + 2] + c[i + 3]
    _band_add(band, rhs, segs, np.tile([-1.0, 3.0, -3.0, 1.0], (segs.size, 1)), np.ones(segs.size),
              np.zeros(segs.size))
    ends = np.array([0, n - 4])  # the slope at the first and at the last knot: zero
    _band_add(band, rhs, ends, np.array([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]]), np.full(2, _PIN),
              np.zeros(2))
    m = m / tol
    _band_add(band, rhs, first, rows, np.full(m.size, 1.0 + _RHO), m)  # the pull and the ADMM term
    low = _cholesky_banded(band)
    cols = first[:, None] + np.arange(4)
    z, w = m.copy(), np.zeros(m.size)
    for _ in range(_MAX_PASSES):
        pull = _RHO * (z - w - m)  # rhs holds the pull towards m at 1 + rho
        g = rhs + sum(np.bincount(first + k, pull * rows[:, k], n) for k in range(4))
        c = _solve_factored(low, g)
        at = np.einsum("ka,ka->k", rows, c[cols])
        relaxed = _RELAX * at + (1.0 - _RELAX) * z
        z_before, z = z, np.clip(relaxed + w, m - 1.0, m + 1.0)
        w += relaxed - z
        if np.max(np.abs(at - z)) <= _STOP and _RHO * np.max(np.abs(z - z_before)) <= _STOP:
            break
    return c * tol


def _check_rest(t: np.ndarray, q: np.ndarray) -> None:
    """TeachError unless the recording is at rest (below REST_SPEED) over its first and its last
    REST_WINDOW s: the replay is rest to rest, and a motion cut while moving would stop in one step."""
    for when, here, there in (("ends", -1, int(np.searchsorted(t, t[-1] - REST_WINDOW))),
                              ("starts", 0, int(np.searchsorted(t, t[0] + REST_WINDOW)))):
        span = abs(float(t[here] - t[min(there, t.size - 1)]))
        if span <= 0.0:
            continue
        speed = np.abs(q[here] - q[min(there, t.size - 1)]) / span
        j = int(np.argmax(speed))
        if speed[j] > REST_SPEED:
            hint = "keep teaching until the arm is still" if when == "ends" else "start with the arm still"
            raise TeachError(f"the taught motion {when} moving (joint {j + 1} at {speed[j]:.3f} rad/s over "
                             f"{span:.2f} s, more than {REST_SPEED} rad/s); a replay runs from rest to rest: "
                             f"{hint}")


def condition(t: ArrayLike, q: ArrayLike, sample_time: float = DEFAULT_SAMPLE_TIME,
              tolerance: float | None = None) -> Conditioned:
    """The recording (t (N,) s increasing, q (N, 2) rad measured) as the smoothing spline (cubic, knots
    every `sample_time` s from t[0], at rest at both ends) within `tolerance` rad of every sample. The
    default tolerance is half the measurement's resolution per joint (its smallest step: one hall
    count), so the curve stays inside each sample's count bin and crosses each count edge between the
    two samples that saw it (at least MIN_TOLERANCE). The curve is a uniform cubic B-spline: its knot
    values are the waypoints, and the clamped interpolating spline through them is the same curve.
    Raises TeachError for a recording that is not one (too short or too long, NaN/inf, time not
    increasing, not at rest at both ends)."""
    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if t.size < 2:
        raise TeachError(f"not enough samples to teach a motion: {t.size} recorded in free-drive "
                         "(at least 2)")
    if t.ndim != 1 or q.shape != (t.size, 2):
        raise TeachError(f"not a recording: {t.size} times and {q.shape} angles (N times, N pairs)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise TeachError("the recording holds non-finite times or angles (NaN/inf)")
    if not np.all(np.diff(t) > 0.0):
        k = int(np.argmax(np.diff(t) <= 0.0))
        raise TeachError(f"the recording's time does not increase: sample {k + 1} at {t[k + 1]:.6f} s "
                         f"follows {t[k]:.6f} s")
    if not (math.isfinite(sample_time) and 0.005 <= sample_time <= 0.1):
        raise TeachError(f"sample time {sample_time} s: must be in [0.005, 0.1] s")
    h = float(sample_time)
    m_knots = int(math.floor((t[-1] - t[0]) / h + 1e-9)) + 1
    if m_knots < 2:
        raise TeachError(f"the recording is {t[-1] - t[0]:.3f} s long: at least one sample time ({h} s)")
    if m_knots > MAX_POINTS:
        raise TeachError(f"the motion took {t[-1] - t[0]:.1f} s: {m_knots} waypoints at {h} s, more than the "
                         f"{MAX_POINTS} a task takes; teach a shorter one or a longer step")
    keep = t <= t[0] + (m_knots - 1) * h + 1e-9
    _check_rest(t[keep], q[keep])
    u = (t[keep] - t[0]) / h
    seg = np.minimum(np.floor(u).astype(int), m_knots - 2)
    s = (u - seg)[:, None]
    rows = np.hstack([(1 - s) ** 3, 3 * s**3 - 6 * s**2 + 4, -3 * s**3 + 3 * s**2 + 3 * s + 1, s**3]) / 6.0
    quanta = [_quantum(q[keep, j]) for j in range(2)]
    fallback = max(quanta)  # a joint that never moved: the other's resolution (any width fits it)
    tols = tuple(float(tolerance) if tolerance is not None else max(MIN_TOLERANCE, 0.5 * (qj or fallback))
                 for qj in quanta)
    if not all(math.isfinite(v) and v > 0.0 for v in tols):
        raise TeachError(f"tolerance {tolerance} rad: must be a positive number")
    n = m_knots + 2
    knots, path = np.empty((m_knots, 2)), np.empty((int(keep.sum()), 2))
    for j in range(2):
        c = _fit_joint(seg, rows, q[keep, j], tols[j], n)
        path[:, j] = np.einsum("ka,ka->k", rows, c[seg[:, None] + np.arange(4)])
        knots[:, j] = (c[:-2] + 4.0 * c[1:-1] + c[2:]) / 6.0
    outside = float(np.max(np.abs(path - q[keep]) - np.array(tols)))
    return Conditioned(knots.tolist(), h, tols, max(0.0, outside), t[keep], q[keep], path)


def record_free_drive(client: Client, sub: TelemetrySubscriber,
                      duration: float) -> tuple[list[float], list[list[float]], int]:
    """Switch free-drive on, collect (t, q) of every sample in FREE_DRIVE for `duration` s (Ctrl-C
    ends it earlier and keeps what was recorded), switch it off (the arm holds where it is). Returns
    times, measured joint angles and the samples lost on the way."""
    client.free_drive(True)
    t: list[float] = []
    q: list[list[float]] = []
    missing0 = sub.tracker.missing
    try:
        end = time.monotonic() + duration
        while time.monotonic() < end:
            msg = sub.recv(50)
            for s in msg.samples if msg is not None else ():
                if s.get("mode") == FREE_DRIVE and isinstance(s.get("q"), list):
                    t.append(float(s["t"]))
                    q.append([float(s["q"][0]), float(s["q"][1])])
    except KeyboardInterrupt:
        pass  # the therapist ends the teaching: keep what was recorded
    finally:
        client.free_drive(False)
    return t, q, sub.tracker.missing - missing0


def task_spec(t: ArrayLike, q: ArrayLike, sample_time: float = DEFAULT_SAMPLE_TIME,
              lost: int = 0) -> dict[str, Any]:
    """The `replay` task spec of a recording (times s, measured joint angles rad), as `itbot hmi run
    --spec` reads it; "taught" says what it was made of and how closely it keeps to it."""
    return spec_of(condition(t, q, sample_time), np.shape(t)[0], lost)


def spec_of(fit: Conditioned, samples: int, lost: int = 0) -> dict[str, Any]:
    """The `replay` task spec of a conditioned recording of `samples` samples (`lost` lost)."""
    return {"task": "replay", "params": {"points": fit.points, "sample_time": fit.sample_time},
            "taught": {"duration_s": float(fit.t[-1] - fit.t[0]), "samples": int(samples),
                       "samples_lost": lost, "tolerance_rad": list(fit.tolerance),
                       "outside_tolerance_rad": fit.outside, "unit": "rad (measured joint angle q), s"}}


def read_spec(path: str | Path) -> tuple[str, dict[str, Any], dict[str, Any] | None]:
    """(task, params, therapy) from a task spec file ({"task": NAME, "params": {...}}, optionally
    "therapy": {"mode": ..., "bound": ...}, the task's therapy mode); ValueError if it is not one."""
    try:
        spec = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"cannot read the task spec {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not a task spec (JSON): {exc}") from None
    if not (isinstance(spec, dict) and isinstance(spec.get("task"), str)
            and isinstance(spec.get("params", {}), dict) and isinstance(spec.get("therapy", {}), dict)):
        raise ValueError(f'{path}: expected {{"task": NAME, "params": {{...}}, "therapy": {{"mode": ...}}}} '
                         '(therapy optional)')
    return spec["task"], spec.get("params", {}), spec.get("therapy")
