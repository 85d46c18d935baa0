"""wire.layout: flat layouts declared once, offsets derived, and the index constants the kernels
read agree with the declarations (no hand-numbered slot left, no slot outside its layout)."""

import ast
import dataclasses
import importlib
import inspect
import math
from dataclasses import replace

import numpy as np
import pytest

from model.params import DEFAULT_PARAMS
from wire.layout import Field, Layout

# (module, layout attribute, prefix of the int constants that index it, its size constant, constants
# of that prefix that index a nested layout instead: the filter's part of the controller's vectors)
DECLARED = [
    ("model.arm", "ARM_MODEL", "P_", "P_SIZE", ()),
    ("model.actuation", "ACTUATION_CONSTANTS", "A_", "A_SIZE", ()),
    ("model.interaction", "INTERACTION", "I_", "I_SIZE", ()),
    ("model.interaction", "BURST", "BURST_", "BURST_ROW", ()),
    ("rt_core.state", "DAEMON_STATE", "D_", "D_SIZE", ()),
    ("rt_core.safety", "LIMITS", "L_", "L_SIZE", ()),
    ("rt_core.plant", "SENSORS", "SENS_", "SENS_SIZE", ()),
    ("rt_core.plant", "ACTUATION", "ACT_", "ACT_SIZE", ()),
    ("rt_core.trajectory", "REFERENCE", "REF_", "REF_SIZE", ()),
    ("rt_core.dfk", "DFK_CONSTANTS", "K_", "K_DFK_SIZE", ()),
    ("rt_core.dfk", "DFK_STATE", "S_", "S_DFK_SIZE", ()),
    ("rt_core.control", "CONSTANTS", "K_", "K_SIZE", ("K_AD", "K_BD", "K_Q", "K_R")),
    ("rt_core.control", "STATE", "S_", "S_SIZE", ("S_X", "S_P")),
    ("rt_core.control", "OUTPUTS", "O_", "O_SIZE", ()),
    ("rt_core.control", "MEASUREMENT_RECORD", "Z_", "Z_SIZE", ()),
    ("rt_core.effort", "EFFORT_CONSTANTS", "E_", "E_SIZE", ()),
    ("rt_core.effort", "EFFORT_STATE", "W_", "W_SIZE", ()),
    ("rt_core.effort", "EFFORT_OUT", "EF_", "EF_SIZE", ()),
    ("rt_core.therapy", "THERAPY_CONSTANTS", "TH_", "TH_SIZE", ()),
    ("rt_core.therapy", "THERAPY_STATE", "TW_", "TW_SIZE", ()),
    ("fpga_sim.drive", "DRIVE", "DRV_", "DRV_SIZE", ()),
    ("fpga_sim.drive", "FPGA_STATE", "X_", "X_SIZE", ()),
    ("fpga_sim.drive", "MEASUREMENT", "M_", "M_SIZE", ()),
    ("drivers.virtual", "FAULT_REGISTERS", "V_", "V_SIZE", ()),
    ("itbot.sim", "LOG_COLUMNS", "LOG_", "LOG_SIZE", ()),
    ("wire.state", "STATE_LAYOUT", "", "", ()),
]


def test_offsets_are_derived_contiguous_and_names_unique():
    lay = Layout("example", (Field("a", 1, "s", ""), Field("q", 2, "rad", ""), Field("b", 3, "-", "")))
    assert [lay.offset(n) for n in ("a", "q", "b")] == [0, 1, 3] and lay.size == 6
    assert lay.slice("q") == slice(1, 3) and lay.slot_names() == ("a", "q1", "q2", "b1", "b2", "b3")
    with pytest.raises(ValueError, match="unique"):
        Layout("dup", (Field("a", 1, "-", ""), Field("a", 2, "-", "")))
    with pytest.raises(ValueError, match="width"):
        Layout("empty", (Field("a", 0, "-", ""),))
    with pytest.raises(KeyError, match="example has no field 'nope'"):
        lay.offset("nope")


