"""Offline closed-loop simulation: the daemon's own RT cycle against the `virtual` plant, in one
compiled loop, in virtual time.

`simulate` builds what the daemon builds for the `virtual` backend (`rt_core.cycle.RtBuffers` on
the controller's machine, a `drivers.virtual.VirtualPlant` on the plant's) and drives them in the
daemon loop's order, one exchange then one `rt_cycle` per period, from compiled code (`_drive`):
the mode machine, the safety checks, the brakes and the mailbox all run. Each run starts as a
session does: the arm at rest at the task's start, held by its brakes; the filter settles with the
torque off; `enable` (hold, the brakes open); `start` of the task, preceded by an approach move from
rest when the task's first sample moves (the paper's sinusoid). The log holds the task's cycles;
the disturbance, hall faults, setpoint jitter and the patient model's hand act from the task's
start (the hand on its own clock started there, so its cues are in step with the task, as the
scenarios' patients are timed: docs/THERAPY.md). A fault latches as in the daemon
(`SimResult.faults`).

"full" fidelity is the deployed stack: the RT cycle sees only hall counts and commands motor
currents; the FPGA emulation runs 20 x 50 us substeps of PI current control, motor electrics,
gearbox, friction and rigid-body physics per 1 ms period. "ideal" fidelity is the paper's Simulink
setting behind the same cycle: the joint torque is applied directly to the rigid body and the plant
measures the exact angles and speeds (`VirtualPlant(fidelity="ideal")`).

The task's cycles run in one compiled call, so the wall time measured around it is the simulation
speed with compilation excluded (the lead-in's first call compiles, with the same argument types).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from drivers.virtual import VirtualPlant, exchange_k
from fpga_sim.drive import X_HOLD1, X_LATE, X_MISS1
from hmi.metrics import tracking_metrics
from hmi.session import Session
from model.arm import fk_k, pack_model
from model.jit import compile_notice, njit
from model.params import DEFAULT_PARAMS, ItbotParams
from rt_core import control
from rt_core import cycle as C
from rt_core import mailbox as MB
from rt_core import state as ST
from rt_core.control import O_DHAT, O_DQHAT, O_QHAT, O_SAT
from rt_core.effort import EF_F, EF_F_SD, EF_TAU, pack_effort
from rt_core.plant import EFFORT_CURRENT, SENS_COUNT1, SENS_EFFORT1, SENS_EFFORT_KIND, SENS_FX, SENS_TRUE_Q1
from rt_core.safety import (
    FAULT_NAMES,
    L_ALIVE_N,
    L_DT,
    L_HOLD_SPEED,
    L_PERIOD_NS,
    L_RAMP_N,
    L_SETTLE_N,
    L_START_TOL,
    SafetyConfig,
)
from rt_core.telemetry import T_MODE, T_TAUP1
from rt_core.therapy import TW_SIZE, TherapyConfig, therapy_status
from rt_core.trajectory import approach
from wire.layout import Field, Layout
from wire.state import MODE_ENABLED, MODE_NAMES

FIDELITIES = ("ideal", "full")
EFFORT_SETTLE = 500  # cycles: the filter's start-up, left out of the effort estimate's error
COMMAND_TIMEOUT = 5.0  # s of simulated time a command may wait in the mailbox (the brakes opening)
HOLD_BEFORE_START = 1.0  # s the session holds after enable before it starts the task: the brakes open
# (0.05-0.1 s) and the filter's disturbance estimate, cleared when the torque came on, settles (a slow
# estimate such as smooth-hold's lets the arm sag up to 1 degree in its first 0.2 s), as a user who
# presses start after the enable finds it

# Columns of the per-cycle log (one row per RT cycle of the task, values the cycle saw or computed).
LOG_COLUMNS = Layout("simulation log", (
    Field("t", 1, "s", "time since the task's first cycle"),
    Field("q", 2, "rad", "true joint angles at the cycle's sample"),
    Field("qref", 2, "rad", "the cycle's reference: the task's, or a smooth stop's after a fault"),
    Field("qhat", 2, "rad", "filter estimate"),
    Field("dqhat", 2, "rad/s", "filter velocity estimate"),
    Field("dhat", 2, "rad/s^2", "estimated disturbance acceleration"),
    Field("tau", 2, "N m", "joint torque sent to the plant, saturated; zero with the torque off"),
    Field("imeas", 2, "A", "measured motor currents; zero in ideal fidelity"),
    Field("f", 2, "N", "human force on the handle over the period that ended at the sample"),
    Field("xy", 2, "m", "end-effector position"),
    Field("xyref", 2, "m", "end-effector reference"),
    Field("sat", 2, "-", "torque saturated in this cycle (0/1)"),
    Field("dqref", 2, "rad/s", "reference velocity"),
    Field("count", 2, "counts", "hall counts as read (whole numbers); NaN in ideal fidelity"),
    Field("tauh", 2, "N m", "estimated patient torque per joint, rt_core.effort"),
    Field("fhat", 2, "N", "estimated handle force, base frame"),
    Field("fhat_sd", 2, "N", "its 1-sigma from the filter covariance"),
    Field("mode", 1, "-", "the daemon mode after the cycle (wire.protocol MODE_*)"),
    Field("fault", 1, "-", "the latched fault code after the cycle (rt_core.safety F_*), 0 = none"),
))
LOG_T = LOG_COLUMNS.offset("t")
LOG_Q = LOG_COLUMNS.offset("q")
LOG_QREF = LOG_COLUMNS.offset("qref")
LOG_QHAT = LOG_COLUMNS.offset("qhat")
LOG_DQHAT = LOG_COLUMNS.offset("dqhat")
LOG_DHAT = LOG_COLUMNS.offset("dhat")
LOG_TAU = LOG_COLUMNS.offset("tau")
LOG_IMEAS = LOG_COLUMNS.offset("imeas")
LOG_F = LOG_COLUMNS.offset("f")
LOG_XY = LOG_COLUMNS.offset("xy")
LOG_XYREF = LOG_COLUMNS.offset("xyref")
LOG_SAT = LOG_COLUMNS.offset("sat")
LOG_DQREF = LOG_COLUMNS.offset("dqref")
LOG_COUNT = LOG_COLUMNS.offset("count")
LOG_TAUH = LOG_COLUMNS.offset("tauh")
LOG_FHAT = LOG_COLUMNS.offset("fhat")
LOG_FHAT_SD = LOG_COLUMNS.offset("fhat_sd")
LOG_MODE = LOG_COLUMNS.offset("mode")
LOG_FAULT = LOG_COLUMNS.offset("fault")
LOG_SIZE = LOG_COLUMNS.size

RIPPLE_CUTOFF = 5.0  # Hz: torque ripple is the peak-to-peak of the torque's content above this
REST_MIN = 0.5  # s: the shortest stretch of reference at rest the ripple is measured over


class SimError(RuntimeError):
    """The simulated session could not start the task (the cycle refused enable or start); `faults`:
    what the cycle had latched by then, as in SimResult.faults (times before the task's start)."""

    def __init__(self, message: str, faults: list[tuple[float, str, int]] | None = None) -> None:
        super().__init__(message)
        self.faults = faults or []


@dataclass
class SimResult:
    """Log and metrics of one run. `log` columns are the L_* constants; `faults` what the RT cycle
    latched: (time s since the task's start, fault name, joint 1/2 or 0), the latched one first, then
    every other check that tripped from then on (at the latch time: the cycle keeps no later times)."""

    scenario: str
    fidelity: str
    controller: str
    log: np.ndarray
    rtf: float
    notes: list[str] = field(default_factory=list)
    has_patient: bool = False  # a patient model pushed the handle (LOG_F is its true force)
    faults: list[tuple[float, str, int]] = field(default_factory=list)
    lead_in: float = 0.0  # s of the session before the task's first cycle (settle, enable, approach)
    therapy: dict = field(default_factory=dict)  # the therapy mode at the end (therapy_status)
    rtf_cpu: float = math.nan  # the real-time factor in the thread's CPU time: `rtf` without the time
    # the process waited for a core (on a shared machine the wall-clock figure is mostly that wait)

    @property
    def t(self) -> np.ndarray:
        return self.log[:, LOG_T]

    def col(self, start: int) -> np.ndarray:
        return self.log[:, start:start + 2]

    def metrics(self) -> dict:
        """hmi.metrics.tracking_metrics of the true state (MAE, SDE, max per joint; Cartesian), plus
        the keys `itbot sim --json` documents in metres, torque peaks and saturated cycles."""
        m = tracking_metrics(self.col(LOG_Q), self.col(LOG_QREF), self.col(LOG_XY), self.col(LOG_XYREF))
        m["cart_mae_m"] = m["cart_mae_mm"] / 1e3
        m["cart_max_err_m"] = m["cart_max_err_mm"] / 1e3
        m["max_abs_tau_nm"] = np.abs(self.col(LOG_TAU)).max(axis=0).tolist()
        m["saturated_cycles"] = self.col(LOG_SAT).sum(axis=0).astype(int).tolist()
        # the task's dwells only: after a latched fault the reference stops and the stop's torque is
        # no hold a patient feels as ripple
        calm = np.searchsorted(self.t, min(t for t, _, _ in self.faults)) if self.faults else self.t.shape[0]
        m["ripple_rest_nm"] = rest_ripple(self.t[:calm], self.col(LOG_DQREF)[:calm], self.col(LOG_TAU)[:calm])
        m["faults"] = [f"{name} j{joint} at {t:.3f} s" if joint else f"{name} at {t:.3f} s"
                       for t, name, joint in self.faults]
        m["final_mode"] = MODE_NAMES[int(self.log[-1, LOG_MODE])]
        m["therapy"] = self.therapy
        if self.has_patient:  # the effort estimate against the patient model's true force
            skip = min(EFFORT_SETTLE, self.log.shape[0] // 2)
            true, err = self.col(LOG_F)[skip:], (self.col(LOG_FHAT) - self.col(LOG_F))[skip:]
            m["patient_force_rms_n"] = float(np.sqrt(np.mean(np.sum(true ** 2, axis=1))))
            m["force_estimate_rms_error_n"] = float(np.sqrt(np.nanmean(np.sum(err ** 2, axis=1))))
        return m

    def session(self) -> Session:
        """The run as an `hmi.session.Session` (the report's input): estimated angles and speeds, the
        true handle position, the patient-effort estimate."""
        return Session(self.t - self.t[0], self.col(LOG_QHAT), self.col(LOG_DQHAT), self.col(LOG_XY),
                       self.col(LOG_XYREF), self.col(LOG_TAUH), self.col(LOG_FHAT),
                       f"{self.scenario} ({self.fidelity}, {self.controller})", "itbot sim")


def highpass_p2p(x: np.ndarray, dt: float, cutoff: float = RIPPLE_CUTOFF) -> float:
    """Peak-to-peak of the part of the samples `x` above `cutoff` Hz: an ideal (brick-wall) high-pass
    by FFT of the even extension [x, reversed x], which has no jump at the window's ends and so no
    spurious broadband leakage from a level or a slope that differs between them."""
    n = x.shape[0]
    spectrum = np.fft.rfft(np.concatenate([x, x[::-1]]))
    spectrum[np.fft.rfftfreq(2 * n, dt) < cutoff] = 0.0
    high = np.fft.irfft(spectrum, 2 * n)[:n]
    return float(high.max() - high.min())


def rest_segments(t: np.ndarray, dq_ref: np.ndarray, min_length: float = REST_MIN) -> list[tuple[int, int]]:
    """[start, stop) sample ranges of at least `min_length` s where the reference of both joints is at
    rest (zero velocity): the dwells of a task."""
    rest = np.all(dq_ref == 0.0, axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], rest.astype(np.int8), [0]])))
    dt = t[1] - t[0] if t.shape[0] > 1 else 1.0
    pairs = zip(edges[::2], edges[1::2], strict=True)
    return [(int(a), int(b)) for a, b in pairs if (b - a) * dt >= min_length]


