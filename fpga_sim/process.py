"""The FPGA emulation as its own process, beside the RT process like the FPGA beside the RT processor.

`Emulation` wraps the compiled period kernel with its preallocated state; the in-process `virtual`
plant uses it directly, `serve()` puts it behind a ZeroMQ ROUTER socket. Virtual time: every step
request advances the plant one RT period (substeps x fpga_dt), nothing happens between requests.

Wire format (msgpack maps with string keys, one frame; details in docs/PLANTS.md):

    step    {"seq": u64, "i_ref": [a1, a2]}  (+ optional "tau_dist": [n_m1, n_m2], held over the period,
            + optional "brake": true = release the holding brakes / false = engage; absent: unchanged)
    reset   {"seq": u64, "cmd": "reset", "q0": [q1, q2]}  (+ optional "dq0")
    status  {"seq": u64, "cmd": "status"}
    reply   {"seq", "ok": true, "t", "counts", "i", "v", "i_mean", "f", "q", "dq", "brake"}  (+ status/reset:
            "info"); "brake" [bool, bool]: each joint's brake engaged
    error   {"seq": u64 | None, "ok": false, "error": "..."}  -- state unchanged

The state belongs to the process, not to a client: an RT process that restarts simply reconnects and
continues. When several step requests of one client are queued (the server was stopped or slow),
only the newest is executed, like a setpoint register that the FPGA latches once per period; the
superseded ones are dropped unanswered (the client has already given up on them).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from fpga_sim.drive import (
    DRV_DIR1,
    DRV_RES1,
    M_BRAKE1,
    M_COUNT1,
    M_DQ1,
    M_EDGE_AGE1,
    M_EDGE_Q1,
    M_FX,
    M_I1,
    M_IMEAN1,
    M_Q1,
    M_T,
    M_VMEAN1,
    X_BRAKE1,
    X_BRAKE_CMD,
    X_DQ1,
    X_DT,
    X_NSTEP,
    X_PATIENT_T0,
    X_Q1,
    new_measurement,
    new_state,
    pack_drive,
)
from fpga_sim.kernel import ideal_braked_period, seed_noise, step_period
from model.arm import fk_sc_k, jacobian_sc_k, pack_model, rest_pose
from model.interaction import INTERACTION_PRESETS, interaction_force_k, interaction_preset, pack_interaction
from model.jit import njit_inline
from model.params import DEFAULT_PARAMS, ItbotParams
from wire.protocol import DEFAULT_FPGA_ENDPOINT

MAX_MESSAGE_BYTES = 1024  # a valid request is under 100 bytes
MAX_CURRENT_REQUEST = 1000.0  # A; anything larger is garbage, not a setpoint (the loop clamps far lower)
INTERACTIONS = tuple(INTERACTION_PRESETS)  # patient hand models (model.interaction); "none" = no force
FIDELITIES = ("full", "ideal")  # the full actuator emulation, or joint torque applied to the rigid body


@njit_inline
def emulation_period_k(ideal: bool, D: np.ndarray, P: np.ndarray, X: np.ndarray, I: np.ndarray,  # noqa: E741
                       patient: bool, hand_force: np.ndarray, command: np.ndarray, tau_dist: np.ndarray,
                       f_ext: np.ndarray, meas: np.ndarray) -> None:
    """One RT period of the emulation: the handle force (the patient model `I`, if `patient`, at the
    true handle state at the start of the period, plus `hand_force`), held over the period, then
    the full emulation (`command` = motor current setpoints, A) or the ideal plant (`command` = joint
    torques, N m)."""
    fx = hand_force[0]
    fy = hand_force[1]
    if patient:
        q1, q2, dq1, dq2 = X[X_Q1], X[X_Q1 + 1], X[X_DQ1], X[X_DQ1 + 1]
        s1, c1, s2, c2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)  # once for both
        x, y = fk_sc_k(P, s1, c1, s2, c2)
        j11, j12, j21, j22 = jacobian_sc_k(P, s1, c1, s2, c2)
        vx, vy = j11 * dq1 + j12 * dq2, j21 * dq1 + j22 * dq2
        px, py = interaction_force_k(I, X[X_NSTEP] * X[X_DT] - X[X_PATIENT_T0], x, y, vx, vy)
        fx += px
        fy += py
    f_ext[0] = fx
    f_ext[1] = fy
    if ideal:
        ideal_braked_period(D, P, X, command, tau_dist, f_ext, meas)
    else:
        step_period(D, P, X, command, tau_dist, f_ext, meas)


class Emulation:
    """Drive constants, plant state and measurement of one iTbot, all allocated here; `step()` only
    writes into them. `i_ref`, `tau_dist` and the brake command (`release_brakes`) are the inputs of
    the next period (in the "ideal" fidelity `i_ref` carries joint torques, N m, instead of motor
    currents); the handle force `f_ext` comes from the interaction model (a preset name or a packed
    `model.interaction` vector), evaluated at the start of each period and held. With
    `brakes_engaged` (the `virtual` plant and the FPGA-sim process) the holding brakes start engaged,
    as spring-applied brakes are with the power off, and every reset engages them again; without it
    (a host that never commands them, such as the CAN virtual drives until they drive a brake
    output) they stay open."""

    def __init__(self, params: ItbotParams | None = None, q0: Sequence[float] | None = None,
                 dq0: Sequence[float] = (0.0, 0.0), interaction: str | np.ndarray = "none", seed: int = 0,
                 brakes_engaged: bool = False, fidelity: str = "full") -> None:
        self.params = params or DEFAULT_PARAMS
        self.brakes_engaged = brakes_engaged
        q0 = rest_pose(self.params) if q0 is None else q0
        if fidelity not in FIDELITIES:
            raise ValueError(f"unknown fidelity {fidelity!r}; valid: {', '.join(FIDELITIES)}")
        self.ideal = fidelity == "ideal"
        if isinstance(interaction, np.ndarray):
            self.interaction = "custom"
            self.I = np.ascontiguousarray(interaction, dtype=np.float64)
        elif interaction not in INTERACTIONS:
            raise ValueError(f"unknown interaction {interaction!r}; valid: {', '.join(INTERACTIONS)}")
        else:
            self.interaction = interaction
            self.I = pack_interaction(interaction_preset(interaction))
        self.patient = self.interaction != "none"
        self.D = pack_drive(self.params)
        self.P = pack_model(self.params, include_rotor=True)
        self.X = new_state(self.params, q0, dq0, brakes_engaged)
        self.meas = new_measurement()
        self.i_ref = np.zeros(2)
        self.tau_dist = np.zeros((self.params.timing.substeps, 2))
        self.f_ext = np.zeros(2)
        self.hand_force = np.zeros(2)  # a simulated hand's push on the handle (N, base frame), added
        # signed angle per count: the plants read a count as model.actuation.hall_angle_k(count, this)
        self.rad_per_count = np.array([self.D[DRV_DIR1] * self.D[DRV_RES1],
                                       self.D[DRV_DIR1 + 1] * self.D[DRV_RES1 + 1]])
        self.step()  # load or compile the kernel now, not in the first RT cycle
        seed_noise(seed)
        self.reset(q0, dq0)

    def reset(self, q0: Sequence[float], dq0: Sequence[float] = (0.0, 0.0)) -> None:
        """Restart at (q0, dq0) at virtual time 0, currents zero, brakes as at construction; fills meas
        without advancing."""
        self.X[:] = new_state(self.params, q0, dq0, self.brakes_engaged)
        self.i_ref[:] = 0.0
        self.f_ext[:] = 0.0
        m = self.meas
        m[:] = 0.0
        m[M_Q1:M_Q1 + 2] = self.X[X_Q1:X_Q1 + 2]
        m[M_DQ1:M_DQ1 + 2] = dq0
        for k in range(2):
            m[M_COUNT1 + k] = math.floor(m[M_Q1 + k] / self.rad_per_count[k])
            m[M_EDGE_Q1 + k] = m[M_EDGE_AGE1 + k] = math.nan  # no hall edge counted yet
            m[M_BRAKE1 + k] = self.X[X_BRAKE1 + k]

    def reposition(self, q: Sequence[float]) -> None:
        """Put the arm at rest at joint angles q (rad), brakes engaged, currents zero, keeping the
        virtual time (a simulated plant's "carry the arm there" for a reset to the rest pose)."""
        steps = self.X[X_NSTEP]
        self.reset(q)
        self.X[X_NSTEP] = steps
        self.meas[M_T] = steps * self.X[X_DT]

    def release_brakes(self, release: bool) -> None:
        """The brake command for the next periods: True energises the coils (the brakes open after
        their release delay), False lets the springs clamp (after the engage delay)."""
        self.X[X_BRAKE_CMD] = 1.0 if release else 0.0

    def step(self) -> None:
        """Advance one RT period with the current inputs; the sample is in `meas`. The handle force is
        the patient model's (if any) plus `hand_force`."""
        emulation_period_k(*self.period_args())

    def patient_joins(self) -> None:
        """The patient model's hand takes the handle now: it pushes from the next period on, on its
        own clock started at the present virtual time (the offline simulator lets it join at the
        task's start, as the paper's scenarios time its bursts from there)."""
        self.patient = self.interaction != "none"
        self.X[X_PATIENT_T0] = self.X[X_NSTEP] * self.X[X_DT]

    def period_args(self) -> tuple:
        """The arguments of `emulation_period_k` for this emulation (its own arrays, not copies)."""
        return (self.ideal, self.D, self.P, self.X, self.I, self.patient, self.hand_force, self.i_ref,
                self.tau_dist, self.f_ext, self.meas)

    def sample(self) -> dict[str, Any]:
        """The current measurement as the wire reply's fields (plain Python numbers)."""
        m = self.meas
        return {"t": float(m[M_T]), "counts": [int(m[M_COUNT1]), int(m[M_COUNT1 + 1])],
                "i": [float(m[M_I1]), float(m[M_I1 + 1])], "v": [float(m[M_VMEAN1]), float(m[M_VMEAN1 + 1])],
                "i_mean": [float(m[M_IMEAN1]), float(m[M_IMEAN1 + 1])],
                "f": [float(m[M_FX]), float(m[M_FX + 1])],
                "q": [float(m[M_Q1]), float(m[M_Q1 + 1])], "dq": [float(m[M_DQ1]), float(m[M_DQ1 + 1])],
                "edge_q": [float(m[M_EDGE_Q1]), float(m[M_EDGE_Q1 + 1])],
                "edge_age": [float(m[M_EDGE_AGE1]), float(m[M_EDGE_AGE1 + 1])],
                "brake": [bool(m[M_BRAKE1]), bool(m[M_BRAKE1 + 1])]}

    def info(self) -> dict[str, Any]:
        """What a client needs to interpret samples: count scale, period, interaction."""
        return {"rad_per_count": [float(v) for v in self.rad_per_count], "rt_dt": self.params.timing.rt_dt,
                "substeps": self.params.timing.substeps, "interaction": self.interaction}


# ------------------------------------------------------------------ request validation


class RequestError(ValueError):
    """A request that is not one of the documented messages; answered with an error reply."""


def _seq(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**64:
        raise RequestError("'seq' must be an integer in [0, 2**64)")
    return value


def _pair(msg: dict[str, Any], key: str, limit: float) -> tuple[float, float]:
    value = msg[key]
    if not isinstance(value, list) or len(value) != 2:
        raise RequestError(f"{key!r} must be a list of two numbers")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or abs(v) > limit:
            raise RequestError(f"{key!r} entries must be finite numbers with magnitude <= {limit:g}")
        out.append(float(v))
    return out[0], out[1]


_KEYS = {"step": {"seq", "i_ref", "tau_dist", "brake"}, "reset": {"seq", "cmd", "q0", "dq0"},
         "status": {"seq", "cmd"}}
_REQUIRED = {"step": {"seq", "i_ref"}, "reset": {"seq", "cmd", "q0"}, "status": {"seq", "cmd"}}


def parse_request(payload: bytes) -> dict[str, Any]:
    """Decode and validate one request; returns it with "cmd" filled in, or raises RequestError."""
    import msgpack

    if len(payload) > MAX_MESSAGE_BYTES:
        raise RequestError(f"message of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=0, max_ext_len=0,
                              max_str_len=64, max_array_len=8, max_map_len=8)
    except Exception as exc:  # msgpack raises several unrelated types for bad input
        raise RequestError(f"not a msgpack message: {exc.__class__.__name__}") from None
    if not isinstance(msg, dict):
        raise RequestError("request must be a msgpack map")
    if "seq" not in msg:
        raise RequestError("missing 'seq'")
    msg["seq"] = _seq(msg["seq"])
    cmd = msg.get("cmd", "step")
    if cmd not in _KEYS or (cmd == "step" and "cmd" in msg):
        raise RequestError(f"unknown cmd {cmd!r}; valid: 'reset', 'status' (a step has no cmd)")
    keys = set(msg)
    if keys - _KEYS[cmd]:
        raise RequestError(f"unknown field(s) {sorted(keys - _KEYS[cmd])} in {cmd} request")
    if _REQUIRED[cmd] - keys:
        raise RequestError(f"missing field(s) {sorted(_REQUIRED[cmd] - keys)} in {cmd} request")
    msg["cmd"] = cmd
    if cmd == "step":
        msg["i_ref"] = _pair(msg, "i_ref", MAX_CURRENT_REQUEST)
        msg["tau_dist"] = _pair(msg, "tau_dist", 1e4) if "tau_dist" in msg else (0.0, 0.0)
        if "brake" in msg and not isinstance(msg["brake"], bool):
            raise RequestError("'brake' must be true (release the brakes) or false (engage them)")
    elif cmd == "reset":
        msg["q0"] = _pair(msg, "q0", 100.0)
        msg["dq0"] = _pair(msg, "dq0", 100.0) if "dq0" in msg else (0.0, 0.0)
    return msg


def handle_request(em: Emulation, req: dict[str, Any]) -> dict[str, Any]:
    """Apply one validated request to the emulation and build its reply."""
    cmd = req["cmd"]
    if cmd == "step":
        em.i_ref[0], em.i_ref[1] = req["i_ref"]
        em.tau_dist[:, 0], em.tau_dist[:, 1] = req["tau_dist"]
        if "brake" in req:
            em.release_brakes(req["brake"])
        em.step()
    elif cmd == "reset":
        em.reset(req["q0"], req["dq0"])
    reply = {"seq": req["seq"], "ok": True, **em.sample()}
    if cmd != "step":
        reply["info"] = em.info()
    return reply


# ------------------------------------------------------------------ the server


def serve(endpoint: str = DEFAULT_FPGA_ENDPOINT, params: ItbotParams | None = None,
          q0: Sequence[float] | None = None, interaction: str = "none", quiet: bool = False,
          parent_pid: int | None = None) -> int:
    """Run the FPGA-sim process until SIGINT/SIGTERM, or until process `parent_pid` is no longer its
    parent (the RT process that spawned it died); returns 0. Raises ValueError (bad configuration)
    or OSError (endpoint cannot be bound) before serving. q0 None: the rest pose of `params`."""
    import msgpack
    import zmq

    stop = []

    def on_signal(signum: int, frame: object) -> None:
        stop.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    em = Emulation(params, q0, interaction=interaction, brakes_engaged=True)
    ctx = zmq.Context()
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)  # oversize senders are disconnected by libzmq
    sock.setsockopt(zmq.RCVHWM, 1000)
    sock.setsockopt(zmq.SNDHWM, 1000)
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        sock.close()
        ctx.term()
        raise OSError(f"cannot bind {endpoint}: {exc}") from None
    if not quiet:
        print(f"[fpga-sim] serving {endpoint} (period {em.params.timing.rt_dt * 1e3:g} ms = "
              f"{em.params.timing.substeps} x {em.params.timing.fpga_dt * 1e6:g} us)", file=sys.stderr,
              flush=True)
    pack = msgpack.Packer().pack
    try:
        while not stop and (parent_pid is None or os.getppid() == parent_pid):
            if not sock.poll(100):
                continue
            batch = []
            while len(batch) < 256:
                try:
                    batch.append(sock.recv_multipart(zmq.NOBLOCK))
                except zmq.Again:
                    break
            for frames, reply in _run_batch(em, batch):
                sock.send_multipart([*frames[:-1], pack(reply)])
    finally:
        sock.close(linger=0)
        ctx.term()
        if endpoint.startswith("ipc://"):  # this libzmq leaves the socket file behind
            with contextlib.suppress(OSError):
                os.unlink(endpoint[len("ipc://"):])
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0


def _run_batch(em: Emulation, batch: list[list[bytes]]) -> list[tuple[list[bytes], dict[str, Any]]]:
    """Parse a batch of queued requests, execute them in order except superseded steps, and pair
    each answered request's envelope with its reply."""
    parsed: list[tuple[list[bytes], dict[str, Any] | RequestError]] = []
    newest_step: dict[bytes, int] = {}
    for frames in batch:
        try:
            if len(frames) < 2 or len(frames) > 4:
                raise RequestError("expected one message frame")
            req: dict[str, Any] | RequestError = parse_request(frames[-1])
            if req["cmd"] == "step":
                newest_step[frames[0]] = len(parsed)
        except RequestError as exc:
            req = exc
        parsed.append((frames, req))
    out = []
    for idx, (frames, req) in enumerate(parsed):
        if isinstance(req, RequestError):
            out.append((frames, {"seq": _seq_or_none(frames[-1]), "ok": False, "error": str(req)}))
        elif req["cmd"] != "step" or newest_step[frames[0]] == idx:
            out.append((frames, handle_request(em, req)))
    return out


def _seq_or_none(payload: bytes) -> int | None:
    """Best-effort seq of a rejected request, so the client can match the error to its request."""
    import msgpack

    try:
        msg = msgpack.unpackb(payload, raw=False, max_bin_len=0, max_ext_len=0, max_str_len=64,
                              max_array_len=8, max_map_len=8)
        return _seq(msg["seq"])
    except Exception:
        return None
