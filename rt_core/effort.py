"""The patient's effort from the DFK: interaction torque per joint and handle force, without a sensor.

The DFK's lumped disturbance d_hat (rad/s^2, docs/CONTROL.md) is everything the flat model does not
explain; on a rehabilitation robot most of it is the patient. Inverting the model gives the torque
the hand applies (sign convention of docs/ARCHITECTURE.md: positive drives the robot):

    tau_h = M(q) ddq_hat + C(q, dq) dq + G(q) + F(dq) - tau_motor,      ddq_hat = vartheta_applied + d_hat

with (q, dq) the filter's posterior, M, C, G the model of `E_MODEL` (the controller's, or one
identified without the patient, `identify_model`), F the identified joint friction at the estimated
speed, tau_motor the torque the cycle commanded. With the controller's own model this is
M d_hat + F(dq_hat) - F_ff(dq_ref): the controller's friction feed-forward explains part of what it
commanded, the friction at the real speed is what the joint took. The handle force is
f_h = J(q)^-T tau_h (base frame, N).

The DFK's d_hat rings (its d -> d_hat response is a 4th-order Butterworth pattern with a zero, that
peaks at ~2x near 50 rad/s, docs/CONTROL.md) and carries the hall-count noise. The raw torque goes
through an equaliser, a second-order section (s^2 + 2 depth zeta w s + w^2) / (s^2 + 2 zeta w s + w^2)
whose dip of `equaliser_depth` (~1 / the DFK's peak) at `equaliser_frequency` flattens that peak
without the phase lag a low-pass puts on a 5 Hz tremor, then one first-order stage at
`smoothing_bandwidth` against the noise. Both have unit gain at rest (a steady push reads exactly).
Uncertainty: the filter's own variance of d (its covariance, prior of the next cycle, so
slightly conservative) mapped through M and J^-T: Cov tau = M diag(P_d1, P_d2) M, Cov f = J^-T Cov
tau J^-1; the 1-sigma of each component is reported. It is what the filter believes under its
random-walk model of d, not a bound on the model error (docs/THERAPY.md compares it with the error).

`effort_step_k` is called once per RT cycle (rt_core.cycle, itbot.sim); it never allocates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from model.arm import P_G1, P_G2, P_SIZE, bias_sc_k, jacobian_sc_k, mass_sc_k, pack_model
from model.jit import njit, njit_inline
from model.params import DEFAULT_PARAMS, ItbotParams, param_field
from rt_core.control import O_DHAT, O_DQHAT, O_TAU, O_TRIG, O_VT, control_step
from rt_core.dfk import S_P
from wire.layout import Field, Layout

# E: constants of the estimate.
EFFORT_CONSTANTS = Layout("patient-effort constants E", (
    Field("model", P_SIZE, "-", "the model the estimate inverts (model.arm.ARM_MODEL)"),
    Field("fv", 2, "N*m*s/rad", "viscous joint friction"),
    Field("fc", 2, "N*m", "Coulomb joint friction"),
    Field("feps", 1, "rad/s", "Coulomb regularisation speed of the estimate"),
    Field("alpha", 1, "-", "per-cycle gain of the first-order smoothing stage, 1 - exp(-w T)"),
    Field("eq", 5, "-", "the equaliser's discrete section b0, b1, b2, a1, a2 (a0 = 1)"),
    Field("detmin", 1, "m^2", "|det J| below which the handle force is not reported"),
))
E_MODEL = EFFORT_CONSTANTS.offset("model")
E_FV = EFFORT_CONSTANTS.offset("fv")
E_FC = EFFORT_CONSTANTS.offset("fc")
E_FEPS = EFFORT_CONSTANTS.offset("feps")
E_ALPHA = EFFORT_CONSTANTS.offset("alpha")
E_EQ = EFFORT_CONSTANTS.offset("eq")
E_DETMIN = EFFORT_CONSTANTS.offset("detmin")
E_SIZE = EFFORT_CONSTANTS.size

# W: state of the equaliser and the smoothing stage (per joint) and whether they are seeded.
EFFORT_STATE = Layout("patient-effort smoothing state W", (
    Field("eq", 4, "N*m", "the equaliser's two states (transposed direct form II) of joint 1, then joint 2"),
    Field("smooth", 2, "N*m", "the first-order stage = the reported joint torque"),
    Field("seeded", 1, "-", "1 once the stages hold a value"),
))
W_EQ = EFFORT_STATE.offset("eq")
W_SMOOTH = EFFORT_STATE.offset("smooth")
W_SEEDED = EFFORT_STATE.offset("seeded")
W_SIZE = EFFORT_STATE.size

# eff (out): one record per cycle.
EFFORT_OUT = Layout("patient-effort estimate EF", (
    Field("tau", 2, "N*m", "patient torque per joint, smoothed"),
    Field("tau_sd", 2, "N*m", "its 1-sigma from the filter covariance"),
    Field("f", 2, "N", "handle force, base frame; NaN near a singularity"),
    Field("f_sd", 2, "N", "its 1-sigma"),
))
EF_TAU = EFFORT_OUT.offset("tau")
EF_TAU_SD = EFFORT_OUT.offset("tau_sd")
EF_F = EFFORT_OUT.offset("f")
EF_F_SD = EFFORT_OUT.offset("f_sd")
EF_SIZE = EFFORT_OUT.size


@dataclass(frozen=True)
class EffortConfig:
    """Settings of the patient-effort estimate (units and sources per field)."""

    smoothing_bandwidth: float = param_field(
        100.0, "rad/s", "measured (docs/THERAPY.md): one first-order stage after the equaliser; 80-130 rad/s "
        "gave the smallest RMS error on the simple and repetitive tasks at full fidelity (noise above the "
        "voluntary forces' < 2 Hz and a 5 Hz tremor)")
    equaliser_frequency: float = param_field(
        70.0, "rad/s", "measured (docs/THERAPY.md): centre of the equaliser's dip; 50-90 rad/s all within "
        "0.01 N on the repetitive task; the DFK's response peaks at ~50 rad/s (2.09x)")
    equaliser_depth: float = param_field(
        0.48, "-", "the equaliser's gain at its centre, about 1 / the DFK's peak gain 2.09 "
        "(rt_core.reference.disturbance_response); 1 = no equaliser (a plain first-order stage)")
    equaliser_damping: float = param_field(
        1.6, "-", "measured (docs/THERAPY.md): damping of the equaliser's poles (its width); 1.2-2.5 within "
        "0.01 N on the repetitive task")
    friction_speed: float = param_field(
        0.05, "rad/s", "assumption: below this estimated speed the Coulomb friction is taken as "
        "proportional (the estimate's speed noise is ~0.01-0.03 rad/s; static friction is unknown)")
    gravity_correction1: float = param_field(
        0.0, "N*m", "identified (`identify_gravity`, an unloaded pass): added to the model's joint-1 "
        "gravity amplitude g (m1 x1 + m2 l1); 0 = the nominal model")
    gravity_correction2: float = param_field(
        0.0, "N*m", "identified: added to the model's g m2 x2; 0 = the nominal model")
    min_jacobian_det: float = param_field(
        1e-3, "m^2", "assumption: det J = l1 l2 sin theta2 smaller than this in magnitude (theta2 within "
        "~0.8 deg of the fold, 0.075 m^2 at 90 deg) makes J^-T amplify torque noise 75x; no force is "
        "reported")

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"effort {f.name} = {v!r}: must be a finite number")
            if v <= 0 and not f.name.startswith("gravity_correction"):
                raise ValueError(f"effort {f.name} = {v!r}: must be > 0")
        if self.equaliser_depth > 1.0:
            raise ValueError(f"effort equaliser_depth = {self.equaliser_depth!r}: must be in (0, 1] (a dip, "
                             "1 = none)")


def equaliser_section(config: EffortConfig, dt: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of the equaliser at period dt: the continuous section
    (s^2 + 2 depth zeta w s + w^2) / (s^2 + 2 zeta w s + w^2) by the bilinear transform with the
    frequency prewarped at w (the dip's depth and place exact). Unit gain at rest."""
    w, zeta, depth = config.equaliser_frequency, config.equaliser_damping, config.equaliser_depth
    k = w / math.tan(w * dt / 2.0)  # prewarped 2/dt

    def z_coefficients(damping: float) -> tuple[float, float, float]:  # of s^2 + 2 damping w s + w^2
        c = 2.0 * damping * w * k
        return (k * k + c + w * w, 2.0 * (w * w - k * k), k * k - c + w * w)

    num, den = z_coefficients(depth * zeta), z_coefficients(zeta)
    return (num[0] / den[0], num[1] / den[0], num[2] / den[0], den[1] / den[0], den[2] / den[0])


