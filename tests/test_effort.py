"""The patient-effort estimate (rt_core.effort) against the simulated patient's true handle force.

The simulator knows the force the patient model applies; the estimate sees only hall counts and
its own commands. The plant's masses are changed (+-20 %) behind the controller's back by handing
`itbot.sim.simulate` other plant parameters (the controller and the estimate keep the nominal
ones), and the gravity terms are identified from an unloaded pass first,
as a clinic would before attaching the patient (docs/THERAPY.md).
"""

import dataclasses
import math

import numpy as np
import pytest
from closed_loop import Loop

import itbot.sim as sim
from itbot import scenarios
from model.arm import ARM_MODEL, jacobian, mass_matrix, pack_model, reflected_inertia
from model.interaction import interaction_preset, pack_interaction
from model.params import DEFAULT_PARAMS
from rt_core import control, effort
from rt_core import cycle as C
from rt_core import mailbox as MB
from rt_core import safety as SF
from rt_core.dfk import covariance_matrix
from rt_core.telemetry import T_FP1, T_FX, T_QTRUE1, T_TAUP1

SKIP = 500  # the filter's first 0.5 s: start-up, not tracking


def _scaled(scale):
    r = DEFAULT_PARAMS.robot
    return dataclasses.replace(DEFAULT_PARAMS, robot=dataclasses.replace(r, m1=r.m1 * scale, m2=r.m2 * scale))


def _run(task, scale, interaction, config=None):
    """One full-fidelity run of `task` on a plant with masses x `scale`, nominal controller."""
    sc = scenarios.SCENARIOS[task]
    ref = scenarios.reference(sc, None, DEFAULT_PARAMS).ref_array()
    dist = np.zeros((ref.shape[0], DEFAULT_PARAMS.timing.substeps, 2))
    inter = None if interaction is None else pack_interaction(interaction_preset(interaction))
    return sim.simulate(ref, dist, sc.controller(), "full", DEFAULT_PARAMS, inter,
                        plant_params=_scaled(scale), effort=effort.pack_effort(DEFAULT_PARAMS, config))


def _rms(v):
    return float(np.sqrt(np.mean(np.sum(v ** 2, axis=1))))


@pytest.mark.parametrize("scale", [1.0, 0.8, 1.2])
@pytest.mark.parametrize("task", ["simple-task", "repetitive-task"])
def test_handle_force_estimate_tracks_the_patient_force(task, scale):
    unloaded = _run(task, scale, None)
    config = effort.identify_gravity(unloaded.col(sim.LOG_QHAT), unloaded.col(sim.LOG_TAUH))
    step = ARM_MODEL.view(pack_model(_scaled(scale))).g - ARM_MODEL.view(pack_model(DEFAULT_PARAMS)).g
    for got, want in zip((config.gravity_correction1, config.gravity_correction2), step, strict=True):
        assert got == pytest.approx(want, abs=0.1 + 0.1 * abs(want))
    res = _run(task, scale, task, config)
    true, est = res.col(sim.LOG_F)[SKIP:], res.col(sim.LOG_FHAT)[SKIP:]
    err = _rms(est - true)
    sd = res.col(sim.LOG_FHAT_SD)[SKIP:]
    inside = 100 * np.mean(np.all(np.abs(est - true) <= 2 * sd, axis=1))
    blind_err = _rms(_run(task, scale, task).col(sim.LOG_FHAT)[SKIP:] - true) if scale != 1.0 else err
    print(f"\n| {task.removesuffix('-task')} | {scale:.1f} | {_rms(true):.2f} | {err:.3f} | "
          f"{100 * err / _rms(true):.1f} | {blind_err:.3f} | {config.gravity_correction1:+.3f}, "
          f"{config.gravity_correction2:+.3f} | {sd[:, 0].mean():.2f}, {sd[:, 1].mean():.2f} | "
          f"{inside:.0f} |")
    assert err <= 0.15 * _rms(true)
    assert err <= 0.5
    if scale != 1.0:  # without the identification the gravity error dominates
        assert blind_err > 2 * err


