"""The one telemetry subscriber: a ZeroMQ SUB client for "itbot/state" and "itbot/status".

It lives here, not in `rt_core.telemetry`, because its users (the HMI, the recorder, tests, third-party
tools) must not pay for numba: it imports pyzmq and `wire.protocol` only. It decodes with the
protocol's strict decoders and tracks the cycle counter with `SeqTracker`, so every lost sample
shows up as a `Gap` instead of going unnoticed (PUB/SUB drops silently at the high-water mark).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import zmq

from wire.protocol import (
    BAD_MESSAGE,
    DEFAULT_TELEMETRY_ENDPOINT,
    TOPIC_STATE,
    TOPIC_STATUS,
    ProtocolError,
    SeqTracker,
    decode_state,
    decode_status,
)

MAX_KEPT_GAPS = 10_000  # gaps kept in `TelemetrySubscriber.gaps`; the tracker counts all of them


@dataclass(frozen=True)
class Gap:
    """A discontinuity in the cycle counter, seen at the sample with `seq`.

    `missing` samples (seq - missing ... seq - 1) were lost just before it; `backwards` means seq did
    not increase (a daemon restart, or a duplicate), `missing` is then 0.
    """

    seq: int
    missing: int
    t: float
    backwards: bool = False
    skipped: int = 0  # scheduled cycles the daemon did not run just before this sample (a stall)

    def to_json(self) -> dict[str, Any]:
        return {"seq": self.seq, "missing": self.missing, "t": self.t, "backwards": self.backwards,
                "first_missing": self.seq - self.missing if self.missing else None, "skipped": self.skipped}


@dataclass
class Message:
    """One received telemetry message: `samples` (itbot/state) or `status` (itbot/status), plus the
    gaps its samples revealed. `recv_ns` is the local wall clock at reception (time.time_ns)."""

    topic: bytes
    recv_ns: int
    samples: list[dict[str, Any]] = field(default_factory=list)
    status: dict[str, Any] | None = None
    gaps: list[Gap] = field(default_factory=list)

    @property
    def data(self) -> Any:
        """The decoded payload: the sample list for itbot/state, the map for itbot/status."""
        return self.status if self.topic == TOPIC_STATUS else self.samples


class TelemetrySubscriber:
    """SUB socket on the daemon's telemetry endpoint; decodes both topics and tracks seq gaps.

    `recv()` returns one `Message` (or None after a timeout: SUB never fails to connect, silence is
    the only sign of a missing publisher); `samples()` yields state samples one by one. Gaps are in
    `gaps` (the most recent MAX_KEPT_GAPS) and counted in `tracker` (`missing`, `gaps`, `backwards`).
    A message that breaks the protocol raises ProtocolError(BAD_MESSAGE); `bad_messages` counts them
    when the caller chooses to keep going.
    """

    def __init__(self, endpoint: str = DEFAULT_TELEMETRY_ENDPOINT,
                 topics: tuple[bytes, ...] = (TOPIC_STATE, TOPIC_STATUS), *,
                 context: zmq.Context | None = None, rcvhwm: int = 1000, rcvbuf: int | None = None,
                 sockopts: dict[int, Any] | None = None) -> None:
        self.endpoint = endpoint
        self._context = context or zmq.Context.instance()
        self.socket = self._context.socket(zmq.SUB)
        for opt, value in (sockopts or {}).items():  # CURVE keys (hmi.client.curve_options)
            self.socket.setsockopt(opt, value)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.RCVHWM, rcvhwm)
        if rcvbuf is not None:
            self.socket.setsockopt(zmq.RCVBUF, rcvbuf)
        for topic in topics:
            self.socket.setsockopt(zmq.SUBSCRIBE, topic)
        self.socket.connect(endpoint)
        self.tracker = SeqTracker()
        self.gaps: deque[Gap] = deque(maxlen=MAX_KEPT_GAPS)
        self.bad_messages = 0
        self.last_sample: dict[str, Any] | None = None
        self.last_status: dict[str, Any] | None = None
        self.last_recv = -float("inf")  # time.monotonic() of the last message

    def recv(self, timeout_ms: int = 100) -> Message | None:
        """The next message, or None when nothing arrives within `timeout_ms`."""
        if not self.socket.poll(timeout_ms):
            return None
        frames = self.socket.recv_multipart()
        self.last_recv = time.monotonic()
        recv_ns = time.time_ns()
        if len(frames) != 2:
            self.bad_messages += 1
            raise ProtocolError(BAD_MESSAGE, f"expected [topic, payload], got {len(frames)} frames")
        topic, payload = frames
        try:
            if topic == TOPIC_STATE:
                msg = Message(topic, recv_ns, samples=decode_state(payload))
            else:
                msg = Message(topic, recv_ns, status=decode_status(payload))
        except ProtocolError:
            self.bad_messages += 1
            raise
        for sample in msg.samples:
            seq = sample["seq"]
            before = self.tracker.backwards
            missing = self.tracker.update(seq, sample.get("slot"))
            skipped = self.tracker.last_skipped
            if missing or skipped or self.tracker.backwards != before:
                gap = Gap(seq, missing, float(sample["t"]), self.tracker.backwards != before, skipped)
                msg.gaps.append(gap)
                self.gaps.append(gap)
        if msg.samples:
            self.last_sample = msg.samples[-1]
        if msg.status is not None:
            self.last_status = msg.status
        return msg

    def samples(self, idle_timeout: float | None = None) -> Iterator[dict[str, Any]]:
        """Every state sample as it arrives (status messages update `last_status`); ends after
        `idle_timeout` seconds without any message (None: never)."""
        while True:
            msg = self.recv(100 if idle_timeout is None else max(1, int(idle_timeout * 1000)))
            if msg is None:
                if idle_timeout is not None:
                    return
                continue
            yield from msg.samples

    def close(self) -> None:
        self.socket.close(linger=0)

    def __enter__(self) -> TelemetrySubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
