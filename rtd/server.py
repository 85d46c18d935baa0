"""The daemon's command endpoint: a ZeroMQ ROUTER socket, a receiving thread and two workers.

Why not one REP socket and one thread: REP answers strictly one request after the other, so an
e-stop waited behind whatever came first (a `start` building a long task: 136-644 ms; 500
`get_config` requests: 396 ms). Now:

- the receiving thread (`itbot-commands`) owns the socket and only reads, routes and sends. It reads
  every request as it arrives, looks at its `cmd` without decoding the rest
  (`wire.protocol.peek_request`, microseconds) and answers an **e-stop at once**, ahead of
  anything queued, from any client; `heartbeat` and `lease` (a few microseconds each, and the
  deadman must never wait behind a slow command) are answered by this thread too;
- `status` and `get_config` go to the read worker, every other command (the mailbox commands,
  `start`, `reset`, `inject_fault`) to the control worker, so a slow command never delays a status
  or a heartbeat of another client;
- the replies to one client keep the order of its requests (a client pipelining on a DEALER sees
  them in order), except an e-stop's, which overtakes.

The receiving thread never decodes arguments (a 64 KiB request of numbers takes 34 ms to validate):
the workers do, with `wire.protocol.decode_request`, apply the access rules (per-client rate
limit, control lease: `rtd.security`) and run the `CommandHandler` (the daemon). Every request
gets a reply: protocol violations, refusals and handler bugs all become error replies, and nothing a
client sends can stop a thread. What clients make the daemon do is bounded first: every request but
the e-stop is weighed on arrival, before any decoding, against its client's (the CURVE key, else the
connection) and the shared request budget (`rtd.security.RequestBudget`); one beyond gets
`BUSY`, held `busy_hold_s` before it is sent (a tarpit: a flooding client cannot ask again at once,
and its refusals cost a few per second instead of one per round trip). What waits is bounded: at
most `MAX_QUEUED_JOBS` requests and `MAX_QUEUED_BYTES` of request frames (then `BUSY`),
`MAX_CLIENT_JOBS` per client (then no reply), frames above `HARD_LIMIT_FACTOR` x the request limit
are refused by ZeroMQ itself, and a request of several frames is `BAD_REQUEST`, its frames discarded
as they are read. With CURVE keys the socket admits only allow-listed clients, whose public key
becomes the request's `user`; a key removed from the allow-list later gets REVOKED for everything
but the e-stop.
The RT loop never touches this socket; the handler passes commands to it through the daemon's
"latest command" slot.
"""

from __future__ import annotations

import ctypes
import functools
import heapq
import itertools
import logging
import math
import os
import queue
import socket
import struct
import sys
import threading
import time
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np
import zmq

from model.jit import njit
from rtd.connguard import ConnectionGuard
from rtd.security import (
    BUSY_HOLD_S,
    KEEPALIVE_COMMANDS,
    REFUSED_CONNECTION,
    CurveKeys,
    LeaseManager,
    RateLimiter,
    RequestBudget,
    request_cost,
)
from wire.protocol import (
    BAD_REQUEST,
    BUSY,
    COMMANDS,
    DEFAULT_COMMAND_ENDPOINT,
    ESTOP_DATAGRAM_BYTES,
    INTERNAL,
    MAX_REQUEST_BYTES,
    RATE_LIMITED,
    REVOKED,
    TOO_LARGE,
    ProtocolError,
    Request,
    decode_request,
    encode_reply_error,
    encode_reply_ok,
    estop_endpoint_for,
    is_local_endpoint,
    peek_request,
    udp_address,
)
from wire.worker import WorkerThread

log = logging.getLogger(__name__)

HARD_LIMIT_FACTOR = 4  # frames above this many times the request limit are not even received
RECEIVE_HWM = 64  # requests ZeroMQ buffers per client before it stops reading that client's socket
MAX_QUEUED_JOBS = 8192  # requests received and not yet answered, all clients; beyond: BUSY
MAX_QUEUED_BYTES = 16 << 20  # their frames; beyond: BUSY
MAX_CLIENT_JOBS = 4096  # one client's unanswered requests (a DEALER pipelining); beyond: no reply
READ_BATCH = 64  # requests read per wake-up before the replies are looked at again
MAX_ENVELOPE = 16  # routing frames before the empty delimiter (REQ: one; each proxy hop adds one)
INLINE_MAX_BYTES = 4096  # a heartbeat or lease request larger than this goes to the control worker
MAX_LEASE_CONNECTIONS = 16  # connections remembered as the lease holder's (its client and heartbeat)
URGENT_COMMAND = "estop"
INLINE_COMMANDS = KEEPALIVE_COMMANDS  # cheap: the receiving thread answers them
READ_COMMANDS = frozenset({"status", "get_config"})  # the read worker; everything else: control
_INLINE, _READ, _CONTROL, _ANSWERED = range(4)  # where a request is answered
_REPLIES = "inproc://itbot-command-replies-{}"


def refuse_unprotected_bind(endpoint: str, allow_remote: bool, curve: CurveKeys | None) -> None:
    """ValueError for an endpoint other hosts could reach, unless CURVE guards it or the caller
    explicitly allows remote access: one rule for every socket the daemon binds."""
    if not (allow_remote or curve) and not is_local_endpoint(endpoint):
        raise ValueError(f"refusing to bind {endpoint}: not loopback and no CURVE keys")


