"""The RT daemon: a 1 kHz loop around `rt_core.cycle.rt_cycle`, a command server and a telemetry publisher.

Threads:
- the main thread is the RT loop: `Pacer.wait` -> `plant.exchange(tau, sensors)` -> `rt_cycle` ->
  `LoopStats` -> housekeeping (promote a staged task table, wake the command thread when the cycle
  acknowledged something). It never touches ZeroMQ or msgpack.
- `CommandServer` (REP) runs `RtDaemon.handle` on its own thread: domain checks (tasks are built
  there, gains validated) happen before anything changes, then the command goes through the cycle's
  mailbox and the thread waits, bounded by `ack_timeout_s`, for the cycle's acknowledgement, so the
  reply says what really happened. Mode checks are made by the cycle, atomically at its boundary.
- `TelemetryPublisher` (XPUB) ships the ring the cycle writes and `status_snapshot` every 100 ms.
- with `parent_pid`, a watcher thread sends the process SIGTERM once that parent is gone, so a killed
  launcher cannot leave the daemon running (the usual orderly shutdown follows: torque off).

Access (`rtd.security`): the server applies the per-client rate limit and the control lease
before `handle`; with CURVE keys a ZAP authenticator admits only allow-listed client keys.
`inject_fault` (a test facility, refused unless `[daemon] allow_fault_injection`) accepts the faults
the running plant declares (`Plant.injectable_faults`) plus the daemon's own `stall`, and is applied
by the RT thread between two cycles, so the cycle it takes effect in is exact. `reset` in FAULT or ESTOP
first has the plant recover a fault it latched itself (`Plant.request_recovery`): the RT thread
starts the recovery between two cycles and follows it cycle by cycle while the command thread
waits, bounded, for the outcome; only then does the cycle check the reset as usual.

The plant is handed in (dependency inversion): the daemon never chooses a backend. docs/DAEMON.md
describes running it; docs/STATE_MACHINE.md the states, faults and reset rules.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np
import zmq

from model.arm import fk_k, pack_model, rest_pose
from model.jit import compile_notice
from model.params import ItbotParams
from rt_core.control import (
    CONSTANTS,
    O_QHAT,
    PRESETS,
    ControllerConfig,
    ControllerConfigError,
    preset,
)
from rt_core.cycle import (
    RtBuffers,
    warm_up,
)
from rt_core.effort import EffortConfig
from rt_core.mailbox import (
    ACK_INVALID_STATE,
    ACK_OK,
    CMD_DISABLE,
    CMD_ENABLE,
    CMD_FREE_DRIVE_OFF,
    CMD_FREE_DRIVE_ON,
    CMD_MODES,
    CMD_RESET,
    CMD_SET_CONTROLLER,
    CMD_SET_GAINS,
    CMD_START,
    CMD_STOP,
    CMD_THERAPY,
    R_BAD_TABLE,
    R_CAUSE_PERSISTS,
    R_JUST_LATCHED,
    R_LATE,
    R_MOVED,
    R_NOT_SETTLED,
    R_OUT_OF_LIMITS,
    R_PLANT_NOT_ALIVE,
    Ack,
)
from rt_core.pacer import LoopStats, Pacer, configure_realtime, freeze_gc, thaw_gc
from rt_core.plant import (
    RECOVERY_DONE,
    RECOVERY_FAILED,
    RECOVERY_RUNNING,
    SENSORS,
    Fault,
    Plant,
    PlantError,
    Recovery,
)
from rt_core.safety import (
    F_COUNT,
    FAULT_MEANINGS,
    FAULT_NAMES,
    L_ALIVE_N,
    L_BRAKE_TIMEOUT_N,
    L_QMAX,
    L_QMIN,
    L_SETTLE_N,
    LIMITS,
    SafetyConfig,
    fault_message,
)
from rt_core.state import (
    BRAKE_PHASE_NAMES,
    BRAKE_RELEASED_PHASE,
    D_ACK_ID,
    D_BRAKE_KEEP,
    D_BRAKE_PHASE,
    D_EST_INIT,
    D_EST_N,
    D_ESTOP_COUNT,
    D_ESTOP_REQ,
    D_ESTOP_SEQ,
    D_FAULT_HOLD,
    D_FRESH_N,
    D_HB_ARMED,
    D_HB_DEADLINE,
    D_MODE,
    D_RECOVERY,
    D_SEQ,
    D_THERAPY,
    DAEMON_STATE,
    TORQUE_MODES,
)
from rt_core.tasks import task_catalog
from rt_core.therapy import TW_SIZE, TherapyConfig, therapy_status
from rt_core.trajectory import Phase
from rtd.config import DaemonConfig, SecurityConfig
from rtd.connguard import ConnectionGuard, descriptor_budget
from rtd.guidance import hmi, mode_fix, notices
from rtd.publisher import TelemetryPublisher
from rtd.security import (
    DEFAULT_REQUEST_COST,
    REQUEST_COSTS,
    CurveKeys,
    LeaseManager,
    RateLimiter,
    RequestBudget,
    start_authenticator,
)
from rtd.server import CommandRejected, CommandServer
from rtd.taskbuild import BuildRefused, TaskBuilder, TaskBuildError
from wire.layout import LayoutView
from wire.protocol import (
    BAD_ARGS,
    BUSY,
    DEFAULT_COMMAND_ENDPOINT,
    INVALID_STATE,
    MAX_REQUEST_BYTES,
    PROTOCOL_VERSION,
    REJECTED,
    TIMEOUT,
    Request,
)
from wire.state import MODE_ESTOP, MODE_FAULT, MODE_FREE_DRIVE, MODE_IDLE, MODE_NAMES, MODE_STOPPING

PHASES = ("exchange", "cycle", "housekeeping")
WARMUP_EXCHANGES = 5
PARENT_POLL_S = 0.1


class _Shutdown(Exception):
    """Raised by the signal handler while the daemon is still starting (plant open, compile)."""


class _Injection:
    """A fault to apply in the RT thread between two cycles; `seq` is the first cycle it affects."""

    def __init__(self, apply: Callable[[], None]) -> None:
        self.apply = apply
        self.done = threading.Event()
        self.seq = -1
        self.error: str | None = None


class _PlantRecovery:
    """A reset's request that the plant recover a fault it latched: the RT thread starts it between
    two cycles (`started`), then follows it after every cycle until it is final (`done`); `progress`
    is the plant's latest report, an immutable Recovery the command thread may read."""

    def __init__(self) -> None:
        self.started = threading.Event()
        self.done = threading.Event()
        self.progress = Recovery(RECOVERY_RUNNING)


