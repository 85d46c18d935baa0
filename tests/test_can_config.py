"""CAN configuration: validation, TOML loading, unit conversions and the bus budget (no bus needed)."""

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from drivers import available_plants, open_plant
from drivers.can import cia402
from drivers.can.config import (
    MAX_BUS_LOAD,
    CanConfigError,
    JointConfig,
    bus_budget,
    can_config_from_dict,
    default_can_config,
    frame_bits,
    load_can_config,
)
from model.params import DEFAULT_PARAMS
from rt_core.plant import PlantError

# ---------------------------------------------------------------- budget


@pytest.mark.parametrize("n, nominal, worst",
                         [(0, 47, 55), (1, 55, 65), (4, 79, 95), (5, 87, 105), (8, 111, 135)])
def test_frame_bits(n, nominal, worst):
    # 47 + 8n bits without stuffing; SOF..CRC = 34 + 8n bits can carry floor((33 + 8n) / 4) stuff bits.
    assert frame_bits(n) == (nominal, worst)


def test_frame_bits_refuses_more_than_8_bytes():
    with pytest.raises(ValueError, match="0..8"):
        frame_bits(9)


def test_design_numbers_for_8_byte_pdos():
    # docs/CAN.md bus budget: SYNC + 2 RPDO + 2 TPDO with 8-byte PDOs = 491-595 bits = 49-60 % at 1 Mbit/s.
    b = bus_budget([("SYNC", 0)] + [("RPDO", 8)] * 2 + [("TPDO", 8)] * 2, 1_000_000, 1e-3)
    assert b.cycle_bits == (491, 595)
    assert b.load == pytest.approx((0.491, 0.595))
    assert bus_budget(b.frames, 500_000, 1e-3).load[1] > 1.0  # does not fit at 500 kbit/s


def test_default_budget():
    b = default_can_config().bus_budget()
    assert [name for name, _ in b.frames] == ["RPDO1", "RPDO2", "SYNC", "TPDO1", "TPDO2"]
    assert b.cycle_bits == (427, 515)  # 4-byte RPDOs, 8-byte TPDOs
    # heartbeats: master + 2 drives at 50 ms, 65 bits worst each, averaged per 1 ms cycle
    assert b.heartbeat_bits == pytest.approx(3 * 65 / 50)
    assert b.load[1] == pytest.approx((515 + 3.9) / 1000)
    assert b.wire_time_s == pytest.approx(515e-6)


def test_two_joints_at_1khz_do_not_fit_at_500_kbit():
    with pytest.raises(CanConfigError) as err:
        default_can_config().with_changes(bitrate=500_000)
    msg = str(err.value)
    for number in ("427 bits", "515 bits", "500000 bit/s", "103.8 %", "80 %", "bitrate = 800000",
                   "period_s = 0.002"):
        assert number in msg
    assert MAX_BUS_LOAD == 0.8


def test_refusal_through_open_plant_names_the_numbers():
    with pytest.raises(PlantError, match=r"103\.8 % worst case"):
        open_plant("can", bitrate=500_000)


def test_velocity_tpdo_budget_and_limit():
    c = default_can_config().with_changes(velocity_tpdo=True)
    assert c.bus_budget().cycle_bits == (427 + 2 * 87, 515 + 2 * 105)
    with pytest.raises(CanConfigError, match="velocity_tpdo = false"):
        c.with_changes(bitrate=800_000)


def test_exchange_budget_must_cover_the_wire_time():
    with pytest.raises(CanConfigError, match=r"0\.515 ms the frames of one exchange"):
        default_can_config().with_changes(exchange_budget_s=0.4e-3)
    with pytest.raises(CanConfigError, match="0.9 x period_s"):
        default_can_config().with_changes(exchange_budget_s=0.95e-3)
    assert default_can_config().with_changes(period_s=0.002).exchange_budget_s == pytest.approx(1.6e-3)


# ---------------------------------------------------------------- validation and files


def test_defaults_come_from_the_parameters():
    c = default_can_config()
    j1, j2 = c.joints
    assert (j1.node_id, j2.node_id) == (1, 2)
    assert (j1.rpdo_cob_id, j1.tpdo_cob_id, j2.rpdo_cob_id, j2.tpdo_cob_id) == (0x201, 0x181, 0x202, 0x182)
    # kt x nominal current (mN m); each profile rounds it to its unit of 0x6076 (mN m generic, µN m EPOS4)
    assert j1.rated_torque_mnm == pytest.approx(0.0369 * 3.21 * 1000) == pytest.approx(118.449)
    assert j2.rated_torque_mnm == pytest.approx(0.051 * 1.01 * 1000) == pytest.approx(51.51)
    assert j1.increments_per_turn == 48 and j1.gear_ratio == 100.0 and j1.gear_efficiency == 0.7
    assert c.period_s == DEFAULT_PARAMS.timing.rt_dt
    assert c.recovery_cycles == 200 and c.with_changes(period_s=0.002).recovery_cycles == 100  # 0.2 s
    assert c.with_changes(recovery_timeout_s=0.1005).recovery_cycles == 101  # rounded up


