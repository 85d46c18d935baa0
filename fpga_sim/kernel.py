"""Compiled per-period kernels of the FPGA tier: full actuator emulation and the "ideal" plant.

One call advances one RT period (`substeps` x `fpga_dt`) in place, with no allocation, so the
offline simulator can run controller and plant in one compiled loop and the plant processes can
call it once per tick. The equations and model choices are in docs/FPGA.md.
"""

from __future__ import annotations

import math

import numpy as np

from fpga_sim.drive import (
    DRV_AD1,
    DRV_AVG1,
    DRV_BRAKE_ENG1,
    DRV_BRAKE_HOLD1,
    DRV_BRAKE_REL1,
    DRV_BRAKE_SLIP1,
    DRV_BV1,
    DRV_CLOCK,
    DRV_DIR1,
    DRV_DT,
    DRV_ETA1,
    DRV_FC1,
    DRV_I2T1,
    DRV_ICONT1,
    DRV_INVR1,
    DRV_IPEAK1,
    DRV_KE1,
    DRV_KI1,
    DRV_KP1,
    DRV_KT1,
    DRV_N1,
    DRV_NOISE,
    DRV_NSUB,
    DRV_RES1,
    DRV_VBUS,
    DRV_VEPS,
    M_BRAKE1,
    M_COUNT1,
    M_DQ1,
    M_EDGE_AGE1,
    M_EDGE_Q1,
    M_FOLD1,
    M_FX,
    M_FY,
    M_I1,
    M_IMEAN1,
    M_ISAT1,
    M_Q1,
    M_SIZE,
    M_T,
    M_V1,
    M_VMEAN1,
    M_VSAT1,
    X_BIN1,
    X_BRAKE1,
    X_BRAKE_CMD,
    X_BRAKE_LATCH,
    X_BRAKE_TIMER,
    X_DQ1,
    X_DQ2,
    X_DT,
    X_EDGE_B1,
    X_EDGE_NEW1,
    X_EDGE_T1,
    X_HOLD1,
    X_I1,
    X_I2T1,
    X_IREF_OLD1,
    X_LATE,
    X_MISS1,
    X_NSTEP,
    X_OFFSET1,
    X_Q1,
    X_Q2,
    X_S1,
)
from model.arm import forward_dynamics_sc_k, jacobian_sc_k, mass_sc_k
from model.jit import njit

# The substeps test whether a joint left its hall bin on x = DIR q x (1 / RES) rather than on the
# counts w = DIR q / RES the edges are computed from (a division, ~4x the cost of a multiplication).
# x and w differ by at most 3 roundings, |x - w| <= 4e-16 |w|, so wherever x is farther than
# EDGE_NEAR (|bin| + 2) from both edges of the bin, w lies inside the bin too and the test on w would
# also say "no edge"; nearer than that, the test is made on w itself. Counts and edge times are
# therefore exactly those of the division in every substep.
EDGE_NEAR = 1e-12
AmplifierConstants = tuple[float, float, float, float, float, float, float, float, float, float]


@njit
def seed_noise(seed: int) -> None:
    """Seed the compiled RNG behind the measured-current noise (Numba's, not NumPy's)."""
    np.random.seed(seed)


@njit
def _amplifier_constants_k(D: np.ndarray, k: int, h: float) -> AmplifierConstants:
    """Joint k's current-loop and electrics constants, folded once per period for `_amplifier_k`:
    (continuous limit, its square, I^2 t budget, peak limit, Kp, Ki h, back-calculation gain Ki h / Kp,
    1 / R, ZOH pole, mean-current factor)."""
    icont = D[DRV_ICONT1 + k]
    kp = D[DRV_KP1 + k]
    kih = D[DRV_KI1 + k] * h
    return (icont, icont * icont, D[DRV_I2T1 + k], D[DRV_IPEAK1 + k], kp, kih, kih / kp, D[DRV_INVR1 + k],
            D[DRV_AD1 + k], D[DRV_AVG1 + k])