# The fault the daemon itself can inject on any plant, beside the plant's own (Plant.injectable_faults).
DAEMON_FAULTS = {
    "stall": Fault("the RT loop sleeps `stall_us` in each of the next `cycles` cycles (default 1), on any "
                   "plant", uses=("stall_us", "cycles"), needs=("stall_us",)),
}


# Which mailbox commands each protocol command posts: `wire.protocol.COMMANDS[name].modes` must be the
# modes those accept (rt_core.mailbox.CMD_MODES), plus the modes the daemon answers without the
# cycle (DAEMON_ONLY_MODES); tests/test_cycle.py checks that the two statements agree.
MAILBOX_COMMANDS: dict[str, tuple[int, ...]] = {
    "enable": (CMD_ENABLE,), "disable": (CMD_DISABLE,), "stop": (CMD_STOP,), "reset": (CMD_RESET,),
    "start": (CMD_START,), "home": (CMD_START,), "move": (CMD_START,), "jog": (CMD_START,),
    "free_drive": (CMD_FREE_DRIVE_ON, CMD_FREE_DRIVE_OFF),
    "therapy": (CMD_THERAPY, CMD_FREE_DRIVE_ON, CMD_FREE_DRIVE_OFF),  # mode "free" is free-drive on / off
    "set_gains": (CMD_SET_GAINS,), "set_controller": (CMD_SET_CONTROLLER,),
}
DAEMON_ONLY_MODES: dict[str, tuple[int, ...]] = {
    "reset": (MODE_IDLE,),  # reset pose=rest in IDLE repositions a simulated arm; no mailbox command
}


def _plain_options(options: dict[str, Any]) -> dict[str, Any]:
    """Plant options as plain values for get_config (objects such as ItbotParams by their type)."""
    out = {}
    for k, v in options.items():
        plain = v is None or isinstance(v, (bool, int, float, str)) or (
            isinstance(v, (list, tuple)) and all(isinstance(x, (int, float, str)) for x in v))
        out[k] = v if plain else type(v).__name__
    return out


