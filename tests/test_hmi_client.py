"""HMI client library against a fake daemon speaking the wire protocol (pyzmq, no numba).

`FakeDaemon` is the test double the other HMI tests import: `rtd.server.CommandServer` with a
small state machine as its handler, and a PUB socket streaming "itbot/state" batches (about 1 kHz,
batches of 5) and "itbot/status" (10 Hz) in a thread; q follows q_ref, which moves while RUNNING.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time

import msgpack
import pytest
import zmq

from hmi.client import NO_REPLY, Client, DaemonError, Heartbeat, NoDaemonError
from hmi.telemetry import TelemetrySubscriber
from rtd.server import CommandRejected, CommandServer, EstopDatagramServer
from wire import protocol as P
from wire import state as S

CATALOG = {"tasks": {
    "simple": {"description": "out and back", "limits_lifted": False, "params": {
        "x0": {"type": "float", "default": 0.15, "unit": "m", "min": -0.55, "max": 0.55, "choices": []},
        "y0": {"type": "float", "default": 0.25, "unit": "m", "min": 0.10, "max": 0.55, "choices": []},
        "x1": {"type": "float", "default": 0.35, "unit": "m", "min": -0.55, "max": 0.55, "choices": []},
        "y1": {"type": "float", "default": 0.25, "unit": "m", "min": 0.10, "max": 0.55, "choices": []},
        "elbow": {"type": "choice", "default": "+1", "unit": "-", "min": None, "max": None,
                  "choices": ["+1", "-1"]},
        "move_time": {"type": "float", "default": 3.0, "unit": "s", "min": 0.5, "max": 60.0, "choices": []},
    }},
    "repetitive": {"description": "repeated", "limits_lifted": False, "params": {
        "cycles": {"type": "int", "default": 5, "unit": "-", "min": 1, "max": 100, "choices": []}}},
}}


class FakeDaemon:
    """Protocol test double: commands on `endpoint`, telemetry on `telemetry_endpoint`."""

    def __init__(self, rate_hz: float = 1000.0, drop: range | None = None, task_duration: float = 0.5,
                 telemetry: bool = True, estop_datagrams: bool = True) -> None:
        self.mode = S.MODE_IDLE
        self.task: str | None = None
        self.requests: list[P.Request] = []
        self.delay = 0.0  # seconds the handler sleeps: a stuck daemon
        self.drop = drop or range(0)  # seqs never published: a gap
        self.task_duration = task_duration
        self.rate_hz = rate_hz
        self.t0 = time.monotonic()
        self.task_t0 = 0.0
        self.q = [0.1, 1.2]
        self.ctx = zmq.Context()
        self.server = CommandServer(self, "tcp://127.0.0.1:*", context=self.ctx, poll_ms=10)
        self.server.start()
        self.endpoint = self.server.endpoint
        self.estop_server = None  # the e-stop datagram endpoint beside it, as the daemon's
        if estop_datagrams:
            self.estop_server = EstopDatagramServer(self, P.estop_endpoint_for(self.endpoint), poll_s=0.01)
            self.estop_server.start()
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind("tcp://127.0.0.1:*")
        self.telemetry_endpoint = self.pub.getsockopt_string(zmq.LAST_ENDPOINT)
        self._stop = threading.Event()
        self._publishing = threading.Event()
        if telemetry:
            self._publishing.set()
        self._thread = threading.Thread(target=self._publish, daemon=True)
        self._thread.start()

    # --- commands -----------------------------------------------------------------------------
    def cmds(self) -> list[str]:
        return [r.cmd for r in self.requests]

    def _expect(self, cmd: str) -> None:
        if self.mode not in P.COMMANDS[cmd].modes:
            raise CommandRejected(P.INVALID_STATE, f"{cmd} not accepted in mode {S.MODE_NAMES[self.mode]}")

    def handle(self, request: P.Request) -> object:
        self.requests.append(request)
        if self.delay:
            time.sleep(self.delay)
        cmd, args = request.cmd, request.args
        if cmd == "heartbeat":
            return {"protocol": P.PROTOCOL_VERSION, "t": time.monotonic() - self.t0}
        if cmd == "status":
            return self.snapshot()
        if cmd == "get_config":
            return {"protocol": 1, "params": {"robot": {"l1": 0.30, "l2": 0.25}}, "controller": {},
                    "tasks": CATALOG, "endpoints": {}, "limits": {"max_request_bytes": 65536}}
        if cmd == "estop":
            self.mode, self.task = S.MODE_ESTOP, None
            return {"mode": "ESTOP"}
        self._expect(cmd)
        if cmd == "enable":
            self.mode = S.MODE_ENABLED
        elif cmd == "disable":
            self.mode = S.MODE_IDLE
        elif cmd == "reset":
            self.mode = S.MODE_IDLE
        elif cmd == "stop":
            self.mode, self.task = S.MODE_ENABLED, None
        elif cmd == "start":
            if args["task"] not in CATALOG["tasks"]:
                raise CommandRejected(P.BAD_ARGS, f"unknown task {args['task']!r}")
            bad = [k for k in args.get("params", {}) if k not in CATALOG["tasks"][args["task"]]["params"]]
            if bad:
                raise CommandRejected(P.BAD_ARGS, f"unknown parameter {bad[0]!r}")
            self.mode, self.task, self.task_t0 = S.MODE_RUNNING, args["task"], time.monotonic()
            return {"mode": "RUNNING", "task": self.task, "duration": self.task_duration}
        elif cmd == "set_gains":
            return {"kp": args.get("kp", [10.0, 10.0]), "kd": args.get("kd", [50.0, 50.0])}
        elif cmd == "set_controller":
            return {"kind": args["kind"], "preset": args.get("preset", "tuned")}
        return {"mode": S.MODE_NAMES[self.mode]}

    def snapshot(self) -> dict:
        return {"t": time.monotonic() - self.t0, "mode": S.MODE_NAMES[self.mode], "mode_code": self.mode,
                "faults": [], "controller": "fbc_dfk", "task": self.task,
                "loop": {"cycles": 1000, "missed": 0, "late_max_us": 12.5}}

    # --- telemetry ----------------------------------------------------------------------------
    def sample(self, seq: int) -> dict:
        t = seq / 1000.0
        ref = list(self.q)
        if self.mode == S.MODE_RUNNING:
            phase = time.monotonic() - self.task_t0
            if phase >= self.task_duration:
                self.mode, self.task = S.MODE_ENABLED, None
            ref = [self.q[0] + 0.2 * math.sin(phase), self.q[1]]
        q = [ref[0] - 0.001, ref[1] + 0.0005]
        x = [0.3 * math.cos(q[0]), 0.25 + 0.1 * math.sin(q[0])]
        x_ref = [0.3 * math.cos(ref[0]), 0.25 + 0.1 * math.sin(ref[0])]
        s = {"t": t, "seq": seq, "mode": self.mode, "q": q, "q_true": [math.nan, math.nan], "q_ref": ref,
             "dq_ref": [0.0, 0.0], "ddq_ref": [0.0, 0.0], "q_hat": q, "dq_hat": [0.0, 0.0],
             "d_hat": [0.0, 0.0], "tau": [0.5 * math.sin(t), -0.2], "i_ref": [0.1, 0.05],
             "i_meas": [0.1, 0.05], "force": [1.0, -0.5], "x": x, "x_ref": x_ref, "fault": 0,
             "late_us": 10.0, "period_us": 1000.0, "exec_us": 20.0, "tau_patient": [0.2, 0.1],
             "tau_patient_sd": [0.1, 0.05], "f_patient": [1.0, -0.5], "f_patient_sd": [0.3, 0.1]}
        return s

    def _publish(self) -> None:
        seq, next_status = 0, 0.0
        period = 5 / self.rate_hz
        next_batch = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_batch:
                time.sleep(min(next_batch - now, 0.01))
                continue
            next_batch += period
            batch = [self.sample(s) for s in range(seq, seq + 5) if s not in self.drop]
            seq += 5
            if not self._publishing.is_set():
                continue
            if batch:
                self.pub.send_multipart([P.TOPIC_STATE, msgpack.packb(batch)])
            if now >= next_status:
                next_status = now + 0.1
                self.pub.send_multipart([P.TOPIC_STATUS, msgpack.packb(self.snapshot())])

    def telemetry(self, on: bool) -> None:
        (self._publishing.set if on else self._publishing.clear)()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.pub.close(0)
        if self.estop_server is not None:
            self.estop_server.stop()
        self.server.stop()
        self.ctx.term()


@pytest.fixture
def fake():
    d = FakeDaemon()
    yield d
    d.close()


def free_endpoint() -> str:
    """A loopback endpoint nobody listens on."""
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.REP)
    s.bind("tcp://127.0.0.1:*")
    ep = s.getsockopt_string(zmq.LAST_ENDPOINT)
    s.close(0)
    return ep


# --- tests --------------------------------------------------------------------------------------
def test_no_daemon_gives_a_clear_error_within_the_timeout():
    ep = free_endpoint()
    t0 = time.monotonic()
    with pytest.raises(NoDaemonError) as info:
        Client.connect(ep, timeout=0.3)
    assert time.monotonic() - t0 < 3.0
    err = info.value
    assert err.code == NO_REPLY and ep in err.message and "itbot rt" in err.message
    assert isinstance(err, DaemonError)


def test_a_stuck_daemon_times_out_and_the_client_recovers(fake):
    c = Client(fake.endpoint, timeout=0.2)
    fake.delay = 0.6
    with pytest.raises(NoDaemonError):
        c.status()
    time.sleep(0.6)  # the fake finishes the stuck request (its reply goes nowhere)
    fake.delay = 0.0
    assert c.status()["mode"] == "IDLE"  # a fresh socket, not a wedged REQ
    assert c.heartbeat()["protocol"] == P.PROTOCOL_VERSION
    c.close()


def test_error_replies_raise_daemon_error_with_code_and_message(fake):
    with Client.connect(fake.endpoint, timeout=1.0) as c:
        with pytest.raises(DaemonError) as info:
            c.disable()
        assert info.value.code == P.INVALID_STATE and "IDLE" in info.value.message
        with pytest.raises(DaemonError) as info:
            c.call("no_such_command")
        assert info.value.code == P.UNKNOWN_COMMAND
        with pytest.raises(DaemonError) as info:
            c.set_gains(kp=(1.0, -5.0))
        assert info.value.code == P.BAD_ARGS and "kp[1]" in info.value.message
        c.enable()
        with pytest.raises(DaemonError) as info:
            c.start("simple", bogus=1)
        assert info.value.code == P.BAD_ARGS and "bogus" in info.value.message
        assert fake.mode == S.MODE_ENABLED


def test_one_method_per_command_sends_the_protocol_request(fake):
    with Client.connect(fake.endpoint, timeout=1.0, name="test-hmi") as c:
        assert c.enable()["mode"] == "ENABLED"
        assert c.start("simple", move_time=2.0, elbow="+1") == {"mode": "RUNNING", "task": "simple",
                                                                 "duration": 0.5}
        assert c.stop()["mode"] == "ENABLED"
        assert c.set_gains(kp=(18, 18)) == {"kp": [18.0, 18.0], "kd": [50.0, 50.0]}
        assert c.set_controller("fbc", preset="paper") == {"kind": "fbc", "preset": "paper"}
        assert c.estop("test")["mode"] == "ESTOP"
        assert c.reset()["mode"] == "IDLE"
        assert c.get_config()["tasks"] == CATALOG
    start = next(r for r in fake.requests if r.cmd == "start")
    assert start.args == {"task": "simple", "params": {"move_time": 2.0, "elbow": "+1"}}
    assert {r.client for r in fake.requests} == {"test-hmi"}
    assert fake.cmds()[0] == "heartbeat"  # connect() checks the daemon first


def test_subscription_yields_samples_and_reports_gaps():
    fake = FakeDaemon(drop=range(600, 607))
    try:
        sub = TelemetrySubscriber(fake.telemetry_endpoint)
        seqs = []
        for s in sub.samples(idle_timeout=2.0):
            seqs.append(s["seq"])
            if s["seq"] > 800:
                break
        assert seqs == sorted(seqs) and 600 not in seqs
        assert [g for g in sub.gaps if g.seq == 607] and sub.tracker.missing >= 7
        gap = next(g for g in sub.gaps if g.seq == 607)
        assert gap.missing == 7 and gap.to_json()["first_missing"] == 600 and not gap.backwards
        assert sub.last_status is not None and sub.last_status["mode"] == "IDLE"
        sub.close()
    finally:
        fake.close()


def test_heartbeat_thread_refreshes_and_stops_cleanly(fake):
    with Client(fake.endpoint, timeout=1.0) as c:
        beat = c.heartbeat_thread(period=0.05)
        time.sleep(0.4)
        beat.stop()
        assert not beat.running and beat.failures == 0
    n = fake.cmds().count("heartbeat")
    assert n >= 3 and n == beat.beats
    time.sleep(0.1)
    assert fake.cmds().count("heartbeat") == n  # nothing after stop()


def test_heartbeat_counts_failures_without_raising():
    errors = []
    with Heartbeat(free_endpoint(), period=0.05, timeout=0.05, on_error=errors.append) as beat:
        time.sleep(0.3)
    assert beat.failures >= 2 and beat.beats == 0 and errors[0].code == NO_REPLY


def test_import_hmi_loads_no_numba():
    code = ("import sys, hmi, hmi.client, hmi.telemetry, hmi.tasks, hmi.recording, hmi.monitor, hmi.metrics, "
            "hmi.plots, hmi.launch; "
            "bad = [m for m in ('numba', 'llvmlite', 'rt_core.tasks', 'rt_core.telemetry') "
            "if m in sys.modules]; "
            "print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_an_estop_does_not_wait_for_this_clients_request_in_flight(fake):
    """A start that takes a second (a long task being built) in one thread; the e-stop from another
    thread of the same client is answered meanwhile, on its own socket."""
    started = threading.Event()
    slow = fake.handle

    def handle(request):
        if request.cmd == "start":
            started.set()
            time.sleep(1.0)
        return slow(request)

    fake.handle = handle
    outcome = []

    def start():
        try:
            c.start("simple")
        except DaemonError as exc:
            outcome.append(exc.code)

    with Client.connect(fake.endpoint, timeout=3.0) as c:
        c.enable()
        worker = threading.Thread(target=start, daemon=True)
        worker.start()
        assert started.wait(2)
        t0 = time.monotonic()
        assert c.estop("now")["mode"] == "ESTOP"
        assert time.monotonic() - t0 < 0.5 and worker.is_alive()  # answered while the start still runs
        worker.join(3)
    assert outcome == [P.INVALID_STATE]  # the start then found the robot e-stopped


def test_an_estop_goes_to_the_datagram_endpoint_and_nothing_waits_on_the_command_socket(fake):
    with Client(fake.endpoint, timeout=1.0, name="panel") as c:
        assert c.estop_endpoint == P.estop_endpoint_for(fake.endpoint)
        assert c.estop("datagram")["mode"] == "ESTOP"
        assert c.estop()["mode"] == "ESTOP"  # the socket is kept; the next e-stop takes it again
    assert fake.estop_server.stats()["estops"] == 2 and fake.server.stats()["urgent"] == 0
    estops = [r for r in fake.requests if r.cmd == "estop"]
    assert [r.args for r in estops] == [{"reason": "datagram"}, {}]
    assert {r.client for r in estops} == {"panel"}


def test_an_estop_falls_back_to_the_command_socket_where_no_datagram_endpoint_listens():
    d = FakeDaemon(telemetry=False, estop_datagrams=False)  # ipc daemon, or estop_endpoint = "off"
    try:
        with Client(d.endpoint, timeout=1.0) as c:
            assert c.estop("fallback")["mode"] == "ESTOP"  # the kernel said "port unreachable"
        assert d.server.stats()["urgent"] == 1
    finally:
        d.close()


def test_an_unanswered_estop_datagram_is_sent_again_then_the_command_socket_takes_it(monkeypatch):
    """Something holds the UDP port and never answers (a daemon whose e-stop thread is gone): the
    client resends every ESTOP_RESEND_S, then sends the e-stop on the command socket too."""
    import hmi.client as client_module

    monkeypatch.setattr(client_module, "ESTOP_DATAGRAM_WAIT_S", 0.15)
    d = FakeDaemon(telemetry=False, estop_datagrams=False)
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(P.udp_address(P.estop_endpoint_for(d.endpoint)))
    try:
        with Client(d.endpoint, timeout=1.0) as c:
            assert c.estop("silent")["mode"] == "ESTOP"
        silent.settimeout(0.5)
        got = [msgpack.unpackb(silent.recv(4096), raw=False) for _ in range(2)]
        assert got[0] == got[1] and got[0]["cmd"] == "estop"  # the same request, sent again
        assert d.server.stats()["urgent"] == 1
    finally:
        silent.close()
        d.close()
