"""Hostile and unlucky clients, each a separate process, for `itbot bench hostile` and the tests.

`python -m itbot.hostile ATTACK ENDPOINT [ARG...]` runs one attack against a daemon endpoint with raw
pyzmq or raw TCP sockets (nothing of our client library), until it is done or killed:

- `subscribe-big MIB`: one XSUB subscription frame of MIB MiB (`\\x01` + "h" * size);
- `subscribe-flood N same|distinct`: N subscriptions as fast as the socket takes them (one topic, or
  N different ones);
- `multipart MIB FRAME_KIB`: one request of MIB MiB in frames of FRAME_KIB KiB on a DEALER
  (ZMQ_MAXMSGSIZE is per frame);
- `requests N CMD`: N DEALER connections, each under its own client name (so that a limit per name
  does not hold them), sending CMD (e.g. get_config) again once answered; on SIGTERM it prints the
  replies it got by code (`replies {"ok": N, "BUSY": M, ...}`, JSON);
- `connections N`: N raw TCP connections that connect and then say nothing;
- `start-long`: enable, then start an 881 s task, again whenever the robot is ENABLED;
- `datagram-flood KIND`: datagrams to the e-stop datagram endpoint (udp://HOST:PORT) as fast as
  one socket sends them: `garbage` (bytes no request starts with) or `status` (a valid request of
  another command); each is refused, and neither may delay another client's e-stop datagram.

It prints "ready" once the attack is under way (connections open, first messages sent), so a driver
can start measuring. The daemon's side is measured by the driver (`itbot.bench_hostile`).
"""

from __future__ import annotations

import json
import signal
import socket
import sys
import time
from collections import Counter
from typing import Any

import msgpack
import zmq

ATTACKS = ("subscribe-big", "subscribe-flood", "multipart", "requests", "connections", "start-long",
           "datagram-flood")
LONG_TASK = {"task": "repetitive", "params": {"cycles": 100, "move_time": 2.2, "dwell": 2.2}}  # 881 s


def _ready() -> None:
    print("ready", flush=True)


def _hold(seconds: float = 3600.0) -> None:
    time.sleep(seconds)


def _connected(ctx: zmq.Context, kind: int, endpoint: str) -> zmq.Socket:
    """A socket of `kind` that queues without limit, connected (and given time to be)."""
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.SNDHWM, 0)
    sock.connect(endpoint)
    time.sleep(0.2)
    return sock


def subscribe_big(ctx: zmq.Context, endpoint: str, mib: int) -> None:
    sock = _connected(ctx, zmq.XSUB, endpoint)
    sock.send(b"\x01" + b"h" * (mib << 20))
    _ready()
    _hold()


def subscribe_flood(ctx: zmq.Context, endpoint: str, count: int, kind: str) -> None:
    sock = _connected(ctx, zmq.XSUB, endpoint)
    _ready()
    for k in range(count):
        sock.send(b"\x01itbot/state" if kind == "same" else b"\x01t%d" % k)
    print(f"sent {count} subscriptions", flush=True)
    _hold()


def multipart(ctx: zmq.Context, endpoint: str, mib: int, frame_kib: int) -> None:
    sock = _connected(ctx, zmq.DEALER, endpoint)
    chunk = b"z" * ((frame_kib << 10) - 64)  # just below the daemon's frame limit (ZMQ_MAXMSGSIZE)
    _ready()
    sock.send(b"", zmq.SNDMORE)
    for _ in range((mib << 10) // frame_kib):
        sock.send(chunk, zmq.SNDMORE)
    sock.send(msgpack.packb({"cmd": "status"}))
    _hold()


def requests(ctx: zmq.Context, endpoint: str, count: int, cmd: str) -> None:
    socks = {}
    for k in range(count):
        s = ctx.socket(zmq.DEALER)
        s.connect(endpoint)
        socks[s] = msgpack.packb({"cmd": cmd, "client": f"flood-{k}"})
    for s, frame in socks.items():
        s.send_multipart([b"", frame])
    poller = zmq.Poller()
    for s in socks:
        poller.register(s, zmq.POLLIN)
    replies: Counter[str] = Counter()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    _ready()
    try:
        while True:
            for s, _ in poller.poll(1000):
                reply = msgpack.unpackb(s.recv_multipart()[-1], raw=False)
                replies["ok" if reply.get("ok") else reply.get("error", {}).get("code", "?")] += 1
                s.send_multipart([b"", socks[s]])
    finally:
        print("replies", json.dumps(replies), flush=True)


def connections(endpoint: str, count: int) -> None:
    host, port = endpoint.removeprefix("tcp://").rsplit(":", 1)
    held = []
    for _ in range(count):
        s = socket.socket()
        s.setblocking(False)
        try:
            s.connect((host, int(port)))
        except BlockingIOError:
            pass
        held.append(s)
    _ready()
    _hold()


def datagram_flood(endpoint: str, kind: str) -> None:
    host, port = endpoint.removeprefix("udp://").rsplit(":", 1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setblocking(False)
    payload = b"\xc1" * 64 if kind == "garbage" else msgpack.packb({"cmd": "status", "client": "flood"})
    address = (host, int(port))
    _ready()
    while True:
        try:
            s.sendto(payload, address)
        except (BlockingIOError, ConnectionRefusedError):
            time.sleep(0)  # the send buffer is full (or an ICMP error came back): go on
        try:
            while True:
                s.recv(65536)  # the refusals that were answered
        except (BlockingIOError, ConnectionRefusedError):
            pass


def call(sock: zmq.Socket, cmd: str, args: dict[str, Any] | None = None, timeout_ms: int = 5000) -> Any:
    """One REQ round trip; None when no reply came."""
    sock.send(msgpack.packb({"cmd": cmd, "client": "hostile", **({"args": args} if args else {})}))
    if not sock.poll(timeout_ms):
        return None
    return msgpack.unpackb(sock.recv(), raw=False)


def start_long(ctx: zmq.Context, endpoint: str) -> None:
    """Reset, enable, start the long task; prints "building" before each start and "built" when its
    reply came, so a driver can time other clients' requests to fall inside the builds."""
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    _ready()
    while True:
        reply = call(sock, "status")
        state = reply["result"] if reply and reply.get("ok") else {}
        if state.get("mode") in ("ESTOP", "FAULT"):
            call(sock, "reset")
        elif state.get("mode") == "IDLE" and state.get("estimator_ready"):
            call(sock, "enable")
        elif state.get("mode") == "ENABLED":
            print("building", flush=True)
            call(sock, "start", LONG_TASK, 20000)
            print("built", flush=True)
        time.sleep(0.01)


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] not in ATTACKS:
        print(f"usage: python -m itbot.hostile {{{','.join(ATTACKS)}}} ENDPOINT [ARG...]", file=sys.stderr)
        return 2
    attack, endpoint, *args = argv
    if attack == "connections":
        connections(endpoint, int(args[0]))
        return 0
    if attack == "datagram-flood":
        datagram_flood(endpoint, args[0])
        return 0
    ctx = zmq.Context()
    ctx.setsockopt(zmq.LINGER, 0)  # on SIGTERM exit at once: the daemon may be gone with requests unsent
    if attack == "subscribe-big":
        subscribe_big(ctx, endpoint, int(args[0]))
    elif attack == "subscribe-flood":
        subscribe_flood(ctx, endpoint, int(args[0]), args[1])
    elif attack == "multipart":
        multipart(ctx, endpoint, int(args[0]), int(args[1]))
    elif attack == "requests":
        requests(ctx, endpoint, int(args[0]), args[1])
    else:
        start_long(ctx, endpoint)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