def rest_ripple(t: np.ndarray, dq_ref: np.ndarray, tau: np.ndarray) -> list[float]:
    """Torque ripple at rest per joint (N m): the largest peak-to-peak above RIPPLE_CUTOFF over the
    dwells of the reference (`rest_segments`); NaN when the reference never rests."""
    segments = rest_segments(t, dq_ref)
    if not segments:
        return [math.nan, math.nan]
    dt = t[1] - t[0]
    return [max(highpass_p2p(tau[a:b, j], dt) for a, b in segments) for j in range(2)]


@njit
def _cartesian_path(P: np.ndarray, log: np.ndarray, joint_column: int, cartesian_column: int) -> None:
    """Fill a Cartesian column pair of the log from a joint column pair on the geometry P, after the
    timed run (the forward kinematics' four sines per row kept out of the simulated periods)."""
    for k in range(log.shape[0]):
        log[k, cartesian_column], log[k, cartesian_column + 1] = fk_k(P, log[k, joint_column],
                                                                      log[k, joint_column + 1])


HALL_FAULTS = ("missing", "stuck")


@dataclass(frozen=True)
class HallFault:
    """A sensor fault of one joint's hall counting, injected into the FPGA emulation at time `t` (s).

    "missing": the next `counts` edges are not counted, so the count lags the angle by that many for
    the rest of the run (a lost edge, as from a noisy hall line). "stuck": the count and the edge
    registers read frozen for `duration` s and then live again (a stuck read-out; the count jumps).
    """

    joint: int  # 0 or 1
    kind: str
    t: float
    duration: float = 0.0
    counts: int = 1

    def __post_init__(self) -> None:
        if self.joint not in (0, 1) or self.kind not in HALL_FAULTS:
            raise ValueError(f"hall fault: joint must be 0 or 1 and kind one of {HALL_FAULTS}, got "
                             f"{self.joint!r}, {self.kind!r}")
        times = (self.t, self.duration)
        if not all(math.isfinite(v) and v >= 0 for v in times):
            raise ValueError(f"hall fault: t = {self.t!r} and duration = {self.duration!r} must be >= 0 s")
        if isinstance(self.counts, bool) or not isinstance(self.counts, int) or self.counts < 1:
            raise ValueError(f"hall fault: counts = {self.counts!r} must be a whole number >= 1")


