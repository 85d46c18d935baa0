"""Plant backends implementing rt_core.plant.Plant, looked up by name and imported lazily.

The registry (`PLANTS`) names each backend's class; the class describes itself (python-can's
`BACKENDS` + `can.Bus(interface=...)` model): `OPTIONS` (name -> `Option`: type, unit, bounds,
default, help, and the `itbot rt` flag of its own, if any) and `FAULTS` (name ->
`rt_core.plant.Fault`). `open_plant` validates options from those declarations, `itbot rt` builds its
backend flags and `--list-backends` from them, and the daemon asks the plant it runs which faults it
accepts. No caller names a backend's option or fault itself.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rt_core.plant import Plant, PlantError

# name -> (module, class). Adding a backend is one line here plus its module; the module is imported
# only when the backend is opened or described, so opening `virtual` never loads python-can.
PLANTS: dict[str, tuple[str, str]] = {
    "virtual": ("drivers.virtual", "VirtualPlant"),
    "fpga": ("drivers.fpga", "FpgaProcessPlant"),
    "can": ("drivers.can.plant", "CanPlant"),
    "can-zb12": ("drivers.can.zb12", "Zb12Plant"),
}

# Option types whose check the registry knows (Option.check may replace it, for the others).
CHECKED_TYPES = ("number", "integer", "bool", "choice", "joint pair", "name", "file")


@dataclass(frozen=True)
class Option:
    """One backend option as users see it and as it is checked.

    `type` names what the value is (CHECKED_TYPES are checked from `bounds` / `choices`; any other
    type needs `check`, a function that returns the clean value or raises TypeError/ValueError with
    a message naming what is expected). `bounds` are [lo, hi] of a number or integer, and of each of
    a joint pair's numbers. `optional`: None is accepted too (the help says what it means). `flag`: an
    `itbot rt` flag of its own (besides --plant-opt KEY=VALUE), with `flag_const` the value of the
    bare flag when it may be given without one, `metavar` how --help names its value."""

    default: Any
    help: str
    type: str
    unit: str = ""
    bounds: tuple[float, float] | None = None
    choices: tuple[Any, ...] = ()
    optional: bool = False
    check: Callable[[Any], Any] | None = None
    flag: str = ""
    flag_const: Any = None
    metavar: str = ""  # the flag's value in --help (default: the type)

    def __post_init__(self) -> None:
        if self.check is None and self.type not in CHECKED_TYPES:
            raise ValueError(f"option type {self.type!r} needs its own check (known: {CHECKED_TYPES})")
        if self.flag and not self.flag.startswith("--"):
            raise ValueError(f"flag {self.flag!r}: expected --name")

    def validate(self, value: Any) -> Any:
        """The clean value, or TypeError/ValueError naming what is expected."""
        if value is None and self.optional:
            return None
        if self.check is not None:
            return self.check(value)
        lo, hi = self.bounds or (-math.inf, math.inf)
        if self.type == "number":
            return check_float(lo, hi)(value)
        if self.type == "integer":
            return _check_int(value, lo, hi)
        if self.type == "bool":
            return check_bool(value)
        if self.type == "choice":
            return check_choice(self.choices)(value)
        if self.type == "joint pair":
            return check_joint_pair(max(-lo, hi), self.unit)(value)
        if self.type == "name":
            return check_name(value)
        return check_path(value)

    def describe(self) -> str:
        """`type [unit], bounds or choices, default`: the option's contract in one phrase."""
        what = self.type + (f" ({self.unit})" if self.unit else "")
        if self.bounds is not None:
            lo, hi = self.bounds
            bounds = f"[{lo}, {hi}]" if self.type == "integer" else f"[{lo:.6g}, {hi:.6g}]"
            what += f", {'each ' if self.type == 'joint pair' else ''}in {bounds}"
        if self.choices:
            what += f": {' | '.join(map(_plain, self.choices))}"
        if self.optional:
            what += ", or none"
        default = "none" if self.default is None else _plain(self.default)
        return f"{what}; default {default}"


