"""Kinematics and joint-space dynamics of the iTbot 2R arm, in the controller's coordinates.

Coordinates: the controller's joint angles theta are the modified-DH joint variables of the paper's
Table 2; the physical link angles are phi1 = theta1 + pi/2 and phi2 = theta2 + pi (the
paper's convention).
So theta = 0 points link 1 straight up and folds link 2 back onto it.

Two layers:
- compiled kernels (`*_k`) taking a packed model vector `P` and scalars, returning tuples of floats
  (no allocation), called by the FPGA emulation and the RT step;
- the public NumPy API (`forward_kinematics`, `jacobian`, `inverse_kinematics`, `mass_matrix`,
  `coriolis`, `gravity`, ...) taking an optional `ItbotParams`, used by tests, trajectories and tools.

`pack_model(params, include_rotor)` builds P. With include_rotor=True the motors' reflected rotor
inertia N^2 J_rotor is added to the diagonal of M (it is ~half the joint-1 inertia); the public
`mass_matrix` is the rigid body alone, as documented.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from model.jit import njit
from model.params import DEFAULT_PARAMS, ItbotParams
from wire.layout import Field, Layout

# The packed model vector P (pack_model), in the controller's coordinates; payload mp at the end of
# link 2, link k's mass m_k at x_k from its joint, I_k its inertia about its centre of mass.
ARM_MODEL = Layout("arm model P", (
    Field("l", 2, "m", "link lengths l1, l2"),
    Field("a", 1, "kg*m^2", "I1 + I2 + m1 x1^2 + m2 (l1^2 + x2^2) + mp (l1^2 + l2^2)"),
    Field("b", 1, "kg*m^2", "m2 l1 x2 + mp l1 l2: the coupling of M(q) through cos theta2"),
    Field("d", 1, "kg*m^2", "I2 + m2 x2^2 + mp l2^2"),
    Field("g", 2, "N*m", "gravity amplitudes g (m1 x1 + (m2 + mp) l1), g (m2 x2 + mp l2); zero when "
          "mounted horizontally"),
    Field("jr", 2, "kg*m^2", "reflected rotor inertia N^2 J_rotor per joint, or 0 (include_rotor=False)"),
))
P_L1 = ARM_MODEL.offset("l")  # index constants: compile-time ints for the kernels
P_L2 = P_L1 + 1
P_A = ARM_MODEL.offset("a")
P_B = ARM_MODEL.offset("b")
P_D = ARM_MODEL.offset("d")
P_G1 = ARM_MODEL.offset("g")
P_G2 = P_G1 + 1
P_JR1 = ARM_MODEL.offset("jr")
P_JR2 = P_JR1 + 1
P_SIZE = ARM_MODEL.size

HALF_PI = 0.5 * math.pi


class UnreachableError(ValueError):
    """A Cartesian point outside the annulus the two links can reach."""


def pack_model(params: ItbotParams | None = None, include_rotor: bool = True) -> np.ndarray:
    """The dynamics of `params` as the flat vector the compiled kernels read."""
    p = params or DEFAULT_PARAMS
    r = p.robot
    gravity_on = 1.0 if r.vertical else 0.0
    P = np.zeros(P_SIZE)
    P[P_L1], P[P_L2] = r.l1, r.l2
    mp = r.payload  # a point mass at the end of link 2: like m2, at distance l2 instead of x2
    P[P_A] = r.inertia1 + r.inertia2 + r.m1 * r.x1**2 + r.m2 * (r.l1**2 + r.x2**2) + mp * (r.l1**2 + r.l2**2)
    P[P_B] = r.m2 * r.l1 * r.x2 + mp * r.l1 * r.l2
    P[P_D] = r.inertia2 + r.m2 * r.x2**2 + mp * r.l2**2
    P[P_G1] = gravity_on * r.g * (r.m1 * r.x1 + (r.m2 + mp) * r.l1)
    P[P_G2] = gravity_on * r.g * (r.m2 * r.x2 + mp * r.l2)
    if include_rotor:
        P[P_JR1] = p.joint1.reflected_inertia
        P[P_JR2] = p.joint2.reflected_inertia
    return P


# ---------------------------------------------------------------- compiled kernels (no allocation)
# The *_sc_k kernels take sin/cos of the controller angles (s1 = sin theta1, ...), so that a caller
# stepping at 50 us can rotate them incrementally instead of calling libm four times per substep;
# the angle kernels below are thin wrappers. With phi1 = theta1 + pi/2 and phi2 = theta2 + pi:
# cos phi1 = -s1, sin phi1 = c1, sin phi2 = -s2, cos phi2 = -c2, cos(phi1 + phi2) = sin(theta1 + theta2).


@njit
def fk_sc_k(P: np.ndarray, s1: float, c1: float, s2: float, c2: float) -> tuple[float, float]:
    """End-effector (x, y) in the base frame (m) from sin/cos of the joint angles."""
    s12 = s1 * c2 + c1 * s2
    c12 = c1 * c2 - s1 * s2
    return (-P[P_L1] * s1 + P[P_L2] * s12, P[P_L1] * c1 - P[P_L2] * c12)


@njit
def jacobian_sc_k(P: np.ndarray, s1: float, c1: float, s2: float, c2: float
                  ) -> tuple[float, float, float, float]:
    """d(x, y)/d(theta1, theta2) as (j11, j12, j21, j22) from sin/cos of the joint angles."""
    s12 = s1 * c2 + c1 * s2
    c12 = c1 * c2 - s1 * s2
    l1, l2 = P[P_L1], P[P_L2]
    return (-l1 * c1 + l2 * c12, l2 * c12, -l1 * s1 + l2 * s12, l2 * s12)


@njit
def mass_sc_k(P: np.ndarray, c2: float) -> tuple[float, float, float]:
    """Joint-space inertia (m11, m12, m22) from cos(theta2); reflected rotor inertia if packed."""
    cb = -P[P_B] * c2
    return (P[P_A] + 2.0 * cb + P[P_JR1], P[P_D] + cb, P[P_D] + P[P_JR2])


@njit
def _coriolis_gravity_sc_k(P: np.ndarray, s1: float, c1: float, s2: float, c2: float
                           ) -> tuple[float, float, float]:
    """The configuration's share of C dq + G: the Coriolis coefficient h (C dq = (-h (2 dq1 dq2 +
    dq2^2), h dq1^2)), link 1's gravity term g1 s1 and the gravity torque of link 2, G(q) =
    (g12 - g1 s1, g12)."""
    return -P[P_B] * s2, P[P_G1] * s1, P[P_G2] * (s1 * c2 + c1 * s2)


@njit
def bias_sc_k(P: np.ndarray, s1: float, c1: float, s2: float, c2: float, dq1: float, dq2: float
              ) -> tuple[float, float]:
    """C(q, dq) dq + G(q) from sin/cos of the joint angles."""
    h, g1s1, g12 = _coriolis_gravity_sc_k(P, s1, c1, s2, c2)
    return (-h * (2.0 * dq1 * dq2 + dq2 * dq2) - g1s1 + g12, h * dq1 * dq1 + g12)


@njit
def solve_mass_k(m11: float, m12: float, m22: float, r1: float, r2: float) -> tuple[float, float]:
    """M^-1 r for the inertia M = [[m11, m12], [m12, m22]], by the closed-form 2x2 inverse: the one
    solve shared by the forward dynamics and the controller's applied flat input."""
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    return ((m22 * r1 - m12 * r2) * inv_det, (m11 * r2 - m12 * r1) * inv_det)