def test_uncertainty_is_the_filter_covariance_through_m_and_j():
    """The kernel's sigmas against NumPy: Cov f = J^-T M diag(P_d) M J^-1 from the 8x8 covariance."""
    p = DEFAULT_PARAMS
    config = control.ControllerConfig()
    K = control.pack_controller(config, p)
    q0 = np.array([0.3, 1.2])
    S = control.new_controller_state(config, q0)
    out, W, eff = np.zeros(control.O_SIZE), effort.new_effort_state(), np.zeros(effort.EF_SIZE)
    E = effort.pack_effort(p)
    rng = np.random.default_rng(1)
    for _ in range(300):
        hold = np.r_[q0[0], 0, 0, q0[1], 0, 0]
        control.control_step(K, S, q0 + rng.normal(0, 1e-4, 2), np.full(2, np.nan), hold, True, out)
        effort.effort_step_k(E, S, out, W, eff, True)
    q = out[control.O_QHAT:control.O_QHAT + 2]
    Pd = covariance_matrix(S)[[4, 6]][:, [4, 6]]
    M = mass_matrix(q, p) + np.diag(reflected_inertia(p))
    cov_tau = M @ Pd @ M.T
    Jit = np.linalg.inv(jacobian(q, p)).T
    cov_f = Jit @ cov_tau @ Jit.T
    assert eff[effort.EF_TAU_SD:effort.EF_TAU_SD + 2] == pytest.approx(np.sqrt(np.diag(cov_tau)), rel=1e-9)
    assert eff[effort.EF_F_SD:effort.EF_F_SD + 2] == pytest.approx(np.sqrt(np.diag(cov_f)), rel=1e-9)
    tau = eff[effort.EF_TAU:effort.EF_TAU + 2]
    assert eff[effort.EF_F:effort.EF_F + 2] == pytest.approx(Jit @ tau, rel=1e-9)


def test_not_ready_reports_nan_and_restarts_the_smoother():
    E, W, eff = effort.pack_effort(), effort.new_effort_state(), np.zeros(effort.EF_SIZE)
    out = np.zeros(control.O_SIZE)
    out[control.O_QHAT:control.O_QHAT + 2] = (0.3, 1.2)
    out[control.O_TRIG:control.O_TRIG + 4] = (math.sin(0.3), math.cos(0.3), math.sin(1.2), math.cos(1.2))
    S = control.new_controller_state(control.ControllerConfig(), (0.3, 1.2))
    effort.effort_step_k(E, S, out, W, eff, True)
    assert W[effort.W_SEEDED] == 1.0
    effort.effort_step_k(E, S, out, W, eff, False)
    assert np.all(np.isnan(eff)) and W[effort.W_SEEDED] == 0.0


def test_the_daemon_cycle_reports_the_patient_force():
    """The compiled RT cycle with the virtual plant and the simple task's patient: the estimate in
    the telemetry row follows the plant's handle force (the row's force field)."""
    loop = Loop("vertical", "simple-task")
    loop.start("simple")
    first = len(loop.rows)
    loop.step(6000)
    rows = np.array(loop.rows[first:])
    true, est = rows[:, T_FX:T_FX + 2], rows[:, T_FP1:T_FP1 + 2]
    assert _rms(true) > 1.0  # the patient does push
    assert _rms(est - true) <= 0.15 * _rms(true)
    assert np.all(np.isfinite(rows[:, T_TAUP1:T_TAUP1 + 8]))