def _plain(value: Any) -> str:
    """A default as a user types it in TOML (true, [0.0, 0.0], "name" shown bare)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_plain(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def available_plants() -> tuple[str, ...]:
    """Names accepted by `open_plant`."""
    return tuple(PLANTS)


def plant_class(kind: str) -> type[Plant]:
    """The backend class registered as `kind` (imports its module)."""
    if kind not in PLANTS:
        raise PlantError(f"unknown plant kind {kind!r}; valid kinds: {', '.join(PLANTS)}")
    module_name, class_name = PLANTS[kind]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise PlantError(f"plant {kind!r} is not usable here: {exc}") from exc
    return getattr(module, class_name)


def describe_options(kind: str) -> str:
    """Per option of a backend: `name  contract; default` and, indented, its help and flag."""
    return "\n".join(f"  {name}  {o.describe()}\n      {o.help}" + (f" (flag {o.flag})" if o.flag else "")
                     for name, o in plant_class(kind).OPTIONS.items())


def describe_faults(kind: str) -> str:
    """Per fault a backend can simulate: `name (the arguments it uses)` and, indented, what it does."""
    return "\n".join(format_fault(name, f) for name, f in plant_class(kind).FAULTS.items()) or "  (none)"


def format_fault(name: str, fault: Any) -> str:
    """One fault (`rt_core.plant.Fault`) for a listing."""
    uses = f" ({', '.join(a + ('' if a in fault.needs else '?') for a in fault.uses)})" if fault.uses else ""
    return f"  {name}{uses}\n      {fault.help}"


def describe_backends(kinds: Sequence[str] | None = None) -> str:
    """The registered backends (or `kinds`) with their options and faults: `itbot rt --list-backends`.
    A backend that cannot be imported here is listed with the reason."""
    blocks = []
    for kind in PLANTS if kinds is None else kinds:
        if kind not in PLANTS:
            plant_class(kind)  # the unknown-kind error
        try:
            cls = plant_class(kind)
        except PlantError as exc:
            blocks.append(f"{kind}: {exc}")
            continue
        blocks.append(f"{kind}: {cls.summary}\n"
                      f" options (--plant-opt KEY=VALUE, or KEY = VALUE under [plant]):\n"
                      f"{describe_options(kind)}\n"
                      f" faults (the daemon's inject_fault, with [daemon] allow_fault_injection = true):\n"
                      f"{describe_faults(kind)}")
    return "\n\n".join(blocks)


def check_options(kind: str, options: dict[str, Any]) -> dict[str, Any]:
    """Every option of backend `kind`, validated, defaults filled in; PlantError, in one line, names
    the option and what it accepts (an unknown one: the valid names)."""
    valid = plant_class(kind).OPTIONS
    clean = {}
    for name, value in options.items():
        if name not in valid:
            raise PlantError(f"unknown option {name!r} for plant {kind!r}; valid options: {', '.join(valid)} "
                             f"(`itbot rt --list-backends --plant {kind}` describes them)")
        try:
            clean[name] = valid[name].validate(value)
        except (TypeError, ValueError) as exc:
            raise PlantError(f"plant {kind!r} option {name}={value!r}: {exc} ({name}: "
                             f"{valid[name].describe()})") from None
    for name, o in valid.items():
        clean.setdefault(name, o.default)
    return clean


def open_plant(kind: str, **options: Any) -> Plant:
    """Construct the backend `kind` with validated options. No I/O yet: call `open()` (or use the
    plant as a context manager) to connect and enable; `open()` is a no-op if already open."""
    return plant_class(kind)(**check_options(kind, options))


# ------------------------------------------------------------------ option checks shared by backends


def check_float(lo: float = -math.inf, hi: float = math.inf) -> Callable[[Any], float]:
    """A finite real number in [lo, hi] (ints accepted, bools not)."""
    def check(value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError("expected a number")
        if not (math.isfinite(value) and lo <= value <= hi):
            raise ValueError(f"expected a finite number in [{lo}, {hi}]")
        return float(value)
    return check


# Bounds of the initial-state options: not robot parameters (the soft limits are, model.params) but
# the physically possible range, so that nonsense (q0 = [1e308, 0]) is refused as bad input while an
# arm deliberately started beyond its soft limits (recovery tests) is still allowed.
JOINT_ANGLE_BOUND = 2.0 * math.pi  # rad: one turn either way covers every pose of a revolute joint
JOINT_SPEED_BOUND = 10.0  # rad/s: above the motors' no-load speed through 100:1 (6110 rpm -> 6.4 rad/s)


def check_joint_pair(bound: float, unit: str) -> Callable[[Any], tuple[float, float]]:
    """Two finite numbers (list or tuple), one per joint, each within +-bound."""
    def check(value: Any) -> tuple[float, float]:
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise TypeError("expected two numbers, one per joint, e.g. [0.1, -0.2]")
        each = check_float(-bound, bound)
        try:
            return (each(value[0]), each(value[1]))
        except ValueError:
            raise ValueError(f"each must be a finite number in [{-bound:.4g}, {bound:.4g}] {unit}") from None
    return check


check_joint_angles = check_joint_pair(JOINT_ANGLE_BOUND, "rad")
check_joint_velocities = check_joint_pair(JOINT_SPEED_BOUND, "rad/s")


def check_choice(choices: Sequence[Any]) -> Callable[[Any], Any]:
    """One of the given names."""
    def check(value: Any) -> Any:
        if value not in choices:
            raise ValueError(f"expected one of {', '.join(map(str, choices))}")
        return value
    return check


def check_name(value: Any) -> str:
    """A non-empty name (an interface, a channel)."""
    if not isinstance(value, str) or not value:
        raise TypeError("expected a non-empty name")
    return value


def _check_int(value: Any, lo: float, hi: float) -> int:
    """An integer (bools refused) in [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError("expected an integer")
    if not lo <= value <= hi:
        raise ValueError(f"expected an integer in [{lo}, {hi}]")
    return value


def check_bool(value: Any) -> bool:
    if not isinstance(value, bool):
        raise TypeError("expected true or false")
    return value


def check_path(value: Any) -> str:
    """A path to an existing file."""
    if not isinstance(value, (str, Path)):
        raise TypeError("expected a file path")
    if not Path(value).is_file():
        raise ValueError(f"no such file: {value}")
    return str(value)


def check_params(value: Any) -> Any:
    """None (defaults), an ItbotParams, or a TOML file of overrides (loaded and validated now)."""
    from model.params import ItbotParams, ParamError, load_params

    if value is None or isinstance(value, ItbotParams):
        return value
    if not isinstance(value, (str, Path)):
        raise TypeError("expected an ItbotParams or a TOML file path")
    try:
        return load_params(value)
    except ParamError as exc:
        raise ValueError(str(exc)) from None