class BindError(zmq.ZMQError):
    """A bind that failed, naming the endpoint (ZeroMQ's own message says only "Address already in
    use"), so the daemon's one-line refusal can say which port and how to find its holder."""

    def __init__(self, endpoint: str, cause: zmq.ZMQError) -> None:
        super().__init__(cause.errno, f"cannot bind {endpoint}: {zmq.strerror(cause.errno)}")
        self.endpoint = endpoint


def bind_server_socket(context: zmq.Context, kind: int, endpoint: str, options: dict[int, int],
                       curve: CurveKeys | None) -> tuple[zmq.Socket, str]:
    """A socket of `kind` with `options` (and the CURVE server keys, if any) bound to `endpoint`, and
    the endpoint it got (a "*" port resolved). Shared by the daemon's bound sockets (commands,
    telemetry); a failed bind closes the socket again, so a busy port raises and leaks nothing."""
    sock = context.socket(kind)
    for opt, value in options.items():
        sock.setsockopt(opt, value)
    if curve is not None:
        curve.apply_server(sock)
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        sock.close()
        raise BindError(endpoint, exc) from None
    return sock, sock.getsockopt_string(zmq.LAST_ENDPOINT)


class CommandRejected(ProtocolError):
    """Raised by a handler to refuse a command with an error code (BAD_ARGS, INVALID_STATE, ...);
    the handler raises it before changing any state."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(code, message)


class CommandHandler(Protocol):
    """What the daemon implements: execute one validated request and return its plain result
    (see `wire.protocol.to_plain`), or raise CommandRejected. Called from the server's threads:
    `estop`, `heartbeat` and `lease` from the receiving thread, `status` and `get_config` from the
    read worker, every other command from the control worker (one at a time in each)."""

    def handle(self, request: Request) -> Any: ...


@dataclass(eq=False)
class _Job:
    """One request between its arrival and its reply."""

    envelope: list[bytes]  # the routing frames up to and including the empty delimiter
    body: bytes | None  # the request frame (None once answered)
    peer: str | None
    user: str | None
    received: float  # time.monotonic() when read
    lane: int
    reply: bytes | None = None  # set when the receiving thread answered it already
    serial: int = 0
    held: bool = False  # a budget refusal, sent only `busy_hold_s` after its turn came

    @property
    def client(self) -> bytes:
        return self.envelope[0]


def lane_of(cmd: str | None, size: int) -> int:
    """Where a request of `cmd` (as peeked, None if unreadable) and `size` bytes is answered."""
    if cmd in INLINE_COMMANDS and size <= INLINE_MAX_BYTES:
        return _INLINE
    return _READ if cmd in READ_COMMANDS else _CONTROL


class CommandServer:
    """Serves requests on a ROUTER socket until `stop()`; counts requests and error codes.

    `limiter` (per client identity, never for estop) and `lease` (commands marked needs_lease) are
    checked before the handler runs; `budget` weighs every request on arrival (`busy_hold_s`: how
    long its refusals are held); `curve` makes the socket a CURVE server (the context needs a
    running ZAP authenticator, `rtd.security.start_authenticator`); `guard` watches the socket's
    connections (`rtd.connguard`: connection cap, bytes not yet read per connection)."""

    _instances = itertools.count()

    def __init__(self, handler: CommandHandler, endpoint: str = DEFAULT_COMMAND_ENDPOINT, *,
                 context: zmq.Context | None = None, max_request_bytes: int = MAX_REQUEST_BYTES,
                 poll_ms: int = 50, allow_remote: bool = False, curve: CurveKeys | None = None,
                 lease: LeaseManager | None = None, limiter: RateLimiter | None = None,
                 socket_options: dict[int, int] | None = None, guard: ConnectionGuard | None = None,
                 budget: RequestBudget | None = None, busy_hold_s: float = BUSY_HOLD_S) -> None:
        refuse_unprotected_bind(endpoint, allow_remote, curve)
        self.handler = handler
        self.curve = curve
        self.lease = lease
        self.limiter = limiter
        self.budget = budget
        self.busy_hold_s = busy_hold_s
        self.max_request_bytes = max_request_bytes
        self.guard = guard
        self._requested_endpoint = endpoint
        self._socket_options = dict(socket_options or {})
        self._context = context
        self._own_context = context is None
        self._poll_ms = poll_ms
        self._socket: zmq.Socket | None = None
        self._replies: zmq.Socket | None = None
        self._replies_endpoint = _REPLIES.format(next(self._instances))
        self._worker = WorkerThread(self._serve, "itbot-commands", "command server")
        self._lanes = {lane: (queue.SimpleQueue(),
                              WorkerThread(lambda lane=lane: self._work(lane), f"itbot-cmd-{kind}",
                                           f"command {kind} worker"))
                       for lane, kind in ((_READ, "read"), (_CONTROL, "control"))}
        self._clients: dict[bytes, deque[_Job]] = {}  # unanswered requests per client, in order
        self._at_worker: dict[int, _Job] = {}  # by serial: the requests the workers are answering
        self._held: list[tuple[float, int, bytes]] = []  # heap of (due, serial, client): held refusals
        self._lease_connections: OrderedDict[bytes, tuple[str, str | None]] = OrderedDict()  # -> token, user
        self._serials = itertools.count(1)
        self._queued_jobs = 0
        self._queued_bytes = 0
        self._access = threading.RLock()  # lease and rate limiter: several threads admit requests
        self._count = threading.Lock()
        self.endpoint: str | None = None  # the bound endpoint (resolves a "*" port)
        self.requests = 0
        self.errors: Counter[str] = Counter()
        self.urgent = 0  # e-stops answered ahead of the queue
        self.dropped = 0  # requests beyond MAX_CLIENT_JOBS of one client (no reply) or with no envelope
        self.max_queued = 0

    def start(self) -> None:
        """Bind in the caller's thread (so a busy port raises here), then serve in new threads."""
        self._worker.start(self._bind)
        for _, worker in self._lanes.values():
            worker.start()

    def _bind(self) -> None:
        if self._context is None:
            self._context = zmq.Context()
        options = {zmq.LINGER: 0, zmq.MAXMSGSIZE: HARD_LIMIT_FACTOR * self.max_request_bytes,
                   zmq.RCVHWM: RECEIVE_HWM, **self._socket_options}
        self._socket, self.endpoint = bind_server_socket(self._context, zmq.ROUTER, self._requested_endpoint,
                                                         options, self.curve)
        if self.guard is not None:
            self.guard.watch(self._socket, "commands")
        self._replies = self._context.socket(zmq.PULL)
        self._replies.setsockopt(zmq.LINGER, 0)
        self._replies.bind(self._replies_endpoint)

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving, close the sockets (and the context if the server created it)."""
        workers = [worker for _, worker in self._lanes.values()] + [self._worker]
        for worker in workers:  # all at once: each notices within its own poll interval
            worker.stopping.set()
        for worker in workers:
            worker.stop(timeout)
        if self._own_context and self._context is not None:
            self._context.term()
            self._context = None

    @property
    def running(self) -> bool:
        return self._worker.running

    def stats(self) -> dict[str, Any]:
        """Request count, error replies by code, e-stops answered first, the queue's high mark, the
        request budget (admitted, refused by reason) and the refusals held right now."""
        with self._count:
            return {"requests": self.requests, "errors": sum(self.errors.values()),
                    "by_code": dict(self.errors), "urgent": self.urgent, "dropped": self.dropped,
                    "max_queued": self.max_queued, "held": len(self._held),
                    "budget": self.budget.stats() if self.budget is not None else None}

    def __enter__(self) -> CommandServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------- answering one request

    def process(self, frames: list[bytes], peer: str | None = None, user: str | None = None,
                received: float | None = None, connection: bytes | None = None) -> bytes:
        """One request message (its frames; `connection`: its routing identity) to its reply frame;
        never raises."""
        with self._count:
            self.requests += 1
        req_id = None
        try:
            try:
                if len(frames) != 1:
                    raise ProtocolError(BAD_REQUEST, f"a request is one frame, got {len(frames)}")
                request = replace(decode_request(frames[0], self.max_request_bytes), peer=peer, user=user,
                                  received=received)
            except ProtocolError:
                self._throttle(user or f"?@{peer}")  # garbage counts against its sender too
                raise
            req_id = request.id
            with self._access:
                self._admit(request)
                self._note_lease_holder(connection, request)
                if request.cmd in INLINE_COMMANDS:  # the lease is touched by these threads only
                    return encode_reply_ok(req_id, self.handler.handle(request))
            return encode_reply_ok(req_id, self.handler.handle(request))
        except ProtocolError as exc:  # includes CommandRejected
            self._count_error(exc.code)
            return encode_reply_error(exc.id if req_id is None else req_id, exc.code, exc.message)
        except Exception as exc:  # a handler bug or an unencodable result must not kill the server
            log.exception("internal error while handling a request (id %r)", req_id)
            self._count_error(INTERNAL)
            return encode_reply_error(req_id, INTERNAL, f"{type(exc).__name__}: {exc}")

    def _count_error(self, code: str) -> None:
        with self._count:
            self.errors[code] += 1

    def _throttle(self, identity: str) -> None:
        if self.limiter is not None:
            with self._access:
                allowed = self.limiter.allow(identity)
            if not allowed:
                raise ProtocolError(RATE_LIMITED, f"more than {self.limiter.rate:g} requests/s (burst "
                                    f"{self.limiter.burst:g}) from {identity[:64]}; slow down (estop is "
                                    "never limited)")

    def _admit(self, request: Request) -> None:
        """An e-stop never waits for anything; other requests need a key still in the allow-list
        (CURVE: it is checked at the handshake, this catches a key revoked since), then the rate
        limit, then the lease gate (a lease held by a revoked key ends first). A request carrying the
        valid lease token renews the lease."""
        if self.curve is not None and self.lease is not None:
            self.lease.drop_unless(self.curve.allowed.permits)
        if request.cmd != URGENT_COMMAND:
            if self.curve is not None and not self.curve.allowed.permits(request.user):
                raise ProtocolError(REVOKED, f"key {str(request.user)[:12]}... is no longer in the "
                                    f"allow-list {self.curve.allowed.directory}; only estop is accepted")
            self._throttle(request.user or f"{request.client}@{request.peer}")
        if self.lease is not None:
            if COMMANDS[request.cmd].needs_lease:
                self.lease.check(request.lease, request.user)
            self.lease.touch(request.lease, request.user)

    def _note_lease_holder(self, connection: bytes | None, request: Request) -> None:
        """Remember the connections whose requests carry the valid lease token: their keepalives
        pass even an empty shared budget (`RequestBudget.admit`, protected). Called with `_access`."""
        if connection is None or self.lease is None or request.lease is None:
            return
        if self.lease.is_holder(request.lease, request.user):
            self._lease_connections[connection] = (request.lease, request.user)
            self._lease_connections.move_to_end(connection)
            while len(self._lease_connections) > MAX_LEASE_CONNECTIONS:
                self._lease_connections.popitem(last=False)
        else:
            self._lease_connections.pop(connection, None)

    def _protected(self, connection: bytes, cmd: str | None) -> bool:
        """A keepalive from a connection of the present lease holder."""
        if cmd not in KEEPALIVE_COMMANDS or connection not in self._lease_connections:
            return False
        with self._access:
            held = self._lease_connections.get(connection)
            return held is not None and self.lease.is_holder(*held)

    # ---------------------------------------------------------------- the workers

    def _work(self, lane: int) -> None:
        """Answer the requests of one lane, in arrival order; hand each reply to the receiving thread."""
        jobs, worker = self._lanes[lane]
        push = self._context.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.setsockopt(zmq.SNDTIMEO, 50)
        push.connect(self._replies_endpoint)
        try:
            while not worker.stopping.is_set():
                try:
                    job = jobs.get(timeout=0.05)
                except queue.Empty:
                    continue
                reply = self.process([job.body], job.peer, job.user, job.received, job.client)
                while True:  # a PUSH blocks without its peer: once the receiving thread has stopped,
                    try:  # the reply has nobody to go to (this wait held SIGTERM 2 s under a flood)
                        push.send_multipart([job.serial.to_bytes(8, "little"), reply])
                        break
                    except zmq.Again:
                        if worker.stopping.is_set():
                            break
        finally:
            push.close(linger=0)

    # ---------------------------------------------------------------- the receiving thread

    def _serve(self) -> None:
        sock, replies = self._socket, self._replies
        assert sock is not None and replies is not None
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        poller.register(replies, zmq.POLLIN)
        try:
            while not self._worker.stopping.is_set():
                wait = self._poll_ms
                if self._held:
                    wait = max(0, min(wait, math.ceil((self._held[0][0] - time.monotonic()) * 1e3)))
                ready = dict(poller.poll(wait))
                self._release_held(sock)
                if replies in ready:
                    self._send_replies(sock, replies)
                if sock in ready:
                    self._read_requests(sock)
        except zmq.ZMQError as exc:  # the socket itself is broken (clients cannot cause this)
            if exc.errno != zmq.ETERM:
                log.exception("command socket failed; server stops")
        finally:
            sock.close(linger=0)
            replies.close(linger=0)
            self._socket = self._replies = None

    def _read_requests(self, sock: zmq.Socket) -> None:
        """Read what has arrived (up to READ_BATCH requests): answer e-stops now, queue the rest."""
        for _ in range(READ_BATCH):
            try:
                frame = sock.recv(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            received = time.monotonic()
            envelope, body, extra = [frame.bytes], None, 0
            while frame.more:  # the routing frames up to the empty delimiter, then the request frame
                frame = sock.recv(copy=False)
                if self.guard is not None:
                    self.guard.delivered(frame)
                if body is not None or len(envelope) > MAX_ENVELOPE:
                    extra += 1  # more frames: counted and discarded as they are read
                elif envelope[-1] == b"" and len(envelope) > 1:
                    body = frame
                else:
                    envelope.append(frame.bytes)
            if body is None or len(envelope) > MAX_ENVELOPE:
                with self._count:
                    self.dropped += 1  # no delimiter: not a REQ/DEALER request (REP drops these too)
                continue
            self._arrived(sock, envelope, body, extra, received)

    def _arrived(self, sock: zmq.Socket, envelope: list[bytes], body: zmq.Frame, extra: int,
                 received: float) -> None:
        user = _frame_property(body, "User-Id") if self.curve is not None else None
        size = len(body)
        readable = size <= self.max_request_bytes and not extra
        cmd, req_id = peek_request(body.buffer) if readable else (None, None)
        if cmd == URGENT_COMMAND:  # ahead of everything queued, this client's requests included
            with self._count:
                self.urgent += 1
            peer = _frame_property(body, "Peer-Address")
            sock.send_multipart([*envelope, self.process([body.bytes], peer, user, received)])
            return
        fifo = self._clients.setdefault(envelope[0], deque())
        if len(fifo) >= MAX_CLIENT_JOBS:
            with self._count:
                self.dropped += 1
            return
        job = _Job(envelope, None, None, user, received, _ANSWERED, serial=next(self._serials))
        # the budget follows the CURVE key when there is one: a client that reconnects, or opens more
        # connections, keeps spending the same budget; without keys, each connection has its own
        refused = None if self.budget is None else self.budget.admit(user or envelope[0], cmd,
                                                                      self._protected(envelope[0], cmd))
        if refused is not None:  # the cheapest path: a flood's requests mostly take it
            rate = self.budget.connection_rate if refused == REFUSED_CONNECTION else self.budget.rate
            job.reply = self._refusal(BUSY, _busy_message(refused, rate, cmd), req_id)
            job.held = self.busy_hold_s > 0
            if self.guard is not None:
                self.guard.refused(body)  # beyond the connection cap, such connections are cut first
        elif extra:
            job.reply = self._refusal(BAD_REQUEST, f"a request is one frame, got {extra + 1}", req_id)
        elif not readable:
            job.reply = self._refusal(TOO_LARGE, f"request of {size} bytes exceeds {self.max_request_bytes}",
                                      req_id)
        elif self._queued_jobs >= MAX_QUEUED_JOBS or self._queued_bytes + size > MAX_QUEUED_BYTES:
            job.reply = self._refusal(BUSY, f"{self._queued_jobs} requests ({self._queued_bytes} bytes) are "
                                      "waiting already; retry (estop is always answered at once)", req_id)
        else:
            job.body, job.lane = body.bytes, lane_of(cmd, size)
            job.peer = _frame_property(body, "Peer-Address")
            self._queued_bytes += size
        fifo.append(job)
        self._queued_jobs += 1
        self.max_queued = max(self.max_queued, self._queued_jobs)
        if len(fifo) == 1:
            self._dispatch(sock, fifo)

    def _refusal(self, code: str, message: str, req_id: int | None) -> bytes:
        with self._count:
            self.requests += 1
            self.errors[code] += 1
        return encode_reply_error(req_id, code, message)

    def _dispatch(self, sock: zmq.Socket, fifo: deque[_Job]) -> None:
        """Start the client's oldest request; those answered here are sent at once and the next one
        starts, until one goes to a worker (its reply comes back through `_send_replies`)."""
        while fifo:
            job = fifo[0]
            if job.lane in (_READ, _CONTROL):
                self._at_worker[job.serial] = job
                self._lanes[job.lane][0].put(job)
                return
            if job.held:  # the client's later requests wait behind it, as they would behind a slow one
                job.held = False
                heapq.heappush(self._held, (time.monotonic() + self.busy_hold_s, job.serial, job.client))
                return
            if job.reply is None:
                job.reply = self.process([job.body], job.peer, job.user, job.received, job.client)
            self._finish(sock, fifo)

    def _finish(self, sock: zmq.Socket, fifo: deque[_Job]) -> None:
        job = fifo.popleft()
        self._queued_jobs -= 1
        self._queued_bytes -= len(job.body or b"")
        sock.send_multipart([*job.envelope, job.reply])
        if not fifo:
            del self._clients[job.client]

    def _send_replies(self, sock: zmq.Socket, replies: zmq.Socket) -> None:
        """Replies from the workers: each answers the oldest request of its client."""
        while True:
            try:
                serial, reply = replies.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            job = self._at_worker.pop(int.from_bytes(serial, "little"))
            job.reply = reply
            fifo = self._clients[job.client]
            self._finish(sock, fifo)
            self._dispatch(sock, fifo)

    def _release_held(self, sock: zmq.Socket) -> None:
        """Send the held refusals that are due; each was its client's oldest request. The refusals
        queued right behind it go with it: a client that pipelines is slowed by the first, and
        holding each in turn would only lengthen its backlog, not spare any work."""
        now = time.monotonic()
        while self._held and self._held[0][0] <= now:
            _, _, client = heapq.heappop(self._held)
            fifo = self._clients[client]
            for later in itertools.islice(fifo, 1, None):
                if not later.held:
                    break
                later.held = False
            self._finish(sock, fifo)
            self._dispatch(sock, fifo)


@functools.lru_cache(maxsize=64)  # a flood repeats a few; formatting each refusal anew cost the thread
def _busy_message(refused: str, rate: float, cmd: str | None) -> str:
    return (f"request budget spent ({refused}: {rate:g} units/s, this {cmd or 'request'} costs "
            f"{request_cost(cmd):g}); retry in a moment (estop is never refused)")


def _frame_property(frame: zmq.Frame, name: str) -> str | None:
    """A message property when the transport reports it: Peer-Address (tcp), User-Id (the CURVE key
    the ZAP handler authenticated), for the lease and per-client limits."""
    try:
        return frame.get(name) or None
    except zmq.ZMQError:
        return None


# ---------------------------------------------------------------- the e-stop datagram endpoint

ESTOP_FIRST_ENTRY = np.frombuffer(b"\xa3cmd\xa5estop", np.uint8)  # after a fixmap header: cmd = "estop"
_LIBC = ctypes.CDLL(None, use_errno=True)
_POLL = _LIBC.poll
_POLL.argtypes, _POLL.restype = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int], ctypes.c_int
_RECV = _LIBC.recv
_RECV.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
_RECV.restype = ctypes.c_ssize_t
_CLOCK_GETTIME = _LIBC.clock_gettime
_CLOCK_GETTIME.argtypes, _CLOCK_GETTIME.restype = [ctypes.c_int, ctypes.c_void_p], ctypes.c_int
_CLOCK_MONOTONIC = time.CLOCK_MONOTONIC if hasattr(time, "CLOCK_MONOTONIC") else 1
_MSG_PEEK, _MSG_DONTWAIT = socket.MSG_PEEK, socket.MSG_DONTWAIT
ESTOP_DISCARD_MAX = 1024  # datagrams one call may discard before it returns (to see a stop request, a flood)


@njit
def estop_arrival_k(poll: Any, recv: Any, clock_gettime: Any, fd: int, pollfd: np.ndarray, peeked: np.ndarray,
                    first_entry: np.ndarray, state: np.ndarray, where: np.ndarray, noted: np.ndarray,
                    bucket: np.ndarray, timeout_ms: int) -> int:
    """Wait up to `timeout_ms` for a datagram on `fd` and sort what is waiting, without Python's
    interpreter lock (libc's poll and recv, called from compiled code). A datagram beginning with a
    msgpack map whose first entry is `cmd = "estop"`: when `where[3]`, set the RT cycle's e-stop flag
    `state[where[0]]` at once, after noting the e-stops taken so far `state[where[1]]`, the cycle
    counter `state[where[2]]` and the time (CLOCK_MONOTONIC, s) in `noted`; return 1 (0 without a
    flag to set). Any other datagram takes a token of the error-reply bucket (`bucket`: tokens, last
    refill s, rate /s, discarded count, burst) and returns 0 for the Python side to answer; with no token
    left it is read and discarded here (counted), at the cost of one recv, and the next one looked
    at. The datagram returned on stays queued (MSG_PEEK). -1: nothing (any more) waiting."""
    pollfd[0] = fd | (1 << 32)  # struct pollfd {int fd; short events = POLLIN; short revents = 0}
    if poll(pollfd.ctypes, 1, timeout_ms) <= 0:
        return -1
    for _ in range(ESTOP_DISCARD_MAX):  # bounded, so the thread sees a stop request
        n = recv(fd, peeked.ctypes, peeked.size, _MSG_PEEK | _MSG_DONTWAIT)
        if n < 0:
            return -1  # drained (EAGAIN), or an error the Python side's read will report
        clock_gettime(_CLOCK_MONOTONIC, pollfd.ctypes)  # struct timespec {sec; nsec} over pollfd[0:2]
        now = pollfd[0] + pollfd[1] * 1e-9
        estop = n >= first_entry.size + 1 and 0x81 <= peeked[0] <= 0x8F
        for i in range(first_entry.size):
            if estop and peeked[1 + i] != first_entry[i]:
                estop = False
        if estop:
            if where[3] == 0:
                return 0
            noted[0] = state[where[1]]
            noted[1] = state[where[2]]
            state[where[0]] = 1.0
            noted[2] = now
            return 1
        bucket[0] = min(bucket[4], bucket[0] + (now - bucket[1]) * bucket[2])
        bucket[1] = now
        if bucket[0] >= 1.0:
            bucket[0] -= 1.0
            return 0
        recv(fd, peeked.ctypes, peeked.size, _MSG_DONTWAIT)  # beyond the reply rate: discarded
        bucket[3] += 1.0
    return -1


@dataclass(frozen=True)
class EstopFlag:
    """Where the RT cycle reads its e-stop request, for the datagram thread to set it itself: the
    daemon's state vector and the indices of the flag, the count of e-stops taken and the cycle
    counter (rt_core.cycle's D_ESTOP_REQ, D_ESTOP_COUNT, D_SEQ)."""

    state: np.ndarray
    request: int
    taken: int
    cycle: int

SO_TIMESTAMPNS = 35  # Linux (asm-generic/socket.h): the kernel's receive time of each datagram
SO_ATTACH_FILTER, SO_DETACH_FILTER = 26, 27  # Linux (asm-generic/socket.h): a socket's classic BPF filter
ESTOP_FLOOD_HOLD_S = 1.0  # s: how long a flood's refusals are dropped in the kernel before looking again
ESTOP_ERROR_RATE = 50.0  # error replies per second at most; beyond, refused unanswered
ESTOP_ERROR_BURST = 5.0  # error replies back to back at most: an e-stop behind them waits for each
ESTOP_RECEIVE_BUFFER = 256 << 10  # bytes the kernel queues for the socket; beyond, datagrams are dropped


class _SockFilter(ctypes.Structure):
    """struct sock_filter: one classic BPF instruction (linux/filter.h)."""

    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8),
                ("k", ctypes.c_uint32)]


