"""Robustness sweeps (`itbot sweep`, itbot/sweep.py): model mismatch, determinism across worker counts
and on a real Dask cluster, replay, and refusal of bad declarations."""

import json
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from itbot.scenarios import run_scenario
from itbot.sim import HallFault
from itbot.sweep import (
    DASK_QUIET,
    DEFAULT_SPEC,
    ISSUE16_PLANTS,
    TIMING_COLUMNS,
    Distribution,
    SweepSpec,
    dask_slots,
    execute,
    load_run,
    local_dask_cluster,
    parse_spec,
    run_case,
)
from model.interaction import INTERACTION_PRESETS
from model.params import DEFAULT_PARAMS, with_overrides
from rt_core import control

ROOT = Path(__file__).resolve().parent.parent


def itbot(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "itbot", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


def results(rows):
    """The rows without how fast they ran, as text (exact float repr; NaN compares equal): what must
    be identical everywhere."""
    return [{k: repr(v) for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


# A small sweep that exercises every random draw: plants, patients, both hall faults, jitter.
SMALL = SweepSpec(seed=7, plants=3, scenarios=("paper-s3", "simple-task"),
                  controllers=(("fbc", None), ("fbc_dfk", None)), duration=0.6, plant=ISSUE16_PLANTS,
                  patients=("scenario", "repetitive-task"), fault_probability=1.0,
                  jitter_mean=(0.0, 200e-6))


def test_the_plant_can_differ_from_the_controllers_model():
    """Model mismatch offline: a payload the controller does not know costs plain FBC gravity
    error, and the DFK absorbs it; passing the controller's own parameters as the plant's changes
    nothing, bit for bit."""
    heavy = with_overrides(DEFAULT_PARAMS, {"robot": {"payload": 0.5}})
    fbc = control.preset("paper", covariances="tuned", kind="fbc")
    nominal = run_scenario("paper-s1", "full", 3.0, controller=fbc)[0]
    same = run_scenario("paper-s1", "full", 3.0, controller=fbc, plant_params=DEFAULT_PARAMS)[0]
    np.testing.assert_array_equal(nominal.log, same.log)
    loaded = run_scenario("paper-s1", "full", 3.0, controller=fbc, plant_params=heavy)[0]
    dfk = run_scenario("paper-s1", "full", 3.0, controller=fbc.with_changes(kind="fbc_dfk"),
                       plant_params=heavy)[0]
    mae = {name: np.array(r.metrics()["mae_rad"]) for name, r in
           (("nominal", nominal), ("loaded", loaded), ("dfk", dfk))}
    assert np.all(mae["loaded"] > 5 * mae["nominal"])
    assert np.all(mae["dfk"] < mae["loaded"] / 5)


def test_plants_and_faults_are_drawn_as_declared():
    spec = replace(DEFAULT_SPEC, plants=200, fault_probability=0.5)
    draws = [spec.draw_plant(i) for i in range(spec.plants)]
    m1 = np.array([d["plant"]["robot.m1"] for d in draws])
    assert 0.8 * 1.79 <= m1.min() < 0.85 * 1.79 and 1.15 * 1.79 < m1.max() <= 1.2 * 1.79
    assert {d["plant"]["robot.mounting"] for d in draws} == {"vertical", "horizontal"}
    assert {d["patient"] for d in draws} == set(INTERACTION_PRESETS)  # every patient preset
    assert 0.35 < np.mean([d["fault"] is not None for d in draws]) < 0.65
    kt = np.array([[d["plant"]["joint1.kt"], d["plant"]["joint2.kt"]] for d in draws])
    assert abs(np.corrcoef(kt.T)[0, 1]) < 0.3  # joints.* draws each joint on its own
    # plant i depends on (seed, i) alone, not on how many plants there are
    assert replace(spec, plants=3).draw_plant(2) == draws[2]
    assert replace(spec, seed=1).draw_plant(2) != draws[2]


def test_results_do_not_depend_on_the_worker_count_and_replay_exactly(tmp_path):
    one = execute(SMALL, workers=1)
    two = execute(SMALL, workers=2)
    assert results(one) == results(two)
    assert [r["run"] for r in one] == list(range(SMALL.runs))
    assert {r["hall fault"].split()[0] for r in one} == {"missing", "stuck"}
    # a run is replayed from the spec written with the results and its number
    (tmp_path / "sweep.json").write_text(json.dumps(SMALL.to_json()))
    spec, run = load_run(f"{tmp_path}:5")
    assert results([run_case(spec, run)]) == results([one[5]])
    r = itbot("sim", "--from-sweep", f"{tmp_path}:5", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["mae_rad"] == [one[5]["mae j1 [rad]"], one[5]["mae j2 [rad]"]]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_dask_cluster_on_loopback_gives_the_local_results_bit_for_bit(tmp_path):
    """A real scheduler and two worker processes (the dask CLIs), as a cluster would run them."""
    distributed = pytest.importorskip("distributed")
    import dask

    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    # the workers configured as docs/SWEEPS.md "Where it runs" tells a remote cluster's operator
    exports = re.findall(r"^ +export (DASK_\w+)=(\S+)$", (ROOT / "docs" / "SWEEPS.md").read_text(), re.M)
    assert len(exports) == len(DASK_QUIET)
    env = {**os.environ, "PYTHONPATH": os.getcwd(), **dict(exports)}
    common = ["--no-dashboard"]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", str(port), *common], env=env, cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for nthreads in (1, 2):  # one worker runs two chunks at once
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1",
                 "--nthreads", str(nthreads), "--memory-limit", "0", *common], env=env, cwd=tmp_path,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        client = None
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                client = client or distributed.Client(address, timeout="5s", set_as_default=False)
                if len(client.scheduler_info()["workers"]) == 2:
                    break
            except OSError:
                pass
            time.sleep(0.5)
        assert client is not None and len(client.scheduler_info()["workers"]) == 2
        try:
            assert dask_slots(client) == 3  # chunks are sized for every thread of the cluster
            on_cluster = execute(SMALL, client=client)
            hosts = set(client.run(os.getpid).values())
            configs = client.run(lambda: {key: dask.config.get(key) for key in DASK_QUIET})
        finally:
            client.close()
        assert len(hosts) == 2 and os.getpid() not in hosts
        assert all(config == DASK_QUIET for config in configs.values())
        assert results(on_cluster) == results(execute(SMALL, workers=1))
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_a_local_dask_cluster_starts_its_workers_without_the_dashboards_services():
    """DASK_QUIET reaches the worker processes (a worker reads its configuration when it starts, in
    its own process): no statistical profiler sampling the runs' stacks, the slower monitors."""
    pytest.importorskip("distributed")

    def worker_view(dask_worker):
        import dask

        return ("profile" in dask_worker.periodic_callbacks,
                {key: dask.config.get(key) for key in DASK_QUIET})

    with local_dask_cluster(1) as client:
        (profiling, config), = client.run(worker_view).values()
    assert not profiling and config == DASK_QUIET


@pytest.mark.parametrize("text, needle", [
    ('[plant]\n"robot.mass" = {scale = [0.8, 1.2]}\n', "unknown key [plant] robot.mass"),
    ('[plant]\n"robot.m1" = {scale = [1.2, 0.8]}\n', "empty range"),
    ('[plant]\n"robot.mounting" = {choice = []}\n', "empty"),
    ('[plant]\n"joints.viscous_friction" = {uniform = [-1.0, 0.1]}\n', "viscous_friction"),
    ('plants = 0\n', "plants"),
    ('scenarios = ["paper-s9"]\n', "unknown scenario"),
    ('controllers = ["nonsense"]\n', "controller 'nonsense'"),
    ('colour = "red"\n', "unknown key [sweep] colour"),
    ('[faults]\nkinds = ["melted"]\n', "melted"),
])
def test_a_bad_sweep_file_is_one_line_exit_2_and_nothing_starts(tmp_path, text, needle):
    (tmp_path / "sweep.toml").write_text(text)
    r = itbot("sweep", "sweep.toml", "--out", "out", cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not (tmp_path / "out").exists()


def test_a_scheduler_that_does_not_answer_is_one_line_exit_2(tmp_path):
    r = itbot("sweep", "--plants", "1", "--scheduler", f"tcp://127.0.0.1:{_free_port()}", "--out", "out",
              cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "does not answer" in lines[0], r.stderr
    assert not (tmp_path / "out").exists()


def test_the_sweep_command_writes_table_csv_and_figures(tmp_path):
    (tmp_path / "sweep.toml").write_text(
        'plants = 2\nscenarios = ["simple-task"]\nduration = 0.5\ncontrollers = ["fbc_dfk", "tuned"]\n'
        '[plant]\n"robot.payload" = {uniform = [0.0, 0.5]}\n')
    r = itbot("sweep", "sweep.toml", "--workers", "1", "--out", "out", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "| mae j1 [rad] |" in r.stdout and "runs with safety faults" in r.stdout
    lines = (tmp_path / "out" / "runs.csv").read_text().splitlines()
    assert len(lines) == 1 + 4 and "robot.payload [kg]" in lines[0]
    assert (tmp_path / "out" / "simple-task.png").stat().st_size > 20_000
    assert "[sweep] 4/4 runs" in r.stderr


def test_parse_spec_reads_every_section():
    spec = parse_spec({"seed": 3, "plants": 5, "plant": {"joints.kt": {"scale": [0.9, 1.1]},
                                                         "robot.mounting": {"value": "horizontal"}},
                       "faults": {"probability": 0.2, "missing_counts": [2, 2]}, "jitter": {"mean": 1e-4},
                       "patient": {"presets": ["none"]}})
    assert spec.plants == 5 and spec.seed == 3 and spec.jitter_mean == (1e-4, 1e-4)
    assert dict(spec.plant)["robot.mounting"] == Distribution("value", ("horizontal",))
    assert spec.missing_counts == (2, 2) and spec.patients == ("none",)


def test_faults_latch_in_the_simulated_session_as_in_the_daemon():
    """The sweep's fault columns are what the daemon's own cycle latched in the run: plain FBC under
    the paper's disturbance leaves the daemon's default following-error band and is stopped
    smoothly, held at the stop's end (Category 1, torque on until the brakes clamp); S3 runs clean;
    a hall count stuck from 0.5 s stops S3 with SENSOR_STUCK within its travel of 0.02 rad (the
    daemon's default limits; the paper scenarios' own are wider, itbot.scenarios.paper_safety)."""
    from itbot.sim import LOG_DQREF, LOG_FAULT, LOG_MODE
    from rt_core.safety import FAULT_CODES, SafetyConfig
    from wire.state import MODE_FAULT

    r, _ = run_scenario("paper-s2", "full", 2.0, safety=SafetyConfig())
    t, name, joint = r.faults[0]
    assert name == "FOLLOWING_ERROR" and 0.0 < t < 2.0
    after = r.t > t + 1e-9
    assert np.all(r.log[after, LOG_MODE] == MODE_FAULT)
    assert np.all(r.log[after, LOG_FAULT] == FAULT_CODES["FOLLOWING_ERROR"])
    assert np.all(r.col(LOG_DQREF)[-10:] == 0.0)  # the stop has ended: held at rest
    assert run_scenario("paper-s3", "full", 2.0)[0].faults == []
    stuck = run_scenario("paper-s3", "full", 2.0, hall_faults=(HallFault(0, "stuck", 0.5, duration=1.0),),
                         safety=SafetyConfig())[0]
    t, name, joint = stuck.faults[0]
    assert name == "SENSOR_STUCK" and joint == 1 and 0.5 < t < 0.6


def test_literal_runs_enable_with_the_scenarios_own_filter():
    """The paper's literal filter (P0 = Q = R = 10 I) never reads still with the torque off, so a sweep
    that enabled with it measured nothing (every run NOT_STARTED). Its runs enable with the scenario's
    own filter and switch while holding, as the paper-s3-literal scenario does: the task starts and
    the literal filter's own failure is what the row records."""
    spec = SweepSpec(plants=1, scenarios=("paper-s3",), controllers=(("literal", None),), duration=1.5)
    case = spec.case(0)
    assert case.enable_with == control.preset("paper-s3", kind="fbc_dfk")
    assert case.controller.p0 == control.PRESETS["paper"].p0 != case.enable_with.p0
    row = run_case(spec, 0)
    assert np.isfinite(row["mae j1 [rad]"]) and "NOT_STARTED" not in row["first fault"]
    assert row["mae j1 [rad]"] > 0.01  # the literal filter's error, far above the tuned one's 0.0004 rad


def test_the_ripple_at_rest_ends_at_the_first_fault():
    """After a latched fault the reference stops and the arm is stopped and held: that stop is not a
    dwell of the task, so it is not ripple at rest (plain FBC on S2 has no dwell before its fault;
    the stop's hold alone would read 3 N m)."""
    from itbot.sim import LOG_DQREF, LOG_TAU, rest_ripple
    from rt_core.safety import SafetyConfig

    r, _ = run_scenario("paper-s2", "full", 3.0, safety=SafetyConfig())
    assert r.faults[0][1] == "FOLLOWING_ERROR" and r.faults[0][0] < 1.0
    assert min(rest_ripple(r.t, r.col(LOG_DQREF), r.col(LOG_TAU))) > 0.1  # the stop's hold, were it counted
    assert all(np.isnan(r.metrics()["ripple_rest_nm"]))


def test_runs_that_never_started_are_counted_not_averaged(tmp_path):
    """Runs that latched a fault before their task started have no metrics: the table counts them, its
    statistics are over the others, a metric no run has reads —, and no figure is drawn for a
    scenario none of whose runs started."""
    from itbot.sweep import summarize, summary_markdown, write_results

    rows = [run_case(SMALL, r) for r in (0, 1)]  # plant 0, paper-s3: fbc, fbc_dfk
    never = dict(rows[0], run=99, controller="fbc_dfk", **{c: float("nan") for c in rows[0] if "[rad]" in c
                                                            or "[m]" in c or "ripple" in c})
    never["faults [-]"], never["first fault"] = 1, "NOT_STARTED j0 at nan s"
    summary = {e["controller"]: e for e in summarize(rows + [never])}
    assert summary["fbc_dfk"]["runs"] == 2 and summary["fbc_dfk"]["runs not started"] == 1
    assert summary["fbc_dfk"]["mae j1 [rad]"][0] == rows[1]["mae j1 [rad]"]  # over the started run
    assert summary["fbc_dfk"]["worst run"] == 1
    text = summary_markdown(summarize([never]), "out")
    assert "| mae j1 [rad] |" not in text and "| of them, faulted before the task started [-] | 1 |" in text
    assert "| worst MAE run | — |" in text
    spec = replace(SMALL, scenarios=("paper-s3",))
    files = write_results(tmp_path, spec, [never])
    assert not (tmp_path / "paper-s3.png").exists() and all(f.exists() for f in files)


@pytest.mark.parametrize("n, workers", [(60, 2), (6000, 2), (61, 2), (5, 2), (100, 3), (1, 1)])
def test_chunks_keep_the_workers_busy_to_the_end(n, workers):
    """Every run once, in order; chunk sizes within one run of each other and the chunk count a
    multiple of the workers where there are enough runs, so no worker is left a chunk behind (the
    bench's 60 runs came in 15 chunks of 4: one of 2 workers ran 8, the other 7), and chunks small
    enough that the last one is a short tail (at least 32 per worker)."""
    from itbot.sweep import chunks

    parts = chunks(list(range(n)), workers)
    assert [r for part in parts for r in part] == list(range(n))
    sizes = {len(part) for part in parts}
    assert max(sizes) - min(sizes) <= 1 and max(sizes) <= 16
    assert len(parts) % workers == 0 or len(parts) == n
    assert len(parts) >= min(n, 32 * workers)
