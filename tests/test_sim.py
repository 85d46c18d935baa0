"""Offline simulator and the `itbot sim` / `itbot reproduce` commands."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from itbot.commands.sim import SCENARIO_NAMES
from itbot.scenarios import SCENARIOS, paper_disturbance, reference, run_scenario
from itbot.sim import LOG_F, LOG_Q, LOG_QREF, LOG_TAU, LOG_XY, LOG_XYREF
from model.arm import forward_kinematics


def itbot(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "itbot", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


def test_cli_scenario_list_matches_the_registry():
    assert set(SCENARIO_NAMES) == set(SCENARIOS)


@pytest.mark.parametrize("args, needle", [
    (["--scenario", "paper-s9"], "unknown scenario"),
    (["--scenario", "paper-s1", "--fidelity", "perfect"], "unknown fidelity"),
    (["--scenario", "paper-s1", "--duration", "-1"], "--duration"),
    (["--scenario", "paper-s1", "--duration", "nan"], "--duration"),
    (["--scenario", "paper-s1", "--duration", "ten"], "invalid float"),
    (["--scenario", "paper-s1", "--config", "broken.toml"], "not valid TOML"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, args, needle):
    (tmp_path / "broken.toml").write_text("[robot\n")
    r = itbot("sim", *args, "--plot", "figs", "--json", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not (tmp_path / "figs").exists()


def test_json_output_has_the_documented_keys_and_plots(tmp_path):
    r = itbot("sim", "--scenario", "paper-s3", "--duration", "2", "--json", "--plot", str(tmp_path))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for key in ("scenario", "fidelity", "duration_s", "mae_rad", "sde_rad", "max_abs_err_rad", "cart_mae_m",
                "cart_max_err_m", "rtf"):
        assert key in d
    assert d["scenario"] == "paper-s3" and d["fidelity"] == "full" and d["duration_s"] == pytest.approx(2.0)
    assert len(d["mae_rad"]) == 2 and all(math.isfinite(v) and v >= 0 for v in d["mae_rad"])
    assert d["rtf"] > 1.0
    for f in d["plots"]:
        assert (tmp_path / f.split("/")[-1]).stat().st_size > 20_000  # a real figure, not an empty canvas


@pytest.fixture(scope="module")
def paper_runs():
    return {(name, fid): run_scenario(name, fid, duration=6.0)[0]
            for name in ("paper-s1", "paper-s2", "paper-s3") for fid in ("ideal", "full")}


def test_disturbance_compensation_beats_plain_fbc_by_far(paper_runs):
    for fid in ("ideal", "full"):
        s2 = np.array(paper_runs["paper-s2", fid].metrics()["mae_rad"])
        s3 = np.array(paper_runs["paper-s3", fid].metrics()["mae_rad"])
        assert np.all(s2 / s3 >= 10.0), (fid, s2, s3)


def test_hall_quantization_is_what_separates_full_from_ideal(paper_runs):
    """Without disturbance, ideal FBC (exact state) tracks to well under a hall count; full fidelity
    sees counts of 1.309 mrad and stays within a few counts."""
    ideal = paper_runs["paper-s1", "ideal"].metrics()
    full = paper_runs["paper-s1", "full"].metrics()
    assert max(ideal["mae_rad"]) < 2e-4
    assert max(full["mae_rad"]) < 3 * 1.309e-3
    assert max(full["max_abs_err_rad"]) > max(ideal["max_abs_err_rad"])


def test_logged_cartesian_columns_are_the_forward_kinematics(paper_runs):
    r = paper_runs["paper-s3", "full"]
    for k in (0, 1234, 5999):
        np.testing.assert_allclose(r.log[k, LOG_XY:LOG_XY + 2], forward_kinematics(r.log[k, LOG_Q:LOG_Q + 2]),
                                   atol=1e-12)
        np.testing.assert_allclose(r.log[k, LOG_XYREF:LOG_XYREF + 2],
                                   forward_kinematics(r.log[k, LOG_QREF:LOG_QREF + 2]), atol=1e-12)


def test_paper_disturbance_drives_the_plant_with_the_opposite_sign_of_xi():
    t = np.array([math.pi / 2])
    np.testing.assert_allclose(paper_disturbance(t)[0], [-(4.0 + 0.5 * math.sin(100 * math.pi ** 2)),
                                                          -(math.cos(1.5 * math.pi) + 0.5 * math.sin(
                                                              100 * math.pi ** 2))])


def test_simple_task_feels_the_patient_and_stays_accurate():
    r, traj = run_scenario("simple-task", "full")
    m = r.metrics()
    force = np.linalg.norm(r.col(LOG_F), axis=1)
    assert force.max() > 0.5  # the interaction model really pushes
    assert max(m["max_abs_err_deg"]) < 0.5 and m["cart_max_err_m"] < 2e-3
    assert np.abs(r.col(LOG_TAU)).max() > 0.0
    assert not traj.limits_lifted and not r.notes


def test_reproduce_writes_the_table_and_figures(tmp_path):
    r = itbot("reproduce", "--out", str(tmp_path), "--duration", "2")
    assert r.returncode == 0, r.stderr
    table = (tmp_path / "table.md").read_text()
    assert "paper (Simulink) | 0.0561 | 0.0559" in table
    assert table.count("| ours, full |") == 4 + 1 and "MAE ratio" in table
    assert len(list(tmp_path.glob("*.png"))) == 8


def test_table3_does_not_depend_on_the_patient_model():
    """The paper's scenarios run without a hand at the handle, so changing the patient model
    (model.interaction) cannot move Table 3 (docs/REPRODUCTION.md)."""
    from itbot.commands.reproduce import ROWS

    assert {SCENARIOS[name].interaction for name in ROWS} == {"none"}
    assert SCENARIOS["simple-task"].interaction == "simple-task"


def test_table3_is_the_documented_one_digit_for_digit():
    """`itbot reproduce` at its default 20 s gives the rows of docs/REPRODUCTION.md unchanged: the
    default paper settings use hall-count feedback, whatever the edge-timing option does."""
    from pathlib import Path

    from itbot.commands.reproduce import ROWS, table

    results = {(name, fid): run_scenario(name, fid, 20.0)[0].metrics()
               for name in ROWS for fid in ("ideal", "full")}
    doc = (Path(__file__).parent.parent / "docs" / "REPRODUCTION.md").read_text()
    ours = [line for line in table(results).splitlines() if "| ours," in line and line.startswith("| paper-")]
    assert len(ours) == 8
    for line in ours:
        assert line in doc, line


def test_rest_smoothing_changes_nothing_until_the_reference_rests():
    """The hold's smoothing (ControllerConfig.rest_smoothing) is bumpless and acts at rest only: the
    run is bit for bit the unsmoothed one until a joint's reference first rests, then differs."""
    from itbot.sim import LOG_DQREF
    from rt_core.control import PRESETS

    plain = run_scenario("simple-task", "full", 3.5)[0]
    smooth = run_scenario("simple-task", "full", 3.5,
                          controller=PRESETS["tuned"].with_changes(rest_smoothing=30.0))[0]
    first = int(np.flatnonzero(np.any(plain.col(LOG_DQREF) == 0.0, axis=1))[0])
    np.testing.assert_array_equal(plain.log[:first], smooth.log[:first])
    assert not np.array_equal(plain.col(LOG_TAU), smooth.col(LOG_TAU))