@pytest.mark.parametrize("changes, match", [
    ({"interface": "carrier-pigeon"}, "valid: .*socketcan.*virtual"),
    ({"bitrate": 1_000_001}, "must be one of 10000"),
    ({"period_s": 0.0005}, r"period_s = 0.0005: must be in \[0.001"),
    ({"period_s": 0.0012345}, "0x60C2"),
    ({"tpdo_missing_limit": 0}, "tpdo_missing_limit"),
    ({"master_node_id": 2}, "a drive uses this node id"),
    ({"sync_cob_id": 0x181}, "0x181 of .*joint1.* TPDO|already used"),
    ({"heartbeat_timeout_ms": 40}, "must exceed drive_heartbeat_ms = 50"),
    ({"drive_consumer_ms": 50}, "must exceed master_heartbeat_ms"),
    ({"master_heartbeat_ms": 0}, "needs master_heartbeat_ms > 0"),
    ({"velocity_tpdo": 1}, "true or false"),
    ({"recovery_timeout_s": 0.005}, "is 5 cycles of period_s = 0.001; .* needs at least 10"),
    ({"recovery_timeout_s": 0.05}, "must be at least twice drive_heartbeat_ms = 50"),
    ({"recovery_timeout_s": 0}, r"recovery_timeout_s = 0: must be in \[0.001, 60\]"),
    ({"naps": 3}, "valid keys: interface, channel"),
])
def test_bad_top_level_values(changes, match):
    with pytest.raises(CanConfigError, match=match):
        default_can_config().with_changes(**changes)


@pytest.mark.parametrize("table, match", [
    ({"joint2": {"node_id": 1}}, "each drive needs its own node id"),
    ({"joint1": {"node_id": 128}}, r"node_id = 128: must be in \[1, 127\]"),
    ({"joint1": {"direction": 0}}, r"direction = 0: must be \+1 or -1"),
    ({"joint1": {"rpdo_cob_id": 0x601}}, "CiA 301 reserves 0x601-0x67F"),
    ({"joint2": {"tpdo_cob_id": 0x181}}, "already used by \\[joint1\\] tpdo_cob_id"),
    ({"joint1": {"rated_torque_mnm": 0}}, r"rated_torque_mnm = 0: must be in \[0.001"),
    ({"joint1": {"rated_torque_mnm": "118"}}, "rated_torque_mnm = '118': must be a number"),
    ({"joint1": {"profile": "epos5"}}, "profile = 'epos5': unknown drive profile; valid: maxon-epos4"),
    ({"joint2": {"dictionary": "/nonexistent/EPOS4.xdd"}}, "dictionary = '/nonexistent/EPOS4.xdd': no such"),
    ({"joint1": {"gear_efficiency": 1.5}}, "gear_efficiency"),
    ({"joint1": {"gear": 100}}, "unknown key 'gear' in \\[joint1\\]; valid keys: node_id"),
    ({"joint3": {}}, "valid keys: .*joint1, joint2"),
    ({"joint1": 5}, "must be a table"),
])
def test_bad_joint_values(table, match):
    with pytest.raises(CanConfigError, match=match):
        can_config_from_dict(table)


def test_derived_values_follow_their_sources():
    c = can_config_from_dict({"joint1": {"node_id": 5, "increments_per_turn": 4096}})
    j = c.joints[0]
    assert (j.rpdo_cob_id, j.tpdo_cob_id, j.tpdo2_cob_id) == (0x205, 0x185, 0x285)
    assert j.offset_rad == pytest.approx(0.5 * 2 * math.pi / (4096 * 100))
    assert can_config_from_dict({"joint1": {"offset_rad": 0.1}}).joints[0].offset_rad == 0.1