@njit
def _amplifier_k(amp: AmplifierConstants, i_ref: float, i_noise: float, i: float, s: float, used: float,
                 back_emf: float, vbus: float, h: float
                 ) -> tuple[float, float, float, float, float, bool, bool]:
    """One substep of a joint's current limit, PI, voltage saturation and R-L electrics, from its
    state (current i, PI integrator s, I^2 t integral `used`) and constants `amp`
    (`_amplifier_constants_k`).

    Returns (i, s, used after the substep, mean motor current over the substep, applied voltage,
    setpoint clamped, voltage saturated). The mean, not the end value, is what makes the torque
    impulse exact under ZOH. The state travels in locals through a period's substeps and is
    written back to the state vector X once per period."""
    icont, icont2, budget, ipeak, kp, kih, kbc, inv_r, ad, avg = amp
    # I^2 t fold-back: the peak is allowed while the heating integral is below its budget; at the
    # continuous limit the integral stands still, so a folded drive stays folded under a persisting
    # demand and is released as soon as the demand drops below continuous (no chatter either way).
    lim = icont if used >= budget else ipeak
    i_sp = min(max(i_ref, -lim), lim)
    used = max(used + (i_sp * i_sp - icont2) * h, 0.0)
    # PI on the sampled current. Anti-windup by back-calculation with tracking time Ti = Kp / Ki
    # (gain kbc = Ki h / Kp) plus a +-VBUS bound on the integrator: it recovers from saturation
    # 2-3x faster than conditional integration, which leaves the integrator uncharged.
    e = i_sp - (i + i_noise)
    u = kp * e + s
    v = min(max(u, -vbus), vbus)
    s = min(max(s + kih * e + kbc * (v - u), -vbus), vbus)
    # L di/dt = v - R i - ke omega, exact for v and omega held over the substep.
    i_inf = (v - back_emf) * inv_r
    return i_inf + (i - i_inf) * ad, s, used, i_inf + (i - i_inf) * avg, v, i_sp != i_ref, u != v


@njit
def _count_edges_k(D: np.ndarray, X: np.ndarray, k: int, u0: float, u1: float, t0: float, h: float) -> None:
    """Count the hall edges joint k crossed in one substep, its motor angle going from u0 to u1 (in
    counts, DIR q / RES) from time t0 to t0 + h: the bin follows the angle; each edge is counted
    (timestamped at the FPGA clock tick where the linear interpolation of the angle crosses it) or,
    while the fault register X_MISS asks for it, missed (the counter then lags the bin by one)."""
    old = X[X_BIN1 + k]
    new = math.floor(u1)
    up = new > old
    d = 1.0 if up else -1.0
    clock = D[DRV_CLOCK]
    for i in range(int(abs(new - old))):
        boundary = old + 1.0 + i if up else old - i
        if X[X_MISS1 + k] > 0.0:
            X[X_MISS1 + k] -= 1.0
            X[X_OFFSET1 + k] -= d
            continue
        X[X_EDGE_T1 + k] = math.floor((t0 + h * (boundary - u0) / (u1 - u0)) * clock) / clock
        X[X_EDGE_B1 + k] = boundary + X[X_OFFSET1 + k]
        X[X_EDGE_NEW1 + k] = 1.0
    X[X_BIN1 + k] = new


