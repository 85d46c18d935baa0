"""Monte Carlo robustness sweeps: many plants, patients, sensor faults and timing jitter against a list
of controllers and scenarios, on every local core or on a Dask cluster (docs/SWEEPS.md).

A sweep is declared by a `SweepSpec` (a TOML file, `parse_spec`, plus command-line overrides). Plant
sample i draws everything random about it (plant parameters, patient preset and seed, a hall fault,
the jitter) from its own generator, `np.random.SeedSequence(seed, spawn_key=(i,))`, and is run
against every scenario x controller: a *run* is one (plant, scenario, controller), numbered
plant-major (`SweepSpec.case`). A run's result depends on (spec, run number) alone, so the results
are the same whatever the worker count or the scheduler, and any run is replayed from the resolved
spec (`sweep.json`, written with the results) and its number: `itbot sim --from-sweep DIR:RUN`.

Every run goes through `run_case`, the one place this module (and `itbot.tune`) calls the simulator.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from itbot.scenarios import SCENARIOS, SetpointJitter, run_scenario
from itbot.sim import HALL_FAULTS, HallFault, SimError, SimResult
from model.interaction import INTERACTION_PRESETS, interaction_preset
from model.params import DEFAULT_PARAMS, ItbotParams, ParamError, with_overrides
from rt_core import control
from rt_core.trajectory import Trajectory

PHYSICAL = ("robot", "joint1", "joint2", "amplifier")  # sections a plant may differ in ([timing] may not)
SCENARIO_CONTROLLERS = ("fbc", "fbc_dfk", "literal")
"""Controller names resolved per scenario: its own controller as plain FBC, as FBC + DFK, and with the
paper's literal covariances (P0 = Q = R = 10 I). The literal filter cannot settle from rest with the
torque off, so its runs enable with the scenario's own filter and switch while holding, as the
`paper-s3-literal` scenario does (itbot.scenarios)."""
PATIENT_SCENARIO = "scenario"  # patient preset name meaning "the scenario's own"
DISTRIBUTIONS = ("scale", "uniform", "choice", "value")


class SweepError(ValueError):
    """A sweep declaration that cannot run; one line naming the key and the rule."""


# ------------------------------------------------------------------ plant parameter distributions


@dataclass(frozen=True)
class Distribution:
    """How one plant parameter is drawn: `scale` a uniform factor on the nominal value, `uniform` a
    uniform value, `choice` one of the listed values, `value` a fixed value."""

    kind: str
    values: tuple[Any, ...]

    def draw(self, rng: np.random.Generator, nominal: Any) -> Any:
        if self.kind == "scale":
            return float(nominal * rng.uniform(*self.values))
        if self.kind == "uniform":
            return float(rng.uniform(*self.values))
        if self.kind == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        return self.values[0]

    def corners(self, nominal: Any) -> list[Any]:
        """The extreme values it can take (for checking the spec before anything runs)."""
        if self.kind == "scale":
            return [nominal * v for v in self.values]
        return list(self.values)


def _nominal(p: ItbotParams, section: str, name: str) -> Any:
    obj = getattr(p, section)
    if (section, name) == ("robot", "I1"):
        return obj.inertia1
    if (section, name) == ("robot", "I2"):
        return obj.inertia2
    return getattr(obj, name)


def _sweepable(section: str) -> dict[str, Any]:
    """Fields of a parameter section a sweep may vary: the float ones, and the mounting."""
    obj = getattr(DEFAULT_PARAMS, section)
    return {f.name: f for f in fields(obj) if isinstance(getattr(obj, f.name), float) or f.name == "mounting"}


def parameter_names() -> list[str]:
    """Every name a sweep's [plant] table accepts: `section.field`, and `joints.field` for both
    joints (drawn independently)."""
    names = [f"{s}.{n}" for s in PHYSICAL for n in _sweepable(s)]
    return names + [f"joints.{n}" for n in _sweepable("joint1")]


def _targets(name: str) -> list[tuple[str, str]]:
    section, _, key = name.partition(".")
    return [("joint1", key), ("joint2", key)] if section == "joints" else [(section, key)]


def _unit(section: str, name: str) -> str:
    return _sweepable(section)[name].metadata.get("unit", "-")


def parse_distribution(name: str, value: Any) -> Distribution:
    where = f"[plant] {name}"
    if not isinstance(value, dict) or len(value) != 1 or next(iter(value)) not in DISTRIBUTIONS:
        raise SweepError(f"{where}: must be a table with one of {', '.join(DISTRIBUTIONS)}, e.g. "
                         f"{{scale = [0.8, 1.2]}}")
    kind, arg = next(iter(value.items()))
    is_mounting = name.endswith(".mounting")
    if kind == "value":
        arg = [arg]
    if not isinstance(arg, list):
        raise SweepError(f"{where} {kind} = {arg!r}: must be a list")
    if kind in ("scale", "uniform"):
        if is_mounting:
            raise SweepError(f"{where}: the mounting is drawn with choice = [\"vertical\", \"horizontal\"]")
        if len(arg) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                    and math.isfinite(v) for v in arg):
            raise SweepError(f"{where} {kind} = {arg!r}: must be [low, high], two finite numbers")
        if arg[0] > arg[1]:
            raise SweepError(f"{where} {kind} = {arg!r}: empty range (low > high)")
        return Distribution(kind, (float(arg[0]), float(arg[1])))
    if not arg:
        raise SweepError(f"{where} {kind} = []: empty, nothing to draw from")
    for v in arg:
        ok = v in ("vertical", "horizontal") if is_mounting else (
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
        if not ok:
            raise SweepError(f"{where} {kind}: {v!r} is not a valid value of this parameter")
    return Distribution(kind, tuple(v if is_mounting else float(v) for v in arg))


# ------------------------------------------------------------------ the sweep declaration


@dataclass(frozen=True)
class SweepSpec:
    """Everything a sweep runs; the results depend on this and the run numbers only."""

    seed: int = 0
    plants: int = 100
    scenarios: tuple[str, ...] = ("paper-s3", "simple-task")
    controllers: tuple[tuple[str, dict[str, Any] | None], ...] = (
        ("fbc", None), ("fbc_dfk", None), ("literal", None))
    """(label, ControllerConfig fields) pairs; None: a scenario controller (SCENARIO_CONTROLLERS)."""
    fidelity: str = "full"
    duration: float | None = None  # s; None: each scenario's own (paper 20 s, simple task 8 s)
    params: dict[str, dict[str, Any]] = field(default_factory=dict)  # the nominal machine: overrides
    plant: tuple[tuple[str, Distribution], ...] = ()
    patients: tuple[str, ...] = (PATIENT_SCENARIO,)
    fault_probability: float = 0.0
    fault_kinds: tuple[str, ...] = HALL_FAULTS
    stuck_duration: tuple[float, float] = (0.01, 0.2)  # s
    missing_counts: tuple[int, int] = (1, 3)
    jitter_mean: tuple[float, float] = (0.0, 0.0)  # s, drawn per plant

    @property
    def nominal(self) -> ItbotParams:
        return with_overrides(ItbotParams(), self.params)

    @property
    def runs(self) -> int:
        return self.plants * len(self.scenarios) * len(self.controllers)

    def controller(self, index: int, scenario: str) -> control.ControllerConfig:
        label, config = self.controllers[index]
        if config is not None:
            return control.ControllerConfig(**{k: tuple(v) if isinstance(v, list) else v
                                               for k, v in config.items()})
        own = SCENARIOS[scenario].controller()
        if label == "fbc":
            return own.with_changes(kind="fbc")
        if label == "fbc_dfk":
            return own.with_changes(kind="fbc_dfk")
        return own.with_changes(kind="fbc_dfk").with_covariances_of(control.PRESETS["paper"])

    def case(self, run: int) -> Case:
        """Run number -> what to simulate (plant-major: all scenarios x controllers of plant 0 first)."""
        if not 0 <= run < self.runs:
            raise SweepError(f"run {run} does not exist: this sweep has runs 0..{self.runs - 1}")
        per_plant = len(self.scenarios) * len(self.controllers)
        plant, rest = divmod(run, per_plant)
        s, c = divmod(rest, len(self.controllers))
        draw = self.draw_plant(plant)
        scenario = self.scenarios[s]
        faults = ()
        if draw["fault"]:
            kind, joint, frac, value = draw["fault"]
            t = frac * (self.duration or _scenario_duration(scenario, json.dumps(self.params)))
            faults = (HallFault(joint, kind, t, duration=value) if kind == "stuck"
                      else HallFault(joint, kind, t, counts=int(value)),)
        label = self.controllers[c][0]
        literal = label == "literal" and self.controllers[c][1] is None
        return Case(run, plant, scenario, label, self.controller(c, scenario), draw, faults,
                    SCENARIOS[scenario].controller() if literal else None)

    def draw_plant(self, plant: int) -> dict[str, Any]:
        """Everything random about plant sample `plant`, from its own generator, in a fixed order."""
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(plant,)))
        nominal = self.nominal
        values: dict[str, Any] = {}
        for name, dist in sorted(self.plant):
            for section, key in _targets(name):
                values[f"{section}.{key}"] = dist.draw(rng, _nominal(nominal, section, key))
        patient = self.patients[int(rng.integers(len(self.patients)))]
        patient_seed = int(rng.integers(2**31))
        fault = None
        if rng.random() < self.fault_probability:
            kind = self.fault_kinds[int(rng.integers(len(self.fault_kinds)))]
            joint = int(rng.integers(2))
            frac = float(rng.uniform(0.1, 0.9))
            value = (float(rng.uniform(*self.stuck_duration)) if kind == "stuck"
                     else int(rng.integers(self.missing_counts[0], self.missing_counts[1] + 1)))
            fault = (kind, joint, frac, value)
        jitter = float(rng.uniform(*self.jitter_mean))
        return {"plant": values, "patient": patient, "patient_seed": patient_seed, "fault": fault,
                "jitter_mean": jitter, "jitter_seed": int(rng.integers(2**31))}

    def plant_params(self, values: dict[str, Any]) -> ItbotParams:
        overrides: dict[str, dict[str, Any]] = {s: dict(v) for s, v in self.params.items()}
        for name, value in values.items():
            section, key = name.split(".")
            overrides.setdefault(section, {})[key] = value
        return with_overrides(ItbotParams(), overrides)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["plant"] = [[name, dist.kind, list(dist.values)] for name, dist in self.plant]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SweepSpec:
        d = dict(d)
        d["plant"] = tuple((name, Distribution(kind, tuple(values))) for name, kind, values in d["plant"])
        d["controllers"] = tuple((label, config) for label, config in d["controllers"])
        for key in ("scenarios", "patients", "fault_kinds", "stuck_duration", "missing_counts",
                    "jitter_mean"):
            d[key] = tuple(d[key])
        return cls(**d)


@functools.lru_cache(maxsize=64)
def _scenario_duration(name: str, params_json: str) -> float:
    """A scenario's own length (s) on the nominal machine (`SweepSpec.params` as JSON)."""
    from itbot.scenarios import reference

    params = with_overrides(ItbotParams(), json.loads(params_json))
    return float(reference(SCENARIOS[name], None, params).t[-1])


