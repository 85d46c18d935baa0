"""The `can` plant against emulated maxon EPOS4 drives built from maxon's own dictionary.

The drives (drivers/can/virtual_drive.py, device maxon-epos4) take their objects, types, access,
ranges and units from the test dictionary devices/epos4_module_50_5_fw0150.xdd, written from maxon's
published XDD (EPOS4 Module 50/5, firmware 0x0150), and enforce CiA 301 as a real drive does. The
master knows the EPOS4 only through its profile (drivers/can/epos4.py). Frames are decoded by an
independent canopen master reading the same XDD. The heartbeat times are longer than the defaults
so that a loaded test machine cannot fake a heartbeat loss (timing is not what these tests test).
"""

import time
from dataclasses import replace

import canopen
import numpy as np
import pytest
from can_exchange import run

from drivers.can.config import default_can_config
from drivers.can.dictionary import import_xdd, load_dictionary
from drivers.can.plant import CAN_FAULT_EMCY, CanPlant
from drivers.can.virtual_drive import EPOS4_DICTIONARY, VirtualDrives
from model.params import DEFAULT_PARAMS, with_overrides
from rt_core.plant import (
    BRAKE_ENGAGED,
    BRAKE_RELEASED,
    FAULT_DRIVE,
    FAULT_NONE,
    RECOVERY_DONE,
    RECOVERY_FAILED,
    RECOVERY_RUNNING,
    SENS_BRAKE1,
    SENS_COUNT1,
    SENS_EFFORT1,
    SENS_FAULT,
    SENS_FRESH,
    SENS_Q1,
    SENS_TRUE_DQ1,
    PlantError,
    new_sensors,
)

ABORT = {"missing": 0x06020000, "sub": 0x06090011, "read_only": 0x06010002, "range": 0x06090030,
         "length": 0x06070010, "state": 0x08000022, "access": 0x06010000, "not_mappable": 0x06040041}
# Tolerant heartbeat timing (see the module doc); the close test makes the drives' consumer short
# enough that a heartbeat left armed at close would fault within the 0.5 s it waits.
RELAXED = dict(master_heartbeat_ms=100, drive_heartbeat_ms=100, heartbeat_timeout_ms=1000,
               drive_consumer_ms=1000, recovery_timeout_s=0.5)


def config(channel, **changes):
    return default_can_config().with_changes(channel=channel, **{**RELAXED, **changes})


@pytest.fixture
def channel(request):
    return f"epos4-{request.node.name}"[:60]


@pytest.fixture
def drives(channel):
    """Two emulated EPOS4 on the bus, serving from their own thread; they outlive each plant."""
    d = VirtualDrives((1, 2), channel=channel, q0=(0.3, 0.5), device="maxon-epos4")
    d.start_thread()
    yield d
    d.close()


def plant_on(drives, channel, joint1=None, joint2=None, **changes):
    """A plant on the caller's drives; `jointN`: changes to that joint's configuration."""
    cfg = config(channel, **changes)
    j1, j2 = cfg.joints
    joints = (replace(j1, **(joint1 or {})), replace(j2, **(joint2 or {})))
    return CanPlant(config=cfg.with_changes(joints=joints), drives=drives)


@pytest.fixture
def master(channel):
    """An independent canopen master with maxon's dictionary (the test XDD through our importer)."""
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.02
    net.connect(interface="virtual", channel=channel)
    nodes = [net.add_node(n, import_xdd(EPOS4_DICTIONARY)) for n in (1, 2)]
    for node in nodes:
        node.sdo.RESPONSE_TIMEOUT = 0.5
    yield net, nodes
    net.disconnect()


def abort_of(action):
    with pytest.raises(canopen.SdoAbortedError) as err:
        action()
    return err.value.code




# ---------------------------------------------------------------- maxon's dictionary, read by our importer


