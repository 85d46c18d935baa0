"""The daemon's telemetry publisher: a thread that ships the RT cycle's sample ring
(`rt_core.telemetry`) and the status snapshot over ZeroMQ XPUB, with bounded subscriptions, without
ever making the RT cycle wait."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import zmq

from rt_core.telemetry import RingReader, rows_to_samples
from rtd.connguard import ConnectionGuard
from rtd.security import CurveKeys
from rtd.server import bind_server_socket, refuse_unprotected_bind
from wire.protocol import DEFAULT_TELEMETRY_ENDPOINT, TOPIC_STATE, TOPIC_STATUS, to_plain
from wire.worker import WorkerThread

log = logging.getLogger(__name__)

MAX_SUBSCRIPTION_BYTES = 1024  # ZMQ_MAXMSGSIZE of what subscribers send (the CURVE handshake's INITIATE
# command included, about 300 bytes): anything larger drops the connection
SUBSCRIPTION_HWM = 16  # (un)subscriptions ZeroMQ buffers per subscriber before it stops reading it
SUBSCRIPTIONS_PER_POLL = 16  # read per poll: each read lets libzmq take in up to SUBSCRIPTION_HWM more
MAX_SUBSCRIBER_BYTES = 64 << 10  # what one subscriber may send in all (a handshake and a few topics:
# under 1 KiB); beyond, the connection guard cuts it
TOPICS = (TOPIC_STATE, TOPIC_STATUS)


class TelemetryPublisher:
    """Publishes the ring on "itbot/state" (batches, every cycle) and a status map on "itbot/status".

    Sends never block. By default the XPUB behaves like plain PUB: a subscriber that does not keep
    up loses its own overflow (visible to it as seq gaps, `SeqTracker`), and every other subscriber,
    a lossless recorder included, still gets every batch.

    What subscribers send is bounded (a 16 MiB subscription once took the daemon from 0.4 to 1.2 GB
    and silenced telemetry for 1.7 s): a message above MAX_SUBSCRIPTION_BYTES drops that connection
    before ZeroMQ allocates it; subscriptions are manual (XPUB_MANUAL), and only topics that are
    prefixes of the daemon's own are registered (any other matches nothing we send, so ignoring it
    changes nothing for the subscriber but keeps the topic tree at a few entries per subscriber);
    at most SUBSCRIPTIONS_PER_POLL are read per poll (each read lets libzmq file up to
    SUBSCRIPTION_HWM more into its subscription tree, which it does for every distinct topic, manual
    mode or not, before the application sees it), so a flood waits in its own TCP connection until
    the connection guard cuts it, once it has sent more than MAX_SUBSCRIBER_BYTES.

    With `count_drops` the socket uses XPUB_NODROP: a batch that does not fit the high-water mark of
    any one subscriber is sent to none and counted in `dropped_samples`, so one stalled subscriber
    causes gaps for all until it catches up or disconnects (exact drop accounting at the publisher,
    bought with that coupling).

    In the RT process this thread holds the GIL for about 100 us per 20-sample batch (read,
    convert, pack) and releases it while sending and sleeping.
    """

    def __init__(self, ring: np.ndarray, ring_seq: np.ndarray,
                 status_snapshot: Callable[[], dict[str, Any]] | None = None,
                 endpoint: str = DEFAULT_TELEMETRY_ENDPOINT, *, context: zmq.Context | None = None,
                 interval: float = 0.005, status_interval: float = 0.1, max_batch: int = 20,
                 sndhwm: int = 100, sndbuf: int = 256 * 1024, count_drops: bool = False,
                 allow_remote: bool = False, curve: CurveKeys | None = None,
                 clock: Callable[[], float] = time.monotonic, socket_options: dict[int, int] | None = None,
                 guard: ConnectionGuard | None = None) -> None:
        refuse_unprotected_bind(endpoint, allow_remote, curve)
        self.curve = curve
        self.count_drops = count_drops
        self.reader = RingReader(ring, ring_seq)
        self.status_snapshot = status_snapshot
        self.guard = guard  # watches the socket's connections (rtd.connguard)
        self.interval = interval
        self.status_interval = status_interval
        self.max_batch = max_batch
        self.clock = clock
        self._requested_endpoint = endpoint
        self._sockopts = {zmq.SNDHWM: sndhwm, zmq.SNDBUF: sndbuf, zmq.LINGER: 0, zmq.XPUB_MANUAL: 1,
                          zmq.XPUB_NODROP: int(count_drops), zmq.MAXMSGSIZE: MAX_SUBSCRIPTION_BYTES,
                          zmq.RCVHWM: SUBSCRIPTION_HWM, **(socket_options or {})}
        self._context = context
        self._own_context = context is None
        self._socket: zmq.Socket | None = None
        self._worker = WorkerThread(self._run, "itbot-telemetry", "telemetry")
        self._next_status = -math.inf
        self.endpoint: str | None = None
        self.samples_sent = 0
        self.batches_sent = 0
        self.dropped_samples = 0  # not sent: a subscriber's high-water mark reached (count_drops only)
        self.status_sent = 0
        self.status_dropped = 0
        self.status_errors = 0  # status_snapshot raised or returned something not plain
        self.subscribe_events = 0
        self.subscriptions_ignored = 0  # topics that match nothing published, and upstream messages
        self.polls = 0
        self.rebinds = 0  # the socket was rebound to force new CURVE handshakes (a key was revoked)
        self._revocations_seen = curve.allowed.revocations if curve is not None else 0

    @property
    def overrun_samples(self) -> int:
        """Rows overwritten in the ring before the publisher read them."""
        return self.reader.lost

    def stats(self) -> dict[str, int]:
        """Counters for itbot/status and tests."""
        return {"samples_sent": self.samples_sent, "batches_sent": self.batches_sent,
                "dropped_samples": self.dropped_samples, "overrun_samples": self.overrun_samples,
                "status_sent": self.status_sent, "status_dropped": self.status_dropped,
                "status_errors": self.status_errors, "subscribe_events": self.subscribe_events,
                "subscriptions_ignored": self.subscriptions_ignored, "polls": self.polls,
                "rebinds": self.rebinds, "drops_counted": self.count_drops}

    def open(self) -> None:
        """Create and bind the socket (in the caller's thread, so a busy port raises here)."""
        if self._socket is not None:
            return
        if self._context is None:
            self._context = zmq.Context()
        self._socket, self.endpoint = bind_server_socket(self._context, zmq.XPUB, self._requested_endpoint,
                                                         self._sockopts, self.curve)
        if self.guard is not None:
            self.guard.watch(self._socket, "telemetry", MAX_SUBSCRIBER_BYTES)

    def start(self) -> None:
        """Open, then poll every `interval` seconds in a thread until `stop()`."""
        self._worker.start(self.open)

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread, close the socket (and the context if the publisher created it)."""
        self._worker.stop(timeout)
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None
        if self._own_context and self._context is not None:
            self._context.term()
            self._context = None

    def __enter__(self) -> TelemetryPublisher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def poll_once(self, now: float | None = None) -> int:
        """Publish every new ring row (in batches of at most `max_batch`) and the status if due;
        returns the number of samples sent. Only one thread may poll (the publisher's own, once
        started)."""
        if self.curve is not None and self._socket is not None:
            self._reauthenticate_after_revocation()
        sock = self._socket
        if sock is None:
            raise RuntimeError("publisher not open")
        self.polls += 1
        self._drain_subscriptions(sock)
        sent = 0
        for _ in range(len(self.reader.ring_seq) // self.max_batch + 2):  # bounded catch-up
            rows, lost = self.reader.read(self.max_batch)
            if len(rows) == 0:
                if lost == 0:
                    break
                continue
            payload = msgpack.packb(rows_to_samples(rows), use_bin_type=True)
            try:
                sock.send_multipart([TOPIC_STATE, payload], flags=zmq.NOBLOCK)
            except zmq.Again:
                self.dropped_samples += len(rows)
                continue
            sent += len(rows)
            self.batches_sent += 1
        self.samples_sent += sent
        now = self.clock() if now is None else now
        if now >= self._next_status:  # keep the rate without bursts after a stall
            due = self._next_status + self.status_interval
            self._next_status = due if due > now else now + self.status_interval
            self._publish_status(sock, now)
        return sent

    def _reauthenticate_after_revocation(self) -> None:
        """When a key has left the allow-list, close and rebind the socket at the same endpoint: every
        subscriber reconnects through a new CURVE handshake and the revoked one is refused. The
        others lose what is sent meanwhile (about one reconnect interval, 0.1 s: seq gaps). A failed
        bind raises and is retried at the next poll."""
        allowed = self.curve.allowed
        allowed.refresh()
        revocations = allowed.revocations
        if revocations == self._revocations_seen:
            return
        self._socket.close(linger=0)
        self._socket, _ = bind_server_socket(self._context, zmq.XPUB, self.endpoint, self._sockopts,
                                             self.curve)
        if self.guard is not None:
            self.guard.watch(self._socket, "telemetry", MAX_SUBSCRIBER_BYTES)
        self._revocations_seen = revocations
        self.rebinds += 1
        log.warning("telemetry socket rebound after a key revocation (rebind %d)", self.rebinds)

    def _drain_subscriptions(self, sock: zmq.Socket) -> None:
        """XPUB_MANUAL delivers (un)subscriptions as messages: register those that can match one of
        our topics (right after reading each: XPUB applies it to the subscriber it came from), count
        the rest, at most SUBSCRIPTIONS_PER_POLL per poll."""
        for _ in range(SUBSCRIPTIONS_PER_POLL):
            try:
                frame = sock.recv(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            if self.guard is not None:
                self.guard.delivered(frame)
            msg = frame.bytes
            topic = msg[1:]
            ours = any(t.startswith(topic) for t in TOPICS)
            if msg[:1] not in (b"\x00", b"\x01") or frame.more or not ours:
                self.subscriptions_ignored += 1
            elif msg[:1] == b"\x01":
                sock.setsockopt(zmq.SUBSCRIBE, topic)
                self.subscribe_events += 1
            else:
                sock.setsockopt(zmq.UNSUBSCRIBE, topic)

    def _publish_status(self, sock: zmq.Socket, now: float) -> None:
        try:
            status = to_plain(self.status_snapshot() if self.status_snapshot is not None else {})
            if not isinstance(status, dict):
                raise TypeError(f"status_snapshot returned {type(status).__name__}, not a map")
        except Exception:
            if self.status_errors == 0:
                log.exception("status_snapshot failed (logged once, counted in status_errors)")
            self.status_errors += 1
            return
        status.setdefault("t", now)
        status["telemetry"] = self.stats()
        try:
            sock.send_multipart([TOPIC_STATUS, msgpack.packb(status, use_bin_type=True)], flags=zmq.NOBLOCK)
            self.status_sent += 1
        except zmq.Again:
            self.status_dropped += 1

    def _run(self) -> None:
        errors = 0
        while not self._worker.stopping.wait(self.interval):
            try:
                self.poll_once()
            except zmq.ContextTerminated:
                return
            except Exception:  # keep publishing whatever goes wrong in one poll
                if errors == 0:
                    log.exception("telemetry poll failed (logged once)")
                errors += 1