# Columns of the event table `_drive` applies to the FPGA's fault registers before an exchange.
_EV_CYCLE, _EV_REGISTER, _EV_VALUE, _EV_ADD = 0, 1, 2, 3


def _fault_events(faults: tuple[HallFault, ...], dt: float, first: int) -> np.ndarray:
    """The faults as rows [exchange, X register, value, add (1) or set (0)], sorted by exchange; a
    fault at time t of the task acts from the period after its cycle round(t / dt), the exchange
    `first` + that cycle + 1 of the run."""
    rows = []
    for f in faults:
        k = first + round(f.t / dt) + 1
        if f.kind == "missing":
            rows.append((k, X_MISS1 + f.joint, float(f.counts), 1.0))
        else:
            rows.append((k, X_HOLD1 + f.joint, 1.0, 0.0))
            rows.append((k + max(round(f.duration / dt), 1), X_HOLD1 + f.joint, 0.0, 0.0))
    rows.sort()
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


@njit
def _drive(V: np.ndarray, A: np.ndarray, D: np.ndarray, P: np.ndarray, X: np.ndarray, I: np.ndarray,  # noqa: E741
           patient: bool, hand: np.ndarray, command: np.ndarray, tau_dist: np.ndarray, f_ext: np.ndarray,
           meas: np.ndarray, rpc: np.ndarray, sens: np.ndarray, K: np.ndarray, S: np.ndarray, S0: np.ndarray,
           out: np.ndarray, ref: np.ndarray, staged: np.ndarray, serial: float, DS: np.ndarray,
           L: np.ndarray, K_staged: np.ndarray, S0_staged: np.ndarray, ring: np.ndarray, ring_seq: np.ndarray,
           row: np.ndarray, tau: np.ndarray, E: np.ndarray, TH: np.ndarray, n: int, until_ack: float,
           dist: np.ndarray,
           late: np.ndarray, events: np.ndarray, log: np.ndarray, t_task: float) -> int:
    """Up to n periods of the daemon loop: `drivers.virtual.exchange_k` (the plant's arrays first),
    then `rt_core.cycle.rt_cycle` (the RtBuffers arrays, DS its daemon state D), at daemon time
    seq x period, as the daemon's lockstep loop runs them. Before exchange k: `dist[k]` (if any) is
    the period's joint disturbance, `late[k]` (if any) its setpoint delay in substeps, and the
    `events` rows due are applied to the FPGA registers. Row k of `log` (if any) gets cycle k.
    Stops after the cycle that answers command `until_ack` (0: none); returns the cycles run."""
    period_ns = int(L[L_PERIOD_NS])
    dt = L[L_DT]
    e = 0
    for k in range(n):
        while e < events.shape[0] and events[e, _EV_CYCLE] <= k:
            reg = int(events[e, _EV_REGISTER])
            X[reg] = X[reg] + events[e, _EV_VALUE] if events[e, _EV_ADD] > 0.5 else events[e, _EV_VALUE]
            e += 1
        if dist.shape[0] > 0:  # element by element: an array assignment would copy through a temporary
            for i in range(tau_dist.shape[0]):
                tau_dist[i, 0] = dist[k, i, 0]
                tau_dist[i, 1] = dist[k, i, 1]
        if late.shape[0] > 0:
            X[X_LATE] = late[k]
        exchange_k(V, A, D, P, X, I, patient, hand, command, tau_dist, f_ext, meas, rpc, tau, sens)
        seq = DS[ST.D_SEQ]
        DS[ST.D_SLOT] = seq
        t = seq * dt
        C.rt_cycle(sens, K, S, S0, out, ref, staged, serial, DS, L, K_staged, S0_staged, ring, ring_seq, row,
                   tau, E, TH, t, 0, period_ns, 0)
        if log.shape[0] > 0:
            _log_row(log[k], sens, out, DS, row, tau, t - t_task)
        if until_ack > 0.0 and DS[ST.D_ACK_ID] == until_ack:
            return k + 1
    return n


