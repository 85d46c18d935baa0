"""1 kHz loop timing (docs/PLANTS.md "Loop timing"): absolute deadlines, sleep-then-spin, honest statistics.

`time.sleep(period)` in a loop is late by the timer slack plus scheduling latency every cycle and the
lateness accumulates (drift). `Pacer` keeps an absolute grid of deadlines `start + k * period` on
CLOCK_MONOTONIC (`time.perf_counter_ns` on Linux), sleeps until `spin_s` before the next one and spins
the rest, so the wake-up is late by the spin loop's resolution rather than the kernel's slack, and the
spinning never takes the whole period (a 100 % spinning SCHED_FIFO task gets throttled).

Overrun policy: a cycle late by less than one period keeps the grid, so the next cycle is shorter
(one short cycle, no drift). A cycle late by more than one period is a missed deadline: the pacer
re-anchors onto the next grid slot still in the future and counts the slots it skipped, instead of
running a burst of back-to-back cycles to catch up. The grid itself never moves, so the k-th slot
is always `start + k * period` exactly.

`LoopStats` is the ros2_control / LinuxCNC style report: a preallocated lateness histogram, per-phase
maximum times, missed and consecutive-missed counts; recording is one compiled call, the percentiles
are computed from the histogram outside the cycle.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from model.jit import njit

SWITCH_INTERVAL_S = 20e-6  # GIL hand-over bound in the RT process (Python's: 5 ms); see DAEMON.md sec. 8


class Pacer:
    """Absolute-deadline pacer. `start()` once, then `wait()` at the end of every cycle.

    `clock_ns` and `sleep` are injectable so the tests can drive the policy with a fake clock.
    """

    def __init__(self, period_s: float, spin_s: float = 150e-6,
                 clock_ns: Callable[[], int] = time.perf_counter_ns,
                 sleep: Callable[[float], Any] = time.sleep) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s = {period_s!r}: must be a positive number of seconds")
        if not (0.0 <= spin_s < period_s):
            raise ValueError(f"spin_s = {spin_s!r}: must be in [0, period_s)")
        self.period_ns = int(round(period_s * 1e9))
        self.spin_ns = int(round(spin_s * 1e9))
        self._clock = clock_ns
        self._sleep = sleep
        self.start_ns = 0
        self.tick = 0  # grid index of the next deadline
        self.deadline_ns = 0
        self.cycles = 0
        self.missed = 0  # cycles whose wake-up was more than one period late
        self.consecutive_missed = 0
        self.max_consecutive_missed = 0
        self.skipped = 0  # grid slots dropped by re-anchoring after a stall

    def start(self) -> int:
        """Anchor the grid at now; the first deadline is one period later. Returns the anchor (ns)."""
        self.start_ns = self._clock()
        self.tick = 1
        self.deadline_ns = self.start_ns + self.period_ns
        return self.start_ns

    @property
    def slot(self) -> int:
        """Grid index of the cycle the last `wait()` started, 0 for the first: it grows by one per
        cycle plus the slots skipped after a missed deadline."""
        return self.tick - 2

    def wait(self) -> int:
        """Block until the next deadline; return the lateness of the wake-up (ns, >= 0)."""
        deadline = self.deadline_ns
        now = self._clock()
        wake = deadline - self.spin_ns
        if now < wake:
            self._sleep((wake - now) * 1e-9)
            now = self._clock()
        while now < deadline:
            now = self._clock()
        late = now - deadline
        self.cycles += 1
        if late > self.period_ns:
            skip = late // self.period_ns  # slots whose deadline has passed already
            self.skipped += skip
            self.tick += skip + 1
            self.missed += 1
            self.consecutive_missed += 1
            self.max_consecutive_missed = max(self.max_consecutive_missed, self.consecutive_missed)
        else:
            self.tick += 1
            self.consecutive_missed = 0
        self.deadline_ns = self.start_ns + self.tick * self.period_ns
        return late


# ------------------------------------------------------------------ statistics

_C_N = 0  # samples recorded
_C_MISSED = 1  # lateness > period
_C_CONSEC = 2  # current run of misses
_C_MAX_CONSEC = 3
_C_MAX = 4  # largest lateness (ns)
_C_SUM = 5  # sum of lateness (ns), for the mean
_C_SIZE = 6


@njit
def record_lateness_k(hist: np.ndarray, counters: np.ndarray, bin_ns: int, period_ns: int,
                      lateness_ns: int) -> None:
    """Histogram one lateness sample and update the miss counters, in place, allocation-free."""
    i = lateness_ns // bin_ns
    if i < 0:
        i = 0
    last = hist.shape[0] - 1
    if i > last:
        i = last
    hist[i] += 1
    counters[_C_N] += 1
    counters[_C_SUM] += lateness_ns
    if lateness_ns > counters[_C_MAX]:
        counters[_C_MAX] = lateness_ns
    if lateness_ns > period_ns:
        counters[_C_MISSED] += 1
        counters[_C_CONSEC] += 1
        if counters[_C_CONSEC] > counters[_C_MAX_CONSEC]:
            counters[_C_MAX_CONSEC] = counters[_C_CONSEC]
    else:
        counters[_C_CONSEC] = 0


@njit
def rank_bins_k(hist: np.ndarray, ranks: np.ndarray, bins: np.ndarray) -> None:
    """bins[j] = the index of the bin holding the ranks[j]-th sample (ranks ascending, 1-based, at
    most the sample count): one pass over the histogram for all of them."""
    total = 0
    j = 0
    for i in range(hist.shape[0]):
        total += hist[i]
        while j < ranks.shape[0] and total >= ranks[j]:
            bins[j] = i
            j += 1
        if j == ranks.shape[0]:
            return


@njit
def record_phase_k(phase_max: np.ndarray, k: int, dt_ns: int) -> None:
    """Keep the largest duration seen for phase k (ns)."""
    if dt_ns > phase_max[k]:
        phase_max[k] = dt_ns


class LoopStats:
    """Lateness histogram (`bin_s` wide bins up to `range_s`, plus one overflow bin), miss counters
    and per-phase maximum times of a periodic loop. Everything is allocated here; `record` and
    `record_phase` only write into these arrays."""

    def __init__(self, period_s: float, phases: Sequence[str] = (), bin_s: float = 1e-6,
                 range_s: float = 5e-3) -> None:
        if not (period_s > 0 and bin_s > 0 and range_s >= bin_s):
            raise ValueError("need period_s > 0, bin_s > 0 and range_s >= bin_s")
        self.period_ns = int(round(period_s * 1e9))
        self.bin_ns = max(1, int(round(bin_s * 1e9)))
        nbins = int(math.ceil(range_s * 1e9 / self.bin_ns))
        self.hist = np.zeros(nbins + 1, dtype=np.int64)  # last bin: lateness >= range_s
        self.counters = np.zeros(_C_SIZE, dtype=np.int64)
        self.phases = tuple(phases)
        self.phase_max = np.zeros(max(1, len(self.phases)), dtype=np.int64)
        record_lateness_k(self.hist, self.counters, self.bin_ns, self.period_ns, 0)  # compile now
        record_phase_k(self.phase_max, 0, 0)
        rank_bins_k(self.hist, np.ones(1, dtype=np.int64), np.zeros(1, dtype=np.int64))
        self.reset()

    def reset(self) -> None:
        self.hist[:] = 0
        self.counters[:] = 0
        self.phase_max[:] = 0

    def record(self, lateness_ns: int) -> None:
        """One cycle's wake-up lateness (ns)."""
        record_lateness_k(self.hist, self.counters, self.bin_ns, self.period_ns, lateness_ns)

    def record_phase(self, k: int, dt_ns: int) -> None:
        """Duration (ns) of phase `k` (index into `phases`) in this cycle."""
        record_phase_k(self.phase_max, k, dt_ns)

    def histogram_us(self) -> list[list[float]]:
        """Non-empty bins as [lower edge (us), count]; the overflow bin's edge is the range end."""
        return [[k * self.bin_ns / 1e3, int(c)] for k, c in enumerate(self.hist) if c]

    def percentile_ns(self, q: float) -> float:
        """Lateness below which a fraction q of the samples lie: the upper edge of the bin holding the
        ceil(q n)-th sample (exact to one bin), never above the exact maximum. NaN with no samples."""
        return self.percentiles_ns((q,))[0]

    def percentiles_ns(self, qs: Sequence[float]) -> list[float]:
        """`percentile_ns` of each fraction in `qs` (ascending), in one compiled pass over the
        histogram: status asks for three every time, and this runs beside the RT loop."""
        n = int(self.counters[_C_N])
        if n == 0:
            return [math.nan] * len(qs)
        ranks = np.array([max(1, min(n, math.ceil(q * n))) for q in qs], dtype=np.int64)
        bins = np.zeros(len(qs), dtype=np.int64)
        rank_bins_k(self.hist, ranks, bins)
        largest = float(self.counters[_C_MAX])
        overflow = self.hist.shape[0] - 1  # only the maximum is known there
        return [largest if i >= overflow else float(min((i + 1) * self.bin_ns, largest)) for i in bins]

    def snapshot(self) -> dict[str, float]:
        """Plain numbers for status and benchmarks (times in microseconds)."""
        c = self.counters
        n = int(c[_C_N])
        p50, p99, p999 = self.percentiles_ns((0.50, 0.99, 0.999))
        snap: dict[str, float] = {
            "cycles": n,
            "missed": int(c[_C_MISSED]),
            "consecutive_missed": int(c[_C_CONSEC]),
            "max_consecutive_missed": int(c[_C_MAX_CONSEC]),
            "lateness_mean_us": c[_C_SUM] / n / 1e3 if n else math.nan,
            "lateness_p50_us": p50 / 1e3,
            "lateness_p99_us": p99 / 1e3,
            "lateness_p999_us": p999 / 1e3,
            "lateness_max_us": c[_C_MAX] / 1e3 if n else math.nan,
            "lateness_overflow": int(self.hist[-1]),
        }
        for k, name in enumerate(self.phases):
            snap[f"{name}_max_us"] = self.phase_max[k] / 1e3
        return {key: float(v) if isinstance(v, (float, np.floating)) else int(v) for key, v in snap.items()}


