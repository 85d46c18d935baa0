"""The HMI end to end against a real `itbot rt --plant virtual` subprocess (one for the module).

Checks that need the real daemon: its task validation (joint limits, workspace, speed) reaches the
user as a clear message with exit status 2 and no motion; record -> run -> plot on real telemetry;
the deadman heartbeat; e-stop and reset from the CLI; the monitor's e-stop key.
"""

from __future__ import annotations

import importlib.util
import math
import threading
import time

import pytest
from test_hmi_monitor import PtyMonitor

from hmi.client import Client, DaemonError, Heartbeat
from hmi.launch import DaemonProcess
from hmi.recording import check_continuity, read_recording, record
from hmi.tasks import reach_of
from itbot.cli import main

pytestmark = pytest.mark.skipif(importlib.util.find_spec("rtd.daemon") is None,
                                reason="the RT daemon is not part of this build")
REST_Q0 = "[0.331812, 1.104031]"  # rad: the handle at (0.15, 0.25) m, where the tasks start


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    where = tmp_path_factory.mktemp("daemon")
    config = where / "rt.toml"  # these tests are about the HMI: a loaded test machine must not trip
    # DEADLINE_MISSED (or WATCHDOG) in the middle of one
    config.write_text("[safety]\nmissed_deadlines = 1000\nwatchdog_gap = 2.0\n")
    d = DaemonProcess("virtual", ["--plant-opt", f"q0={REST_Q0}", "--config", str(config), "--quiet"],
                      log_path=where / "daemon.log")
    d.start(300)
    yield d
    assert d.stop() == 0  # SIGTERM: a clean shutdown


@pytest.fixture
def client(daemon):
    with Client(daemon.command_endpoint, 2.0, telemetry_endpoint=daemon.telemetry_endpoint) as c:
        yield c


def reset(c: Client) -> dict:
    """`reset`, retried while the daemon refuses it for a passing reason (a few late cycles on a
    loaded machine); ends in IDLE."""
    deadline = time.monotonic() + 10.0
    while True:
        try:
            return c.reset()
        except DaemonError as exc:
            if exc.code != "REJECTED" or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def enabled(c: Client) -> dict:
    """Bring the daemon to ENABLED from wherever the previous test left it."""
    st = c.status()
    if st["mode"] in ("FAULT", "ESTOP"):
        reset(c)
    if st["mode"] in ("RUNNING", "STOPPING"):
        c.stop()
    st = c.wait_mode(("IDLE", "ENABLED"), 10.0)
    if st["mode"] == "IDLE":
        c.wait_ready(10.0)  # after a reset the estimator must settle again
        c.enable()
    st = c.wait_mode(("ENABLED",), 10.0)
    assert st["mode"] == "ENABLED", st
    return st


def hmi(daemon, *argv):
    return main(["hmi", "--endpoint", daemon.command_endpoint, "--telemetry-endpoint",
                 daemon.telemetry_endpoint, *argv])


def latest_sample(c: Client) -> dict:
    with c.subscribe() as sub:
        for _ in range(50):
            sub.recv(100)
            if sub.last_sample is not None:
                return sub.last_sample
    raise AssertionError("no telemetry")


def test_status_tasks_and_config(daemon, client, capsys):
    assert hmi(daemon, "status") == 0
    out = capsys.readouterr().out
    assert "mode        " in out and "cycles" in out
    assert hmi(daemon, "tasks") == 0
    out = capsys.readouterr().out
    assert "joint-move" in out and "-p q1_deg=" in out and "[-85.0, 85.0] deg" in out
    assert reach_of(client.get_config()) == pytest.approx((0.05, 0.55))
    assert hmi(daemon, "gains") == 0 and "kp [" in capsys.readouterr().out


INVALID = [  # (task, params, words of the message); the first six the HMI catches, the rest the daemon
    ("dance", [], "unknown task 'dance'"),
    ("simple", ["bogus=1"], "unknown parameter 'bogus'"),
    ("simple", ["move_time=fast"], "must be a number"),
    ("simple", ["move_time=0.1"], "must be in [0.5, 60.0] s"),
    ("simple", ["elbow=0"], "must be one of +1, -1"),
    ("reach", ["x=0.5", "y=0.5"], "out of reach"),
    ("reach", ["x=-0.5", "y=0.12"], "joint 1 position"),  # beyond +85 deg on the way
    ("joint-move", ["q1_deg=80", "q2_deg=179", "move_time=0.5"], "velocity"),
    ("joint-move", ["q1_deg=0", "q2_deg=0"], "workspace limit"),
    ("simple", ["x1=0.45", "move_time=0.5"], "joint 1 velocity"),
    ("paper-sinusoid", [], "simulation only"),
]