def test_toml_file(tmp_path):
    f = tmp_path / "can.toml"
    f.write_text('interface = "socketcan"\nchannel = "can0"\nperiod_s = 0.002\n'
                 "[joint1]\nnode_id = 3\ndirection = -1\nmax_torque_nm = 2.0\n[joint2]\nnode_id = 4\n")
    c = load_can_config(f)
    assert (c.interface, c.channel, c.period_s, c.exchange_budget_s) == ("socketcan", "can0", 0.002, 0.0016)
    assert c.joints[0].node_id == 3 and c.joints[0].direction == -1 and c.joints[1].tpdo_cob_id == 0x184
    f.write_text("bitrate = 500000\n")
    with pytest.raises(CanConfigError, match=f"{f.name}: CAN bus budget exceeded"):
        load_can_config(f)
    f.write_text("bitrate = \n")
    with pytest.raises(CanConfigError, match="not valid TOML"):
        load_can_config(f)
    with pytest.raises(CanConfigError, match="cannot read"):
        load_can_config(tmp_path / "missing.toml")


# ---------------------------------------------------------------- units


def test_units_known_numbers():
    # the generic profile's drive reports 0x6076 in whole mN m: the plant scales with what it reports
    j1, j2 = (replace(j, rated_torque_mnm=round(j.rated_torque_mnm)) for j in default_can_config().joints)
    # 1 per-mille of 118 mN m through 100:1 at 70 %: 8.26 mN m at joint 1
    assert j1.nm_per_permille == pytest.approx(100 * 0.7 * 0.118e-3)
    assert j1.torque_to_permille(1.0) == round(1.0 / (100 * 0.7 * 0.118e-3)) == 121
    assert j2.torque_to_permille(-0.5) == round(-0.5 / (100 * 0.7 * 0.052e-3)) == -137
    # 48 increments per motor turn x 100 = 4800 per joint turn; reading n is the middle of [n, n + 1)
    assert j1.increments_to_rad(4800) == pytest.approx(2 * math.pi + math.pi / 4800)
    assert j1.rad_per_increment == pytest.approx(DEFAULT_PARAMS.joint1.rad_per_count)
    assert j1.rad_s_per_rpm == pytest.approx(2 * math.pi / 60 / 100)


@pytest.mark.parametrize("direction", [1, -1])
def test_units_round_trip(direction):
    j = JointConfig(direction=direction, rated_torque_mnm=52, offset_rad=0.25).check("joint1")
    for permille in (-32767, -1000, -1, 0, 1, 137, 32767):
        assert j.torque_to_permille(j.permille_to_torque(permille)) == permille
    for n in (-2**31, -4801, -1, 0, 1, 4800, 2**31 - 1):
        assert j.rad_to_increments(j.increments_to_rad(n)) == n
    assert math.copysign(1, j.permille_to_torque(10)) == direction
    assert j.increments_to_rad(0) == 0.25


def test_torque_limit_clamps():
    j = JointConfig(max_torque_nm=2.0, rated_torque_mnm=118).check("joint1")
    assert j.max_permille == int(2.0 / j.nm_per_permille) == 242
    assert j.torque_to_permille(100.0) == 242 and j.torque_to_permille(-100.0) == -242
    assert JointConfig().check("joint1").torque_to_permille(1e9) == 32767


def test_interpolation_period_form():
    assert cia402.interpolation_period(1e-3) == (1, -3)
    assert cia402.interpolation_period(2e-3) == (2, -3)
    assert cia402.interpolation_period(0.5e-3) == (5, -4)
    with pytest.raises(ValueError):
        cia402.interpolation_period(1 / 3 * 1e-3)


# ---------------------------------------------------------------- plant options


def test_can_is_registered_with_clear_option_errors(tmp_path):
    assert "can" in available_plants()
    with pytest.raises(PlantError) as err:
        open_plant("can", iface="socketcan")
    for name in ("interface", "channel", "bitrate", "virtual_drive", "config", "params", "q0"):
        assert name in str(err.value)
    with pytest.raises(PlantError, match="option virtual_drive='yes': expected true, false or an emulated "
                                         "device.*; default false"):
        open_plant("can", virtual_drive="yes")
    with pytest.raises(PlantError, match="option config=.*no such file"):
        open_plant("can", config=str(tmp_path / "nope.toml"))
    f = tmp_path / "can.toml"
    f.write_text("period_s = 0.002\n")
    with pytest.raises(PlantError, match="period_s = 0.002 differs from the RT period"):
        open_plant("can", config=str(f))


def test_can_plant_does_not_load_numba_or_the_emulation():
    code = ("import sys; from drivers import open_plant; p = open_plant('can'); "
            "assert 'numba' not in sys.modules and 'fpga_sim' not in sys.modules, sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60, cwd=Path(__file__).parents[1])
