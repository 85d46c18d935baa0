"""Compiled per-period kernels of the FPGA tier: full actuator emulation and the "ideal" plant.

One call advances one RT period (`substeps` x `fpga_dt`) in place, with no allocation, so the
offline simulator can run controller and plant in one compiled loop and the plant processes can
call it once per tick. The equations and model choices are in docs/FPGA.md.
"""

from __future__ import annotations

import math

import numpy as np

from fpga_sim.drive import (
    D_AD1,
    D_AVG1,
    D_BV1,
    D_DIR1,
    D_DT,
    D_ETA1,
    D_FC1,
    D_ICONT1,
    D_INVR1,
    D_IPEAK1,
    D_KE1,
    D_KI1,
    D_KP1,
    D_KT1,
    D_N1,
    D_NOISE,
    D_NSUB,
    D_RES1,
    D_TPEAK,
    D_VBUS,
    D_VEPS,
    M_COUNT1,
    M_DQ1,
    M_FOLD1,
    M_FX,
    M_FY,
    M_I1,
    M_ISAT1,
    M_Q1,
    M_SIZE,
    M_T,
    M_V1,
    M_VSAT1,
    X_DQ1,
    X_DQ2,
    X_DT,
    X_FOLD1,
    X_I1,
    X_NSTEP,
    X_PK1,
    X_Q1,
    X_Q2,
    X_S1,
)
from rt_core.jit import njit
from rt_core.model import forward_dynamics_k, jacobian_k


@njit
def seed_noise(seed: int) -> None:
    """Seed the compiled RNG behind the measured-current noise (Numba's, not NumPy's)."""
    np.random.seed(seed)


@njit
def _amplifier_k(D: np.ndarray, X: np.ndarray, k: int, i_ref: float, i_noise: float, kpt: float, kih: float,
                 back_emf: float, vbus: float, tpeak: float) -> tuple[float, float, bool, bool]:
    """One substep of joint k's current loop and R-L electrics; updates X in place.

    Returns (mean motor current over the substep, applied voltage, setpoint clamped, voltage
    saturated). The mean, not the end value, is what makes the torque impulse exact under ZOH.
    """
    icont = D[D_ICONT1 + k]
    fold = X[X_FOLD1 + k] != 0.0
    lim = icont if fold else D[D_IPEAK1 + k]
    i_sp = min(max(i_ref, -lim), lim)
    # Peak-current timer: +1 per substep above the continuous limit, -1 per substep at or below it;
    # fold back once the budget is spent, release only when it has fully recovered (no chatter).
    pk = X[X_PK1 + k]
    if abs(i_sp) > icont:
        pk += 1.0
        if pk >= tpeak:
            X[X_FOLD1 + k] = 1.0
    elif pk > 0.0:
        pk -= 1.0
        if pk == 0.0:
            X[X_FOLD1 + k] = 0.0
    X[X_PK1 + k] = pk
    i = X[X_I1 + k]
    # PI on the sampled error; conditional integration (anti-windup): the integrator holds while the
    # output is saturated in the direction the error pushes, and never leaves +-VBUS.
    e = i_sp - (i + i_noise)
    s = X[X_S1 + k]
    u = kpt * e + s
    v = min(max(u, -vbus), vbus)
    if not ((u > vbus and e > 0.0) or (u < -vbus and e < 0.0)):
        X[X_S1 + k] = min(max(s + kih * e, -vbus), vbus)
    # L di/dt = v - R i - ke omega, exact for v and omega held over the substep.
    i_inf = (v - back_emf) * D[D_INVR1 + k]
    X[X_I1 + k] = i_inf + (i - i_inf) * D[D_AD1 + k]
    return i_inf + (i - i_inf) * D[D_AVG1 + k], v, i_sp != i_ref, u != v


