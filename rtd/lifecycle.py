"""The daemon's life cycle: bind the sockets, open the plant, the paced RT loop, signals and the
parent watch, the orderly shutdown (torque off, plant closed, sockets closed).

`DaemonLifecycle` is one of the parts `rtd.daemon.RtDaemon` is made of; it owns no state of its own
(everything it reads and writes is created in `RtDaemon.__init__`). The loop is the only caller of
`RtBuffers.cycle` and the only thread that touches the plant.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from typing import Any

import numpy as np
import zmq

from model.jit import compile_notice
from rt_core.cycle import (
    warm_up,
)
from rt_core.pacer import configure_realtime, freeze_gc, thaw_gc
from rt_core.state import (
    D_ACK_ID,
    D_ESTOP_COUNT,
    D_ESTOP_REQ,
    D_SEQ,
)
from rtd.connguard import ConnectionGuard, descriptor_budget
from rtd.publisher import TelemetryPublisher
from rtd.security import (
    RateLimiter,
    RequestBudget,
    start_authenticator,
)
from rtd.server import CommandServer, EstopDatagramServer, EstopFlag, estop_datagram_endpoint
from rtd.status import plain_options
from wire.worker import watch_parent

PHASES = ("exchange", "cycle", "housekeeping")
WARMUP_EXCHANGES = 5


class _Shutdown(Exception):
    """Raised by the signal handler while the daemon is still starting (plant open, compile)."""



class DaemonLifecycle:
    """Lifecycle and the RT loop (main thread).

    A part of `RtDaemon`, whose `__init__` creates all the state these methods use."""

    def now(self) -> float:
        """Daemon time (s since construction, monotonic): the clock of telemetry `t` and the deadman."""
        return (time.perf_counter_ns() - self._start_ns) * 1e-9

    def request_stop(self) -> None:
        """Ask the loop to end after the current cycle (thread- and signal-safe)."""
        self._stop_requested = True

    @property
    def running(self) -> bool:
        return self._running

    def bind(self) -> None:
        """Create the ZeroMQ context and bind both sockets (a busy port raises here, before the plant
        is opened); the server and publisher threads start serving at once."""
        if self._context is not None:
            return
        budget = descriptor_budget(2, self.config.max_connections)  # before any descriptor goes to clients
        self.rt_report["descriptors"] = {"requested": self.config.max_connections, "applied": True,
                                         "detail": budget["detail"]}
        # one I/O thread per endpoint (ZMQ_AFFINITY): a flood of telemetry connections then never
        # delays reading or answering a command (with one, an e-stop waited for a 16 MiB subscription)
        self._context = zmq.Context(io_threads=2)
        sec, c = self.security, self.config
        self.guard = ConnectionGuard(budget["max_connections"])
        handshake = {zmq.HANDSHAKE_IVL: round(self.config.handshake_timeout_s * 1e3)}
        self.server = CommandServer(self, self.config.command_endpoint, context=self._context,
                                    curve=self.curve, lease=self.lease, guard=self.guard,
                                    socket_options={**handshake, zmq.AFFINITY: 1},
                                    limiter=RateLimiter(sec.rate_limit, sec.rate_burst),
                                    budget=RequestBudget(c.request_budget, c.connection_budget),
                                    busy_hold_s=c.busy_hold_s)
        self.publisher = TelemetryPublisher(self.buffers.ring, self.buffers.ring_seq, self.status_snapshot,
                                            self.config.telemetry_endpoint, context=self._context,
                                            status_interval=self.config.status_interval_s, clock=self.now,
                                            count_drops=self.config.telemetry_nodrop, curve=self.curve,
                                            socket_options={**handshake, zmq.AFFINITY: 2}, guard=self.guard)
        try:
            if self.curve is not None:  # before any bind: a CURVE socket without ZAP admits anyone
                self._authenticator = start_authenticator(self._context, self.curve)
            self.server.start()
            datagrams = estop_datagram_endpoint(c.estop_endpoint, self.server.endpoint)
            if datagrams is not None:
                fifo = None if c.priority is None else max(1, c.priority - 1)  # just below the RT loop
                self.estop_server = EstopDatagramServer(self, datagrams, priority=fifo, flag=EstopFlag(
                    self.buffers.D, D_ESTOP_REQ, D_ESTOP_COUNT, D_SEQ))
                self.estop_server.start()
            self.publisher.start()
            self.guard.start()
        except BaseException:
            self._close_sockets()
            raise

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Bind, open the plant, warm up, go real-time and loop; returns the final loop statistics."""
        main = threading.current_thread() is threading.main_thread()
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
        try:
            if self.parent_pid is not None:
                watch_parent(self.parent_pid, self._parent_gone, until=lambda: self._closing)
            self.bind()
            self.builder.start()  # imports the task code while the plant opens
            self._start_plant()
            c = self.config
            self.rt_report.update(configure_realtime(c.priority, c.cpu, c.lock_memory, c.switch_interval_s))
            self.rt_report["gc_freeze"] = {"requested": True, "applied": True,
                                           "detail": "frozen {frozen_objects} objects, collector off".format(
                                               **freeze_gc())}
            self._banner()
            if not self._stop_requested:
                self._loop(duration_s)
        except _Shutdown:
            pass
        finally:
            self._closing = True
            self._running = False
            self.plant.close()
            self.builder.stop()  # first: a build in flight would hold the control worker (and SIGTERM)
            self._close_sockets()
            thaw_gc()
            for s, handler in old.items():
                signal.signal(s, handler)
        summary = self.stats.snapshot()
        if not self.quiet:
            print(f"[itbot rt] stopped: {summary['cycles']} cycles, {summary['missed']} missed deadlines, "
                  f"lateness p50 {summary['lateness_p50_us']:.0f} us p99 {summary['lateness_p99_us']:.0f} us "
                  f"max {summary['lateness_max_us']:.0f} us; torque off", file=sys.stderr, flush=True)
        return summary

    def _parent_gone(self) -> None:
        """SIGTERM to ourselves: `parent_pid` died (we were re-parented); the signal handler then
        stops the loop or aborts the start-up."""
        if not self.quiet:
            print(f"[itbot rt] parent process {self.parent_pid} is gone; stopping (torque off)",
                  file=sys.stderr, flush=True)
        os.kill(os.getpid(), signal.SIGTERM)

    def _on_signal(self, signum: int, frame: object) -> None:
        self._stop_requested = True
        if not (self._running or self._closing):
            raise _Shutdown

    def _start_plant(self) -> None:
        with compile_notice(f"{self.plant.kind} plant", self.quiet):
            self.plant.open()
        with compile_notice("task builder", self.quiet):
            self.builder.wait_ready()
        with compile_notice("RT cycle", self.quiet):
            warm_up(self.buffers)
            scratch = self.buffers.sens.copy()
            for _ in range(WARMUP_EXCHANGES):  # first exchanges are slow (connections, caches)
                self.plant.exchange(np.zeros(2), scratch)

    def _close_sockets(self) -> None:
        for part in (self.guard, self.estop_server, self.server, self.publisher):
            if part is not None:
                try:
                    part.stop()
                except RuntimeError as exc:
                    print(f"[itbot rt] warning: {exc}", file=sys.stderr)
        if self._authenticator is not None:
            self._authenticator.stop()
            self._authenticator = None
        if self._context is not None:
            self._context.term()
            self._context = None

    def _banner(self) -> None:
        if self.quiet:
            return
        opts = ", ".join(f"{k}={v}" for k, v in plain_options(self.plant_options).items()) or "defaults"
        curve = f"CURVE, allowed clients in {self.curve.allowed.directory}" if self.curve else "no CURVE"
        lines = [f"plant {self.plant.kind} ({opts})",
                 f"commands {self.server.endpoint}   telemetry {self.publisher.endpoint}   {curve}",
                 f"controller {self.controller.kind} ({self.controller_label}), period "
                 f"{self.params.timing.rt_dt * 1e3:g} ms"]
        for step, r in self.rt_report.items():
            lines.append(f"  {step:<16} {'applied' if r['applied'] else 'not applied':<12} {r['detail']}")
        if self.config.allow_fault_injection:
            lines.append("WARNING: fault injection enabled ([daemon] allow_fault_injection): a test facility")
        lines.append("running; SIGINT/SIGTERM stops (torque off)")
        print("\n".join(f"[itbot rt] {line}" for line in lines), file=sys.stderr, flush=True)

    def _loop(self, duration_s: float | None) -> None:
        b = self.buffers
        D, sens, tau = b.D, b.sens, b.tau
        plant, stats, pacer = self.plant, self.stats, self.pacer
        clock = time.perf_counter_ns
        start = self._start_ns
        event, estop_event = self._ack_event, self._estop_event
        seen = (D[D_ACK_ID], D[D_ESTOP_COUNT])
        prev = 0
        exec_ns = 0
        end_ns = None
        self._running = True
        pacer.start()
        if duration_s is not None:
            end_ns = pacer.start_ns + int(duration_s * 1e9)
        while not self._stop_requested:
            late = pacer.wait()
            t0 = clock()
            plant.exchange(tau, sens)
            t1 = clock()
            b.cycle((t0 - start) * 1e-9, late, t0 - prev if prev else 0, exec_ns, pacer.slot)
            t2 = clock()
            stats.record(late)
            stats.record_phase(0, t1 - t0)
            stats.record_phase(1, t2 - t1)
            promoted = b.promote()
            now_seen = (D[D_ACK_ID], D[D_ESTOP_COUNT])
            if promoted or now_seen != seen:
                seen = now_seen
                event.set()
                estop_event.set()
            if self._injection is not None or self._stall_left:
                self._injected(int(D[D_SEQ]))
            if self._recovery is not None:
                self._follow_recovery(self._recovery)
            if end_ns is not None and t0 >= end_ns:
                break
            t3 = clock()
            stats.record_phase(2, t3 - t2)
            exec_ns = t3 - t0
            prev = t0
