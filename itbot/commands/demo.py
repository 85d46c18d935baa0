"""`itbot demo [--out DIR]`: the main demo on the built-in simulated plant (README's first command)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run a physiotherapy task on the simulated plant, print metrics, plot")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="where the figures go")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from itbot.commands import sim

    ns = argparse.Namespace(scenario="simple-task", fidelity="full", duration=None, config=None,
                            json=False, plot=args.out)
    return sim.run(ns)