@njit
def step_period(D: np.ndarray, P: np.ndarray, X: np.ndarray, i_ref: np.ndarray, tau_dist: np.ndarray,
                f_ext: np.ndarray, meas: np.ndarray) -> None:
    """Advance the full emulation one RT period: per substep current loop, electrics, gearbox,
    friction and rigid body (semi-implicit Euler); then write hall counts and sensors to meas."""
    nsub = int(D[D_NSUB])
    if tau_dist.shape[0] != nsub or tau_dist.shape[1] != 2 or meas.shape[0] != M_SIZE:
        raise ValueError("tau_dist must be (substeps, 2) and meas (M_SIZE,)")
    h = D[D_DT]
    vbus = D[D_VBUS]
    noise = D[D_NOISE]
    tpeak = D[D_TPEAK]
    veps2 = D[D_VEPS] * D[D_VEPS]
    fx = f_ext[0]
    fy = f_ext[1]
    pushed = fx != 0.0 or fy != 0.0
    ir1 = i_ref[0]
    ir2 = i_ref[1]
    # Per-joint constants folded once per period.
    kpt1 = D[D_KP1]
    kpt2 = D[D_KP1 + 1]
    kih1 = D[D_KI1] * h
    kih2 = D[D_KI1 + 1] * h
    emf1 = D[D_KE1] * D[D_N1] * D[D_DIR1]  # back-EMF volts per joint rad/s
    emf2 = D[D_KE1 + 1] * D[D_N1 + 1] * D[D_DIR1 + 1]
    tpa1 = D[D_DIR1] * D[D_ETA1] * D[D_N1] * D[D_KT1]  # joint N m per motor ampere
    tpa2 = D[D_DIR1 + 1] * D[D_ETA1 + 1] * D[D_N1 + 1] * D[D_KT1 + 1]
    bv1 = D[D_BV1]
    bv2 = D[D_BV1 + 1]
    fc1 = D[D_FC1]
    fc2 = D[D_FC1 + 1]
    q1 = X[X_Q1]
    q2 = X[X_Q2]
    dq1 = X[X_DQ1]
    dq2 = X[X_DQ2]
    v1 = v2 = 0.0
    vsat1 = vsat2 = isat1 = isat2 = False
    for n in range(nsub):
        # Drawn here, not inside _amplifier_k: an RNG call there keeps it from inlining (3x slower).
        z1 = noise * np.random.standard_normal() if noise > 0.0 else 0.0
        z2 = noise * np.random.standard_normal() if noise > 0.0 else 0.0
        im1, v1, c1, s1 = _amplifier_k(D, X, 0, ir1, z1, kpt1, kih1, emf1 * dq1, vbus, tpeak)
        im2, v2, c2, s2 = _amplifier_k(D, X, 1, ir2, z2, kpt2, kih2, emf2 * dq2, vbus, tpeak)
        isat1 |= c1
        isat2 |= c2
        vsat1 |= s1
        vsat2 |= s2
        tau1 = tpa1 * im1 - bv1 * dq1 - fc1 * dq1 / math.sqrt(dq1 * dq1 + veps2) + tau_dist[n, 0]
        tau2 = tpa2 * im2 - bv2 * dq2 - fc2 * dq2 / math.sqrt(dq2 * dq2 + veps2) + tau_dist[n, 1]
        if pushed:  # J(q)^T f costs four more trig calls: skip it when nobody touches the handle
            j11, j12, j21, j22 = jacobian_k(P, q1, q2)
            tau1 += j11 * fx + j21 * fy
            tau2 += j12 * fx + j22 * fy
        ddq1, ddq2 = forward_dynamics_k(P, q1, q2, dq1, dq2, tau1, tau2)
        dq1 += h * ddq1
        dq2 += h * ddq2
        q1 += h * dq1
        q2 += h * dq2
    X[X_Q1] = q1
    X[X_Q2] = q2
    X[X_DQ1] = dq1
    X[X_DQ2] = dq2
    X[X_NSTEP] += nsub
    meas[M_COUNT1] = math.floor(D[D_DIR1] * q1 / D[D_RES1])
    meas[M_COUNT1 + 1] = math.floor(D[D_DIR1 + 1] * q2 / D[D_RES1 + 1])
    for k in range(2):
        i = X[X_I1 + k]
        meas[M_I1 + k] = i + noise * np.random.standard_normal() if noise > 0.0 else i
        meas[M_FOLD1 + k] = X[X_FOLD1 + k]
    meas[M_V1] = v1
    meas[M_V1 + 1] = v2
    meas[M_VSAT1] = vsat1
    meas[M_VSAT1 + 1] = vsat2
    meas[M_ISAT1] = isat1
    meas[M_ISAT1 + 1] = isat2
    meas[M_FX] = fx
    meas[M_FY] = fy
    meas[M_Q1] = q1
    meas[M_Q1 + 1] = q2
    meas[M_DQ1] = dq1
    meas[M_DQ1 + 1] = dq2
    meas[M_T] = X[X_NSTEP] * h