@njit
def _log_row(r: np.ndarray, sens: np.ndarray, out: np.ndarray, DS: np.ndarray, row: np.ndarray,
             tau: np.ndarray, t: float) -> None:
    """One log row (L_*) from what the cycle saw and wrote; the handle position LOG_XY is filled from
    the true angles after the run (`_cartesian_path`)."""
    r[LOG_T] = t
    for j in range(2):
        r[LOG_Q + j] = sens[SENS_TRUE_Q1 + j]
        r[LOG_QREF + j] = DS[ST.D_REF + 3 * j]
        r[LOG_DQREF + j] = DS[ST.D_REF + 3 * j + 1]
        r[LOG_QHAT + j] = out[O_QHAT + j]
        r[LOG_DQHAT + j] = out[O_DQHAT + j]
        r[LOG_DHAT + j] = out[O_DHAT + j]
        r[LOG_TAU + j] = tau[j]
        r[LOG_SAT + j] = out[O_SAT + j]
        r[LOG_F + j] = sens[SENS_FX + j]
        r[LOG_COUNT + j] = sens[SENS_COUNT1 + j]
        r[LOG_IMEAS + j] = sens[SENS_EFFORT1 + j] if sens[SENS_EFFORT_KIND] == EFFORT_CURRENT else 0.0
        r[LOG_TAUH + j] = row[T_TAUP1 + EF_TAU + j]
        r[LOG_FHAT + j] = row[T_TAUP1 + EF_F + j]
        r[LOG_FHAT_SD + j] = row[T_TAUP1 + EF_F_SD + j]
    r[LOG_MODE] = row[T_MODE]
    r[LOG_FAULT] = DS[ST.D_FAULT]


