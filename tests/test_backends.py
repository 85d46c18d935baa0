"""The backend registry: each plant backend describes its options and faults itself, and what it says
is what it does. Options: every declared option is a constructor parameter, its default passes its
own check, its bounds are enforced at the bound and just beyond it. Faults: every declared fault is
accepted by the backend's inject_fault and changes the samples it claims to; an undeclared one is
refused. The CLI (`itbot rt --list-backends`, the backend flags) is built from the same declarations.
The daemon's refusals are in tests/test_faults.py (virtual and can plants)."""

import inspect
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers import CHECKED_TYPES, PLANTS, Option, check_options, open_plant, plant_class
from model.actuation import hall_angle_k
from model.params import DEFAULT_PARAMS
from rt_core.plant import SENS_COUNT1, SENS_FRESH, SENS_Q1, Fault, PlantError, new_sensors

ROOT = Path(__file__).resolve().parents[1]
KINDS = tuple(PLANTS)


def itbot_rt(*args):
    return subprocess.run([sys.executable, "-m", "itbot", "rt", *args], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)


@pytest.mark.parametrize("kind", KINDS)
def test_declarations_match_the_constructor(kind):
    """A declared option the class cannot take, or a parameter nobody can set, is a lie in the
    listing; every default must pass its own check."""
    cls = plant_class(kind)
    assert cls.summary and cls.kind == kind
    params = inspect.signature(cls.__init__).parameters
    for name, option in cls.OPTIONS.items():
        assert isinstance(option, Option) and option.help and option.type
        assert name in params, f"{kind}: option {name} is not a constructor parameter"
        clean_default = option.validate(option.default)  # the default passes its own check
        assert params[name].default == clean_default, f"{kind}: {name} defaults differ"
        if option.choices and option.check is None:
            assert option.type == "choice"
    for name, fault in cls.FAULTS.items():
        assert isinstance(fault, Fault) and fault.help and name == name.lower()


def _bounded_options():
    for kind in KINDS:
        for name, o in plant_class(kind).OPTIONS.items():
            if o.bounds is not None and o.check is None and o.type in CHECKED_TYPES:
                yield kind, name, o


@pytest.mark.parametrize("kind,name,option", list(_bounded_options()),
                         ids=[f"{k}-{n}" for k, n, _ in _bounded_options()])
def test_declared_bounds_are_enforced(kind, name, option):
    """At the bound: accepted; just beyond it (or NaN): PlantError naming the option, the listing of
    the valid ones in the message."""
    lo, hi = option.bounds
    pair = option.type == "joint pair"
    for edge, beyond in ((lo, lo - max(1.0, abs(lo)) * 1e-6), (hi, hi + max(1.0, abs(hi)) * 1e-6)):
        if option.type == "integer":
            beyond = int(edge) + (1 if edge == hi else -1)
            edge = int(edge)
        ok = (edge, 0.0) if pair else edge
        bad = (0.0, beyond) if pair else beyond
        assert check_options(kind, {name: ok})[name] == (tuple(ok) if pair else ok)
        with pytest.raises(PlantError, match=f"option {name}=.*\\({name}: .*; default"):
            check_options(kind, {name: bad})
    if option.type != "integer":
        with pytest.raises(PlantError, match=f"option {name}="):
            check_options(kind, {name: (math.nan, 0.0) if pair else math.nan})


def test_unknown_options_and_choices_are_refused_with_the_valid_ones():
    with pytest.raises(PlantError, match="unknown option 'budget' for plant 'fpga'; valid options: endpoint, "
                                         "budget_s, "):
        check_options("fpga", {"budget": 1e-3})
    with pytest.raises(PlantError, match="option bitrate=12345: expected one of 10000, .*1000000"):
        check_options("can", {"bitrate": 12345})
    with pytest.raises(PlantError, match="option seed=True"):
        check_options("virtual", {"seed": True})
    assert check_options("can", {"bitrate": 500_000})["bitrate"] == 500_000


