"""`itbot rt`: run the RT daemon (1 kHz control loop, command and telemetry endpoints) on a plant.

The composition root for the daemon: it reads and validates the configuration, builds the named plant
(`drivers.open_plant`, no I/O yet) and hands it to `rtd.daemon.RtDaemon`. Every error in the
command line or the configuration file is found before a socket is bound or a process started.
Nothing here names a backend's option or fault: the backends declare them (`drivers` registry), and
their own flags (--can-interface, ...) and `--list-backends` are built from those declarations.
docs/DAEMON.md describes the options and the file.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rt", help="run the RT daemon (control loop, command and telemetry endpoints)",
                       prepare=add_backend_flags)
    p.add_argument("--plant", metavar="KIND", help="plant backend: virtual (default), fpga, can or can-zb12 "
                   "(--list-backends describes them)")
    p.add_argument("--list-backends", action="store_true",
                   help="describe the plant backends (or the --plant one): options, flags and the faults "
                        "they can simulate; then exit")
    p.add_argument("--config", metavar="FILE", help="TOML file: parameter sections plus [daemon], [safety], "
                   "[controller], [plant] (docs/DAEMON.md)")
    p.add_argument("--plant-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="plant option (repeatable); VALUE in TOML syntax, e.g. spawn=true, q0=[0.3,1.1], "
                        "else taken as text")
    p.add_argument("--command-endpoint", metavar="E",
                   help="command REP endpoint (default tcp://127.0.0.1:5555; not loopback: needs [security] "
                        "CURVE keys)")
    p.add_argument("--telemetry-endpoint", metavar="E",
                   help="telemetry PUB endpoint (default tcp://127.0.0.1:5556)")
    p.add_argument("--priority", type=int, metavar="N", help="SCHED_FIFO priority 1-99 (needs privileges)")
    p.add_argument("--cpu", type=int, metavar="N", help="pin the RT thread to CPU N")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (tests, benchmarks)")
    p.add_argument("--quiet", action="store_true", help="no start-up banner or summary on stderr")
    p.add_argument("--parent-pid", type=int, metavar="PID",
                   help="stop (torque off) when process PID is no longer the parent, e.g. a killed launcher")
    p.set_defaults(handler=run)


@dataclass(frozen=True)
class BackendFlag:
    """An `itbot rt` flag that backends declare for one of their options (drivers.Option.flag)."""

    flag: str
    option: str
    kinds: tuple[str, ...]  # the backends that have it

    @property
    def dest(self) -> str:
        return "backend_" + self.flag.removeprefix("--").replace("-", "_")


def backend_flags() -> list[BackendFlag]:
    """Every flag the registered backends declare; one flag sets the same option in each of them."""
    from drivers import PLANTS, plant_class
    from rt_core.plant import PlantError

    found: dict[str, tuple[str, list[str]]] = {}
    for kind in PLANTS:
        try:
            options = plant_class(kind).OPTIONS
        except PlantError:
            continue  # a backend not usable here brings no flags; naming it with --plant says why
        for name, option in options.items():
            if option.flag:
                other, kinds = found.setdefault(option.flag, (name, []))
                if other != name:
                    raise RuntimeError(f"{option.flag} is option {other} of {kinds[0]} but {name} of {kind}")
                kinds.append(kind)
    return [BackendFlag(flag, name, tuple(kinds)) for flag, (name, kinds) in found.items()]


def add_backend_flags(p: argparse.ArgumentParser) -> None:
    """The backends' own flags: the `rt` parser's prepare hook (it imports the backends)."""
    from drivers import plant_class

    flags = backend_flags()
    for f in flags:
        declared = [(kind, plant_class(kind).OPTIONS[f.option]) for kind in f.kinds]
        first = declared[0][1]
        same = len({o.help for _, o in declared}) == 1
        helps = [first.help] if same else [f"{kind}: {o.help}" for kind, o in declared]
        bare = {"nargs": "?", "const": first.flag_const} if first.flag_const is not None else {}
        p.add_argument(f.flag, dest=f.dest, default=None, metavar=first.metavar or first.type.upper(),
                       help=f"{' and '.join(f.kinds)} plant option {f.option}: {'; '.join(helps)}", **bare)
    p.set_defaults(backend_flags=flags)


def parse_value(text: str) -> Any:
    """A --plant-opt value: TOML syntax (true, 0.5, [0.3, 1.1], "x") when it parses, else the text."""
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def plant_options(args: argparse.Namespace, kind: str, base: dict[str, Any]) -> dict[str, Any]:
    """[plant] options of the file, then --plant-opt, then the backends' own flags (each needs a
    backend that has its option)."""
    from itbot.cli import CliError

    options = dict(base)
    for item in args.plant_opt:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise CliError(f"--plant-opt {item!r}: expected KEY=VALUE")
        options[key.strip()] = parse_value(text.strip())
    for f in args.backend_flags:
        value = getattr(args, f.dest)
        if value is not None:
            if kind not in f.kinds:
                raise CliError(f"{f.flag} applies only to the {' and '.join(f.kinds)} plants (their option "
                               f"{f.option}); plant: {kind!r}")
            options[f.option] = value
    return options


def build(args: argparse.Namespace) -> tuple[Any, Any]:
    """Validate everything and construct (no I/O): returns (daemon, duration)."""

    from itbot.cli import CliError
    from rt_core.plant import PlantError
    from rtd.config import ConfigError, check_exposure, load_config
    from rtd.security import SecurityError, load_server_keys

    if args.duration is not None and not (math.isfinite(args.duration) and 0 < args.duration <= 86400):
        raise CliError(f"--duration {args.duration}: must be a number of seconds in (0, 86400]")
    if args.parent_pid is not None and args.parent_pid != os.getppid():
        raise CliError(f"--parent-pid {args.parent_pid}: not this process's parent ({os.getppid()})")
    try:
        cfg = load_config(args.config)
        daemon_cfg = cfg.daemon.with_changes(command_endpoint=args.command_endpoint,
                                             telemetry_endpoint=args.telemetry_endpoint,
                                             priority=args.priority, cpu=args.cpu)
        check_exposure(daemon_cfg, cfg.security)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    curve = None
    if cfg.security.curve:
        try:
            curve = load_server_keys(cfg.security.server_secret_key, cfg.security.allowed_clients)
        except SecurityError as exc:
            raise CliError(f"[security] {exc}") from None
    if daemon_cfg.command_endpoint == daemon_cfg.telemetry_endpoint:
        raise CliError(f"command and telemetry endpoints must differ (both {daemon_cfg.command_endpoint})")
    kind = args.plant or cfg.plant_kind
    options = plant_options(args, kind, cfg.plant_options)
    from drivers import open_plant, plant_class

    try:
        # the plant's physics / torque scaling follow the controller's parameters unless its options
        # name their own (the backend decides what that means for it)
        warning = plant_class(kind).adopt_controller_params(options, cfg.params, cfg.physical_overrides)
        plant = open_plant(kind, **options)
        plant.check_controller(cfg.controller.measurement, cfg.controller.force_comp)
    except PlantError as exc:
        raise CliError(str(exc).replace("\n", " ")) from None
    from rtd.daemon import RtDaemon

    if warning:
        print(f"[itbot rt] warning: {warning}", file=sys.stderr)
    daemon = RtDaemon(plant, cfg.params, cfg.controller, cfg.safety, daemon_cfg,
                      controller_label=cfg.controller_label, plant_options=options, quiet=args.quiet,
                      security=cfg.security, curve=curve, parent_pid=args.parent_pid, effort=cfg.effort,
                      therapy=cfg.therapy)
    return daemon, args.duration


def busy_endpoint_hint(endpoint: str, command_endpoint: str) -> str:
    """What to tell the user when `endpoint` is taken: most likely a daemon started earlier."""
    where = (f"ss -lxp | grep {endpoint.removeprefix('ipc://')}" if endpoint.startswith("ipc://")
             else f"ss -ltnp | grep :{endpoint.rpartition(':')[2]}")
    ask = f"ask it with `itbot hmi status --endpoint {endpoint}`, " if endpoint == command_endpoint else ""
    return (f"another itbot rt daemon may be running: {ask}find the process with `{where}`; stop it, or "
            "pick other --command-endpoint / --telemetry-endpoint")


def list_backends(args: argparse.Namespace) -> int:
    """`--list-backends`: every backend, or the --plant one, as it describes itself."""
    from drivers import describe_backends
    from itbot.cli import CliError
    from rt_core.plant import PlantError

    try:
        text = describe_backends(None if args.plant is None else (args.plant,))
    except PlantError as exc:
        raise CliError(str(exc)) from None
    from drivers import format_fault
    from rtd.faults import DAEMON_FAULTS

    own = "\n".join(format_fault(name, f) for name, f in DAEMON_FAULTS.items())
    print(f"{text}\n\nevery plant: the daemon's own faults\n{own}\n\n(ARG? optional, ARG needed; joint 1 or "
          "2, absent: both, or joint 1 for per-drive faults)")
    return 0


def run(args: argparse.Namespace) -> int:
    import errno

    import zmq

    from itbot.cli import CliError, skip_teardown
    from rt_core.plant import PlantError
    from rtd.connguard import DescriptorBudgetError
    from rtd.server import BindError

    if args.list_backends:
        return list_backends(args)
    daemon, duration = build(args)
    try:
        daemon.run(duration)
    except (PlantError, DescriptorBudgetError) as exc:
        raise CliError(str(exc)) from None
    except BindError as exc:
        hint = busy_endpoint_hint(exc.endpoint, daemon.config.command_endpoint)
        raise CliError(f"{exc}; {hint}" if exc.errno == errno.EADDRINUSE else str(exc)) from None
    except zmq.ZMQError as exc:  # endpoint invalid
        raise CliError(f"cannot bind: {exc}") from None
    # torque is off, the plant, sockets and task builder are closed: the program may skip the
    # interpreter's teardown (collecting ~100k objects frozen at start-up, hundreds of MB of locked
    # pages), which took 1-2 s on a loaded machine and would delay the exit a supervisor waits for
    # after SIGTERM
    skip_teardown()
    return 0