def pack_effort(params: ItbotParams | None = None, config: EffortConfig | None = None,
                model: np.ndarray | None = None, friction: bool = True) -> np.ndarray:
    """E for `effort_step_k`: the model (default: `params`' with the rotor inertia, as the
    controller's), the joint friction of `params` (none with friction=False: a frictionless plant),
    the smoothing gain for the RT period."""
    p = params or DEFAULT_PARAMS
    c = config or EffortConfig()
    E = np.zeros(E_SIZE)
    E[E_MODEL:E_MODEL + P_SIZE] = pack_model(p, include_rotor=True) if model is None else model
    if p.robot.vertical:
        E[E_MODEL + P_G1] += c.gravity_correction1
        E[E_MODEL + P_G2] += c.gravity_correction2
    if friction:
        E[E_FV:E_FV + 2] = [j.viscous_friction for j in p.joints]
        E[E_FC:E_FC + 2] = [j.coulomb_friction for j in p.joints]
    E[E_FEPS] = c.friction_speed
    E[E_ALPHA] = 1.0 - math.exp(-c.smoothing_bandwidth * p.timing.rt_dt)
    E[E_EQ:E_EQ + 5] = equaliser_section(c, p.timing.rt_dt)
    E[E_DETMIN] = c.min_jacobian_det
    return E