@dataclass(frozen=True)
class Case:
    """One run: a plant sample against one scenario and one controller."""

    run: int
    plant: int
    scenario: str
    label: str
    controller: control.ControllerConfig
    draw: dict[str, Any]
    faults: tuple[HallFault, ...]
    enable_with: control.ControllerConfig | None = None  # the session enables with this, then switches


ISSUE16_PLANTS = (
    ("robot.m1", Distribution("scale", (0.8, 1.2))), ("robot.m2", Distribution("scale", (0.8, 1.2))),
    ("robot.I1", Distribution("scale", (0.8, 1.2))), ("robot.I2", Distribution("scale", (0.8, 1.2))),
    ("robot.payload", Distribution("uniform", (0.0, 0.5))),
    ("robot.mounting", Distribution("choice", ("vertical", "horizontal"))),
    ("joints.viscous_friction", Distribution("scale", (0.5, 2.0))),
    ("joints.coulomb_friction", Distribution("scale", (0.5, 2.0))),
    ("joints.kt", Distribution("scale", (0.9, 1.1))),
)
"""The default plant variation: issue 16's target sweep (masses and link inertias +-20 %, friction
x0.5-2, kt +-10 %, payload 0-0.5 kg, both mountings)."""

DEFAULT_SPEC = SweepSpec(plant=ISSUE16_PLANTS, patients=tuple(INTERACTION_PRESETS))