def test_xdd_import_gives_maxons_facts():
    od = load_dictionary(EPOS4_DICTIONARY)
    assert od[0x1000].default == 0x00020192 and od[0x1018][1].default == 0xFB
    assert od[0x1018][2].default == 0x61500000
    assert 0x1006 not in od and 0x6072 not in od  # no cycle period, no max torque on EPOS4
    assert (od[0x1005].min, od[0x1005].max) == (0x80, 0x80)  # SYNC COB-ID 0x080 only
    assert (od[0x6076].unit, od[0x6076].factor) == ("mNm", 0.001)  # µN m
    assert (od[0x3001][5].unit, od[0x3001][5].factor) == ("mNm/A", 0.001)
    assert od[0x3001][2].max == 15000 and od[0x3001][2].unit == "mA"
    assert sorted(od[0x605A].value_descriptions) == [6]
    assert od[0x6060].default == 1 and sorted(od[0x6060].value_descriptions) == [1, 3, 6, 8, 9, 10]
    assert od[0x1016][1].data_type == canopen.objectdictionary.UNSIGNED32  # node << 16 | ms, a struct
    assert od[0x1600][0].write_restriction == "PreOP" and od[0x1600][0].max == 12
    assert od[0x6071].pdo_direction == "rx" and od[0x6064].pdo_direction == "tx"
    assert od[0x6076].pdo_direction == "" and od[0x6076].writable
    assert od[0x60C2][1].max == 100 and od[0x1400][0].default == 2 and od[0x1800][0].default == 3
    # 0x6071/0x6077 per-mille; 0x6077 also names the torque quantity (mNm x 0.001), as in maxon's files:
    # the value's own unit is the one that counts
    assert (od[0x6071].unit, od[0x6071].factor) == (od[0x6077].unit, od[0x6077].factor) == ("%", 0.1)
    assert 0x10F3 not in od  # flagged "not available on CAN" in the XDD (EtherCAT only)
    assert sorted(od[0x1800][2].value_descriptions) == [1, 253, 255]  # the XDD's enum values
    assert sorted(od[0x1400][2].value_descriptions) == [1, 255]


def test_xdd_conditional_defaults_are_not_the_values_own(tmp_path):
    """maxon's IDX56 XDD (fw 0x0160) gives 0x6060 two defaults: CSV under a condition (a servo
    controller configuration), then profile position; the unconditional one is the object's."""
    xdd = tmp_path / "idx56.xdd"
    xdd.write_text(
        '<ProfileContainer><Profile><ProfileBody type="ProfileBody_Device_Maxon"><ApplicationProcess>'
        '<dataTypeList><enum uniqueID="EModes"><dataType><type>INTEGER8</type></dataType>'
        '<enumEntry uniqueID="PP"><value>1</value></enumEntry><enumEntry uniqueID="CSV"><value>9</value>'
        '</enumEntry></enum></dataTypeList><templateList><flags uniqueID="RW"><Access>rw</Access></flags>'
        '</templateList><parameterList><parameter uniqueID="M"><index>0x6060</index><subIndex>0x00</subIndex>'
        '<dataTypeIDRef uniqueIDRef="EModes" /><flagsIDRef uniqueIDRef="RW" />'
        '<defaultValue><enumEntryIDRef uniqueIDRef="CSV" /><conditionalSupportIDRef uniqueIDRef="C" />'
        '</defaultValue><defaultValue><enumEntryIDRef uniqueIDRef="PP" /></defaultValue></parameter>'
        '</parameterList></ApplicationProcess></ProfileBody></Profile></ProfileContainer>')
    od = import_xdd(xdd)
    assert od[0x6060].default == 1 and od[0x6060].data_type == canopen.objectdictionary.INTEGER8


# ---------------------------------------------------------------- the emulated drive enforces CiA 301


def test_sdo_abort_codes_as_a_real_drive(drives, master):
    _, (node, _) = master
    assert abort_of(lambda: node.sdo.upload(0x1006, 0)) == ABORT["missing"]
    assert abort_of(lambda: node.sdo.upload(0x6072, 0)) == ABORT["missing"]
    assert abort_of(lambda: node.sdo.upload(0x1018, 5)) == ABORT["sub"]
    assert abort_of(lambda: node.sdo.download(0x1000, 0, bytes(4))) == ABORT["read_only"]
    assert abort_of(lambda: setattr(node.sdo[0x1005], "raw", 0x81)) == ABORT["range"]
    assert abort_of(lambda: setattr(node.sdo[0x605A], "raw", 2)) == ABORT["range"]
    assert abort_of(lambda: setattr(node.sdo[0x60C2][1], "raw", 101)) == ABORT["range"]
    assert abort_of(lambda: node.sdo.download(0x6071, 0, bytes(4))) == ABORT["length"]  # INTEGER16
    # target torque range: +-1000 x 0x3001:02 / 0x3001:01 (12 A / 3.21 A -> 3738 per-mille)
    assert abort_of(lambda: setattr(node.sdo[0x6071], "raw", 3739)) == ABORT["range"]
    node.sdo[0x6071].raw = 3738
    assert node.sdo[0x6060].raw == node.sdo[0x6061].raw == 1  # profile position until told otherwise
    assert node.sdo[0x6076].raw == 118449  # 36.9 mN m/A x 3.21 A in µN m
    assert node.sdo[0x3001][5].raw == 36900 and node.sdo[0x3000][5].raw == 48


