"""Helpers of the end-to-end tests: `python -m itbot rt` as a subprocess on free loopback ports,
driven with plain pyzmq + msgpack (no client library), and a telemetry collector.

The arm is mounted horizontally so that it stays where it is while the drives are off; the deadline
silence and watchdog limits are raised because this shared machine stalls processes for tens of ms at times
(tests/test_cycle.py tests those checks exactly; tests/test_faults.py sets them where it needs them).
"""

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import zmq

from model.arm import inverse_kinematics

MODE = {"IDLE": 0, "ENABLED": 1, "RUNNING": 2, "STOPPING": 3, "FAULT": 4, "ESTOP": 5}
START = inverse_kinematics((0.15, 0.25), 1)  # the simple task's start point
TASK = {"task": "simple", "params": {"move_time": 1.0, "dwell": 0.2}}
PHYSICS = '[robot]\nmounting = "horizontal"\n'
CONFIG = PHYSICS + ("[safety]\nmissed_deadlines = 100000\nwatchdog_gap = 2.0\nsilence_cycles = {silence}\n"
                    "{extra}")
# A starved FPGA-sim process freezes virtual time (it runs only the newest queued step) while the RT
# side keeps predicting real-time motion: after a long freeze the innovation and following error grow
# although nothing is wrong with the robot, and the back-EMF speed (the plant's) parts from the
# estimate's. The fpga tests tolerate that; test_cycle.py and test_stuck_sensor.py test the checks.
FPGA_SAFETY = "innovation_counts = 300\nfollowing_error = 0.3\nemf_travel = 0.3\n"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def req_socket(ctx, endpoint, sockopts=None, keep=None, timeout_ms=5000):
    """A REQ socket connected to `endpoint` with `sockopts` (CURVE keys), LINGER 0 and a receive
    timeout; appended to `keep` (a list the test closes at the end) if given."""
    sock = ctx.socket(zmq.REQ)
    for opt, value in (sockopts or {}).items():
        sock.setsockopt(opt, value)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
    sock.connect(endpoint)
    if keep is not None:
        keep.append(sock)
    return sock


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


def plant_children(pid):
    """The children of daemon `pid` other than its task builder (rtd.taskbuild)."""
    out = []
    for kid in children(pid):
        try:
            with open(f"/proc/{kid}/cmdline", "rb") as fh:
                if b"rtd.taskbuild" not in fh.read():
                    out.append(kid)
        except OSError:
            pass
    return out


class Collector(threading.Thread):
    """Subscribes to itbot/state and keeps (seq, mode, tau1, tau2, err1, err2, fault, late_us,
    period_us, slot) per sample (COLUMNS)."""

    COLUMNS = ("seq", "mode", "tau1", "tau2", "err1", "err2", "fault", "late_us", "period_us", "slot")

    def __init__(self, ctx, endpoint, sockopts=None):
        super().__init__(daemon=True)
        self.sock = ctx.socket(zmq.SUB)
        for opt, value in (sockopts or {}).items():
            self.sock.setsockopt(opt, value)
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
                tau = s["tau"]
                self.rows.append((s["seq"], s["mode"], tau[0], tau[1], *err, s["fault"], s["late_us"],
                                  s["period_us"], s["slot"]))
        self.sock.close()

    def array(self):
        return np.array(list(self.rows), dtype=float).reshape(-1, len(self.COLUMNS))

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
    """The daemon subprocess. `config` replaces the whole TOML file (default: CONFIG with `silence`
    and `safety`); `sockopts` go on the test's own sockets (CURVE keys)."""

    def __init__(self, tmp_path, *args, silence=100, safety="", config=None, sockopts=None, q0=START):
        self.cmd = f"tcp://127.0.0.1:{free_port()}"
        self.tel = f"tcp://127.0.0.1:{free_port()}"
        self.sockopts = sockopts or {}
        path = tmp_path / "rt.toml"
        path.write_text(CONFIG.format(silence=silence, extra=safety) if config is None else config)
        self.log = open(tmp_path / "daemon.log", "w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "itbot", "rt", "--config", str(path), "--command-endpoint", self.cmd,
             "--telemetry-endpoint", self.tel, "--plant-opt", f"q0=[{q0[0]}, {q0[1]}]", *args],
            stdout=self.log, stderr=subprocess.STDOUT)
        self.ctx = zmq.Context()
        self.req = None
        self._new_req()
        self.telemetry = Collector(self.ctx, self.tel, self.sockopts)
        self.telemetry.start()

    def _new_req(self):
        if self.req is not None:
            self.req.close(0)
        self.req = self.ctx.socket(zmq.REQ)
        for opt, value in self.sockopts.items():
            self.req.setsockopt(opt, value)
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