@njit
def repeat_exchange(plant: tuple, tau: np.ndarray, sens: np.ndarray, n: int) -> None:
    """n exchanges of the virtual plant (`plant` = its kernel_args()) with a fixed actuation: the
    plant's share of `_drive`, for `itbot bench`."""
    V, A, D, P, X, I, patient, hand, command, tau_dist, f_ext, meas, rpc = plant  # noqa: E741
    for _ in range(n):  # the arguments spelt out: Numba cannot inline a call with *args
        exchange_k(V, A, D, P, X, I, patient, hand, command, tau_dist, f_ext, meas, rpc, tau, sens)


@njit
def repeat_cycle(cycle: tuple, n: int) -> None:
    """n RT cycles on the same sensor sample (`cycle` = the RtBuffers arrays in rt_cycle's order, the
    staged serial and the timing arguments left out): the cycle's share of `_drive`, for `itbot bench`."""
    sens, K, S, S0, out, ref, staged, D, L, K_staged, S0_staged, ring, ring_seq, row, tau, E, TH = cycle
    period_ns = int(L[L_PERIOD_NS])
    for k in range(n):
        C.rt_cycle(sens, K, S, S0, out, ref, staged, 0.0, D, L, K_staged, S0_staged, ring, ring_seq, row, tau,
                   E, TH, k * L[L_DT], 0, period_ns, 0)


_NONE = np.zeros(0)
_NO_DIST = np.zeros((0, 1, 2))
_NO_EVENTS = np.zeros((0, 4))
_NO_LOG = np.zeros((0, LOG_SIZE))


