"""Derivative-free Kalman filter (DFK) of the iTbot's flat model, split per joint.

Model (docs/CONTROL.md section 2): in flat coordinates each joint is theta'' = vartheta + d with the lumped
disturbance d modelled as d'' = noise, so the extended state x = [th1, dth1, th2, dth2, d1, dd1, d2, dd2]
is two independent chains of four integrators; z = [th1, th2]. With diagonal P0, Q and R every matrix
of the Kalman recursion is block-diagonal over the joints (after reordering to [th, dth, d, dd] per
joint), and the recursion keeps it so: the 8-state filter is *exactly* two 4-state filters with a
scalar measurement each. The kernels below do one joint with hand-written fixed-size loops (no
np.linalg, no @, no allocation); `rt_core.reference` does the plain 8x8 math as the cross-check.

The filter owns the front of the controller's constant vector K and state vector S (layouts below);
`rt_core.control` appends its own entries after `K_DFK_SIZE` / `S_DFK_SIZE`.
"""

from __future__ import annotations

import numpy as np

from model.jit import njit
from wire.layout import Field, Layout

# K (constants): the per-joint ZOH model is the same for both joints (same sample time).
DFK_CONSTANTS = Layout("DFK constants", (
    Field("ad", 16, "-", "4x4 row-major Ad of one joint's chain [th, dth, d, dd]"),
    Field("bd", 4, "-", "Bd (flat input vartheta into [th, dth, d, dd])"),
    Field("q", 8, "state units^2", "diagonal process noise in state order x"),
    Field("r", 2, "rad^2", "diagonal measurement noise"),
))
K_AD = DFK_CONSTANTS.offset("ad")
K_BD = DFK_CONSTANTS.offset("bd")
K_Q = DFK_CONSTANTS.offset("q")
K_R = DFK_CONSTANTS.offset("r")
K_DFK_SIZE = DFK_CONSTANTS.size

# S (state): prior estimate and covariance, i.e. what the next measurement update starts from.
DFK_STATE = Layout("DFK state", (
    Field("x", 8, "state units", "x_hat in state order x"),
    Field("p", 32, "state units^2", "2 blocks of 4x4 row-major covariance over [th, dth, d, dd]; joint j at "
          "S_P + 16 j"),
))
S_X = DFK_STATE.offset("x")
S_P = DFK_STATE.offset("p")
S_DFK_SIZE = DFK_STATE.size


def joint_index(j: int) -> tuple[int, int, int, int]:
    """Positions of joint j's [th, dth, d, dd] in the 8-state vector x."""
    return (2 * j, 2 * j + 1, 4 + 2 * j, 5 + 2 * j)


def chain_matrices() -> tuple[np.ndarray, np.ndarray]:
    """Continuous (Ae, Be) of one joint's chain th' = dth, dth' = d + vartheta, d' = dd, dd' = 0."""
    a = np.zeros((4, 4))
    a[0, 1] = a[1, 2] = a[2, 3] = 1.0
    b = np.array([0.0, 1.0, 0.0, 0.0])
    return a, b


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of a nilpotent (A^4 = 0) system by its finite series.

    Ad = I + A T + A^2 T^2/2 + A^3 T^3/6 and Bd = (I T + A T^2/2 + A^2 T^3/6 + A^3 T^4/24) B; the
    series end because every higher power of A is zero.
    """
    n = a.shape[0]
    a2 = a @ a
    a3 = a2 @ a
    if np.any(a3 @ a):
        raise ValueError("zoh: A is not nilpotent of order <= 4, the finite series is not exact")
    ad = np.eye(n) + a * dt + a2 * dt**2 / 2.0 + a3 * dt**3 / 6.0
    bd = (np.eye(n) * dt + a * dt**2 / 2.0 + a2 * dt**3 / 6.0 + a3 * dt**4 / 24.0) @ b
    return ad, bd


def pack_filter(K: np.ndarray, dt: float, q: tuple[float, ...], r: tuple[float, float]) -> None:
    """Write the filter's constants (per-joint Ad, Bd; diagonal Q, R) into the front of K."""
    ad, bd = zoh(*chain_matrices(), dt)
    K[K_AD:K_AD + 16] = ad.ravel()
    K[K_BD:K_BD + 4] = bd
    K[K_Q:K_Q + 8] = q
    K[K_R:K_R + 2] = r