def test_a_view_reads_live_by_name_and_never_writes():
    lay = Layout("example", (Field("mode", 1, "-", ""), Field("q", 2, "rad", "")))
    x = np.array([2.0, 0.1, -0.2])
    v = lay.view(x)
    assert v.mode == 2.0 and list(v.q) == [0.1, -0.2]
    x[0] = 4.0
    assert v.mode == 4.0  # live, not a copy
    with pytest.raises(ValueError):
        v.q[0] = 1.0  # the array part is read-only
    with pytest.raises(AttributeError, match="read-only"):
        v.mode = 1.0
    with pytest.raises(AttributeError, match="no field"):
        _ = v.speed
    assert x[1] == 0.1 and v.as_dict()["mode"] == 4.0
    with pytest.raises(ValueError, match="needs 3"):
        lay.view(np.zeros(2))


@pytest.mark.parametrize("module, name, prefix, size, nested", DECLARED,
                         ids=[f"{d[0]}.{d[1]}" for d in DECLARED])
def test_every_index_constant_is_a_slot_of_its_declared_layout(module, name, prefix, size, nested):
    """Each PREFIX_* int of the module is a field's offset (or, for a joint pair, offset + 1), and
    PREFIX_SIZE is the layout's size: nothing is numbered by hand beside the declaration."""
    mod = importlib.import_module(module)
    lay: Layout = getattr(mod, name)
    assert all(f.unit and f.width >= 1 for f in lay)
    starts = {lay.offset(f.name): f for f in lay}
    if not prefix:
        return
    consts = {k: v for k, v in vars(mod).items()
              if k.startswith(prefix) and type(v) is int and k not in nested}
    assert consts.pop(size) == lay.size
    consts = {k: v for k, v in consts.items() if not k.endswith("SIZE")}  # a nested layout's size
    assert consts
    for k, v in consts.items():
        field = starts.get(v) or starts.get(v - 1)
        assert field is not None, f"{k} = {v} is not the start of a field of {lay.title}"
        if v not in starts:  # a joint-2 slot: the joint-1 name + 1 of a pair
            assert field.width == 2 and k.endswith("2"), k


@pytest.mark.parametrize("module, prefix", sorted({(d[0], d[2]) for d in DECLARED if d[2]}))
def test_no_index_constant_is_numbered_by_hand(module, prefix):
    """In the source, each PREFIX_* assignment is derived (an offset, a size, joint 1 + 1), never a
    number: a hand-numbered slot would pass the check above until the next field moved it."""
    mod = importlib.import_module(module)
    tree = ast.parse(inspect.getsource(mod))
    literal = [t.id for node in tree.body if isinstance(node, ast.Assign)
               and isinstance(node.value, ast.Constant)
               for t in node.targets if isinstance(t, ast.Name) and t.id.startswith(prefix)]
    assert literal == []


def _unit(obj: object, name: str) -> str:
    return next(f.metadata["unit"] for f in dataclasses.fields(obj) if f.name == name)


def test_the_arm_model_reads_back_by_name_in_the_parameters_units():
    from model.arm import ARM_MODEL, pack_model

    r = replace(DEFAULT_PARAMS.robot, l1=0.31, l2=0.27, mounting="horizontal")
    j2 = replace(DEFAULT_PARAMS.joint2, rotor_inertia=2.5e-5)
    p = replace(DEFAULT_PARAMS, robot=r, joint2=j2)
    P = pack_model(p, include_rotor=True)
    v = ARM_MODEL.view(P)
    assert P.shape == (ARM_MODEL.size,)
    assert tuple(v.l) == (0.31, 0.27) and ARM_MODEL.field("l").unit == _unit(r, "l1") == "m"
    assert tuple(v.jr) == (p.joint1.reflected_inertia, 100.0**2 * 2.5e-5)
    assert ARM_MODEL.field("jr").unit == _unit(j2, "rotor_inertia") == "kg*m^2"
    assert tuple(v.g) == (0.0, 0.0)  # mounted horizontally: no gravity torque
    assert tuple(ARM_MODEL.view(pack_model(p, include_rotor=False)).jr) == (0.0, 0.0)


def test_the_actuation_constants_read_back_by_name():
    from model.actuation import ACTUATION_CONSTANTS, pack_actuation

    j2 = replace(DEFAULT_PARAMS.joint2, direction=-1, current_limit_peak=9.0)
    p = replace(DEFAULT_PARAMS, joint2=j2)
    A = pack_actuation(p)
    v = ACTUATION_CONSTANTS.view(A)
    assert A.shape == (ACTUATION_CONSTANTS.size,)
    assert tuple(v.dir) == (1.0, -1.0) and tuple(v.imax) == (p.joint1.current_limit_peak, 9.0)
    assert ACTUATION_CONSTANTS.field("imax").unit == _unit(j2, "current_limit_peak") == "A"
    assert tuple(v.tpa) == (p.joint1.torque_per_amp, j2.kt * j2.gear_ratio * j2.gear_efficiency)
    assert ACTUATION_CONSTANTS.field("tpa").unit == _unit(j2, "kt")  # N and the efficiency are "-"
    np.testing.assert_array_equal(v.taumax, v.imax * v.tpa)