def new_effort_state() -> np.ndarray:
    """W at start: unseeded (the first estimate seeds both stages)."""
    return np.zeros(W_SIZE)


@njit
def _friction(E: np.ndarray, j: int, v: float) -> float:
    eps = E[E_FEPS]
    return E[E_FV + j] * v + E[E_FC + j] * v / math.sqrt(v * v + eps * eps)


@njit
def _smooth(E: np.ndarray, W: np.ndarray, j: int, x: float, seeded: bool) -> float:
    """Joint j's raw torque x through the equaliser (transposed direct form II) and the first-order
    stage; not `seeded`: both start at rest at x (the section's steady state for a constant input)."""
    b0, b1, b2, a1, a2 = E[E_EQ], E[E_EQ + 1], E[E_EQ + 2], E[E_EQ + 3], E[E_EQ + 4]
    s = W_EQ + 2 * j
    if not seeded:
        W[s] = (1.0 - b0) * x
        W[s + 1] = (b2 - a2) * x
        W[W_SMOOTH + j] = x
    y = b0 * x + W[s]
    W[s] = b1 * x - a1 * y + W[s + 1]
    W[s + 1] = b2 * x - a2 * y
    W[W_SMOOTH + j] += E[E_ALPHA] * (y - W[W_SMOOTH + j])
    return W[W_SMOOTH + j]


@njit_inline
def effort_step_k(E: np.ndarray, S: np.ndarray, out: np.ndarray, W: np.ndarray, eff: np.ndarray,
                  ready: bool) -> None:
    """One cycle of the estimate from the control step's `out` (O_* layout) and the filter state S
    after that step; writes eff (EF_* layout), updates W. Not `ready` (the filter has not started)
    or a non-finite input: NaN, and the smoother is unseeded so a restarted filter starts afresh."""
    P = E[E_MODEL:E_MODEL + P_SIZE]
    dq1, dq2 = out[O_DQHAT], out[O_DQHAT + 1]
    a1 = out[O_VT] + out[O_DHAT]
    a2 = out[O_VT + 1] + out[O_DHAT + 1]
    # sin/cos of the posterior angles qhat, as the control step computed them for its own model
    s1, c1, s2, c2 = out[O_TRIG], out[O_TRIG + 1], out[O_TRIG + 2], out[O_TRIG + 3]
    m11, m12, m22 = mass_sc_k(P, c2)
    b1, b2 = bias_sc_k(P, s1, c1, s2, c2, dq1, dq2)
    raw1 = m11 * a1 + m12 * a2 + b1 + _friction(E, 0, dq1) - out[O_TAU]
    raw2 = m12 * a1 + m22 * a2 + b2 + _friction(E, 1, dq2) - out[O_TAU + 1]
    if not (ready and math.isfinite(raw1) and math.isfinite(raw2)):
        W[W_SEEDED] = 0.0
        for i in range(EF_SIZE):
            eff[i] = math.nan
        return
    seeded = W[W_SEEDED] != 0.0
    W[W_SEEDED] = 1.0
    t1 = _smooth(E, W, 0, raw1, seeded)
    t2 = _smooth(E, W, 1, raw2, seeded)
    # Cov tau = M diag(v1, v2) M (M symmetric), v_j = the filter's variance of d_j (rad/s^2)^2
    v1 = max(S[S_P + 10], 0.0)
    v2 = max(S[S_P + 16 + 10], 0.0)
    c11 = m11 * m11 * v1 + m12 * m12 * v2
    c12 = m11 * m12 * v1 + m12 * m22 * v2
    c22 = m12 * m12 * v1 + m22 * m22 * v2
    eff[EF_TAU] = t1
    eff[EF_TAU + 1] = t2
    eff[EF_TAU_SD] = math.sqrt(c11)
    eff[EF_TAU_SD + 1] = math.sqrt(c22)
    # f = J^-T tau: J^T = [[j11, j21], [j12, j22]], inverse = [[j22, -j21], [-j12, j11]] / det
    j11, j12, j21, j22 = jacobian_sc_k(P, s1, c1, s2, c2)
    det = j11 * j22 - j12 * j21
    if abs(det) < E[E_DETMIN]:
        for i in range(EF_F, EF_SIZE):
            eff[i] = math.nan
        return
    r11, r12, r21, r22 = j22 / det, -j21 / det, -j12 / det, j11 / det  # rows of J^-T
    eff[EF_F] = r11 * t1 + r12 * t2
    eff[EF_F + 1] = r21 * t1 + r22 * t2
    eff[EF_F_SD] = math.sqrt(max(r11 * r11 * c11 + 2.0 * r11 * r12 * c12 + r12 * r12 * c22, 0.0))
    eff[EF_F_SD + 1] = math.sqrt(max(r21 * r21 * c11 + 2.0 * r21 * r22 * c12 + r22 * r22 * c22, 0.0))