@njit
def sense(D: np.ndarray, X: np.ndarray, meas: np.ndarray) -> None:
    """Write the measurement of the present state without advancing: hall counts and the last edge of
    the period (left as they were while the joint's X_HOLD register is set), currents, fold-back
    flags, true state and time; no voltages, mean currents, saturation or handle force (zeros).
    Gives the RT side a valid first sample before the first period."""
    if meas.shape[0] != M_SIZE:
        raise ValueError("meas must be (M_SIZE,)")
    noise = D[DRV_NOISE]
    t = X[X_NSTEP] * D[DRV_DT]
    for k in range(2):
        if X[X_HOLD1 + k] == 0.0:
            meas[M_COUNT1 + k] = X[X_BIN1 + k] + X[X_OFFSET1 + k]
            fresh = X[X_EDGE_NEW1 + k] != 0.0  # counted in the period that ends now
            meas[M_EDGE_AGE1 + k] = t - X[X_EDGE_T1 + k] if fresh else math.nan
            meas[M_EDGE_Q1 + k] = D[DRV_DIR1 + k] * X[X_EDGE_B1 + k] * D[DRV_RES1 + k] if fresh else math.nan
        i = X[X_I1 + k]
        meas[M_I1 + k] = i + noise * np.random.standard_normal() if noise > 0.0 else i
        meas[M_FOLD1 + k] = X[X_I2T1 + k] >= D[DRV_I2T1 + k]
        meas[M_V1 + k] = 0.0
        meas[M_VMEAN1 + k] = 0.0
        meas[M_IMEAN1 + k] = 0.0
        meas[M_VSAT1 + k] = 0.0
        meas[M_ISAT1 + k] = 0.0
        meas[M_Q1 + k] = X[X_Q1 + k]
        meas[M_DQ1 + k] = X[X_DQ1 + k]
        meas[M_BRAKE1 + k] = X[X_BRAKE1 + k]
    meas[M_FX] = 0.0
    meas[M_FY] = 0.0
    meas[M_T] = t


@njit
def _rotate_k(s: float, c: float, d: float) -> tuple[float, float]:
    """sin/cos of (angle + d) from sin/cos of angle, for the tiny d of one substep (|d| < 1e-3 rad
    at any speed the arm reaches): 5th-order series, error below 1e-17, so the 20 rotations of a
    period stay at rounding level before the exact recompute at the next period. The series'
    constants are products by 1/24 and 1/120, not divisions (4 fewer per substep): d^2/24 < 5e-8
    differs from d^2 (1/24) by at most 1 ulp, 1e-23, which can move 0.5 - d^2/24 by one ulp only
    when it falls within 1e-23 of a rounding boundary (docs/BENCHMARKS.md "Plant side")."""
    d2 = d * d
    cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0))
    sd = d * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0)))
    return s * cd + c * sd, c * cd - s * sd


@njit
def _brake_timing_k(D: np.ndarray, X: np.ndarray, h: float) -> bool:
    """Advance the brakes' switching by one substep; returns whether any brake clamps now.

    One command for both joints (X_BRAKE_CMD, latched per period): each joint's brake opens
    `DRV_BRAKE_REL` after the release was commanded and clamps `DRV_BRAKE_ENG` after the engage was; a
    command withdrawn before its delay ran out changes nothing (the armature never moved)."""
    X[X_BRAKE_TIMER] += h
    release = X[X_BRAKE_CMD] > 0.5
    t = X[X_BRAKE_TIMER]
    for k in range(2):
        if D[DRV_BRAKE_HOLD1 + k] <= 0.0:  # no brake fitted on this joint
            X[X_BRAKE1 + k] = 0.0
        elif release and X[X_BRAKE1 + k] != 0.0 and t >= D[DRV_BRAKE_REL1 + k]:
            X[X_BRAKE1 + k] = 0.0
        elif not release and X[X_BRAKE1 + k] == 0.0 and t >= D[DRV_BRAKE_ENG1 + k]:
            X[X_BRAKE1 + k] = 1.0
    return X[X_BRAKE1] != 0.0 or X[X_BRAKE1 + 1] != 0.0