def test_the_smooth_hold_removes_the_quantization_chatter_at_rest():
    """The count-based hold chatters (a limit cycle across a hall-count boundary, amplified by the
    fast disturbance estimate); the smooth-hold preset (edge timing, the handle force cancelled, a
    slow disturbance rate, smoothing at rest) holds the same dwells an order of magnitude smoother
    with the tracking error of the same order once moving: within 2x the count-based controller's
    after the task's first 0.5 s, where its slow disturbance rate lags the change from holding to
    moving, and within issue 16's 0.1 degrees over the whole task, its start transient included.
    Figures: docs/CONTROL.md "Smooth hold"."""
    from rt_core.control import PRESETS

    def max_error_deg(result, after):
        e = np.abs(result.col(LOG_Q) - result.col(LOG_QREF))[result.t >= after]
        return np.degrees(e.max(axis=0))

    counts_run = run_scenario("simple-task", "full")[0]
    hold_run = run_scenario("simple-task", "full", controller=PRESETS["smooth-hold"])[0]
    counts, hold = counts_run.metrics(), hold_run.metrics()
    for j in range(2):
        assert hold["ripple_rest_nm"][j] < counts["ripple_rest_nm"][j] / 10
        assert max_error_deg(hold_run, 0.5)[j] < 2 * max_error_deg(counts_run, 0.5)[j]
        assert hold["max_abs_err_deg"][j] < 0.1
        assert hold["saturated_cycles"][j] == 0


def test_the_smooth_hold_does_not_hunt_after_enable():
    """Enabled at the simple task's start pose on the vertical arm, no patient, smooth-hold's hold used
    to hunt: 5-6 mrad peak to peak at 2.3 Hz over seconds 1-4 (the filter came out of the drives-off
    phase with a phantom speed and smoothing stages holding the drives-off feedback, and its
    covariance grew without bound between edges, so each edge threw the speed and disturbance
    estimates). Now the first half second after the release is still to a fraction of a count, and
    over seconds 1-4 joint 2 stays within a tenth of a count and joint 1 within 2.5 counts, the
    hunt's 4 (it still swings about 2 counts, 2.5 mrad: docs/CONTROL.md "Smooth hold")."""
    from closed_loop import Loop

    from model.params import DEFAULT_PARAMS
    from rt_core import mailbox as MB
    from rt_core.control import PRESETS
    from rt_core.telemetry import T_QTRUE1

    loop = Loop("vertical", "none", controller=PRESETS["smooth-hold"])
    loop.step(200)
    loop.command(MB.CMD_ENABLE)
    first = len(loop.rows)
    loop.step(4000)
    q = np.array(loop.rows[first:])[:, T_QTRUE1:T_QTRUE1 + 2]
    count = DEFAULT_PARAMS.joints[0].rad_per_count
    assert np.ptp(q[:500], axis=0).max() < 0.5 * count
    hold = np.ptp(q[1000:], axis=0)
    assert hold[1] < 0.1 * count
    assert hold[0] < 2.5 * count