def test_pdo_mapping_rules(drives, master):
    net, (node, _) = master
    # RPDO1 is valid at power-up: its mapping may not change, nor its COB-ID while it stays valid
    assert abort_of(lambda: setattr(node.sdo[0x1600][0], "raw", 0)) == ABORT["access"]
    assert abort_of(lambda: setattr(node.sdo[0x1400][1], "raw", 0x301)) == ABORT["range"]
    node.sdo[0x1400][1].raw = 0x80000201  # invalidate first (CiA 301)
    assert abort_of(lambda: setattr(node.sdo[0x1600][1], "raw", 0x60710010)) == ABORT["access"]  # count != 0
    node.sdo[0x1600][0].raw = 0
    assert abort_of(lambda: setattr(node.sdo[0x1600][1], "raw", 0x60760020)) == ABORT["not_mappable"]
    # position actual is TPDO-mappable only
    assert abort_of(lambda: setattr(node.sdo[0x1600][1], "raw", 0x60640020)) == ABORT["not_mappable"]
    assert abort_of(lambda: setattr(node.sdo[0x1600][1], "raw", 0x60720010)) == ABORT["missing"]
    node.sdo[0x1600][1].raw = 0x60400010
    node.sdo[0x1600][0].raw = 1
    node.sdo[0x1400][1].raw = 0x201
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    node.sdo[0x1400][1].raw = 0x80000201
    assert abort_of(lambda: setattr(node.sdo[0x1600][0], "raw", 0)) == ABORT["state"]  # pre-operational only
    node.nmt.state = "STOPPED"
    time.sleep(0.05)
    node.sdo.RESPONSE_TIMEOUT = 0.1
    with pytest.raises(canopen.SdoCommunicationError):  # no SDO in NMT stopped
        node.sdo.upload(0x1000, 0)


def test_a_consumer_heartbeat_left_armed_faults_the_drive_in_pre_operational(drives, master, channel):
    """What close() must prevent: armed 0x1016, then the producer stops -> EMCY 0x8130, FAULT."""
    net, (node, _) = master
    node.sdo[0x1016][1].raw = (0x7F << 16) | 100
    beat = net.bus.send_periodic(canopen.network.can.Message(arbitration_id=0x77F, data=[5],
                                                             is_extended_id=False), 0.02)
    time.sleep(0.2)
    assert not drives.axes[0].emcy_sent
    beat.stop()
    time.sleep(0.4)
    assert drives.axes[0].emcy_sent == [0x8130] and drives.axes[0].nmt == 0x7F  # still pre-operational


# ---------------------------------------------------------------- the default configuration, end to end