class SimSession:
    """A VirtualPlant and the daemon's RtBuffers, driven by `_drive` in lockstep: the simulator's
    session (module docstring). `run` is the one call into the compiled loop."""

    def __init__(self, plant: VirtualPlant, buffers: C.RtBuffers) -> None:
        self.plant = plant
        self.b = buffers

    def run(self, n: int, until_ack: float = 0.0, dist: np.ndarray = _NO_DIST, late: np.ndarray = _NONE,
            events: np.ndarray = _NO_EVENTS, log: np.ndarray = _NO_LOG, t_task: float = 0.0) -> int:
        """Up to n periods of `_drive` (its arguments after n), then `promote`; returns the cycles run."""
        b = self.b
        serial, staged = b.staged
        ran = _drive(*self.plant.kernel_args(), b.sens, b.K, b.S, b.S0, b.out, b.active[1], staged, serial,
                     b.D, b.L, b.K_staged, b.S0_staged, b.ring, b.ring_seq, b.row, b.tau, b.E, b.TH, n,
                     until_ack, dist, late, events, log, t_task)
        b.promote()
        return ran

    def command(self, cmd: int, arg0: float = 0.0, arg1: float = 0.0) -> int:
        """Post `cmd`, run until the cycle answers it; returns the cycles that took. SimError if the
        cycle refused it or did not answer within COMMAND_TIMEOUT."""
        b = self.b
        cid = b.post(cmd, arg0, arg1)
        ran = self.run(round(COMMAND_TIMEOUT / b.params.timing.rt_dt), until_ack=cid)
        ack = b.ack(cid)
        if ack is None or not ack.ok:
            b.cancel()
            what = "no answer" if ack is None else (
                f"ack {ack.code}, reason {ack.reason}, joint {ack.joint}, value {ack.value:.6g}, "
                f"limit {ack.limit:.6g}")
            fault = _latched(b.D, b.params, 0.0)
            latched = f", fault {fault[0][1]} joint {fault[0][2]} at {fault[0][0]:.3f} s" if fault else ""
            raise SimError(f"the RT cycle did not take command {cmd} in the simulated session: {what} "
                           f"(mode {MODE_NAMES[int(b.D[ST.D_MODE])]}{latched})", fault)
        return ran


def session_table(ref: np.ndarray, q_hold: np.ndarray, params: ItbotParams,
                  tolerance: float) -> tuple[np.ndarray, int]:
    """The table the session starts with the arm held at q_hold: `ref` itself if it starts at rest
    within `tolerance` (start_tolerance: the cycle takes it from there), else `ref` preceded by an
    approach move from rest at q_hold to its first sample (rt_core.trajectory.approach, as a task built from
    there gets one). Returns (table, rows before ref[0])."""
    first_q = np.array([ref[0, 0], ref[0, 3]])
    first_v = np.array([ref[0, 1], ref[0, 4]])
    at_rest = np.all(first_v == 0.0) and ref[0, 2] == ref[0, 5] == 0.0
    if at_rest and np.max(np.abs(first_q - q_hold)) <= tolerance:
        return np.ascontiguousarray(ref), 0
    lead = approach(q_hold, first_q, params, first_v, (ref[0, 2], ref[0, 5])).ref_array()
    return np.ascontiguousarray(np.vstack([lead[:-1], ref])), lead.shape[0] - 1


def open_session(params: ItbotParams, plant_params: ItbotParams, config: control.ControllerConfig,
                 fidelity: str, q_start: np.ndarray, interaction: np.ndarray | None,
                 safety: SafetyConfig | None, effort: np.ndarray | None,
                 therapy: TherapyConfig | None = None) -> SimSession:
    """The daemon's RtBuffers on `params` (with the `[therapy]` table `therapy`) and a VirtualPlant on
    `plant_params` at rest at q_start, brakes engaged, the patient's hand (if any) not yet on the handle."""
    plant = VirtualPlant(plant_params, q0=tuple(q_start), interaction="none" if interaction is None
                         else interaction, fidelity=fidelity)
    plant.open()
    plant.emulation.patient = False
    b = C.RtBuffers(params, config, safety or SafetyConfig(), ring_slots=2, lockstep=True, therapy=therapy)
    # the ideal plant is frictionless: so is the effort estimate's model of it
    b.E[:] = pack_effort(params, friction=fidelity == "full") if effort is None else effort
    return SimSession(plant, b)


