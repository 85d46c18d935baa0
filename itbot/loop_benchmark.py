"""Timing of the RT daemon loop beside a naive `time.sleep` loop and cyclictest, in one run (itbot bench).

`run_loop_benchmark(duration_s)` starts `python -m itbot rt` on the virtual plant as a subprocess,
subscribes to its telemetry for the whole run, and at the same time runs
`rt_core.pacer.run_naive_loop` (the same number of 1 ms periods) in a second subprocess, so both loops
see the same machine load. While they run it measures the command round trip (`status`, `heartbeat`
and a mailbox command), runs a `repetitive` task, and finally measures e-stop latency in cycles: the
cycle at which the daemon received each `estop` against the first telemetry sample with zero torque
in mode ESTOP. Lateness figures of both loops come from `rt_core.pacer.LoopStats`.

When `cyclictest` (rt-tests: `apt-get install rt-tests` on Debian/Ubuntu) is on PATH, it runs as a
third loop over the same window: a C loop with the same period and SCHED_FIFO priority as the
daemon, on another CPU (`reference_cpu`: on the daemon's own CPU it slowed the daemon's command
round trips fourfold, heartbeat p50 56 -> 230 us). Its lateness is the machine's floor (what the
kernel and hypervisor give a loop that sleeps between cycles, as the daemon does), so the report
tells "our code" from "the machine": the issue-3 target (daemon p99 <= 1/4 of the naive loop's) is
only attainable where the reference's own p99 is below 1/4 of the naive p99. Without cyclictest, or
where it cannot run (it needs SCHED_FIFO privileges even for `--policy=other`), the report says why
and carries `"reference": null`.

Safety limits that would end the run on a loaded machine (consecutive missed deadlines, plant
silence) are relaxed for the benchmark, and the arm is mounted horizontally so that it stays in range
while the e-stop trials switch the torque off; the daemon's fault count is reported.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from wire.protocol import SeqTracker
from wire.worker import start_itbot, start_program, start_python

PERIOD_S = 1e-3
Q0 = (0.3324, 1.1040)  # rad: the default reach's start point (IK of (0.15, 0.25) m), so the task starts there
BENCH_CONFIG = ('[robot]\nmounting = "horizontal"\n'  # e-stopped (torque-free): must not fall out of range
                "[safety]\nmissed_deadlines = 100000\nwatchdog_gap = 2.0\nsilence_cycles = 1000\n"
                "[security]\nrate_limit = 1e6\nrate_burst = 1000000\n")  # round trips are timed back to back
BENCH_BUDGET = "request_budget = 1e6\nconnection_budget = 1e6\n"  # [daemon]: lifted for the same reason


def bench_config(daemon_toml: str = "") -> str:
    """BENCH_CONFIG plus the caller's extra sections, the request budget lifted inside their
    [daemon] table if they have one (TOML allows a table once)."""
    header = re.search(r"^\[daemon\][^\n]*\n", daemon_toml, re.M)
    if header is None:
        return BENCH_CONFIG + "[daemon]\n" + BENCH_BUDGET + daemon_toml
    return BENCH_CONFIG + daemon_toml[:header.end()] + BENCH_BUDGET + daemon_toml[header.end():]
ESTOP_MODE = 5
TARGET_RATIO = 0.25  # issue 3: the daemon's p99 lateness <= 1/4 of the naive loop's
REFERENCE_RANGE_US = 200_000  # cyclictest -h: 1 us bins up to 200 ms, the naive loop's LoopStats range
REFERENCE_HINT = "Debian/Ubuntu: apt-get install rt-tests"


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


def realtime_options(daemon_args: Sequence[str], daemon_toml: str = "") -> tuple[int | None, int | None]:
    """The daemon's SCHED_FIFO priority and CPU (`itbot rt --priority/--cpu` over the [daemon] config
    section, as the daemon resolves them), so that the reference loop runs under the same conditions."""
    section = tomllib.loads(bench_config(daemon_toml)).get("daemon", {})
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--priority", type=int, default=section.get("priority"))
    p.add_argument("--cpu", type=int, default=section.get("cpu"))
    args, _ = p.parse_known_args(list(daemon_args))
    return args.priority, args.cpu


def reference_cpu(daemon_cpu: int | None) -> int | None:
    """The CPU for cyclictest: none (unpinned) when the daemon is unpinned or this process may use a
    single CPU, else the lowest allowed CPU other than the daemon's, so that the reference does not
    compete with the daemon's own threads while they are measured."""
    if daemon_cpu is None:
        return None
    others = sorted(os.sched_getaffinity(0) - {daemon_cpu})
    return others[0] if others else None


