"""End to end: `python -m itbot rt` as a subprocess, driven with plain pyzmq + msgpack (no client library).

The arm is mounted horizontally here so that it stays where it is while the drives are off (with the
default vertical mounting it falls in IDLE, which tests/test_cycle.py covers); the deadline and
silence limits are raised because this shared machine stalls processes for tens of ms at times, and
those checks are tested exactly in tests/test_cycle.py. The helpers live in tests/daemon_process.py.
"""

import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import fields, replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from daemon_process import (
    FPGA_SAFETY,
    MODE,
    PHYSICS,
    START,
    TASK,
    Daemon,
    assert_gap_free,
    children,
    free_port,
    plant_children,
)

from drivers.virtual import VirtualPlant
from model.params import DEFAULT_PARAMS, with_overrides
from rt_core import state as ST
from rt_core.control import preset
from rt_core.plant import FAULT_DRIVE, RECOVERY_DONE, RECOVERY_FAILED, RECOVERY_RUNNING, SENS_FAULT, Recovery
from rt_core.safety import SafetyConfig
from rtd.config import DaemonConfig, SecurityConfig
from rtd.daemon import RtDaemon
from wire.protocol import Request, decode_reply, encode_request, estop_endpoint_for, udp_address

pytestmark = pytest.mark.slow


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


LONG_TASK = {"task": "repetitive", "params": {"cycles": 100, "move_time": 2.2, "dwell": 2.2}}  # 881 s


def test_an_estop_is_not_delayed_by_another_clients_long_task_build(virtual):
    """While one client's `start` of an 881 s task is being built (a 881k-row table, up to a second
    on this machine), another client's e-stop is answered first and latched within two cycles of
    its arrival; the build then finds the robot in ESTOP. The loop keeps its cycles meanwhile."""
    d = virtual
    if d.status()["mode"] != "IDLE":
        d.ok("reset")
    d.wait_ready()
    d.ok("enable")
    seq0 = d.wait_mode("ENABLED")["seq"]
    builder = d.ctx.socket(zmq.DEALER)
    builder.setsockopt(zmq.LINGER, 0)
    builder.connect(d.cmd)
    builder.send_multipart([b"", msgpack.packb({"cmd": "start", "id": 1, "args": LONG_TASK})])
    time.sleep(0.05)  # the build is under way (its first 50 ms)
    t0 = time.monotonic()
    reply = d.ok("estop", {"reason": "while building"})
    estop_done = time.monotonic()
    assert builder.poll(20000)
    start_done = time.monotonic()
    start = decode_reply(builder.recv_multipart()[1])
    builder.close(0)
    assert start_done > estop_done and reply["latched_seq"] - reply["received_seq"] <= 2, (reply, t0)
    assert reply["latency_ms"] < (estop_done - t0) * 1e3  # from the server's arrival, inside the round trip
    assert not start.ok and start.code in ("INVALID_STATE", "REJECTED"), start  # found ESTOP
    rows = d.telemetry.until(reply["latched_seq"] + 50)
    assert_gap_free(rows[rows[:, 0] >= seq0])
    assert d.status()["task_builder"]["builds"] >= 1
    assert d.ok("reset")["mode"] == "IDLE"


