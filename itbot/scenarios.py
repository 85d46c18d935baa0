"""Named simulation scenarios: the paper's S1-S3 and the two physiotherapy experiments.

A scenario fixes the controller (preset, kind), the reference, the disturbance and the patient's
interaction force; `run_scenario` builds the arrays and hands them to `itbot.sim.simulate`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from itbot.sim import HallFault, SimResult, simulate
from model.arm import inverse_kinematics
from model.interaction import InteractionConfig, interaction_preset, pack_interaction
from model.params import DEFAULT_PARAMS, ItbotParams
from rt_core import control, tasks
from rt_core import trajectory as tr
from rt_core.safety import SafetyConfig
from rt_core.therapy import TherapyConfig


def task_start(task: str, params: ItbotParams) -> np.ndarray:
    """Where a physiotherapy scenario starts: the task's own first point, so no approach move."""
    spec = tasks.TASKS[task].params
    xy = (spec["x0"].default, spec["y0"].default)
    return inverse_kinematics(xy, int(spec["elbow"].default), params)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    controller: Callable[[], control.ControllerConfig]
    disturbance: str  # "paper" (section 5, scenario 2) or "none"
    interaction: str  # model.interaction preset
    task: str | None  # rt_core.tasks name, or None for the paper's sinusoid
    duration: float  # default horizon (s); tasks default to their own length
    safety: Callable[[], SafetyConfig] = SafetyConfig  # the RT cycle's limits during the run
    enable_with: Callable[[], control.ControllerConfig] | None = None  # the session enables with this
    # controller, then sets its own while holding (None: enables with its own)

    @property
    def paper(self) -> bool:
        return self.task is None


def paper_safety() -> SafetyConfig:
    """The RT cycle's limits for the paper's scenarios: a Simulink study has no safety layer, and
    its sinusoid sweeps 2 rad/s through joint 1's range with the plain FBC of S2 tens of mrad off
    the reference under the disturbance, and S3-literal's filter (P0 = Q = R = 10 I) is noisy enough
    that the back-EMF speed check trips on it while it holds, and the paper's weak gains (kp = 10)
    leave a joint under an unmodelled load standing in one hall count while its reference moves on
    (the stuck-sensor check's signature); so the checks that compare the arm with the reference or
    with the estimate are at their widest (following error 1 rad, saturation 100 s, speed 10 rad/s
    beyond dq_max, back-EMF travel 1 rad, stuck travel 1 rad) and the joint limits lifted, while the
    sensor, estimator, innovation and plant checks run as in the daemon."""
    return SafetyConfig(following_error=1.0, saturation_cycles=100_000, velocity_margin=10.0, emf_travel=1.0,
                        stuck_travel=1.0)


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("paper-s1", "paper S1: FBC, no disturbance (joint limits lifted)",
             lambda: control.preset("paper", covariances="tuned", kind="fbc"), "none", "none", None, 20.0,
             paper_safety),
    Scenario("paper-s2", "paper S2: FBC with the paper's disturbance torque (joint limits lifted)",
             lambda: control.preset("paper", covariances="tuned", kind="fbc"), "paper", "none", None, 20.0,
             paper_safety),
    Scenario("paper-s3", "paper S3: FBC + DFK, tuned covariances, disturbance (joint limits lifted)",
             lambda: control.preset("paper-s3", kind="fbc_dfk"), "paper", "none", None, 20.0, paper_safety),
    # The literal filter cannot hold the arm from rest: with the torque off its estimate never reads
    # still, so enable plans a stop while the brakes clamp and SENSOR_STUCK latches (docs/REPRODUCTION.md).
    Scenario("paper-s3-literal", "paper S3 with the paper's literal covariances P0 = Q = R = 10 I",
             lambda: control.preset("paper", kind="fbc_dfk"), "paper", "none", None, 20.0, paper_safety,
             lambda: control.preset("paper-s3", kind="fbc_dfk")),
    Scenario("simple-task", "guided flexion/extension with the patient's interaction force",
             lambda: control.preset("tuned", kind="fbc_dfk"), "none", "simple-task", "simple", math.nan),
    Scenario("repetitive-task", "repetitive task, continuous contact, time-varying interaction force",
             lambda: control.preset("tuned", kind="fbc_dfk"), "none", "repetitive-task", "repetitive",
             math.nan),
)}


