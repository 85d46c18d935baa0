"""Joint torque <-> motor current through the gearbox, and hall counts -> joint angle, shared by the
RT step and every plant.

The FPGA tier's current loop and a CAN drive's torque mode both want the motor side; the controller
works in joint torque. `pack_actuation` holds what the conversion needs so that it is written once.
The hall counts the FPGA reports mean one angle everywhere (`hall_angle`; compiled: `hall_angle_k`):
the in-process plant and the FPGA-sim process's RT side both read them through it.
"""

from __future__ import annotations

import numpy as np

from model.jit import njit
from model.params import DEFAULT_PARAMS, ItbotParams
from wire.layout import Field, Layout

# The packed conversion constants A (pack_actuation), per joint (joint 2 at the joint-1 index + 1).
ACTUATION_CONSTANTS = Layout("actuation constants A", (
    Field("tpa", 2, "N*m/A", "joint torque per motor ampere, kt * N * efficiency"),
    Field("dir", 2, "-", "wiring direction, +1 or -1: motor current = DIR tau / TPA"),
    Field("imax", 2, "A", "peak current limit"),
    Field("taumax", 2, "N*m", "joint torque at the peak current limit, IMAX * TPA"),
))
A_TPA1 = ACTUATION_CONSTANTS.offset("tpa")
A_TPA2 = A_TPA1 + 1
A_DIR1 = ACTUATION_CONSTANTS.offset("dir")
A_DIR2 = A_DIR1 + 1
A_IMAX1 = ACTUATION_CONSTANTS.offset("imax")
A_IMAX2 = A_IMAX1 + 1
A_TAUMAX1 = ACTUATION_CONSTANTS.offset("taumax")
A_TAUMAX2 = A_TAUMAX1 + 1
A_SIZE = ACTUATION_CONSTANTS.size


def pack_actuation(params: ItbotParams | None = None) -> np.ndarray:
    """Conversion constants of both joints as the flat vector the kernels read."""
    p = params or DEFAULT_PARAMS
    A = np.zeros(A_SIZE)
    for k, j in enumerate(p.joints):
        A[A_TPA1 + k] = j.torque_per_amp
        A[A_DIR1 + k] = j.direction
        A[A_IMAX1 + k] = j.current_limit_peak
        A[A_TAUMAX1 + k] = j.current_limit_peak * j.torque_per_amp
    return A


@njit
def torque_to_current_k(A: np.ndarray, tau1: float, tau2: float) -> tuple[float, float]:
    """Motor current setpoints (A, motor sign) for joint torques (N m); not limited here."""
    return (A[A_DIR1] * tau1 / A[A_TPA1], A[A_DIR2] * tau2 / A[A_TPA2])


@njit
def current_to_torque_k(A: np.ndarray, i1: float, i2: float) -> tuple[float, float]:
    """Joint torques (N m) produced by motor currents (A, motor sign)."""
    return (A[A_DIR1] * i1 * A[A_TPA1], A[A_DIR2] * i2 * A[A_TPA2])


def hall_angle(count: float, rad_per_count: float) -> float:
    """The joint angle (rad) a hall count stands for: the middle of its bin. The FPGA counts
    floor(q / rad_per_count) (`rad_per_count` signed by the wiring direction: fpga_sim.process), so
    the angle is within half a count of (count + 1/2) x rad_per_count."""
    return (count + 0.5) * rad_per_count


# the same formula compiled for the kernels; Python callers use `hall_angle` (a call into a compiled
# function from Python costs about 1 us, the arithmetic itself nanoseconds)
hall_angle_k = njit(hall_angle)