def start_task(session: SimSession, ref: np.ndarray, limits_lifted: bool,
               controller: control.ControllerConfig | None = None,
               therapy: tuple[int, float, float, float] | None = None) -> tuple[np.ndarray, int]:
    """The session's way into a task, as a user's: settle with the torque off until the estimate
    reads still (a filter that has seen settle_time of samples may still be moving: enabling then
    plans a stop while the brakes clamp), enable, `set_controller` to `controller` if given (the
    session enabled with another), hold for HOLD_BEFORE_START, start `ref` from the hold
    (`session_table`) in the therapy mode `therapy` (`TherapyConfig.settings`; None: passive), as the
    daemon's `start` with a `therapy` map. Returns the table started and its rows before ref[0];
    SimError if the estimate never reads still or the cycle refuses a command."""
    b = session.b
    session.run(int(max(b.L[L_SETTLE_N], b.L[L_ALIVE_N])) + 1)
    for _ in range(round(COMMAND_TIMEOUT / b.params.timing.rt_dt)):  # the status reads "at rest"
        if max(abs(b.out[O_DQHAT]), abs(b.out[O_DQHAT + 1])) <= b.L[L_HOLD_SPEED]:
            break
        session.run(1)
    else:
        raise SimError(f"the estimate did not read still within {COMMAND_TIMEOUT:g} s with the torque off "
                       f"(speeds {b.out[O_DQHAT]:.3g} / {b.out[O_DQHAT + 1]:.3g} rad/s, hold_speed "
                       f"{b.L[L_HOLD_SPEED]:g} rad/s): enable would plan a stop while the brakes clamp")
    session.command(MB.CMD_ENABLE)
    for _ in range(round(COMMAND_TIMEOUT / b.params.timing.rt_dt)):
        if b.D[ST.D_MODE] == MODE_ENABLED:
            break
        session.run(1)
    if controller is not None:
        b.stage_controller(controller)
        session.command(MB.CMD_SET_CONTROLLER)
        session.run(int(b.L[L_RAMP_N]) + 1)  # the gains ramp to the new ones while holding
    session.run(round(HOLD_BEFORE_START / b.params.timing.rt_dt))
    # planned from where the estimate is now, as the daemon's task builder plans it (a weak hold, plain
    # FBC under an unmodelled payload, sags away from the hold point)
    table, lead = session_table(ref, b.out[O_QHAT:O_QHAT + 2].copy(), b.params, b.L[L_START_TOL])
    b.stage_therapy(therapy, with_start=True)
    session.command(MB.CMD_START, b.stage_task(table), 1.0 if limits_lifted else 0.0)
    return table, lead