# Fields of the packed patient model that are a configuration value as it is (layout name: config name).
INTERACTION_AS_CONFIGURED = {
    "k": "stiffness", "b": "damping", "rest_x": "rest_x", "rest_y": "rest_y", "tone_depth": "tone_depth",
    "capture": "capture_radius", "tremor_amp": "tremor_amplitude", "f_max": "force_limit",
    "horizon": "horizon", "target_x": "target_x", "target_y": "target_y", "capability": "capability",
    "cue_move": "cue_move_time", "cue_dwell": "cue_dwell", "cue_start": "cue_start", "cue_k": "cue_stiffness",
    "cue_b": "cue_damping", "vol_max": "voluntary_force_max", "fatigue_floor": "fatigue_floor",
    "fatigue_n": "fatigue_repetitions", "spas_b": "spasticity_damping", "spas_speed": "spasticity_speed",
}


def test_the_patient_model_reads_back_by_name_in_the_configurations_units():
    from model.interaction import (
        BURST,
        BURST_ROW,
        INTERACTION,
        burst_schedule,
        interaction_preset,
        pack_interaction,
    )

    c = interaction_preset("repetitive-task", capability=0.5, cue_dwell=0.7, spasticity_damping=20.0,
                           tremor_frequency=6.0, tremor_angle=0.3)
    packed = pack_interaction(c)
    v = INTERACTION.view(packed)
    assert packed.shape == (INTERACTION.size,)
    for name, key in INTERACTION_AS_CONFIGURED.items():
        assert getattr(v, name) == getattr(c, key), name
        assert INTERACTION.field(name).unit == _unit(c, key), name
    assert v.tone_omega == pytest.approx(2.0 * math.pi / c.tone_period)
    assert v.tremor_omega == pytest.approx(2.0 * math.pi * 6.0)
    assert (v.tremor_ux, v.tremor_uy) == pytest.approx((math.cos(0.3), math.sin(0.3)))
    schedule = burst_schedule(c)
    n = int(v.n_bursts)
    assert n == len(schedule) > 3
    rows = np.asarray(v.bursts).reshape(-1, BURST_ROW)
    np.testing.assert_array_equal(rows[:n], schedule)
    assert not rows[n:].any()
    first = BURST.view(rows[0])
    assert first.start < first.start + first.duration <= c.horizon
    assert c.burst_force_min <= first.force <= c.burst_force_max
    assert (first.target_x, first.target_y) in ((c.rest_x, c.rest_y), (c.target_x, c.target_y))


def test_the_effort_constants_read_back_by_name():
    from model.arm import ARM_MODEL, pack_model
    from rt_core.effort import EFFORT_CONSTANTS, EffortConfig, equaliser_section, pack_effort

    config = EffortConfig(friction_speed=0.08, min_jacobian_det=2e-3, gravity_correction2=0.25)
    E = pack_effort(DEFAULT_PARAMS, config)
    v = EFFORT_CONSTANTS.view(E)
    assert E.shape == (EFFORT_CONSTANTS.size,)
    model, nominal = ARM_MODEL.view(v.model), ARM_MODEL.view(pack_model(DEFAULT_PARAMS))
    assert tuple(model.l) == tuple(nominal.l) and model.g[0] == nominal.g[0]
    assert model.g[1] == nominal.g[1] + 0.25
    assert EFFORT_CONSTANTS.field("fv").unit == _unit(DEFAULT_PARAMS.joint1, "viscous_friction")
    assert tuple(v.fv) == tuple(j.viscous_friction for j in DEFAULT_PARAMS.joints)
    assert tuple(v.fc) == tuple(j.coulomb_friction for j in DEFAULT_PARAMS.joints)
    assert v.feps == 0.08 and EFFORT_CONSTANTS.field("feps").unit == _unit(config, "friction_speed")
    assert v.detmin == 2e-3 and EFFORT_CONSTANTS.field("detmin").unit == _unit(config, "min_jacobian_det")
    assert tuple(v.eq) == equaliser_section(config, DEFAULT_PARAMS.timing.rt_dt)


