"""The daemon's command endpoint: a ZeroMQ REP socket served by one non-RT thread.

The thread decodes and validates each request with `rt_core.protocol`, hands valid ones to a
`CommandHandler` (the daemon implements it) and always answers: protocol violations, handler
refusals and handler bugs all become error replies, and nothing a client sends can stop the thread.
The RT loop never touches this socket; the handler passes commands to it through the daemon's
"latest command" slot.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from dataclasses import replace
from typing import Any, Protocol

import zmq

from rt_core.protocol import (
    BAD_REQUEST,
    DEFAULT_COMMAND_ENDPOINT,
    INTERNAL,
    MAX_REQUEST_BYTES,
    ProtocolError,
    Request,
    decode_request,
    encode_reply_error,
    encode_reply_ok,
    is_local_endpoint,
)

log = logging.getLogger(__name__)

HARD_LIMIT_FACTOR = 16  # frames above this many times the request limit are not even received


class CommandRejected(ProtocolError):
    """Raised by a handler to refuse a command with an error code (BAD_ARGS, INVALID_STATE, ...);
    the handler raises it before changing any state."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(code, message)


class CommandHandler(Protocol):
    """What the daemon implements: execute one validated request and return its plain result
    (see `rt_core.protocol.to_plain`), or raise CommandRejected. Called from the server thread only,
    one request at a time."""

    def handle(self, request: Request) -> Any: ...


class CommandServer:
    """Serves requests on a REP socket until `stop()`; counts requests and error codes."""

    def __init__(self, handler: CommandHandler, endpoint: str = DEFAULT_COMMAND_ENDPOINT, *,
                 context: zmq.Context | None = None, max_request_bytes: int = MAX_REQUEST_BYTES,
                 poll_ms: int = 50, allow_remote: bool = False) -> None:
        if not allow_remote and not is_local_endpoint(endpoint):
            raise ValueError(f"refusing to bind {endpoint}: not loopback and there is no authentication "
                             "yet (pass allow_remote=True to override)")
        self.handler = handler
        self.max_request_bytes = max_request_bytes
        self._requested_endpoint = endpoint
        self._context = context
        self._own_context = context is None
        self._poll_ms = poll_ms
        self._socket: zmq.Socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.endpoint: str | None = None  # the bound endpoint (resolves a "*" port)
        self.requests = 0
        self.errors: Counter[str] = Counter()

    def start(self) -> None:
        """Bind in the caller's thread (so a busy port raises here), then serve in a new thread."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        if self._context is None:
            self._context = zmq.Context()
        sock = self._context.socket(zmq.REP)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, HARD_LIMIT_FACTOR * self.max_request_bytes)
        try:
            sock.bind(self._requested_endpoint)
        except zmq.ZMQError:
            sock.close()
            raise
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._socket = sock
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="itbot-commands", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving, close the socket (and the context if the server created it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RuntimeError("command server thread did not stop")
            self._thread = None
        if self._own_context and self._context is not None:
            self._context.term()
            self._context = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stats(self) -> dict[str, Any]:
        """Request count and error replies by code (for the daemon's status)."""
        return {"requests": self.requests, "errors": sum(self.errors.values()), "by_code": dict(self.errors)}

    def __enter__(self) -> CommandServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def process(self, frames: list[bytes], peer: str | None = None) -> bytes:
        """One request message (its frames) to its reply frame; never raises."""
        self.requests += 1
        req_id = None
        try:
            if len(frames) != 1:
                raise ProtocolError(BAD_REQUEST, f"a request is one frame, got {len(frames)}")
            request = replace(decode_request(frames[0], self.max_request_bytes), peer=peer)
            req_id = request.id
            return encode_reply_ok(req_id, self.handler.handle(request))
        except ProtocolError as exc:  # includes CommandRejected
            self.errors[exc.code] += 1
            return encode_reply_error(exc.id if req_id is None else req_id, exc.code, exc.message)
        except Exception as exc:  # a handler bug or an unencodable result must not kill the server
            log.exception("internal error while handling a request (id %r)", req_id)
            self.errors[INTERNAL] += 1
            return encode_reply_error(req_id, INTERNAL, f"{type(exc).__name__}: {exc}")

    def _serve(self) -> None:
        sock = self._socket
        assert sock is not None
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            while not self._stop.is_set():
                if not poller.poll(self._poll_ms):
                    continue
                frames = sock.recv_multipart(copy=False)
                peer = _peer_address(frames[0])
                reply = self.process([f.bytes for f in frames], peer)
                sock.send(reply)
        except zmq.ZMQError as exc:  # the socket itself is broken (clients cannot cause this)
            if exc.errno != zmq.ETERM:
                log.exception("command socket failed; server stops")
        finally:
            sock.close(linger=0)
            self._socket = None


def _peer_address(frame: zmq.Frame) -> str | None:
    """The peer's address when the transport reports it (tcp), for logs and per-client limits."""
    try:
        return frame.get("Peer-Address")
    except zmq.ZMQError:
        return None

