"""The `can` plant over python-can's virtual bus with the simulated drives behind it.

What the plant configured and sends is read back and decoded by canopen (SDO uploads, canopen's PDO
maps parsing our frames), not by our own encoder; physics, units, faults and close() are checked on
the drives' side as well.
"""

import threading
import time

import can
import canopen
import numpy as np
import pytest
from can_exchange import run

from drivers import open_plant
from drivers.can.cia402 import EDS_PATH
from drivers.can.plant import (
    CAN_FAULT_BUS_ERROR,
    CAN_FAULT_BUS_OFF,
    CAN_FAULT_EMCY,
    CAN_FAULT_HEARTBEAT,
    CAN_FAULT_NMT,
    CAN_FAULT_TPDO_MISSING,
)
from model.arm import gravity
from model.params import DEFAULT_PARAMS, with_overrides
from rt_core.plant import (
    EFFORT_TORQUE,
    FAULT_DRIVE,
    FAULT_NONE,
    FAULT_REJECTED,
    RECOVERY_DONE,
    RECOVERY_FAILED,
    RECOVERY_NONE,
    RECOVERY_RUNNING,
    SENS_BRAKE1,
    SENS_COUNT1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_FRESH,
    SENS_FX,
    SENS_Q1,
    SENS_STATUS1,
    SENS_TRUE_DQ1,
    SENS_TRUE_Q1,
    PlantError,
    new_sensors,
)

RPC = DEFAULT_PARAMS.joint1.rad_per_count  # 2 pi / 4800
NM_PER_PERMILLE = (100 * 0.7 * 118e-6, 100 * 0.7 * 52e-6)  # N x efficiency x rated torque (N m) / 1000
FRICTIONLESS = {"coulomb_friction": 0.0, "viscous_friction": 0.0}


@pytest.fixture
def channel(request):
    return f"plant-{request.node.name}"


def make(channel, config=None, **options):
    return open_plant("can", virtual_drive=True, channel=channel, config=config, **options)


@pytest.fixture
def plant(channel):
    p = make(channel, q0=(0.3, 0.5))
    p.open()
    yield p
    p.close()


def config_file(tmp_path, text):
    f = tmp_path / "can.toml"
    f.write_text(text)
    return str(f)




def run_until_fault(plant, s, seconds=3.0):
    """Exchange about once per ms until the plant reports a fault (the heartbeat clock is wall time)."""
    deadline = time.monotonic() + seconds
    while s[SENS_FAULT] != FAULT_DRIVE and time.monotonic() < deadline:
        plant.exchange(np.array([0.5, 0.2]), s)
        time.sleep(0.001)
    assert s[SENS_FAULT] == FAULT_DRIVE, plant.stats()
    return s


def assert_torque_off(plant, s):
    """After a fault every RPDO carries quick stop with zero torque, whatever the loop asks for."""
    run(plant, [2.0, 1.0], 3, s)
    assert s[SENS_FAULT] == FAULT_DRIVE
    for axis in plant.virtual_drives.axes:
        assert axis.target == 0 and axis.commands[-1] == 0x02
    assert np.all(plant.virtual_drives.current_setpoint == 0.0)


@pytest.fixture
def observer(channel):
    """An independent canopen master on the same bus: SDO client and PDO decoder."""
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.02
    net.connect(interface="virtual", channel=channel)
    nodes = [net.add_node(n, str(EDS_PATH)) for n in (1, 2)]
    yield net, nodes
    net.disconnect()


def wait_for(pdo, before):
    deadline = time.monotonic() + 2.0
    while pdo.timestamp == before and time.monotonic() < deadline:
        time.sleep(0.002)
    assert pdo.timestamp != before


# ---------------------------------------------------------------- setup and frames, decoded by canopen


