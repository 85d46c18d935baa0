"""Live telemetry in Foxglove with no code: a WebSocket server built on the official `foxglove-sdk`
(Foxglove WebSocket protocol, subprotocol `foxglove.websocket.v1`) that republishes the daemon's
telemetry on the recorder's channels, with the same schemas and time stamps (`hmi.schemas`), so a
Plot panel set up on a recording works unchanged on the live stream and back.

The bridge is a telemetry subscriber like any other (`hmi.telemetry.TelemetrySubscriber`): it cannot
delay the RT loop; a slow WebSocket client loses its own backlog inside the SDK (`message_backlog`
messages), not the daemon's samples. It listens on loopback unless told otherwise (docs/HMI.md).
`foxglove-sdk` ships a compiled wheel; it is the `foxglove` extra of the package (in `test` as well).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hmi.schemas import (
    GAPS_TOPIC,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    SCHEMAS,
    STATE_TOPIC,
    STATUS_TOPIC,
    LogClock,
    to_json_bytes,
)
from hmi.telemetry import TelemetrySubscriber
from wire.protocol import ProtocolError

DEFAULT_PORT = 8765  # Foxglove's default for "Foxglove WebSocket" connections
DEFAULT_BACKLOG = 4096  # messages queued per client before the SDK drops for that client (4 s at 1 kHz)


@dataclass
class BridgeStats:
    """What the bridge forwarded; `gaps`/`missing` are what it saw from the daemon (as any subscriber)."""

    samples: int = 0
    status: int = 0
    gaps: int = 0
    missing: int = 0
    bad_messages: int = 0
    seconds: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {"samples": self.samples, "status": self.status, "gaps": self.gaps, "missing": self.missing,
                "bad_messages": self.bad_messages, "seconds": round(self.seconds, 3)}


def _require_sdk() -> Any:
    try:
        import foxglove
    except ImportError as exc:  # the optional extra is missing
        raise RuntimeError("the Foxglove bridge needs the foxglove-sdk package: "
                           "pip install 'itbot-rt[foxglove]' (or pip install foxglove-sdk)") from exc
    return foxglove


class FoxgloveBridge:
    """Telemetry subscriber on `telemetry_endpoint` + Foxglove WebSocket server on `host:port`
    (port 0: any free port, see `port` after `start`)."""

    def __init__(self, telemetry_endpoint: str, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 sockopts: dict[int, Any] | None = None, name: str = "itbot-rt",
                 message_backlog: int = DEFAULT_BACKLOG) -> None:
        self.telemetry_endpoint = telemetry_endpoint
        self.host, self._requested_port, self.name = host, port, name
        self._sockopts, self._backlog = sockopts, message_backlog
        self._server: Any = None
        self._channels: dict[str, Any] = {}
        self._context: Any = None
        self.stats = BridgeStats()

    def start(self) -> None:
        """Start the WebSocket server and declare the channels (raises OSError if the port is taken)."""
        foxglove = _require_sdk()
        context = self._context = foxglove.Context()  # kept: the channels and the server live in it
        for topic, schema in SCHEMAS.items():
            text = json.dumps(schema).encode()
            described = foxglove.Schema(name=topic, encoding=SCHEMA_ENCODING, data=text)
            self._channels[topic] = foxglove.Channel(topic, message_encoding=MESSAGE_ENCODING,
                                                     schema=described, context=context)
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self._requested_port,
                                                 context=context, message_backlog_size=self._backlog)
        except RuntimeError as exc:  # the SDK reports a failed bind as RuntimeError
            raise OSError(f"cannot listen on {self.host}:{self._requested_port}: {exc}") from exc

    @property
    def port(self) -> int:
        return self._server.port if self._server is not None else self._requested_port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _log(self, topic: str, data: Any, stamp: int) -> None:
        channel = self._channels[topic]
        if channel.has_sinks():  # nobody subscribed: skip the JSON encoding too
            channel.log(to_json_bytes(data), log_time=stamp)

    def run(self, stop: threading.Event, duration: float | None = None,
            on_ready: Callable[[str], None] | None = None) -> BridgeStats:
        """Forward telemetry until `stop` is set or `duration` s have passed; then stop the server."""
        if self._server is None:
            self.start()
        clock, s = LogClock(), self.stats
        started = time.monotonic()
        try:
            with TelemetrySubscriber(self.telemetry_endpoint, rcvhwm=100_000, sockopts=self._sockopts) as sub:
                if on_ready is not None:
                    on_ready(self.url)
                while not stop.is_set() and (duration is None or time.monotonic() - started < duration):
                    try:
                        msg = sub.recv(100)
                    except ProtocolError:
                        s.bad_messages += 1
                        continue
                    if msg is None:
                        continue
                    for gap in msg.gaps:
                        s.gaps += 1
                        s.missing += gap.missing
                        self._log(GAPS_TOPIC, gap.to_json(), clock.stamp(gap.t, msg.recv_ns))
                    for sample in msg.samples:
                        self._log(STATE_TOPIC, sample, clock.stamp(sample.get("t"), msg.recv_ns))
                    s.samples += len(msg.samples)
                    if msg.status is not None:
                        self._log(STATUS_TOPIC, msg.status, clock.stamp(msg.status.get("t"), msg.recv_ns))
                        s.status += 1
        finally:
            s.seconds = time.monotonic() - started
            self.close()
        return s

    def close(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None
