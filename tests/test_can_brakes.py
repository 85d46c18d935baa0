"""The holding brakes over CAN, driven by the RT cycle's brake sequence (docs/CAN.md "Holding brakes").

The compiled RT cycle runs in closed loop with each CAN backend and its emulated devices on the
vertical arm (gravity in the plane of motion): the emulated maxon EPOS4 (the drive sequences the
brake on its output configured as holding brake, with the rise and fall times the master wrote),
the generic CiA 402 drive (the master's "set brake" bit 0x60FE:01), and the ZB12A8 amplifiers
behind CiA 401 I/O (a digital output per brake coil). What is observed is the emulation's own
state, not what the plant reports: the physical brake (clamped or open) and the motor current the
device commands in each period. Heartbeat times are relaxed so that a loaded machine cannot fake a
heartbeat loss (timing is not what these tests test).
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from closed_loop import START, Loop

from drivers.can.cia402 import EDS_PATH
from drivers.can.config import default_can_config
from drivers.can.dictionary import find
from drivers.can.plant import CanPlant
from drivers.can.zb12 import Zb12Config, Zb12Plant
from fpga_sim.drive import X_BRAKE1
from model.params import DEFAULT_PARAMS, with_overrides
from rt_core import mailbox as MB
from rt_core import state as ST
from rt_core.plant import PlantError
from wire.state import MODE_ENABLED, MODE_ESTOP, MODE_IDLE

RELAXED = dict(master_heartbeat_ms=100, drive_heartbeat_ms=100, heartbeat_timeout_ms=1000,
               drive_consumer_ms=1000)
BACKENDS = ("maxon-epos4", "cia402-generic", "can-zb12")


def open_loop(kind, channel, params=DEFAULT_PARAMS):
    if kind == "can-zb12":
        cfg = default_can_config(params, cls=Zb12Config).with_changes(channel=channel, **RELAXED)
        plant = Zb12Plant(config=cfg, virtual_drive=True, params=params, q0=START)
    else:
        cfg = default_can_config(params).with_changes(channel=channel, **RELAXED)
        plant = CanPlant(config=cfg, virtual_drive=kind, params=params, q0=START)
    return Loop("vertical", None, plant=plant, params=params)


class Record:
    """Per cycle: the physical brakes (1 clamped), the motor currents the devices command (A), the
    true joint angles (rad), the cycle's brake phase and mode."""

    def __init__(self, loop):
        self.loop = loop
        self.em = loop.plant.virtual_drives.emulation
        self.brake, self.current, self.q, self.phase, self.mode = [], [], [], [], []

    def step(self, n=1):
        for _ in range(n):
            self.loop.step()
            self.brake.append(self.em.X[X_BRAKE1:X_BRAKE1 + 2].copy())
            self.current.append(self.em.i_ref.copy())
            self.q.append(self.loop.plant.virtual_drives.true_state[:2].copy())
            self.phase.append(self.loop.b.D[ST.D_BRAKE_PHASE])
            self.mode.append(self.loop.mode)

    def until(self, done, limit=400):
        for _ in range(limit):
            self.step()
            if done():
                return
        raise AssertionError("not reached")

    def arrays(self, start):
        return (np.array(self.brake[start:]), np.array(self.current[start:]), np.array(self.q[start:]),
                np.array(self.phase[start:]))


def first(mask):
    hits = np.flatnonzero(mask)
    assert hits.size, "never"
    return int(hits[0])