@pytest.mark.parametrize("fault", list(plant_class("virtual").FAULTS))
def test_every_declared_virtual_fault_is_injectable_and_does_something(fault):
    """Each fault the virtual plant declares is accepted by its inject_fault and (except none, which
    clears, and hand_force, which pushes the arm) changes the very next sample."""
    spec = plant_class("virtual").FAULTS[fault]
    args = {"counts": 50 if "counts" in spec.uses else 0,
            "force": (5.0, 0.0) if "force" in spec.uses else None}
    with open_plant("virtual", q0=(0.3, 0.5)) as p:
        clean, broken = new_sensors(), new_sensors()
        p.exchange(np.zeros(3), clean)
        p.inject_fault(fault, None, args["counts"], None, args["force"])
        p.exchange(np.zeros(3), broken)
        if fault == "none":
            assert broken[SENS_FRESH] == 1.0 and broken[SENS_Q1] == clean[SENS_Q1]
        elif fault == "hand_force":
            np.testing.assert_array_equal(p.emulation.hand_force, [5.0, 0.0])
        else:
            assert not np.array_equal(broken, clean, equal_nan=True), fault
    with pytest.raises(PlantError, match="bus_off"):
        with open_plant("virtual") as p:
            p.inject_fault("bus_off")


def test_can_plants_accept_their_faults_only_with_their_simulated_devices():
    for kind in ("can", "can-zb12"):
        assert open_plant(kind).injectable_faults() == {}  # a real bus: nothing to break on purpose
        assert open_plant(kind, virtual_drive=True).injectable_faults() == plant_class(kind).FAULTS


def test_hall_angle_is_the_middle_of_the_count_the_fpga_reports():
    """One conversion for every plant that reads hall counts: whatever the angle and the wiring
    direction, the angle read back from floor(q / rad_per_count) is within half a count of q."""
    rng = np.random.default_rng(7)
    for direction in (1.0, -1.0):
        rpc = direction * DEFAULT_PARAMS.joint1.rad_per_count
        for q in rng.uniform(-3.0, 3.0, 2000):
            count = math.floor(q / rpc)
            assert abs(hall_angle_k(float(count), rpc) - q) <= 0.5 * abs(rpc) * (1 + 1e-9)


def test_virtual_plant_reads_its_counts_through_the_shared_conversion():
    with open_plant("virtual", q0=(0.31, -0.42)) as p:
        s = new_sensors()
        p.exchange(np.zeros(3), s)
        for k in (0, 1):
            assert s[SENS_Q1 + k] == hall_angle_k(s[SENS_COUNT1 + k], p.emulation.rad_per_count[k])


def test_list_backends_shows_every_declaration():
    """`itbot rt --list-backends` is generated from the declarations: every backend, option (with
    its flag) and fault appears, and the daemon's own stall."""
    r = itbot_rt("--list-backends")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for kind in KINDS:
        cls = plant_class(kind)
        block = out[out.index(f"{kind}: {cls.summary}"):]
        for name, o in cls.OPTIONS.items():
            assert f"  {name}  {o.describe()}" in block
            if o.flag:
                assert f"(flag {o.flag})" in block
        for name in cls.FAULTS:
            assert f"\n  {name}" in block
    assert "stall (stall_us, cycles?)" in out
    one = itbot_rt("--list-backends", "--plant", "fpga")
    assert one.returncode == 0 and "fpga: " in one.stdout and "virtual: " not in one.stdout


def test_rt_help_shows_the_backend_flags_from_their_declarations():
    r = itbot_rt("--help")
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    for flag in ("--can-interface", "--can-channel", "--can-config", "--virtual-drive"):
        assert flag in text
    assert "can and can-zb12 plant option interface" in text


@pytest.mark.parametrize("args,text", [
    (("--plant", "fpga", "--plant-opt", "budget_s=5"), "plant 'fpga' option budget_s=5: expected a finite "
                                                       "number in [0.0, 1.0]"),
    (("--plant", "fpga", "--plant-opt", "spawn=true", "--plant-opt", "open_timeout_s=0"),
     "option open_timeout_s=0"),
    (("--plant-opt", "seed=-1"), "option seed=-1: expected an integer in [0, 4294967295]"),
    (("--plant-opt", "dq0=[0, 11]"), "option dq0=[0, 11]"),
    (("--plant-opt", "turbo=true"), "unknown option 'turbo' for plant 'virtual'"),
    (("--plant", "can", "--plant-opt", "bitrate=12345"), "option bitrate=12345"),
    (("--plant", "can-zb12", "--virtual-drive", "maxon-epos4"), "option virtual_drive='maxon-epos4'"),
    (("--virtual-drive",), "--virtual-drive applies only to the can and can-zb12 plants"),
    (("--list-backends", "--plant", "ethercat"), "unknown plant kind 'ethercat'"),
])
def test_bad_backend_options_exit_2_with_one_line_before_anything_starts(args, text):
    """Nothing is spawned (fpga spawn=true is checked before its process starts) and nothing bound:
    the default endpoints stay free for the next test."""
    r = itbot_rt("--command-endpoint", "ipc:///nonexistent/dir/c", *args)
    assert r.returncode == 2 and text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stdout == ""