def test_every_invalid_task_parameter_is_refused_and_nothing_moves(daemon, client, capsys):
    enabled(client)
    before = latest_sample(client)
    for task, params, words in INVALID:
        argv = ["run", task, *(a for p in params for a in ("-p", p))]
        assert hmi(daemon, *argv) == 2, (task, params)
        err = capsys.readouterr().err
        assert "BAD_ARGS" in err and words in err, (task, params, err)
    st = client.status()
    after = latest_sample(client)
    assert st["mode"] == "ENABLED" and st["task"] is None
    assert after["mode"] == 1 and after["q_ref"] == before["q_ref"]  # the hold reference never moved
    assert max(abs(a - b) for a, b in zip(after["q"], before["q"], strict=True)) < 0.03


def test_record_run_plot_on_real_telemetry(daemon, client, tmp_path, capsys):
    enabled(client)
    path, stop = tmp_path / "run.mcap", threading.Event()
    result = {}

    def recorder():
        with client.subscribe(rcvhwm=100_000) as sub:
            result["stats"] = record(sub, path, stop=stop, flush_interval=0.25)

    th = threading.Thread(target=recorder)
    th.start()
    try:
        time.sleep(0.5)
        assert hmi(daemon, "run", "simple", "-p", "move_time=1.0", "-p", "dwell=0", "--wait") == 0
        time.sleep(0.3)
    finally:
        stop.set()
        th.join(10)
    stats, rec = result["stats"], read_recording(path)
    cont = check_continuity(rec)
    assert rec.complete and cont["samples"] == stats.samples > 1000
    assert cont["samples"] + cont["missing"] == cont["last_seq"] - cont["first_seq"] + 1
    assert cont["missing"] == stats.missing and len(rec.gaps) == len(stats.gaps)  # every gap is in the file
    assert {s["mode"] for s in rec.samples} >= {1, 2}
    out = tmp_path / "figs"
    assert hmi(daemon, "plot", str(path), "--out", str(out)) == 0
    assert "mae_rad" in capsys.readouterr().out
    import json

    m = json.loads((out / "metrics.json").read_text())
    assert m["window"] == "RUNNING" and m["samples"] > 1000
    assert all(math.isfinite(v) for k in ("mae_deg", "max_abs_err_deg", "xy_max_abs_err_mm") for v in m[k])
    assert m["cart_max_err_mm"] < 20.0 and max(m["max_abs_err_deg"]) < 5.0  # tracked, not wild


def test_deadman_heartbeat(daemon, client):
    enabled(client)
    with Heartbeat(daemon.command_endpoint, period=0.1, deadman=True):
        time.sleep(0.8)
        assert client.status()["heartbeat"]["armed"]
    time.sleep(0.8)  # disarmed on stop: no fault although nobody beats
    st = client.status()
    assert st["mode"] == "ENABLED" and not st["heartbeat"]["armed"], st
    client.heartbeat("arm")  # and now nobody beats
    st = client.wait_mode(("FAULT",), 3.0)
    assert st["mode"] == "FAULT" and "HEARTBEAT_LOST" in st["faults"]
    assert st["fault"]["category"] == 1  # a controlled stop, then the brakes, then the torque goes
    deadline = time.monotonic() + 3.0
    while (st := client.status())["fault"]["holding"] and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not st["fault"]["holding"] and st["brake"]["state"] == "engaged", st
    assert reset(client)["mode"] == "IDLE"


def test_estop_and_reset_from_the_cli(daemon, client, capsys):
    enabled(client)
    assert hmi(daemon, "estop", "--reason", "e2e") == 0 and "mode ESTOP" in capsys.readouterr().out
    assert hmi(daemon, "run", "hold") == 1 and "INVALID_STATE" in capsys.readouterr().err
    for _ in range(20):  # the daemon refuses (REJECTED, exit 1) while cycles are late: retry
        if (rc := hmi(daemon, "reset")) != 1:
            break
        assert "REJECTED" in capsys.readouterr().err
        time.sleep(0.2)
    assert rc == 0 and client.status()["mode"] == "IDLE"
    with pytest.raises(DaemonError) as info:
        client.disable()
    assert info.value.code == "INVALID_STATE"


def test_monitor_estop_key_on_the_real_daemon(daemon, client):
    enabled(client)
    mon = PtyMonitor(daemon.command_endpoint, daemon.telemetry_endpoint)
    try:
        mon.wait_for("MODE ENABLED")
        mon.wait_for("samples/s")
        mon.key("e")
        mon.wait_for("E-STOP SENT AND ACKNOWLEDGED")
        mon.wait_for("MODE ESTOP")
        mon.key("q")
    finally:
        assert mon.close() == 0
    assert client.status()["mode"] == "ESTOP"
    reset(client)
