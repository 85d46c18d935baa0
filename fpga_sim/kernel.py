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
from model.arm import (
    FrozenDynamics,
    forward_dynamics_sc_k,
    frozen_accel_k,
    frozen_dynamics_sc_k,
    jacobian_sc_k,
    mass_sc_k,
)
from model.jit import njit, njit_inline

# The substeps test whether a joint left its hall bin on x = DIR q x (1 / RES) rather than on the
# counts w = DIR q / RES the edges are computed from (a division, ~4x the cost of a multiplication).
# x and w differ by at most 3 roundings, |x - w| <= 4e-16 |w|, so wherever x is farther than
# EDGE_NEAR (|bin| + 2) from both edges of the bin, w lies inside the bin too and the test on w would
# also say "no edge"; nearer than that, the test is made on w itself. Counts and edge times are
# therefore exactly those of the division in every substep.
EDGE_NEAR = 1e-12
# Substeps over which the rigid body's configuration-dependent terms are held (docs/FPGA.md
# "Multirate rigid body"): one RT period at the default 20 substeps, in which the configuration moves
# < 3 mrad at the arm's 3 rad/s. Measured: holding them for 5 or 10 substeps instead changes the
# energy error of free motion by nothing measurable and costs 4-10 % of the kernel's time.
DYNAMICS_SPAN = 20
AmplifierConstants = tuple[float, float, float, float, float, float, float, float, float, float, float]


@njit
def seed_noise(seed: int) -> None:
    """Seed the compiled RNG behind the measured-current noise (Numba's, not NumPy's)."""
    np.random.seed(seed)


@njit
def _amplifier_constants_k(D: np.ndarray, k: int, h: float) -> AmplifierConstants:
    """Joint k's current-loop and electrics constants, folded once per period for `_amplifier_k`:
    (continuous limit, its square, I^2 t budget, peak limit, Kp, Ki h, back-calculation gain Ki h / Kp,
    ZOH pole a, its input gain (1 - a) / R, mean-current factor m, its input gain (1 - m) / R)."""
    icont = D[DRV_ICONT1 + k]
    kp = D[DRV_KP1 + k]
    kih = D[DRV_KI1 + k] * h
    ad = D[DRV_AD1 + k]
    avg = D[DRV_AVG1 + k]
    inv_r = D[DRV_INVR1 + k]
    return (icont, icont * icont, D[DRV_I2T1 + k], D[DRV_IPEAK1 + k], kp, kih, kih / kp, ad,
            (1.0 - ad) * inv_r, avg, (1.0 - avg) * inv_r)


@njit_inline
def _amplifier_k(amp: AmplifierConstants, i_ref: float, i_noise: float, i: float, s: float, used: float,
                 back_emf: float, vbus: float, h: float, limited: bool
                 ) -> tuple[float, float, float, float, float, bool, bool]:
    """One substep of a joint's current limit, PI, voltage saturation and R-L electrics, from its
    state (current i, PI integrator s, I^2 t integral `used`) and constants `amp`
    (`_amplifier_constants_k`).

    Returns (i, s, used after the substep, mean motor current over the substep, applied voltage,
    setpoint clamped, voltage saturated). The mean, not the end value, is what makes the torque
    impulse exact under ZOH. The state travels in locals through a period's substeps and is
    written back to the state vector X once per period. `limited` False: the caller knows |i_ref|
    is within the continuous limit, so neither the limit nor the I^2 t integral (left to the caller)
    is evaluated."""
    icont, icont2, budget, ipeak, kp, kih, kbc, ad, g_end, avg, g_mean = amp
    # I^2 t fold-back: the peak is allowed while the heating integral is below its budget; at the
    # continuous limit the integral stands still, so a folded drive stays folded under a persisting
    # demand and is released as soon as the demand drops below continuous (no chatter either way).
    i_sp = i_ref
    if limited:
        lim = icont if used >= budget else ipeak
        i_sp = min(max(i_ref, -lim), lim)
        used = max(used + (i_sp * i_sp - icont2) * h, 0.0)
    # PI on the sampled current. Anti-windup by back-calculation with tracking time Ti = Kp / Ki
    # (gain kbc = Ki h / Kp) plus a +-VBUS bound on the integrator: it recovers from saturation
    # 2-3x faster than conditional integration, which leaves the integrator uncharged.
    # Written for a short dependency chain from one substep's current to the next (kp i and a i are
    # the only products of i on it); measured no faster on its own (docs/BENCHMARKS.md "Single-run
    # speed"), the same model with other rounding.
    target = i_sp - i_noise
    e = target - i
    u = (s + kp * target) - kp * i
    v = min(max(u, -vbus), vbus)
    s = min(max(s + kih * e + kbc * (v - u), -vbus), vbus)
    # L di/dt = v - R i - ke omega, exact for v and omega held over the substep:
    # i <- a i + (1 - a) (v - ke omega) / R, and its mean over the substep likewise with m.
    w = v - back_emf
    return ad * i + g_end * w, s, used, avg * i + g_mean * w, v, i_sp != i_ref, u != v


