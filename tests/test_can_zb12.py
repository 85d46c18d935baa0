"""The `can-zb12` plant: ZB12A8 amplifiers behind a CiA 401 I/O module and CiA 406 encoders.

The simulated I/O module, encoders and amplifiers (drivers/can/virtual_io.py) run on the same
virtual bus with the fpga_sim physics; what the plant configured is read back by an independent
canopen master with our CiA 401 / 406 dictionaries. Heartbeat times are tolerant (a loaded test
machine must not fake a heartbeat loss) except where a heartbeat loss is the point.
"""

import time

import canopen
import numpy as np
import pytest
from can_exchange import run

from drivers import open_plant
from drivers.can.config import CanConfigError, default_can_config
from drivers.can.master import CAN_FAULT_DRIVE
from drivers.can.virtual_io import Zb12Rig
from drivers.can.zb12 import ENCODER_DICTIONARY, IO_DICTIONARY, Zb12Config, Zb12Plant
from model.actuation import pack_actuation, torque_to_current_k
from model.params import DEFAULT_PARAMS
from rt_core.plant import (
    EFFORT_CURRENT,
    FAULT_DRIVE,
    FAULT_NONE,
    RECOVERY_DONE,
    RECOVERY_FAILED,
    RECOVERY_RUNNING,
    SENS_COUNT1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_Q1,
    SENS_STATUS1,
    STATUS_FAULT,
    STATUS_OPERATION_ENABLED,
)

RELAXED = dict(master_heartbeat_ms=100, drive_heartbeat_ms=100, heartbeat_timeout_ms=1000,
               drive_consumer_ms=300, recovery_timeout_s=0.5)  # 300 ms: the silent-master test waits 0.6 s
CPV = 3276.7  # analog counts per volt (the configuration's default)
GAIN = DEFAULT_PARAMS.amplifier.reference_gain  # A per volt
A = pack_actuation(DEFAULT_PARAMS)


@pytest.fixture
def channel(request):
    return f"zb12-{request.node.name}"[:60]


@pytest.fixture
def rig(channel):
    r = Zb12Rig((1, 2), 10, channel=channel, q0=(0.3, 0.5))
    r.start_thread()
    yield r
    r.close()


def plant_on(rig, channel, **changes):
    cfg = default_can_config(cls=Zb12Config).with_changes(channel=channel, **{**RELAXED, **changes})
    return Zb12Plant(config=cfg, drives=rig)




def test_setup_read_back_by_an_independent_master(rig, channel):
    with plant_on(rig, channel):
        net = canopen.Network()
        net.NOTIFIER_CYCLE = 0.02
        net.connect(interface="virtual", channel=channel)
        rig.start_thread()
        try:
            io = net.add_node(10, str(IO_DICTIONARY))
            io.rpdo.read()
            io.tpdo.read()
            assert [(v.index, v.subindex) for v in io.rpdo[1]] == [(0x6411, 1), (0x6411, 2), (0x6200, 1)]
            assert [(v.index, v.subindex) for v in io.tpdo[1]] == [(0x6000, 1), (0x6401, 1), (0x6401, 2)]
            assert io.rpdo[1].cob_id == 0x20A and io.tpdo[1].cob_id == 0x18A and io.rpdo[1].trans_type == 1
            # on a failure the enables and the brake coils (outputs 3, 4) go off and the references to
            # 0 V by themselves
            assert (io.sdo[0x6206][1].raw, io.sdo[0x6207][1].raw) == (0b1111, 0)
            assert [io.sdo[0x6443][ch].raw for ch in (1, 2)] == [1, 1]
            assert [io.sdo[0x6444][ch].raw for ch in (1, 2)] == [0, 0]
            for node_id in (1, 2):
                enc = net.add_node(node_id, str(ENCODER_DICTIONARY))
                enc.tpdo.read()
                assert [v.index for v in enc.tpdo[1]] == [0x6004] and enc.tpdo[1].cob_id == 0x180 + node_id
                assert enc.sdo[0x1016][1].raw == (0x7F << 16) | 300
        finally:
            rig.stop_thread()
            net.disconnect()


def test_current_command_and_measurements_scale_exactly(rig, channel):
    with plant_on(rig, channel) as p:
        tau = np.array([0.5, -0.2])
        s = run(p, tau, 200)
        amps = torque_to_current_k(A, tau[0], tau[1])  # joint torque -> motor current, as the fpga plant
        for k in (0, 1):
            counts = round(amps[k] * CPV / GAIN)
            assert getattr(rig.io, f"reference{k + 1}") == counts  # the +-10 V reference, INT16
            assert rig.current_setpoint[k] == pytest.approx(counts / CPV * GAIN)  # the amplifier's command
            assert abs(rig.current_setpoint[k] - amps[k]) <= 0.5 * GAIN / CPV
            assert s[SENS_EFFORT1 + k] == pytest.approx(getattr(rig.io, f"monitor{k + 1}") / CPV * GAIN)
            assert s[SENS_STATUS1 + k] == STATUS_OPERATION_ENABLED
            count = s[SENS_COUNT1 + k]
            assert count == rig.encoders[k].position_value - (1 << 32 if count < 0 else 0)  # the hall count
            assert s[SENS_Q1 + k] == pytest.approx((count + 0.5) * DEFAULT_PARAMS.joints[k].rad_per_count)
        assert s[SENS_EFFORT_KIND] == EFFORT_CURRENT and rig.io.outputs == 0b1111  # enables, brake coils