@njit
def _brake_k(D: np.ndarray, P: np.ndarray, X: np.ndarray, c2: float, dq1: float, dq2: float, v1: float,
             v2: float, h: float) -> tuple[float, float]:
    """The velocities (v1, v2) after one substep, from the brake-free ones, with the engaged brakes'
    friction applied implicitly (a time-stepping Coulomb model, stable at any step).

    A clamped joint that moves (dq != 0) slips with its kinetic torque against the motion, unless that
    torque would stop it within the substep. A joint at rest, or one stopping now, sticks: its
    velocity is set to exactly 0 by the torque -M v / h (with the other joint's brake torque fixed),
    as long as that is within the holding torque; where it is not, the joint most over its limit slips
    first and the other is solved again. dq1, dq2: the velocities before the substep."""
    e1 = X[X_BRAKE1] != 0.0
    e2 = X[X_BRAKE1 + 1] != 0.0
    m11, m12, m22 = mass_sc_k(P, c2)
    inv = 1.0 / (m11 * m22 - m12 * m12)
    i11, i12, i22 = m22 * inv, -m12 * inv, m11 * inv
    t1 = -math.copysign(D[DRV_BRAKE_SLIP1], v1) if e1 and dq1 != 0.0 else 0.0
    t2 = -math.copysign(D[DRV_BRAKE_SLIP1 + 1], v2) if e2 and dq2 != 0.0 else 0.0
    stick1 = e1 and (dq1 == 0.0 or (v1 + h * (i11 * t1 + i12 * t2)) * v1 <= 0.0)
    stick2 = e2 and (dq2 == 0.0 or (v2 + h * (i12 * t1 + i22 * t2)) * v2 <= 0.0)
    for _ in range(2):  # at most one joint goes from stick to slip per pass
        if stick1 and stick2:
            t1 = -(m11 * v1 + m12 * v2) / h
            t2 = -(m12 * v1 + m22 * v2) / h
        elif stick1:
            t1 = -(v1 / h + i12 * t2) / i11
        elif stick2:
            t2 = -(v2 / h + i12 * t1) / i22
        over1 = abs(t1) / D[DRV_BRAKE_HOLD1] if stick1 else 0.0
        over2 = abs(t2) / D[DRV_BRAKE_HOLD1 + 1] if stick2 else 0.0
        if over1 <= 1.0 and over2 <= 1.0:
            break
        if over1 >= over2:
            stick1 = False
            t1 = math.copysign(D[DRV_BRAKE_SLIP1], t1)
        else:
            stick2 = False
            t2 = math.copysign(D[DRV_BRAKE_SLIP1 + 1], t2)
    v1 += h * (i11 * t1 + i12 * t2)
    v2 += h * (i12 * t1 + i22 * t2)
    return (0.0 if stick1 else v1), (0.0 if stick2 else v2)


@njit
def _braked_k(D: np.ndarray, P: np.ndarray, X: np.ndarray, c2: float, dq1: float, dq2: float, ddq1: float,
              ddq2: float, h: float) -> tuple[float, float]:
    """One substep's velocity update while a brake may act: advance the brakes' switching, then the
    free update or, with a brake clamped, the braked one."""
    if _brake_timing_k(D, X, h):
        return _brake_k(D, P, X, c2, dq1, dq2, dq1 + h * ddq1, dq2 + h * ddq2, h)
    return dq1 + h * ddq1, dq2 + h * ddq2