@njit
def forward_dynamics_sc_k(P: np.ndarray, s1: float, c1: float, s2: float, c2: float, dq1: float,
                          dq2: float, tau1: float, tau2: float) -> tuple[float, float]:
    """Joint accelerations M^-1 (tau - C dq - G), by the closed-form 2x2 inverse."""
    m11, m12, m22 = mass_sc_k(P, c2)
    b1, b2 = bias_sc_k(P, s1, c1, s2, c2, dq1, dq2)
    return solve_mass_k(m11, m12, m22, tau1 - b1, tau2 - b2)


FrozenDynamics = tuple[float, float, float, float, float, float]


@njit
def frozen_dynamics_sc_k(P: np.ndarray, s1: float, c1: float, s2: float, c2: float) -> FrozenDynamics:
    """The configuration-dependent terms of the dynamics at one configuration, for a caller that
    holds the configuration over several steps while the velocities and torques change (the FPGA
    emulation's substeps, docs/FPGA.md "Multirate rigid body"): M^-1 as (i11, i12, i22), the
    Coriolis coefficient h and gravity G = (g1, g2); `frozen_accel_k` takes them."""
    m11, m12, m22 = mass_sc_k(P, c2)
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    h, g1s1, g12 = _coriolis_gravity_sc_k(P, s1, c1, s2, c2)
    return m22 * inv_det, -m12 * inv_det, m11 * inv_det, h, g12 - g1s1, g12


