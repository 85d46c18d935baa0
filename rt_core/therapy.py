"""Therapy modes: how much the robot leads, inside the ordinary bounded torque path.

A mode only shapes the reference the FBC law is handed (the "law reference"); the task reference,
every safety check that reads it, the saturation, the faults and the e-stop path stay exactly as in
passive tracking (docs/THERAPY.md section 4). With the assistance level a (0..1) and the resistance
weight r (0..1) the law reference is

    q_law   = q_hat  + a (q_ref  - q_hat)
    dq_law  = dq_hat + a (dq_ref - dq_hat)
    ddq_law = a ddq_ref + (1 - a) (d_hat [fbc_dfk only] - c_lead dq_hat + r M^-1 J^T f_res)
    f_res   = -(B + F / sqrt(|v|^2 + v_eps^2)) v,      v = J dq_hat (handle velocity)

so that the FBC law vt = ddq_law + kd (dq_law - dq_hat) + kp (q_law - q_hat) - d_hat becomes

    vt = a [ddq_ref + kd (dq_ref - dq_hat) + kp (q_ref - q_hat) - d_hat] - (1 - a) c_lead dq_hat
         + (1 - a) r M^-1 J^T f_res:

the robot always carries its own weight and friction (G, the friction feed-forward at the law's
speed) and applies the fraction a of its tracking; at a = 0 it is free-drive's lightly damped arm
and the patient moves it. a = 1, r = 0 is passive tracking (the law reference is then the task
reference, bit for bit).

Assist-as-needed (and resistive, which adds f_res at r = 1) schedules a every cycle with a forgetting
factor and a dead band on the handle error e = |x(q_ref) - x(q_hat)| (Emken, Benitez & Reinkensmeyer,
J. NeuroEng. Rehabil. 4:8, 2007: an error-based assistance with a forgetting factor that bounds the
error and reduces the assistance while the error is small; Wolbrecht et al., IEEE TNSRE 16(3), 2008:
the decay lets the patient lead; the adjustable error bound of Pehlivan, Losey & O'Malley, IEEE T-RO
32(1), 2016), judged a little ahead so that it grows before the error leaves the bound:

    a_next = clip(f a + g dt (e_j - eps)+ / eps,  a_min, 1),   f = exp(-dt / T_f),
    e_j = max(|e|, |e + T_a de/dt|)

The resistance is weighted by 1 - a: where the patient falls behind and the robot takes over, it
stops opposing them (a robot that resists at full strength while it assists fights itself: the
resistance alone pushed the arm 5.89 mm behind a 5 mm bound, docs/THERAPY.md).

A switch of mode is bumpless: a and r move towards the new mode's values (passive: a = 1, r = 0;
resistive: r = 1) by at most dt / transfer_time per cycle, never in a step.

`therapy_law_k` runs once per RT cycle inside `rt_core.cycle.rt_cycle`; it never allocates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from model.arm import fk_sc_k, jacobian_sc_k, mass_sc_k, solve_mass_k
from model.jit import njit, njit_inline
from model.params import ItbotParams, bounded_field, check_bounded
from wire.layout import Field, Layout

THERAPY_MODES = ("passive", "assist", "resistive")
"""Mode names by code (`TH_PASSIVE` ...). Free-drive ("free" at the HMI) is the daemon's FREE_DRIVE
mode (docs/STATE_MACHINE.md section 8), not one of these: it replaces the task reference."""
TH_PASSIVE, TH_ASSIST, TH_RESISTIVE = range(3)

JOINT_PER_HANDLE_MAX = 6.5
"""rad/m: the largest joint error per handle error, max |J^-1| (largest singular value) over the
simple and repetitive tasks' paths (measured: 6.46 rad/m). A handle error bound maps to at most this
times the bound at a joint, which the following-error check ([safety] following_error) must allow."""

# TH: constants of the law (packed once per configuration).
THERAPY_CONSTANTS = Layout("therapy law constants TH", (
    Field("forget", 1, "-", "f = exp(-dt / forgetting_time): assistance kept per cycle"),
    Field("grow", 1, "-", "growth_rate * dt: assistance gained per cycle per bound of excess error"),
    Field("amin", 1, "-", "assistance floor"),
    Field("step", 1, "-", "dt / transfer_time: the largest change of a and r per cycle"),
    Field("veps", 1, "m/s", "regularisation speed of the opposing force"),
    Field("damp", 1, "1/s", "viscous damping where the assistance is 0 (flat acceleration per joint speed)"),
    Field("lead", 1, "s", "the error is judged this far ahead"),
))
TH_FORGET = THERAPY_CONSTANTS.offset("forget")
TH_GROW = THERAPY_CONSTANTS.offset("grow")
TH_AMIN = THERAPY_CONSTANTS.offset("amin")
TH_STEP = THERAPY_CONSTANTS.offset("step")
TH_VEPS = THERAPY_CONSTANTS.offset("veps")
TH_DAMP = THERAPY_CONSTANTS.offset("damp")
TH_LEAD = THERAPY_CONSTANTS.offset("lead")
TH_SIZE = THERAPY_CONSTANTS.size

# W: the law's state and settings (a slice of the daemon state vector, rt_core.state D_THERAPY).
THERAPY_STATE = Layout("therapy law state TW", (
    Field("mode", 1, "-", "TH_* code in force"),
    Field("bound", 1, "m", "error bound eps"),
    Field("damping", 1, "N*s/m", "B, resistive"),
    Field("force", 1, "N", "F, resistive"),
    Field("assist", 1, "-", "a"),
    Field("resist", 1, "-", "r"),
    Field("error", 1, "m", "handle error e of the last cycle"),
))
TW_MODE = THERAPY_STATE.offset("mode")
TW_BOUND = THERAPY_STATE.offset("bound")
TW_DAMPING = THERAPY_STATE.offset("damping")
TW_FORCE = THERAPY_STATE.offset("force")
TW_ASSIST = THERAPY_STATE.offset("assist")
TW_RESIST = THERAPY_STATE.offset("resist")
TW_ERROR = THERAPY_STATE.offset("error")
TW_SIZE = THERAPY_STATE.size


def _bounded(default: float, unit: str, lo: float, hi: float, source: str) -> Any:
    """`model.params.bounded_field`, its source naming the range [lo, hi] a configuration may set."""
    return bounded_field(default, unit, lo, hi, f"{source}; allowed {lo:g}-{hi:g} {unit}")


@dataclass(frozen=True)
class TherapyConfig:
    """The `[therapy]` table: the defaults of the modes and the most a command may ask for."""

    bound: float = _bounded(0.005, "m", 0.001, 0.05, "assumption: handle error tolerated before the "
                            "assistance grows (the patient leads within it); a command may set up to "
                            "bound_max")
    bound_max: float = _bounded(0.006, "m", 0.001, 0.05, "the largest bound a command may set: with J^-1 "
                                "up to 6.5 rad/m on the tasks' paths (largest singular value, measured, "
                                "docs/THERAPY.md) 6 mm is 0.039 rad, inside [safety] following_error (0.05 "
                                "rad), which stays in force")
    forgetting_time: float = _bounded(1.0, "s", 0.1, 60.0, "assumption: time constant of the assistance's "
                                      "decay while the error is small (forgetting factor exp(-dt/T), Emken "
                                      "et al. 2007)")
    anticipation: float = _bounded(0.2, "s", 0.0, 0.5, "assumption: the error is judged this far ahead, "
                                   "norm(e + T de/dt), two response times of the tracking loop (kp = 100 "
                                   "1/s^2: 10 rad/s), so the assistance grows before the error leaves the "
                                   "bound (0.1 s left 3 % margin on the weak patient, 0.2 s 9 %; measured)")
    growth_rate: float = _bounded(200.0, "1/s", 0.1, 1000.0, "assumption: assistance gained per second per "
                                  "bound of error beyond the bound")
    assist_min: float = _bounded(0.0, "-", 0.0, 1.0, "assumption: the least assistance (0: the patient "
                                 "may lead entirely within the bound)")
    transfer_time: float = _bounded(0.25, "s", 0.02, 5.0, "assumption: the fastest change of the "
                                    "assistance from 0 to 1 (and of the resistance), so a switch is "
                                    "bumpless")
    lead_damping: float = _bounded(1.0, "1/s", 0.0, 50.0, "assumption: viscous damping where the "
                                   "assistance is 0, as free-drive's free_drive_damping (flat acceleration "
                                   "per joint speed; the arm's inertia times this is N m s/rad): the patient "
                                   "moves a gravity- and friction-compensated, lightly damped arm")
    damping: float = _bounded(5.0, "N*s/m", 0.0, 30.0, "assumption: resistive viscosity at the handle "
                              "(hand viscosity is a few to ~20 N s/m, Tsuji et al. 1995)")
    force: float = _bounded(2.0, "N", 0.0, 10.0, "assumption: resistive opposing force at the handle, "
                            "below the patient model's voluntary_force_max 15 N")
    damping_max: float = _bounded(20.0, "N*s/m", 0.0, 30.0, "assumption: the most resistive viscosity a "
                                  "command may set")
    force_max: float = _bounded(5.0, "N", 0.0, 10.0, "assumption: the most opposing force a command may set")
    force_speed: float = _bounded(0.01, "m/s", 0.001, 0.1, "assumption: below this handle speed the "
                                  "opposing force is proportional to the speed (no kick at rest)")

    def __post_init__(self) -> None:
        for f in fields(self):
            check_setting(f.name, getattr(self, f.name), f.metadata["lo"], f.metadata["hi"],
                          f.metadata["unit"])
        check_setting("bound", self.bound, 0.0, self.bound_max, "m", "bound_max")
        for name in ("damping", "force"):
            check_setting(name, getattr(self, name), 0.0, getattr(self, name + "_max"),
                          _UNITS[name], f"{name}_max")

    def settings(self, mode: str, bound: float | None = None, damping: float | None = None,
                 force: float | None = None) -> tuple[int, float, float, float]:
        """(mode code, bound, damping, force) of a request, the defaults where not given; ValueError
        (one line naming the bound) for an unknown mode or a value out of range."""
        if mode not in THERAPY_MODES:
            raise ValueError(f"therapy mode {mode!r}: unknown; valid: {', '.join(THERAPY_MODES)} (and free: "
                             "free-drive)")
        lowest = next(f.metadata["lo"] for f in fields(self) if f.name == "bound")
        b = self.bound if bound is None else check_setting("bound", bound, lowest, self.bound_max, "m",
                                                           "[therapy] bound_max")
        d = self.damping if damping is None else check_setting("damping", damping, 0.0, self.damping_max,
                                                               "N*s/m", "[therapy] damping_max")
        f = self.force if force is None else check_setting("force", force, 0.0, self.force_max, "N",
                                                           "[therapy] force_max")
        return THERAPY_MODES.index(mode), b, d, f


_UNITS = {"damping": "N*s/m", "force": "N"}


def check_setting(name: str, value: Any, lo: float, hi: float, unit: str, bound_name: str = "") -> float:
    """`value` as a float, or ValueError naming the setting, the value and the allowed range."""
    return check_bounded(f"therapy {name}", value, lo, hi, unit, bound_name=bound_name)


def pack_therapy(config: TherapyConfig, params: ItbotParams) -> np.ndarray:
    """TH for `therapy_law_k` at the RT period of `params`."""
    dt = params.timing.rt_dt
    TH = np.zeros(TH_SIZE)
    TH[TH_FORGET] = math.exp(-dt / config.forgetting_time)
    TH[TH_GROW] = config.growth_rate * dt
    TH[TH_AMIN] = config.assist_min
    TH[TH_STEP] = dt / config.transfer_time
    TH[TH_VEPS] = config.force_speed
    TH[TH_DAMP] = config.lead_damping
    TH[TH_LEAD] = config.anticipation
    return TH


def new_therapy_state(config: TherapyConfig) -> np.ndarray:
    """W at start-up: passive, full assistance, no resistance, the configured defaults."""
    W = np.zeros(TW_SIZE)
    W[TW_MODE] = TH_PASSIVE
    W[TW_BOUND], W[TW_DAMPING], W[TW_FORCE] = config.bound, config.damping, config.force
    W[TW_ASSIST] = 1.0
    return W


def therapy_status(W: np.ndarray, free_drive: bool = False) -> dict[str, Any]:
    """The therapy mode in force, its settings and the law's assistance and resistance, from the
    law's state W (TW_* layout) as `status` and telemetry report it (docs/PROTOCOL.md); `free_drive`:
    the daemon is in FREE_DRIVE (mode "free")."""
    return {"mode": "free" if free_drive else THERAPY_MODES[int(W[TW_MODE])], "bound_m": float(W[TW_BOUND]),
            "damping_n_s_m": float(W[TW_DAMPING]), "force_n": float(W[TW_FORCE]),
            "assistance": float(W[TW_ASSIST]), "resistance": float(W[TW_RESIST])}


@njit
def _towards(x: float, target: float, step: float) -> float:
    if x < target:
        return min(x + step, target)
    return max(x - step, target)


@njit_inline
def therapy_law_k(TH: np.ndarray, W: np.ndarray, P: np.ndarray, S_x: np.ndarray, ref: np.ndarray,
                  compensated: bool, adapt: bool, law: np.ndarray) -> tuple[float, float]:
    """One cycle: update a and r, write the law reference `law` (6) from the task reference `ref` (6)
    and the filter's prior state S_x (th1, dth1, th2, dth2, d1, dd1, d2, dd2). `adapt` False (a held
    fault's stop) moves towards passive whatever the mode. `compensated`: the law rejects d_hat
    (fbc_dfk). P: the controller's model. Returns the handle position of `ref` on P (m), which the
    law needs for its error and the cycle's telemetry row reports (computed once)."""
    q1, dq1, q2, dq2 = S_x[0], S_x[1], S_x[2], S_x[3]
    # sin/cos of the reference and of the state once, for the positions and the Jacobians
    rs1, rc1, rs2, rc2 = math.sin(ref[0]), math.cos(ref[0]), math.sin(ref[3]), math.cos(ref[3])
    s1, c1, s2, c2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)
    xr, yr = fk_sc_k(P, rs1, rc1, rs2, rc2)
    x, y = fk_sc_k(P, s1, c1, s2, c2)
    ex, ey = xr - x, yr - y
    e = math.sqrt(ex * ex + ey * ey)
    W[TW_ERROR] = e
    mode = int(W[TW_MODE]) if adapt else TH_PASSIVE
    step = TH[TH_STEP]
    a = W[TW_ASSIST]
    if mode == TH_PASSIVE:
        a = _towards(a, 1.0, step)
    else:
        r11, r12, r21, r22 = jacobian_sc_k(P, rs1, rc1, rs2, rc2)
        j11, j12, j21, j22 = jacobian_sc_k(P, s1, c1, s2, c2)
        px = ex + TH[TH_LEAD] * (r11 * ref[1] + r12 * ref[4] - j11 * dq1 - j12 * dq2)
        py = ey + TH[TH_LEAD] * (r21 * ref[1] + r22 * ref[4] - j21 * dq1 - j22 * dq2)
        judged = max(e, math.sqrt(px * px + py * py))
        excess = max(judged - W[TW_BOUND], 0.0) / W[TW_BOUND]
        a = min(max(TH[TH_FORGET] * a + TH[TH_GROW] * excess, TH[TH_AMIN]), 1.0)
    r = _towards(W[TW_RESIST], 1.0 if mode == TH_RESISTIVE else 0.0, step)
    W[TW_ASSIST] = a
    W[TW_RESIST] = r
    if a == 1.0 and r == 0.0:
        for i in range(6):
            law[i] = ref[i]
        return xr, yr
    law[0] = q1 + a * (ref[0] - q1)
    law[1] = dq1 + a * (ref[1] - dq1)
    law[3] = q2 + a * (ref[3] - q2)
    law[4] = dq2 + a * (ref[4] - dq2)
    lead = 1.0 - a
    law[2] = a * ref[2] + lead * ((S_x[4] if compensated else 0.0) - TH[TH_DAMP] * dq1)
    law[5] = a * ref[5] + lead * ((S_x[6] if compensated else 0.0) - TH[TH_DAMP] * dq2)
    if r > 0.0:
        j11, j12, j21, j22 = jacobian_sc_k(P, s1, c1, s2, c2)
        vx = j11 * dq1 + j12 * dq2
        vy = j21 * dq1 + j22 * dq2
        coulomb = W[TW_FORCE] / math.sqrt(vx * vx + vy * vy + TH[TH_VEPS] * TH[TH_VEPS])
        weight = r * lead  # the resistance gives way as the assistance takes over (module docstring)
        fx = -weight * (W[TW_DAMPING] + coulomb) * vx
        fy = -weight * (W[TW_DAMPING] + coulomb) * vy
        m11, m12, m22 = mass_sc_k(P, c2)
        w1, w2 = solve_mass_k(m11, m12, m22, j11 * fx + j21 * fy, j12 * fx + j22 * fy)
        law[2] += w1
        law[5] += w2
    return xr, yr