class _SockFprog(ctypes.Structure):
    """struct sock_fprog: a program's length and its instructions (linux/filter.h)."""

    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(_SockFilter))]


def estop_only_filter(first_entry: bytes = ESTOP_FIRST_ENTRY.tobytes()) -> ctypes.Array:
    """A classic BPF program (Linux `socket(7)` SO_ATTACH_FILTER, `filter.txt`) that keeps a UDP
    datagram only when it begins as `estop_arrival_k` recognises an e-stop: a msgpack fixmap header
    (0x81-0x8F), then `first_entry`. On a UDP socket the program sees the datagram from its UDP header,
    so the payload starts at byte 8; a datagram too short for a load is dropped by the kernel."""
    udp_header = 8
    drop = "drop"
    program: list[tuple[int, Any, Any, int]] = [
        (0x30, 0, 0, udp_header),  # ld  [8]  (BPF_LD | BPF_B | BPF_ABS)
        (0x35, 0, drop, 0x81),     # jge #0x81, next, drop
        (0x25, drop, 0, 0x8F),     # jgt #0x8f, drop, next
    ]
    for i, byte in enumerate(first_entry):
        program += [(0x30, 0, 0, udp_header + 1 + i), (0x15, 0, drop, byte)]  # ld [8 + 1 + i]; jeq #byte
    program += [(0x06, 0, 0, 0xFFFFFFFF), (0x06, 0, 0, 0)]  # ret #everything (keep); ret #0 (drop)
    end = len(program) - 1
    instructions = (_SockFilter * len(program))()
    for i, (code, jt, jf, k) in enumerate(program):
        to_drop = end - i - 1  # jumps count the instructions they skip
        instructions[i] = _SockFilter(code, to_drop if jt == drop else jt, to_drop if jf == drop else jf, k)
    return instructions