@njit
def frozen_accel_k(F: FrozenDynamics, dq1: float, dq2: float, tau1: float, tau2: float
                   ) -> tuple[float, float]:
    """Joint accelerations M^-1 (tau - C dq - G) with the configuration's terms F
    (`frozen_dynamics_sc_k`) and the velocity dependence of C dq exact: no division, no trig."""
    i11, i12, i22, h, g1, g2 = F
    r1 = tau1 + h * (2.0 * dq1 * dq2 + dq2 * dq2) - g1
    r2 = tau2 - h * dq1 * dq1 - g2
    return i11 * r1 + i12 * r2, i12 * r1 + i22 * r2


@njit
def fk_k(P: np.ndarray, q1: float, q2: float) -> tuple[float, float]:
    """End-effector (x, y) in the base frame (m)."""
    return fk_sc_k(P, math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2))


@njit
def jacobian_k(P: np.ndarray, q1: float, q2: float) -> tuple[float, float, float, float]:
    """d(x, y)/d(theta1, theta2) as (j11, j12, j21, j22)."""
    return jacobian_sc_k(P, math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2))


@njit
def mass_k(P: np.ndarray, q2: float) -> tuple[float, float, float]:
    """Joint-space inertia (m11, m12, m22), reflected rotor inertia included if packed."""
    return mass_sc_k(P, math.cos(q2))


@njit
def bias_k(P: np.ndarray, q1: float, q2: float, dq1: float, dq2: float) -> tuple[float, float]:
    """C(q, dq) dq + G(q): everything in the dynamics that is not M ddq."""
    return bias_sc_k(P, math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2), dq1, dq2)


@njit
def forward_dynamics_k(P: np.ndarray, q1: float, q2: float, dq1: float, dq2: float,
                       tau1: float, tau2: float) -> tuple[float, float]:
    """Joint accelerations M^-1 (tau - C dq - G), by the closed-form 2x2 inverse."""
    return forward_dynamics_sc_k(P, math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2), dq1, dq2,
                                 tau1, tau2)


@njit
def inverse_dynamics_k(P: np.ndarray, q1: float, q2: float, dq1: float, dq2: float,
                       ddq1: float, ddq2: float) -> tuple[float, float]:
    """Joint torques M ddq + C dq + G."""
    m11, m12, m22 = mass_k(P, q2)
    b1, b2 = bias_k(P, q1, q2, dq1, dq2)
    return (m11 * ddq1 + m12 * ddq2 + b1, m12 * ddq1 + m22 * ddq2 + b2)


# ---------------------------------------------------------------- public NumPy API


def _vec(q: ArrayLike, name: str = "q") -> np.ndarray:
    arr = np.asarray(q, dtype=float)
    if arr.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {arr.shape}")
    return arr


def forward_kinematics(q: ArrayLike, params: ItbotParams | None = None) -> np.ndarray:
    """End-effector position (x, y) in metres for joint angles q (rad)."""
    q = _vec(q)
    return np.array(fk_k(pack_model(params), q[0], q[1]))


def jacobian(q: ArrayLike, params: ItbotParams | None = None) -> np.ndarray:
    """2x2 Jacobian d(x, y)/dq."""
    q = _vec(q)
    return np.array(jacobian_k(pack_model(params), q[0], q[1])).reshape(2, 2)


def inverse_kinematics(xy: ArrayLike, elbow: int = 1, params: ItbotParams | None = None) -> np.ndarray:
    """Joint angles reaching (x, y). elbow=+1 gives theta2 in [0, pi], elbow=-1 theta2 in [-pi, 0].

    Raises UnreachableError when the point lies outside the links' annulus |l1-l2| <= r <= l1+l2.
    """
    x, y = _vec(xy, "xy")
    if elbow not in (1, -1):
        raise ValueError(f"elbow must be +1 or -1, got {elbow!r}")
    r = (params or DEFAULT_PARAMS).robot
    l1, l2 = r.l1, r.l2
    dist = math.hypot(x, y)
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if not math.isfinite(c2) or c2 > 1.0 + 1e-12 or c2 < -1.0 - 1e-12:
        raise UnreachableError(
            f"point ({x:.4f}, {y:.4f}) m is unreachable: distance {dist:.4f} m outside "
            f"[{abs(l1 - l2):.4f}, {l1 + l2:.4f}] m")
    c2 = min(1.0, max(-1.0, c2))
    phi2 = -elbow * math.acos(c2)
    phi1 = math.atan2(y, x) - math.atan2(l2 * math.sin(phi2), l1 + l2 * math.cos(phi2))
    theta1 = (phi1 - HALF_PI + math.pi) % (2.0 * math.pi) - math.pi
    return np.array([theta1, phi2 + elbow * math.pi])