def test_configuration_read_back_by_sdo(plant, observer):
    _, nodes = observer
    plant.virtual_drives.start_thread()  # the drives answer SDO while the plant is idle
    try:
        for k, node in enumerate(nodes):
            node.rpdo.read()  # canopen parses the mapping the plant downloaded
            node.tpdo.read()
            rpdo, tpdo = node.rpdo[1], node.tpdo[1]
            assert [v.index for v in rpdo] == [0x6040, 0x6071] and rpdo.cob_id == 0x201 + k
            assert [v.index for v in tpdo] == [0x6041, 0x6064, 0x6077] and tpdo.cob_id == 0x181 + k
            assert rpdo.enabled and tpdo.enabled and rpdo.trans_type == tpdo.trans_type == 1  # every SYNC
            # the holding brake (fitted in the default parameters): RPDO2 = digital outputs 0x60FE:01
            # ("set brake", CiA 402-2) every SYNC it is sent, bit 0 enabled in the mask 0x60FE:02
            assert [v.index for v in node.rpdo[2]] == [0x60FE] and node.rpdo[2].cob_id == 0x301 + k
            assert node.rpdo[2].enabled and node.rpdo[2].trans_type == 1 and node.sdo[0x60FE][2].raw == 1
            assert not any(node.rpdo[n].enabled for n in (3, 4))
            assert not any(node.tpdo[n].enabled for n in (2, 3, 4))
            assert node.sdo[0x6060].raw == node.sdo[0x6061].raw == 10  # CST
            assert (node.sdo[0x60C2][1].raw, node.sdo[0x60C2][2].raw) == (1, -3)  # 1 ms
            assert node.sdo[0x1006].raw == 1000 and node.sdo[0x1005].raw == 0x80
            assert node.sdo[0x1017].raw == 50  # drive heartbeat producer
            assert node.sdo[0x1016][1].raw == (0x7F << 16) | 150  # drive consumes our heartbeat
            assert node.sdo[0x6041].raw & 0x6F == 0x27  # operation enabled
    finally:
        plant.virtual_drives.stop_thread()


def test_frames_decoded_by_canopen(plant, observer):
    _, nodes = observer
    plant.virtual_drives.start_thread()
    try:
        for node in nodes:
            node.rpdo.read()
            node.tpdo.read()
    finally:
        plant.virtual_drives.stop_thread()
    before = [(n.rpdo[1].timestamp, n.tpdo[1].timestamp) for n in nodes]
    s = new_sensors()
    plant.exchange(np.array([1.0, -0.5]), s)
    for k, node in enumerate(nodes):
        wait_for(node.rpdo[1], before[k][0])
        wait_for(node.tpdo[1], before[k][1])
    rx = [n.rpdo[1] for n in nodes]
    assert [r["Controlword"].raw for r in rx] == [0x0F, 0x0F]
    # joint torque -> per-mille of the rated motor torque through gear and efficiency
    expected = [round(1.0 / NM_PER_PERMILLE[0]), round(-0.5 / NM_PER_PERMILLE[1])]
    assert [r["Target torque"].raw for r in rx] == expected
    assert [r["Target torque"].raw for r in rx] == [121, -137]
    for k, node in enumerate(nodes):
        tx = node.tpdo[1]
        assert tx["Statusword"].raw == s[SENS_STATUS1 + k] and tx["Statusword"].raw & 0x6F == 0x27
        assert tx["Position actual value"].raw == s[SENS_COUNT1 + k]
        assert s[SENS_Q1 + k] == pytest.approx((tx["Position actual value"].raw + 0.5) * RPC)
        assert s[SENS_EFFORT1 + k] == pytest.approx(tx["Torque actual value"].raw * NM_PER_PERMILLE[k])
    assert s[SENS_EFFORT_KIND] == EFFORT_TORQUE and s[SENS_FRESH] == 1.0 and np.isnan(s[SENS_FX])


# ---------------------------------------------------------------- physics and units


def test_holds_under_gravity_with_the_gravity_torque(plant):
    q0 = np.array([0.3, 0.5])
    tau = gravity(q0, plant.params)
    # The arm sags a little while the drives are enabled (a few SYNCs without torque), then holds;
    # the per-mille resolution of the target torque (8 mN m at joint 1) is all that is left.
    s = run(plant, tau, 500)
    settled = s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2].copy()
    run(plant, tau, 500, s)
    assert s[SENS_FRESH] == 1.0 and s[SENS_FAULT] == FAULT_NONE
    assert np.abs(s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2] - q0).max() < 2e-3
    assert np.abs(s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2] - settled).max() < 3e-4
    assert np.abs(s[SENS_TRUE_DQ1:SENS_TRUE_DQ1 + 2]).max() < 1e-3
    assert np.abs(s[SENS_Q1:SENS_Q1 + 2] - s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2]).max() <= 0.5 * RPC + 1e-9
    # torque actual (from the drive's measured current) is the commanded torque within one per-mille
    assert np.abs(s[SENS_EFFORT1:SENS_EFFORT1 + 2] - tau).max() <= max(NM_PER_PERMILLE) * 1.01
    assert plant.stats()["timeouts"] == 0