@njit
def _ideal_accel_k(P: np.ndarray, q1: float, q2: float, dq1: float, dq2: float, t1: float, t2: float,
                   fx: float, fy: float, pushed: bool) -> tuple[float, float]:
    """Joint accelerations under joint torques (t1, t2) plus J(q)^T f (skipped when f = 0)."""
    if pushed:
        j11, j12, j21, j22 = jacobian_k(P, q1, q2)
        t1 += j11 * fx + j21 * fy
        t2 += j12 * fx + j22 * fy
    return forward_dynamics_k(P, q1, q2, dq1, dq2, t1, t2)


@njit
def ideal_step_period(P: np.ndarray, X: np.ndarray, tau: np.ndarray, tau_dist: np.ndarray,
                      f_ext: np.ndarray, meas: np.ndarray) -> None:
    """Advance the ideal plant one RT period: joint torque applied directly, classical RK4 per
    substep with the torque held (ZOH), exact q and dq in meas; no motor, friction or counts."""
    nsub = tau_dist.shape[0]
    if tau_dist.shape[1] != 2 or meas.shape[0] != M_SIZE:
        raise ValueError("tau_dist must be (substeps, 2) and meas (M_SIZE,)")
    h = X[X_DT]
    fx = f_ext[0]
    fy = f_ext[1]
    pushed = fx != 0.0 or fy != 0.0
    q1 = X[X_Q1]
    q2 = X[X_Q2]
    dq1 = X[X_DQ1]
    dq2 = X[X_DQ2]
    for n in range(nsub):
        t1 = tau[0] + tau_dist[n, 0]
        t2 = tau[1] + tau_dist[n, 1]
        a1, a2 = _ideal_accel_k(P, q1, q2, dq1, dq2, t1, t2, fx, fy, pushed)
        b1, b2 = _ideal_accel_k(P, q1 + 0.5 * h * dq1, q2 + 0.5 * h * dq2,
                                dq1 + 0.5 * h * a1, dq2 + 0.5 * h * a2, t1, t2, fx, fy, pushed)
        vb1 = dq1 + 0.5 * h * a1
        vb2 = dq2 + 0.5 * h * a2
        c1, c2 = _ideal_accel_k(P, q1 + 0.5 * h * vb1, q2 + 0.5 * h * vb2,
                                dq1 + 0.5 * h * b1, dq2 + 0.5 * h * b2, t1, t2, fx, fy, pushed)
        vc1 = dq1 + 0.5 * h * b1
        vc2 = dq2 + 0.5 * h * b2
        d1, d2 = _ideal_accel_k(P, q1 + h * vc1, q2 + h * vc2, dq1 + h * c1, dq2 + h * c2, t1, t2, fx, fy, pushed)
        vd1 = dq1 + h * c1
        vd2 = dq2 + h * c2
        q1 += h / 6.0 * (dq1 + 2.0 * vb1 + 2.0 * vc1 + vd1)
        q2 += h / 6.0 * (dq2 + 2.0 * vb2 + 2.0 * vc2 + vd2)
        dq1 += h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        dq2 += h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    X[X_Q1] = q1
    X[X_Q2] = q2
    X[X_DQ1] = dq1
    X[X_DQ2] = dq2
    X[X_NSTEP] += nsub
    meas[:] = 0.0
    meas[M_FX] = fx
    meas[M_FY] = fy
    meas[M_Q1] = q1
    meas[M_Q1 + 1] = q2
    meas[M_DQ1] = dq1
    meas[M_DQ1 + 1] = dq2
    meas[M_T] = X[X_NSTEP] * h
