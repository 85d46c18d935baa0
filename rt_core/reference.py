"""Plain NumPy reference of the control step: full 8x8 DFK matrices, np.linalg, no structure exploited.

It exists to check `rt_core.control.control_step` (tests demand agreement to 1e-9 over long random
sequences) and to show what the compiled, block-split step saves (`benchmark`, `python -m
rt_core.reference`). It is built from the configuration and the parameters, not from the packed K,
so a packing mistake cannot hide in both.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import ArrayLike

from model.arm import bias_k, mass_k, pack_model
from model.jit import njit
from model.params import DEFAULT_PARAMS, ItbotParams
from rt_core.control import (
    FRICTION_EPS,
    O_SIZE,
    ControllerConfig,
    control_step,
    new_controller_state,
    pack_controller,
    preset,
)

# state order x = [th1, dth1, th2, dth2, d1, dd1, d2, dd2], z = [th1, th2]
_TH = (0, 2)
_DTH = (1, 3)
_D = (4, 6)
_DD = (5, 7)


def extended_model() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous (Ae, Be, Ce) of the extended flat model, 8x8, 8x2 and 2x8 (docs/CONTROL.md section 2)."""
    Ae = np.zeros((8, 8))
    Be = np.zeros((8, 2))
    Ce = np.zeros((2, 8))
    for j in range(2):
        Ae[_TH[j], _DTH[j]] = 1.0  # th' = dth
        Ae[_DTH[j], _D[j]] = 1.0  # dth' = vartheta + d
        Ae[_D[j], _DD[j]] = 1.0  # d' = dd  (dd' = 0 + noise)
        Be[_DTH[j], j] = 1.0
        Ce[j, _TH[j]] = 1.0
    return Ae, Be, Ce


