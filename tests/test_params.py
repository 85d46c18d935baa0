"""Parameter structure: every value has unit and source, bad values and files are clear errors."""

import math
import subprocess
import sys

import pytest

from model.params import DEFAULT_PARAMS, ParamError, describe_params, load_params, with_overrides
from rt_core.safety import SafetyConfig, SafetyConfigError, pack_limits


def test_every_parameter_has_unit_and_source():
    rows = describe_params()
    assert len(rows) > 40
    for section, name, _value, unit, source in rows:
        assert unit, f"[{section}] {name} has no unit"
        assert source, f"[{section}] {name} has no source"


def test_derived_hall_resolution_and_reflected_inertia():
    j1 = DEFAULT_PARAMS.joint1
    assert j1.halls_per_motor_rev == 48
    assert j1.counts_per_joint_rev == 4800
    assert j1.rad_per_count == pytest.approx(1.309e-3, rel=1e-3)
    assert DEFAULT_PARAMS.timing.substeps == 20


def test_toml_overrides(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('[robot]\nl1 = 0.32\nmounting = "horizontal"\n[joint2]\ngear_efficiency = 0.8\n')
    p = load_params(f)
    assert p.robot.l1 == 0.32 and not p.robot.vertical and p.joint2.gear_efficiency == 0.8
    assert p.joint1 == DEFAULT_PARAMS.joint1


@pytest.mark.parametrize("text, match", [
    ("[robot]\nl1 = -0.3\n", r"\[robot\] l1 = -0.3: must be > 0"),
    ("[robot]\nl1 = nan\n", "must be finite"),
    ("[robot]\nmounting = 'ceiling'\n", "vertical"),
    ("[robot]\nlength = 1\n", "unknown key"),
    ("[motor]\nkt = 1\n", "unknown section"),
    ("[robot\n", "not valid TOML"),
    ("[joint1]\ngear_efficiency = 1.5\n", "<= 1"),
    ("[joint1]\nkt = 'strong'\n", "must be a number"),
    ("[timing]\nrt_dt = 0.00107\n", "whole number"),
])
def test_bad_parameter_files_are_clear_errors(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ParamError, match=match):
        load_params(f)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ParamError, match="cannot read"):
        load_params(tmp_path / "nope.toml")


def test_itbot_params_cli_rejects_bad_file_with_exit_2(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[robot]\nm1 = inf\n")
    r = subprocess.run([sys.executable, "-m", "itbot", "params", "--config", str(f)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stdout == "" and "m1" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_slender_rod_inertia_is_derived_unless_set():
    r = DEFAULT_PARAMS.robot
    assert math.isnan(r.I1) and r.inertia1 == pytest.approx(r.m1 * r.l1**2 / 12)


def test_parameters_doc_is_current():
    from pathlib import Path

    from itbot.commands.params import markdown, settings_rows

    doc = (Path(__file__).parent.parent / "docs" / "PARAMETERS.md").read_text()
    assert markdown(describe_params()) in doc
    assert markdown(settings_rows()) in doc


ITEM_7 = [  # issue 14: each was accepted silently, and enable succeeded
    ("[robot]\nq1_min = -100.0\nq1_max = 100.0\n", "q1_min = -100.0: beyond the mechanical range",
     "q1_mech_min"),
    ("[robot]\ndq1_max = 1e6\n", "dq1_max = 1000000.0: above the drive's no-load speed 6.504 rad/s",
     "bus_voltage"),
    ("[joint1]\ncurrent_limit_peak = 1e9\n", "current_limit_peak = 1000000000.0: above the amplifier's peak "
     "current 12 A", "ZB12A8"),
    ("[timing]\nrt_dt = 10.0\n", "rt_dt = 10.0: above 0.01 s", "stability"),
    ("[robot]\ng = 1e6\n", "g = 1000000.0: outside 9.77..9.84 m/s^2", "WGS 84"),
]


@pytest.mark.parametrize("command", ["params", "sim", "rt"])
@pytest.mark.parametrize("text, bound, source", ITEM_7)
def test_values_outside_the_machines_bounds_are_refused_with_the_bound_and_its_source(tmp_path, command,
                                                                                    text, bound, source):
    """`itbot params`, `itbot sim` and `itbot rt` refuse each with exit status 2 and one line naming
    the bound and where it comes from, before anything runs."""
    f = tmp_path / "bad.toml"
    f.write_text(text)
    args = {"params": [], "sim": ["--scenario", "simple-task", "--duration", "0.1"],
            "rt": ["--duration", "0.1"]}[command]
    r = subprocess.run([sys.executable, "-m", "itbot", command, *args, "--config", str(f)],
                       capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert bound in lines[0] and source in lines[0], lines[0]


@pytest.mark.parametrize("overrides", [
    {"robot": {"q1_min": math.radians(-90.0)}}, {"robot": {"q2_max": math.radians(185.0)}},
    {"robot": {"dq1_max": 24.0 / (100 * 0.0369)}}, {"robot": {"dq2_max": 24.0 / (100 * 0.051)}},
    {"joint2": {"current_limit_peak": 12.0, "current_limit_cont": 6.0}},
    {"timing": {"rt_dt": 10e-3}}, {"robot": {"g": 9.77}}, {"robot": {"g": 9.84}},
    {"amplifier": {"bus_voltage": 80.0}},
])
def test_values_at_the_bounds_are_accepted(overrides):
    p = with_overrides(DEFAULT_PARAMS, overrides)
    assert p != DEFAULT_PARAMS


@pytest.mark.parametrize("overrides, match", [
    ({"robot": {"q1_min": math.radians(-90.01)}}, "q1_min"),
    ({"robot": {"q2_max": math.radians(185.01)}}, "q2_max"),
    ({"robot": {"q2_mech_max": 7.0, "q2_max": 6.9}}, "q2_mech_max = 7.0: beyond one turn"),
    ({"robot": {"dq2_max": 4.71}}, "dq2_max = 4.71: above the drive's no-load speed 4.706"),
    ({"joint2": {"current_limit_cont": 6.01, "current_limit_peak": 12.0}}, "continuous current 6 A"),
    ({"amplifier": {"bus_voltage": 19.9}}, "supply range 20..80 V"), ({"robot": {"g": 9.769}}, "g = 9.769"),
])
def test_values_just_outside_the_bounds_are_refused(overrides, match):
    with pytest.raises(ParamError, match=match):
        with_overrides(DEFAULT_PARAMS, overrides)


def test_a_soft_limit_beyond_the_mechanical_range_is_refused():
    pack_limits(SafetyConfig(position_margin=math.radians(5.0) - 1e-9), DEFAULT_PARAMS)
    with pytest.raises(SafetyConfigError, match=r"joint 1's soft limits .* beyond its mechanical range"):
        pack_limits(SafetyConfig(position_margin=math.radians(5.0) + 1e-6), DEFAULT_PARAMS)