def test_the_plant_vectors_have_their_layouts_size():
    from drivers.virtual import FAULT_REGISTERS, VirtualPlant
    from rt_core.plant import ACTUATION, STATUS_SWITCH_ON_DISABLED, brake_command, new_actuation
    from rt_core.trajectory import REFERENCE, quintic_joint

    tau = new_actuation()
    assert tau.shape == (ACTUATION.size,) and brake_command(tau) is False
    tau[ACTUATION.slice("tau")] = (1.5, -0.5)
    tau[ACTUATION.offset("brake")] = 1.0
    assert tuple(ACTUATION.view(tau).tau) == (1.5, -0.5) and brake_command(tau) is True
    regs = VirtualPlant(fidelity="ideal")._V  # before open: nothing injected, the drives disabled
    v = FAULT_REGISTERS.view(regs)
    assert regs.shape == (FAULT_REGISTERS.size,) and v.ideal == 1.0 and v.status == STATUS_SWITCH_ON_DISABLED
    assert not any(v.freeze) and not any(v.offset) and v.stale == 0.0
    traj = quintic_joint((0.0, 0.0), (0.2, -0.1), 1.0, DEFAULT_PARAMS)
    ref = traj.ref_array()
    k = len(traj) // 3  # moving: every column differs
    assert ref.shape == (len(traj), REFERENCE.size)
    row = REFERENCE.view(ref[k])
    assert (row.q1, row.dq1, row.ddq1) == tuple(traj.q[k, :1]) + (traj.dq[k, 0], traj.ddq[k, 0])
    assert (row.q2, row.dq2, row.ddq2) == (traj.q[k, 1], traj.dq[k, 1], traj.ddq[k, 1]) and row.dq2 < 0.0


def test_the_sensor_slot_names_come_from_the_layout():
    from rt_core.plant import SENS_NAMES, SENS_SIZE, SENSORS, new_sensors

    assert len(SENS_NAMES) == SENS_SIZE and SENS_NAMES[:2] == ("q1", "q2")
    s = new_sensors()
    s[SENSORS.offset("fresh")] = 1.0
    assert SENSORS.view(s).fresh == 1.0


def test_the_telemetry_row_offsets_are_the_state_fields():
    from wire.state import STATE_FIELDS, STATE_LAYOUT, STATE_OFFSETS, STATE_WIDTH

    assert [f.name for f in STATE_LAYOUT] == [f.key for f in STATE_FIELDS]
    assert STATE_OFFSETS == STATE_LAYOUT.offsets and STATE_WIDTH == STATE_LAYOUT.size


def _layouts_in_the_source() -> set[tuple[str, str]]:
    """(module, name) of every top-level `NAME = Layout(...)` in the packages' sources."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    found = set()
    for package in ("wire", "model", "rt_core", "fpga_sim", "drivers", "rtd", "hmi", "itbot"):
        for path in (root / package).rglob("*.py"):
            for node in ast.parse(path.read_text()).body:
                if (isinstance(node, ast.Assign) and isinstance(node.value, ast.Call)
                        and getattr(node.value.func, "id", "") == "Layout"):
                    module = ".".join(path.relative_to(root).with_suffix("").parts)
                    found |= {(module, t.id) for t in node.targets if isinstance(t, ast.Name)}
    return found


def test_every_declared_layout_is_checked_here_and_listed_by_itbot_params(capsys):
    import json

    from itbot.cli import main

    declared = _layouts_in_the_source()
    assert declared == {(d[0], d[1]) for d in DECLARED}
    assert main(["params", "--layouts", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert {(e["module"], e["name"]) for e in listed} == declared
    arm = next(e for e in listed if e["name"] == "ARM_MODEL")
    assert arm["size"] == 9 and arm["fields"][0] == {"name": "l", "offset": 0, "width": 2, "unit": "m",
                                                      "doc": "link lengths l1, l2"}
    assert main(["params", "--layouts"]) == 0
    text = capsys.readouterr().out
    assert "model.arm.ARM_MODEL: arm model P, 9 slots" in text and "      7-8  jr" in text
