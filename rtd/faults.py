"""Fault injection (a test facility) and plant recovery, both applied by the RT thread between two
cycles so the cycle they take effect in is exact; and repositioning a simulated arm.

`DaemonFaults` is one of the parts of `rtd.daemon.RtDaemon` and owns no state of its own.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rt_core.plant import (
    RECOVERY_DONE,
    RECOVERY_FAILED,
    RECOVERY_RUNNING,
    Fault,
    PlantError,
    Recovery,
)
from rt_core.safety import (
    L_ALIVE_N,
    L_SETTLE_N,
)
from rt_core.state import (
    D_EST_INIT,
    D_EST_N,
    D_FRESH_N,
)
from rtd.guidance import hmi
from rtd.server import CommandRejected
from wire.protocol import (
    BAD_ARGS,
    BUSY,
    INVALID_STATE,
    REJECTED,
    TIMEOUT,
    Request,
)
from wire.state import MODE_NAMES


class Injection:
    """A fault to apply in the RT thread between two cycles; `seq` is the first cycle it affects."""

    def __init__(self, apply: Callable[[], None]) -> None:
        self.apply = apply
        self.done = threading.Event()
        self.seq = -1
        self.error: str | None = None


class PlantRecovery:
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


class DaemonFaults:
    """Fault injection, plant recovery and repositioning between cycles.

    A part of `RtDaemon`, whose `__init__` creates all the state these methods use."""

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

    def _follow_recovery(self, job: PlantRecovery) -> None:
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

    def _between_cycles(self, apply: Callable[[], None], what: str, timeout_s: float) -> Injection:
        """Have the RT thread run `apply` between two cycles (PlantError / ValueError become the
        job's `error`); waits at most timeout_s for it."""
        inj = Injection(apply)
        if self._injection is not None:
            raise CommandRejected(BUSY, "a fault injection or repositioning is still pending; retry")
        self._injection = inj
        if not inj.done.wait(timeout_s):
            self._injection = None
            raise CommandRejected(TIMEOUT, f"the RT loop did not take the {what}; check status")
        return inj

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
            job = self._recovery = PlantRecovery()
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