@pytest.mark.parametrize("fidelity", ["full", "ideal"])
def test_sim_runs_the_daemon_loop_on_the_virtual_plant_to_the_bit(fidelity):
    """`itbot sim`'s compiled session and the daemon's own pieces stepped from Python one cycle at a
    time (tests/closed_loop.Loop: VirtualPlant.exchange, then RtBuffers.cycle and promote, as
    RtDaemon's lockstep loop runs them) give the same trajectory, bit for bit: same task, patient
    model, controller, safety limits, and a plant with its link masses +20 % beside the nominal
    controller (plant and controller parameters are separate inputs in both)."""
    from closed_loop import Loop

    from drivers.virtual import VirtualPlant
    from itbot.sim import HOLD_BEFORE_START, LOG_DQHAT, LOG_MODE, LOG_QHAT, LOG_SAT, LOG_TAUH
    from model.params import DEFAULT_PARAMS, with_overrides
    from rt_core import cycle as C
    from rt_core import mailbox as MB
    from rt_core.control import O_DQHAT
    from rt_core.safety import L_ALIVE_N, L_HOLD_SPEED, L_SETTLE_N, SafetyConfig
    from rt_core.telemetry import T_DQHAT1, T_MODE, T_QHAT1, T_QREF1, T_QTRUE1, T_TAU1, T_TAUP1
    from wire.state import MODE_ENABLED, MODE_RUNNING

    heavy = with_overrides(DEFAULT_PARAMS, {"robot": {"m1": DEFAULT_PARAMS.robot.m1 * 1.2,
                                                      "m2": DEFAULT_PARAMS.robot.m2 * 1.2}})
    sim_run = run_scenario("simple-task", fidelity, 1.5, plant_params=heavy)[0]
    sc = SCENARIOS["simple-task"]
    config = sc.controller()
    if fidelity == "ideal":
        config = config.with_changes(friction_comp=False, measurement="counts")
    q0 = (sim_run.log[0, LOG_QREF], sim_run.log[0, LOG_QREF + 1])
    loop = Loop("vertical", None, plant=VirtualPlant(heavy, q0=q0, interaction=sc.interaction,
                                                     fidelity=fidelity))
    loop.plant.emulation.patient = False  # the simulator's patient takes the handle at the task's start
    loop.b = b = C.RtBuffers(DEFAULT_PARAMS, config, SafetyConfig(), lockstep=True)
    if fidelity == "ideal":
        from rt_core.effort import pack_effort
        b.E[:] = pack_effort(DEFAULT_PARAMS, friction=False)

    def until_ack(cmd, *args):
        cid = b.post(cmd, *args)
        while b.ack(cid) is None:
            loop.step()
        assert b.ack(cid).ok

    # the session's schedule (itbot.sim.start_task), stepped by hand: settle, wait until the estimate
    # reads still, enable, hold, start
    loop.step(int(max(b.L[L_SETTLE_N], b.L[L_ALIVE_N])) + 1)
    while np.abs(b.out[O_DQHAT:O_DQHAT + 2]).max() > b.L[L_HOLD_SPEED]:
        loop.step()
    until_ack(MB.CMD_ENABLE)
    assert loop.mode == MODE_ENABLED
    loop.step(round(HOLD_BEFORE_START / DEFAULT_PARAMS.timing.rt_dt))
    table = reference(sc, 1.5, DEFAULT_PARAMS).ref_array()
    until_ack(MB.CMD_START, b.stage_task(table), 0.0)
    loop.plant.emulation.patient_joins()
    first = len(loop.rows)
    loop.step(len(sim_run.log))
    rows = np.array(loop.rows[first:])
    assert np.all(rows[:-1, T_MODE] == MODE_RUNNING)  # the last cycle ends the (truncated) task
    np.testing.assert_array_equal(sim_run.log[:, LOG_MODE], rows[:, T_MODE])
    for sim_col, row_col in ((LOG_Q, T_QTRUE1), (LOG_QREF, T_QREF1), (LOG_QHAT, T_QHAT1),
                             (LOG_DQHAT, T_DQHAT1), (LOG_TAU, T_TAU1), (LOG_TAUH, T_TAUP1)):
        np.testing.assert_array_equal(sim_run.col(sim_col), rows[:, row_col:row_col + 2])
    assert sim_run.faults == [] and sim_run.col(LOG_SAT).sum() == 0
    # the mismatch is real: the nominal plant gives another trajectory
    nominal = run_scenario("simple-task", fidelity, 1.5)[0]
    assert np.abs(nominal.col(LOG_Q) - sim_run.col(LOG_Q)).max() > 1e-6