def test_the_estop_datagram_endpoint_latches_within_two_cycles_and_refuses_the_rest(virtual):
    """The daemon's e-stop datagram endpoint, beside the command port (udp, same number): anything
    but an e-stop is refused and changes nothing; an e-stop is latched within two cycles, its latency
    counted from the kernel's arrival stamp."""
    d = virtual
    assert d.ok("get_config")["endpoints"]["estop"] == estop_endpoint_for(d.cmd)
    if d.status()["mode"] != "IDLE":
        d.ok("reset")
    d.wait_ready()
    d.ok("enable")
    d.wait_mode("ENABLED")
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.settimeout(5.0)
    udp.connect(udp_address(estop_endpoint_for(d.cmd)))
    try:
        for frame in (msgpack.packb({"cmd": "disable", "id": 1}), msgpack.packb({"cmd": "reset"}), b"\xc1"):
            udp.send(frame)
            assert msgpack.unpackb(udp.recv(65536))["error"]["code"] == "BAD_REQUEST"
        before = d.status()
        assert before["mode"] == "ENABLED" and before["estop_datagrams"]["refused"] == {"BAD_REQUEST": 3}
        udp.send(msgpack.packb({"cmd": "estop", "id": 5, "args": {"reason": "panel"}}))
        reply = msgpack.unpackb(udp.recv(65536), raw=False)
    finally:
        udp.close()
    result = reply["result"]
    assert reply["ok"] and reply["id"] == 5 and result["mode"] == "ESTOP"
    assert 0 <= result["latched_seq"] - result["received_seq"] <= 2
    assert 0 <= result["flagged_ms"] <= result["latency_ms"]
    after = d.status()
    assert after["mode"] == "ESTOP" and after["estop"]["count"] == before["estop"]["count"] + 1
    assert after["estop"]["reason"] == "panel" and after["commands"]["urgent"] == before["commands"]["urgent"]
    assert after["estop_datagrams"]["estops"] == 1 and after["estop_datagrams"]["kernel_timestamps"]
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
        assert len(plant_children(d.proc.pid)) == 1  # the spawned FPGA-sim process (and the task builder)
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
        (fpga,) = plant_children(d.proc.pid)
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
    ("[safety]\nstuck_travel = 0.001\n", (), "stuck_travel = 0.001: must be at least 4 hall counts"),
    ('[safety]\nhold_faults = ["PLANT_FAULT"]\n', (), "'PLANT_FAULT' cannot be held"),
    ('[safety]\nhold_faults = "HEARTBEAT_LOST"\n', (), "must be a list of fault names"),
    ("[daemon]\nspin = 1\n", (), "unknown key [daemon] spin"),
    ("[therapy]\nbound_max = 0.01\n", (), "beyond [safety] following_error = 0.05 rad"),
    ("[therapy]\nforce = 50\n", (), "[therapy] therapy force = 50: must be in [0, 10] N"),
    ("", ("--plant-opt", "q0=[1, 2, 3]"), "option q0"),
    ("", ("--can-interface", "vcan0"), "--can-interface applies only to the can and can-zb12 plants"),
    ("[robot\n", (), "is not valid TOML"),
    ('[daemon]\ntelemetry_endpoint = "tcp://0.0.0.0:5556"\n', (), "reachable from other hosts"),
    ('[daemon]\ncommand_endpoint = "udp://x"\n', (), "must be tcp://HOST:PORT or ipc://PATH"),
    ('[daemon]\nestop_endpoint = "tcp://127.0.0.1:5"\n', (), "must be auto, off or udp://HOST:PORT"),
    ('[daemon]\nallow_fault_injection = "yes"\n', (), "must be true or false"),
    ("[security]\nrate_limit = 0\n", (), "[security] rate_limit = 0"),
    ('[security]\nserver_secret_key = "no.key"\nallowed_clients = "none"\n', (), "cannot read a zmq.auth"),
    ("", ("--plant", "nope"), "unknown plant kind 'nope'"),
    ("", ("--duration", "-1"), "--duration -1.0"),
    ("", ("--parent-pid", "1"), "--parent-pid 1: not this process's parent"),
    ("", ("--priority", "x"), "invalid int value"),
])
def test_bad_configuration_exits_2_with_one_line_and_binds_nothing(tmp_path, content, args, text):
    port = free_port()
    config = tmp_path / "bad.toml"
    config.write_text(content)
    r = _cli("--config", str(config), "--command-endpoint", f"tcp://127.0.0.1:{port}", *args)
    assert r.returncode == 2 and text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))  # nothing was bound


def _documented_default(text: str):
    """A default as DAEMON.md's tables write it: none, true/false, `a string` or `[list]`, a number."""
    text = text.strip()
    if text in ("none", "true", "false"):
        return {"none": None, "true": True, "false": False}[text]
    if text.startswith("`"):
        return text.strip("`")
    return float(text)


@pytest.mark.parametrize("section,config,end", [("daemon", DaemonConfig, "security"),
                                                 ("security", SecurityConfig, "safety"),
                                                 ("safety", SafetyConfig, "controller")])