def test_amplifier_fault_line_and_reset(rig, channel):
    with plant_on(rig, channel) as p:
        s = run(p, [0.5, 0.2], 10)
        rig.inject_amplifier_fault(1, persistent=True)
        run(p, [0.5, 0.2], 3, s)
        assert s[SENS_FAULT] == FAULT_DRIVE and p.fault.code == CAN_FAULT_DRIVE
        assert "joint2 amplifier fault line" in p.fault.message and s[SENS_STATUS1 + 1] == STATUS_FAULT
        run(p, [0.5, 0.2], 2, s)
        assert rig.io.outputs == 0 and rig.io.reference1 == rig.io.reference2 == 0  # torque off
        assert np.all(rig.current_setpoint == 0.0)
        p.request_recovery()
        while p.recovery().state == RECOVERY_RUNNING:
            run(p, [0.5, 0.2], 1, s)
        assert p.recovery().state == RECOVERY_FAILED and "joint2 amplifier still reports a fault" in \
            p.recovery().message
        rig.clear_amplifier_fault(1)
        p.request_recovery()
        while p.recovery().state == RECOVERY_RUNNING:
            run(p, [0.5, 0.2], 1, s)
        assert p.recovery().state == RECOVERY_DONE and p.fault is None
        run(p, [0.5, 0.2], 2, s)
        assert s[SENS_FAULT] == FAULT_NONE and rig.io.outputs == 0b1111
        assert np.all(rig.current_setpoint != 0.0)


def test_the_io_module_drops_the_enables_when_the_master_goes_silent(rig, channel):
    p = plant_on(rig, channel)
    p.open()
    try:
        run(p, [0.5, 0.2], 20)
        p._heartbeat_task.stop()  # the master hangs: no more heartbeat, no more cycles
        rig.start_thread()
        time.sleep(0.6)
        assert rig.io.outputs == 0 and rig.io.reference1 == 0 and 0x8130 in rig.io.emcy_sent
        assert np.all(rig.current_setpoint == 0.0) and not any(a.enabled for a in rig.amplifiers)
    finally:
        rig.stop_thread()
        p.close()


def test_close_leaves_nothing_armed(rig, channel):
    with plant_on(rig, channel) as p:
        run(p, [0.5, 0.2], 30)
    time.sleep(0.5)
    for device in rig.devices:
        assert device.emcy_sent == [] and device.consumer is None and device.nmt == 0x7F
    assert rig.io.outputs == 0 and not any(a.enabled for a in rig.amplifiers)


def test_bus_budget_covers_the_io_and_encoder_pdos():
    cfg = default_can_config(cls=Zb12Config)
    budget = cfg.bus_budget()
    assert [name for name, _ in budget.frames] == ["RPDO I/O", "SYNC", "TPDO I/O", "TPDO encoder 1",
                                                    "TPDO encoder 2"]
    assert budget.cycle_bits == (87 + 47 + 87 + 79 + 79, 105 + 55 + 105 + 95 + 95)
    assert budget.heartbeats_per_s == 4 * 20  # the master and three devices at 50 ms
    with pytest.raises(CanConfigError, match=r"CAN bus budget exceeded: 5 frames per cycle \(RPDO I/O, SYNC"):
        cfg.with_changes(bitrate=250_000)
    with pytest.raises(CanConfigError, match="io_node_id = 2: an encoder or the master uses this node id"):
        cfg.with_changes(io_node_id=2)
    with pytest.raises(CanConfigError, match="COB-ID 0x181 of io_tpdo_cob_id is already used"):
        cfg.with_changes(io_tpdo_cob_id=0x181)


def test_daemon_runs_the_zb12_plant(capsys, tmp_path):
    from itbot.cli import main

    cfg = tmp_path / "zb12.toml"
    cfg.write_text("master_heartbeat_ms = 100\ndrive_heartbeat_ms = 100\nheartbeat_timeout_ms = 1000\n"
                   "drive_consumer_ms = 1000\nrecovery_timeout_s = 0.5\n")
    status = main(["rt", "--plant", "can-zb12", "--virtual-drive", "--can-config", str(cfg), "--can-channel",
                   "zb12-daemon", "--quiet", "--duration", "0.5", "--command-endpoint", f"ipc://{tmp_path}/c",
                   "--telemetry-endpoint", f"ipc://{tmp_path}/t"])
    assert status == 0, capsys.readouterr().err
    assert open_plant("can-zb12").kind == "can-zb12"
