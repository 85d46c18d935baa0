"""The smooth stop: a free-end quartic per joint from the current (p, v, a) to rest.

Planned by the cycle when a task is stopped or ends, when enable finds the arm moving, and when a
fault of `hold_faults` / `category1_faults` is answered by a controlled stop; the coefficients live
in the daemon state (`D_STOP_C`, `D_STOP_N`, `D_STOP_K`, rt_core.state) and `stop_sample` reads them
once per STOPPING cycle. docs/STATE_MACHINE.md "Smooth stop" gives the rule.
"""

from __future__ import annotations

import math

import numpy as np

from model.jit import njit
from rt_core.safety import L_DECEL, L_DT, L_STOP_MIN
from rt_core.state import D_STOP_C, D_STOP_K, D_STOP_N


@njit
def _peak_accel(a0: float, c3: float, c4: float, T: float) -> float:
    """max |a(t)| on [0, T] of a(t) = a0 + 6 c3 t + 12 c4 t^2 (a(T) = 0 by construction)."""
    peak = abs(a0)
    if c4 != 0.0:
        ts = -c3 / (4.0 * c4)
        if 0.0 < ts < T:
            peak = max(peak, abs(a0 + 6.0 * c3 * ts + 12.0 * c4 * ts * ts))
    return peak


@njit
def _quartic(p0: float, v0: float, a0: float, T: float) -> tuple[float, float, float, float, float]:
    """Coefficients of the minimum-jerk stop with a free end: p, v, a given at 0, v = a = 0 at T.

    Minimising the integrated squared jerk with the end position free gives p^(5)(T) = 0, i.e. a
    quartic: c0 = p0, c1 = v0, c2 = a0/2, c3 = -(2 a0/(3T) + v0/T^2), c4 = (v0 + a0 T/2)/(2 T^3).
    From rest at a0 = 0 it travels v0 T/2 with peak deceleration 1.5 |v0| / T.
    """
    return (p0, v0, 0.5 * a0, -(2.0 * a0 / (3.0 * T) + v0 / (T * T)), (v0 + 0.5 * a0 * T) / (2.0 * T ** 3))


@njit
def plan_stop(D: np.ndarray, L: np.ndarray, p1: float, v1: float, a1: float, p2: float, v2: float,
              a2: float) -> None:
    """Plan a smooth stop of both joints from (p, v, a) to rest, one duration for both (the path keeps
    its shape): the shortest whole number of periods, at least stop_min_time, whose peak deceleration
    stays within stop_deceleration (or within the starting |a| if that is larger already)."""
    dt = L[L_DT]
    decel = L[L_DECEL]
    T = max(L[L_STOP_MIN], 1.5 * max(abs(v1), abs(v2)) / decel, dt)
    n = 1
    for _ in range(200):
        n = max(1, int(math.ceil(T / dt - 1e-9)))
        Tn = n * dt
        c1 = _quartic(p1, v1, a1, Tn)
        c2 = _quartic(p2, v2, a2, Tn)
        ok1 = _peak_accel(a1, c1[3], c1[4], Tn) <= max(decel, abs(a1)) * (1.0 + 1e-9)
        ok2 = _peak_accel(a2, c2[3], c2[4], Tn) <= max(decel, abs(a2)) * (1.0 + 1e-9)
        if ok1 and ok2:
            break
        T = Tn * 1.1
    Tn = n * dt
    for j in range(2):
        c = _quartic(p1, v1, a1, Tn) if j == 0 else _quartic(p2, v2, a2, Tn)
        for i in range(5):
            D[D_STOP_C + 5 * j + i] = c[i]
    D[D_STOP_N] = n
    D[D_STOP_K] = 1


@njit
def stop_sample(D: np.ndarray, j: int, t: float) -> tuple[float, float, float]:
    """Position, velocity and acceleration of joint j's planned stop at time t from its start."""
    o = D_STOP_C + 5 * j
    c0, c1, c2, c3, c4 = D[o], D[o + 1], D[o + 2], D[o + 3], D[o + 4]
    p = c0 + t * (c1 + t * (c2 + t * (c3 + t * c4)))
    v = c1 + t * (2.0 * c2 + t * (3.0 * c3 + t * 4.0 * c4))
    a = 2.0 * c2 + t * (6.0 * c3 + t * 12.0 * c4)
    return p, v, a
