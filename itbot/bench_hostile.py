"""`itbot bench hostile`: what hostile and unlucky clients cost the daemon, measured from outside.

Each scenario starts a daemon (`python -m itbot rt`, virtual plant, horizontal mounting) and, beside
it, three well-behaved observers in this process: a RSS sampler of the daemon (/proc/PID/status,
every 5 ms), a telemetry subscriber (the longest pause between two `itbot/state` messages and the
samples it lost, by `seq`) and an e-stop prober (an e-stop every 5 ms, alternately on the command
socket, as every e-stop went before, and as a datagram to the e-stop endpoint: both paths side by
side in one run, each timed from send to reply, with the daemon's own split from the request's
arrival to the flag and to the latch). First a quiet baseline, then the attack, run by
`python -m itbot.hostile` in its own process, then SIGTERM while the attack still runs (time to
exit). Each scenario reports the load average (1 min) before and after it: other work on the
machine sets the quiet baselines.

Targets (docs/RELIABILITY.md section 7, issue 14): RSS growth < 50 MB, telemetry pause < 50 ms,
SIGTERM < 2 s; e-stop p99 <= 5 ms from the request's arrival during a 900 s task's build, 500
requesting connections, and 1,100 idle connections with CURVE on under `ulimit -n 1024`, no key
revoked, the authorised subscriber losing nothing.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import resource
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from hmi.client import curve_options
from hmi.launch import free_tcp_endpoint
from rtd.security import generate_keys
from rtd.server import HARD_LIMIT_FACTOR
from wire.protocol import MAX_REQUEST_BYTES, estop_endpoint_for, udp_address
from wire.worker import start_itbot, start_python

CONFIG = """[robot]
mounting = "horizontal"
[safety]
missed_deadlines = 100000
watchdog_gap = 2.0
{security}"""
PROBE_PERIOD_S = 0.01  # s between two e-stops on one path (the prober alternates them)
PATHS = ("command", "datagram")  # the e-stop on the command socket (as before), on its own endpoint
NEWCOMERS = 5  # new clients spread over each attack (their e-stop, then a status)
TARGETS = {"rss_growth_mb": 50.0, "telemetry_pause_ms": 50.0, "sigterm_s": 2.0, "estop_p99_ms": 5.0}


def rss_mb(pid: int) -> float:
    """Resident set of process `pid` (MB) from /proc; nan once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) each thread of process `pid` has used so far, by thread name
    (/proc/PID/task/*/stat; threads of one name summed; {} once the process is gone). The daemon
    names its service threads (wire.worker), libzmq its I/O threads (ZMQbg/IO/N); the RT loop runs
    in the main thread, named after the program."""
    tick = os.sysconf("SC_CLK_TCK")
    used: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return used
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as fh:
                stat = fh.read()
        except OSError:
            continue  # ended meanwhile
        name = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()  # from field 3 (state) on: utime is field 14
        used[name] = used.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return used


class Newcomers(threading.Thread):
    """A new client every `period_s` (a fresh REQ socket, as a CLI or a restarted HMI would be): its
    e-stop's round trip, then how long until its `status` is served (retrying on BUSY, as a client
    would); each gives up after `timeout_s`. Samples are (e-stop ms or None, status ms or None,
    BUSY replies before it)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, sockopts: dict[int, Any], period_s: float,
                 timeout_s: float = 3.0) -> None:
        super().__init__(daemon=True)
        self.ctx, self.endpoint, self.sockopts = ctx, endpoint, sockopts
        self.period_s, self.timeout_s = period_s, timeout_s
        self.stopping = threading.Event()
        self.samples: list[tuple[float | None, float | None, int]] = []

    def run(self) -> None:
        while not self.stopping.wait(self.period_s):
            sock = self.ctx.socket(zmq.REQ)
            for opt, value in self.sockopts.items():
                sock.setsockopt(opt, value)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(self.endpoint)
            try:
                self.samples.append(self._visit(sock))
            finally:
                sock.close(0)

    def _visit(self, sock: zmq.Socket) -> tuple[float | None, float | None, int]:
        t0 = time.perf_counter()
        sock.send(msgpack.packb({"cmd": "estop", "client": "newcomer"}))
        if not sock.poll(round(self.timeout_s * 1e3)):
            return None, None, 0
        sock.recv()
        estop_ms = (time.perf_counter() - t0) * 1e3
        t0, busy = time.perf_counter(), 0
        while (left := self.timeout_s - (time.perf_counter() - t0)) > 0:
            sock.send(msgpack.packb({"cmd": "status", "client": "newcomer"}))
            if not sock.poll(max(1, round(left * 1e3))):
                break
            if msgpack.unpackb(sock.recv(), raw=False).get("ok"):
                return estop_ms, (time.perf_counter() - t0) * 1e3, busy
            busy += 1
        return estop_ms, None, busy

    def stop(self) -> None:
        self.stopping.set()
        self.join(2 * self.timeout_s + 1)

    def summary(self) -> dict[str, Any]:
        estops = [e for e, _, _ in self.samples if e is not None]
        served = [t for _, t, _ in self.samples if t is not None]
        return {"n": len(self.samples), "estop_answered": len(estops),
                "estop_max_ms": max(estops, default=math.nan), "status_served": len(served),
                "status_max_ms": max(served, default=math.nan),
                "busy": sum(b for _, _, b in self.samples)}


class Observer(threading.Thread):
    """A loop in a thread, started now, sampling into `self.samples` until `stop()`."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.stopping = threading.Event()
        self.samples: list[Any] = []
        self.marks: list[int] = []  # sample index where each phase began

    def mark(self) -> None:
        self.marks.append(len(self.samples))

    def phase(self, k: int) -> list[Any]:
        """Samples of phase k (0 = before the first mark)."""
        edges = [0, *self.marks, len(self.samples)]
        return self.samples[edges[k]:edges[k + 1]]

    def stop(self) -> None:
        self.stopping.set()
        self.join(5)


class RssSampler(Observer):
    def __init__(self, pid: int) -> None:
        super().__init__()
        self.pid = pid

    def run(self) -> None:
        while not self.stopping.wait(0.005):
            self.samples.append(rss_mb(self.pid))


class TelemetryWatcher(Observer):
    """Samples are (arrival time, first seq, last seq, largest late_us) per itbot/state message."""

    def __init__(self, ctx: zmq.Context, endpoint: str, sockopts: dict[int, Any]) -> None:
        super().__init__()
        self.sock = ctx.socket(zmq.SUB)
        for opt, value in sockopts.items():
            self.sock.setsockopt(opt, value)
        self.sock.setsockopt(zmq.RCVHWM, 100000)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"itbot/state")
        self.sock.connect(endpoint)

    def run(self) -> None:
        while not self.stopping.is_set():
            if self.sock.poll(50):
                _, payload = self.sock.recv_multipart()
                batch = msgpack.unpackb(payload, raw=False)
                self.samples.append((time.perf_counter(), batch[0]["seq"], batch[-1]["seq"],
                                     max(s["late_us"] for s in batch)))
        self.sock.close(0)

    def summary(self, k: int) -> dict[str, Any]:
        rows = self.phase(k)
        if len(rows) < 2:
            return {"messages": len(rows), "pause_ms": float("inf"), "lost_samples": None}
        t = np.array([r[0] for r in rows])
        first = np.array([r[1] for r in rows])
        last = np.array([r[2] for r in rows])
        lost = int(np.sum(np.maximum(first[1:] - last[:-1] - 1, 0)))
        return {"messages": len(rows), "pause_ms": float(np.diff(t).max() * 1e3), "lost_samples": lost,
                "loop_late_max_ms": max(r[3] for r in rows) / 1e3}


class EstopProber(Observer):
    """E-stops from another client every PROBE_PERIOD_S, alternating between the two paths
    (`PATHS`): the command socket (a REQ client, as every e-stop went before) and the e-stop
    datagram endpoint (a UDP socket, `rtd.server.EstopDatagramServer`), side by side in one run.
    Samples are (path, round trip s, the reply's `latency_ms`: from the request's arrival to the
    latch, the reply's `flagged_ms`: the part of it until the flag was set) per e-stop, or
    (path, None, None, None) for no reply within 1 s. "Arrival" is the kernel's receive time for a
    datagram and the receiving thread's read for the command socket, so the command socket's
    round trip minus its `latency_ms` is the wait before the read (the kernel, ZeroMQ's I/O thread
    and fair queue behind the other connections' frames) plus the way back."""

    def __init__(self, ctx: zmq.Context, endpoint: str, sockopts: dict[int, Any]) -> None:
        super().__init__()
        self.ctx, self.endpoint, self.sockopts = ctx, endpoint, sockopts
        self.datagram_address = udp_address(estop_endpoint_for(endpoint))
        self.active = threading.Event()  # probing (the build scenario gates it)
        self.active.set()
        self.halted = threading.Event()  # no more requests: the daemon is being stopped

    def _socket(self) -> zmq.Socket:
        sock = self.ctx.socket(zmq.REQ)
        for opt, value in self.sockopts.items():
            sock.setsockopt(opt, value)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(self.endpoint)
        return sock

    def run(self) -> None:
        req = self._socket()
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.connect(self.datagram_address)
        frame = msgpack.packb({"cmd": "estop", "client": "prober"})
        for k in itertools.count():
            if self.stopping.wait(PROBE_PERIOD_S / 2):
                break
            if self.halted.is_set() or not self.active.is_set():
                continue
            path = PATHS[k % 2]
            t0 = time.perf_counter()
            if path == "command":
                req.send(frame)
                raw = req.recv() if req.poll(1000) else None
                if raw is None:
                    req.close(0)
                    req = self._socket()
            else:
                udp.send(frame)
                raw = _datagram_reply(udp, 1.0)
            round_trip = time.perf_counter() - t0
            if raw is None:
                self.samples.append((path, None, None, None))
                continue
            reply = msgpack.unpackb(raw, raw=False)
            result = (reply.get("result") or {}) if reply.get("ok") else {}
            self.samples.append((path, round_trip, result.get("latency_ms", math.nan),
                                 result.get("flagged_ms", math.nan)))
        req.close(0)
        udp.close()

    def summary(self, k: int) -> dict[str, Any]:
        return {path: self._path_summary(k, path) for path in PATHS}

    def _path_summary(self, k: int, path: str) -> dict[str, Any]:
        rows = [r[1:] for r in self.phase(k) if r[0] == path]
        got = np.array([r for r in rows if r[0] is not None], dtype=float).reshape(-1, 3)
        if got.size == 0:
            return {"n": len(rows), "unanswered": len(rows)}
        round_trip, arrival, flagged = got[:, 0] * 1e3, got[:, 1], got[:, 2]
        ok = np.isfinite(arrival) & np.isfinite(flagged)
        return {"n": len(rows), "unanswered": sum(r[0] is None for r in rows), **_percentiles(round_trip),
                "from_arrival": _percentiles(arrival[ok]), "to_flag": _percentiles(flagged[ok]),
                "flag_to_latch": _percentiles(arrival[ok] - flagged[ok])}


def _datagram_reply(udp: socket.socket, timeout_s: float) -> bytes | None:
    """The next datagram on `udp` within `timeout_s`, None when none came (or nothing listens)."""
    udp.settimeout(timeout_s)
    try:
        return udp.recv(65536)
    except (TimeoutError, ConnectionRefusedError):
        return None


def _percentiles(ms: np.ndarray) -> dict[str, float]:
    """p50, p99 and max of a sample of milliseconds (nan when empty)."""
    if ms.size == 0:
        return {"p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


class Scenario:
    """One daemon with its observers; `attack(argv)` runs an attacker process beside it."""

    def __init__(self, work: Path, curve: bool = False, nofile: int | None = None,
                 priority: int | None = None) -> None:
        self.work = work
        self.cmd = free_tcp_endpoint()
        self.tel = free_tcp_endpoint()
        security = ""
        self.sockopts: dict[int, Any] = {}
        if curve:
            keys = work / "keys"
            generate_keys(keys, "server")
            generate_keys(keys, "client")
            (keys / "allowed").mkdir()
            shutil.copy(keys / "client.key", keys / "allowed" / "client.key")
            security = (f'[security]\nserver_secret_key = "{keys / "server.key_secret"}"\n'
                        f'allowed_clients = "{keys / "allowed"}"\n')
            self.sockopts = curve_options(keys / "server.key", keys / "client.key_secret")
        config = work / "rt.toml"
        config.write_text(CONFIG.format(security=security))
        limit = (lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))) if nofile else None
        self.log = open(work / "daemon.log", "w+")
        fifo = ["--priority", str(priority)] if priority else []
        self.proc = start_itbot("rt", ["--config", str(config), "--command-endpoint", self.cmd,
                                       "--telemetry-endpoint", self.tel, *fifo],
                                stdout=self.log, stderr=subprocess.STDOUT, preexec_fn=limit)
        self.ctx = zmq.Context()
        self.attacker: subprocess.Popen | None = None
        try:
            self._wait_running()
        except BaseException:  # a daemon that did not come up (or a Ctrl-C) is not left behind
            self.proc.kill()
            self.proc.wait()
            self.log.close()
            raise
        self._status_sock = self._req()  # connected before any attack: a connection the guard keeps
        self.snapshots: list[tuple[float, dict[str, float], dict[str, Any]]] = []  # time, CPU, guard
        self.rss = RssSampler(self.proc.pid)
        self.telemetry = TelemetryWatcher(self.ctx, self.tel, self.sockopts)
        self.prober = EstopProber(self.ctx, self.cmd, self.sockopts)
        for o in (self.rss, self.telemetry, self.prober):
            o.start()

    def _req(self) -> zmq.Socket:
        sock = self.ctx.socket(zmq.REQ)
        for opt, value in self.sockopts.items():
            sock.setsockopt(opt, value)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(self.cmd)
        return sock

    def call(self, cmd: str, args: dict[str, Any] | None = None) -> Any:
        sock = self._req()
        try:
            sock.send(msgpack.packb({"cmd": cmd, **({"args": args} if args else {})}))
            return msgpack.unpackb(sock.recv(), raw=False) if sock.poll(5000) else None
        finally:
            sock.close(0)

    def status(self, timeout: float = 5.0) -> dict[str, Any] | None:
        """The daemon's status over the connection opened before the attack, retried on BUSY; None
        when none came within `timeout` s (the socket is then replaced)."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            self._status_sock.send(msgpack.packb({"cmd": "status", "client": "bench"}))
            if not self._status_sock.poll(max(1, round(left * 1e3))):
                break
            reply = msgpack.unpackb(self._status_sock.recv(), raw=False)
            if reply.get("ok"):
                return reply["result"]
        self._status_sock.close(0)
        self._status_sock = self._req()
        return None

    def snapshot(self) -> None:
        """The daemon's CPU per thread and its connection counters now (compared across phases)."""
        connections = (self.status() or {}).get("connections") or {}
        self.snapshots.append((time.monotonic(), thread_cpu_s(self.proc.pid), connections))

    def _wait_running(self, timeout: float = 300.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the daemon exited: {self.output()[-2000:]}")
            reply = self.call("status")
            if reply and reply.get("ok") and reply["result"]["running"]:
                return
            time.sleep(0.1)
        raise RuntimeError("the daemon did not start")

    def output(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def mark(self) -> None:
        for o in (self.rss, self.telemetry, self.prober):
            o.mark()

    def attack(self, argv: list[str]) -> subprocess.Popen:
        self.attacker = start_python(["-m", "itbot.hostile", *argv], stdout=subprocess.PIPE, text=True)
        line = self.attacker.stdout.readline().strip()
        if line != "ready":
            raise RuntimeError(f"attacker {argv[0]} did not start: {line!r}")
        return self.attacker

    def finish(self) -> dict[str, Any]:
        """SIGTERM (the attack still running): seconds to exit; then stop the attacker and observers."""
        self.snapshot()
        status = self.status()
        self.prober.halted.set()  # its requests during the shutdown would go unanswered
        time.sleep(0.05)
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
            sigterm_s = time.monotonic() - t0
        except subprocess.TimeoutExpired:
            sigterm_s = float("inf")
            self.proc.kill()
            self.proc.wait()
        replies = None
        if self.attacker is not None:
            self.attacker.terminate()  # the request flooder prints the replies it got by code
            try:
                out, _ = self.attacker.communicate(timeout=10)
                replies = json.loads(out.split("replies", 1)[1]) if "replies" in out else None
            except subprocess.TimeoutExpired:
                self.attacker.kill()
                self.attacker.wait()
        for o in (self.rss, self.telemetry, self.prober):
            o.stop()
        self._status_sock.close(0)
        self.ctx.destroy(linger=0)
        self.log.close()
        return {"sigterm_s": sigterm_s, "exit_code": self.proc.returncode, "attacker_replies": replies,
                "status": status}

    def where_time_goes(self) -> dict[str, Any]:
        """Per phase between snapshots (quiet, attack): the daemon's CPU per thread (% of one core,
        the busiest first) and the guard's accepted connections and cuts per second (churn)."""
        phases = {}
        for name, (t0, cpu0, conn0), (t1, cpu1, conn1) in zip(("quiet", "attack"), self.snapshots,
                                                              self.snapshots[1:], strict=False):
            span = t1 - t0
            cpu = {k: round(100 * (v - cpu0.get(k, 0.0)) / span, 1) for k, v in cpu1.items()}
            cuts = sum((conn1.get("cuts") or {}).values()) - sum((conn0.get("cuts") or {}).values())
            phases[name] = {"cpu_pct": dict(sorted(cpu.items(), key=lambda kv: -kv[1])),
                            "accepted_per_s": (conn1.get("accepted", 0) - conn0.get("accepted", 0)) / span,
                            "cuts_per_s": cuts / span}
        return phases

    def report(self, extra: dict[str, Any]) -> dict[str, Any]:
        base, attack = (np.array([x for x in self.rss.phase(k) if x == x]) for k in (0, 1))
        return {"rss_baseline_mb": float(np.median(base)), "phases": self.where_time_goes(),
                "rss_growth_mb": float(attack.max() - np.median(base)),
                "telemetry": {"quiet": self.telemetry.summary(0), "attack": self.telemetry.summary(1)},
                "estop": {"quiet": self.prober.summary(0), "attack": self.prober.summary(1)}, **extra}


def _run(work: Path, name: str, argv: list[str], seconds: float, progress: Callable[[str], None],
         curve: bool = False, nofile: int | None = None, priority: int | None = None) -> dict[str, Any]:
    progress(f"  {name} ...")
    where = work / name
    where.mkdir()
    sc = Scenario(where, curve, nofile, priority)
    newcomers = Newcomers(sc.ctx, sc.cmd, sc.sockopts, seconds / (NEWCOMERS + 1))
    load_before = os.getloadavg()[0]
    try:
        sc.snapshot()
        time.sleep(1.0)  # the quiet baseline
        endpoint = {"subscribe": sc.tel, "datagram": estop_endpoint_for(sc.cmd)}.get(argv[0].split("-")[0],
                                                                                     sc.cmd)
        sc.snapshot()
        attacker = sc.attack([argv[0], endpoint, *argv[1:]])
        sc.mark()  # from "ready": preparing the attack (a 256 MiB frame) is the attacker's own load
        if argv[0] != "start-long":  # (there, the e-stop of a newcomer would end the task's build)
            newcomers.start()
        if argv[0] == "start-long":  # probe only while a build runs (an e-stop ends the task's chance)
            sc.prober.active.clear()
            threading.Thread(target=_gate, args=(attacker, sc.prober.active), daemon=True).start()
        time.sleep(seconds)
        if newcomers.is_alive():
            newcomers.stop()
        end = sc.finish()
    except BaseException:
        sc.proc.kill()
        if sc.attacker is not None:
            sc.attacker.kill()
        raise
    status = end.pop("status") or {}
    extra = {**end, "connections": status.get("connections"), "allow_list": status.get("allow_list"),
             "commands": {k: status.get("commands", {}).get(k)
                          for k in ("requests", "urgent", "dropped", "budget")},
             "estop_datagrams": status.get("estop_datagrams"),
             "load_average": [load_before, os.getloadavg()[0]]}
    return sc.report({**extra, "newcomers": newcomers.summary()})


def _gate(attacker: subprocess.Popen, active: threading.Event) -> None:
    """Let the prober run from 20 ms after the attacker says "building" until it says "built"."""
    for line in attacker.stdout:
        if line.strip() == "building":
            time.sleep(0.02)
            active.set()
        else:
            active.clear()


SCENARIOS = (  # name, attacker argv (endpoint inserted), seconds, curve, RLIMIT_NOFILE
    ("subscribe_16mib", ["subscribe-big", "16"], 3.0, False, None),
    ("subscribe_256mib", ["subscribe-big", "256"], 4.0, False, None),
    ("subscribe_flood_1.5m", ["subscribe-flood", "1500000", "same"], 6.0, False, None),
    ("subscribe_distinct_400k", ["subscribe-flood", "400000", "distinct"], 4.0, False, None),
    ("multipart_512mib", ["multipart", "512", str(HARD_LIMIT_FACTOR * MAX_REQUEST_BYTES >> 10)], 4.0, False,
     None),
    ("task_build_881s", ["start-long"], 6.0, False, None),
    ("requests_500", ["requests", "500", "get_config"], 5.0, False, None),
    ("requests_100", ["requests", "100", "get_config"], 5.0, False, None),  # within max_connections: no churn
    ("idle_1100_curve_nofile_1024", ["connections", "1100"], 5.0, True, 1024),
    ("estop_port_garbage", ["datagram-flood", "garbage"], 4.0, False, None),  # the e-stop path's own flood
    ("estop_port_status", ["datagram-flood", "status"], 4.0, False, None),
)


def run_hostile(quick: bool, progress: Callable[[str], None], priority: int | None = None,
                only: str | None = None) -> dict[str, Any]:
    """Every scenario (or those whose name contains `only`); `quick` halves the attack durations;
    `priority` runs the daemon's RT thread SCHED_FIFO at that priority."""
    results = {}
    with tempfile.TemporaryDirectory(prefix="itbot-hostile-") as tmp:
        for name, argv, seconds, curve, nofile in SCENARIOS:
            if only and only not in name:
                continue
            seconds = seconds / 2 if quick else seconds
            results[name] = _run(Path(tmp), name, argv, seconds, progress, curve, nofile, priority)
    return {"targets": TARGETS, "priority": priority, "scenarios": results}


def format_hostile(report: dict[str, Any]) -> str:
    """The table of docs/RELIABILITY.md section 7 (units in the header)."""
    lines = ["| scenario | load avg (1 min) | RSS growth (MB) | telemetry pause quiet / attack (ms) | "
             "samples lost | loop late max quiet / attack (ms) | e-stop round trip p99 quiet / attack, "
             "command socket (ms) | the same, datagram (ms) | unanswered | SIGTERM (s) | cuts | attacker's "
             "replies (count by code) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in report["scenarios"].items():
        tq, ta = r["telemetry"]["quiet"], r["telemetry"]["attack"]
        eq, ea = r["estop"]["quiet"], r["estop"]["attack"]
        cuts = (r.get("connections") or {}).get("cuts", {})
        load = "-".join(f"{x:.1f}" for x in r.get("load_average", ()))
        p99 = [f"{eq[p].get('p99_ms', math.nan):.2f} / {ea[p].get('p99_ms', math.nan):.2f}" for p in PATHS]
        lines.append(f"| {name} | {load} | {r['rss_growth_mb']:.1f} | "
                     f"{tq['pause_ms']:.1f} / {ta['pause_ms']:.1f} | "
                     f"{ta['lost_samples']} | {tq.get('loop_late_max_ms', math.nan):.1f} / "
                     f"{ta.get('loop_late_max_ms', math.nan):.1f} | {p99[0]} | {p99[1]} | "
                     f"{' / '.join(str(ea[p]['unanswered']) for p in PATHS)} | {r['sigterm_s']:.2f} | "
                     f"{cuts or '-'} | {r.get('attacker_replies') or '-'} |")
    return "\n".join(lines) + "\n\n" + format_estop(report) + "\n\n" + format_where(report)


def _triple(p: dict[str, float]) -> str:
    return (f"{p.get('p50_ms', math.nan):.2f} / {p.get('p99_ms', math.nan):.2f} / "
            f"{p.get('max_ms', math.nan):.1f}")


def format_estop(report: dict[str, Any]) -> str:
    """The e-stop during each attack, both paths side by side: round trip, from the request's
    arrival to the latch (a datagram: the kernel's receive time; the command socket: the receiving
    thread's read), and of that the part from the flag to the latch (the RT loop's next cycle)."""
    lines = ["| scenario | path | e-stops | round trip p50 / p99 / max (ms) | from arrival to latch p50 / "
             "p99 / max (ms) | arrival to flag p99 (ms) | flag to latch p99 (ms) |",
             "|---|---|---|---|---|---|---|"]
    for name, r in report["scenarios"].items():
        for path in PATHS:
            e = r["estop"]["attack"][path]
            lines.append(f"| {name} | {path} | {e['n']} | {_triple(e)} | "
                         f"{_triple(e.get('from_arrival', {}))} | "
                         f"{e.get('to_flag', {}).get('p99_ms', math.nan):.2f} | "
                         f"{e.get('flag_to_latch', {}).get('p99_ms', math.nan):.2f} |")
    return "\n".join(lines)


def format_where(report: dict[str, Any]) -> str:
    """Where the daemon's time goes during each attack: the connection churn, its busiest threads,
    and the new clients (a fresh REQ client's e-stop on the command socket, then its status)."""
    lines = ["| scenario | accepted / cut (connections/s) | daemon CPU, busiest threads (% of a core) | "
             "newcomers: e-stops answered, max (ms); status served, max (ms) |", "|---|---|---|---|"]
    for name, r in report["scenarios"].items():
        phase, n = r["phases"].get("attack", {}), r["newcomers"]
        cpu = ", ".join(f"{k} {v:.0f}" for k, v in list(phase.get("cpu_pct", {}).items())[:4])
        lines.append(f"| {name} | {phase.get('accepted_per_s', math.nan):.0f} / "
                     f"{phase.get('cuts_per_s', math.nan):.0f} | {cpu} | {n['estop_answered']}/{n['n']}, "
                     f"{n['estop_max_ms']:.1f}; {n['status_served']}/{n['n']}, {n['status_max_ms']:.0f} |")
    return "\n".join(lines)
