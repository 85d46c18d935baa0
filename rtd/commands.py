"""The daemon's command handlers (the server thread): mode pre-checks against the cycle's table,
the mailbox handshake with its bounded wait, and one handler per protocol command.

`DaemonCommands` is one of the parts of `rtd.daemon.RtDaemon` and owns no state of its own.
Mode rules are the cycle's (`rt_core.mailbox.CMD_MODES`): the handlers quote them in refusals and
pre-check with them; `MAILBOX_COMMANDS` says which mailbox commands each protocol command posts.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from model.arm import rest_pose
from rt_core.control import (
    O_QHAT,
    PRESETS,
    ControllerConfig,
    ControllerConfigError,
    preset,
)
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
from rt_core.plant import (
    PlantError,
)
from rt_core.safety import (
    FAULT_MEANINGS,
    FAULT_NAMES,
    L_BRAKE_TIMEOUT_N,
)
from rt_core.state import (
    BRAKE_RELEASED_PHASE,
    D_BRAKE_KEEP,
    D_BRAKE_PHASE,
    D_ESTOP_COUNT,
    D_ESTOP_REQ,
    D_ESTOP_SEQ,
    D_FAULT_HOLD,
    D_HB_ARMED,
    D_HB_DEADLINE,
    D_MODE,
    D_RECOVERY,
    D_SEQ,
    TORQUE_MODES,
)
from rtd.guidance import hmi, mode_fix
from rtd.server import CommandRejected
from rtd.taskbuild import BuildRefused, TaskBuildError
from wire.protocol import (
    BAD_ARGS,
    BUSY,
    INVALID_STATE,
    PROTOCOL_VERSION,
    REJECTED,
    TIMEOUT,
    Request,
)
from wire.state import MODE_ESTOP, MODE_FAULT, MODE_FREE_DRIVE, MODE_IDLE, MODE_NAMES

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


class DaemonCommands:
    """The protocol's commands, run by `CommandServer` on its thread.

    A part of `RtDaemon`, whose `__init__` creates all the state these methods use."""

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
        """Never queued behind other commands (the command server answers it on arrival, ahead of
        anything waiting; the e-stop datagram server has nothing else to do): a flag the next cycle
        reads. `latency_ms` counts from the request's arrival (the datagram's kernel timestamp, or
        when the command server read it) to when this thread saw the cycle's latch, `flagged_ms`
        the part of it until the flag was set."""
        args = request.args
        D = self.buffers.D
        self._estop_event.clear()
        if request.preflagged is None:
            before = D[D_ESTOP_COUNT]
            received = int(D[D_SEQ])
            D[D_ESTOP_REQ] = 1.0  # adjacent to the read: the flag is set at cycle `received`
            flagged = time.monotonic()
        else:  # the datagram thread set it already, from compiled code (rtd.server.EstopFlag)
            before, received, flagged = request.preflagged
        if "reason" in args:
            self._estop_reason = args["reason"]
        taken = self._wait(lambda: True if D[D_ESTOP_COUNT] > before else None, self._estop_event)
        if taken is None:
            ms = self.config.ack_timeout_s * 1e3
            raise CommandRejected(TIMEOUT, f"e-stop flag set at cycle {received}; the RT loop did not take "
                                  f"it within {ms:.0f} ms; it stays set")
        latched = int(D[D_ESTOP_SEQ])
        arrival = flagged if request.received is None else request.received
        return {"mode": MODE_NAMES[self._mode()], "received_seq": received, "latched_seq": latched,
                "latency_cycles": latched - received, "latency_ms": (time.monotonic() - arrival) * 1e3,
                "flagged_ms": (flagged - arrival) * 1e3}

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
