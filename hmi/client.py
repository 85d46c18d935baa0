"""Typed client for the RT daemon's command endpoint (docs/PROTOCOL.md), plus telemetry and heartbeat.

One method per command; every error reply becomes a `DaemonError` carrying the daemon's code and
message, and a daemon that does not answer within the timeout becomes `NoDaemonError` (code
NO_REPLY) instead of a hang. A REQ socket that timed out is stuck in its send/receive lock-step, so
the client closes it and opens a fresh one before the next request: it never wedges.

Control lease (docs/PROTOCOL.md section 8): `acquire_lease()` stores the token, every later request
carries it, `heartbeat_thread()` renews it, `release_lease()` (and `close()`) gives it back. While
another client holds the lease, commands that move or configure the robot raise DaemonError with
code NOT_CONTROLLER; `estop()` always works. CURVE: pass `server_key` (the daemon's public key file)
and `client_key` (this client's secret key file, in the daemon's allow-list).

Sockets are not thread-safe: use one `Client` per thread (`Heartbeat` opens its own). Imports only
pyzmq, `wire.protocol` and `wire.worker` (standard library), never numba.

    from hmi.client import Client

    with Client.connect("tcp://127.0.0.1:5555", timeout=2.0) as c:
        c.enable()
        c.start("simple", move_time=3.0, dwell=1.0)
        for sample in c.subscribe().samples(idle_timeout=1.0):
            print(sample["seq"], sample["q"])
"""

from __future__ import annotations

import itertools
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import zmq
import zmq.auth

from hmi.telemetry import TelemetrySubscriber
from wire.protocol import (
    BAD_MESSAGE,
    DEFAULT_COMMAND_ENDPOINT,
    DEFAULT_TELEMETRY_ENDPOINT,
    ESTOP_DATAGRAM_BYTES,
    NOT_CONTROLLER,
    PROTOCOL_VERSION,
    TOPIC_STATE,
    TOPIC_STATUS,
    ProtocolError,
    decode_reply,
    encode_request,
    estop_endpoint_for,
    udp_address,
)
from wire.worker import WorkerThread

NO_REPLY = "NO_REPLY"  # client side: no reply within the timeout (no daemon, or it is stuck)
DEFAULT_TIMEOUT = 2.0  # s; a loopback round trip takes about 0.1 ms, the daemon bounds its own waits
PLANNING_TIMEOUT = 15.0
"""s: the least a motion command (`start`, `home`, `move`, `jog`) waits: the daemon plans and validates
the whole trajectory before it answers (0.1 s for `simple`, seconds for a 15-minute task on a loaded
machine), and a reply given up on would leave the robot moving with the client saying it failed."""
ESTOP_RESEND_S = 0.02  # s: an e-stop datagram not answered by then is sent again (a datagram may be lost)
ESTOP_DATAGRAM_WAIT_S = 0.5
"""s: the longest `estop()` waits for the datagram's reply before it sends the e-stop on the command
socket as well (the daemon's own wait for the latch is `ack_timeout_s`, 0.1 s by default)."""


def curve_options(server_key: str | os.PathLike, client_key: str | os.PathLike) -> dict[int, bytes]:
    """Socket options for a CURVE client: the daemon's public key file and our secret key file
    (both zmq.auth certificates, as written by `itbot keys generate`); ValueError if unusable."""
    try:
        server_public, _ = zmq.auth.load_certificate(server_key)
        public, secret = zmq.auth.load_certificate(client_key)
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read a CURVE key file: {exc}") from None
    if not secret:
        raise ValueError(f"{client_key}: holds no secret key; pass the client's .key_secret file")
    return {zmq.CURVE_SERVERKEY: server_public, zmq.CURVE_PUBLICKEY: public, zmq.CURVE_SECRETKEY: secret}


def is_ready(status: dict[str, Any]) -> bool:
    """True when a status says the RT loop runs and its estimator has settled (a daemon without these
    keys counts as ready): what a client waits for after the daemon starts."""
    return bool(status.get("running", True)) and bool(status.get("estimator_ready", True))


class DaemonError(Exception):
    """The daemon answered with an error (`code` from the protocol's error codes), or, client side,
    did not answer (NO_REPLY) or broke the protocol (BAD_MESSAGE)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class NoDaemonError(DaemonError):
    """No reply within the timeout: the daemon is not running, listens elsewhere, is stuck, or (CURVE)
    does not admit this client's key; CURVE refusals are silent by design."""

    def __init__(self, endpoint: str, timeout: float, cmd: str) -> None:
        super().__init__(NO_REPLY, f"no reply to '{cmd}' from {endpoint} within {timeout:g} s; is the RT "
                                   "daemon running there? (start it with: itbot rt --plant virtual; a daemon "
                                   "with CURVE answers only allowed keys: --server-key, --client-key)")
        self.endpoint = endpoint