def simulate(ref: np.ndarray, dist: np.ndarray, config: control.ControllerConfig, fidelity: str,
             params: ItbotParams | None = None, interaction: np.ndarray | None = None,
             q0: np.ndarray | None = None, scenario: str = "custom", quiet: bool = True,
             plant_params: ItbotParams | None = None, hall_faults: tuple[HallFault, ...] = (),
             late_substeps: np.ndarray | None = None, effort: np.ndarray | None = None,
             safety: SafetyConfig | None = None, limits_lifted: bool = False,
             enable_with: control.ControllerConfig | None = None, therapy_config: TherapyConfig | None = None,
             therapy: tuple[int, float, float, float] | None = None) -> SimResult:
    """Closed-loop session over the reference samples `ref` (N, 6) with joint disturbance `dist`
    (N, substeps, 2) on the period after each cycle; the plant starts at rest at q0 (default: the
    reference's first position), an approach move leads into a moving first sample.

    `params` is the machine the controller believes in (its model, friction feed-forward, torque
    limits, the safety checks' limits); `plant_params` the machine it drives (the emulation's
    electrics, friction, hall resolution and rigid body), by default the same: model mismatch is
    one argument. Their timing must agree (one RT period, one substep). `safety`: the RT cycle's
    limits (default SafetyConfig()); `limits_lifted` starts the task with the joint-limit check off,
    as `start` with lift_limits does. `enable_with`: the controller the session enables with, before
    it sets `config` while holding (for a filter that cannot hold the arm from rest itself).
    `therapy_config`: the daemon's `[therapy]` table; `therapy`: the task's therapy mode and settings,
    `therapy_config.settings(...)` (None: passive tracking). Full
    fidelity only: `hall_faults` break the hall counting at
    given times, `late_substeps` (N,) delays each period's new current setpoints by that many
    substeps (the RT cycle's lateness), applying the previous ones meanwhile.
    """
    if fidelity not in FIDELITIES:
        raise ValueError(f"unknown fidelity {fidelity!r}; valid: {', '.join(FIDELITIES)}")
    p = params or DEFAULT_PARAMS
    pp = plant_params or p
    if pp.timing != p.timing:
        raise ValueError("plant and controller parameters must share [timing]: one loop, one clock")
    config = _fidelity_config(config, fidelity)
    if fidelity == "ideal":
        if hall_faults or late_substeps is not None:
            raise ValueError("hall faults and setpoint jitter need the FPGA emulation: fidelity 'full'")
    n = ref.shape[0]
    late = np.zeros(0) if late_substeps is None else np.ascontiguousarray(late_substeps, dtype=np.float64)
    if late.shape not in ((0,), (n,)) or not np.all((late >= 0) & (late < p.timing.substeps)):
        raise ValueError(f"late_substeps must be ({n},) whole numbers in [0, {p.timing.substeps})")
    q_start = np.array([ref[0, 0], ref[0, 3]]) if q0 is None else np.asarray(q0, float)

    first = config if enable_with is None else _fidelity_config(enable_with, fidelity)
    with compile_notice("closed-loop simulator", quiet=quiet):  # the lead-in's first call compiles
        session = open_session(p, pp, first, fidelity, q_start, interaction, safety, effort, therapy_config)
        table, lead = start_task(session, ref, limits_lifted, None if enable_with is None else config,
                                 therapy)
    session.plant.emulation.patient_joins()
    dist_run, late_run, events = _run_inputs(table.shape[0], lead, dist, late, hall_faults, p)
    total = dist_run.shape[0]
    lead_in = session.b.D[ST.D_SEQ] * p.timing.rt_dt
    t_task = (session.b.D[ST.D_SEQ] + lead) * p.timing.rt_dt
    log = np.zeros((total, LOG_SIZE))
    start, start_cpu = time.perf_counter(), time.thread_time()
    session.run(total, dist=dist_run, late=late_run, events=events, log=log, t_task=t_task)
    wall, cpu = time.perf_counter() - start, time.thread_time() - start_cpu
    log = log[lead:]
    _cartesian_path(pack_model(p, include_rotor=True), log, LOG_QREF, LOG_XYREF)
    _cartesian_path(session.plant.emulation.P, log, LOG_Q, LOG_XY)  # on the plant's geometry
    rtf = total * p.timing.rt_dt / wall if wall > 0 else math.inf
    result = SimResult(scenario, fidelity, config.kind, log, rtf, has_patient=interaction is not None,
                       rtf_cpu=total * p.timing.rt_dt / cpu if cpu > 0 else math.inf,
                       faults=_latched(session.b.D, p, t_task),
                       lead_in=lead_in + lead * p.timing.rt_dt,
                       therapy=therapy_status(session.b.D[ST.D_THERAPY:ST.D_THERAPY + TW_SIZE]))
    if lead:
        result.notes.append(f"an approach move of {lead * p.timing.rt_dt:.3f} s from rest led into the "
                            "reference's moving first sample (not in the log)")
    return result


def _fidelity_config(config: control.ControllerConfig, fidelity: str) -> control.ControllerConfig:
    """The controller as the fidelity runs it: the ideal plant is the frictionless rigid body,
    measured exactly (no friction feed-forward, no hall edges)."""
    return config.with_changes(friction_comp=False, measurement="counts") if fidelity == "ideal" else config


def _run_inputs(total: int, lead: int, dist: np.ndarray, late: np.ndarray, hall_faults: tuple[HallFault, ...],
                params: ItbotParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plant inputs per exchange of a run of `total` cycles whose task starts at row `lead`: the
    period after task cycle k is exchanged in run row lead + k + 1, so the task's disturbance and
    setpoint delays shift by one; none before the task."""
    n = total - lead
    dist_run = np.zeros((total, params.timing.substeps, 2))
    dist_run[lead + 1:] = dist[:n - 1]
    late_run = np.zeros(0)
    if late.shape[0]:
        late_run = np.zeros(total)
        late_run[lead + 1:] = late[:n - 1]
    return dist_run, late_run, _fault_events(tuple(hall_faults), params.timing.rt_dt, lead)


def _latched(DS: np.ndarray, params: ItbotParams, t_task: float) -> list[tuple[float, str, int]]:
    """The fault the cycle latched (time since the task's start, name, joint), then every other code
    seen since, or []."""
    d = ST.DAEMON_STATE.view(DS)
    code = int(d.fault)
    if code == 0:
        return []
    t = d.fault_seq * params.timing.rt_dt - t_task
    seen = int(d.fault_seen) & ~(1 << code)
    others = [(t, FAULT_NAMES[c], 0) for c in range(len(FAULT_NAMES)) if seen >> c & 1]
    return [(t, FAULT_NAMES[code], int(d.fault_joint)), *others]