# ------------------------------------------------------------------ naive vs paced loops


def run_naive_loop(period_s: float, n: int) -> dict[str, float]:
    """`time.sleep(period)` n times: lateness of each wake-up against the one it aimed at (previous
    wake-up + period), plus the accumulated drift against the ideal grid and the achieved rate."""
    stats = LoopStats(period_s, range_s=0.2)  # a one-off report: afford exact tails up to 200 ms
    period_ns = stats.period_ns
    t0 = prev = time.perf_counter_ns()
    for _ in range(n):
        time.sleep(period_s)
        now = time.perf_counter_ns()
        stats.record(now - prev - period_ns)
        prev = now
    return _loop_report("naive", stats, t0, prev, n)


def run_paced_loop(period_s: float, n: int, spin_s: float = 150e-6) -> dict[str, float]:
    """The same measurement with `Pacer`, for side-by-side comparison with `run_naive_loop`."""
    stats = LoopStats(period_s)
    pacer = Pacer(period_s, spin_s)
    t0 = pacer.start()
    for _ in range(n):
        stats.record(pacer.wait())
    return _loop_report("paced", stats, t0, time.perf_counter_ns(), n)


def _loop_report(name: str, stats: LoopStats, t0: int, t_end: int, n: int) -> dict[str, Any]:
    elapsed = max(1, t_end - t0)
    return {"loop": name, **stats.snapshot(), "rate_hz": n / (elapsed * 1e-9),
            "drift_us": (t_end - t0 - n * stats.period_ns) / 1e3, "histogram_us": stats.histogram_us()}