def test_daemon_md_lists_every_configuration_key_with_its_default(section, config, end):
    """The tables of docs/DAEMON.md are what users configure from: every field of the section's
    dataclass, with the default the code really has."""
    text = (Path(__file__).parents[1] / "docs" / "DAEMON.md").read_text()
    table = text[text.index(f"**`[{section}]`**"):text.index(f"**`[{end}]`**")]
    rows = {name: value for name, value in re.findall(r"^\| `(\w+)` \| ([^|]+) \|", table, re.M)}
    assert set(rows) == {f.name for f in fields(config)}
    defaults = config()
    for name, documented in rows.items():
        default = getattr(defaults, name)
        if isinstance(default, tuple):
            default = str(list(default))
        assert _documented_default(documented) == default, name


def test_bad_configuration_starts_no_child_process(tmp_path):
    """The spawned FPGA process would be the child: validation fails before the plant is opened."""
    marker = f"ipc://{tmp_path}/never-spawned"
    config = tmp_path / "bad.toml"
    config.write_text("[safety]\nfollowing_error = 5\n")
    r = _cli("--config", str(config), "--plant", "fpga", "--plant-opt", "spawn=true", "--plant-opt",
             f"endpoint={marker}")
    assert r.returncode == 2 and "[safety] following_error" in r.stderr, r.stderr
    for entry in os.listdir("/proc"):
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                assert marker.encode() not in fh.read(), f"process {entry} was started"
        except OSError:
            pass


def test_a_beat_after_the_armed_deadline_neither_refreshes_nor_disarms_the_deadman():
    """The deadman's expiry is decided by the clock, not by which thread runs first after a freeze:
    a heartbeat handled after the deadline leaves it (and the armed flag) as it was, so the next
    cycle latches HEARTBEAT_LOST; before the deadline it refreshes as always."""
    daemon = RtDaemon(VirtualPlant(), DEFAULT_PARAMS, preset("tuned"), SafetyConfig(heartbeat_timeout=0.5),
                      quiet=True)
    D = daemon.buffers.D
    arm, disarm = (Request("heartbeat", {"deadman": a}) for a in ("arm", "disarm"))
    assert daemon._heartbeat(arm)["deadman"] == {"armed": True, "timeout_s": 0.5, "expired": False}
    assert D[ST.D_HB_DEADLINE] == pytest.approx(daemon.now() + 0.5, abs=0.05)
    D[ST.D_HB_DEADLINE] = daemon.now() - 1e-3  # the daemon was frozen past it
    for beat in (arm, Request("heartbeat", {}), disarm):
        deadline = D[ST.D_HB_DEADLINE]
        assert daemon._heartbeat(beat)["deadman"]["expired"] is True
        assert D[ST.D_HB_ARMED] == 1.0 and D[ST.D_HB_DEADLINE] == deadline
    D[ST.D_HB_ARMED] = 0.0  # the cycle latched the fault and disarmed: a new arm starts afresh
    assert daemon._heartbeat(arm)["deadman"]["expired"] is False and D[ST.D_HB_DEADLINE] > daemon.now()
    daemon.builder.stop()


# ------------------------------------------------------------------ reset: the plant's recovery (in-process)


class LatchingPlant(VirtualPlant):
    """The virtual plant with a fault of its own, as the CAN plant latches one: FAULT_DRIVE from
    `latch()` on until a recovery clears it, which takes `needs` exchanges once `cause` is gone and
    fails after `limit` exchanges while it persists. It reports `limit` as its bound even when
    `needs` is longer, which is what a stalled machine looks like to the daemon."""

    def __init__(self, **options):
        super().__init__(**options)
        self.latched = self.cause = False
        self.needs, self.limit = 5, 20
        self.requests = 0
        self._progress, self._n = Recovery(), 0

    def latch(self, cause):
        self.cause, self.latched = cause, True

    def exchange(self, tau, sensors):
        super().exchange(tau, sensors)
        if self._progress.state == RECOVERY_RUNNING:
            self._n += 1
            if not self.cause and self._n >= self.needs:
                self.latched = False
                self._progress = Recovery(RECOVERY_DONE, f"latching plant: recovered in {self._n} cycles")
            elif self.cause and self._n >= self.limit:
                self._progress = Recovery(RECOVERY_FAILED,
                                          f"latching plant: the cause persists after {self._n} cycles")
        if self.latched:
            sensors[SENS_FAULT] = FAULT_DRIVE

    def request_recovery(self):
        if not self.latched:
            return Recovery()
        if self._progress.state != RECOVERY_RUNNING:
            self.requests += 1
            self._n = 0
            self._progress = Recovery(RECOVERY_RUNNING, "latching plant: recovering", max_cycles=self.limit)
        return self.recovery()

    def recovery(self):
        return replace(self._progress, cycles=self._n) if self._progress.state == RECOVERY_RUNNING else \
            self._progress