def rest_pose(params: ItbotParams | None = None) -> np.ndarray:
    """Joint angles (rad) of the rest (home) pose: the handle at ([robot] rest_x, rest_y), elbow +1.
    The simulated plants start there and `home` returns there."""
    r = (params or DEFAULT_PARAMS).robot
    return inverse_kinematics((r.rest_x, r.rest_y), 1, params)


def mass_matrix(q: ArrayLike, params: ItbotParams | None = None) -> np.ndarray:
    """Rigid-body joint-space inertia M(q) (kg m^2), without the motors' reflected inertia."""
    q = _vec(q)
    m11, m12, m22 = mass_k(pack_model(params, include_rotor=False), q[1])
    return np.array([[m11, m12], [m12, m22]])


def reflected_inertia(params: ItbotParams | None = None) -> np.ndarray:
    """Diagonal rotor inertia N^2 J_rotor per joint, added to M by plant and (default) controller."""
    p = params or DEFAULT_PARAMS
    return np.array([p.joint1.reflected_inertia, p.joint2.reflected_inertia])


def coriolis(q: ArrayLike, dq: ArrayLike, params: ItbotParams | None = None) -> np.ndarray:
    """The Coriolis/centrifugal vector C(q, dq) dq (N m)."""
    q, dq = _vec(q), _vec(dq, "dq")
    P = pack_model(params)
    P[P_G1] = P[P_G2] = 0.0
    return np.array(bias_k(P, q[0], q[1], dq[0], dq[1]))


def coriolis_matrix(q: ArrayLike, dq: ArrayLike, params: ItbotParams | None = None) -> np.ndarray:
    """C(q, dq) from the Christoffel symbols, the factorisation for which dM/dt - 2C is skew."""
    q, dq = _vec(q), _vec(dq, "dq")
    P = pack_model(params)
    h = P[P_B] * math.sin(q[1] + math.pi)
    return np.array([[-h * dq[1], -h * (dq[0] + dq[1])], [h * dq[0], 0.0]])


def gravity(q: ArrayLike, params: ItbotParams | None = None) -> np.ndarray:
    """Gravity torques G(q) (N m); zero for horizontal mounting."""
    q = _vec(q)
    return np.array(bias_k(pack_model(params), q[0], q[1], 0.0, 0.0))


def inverse_dynamics(q: ArrayLike, dq: ArrayLike, ddq: ArrayLike, params: ItbotParams | None = None,
                     include_rotor: bool = True) -> np.ndarray:
    """Joint torques needed for accelerations ddq: M ddq + C dq + G."""
    q, dq, ddq = _vec(q), _vec(dq, "dq"), _vec(ddq, "ddq")
    return np.array(inverse_dynamics_k(pack_model(params, include_rotor), q[0], q[1], dq[0], dq[1],
                                       ddq[0], ddq[1]))


def forward_dynamics(q: ArrayLike, dq: ArrayLike, tau: ArrayLike, params: ItbotParams | None = None,
                     include_rotor: bool = True) -> np.ndarray:
    """Joint accelerations under torques tau: M^-1 (tau - C dq - G)."""
    q, dq, tau = _vec(q), _vec(dq, "dq"), _vec(tau, "tau")
    return np.array(forward_dynamics_k(pack_model(params, include_rotor), q[0], q[1], dq[0], dq[1],
                                       tau[0], tau[1]))


def energy(q: ArrayLike, dq: ArrayLike, params: ItbotParams | None = None,
           include_rotor: bool = True) -> float:
    """Kinetic plus potential energy (J); conserved in free, frictionless motion."""
    q, dq = _vec(q), _vec(dq, "dq")
    P = pack_model(params, include_rotor)
    m11, m12, m22 = mass_k(P, q[1])
    kinetic = 0.5 * (m11 * dq[0] ** 2 + 2.0 * m12 * dq[0] * dq[1] + m22 * dq[1] ** 2)
    phi1 = q[0] + HALF_PI
    potential = P[P_G1] * math.sin(phi1) + P[P_G2] * math.sin(phi1 + q[1] + math.pi)
    return float(kinetic + potential)