@njit
def _bin_margins_k(b: float) -> tuple[float, float]:
    """Bounds of hall bin b's interior on the product scale of the substeps' test: farther than
    EDGE_NEAR (|b| + 2) from both edges."""
    near = EDGE_NEAR * (abs(b) + 2.0)
    return b + near, b + 1.0 - near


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
    """sin/cos of (angle + d) from sin/cos of angle, for the small d between two spans' midpoints
    (|d| < 3e-3 rad at any speed the arm reaches): 5th-order series, error below 1e-16, so the
    rotations of a period stay at rounding level before the exact recompute at the next period.
    Not called with the default DYNAMICS_SPAN and 20 substeps (one span per period)."""
    d2 = d * d
    cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0))
    sd = d * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0)))
    return s * cd + c * sd, c * cd - s * sd


@njit
def _configuration_terms_k(P: np.ndarray, s1: float, c1: float, s2: float, c2: float, pushed: bool, fx: float,
                           fy: float) -> tuple[FrozenDynamics, float, float]:
    """The rigid body's terms held over a span of substeps at one configuration (sin/cos of its
    angles): `frozen_dynamics_sc_k`, and the joint torques J^T f of the handle force (fx, fy)."""
    frozen = frozen_dynamics_sc_k(P, s1, c1, s2, c2)
    if not pushed:
        return frozen, 0.0, 0.0
    j11, j12, j21, j22 = jacobian_sc_k(P, s1, c1, s2, c2)
    return frozen, j11 * fx + j21 * fy, j12 * fx + j22 * fy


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
    friction and rigid body (semi-implicit Euler, the configuration's terms of the dynamics held at
    the period's midpoint: docs/FPGA.md "Multirate rigid body"); then `sense` plus the period's
    voltages (last and mean), mean currents, saturation flags and handle force."""
    nsub = int(D[DRV_NSUB])
    if tau_dist.shape[0] != nsub or tau_dist.shape[1] != 2 or meas.shape[0] != M_SIZE:
        raise ValueError("tau_dist must be (substeps, 2) and meas (M_SIZE,)")
    # Brakes: a new command restarts the switching timer; nothing to do while both are open and
    # commanded open (the offline simulator's case).
    if X[X_BRAKE_CMD] != X[X_BRAKE_LATCH]:
        X[X_BRAKE_LATCH] = X[X_BRAKE_CMD]
        X[X_BRAKE_TIMER] = 0.0
    open_brakes = X[X_BRAKE_CMD] > 0.5 and X[X_BRAKE1] == 0.0 and X[X_BRAKE1 + 1] == 0.0
    # The substeps are compiled twice from one function: for a nominal period (the brakes open, no
    # current noise, no setpoint delay, both setpoints within the continuous current, so neither the
    # current limit nor the I^2 t fold-back can act) the loop does none of those tests, draws no
    # random number and calls nothing, and LLVM keeps more of its state in registers. Bit for bit
    # the general loop's result (tests/test_fpga_sim.py).
    nominal = (open_brakes and D[DRV_NOISE] <= 0.0 and X[X_LATE] == 0.0
               and abs(i_ref[0]) <= D[DRV_ICONT1] and abs(i_ref[1]) <= D[DRV_ICONT1 + 1])
    if nominal:
        _substeps_k(D, P, X, i_ref, tau_dist, f_ext, meas, True)
    else:
        _substeps_k(D, P, X, i_ref, tau_dist, f_ext, meas, False)


@njit_inline
def _substeps_k(D: np.ndarray, P: np.ndarray, X: np.ndarray, i_ref: np.ndarray, tau_dist: np.ndarray,
                f_ext: np.ndarray, meas: np.ndarray, nominal: bool) -> None:
    """`step_period`'s substeps and measurement. `nominal` (the caller has checked it): the brakes
    are open, D[DRV_NOISE] is 0, X[X_LATE] is 0 and |i_ref| is within each joint's continuous
    current, so the loop leaves those cases out; the I^2 t integral, which only falls then, is
    advanced after the loop by the same sums."""
    nsub = int(D[DRV_NSUB])
    h = D[DRV_DT]
    vbus = D[DRV_VBUS]
    noise = 0.0 if nominal else D[DRV_NOISE]
    braking = not nominal and not (X[X_BRAKE_CMD] > 0.5 and X[X_BRAKE1] == 0.0 and X[X_BRAKE1 + 1] == 0.0)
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
    count1 = dir1 * (1.0 / res1)  # counts per rad; DIR = +-1, so q count1 = (DIR q) (1 / RES) exactly
    count2 = dir2 * (1.0 / res2)
    bin1 = X[X_BIN1]
    bin2 = X[X_BIN1 + 1]
    lo1, hi1 = _bin_margins_k(bin1)
    lo2, hi2 = _bin_margins_k(bin2)
    X[X_EDGE_NEW1] = X[X_EDGE_NEW1 + 1] = 0.0
    t0 = X[X_NSTEP] * h
    # RT timing jitter: the new setpoints arrive X_LATE substeps into the period (docs/FPGA.md)
    late = 0.0 if nominal else X[X_LATE]
    old1 = X[X_IREF_OLD1]
    old2 = X[X_IREF_OLD1 + 1]
    # The rigid body's configuration-dependent terms (M^-1, Coriolis coefficient, gravity, the handle
    # force's J^T f) once every DYNAMICS_SPAN substeps, at the configuration predicted for the middle
    # of the span's evaluation points (semi-implicit Euler evaluates at each substep's start, so the
    # middle of K substeps is (K - 1) h / 2 ahead): the error of the span's impulse is then second
    # order in its motion, and free motion keeps the energy error of per-substep evaluation
    # (docs/FPGA.md "Multirate rigid body"). Exact sin/cos at the period's first span, then rotated by
    # the increments between spans.
    half = 0.5 * (DYNAMICS_SPAN - 1) * h
    qm1 = q1 + half * dq1
    qm2 = q2 + half * dq2
    sn1, cs1, sn2, cs2 = math.sin(qm1), math.cos(qm1), math.sin(qm2), math.cos(qm2)
    frozen, tau_f1, tau_f2 = _configuration_terms_k(P, sn1, cs1, sn2, cs2, pushed, fx, fy)
    v1 = v2 = 0.0
    vsum1 = vsum2 = isum1 = isum2 = 0.0
    vsat1 = vsat2 = isat1 = isat2 = False
    for n in range(nsub):
        if n > 0 and n % DYNAMICS_SPAN == 0:
            mid1 = q1 + half * dq1
            mid2 = q2 + half * dq2
            sn1, cs1 = _rotate_k(sn1, cs1, mid1 - qm1)
            sn2, cs2 = _rotate_k(sn2, cs2, mid2 - qm2)
            qm1, qm2 = mid1, mid2
            frozen, tau_f1, tau_f2 = _configuration_terms_k(P, sn1, cs1, sn2, cs2, pushed, fx, fy)
        # Drawn here, not inside _amplifier_k: an RNG call there keeps it from inlining (3x slower).
        z1 = noise * np.random.standard_normal() if noise > 0.0 else 0.0
        z2 = noise * np.random.standard_normal() if noise > 0.0 else 0.0
        a1 = old1 if n < late else ir1
        a2 = old2 if n < late else ir2
        i1, pi1, used1, im1, v1, c1, s1 = _amplifier_k(amp1, a1, z1, i1, pi1, used1, emf1 * dq1, vbus, h,
                                                       not nominal)
        i2, pi2, used2, im2, v2, c2, s2 = _amplifier_k(amp2, a2, z2, i2, pi2, used2, emf2 * dq2, vbus, h,
                                                       not nominal)
        vsum1 += v1
        vsum2 += v2
        isum1 += im1
        isum2 += im2
        isat1 |= c1
        isat2 |= c2
        vsat1 |= s1
        vsat2 |= s2
        tau1 = tpa1 * im1 - bv1 * dq1 - fc1 * dq1 / math.sqrt(dq1 * dq1 + veps2) + tau_dist[n, 0] + tau_f1
        tau2 = tpa2 * im2 - bv2 * dq2 - fc2 * dq2 / math.sqrt(dq2 * dq2 + veps2) + tau_dist[n, 1] + tau_f2
        ddq1, ddq2 = frozen_accel_k(frozen, dq1, dq2, tau1, tau2)
        if braking:
            dq1, dq2 = _braked_k(D, P, X, cs2, dq1, dq2, ddq1, ddq2, h)
        else:
            dq1 += h * ddq1
            dq2 += h * ddq2
        q1_old, q1 = q1, q1 + h * dq1
        q2_old, q2 = q2, q2 + h * dq2
        # Has the angle left its bin (w = DIR q / RES outside [bin, bin + 1))? Decided on the product by
        # 1 / RES, within `near` of an edge on the exact quotient: the same outcome and the same w
        # (EDGE_NEAR), with no division in the substeps that stay inside a bin.
        x1 = q1 * count1
        x2 = q2 * count2
        if x1 < lo1 or x1 >= hi1:
            w1 = dir1 * q1 / res1
            if w1 < bin1 or w1 >= bin1 + 1.0:
                _count_edges_k(D, X, 0, dir1 * q1_old / res1, w1, t0 + n * h, h)
                bin1 = X[X_BIN1]
                lo1, hi1 = _bin_margins_k(bin1)
        if x2 < lo2 or x2 >= hi2:
            w2 = dir2 * q2 / res2
            if w2 < bin2 or w2 >= bin2 + 1.0:
                _count_edges_k(D, X, 1, dir2 * q2_old / res2, w2, t0 + n * h, h)
                bin2 = X[X_BIN1 + 1]
                lo2, hi2 = _bin_margins_k(bin2)
    if nominal:  # the I^2 t integrals the loop left out, in the same sums: they only fall, and 0 stays 0
        for _ in range(nsub):
            if used1 <= 0.0 and used2 <= 0.0:
                break
            used1 = max(used1 + (ir1 * ir1 - amp1[1]) * h, 0.0)
            used2 = max(used2 + (ir2 * ir2 - amp2[1]) * h, 0.0)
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
