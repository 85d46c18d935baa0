"""A model of the patient's hand on the handle, to disturb therapy tasks as the paper's subjects did.

The paper's experiments (section 6) attached a subject's hand to the end-effector: "natural
interaction" in the simple task, "continuous human-robot contact" with time-varying disturbances in
the repetitive one. No force data are published, so this model and its numbers are assumptions of
plausible size, stated per field. The force the hand exerts on the handle (N, base frame; it drives
the robot through + J^T f, docs/ARCHITECTURE.md) is

    f = -k(t) (p - p_rest) - b(t) v                    passive arm: spring to the rest posture, damper
      + a(t) (T - p) / sqrt(|T - p|^2 + r^2)           voluntary intent: a force pulse toward target T
      + A_tr sin(2 pi f_tr t + phase) u_tr             optional tremor along a fixed direction u_tr
    k(t), b(t) = (k, b) * (1 + depth sin(2 pi t / period))   muscle tone varying over repetitions
    |f| clipped to force_limit

An active patient (capability c > 0) also follows the task's cue: their own pace of minimum-jerk
reaches rest -> target -> rest (`cue_move_time` each way, `cue_dwell` at each end, from
`cue_start`), as a patient follows a target shown on a screen, with a voluntary controller

    f_vol = c_n [K_c (p_cue - p) + B_c (v_cue - v) + k(t) (p - p_rest) + b(t) v],  |f_vol| <= c_n F_vol
    c_n = c (floor + (1 - floor) exp(-n / N_f))      fatigue over the repetitions n = 0, 1, ...

(at c = 1 the patient carries their own arm's tone and moves it to the cue; at c = 0.2 they produce
a fifth of that), and spasticity resists speed above a threshold (Lance 1980: a velocity-dependent
increase of the tonic stretch reflexes), f_sp = -b_sp (|v| - v_sp)+ v / |v|. Both are zero in the
presets "none", "simple-task" and "repetitive-task"; "capable-patient", "weak-patient" and
"spastic-patient" use them on the repetitive task's pace (docs/THERAPY.md section 3).

The voluntary part is a sequence of reaching intents drawn once from `seed` over `horizon` seconds
(and repeated with that period, so a run is reproducible). Each intent pulls the hand toward one of
the task's two points, the far target or the rest posture (pulling back home), with a bell-shaped
pulse a(t) = A 16 s^2 (1 - s)^2, s = (t - t0) / d: the speed profile of a minimum-jerk reach (Flash &
Hogan 1985), as targeted force impulses are smooth single pulses (Gordon & Ghez 1987). Its direction
depends on where the hand is, never on how it moves: near the target (within r) the pull fades like
a spring, so a fulfilled intent exerts nothing. The field is the gradient of a convex potential at
every instant, so it adds stiffness, never negative damping: at rest it feeds no energy into the
robot (the model it replaces pushed along the velocity, a v / sqrt(|v|^2 + eps^2), a relay on the
hall chatter that acted as a negative damper of a / eps in a hold). The rest posture is where the
relaxed arm's passive forces balance its weight, hence there is no separate weight term.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from types import MappingProxyType
from typing import Any

import numpy as np

from model.jit import njit
from model.params import param_field
from wire.layout import Field, Layout

# One reaching intent of the burst schedule: a row of `burst_schedule`, and of I's `bursts` field.
BURST = Layout("intent row", (
    Field("start", 1, "s", "start within the horizon"),
    Field("duration", 1, "s", "length of the bell-shaped pulse"),
    Field("force", 1, "N", "peak pull"),
    Field("target_x", 1, "m", "the point pulled toward: the far target or the rest posture"),
    Field("target_y", 1, "m", "as target_x, y"),
))
BURST_START = BURST.offset("start")
BURST_DURATION = BURST.offset("duration")
BURST_FORCE = BURST.offset("force")
BURST_TARGET_X = BURST.offset("target_x")
BURST_TARGET_Y = BURST.offset("target_y")
BURST_ROW = BURST.size
MAX_BURSTS = 256

# The packed interaction vector I (pack_interaction), base frame.
INTERACTION = Layout("patient model I", (
    Field("k", 1, "N/m", "passive stiffness toward the rest posture"),
    Field("b", 1, "N*s/m", "passive damping"),
    Field("rest_x", 1, "m", "rest posture"),
    Field("rest_y", 1, "m", "rest posture"),
    Field("tone_depth", 1, "-", "relative stiffness/damping modulation"),
    Field("tone_omega", 1, "rad/s", "2 pi / tone period"),
    Field("capture", 1, "m", "capture radius r: within it the intent's pull fades like a spring"),
    Field("tremor_amp", 1, "N", "tremor amplitude"),
    Field("tremor_omega", 1, "rad/s", "2 pi tremor frequency"),
    Field("tremor_phase", 1, "rad", "tremor phase, drawn from the seed"),
    Field("tremor_ux", 1, "-", "tremor direction, unit vector x"),
    Field("tremor_uy", 1, "-", "tremor direction, unit vector y"),
    Field("f_max", 1, "N", "force limit"),
    Field("horizon", 1, "s", "burst schedule period"),
    Field("n_bursts", 1, "-", "intents in the schedule (whole number, <= MAX_BURSTS)"),
    Field("target_x", 1, "m", "the far target; the other target is the rest posture"),
    Field("target_y", 1, "m", "the far target"),
    Field("capability", 1, "-", "c: share of the cued movement the patient produces"),
    Field("cue_move", 1, "s", "one-way reach time of the cue"),
    Field("cue_dwell", 1, "s", "dwell at each end of the cue"),
    Field("cue_start", 1, "s", "when the cue starts"),
    Field("cue_k", 1, "N/m", "stiffness of the voluntary controller toward the cue"),
    Field("cue_b", 1, "N*s/m", "its damping toward the cue's velocity"),
    Field("vol_max", 1, "N", "largest voluntary force at c = 1"),
    Field("fatigue_floor", 1, "-", "capability left after many repetitions, as a share"),
    Field("fatigue_n", 1, "-", "repetitions over which the capability decays by 1/e toward the floor"),
    Field("spas_b", 1, "N*s/m", "spastic damping above the speed threshold"),
    Field("spas_speed", 1, "m/s", "speed threshold of the spastic resistance"),
    Field("bursts", BURST_ROW * MAX_BURSTS, "s, s, N, m, m", "MAX_BURSTS rows of BURST, the first "
          "n_bursts used"),
))
I_K = INTERACTION.offset("k")
I_B = INTERACTION.offset("b")
I_REST_X = INTERACTION.offset("rest_x")
I_REST_Y = INTERACTION.offset("rest_y")
I_TONE_DEPTH = INTERACTION.offset("tone_depth")
I_TONE_OMEGA = INTERACTION.offset("tone_omega")
I_CAPTURE = INTERACTION.offset("capture")
I_TREMOR_AMP = INTERACTION.offset("tremor_amp")
I_TREMOR_OMEGA = INTERACTION.offset("tremor_omega")
I_TREMOR_PHASE = INTERACTION.offset("tremor_phase")
I_TREMOR_UX = INTERACTION.offset("tremor_ux")
I_TREMOR_UY = INTERACTION.offset("tremor_uy")
I_F_MAX = INTERACTION.offset("f_max")
I_HORIZON = INTERACTION.offset("horizon")
I_N_BURSTS = INTERACTION.offset("n_bursts")
I_TARGET_X = INTERACTION.offset("target_x")
I_TARGET_Y = INTERACTION.offset("target_y")
I_CAPABILITY = INTERACTION.offset("capability")
I_CUE_MOVE = INTERACTION.offset("cue_move")
I_CUE_DWELL = INTERACTION.offset("cue_dwell")
I_CUE_START = INTERACTION.offset("cue_start")
I_CUE_K = INTERACTION.offset("cue_k")
I_CUE_B = INTERACTION.offset("cue_b")
I_VOL_MAX = INTERACTION.offset("vol_max")
I_FATIGUE_FLOOR = INTERACTION.offset("fatigue_floor")
I_FATIGUE_N = INTERACTION.offset("fatigue_n")
I_SPAS_B = INTERACTION.offset("spas_b")
I_SPAS_SPEED = INTERACTION.offset("spas_speed")
I_BURSTS = INTERACTION.offset("bursts")
I_SIZE = INTERACTION.size

_A = "assumption"
_ANY_SIGN = {"rest_x", "rest_y", "target_x", "target_y", "tremor_angle"}


@dataclass(frozen=True)
class InteractionConfig:
    """Parameters of the hand model; the defaults exert no force at all (preset "none")."""

    stiffness: float = param_field(0.0, "N/m", f"{_A}; postural hand stiffness is 1e2-1e3 N/m for small "
                          "perturbations (Mussa-Ivaldi, Hogan & Bizzi 1985); a relaxed, guided arm over "
                          "10-20 cm pulls back far less: presets 20-40 N/m")
    damping: float = param_field(0.0, "N*s/m", f"{_A}; order of reported hand viscosity, a few to ~20 N s/m "
                        "(Tsuji et al. 1995): presets 2-4 N s/m for a relaxed arm")
    rest_x: float = param_field(0.15, "m", f"{_A}: the tasks' default start point")
    rest_y: float = param_field(0.25, "m", f"{_A}: the tasks' default start point")
    tone_depth: float = param_field(0.0, "-",
                                    f"{_A}: relative change of stiffness and damping over repetitions "
                           "(spasticity, fatigue); 0 <= depth < 1")
    tone_period: float = param_field(12.0, "s", f"{_A}: period of the tone modulation")
    target_x: float = param_field(0.35, "m", f"{_A}: the far target of the reaching intents, the simple "
                                  "task's far point")
    target_y: float = param_field(0.25, "m", f"{_A}: the simple task's far point")
    burst_force_min: float = param_field(0.0, "N", f"{_A}: peak pull of an intent, 'a few N'")
    burst_force_max: float = param_field(0.0, "N", _A)
    burst_duration_min: float = param_field(0.5, "s", f"{_A}: intent pulse duration, of the order of a "
                                            "reach's movement time (Flash & Hogan 1985: 0.5-1.5 s)")
    burst_duration_max: float = param_field(1.5, "s", _A)
    burst_gap_min: float = param_field(1.0, "s", _A)
    burst_gap_max: float = param_field(4.0, "s", _A)
    return_fraction: float = param_field(0.5, "-", f"{_A}: share of intents toward the rest posture "
                                         "(pulling back home); the others reach for the far target")
    capture_radius: float = param_field(0.02, "m", f"{_A}: within this distance of its target an intent's "
                                        "pull fades like a spring (peak stiffness burst_force / radius)")
    tremor_amplitude: float = param_field(0.0, "N", f"{_A}: small tremor force")
    tremor_frequency: float = param_field(5.0, "Hz",
                                          "pathological tremor 4-12 Hz, Parkinsonian rest tremor 4-6 Hz")
    tremor_angle: float = param_field(math.pi / 4, "rad", f"{_A}: tremor direction from the base x axis")
    force_limit: float = param_field(20.0, "N", f"{_A}: largest force a patient applies in these tasks")
    horizon: float = param_field(120.0, "s", "burst schedule length; it repeats afterwards")
    seed: int = param_field(0, "-", "seed of the burst schedule and tremor phase")
    capability: float = param_field(0.0, "-", f"{_A}: share of the cued movement the patient produces "
                                    "(0 = none, 1 = all of it, carrying their own arm's tone); 0 <= c <= 1")
    cue_move_time: float = param_field(2.0, "s", f"{_A}: the patient's pace, one-way reach time of the cue "
                                       "(the repetitive task's move_time)")
    cue_dwell: float = param_field(0.0, "s", f"{_A}: pause of the cue at each end (the repetitive task's "
                                   "dwell)")
    cue_start: float = param_field(0.0, "s", f"{_A}: time of the cue's first reach (the task's start)")
    cue_stiffness: float = param_field(300.0, "N/m", f"{_A}: gain of the voluntary control toward the cue; "
                                       "hand stiffness during movement is 1e2-1e3 N/m (Mussa-Ivaldi et al. "
                                       "1985)")
    cue_damping: float = param_field(30.0, "N*s/m", f"{_A}: its damping (hand viscosity a few to ~20 N s/m, "
                                     "Tsuji et al. 1995; critically damped with ~1 kg of arm)")
    voluntary_force_max: float = param_field(15.0, "N", f"{_A}: largest voluntary force at capability 1 in "
                                             "these slow reaches")
    fatigue_floor: float = param_field(1.0, "-", f"{_A}: the capability left after many repetitions "
                                       "(1 = no fatigue); maximal voluntary force falls over repeated "
                                       "contractions (Enoka & Duchateau, J. Physiol. 586(1), 2008)")
    fatigue_repetitions: float = param_field(5.0, "-", f"{_A}: repetitions over which the capability "
                                             "decays by 1/e toward the floor")
    spasticity_damping: float = param_field(0.0, "N*s/m", f"{_A}: resistance per m/s above spasticity_speed "
                                            "(velocity-dependent, Lance 1980)")
    spasticity_speed: float = param_field(0.05, "m/s", f"{_A}: handle speed above which the stretch reflex "
                                          "resists")

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "seed":
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise ValueError(f"interaction seed = {value!r}: must be a whole number >= 0")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"interaction {f.name} = {value!r}: must be a finite number")
            elif value < 0 and f.name not in _ANY_SIGN:
                raise ValueError(f"interaction {f.name} = {value!r}: must be >= 0")
        for lo, hi in (("burst_force_min", "burst_force_max"), ("burst_duration_min", "burst_duration_max"),
                       ("burst_gap_min", "burst_gap_max")):
            if getattr(self, lo) > getattr(self, hi):
                raise ValueError(f"interaction {lo} must not exceed {hi}")
        checks = (
            (self.tone_depth < 1.0, "tone_depth must be below 1"),
            (self.capability <= 1.0 and self.fatigue_floor <= 1.0,
             "capability and fatigue_floor must be in [0, 1]"),
            (min(self.cue_move_time, self.fatigue_repetitions) > 0,
             "cue_move_time and fatigue_repetitions must be > 0"),
            (self.return_fraction <= 1.0, "return_fraction must be in [0, 1]"),
            (min(self.tone_period, self.capture_radius, self.force_limit, self.burst_duration_min) > 0,
             "tone_period, capture_radius, force_limit and burst_duration_min must be > 0"),
            (self.horizon > self.burst_duration_max, "horizon must exceed burst_duration_max"),
            (self.horizon / (self.burst_duration_min + self.burst_gap_min) <= MAX_BURSTS,
             f"horizon / (burst_duration_min + burst_gap_min) must be <= {MAX_BURSTS} bursts"),
        )
        for ok, message in checks:
            if not ok:
                raise ValueError(f"interaction: {message}")


INTERACTION_PRESETS = MappingProxyType({
    "none": InteractionConfig(),
    # Natural interaction of a guided, mostly relaxed arm (paper scenario 1: "moderate interference").
    "simple-task": InteractionConfig(
        stiffness=20.0, damping=2.0, burst_force_min=1.0, burst_force_max=3.0,
        burst_duration_min=0.5, burst_duration_max=1.5, burst_gap_min=2.0, burst_gap_max=6.0,
        force_limit=8.0),
    # Continuous contact, stronger and time-varying (paper scenario 2): tone drifts +-30 %, frequent
    # intents, most of them pulling back home (against the outward reach), a small tremor.
    "repetitive-task": InteractionConfig(
        stiffness=40.0, damping=4.0, tone_depth=0.3, tone_period=12.0, burst_force_min=2.0,
        burst_force_max=5.0, burst_duration_min=0.5, burst_duration_max=2.0, burst_gap_min=0.5,
        burst_gap_max=3.0, return_fraction=0.6, tremor_amplitude=0.4, force_limit=15.0),
    # An active patient on the repetitive task's pace: the relaxed arm of "simple-task" who can
    # produce the whole movement, tiring to 70 % over the session.
    "capable-patient": InteractionConfig(
        stiffness=20.0, damping=2.0, capability=1.0, fatigue_floor=0.7, fatigue_repetitions=5.0),
    # A weak one: a fifth of the movement, tiring to half of that.
    "weak-patient": InteractionConfig(
        stiffness=20.0, damping=2.0, capability=0.2, fatigue_floor=0.5, fatigue_repetitions=5.0),
    # A passive, spastic arm: stiffer, and a stretch reflex above 5 cm/s.
    "spastic-patient": InteractionConfig(
        stiffness=40.0, damping=4.0, spasticity_damping=60.0, spasticity_speed=0.05),
})


def interaction_preset(name: str, **overrides: Any) -> InteractionConfig:
    """A preset ("none", "simple-task", "repetitive-task"), optionally with fields replaced."""
    if name not in INTERACTION_PRESETS:
        raise ValueError(f"unknown interaction preset {name!r}; valid: {', '.join(INTERACTION_PRESETS)}")
    valid = {f.name for f in fields(InteractionConfig)}
    for key in overrides:
        if key not in valid:
            raise ValueError(f"unknown interaction field {key!r}; valid: {', '.join(sorted(valid))}")
    return replace(INTERACTION_PRESETS[name], **overrides)


def _draws(config: InteractionConfig) -> tuple[np.ndarray, float]:
    """The intent table (n, BURST_ROW) [start s, duration s, peak force N, target x m, target y m]
    and the tremor phase (rad)."""
    c = config
    rng = np.random.default_rng(c.seed)
    phase = float(rng.uniform(0.0, 2.0 * math.pi))
    rows = []
    start = rng.uniform(c.burst_gap_min, c.burst_gap_max)
    while True:
        duration = rng.uniform(c.burst_duration_min, c.burst_duration_max)
        if start + duration > c.horizon:
            break
        home = rng.random() < c.return_fraction
        target = (c.rest_x, c.rest_y) if home else (c.target_x, c.target_y)
        rows.append((start, duration, rng.uniform(c.burst_force_min, c.burst_force_max), *target))
        start += duration + rng.uniform(c.burst_gap_min, c.burst_gap_max)
    return np.array(rows, dtype=np.float64).reshape(-1, BURST_ROW), phase


def burst_schedule(config: InteractionConfig) -> np.ndarray:
    """The reaching intents within one horizon, (n, BURST_ROW) [start s, duration s, peak force N,
    target x m, target y m]; the target is the far target or the rest posture."""
    return _draws(config)[0]


def pack_interaction(config: InteractionConfig) -> np.ndarray:
    """The model as the flat vector `interaction_force_k` reads (layout I_*), intents drawn from seed."""
    c = config
    bursts, phase = _draws(c)
    I = np.zeros(I_SIZE)  # noqa: E741 (the packed-vector name used across the project: P, D, I)
    I[I_K], I[I_B] = c.stiffness, c.damping
    I[I_REST_X], I[I_REST_Y] = c.rest_x, c.rest_y
    I[I_TONE_DEPTH], I[I_TONE_OMEGA] = c.tone_depth, 2.0 * math.pi / c.tone_period
    I[I_CAPTURE] = c.capture_radius
    I[I_TREMOR_AMP], I[I_TREMOR_OMEGA] = c.tremor_amplitude, 2.0 * math.pi * c.tremor_frequency
    I[I_TREMOR_PHASE] = phase
    I[I_TREMOR_UX], I[I_TREMOR_UY] = math.cos(c.tremor_angle), math.sin(c.tremor_angle)
    I[I_F_MAX], I[I_HORIZON], I[I_N_BURSTS] = c.force_limit, c.horizon, bursts.shape[0]
    I[I_TARGET_X], I[I_TARGET_Y] = c.target_x, c.target_y
    I[I_CAPABILITY], I[I_CUE_MOVE], I[I_CUE_DWELL], I[I_CUE_START] = (
        c.capability, c.cue_move_time, c.cue_dwell, c.cue_start)
    I[I_CUE_K], I[I_CUE_B], I[I_VOL_MAX] = c.cue_stiffness, c.cue_damping, c.voluntary_force_max
    I[I_FATIGUE_FLOOR], I[I_FATIGUE_N] = c.fatigue_floor, c.fatigue_repetitions
    I[I_SPAS_B], I[I_SPAS_SPEED] = c.spasticity_damping, c.spasticity_speed
    I[I_BURSTS:I_BURSTS + bursts.size] = bursts.ravel()
    return I


@njit
def intent_pulse_k(s: float) -> float:
    """The bell-shaped intent envelope at normalised time s in [0, 1]: 16 s^2 (1 - s)^2, the
    minimum-jerk speed profile scaled to a peak of 1 at s = 1/2 (Flash & Hogan 1985); zero, with zero
    slope, at both ends, so a pulse starts and ends without a jump in force or its rate."""
    return 16.0 * s * s * (1.0 - s) * (1.0 - s)


@njit
def cue_k(I: np.ndarray, t: float) -> tuple[float, float, float, float, float]:  # noqa: E741
    """The patient's cue at time t: position (m), velocity (m/s) and the repetition index n (0 for
    the first out-and-back). Minimum-jerk rest -> target, dwell, target -> rest, dwell."""
    rx, ry = I[I_REST_X], I[I_REST_Y]
    dx, dy = I[I_TARGET_X] - rx, I[I_TARGET_Y] - ry
    move, dwell = I[I_CUE_MOVE], I[I_CUE_DWELL]
    tau = t - I[I_CUE_START]
    if tau <= 0.0:
        return rx, ry, 0.0, 0.0, 0.0
    period = 2.0 * (move + dwell)
    n = float(math.floor(tau / period))
    phase = tau - n * period
    back = phase >= move + dwell
    if back:
        phase -= move + dwell
    if phase >= move:
        s, ds = 1.0, 0.0
    else:
        u = phase / move
        s = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
        ds = 30.0 * u * u * (1.0 - u) * (1.0 - u) / move
    if back:
        s, ds = 1.0 - s, -ds
    return rx + s * dx, ry + s * dy, ds * dx, ds * dy, n


@njit
def interaction_force_k(I: np.ndarray, t: float, x: float, y: float, vx: float,  # noqa: E741
                        vy: float) -> tuple[float, float]:
    """Force (fx, fy) in N the hand exerts on the handle at time t (s), handle at (x, y) m moving at
    (vx, vy) m/s, base frame. The velocity enters only the passive damper. No allocation."""
    tone = 1.0 + I[I_TONE_DEPTH] * math.sin(I[I_TONE_OMEGA] * t)
    k = I[I_K] * tone
    b = I[I_B] * tone
    fx = -k * (x - I[I_REST_X]) - b * vx
    fy = -k * (y - I[I_REST_Y]) - b * vy
    tm = t % I[I_HORIZON]
    for i in range(int(I[I_N_BURSTS])):
        row = I_BURSTS + BURST_ROW * i
        start = I[row + BURST_START]
        if start > tm:
            break
        duration = I[row + BURST_DURATION]
        if tm < start + duration:  # intents never overlap: gaps are >= 0
            a = I[row + BURST_FORCE] * intent_pulse_k((tm - start) / duration)
            dx, dy = I[row + BURST_TARGET_X] - x, I[row + BURST_TARGET_Y] - y
            pull = a / math.sqrt(dx * dx + dy * dy + I[I_CAPTURE] * I[I_CAPTURE])
            fx += pull * dx
            fy += pull * dy
    if I[I_CAPABILITY] > 0.0:
        cx, cy, cvx, cvy, n = cue_k(I, t)
        floor = I[I_FATIGUE_FLOOR]
        cap = I[I_CAPABILITY] * (floor + (1.0 - floor) * math.exp(-n / I[I_FATIGUE_N]))
        ux = cap * (I[I_CUE_K] * (cx - x) + I[I_CUE_B] * (cvx - vx) + k * (x - I[I_REST_X]) + b * vx)
        uy = cap * (I[I_CUE_K] * (cy - y) + I[I_CUE_B] * (cvy - vy) + k * (y - I[I_REST_Y]) + b * vy)
        vol = math.sqrt(ux * ux + uy * uy)
        if vol > cap * I[I_VOL_MAX]:
            ux *= cap * I[I_VOL_MAX] / vol
            uy *= cap * I[I_VOL_MAX] / vol
        fx += ux
        fy += uy
    speed = math.sqrt(vx * vx + vy * vy)
    if I[I_SPAS_B] > 0.0 and speed > I[I_SPAS_SPEED]:
        resist = I[I_SPAS_B] * (speed - I[I_SPAS_SPEED]) / speed
        fx -= resist * vx
        fy -= resist * vy
    tremor = I[I_TREMOR_AMP] * math.sin(I[I_TREMOR_OMEGA] * t + I[I_TREMOR_PHASE])
    fx += tremor * I[I_TREMOR_UX]
    fy += tremor * I[I_TREMOR_UY]
    norm = math.sqrt(fx * fx + fy * fy)
    if norm > I[I_F_MAX]:
        scale = I[I_F_MAX] / norm
        fx *= scale
        fy *= scale
    return fx, fy