def test_falls_without_torque(plant):
    s = run(plant, [0.0, 0.0], 200)
    assert s[SENS_TRUE_Q1] > 0.3 + 0.01 and s[SENS_Q1] > 0.3 + 0.01


def test_moves_the_right_way_under_a_torque(channel):
    params = with_overrides(DEFAULT_PARAMS, {"joint1": FRICTIONLESS, "joint2": FRICTIONLESS,
                                              "robot": {"mounting": "horizontal"}})
    with make(channel, params=params) as p:
        s = run(p, [0.0, 0.0], 1)
        for joint in (0, 1):
            for sign in (1.0, -1.0):
                tau = np.zeros(2)
                tau[joint] = 0.3 * sign
                q_before, dq_before = s[SENS_Q1 + joint], s[SENS_TRUE_DQ1 + joint]
                run(p, tau, 150, s)
                assert np.sign(s[SENS_TRUE_DQ1 + joint] - dq_before) == sign
                run(p, -tau, 150, s)  # brake again
                assert np.sign(s[SENS_Q1 + joint] - q_before) == sign


def test_direction_and_offset(channel, tmp_path):
    # joint 1 wired the other way round: the drive counts down while the joint angle goes up
    params = with_overrides(DEFAULT_PARAMS, {"joint1": {"direction": -1, **FRICTIONLESS},
                                              "robot": {"mounting": "horizontal"}})
    cfg = config_file(tmp_path, "[joint2]\noffset_rad = 0.25\n")
    with make(channel, config=cfg, params=params) as p:
        assert p.config.joints[0].direction == -1
        s = run(p, [0.3, 0.0], 300)
        assert s[SENS_TRUE_Q1] > 0.01 and s[SENS_Q1] > 0.01 and s[SENS_COUNT1] < 0
        assert abs(s[SENS_Q1] - s[SENS_TRUE_Q1]) <= 0.5 * RPC + 1e-9
        assert s[SENS_Q1 + 1] == pytest.approx(s[SENS_TRUE_Q1 + 1] + 0.25, abs=RPC)  # offset, no half count


def test_torque_limit_reaches_the_drive(channel, tmp_path):
    cfg = config_file(tmp_path, "[joint1]\nmax_torque_nm = 0.5\n")
    with make(channel, config=cfg) as p:
        limit = int(0.5 / NM_PER_PERMILLE[0])
        assert p.virtual_drives.axes[0].max_torque == limit  # 0x6072 written by SDO
        run(p, [5.0, 0.0], 1)
        assert p.virtual_drives.axes[0].target == limit


def test_velocity_tpdo(channel, tmp_path):
    cfg = config_file(tmp_path, "velocity_tpdo = true\n")
    with make(channel, config=cfg, q0=(0.3, 0.5)) as p:
        s = run(p, [0.0, 0.0], 200)
        rpm = 2 * np.pi / 60 / 100  # one motor rpm in joint rad/s
        assert p.velocity_actual == pytest.approx(s[SENS_TRUE_DQ1:SENS_TRUE_DQ1 + 2], abs=rpm)
        assert abs(p.velocity_actual[0]) > 0.1  # falling


def test_non_finite_torque_is_refused(plant):
    s = run(plant, [1.0, 1.0], 2)
    plant.exchange(np.array([np.nan, 1.0]), s)
    assert s[SENS_FAULT] == FAULT_REJECTED
    assert plant.virtual_drives.axes[0].target == 0  # zero sent instead
    run(plant, [1.0, 1.0], 1, s)
    assert s[SENS_FAULT] == FAULT_NONE


# ---------------------------------------------------------------- faults