def test_bad_effort_settings_are_refused():
    with pytest.raises(ValueError, match="smoothing_bandwidth"):
        effort.EffortConfig(smoothing_bandwidth=0.0)
    with pytest.raises(ValueError, match="friction_speed"):
        effort.EffortConfig(friction_speed=float("nan"))
    for bad in ({"equaliser_depth": 0.0}, {"equaliser_depth": 1.5}, {"equaliser_frequency": -70.0},
                {"equaliser_damping": float("inf")}, {"equaliser_frequency": "70"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            effort.EffortConfig(**bad)
    buffers = C.RtBuffers(DEFAULT_PARAMS, control.ControllerConfig(), SF.SafetyConfig())
    assert buffers.E.shape == (effort.E_SIZE,)


def test_identify_from_a_recording_and_the_daemon_config_takes_it(tmp_path, capsys):
    """`itbot params --identify` on an unloaded pass recorded as MCAP (written with the mcap library's
    Writer), then the `[effort]` section of the daemon's configuration carries the result into the
    cycle's constants."""
    import json

    from test_session import write_state_mcap

    from itbot.cli import main
    from rtd.config import ConfigError, parse_config

    unloaded = _run("repetitive-task", 1.2, None)
    path = tmp_path / "unloaded.mcap"
    q, tau = unloaded.col(sim.LOG_QHAT), unloaded.col(sim.LOG_TAUH)
    write_state_mcap(path, ({"t": k * 1e-3, "seq": k, "q_hat": q[k].tolist(), "tau_patient": tau[k].tolist()}
                            for k in range(len(q))))
    assert main(["params", "--identify", str(path), "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    nominal, plant = ARM_MODEL.view(pack_model(DEFAULT_PARAMS)), ARM_MODEL.view(pack_model(_scaled(1.2)))
    assert found["gravity_correction1"] == pytest.approx(plant.g[0] - nominal.g[0], rel=0.15)
    assert found["gravity_correction2"] == pytest.approx(plant.g[1] - nominal.g[1], rel=0.15)
    cfg = parse_config({"effort": found})
    E = C.RtBuffers(DEFAULT_PARAMS, control.ControllerConfig(), SF.SafetyConfig(), effort=cfg.effort).E
    inverted = ARM_MODEL.view(effort.EFFORT_CONSTANTS.view(E).model)
    assert inverted.g[0] == pytest.approx(nominal.g[0] + found["gravity_correction1"])
    for bad, words in (({"gravity_corection1": 1.0}, "gravity_corection1"),
                       ({"smoothing_bandwidth": -1.0}, "> 0"),
                       ({"equaliser_depth": 2.0}, r"equaliser_depth = 2\.0: must be in \(0, 1\]")):
        with pytest.raises(ConfigError, match=r"\[effort\].*" + words):
            parse_config({"effort": bad})
    assert main(["params", "--identify", str(tmp_path / "none.mcap")]) == 2


def test_a_hand_pushing_in_a_hold_and_in_free_drive_is_measured():
    """A constant 3 N / -2 N push on the handle (the virtual plant's hand): held by the ENABLED hold,
    then moving the arm in free-drive (whose reference cancels the disturbance compensation); the
    estimate reads the push in both."""
    from wire.state import MODE_FREE_DRIVE

    loop = Loop("vertical", "none", q0=None)
    loop.step(200)
    loop.command(MB.CMD_ENABLE)
    loop.step(500)
    push = np.array([3.0, -2.0])
    loop.plant.inject_hand_force(push)
    loop.step(1500)
    held = np.array(loop.rows[-500:])[:, T_FP1:T_FP1 + 2]
    np.testing.assert_allclose(held.mean(axis=0), push, atol=0.25)
    loop.command(MB.CMD_FREE_DRIVE_ON)
    assert loop.mode == MODE_FREE_DRIVE
    loop.step(400)
    moving = np.array(loop.rows[-300:])
    q = moving[:, T_QTRUE1:T_QTRUE1 + 2]
    assert np.abs(q - q[0]).max() > 0.01  # it moves
    np.testing.assert_allclose(moving[:, T_FP1:T_FP1 + 2].mean(axis=0), push, atol=0.5)
