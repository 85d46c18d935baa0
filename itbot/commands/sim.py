"""`itbot sim --scenario NAME [--fidelity ideal|full] [--duration S] [--config FILE] [--plant-config FILE]
[--patient PRESET] [--mode passive|assist|resistive [--bound M] [--damping N_S_M] [--force N]] [--json]
[--plot DIR] [--report DIR]`, or
`itbot sim --from-sweep DIR:RUN [--json] [--plot DIR]`."""

from __future__ import annotations

import argparse
import math
from typing import Any

from itbot.commands.hmi import add_therapy_options, therapy_request, therapy_text

SCENARIO_NAMES = ("paper-s1", "paper-s2", "paper-s3", "paper-s3-literal", "simple-task", "repetitive-task")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="offline closed-loop simulation of a scenario")
    p.add_argument("--scenario", metavar="NAME", help=f"one of: {', '.join(SCENARIO_NAMES)}")
    p.add_argument("--fidelity", default="full", metavar="ideal|full",
                   help="full: FPGA emulation, hall-only feedback (default); ideal: torque applied "
                        "directly, exact state (the paper's Simulink setting)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: scenario's)")
    p.add_argument("--config", metavar="FILE",
                   help="TOML of the machine the controller believes in (physical sections) and, in a "
                        "[controller] table, the controller replacing the scenario's (as itbot rt --config "
                        "and itbot tune's presets write it)")
    p.add_argument("--plant-config", metavar="FILE",
                   help="TOML of physical overrides for the simulated plant only, on top of --config's "
                        "machine: model mismatch (e.g. [robot] m1 = 2.15)")
    p.add_argument("--patient", metavar="PRESET",
                   help="the patient model on the handle instead of the scenario's: an interaction "
                        "preset (none, simple-task, repetitive-task, capable-patient, weak-patient, "
                        "spastic-patient; docs/THERAPY.md section 3)")
    add_therapy_options(p, "run the task in this therapy mode, as `itbot hmi run --mode` (default: passive; "
                           "settings and their bounds from --config's [therapy] table, docs/THERAPY.md)",
                        ("passive", "assist", "resistive"))
    p.add_argument("--from-sweep", metavar="DIR:RUN",
                   help="replay run RUN of the sweep whose results are in DIR (itbot sweep), exactly")
    p.add_argument("--json", action="store_true", help="print one JSON object of metrics")
    p.add_argument("--plot", metavar="DIR", help="write PNG figures into DIR")
    p.add_argument("--report", metavar="DIR", help="write the session report (PNG + Markdown) into DIR")
    p.set_defaults(handler=run)


def check_args(args: argparse.Namespace) -> None:
    """Every argument checked before anything runs or is written."""
    from itbot.cli import CliError

    if args.from_sweep is not None:
        given = [flag for flag, value in (("--scenario", args.scenario), ("--duration", args.duration),
                                          ("--config", args.config), ("--plant-config", args.plant_config),
                                          ("--patient", args.patient), ("--mode", args.therapy_mode),
                                          ("--bound", args.bound), ("--damping", args.damping),
                                          ("--force", args.force))
                 if value is not None]
        if given or args.fidelity != "full":
            drop = ", ".join(given) or "--fidelity"
            raise CliError(f"--from-sweep replays the run as the sweep ran it: drop {drop}")
        return
    if args.scenario is None:
        raise CliError("--scenario NAME (or --from-sweep DIR:RUN) is required")
    if args.scenario not in SCENARIO_NAMES:
        raise CliError(f"unknown scenario {args.scenario!r}; valid: {', '.join(SCENARIO_NAMES)}")
    if args.fidelity not in ("ideal", "full"):
        raise CliError(f"unknown fidelity {args.fidelity!r}; valid: ideal, full")
    if args.duration is not None and not (math.isfinite(args.duration) and 0 < args.duration <= 3600):
        raise CliError(f"--duration {args.duration}: must be a finite number of seconds in (0, 3600]")


def load_machines(config: str | None, plant_config: str | None) -> tuple[Any, Any, Any, Any]:
    """(controller's ItbotParams, plant's ItbotParams or None, ControllerConfig or None, TherapyConfig)
    from --config (physical sections, an optional [controller] and [therapy]) and --plant-config
    (physical only)."""
    from itbot.cli import CliError
    from model.params import ParamError, load_params, read_toml
    from rt_core.therapy import TherapyConfig
    from rtd.config import ConfigError, parse_config

    try:
        params, controller, therapy = load_params(None), None, TherapyConfig()
        if config is not None:
            data = read_toml(config, "config file", ConfigError)
            cfg = parse_config(data, config)
            params, therapy = cfg.params, cfg.therapy
            controller = cfg.controller if "controller" in data else None
        plant = load_params(plant_config, base=params) if plant_config is not None else None
    except (ConfigError, ParamError) as exc:
        raise CliError(str(exc)) from None
    if plant is not None and plant.timing != params.timing:
        raise CliError(f"--plant-config {plant_config}: [timing] must be the controller's "
                       "(one loop, one clock)")
    return params, plant, controller, therapy


