"""`itbot fpga [--endpoint ENDPOINT] [--config FILE] [--q0 Q1 Q2] [--interaction PRESET]`: run the FPGA
emulation as its own process (ZeroMQ ROUTER, one msgpack request per RT cycle; see docs/PLANTS.md)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from wire.protocol import DEFAULT_FPGA_ENDPOINT  # standard library + msgpack: no numba

    p = sub.add_parser("fpga", help="run the FPGA-sim process the `fpga` plant talks to")
    p.add_argument("--endpoint", default=DEFAULT_FPGA_ENDPOINT,
                   help=f"ZeroMQ endpoint to bind (default {DEFAULT_FPGA_ENDPOINT}; ipc://PATH also works)")
    p.add_argument("--config", metavar="FILE", help="TOML file of parameter overrides")
    p.add_argument("--q0", nargs=2, type=float, metavar=("Q1", "Q2"), default=None,
                   help="initial joint angles in rad (default: the rest pose, [robot] rest_x / rest_y)")
    p.add_argument("--interaction", default="none", metavar="PRESET",
                   help="patient hand model at the handle (model.interaction preset; default none)")
    p.add_argument("--quiet", action="store_true", help="do not print the serving line")
    p.add_argument("--parent-pid", type=int, metavar="PID",
                   help="exit when process PID stops being the parent (used by the fpga plant's spawn)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from drivers import check_joint_angles
    from itbot.cli import CliError
    from model.params import ParamError, load_params

    try:
        q0 = None if args.q0 is None else check_joint_angles(args.q0)
    except ValueError as exc:
        raise CliError(f"--q0 {args.q0[0]:g} {args.q0[1]:g}: {exc}") from None
    if not args.endpoint.startswith(("tcp://", "ipc://")):
        raise CliError(f"--endpoint {args.endpoint!r}: expected tcp://HOST:PORT or ipc://PATH")
    try:
        params = load_params(args.config)
    except ParamError as exc:
        raise CliError(str(exc)) from None
    from fpga_sim.process import serve

    try:
        return serve(args.endpoint, params, q0, args.interaction, quiet=args.quiet,
                     parent_pid=args.parent_pid)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