def test_default_configuration_on_two_epos4(drives, master, channel):
    """Profile from the identity; configured, enabled and cycled in lockstep, 0 missed exchanges;
    torque, position and velocity scale exactly with what the drives report."""
    net, nodes = master
    p = plant_on(drives, channel, velocity_tpdo=True)
    with p:
        assert [s.profile.name for s in p.setups] == ["maxon-epos4"] * 2
        drives.start_thread()  # the drives answer SDO while the plant is idle
        for node in nodes:  # the independent master reads the mapping the plant downloaded
            node.rpdo.read()
            node.tpdo.read()
        drives.stop_thread()
        n, s = 2000, new_sensors()
        syncs = drives.syncs
        tau = np.array([0.15, -0.15])
        run(p, tau, n, s)
        stats = p.stats()
        assert stats["exchanges"] == stats["fresh"] == n and stats["timeouts"] == stats["stale"] == 0
        assert drives.syncs - syncs == n and s[SENS_FAULT] == FAULT_NONE
        for k, (axis, node) in enumerate(zip(drives.axes, nodes, strict=True)):
            j = DEFAULT_PARAMS.joints[k]
            rated_unm = axis.rated_torque  # 0x6076, µN m
            assert rated_unm == round(j.kt * j.nominal_current * 1e6)
            nm_per_permille = j.direction * j.gear_ratio * j.gear_efficiency * rated_unm * 1e-9
            assert axis.target == round(tau[k] / nm_per_permille) == (18, -42)[k]  # the 41 ~ 52 mN m
            # the drive's own current: per-mille x 0x6076 / 0x3001:05
            kt_units = axis.stored(0x3001, 5)  # 0.001 mN m / A
            assert drives.current_setpoint[k] == pytest.approx(axis.target / 1000 * rated_unm / kt_units)
            assert s[SENS_COUNT1 + k] == axis.position
            rad_per_increment = 2 * np.pi / (48 * 100) * j.direction
            assert s[SENS_Q1 + k] == pytest.approx((axis.position + 0.5) * rad_per_increment)
            assert s[SENS_EFFORT1 + k] == pytest.approx(axis.torque * nm_per_permille)
            assert p.velocity_actual[k] == pytest.approx(axis.velocity * 2 * np.pi / (60 * 100) * j.direction)
            assert abs(p.velocity_actual[k] - s[SENS_TRUE_DQ1 + k]) < 2 * np.pi / (60 * 100) + 0.05
            assert [(v.index, v.length) for v in node.rpdo[1]] == [(0x6040, 16), (0x6071, 16)]
            assert [v.index for v in node.tpdo[1]] == [0x6041, 0x6064, 0x6077]
            assert [v.index for v in node.tpdo[2]] == [0x606C, 0x6061] and not node.rpdo[2].enabled
        assert drives.axes[0].velocity != 0  # the arm moves: a non-trivial check


def test_velocity_unit_from_0x60a9(drives, channel):
    """A drive set to 0.1 rpm (0x60A9 prefix -1) reports ten times the number: the profile reads it."""
    for axis in drives.axes:
        axis.store(0x60A9, 0, 0xFFB44700)
    with plant_on(drives, channel, velocity_tpdo=True) as p:
        assert [s.velocity_rpm_per_unit for s in p.setups] == [0.1, 0.1]
        s = run(p, [0.0, 0.0], 300)
        for k, axis in enumerate(drives.axes):
            rpm = axis.velocity / 10
            assert p.velocity_actual[k] == pytest.approx(rpm * 2 * np.pi / (60 * 100))
            assert abs(p.velocity_actual[k] - s[SENS_TRUE_DQ1 + k]) < 0.01


def test_torque_limit_goes_to_the_output_current_limit(drives, channel):
    with plant_on(drives, channel, joint1={"max_torque_nm": 0.5}) as p:
        writes = {(w.index, w.sub): w.value for w in p.setups[0].writes}
        assert (0x6072, 0) not in writes and (0x1006, 0) not in writes
        limit_ma = writes[(0x3001, 2)]
        assert limit_ma == int(0.5 / (0.0369 * 100 * 0.7) * 1000) == 193
        assert drives.axes[0].stored(0x3001, 2) == 193
        run(p, [5.0, 0.0], 3)
        # the master clamps to the limit, and the drive's current stays within 0x3001:02
        assert drives.axes[0].target == p.setups[0].max_permille == int(0.5 / (100 * 0.7 * 118.449e-6))
        assert abs(drives.current_setpoint[0]) <= 0.193


def test_a_planned_value_the_dictionary_refuses_is_caught_before_any_write(drives, channel):
    """40 N m at joint 1 needs 15.5 A, beyond the Module 50/5's 0..15000 mA output current limit
    (XDD): one line naming the object and the range, and the drives as they were powered up."""
    refused = (r"joint1 \(node 1\) 0x3001:02 \(output current limit 15485 mA = 40 N m at the joint\): "
               r"value 15485 \(0x3C7D\) outside the allowed range 0\.\.15000 \(0x3A98\)")
    with pytest.raises(PlantError, match=refused):
        plant_on(drives, channel, joint1={"max_torque_nm": 40.0}).open()
    for axis, peak_ma in zip(drives.axes, (12000, 4970), strict=True):
        assert axis.nmt == 0x7F and not axis.commands and axis.mode == 1 and axis.stored(0x1017, 0) == 0
        assert axis.stored(0x3001, 2) == peak_ma  # as commissioned (the motors' peak currents)