def test_drive_fault(plant):
    s = run(plant, [0.5, 0.2], 10)
    plant.virtual_drives.inject_fault(1, code=0x2310)
    run(plant, [0.5, 0.2], 2, s)
    assert s[SENS_FAULT] == FAULT_DRIVE
    f = plant.fault
    assert (f.code, f.joint, f.node, f.emcy_code) == (CAN_FAULT_EMCY, 1, 2, 0x2310)
    assert "EMCY Code 0x2310, Current" in f.message and f.name == "emergency"
    assert int(s[SENS_STATUS1 + 1]) & 0x08  # statusword fault bit (reaction active, then fault)
    assert plant.stats()["fault_code"] == CAN_FAULT_EMCY
    assert_torque_off(plant, s)


def lose_heartbeat(p):
    """Run a few cycles, then stop joint 1's heartbeat until the plant latches; returns the sensors."""
    s = run(p, [0.5, 0.2], 5)
    p.virtual_drives.stop_heartbeat(0)
    run_until_fault(p, s)
    return s


def test_heartbeat_loss(channel, tmp_path):
    cfg = config_file(tmp_path, "drive_heartbeat_ms = 20\nheartbeat_timeout_ms = 60\n")
    with make(channel, config=cfg) as p:
        s = lose_heartbeat(p)
        assert (p.fault.code, p.fault.joint) == (CAN_FAULT_HEARTBEAT, 0)
        assert "no heartbeat from joint1 (node 1)" in p.fault.message
        assert_torque_off(p, s)


def test_missing_tpdos(plant):
    s = run(plant, [0.5, 0.2], 5)
    plant.virtual_drives.drop_tpdos(1, 2)  # two missing cycles: not fresh, no fault yet
    for _ in range(2):
        run(plant, [0.5, 0.2], 1, s)
        assert s[SENS_FRESH] == 0.0 and s[SENS_FAULT] == FAULT_NONE
    run(plant, [0.5, 0.2], 1, s)
    assert s[SENS_FRESH] == 1.0
    plant.virtual_drives.drop_tpdos(1)  # for good: the third missing cycle is a fault
    for expected in (FAULT_NONE, FAULT_NONE, FAULT_DRIVE):
        run(plant, [0.5, 0.2], 1, s)
        assert s[SENS_FRESH] == 0.0 and s[SENS_FAULT] == expected
    assert (plant.fault.code, plant.fault.joint) == (CAN_FAULT_TPDO_MISSING, 1)
    assert "3 cycles in a row" in plant.fault.message
    assert_torque_off(plant, s)


def test_corrupt_tpdo_is_not_fresh(plant):
    s = run(plant, [0.5, 0.2], 5)
    plant.virtual_drives.corrupt_tpdos(0, 1)
    run(plant, [0.5, 0.2], 1, s)
    assert s[SENS_FRESH] == 0.0 and plant.stats()["bad_frames"] == 1
    run(plant, [0.5, 0.2], 1, s)
    assert s[SENS_FRESH] == 1.0 and s[SENS_FAULT] == FAULT_NONE


def test_error_frames(plant):
    s = run(plant, [0.5, 0.2], 5)
    plant.virtual_drives.inject_error_frames(2)  # below the limit of 3 cycles in a row
    run(plant, [0.5, 0.2], 5, s)
    assert s[SENS_FAULT] == FAULT_NONE and plant.stats()["error_frames"] == 2
    plant.virtual_drives.inject_error_frames(3)
    run(plant, [0.5, 0.2], 5, s)
    assert s[SENS_FAULT] == FAULT_DRIVE and plant.fault.code == CAN_FAULT_BUS_ERROR
    assert_torque_off(plant, s)


def test_bus_off(plant):
    s = run(plant, [0.5, 0.2], 5)
    plant.virtual_drives.inject_error_frames(bus_off=True)
    run(plant, [0.5, 0.2], 1, s)
    assert s[SENS_FAULT] == FAULT_DRIVE and plant.fault.code == CAN_FAULT_BUS_OFF


def test_drive_reset_is_an_nmt_fault(plant, channel):
    s = run(plant, [0.5, 0.2], 5)
    with can.Bus(interface="virtual", channel=channel) as bus:
        bus.send(can.Message(arbitration_id=0x000, data=[0x81, 2], is_extended_id=False))  # reset node 2
    run(plant, [0.5, 0.2], 2, s)
    assert s[SENS_FAULT] == FAULT_DRIVE
    assert (plant.fault.code, plant.fault.joint) == (CAN_FAULT_NMT, 1)
    assert "boot-up: the drive restarted" in plant.fault.message