@pytest.mark.parametrize("kind", BACKENDS)
def test_the_vertical_arm_is_held_through_enable_disable_and_estop(kind, request):
    loop = open_loop(kind, f"brakes-{request.node.name}"[:60])
    rec = Record(loop)
    b = loop.b
    try:
        rec.step(300)  # IDLE after start-up: the brakes hold, the arm does not move at all
        _, current, q, phase = rec.arrays(0)
        assert np.all(current == 0.0) and np.all(phase == ST.BRAKE_ENGAGED_PHASE)
        assert np.abs(q - q[0]).max() < 1e-9

        # enable: the torque first, the brakes open after it; the cycle sees them open only then
        mark = len(rec.q)
        loop.command(MB.CMD_ENABLE)
        rec.until(lambda: b.D[ST.D_BRAKE_PHASE] == ST.BRAKE_RELEASED_PHASE)
        rec.step(300)
        brake, current, q, phase = rec.arrays(mark)
        torque_on = first(np.all(current != 0.0, axis=1))
        opened = first(np.all(brake == 0.0, axis=1))
        assert torque_on < opened  # the drive holds torque before the brake opens
        released_at = first(phase == ST.BRAKE_RELEASED_PHASE)
        sag = np.abs(q - q[0]).max()
        assert np.all(current[torque_on:] != 0.0)  # and keeps holding
        assert released_at >= opened - 1  # not released before it is
        assert sag < 2e-3  # held by the gravity torque
        assert rec.mode[-1] == MODE_ENABLED

        # disable (Category 1): the brakes clamp, then the torque goes
        mark = len(rec.q)
        loop.command(MB.CMD_DISABLE)
        rec.until(lambda: loop.mode == MODE_IDLE and b.D[ST.D_BRAKE_PHASE] == ST.BRAKE_ENGAGED_PHASE
                  and b.D[ST.D_BRAKE_KEEP] == 0.0)
        rec.step(500)
        brake, current, q, phase = rec.arrays(mark)
        clamped = first(np.all(brake == 1.0, axis=1))
        torque_off = first(np.all(current == 0.0, axis=1))
        assert clamped <= torque_off  # the brakes hold before the torque is removed
        disable = (clamped, torque_off, np.abs(q - q[0]).max())
        assert np.all(current[:clamped] != 0.0)
        assert np.abs(q - q[0]).max() < 2e-3 and np.abs(q[-100:] - q[clamped + 1]).max() < 1e-6

        # e-stop (Category 0 + brakes): the torque at once, the arm coasts for the engage delay only
        loop.command(MB.CMD_ENABLE)
        rec.until(lambda: b.D[ST.D_BRAKE_PHASE] == ST.BRAKE_RELEASED_PHASE)
        rec.step(200)
        mark = len(rec.q)
        b.D[ST.D_ESTOP_REQ] = 1.0
        rec.step(1000)
        brake, current, q, phase = rec.arrays(mark)
        assert rec.mode[-1] == MODE_ESTOP and np.all(current[1:] == 0.0)
        clamped = first(np.all(brake == 1.0, axis=1))
        assert clamped <= 30  # the 25 ms engage delay (+ a cycle per hop of the command)
        assert np.abs(q - q[0]).max() < 5e-3  # "within 5 mrad of where it stopped" (issue 13)
        assert np.abs(q[-900:] - q[-900]).max() < 1e-6  # the clamped brakes stop it (slipping) and hold it
        assert np.all(phase[-10:] == ST.BRAKE_ENGAGED_PHASE)
        print(f"\n[{kind}] enable: current on at cycle {torque_on}, brakes open at {opened}, cycle's phase "
              f"released at {released_at}, arm moved {sag * 1e3:.3f} mrad; disable: clamped at {disable[0]}, "
              f"current off at {disable[1]}, arm moved {disable[2] * 1e3:.3f} mrad; e-stop: clamped at "
              f"{clamped}, the arm coasted {np.abs(q - q[0]).max() * 1e3:.3f} mrad (cycles from the command)")
    finally:
        loop.plant.close()


@pytest.mark.parametrize("kind", BACKENDS[:2])
def test_every_object_written_is_in_the_devices_own_dictionary(kind, request):
    loop = open_loop(kind, f"brakes-{request.node.name}"[:60])
    try:
        for setup, axis in zip(loop.plant.setups, loop.plant.virtual_drives.axes, strict=True):
            for w in setup.writes:
                var = find(axis.od, w.index, w.sub)
                assert var is not None and var.writable, (kind, w)
    finally:
        loop.plant.close()


def without_digital_outputs(tmp_path: Path) -> str:
    """Our EDS without 0x60FE: a CiA 402 drive with no digital outputs."""
    text = EDS_PATH.read_text()
    sections = text.split("\n[")
    kept = [s for s in sections if not s.startswith("60FE")]
    path = tmp_path / "no_outputs.eds"
    path.write_text("\n[".join(kept).replace("35=0x60FE\n36=0x6502", "35=0x6502")
                    .replace("SupportedObjects=36", "SupportedObjects=35"))
    return str(path)


def test_a_fitted_brake_on_a_drive_without_digital_outputs_is_refused(tmp_path, request):
    cfg = default_can_config().with_changes(channel=f"brakes-{request.node.name}"[:60], **RELAXED)
    eds = without_digital_outputs(tmp_path)
    cfg = cfg.with_changes(joints=tuple(replace(j, dictionary=eds) for j in cfg.joints))
    plant = CanPlant(config=cfg, virtual_drive=True)
    with pytest.raises(PlantError) as err:
        plant.open()
    message = str(err.value)
    assert "joint1 (node 1): a holding brake is fitted" in message and "no 0x60FE:01" in message
    assert "brake_torque = 0" in message and "\n" not in message
    # without a brake in the machine parameters the same drive is accepted, and no 0x60FE is touched
    no_brakes = with_overrides(DEFAULT_PARAMS, {f"joint{k}": {"brake_torque": 0.0} for k in (1, 2)})
    cfg = default_can_config(no_brakes).with_changes(channel=cfg.channel, **RELAXED)
    cfg = cfg.with_changes(joints=tuple(replace(j, dictionary=eds) for j in cfg.joints))
    with CanPlant(config=cfg, virtual_drive=True, params=no_brakes) as p:
        assert [s.brake for s in p.setups] == ["", ""]
        writes = [w for s in p.setups for w in s.writes]
        assert not any(w.index == 0x60FE or w.index == 0x1601 and w.sub > 0 for w in writes)  # no RPDO2 map
