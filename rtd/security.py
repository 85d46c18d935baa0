"""Who may talk to the daemon and how much: CURVE keys, the control lease, per-client rate limits.

- CURVE (ZeroMQ's elliptic-curve encryption and authentication): the daemon's key pair from a
  `zmq.auth` secret certificate, an allow-list directory of client public certificates, enforced by
  a `zmq.auth.ThreadAuthenticator` on the daemon's context. Required for any non-loopback endpoint;
  `itbot keys generate` writes the files. `AllowList` re-reads the directory while the daemon runs,
  so a key is revoked by removing its file: no restart with a patient attached.
- `LeaseManager`: one controlling client at a time. While a lease is held, commands that move or
  configure the robot need its token; it ends on `release`, or when its holder sends nothing carrying
  the token for `lease_timeout` seconds (a dead or disconnected HMI: REP sockets cannot see
  disconnects, the timeout can). The e-stop never needs it.
- `RateLimiter`: a token bucket per client identity, so a runaway script cannot keep the command
  thread (and the GIL the RT loop needs) busy. The e-stop is never limited.
- `RequestBudget`: what all clients together may make the daemon do, weighed by each request's
  work: a bucket per connection and one for all, checked on arrival before anything is decoded, so
  500 connections (or 500 client names) cannot take the CPU and the GIL the RT loop needs. The
  e-stop is never charged; heartbeats and lease renewals have a reserve no other request may use.

docs/RELIABILITY.md describes the security model; docs/PROTOCOL.md section 8 the wire side.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import secrets
import stat
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from wire.protocol import NOT_CONTROLLER, ProtocolError

log = logging.getLogger(__name__)

MAX_BUCKETS = 1024  # client identities tracked by the rate limiter; the least recently seen go first


class SecurityError(ValueError):
    """Key files that cannot be used; one line naming the file and what is wrong."""


ALLOW_LIST_RECHECK_S = 0.5  # how often the allow-list directory is looked at again (revocation delay)
UNREADABLE = ("unreadable",)  # the allow-list stamp while the directory cannot be listed
TRANSIENT = frozenset({errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.EINTR, errno.EAGAIN})
"""Errors that say nothing about the allow-list (the process or system is out of descriptors or
memory for a moment): the last list read stays in force, rather than revoking every key."""


class _Transient(Exception):
    """Reading the allow-list failed for a reason of TRANSIENT; try again at the next recheck."""


def _file_stamp(entry: os.DirEntry) -> tuple[str, int, int] | None:
    """What tells a changed certificate file: path, mtime, size (None if it vanished meanwhile)."""
    try:
        st = entry.stat()
    except OSError:
        return None
    return entry.path, st.st_mtime_ns, st.st_size


def _public_key(path: str) -> str | None:
    """The z85 public key of one certificate file; None (logged) for a file that is not one, e.g.
    half-copied, so one bad file never locks every client out; _Transient when it could not be
    opened for want of a descriptor."""
    try:
        public, _ = zmq.auth.load_certificate(path)
        return public.decode("ascii")
    except OSError as exc:
        if exc.errno in TRANSIENT:
            raise _Transient(exc) from None
        log.warning("allow-list: skipping %s (%s)", path, exc)
    except (ValueError, UnicodeDecodeError) as exc:
        log.warning("allow-list: skipping %s (%s)", path, exc)
    return None


class AllowList:
    """The client public keys (z85 text) in the allow-list directory, kept current.

    `refresh()` looks at the directory at most every `recheck_s` seconds and reloads it when any
    `*.key` file was added, removed or changed; an unreadable or missing directory admits nobody
    (fail closed, logged), but a read that failed for want of descriptors or memory (TRANSIENT:
    EMFILE when a flood of connections holds them) keeps the last list read and tries again
    (`transient_failures` counts them): descriptor exhaustion never revokes a key. `revocations`
    counts reloads that dropped a key, so holders of established connections (the telemetry
    publisher) can tell that they must make every peer authenticate again. Thread-safe: the ZAP
    thread, the command thread and the telemetry thread all ask it."""

    def __init__(self, directory: str | Path, recheck_s: float = ALLOW_LIST_RECHECK_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.directory = str(directory)
        self.recheck_s = recheck_s
        self.clock = clock
        self.keys: frozenset[str] = frozenset()
        self.revocations = 0
        self.transient_failures = 0
        self._stamp: tuple | None = None
        self._next_check = -math.inf
        self._lock = threading.Lock()
        self.refresh(force=True)

    def refresh(self, force: bool = False) -> None:
        """Reload the directory if it changed (and the recheck interval has passed, unless `force`)."""
        with self._lock:
            now = self.clock()
            if not force and now < self._next_check:
                return
            self._next_check = now + self.recheck_s
            try:
                with os.scandir(self.directory) as entries:
                    files = sorted(filter(None, (_file_stamp(e) for e in entries if e.name.endswith(".key"))))
                stamp = tuple(files)
                if stamp != self._stamp:
                    self._replace(frozenset(filter(None, (_public_key(path) for path, _, _ in files))), stamp)
            except _Transient as exc:
                self._transient(exc)
            except OSError as exc:
                if exc.errno in TRANSIENT:
                    self._transient(exc)
                elif self._stamp != UNREADABLE:
                    log.error("allow-list %s unreadable (%s): admitting no client until it is back",
                              self.directory, exc)
                    self._replace(frozenset(), UNREADABLE)

    def _transient(self, exc: Exception) -> None:
        if self.transient_failures == 0:
            log.warning("allow-list %s cannot be read now (%s): the %d key(s) read last stay allowed; "
                        "retrying (logged once)", self.directory, exc, len(self.keys))
        self.transient_failures += 1

    def _replace(self, keys: frozenset[str], stamp: tuple) -> None:
        if self.keys - keys:
            self.revocations += 1
            log.warning("allow-list %s: %d key(s) revoked, %d allowed", self.directory,
                        len(self.keys - keys), len(keys))
        self.keys, self._stamp = keys, stamp

    def permits(self, user: str | None) -> bool:
        """Is this CURVE User-Id (the client's z85 public key) still allowed?"""
        self.refresh()
        return user is not None and user in self.keys

    def snapshot(self) -> dict[str, int]:
        """For status: how many keys are allowed, how many reloads revoked some, how many reads
        failed for want of descriptors (the last list kept)."""
        return {"keys": len(self.keys), "revocations": self.revocations,
                "transient_failures": self.transient_failures}

    def callback(self, domain: str, key: bytes) -> bool:
        """The `zmq.auth` credentials-provider hook: asked at every CURVE handshake."""
        return self.permits(key.decode("ascii"))


@dataclass(frozen=True)
class CurveKeys:
    """The daemon's CURVE key pair (z85 bytes) and the live allow-list of client public keys."""

    public: bytes
    secret: bytes
    allowed: AllowList

    def apply_server(self, sock: zmq.Socket) -> None:
        """Make `sock` a CURVE server (before bind)."""
        sock.setsockopt(zmq.CURVE_SERVER, 1)
        sock.setsockopt(zmq.CURVE_PUBLICKEY, self.public)
        sock.setsockopt(zmq.CURVE_SECRETKEY, self.secret)


def load_server_keys(secret_file: str | Path, allowed_clients: str | Path) -> CurveKeys:
    """Read the daemon's secret certificate and check the allow-list directory; SecurityError says
    what to fix. A secret readable by group or others is refused, as ssh refuses such keys."""
    path = Path(secret_file)
    try:
        mode = path.stat().st_mode
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise SecurityError(f"server_secret_key {path}: cannot read a zmq.auth certificate ({exc}); "
                            "create one with: itbot keys generate") from None
    if not secret:
        raise SecurityError(f"server_secret_key {path}: holds no secret key (a public .key file?); "
                            "use the .key_secret file")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SecurityError(f"server_secret_key {path}: readable by others (mode {stat.S_IMODE(mode):o}); "
                            f"chmod 600 {path}")
    folder = Path(allowed_clients)
    if not folder.is_dir():
        raise SecurityError(f"allowed_clients {folder}: not a directory of client public keys (*.key)")
    if not any(folder.glob("*.key")):
        raise SecurityError(f"allowed_clients {folder}: holds no client public key (*.key); "
                            "add one with: itbot keys generate --name CLIENT")
    return CurveKeys(public, secret, AllowList(folder))


def start_authenticator(context: zmq.Context, keys: CurveKeys) -> ThreadAuthenticator:
    """ZAP handler for `context`: CURVE clients whose public key is in the allow-list now (asked at
    each handshake). Start it before binding: a CURVE socket without a ZAP handler would admit any
    client that knows the server's public key."""
    auth = ThreadAuthenticator(context)
    auth.start()
    auth.configure_curve_callback(domain="*", credentials_provider=keys.allowed)
    return auth


def generate_keys(directory: str | Path, name: str) -> tuple[Path, Path]:
    """A key pair DIR/NAME.key (public) and DIR/NAME.key_secret (mode 0600); never overwrites."""
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    public, secret = folder / f"{name}.key", folder / f"{name}.key_secret"
    for p in (public, secret):
        if p.exists():
            raise SecurityError(f"{p} exists already; remove it or choose another --name")
    old = os.umask(0o077)  # the secret file is never readable by others, not even for a moment
    try:
        pub, sec = zmq.auth.create_certificates(folder, name)
    finally:
        os.umask(old)
    os.chmod(sec, 0o600)
    os.chmod(pub, 0o644)
    return Path(pub), Path(sec)


# ------------------------------------------------------------------ the control lease


class LeaseManager:
    """At most one controller. Called from the command thread only (status reads a snapshot)."""

    def __init__(self, timeout: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (timeout > 0 and math.isfinite(timeout)):
            raise ValueError(f"lease timeout must be a positive number of seconds, got {timeout!r}")
        self.timeout = timeout
        self.clock = clock
        self.token: str | None = None
        self.holder: str | None = None
        self.user: str | None = None  # the CURVE key of the holder, when authenticated
        self.expires = -math.inf
        self.granted = 0
        self.expired = 0
        self.revoked = 0  # leases ended because their holder's key left the allow-list

    def active(self) -> bool:
        """True while a lease is held and not timed out (an expired one is dropped here)."""
        if self.token is not None and self.clock() > self.expires:
            self.token = self.holder = self.user = None
            self.expired += 1
        return self.token is not None

    def is_holder(self, token: str | None, user: str | None) -> bool:
        """The token is the live lease's (and, with CURVE, comes from the key that acquired it)."""
        return self.active() and token is not None and secrets.compare_digest(token, self.token) \
            and user == self.user

    def touch(self, token: str | None, user: str | None) -> None:
        """Any request carrying the valid token renews the lease."""
        if self.is_holder(token, user):
            self.expires = self.clock() + self.timeout

    def check(self, token: str | None, user: str | None) -> None:
        """For commands that need the lease: allowed when nobody holds one, or for the holder."""
        if self.active() and not self.is_holder(token, user):
            raise self._refusal()

    def _refusal(self) -> ProtocolError:
        return ProtocolError(NOT_CONTROLLER, f"{self.holder} holds the control lease (for "
                             f"{self.expires - self.clock():.1f} s unless renewed); read-only commands and "
                             "estop remain available")

    def acquire(self, client: str | None, token: str | None, user: str | None) -> dict[str, Any]:
        """A new lease when none is held, a renewal for the holder, else NOT_CONTROLLER."""
        if not self.is_holder(token, user):
            if self.active():
                raise self._refusal()
            self.token = secrets.token_urlsafe(18)
            self.holder = client or "anonymous"
            self.user = user
            self.granted += 1
        self.expires = self.clock() + self.timeout
        return {"token": self.token, "holder": self.holder, "timeout_s": self.timeout}

    def release(self, token: str | None, user: str | None) -> dict[str, Any]:
        """End the lease; only its holder may (an expired or absent lease: nothing to do)."""
        if not self.active():
            return {"released": False, "holder": None}
        if not self.is_holder(token, user):
            raise self._refusal()
        self.token = self.holder = self.user = None
        self.expires = -math.inf
        return {"released": True, "holder": None}

    def drop_unless(self, permitted: Callable[[str | None], bool]) -> None:
        """End a lease whose holder's CURVE key is no longer `permitted` (revoked): control is free at
        once instead of after the timeout."""
        if self.active() and self.user is not None and not permitted(self.user):
            self.token = self.holder = self.user = None
            self.expires = -math.inf
            self.revoked += 1

    def view(self, token: str | None, user: str | None) -> dict[str, Any]:
        """What a client may know: who holds it, whether it is theirs, time left."""
        held = self.active()
        return {"holder": self.holder, "yours": self.is_holder(token, user),
                "expires_in_s": max(0.0, self.expires - self.clock()) if held else None,
                "timeout_s": self.timeout}

    def snapshot(self) -> dict[str, Any]:
        """For status (any thread): the holder, never the token."""
        holder = self.holder if self.token is not None and self.clock() <= self.expires else None
        return {"holder": holder, "timeout_s": self.timeout, "granted": self.granted, "expired": self.expired,
                "revoked": self.revoked}


# ------------------------------------------------------------------ rate limits


def _refill(bucket: list[float], now: float, rate: float, burst: float) -> None:
    """A token bucket [tokens, last time] brought up to `now` at `rate` per second, at most `burst`."""
    bucket[0] = min(burst, bucket[0] + (now - bucket[1]) * rate)
    bucket[1] = now


def _bucket_of(buckets: OrderedDict[Any, list[float]], key: Any, now: float, rate: float, burst: float,
               limit: int) -> list[float]:
    """`key`'s token bucket brought up to `now` (a new one full); at most `limit` kept, the least
    recently used dropped first."""
    bucket = buckets.get(key)
    if bucket is None:
        if len(buckets) >= limit:
            buckets.popitem(last=False)
        bucket = buckets[key] = [burst, now]
    else:
        buckets.move_to_end(key)
        _refill(bucket, now, rate, burst)
    return bucket


class RateLimiter:
    """Token bucket per identity: `rate` requests per second sustained, `burst` at once."""

    def __init__(self, rate: float, burst: int, clock: Callable[[], float] = time.monotonic,
                 max_buckets: int = MAX_BUCKETS) -> None:
        if not (rate > 0 and burst >= 1):
            raise ValueError(f"need rate > 0 and burst >= 1, got {rate!r}, {burst!r}")
        self.rate = float(rate)
        self.burst = float(burst)
        self.clock = clock
        self.max_buckets = max_buckets
        self._buckets: OrderedDict[str, list[float]] = OrderedDict()  # key -> [tokens, last time]
        self.limited = 0

    def allow(self, key: str) -> bool:
        """Take one token from `key`'s bucket; False (and counted) when it is empty."""
        bucket = _bucket_of(self._buckets, key, self.clock(), self.rate, self.burst, self.max_buckets)
        if bucket[0] >= 1.0:
            bucket[0] -= 1.0
            return True
        self.limited += 1
        return False


# Work per request in budget units: one unit is about one heartbeat's work in the daemon (decode,
# access rules, handler, reply: 45 us in-process, 170-330 us of the daemon's CPU per round trip on 2
# loaded cores). Measured relative to it (docs/PROTOCOL.md section 8): status ~3, get_config ~10 (its
# reply is the largest); the motion commands have a trajectory built by the builder process, whose
# CPU shares the same cores.
REQUEST_COSTS = {"estop": 0.0, "heartbeat": 1.0, "lease": 1.0, "status": 3.0, "get_config": 10.0,
                 "start": 10.0, "home": 10.0, "move": 10.0, "jog": 10.0}
DEFAULT_REQUEST_COST = 2.0  # any other command, and requests whose command cannot be read
MAX_REQUEST_COST = max(REQUEST_COSTS.values())  # a budget must hold one of the dearest requests
KEEPALIVE_COMMANDS = frozenset({"heartbeat", "lease"})  # what keeps a deadman and a lease alive
KEEPALIVE_RESERVE = 0.25  # of the global bucket: only keepalives may spend this last quarter
MAX_TRACKED_CONNECTIONS = 4096  # per-connection buckets kept; the least recently seen go first
REFUSED_CONNECTION, REFUSED_GLOBAL = "connection", "global"
BUSY_HOLD_S = 0.25  # s: a request refused by the budget gets its BUSY reply this much later (a tarpit)


def request_cost(cmd: str | None) -> float:
    """Budget units a request of `cmd` (None: unreadable) costs."""
    return REQUEST_COSTS.get(cmd, DEFAULT_REQUEST_COST) if cmd is not None else DEFAULT_REQUEST_COST


class RequestBudget:
    """Admission of requests by their work, per connection and for all connections together.

    Each client has a bucket of `connection_rate` units per second, and all share one of `rate`
    units per second; both hold one second's worth. The server charges a client's bucket by its
    CURVE key when the socket authenticates (so all the connections of one key share it, and
    reconnecting starts no fresh budget), else by its connection (ZeroMQ routing identity: one per
    TCP connection, whatever `client` names it sends; a new connection cannot be told from a new
    client there, the shared bucket bounds them all). A request is admitted when its connection's bucket holds
    its cost and the shared one holds its cost plus the keepalive reserve (a quarter of the shared
    bucket), then both are charged. Heartbeats and leases may spend the reserve, so no flood of other
    requests, from however many connections, refuses them; the connections of the lease holder
    (`protected`) have theirs admitted even from an empty shared bucket, so no flood at all refuses
    the active client's keepalives while it stays within its own connection's budget. The e-stop
    costs nothing and is never refused. Called by the receiving thread only (not thread-safe)."""

    def __init__(self, rate: float, connection_rate: float, clock: Callable[[], float] = time.monotonic,
                 max_tracked: int = MAX_TRACKED_CONNECTIONS) -> None:
        if not (rate >= MAX_REQUEST_COST and connection_rate >= MAX_REQUEST_COST):
            raise ValueError(f"budgets below one request of the dearest kind: {rate!r}, {connection_rate!r}")
        self.rate = float(rate)
        self.connection_rate = float(connection_rate)
        self.clock = clock
        self.max_tracked = max_tracked
        self._shared = [self.rate, clock()]
        self._connections: OrderedDict[bytes | str, list[float]] = OrderedDict()  # client -> bucket
        self.admitted = 0
        self.refused = {REFUSED_CONNECTION: 0, REFUSED_GLOBAL: 0}

    def admit(self, client: bytes | str, cmd: str | None, protected: bool = False) -> str | None:
        """Charge and admit a request of `cmd` (None: unreadable) from `client` (a connection's
        routing identity or a CURVE key); None when admitted, else why not (REFUSED_CONNECTION: the
        client's own budget is spent; REFUSED_GLOBAL: the shared one), nothing charged."""
        cost = request_cost(cmd)
        if cost == 0.0:
            return None
        now = self.clock()
        own = _bucket_of(self._connections, client, now, self.connection_rate, self.connection_rate,
                         self.max_tracked)
        if own[0] < cost:
            self.refused[REFUSED_CONNECTION] += 1
            return REFUSED_CONNECTION
        _refill(self._shared, now, self.rate, self.rate)
        if cmd in KEEPALIVE_COMMANDS:
            floor = -math.inf if protected else cost
        else:
            floor = cost + KEEPALIVE_RESERVE * self.rate
        if self._shared[0] < floor:
            self.refused[REFUSED_GLOBAL] += 1
            return REFUSED_GLOBAL
        own[0] -= cost
        self._shared[0] = max(self._shared[0] - cost, -self.rate)  # protected: one second's debt at most
        self.admitted += 1
        return None

    def stats(self) -> dict[str, Any]:
        """For status: the budgets (units/s), requests admitted and refused by reason, the shared
        bucket's level (units; below zero after protected keepalives)."""
        return {"rate": self.rate, "connection_rate": self.connection_rate, "admitted": self.admitted,
                "refused": dict(self.refused), "level": round(self._shared[0], 1),
                "connections": len(self._connections)}