def init_filter(S: np.ndarray, x0: np.ndarray, p0: tuple[float, ...]) -> None:
    """Prior estimate x0 (state order x) and diagonal covariance p0 into the front of S."""
    S[S_X:S_X + 8] = x0
    S[S_P:S_P + 32] = 0.0
    for j in range(2):
        for a, ix in enumerate(joint_index(j)):
            S[S_P + 16 * j + 5 * a] = p0[ix]


def covariance_matrix(S: np.ndarray) -> np.ndarray:
    """The full 8x8 covariance (state order x) held block-wise in S, for logging and tests."""
    P = np.zeros((8, 8))
    for j in range(2):
        ix = joint_index(j)
        block = S[S_P + 16 * j:S_P + 16 * (j + 1)].reshape(4, 4)
        P[np.ix_(ix, ix)] = block
    return P


@njit
def measurement_update_k(K: np.ndarray, S: np.ndarray, j: int, z: float) -> float:
    """Correct joint j's estimate with its measured angle z; returns the innovation z - th_hat-.

    Scalar measurement: s = P00 + r, gain k = P[:, 0] / s, P+ = P - P[:, 0] P[0, :] / s (computed on
    the upper triangle and mirrored, so P stays exactly symmetric): `row_update_k` with c = [1, 0, 0, 0],
    the same floating-point operations for finite values.
    """
    return row_update_k(K, S, j, z, 1.0, 0.0, 0.0, 0.0)


@njit
def row_update_k(K: np.ndarray, S: np.ndarray, j: int, z: float, c0: float, c1: float, c2: float,
                 c3: float) -> float:
    """Correct joint j's estimate with a scalar measurement z = c [th, dth, d, dd] + noise of variance
    R_j, for any row c (the edge-timed angle of docs/CONTROL.md); returns the innovation z - c x.
    With c = [1, 0, 0, 0] it is `measurement_update_k`."""
    return noisy_row_update_k(S, j, z, c0, c1, c2, c3, K[K_R + j])


@njit
def noisy_row_update_k(S: np.ndarray, j: int, z: float, c0: float, c1: float, c2: float, c3: float,
                       r: float) -> float:
    """`row_update_k` with the measurement's noise variance r given instead of R_j.

    h = P c^T, s = c h + r, x += h (z - c x) / s, P -= h h^T / s (upper triangle, mirrored, so P
    stays exactly symmetric).
    """
    p = S_P + 16 * j
    i0 = 2 * j
    i1 = 2 * j + 1
    i2 = 4 + 2 * j
    i3 = 5 + 2 * j
    innov = z - (c0 * S[S_X + i0] + c1 * S[S_X + i1] + c2 * S[S_X + i2] + c3 * S[S_X + i3])
    h0 = c0 * S[p] + c1 * S[p + 1] + c2 * S[p + 2] + c3 * S[p + 3]
    h1 = c0 * S[p + 4] + c1 * S[p + 5] + c2 * S[p + 6] + c3 * S[p + 7]
    h2 = c0 * S[p + 8] + c1 * S[p + 9] + c2 * S[p + 10] + c3 * S[p + 11]
    h3 = c0 * S[p + 12] + c1 * S[p + 13] + c2 * S[p + 14] + c3 * S[p + 15]
    inv_s = 1.0 / (c0 * h0 + c1 * h1 + c2 * h2 + c3 * h3 + r)
    S[S_X + i0] += h0 * inv_s * innov
    S[S_X + i1] += h1 * inv_s * innov
    S[S_X + i2] += h2 * inv_s * innov
    S[S_X + i3] += h3 * inv_s * innov
    g0 = h0 * inv_s
    g1 = h1 * inv_s
    g2 = h2 * inv_s
    g3 = h3 * inv_s
    S[p + 0] -= g0 * h0
    S[p + 1] -= g0 * h1
    S[p + 2] -= g0 * h2
    S[p + 3] -= g0 * h3
    S[p + 5] -= g1 * h1
    S[p + 6] -= g1 * h2
    S[p + 7] -= g1 * h3
    S[p + 10] -= g2 * h2
    S[p + 11] -= g2 * h3
    S[p + 15] -= g3 * h3
    S[p + 4] = S[p + 1]
    S[p + 8] = S[p + 2]
    S[p + 12] = S[p + 3]
    S[p + 9] = S[p + 6]
    S[p + 13] = S[p + 7]
    S[p + 14] = S[p + 11]
    return innov