# ---------------------------------------------------------------- faults, reset, close and re-open


def test_emcy_fault_and_reset_as_the_standard_says(drives, channel):
    with plant_on(drives, channel) as p:
        s = run(p, [0.2, 0.1], 10)
        drives.inject_fault(1, code=0x2310, persistent=True)
        run(p, [0.2, 0.1], 3, s)
        assert s[SENS_FAULT] == FAULT_DRIVE and p.fault.code == CAN_FAULT_EMCY and p.fault.emcy_code == 0x2310
        assert drives.axes[1].state == "FAULT" and drives.axes[1].stored(0x603F, 0) == 0x2310
        # reset while the cause persists: refused, the fault stays latched, no torque
        assert p.request_recovery().state == RECOVERY_RUNNING
        while p.recovery().state == RECOVERY_RUNNING:
            run(p, [0.2, 0.1], 1, s)
        failed = p.recovery()
        assert failed.state == RECOVERY_FAILED and "joint2 (node 2) still reports a fault" in failed.message
        assert s[SENS_FAULT] == FAULT_DRIVE and np.all(drives.current_setpoint == 0.0)
        faulted = drives.axes[1]
        # CiA 402: fault reset is the rising edge of controlword bit 7 (0x00 -> 0x80, repeated); with the
        # cause present the drive stays in FAULT, keeps 0x603F and sends no second EMCY
        assert set(faulted.commands) == {0x00, 0x80} and faulted.state == "FAULT"
        assert faulted.error_code == 0x2310 and faulted.emcy_sent == [0x2310]  # 0x603F, live
        # the cause is gone: the next reset recovers (0x80 edge, shutdown, switch on, enable)
        drives.clear_fault(1)
        p.request_recovery()
        while p.recovery().state == RECOVERY_RUNNING:
            run(p, [0.2, 0.1], 1, s)
        assert p.recovery().state == RECOVERY_DONE and p.fault is None
        run(p, [0.2, 0.1], 2, s)
        assert s[SENS_FAULT] == FAULT_NONE and s[SENS_FRESH] == 1.0
        assert [a.state for a in drives.axes] == ["OPERATION ENABLED"] * 2 and drives.axes[1].target != 0
        assert list(faulted.commands)[-4:] == [0x80, 0x06, 0x07, 0x0F]  # transitions 15, 2, 3, 4
        # the error code cleared, and the drive said so: an EMCY "error reset" (0x0000, CiA 301)
        assert faulted.error_code == 0
        assert [(k, e.code) for k, e in p.emcy_log] == [(1, 0x2310), (1, 0x0000)]


def test_close_leaves_no_drive_faulting_and_reopens(drives, channel):
    with plant_on(drives, channel, drive_consumer_ms=300) as p:
        run(p, [0.2, 0.1], 50)
        assert [a.consumer for a in drives.axes] == [(0x7F, 0.3)] * 2  # the master armed them
    time.sleep(0.5)  # the drives run on (their thread) with our heartbeat gone: > the 300 ms consumer time
    assert drives.serving  # the drives' own thread supervises: a consumer left armed would have faulted
    for axis in drives.axes:
        assert axis.emcy_sent == [] and axis.consumer is None
        assert axis.state == "SWITCH ON DISABLED" and axis.nmt == 0x7F  # pre-operational
    with plant_on(drives, channel, drive_consumer_ms=300) as p:  # a second master finds them as left
        s = run(p, [0.2, 0.1], 50)
        assert s[SENS_FAULT] == FAULT_NONE and [a.state for a in drives.axes] == ["OPERATION ENABLED"] * 2
    time.sleep(0.4)
    assert all(a.emcy_sent == [] for a in drives.axes)


def test_a_profile_that_contradicts_the_identity_is_refused(drives, channel):
    p = plant_on(drives, channel, joint2={"profile": "cia402-generic"})
    with pytest.raises(PlantError, match=r"joint2 \(node 2\) is configured as cia402-generic but reports .*"
                                         r"vendor 0x000000FB.*which is maxon-epos4"):
        p.open()
    assert all(not a.commands for a in drives.axes)  # nothing enabled


