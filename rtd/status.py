"""What the daemon reports: `status_snapshot` (mode, faults, estimator, brakes, task, loop,
plant, security) and `config_snapshot` (get_config), read from a copy of the state vector through
its named view (`rt_core.state.DAEMON_STATE`).

`DaemonStatus` is one of the parts of `rtd.daemon.RtDaemon` and owns no state of its own.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

import numpy as np

from model.arm import fk_k
from rt_core.control import (
    CONSTANTS,
    O_QHAT,
)
from rt_core.plant import (
    SENSORS,
)
from rt_core.safety import (
    F_COUNT,
    FAULT_MEANINGS,
    FAULT_NAMES,
    L_QMAX,
    L_QMIN,
    LIMITS,
    fault_message,
)
from rt_core.state import (
    BRAKE_PHASE_NAMES,
    D_BRAKE_PHASE,
    D_MODE,
    D_THERAPY,
    DAEMON_STATE,
)
from rt_core.tasks import task_catalog
from rt_core.therapy import TW_SIZE, therapy_status
from rtd.guidance import notices
from rtd.security import (
    DEFAULT_REQUEST_COST,
    REQUEST_COSTS,
)
from wire.layout import LayoutView
from wire.protocol import (
    DEFAULT_COMMAND_ENDPOINT,
    MAX_REQUEST_BYTES,
    PROTOCOL_VERSION,
)
from wire.state import MODE_ESTOP, MODE_FREE_DRIVE, MODE_NAMES, MODE_STOPPING


def plain_options(options: dict[str, Any]) -> dict[str, Any]:
    """Plant options as plain values for get_config (objects such as ItbotParams by their type)."""
    out = {}
    for k, v in options.items():
        plain = v is None or isinstance(v, (bool, int, float, str)) or (
            isinstance(v, (list, tuple)) and all(isinstance(x, (int, float, str)) for x in v))
        out[k] = v if plain else type(v).__name__
    return out


class DaemonStatus:
    """Status and configuration snapshots (plain values, any thread).

    A part of `RtDaemon`, whose `__init__` creates all the state these methods use."""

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
            "estop_datagrams": self.estop_server.stats() if self.estop_server is not None else None,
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
                          "telemetry": self.publisher.endpoint if self.publisher else None,
                          "estop": self.estop_server.endpoint if self.estop_server else None},
            "limits": {"max_request_bytes": MAX_REQUEST_BYTES, "rate_limit": self.security.rate_limit,
                       "rate_burst": self.security.rate_burst,
                       "lease_timeout_s": self.security.lease_timeout,
                       "request_budget": self.config.request_budget,
                       "connection_budget": self.config.connection_budget,
                       "request_costs": {**REQUEST_COSTS, "other": DEFAULT_REQUEST_COST},
                       "busy_hold_s": self.config.busy_hold_s},
            "security": {"curve": self.curve is not None,
                         "fault_injection": self.config.allow_fault_injection},
            "plant": {"kind": self.plant.kind, "options": plain_options(self.plant_options),
                      "injectable_faults": {
                          name: {"help": f.help, "uses": list(f.uses), "needs": list(f.needs)}
                          for name, f in self.injectable_faults().items()}},
            "faults": {FAULT_NAMES[c]: m for c, m in FAULT_MEANINGS.items()},
        }

    def _therapy_status(self, d: np.ndarray | None = None) -> dict[str, Any]:
        """The therapy mode in force, its settings and the law's assistance and resistance."""
        d = self.buffers.D.copy() if d is None else d
        return therapy_status(d[D_THERAPY:D_THERAPY + TW_SIZE], int(d[D_MODE]) == MODE_FREE_DRIVE)

    def _brake_state(self) -> str:
        return BRAKE_PHASE_NAMES[int(self.buffers.D[D_BRAKE_PHASE])]

    def _endpoint_option(self) -> str:
        """` --endpoint EP` for the fix commands named in replies, when this daemon is not on the
        default endpoint (so the command can be typed as shown)."""
        ep = self.server.endpoint if self.server is not None else self.config.command_endpoint
        return "" if ep == DEFAULT_COMMAND_ENDPOINT else f" --endpoint {ep}"
