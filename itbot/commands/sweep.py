"""`itbot sweep [FILE] [--plants N] [--seed S] [--scenario NAME ...] [--controller NAME ...]
[--workers N | --scheduler tcp://HOST:8786] [--out DIR]`: Monte Carlo robustness sweep (itbot/sweep.py,
docs/SWEEPS.md)."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="Monte Carlo sweep over plants, patients, faults and jitter, for "
                                     "several controllers and scenarios, on every core or a Dask cluster")
    p.add_argument("file", nargs="?", metavar="FILE", help="TOML sweep declaration (default: issue 16's "
                   "target sweep: masses +-20 %%, friction x0.5-2, kt +-10 %%, payload 0-0.5 kg, both "
                   "mountings, all patient presets)")
    p.add_argument("--plants", type=int, metavar="N",
                   help="plant samples (each runs every scenario x controller)")
    p.add_argument("--seed", type=int, metavar="S",
                   help="sweep seed (with the run number, it fixes every draw)")
    p.add_argument("--scenario", action="append", metavar="NAME", help="scenario (repeat for several)")
    p.add_argument("--controller", action="append", metavar="NAME",
                   help="fbc, fbc_dfk, literal (the scenario's own controller as plain FBC, FBC + DFK, "
                        "with the paper's literal covariances), a preset, or a TOML file with [controller] "
                        "(repeat)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="simulated seconds per run (default: the scenario's)")
    p.add_argument("--fidelity", metavar="ideal|full", help="default full")
    p.add_argument("--config", metavar="FILE", help="TOML of the nominal machine (physical sections, as for "
                   "itbot sim --config): the controller's model, around which the plants vary")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: every core)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask cluster of this scheduler, e.g. "
                   "tcp://HOST:8786 (needs the sweep extra: pip install 'itbot-rt[sweep]')")
    p.add_argument("--out", default="out/sweep", metavar="DIR", help="runs.csv, summary.md/json, sweep.json, "
                   "PNG figures (default out/sweep)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(handler=run)


def build_spec(args: argparse.Namespace) -> Any:
    """The itbot.sweep.SweepSpec of FILE with the flags applied; CliError for anything that cannot
    run. (Imports stay inside: `itbot --help` must not load numba.)"""
    from dataclasses import replace
    from pathlib import Path

    from itbot.cli import CliError
    from itbot.sweep import (
        DEFAULT_SPEC,
        SweepError,
        check_duration,
        check_fidelity,
        check_scenarios,
        check_spec,
        parse_spec,
        resolve_controllers,
    )
    from model.params import ParamError, load_params, read_toml

    try:
        spec = DEFAULT_SPEC
        if args.file:
            data = read_toml(args.file, "sweep file", SweepError)
            spec = parse_spec(data, DEFAULT_SPEC, Path(args.file).parent)
        changes = {}
        if args.plants is not None:
            if not 1 <= args.plants <= 10**7:
                raise SweepError(f"--plants {args.plants}: must be in [1, 10000000]")
            changes["plants"] = args.plants
        if args.seed is not None:
            if args.seed < 0:
                raise SweepError(f"--seed {args.seed}: must be >= 0")
            changes["seed"] = args.seed
        if args.scenario:
            changes["scenarios"] = check_scenarios(args.scenario)
        if args.controller:
            changes["controllers"] = resolve_controllers(args.controller)
        if args.duration is not None:
            changes["duration"] = check_duration(args.duration)
        if args.fidelity is not None:
            changes["fidelity"] = check_fidelity(args.fidelity)
        if args.config:
            nominal = load_params(args.config)
            changes["params"] = _overrides(nominal)
        if args.workers is not None and not 1 <= args.workers <= 1024:
            raise SweepError(f"--workers {args.workers}: must be in [1, 1024]")
        if args.workers is not None and args.scheduler:
            raise SweepError("--workers and --scheduler exclude each other (the cluster has its own workers)")
        return check_spec(replace(spec, **changes))
    except (SweepError, ParamError) as exc:
        raise CliError(str(exc)) from None


def _overrides(params: Any) -> dict[str, dict[str, Any]]:
    """ItbotParams -> {section: {field: value}} of what differs from the defaults."""
    from dataclasses import asdict

    from model.params import ItbotParams

    base, mine = asdict(ItbotParams()), asdict(params)
    return {s: {k: v for k, v in mine[s].items() if repr(v) != repr(base[s][k])} for s in mine
            if any(repr(v) != repr(base[s][k]) for k, v in mine[s].items())}


def connect_scheduler(address: str | None) -> Any:
    """The Dask client of --scheduler ADDRESS, or None without one; CliError when it does not answer."""
    from itbot.cli import CliError
    from itbot.sweep import SweepError, connect

    if not address:
        return None
    try:
        return connect(address)
    except SweepError as exc:
        raise CliError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from itbot.sweep import Progress, execute, write_results

    spec = build_spec(args)
    client = connect_scheduler(args.scheduler)
    try:
        where = (f"the Dask cluster at {args.scheduler}" if client
                 else f"{args.workers or 'every'} local worker(s)")
        if not args.quiet:
            print(f"[sweep] {spec.runs} runs ({spec.plants} plants x {len(spec.scenarios)} scenarios x "
                  f"{len(spec.controllers)} controllers) on {where}", file=sys.stderr, flush=True)
        progress = None if args.quiet else Progress(spec.runs).update
        rows = execute(spec, workers=args.workers, client=client, progress=progress)
    finally:
        if client is not None:
            client.close()
    out = Path(args.out)
    files = write_results(out, spec, rows)
    print((out / "summary.md").read_text())
    for f in files:
        print(f"wrote {f}", file=sys.stderr)
    return 0