_TOP_KEYS = {"seed", "plants", "scenarios", "controllers", "fidelity", "duration", "plant", "patient",
             "faults", "jitter"}


def parse_spec(data: dict[str, Any], base: SweepSpec = DEFAULT_SPEC,
               config_dir: Path | None = None) -> SweepSpec:
    """A SweepSpec from a decoded TOML sweep file (keys missing from it keep `base`'s values)."""
    from model.params import check_table

    check_table("sweep", data, _TOP_KEYS, SweepError)
    changes: dict[str, Any] = {}
    if "seed" in data:
        changes["seed"] = _whole(data["seed"], "seed", 0, 2**63 - 1)
    if "plants" in data:
        changes["plants"] = _whole(data["plants"], "plants", 1, 10**7)
    if "scenarios" in data:
        changes["scenarios"] = check_scenarios(_strings(data["scenarios"], "scenarios"))
    if "controllers" in data:
        changes["controllers"] = resolve_controllers(_strings(data["controllers"], "controllers"), config_dir)
    if "fidelity" in data:
        changes["fidelity"] = check_fidelity(data["fidelity"])
    if "duration" in data:
        changes["duration"] = check_duration(data["duration"])
    if "plant" in data:
        table = data["plant"]
        check_table("plant", table, set(parameter_names()), SweepError)
        changes["plant"] = tuple((name, parse_distribution(name, v)) for name, v in table.items())
    if "patient" in data:
        check_table("patient", data["patient"], {"presets"}, SweepError)
        presets = _strings(data["patient"].get("presets", []), "[patient] presets")
        changes["patients"] = check_patients(presets)
    if "faults" in data:
        faults = data["faults"]
        check_table("faults", faults, {"probability", "kinds", "stuck_duration", "missing_counts"},
                    SweepError)
        if "probability" in faults:
            changes["fault_probability"] = _number(faults["probability"], "[faults] probability", 0.0, 1.0)
        if "kinds" in faults:
            kinds = _strings(faults["kinds"], "[faults] kinds")
            for k in kinds:
                if k not in HALL_FAULTS:
                    raise SweepError(f"[faults] kinds: {k!r} is not a hall fault; valid: "
                                     f"{', '.join(HALL_FAULTS)}")
            changes["fault_kinds"] = kinds
        if "stuck_duration" in faults:
            changes["stuck_duration"] = _range(faults["stuck_duration"], "[faults] stuck_duration", 1e-3,
                                               60.0)
        if "missing_counts" in faults:
            lo, hi = _range(faults["missing_counts"], "[faults] missing_counts", 1, 1000)
            if lo != int(lo) or hi != int(hi):
                raise SweepError("[faults] missing_counts: must be whole numbers")
            changes["missing_counts"] = (int(lo), int(hi))
    if "jitter" in data:
        check_table("jitter", data["jitter"], {"mean"}, SweepError)
        mean = data["jitter"].get("mean", [0.0, 0.0])
        changes["jitter_mean"] = _range(mean if isinstance(mean, list) else [mean, mean], "[jitter] mean",
                                        0.0, 0.5e-3)
    return check_spec(replace(base, **changes))


