"""Flat float64 layouts declared once: each field's name, width, unit and meaning, offsets derived.

The compiled kernels exchange state through flat float64 vectors (the daemon state, the safety
limits, the plant's sensor sample, the FPGA emulation's state and measurement). Such a vector is
declared once as a `Layout` of `Field`s, in order, the way `wire.state.STATE_FIELDS` declares a
telemetry row:

    SENSORS = Layout("sensor sample", (
        Field("q", 2, "rad", "joint angles from the position counts"),
        Field("fresh", 1, "-", "1.0 if this exchange delivered a new sample"),
    ))
    SENS_Q1 = SENSORS.offset("q")       # module-level int: a compile-time constant for Numba
    SENS_FRESH = SENSORS.offset("fresh")

Numba reads module globals as compile-time constants, so kernels keep indexing with plain ints
derived from the declaration; nothing in a kernel touches a `Layout`. Python readers (status,
drivers, the simulator, tests) read by name instead: `SENSORS.view(sens).q` is a read-only view of
the two angles, `SENSORS.view(sens).fresh` a float. Standard library only, like the rest of `wire`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Field:
    """One named block of a flat vector: `width` consecutive float64 slots (2: one per joint)."""

    name: str
    width: int
    unit: str
    doc: str


class Layout:
    """Fields in order; `offset(name)` of each is the sum of the widths before it (so the vector is
    contiguous and gap-free by construction), `size` the total. Names are unique identifiers."""

    def __init__(self, title: str, fields: Iterable[Field]) -> None:
        self.title = title
        self.fields: tuple[Field, ...] = tuple(fields)
        offsets: dict[str, int] = {}
        at = 0
        for f in self.fields:
            if not f.name.isidentifier() or f.name in offsets:
                raise ValueError(f"{title}: field name {f.name!r} is not a unique identifier")
            if not isinstance(f.width, int) or f.width < 1:
                raise ValueError(f"{title}: field {f.name!r} has width {f.width!r}, not a whole number >= 1")
            offsets[f.name] = at
            at += f.width
        self._offsets = offsets
        self._fields = {f.name: f for f in self.fields}
        self.size = at

    def __iter__(self) -> Iterator[Field]:
        return iter(self.fields)

    def __contains__(self, name: object) -> bool:
        return name in self._offsets

    def offset(self, name: str) -> int:
        """First slot of field `name` (KeyError naming the layout if there is none)."""
        try:
            return self._offsets[name]
        except KeyError:
            raise KeyError(f"{self.title} has no field {name!r}") from None

    def field(self, name: str) -> Field:
        self.offset(name)
        return self._fields[name]

    def slice(self, name: str) -> slice:
        o = self.offset(name)
        return slice(o, o + self._fields[name].width)

    @property
    def offsets(self) -> dict[str, int]:
        return dict(self._offsets)

    def view(self, array: Any) -> LayoutView:
        """A read-only view of `array` (at least `size` long) by field name."""
        if len(array) < self.size:
            raise ValueError(f"{self.title}: a vector of {len(array)} slots, the layout needs {self.size}")
        return LayoutView(self, array)

    def slot_names(self) -> tuple[str, ...]:
        """One name per slot: the field's own for width 1, numbered from 1 for wider fields (joint
        pairs read q1, q2), for tables and dictionaries that list slots one by one."""
        return tuple(f.name if f.width == 1 else f"{f.name}{i + 1}"
                     for f in self.fields for i in range(f.width))

    def describe(self) -> list[dict[str, Any]]:
        """The fields with their offsets, for documentation and tests."""
        return [{"name": f.name, "offset": self._offsets[f.name], "width": f.width, "unit": f.unit,
                 "doc": f.doc} for f in self.fields]


class LayoutView:
    """`view.name`: a float for a field of width 1, a read-only array view (numpy) or a tuple for
    wider fields. The view reads the vector live; it never copies and never writes."""

    __slots__ = ("_layout", "_array")

    def __init__(self, layout: Layout, array: Any) -> None:
        object.__setattr__(self, "_layout", layout)
        object.__setattr__(self, "_array", array)

    def __getattr__(self, name: str) -> Any:
        layout: Layout = object.__getattribute__(self, "_layout")
        if name not in layout:
            raise AttributeError(f"{layout.title} has no field {name!r}")
        array = object.__getattribute__(self, "_array")
        f = layout.field(name)
        o = layout.offset(name)
        if f.width == 1:
            return float(array[o])
        part = array[o:o + f.width]
        if hasattr(part, "setflags"):
            part = part.view()
            part.setflags(write=False)
            return part
        return tuple(float(x) for x in part)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("a layout view is read-only: write the vector through its offsets")

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in object.__getattribute__(self, "_layout").fields}