# ---------------------------------------------------------------- the holding brakes ("set brake", CiA 402-2)


def test_the_set_brake_output_goes_by_rpdo2_only_when_the_command_changes(plant, channel):
    drives = plant.virtual_drives
    frames = []
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as bus:
        s = new_sensors()
        for brakes, n in (("engaged", 20), ("released", 40), ("released", 20), ("engaged", 20)):
            run(plant, [0.5, 0.2], n, s, brakes)
            frames += [(m.arbitration_id, bytes(m.data)) for m in iter(lambda: bus.recv(0.0), None)
                       if m.arbitration_id in (0x301, 0x302)]
            assert all(a.outputs == (1 if brakes == "engaged" else 0) for a in drives.axes)  # bit 0 set brake
    # 100 exchanges, two commands: one 4-byte frame per joint each, set brake cleared then set again
    assert frames == [(0x301, bytes(4)), (0x302, bytes(4)), (0x301, b"\x01\0\0\0"), (0x302, b"\x01\0\0\0")]
    assert np.isnan(s[SENS_BRAKE1]) and np.isnan(s[SENS_BRAKE1 + 1])  # no brake status in CiA 402
    assert drives.axes[0].state == "OPERATION ENABLED"  # the drive holds torque throughout


def test_a_latched_fault_sets_the_brakes(plant):
    s = run(plant, [0.5, 0.2], 40)
    assert [a.outputs for a in plant.virtual_drives.axes] == [0, 0]
    plant.virtual_drives.inject_fault(1)
    run(plant, [0.5, 0.2], 3, s)  # the cycle still says release: the plant sets the brakes anyway
    assert s[SENS_FAULT] == FAULT_DRIVE and [a.outputs for a in plant.virtual_drives.axes] == [1, 1]


# ---------------------------------------------------------------- recovery (the daemon's reset)

SOD, RTSO, SO, OE, FAULT = 0x0250, 0x0231, 0x0233, 0x0237, 0x0218  # statuswords of the simulated drive


class Wire:
    """Every RPDO and TPDO 1 and NMT command on the bus, decoded by canopen's PDO maps (set up
    locally on the observer, no SDO): per joint (controlword, target torque) and statusword."""

    def __init__(self, net, nodes):
        self.rx, self.tx, self.nmt = [[], []], [[], []], []
        for k, node in enumerate(nodes):
            rpdo, tpdo = node.rpdo[1], node.tpdo[1]
            rpdo.clear()
            for index in (0x6040, 0x6071):
                rpdo.add_variable(index)
            tpdo.clear()
            for index in (0x6041, 0x6064, 0x6077):
                tpdo.add_variable(index)
            for pdo, cob in ((rpdo, 0x201 + k), (tpdo, 0x181 + k)):
                pdo.cob_id, pdo.enabled = cob, True
                pdo.subscribe()
            rpdo.add_callback(lambda m, k=k: self.rx[k].append((m["Controlword"].raw,
                                                                m["Target torque"].raw)))
            tpdo.add_callback(lambda m, k=k: self.tx[k].append(m["Statusword"].raw))
        net.subscribe(0x000, lambda cob, data, ts: self.nmt.append(bytes(data)))

    def wait(self, rpdos, tpdos=None):
        """Until `rpdos` RPDOs (and `tpdos` TPDOs, default as many) per joint have been decoded."""
        tpdos = rpdos if tpdos is None else tpdos
        deadline = time.monotonic() + 5.0
        while min(map(len, self.rx)) < rpdos or min(map(len, self.tx)) < tpdos:
            assert time.monotonic() < deadline, (len(self.rx[0]), len(self.tx[0]))
            time.sleep(0.002)


@pytest.fixture
def wire(observer):
    return Wire(*observer)


def recover(plant, tau=(0.5, 0.2), s=None, pace=0.0):
    """request_recovery, then exchange (every `pace` s or back to back) until it is final;
    (outcome, exchanges it took, sensors)."""
    s = new_sensors() if s is None else s
    started = plant.request_recovery()
    assert started.state == RECOVERY_RUNNING and started.cycles == 0, started
    n = 0
    while plant.recovery().state == RECOVERY_RUNNING:
        run(plant, tau, 1, s)
        time.sleep(pace)
        n += 1
        assert n <= started.max_cycles
    return plant.recovery(), n, s