def cyclictest_argv(exe: str, duration_s: float, histfile: Path, priority: int | None,
                    cpu: int | None) -> list[str]:
    """One cyclictest thread at the daemon's period and priority (SCHED_OTHER when the daemon has
    none), on `cpu` (None: unpinned), memory locked, 1 us histogram bins written to `histfile`.
    --default-system keeps it from setting /dev/cpu_dma_latency, which would speed up the other two
    loops' wake-ups."""
    argv = [exe, "-m", "-q", "-t1", f"-i{round(PERIOD_S * 1e6)}", f"-D{max(1, round(duration_s))}",
            f"-h{REFERENCE_RANGE_US}", f"--histfile={histfile}", "--default-system"]
    argv += ["-p0", "--policy=other"] if priority is None else [f"-p{priority}"]
    return argv + ([] if cpu is None else [f"-a{cpu}"])


def parse_cyclictest_histogram(path: Path, period_us: float = PERIOD_S * 1e6) -> dict[str, Any]:
    """A one-thread cyclictest --histfile as the same row as the daemon and the naive loop: cycles,
    missed (late by more than one period, to the 1 us bin), p50 / p99 / p99.9 / max lateness (us).

    Bin b holds wake-ups late by [b, b+1) us; the bins run to the -h range, and `# Histogram
    Overflows` are beyond it. As in `rt_core.pacer.LoopStats`, a percentile is the upper edge of the
    bin holding the ceil(q n)-th sample, never above the exact `# Max Latencies`, and a percentile
    that lands among the overflows is that maximum (only it is known there)."""
    bins: dict[int, int] = {}
    overflow = max_us = None
    for line in path.read_text().splitlines():
        if line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":", 1)[1].split()[0])
        elif line.startswith("# Max Latencies:"):
            max_us = float(line.split(":", 1)[1].split()[0])
        elif line and not line.startswith("#"):
            b, count = line.split()[:2]
            bins[int(b)] = int(count)
    if not bins or overflow is None or max_us is None:
        raise ValueError(f"{path}: not a cyclictest histogram (bins, '# Histogram Overflows', "
                         "'# Max Latencies')")
    range_us = max(bins) + 1
    if range_us <= period_us:
        raise ValueError(f"{path}: histogram range {range_us} us must exceed the period to count misses")
    hist = np.zeros(range_us + 1, dtype=np.int64)  # last: the overflows
    for b, count in bins.items():
        hist[b] = count
    hist[-1] = overflow
    n = int(hist.sum())
    if n == 0:
        raise ValueError(f"{path}: no cycles recorded")
    cum = np.cumsum(hist)

    def q(p: float) -> float:
        i = int(np.searchsorted(cum, max(1, math.ceil(p * n))))
        return max_us if i >= range_us else min(i + 1.0, max_us)

    return {"cycles": n, "missed": int(hist[math.ceil(period_us):].sum()),
            "lateness_p50_us": q(0.50), "lateness_p99_us": q(0.99), "lateness_p999_us": q(0.999),
            "lateness_max_us": max_us, "lateness_overflow": overflow, "histogram_range_us": range_us,
            "histogram_us": [[float(b), int(c)] for b, c in enumerate(hist) if c]}