@njit
def _row_dot(K: np.ndarray, b: int, x0: float, x1: float, x2: float, x3: float) -> float:
    """sum_c x_c Ad[b, c]: one entry of (Ad P) Ad^T."""
    o = K_AD + 4 * b
    return x0 * K[o] + x1 * K[o + 1] + x2 * K[o + 2] + x3 * K[o + 3]


@njit
def time_update_k(K: np.ndarray, S: np.ndarray, j: int, vartheta: float) -> None:
    """Predict joint j one period ahead: x- = Ad x + Bd vartheta, P- = Ad P Ad^T + Q."""
    p = S_P + 16 * j
    ix = (2 * j, 2 * j + 1, 4 + 2 * j, 5 + 2 * j)
    xs = (S[S_X + ix[0]], S[S_X + ix[1]], S[S_X + ix[2]], S[S_X + ix[3]])
    for a in range(4):
        acc = K[K_BD + a] * vartheta
        for b in range(4):
            acc += K[K_AD + 4 * a + b] * xs[b]
        S[S_X + ix[a]] = acc
    # AP = Ad P held in 16 scalars, then P- = AP Ad^T + Q on the upper triangle, mirrored.
    m00 = m01 = m02 = m03 = 0.0
    m10 = m11 = m12 = m13 = 0.0
    m20 = m21 = m22 = m23 = 0.0
    m30 = m31 = m32 = m33 = 0.0
    for b in range(4):
        pb0 = S[p + 4 * b]
        pb1 = S[p + 4 * b + 1]
        pb2 = S[p + 4 * b + 2]
        pb3 = S[p + 4 * b + 3]
        a0 = K[K_AD + b]
        a1 = K[K_AD + 4 + b]
        a2 = K[K_AD + 8 + b]
        a3 = K[K_AD + 12 + b]
        m00 += a0 * pb0
        m01 += a0 * pb1
        m02 += a0 * pb2
        m03 += a0 * pb3
        m10 += a1 * pb0
        m11 += a1 * pb1
        m12 += a1 * pb2
        m13 += a1 * pb3
        m20 += a2 * pb0
        m21 += a2 * pb1
        m22 += a2 * pb2
        m23 += a2 * pb3
        m30 += a3 * pb0
        m31 += a3 * pb1
        m32 += a3 * pb2
        m33 += a3 * pb3
    S[p + 0] = _row_dot(K, 0, m00, m01, m02, m03) + K[K_Q + ix[0]]
    S[p + 1] = _row_dot(K, 1, m00, m01, m02, m03)
    S[p + 2] = _row_dot(K, 2, m00, m01, m02, m03)
    S[p + 3] = _row_dot(K, 3, m00, m01, m02, m03)
    S[p + 5] = _row_dot(K, 1, m10, m11, m12, m13) + K[K_Q + ix[1]]
    S[p + 6] = _row_dot(K, 2, m10, m11, m12, m13)
    S[p + 7] = _row_dot(K, 3, m10, m11, m12, m13)
    S[p + 10] = _row_dot(K, 2, m20, m21, m22, m23) + K[K_Q + ix[2]]
    S[p + 11] = _row_dot(K, 3, m20, m21, m22, m23)
    S[p + 15] = _row_dot(K, 3, m30, m31, m32, m33) + K[K_Q + ix[3]]
    S[p + 4] = S[p + 1]
    S[p + 8] = S[p + 2]
    S[p + 12] = S[p + 3]
    S[p + 9] = S[p + 6]
    S[p + 13] = S[p + 7]
    S[p + 14] = S[p + 11]
