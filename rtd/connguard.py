"""Connection limits for the daemon's bound sockets, and its descriptor budget.

ZeroMQ accepts every TCP connection and buffers whatever a peer sends, with no limit per socket or
per message: `ZMQ_MAXMSGSIZE` bounds one frame, but the frames of a multipart message stay invisible
to the application until its last one has arrived (512 MiB of 1 MiB frames took the daemon to 1.5 GB
before it could refuse the request), and 1,100 idle connections exhausted the daemon's 1,024
descriptors (its allow-list could no longer be read, new clients' e-stops got no reply).

`ConnectionGuard` watches each bound socket through a ZeroMQ socket monitor (every accepted
connection's descriptor and peer) and, every `period_s`:

- cuts a connection whose peer has sent more than `max_pending_bytes` that the application has not
  received (the kernel's count of bytes received on that TCP connection, `TCP_INFO`, against the
  frames the server and the publisher have read from it, by the frame's source descriptor): a
  growing multipart message, or a flood the daemon reads slower than it comes;
- cuts a connection that has sent more bytes in all than its socket allows (`max_received_bytes`:
  the telemetry socket, whose subscribers send a handshake and a few subscriptions, under a
  kilobyte; libzmq files every distinct topic a subscriber sends into its subscription tree, about
  500 bytes each, before the application can look at it: 400k of them took 100-180 MB);
- keeps at most `max_connections` per socket: beyond that it cuts (`cut_order`) the oldest
  connections not in use (none of their frames read yet and under IN_USE_BYTES received: idle or
  half-open ones, once NEW_GRACE_S old), then the connections whose requests the request budget
  refused (`refused`: a flood's connections, which are told BUSY anyway; the newest first), then
  the young idle ones, then, if still too many, the newest ones (the clients that were there first
  keep their connection); ZMQ_HANDSHAKE_IVL (the daemon's `handshake_timeout_s`) drops idle ones
  anyway. So a client that connects during a flood beyond the cap is cut after the flood's
  connections, not before them, while its requests are within the budget (an e-stop always is).

Cutting means `shutdown(2)` on the connection's descriptor, after checking that the descriptor still
belongs to that peer: ZeroMQ's I/O thread then sees the connection end and closes it itself, and
discards the partial message. No ZeroMQ API can close one connection of a bound socket.

`descriptor_budget` runs at start-up: it raises the soft RLIMIT_NOFILE to the hard one where it can
and checks that the connection limits plus a reserve fit in what is left, so the daemon never runs
out of descriptors for its own work (the allow-list, a telemetry rebind) because of its clients.
"""

from __future__ import annotations

import ctypes
import logging
import os
import queue
import resource
import struct
import threading
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import zmq
from zmq.utils.monitor import parse_monitor_message

from wire.worker import WorkerThread

log = logging.getLogger(__name__)

MAX_PENDING_BYTES = 4 << 20  # received from one connection and not yet read by the daemon
RESERVE_FDS = 64  # descriptors the connection limits leave to the daemon's own work
IN_USE_BYTES = 128  # received from a connection: more than a ZeroMQ greeting (64) and a bare handshake
NOFILE_CEILING = 1 << 16  # the soft limit is raised to the hard one, at most this far
MIN_CONNECTIONS = 4  # per socket: a budget below this refuses to start
GUARD_PERIOD_S = 0.01
NEW_GRACE_S = 0.25  # s: a connection this young and not yet heard from is cut after the refused ones
_EVENTS = zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED | zmq.EVENT_MONITOR_STOPPED
_IPPROTO_TCP, _TCP_INFO, _SHUT_RDWR = 6, 11, 2
_TCPI_BYTES_RECEIVED = 128  # offset of tcpi_bytes_received (u64) in struct tcp_info (Linux >= 4.1)
_TCP_INFO_SIZE = 232
_SOCKADDR_SIZE = 128

_libc = ctypes.CDLL(None, use_errno=True)


class DescriptorBudgetError(RuntimeError):
    """The process may open too few descriptors for the configured connection limits."""


def _sockaddr(call: Any, fd: int) -> bytes | None:
    """getpeername / getsockname of a raw descriptor (no new descriptor needed, unlike socket.fromfd)."""
    buf = ctypes.create_string_buffer(_SOCKADDR_SIZE)
    size = ctypes.c_uint32(_SOCKADDR_SIZE)
    if call(fd, buf, ctypes.byref(size)) != 0:
        return None
    return buf.raw[:size.value]


def peer_of(fd: int) -> bytes | None:
    """The raw peer address of a connected socket descriptor, None if it is not one."""
    return _sockaddr(_libc.getpeername, fd)


