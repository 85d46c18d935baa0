"""Configuration of the RT daemon: the `[daemon]` settings and the whole TOML file of `itbot rt --config`.

The file holds the physical sections of `rt_core.params` (robot, joint1, joint2, amplifier, timing) and
the daemon's own: `[daemon]` (`DaemonConfig`), `[safety]` (`rt_core.safety.SafetyConfig`),
`[controller]` (a preset plus overrides of `rt_core.control.ControllerConfig`) and `[plant]` (`kind`
plus the backend's options, checked later by `drivers.open_plant`). Every key is validated here;
anything unknown or ill-typed raises `ConfigError` with one line naming the section, key and rule.
docs/DAEMON.md lists every key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from rt_core.control import PRESETS, ControllerConfig, ControllerConfigError, preset
from rt_core.params import ItbotParams, ParamError, with_overrides
from rt_core.protocol import DEFAULT_COMMAND_ENDPOINT, DEFAULT_TELEMETRY_ENDPOINT, is_local_endpoint
from rt_core.safety import SafetyConfig, SafetyConfigError

PHYSICAL_SECTIONS = ("robot", "joint1", "joint2", "amplifier", "timing")
SECTIONS = (*PHYSICAL_SECTIONS, "daemon", "safety", "controller", "plant")


class ConfigError(ValueError):
    """A configuration the daemon must not start with; one line naming section, key and rule."""


def _d(default: Any, kind: str, doc: str, lo: float = -math.inf, hi: float = math.inf) -> Any:
    return field(default=default, metadata={"kind": kind, "doc": doc, "lo": lo, "hi": hi})


@dataclass(frozen=True)
class DaemonConfig:
    """How the daemon runs: endpoints, real-time setup, command handling (SI units)."""

    command_endpoint: str = _d(DEFAULT_COMMAND_ENDPOINT, "endpoint", "REP socket for commands (loopback/ipc)")
    telemetry_endpoint: str = _d(DEFAULT_TELEMETRY_ENDPOINT, "endpoint", "XPUB socket for telemetry")
    priority: int | None = _d(None, "int?", "SCHED_FIFO priority of the RT thread (needs privileges)", 1, 99)
    cpu: int | None = _d(None, "int?", "pin the RT thread to this CPU", 0, 4095)
    lock_memory: bool = _d(True, "bool", "mlockall current and future pages (needs privileges)")
    spin_s: float = _d(150e-6, "float", "the pacer spins this long before each deadline (s)", 0.0, 0.9e-3)
    switch_interval_s: float = _d(100e-6, "float", "sys.setswitchinterval: longest GIL hold of a thread (s)",
                                  10e-6, 0.01)
    ack_timeout_s: float = _d(0.1, "float", "longest wait for the RT loop to take a command (s)", 0.005, 5.0)
    status_interval_s: float = _d(0.1, "float", "period of the itbot/status message (s)", 0.01, 10.0)
    allow_limits_lifted: bool = _d(False, "bool", "accept tasks that leave the joint limits (simulation)")

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            object.__setattr__(self, f.name, _check(f"[daemon] {f.name}", value, f.metadata))

    @classmethod
    def from_mapping(cls, values: dict[str, Any]) -> DaemonConfig:
        _known("daemon", values, {f.name for f in fields(cls)})
        return cls(**values)

    def with_changes(self, **changes: Any) -> DaemonConfig:
        """A validated copy (command-line overrides); None values are ignored."""
        merged = {f.name: getattr(self, f.name) for f in fields(self)}
        merged.update({k: v for k, v in changes.items() if v is not None})
        return DaemonConfig(**merged)


def _check(where: str, value: Any, m: dict[str, Any]) -> Any:
    kind = m["kind"]
    if kind == "endpoint":
        if not isinstance(value, str) or not is_local_endpoint(value):
            raise ConfigError(f"{where} = {value!r}: must be a tcp:// loopback address or ipc:// path "
                              "(version 1 has no authentication)")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: must be true or false")
        return value
    if kind == "int?" and value is None:
        return None
    if kind == "int?":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r}: must be an integer")
    elif isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r}: must be a finite number")
    if not m["lo"] <= value <= m["hi"]:
        raise ConfigError(f"{where} = {value!r}: must be in [{m['lo']:g}, {m['hi']:g}]")
    return value if kind == "int?" else float(value)


def _known(section: str, values: Any, valid: set[str]) -> None:
    if not isinstance(values, dict):
        raise ConfigError(f"[{section}] must be a table of key = value")
    for key in values:
        if key not in valid:
            raise ConfigError(f"unknown key [{section}] {key}; valid: {', '.join(sorted(valid))}")


_CONTROLLER_KEYS = {"preset", "covariances", "kind", "kp", "kd", "p0", "q", "r", "include_rotor",
                    "friction_comp"}


def controller_from_mapping(values: dict[str, Any]) -> tuple[ControllerConfig, str]:
    """`[controller]`: preset (default tuned), optional covariances (another preset) and kind, then
    any ControllerConfig field. Returns the config and a label for status."""
    _known("controller", values, _CONTROLLER_KEYS)
    name = values.get("preset", "tuned")
    cov = values.get("covariances")
    for key, v in (("preset", name), ("covariances", cov)):
        if v is not None and v not in PRESETS:
            raise ConfigError(f"[controller] {key} = {v!r}: must be one of {', '.join(PRESETS)}")
    overrides = {k: v for k, v in values.items() if k not in ("preset", "covariances")}
    try:
        config = preset(name, covariances=cov).with_changes(**overrides)
    except (ControllerConfigError, TypeError) as exc:
        raise ConfigError(f"[controller] {exc}") from None
    label = name + (f" + {cov} covariances" if cov else "") + (" (modified)" if overrides else "")
    return config, label


@dataclass(frozen=True)
class RtConfig:
    """Everything `itbot rt` needs besides the plant object itself."""

    params: ItbotParams = field(default_factory=ItbotParams)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    controller_label: str = "tuned"
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    plant_kind: str = "virtual"
    plant_options: dict[str, Any] = field(default_factory=dict)
    physical_overrides: bool = False  # the file changed physical parameters


def parse_config(data: dict[str, Any], source: str = "config") -> RtConfig:
    """An RtConfig from a decoded TOML document; ConfigError names the file, section and key."""
    try:
        for section in data:
            if section not in SECTIONS:
                raise ConfigError(f"unknown section [{section}]; valid: {', '.join(SECTIONS)}")
        physical = {k: v for k, v in data.items() if k in PHYSICAL_SECTIONS}
        try:
            params = with_overrides(ItbotParams(), physical)
        except (ParamError, TypeError) as exc:
            raise ConfigError(str(exc)) from None
        controller, label = controller_from_mapping(data.get("controller", {}))
        _known("safety", data.get("safety", {}), {f.name for f in fields(SafetyConfig)})
        try:
            safety = SafetyConfig.from_mapping(data.get("safety", {}))
        except (SafetyConfigError, TypeError) as exc:
            raise ConfigError(str(exc)) from None
        daemon = DaemonConfig.from_mapping(data.get("daemon", {}))
        raw = data.get("plant", {})
        _known("plant", raw, set(raw) if isinstance(raw, dict) else set())
        plant = dict(raw)
        kind = plant.pop("kind", "virtual")
        if not isinstance(kind, str):
            raise ConfigError(f"[plant] kind = {kind!r}: must be a plant name such as virtual, fpga or can")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return RtConfig(params, controller, label, safety, daemon, kind, plant, bool(physical))


def load_config(path: str | Path | None) -> RtConfig:
    """Read and validate an `itbot rt` TOML file (None: all defaults)."""
    if path is None:
        return RtConfig()
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    return parse_config(data, str(path))