class RtDaemon:
    """The daemon around one plant. `run()` blocks until `request_stop()`, a signal or `duration_s`;
    the plant is opened inside `run()` and always closed (torque off) before it returns."""

    def __init__(self, plant: Plant, params: ItbotParams, controller: ControllerConfig,
                 safety: SafetyConfig | None = None, config: DaemonConfig | None = None, *,
                 controller_label: str = "tuned", plant_options: dict[str, Any] | None = None,
                 quiet: bool = False, security: SecurityConfig | None = None, curve: CurveKeys | None = None,
                 parent_pid: int | None = None, effort: EffortConfig | None = None,
                 therapy: TherapyConfig | None = None) -> None:
        self.plant = plant
        self.params = params
        self.controller = controller
        self.controller_label = controller_label
        self.safety = safety or SafetyConfig()
        self.config = config or DaemonConfig()
        self.plant_options = dict(plant_options or {})
        self.quiet = quiet
        self.security = security or SecurityConfig()
        self.curve = curve
        self.parent_pid = parent_pid
        self.lease = LeaseManager(self.security.lease_timeout)
        self._authenticator: Any = None
        self._injection: _Injection | None = None  # taken by the RT thread between two cycles
        self._recovery: _PlantRecovery | None = None  # followed by the RT thread until final
        self._stall_ns = 0
        self._stall_left = 0
        dt = params.timing.rt_dt
        self.buffers = RtBuffers(params, controller, self.safety, lockstep=plant.lockstep,
                                 effort=effort, therapy=therapy)
        self.builder = TaskBuilder(params)
        self.stats = LoopStats(dt, PHASES)
        self.pacer = Pacer(dt, self.config.spin_s)
        self.rt_report: dict[str, Any] = {}
        self.server: CommandServer | None = None
        self.publisher: TelemetryPublisher | None = None
        self.guard: ConnectionGuard | None = None
        self._context: zmq.Context | None = None
        self._start_ns = time.perf_counter_ns()
        self._stop_requested = False
        self._running = False
        self._closing = False
        self._ack_event = threading.Event()
        self._estop_event = threading.Event()  # its own: the e-stop never shares a wake-up with a command
        self._command_lock = threading.Lock()
        self._cancelled_at: int | None = None  # cycle seq of the last withdrawn command
        self._task_name: str | None = None
        self._task_phases: tuple[Phase, ...] = ()
        self._model = pack_model(params)  # the status's forward kinematics
        self._estop_reason: str | None = None
        self._handlers: dict[str, Callable[[Request], Any]] = {
            "status": lambda r: self.status_snapshot(),
            "get_config": lambda r: self.config_snapshot(),
            "heartbeat": self._heartbeat,
            "lease": self._lease,
            "enable": self._enable,
            "disable": self._disable,
            "start": self._start,
            "home": self._home,
            "move": self._move,
            "jog": self._jog,
            "stop": self._simple(CMD_STOP, "stop"),
            "free_drive": self._free_drive,
            "therapy": self._therapy,
            "estop": self._estop,
            "reset": self._reset,
            "set_gains": self._set_gains,
            "set_controller": self._set_controller,
            "inject_fault": self._inject_fault,
        }

    # ---------------------------------------------------------------- lifecycle

    def now(self) -> float:
        """Daemon time (s since construction, monotonic): the clock of telemetry `t` and the deadman."""
        return (time.perf_counter_ns() - self._start_ns) * 1e-9

    def request_stop(self) -> None:
        """Ask the loop to end after the current cycle (thread- and signal-safe)."""
        self._stop_requested = True

    @property
    def running(self) -> bool:
        return self._running

    def bind(self) -> None:
        """Create the ZeroMQ context and bind both sockets (a busy port raises here, before the plant
        is opened); the server and publisher threads start serving at once."""
        if self._context is not None:
            return
        budget = descriptor_budget(2, self.config.max_connections)  # before any descriptor goes to clients
        self.rt_report["descriptors"] = {"requested": self.config.max_connections, "applied": True,
                                         "detail": budget["detail"]}
        # one I/O thread per endpoint (ZMQ_AFFINITY): a flood of telemetry connections then never
        # delays reading or answering a command (with one, an e-stop waited for a 16 MiB subscription)
        self._context = zmq.Context(io_threads=2)
        sec, c = self.security, self.config
        self.guard = ConnectionGuard(budget["max_connections"])
        handshake = {zmq.HANDSHAKE_IVL: round(self.config.handshake_timeout_s * 1e3)}
        self.server = CommandServer(self, self.config.command_endpoint, context=self._context,
                                    curve=self.curve, lease=self.lease, guard=self.guard,
                                    socket_options={**handshake, zmq.AFFINITY: 1},
                                    limiter=RateLimiter(sec.rate_limit, sec.rate_burst),
                                    budget=RequestBudget(c.request_budget, c.connection_budget),
                                    busy_hold_s=c.busy_hold_s)
        self.publisher = TelemetryPublisher(self.buffers.ring, self.buffers.ring_seq, self.status_snapshot,
                                            self.config.telemetry_endpoint, context=self._context,
                                            status_interval=self.config.status_interval_s, clock=self.now,
                                            count_drops=self.config.telemetry_nodrop, curve=self.curve,
                                            socket_options={**handshake, zmq.AFFINITY: 2}, guard=self.guard)
        try:
            if self.curve is not None:  # before any bind: a CURVE socket without ZAP admits anyone
                self._authenticator = start_authenticator(self._context, self.curve)
            self.server.start()
            self.publisher.start()
            self.guard.start()
        except BaseException:
            self._close_sockets()
            raise

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Bind, open the plant, warm up, go real-time and loop; returns the final loop statistics."""
        main = threading.current_thread() is threading.main_thread()
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
        try:
            if self.parent_pid is not None:
                threading.Thread(target=self._watch_parent, name="itbot-parent-watch", daemon=True).start()
            self.bind()
            self.builder.start()  # imports the task code while the plant opens
            self._start_plant()
            c = self.config
            self.rt_report.update(configure_realtime(c.priority, c.cpu, c.lock_memory, c.switch_interval_s))
            self.rt_report["gc_freeze"] = {"requested": True, "applied": True,
                                           "detail": "frozen {frozen_objects} objects, collector off".format(
                                               **freeze_gc())}
            self._banner()
            if not self._stop_requested:
                self._loop(duration_s)
        except _Shutdown:
            pass
        finally:
            self._closing = True
            self._running = False
            self.plant.close()
            self.builder.stop()  # first: a build in flight would hold the control worker (and SIGTERM)
            self._close_sockets()
            thaw_gc()
            for s, handler in old.items():
                signal.signal(s, handler)
        summary = self.stats.snapshot()
        if not self.quiet:
            print(f"[itbot rt] stopped: {summary['cycles']} cycles, {summary['missed']} missed deadlines, "
                  f"lateness p50 {summary['lateness_p50_us']:.0f} us p99 {summary['lateness_p99_us']:.0f} us "
                  f"max {summary['lateness_max_us']:.0f} us; torque off", file=sys.stderr, flush=True)
        return summary

    def _watch_parent(self) -> None:
        """SIGTERM to ourselves once `parent_pid` is no longer our parent (it died: we were
        re-parented); the signal handler then stops the loop or aborts the start-up."""
        while not self._closing:
            if os.getppid() != self.parent_pid:
                if not self.quiet:
                    print(f"[itbot rt] parent process {self.parent_pid} is gone; stopping (torque off)",
                          file=sys.stderr, flush=True)
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(PARENT_POLL_S)

    def _on_signal(self, signum: int, frame: object) -> None:
        self._stop_requested = True
        if not (self._running or self._closing):
            raise _Shutdown

    def _start_plant(self) -> None:
        with compile_notice(f"{self.plant.kind} plant", self.quiet):
            self.plant.open()
        with compile_notice("task builder", self.quiet):
            self.builder.wait_ready()
        with compile_notice("RT cycle", self.quiet):
            warm_up(self.buffers)
            scratch = self.buffers.sens.copy()
            for _ in range(WARMUP_EXCHANGES):  # first exchanges are slow (connections, caches)
                self.plant.exchange(np.zeros(2), scratch)

    def _close_sockets(self) -> None:
        for part in (self.guard, self.server, self.publisher):
            if part is not None:
                try:
                    part.stop()
                except RuntimeError as exc:
                    print(f"[itbot rt] warning: {exc}", file=sys.stderr)
        if self._authenticator is not None:
            self._authenticator.stop()
            self._authenticator = None
        if self._context is not None:
            self._context.term()
            self._context = None

    def _banner(self) -> None:
        if self.quiet:
            return
        opts = ", ".join(f"{k}={v}" for k, v in _plain_options(self.plant_options).items()) or "defaults"
        curve = f"CURVE, allowed clients in {self.curve.allowed.directory}" if self.curve else "no CURVE"
        lines = [f"plant {self.plant.kind} ({opts})",
                 f"commands {self.server.endpoint}   telemetry {self.publisher.endpoint}   {curve}",
                 f"controller {self.controller.kind} ({self.controller_label}), period "
                 f"{self.params.timing.rt_dt * 1e3:g} ms"]
        for step, r in self.rt_report.items():
            lines.append(f"  {step:<16} {'applied' if r['applied'] else 'not applied':<12} {r['detail']}")
        if self.config.allow_fault_injection:
            lines.append("WARNING: fault injection enabled ([daemon] allow_fault_injection): a test facility")
        lines.append("running; SIGINT/SIGTERM stops (torque off)")
        print("\n".join(f"[itbot rt] {line}" for line in lines), file=sys.stderr, flush=True)

    def _loop(self, duration_s: float | None) -> None:
        b = self.buffers
        D, sens, tau = b.D, b.sens, b.tau
        plant, stats, pacer = self.plant, self.stats, self.pacer
        clock = time.perf_counter_ns
        start = self._start_ns
        event, estop_event = self._ack_event, self._estop_event
        seen = (D[D_ACK_ID], D[D_ESTOP_COUNT])
        prev = 0
        exec_ns = 0
        end_ns = None
        self._running = True
        pacer.start()
        if duration_s is not None:
            end_ns = pacer.start_ns + int(duration_s * 1e9)
        while not self._stop_requested:
            late = pacer.wait()
            t0 = clock()
            plant.exchange(tau, sens)
            t1 = clock()
            b.cycle((t0 - start) * 1e-9, late, t0 - prev if prev else 0, exec_ns, pacer.slot)
            t2 = clock()
            stats.record(late)
            stats.record_phase(0, t1 - t0)
            stats.record_phase(1, t2 - t1)
            promoted = b.promote()
            now_seen = (D[D_ACK_ID], D[D_ESTOP_COUNT])
            if promoted or now_seen != seen:
                seen = now_seen
                event.set()
                estop_event.set()
            if self._injection is not None or self._stall_left:
                self._injected(int(D[D_SEQ]))
            if self._recovery is not None:
                self._follow_recovery(self._recovery)
            if end_ns is not None and t0 >= end_ns:
                break
            t3 = clock()
            stats.record_phase(2, t3 - t2)
            exec_ns = t3 - t0
            prev = t0

    def _injected(self, seq: int) -> None:
        """Housekeeping of the test facility (only reached once a fault was injected)."""
        inj, self._injection = self._injection, None
        if inj is not None:
            try:
                inj.apply()
            except (PlantError, ValueError, IndexError) as exc:
                inj.error = str(exc)
            inj.seq = seq
            inj.done.set()
        if self._stall_left:
            self._stall_left -= 1
            time.sleep(self._stall_ns * 1e-9)

    def _follow_recovery(self, job: _PlantRecovery) -> None:
        """Start the plant's recovery (first call) or read its progress (after each cycle), between
        two exchanges as the plant requires; release the slot once the outcome is known."""
        if job.started.is_set():
            job.progress = self.plant.recovery()
        else:
            job.progress = self.plant.request_recovery()
            job.started.set()
        if job.progress.final:
            self._recovery = None
            job.done.set()

    # ---------------------------------------------------------------- status and configuration

    def status_snapshot(self) -> dict[str, Any]:
        """Mode, fault record, controller, task, loop statistics, publisher counters (plain values)."""
        raw = self.buffers.D.copy()
        d = DAEMON_STATE.view(raw)
        mode = int(d.mode)
        code = int(d.fault)
        seen = int(d.fault_seen)
        names = [FAULT_NAMES[code]] if code else []
        names += [FAULT_NAMES[c] for c in range(1, F_COUNT) if seen >> c & 1 and c != code]
        if mode == MODE_ESTOP:
            names.append("ESTOP")
        fault = None
        if code:
            fault = {"code": FAULT_NAMES[code], "joint": int(d.fault_joint),
                     "value": float(d.fault_value), "limit": float(d.fault_limit),
                     "seq": int(d.fault_seq), "later": int(d.fault_later),
                     "holding": bool(d.fault_hold), "category": self._stop_category(d),
                     "message": self.fault_text(raw)}
        K = CONSTANTS.view(self.buffers.K)
        L = LIMITS.view(self.buffers.L)
        active = self.buffers.active[1]
        loop = self.stats.snapshot()
        loop["skipped"] = self.pacer.skipped
        st = self._motion_status(d)
        st.update({
            "t": self.now(), "seq": int(d.seq), "mode": MODE_NAMES.get(mode, str(mode)), "mode_code": mode,
            "faults": names, "fault": fault, "faults_total": int(d.faults_total),
            "estop": {"count": int(d.estop_count), "seq": int(d.estop_seq),
                      "reason": self._estop_reason},
            "estimator_ready": bool(d.est_init and d.est_n >= L.settle_n),
            "controller": self.controller.kind, "controller_label": self.controller_label,
            "gains": {"kp": [float(v) for v in K.kp], "kd": [float(v) for v in K.kd]},
            "brake": {"state": BRAKE_PHASE_NAMES[int(d.brake_phase)],
                      "engaged": [None if math.isnan(b) else bool(b)
                                  for b in SENSORS.view(self.buffers.sens).brake]},
            "task": self._task_name if d.task else None,
            "therapy": self._therapy_status(raw),
            "task_progress": [int(d.ref_idx), int(active.shape[0])] if d.task else None,
            "heartbeat": {"armed": bool(d.hb_armed), "timeout_s": L.hb_timeout,
                          "remaining_s": d.hb_deadline - d.t if d.hb_armed else None},
            "loop": loop, "running": self._running,
            "lease": self.lease.snapshot(), "curve": self.curve is not None,
            "allow_list": self.curve.allowed.snapshot() if self.curve is not None else None,
            "plant": {"kind": self.plant.kind, **self.plant.stats(),
                      "injectable_faults": list(self.injectable_faults()) if self.config.allow_fault_injection
                      else []},
            "task_builder": self.builder.stats(),
            "commands": self.server.stats() if self.server is not None else {},
            "connections": self.guard.stats() if self.guard is not None else {},
            "telemetry": self.publisher.stats() if self.publisher is not None else {},
        })
        st["notices"] = notices(st, self._endpoint_option(), self.plant.can_reposition)
        st["next"] = st["notices"][0]["fix"] if st["notices"] else None
        return st

    def _motion_status(self, d: LayoutView) -> dict[str, Any]:
        """Where the arm is against its limits, the task's phase, recovery mode (plain values)."""
        L = self.buffers.L
        q = self.buffers.out[O_QHAT:O_QHAT + 2].copy()
        estimated = bool(d.est_init) and bool(np.all(np.isfinite(q)))
        arm: dict[str, Any] = {"q": None, "x": None, "outside": [], "inside_workspace": None}
        if estimated:
            x, y = fk_k(self._model, q[0], q[1])
            r = self.params.robot
            arm = {"q": [float(q[0]), float(q[1])], "x": [float(x), float(y)],
                   "outside": [{"joint": j + 1, "value": float(q[j]),
                                "limit": float(L[L_QMIN + j] if q[j] < L[L_QMIN + j] else L[L_QMAX + j])}
                               for j in range(2) if not L[L_QMIN + j] <= q[j] <= L[L_QMAX + j]],
                   "inside_workspace": bool(r.ws_x_min <= x <= r.ws_x_max and r.ws_y_min <= y <= r.ws_y_max)}
        phase = None
        if d.task:
            k = int(d.ref_idx)
            phase = "stopping" if int(d.mode) == MODE_STOPPING else next(
                (ph.name for ph in self._task_phases if ph.start <= k < ph.stop), None)
        return {"arm": arm, "task_phase": phase,
                "recovery": {"active": bool(d.recovery),
                             "lower": [float(v) for v in d.qlo] if d.recovery else None,
                             "upper": [float(v) for v in d.qhi] if d.recovery else None}}

    @staticmethod
    def _stop_category(d: LayoutView) -> int:
        """IEC 60204-1 stop category of the latched fault: 2 held, 1 stopped then braked, 0 torque
        off at once (the brakes catch the arm)."""
        if d.fault_cat1:  # set when the stop began; stays after the brakes took over
            return 1
        return 2 if d.fault_hold else 0

    @staticmethod
    def fault_text(D: np.ndarray) -> str:
        """The latched fault of state vector `D` as text ("" when none)."""
        d = DAEMON_STATE.view(D)
        code = int(d.fault)
        if not code:
            return ""
        return fault_message(code, int(d.fault_joint), d.fault_value, d.fault_limit)

    def config_snapshot(self) -> dict[str, Any]:
        """get_config: parameters, controller, safety, daemon settings, tasks, endpoints, plant."""
        return {
            "protocol": PROTOCOL_VERSION, "params": asdict(self.params),
            "controller": {**asdict(self.controller), "label": self.controller_label},
            "safety": asdict(self.safety), "daemon": asdict(self.config), "tasks": task_catalog(),
            "therapy": asdict(self.buffers.therapy),
            "endpoints": {"command": self.server.endpoint if self.server else None,
                          "telemetry": self.publisher.endpoint if self.publisher else None},
            "limits": {"max_request_bytes": MAX_REQUEST_BYTES, "rate_limit": self.security.rate_limit,
                       "rate_burst": self.security.rate_burst,
                       "lease_timeout_s": self.security.lease_timeout,
                       "request_budget": self.config.request_budget,
                       "connection_budget": self.config.connection_budget,
                       "request_costs": {**REQUEST_COSTS, "other": DEFAULT_REQUEST_COST},
                       "busy_hold_s": self.config.busy_hold_s},
            "security": {"curve": self.curve is not None,
                         "fault_injection": self.config.allow_fault_injection},
            "plant": {"kind": self.plant.kind, "options": _plain_options(self.plant_options),
                      "injectable_faults": {
                          name: {"help": f.help, "uses": list(f.uses), "needs": list(f.needs)}
                          for name, f in self.injectable_faults().items()}},
            "faults": {FAULT_NAMES[c]: m for c, m in FAULT_MEANINGS.items()},
        }

    # ---------------------------------------------------------------- commands (server thread)

    def handle(self, request: Request) -> Any:
        """CommandHandler: one validated request -> plain result, or CommandRejected. The server has
        applied the rate limit and the lease gate already."""
        return self._handlers[request.cmd](request)

    def _mode(self) -> int:
        return int(self.buffers.D[D_MODE])

    def _wait(self, ready: Callable[[], Any], event: threading.Event | None = None) -> Any:
        """Poll `ready()` (woken by the RT loop through `event`, by default the command
        acknowledgement's) until it returns something or ack_timeout_s passes."""
        event = event or self._ack_event
        deadline = time.monotonic() + self.config.ack_timeout_s
        while True:
            result = ready()
            if result is not None:
                return result
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            event.wait(min(remaining, 0.002))
            event.clear()

    def _submit(self, name: str, cmd: int, arg0: float = 0.0, arg1: float = 0.0,
                stage: Callable[[], None] | None = None) -> Ack:
        """Post `cmd` to the cycle's mailbox and wait for its acknowledgement; raises CommandRejected
        for INVALID_STATE / REJECTED / BUSY / TIMEOUT."""
        if not self._running:
            raise CommandRejected(BUSY, "the RT loop is not running (starting up or shutting down)")
        if not self._command_lock.acquire(blocking=False):
            raise CommandRejected(BUSY, "another command is being applied")
        b = self.buffers
        try:
            seq = int(b.D[D_SEQ])
            if self._cancelled_at is not None and seq <= self._cancelled_at + 1:
                raise CommandRejected(BUSY, "a withdrawn command may still be in the RT cycle; retry")
            self._cancelled_at = None
            if not b.mailbox_empty:
                raise CommandRejected(BUSY, "a previous command is still pending")
            if stage is not None:
                stage()
            self._ack_event.clear()
            cid = b.post(cmd, arg0, arg1)
            ack = self._wait(lambda: b.ack(cid))
            if ack is None:
                b.cancel()
                self._cancelled_at = int(b.D[D_SEQ])
                ack = b.ack(cid)
            if ack is None:
                ms = self.config.ack_timeout_s * 1e3
                raise CommandRejected(TIMEOUT, f"the RT loop did not take '{name}' within {ms:.0f} ms; "
                                      "it was withdrawn, check status")
        finally:
            self._command_lock.release()
        if ack.code == ACK_INVALID_STATE:
            raise CommandRejected(INVALID_STATE, self._not_now(name, cmd, ack.mode))
        if ack.code != ACK_OK:
            raise CommandRejected(REJECTED, f"'{name}' refused: {self._reason(ack)}")
        return ack

    def _not_now(self, name: str, cmd: int, mode: int) -> str:
        """The INVALID_STATE message: the rule and the command lines that lead to an accepting mode."""
        modes = ", ".join(MODE_NAMES[m] for m in CMD_MODES[cmd])
        mode_name = MODE_NAMES.get(mode, str(mode))
        return (f"'{name}' is not accepted in mode {mode_name} (only in {modes}); "
                f"{mode_fix(name, mode_name, self._endpoint_option())}")

    def _reason(self, ack: Ack) -> str:
        """Why the cycle refused a command, in words."""
        j, v, lim = ack.joint, ack.value, ack.limit
        if ack.reason == R_NOT_SETTLED:
            return (f"the estimator has {v:.0f} of the {lim:.0f} fresh samples it needs after start-up or "
                    f"reset; retry shortly ({hmi('status --wait 10', self._endpoint_option())} waits for it)")
        if ack.reason == R_PLANT_NOT_ALIVE:
            return (f"the plant has delivered {v:.0f} fresh samples since it was last silent; {lim:.0f} "
                    "needed")
        if ack.reason == R_CAUSE_PERSISTS:
            return f"the cause persists: {FAULT_NAMES[int(v)]} still trips ({FAULT_MEANINGS[int(v)]})"
        if ack.reason == R_JUST_LATCHED:
            return f"{FAULT_NAMES[int(v)]} was latched in the same cycle; read status, then reset again"
        if ack.reason == R_LATE:
            return f"the RT loop is still missing its deadlines ({v:.0f} in a row)"
        if ack.reason == R_OUT_OF_LIMITS:
            ep = self._endpoint_option()
            fix = f"{hmi('enable --recovery', ep)}, then {hmi('home', ep)}"
            if self.plant.can_reposition:
                fix += f" (simulation: {hmi('reset --pose rest', ep)})"
            return f"joint {j} at {v:+.4f} rad is beyond its soft limit {lim:+.4f} rad; bring it back: {fix}"
        if ack.reason == R_MOVED:
            return (f"joint {j} moved {v:+.4f} rad since the task was planned (tolerance {lim:.4f} rad); "
                    "start it again (it is planned from where the arm is now)")
        if ack.reason == R_BAD_TABLE:
            return "the staged reference table is empty or malformed"
        return f"reason {ack.reason}"

    def _result(self, ack: Ack, **extra: Any) -> dict[str, Any]:
        return {"mode": MODE_NAMES.get(ack.mode, str(ack.mode)), "seq": ack.seq} | extra

    def _enable(self, request: Request) -> dict[str, Any]:
        """IDLE -> ENABLED: the torque comes on holding the arm, then the brakes open; the reply waits
        (bounded) until they are open, so a task can follow at once. recovery: an arm outside its soft
        limits is enabled in recovery mode (only motion back towards the range)."""
        ack = self._submit("enable", CMD_ENABLE, 1.0 if request.args.get("recovery") else 0.0)
        D, L = self.buffers.D, self.buffers.L
        self._wait_until(lambda: D[D_BRAKE_PHASE] == BRAKE_RELEASED_PHASE or self._mode() not in TORQUE_MODES,
                         L[L_BRAKE_TIMEOUT_N] * self.params.timing.rt_dt + self.config.ack_timeout_s)
        mode = self._mode()
        return self._result(ack, mode=MODE_NAMES.get(mode, str(mode)), brake=self._brake_state(),
                            recovery=bool(D[D_RECOVERY]))

    def _disable(self, request: Request) -> dict[str, Any]:
        """ENABLED -> IDLE; the torque stays until the brakes have clamped, and the reply waits for
        that (bounded), so whatever follows finds the torque off."""
        ack = self._submit("disable", CMD_DISABLE)
        D, L = self.buffers.D, self.buffers.L
        self._wait_until(lambda: not D[D_BRAKE_KEEP],
                         L[L_BRAKE_TIMEOUT_N] * self.params.timing.rt_dt + self.config.ack_timeout_s)
        return self._result(ack, brake=self._brake_state())

    def _free_drive(self, request: Request) -> dict[str, Any]:
        """Free-drive on (ENABLED -> FREE_DRIVE) or off (-> ENABLED holding where the arm is, after a
        smooth stop if it still moves)."""
        on = request.args["action"] == "on"
        ack = self._submit("free_drive", CMD_FREE_DRIVE_ON if on else CMD_FREE_DRIVE_OFF)
        return self._result(ack, free_drive=on)

    def _therapy(self, request: Request) -> dict[str, Any]:
        """The therapy mode (docs/THERAPY.md section 4): passive, assist or resistive take effect in
        the next cycle and transfer bumplessly (from free-drive, free-drive ends first, holding where
        the arm is); free is free-drive on, from ENABLED only. A value out of the [therapy] bounds is
        BAD_ARGS and changes nothing."""
        args = request.args
        if args["mode"] == "free":
            given = sorted(k for k in ("bound", "damping", "force") if k in args)
            if given:
                raise CommandRejected(BAD_ARGS, f"therapy mode free (free-drive) takes no {', '.join(given)}")
            return self._result(self._submit("therapy", CMD_FREE_DRIVE_ON), therapy=self._therapy_status())
        settings = self._therapy_settings(args)
        if self._mode() == MODE_FREE_DRIVE:
            self._submit("therapy", CMD_FREE_DRIVE_OFF)
        ack = self._submit("therapy", CMD_THERAPY, stage=lambda: self.buffers.stage_therapy(settings))
        return self._result(ack, therapy=self._therapy_status())

    def _therapy_settings(self, args: dict[str, Any]) -> tuple[int, float, float, float]:
        """(mode code, bound, damping, force) of a therapy request, or BAD_ARGS naming the bound."""
        if not isinstance(args, dict):
            raise CommandRejected(BAD_ARGS, "therapy: expected a map {mode, bound, damping, force}")
        unknown = sorted(set(args) - {"mode", "bound", "damping", "force"})
        if unknown:
            raise CommandRejected(BAD_ARGS, f"therapy: unknown key(s) {unknown} (expected mode, bound, "
                                  "damping, force)")
        try:
            return self.buffers.therapy.settings(args.get("mode"), args.get("bound"), args.get("damping"),
                                                 args.get("force"))
        except ValueError as exc:
            raise CommandRejected(BAD_ARGS, str(exc)) from None

    def _therapy_status(self, d: np.ndarray | None = None) -> dict[str, Any]:
        """The therapy mode in force, its settings and the law's assistance and resistance."""
        d = self.buffers.D.copy() if d is None else d
        return therapy_status(d[D_THERAPY:D_THERAPY + TW_SIZE], int(d[D_MODE]) == MODE_FREE_DRIVE)

    def _brake_state(self) -> str:
        return BRAKE_PHASE_NAMES[int(self.buffers.D[D_BRAKE_PHASE])]

    def _simple(self, cmd: int, name: str) -> Callable[[Request], Any]:
        return lambda request: self._result(self._submit(name, cmd))

    def _start(self, request: Request) -> dict[str, Any]:
        args = request.args
        therapy = None
        if "therapy" in args:
            if args["therapy"].get("mode") == "free":
                raise CommandRejected(BAD_ARGS, "start: a task runs in passive, assist or resistive, not "
                                      "free (free-drive has no task)")
            therapy = self._therapy_settings(args["therapy"])
        return self._run_motion("start", args["task"], {
            "kind": "task", "task": args["task"], "params": args.get("params"),
            "allow_limits_lifted": self.config.allow_limits_lifted}, therapy)

    def _home(self, request: Request) -> dict[str, Any]:
        return self._run_motion("home", "home", {"kind": "home", "speed": request.args.get("speed")})

    def _move(self, request: Request) -> dict[str, Any]:
        args = request.args
        if "q" in args and "xy" in args:
            raise CommandRejected(BAD_ARGS, "move: give q (joint angles, rad) or xy (handle, m), not both")
        kind, target = ("move_q", args["q"]) if "q" in args else ("move_xy", args["xy"])
        return self._run_motion("move", "move", {"kind": kind, "target": target, "speed": args.get("speed")})

    def _jog(self, request: Request) -> dict[str, Any]:
        args = request.args
        return self._run_motion("jog", "jog", {"kind": "jog", "axis": args["axis"], "delta": args["delta"],
                                               "speed": args.get("speed")})

    def _run_motion(self, cmd: str, name: str, plan: dict[str, Any],
                    therapy: tuple[int, float, float, float] | None = None) -> dict[str, Any]:
        """Plan a trajectory from the present estimate (the builder process plans and validates it:
        a refusal becomes BAD_ARGS with its message) and start it in the cycle, in the `therapy`
        mode (None: the mode in force): the tasks, and the positioning moves home / move / jog."""
        mode = self._mode()
        if mode not in CMD_MODES[CMD_START]:
            raise CommandRejected(INVALID_STATE, self._not_now(cmd, CMD_START, mode))
        b = self.buffers
        try:  # in the builder process: nothing of it runs in (or allocates in) the daemon's process
            task = self.builder.build(plan, b.out[O_QHAT:O_QHAT + 2].copy(), b.active[1])
        except BuildRefused as exc:
            raise CommandRejected(BAD_ARGS, str(exc)) from None
        except TaskBuildError as exc:
            raise CommandRejected(REJECTED, f"'{cmd}' refused: {exc}") from None
        # the command names the table by its serial: the cycle starts only the table it was handed
        def stage() -> None:
            b.stage_task(task.table)
            b.stage_therapy(therapy, with_start=True)

        ack = self._submit(cmd, CMD_START, b.staged[0] + 1.0, float(task.limits_lifted), stage=stage)
        self._task_name, self._task_phases = name, task.phases
        phases = [{"name": ph.name, "start_s": ph.start * self.params.timing.rt_dt} for ph in task.phases]
        return self._result(ack, task=name, duration=task.duration, samples=task.samples,
                            limits_lifted=task.limits_lifted, phases=phases, therapy=self._therapy_status())

    def _estop(self, request: Request) -> dict[str, Any]:
        """Never queued behind other commands (the server answers it on arrival, ahead of anything
        waiting): a flag the next cycle reads. `latency_ms` counts from when the server read the
        request to when this thread saw the cycle's latch."""
        args = request.args
        D = self.buffers.D
        before = D[D_ESTOP_COUNT]
        self._estop_event.clear()
        received = int(D[D_SEQ])
        D[D_ESTOP_REQ] = 1.0  # adjacent to the read: the flag is set at cycle `received`
        if "reason" in args:
            self._estop_reason = args["reason"]
        taken = self._wait(lambda: True if D[D_ESTOP_COUNT] > before else None, self._estop_event)
        if taken is None:
            ms = self.config.ack_timeout_s * 1e3
            raise CommandRejected(TIMEOUT, f"e-stop flag set at cycle {received}; the RT loop did not take "
                                  f"it within {ms:.0f} ms; it stays set")
        latched = int(D[D_ESTOP_SEQ])
        arrival = time.monotonic() if request.received is None else request.received
        return {"mode": MODE_NAMES[self._mode()], "received_seq": received, "latched_seq": latched,
                "latency_cycles": latched - received, "latency_ms": (time.monotonic() - arrival) * 1e3}

    def _reset(self, request: Request) -> dict[str, Any]:
        mode = self._mode()
        repositioned = None
        if request.args.get("pose") == "rest":
            repositioned = self._reposition(rest_pose(self.params))
            if mode == MODE_IDLE:
                return {"mode": "IDLE", "seq": int(self.buffers.D[D_SEQ]), "cleared": "", "recovered": None,
                        "repositioned": repositioned}
        cleared = self.fault_text(self.buffers.D.copy()) or ("ESTOP" if mode == MODE_ESTOP else "")
        recovered = self._recover_plant() if mode in (MODE_FAULT, MODE_ESTOP) else None
        ack = self._submit("reset", CMD_RESET)
        self._estop_reason = None
        return self._result(ack, cleared=cleared, recovered=recovered, repositioned=repositioned)

    def _reposition(self, q: np.ndarray) -> list[float]:
        """Simulation: put the arm at rest at q between two cycles with the torque off, the filter
        restarted from the next sample; waits (bounded) until the estimator has settled again, so an
        enable can follow. REJECTED on a real machine, INVALID_STATE while the torque is on."""
        ep = self._endpoint_option()
        if not self.plant.can_reposition:
            raise CommandRejected(REJECTED, f"'reset --pose' refused: the {self.plant.kind} plant is a real "
                                  "machine and cannot be repositioned; bring the arm back with: "
                                  f"{hmi('enable --recovery', ep)}, then {hmi('home', ep)}")
        D, L = self.buffers.D, self.buffers.L
        if self._torque_is_on():
            raise CommandRejected(INVALID_STATE,
                                  f"'reset --pose' needs the torque off; first: {hmi('disable', ep)}")

        def apply() -> None:
            if self._torque_is_on():
                raise ValueError("the torque came on; reset --pose needs it off")
            self.plant.reposition((float(q[0]), float(q[1])))
            D[D_EST_INIT] = 0.0  # the arm jumped: the filter starts again from the next fresh sample

        rt_dt = self.params.timing.rt_dt
        inj = self._between_cycles(apply, "repositioning", self.config.ack_timeout_s + 1.0)
        if inj.error is not None:
            raise CommandRejected(REJECTED, f"'reset --pose' refused: {inj.error}")
        self._wait_until(lambda: D[D_EST_INIT] and D[D_EST_N] >= L[L_SETTLE_N],
                         L[L_SETTLE_N] * rt_dt + self.config.ack_timeout_s)
        return [float(q[0]), float(q[1])]

    def _torque_is_on(self) -> bool:
        """Whether the cycle commands torque (a torque mode, a held fault, a disable's tail)."""
        D = self.buffers.D
        return int(D[D_MODE]) in TORQUE_MODES or bool(D[D_FAULT_HOLD]) or bool(D[D_BRAKE_KEEP])

    def _wait_until(self, ready: Callable[[], Any], timeout_s: float) -> bool:
        """Poll `ready()` every 2 ms until it is true or timeout_s passes."""
        deadline = time.monotonic() + timeout_s
        while not ready():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    def _endpoint_option(self) -> str:
        """` --endpoint EP` for the fix commands named in replies, when this daemon is not on the
        default endpoint (so the command can be typed as shown)."""
        ep = self.server.endpoint if self.server is not None else self.config.command_endpoint
        return "" if ep == DEFAULT_COMMAND_ENDPOINT else f" --endpoint {ep}"

    def _recover_plant(self) -> str | None:
        """Before the cycle checks a reset: have the plant recover a fault it latched (a CAN drive
        fault, a lost heartbeat) if its cause is gone. Returns what was recovered (None: the plant
        had nothing latched); REJECTED while the fault stays or the recovery is still running when
        the wait ends (it goes on; a later reset waits for the same one). The wait is bounded by
        twice the plant's own bound in cycles plus ack_timeout_s; torque is zero throughout (the
        mode stays FAULT / ESTOP), so an e-stop queued behind it changes nothing meanwhile."""
        if not self._running:
            raise CommandRejected(BUSY, "the RT loop is not running (starting up or shutting down)")
        job = self._recovery
        if job is None:
            job = self._recovery = _PlantRecovery()
        ack_s = self.config.ack_timeout_s
        if not job.started.wait(ack_s):
            raise CommandRejected(REJECTED, "'reset' refused: the RT loop has not started the plant's "
                                  f"recovery within {ack_s * 1e3:.0f} ms; retry")
        if not job.done.wait(ack_s + 2.0 * job.progress.max_cycles * self.params.timing.rt_dt):
            p = job.progress
            raise CommandRejected(REJECTED, f"'reset' refused: recovery in progress ({p.message}, cycle "
                                  f"{p.cycles} of at most {p.max_cycles}); retry")
        outcome = job.progress
        if outcome.state == RECOVERY_FAILED:
            raise CommandRejected(REJECTED, f"'reset' refused: the cause persists: {outcome.message}")
        if outcome.state != RECOVERY_DONE:
            return None
        D, L = self.buffers.D, self.buffers.L  # a plant silent until now must look alive to the reset
        self._wait(lambda: True if D[D_FRESH_N] >= L[L_ALIVE_N] else None)
        return outcome.message

    def _heartbeat(self, request: Request) -> dict[str, Any]:
        """Liveness; with deadman=arm it arms (and later heartbeats refresh) the deadman. A beat read
        after the armed deadline refreshes (or disarms) nothing: the deadman has run out and the next
        cycle latches HEARTBEAT_LOST, whichever thread runs first after a freeze (beats queued while
        the daemon was stopped used to win that race 1 time in 4). The lease view tells a holder
        whether its token is still good (the server renewed it already)."""
        D = self.buffers.D
        timeout = self.safety.heartbeat_timeout
        deadman = request.args.get("deadman")
        now = self.now()
        expired = bool(D[D_HB_ARMED] and now > D[D_HB_DEADLINE])
        if expired:
            pass  # neither refreshed nor disarmed: the cycle latches the fault and disarms
        elif deadman == "disarm":
            D[D_HB_ARMED] = 0.0
        elif deadman == "arm" or D[D_HB_ARMED]:
            D[D_HB_DEADLINE] = now + timeout
            D[D_HB_ARMED] = 1.0
        return {"protocol": PROTOCOL_VERSION, "t": now,
                "deadman": {"armed": bool(D[D_HB_ARMED]), "timeout_s": timeout, "expired": expired},
                "lease": self.lease.view(request.lease, request.user)}

    def _lease(self, request: Request) -> dict[str, Any]:
        if request.args["action"] == "acquire":
            return self.lease.acquire(request.client, request.lease, request.user)
        return self.lease.release(request.lease, request.user)

    def _inject_fault(self, request: Request) -> dict[str, Any]:
        """Test facility: break the plant or stall the loop from the next cycle on; the reply names
        that cycle (`seq`), so a test can count the cycles to the fault exactly."""
        if not self.config.allow_fault_injection:
            raise CommandRejected(REJECTED, "fault injection is a test facility, disabled here; enable it "
                                  "with [daemon] allow_fault_injection = true (never on a patient)")
        if not self._running:
            raise CommandRejected(BUSY, "the RT loop is not running (starting up or shutting down)")
        args = request.args
        fault = args["fault"]
        faults = self.injectable_faults()
        if fault not in faults:
            raise CommandRejected(BAD_ARGS, f"the {self.plant.kind} plant cannot inject {fault!r}; it "
                                  f"accepts: {', '.join(faults)}")
        spec = faults[fault]
        given = set(args) - {"fault"}
        if missing := [a for a in spec.needs if a not in given]:
            raise CommandRejected(BAD_ARGS, f"inject_fault {fault} needs {', '.join(missing)}")
        if extra := sorted(given - set(spec.uses)):
            uses = ", ".join(spec.uses) or "no arguments"
            raise CommandRejected(BAD_ARGS, f"inject_fault {fault} takes {uses}, not {', '.join(extra)}")
        if fault in DAEMON_FAULTS:
            def apply() -> None:
                self._stall_ns, self._stall_left = args["stall_us"] * 1000, args.get("cycles", 1)
        else:
            joint = args["joint"] - 1 if "joint" in args else None

            def apply() -> None:
                self.plant.inject_fault(fault, joint, args.get("counts", 0), args.get("cycles"),
                                        args.get("force"))
        inj = self._between_cycles(apply, "injection", self.config.ack_timeout_s)
        if inj.error is not None:
            raise CommandRejected(BAD_ARGS, inj.error)
        return {"fault": fault, "seq": inj.seq, "mode": MODE_NAMES[self._mode()]}

    def injectable_faults(self) -> dict[str, Fault]:
        """What inject_fault accepts on this daemon: the running plant's faults and the daemon's own."""
        return {**self.plant.injectable_faults(), **DAEMON_FAULTS}

    def _between_cycles(self, apply: Callable[[], None], what: str, timeout_s: float) -> _Injection:
        """Have the RT thread run `apply` between two cycles (PlantError / ValueError become the
        job's `error`); waits at most timeout_s for it."""
        inj = _Injection(apply)
        if self._injection is not None:
            raise CommandRejected(BUSY, "a fault injection or repositioning is still pending; retry")
        self._injection = inj
        if not inj.done.wait(timeout_s):
            self._injection = None
            raise CommandRejected(TIMEOUT, f"the RT loop did not take the {what}; check status")
        return inj

    def _apply_controller(self, name: str, cmd: int, config: ControllerConfig, label: str) -> Ack:
        try:
            config.check_period(self.params.timing.rt_dt)
        except ControllerConfigError as exc:
            raise CommandRejected(BAD_ARGS, str(exc)) from None
        ack = self._submit(name, cmd, stage=lambda: self.buffers.stage_controller(config))
        self.controller = config
        self.controller_label = label
        return ack

    def _set_gains(self, request: Request) -> dict[str, Any]:
        args = request.args
        changes = {k: tuple(args[k]) for k in ("kp", "kd") if k in args}
        try:
            config = self.controller.with_changes(**changes)
        except ControllerConfigError as exc:
            raise CommandRejected(BAD_ARGS, str(exc)) from None
        label = self.controller_label if self.controller_label.endswith("(modified)") else \
            f"{self.controller_label} (modified)"
        ack = self._apply_controller("set_gains", CMD_SET_GAINS, config, label)
        ramp = self.safety.gain_ramp_time if ack.mode in TORQUE_MODES else 0.0
        return self._result(ack, kp=list(config.kp), kd=list(config.kd), ramp_s=ramp)

    def _set_controller(self, request: Request) -> dict[str, Any]:
        args = request.args
        name, cov = args.get("preset"), args.get("covariances")
        for n in (name, cov):
            if n is not None and n not in PRESETS:
                raise CommandRejected(BAD_ARGS, f"unknown controller preset {n!r}; "
                                      f"valid: {', '.join(PRESETS)}")
        base = preset(name) if name else self.controller
        config = base.with_covariances_of(PRESETS[cov]) if cov else base
        config = config.with_changes(kind=args["kind"])
        try:
            self.plant.check_controller(config.measurement, config.force_comp)
        except PlantError as exc:
            raise CommandRejected(BAD_ARGS, f"set_controller: {exc}") from None
        label = (name or self.controller_label) + (f" + {cov} covariances" if cov else "")
        ack = self._apply_controller("set_controller", CMD_SET_CONTROLLER, config, label)
        return self._result(ack, kind=config.kind, preset=name, covariances=cov,
                            kp=list(config.kp), kd=list(config.kd))