def check_spec(spec: SweepSpec) -> SweepSpec:
    """Refuse a spec whose plants are impossible machines (e.g. a negative friction at a corner of a
    range), before anything runs."""
    nominal = spec.nominal
    for name, dist in spec.plant:
        for section, key in _targets(name):
            for value in dist.corners(_nominal(nominal, section, key)):
                try:
                    spec.plant_params({f"{section}.{key}": value})
                except (ParamError, TypeError) as exc:
                    raise SweepError(f"[plant] {name}: {exc}") from None
    return spec


def _whole(value: Any, where: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise SweepError(f"{where} = {value!r}: must be a whole number in [{lo}, {hi}]")
    return value


def _number(value: Any, where: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and lo <= value <= hi):
        raise SweepError(f"{where} = {value!r}: must be a number in [{lo:g}, {hi:g}]")
    return float(value)


def _range(value: Any, where: str, lo: float, hi: float) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise SweepError(f"{where} = {value!r}: must be [low, high]")
    a, b = (_number(v, where, lo, hi) for v in value)
    if a > b:
        raise SweepError(f"{where} = {value!r}: empty range (low > high)")
    return a, b


def _strings(value: Any, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise SweepError(f"{where} = {value!r}: must be a non-empty list of names")
    return tuple(value)


def check_scenarios(names: Sequence[str]) -> tuple[str, ...]:
    for n in names:
        if n not in SCENARIOS:
            raise SweepError(f"unknown scenario {n!r}; valid: {', '.join(SCENARIOS)}")
    return tuple(dict.fromkeys(names))


def check_patients(names: Sequence[str]) -> tuple[str, ...]:
    valid = (PATIENT_SCENARIO, *INTERACTION_PRESETS)
    for n in names:
        if n not in valid:
            raise SweepError(f"[patient] presets: unknown preset {n!r}; valid: {', '.join(valid)}")
    return tuple(names)


def check_fidelity(value: Any) -> str:
    if value not in ("ideal", "full"):
        raise SweepError(f"fidelity = {value!r}: must be 'ideal' or 'full'")
    return value


def check_duration(value: Any) -> float:
    return _number(value, "duration", 0.01, 3600.0)


def resolve_controllers(names: Sequence[str], config_dir: Path | None = None
                        ) -> tuple[tuple[str, dict[str, Any] | None], ...]:
    """Controller names -> (label, fixed ControllerConfig fields or None for a scenario controller):
    `fbc`, `fbc_dfk`, `literal` (per scenario), a preset of rt_core.control, or a TOML file with a
    [controller] table (as `itbot rt --config` reads it; relative to `config_dir`)."""
    out = []
    for name in names:
        if name in SCENARIO_CONTROLLERS:
            out.append((name, None))
        elif name in control.PRESETS:
            out.append((name, asdict(control.PRESETS[name])))
        else:
            out.append((name, asdict(load_controller_file(Path(config_dir or ".") / name))))
    if len({label for label, _ in out}) != len(out):
        raise SweepError(f"controllers = {list(names)!r}: each controller may appear once")
    return tuple(out)


def load_controller_file(path: Path) -> control.ControllerConfig:
    """The [controller] table of a TOML file (a preset `itbot tune` wrote, or an `itbot rt` config)."""
    from model.params import read_toml
    from rtd.config import ConfigError, controller_from_mapping

    valid = f"{', '.join(SCENARIO_CONTROLLERS)}, a preset ({', '.join(control.PRESETS)}) or a TOML file"
    if not path.suffix == ".toml":
        raise SweepError(f"controller {str(path)!r}: unknown; valid: {valid}")
    try:
        data = read_toml(path, "controller file", ConfigError)
        return controller_from_mapping(data.get("controller", {}))[0]
    except ConfigError as exc:
        raise SweepError(f"controller {str(path)!r}: {exc}") from None


# ------------------------------------------------------------------ one run


METRIC_COLUMNS = (
    ("mae j1 [rad]", "mae_rad", 0), ("mae j2 [rad]", "mae_rad", 1),
    ("max err j1 [rad]", "max_abs_err_rad", 0), ("max err j2 [rad]", "max_abs_err_rad", 1),
    ("cart mae [m]", "cart_mae_m", None), ("cart max err [m]", "cart_max_err_m", None),
    ("ripple j1 [N m]", "ripple_rest_nm", 0), ("ripple j2 [N m]", "ripple_rest_nm", 1),
)
TIMING_COLUMNS = ("rtf [-]", "wall [s]")  # how fast it ran: not part of the result's identity
_NO_METRICS = {"mae_rad": [math.nan] * 2, "max_abs_err_rad": [math.nan] * 2, "cart_mae_m": math.nan,
               "cart_max_err_m": math.nan, "ripple_rest_nm": [math.nan] * 2, "saturated_cycles": [0, 0]}
# the metric columns of a run whose session faulted before its task started (nothing tracked)


def patient_of(case: Case) -> str:
    """The patient preset a case runs with (PATIENT_SCENARIO resolved to the scenario's own)."""
    patient = case.draw["patient"]
    return SCENARIOS[case.scenario].interaction if patient == PATIENT_SCENARIO else patient


def simulate_case(spec: SweepSpec, run: int, quiet: bool = True) -> tuple[Case, SimResult, Trajectory]:
    """Simulate run `run` of `spec`: the one call into the simulator of sweeps, tuning and replays."""
    case = spec.case(run)
    draw = case.draw
    preset = patient_of(case)
    inter = interaction_preset("none") if preset == "none" else interaction_preset(preset,
                                                                                  seed=draw["patient_seed"])
    jitter = SetpointJitter(draw["jitter_mean"], draw["jitter_seed"]) if draw["jitter_mean"] > 0 else None
    result, traj = run_scenario(case.scenario, spec.fidelity, spec.duration, spec.nominal, quiet,
                                plant_params=spec.plant_params(draw["plant"]), controller=case.controller,
                                interaction=inter, hall_faults=case.faults, jitter=jitter,
                                enable_with=case.enable_with)
    return case, result, traj


def run_case(spec: SweepSpec, run: int) -> dict[str, Any]:
    """Simulate run `run` of `spec` and return its row (columns with their units)."""
    start = time.perf_counter()
    try:
        case, result, _ = simulate_case(spec, run)
        m, faults, rtf = result.metrics(), result.faults, result.rtf
    except SimError as exc:  # the session faulted before its task: a result, not a crash of the sweep
        case, m, rtf = spec.case(run), _NO_METRICS, math.nan
        faults = exc.faults or [(math.nan, "NOT_STARTED", 0)]
    nominal = spec.nominal
    draw = case.draw
    wall = time.perf_counter() - start
    row: dict[str, Any] = {"run": run, "plant": case.plant, "scenario": case.scenario,
                           "controller": case.label, "patient": patient_of(case),
                           "patient seed": draw["patient_seed"]}
    for name, value in draw["plant"].items():
        section, key = name.split(".")
        row[f"{name} [{_unit(section, key)}]"] = value
    fault = case.faults[0] if case.faults else None
    row["hall fault"] = f"{fault.kind} j{fault.joint + 1}" if fault else ""
    row["hall fault t [s]"] = fault.t if fault else math.nan
    row["jitter mean [s]"] = draw["jitter_mean"]
    for column, key, j in METRIC_COLUMNS:
        row[column] = float(m[key] if j is None else m[key][j])
    dt = nominal.timing.rt_dt
    row["sat j1 [s]"], row["sat j2 [s]"] = (c * dt for c in m["saturated_cycles"])
    row["faults [-]"] = len(faults)
    row["first fault"] = f"{faults[0][1]} j{faults[0][2]} at {faults[0][0]:.3f} s" if faults else ""
    row["rtf [-]"] = rtf
    row["wall [s]"] = wall
    return row


def run_chunk(spec: SweepSpec, runs: Sequence[int]) -> list[dict[str, Any]]:
    """Rows of several runs: the unit of work handed to a worker (fewer, larger tasks)."""
    return [run_case(spec, r) for r in runs]


def warm_up(spec: SweepSpec) -> None:
    """Load (or compile, once, into the on-disk cache) the simulator's kernels in this process: a
    0.1 s run of the first case. Workers call it once, so no run's timing includes the compile."""
    first = spec.case(0)
    run_scenario(first.scenario, spec.fidelity, 0.1, spec.nominal, controller=first.controller,
                 enable_with=first.enable_with)


# ------------------------------------------------------------------ execution


class Progress:
    """Runs done, rate and ETA on stderr: redrawn in place on a terminal, a line every few seconds
    otherwise (logs, CI)."""

    def __init__(self, total: int, stream: Any = None, every: float = 5.0) -> None:
        self.total = total
        self.stream = stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.every = every
        self.start = time.perf_counter()
        self.last = -math.inf
        self.done = 0

    def update(self, n: int) -> None:
        self.done += n
        now = time.perf_counter()
        if self.done < self.total and now - self.last < (0.2 if self.tty else self.every):
            return
        self.last = now
        elapsed = now - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        text = (f"[sweep] {self.done}/{self.total} runs  {rate:.1f} runs/s  "
                f"ETA {_clock(eta)}  elapsed {_clock(elapsed)}")
        end = "\n" if not self.tty or self.done >= self.total else ""
        print(("\r" if self.tty else "") + text, end=end, file=self.stream, flush=True)


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    m, s = divmod(int(round(seconds)), 60)
    return f"{m // 60}:{m % 60:02d}:{s:02d}" if m >= 60 else f"{m}:{s:02d}"


def chunks(runs: Sequence[int], workers: int) -> list[list[int]]:
    """Runs in consecutive chunks whose count is a multiple of the worker count (at least 32 per
    worker, at most 16 runs each) and whose sizes differ by at most one run, so the workers finish
    together: a chunk's few ms of dispatch against the tail of a worker still running its last chunk
    while the other idles (with 8 chunks per worker, 7 % of a 200-run batch on 2 workers)."""
    n, w = len(runs), max(workers, 1)
    count = min(n, w * max(32, math.ceil(n / (16 * w))))
    return [list(runs[k * n // count:(k + 1) * n // count]) for k in range(count)]




DASK_QUIET: dict[str, Any] = {
    # the statistical profiler: samples every thread's stack every 10 ms for the dashboard
    "distributed.worker.profile.enabled": False,
    # GIL contention polled every 1 ms (when gilknocker is installed)
    "distributed.admin.system-monitor.gil.enabled": False,
    # psutil CPU / memory / network / disk counters for the dashboard, every 500 ms
    "distributed.admin.system-monitor.interval": "2s",
    # memory-limit checks every 100 ms; a run's memory does not grow
    "distributed.worker.memory.monitor-interval": "1s",
    # event-loop health check every 20 ms (it warns only after 3 s blocked)
    "distributed.admin.tick.interval": "500ms",
}
"""Dask settings for sweeps (documented `distributed` configuration keys): each turns off or slows a
periodic service of the worker, nanny, scheduler and client processes that the dashboard uses and
a sweep does not; together they cost each worker ~60 % of its task's CPU time on a loaded 2-core
machine (docs/BENCHMARKS.md "Why Dask was slower"). A worker reads its configuration when it starts:
`local_dask_cluster` starts its workers with these; workers of a remote cluster take them from
their own environment (docs/SWEEPS.md "Where it runs")."""


@contextlib.contextmanager
def local_dask_cluster(workers: int, config: dict[str, Any] | None = None) -> Iterator[Any]:
    """A Client of a Dask LocalCluster of `workers` single-threaded worker processes on loopback
    (no dashboard), started with `config` (default DASK_QUIET): what `itbot bench sweep` compares
    with the local worker pool."""
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set(DASK_QUIET if config is None else config), \
            LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address=None) as cluster, \
            Client(cluster, set_as_default=False) as client:
        yield client


def connect(address: str, timeout: float = 5.0) -> Any:
    """A dask.distributed Client of the scheduler at `address` (its own event loop configured with
    DASK_QUIET); SweepError (one line) when it does not answer within `timeout` s or the address is
    not a scheduler address."""
    if "://" not in address:
        raise SweepError(f"--scheduler {address!r}: must be a scheduler address such as tcp://HOST:8786")
    try:
        import dask
        from distributed import Client
    except ImportError:
        raise SweepError("--scheduler needs dask.distributed: pip install 'itbot-rt[sweep]'") from None
    try:
        with dask.config.set(DASK_QUIET):
            return Client(address, timeout=f"{timeout}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        first_line = str(exc).splitlines()[0] if str(exc) else ""
        raise SweepError(f"the Dask scheduler at {address} does not answer: "
                         f"{exc.__class__.__name__}: {first_line}") from None


def dask_slots(client: Any) -> int:
    """How many runs the cluster of `client` executes at once: its workers' threads, summed (a worker
    started with --nthreads 2 runs two chunks at a time); at least 1."""
    return max(sum(client.nthreads().values()), 1)


class Workers:
    """Where runs execute: this process (1 worker), a pool of local processes, or the Dask cluster of
    `client`; opened once and used for many batches (`itbot tune` runs one batch per trial), so the
    workers start and load the kernels once."""

    def __init__(self, workers: int | None = None, client: Any = None) -> None:
        self.client = client
        self.workers = (dask_slots(client) if client is not None else workers or os.cpu_count() or 1)
        self._pool: Any = None
        self._warm = False

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def run(self, spec: SweepSpec, runs: Sequence[int],
            progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
        """The rows of `runs`, in run order."""
        if not self._warm:
            warm_up(spec)  # compiles into the on-disk cache at most once, here, before any worker loads it
        parts = chunks(runs, self.workers)
        if self.client is not None:
            done = self._dask(spec, parts)
        elif self.workers == 1:
            done = (run_chunk(spec, part) for part in parts)
        else:
            done = self._local(spec, parts)
        self._warm = True
        rows = []
        for part in done:
            rows += part
            if progress:
                progress(len(part))
        return sorted(rows, key=lambda r: r["run"])

    def _local(self, spec: SweepSpec, parts: list[list[int]]) -> Iterator[list[dict[str, Any]]]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if self._pool is None:
            # spawn: each worker starts clean, inherits the environment (ITBOT_CACHE_DIR: the same
            # cache) and loads the kernels from the on-disk cache, as a Dask worker does; none of them
            # compiles, and none of their runs' timings includes the load (warm_up at start).
            ctx = multiprocessing.get_context("spawn")
            self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=warm_up,
                                             initargs=(spec,))
        futures = [self._pool.submit(run_chunk, spec, part) for part in parts]
        for fut in as_completed(futures):
            yield fut.result()

    def _dask(self, spec: SweepSpec, parts: list[list[int]]) -> Iterator[list[dict[str, Any]]]:
        from distributed import as_completed

        if not self._warm:
            self.client.run(warm_up, spec)
        futures = self.client.map(run_chunk, [spec] * len(parts), parts, pure=False)
        for fut in as_completed(futures, loop=self.client.loop):
            yield fut.result()


def execute(spec: SweepSpec, runs: Iterable[int] | None = None, workers: int | None = None,
            client: Any = None, progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """The rows of `runs` (default all) in run order, computed locally or on the Dask `client`."""
    with Workers(workers, client) as pool:
        return pool.run(spec, list(range(spec.runs) if runs is None else runs), progress)


# ------------------------------------------------------------------ results


def write_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    """One line per run; the header is the union of columns in first-seen order (plants may differ
    in which parameters they draw only when the spec changes, so normally every row has all)."""
    import csv

    columns = list(dict.fromkeys(k for row in rows for k in row))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})
    return path


SUMMARY_METRICS = tuple(c for c, _, _ in METRIC_COLUMNS) + ("sat j1 [s]", "sat j2 [s]")


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (scenario, controller): runs, median / p95 / max of every metric (NaN where a metric does
    not apply, e.g. the ripple at rest of a reference that never rests, or no run started), runs with
    a safety fault, runs that latched one before their task started (no metrics: the statistics are
    over the others) and runs whose torque saturated at all."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["scenario"], row["controller"]), []).append(row)
    out = []
    for (scenario, label), group in groups.items():
        entry: dict[str, Any] = {"scenario": scenario, "controller": label, "runs": len(group)}
        for metric in SUMMARY_METRICS:
            x = np.array([r[metric] for r in group], dtype=float)
            x = x[np.isfinite(x)]
            entry[metric] = ((float(np.median(x)), float(np.percentile(x, 95)), float(x.max())) if x.size
                             else (math.nan, math.nan, math.nan))
        entry["runs with faults"] = sum(r["faults [-]"] > 0 for r in group)
        entry["runs not started"] = sum(math.isnan(r["mae j1 [rad]"]) for r in group)
        entry["saturated runs"] = sum(r["sat j1 [s]"] + r["sat j2 [s]"] > 0 for r in group)
        started = [r for r in group if not math.isnan(r["mae j1 [rad]"])]
        worst = max(started, key=lambda r: max(r["mae j1 [rad]"], r["mae j2 [rad]"]), default=None)
        entry["worst run"] = None if worst is None else worst["run"]
        out.append(entry)
    return out


def summary_markdown(summary: list[dict[str, Any]], out_dir: str) -> str:
    """The summary as Markdown: per scenario, a row per metric (unit in its name) with median / p95 /
    max per controller, then faults, saturation and the replay command of each controller's worst
    run (largest joint MAE). Metrics that do not apply to a scenario (no rest: no ripple) are left out."""
    lines = []
    for scenario in dict.fromkeys(e["scenario"] for e in summary):
        entries = [e for e in summary if e["scenario"] == scenario]
        head = " | ".join(f"{e['controller']} median / p95 / max" for e in entries)
        lines += [f"### {scenario} ({entries[0]['runs']} plants)", "", f"| metric | {head} |",
                  "|---|" + "---|" * len(entries)]
        for metric in SUMMARY_METRICS:
            if all(math.isnan(e[metric][0]) for e in entries):
                continue
            cells = " | ".join(" / ".join(f"{v:.3g}" for v in e[metric]) if math.isfinite(e[metric][0])
                               else "—" for e in entries)
            lines.append(f"| {metric} | {cells} |")
        faulted = " | ".join(str(e["runs with faults"]) for e in entries)
        saturated = " | ".join(str(e["saturated runs"]) for e in entries)
        not_started = " | ".join(str(e["runs not started"]) for e in entries)
        lines.append(f"| runs with safety faults [-] | {faulted} |")
        lines.append(f"| of them, faulted before the task started [-] | {not_started} |")
        lines.append(f"| runs with saturated torque [-] | {saturated} |")
        worst = " | ".join("—" if e["worst run"] is None else f"`{out_dir}:{e['worst run']}`"
                           for e in entries)
        lines.append(f"| worst MAE run | {worst} |")
        lines.append("")
    lines.append(f"Replay a run: `itbot sim --from-sweep {out_dir}:RUN` (RUN from runs.csv). Safety faults: "
                 "what the RT cycle latched in the run (the daemon's cycle, the scenario's limits); a run "
                 "that faulted before its task started (settling, enable, the hold before the task) has no "
                 "tracking metrics, so the statistics are over the others; — : no run to measure.")
    return "\n".join(lines) + "\n"


def plot_distributions(path: Path, rows: list[dict[str, Any]], scenario: str) -> Path | None:
    """Box plots per controller of the run metrics of one scenario: joint MAE and max error in
    degrees, Cartesian max error in mm, torque ripple at rest in N m (log scale: controllers differ
    by orders of magnitude), each controller labelled with how many of its runs started their task
    (the others have no metrics). None, and no file, when no run of the scenario has a metric (none
    started its task)."""
    from hmi import units
    from hmi.plots import _save, plt

    group = [r for r in rows if r["scenario"] == scenario]
    labels = list(dict.fromkeys(r["controller"] for r in group))
    panels = [("mae j1 [rad]", "joint 1 MAE", units.JOINT_ERROR.unit, units.DEG_PER_RAD),
              ("mae j2 [rad]", "joint 2 MAE", units.JOINT_ERROR.unit, units.DEG_PER_RAD),
              ("max err j1 [rad]", "joint 1 max |error|", units.JOINT_ERROR.unit, units.DEG_PER_RAD),
              ("max err j2 [rad]", "joint 2 max |error|", units.JOINT_ERROR.unit, units.DEG_PER_RAD),
              ("cart max err [m]", "Cartesian max |error|", units.CARTESIAN_ERROR.unit, units.MM_PER_M),
              ("ripple j1 [N m]", "joint 1 torque ripple at rest", units.TORQUE.unit, 1.0),
              ("ripple j2 [N m]", "joint 2 torque ripple at rest", units.TORQUE.unit, 1.0)]
    panels = [p for p in panels if any(math.isfinite(r[p[0]]) for r in group)]
    if not panels:
        return None
    # the boxes hold the runs that started their task: say how many of each controller's did
    ticks = [f"{c}\n{sum(math.isfinite(r['mae j1 [rad]']) for r in group if r['controller'] == c)} of "
             f"{sum(r['controller'] == c for r in group)} started" for c in labels]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 4.5), squeeze=False)
    for ax, (column, title, unit, scale) in zip(axes[0], panels, strict=True):
        data = [[scale * r[column] for r in group if r["controller"] == c and math.isfinite(r[column])]
                for c in labels]
        ax.boxplot([d if d else [math.nan] for d in data], whis=(5, 95))
        ax.set_xticks(range(1, len(labels) + 1), ticks, rotation=30, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(f"{title} ({unit})", fontsize=8)
        ax.grid(alpha=0.3, which="both")
    n = len({r["plant"] for r in group})
    fig.suptitle(f"{scenario}: {n} plants per controller (box: quartiles, whiskers: 5-95 %)")
    fig.tight_layout()
    return _save(fig, path)


def write_results(out: Path, spec: SweepSpec, rows: list[dict[str, Any]]) -> list[Path]:
    """runs.csv, summary.md / summary.json, sweep.json (the resolved spec, for replay) and one PNG of
    distributions per scenario into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows)
    files = [write_csv(out / "runs.csv", rows)]
    (out / "sweep.json").write_text(json.dumps(spec.to_json(), indent=1))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "summary.md").write_text(summary_markdown(summary, str(out)))
    files += [out / "sweep.json", out / "summary.json", out / "summary.md"]
    figures = (plot_distributions(out / f"{scenario}.png", rows, scenario) for scenario in spec.scenarios)
    return files + [f for f in figures if f is not None]


def load_run(reference: str) -> tuple[SweepSpec, int]:
    """`DIR:RUN` -> (the spec DIR/sweep.json holds, RUN); SweepError naming what is wrong."""
    directory, sep, number = reference.rpartition(":")
    if not sep or not number.isdigit():
        raise SweepError(f"--from-sweep {reference!r}: must be DIR:RUN, the sweep's output directory and a "
                         "run number from its runs.csv")
    path = Path(directory) / "sweep.json"
    try:
        spec = SweepSpec.from_json(json.loads(path.read_text()))
    except OSError as exc:
        raise SweepError(f"--from-sweep: cannot read {path}: {exc.strerror}") from None
    except (ValueError, TypeError, KeyError) as exc:
        raise SweepError(f"--from-sweep: {path} is not a sweep description: {exc}") from None
    run = int(number)
    spec.case(run)  # raises for a run that does not exist
    return spec, run