def estop_datagram_endpoint(setting: str, command_endpoint: str) -> str | None:
    """Where the e-stop datagram server binds for `[daemon] estop_endpoint` = `setting` beside the
    bound `command_endpoint`: "off" none; "auto" udp:// on the command endpoint's host and port
    number (`wire.protocol.estop_endpoint_for`, what clients derive), on 127.0.0.1 when the
    command endpoint is not loopback (the datagram has no CURVE: only this machine's clients get it
    unless it is configured explicitly), none for ipc://; else `setting` itself."""
    if setting == "off":
        return None
    if setting != "auto":
        return setting
    beside = estop_endpoint_for(command_endpoint)
    if beside is None and command_endpoint.startswith("tcp://"):
        return f"udp://127.0.0.1:{command_endpoint.rpartition(':')[2]}"
    return beside


class EstopDatagramServer:
    """The e-stop's own path: one UDP socket and one thread that do nothing else.

    Why: on the command socket an e-stop is answered ahead of anything queued, but it still reaches
    the receiving thread only after ZeroMQ's I/O thread and fair queue have passed it along with
    every other connection's frames, and that thread shares its time with the flood it reads (500
    connections: e-stop round trip p99 26 ms, docs/RELIABILITY.md section 7). Here no connection
    exists that a client could hold open or churn, the socket costs one descriptor, and the thread
    sleeps in the kernel until a datagram comes.

    A datagram is the command socket's request frame, msgpack `{"cmd": "estop", ...}` of at most
    ESTOP_DATAGRAM_BYTES; the reply (one datagram, to the sender) is the command socket's reply to
    it. The thread waits in compiled code without Python's interpreter lock (`estop_arrival_k`): a
    datagram beginning with `cmd = "estop"` has the cycle's e-stop flag set there and then (with the
    daemon's `flag`), so the flag takes the thread's wake-up, not however long other threads hold
    the lock (under load, threads the scheduler has preempted); anything else is passed on to be
    answered while the error-reply rate allows (ESTOP_ERROR_RATE) and read and discarded there
    beyond it, so a flood costs one recv per datagram and no Python. Python then reads the datagram:
    anything but an e-stop gets one BAD_REQUEST line and changes nothing; an e-stop whose rest is
    invalid (a bad reason) still stops, and its reply says what was wrong. E-stops are latched and
    answered one after the other. The kernel stamps each datagram's arrival (SO_TIMESTAMPNS):
    `received`, and so the reply's `latency_ms`, count from it."""

    def __init__(self, handler: CommandHandler, endpoint: str, *, poll_s: float = 0.05,
                 priority: int | None = None, flag: EstopFlag | None = None) -> None:
        self.handler = handler
        self.flag = flag  # set by the thread itself, before Python sees the datagram (None: by the handler)
        self._pollfd = np.zeros(2, np.int64)
        self._peeked = np.zeros(ESTOP_DATAGRAM_BYTES + 1, np.uint8)
        self._noted = np.zeros(3)
        self._state = flag.state if flag else np.zeros(1)
        self._where = np.array([flag.request, flag.taken, flag.cycle, 1] if flag else [0, 0, 0, 0], np.int64)
        self._bucket = np.array([ESTOP_ERROR_BURST, time.monotonic(), ESTOP_ERROR_RATE, 0.0,
                                 ESTOP_ERROR_BURST])
        self.priority = priority  # SCHED_FIFO priority of its thread (the daemon's --priority - 1)
        self.priority_applied: str | None = None
        self._address = udp_address(endpoint)
        self._poll_s = poll_s
        self._socket: socket.socket | None = None
        self._worker = WorkerThread(self._serve, "itbot-estop", "e-stop datagram server")
        self._count = threading.Lock()
        self.endpoint: str | None = None
        self.datagrams = 0
        self.estops = 0
        self.refused: Counter[str] = Counter()
        self.kernel_timestamps = False
        self._estop_only = estop_only_filter() if sys.platform.startswith("linux") else None
        self._filtered_until: float | None = None  # time.monotonic() at which the flood filter comes off
        self._discards_seen = 0.0
        self.floods = 0  # times the flood filter went on

    def start(self) -> None:
        """Bind in the caller's thread (a busy port raises BindError here), then serve in a new one."""
        self._worker.start(self._bind)

    def _bind(self) -> None:
        host, port = self._address
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, ESTOP_RECEIVE_BUFFER)
            if sys.platform.startswith("linux"):
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.kernel_timestamps = True
            sock.bind((host, port))
        except OSError as exc:
            sock.close()
            err = zmq.ZMQError(exc.errno or 0, exc.strerror or str(exc))
            raise BindError(f"udp://{host}:{port}", err) from None
        sock.setblocking(False)
        self._socket = sock
        self._wait_arrival(0)  # compiled (or loaded from the cache) here, not at the first e-stop
        bound_host, bound_port = sock.getsockname()[:2]
        self.endpoint = f"udp://{'[' + bound_host + ']' if ':' in bound_host else bound_host}:{bound_port}"

    def stop(self, timeout: float = 2.0) -> None:
        self._worker.stop(timeout)

    @property
    def running(self) -> bool:
        return self._worker.running

    def stats(self) -> dict[str, Any]:
        """Datagrams read, e-stops among them, refusals answered by code, refusals discarded
        unanswered (beyond the error-reply rate), whether the kernel stamps arrivals, the thread's
        scheduling."""
        unanswered = int(self._bucket[3])
        with self._count:
            return {"endpoint": self.endpoint, "datagrams": self.datagrams + unanswered,
                    "estops": self.estops, "refused": dict(self.refused), "unanswered": unanswered,
                    "kernel_timestamps": self.kernel_timestamps, "priority": self.priority_applied,
                    "floods": self.floods, "flood_filter_on": self._filtered_until is not None}

    def _serve(self) -> None:
        sock = self._socket
        assert sock is not None
        self._go_realtime()
        timeout_ms = round(self._poll_s * 1e3)
        try:
            while not self._worker.stopping.is_set():
                arrived = self._wait_arrival(timeout_ms)
                self._watch_flood(sock)
                if arrived < 0:
                    continue
                preflagged = (float(self._noted[0]), int(self._noted[1]), float(self._noted[2])) \
                    if arrived == 1 else None
                try:
                    datagram = self._receive(sock)
                except BlockingIOError:
                    continue
                if datagram is not None:
                    self._answer(sock, datagram, preflagged)
        finally:
            sock.close()
            self._socket = None

    def _watch_flood(self, sock: socket.socket) -> None:
        """A datagram discarded unanswered means refusals came faster than the error-reply rate: a
        flood. For ESTOP_FLOOD_HOLD_S the kernel then drops whatever is not an e-stop before it is
        queued (`estop_only_filter`), so the flood costs this thread nothing and the rest of the
        daemon (the RT loop's interpreter lock among it) no core; then the filter comes off and the
        rate decides again. E-stops pass throughout, so none waits behind the flood's datagrams."""
        if self._estop_only is None:
            return
        now = time.monotonic()
        if self._filtered_until is not None:
            if now >= self._filtered_until:
                sock.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
                self._filtered_until = None
                self._discards_seen = float(self._bucket[3])
                self._bucket[0:2] = 1.0, now  # one refusal, not a burst saved up while filtered
            return
        if self._bucket[3] > self._discards_seen:
            program = _SockFprog(len(self._estop_only), self._estop_only)
            sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(program))
            self._filtered_until = now + ESTOP_FLOOD_HOLD_S
            with self._count:
                self.floods += 1

    def _wait_arrival(self, timeout_ms: int) -> int:
        """`estop_arrival_k` on this socket: 1 an e-stop is waiting and the flag is set, 0 a datagram
        for `_answer` is waiting, -1 none is."""
        return estop_arrival_k(_POLL, _RECV, _CLOCK_GETTIME, self._socket.fileno(), self._pollfd,
                               self._peeked, ESTOP_FIRST_ENTRY, self._state, self._where, self._noted,
                               self._bucket, timeout_ms)

    def _receive(self, sock: socket.socket) -> tuple[bytes, Any, float, bool] | None:
        """One datagram: (bytes, sender, arrival as time.monotonic, truncated); None for a read that
        failed (an ICMP error of an earlier reply, say); BlockingIOError when none is waiting."""
        try:
            data, ancillary, msg_flags, sender = sock.recvmsg(ESTOP_DATAGRAM_BYTES + 1, 64)
        except BlockingIOError:
            raise
        except OSError:
            return None
        read = time.monotonic()
        arrival = read
        for level, kind, value in ancillary:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= 16:
                sec, nsec = struct.unpack("qq", value[:16])
                arrival = read - max(0.0, time.time() - (sec + nsec * 1e-9))
        truncated = bool(msg_flags & socket.MSG_TRUNC) or len(data) > ESTOP_DATAGRAM_BYTES
        return data, sender, arrival, truncated

    def _go_realtime(self) -> None:
        """SCHED_FIFO for this thread when a priority is given: it sleeps in the kernel but for the
        microseconds an e-stop takes, and must then not wait for the machine's other work."""
        if self.priority is None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
            self.priority_applied = f"SCHED_FIFO {self.priority}"
        except (OSError, AttributeError) as exc:
            self.priority_applied = f"refused: {exc}"

    def _answer(self, sock: socket.socket, datagram: tuple[bytes, Any, float, bool],
                preflagged: tuple[float, int, float] | None = None) -> None:
        """Refuse what is not an e-stop; latch an e-stop (flagged already when `preflagged`) and
        answer it. A datagram whose `cmd` is estop stops the robot even when the rest of it is
        invalid: that is reported, the stop stands."""
        data, sender, arrival, truncated = datagram
        with self._count:
            self.datagrams += 1
        cmd, req_id = peek_request(data)
        if cmd != URGENT_COMMAND:
            self._refuse(sock, sender, req_id, ProtocolError(
                BAD_REQUEST, f"this endpoint takes only estop, got {str(cmd)[:32]!r}; send other "
                "commands to the command endpoint"))
            return
        peer, problem = _peer_text(sender), None
        try:
            if truncated:
                raise ProtocolError(TOO_LARGE, f"an e-stop datagram is at most {ESTOP_DATAGRAM_BYTES} bytes")
            request = replace(decode_request(data, ESTOP_DATAGRAM_BYTES), peer=peer, received=arrival)
        except ProtocolError as exc:
            problem = exc
            request = Request(URGENT_COMMAND, {}, req_id, peer=peer, received=arrival)
        with self._count:
            self.estops += 1
        try:
            result = self.handler.handle(replace(request, preflagged=preflagged))
        except ProtocolError as exc:  # the RT loop did not take it (TIMEOUT)
            problem, result = exc, None
        except Exception as exc:
            log.exception("internal error while latching an e-stop datagram")
            problem, result = ProtocolError(INTERNAL, f"{type(exc).__name__}: {exc}"), None
        if problem is None:
            self._send(sock, sender, encode_reply_ok(request.id, result))
            return
        with self._count:
            self.refused[problem.code] += 1
        latched = f"; the e-stop was latched anyway (mode {result.get('mode')})" if result else ""
        self._send(sock, sender, encode_reply_error(request.id, problem.code, problem.message + latched))

    def _refuse(self, sock: socket.socket, sender: Any, req_id: int | None, exc: ProtocolError) -> None:
        """Answer a datagram that is not an e-stop (within the error-reply rate: the compiled wait
        discards those beyond it unread)."""
        with self._count:
            self.refused[exc.code] += 1
        self._send(sock, sender, encode_reply_error(req_id, exc.code, exc.message))

    @staticmethod
    def _send(sock: socket.socket, sender: Any, reply: bytes) -> None:
        try:
            sock.sendto(reply, sender)
        except OSError:  # the sender is gone or its buffer is full: a datagram may be lost
            pass


def _peer_text(sender: Any) -> str:
    return f"{sender[0]}:{sender[1]}" if isinstance(sender, tuple) and len(sender) >= 2 else str(sender)
