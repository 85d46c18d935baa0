"""`itbot bench`: the timing benchmarks users run on their own machines.

Each measurement runs side by side with its baseline in the same process and run, and reports
medians and tails (p50 / p99 / max), absolute figures and ratios. Sections:

1. step    — the compiled FBC + DFK step vs the NumPy implementation of the same math;
2. sim     — offline simulation speed, full fidelity (20 kHz FPGA substeps) and ideal, as real-time
             factors;
3. loop    — the daemon's 1 kHz loop vs a naive time.sleep loop, with telemetry streaming;
4. zmq     — command round trip and telemetry throughput against a running daemon;
5. can     — CAN exchange cost on the virtual bus and bus load of the configured drives;
6. startup — time to a daemon answering `status`, cold (empty compile cache) and warm.
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def percentiles_us(samples_ns: np.ndarray) -> dict[str, float]:
    """p50 / p99 / p99.9 / max of nanosecond samples, in microseconds."""
    s = np.asarray(samples_ns, dtype=float) / 1e3
    return {"p50": float(np.percentile(s, 50)), "p99": float(np.percentile(s, 99)),
            "p99.9": float(np.percentile(s, 99.9)), "max": float(s.max()), "n": int(s.size)}


def machine() -> dict[str, Any]:
    """What the figures were measured on: CPU, cores, kernel, scheduling, software versions."""
    import numba

    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    version = os.uname().version
    if Path("/sys/kernel/realtime").exists() or "PREEMPT_RT" in version:
        preempt = "PREEMPT_RT"
    else:
        preempt = "PREEMPT" if "PREEMPT" in version else "none"
    try:
        fifo_max = os.sched_get_priority_max(os.SCHED_FIFO)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        fifo = f"permitted (max priority {fifo_max})"
    except (PermissionError, OSError) as exc:
        fifo = f"refused ({exc.__class__.__name__})"
    return {"cpu": model, "cores": os.cpu_count(), "kernel": os.uname().release, "preemption": preempt,
            "sched_fifo": fifo, "python": platform.python_version(), "numba": numba.__version__,
            "numpy": np.__version__, "platform": platform.platform()}


def _time_calls(fn: Callable[[], Any], n: int) -> np.ndarray:
    """Per-call wall time (ns) of n calls, each timed on its own."""
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(n):
        t0 = clock()
        fn()
        out[k] = clock() - t0
    return out


def bench_step(quick: bool) -> dict[str, Any]:
    """Compiled control_step vs the 8x8 NumPy reference, both called from Python per cycle, on the
    same inputs (the paper's S3 reference, hall-quantized)."""
    from rt_core import control
    from rt_core.reference import ReferenceController, benchmark

    config = control.PRESETS["paper-s3"]
    K = control.pack_controller(config)
    S = control.new_controller_state(config, (0.2, 2.1))
    out = np.zeros(control.O_SIZE)
    q = np.array([0.2, 2.1])
    dq = np.full(2, math.nan)
    ref = np.array([0.2, 2.0, 0.0, 2.1, 0.0, -2.0])
    ctrl = ReferenceController(config, q0=q)
    control.control_step(K, S, q, dq, ref, True, out)  # compile outside the timing
    n = 20_000 if quick else 200_000
    compiled = _time_calls(lambda: control.control_step(K, S, q, dq, ref, True, out), n)
    numpy_ref = _time_calls(lambda: ctrl.step(q, dq, ref), n // 20)
    in_loop = benchmark()["compiled_in_loop_s"] * 1e6
    c, r = percentiles_us(compiled), percentiles_us(numpy_ref)
    return {"compiled_from_python_us": c, "numpy_us": r, "compiled_in_loop_us": in_loop,
            "ratio_p50": r["p50"] / c["p50"]}


def bench_sim(quick: bool) -> dict[str, Any]:
    """Real-time factors of the paper-s3 closed loop, full and ideal, repeated runs."""
    from itbot.scenarios import run_scenario

    duration, repeats = (5.0, 3) if quick else (20.0, 5)
    result = {}
    for fidelity in ("full", "ideal"):
        rtf = [run_scenario("paper-s3", fidelity, duration)[0].rtf for _ in range(repeats)]
        result[fidelity] = {"rtf_median": float(np.median(rtf)), "rtf_min": float(min(rtf)),
                            "rtf_max": float(max(rtf)), "runs": repeats, "duration_s": duration}
    return result


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def time_to_status(cache_dir: str | None, timeout_s: float = 300.0) -> float:
    """Seconds from spawning `itbot rt --plant virtual` until it answers `status`."""
    import msgpack
    import zmq

    cmd_ep = f"tcp://127.0.0.1:{_free_port()}"
    tel_ep = f"tcp://127.0.0.1:{_free_port()}"
    env = dict(os.environ)
    if cache_dir is not None:
        env["ITBOT_CACHE_DIR"] = cache_dir
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "itbot", "rt", "--plant", "virtual", "--quiet",
                             "--command-endpoint", cmd_ep, "--telemetry-endpoint", tel_ep], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ctx = zmq.Context.instance()
    try:
        while time.perf_counter() - t0 < timeout_s:
            if proc.poll() is not None:
                raise RuntimeError(f"daemon exited: {proc.stderr.read().decode(errors='replace')[-500:]}")
            sock = ctx.socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(cmd_ep)
            sock.send(msgpack.packb({"cmd": "status", "id": 1}))
            if sock.poll(200):
                sock.recv()
                sock.close()
                return time.perf_counter() - t0
            sock.close()
        raise RuntimeError(f"daemon did not answer within {timeout_s} s")
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def bench_startup(quick: bool) -> dict[str, Any]:
    """Warm start (cache present), and cold start with an empty cache unless quick."""
    warm = [time_to_status(None) for _ in range(2)]
    result: dict[str, Any] = {"warm_s": float(min(warm))}
    if quick:
        result["cold_s"] = None
        result["cold_note"] = "skipped with --quick (compiles every kernel: tens of seconds)"
    else:
        with tempfile.TemporaryDirectory() as d:
            result["cold_s"] = time_to_status(d)
    return result