def discretise(Ae: np.ndarray, Be: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH (Ad, Bd) by the exponential series, exact after four terms since Ae^4 = 0."""
    Ad = np.eye(8)
    G = np.eye(8) * dt
    term = np.eye(8)
    for k in range(1, 4):
        term = term @ Ae * (dt / k)
        Ad = Ad + term
        G = G + term * (dt / (k + 1))
    return Ad, G @ Be


class ReferenceController:
    """The control step of `rt_core.control` in readable NumPy; `step` returns the O_* record."""

    def __init__(self, config: ControllerConfig, params: ItbotParams | None = None,
                 q0: ArrayLike = (0.0, 0.0), dq0: ArrayLike | None = None) -> None:
        p = params or DEFAULT_PARAMS
        config.validate()
        self.config = config
        self.Ae, self.Be, self.C = extended_model()
        self.Ad, self.Bd = discretise(self.Ae, self.Be, p.timing.rt_dt)
        self.Q = np.diag(config.q)
        self.R = np.diag(config.r)
        self.kp = np.array(config.kp)
        self.kd = np.array(config.kd)
        self.model = pack_model(p, config.include_rotor)
        self.tau_max = np.array([j.current_limit_peak * j.torque_per_amp for j in p.joints])
        self.torque_per_amp = np.array([j.direction * j.torque_per_amp for j in p.joints])
        on = config.friction_comp
        self.viscous = np.array([j.viscous_friction if on else 0.0 for j in p.joints])
        self.coulomb = np.array([j.coulomb_friction if on else 0.0 for j in p.joints])
        q0 = np.asarray(q0, dtype=float)
        dq0 = np.zeros(2) if dq0 is None else np.asarray(dq0, dtype=float)
        self.x = np.zeros(8)
        self.x[list(_TH)] = q0
        self.x[list(_DTH)] = dq0
        self.P = np.diag(config.p0)

    def step(self, q_meas: ArrayLike, dq_meas: ArrayLike, ref: ArrayLike, torque_on: bool = True
             ) -> np.ndarray:
        """One cycle; same inputs and output layout as `control_step`."""
        z = np.asarray(q_meas, dtype=float)
        dq_meas = np.asarray(dq_meas, dtype=float)
        ref = np.asarray(ref, dtype=float).reshape(2, 3)
        # measurement update
        innov = z - self.C @ self.x
        Kg = self.P @ self.C.T @ np.linalg.inv(self.C @ self.P @ self.C.T + self.R)
        self.x = self.x + Kg @ innov
        self.P = self.P - Kg @ self.C @ self.P
        q_hat, dq_hat, d_hat = self.x[list(_TH)], self.x[list(_DTH)], self.x[list(_D)]
        # control law
        if self.config.kind == "fbc_dfk":
            q, dq, comp = q_hat, dq_hat, d_hat
        else:
            measured = np.isfinite(dq_meas)
            q = np.where(measured, z, q_hat)
            dq = np.where(measured, dq_meas, dq_hat)
            comp = np.zeros(2)
        vt = ref[:, 2] + self.kd * (ref[:, 1] - dq) + self.kp * (ref[:, 0] - q) - comp
        m11, m12, m22 = mass_k(self.model, q[1])
        M = np.array([[m11, m12], [m12, m22]])
        v = ref[:, 1]
        friction = self.viscous * v + self.coulomb * v / np.sqrt(v**2 + FRICTION_EPS**2)
        bias = np.array(bias_k(self.model, q[0], q[1], dq[0], dq[1])) + friction
        tau_raw = M @ vt + bias
        finite = np.isfinite(tau_raw)
        safe = np.where(finite, tau_raw, 0.0)  # a non-finite request becomes zero torque
        tau_max = self.tau_max if torque_on else np.zeros(2)
        tau = np.clip(safe, -tau_max, tau_max)
        sat = (~finite | (np.abs(safe) > tau_max)).astype(float) if torque_on else np.zeros(2)
        vt_applied = np.linalg.solve(M, tau - bias)
        # time update with the flat input actually applied
        self.x = self.Ad @ self.x + self.Bd @ vt_applied
        self.P = self.Ad @ self.P @ self.Ad.T + self.Q
        trig = [np.sin(q_hat[0]), np.cos(q_hat[0]), np.sin(q_hat[1]), np.cos(q_hat[1])]
        return np.concatenate([tau, tau / self.torque_per_amp, q_hat, dq_hat, d_hat, vt_applied, innov,
                               sat, tau_raw, trig])



def steady_state_gain(config: ControllerConfig, dt: float, max_iter: int = 200_000) -> np.ndarray:
    """The 8x2 measurement-update gain the filter converges to (Riccati recursion iterated)."""
    Ae, Be, C = extended_model()
    Ad, _ = discretise(Ae, Be, dt)
    Q, R = np.diag(config.q), np.diag(config.r)
    P = np.diag(config.p0)
    for _ in range(max_iter):
        Kg = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        P_next = Ad @ (P - Kg @ C @ P) @ Ad.T + Q
        if np.all(np.abs(P_next - P) <= 1e-13 * np.abs(P) + 1e-300):
            return Kg
        P = P_next
    raise RuntimeError("steady_state_gain: the Riccati recursion did not converge")


def disturbance_response(config: ControllerConfig, omega: float, params: ItbotParams | None = None
                         ) -> np.ndarray:
    """Complex gain d_hat / d of the steady-state filter, per joint, for d = e^(j omega t).

    With vartheta = 0 the joint angle is exactly theta = -d / omega^2, so the sampled measurement is
    known and the filter (an LTI system in steady state) gives d_hat+(k) = H d(kT). |H| = 1 and
    angle 0 means a perfect estimate; the paper's literal covariances give about 1.3 and -68 deg at
    1 rad/s (docs/CONTROL.md).
    """
    dt = (params or DEFAULT_PARAMS).timing.rt_dt
    Ae, Be, C = extended_model()
    Ad, _ = discretise(Ae, Be, dt)
    L = steady_state_gain(config, dt)
    I_LC = np.eye(8) - L @ C
    zeta = np.exp(1j * omega * dt)
    # z(k) = Z e^(j omega k T):  x-(k) = X- e^(j omega k T)  with  X- = (zeta I - Ad (I - L C))^-1 Ad L Z
    Z = np.eye(2) * (-1.0 / omega**2)
    X_minus = np.linalg.solve(zeta * np.eye(8) - Ad @ I_LC, Ad @ L @ Z)
    X_plus = I_LC @ X_minus + L @ Z
    return np.array([X_plus[_D[0], 0], X_plus[_D[1], 1]])

@njit
def _compiled_loop(K: np.ndarray, S: np.ndarray, q: np.ndarray, dq: np.ndarray, ref: np.ndarray,
                   out: np.ndarray, n: int) -> None:
    """n control steps inside compiled code: the cost the offline simulator pays per RT cycle."""
    for _ in range(n):
        control_step(K, S, q, dq, ref, True, out)


def benchmark(n: int = 200_000, n_reference: int = 5_000, kind: str = "fbc_dfk") -> dict[str, float]:
    """Seconds per control step: compiled in a compiled loop, compiled from Python, NumPy reference."""
    config = preset("tuned", kind=kind)
    K = pack_controller(config)
    S = new_controller_state(config, (0.1, 0.2))
    q = np.array([0.1, 0.2])
    dq = np.full(2, math.nan)
    ref = np.array([0.1, 0.0, 0.0, 0.2, 0.0, 0.0])
    out = np.zeros(O_SIZE)
    _compiled_loop(K, S, q, dq, ref, out, 10)  # compile / load the cache
    control_step(K, S, q, dq, ref, True, out)

    def best(fn: object, count: int) -> float:
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            fn(count)
            times.append((time.perf_counter() - t0) / count)
        return min(times)

    def from_python(count: int) -> None:
        for _ in range(count):
            control_step(K, S, q, dq, ref, True, out)

    ctrl = ReferenceController(config, q0=(0.1, 0.2))

    def reference(count: int) -> None:
        for _ in range(count):
            ctrl.step(q, dq, ref)

    result = {
        "compiled_in_loop_s": best(lambda c: _compiled_loop(K, S, q, dq, ref, out, c), n),
        "compiled_from_python_s": best(from_python, n // 10),
        "reference_numpy_s": best(reference, n_reference),
    }
    result["speedup_vs_reference"] = result["reference_numpy_s"] / result["compiled_from_python_s"]
    return result


if __name__ == "__main__":
    for key, value in benchmark().items():
        print(f"{key:24s} {value * 1e6:10.3f} us" if key.endswith("_s") else f"{key:24s} {value:10.1f} x")