class Client:
    """Request/reply client; `timeout` (s) bounds every request. `sockopts` (e.g. `curve_options`)
    go on every socket it opens, telemetry included; `server_key` + `client_key` build them."""

    def __init__(self, endpoint: str = DEFAULT_COMMAND_ENDPOINT, timeout: float = DEFAULT_TIMEOUT, *,
                 telemetry_endpoint: str = DEFAULT_TELEMETRY_ENDPOINT, name: str | None = None,
                 context: zmq.Context | None = None, server_key: str | os.PathLike | None = None,
                 client_key: str | os.PathLike | None = None, sockopts: dict[int, Any] | None = None,
                 estop_endpoint: str | None = "auto") -> None:
        if not timeout > 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout!r}")
        if (server_key is None) != (client_key is None):
            raise ValueError("CURVE needs both server_key and client_key")
        self.sockopts = dict(sockopts or {})
        if server_key is not None:
            self.sockopts.update(curve_options(server_key, client_key))
        self.lease: str | None = None  # the control lease token, sent with every request while held
        self.endpoint = endpoint
        self.telemetry_endpoint = telemetry_endpoint
        # the e-stop datagram endpoint ("auto": beside a loopback command endpoint; None: none)
        self.estop_endpoint = estop_endpoint_for(endpoint) if estop_endpoint == "auto" else estop_endpoint
        if self.estop_endpoint is not None:
            udp_address(self.estop_endpoint)  # ValueError now rather than at the e-stop
        self.timeout = timeout
        self.name = name or f"hmi-{os.getpid()}"
        self._context = context or zmq.Context.instance()
        self._socket: zmq.Socket | None = None
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._estop_client: Client | None = None  # its own socket and lock: see estop()
        self._estop_socket: socket.socket | None = None
        self._estop_lock = threading.Lock()

    @classmethod
    def connect(cls, endpoint: str = DEFAULT_COMMAND_ENDPOINT, timeout: float = DEFAULT_TIMEOUT,
                **kwargs: Any) -> Client:
        """A client whose daemon has answered a heartbeat with our protocol version; raises
        NoDaemonError or DaemonError(BAD_MESSAGE) otherwise."""
        client = cls(endpoint, timeout, **kwargs)
        try:
            beat = client.heartbeat()
            if not isinstance(beat, dict) or beat.get("protocol") != PROTOCOL_VERSION:
                raise DaemonError(BAD_MESSAGE, f"{endpoint} speaks protocol {beat!r}, this client "
                                               f"{PROTOCOL_VERSION}")
        except BaseException:
            client.close()
            raise
        return client

    # --- transport -----------------------------------------------------------------------------
    def _open(self) -> zmq.Socket:
        if self._socket is None:
            sock = self._context.socket(zmq.REQ)
            for opt, value in self.sockopts.items():
                sock.setsockopt(opt, value)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.SNDTIMEO, int(self.timeout * 1000))
            try:
                sock.connect(self.endpoint)
            except zmq.ZMQError as exc:
                sock.close(linger=0)
                raise ValueError(f"command endpoint {self.endpoint!r}: {exc}") from None
            self._socket = sock
        return self._socket

    def _discard_socket(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    def call(self, cmd: str, args: Mapping[str, Any] | None = None, timeout: float | None = None) -> Any:
        """Send one request and return its result; raises DaemonError / NoDaemonError."""
        timeout = self.timeout if timeout is None else timeout
        with self._lock:
            req_id = next(self._ids)
            frame = encode_request(cmd, args, id=req_id, client=self.name, lease=self.lease)
            sock = self._open()
            try:
                sock.send(frame)
                raw = sock.recv() if sock.poll(int(timeout * 1000)) else None
            except zmq.Again:
                raw = None
            except BaseException:  # Ctrl-C in the middle: this REQ socket is out of step now
                self._discard_socket()
                raise
            if raw is None:
                self._discard_socket()  # REQ would refuse the next send: start afresh
                raise NoDaemonError(self.endpoint, timeout, cmd)
            try:
                reply = decode_reply(raw)
            except ProtocolError as exc:
                self._discard_socket()
                raise DaemonError(exc.code, exc.message) from None
            if reply.id != req_id:
                self._discard_socket()
                raise DaemonError(BAD_MESSAGE, f"reply id {reply.id!r} does not match request id {req_id}")
        if not reply.ok:
            raise DaemonError(reply.code or BAD_MESSAGE, reply.message or "")
        return reply.result

    def close(self) -> None:
        """Release a held lease (best effort, briefly), then close the socket."""
        if self.lease is not None:
            try:
                self.release_lease(timeout=min(self.timeout, 0.5))
            except DaemonError:
                self.lease = None  # the daemon is gone: its lease times out on its own
        with self._lock:
            self._discard_socket()
        with self._estop_lock:
            if self._estop_client is not None:
                self._estop_client.close()
            if self._estop_socket is not None:
                self._estop_socket.close()
                self._estop_socket = None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- commands (docs/PROTOCOL.md section 3) ------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Mode, faults, controller, task and loop statistics."""
        return self.call("status")

    def get_config(self) -> dict[str, Any]:
        """Robot parameters, controller configuration, task catalog, endpoints, limits."""
        return self.call("get_config")

    def heartbeat(self, deadman: str | None = None) -> dict[str, Any]:
        """Liveness check (protocol version, daemon time). deadman="arm" arms the daemon's deadman:
        from then on every heartbeat must come within its timeout or the daemon faults
        (HEARTBEAT_LOST); "disarm" disarms it."""
        return self.call("heartbeat", None if deadman is None else {"deadman": deadman})

    def acquire_lease(self) -> dict[str, Any]:
        """Become the controlling client (or renew): DaemonError NOT_CONTROLLER while another
        holds the lease. Keep it alive with `heartbeat_thread()` (or any request within
        `timeout_s`)."""
        result = self.call("lease", {"action": "acquire"})
        self.lease = result["token"]
        return result

    def release_lease(self, timeout: float | None = None) -> dict[str, Any]:
        """Give the lease back (no-op result when none is held)."""
        if self.lease is None:
            return {"released": False}
        try:
            return self.call("lease", {"action": "release"}, timeout=timeout)
        finally:
            self.lease = None

    def enable(self, recovery: bool = False) -> dict[str, Any]:
        """Torque on holding the arm, then the brakes open (the reply comes once they are open).
        recovery=True enables an arm outside its soft limits in recovery mode: only motion back
        towards the range is allowed (then `home()` or `move()`)."""
        return self.call("enable", {"recovery": True} if recovery else None)

    def disable(self) -> dict[str, Any]:
        return self.call("disable")

    def start(self, task: str, therapy: Mapping[str, Any] | None = None, **params: Any) -> dict[str, Any]:
        """Start `task` with its parameters, in the `therapy` mode ({mode, bound, damping, force}; None:
        the mode in force); the daemon validates both before anything moves."""
        args: dict[str, Any] = {"task": task}
        if params:
            args["params"] = params
        if therapy:
            args["therapy"] = dict(therapy)
        return self._plan("start", args)

    def _plan(self, cmd: str, args: Mapping[str, Any] | None) -> Any:
        """A motion command: planned in the daemon before it answers, so it waits PLANNING_TIMEOUT."""
        return self.call(cmd, args, timeout=max(self.timeout, PLANNING_TIMEOUT))

    def stop(self) -> dict[str, Any]:
        return self.call("stop")

    def estop(self, reason: str | None = None) -> dict[str, Any]:
        """Emergency stop; accepted in every mode, from anyone. Sent first as a datagram to the
        daemon's e-stop endpoint (`estop_endpoint`: a thread that does nothing else, unaffected by
        other clients' connections and requests; docs/PROTOCOL.md "The e-stop datagram"), again every
        ESTOP_RESEND_S until answered; when nothing listens there, or no reply came within
        ESTOP_DATAGRAM_WAIT_S, on the command socket, on a socket of its own (so it never waits for
        another request of this client still in flight), where the daemon answers it ahead of
        everything else."""
        args = None if reason is None else {"reason": reason}
        t0 = time.monotonic()
        with self._estop_lock:
            if self.estop_endpoint is not None:
                result = self._estop_datagram(args, min(self.timeout, ESTOP_DATAGRAM_WAIT_S))
                if result is not None:
                    return result
            if self._estop_client is None:
                self._estop_client = Client(self.endpoint, self.timeout, name=self.name, estop_endpoint=None,
                                            context=self._context, sockopts=self.sockopts)
        left = max(self.timeout - (time.monotonic() - t0), min(self.timeout, 0.1))
        return self._estop_client.call("estop", args, timeout=left)

    def _estop_datagram(self, args: Mapping[str, Any] | None, wait_s: float) -> dict[str, Any] | None:
        """The e-stop's result from the datagram endpoint (DaemonError for an error reply), or None
        when nothing listens there (the kernel's "port unreachable") or no reply came in `wait_s`.
        Called with `_estop_lock`."""
        req_id = next(self._ids)
        frame = encode_request("estop", args, id=req_id, client=self.name)
        if len(frame) > ESTOP_DATAGRAM_BYTES:
            raise ValueError(f"e-stop request of {len(frame)} bytes exceeds {ESTOP_DATAGRAM_BYTES}: "
                             "shorten the reason")
        if self._estop_socket is None:
            host, port = udp_address(self.estop_endpoint)
            sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect((host, port))  # connected: replies from elsewhere are dropped, ICMP errors seen
            self._estop_socket = sock
        sock = self._estop_socket
        deadline = time.monotonic() + wait_s
        try:
            while (left := deadline - time.monotonic()) > 0:
                sock.send(frame)
                resend = time.monotonic() + min(left, ESTOP_RESEND_S)
                while (wait := resend - time.monotonic()) > 0:
                    sock.settimeout(wait)
                    try:
                        raw = sock.recv(65536)
                    except TimeoutError:
                        break
                    try:
                        reply = decode_reply(raw)
                    except ProtocolError:
                        continue  # not a reply to us: keep waiting for ours
                    if reply.id != req_id:
                        continue  # the answer to an earlier e-stop's resend
                    if not reply.ok:
                        raise DaemonError(reply.code or BAD_MESSAGE, reply.message or "")
                    return reply.result
        except ConnectionRefusedError:  # no e-stop endpoint there (ipc daemon, estop_endpoint off)
            pass
        return None

    def reset(self, pose: str | None = None) -> dict[str, Any]:
        """Clear a fault or e-stop. pose="rest" (simulated plants only) also puts the arm back at its
        rest pose, in IDLE too."""
        return self.call("reset", {"pose": pose} if pose else None)

    def home(self, speed: float | None = None) -> dict[str, Any]:
        """Move to the rest (home) pose: minimum jerk in joint space, peak joint speed `speed` rad/s."""
        return self._plan("home", None if speed is None else {"speed": speed})

    def move(self, q: tuple[float, float] | None = None, xy: tuple[float, float] | None = None,
             speed: float | None = None) -> dict[str, Any]:
        """Move to joint angles `q` (rad; joint-space minimum jerk, peak joint speed `speed` rad/s) or
        to the handle position `xy` (m; a straight line, peak handle speed `speed` m/s)."""
        args: dict[str, Any] = {"q": list(q)} if q is not None else {"xy": list(xy)} if xy is not None else {}
        if speed is not None:
            args["speed"] = speed
        return self._plan("move", args)

    def jog(self, axis: str, delta: float, speed: float | None = None) -> dict[str, Any]:
        """A small relative move: `axis` q1 or q2 by `delta` rad, or x or y by `delta` m."""
        args: dict[str, Any] = {"axis": axis, "delta": delta}
        if speed is not None:
            args["speed"] = speed
        return self._plan("jog", args)

    def free_drive(self, on: bool) -> dict[str, Any]:
        """Free-drive (therapist) mode on (from ENABLED: gravity- and friction-compensated, movable by
        hand) or off (hold where the arm is)."""
        return self.call("free_drive", {"action": "on" if on else "off"})

    def therapy(self, mode: str, bound: float | None = None, damping: float | None = None,
                force: float | None = None) -> dict[str, Any]:
        """Therapy mode passive, assist (error bound, m), resistive (also viscosity N s/m and force N)
        or free (free-drive); switches bumplessly, also while a task runs (free: from ENABLED only)."""
        args = {k: v for k, v in (("mode", mode), ("bound", bound), ("damping", damping), ("force", force))
                if v is not None}
        return self.call("therapy", args)

    def set_gains(self, kp: tuple[float, float] | None = None,
                  kd: tuple[float, float] | None = None) -> dict[str, Any]:
        """FBC gains per joint (kp in 1/s^2, kd in 1/s); at least one of them."""
        args = {k: list(v) for k, v in (("kp", kp), ("kd", kd)) if v is not None}
        return self.call("set_gains", args)

    def set_controller(self, kind: str, preset: str | None = None,
                       covariances: str | None = None) -> dict[str, Any]:
        """Controller kind "fbc" or "fbc_dfk", optionally with the gains/covariances of a preset."""
        args = {k: v for k, v in (("kind", kind), ("preset", preset), ("covariances", covariances))
                if v is not None}
        return self.call("set_controller", args)

    # --- helpers --------------------------------------------------------------------------------
    def wait_ready(self, timeout: float = 30.0, poll: float = 0.05) -> dict[str, Any]:
        """Poll `status` until the RT loop runs and its estimator has settled (commands such as
        enable are refused before that); returns that status. NoDaemonError after `timeout`."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.status()
            if is_ready(st):
                return st
            if time.monotonic() > deadline:
                raise NoDaemonError(self.endpoint, timeout, "status (waiting for the RT loop to be ready)")
            time.sleep(poll)

    def wait_mode(self, modes: tuple[str, ...], timeout: float, poll: float = 0.05) -> dict[str, Any]:
        """Poll `status` until its mode is one of `modes`; returns that status, or the last one
        seen after `timeout` (the caller checks its mode)."""
        deadline = time.monotonic() + timeout
        while (st := self.status()).get("mode") not in modes and time.monotonic() < deadline:
            time.sleep(poll)
        return st

    def subscribe(self, topics: tuple[bytes, ...] = (TOPIC_STATE, TOPIC_STATUS),
                  **kwargs: Any) -> TelemetrySubscriber:
        """A telemetry subscriber on this daemon's telemetry endpoint."""
        kwargs.setdefault("sockopts", self.sockopts)
        return TelemetrySubscriber(self.telemetry_endpoint, topics, context=self._context, **kwargs)

    def heartbeat_thread(self, period: float = 0.5, **kwargs: Any) -> Heartbeat:
        """A started `Heartbeat` towards this daemon (stop it, or use it as a context manager); it
        renews this client's lease, whenever one is held."""
        beat = Heartbeat(self.endpoint, period, timeout=self.timeout, context=self._context,
                         lease=lambda: self.lease, sockopts=self.sockopts, **kwargs)
        beat.start()
        return beat


class Heartbeat:
    """Background thread sending `heartbeat` every `period` seconds on its own socket.

    With `deadman` it arms the daemon's deadman on every beat and disarms it on a clean `stop()`:
    if this process dies or hangs, the daemon faults (HEARTBEAT_LOST, torque off) once no beat came
    within its `heartbeat_timeout`; keep `period` well below that (a third). `lease` returns the
    token to renew (None: no lease); a beat that finds the lease gone counts as a failure with code
    NOT_CONTROLLER. Failures are counted, never raised; `on_error` (if given) is called with each
    DaemonError from the heartbeat thread."""

    def __init__(self, endpoint: str = DEFAULT_COMMAND_ENDPOINT, period: float = 0.5, *,
                 deadman: bool = False, timeout: float = DEFAULT_TIMEOUT, context: zmq.Context | None = None,
                 on_error: Callable[[DaemonError], None] | None = None,
                 lease: Callable[[], str | None] | None = None,
                 sockopts: dict[int, Any] | None = None) -> None:
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period!r}")
        self.endpoint = endpoint
        self.period = period
        self.deadman = deadman
        self.timeout = min(timeout, max(period, 0.05))  # a late beat is worth less than the next one
        self._context = context
        self.on_error = on_error
        self._lease = lease or (lambda: None)
        self._sockopts = sockopts
        self.beats = 0
        self.failures = 0
        self.last_error: DaemonError | None = None
        self._worker = WorkerThread(self._run, "itbot-hmi-heartbeat", "heartbeat")

    def start(self) -> None:
        self._worker.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread and wait for it (at most one request timeout plus `timeout`)."""
        self._worker.stop(self.timeout + timeout)

    @property
    def running(self) -> bool:
        return self._worker.running

    def _run(self) -> None:
        with Client(self.endpoint, self.timeout, name=f"hmi-heartbeat-{os.getpid()}",
                    context=self._context, sockopts=self._sockopts) as client:
            try:
                while not self._worker.stopping.is_set():
                    self._beat(client, "arm" if self.deadman else None)
                    self._worker.stopping.wait(self.period)
                if self.deadman and self.beats:
                    self._beat(client, "disarm")
            finally:
                client.lease = None  # the lease is its owner's: closing this socket must not release it

    def _beat(self, client: Client, deadman: str | None) -> None:
        token = client.lease = self._lease()
        try:
            beat = client.heartbeat(deadman)
            self.beats += 1
            if token is not None and not beat.get("lease", {}).get("yours", True):
                raise DaemonError(NOT_CONTROLLER, "the control lease was lost (timed out or taken over)")
        except DaemonError as exc:
            self.failures += 1
            self.last_error = exc
            if self.on_error is not None:
                self.on_error(exc)

    def __enter__(self) -> Heartbeat:
        if not self._worker.started:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
