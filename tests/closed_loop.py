"""The compiled RT cycle in closed loop with the emulated robot, for tests: RtBuffers and a
VirtualPlant (fpga_sim physics, patient model; or any plant given) exchanging once per cycle as the
daemon's loop does, without threads, sockets or pacing."""

import numpy as np

from drivers.virtual import VirtualPlant
from model.params import DEFAULT_PARAMS, with_overrides
from rt_core import cycle as C
from rt_core import mailbox as MB
from rt_core import state as ST
from rt_core.control import ControllerConfig
from rt_core.safety import SafetyConfig
from rt_core.tasks import build_task
from rt_core.telemetry import T_QHAT1, T_QREF1, T_QTRUE1
from wire.state import MODE_ENABLED, MODE_FAULT

START = (0.3324, 1.1040)  # rad: near the simple task's start point
MOUNTINGS = {"vertical": DEFAULT_PARAMS,
             "horizontal": with_overrides(DEFAULT_PARAMS, {"robot": {"mounting": "horizontal"}})}


class Loop:
    """RtBuffers + VirtualPlant exchanging once per cycle, as the daemon's loop does (without pacing)."""

    def __init__(self, mounting, interaction, safety=None, resistance_scale=1.0, q0=START, plant=None,
                 params=None, controller=None):
        """`resistance_scale`: the plant's motor resistances relative to the nominal ones the controller
        and the checks use (a hot winding: copper gains 0.4 %/K). `q0` None: the plant's default (the
        rest pose). `plant`: another plant (not yet opened) in place of the VirtualPlant, with the
        machine parameters `params` (default: the mounting's). `controller`: a ControllerConfig in
        place of the default (`tuned`)."""
        self.params = params or MOUNTINGS[mounting]
        p = self.params
        if plant is None:
            hot = {f"joint{k + 1}": {"resistance": j.resistance * resistance_scale}
                   for k, j in enumerate(p.joints)}
            plant_params = with_overrides(p, hot)
            plant = VirtualPlant(params=plant_params, q0=q0, interaction=interaction)
        self.plant = plant
        self.plant.open()
        self.b = C.RtBuffers(self.params, controller or ControllerConfig(), safety or SafetyConfig())
        self.t = 0.0
        self.rows = []

    @property
    def mode(self):
        return int(self.b.D[ST.D_MODE])

    def step(self, n=1):
        b = self.b
        for _ in range(n):
            self.plant.exchange(b.tau, b.sens)
            b.cycle(self.t, 0, 1_000_000, 0)
            b.promote()
            self.t += self.params.timing.rt_dt
            self.rows.append(b.row.copy())

    def command(self, cmd, arg0=0.0, arg1=0.0):
        cid = self.b.post(cmd, arg0, arg1)
        self.step()
        ack = self.b.ack(cid)
        assert ack is not None and ack.ok, ack
        return ack

    def start(self, task, params=None):
        """Enable (unless enabled already), wait until holding, start `task` from where the estimate
        is; returns its table."""
        self.step(200)
        if self.mode != MODE_ENABLED:
            self.command(MB.CMD_ENABLE)
        while self.mode != MODE_ENABLED:  # a falling arm (vertical, torque off in IDLE) is stopped first
            self.step()
        self.step(300)
        q = self.b.row[T_QHAT1:T_QHAT1 + 2].copy()
        table = build_task(task, params, self.params, q).ref_array()
        self.command(MB.CMD_START, self.b.stage_task(table), 0.0)
        return table


def run_to_fault(loop, max_cycles):
    """Step until FAULT (asserted within max_cycles); returns the cycles it took after the first and
    the largest distance of the real arm from the reference until then (rad)."""
    first = len(loop.rows)
    for _ in range(max_cycles):
        loop.step()
        if loop.mode == MODE_FAULT:
            break
    assert loop.mode == MODE_FAULT, "no fault"
    rows = np.array(loop.rows[first:])
    return len(rows) - 1, np.abs(rows[:, T_QTRUE1:T_QTRUE1 + 2] - rows[:, T_QREF1:T_QREF1 + 2]).max()
