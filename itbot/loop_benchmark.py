"""Timing of the real RT daemon loop beside a naive `time.sleep` loop, in one run (for `itbot bench`).

`run_loop_benchmark(duration_s)` starts `python -m itbot rt` on the virtual plant as a subprocess,
subscribes to its telemetry for the whole run, and at the same time runs
`rt_core.pacer.run_naive_loop` (the same number of 1 ms periods) in a second subprocess, so both loops
see the same machine load. While they run it measures the command round trip (`status`, `heartbeat`
and a mailbox command), runs a `repetitive` task, and finally measures e-stop latency in cycles: the
cycle at which the daemon received each `estop` against the first telemetry sample with zero torque
in mode ESTOP. Lateness figures of both loops come from `rt_core.pacer.LoopStats`.

Safety limits that would end the run on a loaded machine (consecutive missed deadlines, plant
silence) are relaxed for the benchmark, and the arm is mounted horizontally so that it stays in range
while the e-stop trials switch the torque off; the daemon's fault count is reported.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from rt_core.protocol import SeqTracker

PERIOD_S = 1e-3
Q0 = (0.3324, 1.1040)  # rad: the default reach's start point (IK of (0.15, 0.25) m), so the task starts there
BENCH_CONFIG = ('[robot]\nmounting = "horizontal"\n'  # e-stopped (torque-free): must not fall out of range
                "[safety]\nmissed_deadlines = 100000\nsilence_cycles = 1000\n"
                "[security]\nrate_limit = 1e6\nrate_burst = 1000000\n")  # round trips are timed back to back
ESTOP_MODE = 5


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def _percentiles(values: list[float]) -> dict[str, float]:
    """p50 / p99 / max (and the count) of round-trip times given in seconds, reported in ms."""
    if not values:
        return {"n": 0, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    v = sorted(values)

    def q(p: float) -> float:
        return v[min(len(v) - 1, max(0, math.ceil(p * len(v)) - 1))] * 1e3

    return {"n": len(v), "p50_ms": q(0.50), "p99_ms": q(0.99), "max_ms": v[-1] * 1e3}


class _Telemetry(threading.Thread):
    """Counts every itbot/state sample (gaps via SeqTracker), keeps (seq, mode, tau) rows and every
    cycle's wake-up lateness (us), which gives the daemon loop's full lateness histogram."""

    def __init__(self, ctx: zmq.Context, endpoint: str) -> None:
        super().__init__(daemon=True)
        self.sock = ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.RCVHWM, 100000)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"itbot/state")
        self.sock.connect(endpoint)
        self.tracker = SeqTracker()
        self.rows: list[tuple[int, int, float, float]] = []
        self.late_us: list[float] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            if self.sock.poll(50):
                _, payload = self.sock.recv_multipart()
                for s in msgpack.unpackb(payload, raw=False):
                    self.tracker.update(s["seq"])
                    self.rows.append((s["seq"], s["mode"], s["tau"][0], s["tau"][1]))
                    self.late_us.append(s["late_us"])
        self.sock.close()


class _Commands:
    """A plain REQ client with round-trip timing."""

    def __init__(self, ctx: zmq.Context, endpoint: str) -> None:
        self.sock = ctx.socket(zmq.REQ)
        self.sock.setsockopt(zmq.RCVTIMEO, 5000)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)

    def call(self, cmd: str, args: dict[str, Any] | None = None) -> tuple[dict[str, Any], float]:
        msg: dict[str, Any] = {"cmd": cmd, "client": "loop-benchmark"}
        if args is not None:
            msg["args"] = args
        frame = msgpack.packb(msg)
        t0 = time.perf_counter()
        self.sock.send(frame)
        reply = msgpack.unpackb(self.sock.recv(), raw=False)
        return reply, time.perf_counter() - t0

    def result(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        reply, _ = self.call(cmd, args)
        if not reply["ok"]:
            raise RuntimeError(f"{cmd}: {reply['error']['code']}: {reply['error']['message']}")
        return reply["result"]

    def wait(self, ready: Any, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                status = self.result("status")
                if ready(status):
                    return status
            except zmq.Again:
                raise RuntimeError("the daemon stopped answering") from None
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out in mode {status['mode']} ({status.get('fault')})")
            time.sleep(0.02)


def _ready(s: dict[str, Any]) -> bool:
    return bool(s["running"] and s["estimator_ready"])


def _enable(c: _Commands) -> None:
    c.wait(lambda s: s["mode"] == "IDLE" and _ready(s), 10.0)
    c.result("enable")
    c.wait(lambda s: s["mode"] == "ENABLED", 10.0)


def _measure_rtt(c: _Commands, n: int) -> dict[str, Any]:
    status = [c.call("status")[1] for _ in range(n)]
    beat = [c.call("heartbeat")[1] for _ in range(n)]
    gains = c.result("status")["gains"]
    mailbox = []
    for _ in range(max(1, n // 5)):
        reply, dt = c.call("set_gains", gains)  # same gains: a full mailbox round, nothing changes
        if not reply["ok"]:
            raise RuntimeError(f"set_gains: {reply['error']}")
        mailbox.append(dt)
    return {"status": _percentiles(status), "heartbeat": _percentiles(beat), "mailbox": _percentiles(mailbox)}


def _estop_latencies(rows: list[tuple[int, int, float, float]], received: list[int]) -> list[int]:
    """Cycles from each e-stop's receipt to the first sample in ESTOP with zero torque (-1: not seen)."""
    out = []
    for r in received:
        hit = next((seq for seq, mode, t1, t2 in rows
                    if seq >= r and mode == ESTOP_MODE and t1 == 0.0 and t2 == 0.0), None)
        out.append(-1 if hit is None else hit - r)
    return out