def test_nothing_to_recover_without_a_latched_fault(plant):
    assert plant.request_recovery().state == RECOVERY_NONE == plant.recovery().state
    s = run(plant, [0.5, 0.2], 2)
    assert s[SENS_FAULT] == FAULT_NONE and plant.virtual_drives.axes[0].commands[-1] == 0x0F


def test_drive_fault_recovery_frame_by_frame(plant, wire):
    """A drive fault whose cause persists: every second cycle a fault reset edge, zero torque, the
    healthy drive enabled with zero torque, and after recovery_cycles the fault stays latched with
    the reason; the cause gone: edge, shutdown, switch on, enable, latch cleared in 4 cycles, and
    only then the loop's torque again."""
    vd = plant.virtual_drives
    tau = [0.5, 0.2]
    s = run(plant, tau, 5)
    vd.inject_fault(1, persistent=True)
    run(plant, tau, 3, s)  # fault reaction + EMCY, FAULT; the other drive quick stopped
    assert s[SENS_FAULT] == FAULT_DRIVE and plant.fault.code == CAN_FAULT_EMCY
    wire.wait(8)
    n0 = 8
    assert wire.tx[1][n0 - 1] == FAULT and wire.tx[0][n0 - 1] == SOD
    limit = plant.config.recovery_cycles
    assert limit == 200  # recovery_timeout_s 0.2 s at 1 ms

    outcome, n, s = recover(plant, tau, s)
    assert (outcome.state, n, outcome.cycles) == (RECOVERY_FAILED, limit, limit)
    assert "emergency on joint2 (node 2) not recovered within 200 cycles: joint2 (node 2) still reports a " \
           "fault: statusword 0x0218 (FAULT), last EMCY Code 0x2310, Current" in outcome.message
    assert s[SENS_FAULT] == FAULT_DRIVE and plant.fault.code == CAN_FAULT_EMCY  # still latched
    run(plant, tau, 1, s)  # back to quick stop
    wire.wait(n0 + limit + 1)
    assert wire.rx[1][n0:n0 + limit] == [(0x80, 0), (0x00, 0)] * (limit // 2)  # the edges do not take
    assert set(wire.tx[1][n0:n0 + limit]) == {FAULT}
    assert wire.rx[0][n0:n0 + 4] == [(0x06, 0), (0x07, 0), (0x0F, 0), (0x0F, 0)]
    assert wire.tx[0][n0:n0 + 3] == [RTSO, SO, OE] and all(t == 0 for _, t in wire.rx[0][n0:n0 + limit])
    assert wire.rx[0][n0 + limit] == wire.rx[1][n0 + limit] == (0x02, 0)

    vd.clear_fault(1)  # the cause is gone
    n1 = n0 + limit + 1
    outcome, n, s = recover(plant, tau, s)
    assert (outcome.state, n) == (RECOVERY_DONE, 4)
    assert outcome.message == "can plant: recovered from emergency on joint2 (node 2) in 4 cycles"
    assert s[SENS_FAULT] == FAULT_NONE and plant.fault is None and s[SENS_FRESH] == 1.0
    run(plant, tau, 1, s)
    wire.wait(n1 + 5)
    assert wire.rx[1][n1:n1 + 5] == [(0x80, 0), (0x06, 0), (0x07, 0), (0x0F, 0),
                                     (0x0F, round(0.2 / NM_PER_PERMILLE[1]))]
    assert wire.tx[1][n1:n1 + 4] == [SOD, RTSO, SO, OE]
    assert wire.rx[0][n1:n1 + 5] == [(0x00, 0), (0x06, 0), (0x07, 0), (0x0F, 0),  # from quick stop active
                                     (0x0F, round(0.5 / NM_PER_PERMILLE[0]))]
    assert [e.code for k, e in plant.emcy_log] == [0x2310, 0x0000]  # "error reset" EMCY: not a fault
    assert len(plant.faults) == 1
    stats = plant.stats()
    assert (stats["recoveries"], stats["recovery_failures"], stats["fault_code"]) == (1, 1, 0)


def test_recovery_after_a_lost_heartbeat_comes_back(channel, tmp_path):
    cfg = config_file(tmp_path, "drive_heartbeat_ms = 20\nheartbeat_timeout_ms = 60\n")
    with make(channel, config=cfg) as p:
        s = lose_heartbeat(p)
        assert p.fault.code == CAN_FAULT_HEARTBEAT
        outcome, n, s = recover(p, s=s)
        assert outcome.state == RECOVERY_FAILED and n == p.config.recovery_cycles
        assert outcome.message.endswith("not recovered within 200 cycles: no heartbeat from joint1 (node 1) "
                                        "within 60 ms")
        assert_torque_off(p, s)
        p.virtual_drives.resume_heartbeat(0)
        outcome, n, s = recover(p, s=s)
        assert outcome.state == RECOVERY_DONE and n == 3  # shutdown, switch on, enable; the heartbeat at once
        run(p, [0.5, 0.2], 5, s)
        assert s[SENS_FAULT] == FAULT_NONE and p.fault is None and p.virtual_drives.axes[0].target != 0
        p.virtual_drives.stop_heartbeat(0)
        run_until_fault(p, s)  # supervised again: a new loss latches again
        assert p.fault.code == CAN_FAULT_HEARTBEAT


def test_recovery_once_the_tpdos_are_back(plant):
    s = run(plant, [0.5, 0.2], 5)
    plant.virtual_drives.drop_tpdos(1)
    run(plant, [0.5, 0.2], 3, s)
    assert plant.fault.code == CAN_FAULT_TPDO_MISSING
    outcome, n, s = recover(plant, s=s)
    assert outcome.state == RECOVERY_FAILED and outcome.message.endswith(": no TPDO from joint2 (node 2)")
    plant.virtual_drives.drop_tpdos(1, 0)
    outcome, n, s = recover(plant, s=s)
    assert outcome.state == RECOVERY_DONE and n == 4  # from disable voltage (no statusword seen)
    assert s[SENS_FAULT] == FAULT_NONE and s[SENS_FRESH] == 1.0 and plant.stats()["missing2"] == 0


def test_recovery_waits_for_the_error_frames_to_stop(plant):
    s = run(plant, [0.5, 0.2], 5)
    plant.virtual_drives.inject_error_frames(3)
    run(plant, [0.5, 0.2], 5, s)
    assert plant.fault.code == CAN_FAULT_BUS_ERROR
    plant.virtual_drives.inject_error_frames(10_000)  # the bus stays disturbed
    outcome, n, s = recover(plant, s=s)
    assert outcome.state == RECOVERY_FAILED
    assert ": error frames on the bus in each of the last " in outcome.message
    plant.virtual_drives.inject_error_frames(0)
    outcome, n, s = recover(plant, s=s)
    assert outcome.state == RECOVERY_DONE and s[SENS_FAULT] == FAULT_NONE


def test_a_drive_put_in_pre_operational_gets_nmt_start(plant, channel, wire):
    s = run(plant, [0.5, 0.2], 5)
    with can.Bus(interface="virtual", channel=channel) as bus:  # another master: node 2 to pre-operational
        bus.send(can.Message(arbitration_id=0x000, data=[0x80, 2], is_extended_id=False))
    run_until_fault(plant, s)
    deadline = time.monotonic() + 2.0
    while not any(f.code == CAN_FAULT_NMT for f in plant.faults):  # the heartbeat says so within 50 ms
        assert time.monotonic() < deadline
        run(plant, [0.5, 0.2], 1, s)
        time.sleep(0.001)
    outcome, n, s = recover(plant, s=s, pace=0.001)  # in real time: it waits for an operational heartbeat
    assert outcome.state == RECOVERY_DONE and plant.virtual_drives.axes[1].nmt == 0x05
    assert bytes([0x01, 2]) in wire.nmt  # NMT start remote node 2
    assert s[SENS_FAULT] == FAULT_NONE and s[SENS_FRESH] == 1.0


@pytest.mark.parametrize("cause", ["bus_off", "boot_up"])
def test_bus_off_and_a_restarted_drive_need_a_restart(plant, channel, wire, cause):
    s = run(plant, [0.5, 0.2], 5)
    if cause == "bus_off":
        plant.virtual_drives.inject_error_frames(bus_off=True)
        expected = "bus-off, which this plant does not recover from in operation"
    else:
        with can.Bus(interface="virtual", channel=channel) as bus:
            bus.send(can.Message(arbitration_id=0x000, data=[0x81, 2], is_extended_id=False))  # reset node 2
        expected = "joint2 (node 2) restarted (boot-up) and lost the SDO configuration"
    run(plant, [0.5, 0.2], 2, s)
    assert s[SENS_FAULT] == FAULT_DRIVE
    outcome = plant.request_recovery()
    assert outcome.state == RECOVERY_FAILED and outcome.cycles == 0  # at once, no frame of a recovery
    assert expected in outcome.message and outcome.message.endswith("restart the daemon")
    assert plant.recovery() == outcome
    run(plant, [2.0, 1.0], 3, s)
    wire.wait(10, 0)  # (node 2 sends no TPDO after its restart)
    assert s[SENS_FAULT] == FAULT_DRIVE and wire.rx[0][-3:] == wire.rx[1][-3:] == [(0x02, 0)] * 3
    assert np.all(plant.virtual_drives.current_setpoint == 0.0)


# ---------------------------------------------------------------- open and close


def test_close_sequence(plant, observer):
    net, nodes = observer
    seen, nmt = [], []
    for k, node in enumerate(nodes):  # the observer's own RPDO maps, set up locally (no SDO)
        rpdo = node.rpdo[1]
        rpdo.clear()
        rpdo.add_variable(0x6040)
        rpdo.add_variable(0x6071)
        rpdo.cob_id, rpdo.enabled = 0x201 + k, True
        rpdo.subscribe()
        rpdo.add_callback(lambda m, k=k: seen.append((k, m["Controlword"].raw, m["Target torque"].raw)))
    net.subscribe(0x000, lambda cob, data, ts: nmt.append(bytes(data)))
    run(plant, [0.5, 0.2], 3)
    plant.close()
    deadline = time.monotonic() + 2.0
    while len(nmt) < 2 and time.monotonic() < deadline:
        time.sleep(0.005)
    for k in (0, 1):
        words = [cw for j, cw, _ in seen if j == k]
        assert words[:3] == [0x0F] * 3
        stop, disable = words.index(0x02), words.index(0x00)
        assert 3 <= stop < disable  # quick stop, then disable voltage
        assert all(t == 0 for j, cw, t in seen if j == k and cw != 0x0F)  # zero torque while stopping
    assert nmt == [bytes([0x80, 1]), bytes([0x80, 2])]  # NMT pre-operational
    for axis in plant.virtual_drives.axes:
        assert axis.state == "SWITCH ON DISABLED" and axis.nmt == 0x7F
    plant.close()  # idempotent
    with pytest.raises(PlantError, match="closed"):
        plant.exchange(np.zeros(2), new_sensors())


def test_close_after_a_fault(plant):
    s = run(plant, [0.5, 0.2], 5)
    plant.virtual_drives.drop_tpdos(0)
    run(plant, [0.5, 0.2], 4, s)
    assert s[SENS_FAULT] == FAULT_DRIVE
    plant.close()
    assert [a.state for a in plant.virtual_drives.axes] == ["SWITCH ON DISABLED"] * 2


def test_open_fails_cleanly_without_drives(channel, tmp_path):
    p = open_plant("can", channel=channel, config=config_file(tmp_path, "sdo_timeout_s = 0.05\n"))
    with pytest.raises(PlantError, match=r"no SDO answer from joint1 \(node 1\).*check power, wiring"):
        p.open()


def test_rated_torque_mismatch_is_refused(channel, tmp_path):
    p = make(channel, config=config_file(tmp_path, "[joint2]\nrated_torque_mnm = 60\n"))
    with pytest.raises(PlantError, match=r"joint2 .* 0x6076 = 52 x 1 mNm = 52 mN m but \[joint2\] "
                                         r"rated_torque_mnm = 60 \(60 x 1 mNm\)"):
        p.open()
    assert not [t for t in threading.enumerate() if t.name == "itbot-virtual-drives"]  # released