# ------------------------------------------------------------------ real-time process setup

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29


def _step(requested: Any, applied: bool, detail: str) -> dict[str, Any]:
    return {"requested": requested, "applied": applied, "detail": detail}


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True) if name else None
    except OSError:
        return None


def configure_realtime(priority: int | None = None, cpu: int | Sequence[int] | None = None,
                       lock_memory: bool = True, switch_interval_s: float = SWITCH_INTERVAL_S,
                       timer_slack_ns: int = 1) -> dict[str, dict[str, Any]]:
    """Make the calling thread as real-time as this machine allows, and say what happened.

    Steps: SCHED_FIFO at `priority` (None: not requested), CPU affinity to `cpu`, mlockall, the
    interpreter switch interval (so a ZeroMQ/msgpack thread cannot hold the GIL for milliseconds),
    and the timer slack (50 us by default; 1 ns makes the pre-deadline sleep precise without root).
    Nothing raises for lack of privileges: each step reports applied True/False with the reason.
    Threads created afterwards inherit the scheduling policy, so create the ZeroMQ context first.
    """
    report: dict[str, dict[str, Any]] = {}
    if priority is None:
        report["sched_fifo"] = _step(None, False, "not requested")
    elif not hasattr(os, "sched_setscheduler"):
        report["sched_fifo"] = _step(priority, False, "os.sched_setscheduler not available")
    else:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(max(int(priority), lo), hi)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            runtime = _read_text("/proc/sys/kernel/sched_rt_runtime_us")
            report["sched_fifo"] = _step(priority, True, f"SCHED_FIFO priority {prio}; "
                                         f"sched_rt_runtime_us = {runtime} (never spin a whole period)")
        except OSError as exc:
            report["sched_fifo"] = _step(priority, False, f"refused: {exc.strerror} (needs root or "
                                         "CAP_SYS_NICE / an rtprio limit); staying SCHED_OTHER")

    if cpu is None:
        report["affinity"] = _step(None, False, "not requested")
    else:
        cpus = {cpu} if isinstance(cpu, int) else set(cpu)
        try:
            os.sched_setaffinity(0, cpus)
            report["affinity"] = _step(sorted(cpus), True, f"pinned to CPUs {sorted(cpus)}")
        except (OSError, ValueError) as exc:
            report["affinity"] = _step(sorted(cpus), False, f"refused: {exc}")

    libc = _libc()
    if not lock_memory:
        report["mlockall"] = _step(False, False, "not requested")
    elif libc is None:
        report["mlockall"] = _step(True, False, "libc not found")
    elif libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
        report["mlockall"] = _step(True, True, "current and future pages locked")
    else:
        err = ctypes.get_errno()
        report["mlockall"] = _step(True, False, f"refused: {os.strerror(err)} (needs root, CAP_IPC_LOCK "
                                   "or a larger RLIMIT_MEMLOCK); page faults remain possible")

    old = sys.getswitchinterval()
    sys.setswitchinterval(switch_interval_s)
    report["switch_interval"] = _step(switch_interval_s, True,
                                      f"{sys.getswitchinterval() * 1e6:.0f} us (was {old * 1e6:.0f} us)")

    if libc is None or not sys.platform.startswith("linux"):
        report["timer_slack"] = _step(timer_slack_ns, False, "prctl not available")
    elif libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns), 0, 0, 0) == 0:
        report["timer_slack"] = _step(timer_slack_ns, True, f"{timer_slack_ns} ns")
    else:
        report["timer_slack"] = _step(timer_slack_ns, False, f"refused: {os.strerror(ctypes.get_errno())}")
    return report


def _read_text(path: str) -> str:
    try:
        with open(path) as fh:
            return fh.read().strip()
    except OSError:
        return "unknown"


def freeze_gc() -> dict[str, Any]:
    """After warm-up: collect once, move every live object to the permanent generation and stop the
    collector, so no collection pause can land inside a cycle. Undo with `thaw_gc`."""
    gc.collect()
    gc.freeze()
    gc.disable()
    return {"frozen_objects": gc.get_freeze_count(), "gc_enabled": gc.isenabled()}


def thaw_gc() -> None:
    """Re-enable the collector after the real-time phase (shutdown, tests)."""
    gc.unfreeze()
    gc.enable()