def start_reference(histfile: Path, duration_s: float, priority: int | None,
                    cpu: int | None) -> tuple[subprocess.Popen[str] | None, list[str], str | None]:
    """Start cyclictest if it is on PATH: (process, argv, None), else (None, [], the reason)."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return None, [], f"cyclictest not on PATH ({REFERENCE_HINT})"
    argv = cyclictest_argv(exe, duration_s, histfile, priority, cpu)
    try:
        proc = start_program(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    except OSError as exc:
        return None, argv, f"cyclictest did not start: {exc}"
    return proc, argv, None


def finish_reference(proc: subprocess.Popen[str] | None, argv: list[str], note: str | None,
                     histfile: Path, timeout_s: float) -> tuple[dict[str, Any] | None, str | None]:
    """Wait for cyclictest and parse its histogram: (the reference row, None), or (None, why not).
    Never raises: the reference is optional."""
    if proc is None:
        return None, note
    try:
        err = proc.communicate(timeout=timeout_s)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return None, f"cyclictest did not finish within {timeout_s:g} s"
    if proc.returncode != 0:
        why = " ".join(ln.strip() for ln in err.splitlines() if ln.strip() and not ln.startswith("WARN"))
        return None, f"cyclictest failed (exit {proc.returncode}): {why or 'no message'}"
    try:
        return {"command": " ".join(argv), **parse_cyclictest_histogram(histfile)}, None
    except (OSError, ValueError) as exc:
        return None, f"cyclictest histogram unreadable: {exc}"


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.nan


def compare_p99(daemon_p99: float, naive_p99: float, reference_p99: float | None) -> dict[str, Any]:
    """The issue-3 target judged against the naive loop, and whether this machine allows it at all:
    the reference's p99 is the floor, so above 1/4 of the naive p99 a loop that sleeps between cycles
    cannot meet the target here."""
    out: dict[str, Any] = {"p99_ratio": _ratio(daemon_p99, naive_p99), "target_ratio": TARGET_RATIO,
                           "target_met": daemon_p99 <= TARGET_RATIO * naive_p99,
                           "p99_ratio_to_reference": None, "naive_p99_ratio_to_reference": None,
                           "target_attainable": None}
    if reference_p99 is not None:
        out.update(p99_ratio_to_reference=_ratio(daemon_p99, reference_p99),
                   naive_p99_ratio_to_reference=_ratio(naive_p99, reference_p99),
                   target_attainable=reference_p99 <= TARGET_RATIO * naive_p99)
    return out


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


def sleep_reporting(seconds: float, report: Callable[[], None], every_s: float = 5.0) -> None:
    """Sleep `seconds`, calling `report()` every `every_s` on the way: a minute-long measurement
    window must not look like a hung command."""
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        time.sleep(min(left, every_s))
        if end - time.monotonic() > 0.5:
            report()


def run_loop_benchmark(duration_s: float = 60.0, *, rtt_requests: int = 1000, estop_trials: int = 10,
                       python: str = sys.executable, daemon_args: tuple[str, ...] = (), daemon_toml: str = "",
                       ready_timeout_s: float = 300.0,
                       progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the daemon loop, the naive loop and (when installed) cyclictest side by side for
    `duration_s`; returns the loops' lateness statistics, the p99 ratios and the issue-3 verdict,
    e-stop latencies (cycles) and command round trips (ms). `daemon_args` are extra `itbot rt`
    arguments (e.g. --priority 80; cyclictest gets the same priority, on another CPU), `daemon_toml` extra
    config sections (e.g. '[daemon]\nswitch_interval_s = 0.005'); `progress` gets a line per phase and
    every few seconds of the window."""
    if not (math.isfinite(duration_s) and duration_s >= 10.0):
        raise ValueError("duration_s must be at least 10 s (task, round trips and e-stop trials fit in it)")
    say = progress or (lambda _line: None)
    priority, cpu = realtime_options(daemon_args, daemon_toml)
    cmd_ep, tel_ep = _endpoint(), _endpoint()
    with tempfile.TemporaryDirectory(prefix="itbot-bench-") as tmp:
        histfile = Path(tmp) / "cyclictest.hist"
        config = Path(tmp) / "bench.toml"
        config.write_text(bench_config(daemon_toml))
        daemon = start_itbot("rt", ["--quiet", "--plant", "virtual", "--config", str(config),
                                    "--plant-opt", f"q0=[{Q0[0]}, {Q0[1]}]", "--command-endpoint", cmd_ep,
                                    "--telemetry-endpoint", tel_ep, *daemon_args], python=python)
        ctx = zmq.Context()
        telemetry = _Telemetry(ctx, tel_ep)
        c = _Commands(ctx, cmd_ep)
        naive = ref_proc = None
        ref_argv: list[str] = []
        ref_note: str | None = None
        try:
            telemetry.start()
            say("      starting the daemon (a first run compiles its kernels) ...")
            c.wait(_ready, ready_timeout_s)
            n = int(round(duration_s / PERIOD_S))
            naive = start_python(["-c", "import json; from rt_core.pacer import run_naive_loop; "
                                  f"print(json.dumps(run_naive_loop({PERIOD_S}, {n})))"],
                                 python=python, stdout=subprocess.PIPE, text=True)
            ref_proc, ref_argv, ref_note = start_reference(histfile, duration_s, priority, reference_cpu(cpu))
            t_start = time.monotonic()

            every = max(2.0, duration_s / 10)  # about ten lines per window

            def elapsed() -> None:
                say(f"      {time.monotonic() - t_start:.0f} / {duration_s:g} s")

            policy = "SCHED_OTHER" if priority is None else f"SCHED_FIFO {priority}"
            say(f"      loops running for {duration_s:g} s ({policy}): round trips, a task, e-stop trials")
            _enable(c)
            rtt = _measure_rtt(c, rtt_requests)
            estop_phase = 1.0 * estop_trials + 2.0
            task_time = duration_s - (time.monotonic() - t_start) - estop_phase
            if task_time > 8.0:
                cycles = int(task_time // 4) + 1  # 4 s per out-and-back cycle: outlasts the window
                c.result("start", {"task": "repetitive", "params": {"cycles": cycles}})
                sleep_reporting(duration_s - estop_phase - (time.monotonic() - t_start), elapsed, every)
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
            sleep_reporting(duration_s - (time.monotonic() - t_start), elapsed, every)
            final = c.result("status")
            say("      collecting the loops' figures ...")
        finally:
            if daemon.poll() is None:
                daemon.send_signal(signal.SIGTERM)
            daemon.wait(30)
            telemetry.stop.set()
            telemetry.join(2)
            naive_out = naive.communicate(timeout=duration_s * 3 + 30)[0] if naive is not None else ""
            reference, ref_note = finish_reference(ref_proc, ref_argv, ref_note, histfile, duration_s + 30)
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
        "reference": reference,
        "reference_note": ref_note,
        "priority": priority,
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
    result.update(compare_p99(result["daemon"]["lateness_p99_us"], result["naive"]["lateness_p99_us"],
                              None if reference is None else reference["lateness_p99_us"]))
    return result


def advice(r: dict[str, Any]) -> list[str]:
    """What to do about a target "not met", by what the run shows (docs/BENCHMARKS.md, "How to read
    the loop figures" and the PREEMPT_RT paragraph): nothing when it was met."""
    if r["target_met"]:
        return []
    lines = []
    if r.get("priority") is None:
        lines.append("this run used SCHED_OTHER: run the daemon under SCHED_FIFO (itbot rt --priority 80 "
                     "--cpu N; needs root or CAP_SYS_NICE), so other processes cannot take its CPU")
    if r["reference"] is None:
        lines.append(f"install cyclictest ({REFERENCE_HINT}) to see whether this machine allows the "
                     "target at all (its p99 is the floor)")
    elif r["target_attainable"]:
        lines.append("the machine allows it (cyclictest meets it) but our loop is short of the floor: "
                     "stop other jobs on the machine, keep [daemon] switch_interval_s at 20 us, and "
                     "compare the curves in lateness.png")
    else:
        lines.append("the machine's stalls dominate (the C reference misses the target too): use a "
                     "PREEMPT_RT kernel with an isolated core (isolcpus=1 nohz_full=1 rcu_nocbs=1, "
                     "IRQs moved off it) and itbot rt --priority 80 --cpu 1")
    return ["advice (docs/BENCHMARKS.md):"] + [f"  - {line}" for line in lines]


def format_timing(r: dict[str, Any]) -> str:
    """The loops' lateness table, the issue-3 verdict (with advice when not met) and the e-stop."""
    d, nv, ref = r["daemon"], r["naive"], r["reference"]
    lines = [f"loop timing over {r['duration_s']:g} s (1 kHz; lateness of each wake-up, us)",
             f"{'':<11}{'cycles':>8}{'missed':>8}{'p50':>9}{'p99':>9}{'p99.9':>10}{'max':>10}"]
    rows = (("daemon", d), ("naive", nv)) + ((("cyclictest", ref),) if ref is not None else ())
    for name, s in rows:
        lines.append(f"{name:<11}{s['cycles']:>8}{s['missed']:>8}{s['lateness_p50_us']:>9.0f}"
                     f"{s['lateness_p99_us']:>9.0f}{s['lateness_p999_us']:>10.0f}{s['lateness_max_us']:>10.0f}")
    if ref is None:
        lines.append(f"cyclictest (the machine's floor): not run: {r['reference_note']}")
    elif ref["lateness_overflow"]:
        lines.append(f"cyclictest wake-ups beyond its {ref['histogram_range_us'] / 1e3:g} ms histogram: "
                     f"{ref['lateness_overflow']} (counted as missed; the max is exact)")
    lines.append(f"daemon p99 / naive p99 = {r['p99_ratio']:.3f}; naive rate {nv['rate_hz']:.0f} Hz")
    quarter = r["target_ratio"] * nv["lateness_p99_us"]
    lines.append(f"target daemon p99 <= {r['target_ratio']:g} x naive p99 ({quarter:.0f} us): "
                 + ("met" if r["target_met"] else "not met"))
    if ref is not None:
        lines.append(f"daemon p99 / cyclictest p99 = {r['p99_ratio_to_reference']:.2f} (how close to the "
                     f"machine's floor our loop is); naive p99 / cyclictest p99 = "
                     f"{r['naive_p99_ratio_to_reference']:.2f}")
        floor = ref["lateness_p99_us"]
        if r["target_attainable"]:
            lines.append(f"target attainable here: cyclictest p99 {floor:.0f} us <= {quarter:.0f} us")
        else:
            lines.append("target not attainable here: the C reference itself misses it "
                         f"(cyclictest p99 {floor:.0f} us > {quarter:.0f} us)")
    lines += advice(r)
    lines.append(f"e-stop -> zero torque (cycles): {r['estop_cycles']} (max {max(r['estop_cycles'])})")
    return "\n".join(lines)


def format_zmq(r: dict[str, Any]) -> str:
    """Command round trips and telemetry counters measured against the same daemon."""
    lines = [f"round trip {name:<9} p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms  "
             f"max {s['max_ms']:.2f} ms  (n = {s['n']})" for name, s in r["rtt"].items()]
    t = r["telemetry"]
    lines.append(f"telemetry: {t['received']} samples received, {t['gaps']} gaps ({t['missing']} missing), "
                 f"publisher dropped {t['dropped_samples']}, overruns {t['overrun_samples']}")
    return "\n".join(lines)


def format_report(r: dict[str, Any]) -> str:
    """The benchmark as a short text table."""
    return f"{format_timing(r)}\n{format_zmq(r)}"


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
                           daemon_args=tuple(args.daemon_args), daemon_toml=args.toml.replace("\\n", "\n"),
                           progress=lambda line: print(line.strip(), file=sys.stderr, flush=True))
    print(json.dumps(r, indent=1) if args.json else format_report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