@pytest.fixture
def latching():
    """An in-process daemon (RT loop in a thread) around a LatchingPlant, with a REQ socket."""
    params = with_overrides(DEFAULT_PARAMS, {"robot": {"mounting": "horizontal"}})
    plant = LatchingPlant(params=params, q0=tuple(START))
    cmd = f"tcp://127.0.0.1:{free_port()}"
    config = DaemonConfig(command_endpoint=cmd, telemetry_endpoint=f"tcp://127.0.0.1:{free_port()}",
                          lock_memory=False)
    safety = SafetyConfig(missed_deadlines=100000, silence_cycles=100, watchdog_gap=2.0)
    daemon = RtDaemon(plant, params, preset("tuned"), safety, config, quiet=True)
    interval = sys.getswitchinterval()
    thread = threading.Thread(target=daemon.run, name="test-rt-loop", daemon=True)
    thread.start()
    ctx = zmq.Context()
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.RCVTIMEO, 5000)
    req.setsockopt(zmq.LINGER, 0)
    req.connect(cmd)

    def call(name):
        req.send(encode_request(name, client="test"))
        return decode_reply(req.recv())

    deadline = time.monotonic() + 120
    while not (daemon.running and daemon.status_snapshot()["estimator_ready"]):
        assert thread.is_alive() and time.monotonic() < deadline
        time.sleep(0.02)
    yield daemon, plant, call
    req.close(0)
    ctx.term()
    daemon.request_stop()
    thread.join(10)
    sys.setswitchinterval(interval)
    assert not thread.is_alive()


def wait_mode(daemon, mode, timeout=10.0):
    deadline = time.monotonic() + timeout
    while daemon.status_snapshot()["mode"] != mode:
        assert time.monotonic() < deadline, daemon.status_snapshot()["fault"]
        time.sleep(0.01)


def test_reset_has_the_plant_recover_its_latched_fault(latching):
    daemon, plant, call = latching
    plant.latch(cause=True)
    wait_mode(daemon, "FAULT")
    reply = call("reset")  # the plant's recovery fails within its bound: the reason, no change
    assert (reply.code, reply.message) == ("REJECTED", "'reset' refused: the cause persists: latching plant: "
                                           "the cause persists after 20 cycles")
    assert daemon.status_snapshot()["mode"] == "FAULT" and plant.latched

    plant.cause, plant.needs = False, 400  # gone, but its recovery outlasts the daemon's bounded wait
    reply = call("reset")
    assert reply.code == "REJECTED", reply
    assert reply.message.startswith("'reset' refused: recovery in progress (latching plant: recovering, "
                                    "cycle ")
    assert reply.message.endswith(" of at most 20); retry")
    assert daemon.status_snapshot()["mode"] == "FAULT"
    while not (reply := call("reset")).ok:  # a retry waits for the same recovery, it does not restart it
        assert reply.message.endswith("; retry"), reply
    assert reply.result["mode"] == "IDLE"
    assert reply.result["recovered"] == "latching plant: recovered in 400 cycles"
    assert plant.requests == 2 and not plant.latched  # the failed one, then the one the retries joined
    deadline = time.monotonic() + 10
    while not daemon.status_snapshot()["estimator_ready"]:  # restarted by the reset
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert call("enable").result["mode"] == "ENABLED"


def test_reset_without_a_plant_fault_asks_the_plant_and_goes_on(latching):
    daemon, plant, call = latching
    assert call("estop").ok
    reply = call("reset")
    assert reply.ok and reply.result["mode"] == "IDLE" and reply.result["recovered"] is None
    assert reply.result["cleared"] == "ESTOP" and plant.requests == 0
