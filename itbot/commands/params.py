"""`itbot params [--config FILE] [--json] [--profiles] [--layouts] [--identify RUN.mcap]`: every
physical parameter with unit and source; `--profiles` lists the CAN drive profiles
(drivers.can.profiles) with their units, limits and quirks; `--layouts` every flat vector the
compiled kernels exchange, slot by slot (`wire.layout` declarations); `--identify` fits the
patient-effort estimate's gravity corrections to a recording of an unloaded pass (docs/THERAPY.md)."""

from __future__ import annotations

import argparse
from typing import Any

# The modules that declare flat layouts (docs/ARCHITECTURE.md "Flat layouts"), lower tiers first:
# a layout another of them imports is listed under the module that declares it.
LAYOUT_MODULES = ("wire.state", "model.arm", "model.actuation", "model.interaction", "rt_core.plant",
                  "rt_core.trajectory", "rt_core.state", "rt_core.safety", "rt_core.dfk", "rt_core.control",
                  "rt_core.effort", "rt_core.therapy", "fpga_sim.drive", "drivers.virtual", "itbot.sim")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("params", help="list physical parameters (unit, source); validate a TOML file")
    p.add_argument("--config", metavar="FILE", help="TOML file of overrides to validate and show")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--markdown", action="store_true", help="print the Markdown table of docs/PARAMETERS.md")
    p.add_argument("--identify", metavar="RUN.mcap",
                   help="fit the effort estimate's gravity corrections to a recording of an unloaded pass "
                        "(nobody on the handle, recorded with no [effort] corrections); prints an [effort] "
                        "table")
    p.add_argument("--profiles", action="store_true",
                   help="list the CAN drive profiles: units, torque limits, quirks, brake objects")
    p.add_argument("--layouts", action="store_true",
                   help="list the flat vectors the compiled kernels exchange: slot, width, unit, meaning")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import json

    from itbot.cli import CliError
    from model.params import ParamError, describe_params, load_params

    if args.identify:
        return _identify(args.identify, args.json)
    if args.profiles:
        from drivers.can.profiles import available_profiles, get_profile

        print("\n".join(get_profile(name).describe() for name in available_profiles()))
        return 0
    if args.layouts:
        return _print_layouts(args.json)
    try:
        params = load_params(args.config)
    except ParamError as exc:
        raise CliError(str(exc)) from None
    rows = describe_params(params)
    if args.json:
        keys = ("section", "name", "value", "unit", "source")
        print(json.dumps([dict(zip(keys, r, strict=True)) for r in rows]))
        return 0
    if args.markdown:
        print(markdown(rows), end="")
        print("\nPatient model (`model.interaction`, defaults of its `none` preset), patient-effort "
              "estimate (`rt_core.effort`) and therapy modes (`rt_core.therapy`; `source` ends with the "
              "range a configuration may set), docs/THERAPY.md: dataclasses of their modules; the last two "
              "are the `[effort]` and `[therapy]` sections of `itbot rt --config` (docs/DAEMON.md):\n")
        print(markdown(settings_rows()), end="")
        return 0
    for section, name, value, unit, source in rows:
        print(f"[{section}] {name:<22} {value!s:<22} {unit:<11} {source}")
    return 0


def settings_rows() -> list:
    """The non-machine settings with physical units: the patient model (its "none" preset's
    defaults, model.interaction), the patient-effort estimate (rt_core.effort) and the therapy
    modes (rt_core.therapy)."""
    from model.interaction import InteractionConfig
    from model.params import describe_fields
    from rt_core.effort import EffortConfig
    from rt_core.therapy import TherapyConfig

    return (describe_fields("interaction", InteractionConfig()) + describe_fields("effort", EffortConfig())
            + describe_fields("therapy", TherapyConfig()))


def declared_layouts() -> list[tuple[str, str, Any]]:
    """(module, name, layout) of every module-level `wire.layout.Layout` of LAYOUT_MODULES."""
    import importlib

    from wire.layout import Layout

    found, seen = [], set()
    for module in LAYOUT_MODULES:
        for name, value in vars(importlib.import_module(module)).items():
            if isinstance(value, Layout) and id(value) not in seen:
                seen.add(id(value))
                found.append((module, name, value))
    return found


def _print_layouts(as_json: bool) -> int:
    import json

    layouts = declared_layouts()
    if as_json:
        print(json.dumps([{"module": m, "name": n, "title": lay.title, "size": lay.size,
                           "fields": lay.describe()} for m, n, lay in layouts]))
        return 0
    for module, name, lay in layouts:
        print(f"{module}.{name}: {lay.title}, {lay.size} slots")
        for f in lay.describe():
            slots = str(f["offset"]) if f["width"] == 1 else f"{f['offset']}-{f['offset'] + f['width'] - 1}"
            print(f"  {slots:>9}  {f['name']:<14} {f['unit']:<12} {f['doc']}")
    return 0


def markdown(rows: list) -> str:
    """The parameter table as committed in docs/PARAMETERS.md (a test keeps the two equal)."""
    lines = ["| section | name | default | unit | source |", "|---|---|---|---|---|"]
    for section, name, value, unit, source in rows:
        shown = f"{value:.6g}" if isinstance(value, float) else str(value)
        lines.append(f"| {section} | {name} | {shown} | {unit} | {source} |")
    return "\n".join(lines) + "\n"


def _identify(path: str, as_json: bool) -> int:
    """`--identify`: the gravity corrections of `rt_core.effort.identify_gravity` from a recording."""
    import json
    from pathlib import Path

    from hmi.recording import read_recording
    from itbot.cli import CliError
    from rt_core.effort import identify_gravity

    if not Path(path).is_file():
        raise CliError(f"{path}: no such recording")
    rec = read_recording(path)
    if not rec.samples or "tau_patient" not in rec.samples[0]:
        raise CliError(f"{path}: no samples with tau_patient (an empty file, or a daemon older than it)")
    try:
        config = identify_gravity(rec.series("q_hat"), rec.series("tau_patient"))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    found = {"gravity_correction1": config.gravity_correction1,
             "gravity_correction2": config.gravity_correction2}
    if as_json:
        print(json.dumps(found))
    else:
        print("[effort]  # identified from " + path)
        for key, value in found.items():
            print(f"{key} = {value:.4f}  # N m")
    return 0