def patient_model(name: str | None) -> Any:
    """The InteractionConfig of preset `name` (--patient), None for the scenario's own."""
    from itbot.cli import CliError
    from model.interaction import interaction_preset

    if name is None:
        return None
    try:
        return interaction_preset(name)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def therapy_settings(args: argparse.Namespace, therapy: Any) -> tuple[int, float, float, float] | None:
    """The task's therapy mode from --mode/--bound/--damping/--force, checked by the `[therapy]` table
    `therapy` (TherapyConfig) exactly as the daemon checks its `therapy` command; None without --mode."""
    from itbot.cli import CliError

    try:
        request = therapy_request(args)
        if request is None:
            return None
        return therapy.settings(request["mode"], request.get("bound"), request.get("damping"),
                                request.get("force"))
    except ValueError as exc:
        raise CliError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    check_args(args)
    import json
    import sys
    from pathlib import Path

    from itbot.cli import CliError
    from itbot.sim import SimError
    from rt_core.tasks import TaskError
    from rt_core.trajectory import TrajectoryError

    notes = []
    if args.from_sweep is not None:
        from itbot.sweep import SweepError, load_run, patient_of, simulate_case

        try:
            spec, number = load_run(args.from_sweep)
        except SweepError as exc:
            raise CliError(str(exc)) from None
        try:
            case, result, _ = simulate_case(spec, number, quiet=False)
        except SimError as exc:
            raise CliError(str(exc)) from None
        notes.append(f"run {number} of {args.from_sweep.rpartition(':')[0]}: plant {case.plant}, controller "
                     f"{case.label}, patient {patient_of(case)}"
                     + (f", hall fault {case.faults[0].kind} joint {case.faults[0].joint + 1} at "
                        f"{case.faults[0].t:.3f} s" if case.faults else ""))
    else:
        params, plant, controller, therapy = load_machines(args.config, args.plant_config)
        mode = therapy_settings(args, therapy)
        patient = patient_model(args.patient)
        from itbot.scenarios import run_scenario

        try:
            result, _ = run_scenario(args.scenario, args.fidelity, args.duration, params, quiet=False,
                                     plant_params=plant, controller=controller, interaction=patient,
                                     therapy_config=therapy, therapy=mode)
        except (TaskError, TrajectoryError, SimError) as exc:
            raise CliError(str(exc)) from None
        if patient is not None:
            notes.append(f"patient model: the {args.patient} preset (not the scenario's)")
        if plant is not None:
            notes.append(f"plant parameters from {args.plant_config} (the controller's model: "
                         f"{args.config or 'defaults'})")
    from itbot.sim import LOG_F, LOG_FHAT, LOG_FHAT_SD, LOG_Q, LOG_QREF, LOG_TAU, LOG_XY, LOG_XYREF

    result.notes[:0] = notes
    m = result.metrics()
    summary = {"scenario": result.scenario, "fidelity": result.fidelity, "controller": result.controller,
               "duration_s": round(float(result.t[-1]), 6), **m,
               "rtf": result.rtf, "notes": result.notes}
    if args.plot:
        from hmi.plots import plot_cartesian, plot_effort, plot_joint_tracking

        out = Path(args.plot)
        title = f"{result.scenario} ({result.fidelity}, {result.controller})"
        files = [plot_joint_tracking(out / f"{result.scenario}-{result.fidelity}-joints.png", result.t,
                                     result.col(LOG_Q), result.col(LOG_QREF), result.col(LOG_TAU), title),
                 plot_cartesian(out / f"{result.scenario}-{result.fidelity}-cartesian.png", result.t,
                                result.col(LOG_XY), result.col(LOG_XYREF), title)]
        if result.has_patient:
            files.append(plot_effort(out / f"{result.scenario}-{result.fidelity}-effort.png", result.t,
                                     result.col(LOG_FHAT), result.col(LOG_FHAT_SD), result.col(LOG_F),
                                     f"{title}: patient handle force", "true (patient model)"))
        summary["plots"] = [str(f) for f in files]
    if args.report:
        from hmi.session import write_report

        stem = f"{result.scenario}-{result.fidelity}-report"
        png, md, _ = write_report(result.session(), args.report, stem)
        summary["report"] = [str(png), str(md)]
    if args.json:
        print(json.dumps(_nan_to_null(summary)))
        return 0
    print(f"scenario {summary['scenario']}  fidelity {summary['fidelity']}  controller "
          f"{summary['controller']}  {summary['duration_s']:.3f} s simulated at {result.rtf:.0f}x real time")
    for note in result.notes:
        print(f"note: {note}")
    faults = ", ".join(m["faults"]) or "none"
    print(f"RT cycle: faults latched: {faults}; mode at the end: {m['final_mode']}")
    print(f"therapy mode: {therapy_text(m['therapy'])} (at the end)")
    from hmi.metrics import format_table

    print(format_table(m))
    ripple = m["ripple_rest_nm"]
    if all(math.isfinite(v) for v in ripple):
        print(f"torque ripple at rest (peak-to-peak above 5 Hz): {ripple[0]:.3f} / {ripple[1]:.3f} N m")
    for f in summary.get("plots", []) + summary.get("report", []):
        print(f"wrote {f}", file=sys.stderr)
    return 0


def _nan_to_null(value: Any) -> Any:
    """NaN (a metric that does not apply) as JSON null, not the non-standard NaN."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _nan_to_null(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nan_to_null(v) for v in value]
    return value
