"""End to end: `python -m itbot rt` as a subprocess, driven with plain pyzmq + msgpack (no client library).

The arm is mounted horizontally here so that it stays where it is while the drives are off (with the
default vertical mounting it falls in IDLE, which tests/test_cycle.py covers); the deadline and
silence limits are raised because this shared machine stalls processes for tens of ms at times, and
those checks are tested exactly in tests/test_cycle.py.
"""

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import zmq

from rt_core.model import inverse_kinematics

pytestmark = pytest.mark.slow

MODE = {"IDLE": 0, "ENABLED": 1, "RUNNING": 2, "STOPPING": 3, "FAULT": 4, "ESTOP": 5}
START = inverse_kinematics((0.15, 0.25), 1)  # the simple task's start point
TASK = {"task": "simple", "params": {"move_time": 1.0, "dwell": 0.2}}
PHYSICS = '[robot]\nmounting = "horizontal"\n'
CONFIG = PHYSICS + "[safety]\nmissed_deadlines = 100000\nsilence_cycles = {silence}\n{extra}"
# A starved FPGA-sim process freezes virtual time (it runs only the newest queued step) while the RT
# side keeps predicting real-time motion: after a long freeze the innovation and following error grow
# although nothing is wrong with the robot. The fpga tests tolerate that; test_cycle.py tests the checks.
FPGA_SAFETY = "innovation_counts = 300\nfollowing_error = 0.3\n"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children(pid):
    """PIDs whose parent is `pid` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (OSError, IndexError, ValueError):
                pass
    return out


class Collector(threading.Thread):
    """Subscribes to itbot/state and keeps (seq, mode, tau1, tau2, err1, err2, fault) per sample."""

    def __init__(self, ctx, endpoint):
        super().__init__(daemon=True)
        self.sock = ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.RCVHWM, 100000)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"itbot/state")
        self.sock.connect(endpoint)
        self.rows = []
        self.stop = threading.Event()

    def run(self):
        while not self.stop.is_set():
            if not self.sock.poll(50):
                continue
            topic, payload = self.sock.recv_multipart()
            for s in msgpack.unpackb(payload, raw=False):
                err = (s["q_true"][0] - s["q_ref"][0], s["q_true"][1] - s["q_ref"][1])
                self.rows.append((s["seq"], s["mode"], s["tau"][0], s["tau"][1], *err, s["fault"]))
        self.sock.close()

    def array(self):
        return np.array(list(self.rows), dtype=float).reshape(-1, 7)

    def wait_for(self, n=1, timeout=20.0):
        deadline = time.monotonic() + timeout
        while len(self.rows) < n:
            assert time.monotonic() < deadline, "no telemetry"
            time.sleep(0.01)

    def until(self, seq, timeout=20.0):
        """All rows up to cycle `seq` (the subscriber may lag behind the daemon)."""
        deadline = time.monotonic() + timeout
        while not self.rows or self.rows[-1][0] < seq:
            assert time.monotonic() < deadline, f"telemetry did not reach seq {seq}"
            time.sleep(0.01)
        return self.array()


class Daemon:
    def __init__(self, tmp_path, *args, silence=100, safety=""):
        self.cmd = f"tcp://127.0.0.1:{free_port()}"
        self.tel = f"tcp://127.0.0.1:{free_port()}"
        config = tmp_path / "rt.toml"
        config.write_text(CONFIG.format(silence=silence, extra=safety))
        self.log = open(tmp_path / "daemon.log", "w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "itbot", "rt", "--config", str(config), "--command-endpoint", self.cmd,
             "--telemetry-endpoint", self.tel, "--plant-opt", f"q0=[{START[0]}, {START[1]}]", *args],
            stdout=self.log, stderr=subprocess.STDOUT)
        self.ctx = zmq.Context()
        self.req = None
        self._new_req()
        self.telemetry = Collector(self.ctx, self.tel)
        self.telemetry.start()

    def _new_req(self):
        if self.req is not None:
            self.req.close(0)
        self.req = self.ctx.socket(zmq.REQ)
        self.req.setsockopt(zmq.RCVTIMEO, 5000)
        self.req.setsockopt(zmq.LINGER, 0)
        self.req.connect(self.cmd)

    def raw(self, *frames):
        self.req.send_multipart(list(frames))
        return msgpack.unpackb(self.req.recv(), raw=False)

    def call(self, cmd, args=None, **extra):
        msg = {"cmd": cmd, "client": "test", **extra}
        if args is not None:
            msg["args"] = args
        return self.raw(msgpack.packb(msg, use_bin_type=True))

    def ok(self, cmd, args=None):
        reply = self.call(cmd, args)
        assert reply["ok"], reply
        return reply["result"]

    def error(self, cmd, args=None):
        reply = self.call(cmd, args)
        assert not reply["ok"], reply
        return reply["error"]["code"]

    def status(self):
        return self.ok("status")

    def wait_ready(self, timeout=120.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.output()
            try:
                s = self.status()
                if s["running"] and s["estimator_ready"]:
                    return s
            except zmq.Again:
                self._new_req()
            time.sleep(0.05)
        raise AssertionError("daemon not ready: " + self.output())

    def wait_mode(self, mode, timeout=30.0):
        deadline = time.monotonic() + timeout
        while (s := self.status())["mode"] != mode:
            assert time.monotonic() < deadline, f"mode {s['mode']}, want {mode}: {s['fault']}"
            time.sleep(0.02)
        return s

    def output(self):
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def terminate(self):
        """SIGTERM: exit status 0, sockets closed, no child process left."""
        kids = children(self.proc.pid)
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(30)
        self.close()
        assert rc == 0, self.output()
        time.sleep(0.2)
        for pid in kids:
            assert not running(pid), f"child {pid} left behind"
        return kids

    def close(self):
        self.telemetry.stop.set()
        self.telemetry.join(2)
        self.req.close(0)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.ctx.term()
        self.log.close()


def running(pid):
    """True if process `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def assert_gap_free(rows):
    seqs = rows[:, 0]
    assert len(seqs) > 100 and np.all(np.diff(seqs) == 1), f"gaps at {np.flatnonzero(np.diff(seqs) != 1)[:5]}"


def run_task(d, max_error, typical_error):
    """(enable ->) simple task -> check RUNNING then ENABLED, tracking from q_true - q_ref: at most
    `max_error`, median below `typical_error` (rad)."""
    if d.status()["mode"] == "IDLE":
        d.ok("enable")
    seq0 = d.wait_mode("ENABLED")["seq"]  # by cycle number: the subscriber may still be catching up
    result = d.ok("start", TASK)
    assert result["mode"] == "RUNNING" and result["task"] == "simple" and result["duration"] > 2.8
    assert d.status()["task"] == "simple"
    time.sleep(result["duration"] + 0.3)
    end = d.wait_mode("ENABLED", timeout=10.0)["seq"] + 100
    rows = d.telemetry.until(end)
    rows = rows[(rows[:, 0] >= seq0) & (rows[:, 0] <= end)]
    modes = rows[:, 1]
    running = np.flatnonzero(modes == MODE["RUNNING"])
    assert running.size >= 0.9 * result["samples"]
    assert np.all(modes[running[-1] + 1:] == MODE["ENABLED"])
    assert np.all(modes[:running[0]] == MODE["ENABLED"])
    err = np.abs(rows[running][:, 4:6])
    assert np.all(err.max(axis=0) < max_error), f"tracking error {err.max(axis=0)} rad"
    assert np.all(np.median(err, axis=0) < typical_error), np.median(err, axis=0)
    return rows


# ------------------------------------------------------------------ virtual plant


@pytest.fixture(scope="module")
def virtual(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("virtual"))
    d.wait_ready()
    d.telemetry.wait_for(10)
    yield d
    d.close()


def test_garbage_is_answered_with_errors_and_changes_nothing(virtual):
    d = virtual
    d.ok("enable")
    d.wait_mode("ENABLED")
    before = d.status()
    assert d.raw(b"\xc1\x00garbage")["error"]["code"] == "BAD_MSGPACK"
    assert d.raw(msgpack.packb([1, 2, 3]))["error"]["code"] == "NOT_A_MAP"
    assert d.raw(msgpack.packb({"cmd": "status"}), b"x")["error"]["code"] == "BAD_REQUEST"
    assert d.raw(b"\x00" * 70000)["error"]["code"] == "TOO_LARGE"
    reply = d.call("launch", id=7)
    assert reply["error"]["code"] == "UNKNOWN_COMMAND" and reply["id"] == 7
    assert d.error("set_gains", {"kp": [math.nan, 10.0]}) == "BAD_ARGS"
    assert d.error("set_gains", {"kd": [math.inf, 10.0]}) == "BAD_ARGS"
    assert d.error("set_gains", {"kp": [0.0, 10.0]}) == "BAD_ARGS"  # rt_core.control's domain check
    assert d.error("start", {"task": "simple", "params": {"move_time": 0.1}}) == "BAD_ARGS"
    assert d.error("start", {"task": "simple", "params": {"speed": 1}}) == "BAD_ARGS"
    assert d.error("start", {"task": "circle"}) == "BAD_ARGS"
    reply = d.call("start", {"task": "paper-sinusoid"})
    assert reply["error"]["code"] == "BAD_ARGS" and "simulation only" in reply["error"]["message"]
    assert d.error("set_controller", {"kind": "fbc", "preset": "nope"}) == "BAD_ARGS"
    assert d.error("enable") == "INVALID_STATE"  # enable twice
    assert d.error("reset") == "INVALID_STATE"  # nothing to reset
    assert d.error("stop") == "INVALID_STATE"  # no task
    after = d.status()
    assert after["mode"] == "ENABLED" and after["faults"] == [] and after["gains"] == before["gains"]
    assert after["commands"]["errors"] >= 15


def test_simple_task_gap_free_and_tracking(virtual):
    rows = run_task(virtual, max_error=0.01, typical_error=0.002)
    assert np.all(rows[:, 6] == 0)


def test_estop_latency_in_cycles_then_reset(virtual):
    d = virtual
    result = d.ok("start", TASK)
    assert result["mode"] == "RUNNING"
    time.sleep(0.8)
    reply = d.ok("estop", {"reason": "test"})
    received = reply["received_seq"]
    assert reply["mode"] == "ESTOP" and 0 <= reply["latency_cycles"] <= 2
    rows = d.telemetry.until(received + 100)
    after = rows[rows[:, 0] >= received]
    first = after[(after[:, 1] == MODE["ESTOP"]) & (after[:, 2] == 0) & (after[:, 3] == 0)][0]
    assert first[0] - received <= 2
    assert np.all(after[after[:, 0] >= first[0]][:, 2:4] == 0)  # torque stays off
    before = rows[(rows[:, 0] < received) & (rows[:, 0] > received - 50)]
    assert np.all(before[:, 1] == MODE["RUNNING"]) and np.any(before[:, 2] != 0)
    s = d.status()
    assert s["mode"] == "ESTOP" and "ESTOP" in s["faults"] and s["estop"]["reason"] == "test"
    assert d.error("enable") == "INVALID_STATE"
    assert d.ok("reset")["mode"] == "IDLE"


def test_virtual_telemetry_was_gap_free_and_sigterm_exits_zero(virtual):
    time.sleep(0.1)
    assert_gap_free(virtual.telemetry.array())
    status = virtual.status()
    assert status["telemetry"]["dropped_samples"] == 0 and status["telemetry"]["overrun_samples"] == 0
    virtual.terminate()


# ------------------------------------------------------------------ fpga plant (spawned process)


def _fpga(tmp_path, silence=1000):
    physics = tmp_path / "physics.toml"
    physics.write_text(PHYSICS)
    d = Daemon(tmp_path, "--plant", "fpga", "--plant-opt", "spawn=true", "--plant-opt", f"config={physics}",
               silence=silence, safety=FPGA_SAFETY)
    d.wait_ready()
    d.telemetry.wait_for(10)
    return d


def test_fpga_task_gap_free_and_sigterm_stops_the_fpga_process(tmp_path):
    """The FPGA process may be starved by other jobs: plant silence is tolerated up to 1 s here."""
    d = _fpga(tmp_path)
    try:
        kids = children(d.proc.pid)
        assert len(kids) == 1  # the spawned FPGA-sim process
        run_task(d, max_error=0.3, typical_error=0.003)
        assert_gap_free(d.telemetry.array())
        assert d.status()["plant"]["fresh"] > 1000
    except BaseException:
        d.close()
        raise
    assert d.terminate() == kids


def test_fpga_killed_mid_task_faults_with_zero_torque_and_reset_is_refused(tmp_path):
    silence = 300  # the FPGA process itself gets starved for 100 ms at times on a loaded machine
    d = _fpga(tmp_path, silence=silence)
    try:
        (fpga,) = children(d.proc.pid)
        d.ok("enable")
        d.wait_mode("ENABLED")
        d.ok("start", TASK)
        time.sleep(0.8)
        seq_before = d.status()["seq"]
        os.kill(fpga, signal.SIGKILL)
        s = d.wait_mode("FAULT", timeout=10.0)
        assert s["fault"]["code"] == "PLANT_SILENT", s["fault"]
        assert s["fault"]["seq"] - seq_before <= silence + 200  # bounded: the limit plus the kill's delay
        fault_seq = s["fault"]["seq"]
        rows = d.telemetry.until(fault_seq + 100)
        after = rows[rows[:, 0] >= fault_seq]
        assert after[0, 0] == fault_seq and np.all(after[:, 1] == MODE["FAULT"])
        assert np.all(after[:, 2:4] == 0)
        assert np.any(rows[(rows[:, 0] < fault_seq) & (rows[:, 0] > fault_seq - 100)][:, 2] != 0)
        reply = d.call("reset")
        assert reply["error"]["code"] == "REJECTED" and "PLANT_SILENT" in reply["error"]["message"]
        time.sleep(0.3)
        assert d.status()["mode"] == "FAULT"
        assert d.error("reset") == "REJECTED"
        assert_gap_free(d.telemetry.array())  # the loop kept its rhythm without a plant
    except BaseException:
        d.close()
        raise
    d.terminate()


# ------------------------------------------------------------------ configuration errors


def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "itbot", "rt", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("content,args,text", [
    ("[safty]\nx = 1\n", (), "unknown section [safty]"),
    ("[safety]\nfollowing_error = -0.1\n", (), "[safety] following_error = -0.1"),
    ("[daemon]\nspin = 1\n", (), "unknown key [daemon] spin"),
    ("", ("--plant-opt", "q0=[1, 2, 3]"), "option q0"),
    ("", ("--can-interface", "vcan0"), "applies to the can plant only"),
])
def test_bad_configuration_exits_2_with_one_line_and_binds_nothing(tmp_path, content, args, text):
    port = free_port()
    config = tmp_path / "bad.toml"
    config.write_text(content)
    r = _cli("--config", str(config), "--command-endpoint", f"tcp://127.0.0.1:{port}", *args)
    assert r.returncode == 2 and text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))  # nothing was bound
