"""The RT control step: derivative-free Kalman filter (DFK) + flatness-based control (FBC).

One compiled call per 1 kHz tick (`control_step`), in place and allocation-free:

1. DFK measurement update with the measured joint angles z = [th1, th2];
2. FBC law in flat coordinates (docs/CONTROL.md section 2, paper eq. 45)
   vartheta_i = ddq_ref_i + kd_i (dq_ref_i - dq_i) + kp_i (q_ref_i - q_i) - d_hat_i  (d_hat: fbc_dfk only);
3. joint torque tau = M(q) vartheta + C(q, dq) dq + G(q) from `model.arm` (the inverse of the
   0-flat normal form), saturated at the torque of the peak current limit, and motor currents;
4. the flat input actually applied, vartheta_applied = M^-1 (tau_sat - C dq - G), drives the DFK time
   update, so saturation never corrupts the disturbance estimate.

Configuration (`ControllerConfig`, presets in `PRESETS`) is immutable and validated; it is packed
once with the robot parameters into the constant vector K (`pack_controller`), and the mutable filter
state lives in S (`new_controller_state`). Equations, presets and the tuning are in docs/CONTROL.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from model.actuation import A_SIZE, A_TAUMAX1, pack_actuation, torque_to_current_k
from model.arm import P_SIZE, bias_sc_k, jacobian_sc_k, mass_sc_k, pack_model, solve_mass_k
from model.jit import njit
from model.params import DEFAULT_PARAMS, ItbotParams
from rt_core import dfk
from rt_core.dfk import (
    K_DFK_SIZE,
    S_DFK_SIZE,
    S_X,
    measurement_update_k,
    noisy_row_update_k,
    row_update_k,
    time_update_k,
)
from wire.layout import Field, Layout

KINDS = ("fbc", "fbc_dfk")
MEASUREMENTS = ("counts", "edges")
"""What the filter's angle measurement is: "counts", the middle of the hall count's bin every cycle
(the paper's setting, quantized to 1.309 mrad); "edges", the exact angle of each hall edge at its
FPGA timestamp, and between edges the count's bin (docs/CONTROL.md "Smooth hold"); with the torque
off, the counts."""

KP_MAX = 1.0e4  # 1/s^2: a 100 rad/s natural frequency, far above any therapy motion
KD_MAX = 1.0e3  # 1/s: kd * rt_dt = 1 at 1 kHz, beyond which the sampled derivative loop misbehaves
KD_DT_MAX = 1.0  # kd * rt_dt, and sqrt(kp) * rt_dt below: KD_MAX and KP_MAX at 1 kHz, for any period
WN_DT_MAX = 0.1
COV_MAX = 1.0e12  # covariance entries above this are a typo, not a tuning
SMOOTHING_MAX = 1.0e4  # rad/s: far above what a 1 kHz loop can smooth

STATE_NAMES = ("th1", "dth1", "th2", "dth2", "d1", "dd1", "d2", "dd2")

# K: constants. The filter's part (Ad, Bd, Q, R) comes first, laid out by rt_core.dfk.
CONSTANTS = Layout("controller constants K", (
    Field("dfk", K_DFK_SIZE, "-", "the filter's Ad, Bd, Q, R (rt_core.dfk.DFK_CONSTANTS)"),
    Field("kind", 1, "-", "0.0 = fbc, 1.0 = fbc_dfk"),
    Field("kp", 2, "1/s^2", "proportional gains"),
    Field("kd", 2, "1/s", "derivative gains"),
    Field("taumax", 2, "N*m", "joint torque at the peak current limit"),
    Field("dt", 1, "s", "RT period the filter was discretised for"),
    Field("model", P_SIZE, "-", "the controller's model, model.arm.pack_model"),
    Field("act", A_SIZE, "-", "model.actuation.pack_actuation"),
    Field("fv", 2, "N*m*s/rad", "viscous friction the law compensates, 0 if off"),
    Field("fc", 2, "N*m", "Coulomb friction the law compensates, 0 if off"),
    Field("measurement", 1, "-", "index into MEASUREMENTS: 0.0 = the count's bin centre, 1.0 = hall edges"),
    Field("smooth", 1, "-", "exp(-w T) of the feedback smoothing low-pass (0.0 = off, see below)"),
    Field("smooth_rest", 1, "-", "the same while the joint's reference rests (rest_smoothing)"),
    Field("force", 1, "-", "1.0: the measured handle force is a known input (force_comp): cancelled, "
          "tau -= J(q)^T f, except in free-drive"),
    Field("res", 2, "rad", "joint angle per hall count, the width of a count's bin"),
))
K_AD = dfk.K_AD
K_BD = dfk.K_BD
K_Q = dfk.K_Q
K_R = dfk.K_R
K_KIND = CONSTANTS.offset("kind")
K_KP = CONSTANTS.offset("kp")
K_KD = CONSTANTS.offset("kd")
K_TAUMAX = CONSTANTS.offset("taumax")
K_DT = CONSTANTS.offset("dt")
K_MODEL = CONSTANTS.offset("model")
K_ACT = CONSTANTS.offset("act")
K_FV = CONSTANTS.offset("fv")
K_FC = CONSTANTS.offset("fc")
K_MEASUREMENT = CONSTANTS.offset("measurement")
K_SMOOTH = CONSTANTS.offset("smooth")
K_SMOOTH_REST = CONSTANTS.offset("smooth_rest")
K_FORCE = CONSTANTS.offset("force")
K_RES = CONSTANTS.offset("res")
K_SIZE = CONSTANTS.size

FRICTION_EPS = 0.01
"""rad/s: the compensated Coulomb term is fc * v / sqrt(v^2 + eps^2) of the reference speed v, so it
changes sign smoothly at a reversal instead of kicking the joint."""

# S: mutable state. The filter's prior estimate and covariance come first (rt_core.dfk).
STATE = Layout("controller state S", (
    Field("dfk", S_DFK_SIZE, "-", "the filter's prior estimate and covariance (rt_core.dfk.DFK_STATE)"),
    Field("vt", 2, "rad/s^2", "flat input applied in the last cycle"),
    Field("tau", 2, "N*m", "joint torque applied in the last cycle"),
    Field("steps", 1, "cycles", "cycles run since the state was created"),
    Field("smooth", 4, "rad/s^2", "the two first-order stages of the feedback low-pass per joint"),
))
S_P = dfk.S_P
S_VT = STATE.offset("vt")
S_TAU = STATE.offset("tau")
S_STEPS = STATE.offset("steps")
S_SMOOTH = STATE.offset("smooth")
S_SIZE = STATE.size

# out: one record per cycle, two entries (joint 1, joint 2) each.
OUTPUTS = Layout("controller outputs out", (
    Field("tau", 2, "N*m", "saturated joint torque"),
    Field("iref", 2, "A", "motor current setpoints (motor sign)"),
    Field("qhat", 2, "rad", "filter's posterior joint angles"),
    Field("dqhat", 2, "rad/s", "filter's posterior joint velocities"),
    Field("dhat", 2, "rad/s^2", "filter's posterior disturbance accelerations; compensated only by fbc_dfk"),
    Field("vt", 2, "rad/s^2", "flat input actually applied"),
    Field("innov", 2, "rad", "innovation z - C x_hat-"),
    Field("sat", 2, "-", "1.0 when the joint's torque was limited (or was not finite and was zeroed), "
          "else 0.0"),
    Field("tau_raw", 2, "N*m", "torque the law asked for, before saturation"),
    Field("trig", 4, "-", "sin, cos of qhat joint 1, then of joint 2: computed once per cycle, for the "
          "patient-effort estimate (rt_core.effort) on the same angles"),
))
O_TAU = OUTPUTS.offset("tau")
O_IREF = OUTPUTS.offset("iref")
O_QHAT = OUTPUTS.offset("qhat")
O_DQHAT = OUTPUTS.offset("dqhat")
O_DHAT = OUTPUTS.offset("dhat")
O_VT = OUTPUTS.offset("vt")
O_INNOV = OUTPUTS.offset("innov")
O_SAT = OUTPUTS.offset("sat")
O_TAU_RAW = OUTPUTS.offset("tau_raw")
O_TRIG = OUTPUTS.offset("trig")
O_SIZE = OUTPUTS.size

# q_meas: the measurement record, two entries (joint 1, joint 2) each. "counts" reads Z_Q alone (so a
# float64[2] of angles will do); "edges" and force_comp read the rest too (float64[Z_SIZE]).
MEASUREMENT_RECORD = Layout("controller measurement record z", (
    Field("q", 2, "rad", "angle from the count: the middle of its bin; the bin is Z_Q +- K_RES / 2"),
    Field("edge", 2, "rad", "angle of the last hall edge in the period: the count boundary it crossed; "
          "NaN: none"),
    Field("age", 2, "s", "how long before the sample that edge was crossed; NaN with Z_EDGE"),
    Field("fx", 1, "N", "handle force sensor, base frame: the human's push, cancelled when force_comp"),
    Field("fy", 1, "N", "as fx, y"),
))
Z_Q = MEASUREMENT_RECORD.offset("q")
Z_EDGE = MEASUREMENT_RECORD.offset("edge")
Z_AGE = MEASUREMENT_RECORD.offset("age")
Z_FX = MEASUREMENT_RECORD.offset("fx")
Z_FY = MEASUREMENT_RECORD.offset("fy")
Z_SIZE = MEASUREMENT_RECORD.size


class ControllerConfigError(ValueError):
    """A controller configuration that is not a usable tuning; the message names field and value."""


def _real(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError
    return float(value)


@dataclass(frozen=True)
class ControllerConfig:
    """Controller kind, per-joint gains and the DFK's diagonal covariances (immutable, validated).

    kp, kd: per joint, units 1/s^2 and 1/s (flat coordinates). p0, q: 8 diagonal entries in state
    order [th1, dth1, th2, dth2, d1, dd1, d2, dd2], q discrete per period (P- = Ad P Ad^T + Q).
    r: 2 diagonal entries (rad^2). rest_smoothing: the feedback smoothing corner (rad/s) while a joint's
    reference rests (0: `smoothing`, as moving). The defaults are the shipped "tuned" preset.
    """

    kind: str = "fbc_dfk"
    kp: tuple[float, float] = (100.0, 100.0)
    kd: tuple[float, float] = (20.0, 20.0)
    p0: tuple[float, ...] = (1.43e-7, 1.0, 1.43e-7, 1.0, 400.0, 1.0e4, 400.0, 1.0e4)
    q: tuple[float, ...] = (1.0e-14, 1.0e-10, 1.0e-14, 1.0e-10, 1.0e-6, 10.0, 1.0e-6, 10.0)
    r: tuple[float, float] = (1.43e-7, 1.43e-7)
    include_rotor: bool = True
    friction_comp: bool = True
    measurement: str = "counts"
    smoothing: float = 0.0
    force_comp: bool = False
    rest_smoothing: float = 0.0

    def __post_init__(self) -> None:
        for name, n in _VECTORS.items():
            value = getattr(self, name)
            try:
                seq = tuple(_real(v) for v in value)
            except TypeError:
                raise ControllerConfigError(
                    f"ControllerConfig.{name} = {value!r}: must be {n} real numbers") from None
            if len(seq) != n:
                raise ControllerConfigError(
                    f"ControllerConfig.{name} = {value!r}: must have {n} entries, got {len(seq)}")
            object.__setattr__(self, name, seq)
        self.validate()

    def validate(self) -> None:
        """Raise ControllerConfigError naming the first bad field, its joint or state, and value."""
        if self.kind not in KINDS:
            raise ControllerConfigError(f"ControllerConfig.kind = {self.kind!r}: must be one of {KINDS}")
        if self.measurement not in MEASUREMENTS:
            raise ControllerConfigError(
                f"ControllerConfig.measurement = {self.measurement!r}: must be one of {MEASUREMENTS}")
        for name in ("smoothing", "rest_smoothing"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and 0.0 <= v <= SMOOTHING_MAX):
                raise ControllerConfigError(f"ControllerConfig.{name} = {v!r}: must be 0 (off) or a corner "
                                            f"frequency in (0, {SMOOTHING_MAX:g}] rad/s")
        for flag in ("include_rotor", "friction_comp", "force_comp"):
            if not isinstance(getattr(self, flag), bool):
                raise ControllerConfigError(
                    f"ControllerConfig.{flag} = {getattr(self, flag)!r}: must be True or False")
        for name, (upper, unit) in _LIMITS.items():
            for i, v in enumerate(getattr(self, name)):
                label = f"joint {i + 1}" if len(getattr(self, name)) == 2 else STATE_NAMES[i]
                where = f"ControllerConfig.{name}[{label}] = {v!r}"
                if not math.isfinite(v):
                    raise ControllerConfigError(f"{where}: must be finite")
                if v <= 0.0:
                    raise ControllerConfigError(f"{where}: must be > 0 {unit}")
                if v > upper:
                    raise ControllerConfigError(f"{where}: must be <= {upper:g} {unit}")

    def check_period(self, rt_dt: float) -> None:
        """ControllerConfigError unless the gains suit a loop sampled every `rt_dt` s: kd rt_dt <= 1
        and sqrt(kp) rt_dt <= 0.1 (what KD_MAX and KP_MAX are at 1 kHz; a slower loop allows less)."""
        for i in range(2):
            kp, kd = self.kp[i], self.kd[i]
            if kd * rt_dt > KD_DT_MAX:
                raise ControllerConfigError(
                    f"ControllerConfig.kd[joint {i + 1}] = {kd!r}: kd x rt_dt must be <= {KD_DT_MAX:g} "
                    f"(at most {KD_DT_MAX / rt_dt:g} 1/s at {rt_dt:g} s)")
            if math.sqrt(kp) * rt_dt > WN_DT_MAX:
                raise ControllerConfigError(
                    f"ControllerConfig.kp[joint {i + 1}] = {kp!r}: sqrt(kp) x rt_dt must be <= {WN_DT_MAX:g} "
                    f"(at most {(WN_DT_MAX / rt_dt) ** 2:g} 1/s^2 at {rt_dt:g} s)")

    def with_changes(self, **changes: Any) -> ControllerConfig:
        """A validated copy with `changes` applied; on any error raises and `self` stays in use."""
        valid = {f.name for f in fields(self)}
        for key in changes:
            if key not in valid:
                raise ControllerConfigError(
                    f"ControllerConfig has no field {key!r}; valid: {', '.join(sorted(valid))}")
        return replace(self, **changes)

    def with_covariances_of(self, other: ControllerConfig) -> ControllerConfig:
        """These gains and kind with the DFK covariances (p0, q, r) of `other`."""
        return self.with_changes(p0=other.p0, q=other.q, r=other.r)


_VECTORS = {"kp": 2, "kd": 2, "p0": 8, "q": 8, "r": 2}
_LIMITS = {"kp": (KP_MAX, "1/s^2"), "kd": (KD_MAX, "1/s"), "p0": (COV_MAX, "(state units)^2"),
           "q": (COV_MAX, "(state units)^2"), "r": (COV_MAX, "rad^2")}

_PAPER_COV = dict(p0=(10.0,) * 8, q=(10.0,) * 8, r=(10.0, 10.0))
TUNED = ControllerConfig()

PRESETS: dict[str, ControllerConfig] = {
    # the paper's simulation (section 5.1): kp = 10, kd = 50, P0 = Q = 10 I8, R = 10 I2
    "paper": ControllerConfig(kp=(10.0, 10.0), kd=(50.0, 50.0), **_PAPER_COV),
    # the paper's experiments (section 6): kp = 18, kd = 75, same covariances
    "paper-experiment": ControllerConfig(kp=(18.0, 18.0), kd=(75.0, 75.0), **_PAPER_COV),
    # the shipped default (docs/CONTROL.md): critically damped at 10 rad/s, tuned covariances
    "tuned": TUNED,
    # scenario S3 as we run it: the paper's simulation gains with the tuned covariances
    "paper-s3": ControllerConfig(kp=(10.0, 10.0), kd=(50.0, 50.0)).with_covariances_of(TUNED),
    # the smooth hold (docs/CONTROL.md "Smooth hold"): tuned gains; hall edges at their FPGA timestamps,
    # the handle force sensor's push cancelled, a 100x slower disturbance rate (q on dd 0.1, not 10) and
    # at rest the feedback smoothed at 30 rad/s. Needs a plant that timestamps edges (the FPGA).
    "smooth-hold": TUNED.with_changes(measurement="edges", force_comp=True,
                                      q=(1.0e-14, 1.0e-10, 1.0e-14, 1.0e-10, 1.0e-6, 0.1, 1.0e-6, 0.1),
                                      rest_smoothing=30.0),
}


def preset(name: str, covariances: str | None = None, kind: str | None = None) -> ControllerConfig:
    """The named preset, optionally with the covariances of another preset and another kind.

    `preset("paper", covariances="tuned", kind="fbc_dfk")` is scenario paper-s3.
    """
    for n in (name, covariances):
        if n is not None and n not in PRESETS:
            raise ControllerConfigError(f"unknown controller preset {n!r}; valid: {', '.join(PRESETS)}")
    config = PRESETS[name]
    if covariances is not None:
        config = config.with_covariances_of(PRESETS[covariances])
    if kind is not None:
        config = config.with_changes(kind=kind)
    return config


def pack_controller(config: ControllerConfig, params: ItbotParams | None = None) -> np.ndarray:
    """The constant vector K the compiled step reads (layout K_*)."""
    p = params or DEFAULT_PARAMS
    config.validate()
    K = np.zeros(K_SIZE)
    dfk.pack_filter(K, p.timing.rt_dt, config.q, config.r)
    K[K_KIND] = float(KINDS.index(config.kind))
    K[K_KP:K_KP + 2] = config.kp
    K[K_KD:K_KD + 2] = config.kd
    A = pack_actuation(p)
    K[K_TAUMAX:K_TAUMAX + 2] = A[A_TAUMAX1:A_TAUMAX1 + 2]
    K[K_DT] = p.timing.rt_dt
    K[K_MODEL:K_MODEL + P_SIZE] = pack_model(p, config.include_rotor)
    K[K_ACT:K_ACT + A_SIZE] = A
    if config.friction_comp:
        K[K_FV:K_FV + 2] = [j.viscous_friction for j in p.joints]
        K[K_FC:K_FC + 2] = [j.coulomb_friction for j in p.joints]
    K[K_MEASUREMENT] = float(MEASUREMENTS.index(config.measurement))
    K[K_SMOOTH] = math.exp(-config.smoothing * p.timing.rt_dt) if config.smoothing > 0.0 else 0.0
    K[K_SMOOTH_REST] = (math.exp(-config.rest_smoothing * p.timing.rt_dt) if config.rest_smoothing > 0.0
                        else K[K_SMOOTH])
    K[K_FORCE] = 1.0 if config.force_comp else 0.0
    K[K_RES:K_RES + 2] = [j.rad_per_count for j in p.joints]
    return K


@njit
def friction_ff_k(K: np.ndarray, j: int, v: float) -> float:
    """The joint friction the law feeds forward at reference speed v (N m); see FRICTION_EPS."""
    return K[K_FV + j] * v + K[K_FC + j] * v / math.sqrt(v * v + FRICTION_EPS * FRICTION_EPS)


def new_controller_state(config: ControllerConfig, q0: ArrayLike, dq0: ArrayLike | None = None) -> np.ndarray:
    """Fresh state S (layout S_*): estimate [q0, dq0 (default 0), d = 0], covariance diag(p0)."""
    q0 = np.asarray(q0, dtype=float)
    dq0 = np.zeros(2) if dq0 is None else np.asarray(dq0, dtype=float)
    if q0.shape != (2,) or dq0.shape != (2,) or not (np.all(np.isfinite(q0)) and np.all(np.isfinite(dq0))):
        raise ValueError(f"q0 and dq0 must be 2 finite numbers each, got {q0!r}, {dq0!r}")
    S = np.zeros(S_SIZE)
    x0 = np.array([q0[0], dq0[0], q0[1], dq0[1], 0.0, 0.0, 0.0, 0.0])
    dfk.init_filter(S, x0, config.p0)
    return S


@njit
def _limit(tau: float, lim: float) -> tuple[float, float]:
    """Saturate at +-lim; a non-finite request becomes zero torque. Returns (tau, flag)."""
    if abs(tau) <= lim:
        return tau, 0.0
    if not math.isfinite(tau):
        return 0.0, 1.0
    return math.copysign(lim, tau), 1.0


@njit
def _edge_update_k(K: np.ndarray, S: np.ndarray, j: int, z: np.ndarray) -> float:
    """The filter's correction of joint j from a measurement record z (layout Z_*) in "edges"
    measurement: at a new hall edge the exact angle it was at `age` s ago,
    th(t - a) = th - a dth + a^2/2 (vt + d) - a^3/6 dd with the flat input vt of the last period held;
    with no new edge, the count's bin: when the estimate's angle variance exceeds the bin's own
    (res^2/12, a uniform angle over the bin) the bin centre is fused with the noise that brings the
    posterior variance to exactly the bin's, so between edges the covariance (and with it the speed
    and disturbance uncertainty) stays bounded by what the count says instead of growing until an
    edge throws the estimate; then, if the prediction has left the bin, it is corrected to the bin's
    nearer bound. Returns the innovation."""
    age = z[Z_AGE + j]
    if math.isfinite(age):
        a2 = 0.5 * age * age
        return row_update_k(K, S, j, z[Z_EDGE + j] - a2 * S[S_VT + j], 1.0, -age, a2, -a2 * age / 3.0)
    half = 0.5 * K[K_RES + j]
    bin_var = K[K_RES + j] * K[K_RES + j] / 12.0
    p_th = S[S_P + 16 * j]
    if p_th > bin_var:
        noisy_row_update_k(S, j, z[Z_Q + j], 1.0, 0.0, 0.0, 0.0, p_th * bin_var / (p_th - bin_var))
    th = S[S_X + 2 * j]
    if th < z[Z_Q + j] - half:
        return row_update_k(K, S, j, z[Z_Q + j] - half, 1.0, 0.0, 0.0, 0.0)
    if th > z[Z_Q + j] + half:
        return row_update_k(K, S, j, z[Z_Q + j] + half, 1.0, 0.0, 0.0, 0.0)
    return 0.0


@njit
def torque_onset_k(K: np.ndarray, S: np.ndarray, S0: np.ndarray) -> None:
    """The torque comes on (enable): forget the disturbance the filter learnt with the drives off.
    While the brakes held the arm against gravity, the filter explained the missing fall as a
    disturbance equal to gravity; compensating it would cancel the gravity feed-forward exactly when
    the brakes open. In "edges" measurement also forget how sure it was (the disturbance's rows and
    columns of P back to the prior's, S0), so the first edges after the release teach a model error
    (a plant mounted otherwise than the model says) at once rather than at the slow rate the hold
    settled to, and empty the feedback smoothing's stages, which hold the drives-off feedback (with
    that disturbance in it) and would feed it to the released arm (docs/CONTROL.md "Smooth hold")."""
    for i in range(4, 8):
        S[S_X + i] = 0.0
    if K[K_MEASUREMENT] > 0.5:
        for j in range(2):
            p = S_P + 16 * j
            for a in range(2, 4):  # d and dd in the joint's block [th, dth, d, dd]
                for b in range(4):
                    S[p + 4 * a + b] = S0[p + 4 * a + b]
                    S[p + 4 * b + a] = S0[p + 4 * b + a]
        for i in range(4):
            S[S_SMOOTH + i] = 0.0


@njit
def _smooth_k(S: np.ndarray, j: int, x: float, pole: float) -> float:
    """The feedback flat input of joint j through two equal first-order low-passes in series (a
    critically damped second order, no overshoot), each discretised exactly for a held input:
    y <- y + (1 - exp(-w T)) (x - y). Removes the steps a hall edge's correction puts into the
    estimate from the torque, above the corner whose exp(-w T) is `pole` (docs/CONTROL.md "Smooth
    hold"). pole = 0 passes x through and keeps the stages on it, so a change of corner is bumpless."""
    g = 1.0 - pole
    a = S[S_SMOOTH + 2 * j] + g * (x - S[S_SMOOTH + 2 * j])
    b = S[S_SMOOTH + 2 * j + 1] + g * (a - S[S_SMOOTH + 2 * j + 1])
    S[S_SMOOTH + 2 * j] = a
    S[S_SMOOTH + 2 * j + 1] = b
    return b


@njit
def hand_torque_k(K: np.ndarray, z: np.ndarray, s1: float, c1: float, s2: float, c2: float
                  ) -> tuple[float, float]:
    """The joint torques J(q)^T f (N m) of the handle force sensor's reading f in the measurement
    record z, from sin/cos of the joint angles: the human's push, a known input wherever
    `force_comp` is on (cancelled by the law in the torque modes; an intended input fed into the
    model in free-drive, rt_core.cycle)."""
    j11, j12, j21, j22 = jacobian_sc_k(K[K_MODEL:K_MODEL + P_SIZE], s1, c1, s2, c2)
    return j11 * z[Z_FX] + j21 * z[Z_FY], j12 * z[Z_FX] + j22 * z[Z_FY]


@njit
def control_step(K: np.ndarray, S: np.ndarray, q_meas: np.ndarray, dq_meas: np.ndarray, ref: np.ndarray,
                 torque_on: bool, out: np.ndarray) -> None:
    """One RT cycle: DFK correction with q_meas, FBC law, saturated torque, DFK prediction.

    q_meas: measured joint angles (rad). dq_meas: exact joint velocities, or NaN when only halls are
    read. ref: [q1, dq1, ddq1, q2, dq2, ddq2]. torque_on False (drives off, fault, e-stop): the
    output torque is zero and the filter is told so, so its estimate stays right while the arm
    falls or is moved by hand. Writes out (layout O_*); updates S in place.
    """
    rest1 = ref[1] == 0.0 and ref[2] == 0.0  # the joint's reference rests: the hold's settings apply
    rest2 = ref[4] == 0.0 and ref[5] == 0.0
    # "edges" reads the counts while the torque is off: the brakes hold the arm in one count, so the
    # filter leaves the drives-off phase at the bin with no phantom speed (torque_onset_k)
    if K[K_MEASUREMENT] > 0.5 and torque_on:
        out[O_INNOV] = _edge_update_k(K, S, 0, q_meas)
        out[O_INNOV + 1] = _edge_update_k(K, S, 1, q_meas)
    else:
        out[O_INNOV] = measurement_update_k(K, S, 0, q_meas[0])
        out[O_INNOV + 1] = measurement_update_k(K, S, 1, q_meas[1])
    qh1 = S[S_X]
    dqh1 = S[S_X + 1]
    qh2 = S[S_X + 2]
    dqh2 = S[S_X + 3]
    dh1 = S[S_X + 4]
    dh2 = S[S_X + 6]
    if K[K_KIND] > 0.5:
        q1, dq1, q2, dq2, c1, c2 = qh1, dqh1, qh2, dqh2, dh1, dh2
    else:
        # conventional FBC: no compensation; exact measurements when the plant provides them
        c1 = c2 = 0.0
        q1, dq1, q2, dq2 = qh1, dqh1, qh2, dqh2
        if math.isfinite(dq_meas[0]):
            q1, dq1 = q_meas[0], dq_meas[0]
        if math.isfinite(dq_meas[1]):
            q2, dq2 = q_meas[1], dq_meas[1]
    fb1 = K[K_KD] * (ref[1] - dq1) + K[K_KP] * (ref[0] - q1) - c1
    fb2 = K[K_KD + 1] * (ref[4] - dq2) + K[K_KP + 1] * (ref[3] - q2) - c2
    if K[K_SMOOTH] > 0.0 or K[K_SMOOTH_REST] > 0.0:
        fb1 = _smooth_k(S, 0, fb1, K[K_SMOOTH_REST] if rest1 else K[K_SMOOTH])
        fb2 = _smooth_k(S, 1, fb2, K[K_SMOOTH_REST] if rest2 else K[K_SMOOTH])
    vt1 = ref[2] + fb1
    vt2 = ref[5] + fb2

    P = K[K_MODEL:K_MODEL + P_SIZE]
    sn1, cs1, sn2, cs2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)  # once for M, bias and J
    m11, m12, m22 = mass_sc_k(P, cs2)
    b1, b2 = bias_sc_k(P, sn1, cs1, sn2, cs2, dq1, dq2)
    b1 += friction_ff_k(K, 0, ref[1])
    b2 += friction_ff_k(K, 1, ref[4])
    if K[K_FORCE] > 0.5:  # the human's measured push is a known input: cancel it, J^T f
        h1, h2 = hand_torque_k(K, q_meas, sn1, cs1, sn2, cs2)
        b1 -= h1
        b2 -= h2
    raw1 = m11 * vt1 + m12 * vt2 + b1
    raw2 = m12 * vt1 + m22 * vt2 + b2
    tau1, sat1 = _limit(raw1, K[K_TAUMAX] if torque_on else 0.0)
    tau2, sat2 = _limit(raw2, K[K_TAUMAX + 1] if torque_on else 0.0)
    if not torque_on:
        sat1 = sat2 = 0.0
    # the flat input the plant really receives (equals vt when nothing saturated)
    va1, va2 = solve_mass_k(m11, m12, m22, tau1 - b1, tau2 - b2)

    out[O_TAU] = tau1
    out[O_TAU + 1] = tau2
    i1, i2 = torque_to_current_k(K[K_ACT:K_ACT + A_SIZE], tau1, tau2)
    out[O_IREF] = i1
    out[O_IREF + 1] = i2
    out[O_QHAT] = qh1
    out[O_QHAT + 1] = qh2
    out[O_DQHAT] = dqh1
    out[O_DQHAT + 1] = dqh2
    out[O_DHAT] = dh1
    out[O_DHAT + 1] = dh2
    out[O_VT] = va1
    out[O_VT + 1] = va2
    out[O_SAT] = sat1
    out[O_SAT + 1] = sat2
    out[O_TAU_RAW] = raw1
    out[O_TAU_RAW + 1] = raw2
    if q1 != qh1 or q2 != qh2:  # the law ran on measured angles (exact speeds): the estimate's own
        sn1, cs1, sn2, cs2 = math.sin(qh1), math.cos(qh1), math.sin(qh2), math.cos(qh2)
    out[O_TRIG] = sn1
    out[O_TRIG + 1] = cs1
    out[O_TRIG + 2] = sn2
    out[O_TRIG + 3] = cs2

    time_update_k(K, S, 0, va1)
    time_update_k(K, S, 1, va2)
    S[S_VT] = va1
    S[S_VT + 1] = va2
    S[S_TAU] = tau1
    S[S_TAU + 1] = tau2
    S[S_STEPS] += 1.0
