"""Session metrics and `itbot hmi report`: SPARC's known properties, the work share's physics, and the
report of a simulated session written to MCAP with the mcap library's own writer (not our recorder)."""

import json
import math
import threading

import matplotlib.image as mpimg
import numpy as np
import pytest
from mcap.writer import Writer
from test_hmi_client import FakeDaemon

from hmi import session as H
from hmi.client import Client
from itbot.cli import main
from itbot.scenarios import run_scenario
from wire.state import MODE_RUNNING

FS = 1000.0


def _min_jerk_speed(T, amplitude=1.0):
    s = np.arange(0.0, T, 1.0 / FS) / T
    return amplitude * 30.0 * s ** 2 * (1.0 - s) ** 2 / T


def test_sparc_is_dimensionless_and_ranks_jerky_movements_lower():
    """SPARC is independent of a movement's duration and amplitude (Balasubramanian et al. 2015)
    and falls with oscillation and sub-movements."""
    reach = H.sparc(_min_jerk_speed(1.0), FS)
    assert reach == pytest.approx(-1.40, abs=0.01)
    for T, amp in ((0.5, 1.0), (2.0, 0.2), (1.0, 5.0)):
        assert H.sparc(_min_jerk_speed(T, amp), FS) == pytest.approx(reach, abs=1e-6)
    t = np.arange(0.0, 2.0, 1.0 / FS)
    wobbly = _min_jerk_speed(2.0) * (1.0 + 0.3 * np.sin(2 * np.pi * 3.0 * t))
    two = np.zeros_like(t)
    two[:1000] += _min_jerk_speed(1.0)
    two[800:] += _min_jerk_speed(1.2)
    assert H.sparc(wobbly, FS) < reach - 0.3 and H.sparc(two, FS) < reach - 0.3


def _session(force_along):
    """A 1 s straight reach of 0.2 m along x (joint 1 only, J = 1 m: tau = f), the patient pushing
    with `force_along` N in the direction of motion (negative: against it)."""
    t = np.arange(0.0, 1.5, 1.0 / FS)
    s = np.clip(t / 1.0, 0.0, 1.0)
    pos = 0.2 * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)
    vel = np.gradient(pos, t)
    x = np.column_stack([0.1 + pos, np.full_like(t, 0.3)])
    f = np.column_stack([np.where(vel > 0, force_along, 0.0), np.zeros_like(t)])
    return H.Session(t, np.column_stack([pos, np.zeros_like(t)]), np.column_stack([vel, np.zeros_like(t)]),
                     x, x.copy(), f.copy(), f, "synthetic")


def test_work_share_follows_the_sign_of_the_patient_power():
    helping, resisting = H.session_metrics(_session(2.0)), H.session_metrics(_session(-2.0))
    assert helping["movements"] == resisting["movements"] == 1
    assert helping["patient_work_j"] == pytest.approx(2.0 * 0.2, rel=0.02)  # F x distance
    assert helping["robot_share_pct"] == pytest.approx(0.0, abs=1e-9)
    assert resisting["robot_work_j"] == pytest.approx(0.4, rel=0.02) and resisting["patient_share_pct"] == 0.0
    m = helping["per_movement"][0]
    # the movement is where the speed exceeds 5 % of its peak: all but the first and last 0.4 mm
    assert m["path_mm"] == pytest.approx(200.0, rel=0.01)
    assert m["peak_speed_m_s"] == pytest.approx(0.375, rel=0.02)
    assert helping["rom_handle_mm"][0] == pytest.approx(200.0, rel=1e-3)


def write_state_mcap(path, samples, schema=b"{}"):
    """itbot/state samples (dicts, 1 ms apart) in an MCAP made by the mcap library's own Writer."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema_id = w.register_schema("itbot/state", "jsonschema", schema)
        channel = w.register_channel("itbot/state", "json", schema_id)
        for k, sample in enumerate(samples):
            w.add_message(channel, k * 1_000_000, json.dumps(sample).encode(), k * 1_000_000)
        w.finish()


def _write_mcap(path, result):
    """The simulated run as itbot/state samples, with the real state schema."""
    from hmi.schemas import state_schema

    s = result.session()
    write_state_mcap(path, ({"t": float(s.t[k]), "seq": k, "mode": MODE_RUNNING, "q_hat": s.q[k].tolist(),
                             "dq_hat": s.dq[k].tolist(), "x": s.x[k].tolist(), "x_ref": s.x_ref[k].tolist(),
                             "tau_patient": s.tau_patient[k].tolist(), "f_patient": s.f_patient[k].tolist()}
                            for k in range(len(s.t))), json.dumps(state_schema()).encode())


def test_report_of_a_simulated_session(tmp_path, capsys):
    result, _ = run_scenario("simple-task", "full")
    path = tmp_path / "sim.mcap"
    _write_mcap(path, result)
    out = tmp_path / "report"
    assert main(["hmi", "report", str(path), "--out", str(out), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    direct = H.session_metrics(result.session())
    assert printed["movements"] == direct["movements"] == 2  # the simple task: out and back once
    assert len(printed["per_repetition"]) == 1
    assert printed["patient_work_j"] == pytest.approx(direct["patient_work_j"], rel=1e-6)
    assert printed["rom_handle_mm"][0] == pytest.approx(200.0, rel=0.05)  # 0.15 -> 0.35 m
    assert all(-2.0 < m["sparc"] < -1.3 for m in printed["per_movement"])  # near a minimum-jerk reach
    md = (out / "report.md").read_text()
    for label in ("range of motion", "| deg |", "| mm |", "| m/s |", "SPARC", "| J |", "(m/s)", "(J)",
                  "Balasubramanian"):
        assert label in md, label
    img = mpimg.imread(out / "report.png")
    assert img.shape[0] > 500 and img[..., :3].std() > 0.05  # a drawn page, not a blank one
    assert main(["hmi", "report", str(tmp_path / "missing.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err


def test_report_refuses_a_recording_without_the_effort_fields(tmp_path, capsys):
    path = tmp_path / "old.mcap"
    write_state_mcap(path, ({"t": k * 1e-3, "seq": k, "x": [0, 0]} for k in range(10)))
    assert main(["hmi", "report", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lack" in err[0]


def test_record_and_sim_write_the_report(tmp_path, capsys):
    fake = FakeDaemon(task_duration=0.8)
    try:
        client = Client(fake.endpoint)
        timer = threading.Timer(0.3, lambda: (client.enable(), client.start("simple")))
        timer.start()
        code = main(["hmi", "--endpoint", fake.endpoint, "--telemetry-endpoint", fake.telemetry_endpoint,
                     "record", str(tmp_path / "r.mcap"), "--duration", "1.5",
                     "--report", str(tmp_path / "rr"), "--json"])
        timer.join()
    finally:
        fake.close()
    assert code == 0
    info = json.loads(capsys.readouterr().out)
    assert [p.rsplit("/", 1)[-1] for p in info["report"]] == ["report.png", "report.md"]
    assert main(["sim", "--scenario", "simple-task", "--duration", "3", "--report", str(tmp_path / "s")]) == 0
    assert (tmp_path / "s" / "simple-task-full-report.md").is_file()
    saved = json.loads((tmp_path / "s" / "simple-task-full-report.json").read_text())
    assert not math.isnan(saved["duration_s"])
