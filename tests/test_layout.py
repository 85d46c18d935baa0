"""wire.layout: flat layouts declared once, offsets derived, and the index constants the kernels
read agree with the declarations (no hand-numbered slot left, no slot outside its layout)."""

import importlib

import numpy as np
import pytest

from wire.layout import Field, Layout

# (module, layout attribute, prefix of the int constants that index it, its size constant, constants
# of that prefix that index a nested layout instead: the filter's part of the controller's vectors)
DECLARED = [
    ("rt_core.state", "DAEMON_STATE", "D_", "D_SIZE", ()),
    ("rt_core.safety", "LIMITS", "L_", "L_SIZE", ()),
    ("rt_core.plant", "SENSORS", "SENS_", "SENS_SIZE", ()),
    ("rt_core.dfk", "DFK_CONSTANTS", "K_", "K_DFK_SIZE", ()),
    ("rt_core.dfk", "DFK_STATE", "S_", "S_DFK_SIZE", ()),
    ("rt_core.control", "CONSTANTS", "K_", "K_SIZE", ("K_AD", "K_BD", "K_Q", "K_R")),
    ("rt_core.control", "STATE", "S_", "S_SIZE", ("S_X", "S_P")),
    ("rt_core.control", "OUTPUTS", "O_", "O_SIZE", ()),
    ("rt_core.control", "MEASUREMENT_RECORD", "Z_", "Z_SIZE", ()),
    ("rt_core.effort", "EFFORT_STATE", "W_", "W_SIZE", ()),
    ("rt_core.effort", "EFFORT_OUT", "EF_", "EF_SIZE", ()),
    ("rt_core.therapy", "THERAPY_CONSTANTS", "TH_", "TH_SIZE", ()),
    ("rt_core.therapy", "THERAPY_STATE", "TW_", "TW_SIZE", ()),
    ("fpga_sim.drive", "DRIVE", "DRV_", "DRV_SIZE", ()),
    ("fpga_sim.drive", "FPGA_STATE", "X_", "X_SIZE", ()),
    ("fpga_sim.drive", "MEASUREMENT", "M_", "M_SIZE", ()),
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
