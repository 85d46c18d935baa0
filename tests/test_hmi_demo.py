"""`itbot demo`: daemon + HMI + recording + plots in one command, and nothing left running after it,
also when interrupted with Ctrl-C."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from hmi.launch import DaemonProcess
from hmi.recording import check_continuity, read_recording

pytestmark = pytest.mark.skipif(importlib.util.find_spec("rtd.daemon") is None,
                                reason="the RT daemon is not part of this build")
SHORT = ["-p", "move_time=1.0", "-p", "dwell=0.2"]  # a few seconds of task instead of about ten


def alive(pid: int) -> bool:
    """True while the process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


def daemon_pid(stderr: str) -> int:
    m = re.search(r"daemon ready \(pid (\d+)\)", stderr)
    assert m, stderr
    return int(m.group(1))


def test_demo_runs_the_task_records_plots_and_cleans_up(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "itbot", "demo", "--out", str(out), *SHORT],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for step in ("[1/5]", "[2/5]", "[3/5]", "[4/5]", "[5/5]"):
        assert step in proc.stderr
    assert "mae_deg" in proc.stdout and "cartesian |e|" in proc.stdout
    assert not alive(daemon_pid(proc.stderr))
    files = {p.name for p in out.iterdir()}
    assert {"demo-simple.mcap", "cartesian.png", "joints.png", "metrics.json", "daemon.log"} <= files
    m = json.loads((out / "metrics.json").read_text())
    assert m["window"] == "RUNNING" and m["samples"] > 1000
    assert all(math.isfinite(v) for k in ("mae_rad", "sde_rad", "max_abs_err_deg", "xy_mae_mm") for v in m[k])
    rec = read_recording(out / "demo-simple.mcap")
    assert rec.complete and check_continuity(rec)["first_seq"] == rec.samples[0]["seq"]
    assert rec.samples[-1]["mode"] == 0  # recorded through the disable at the end


def test_ctrl_c_during_the_task_shuts_everything_down(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "itbot", "demo", "--out", str(out), "-p", "move_time=3.0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = ""
    try:
        deadline = time.monotonic() + 240
        while "[3/5]" not in err and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            err += line
        assert "[3/5]" in err, err
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)  # what Ctrl-C does in the terminal (the daemon has its own session)
        rest, _ = proc.communicate(timeout=60)
        err += _
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130, err
    assert "[4/5] shutting down" in err
    pid = daemon_pid(err)
    for _ in range(50):
        if not alive(pid):
            break
        time.sleep(0.1)
    assert not alive(pid)
    rec = read_recording(out / "demo-simple.mcap")
    assert rec.complete and {1, 2} <= {s["mode"] for s in rec.samples}  # closed properly, task inside
    assert os.path.getsize(out / "daemon.log") > 0


def test_a_daemon_that_cannot_start_reports_its_log(tmp_path):
    d = DaemonProcess("virtual", ["--plant-opt", "interaction=bogus"], log_path=tmp_path / "d.log")
    with pytest.raises(RuntimeError, match=r"(?s)exited during start-up \(exit status 2\)") as info:
        d.start(60)
    assert "interaction='bogus'" in str(info.value)  # the daemon's own message, from its log
    assert not d.running and d.pid is None
