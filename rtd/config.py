"""Configuration of the RT daemon: the `[daemon]` settings and the whole TOML file of `itbot rt --config`.

The file holds the physical sections of `model.params` (robot, joint1, joint2, amplifier, timing) and
the daemon's own: `[daemon]` (`DaemonConfig`), `[security]` (`SecurityConfig`: CURVE keys, lease,
rate limit), `[safety]` (`rt_core.safety.SafetyConfig`), `[controller]` (a preset plus overrides of
`rt_core.control.ControllerConfig`), `[effort]` (`rt_core.effort.EffortConfig`: the patient-effort
estimate, e.g. its identified gravity corrections) and `[plant]` (`kind` plus the backend's options,
checked later by `drivers.open_plant`). An endpoint that is not loopback needs the CURVE keys
(`check_exposure`).
Every key is validated here; anything unknown or ill-typed raises `ConfigError` with one line naming
the section, key and rule.
docs/DAEMON.md lists every key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from model.params import ItbotParams, ParamError, check_bounded, check_table, read_toml, with_overrides
from rt_core.control import PRESETS, ControllerConfig, ControllerConfigError, preset
from rt_core.effort import EffortConfig
from rt_core.pacer import SWITCH_INTERVAL_S
from rt_core.safety import SafetyConfig, SafetyConfigError, pack_limits
from rt_core.therapy import JOINT_PER_HANDLE_MAX, TherapyConfig
from rtd.security import BUSY_HOLD_S, MAX_REQUEST_COST
from wire.protocol import DEFAULT_COMMAND_ENDPOINT, DEFAULT_TELEMETRY_ENDPOINT, is_local_endpoint, udp_address

ESTOP_AUTO, ESTOP_OFF = "auto", "off"  # [daemon] estop_endpoint: beside the command endpoint, or none
PHYSICAL_SECTIONS = ("robot", "joint1", "joint2", "amplifier", "timing")
MIN_DAEMON_PERIOD = 0.25e-3  # s: the pacer's spin (150 us) and a cycle's work (up to ~100 us) fit
SECTIONS = (*PHYSICAL_SECTIONS, "daemon", "security", "safety", "controller", "effort", "therapy", "plant")


class ConfigError(ValueError):
    """A configuration the daemon must not start with; one line naming section, key and rule."""


def _d(default: Any, kind: str, doc: str, lo: float = -math.inf, hi: float = math.inf) -> Any:
    return field(default=default, metadata={"kind": kind, "doc": doc, "lo": lo, "hi": hi})


@dataclass(frozen=True)
class DaemonConfig:
    """How the daemon runs: endpoints, real-time setup, command handling (SI units)."""

    command_endpoint: str = _d(DEFAULT_COMMAND_ENDPOINT, "endpoint", "REP socket for commands")
    telemetry_endpoint: str = _d(DEFAULT_TELEMETRY_ENDPOINT, "endpoint", "XPUB socket for telemetry")
    estop_endpoint: str = _d(ESTOP_AUTO, "estop-endpoint", "UDP socket that takes only e-stops: auto (the "
                             "command endpoint's port, loopback), off, or udp://HOST:PORT")
    priority: int | None = _d(None, "int?", "SCHED_FIFO priority of the RT thread (needs privileges)", 1, 99)
    cpu: int | None = _d(None, "int?", "pin the RT thread to this CPU", 0, 4095)
    lock_memory: bool = _d(True, "bool", "mlockall current and future pages (needs privileges)")
    spin_s: float = _d(150e-6, "float", "the pacer spins this long before each deadline (s)", 0.0, 0.9e-3)
    switch_interval_s: float = _d(SWITCH_INTERVAL_S, "float",
                                  "sys.setswitchinterval: longest GIL hold of a thread (s)", 10e-6, 0.01)
    ack_timeout_s: float = _d(0.1, "float", "longest wait for the RT loop to take a command (s)", 0.005, 5.0)
    status_interval_s: float = _d(0.1, "float", "period of the itbot/status message (s)", 0.01, 10.0)
    allow_limits_lifted: bool = _d(False, "bool", "accept tasks that leave the joint limits (simulation)")
    telemetry_nodrop: bool = _d(False, "bool", "XPUB_NODROP: a batch goes to every subscriber or none "
                                "(exact drop count; a stalled subscriber then costs everyone)")
    allow_fault_injection: bool = _d(False, "bool", "TEST FACILITY: accept the inject_fault command")
    max_connections: int = _d(128, "int", "connections per endpoint; beyond, the oldest idle ones are cut",
                              4, 65536)
    handshake_timeout_s: float = _d(2.0, "float", "a connection that has not completed its ZeroMQ (CURVE) "
                                    "handshake within this is dropped (s)", 0.1, 60.0)
    request_budget: float = _d(1000.0, "float", "work all clients together may ask for, in units/s (a "
                               "heartbeat costs 1, status 3, get_config 10; estop nothing); beyond: BUSY",
                               MAX_REQUEST_COST, 1e6)
    connection_budget: float = _d(500.0, "float", "work one connection may ask for, in units/s; beyond: BUSY",
                                  MAX_REQUEST_COST, 1e6)
    busy_hold_s: float = _d(BUSY_HOLD_S, "float", "a BUSY reply for a spent budget is sent this late (s)",
                            0.0, 5.0)

    def __post_init__(self) -> None:
        _check_fields(self, "daemon")

    @classmethod
    def from_mapping(cls, values: dict[str, Any]) -> DaemonConfig:
        check_table("daemon", values, {f.name for f in fields(cls)}, ConfigError)
        return cls(**values)

    def with_changes(self, **changes: Any) -> DaemonConfig:
        """A validated copy (command-line overrides); None values are ignored."""
        merged = {f.name: getattr(self, f.name) for f in fields(self)}
        merged.update({k: v for k, v in changes.items() if v is not None})
        return DaemonConfig(**merged)


@dataclass(frozen=True)
class SecurityConfig:
    """CURVE keys (both or neither), the control lease and the per-client rate limit."""

    server_secret_key: str | None = _d(None, "path?", "zmq.auth secret certificate of the daemon (mode 0600)")
    allowed_clients: str | None = _d(None, "path?", "directory of allowed client public keys (*.key)")
    lease_timeout: float = _d(3.0, "float", "a lease not renewed for this long ends (s)", 0.1, 600.0)
    rate_limit: float = _d(500.0, "float", "requests/s per client, sustained (estop is never limited)",
                           1.0, 1e6)
    rate_burst: int = _d(500, "int", "requests a client may send at once", 1, 1_000_000)

    def __post_init__(self) -> None:
        _check_fields(self, "security")
        if (self.server_secret_key is None) != (self.allowed_clients is None):
            raise ConfigError("[security] server_secret_key and allowed_clients go together (CURVE needs the "
                              "daemon's key and the allow-list of client keys)")

    @property
    def curve(self) -> bool:
        return self.server_secret_key is not None

    @classmethod
    def from_mapping(cls, values: dict[str, Any]) -> SecurityConfig:
        check_table("security", values, {f.name for f in fields(cls)}, ConfigError)
        return cls(**values)


def check_exposure(daemon: DaemonConfig, security: SecurityConfig) -> None:
    """Loopback by default: an endpoint other addresses can reach needs CURVE keys (ConfigError)."""
    for name in ("command_endpoint", "telemetry_endpoint"):
        endpoint = getattr(daemon, name)
        if not is_local_endpoint(endpoint) and not security.curve:
            raise ConfigError(f"[daemon] {name} = {endpoint!r} is reachable from other hosts: set [security] "
                              "server_secret_key and allowed_clients (CURVE; create them with: itbot keys "
                              "generate), or bind tcp://127.0.0.1 / ipc://")


def _check_fields(obj: Any, section: str) -> None:
    for f in fields(obj):
        object.__setattr__(obj, f.name, _check(f"[{section}] {f.name}", getattr(obj, f.name), f.metadata))


def _check(where: str, value: Any, m: dict[str, Any]) -> Any:
    kind = m["kind"]
    if kind == "endpoint":
        transport, sep, rest = value.partition("://") if isinstance(value, str) else ("", "", "")
        if not (sep and rest and transport in ("tcp", "ipc")):
            raise ConfigError(f"{where} = {value!r}: must be tcp://HOST:PORT or ipc://PATH")
        return value
    if kind == "estop-endpoint":
        if value in (ESTOP_AUTO, ESTOP_OFF):
            return value
        try:
            udp_address(value if isinstance(value, str) else "")
        except ValueError:
            raise ConfigError(f"{where} = {value!r}: must be auto, off or udp://HOST:PORT") from None
        return value
    if kind == "path?":
        if value is not None and not (isinstance(value, str) and value):
            raise ConfigError(f"{where} = {value!r}: must be a file or directory name")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: must be true or false")
        return value
    if kind == "int?" and value is None:
        return None
    integer = kind in ("int", "int?")
    if integer and isinstance(value, float):  # TOML integers arrive as int: 2.0 is not one
        raise ConfigError(f"{where} = {value!r}: must be a whole number")
    try:
        return check_bounded(where, value, m["lo"], m["hi"], integer=integer)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


_CONTROLLER_KEYS = {"preset", "covariances", "kind", "kp", "kd", "p0", "q", "r", "include_rotor",
                    "friction_comp", "measurement", "smoothing", "force_comp",
                    "rest_smoothing"}


def controller_from_mapping(values: dict[str, Any]) -> tuple[ControllerConfig, str]:
    """`[controller]`: preset (default tuned), optional covariances (another preset) and kind, then
    any ControllerConfig field. Returns the config and a label for status."""
    check_table("controller", values, _CONTROLLER_KEYS, ConfigError)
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
    security: SecurityConfig = field(default_factory=SecurityConfig)
    plant_kind: str = "virtual"
    plant_options: dict[str, Any] = field(default_factory=dict)
    physical_overrides: bool = False  # the file changed physical parameters
    effort: EffortConfig = field(default_factory=EffortConfig)
    therapy: TherapyConfig = field(default_factory=TherapyConfig)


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
        try:
            controller.check_period(params.timing.rt_dt)
        except ControllerConfigError as exc:
            raise ConfigError(f"[controller] {exc}") from None
        if params.timing.rt_dt < MIN_DAEMON_PERIOD:
            raise ConfigError(f"[timing] rt_dt = {params.timing.rt_dt!r}: the daemon needs at least "
                              f"{MIN_DAEMON_PERIOD:g} s per cycle (the pacer's spin and the cycle's work)")
        check_table("safety", data.get("safety", {}), {f.name for f in fields(SafetyConfig)}, ConfigError)
        try:
            safety = SafetyConfig.from_mapping(data.get("safety", {}))
            pack_limits(safety, params)  # the limits that depend on the machine (hall resolution)
        except (SafetyConfigError, TypeError) as exc:
            raise ConfigError(str(exc)) from None
        check_table("effort", data.get("effort", {}), {f.name for f in fields(EffortConfig)}, ConfigError)
        try:
            effort = EffortConfig(**data.get("effort", {}))
        except ValueError as exc:
            raise ConfigError(f"[effort] {exc}") from None
        therapy = _therapy_config(data.get("therapy", {}), safety)
        daemon = DaemonConfig.from_mapping(data.get("daemon", {}))
        if daemon.spin_s >= params.timing.rt_dt:
            raise ConfigError(f"[daemon] spin_s = {daemon.spin_s!r}: must be shorter than the period "
                              f"([timing] rt_dt = {params.timing.rt_dt!r})")
        security = SecurityConfig.from_mapping(data.get("security", {}))
        check_exposure(daemon, security)
        raw = data.get("plant", {})
        check_table("plant", raw, set(raw) if isinstance(raw, dict) else set(), ConfigError)
        plant = dict(raw)
        kind = plant.pop("kind", "virtual")
        if not isinstance(kind, str):
            raise ConfigError(f"[plant] kind = {kind!r}: must be a plant name such as virtual, fpga or can")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return RtConfig(params, controller, label, safety, daemon, security, kind, plant, bool(physical), effort,
                    therapy)


def _therapy_config(table: Any, safety: SafetyConfig) -> TherapyConfig:
    """The [therapy] table; its largest error bound must keep the joints inside the following-error
    check that stays in force in every mode."""
    check_table("therapy", table, {f.name for f in fields(TherapyConfig)}, ConfigError)
    try:
        therapy = TherapyConfig(**table)
    except ValueError as exc:
        raise ConfigError(f"[therapy] {exc}") from None
    joint = therapy.bound_max * JOINT_PER_HANDLE_MAX
    if joint > safety.following_error:
        raise ConfigError(f"[therapy] bound_max = {therapy.bound_max!r}: up to {joint:.3g} rad at a joint "
                          f"({JOINT_PER_HANDLE_MAX:g} rad/m on the tasks' paths), beyond [safety] "
                          f"following_error = {safety.following_error!r} rad: lower one, raise the other")
    return therapy


def load_config(path: str | Path | None) -> RtConfig:
    """Read and validate an `itbot rt` TOML file (None: all defaults)."""
    if path is None:
        return RtConfig()
    cfg = parse_config(read_toml(path, "config file", ConfigError), str(path))
    if not cfg.security.curve:
        return cfg
    here = Path(path).parent  # key paths are relative to the file that names them
    security = replace(cfg.security, server_secret_key=str(here / cfg.security.server_secret_key),
                       allowed_clients=str(here / cfg.security.allowed_clients))
    return replace(cfg, security=security)