@njit
def step_period(D: np.ndarray, P: np.ndarray, X: np.ndarray, i_ref: np.ndarray, tau_dist: np.ndarray,
                f_ext: np.ndarray, meas: np.ndarray) -> None:
    """Advance the full emulation one RT period: per substep current loop, electrics, gearbox,
    friction and rigid body (semi-implicit Euler); then `sense` plus the period's voltages (last and
    mean), mean currents, saturation flags and handle force."""
    nsub = int(D[DRV_NSUB])
    if tau_dist.shape[0] != nsub or tau_dist.shape[1] != 2 or meas.shape[0] != M_SIZE:
        raise ValueError("tau_dist must be (substeps, 2) and meas (M_SIZE,)")
    h = D[DRV_DT]
    vbus = D[DRV_VBUS]
    noise = D[DRV_NOISE]
    veps2 = D[DRV_VEPS] * D[DRV_VEPS]
    fx = f_ext[0]
    fy = f_ext[1]
    pushed = fx != 0.0 or fy != 0.0
    ir1 = i_ref[0]
    ir2 = i_ref[1]
    # Per-joint constants folded once per period; the amplifiers' state in locals until the end.
    amp1 = _amplifier_constants_k(D, 0, h)
    amp2 = _amplifier_constants_k(D, 1, h)
    i1, pi1, used1 = X[X_I1], X[X_S1], X[X_I2T1]
    i2, pi2, used2 = X[X_I1 + 1], X[X_S1 + 1], X[X_I2T1 + 1]
    emf1 = D[DRV_KE1] * D[DRV_N1] * D[DRV_DIR1]  # back-EMF volts per joint rad/s
    emf2 = D[DRV_KE1 + 1] * D[DRV_N1 + 1] * D[DRV_DIR1 + 1]
    tpa1 = D[DRV_DIR1] * D[DRV_ETA1] * D[DRV_N1] * D[DRV_KT1]  # joint N m per motor ampere
    tpa2 = D[DRV_DIR1 + 1] * D[DRV_ETA1 + 1] * D[DRV_N1 + 1] * D[DRV_KT1 + 1]
    bv1 = D[DRV_BV1]
    bv2 = D[DRV_BV1 + 1]
    fc1 = D[DRV_FC1]
    fc2 = D[DRV_FC1 + 1]
    q1 = X[X_Q1]
    q2 = X[X_Q2]
    dq1 = X[X_DQ1]
    dq2 = X[X_DQ2]
    # hall counting: the joint angles on the counting scale (DIR q, rad; in counts once divided by
    # RES), the bins they were in (edges change them) and how near an edge the test must be exact
    dir1, res1, dir2, res2 = D[DRV_DIR1], D[DRV_RES1], D[DRV_DIR1 + 1], D[DRV_RES1 + 1]
    inv_res1 = 1.0 / res1
    inv_res2 = 1.0 / res2
    hq1 = dir1 * q1
    hq2 = dir2 * q2
    bin1 = X[X_BIN1]
    bin2 = X[X_BIN1 + 1]
    near1 = EDGE_NEAR * (abs(bin1) + 2.0)
    near2 = EDGE_NEAR * (abs(bin2) + 2.0)
    X[X_EDGE_NEW1] = X[X_EDGE_NEW1 + 1] = 0.0
    t0 = X[X_NSTEP] * h
    # RT timing jitter: the new setpoints arrive X_LATE substeps into the period (docs/FPGA.md)
    late = X[X_LATE]
    old1 = X[X_IREF_OLD1]
    old2 = X[X_IREF_OLD1 + 1]
    # sin/cos of the angles: exact once per period, then rotated by each substep's increment
    sn1, cs1, sn2, cs2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)
    # Brakes: a new command restarts the switching timer; nothing to do while both are open and
    # commanded open (the offline simulator's case), so that path costs one test per substep.
    if X[X_BRAKE_CMD] != X[X_BRAKE_LATCH]:
        X[X_BRAKE_LATCH] = X[X_BRAKE_CMD]
        X[X_BRAKE_TIMER] = 0.0
    braking = not (X[X_BRAKE_CMD] > 0.5 and X[X_BRAKE1] == 0.0 and X[X_BRAKE1 + 1] == 0.0)
    v1 = v2 = 0.0
    vsum1 = vsum2 = isum1 = isum2 = 0.0
    vsat1 = vsat2 = isat1 = isat2 = False
    for n in range(nsub):
        # Drawn here, not inside _amplifier_k: an RNG call there keeps it from inlining (3x slower).
        z1 = noise * np.random.standard_normal() if noise > 0.0 else 0.0
        z2 = noise * np.random.standard_normal() if noise > 0.0 else 0.0
        a1 = old1 if n < late else ir1
        a2 = old2 if n < late else ir2
        i1, pi1, used1, im1, v1, c1, s1 = _amplifier_k(amp1, a1, z1, i1, pi1, used1, emf1 * dq1, vbus, h)
        i2, pi2, used2, im2, v2, c2, s2 = _amplifier_k(amp2, a2, z2, i2, pi2, used2, emf2 * dq2, vbus, h)
        vsum1 += v1
        vsum2 += v2
        isum1 += im1
        isum2 += im2
        isat1 |= c1
        isat2 |= c2
        vsat1 |= s1
        vsat2 |= s2
        tau1 = tpa1 * im1 - bv1 * dq1 - fc1 * dq1 / math.sqrt(dq1 * dq1 + veps2) + tau_dist[n, 0]
        tau2 = tpa2 * im2 - bv2 * dq2 - fc2 * dq2 / math.sqrt(dq2 * dq2 + veps2) + tau_dist[n, 1]
        if pushed:
            j11, j12, j21, j22 = jacobian_sc_k(P, sn1, cs1, sn2, cs2)
            tau1 += j11 * fx + j21 * fy
            tau2 += j12 * fx + j22 * fy
        ddq1, ddq2 = forward_dynamics_sc_k(P, sn1, cs1, sn2, cs2, dq1, dq2, tau1, tau2)
        if braking:
            dq1, dq2 = _braked_k(D, P, X, cs2, dq1, dq2, ddq1, ddq2, h)
        else:
            dq1 += h * ddq1
            dq2 += h * ddq2
        q1 += h * dq1
        q2 += h * dq2
        sn1, cs1 = _rotate_k(sn1, cs1, h * dq1)
        sn2, cs2 = _rotate_k(sn2, cs2, h * dq2)
        # Has the angle left its bin (w = DIR q / RES outside [bin, bin + 1))? Decided on the product by
        # 1 / RES, within `near` of an edge on the exact quotient: the same outcome and the same w
        # (EDGE_NEAR), with no division in the substeps that stay inside a bin.
        hq1_old, hq1 = hq1, dir1 * q1
        hq2_old, hq2 = hq2, dir2 * q2
        x1 = hq1 * inv_res1
        x2 = hq2 * inv_res2
        if x1 < bin1 + near1 or x1 >= bin1 + 1.0 - near1:
            w1 = hq1 / res1
            if w1 < bin1 or w1 >= bin1 + 1.0:
                _count_edges_k(D, X, 0, hq1_old / res1, w1, t0 + n * h, h)
                bin1 = X[X_BIN1]
                near1 = EDGE_NEAR * (abs(bin1) + 2.0)
        if x2 < bin2 + near2 or x2 >= bin2 + 1.0 - near2:
            w2 = hq2 / res2
            if w2 < bin2 or w2 >= bin2 + 1.0:
                _count_edges_k(D, X, 1, hq2_old / res2, w2, t0 + n * h, h)
                bin2 = X[X_BIN1 + 1]
                near2 = EDGE_NEAR * (abs(bin2) + 2.0)
    X[X_I1], X[X_S1], X[X_I2T1] = i1, pi1, used1
    X[X_I1 + 1], X[X_S1 + 1], X[X_I2T1 + 1] = i2, pi2, used2
    X[X_IREF_OLD1] = ir1
    X[X_IREF_OLD1 + 1] = ir2
    X[X_Q1] = q1
    X[X_Q2] = q2
    X[X_DQ1] = dq1
    X[X_DQ2] = dq2
    X[X_NSTEP] += nsub
    sense(D, X, meas)
    meas[M_V1] = v1
    meas[M_V1 + 1] = v2
    meas[M_VSAT1] = vsat1
    meas[M_VSAT1 + 1] = vsat2
    meas[M_ISAT1] = isat1
    meas[M_ISAT1 + 1] = isat2
    meas[M_FX] = fx
    meas[M_FY] = fy
    meas[M_VMEAN1] = vsum1 / nsub
    meas[M_VMEAN1 + 1] = vsum2 / nsub
    meas[M_IMEAN1] = isum1 / nsub
    meas[M_IMEAN1 + 1] = isum2 / nsub