def test_the_dry_run_writes_nothing(drives, channel):
    setups = plant_on(drives, channel).inspect()
    written = [(w.index, w.sub) for w in setups[0].writes]
    assert (0x6060, 0) in written and (0x1016, 1) in written and (0x1006, 0) not in written
    for axis in drives.axes:  # as powered up: nothing was written
        assert axis.mode == 1 and axis.stored(0x1017, 0) == 0 and axis.consumer is None and not axis.commands
        assert axis.stored(0x1400, 1) == 0x200 + axis.node.id


# ---------------------------------------------------------------- the holding brake, sequenced by the drive


def test_the_drive_sequences_the_holding_brake_with_the_parameters_delays(drives, master, channel):
    """Joint 1 has a brake (release 40 ms, engage 30 ms), joint 2 none: the master configures joint
    1's output 1 as holding brake with those times and leaves joint 2's outputs alone; the drive
    then opens the brake with the torque on, reports operation enabled after the rise time, and
    closes it keeping the torque for the fall time."""
    _, nodes = master
    brake1 = {"brake_release_time": 0.040, "brake_engage_time": 0.030}
    params = with_overrides(DEFAULT_PARAMS, {"joint1": brake1, "joint2": {"brake_torque": 0.0}})
    cfg = default_can_config(params).with_changes(channel=channel, **RELAXED)
    with CanPlant(config=cfg, params=params, drives=drives) as p:
        assert [s.brake for s in p.setups] == ["drive", ""]
        drives.start_thread()
        try:  # read back by the independent master with maxon's dictionary
            node = nodes[0]
            assert (node.sdo[0x3151][1].raw, node.sdo[0x3158][1].raw, node.sdo[0x3158][2].raw) == (24, 40, 30)
            assert nodes[1].sdo[0x3151][1].raw == 16 and nodes[1].sdo[0x3158][1].raw == 10  # the XDD defaults
        finally:
            drives.stop_thread()
        axis = drives.axes[0]
        assert [a.state for a in drives.axes] == ["SWITCHED ON", "OPERATION ENABLED"] and not axis.brake_open
        s = run(p, [0.2, 0.1], 5, brakes="engaged")
        assert s[SENS_BRAKE1] == BRAKE_ENGAGED and s[SENS_BRAKE1 + 1] == BRAKE_RELEASED  # joint 2: no brake
        assert drives.current_setpoint[0] == 0.0 and drives.current_setpoint[1] != 0.0

        def trace(brakes, n):
            rows = []
            for _ in range(n):
                run(p, [0.2, 0.1], 1, s, brakes)
                rows.append((axis.state, axis.brake_open, drives.current_setpoint[0], s[SENS_BRAKE1]))
            return rows

        rows = trace("released", 60)
        assert all(out and amps != 0.0 for _, out, amps, _ in rows)  # output on and torque from the command
        enabled = [state == "OPERATION ENABLED" for state, *_ in rows]
        released = [b == BRAKE_RELEASED for *_, b in rows]
        assert enabled.index(True) == released.index(True) == 40  # 40 SYNCs after the command's SYNC
        assert all(enabled[40:]) and all(released[40:])
        rows = trace("engaged", 50)
        assert not any(out for _, out, _, _ in rows)  # the output goes off at the command
        powered = [amps != 0.0 for _, _, amps, _ in rows]
        engaged = [b == BRAKE_ENGAGED for *_, b in rows]
        assert powered.index(False) == engaged.index(True) == 30  # the torque kept for the 30 ms fall time
        assert not any(powered[30:]) and all(engaged[30:]) and rows[-1][0] == "SWITCHED ON"
        assert p.fault is None and s[SENS_FAULT] == FAULT_NONE
        # a drive fault while released: output off and torque gone at once, reported after the fall time
        trace("released", 45)
        drives.inject_fault(0)
        rows = trace("released", 35)
        assert not any(out or amps for _, out, amps, _ in rows) and p.fault is not None
        assert rows[28][3] == BRAKE_RELEASED and rows[-1][3] == BRAKE_ENGAGED