def identify_gravity(q_hat: np.ndarray, tau_patient: np.ndarray, config: EffortConfig | None = None,
                     skip: int = 500) -> EffortConfig:
    """`config` with the gravity corrections fitted to an unloaded pass (nobody on the handle).

    Unloaded, the estimated patient torque is the model's error; for therapy speeds that is mostly
    gravity, i.e. the masses and centres of mass, which are linear in the two amplitudes of the
    model (G1 = g (m1 x1 + m2 l1), G2 = g m2 x2; torques -G1 sin th1 + G2 sin(th1 + th2) and
    G2 sin(th1 + th2)). Least squares of the logged estimate on those regressors (rows after `skip`,
    the filter's start-up) gives the corrections that make the unloaded estimate zero on average.
    q_hat, tau_patient: (N, 2) rad and N m, estimated with `config`. Raises ValueError when the pass
    does not move joint 1 and the sum th1 + th2 independently enough to tell them apart."""
    c = config or EffortConfig()
    q = np.asarray(q_hat, float)[skip:]
    tau = np.asarray(tau_patient, float)[skip:]
    keep = np.all(np.isfinite(tau), axis=1) & np.all(np.isfinite(q), axis=1)
    q, tau = q[keep], tau[keep]
    if q.shape[0] < 100:
        raise ValueError(f"identify_gravity: {q.shape[0]} usable samples, need >= 100")
    s1, s12 = np.sin(q[:, 0]), np.sin(q[:, 0] + q[:, 1])
    Y = np.zeros((2 * q.shape[0], 2))
    Y[0::2, 0], Y[0::2, 1], Y[1::2, 1] = -s1, s12, s12
    cond = np.linalg.cond(Y)
    if not cond < 1e3:
        raise ValueError(f"identify_gravity: the pass does not excite both gravity terms "
                         f"(condition {cond:.3g})")
    delta, *_ = np.linalg.lstsq(Y, -tau.ravel(), rcond=None)
    return replace(c, gravity_correction1=c.gravity_correction1 + float(delta[0]),
                   gravity_correction2=c.gravity_correction2 + float(delta[1]))


@njit
def _timed_loop(K: np.ndarray, S: np.ndarray, E: np.ndarray, W: np.ndarray, q: np.ndarray, dq: np.ndarray,
                ref: np.ndarray, out: np.ndarray, eff: np.ndarray, n: int, with_effort: bool) -> None:
    for k in range(n):
        q[0] = 0.1 + 1e-6 * (k % 7)  # a changing measurement, so nothing is hoisted out of the loop
        control_step(K, S, q, dq, ref, True, out)
        if with_effort:
            effort_step_k(E, S, out, W, eff, True)


def benchmark(n: int = 200_000) -> dict[str, float]:
    """Seconds per cycle of the control step alone and with the effort estimate, in one compiled
    loop each, measured alternately (best of 5), and the estimate's share."""
    import time

    from rt_core.control import O_SIZE, ControllerConfig, new_controller_state, pack_controller

    config = ControllerConfig()
    K, S = pack_controller(config), new_controller_state(config, (0.1, 1.2))
    args = (pack_effort(), new_effort_state(), np.array([0.1, 1.2]), np.full(2, math.nan),
            np.array([0.1, 0.0, 0.0, 1.2, 0.0, 0.0]), np.zeros(O_SIZE), np.zeros(EF_SIZE))
    _timed_loop(K, S, *args, 10, True)
    best = {False: math.inf, True: math.inf}
    for _ in range(5):
        for flag in (False, True):
            t0 = time.perf_counter()
            _timed_loop(K, S, *args, n, flag)
            best[flag] = min(best[flag], (time.perf_counter() - t0) / n)
    return {"control_step_s": best[False], "control_step_and_effort_s": best[True],
            "effort_s": best[True] - best[False], "ratio": best[True] / best[False]}


if __name__ == "__main__":
    for key, value in benchmark().items():
        print(f"{key:28s} {value * 1e6:10.3f} us" if key.endswith("_s") else f"{key:28s} {value:10.2f} x")