def paper_disturbance(t: np.ndarray) -> np.ndarray:
    """The paper's xi (section 5, scenario 2) as a driving joint torque, tau_dist = -xi (N m)."""
    fast = 0.5 * np.sin(200.0 * np.pi * t)
    return -np.stack([4.0 * np.sin(t) + fast, np.cos(3.0 * t) + fast], axis=-1)


def reference(scenario: Scenario, duration: float | None, params: ItbotParams) -> tr.Trajectory:
    """The scenario's trajectory; the paper's sinusoid deliberately leaves joint 1's range."""
    if scenario.paper:
        return tr.paper_sinusoid(duration or scenario.duration, params)
    traj = tasks.build_task(scenario.task, {}, params, task_start(scenario.task, params))
    if duration is not None and duration < traj.t[-1]:
        traj = traj.truncated(duration)
    return traj


@dataclass(frozen=True)
class SetpointJitter:
    """RT timing jitter: each cycle's new setpoints reach the FPGA late by an exponentially
    distributed time of mean `mean` (s), clipped below one period and rounded to whole substeps
    (the emulation's resolution: fpga_dt); drawn from `seed`."""

    mean: float
    seed: int = 0

    def substeps(self, n: int, params: ItbotParams) -> np.ndarray:
        """The delay of each of n cycles in substeps."""
        timing = params.timing
        late = np.random.default_rng(self.seed).exponential(self.mean, n) if self.mean > 0 else np.zeros(n)
        return np.minimum(np.round(late / timing.fpga_dt), timing.substeps - 1)


def run_scenario(name: str, fidelity: str, duration: float | None = None,
                 params: ItbotParams | None = None, quiet: bool = True, *,
                 plant_params: ItbotParams | None = None,
                 controller: control.ControllerConfig | None = None,
                 interaction: InteractionConfig | None = None, hall_faults: tuple[HallFault, ...] = (),
                 jitter: SetpointJitter | None = None,
                 enable_with: control.ControllerConfig | None = None,
                 safety: SafetyConfig | None = None, therapy_config: TherapyConfig | None = None,
                 therapy: tuple[int, float, float, float] | None = None) -> tuple[SimResult, tr.Trajectory]:
    """Run one scenario; KeyError-free: unknown names raise ValueError listing the valid ones.

    `params`: the controller's machine (also what the reference is planned on); `plant_params`: the
    machine it drives (default: the same). `controller` and `interaction` replace the scenario's own
    (the patient model: None keeps the scenario's preset, `interaction_preset("none")` exerts no
    force). `hall_faults` and `jitter` break the FPGA emulation's sensing and the RT timing (full
    fidelity). `enable_with`: the controller the session enables with before switching to its own
    (default: the scenario's, e.g. paper-s3-literal's tuned filter). `safety` replaces the scenario's
    limits of the RT cycle. `therapy_config`, `therapy`: the `[therapy]` table and the task's
    therapy mode (`itbot.sim.simulate`)."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(SCENARIOS)}")
    p = params or DEFAULT_PARAMS
    sc = SCENARIOS[name]
    traj = reference(sc, duration, p)
    ref = traj.ref_array()
    n, sub = ref.shape[0], p.timing.substeps
    if sc.disturbance == "paper":
        t_sub = (np.arange(n * sub) * p.timing.fpga_dt).reshape(n, sub)
        dist = np.ascontiguousarray(paper_disturbance(t_sub))
    else:
        dist = np.zeros((n, sub, 2))
    if interaction is None:
        interaction = interaction_preset(sc.interaction)
    inter = None if interaction == interaction_preset("none") else pack_interaction(interaction)
    late = None if jitter is None else jitter.substeps(n, p)
    result = simulate(ref, dist, controller or sc.controller(), fidelity, p, inter, scenario=name,
                      quiet=quiet, plant_params=plant_params, hall_faults=hall_faults, late_substeps=late,
                      safety=safety or sc.safety(), limits_lifted=traj.limits_lifted,
                      enable_with=enable_with or (None if sc.enable_with is None else sc.enable_with()),
                      therapy_config=therapy_config, therapy=therapy)
    if traj.limits_lifted:
        result.notes.append("joint limits lifted for this scenario (the paper's sinusoid leaves "
                            "joint 1's +-85 deg range)")
    return result, traj