def run_loop_benchmark(duration_s: float = 60.0, *, rtt_requests: int = 1000, estop_trials: int = 10,
                       python: str = sys.executable, daemon_args: tuple[str, ...] = (), daemon_toml: str = "",
                       ready_timeout_s: float = 300.0) -> dict[str, Any]:
    """Run the daemon loop and the naive loop side by side for `duration_s`; returns both loops'
    lateness statistics, e-stop latencies (cycles) and command round trips (ms). `daemon_args` are
    extra `itbot rt` arguments (e.g. --priority 80), `daemon_toml` extra config sections (e.g.
    '[daemon]\nswitch_interval_s = 0.005')."""
    if not (math.isfinite(duration_s) and duration_s >= 10.0):
        raise ValueError("duration_s must be at least 10 s (task, round trips and e-stop trials fit in it)")
    cmd_ep, tel_ep = _endpoint(), _endpoint()
    with tempfile.TemporaryDirectory(prefix="itbot-bench-") as tmp:
        config = Path(tmp) / "bench.toml"
        config.write_text(BENCH_CONFIG + daemon_toml)
        argv = [python, "-m", "itbot", "rt", "--quiet", "--plant", "virtual", "--config", str(config),
                "--plant-opt", f"q0=[{Q0[0]}, {Q0[1]}]", "--command-endpoint", cmd_ep,
                "--telemetry-endpoint", tel_ep, *daemon_args]
        daemon = subprocess.Popen(argv, stdin=subprocess.DEVNULL)
        ctx = zmq.Context()
        telemetry = _Telemetry(ctx, tel_ep)
        c = _Commands(ctx, cmd_ep)
        naive = None
        try:
            telemetry.start()
            c.wait(_ready, ready_timeout_s)
            n = int(round(duration_s / PERIOD_S))
            naive = subprocess.Popen([python, "-c", "import json; from rt_core.pacer import run_naive_loop; "
                                      f"print(json.dumps(run_naive_loop({PERIOD_S}, {n})))"],
                                     stdout=subprocess.PIPE, text=True)
            t_start = time.monotonic()
            _enable(c)
            rtt = _measure_rtt(c, rtt_requests)
            estop_phase = 1.0 * estop_trials + 2.0
            task_time = duration_s - (time.monotonic() - t_start) - estop_phase
            if task_time > 8.0:
                cycles = int(task_time // 4) + 1  # 4 s per out-and-back cycle: outlasts the window
                c.result("start", {"task": "repetitive", "params": {"cycles": cycles}})
                time.sleep(max(0.0, duration_s - estop_phase - (time.monotonic() - t_start)))
                if c.result("status")["mode"] == "RUNNING":
                    c.result("stop")  # a smooth stop mid-motion, then hold
                c.wait(lambda s: s["mode"] == "ENABLED", 10.0)
            received, replied = [], []
            for _ in range(estop_trials):
                time.sleep(0.1)
                reply = c.result("estop")
                received.append(reply["received_seq"])
                replied.append(reply["latency_cycles"])
                c.result("reset")
                _enable(c)
            time.sleep(max(0.0, duration_s - (time.monotonic() - t_start)))
            final = c.result("status")
        finally:
            if daemon.poll() is None:
                daemon.send_signal(signal.SIGTERM)
            daemon.wait(30)
            telemetry.stop.set()
            telemetry.join(2)
            naive_out = naive.communicate(timeout=duration_s * 3 + 30)[0] if naive is not None else ""
            c.sock.close(0)
            ctx.term()
    loop = final["loop"]
    naive_stats = json.loads(naive_out)
    keys = ("cycles", "missed", "max_consecutive_missed", "lateness_p50_us", "lateness_p99_us",
            "lateness_p999_us", "lateness_max_us")
    result = {
        "duration_s": duration_s,
        "daemon": {**{k: loop[k] for k in keys}, "exchange_max_us": loop["exchange_max_us"],
                   "cycle_max_us": loop["cycle_max_us"], "housekeeping_max_us": loop["housekeeping_max_us"],
                   "skipped": loop["skipped"], "faults_total": final["faults_total"],
                   "exit_code": daemon.returncode},
        "naive": {**{k: naive_stats[k] for k in keys}, "rate_hz": naive_stats["rate_hz"],
                  "drift_us": naive_stats["drift_us"], "histogram_us": naive_stats["histogram_us"]},
        "estop_cycles": _estop_latencies(telemetry.rows, received),
        "estop_cycles_reported": replied,
        "rtt": rtt,
        "telemetry": {"received": telemetry.tracker.received, "gaps": telemetry.tracker.gaps,
                      "missing": telemetry.tracker.missing, **final["telemetry"]},
    }
    # Every cycle's lateness arrived in telemetry (gap-free): exact percentiles and histogram, where the
    # daemon's own live histogram stops at 5 ms and can only give the maximum beyond it.
    late = np.asarray([v for v in telemetry.late_us if v == v])
    if late.size:
        for key, q in (("lateness_p50_us", 50), ("lateness_p99_us", 99), ("lateness_p999_us", 99.9)):
            result["daemon"][key] = float(np.percentile(late, q))
        edges, counts = np.unique(np.floor(late), return_counts=True)
        result["daemon"]["histogram_us"] = [[float(e), int(c)] for e, c in zip(edges, counts, strict=True)]
    result["p99_ratio"] = result["daemon"]["lateness_p99_us"] / result["naive"]["lateness_p99_us"]
    return result


def format_report(r: dict[str, Any]) -> str:
    """The benchmark as a short text table."""
    d, nv = r["daemon"], r["naive"]
    lines = [f"loop timing over {r['duration_s']:g} s (1 kHz; lateness of each wake-up, us)",
             f"{'':<8}{'cycles':>8}{'missed':>8}{'p50':>9}{'p99':>9}{'p99.9':>10}{'max':>10}"]
    for name, s in (("daemon", d), ("naive", nv)):
        lines.append(f"{name:<8}{s['cycles']:>8}{s['missed']:>8}{s['lateness_p50_us']:>9.0f}"
                     f"{s['lateness_p99_us']:>9.0f}{s['lateness_p999_us']:>10.0f}{s['lateness_max_us']:>10.0f}")
    lines.append(f"daemon p99 / naive p99 = {r['p99_ratio']:.3f}; naive rate {nv['rate_hz']:.0f} Hz")
    lines.append(f"e-stop -> zero torque (cycles): {r['estop_cycles']} (max {max(r['estop_cycles'])})")
    for name, s in r["rtt"].items():
        lines.append(f"round trip {name:<9} p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms  "
                     f"max {s['max_ms']:.2f} ms  (n = {s['n']})")
    t = r["telemetry"]
    lines.append(f"telemetry: {t['received']} samples received, {t['gaps']} gaps ({t['missing']} missing), "
                 f"publisher dropped {t['dropped_samples']}, overruns {t['overrun_samples']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m itbot.loop_benchmark", description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    p.add_argument("--rtt-requests", type=int, default=1000, help="status/heartbeat requests to time")
    p.add_argument("--estop-trials", type=int, default=10)
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--toml", default="", help="extra daemon config; \\n for newlines, e.g. "
                   "'[daemon]\\nswitch_interval_s = 0.005'")
    p.add_argument("daemon_args", nargs="*", help="extra `itbot rt` arguments (after --)")
    args = p.parse_args(argv)
    r = run_loop_benchmark(args.duration, rtt_requests=args.rtt_requests, estop_trials=args.estop_trials,
                           daemon_args=tuple(args.daemon_args), daemon_toml=args.toml.replace("\\n", "\n"))
    print(json.dumps(r, indent=1) if args.json else format_report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