def bytes_received(fd: int) -> int | None:
    """What the kernel received on TCP connection `fd` so far (None: not TCP, or too old a kernel)."""
    buf = ctypes.create_string_buffer(_TCP_INFO_SIZE)
    size = ctypes.c_uint32(_TCP_INFO_SIZE)
    if _libc.getsockopt(fd, _IPPROTO_TCP, _TCP_INFO, buf, ctypes.byref(size)) != 0:
        return None
    if size.value < _TCPI_BYTES_RECEIVED + 8:
        return None
    return struct.unpack_from("=Q", buf.raw, _TCPI_BYTES_RECEIVED)[0]


@dataclass(eq=False)
class _Connection:
    fd: int
    peer: bytes  # raw sockaddr, to check the descriptor still is this connection before cutting
    since: float
    received: int = 0  # bytes at the last look
    base: int = 0  # bytes up to which the application has read (conservatively: the look before)
    spoke: bool = False  # in use: a frame of it was read, or it sent more than IN_USE_BYTES
    refused: bool = False  # a request of it was refused by the request budget since it connected


@dataclass(eq=False)
class _Watched:
    name: str
    monitor: zmq.Socket
    connections: dict[int, _Connection]
    max_received_bytes: int | None


class ConnectionGuard:
    """Connection cap and byte budgets for bound sockets (see the module docstring).

    `watch(sock, name, max_received_bytes)` from the thread that owns `sock`, right after binding
    it; `delivered(frame)` from the threads that read frames (cheap: one property read and a set
    insert; a frame without its source descriptor, as XPUB subscriptions often are, is skipped);
    `refused(frame)` when the request budget refused the request in `frame` (as cheap);
    `start()` / `stop()` the guard's own thread."""

    def __init__(self, max_connections: int, max_pending_bytes: int = MAX_PENDING_BYTES,
                 period_s: float = GUARD_PERIOD_S) -> None:
        self.max_connections = max_connections
        self.max_pending_bytes = max_pending_bytes
        self.period_s = period_s
        self._new: queue.SimpleQueue[_Watched] = queue.SimpleQueue()
        self._watched: list[_Watched] = []
        self._delivered: set[int] = set()
        self._refused: set[int] = set()
        self._worker = WorkerThread(self._run, "itbot-guard", "connection guard")
        self._lock = threading.Lock()
        self.cuts: Counter[str] = Counter()
        self.accepted = 0
        self.peak = 0

    def watch(self, sock: zmq.Socket, name: str, max_received_bytes: int | None = None) -> None:
        """Follow the connections of `sock` (a bound socket; call from its owner's thread); a
        connection that has sent more than `max_received_bytes` in all is cut."""
        self._new.put(_Watched(name, sock.get_monitor_socket(_EVENTS), {}, max_received_bytes))

    def delivered(self, frame: zmq.Frame) -> None:
        """The application read `frame`: its connection is in use and has delivered its bytes."""
        _note_source(self._delivered, frame)

    def refused(self, frame: zmq.Frame) -> None:
        """The request in `frame` was refused by the request budget: beyond the cap, its connection
        goes before the others in use."""
        _note_source(self._refused, frame)

    def start(self) -> None:
        self._worker.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread; close the monitors it never took over (a guard that never ran because a
        later bind failed: an open monitor would make the context's term() wait forever)."""
        self._worker.stop(timeout)
        while not self._new.empty():
            self._new.get().monitor.close(linger=0)

    def stats(self) -> dict[str, Any]:
        """For status: connections open per socket (and of them, those the request budget refused:
        the first to go beyond the cap), accepted in total, the peak, cuts by reason."""
        with self._lock:
            return {"open": {w.name: len(w.connections) for w in self._watched},
                    "refused": {w.name: sum(c.refused for c in w.connections.values())
                                for w in self._watched},
                    "accepted": self.accepted,
                    "peak": self.peak, "cuts": dict(self.cuts), "max_connections": self.max_connections,
                    "max_pending_bytes": self.max_pending_bytes}

    def _run(self) -> None:
        try:
            while not self._worker.stopping.wait(self.period_s):
                self.check()
        finally:
            for w in self._watched:
                w.monitor.close(linger=0)

    def check(self) -> None:
        """One look at every watched socket (the guard thread calls it every period_s)."""
        while not self._new.empty():
            with self._lock:
                self._watched.append(self._new.get())
        delivered, self._delivered = self._delivered, set()
        refused, self._refused = self._refused, set()
        now = time.monotonic()
        for w in list(self._watched):
            if not self._events(w, now):
                with self._lock:
                    self._watched.remove(w)
                w.monitor.close(linger=0)
                continue
            self._budget(w, delivered, refused)
            self._cap(w)

    def _events(self, w: _Watched, now: float) -> bool:
        """Apply the monitor's events; False once the socket is gone (its monitor stopped)."""
        while True:
            try:
                event = parse_monitor_message(w.monitor.recv_multipart(zmq.NOBLOCK))
            except zmq.Again:
                return True
            fd = int(event["value"])
            if event["event"] == zmq.EVENT_MONITOR_STOPPED:
                return False
            if event["event"] == zmq.EVENT_ACCEPTED:
                peer = peer_of(fd)
                if peer is not None:
                    with self._lock:
                        w.connections[fd] = _Connection(fd, peer, now)
                        self.accepted += 1
                        self.peak = max(self.peak, len(w.connections))
            else:
                with self._lock:
                    w.connections.pop(fd, None)

    def _budget(self, w: _Watched, delivered: set[int], refused: set[int]) -> None:
        for conn in list(w.connections.values()):
            received = bytes_received(conn.fd)
            if conn.fd in delivered:
                conn.spoke = True
                conn.base = conn.received
            if conn.fd in refused:
                conn.refused = True
            if received is None:
                continue
            conn.received = received
            conn.spoke = conn.spoke or received > IN_USE_BYTES
            if w.max_received_bytes is not None and received > w.max_received_bytes:
                self._cut(w, conn, "max_received_bytes")
            elif received - conn.base > self.max_pending_bytes:
                self._cut(w, conn, "pending_bytes")

    def _cap(self, w: _Watched) -> None:
        excess = len(w.connections) - self.max_connections
        if excess <= 0:
            return
        for conn in cut_order(w.connections.values(), time.monotonic())[:excess]:
            self._cut(w, conn, "max_connections")

    def _cut(self, w: _Watched, conn: _Connection, reason: str) -> None:
        with self._lock:
            w.connections.pop(conn.fd, None)
        if peer_of(conn.fd) != conn.peer:
            return  # closed meanwhile (its descriptor may be another connection's now): nothing to cut
        _libc.shutdown(conn.fd, _SHUT_RDWR)
        with self._lock:
            self.cuts[reason] += 1
            n = self.cuts[reason]
        if n == 1 or n % 1000 == 0:
            log.warning("%s: connection cut (%s; %d so far)", w.name, reason, n)


def cut_order(connections: Iterable[_Connection], now: float) -> list[_Connection]:
    """Which connections go first when a socket has too many: idle ones past NEW_GRACE_S (oldest
    first), then those the request budget refused (newest first), then idle ones younger than that
    (a client that has just connected and whose first request has not been read yet), then the
    others (newest first)."""
    conns = sorted(connections, key=lambda c: c.since)
    newest_first = conns[::-1]
    idle = [c for c in conns if not c.spoke and now - c.since >= NEW_GRACE_S]
    young = [c for c in conns if not c.spoke and now - c.since < NEW_GRACE_S]
    refused = [c for c in newest_first if c.spoke and c.refused]
    served = [c for c in newest_first if c.spoke and not c.refused]
    return idle + refused + young + served


def _note_source(fds: set[int], frame: zmq.Frame) -> None:
    """Add the descriptor of the connection `frame` came from to `fds` (ZMQ_SRCFD; libzmq keeps it
    per message, some frames have none)."""
    try:
        fds.add(frame.get(zmq.SRCFD))
    except zmq.ZMQError:
        pass


def descriptor_budget(sockets: int, max_connections: int, reserve: int = RESERVE_FDS) -> dict[str, Any]:
    """Raise the soft RLIMIT_NOFILE to the hard limit (at most NOFILE_CEILING) and check that
    `sockets` x `max_connections` plus `reserve` fit beside the descriptors open now. Returns the
    report for the banner; DescriptorBudgetError names the limit and what to change when even
    MIN_CONNECTIONS per socket would not fit. A smaller budget lowers the cap (reported)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = NOFILE_CEILING if hard == resource.RLIM_INFINITY else min(hard, NOFILE_CEILING)
    raised = False
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft, raised = target, True
        except (ValueError, OSError):
            pass
    in_use = len(os.listdir("/proc/self/fd"))
    free = soft - in_use - reserve
    cap = min(max_connections, free // sockets)
    if cap < MIN_CONNECTIONS:
        raise DescriptorBudgetError(
            f"RLIMIT_NOFILE {soft} (hard {hard}) leaves {max(free, 0)} descriptors for clients after the "
            f"{in_use} in use and a reserve of {reserve}; {sockets} sockets need {MIN_CONNECTIONS} each at "
            "least: raise it (ulimit -n, LimitNOFILE= in a systemd unit)")
    detail = (f"RLIMIT_NOFILE {soft}{' (raised)' if raised else ''}, {in_use} in use, reserve {reserve}: "
              f"{cap} connections per socket")
    if cap < max_connections:
        detail += f" (configured {max_connections}: lowered to fit)"
    return {"limit": soft, "in_use": in_use, "reserve": reserve, "max_connections": cap, "raised": raised,
            "detail": detail}