@njit
def _ideal_accel_k(P: np.ndarray, q1: float, q2: float, dq1: float, dq2: float, t1: float, t2: float,
                   fx: float, fy: float, pushed: bool) -> tuple[float, float]:
    """Joint accelerations under joint torques (t1, t2) plus J(q)^T f (skipped when f = 0). The sines
    and cosines once, in one place, for both: computed in two places, LLVM made one `sincos` call of
    them plus a separate sin and cos; the values are the same either way."""
    s1, c1, s2, c2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)
    if pushed:
        j11, j12, j21, j22 = jacobian_sc_k(P, s1, c1, s2, c2)
        t1 += j11 * fx + j21 * fy
        t2 += j12 * fx + j22 * fy
    return forward_dynamics_sc_k(P, s1, c1, s2, c2, dq1, dq2, t1, t2)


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
        # Stage velocities v* and accelerations a*, b*, c*, d* of the classical RK4 tableau.
        a1, a2 = _ideal_accel_k(P, q1, q2, dq1, dq2, t1, t2, fx, fy, pushed)
        vb1 = dq1 + 0.5 * h * a1
        vb2 = dq2 + 0.5 * h * a2
        b1, b2 = _ideal_accel_k(P, q1 + 0.5 * h * dq1, q2 + 0.5 * h * dq2, vb1, vb2, t1, t2, fx, fy, pushed)
        vc1 = dq1 + 0.5 * h * b1
        vc2 = dq2 + 0.5 * h * b2
        c1, c2 = _ideal_accel_k(P, q1 + 0.5 * h * vb1, q2 + 0.5 * h * vb2, vc1, vc2, t1, t2, fx, fy, pushed)
        vd1 = dq1 + h * c1
        vd2 = dq2 + h * c2
        d1, d2 = _ideal_accel_k(P, q1 + h * vc1, q2 + h * vc2, vd1, vd2, t1, t2, fx, fy, pushed)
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


