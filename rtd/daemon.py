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

`RtDaemon` is assembled from four parts, one module each, and owns all their state: its
`__init__` creates every attribute they use (one context, as a Drake system's state lives in its
context, not in its pieces): `rtd.lifecycle` (bind, run, signals, parent watch, the paced loop),
`rtd.commands` (the handlers and the mailbox handshake), `rtd.status` (status and get_config) and
`rtd.faults` (fault injection, plant recovery, repositioning between cycles).

The plant is handed in (dependency inversion): the daemon never chooses a backend. docs/DAEMON.md
describes running it; docs/STATE_MACHINE.md the states, faults and reset rules.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import zmq

from model.arm import pack_model
from model.params import ItbotParams
from rt_core.control import (
    ControllerConfig,
)
from rt_core.cycle import (
    RtBuffers,
)
from rt_core.effort import EffortConfig
from rt_core.mailbox import (
    CMD_STOP,
)
from rt_core.pacer import LoopStats, Pacer
from rt_core.plant import (
    Plant,
)
from rt_core.safety import (
    SafetyConfig,
)
from rt_core.therapy import TherapyConfig
from rt_core.trajectory import Phase
from rtd.commands import DaemonCommands
from rtd.config import DaemonConfig, SecurityConfig
from rtd.connguard import ConnectionGuard
from rtd.faults import DaemonFaults, Injection, PlantRecovery
from rtd.lifecycle import PHASES, DaemonLifecycle
from rtd.publisher import TelemetryPublisher
from rtd.security import (
    CurveKeys,
    LeaseManager,
)
from rtd.server import CommandServer, EstopDatagramServer
from rtd.status import DaemonStatus
from rtd.taskbuild import TaskBuilder
from wire.protocol import (
    Request,
)


class RtDaemon(DaemonLifecycle, DaemonCommands, DaemonStatus, DaemonFaults):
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
        self._injection: Injection | None = None  # taken by the RT thread between two cycles
        self._recovery: PlantRecovery | None = None  # followed by the RT thread until final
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
        self.estop_server: EstopDatagramServer | None = None  # the e-stop's own path (a UDP socket)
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