@njit
def ideal_braked_period(D: np.ndarray, P: np.ndarray, X: np.ndarray, tau: np.ndarray, tau_dist: np.ndarray,
                        f_ext: np.ndarray, meas: np.ndarray) -> None:
    """The ideal plant behind the RT cycle: `ideal_step_period`, with holding brakes that act as a
    rigid clamp. A period that starts with a brake engaged holds both joints still (dq = 0, the arm
    fixed where it is, as a spring brake holds it with the drives off); the brakes switch with the
    same command register and delays as the full emulation's (`_brake_timing_k`), and `meas`
    reports them in M_BRAKE*."""
    nsub = int(D[DRV_NSUB])
    h = D[DRV_DT]
    if X[X_BRAKE_CMD] != X[X_BRAKE_LATCH]:
        X[X_BRAKE_LATCH] = X[X_BRAKE_CMD]
        X[X_BRAKE_TIMER] = 0.0
    clamped = X[X_BRAKE1] != 0.0 or X[X_BRAKE1 + 1] != 0.0
    for _ in range(nsub):
        _brake_timing_k(D, X, h)
    if clamped:
        X[X_DQ1] = X[X_DQ2] = 0.0
        X[X_NSTEP] += nsub
        meas[:] = 0.0
        meas[M_FX] = f_ext[0]
        meas[M_FY] = f_ext[1]
        meas[M_Q1] = X[X_Q1]
        meas[M_Q1 + 1] = X[X_Q2]
        meas[M_T] = X[X_NSTEP] * h
    else:
        ideal_step_period(P, X, tau, tau_dist, f_ext, meas)
    meas[M_BRAKE1] = X[X_BRAKE1]
    meas[M_BRAKE1 + 1] = X[X_BRAKE1 + 1]
