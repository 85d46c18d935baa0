"""Command server end to end over real ZeroMQ, with a plain pyzmq + msgpack client: decoding, the
threads that answer what (an e-stop never waits), order per client, bounds."""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections import Counter

import msgpack
import numpy as np
import pytest
import zmq

from rtd import server as server_module
from rtd.security import LeaseManager, RequestBudget
from rtd.server import HARD_LIMIT_FACTOR, CommandRejected, CommandServer
from wire import protocol as P
from wire import state as S


class FakeDaemon:
    """A handler with the expected mode rules, recording every request it executes."""

    def __init__(self):
        self.mode = S.MODE_IDLE
        self.handled = []
        self.raise_next = None
        self.result_next = None

    def handle(self, req):
        self.handled.append(req)
        if self.raise_next is not None:
            exc, self.raise_next = self.raise_next, None
            raise exc
        if self.result_next is not None:
            result, self.result_next = self.result_next, None
            return result
        if self.mode not in P.COMMANDS[req.cmd].modes:
            raise CommandRejected(P.INVALID_STATE, f"{req.cmd} not allowed in {S.MODE_NAMES[self.mode]}")
        if req.cmd == "start" and req.args["task"] != "circle":
            raise CommandRejected(P.BAD_ARGS, f"unknown task {req.args['task']}")
        self.mode = {"enable": S.MODE_ENABLED, "disable": S.MODE_IDLE, "start": S.MODE_RUNNING,
                     "stop": S.MODE_ENABLED, "estop": S.MODE_ESTOP, "reset": S.MODE_IDLE,
                     }.get(req.cmd, self.mode)
        return {"mode": S.MODE_NAMES[self.mode], "peer": req.peer, "client": req.client}


@pytest.fixture
def daemon():
    return FakeDaemon()


@pytest.fixture
def server(daemon):
    srv = CommandServer(daemon, "tcp://127.0.0.1:*", poll_ms=10)
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture
def client(server):
    ctx = zmq.Context()
    sockets = []

    def new():
        s = ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVTIMEO, 3000)
        s.connect(server.endpoint)
        sockets.append(s)
        return s

    new()

    def call(frame, sock=None):
        sock = sock or sockets[0]
        sock.send(frame if isinstance(frame, bytes) else msgpack.packb(frame, use_bin_type=True))
        return msgpack.unpackb(sock.recv(), raw=False)

    call.new_socket = new
    yield call
    for s in sockets:
        s.close()
    ctx.term()


def test_good_requests_get_ok_replies_with_the_id_echoed(client, daemon):
    assert client({"cmd": "status", "id": 1}) == {
        "ok": True, "id": 1, "result": {"mode": "IDLE", "peer": "127.0.0.1", "client": None}}
    reply = client({"cmd": "enable", "id": 2**64 - 1, "client": "hmi-1"})
    assert reply["ok"] and reply["id"] == 2**64 - 1 and reply["result"]["client"] == "hmi-1"
    assert client({"cmd": "start", "args": {"task": "circle", "params": {"r": 0.05}}}) == {
        "ok": True, "id": None, "result": {"mode": "RUNNING", "peer": "127.0.0.1", "client": None}}
    assert daemon.mode == S.MODE_RUNNING


@pytest.mark.parametrize("frame, code", [
    (b"\xc1garbage", P.BAD_MSGPACK),
    (msgpack.packb([1, 2, 3]), P.NOT_A_MAP),
    ({"cmd": "fly", "id": 3}, P.UNKNOWN_COMMAND),
    ({"cmd": "status", "id": True}, P.BAD_REQUEST),
    ({"cmd": "enable", "id": 4, "args": {"force": True}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "id": 5, "args": {"kp": [math.nan, 10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "id": 6, "args": {"kd": [10.0, math.inf]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "id": 7, "args": {"kp": [-3.0, 10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_controller", "id": 8, "args": {"kind": "pid"}}, P.BAD_ARGS),
    ({"cmd": "start", "id": 9, "args": {"task": b"circle"}}, P.BAD_ARGS),
])
def test_bad_requests_get_error_replies_and_never_reach_the_handler(client, daemon, server, frame, code):
    reply = client(frame)
    assert reply["ok"] is False and reply["error"]["code"] == code
    assert isinstance(reply["error"]["message"], str) and reply["error"]["message"]
    assert reply["id"] == (frame.get("id") if isinstance(frame, dict) and code != P.BAD_REQUEST else None)
    assert daemon.handled == [] and daemon.mode == S.MODE_IDLE
    assert server.stats()["by_code"] == {code: 1}
    assert client({"cmd": "status", "id": 99})["ok"]  # the server keeps serving


def test_handler_refusals_keep_their_code_and_leave_state_alone(client, daemon):
    reply = client({"cmd": "start", "id": 1, "args": {"task": "circle"}})
    assert reply == {"ok": False, "id": 1, "error": {"code": "INVALID_STATE",
                                                     "message": "start not allowed in IDLE"}}
    assert client({"cmd": "enable"})["ok"]
    reply = client({"cmd": "start", "id": 2, "args": {"task": "square"}})
    assert reply["error"]["code"] == P.BAD_ARGS and daemon.mode == S.MODE_ENABLED


def test_handler_exception_is_an_internal_error_and_the_server_keeps_serving(client, daemon, server):
    daemon.raise_next = ZeroDivisionError("division by zero")
    reply = client({"cmd": "status", "id": 11})
    assert reply["ok"] is False and reply["id"] == 11 and reply["error"]["code"] == P.INTERNAL
    assert "ZeroDivisionError" in reply["error"]["message"]
    daemon.result_next = {"not plain": object()}  # unencodable result: also INTERNAL, not a crash
    assert client({"cmd": "get_config", "id": 12})["error"]["code"] == P.INTERNAL
    assert client({"cmd": "status", "id": 13}) == {
        "ok": True, "id": 13, "result": {"mode": "IDLE", "peer": "127.0.0.1", "client": None}}
    stats = server.stats()
    assert server.running and (stats["requests"], stats["errors"]) == (3, 2)
    assert stats["by_code"] == {"INTERNAL": 2}


def test_oversized_frame_gets_too_large_reply(client, daemon):
    params = {"w": [0.5] * 20_000}
    big = msgpack.packb({"cmd": "start", "id": 5, "args": {"task": "circle", "params": params}})
    assert P.MAX_REQUEST_BYTES < len(big) < HARD_LIMIT_FACTOR * P.MAX_REQUEST_BYTES
    reply = client(big)
    assert reply["ok"] is False and reply["error"]["code"] == P.TOO_LARGE and daemon.handled == []


def test_frames_beyond_the_hard_limit_drop_the_peer_but_not_the_server(client, server):
    huge = client.new_socket()
    huge.setsockopt(zmq.RCVTIMEO, 300)
    huge.send(b"\x00" * (HARD_LIMIT_FACTOR * P.MAX_REQUEST_BYTES + 1))
    with pytest.raises(zmq.Again):
        huge.recv()
    assert client({"cmd": "status", "id": 1})["ok"] and server.stats()["requests"] == 1


def test_multipart_request_is_a_bad_request(client, daemon):
    sock = client.new_socket()
    sock.send_multipart([msgpack.packb({"cmd": "status"}), b"extra"])
    reply = msgpack.unpackb(sock.recv())
    assert reply["error"]["code"] == P.BAD_REQUEST and daemon.handled == []


def test_protocol_client_helpers_interoperate(client):
    sock = client.new_socket()
    sock.send(P.encode_request("status", id=4, client="cli"))
    reply = P.decode_reply(sock.recv())
    assert reply.ok and reply.id == 4
    assert reply.unwrap() == {"mode": "IDLE", "peer": "127.0.0.1", "client": "cli"}
    sock.send(P.encode_request("stop", id=5))  # nothing runs in IDLE
    with pytest.raises(P.ProtocolError) as info:
        P.decode_reply(sock.recv()).unwrap()
    assert info.value.code == P.INVALID_STATE and info.value.id == 5


def test_stop_closes_the_socket_so_the_endpoint_can_be_bound_again(daemon):
    srv = CommandServer(daemon, "tcp://127.0.0.1:*", poll_ms=10)
    srv.start()
    endpoint = srv.endpoint
    assert srv.running
    srv.stop()
    assert not srv.running
    with CommandServer(daemon, endpoint, poll_ms=10) as again:
        assert again.endpoint == endpoint and again.running


def test_busy_port_raises_in_the_caller(server, daemon):
    with pytest.raises(zmq.ZMQError):
        CommandServer(daemon, server.endpoint).start()


def test_non_loopback_bind_is_refused_without_explicit_opt_in(daemon):
    with pytest.raises(ValueError, match="not loopback"):
        CommandServer(daemon, "tcp://0.0.0.0:5555")


# ------------------------------------------------------------------ who waits for whom


class BlockingDaemon(FakeDaemon):
    """A FakeDaemon whose `start` and `get_config` block until released: a long task build, a
    flood of slow reads."""

    def __init__(self):
        super().__init__()
        self.release = {"start": threading.Event(), "get_config": threading.Event()}
        self.blocked = {cmd: threading.Event() for cmd in self.release}

    def handle(self, req):
        if req.cmd in self.release:
            self.blocked[req.cmd].set()
            assert self.release[req.cmd].wait(10)
        return super().handle(req)


@pytest.fixture
def blocking():
    daemon = BlockingDaemon()
    daemon.mode = S.MODE_ENABLED
    srv = CommandServer(daemon, "tcp://127.0.0.1:*", poll_ms=10)
    srv.start()
    ctx = zmq.Context()
    yield daemon, srv, ctx
    for event in daemon.release.values():
        event.set()
    srv.stop()
    ctx.destroy(linger=0)


def dealer(ctx, endpoint):
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 3000)
    sock.connect(endpoint)
    return sock


ARGS = {"start": {"task": "circle"}, "lease": {"action": "acquire"}}


def send(sock, cmd, req_id):
    args = {"args": ARGS[cmd]} if cmd in ARGS else {}
    sock.send_multipart([b"", msgpack.packb({"cmd": cmd, "id": req_id, **args})])


def reply_id(sock):
    empty, raw = sock.recv_multipart()
    return empty, msgpack.unpackb(raw)["id"]


def test_an_estop_is_answered_while_a_command_blocks_and_overtakes_its_own_clients_queue(blocking):
    daemon, srv, ctx = blocking
    builder = dealer(ctx, srv.endpoint)
    send(builder, "start", 1)  # its handler blocks, as a long task build would
    assert daemon.blocked["start"].wait(3)
    send(builder, "status", 2)  # queued behind this client's own start
    send(builder, "estop", 3)  # ... and the e-stop overtakes both
    other = dealer(ctx, srv.endpoint)
    send(other, "estop", 4)
    send(other, "heartbeat", 5)
    send(other, "status", 6)
    assert reply_id(builder) == (b"", 3)
    assert [reply_id(other)[1] for _ in range(3)] == [4, 5, 6]  # another client is not held up at all
    assert daemon.mode == S.MODE_ESTOP
    daemon.release["start"].set()
    assert [reply_id(builder)[1] for _ in range(2)] == [1, 2]  # the rest in order
    assert srv.stats()["urgent"] == 2
    builder.close(0)
    other.close(0)


def test_slow_reads_hold_up_neither_control_commands_nor_heartbeats_of_other_clients(blocking):
    daemon, srv, ctx = blocking
    readers = [dealer(ctx, srv.endpoint) for _ in range(20)]
    for k, sock in enumerate(readers):
        send(sock, "get_config", k)
    assert daemon.blocked["get_config"].wait(3)
    hmi = dealer(ctx, srv.endpoint)
    for k, cmd in enumerate(("heartbeat", "disable", "lease", "enable")):
        send(hmi, cmd, 100 + k)
    assert [reply_id(hmi)[1] for _ in range(4)] == [100, 101, 102, 103]
    assert [r.cmd for r in daemon.handled] == ["heartbeat", "disable", "lease", "enable"]  # no get_config yet
    assert daemon.mode == S.MODE_ENABLED
    daemon.release["get_config"].set()
    assert sorted(reply_id(sock)[1] for sock in readers) == list(range(20))
    for sock in (*readers, hmi):
        sock.close(0)


def test_a_pipelined_mix_is_answered_in_order(blocking):
    daemon, srv, ctx = blocking
    daemon.release["get_config"].set()
    sock = dealer(ctx, srv.endpoint)
    cmds = ("status", "disable", "heartbeat", "get_config", "fly", "enable", "lease", "stop")
    frames = [msgpack.packb({"cmd": cmd, "id": k, **({"args": ARGS[cmd]} if cmd in ARGS else {})})
              for k, cmd in enumerate(cmds * 50)]
    frames.insert(7, b"\xc1not msgpack")  # answered with id nil, in its place
    for f in frames:
        sock.send_multipart([b"", f])
    ids = [reply_id(sock)[1] for _ in frames]
    expected = list(range(len(cmds) * 50))
    expected.insert(7, None)
    assert ids == expected
    sock.close(0)


def test_queue_bounds_answer_busy_and_discard_extra_frames(blocking, monkeypatch):
    daemon, srv, ctx = blocking
    monkeypatch.setattr(server_module, "MAX_QUEUED_JOBS", 5)
    clients = [dealer(ctx, srv.endpoint) for _ in range(7)]
    send(clients[0], "start", 0)
    assert daemon.blocked["start"].wait(3)
    for k, sock in enumerate(clients[1:5], 1):
        send(sock, "stop", k)  # behind the blocked start in the control lane
        # one connection at a time: across connections ZeroMQ keeps no arrival order, and which
        # clients meet the full queue is what the test asserts
        deadline = time.monotonic() + 3
        while srv.stats()["max_queued"] < k + 1 and time.monotonic() < deadline:
            time.sleep(0.005)
    busy = []
    for k, sock in enumerate(clients[5:], 5):
        send(sock, "stop", k)
        busy.append(msgpack.unpackb(sock.recv_multipart()[1]))
    assert [(r["id"], r["error"]["code"]) for r in busy] == [(5, P.BUSY), (6, P.BUSY)]
    estop = clients[5]
    send(estop, "estop", 99)  # the bound never applies to the e-stop
    assert reply_id(estop) == (b"", 99)
    many = dealer(ctx, srv.endpoint)
    many.send_multipart([b"", msgpack.packb({"cmd": "status"}), *[b"x" * 1000] * 500])
    assert msgpack.unpackb(many.recv_multipart()[1])["error"]["code"] == P.BAD_REQUEST
    daemon.release["start"].set()
    assert [reply_id(sock)[1] for sock in clients[:5]] == [0, 1, 2, 3, 4]
    for sock in (*clients, many):
        sock.close(0)


def test_a_flood_from_many_connections_is_held_to_the_request_budget(daemon):
    """40 connections (each its own client name) ask for `status` again as soon as answered, and one
    more pipelines 200 under 200 names: together they are served at most the shared budget (a
    second's worth plus the refill; a status costs 3 units), the one connection at most its own
    whatever names it sends, the rest get BUSY, held 0.2 s (a connection asking once answered gets
    at most one refusal per 0.2 s; refusals pipelined behind a held one go with it), while another
    client's heartbeats and e-stops all get their normal replies. Upper bounds from the budget's
    arithmetic: a loaded machine only serves fewer."""
    t0 = time.monotonic()
    budget = RequestBudget(100.0, 50.0)
    srv = CommandServer(daemon, "tcp://127.0.0.1:*", poll_ms=10, budget=budget, busy_hold_s=0.2)
    srv.start()
    ctx = zmq.Context()
    flood = {dealer(ctx, srv.endpoint): msgpack.packb({"cmd": "status", "client": f"flood-{k}"})
             for k in range(40)}
    names = dealer(ctx, srv.endpoint)
    for k in range(200):
        names.send_multipart([b"", msgpack.packb({"cmd": "status", "client": f"name-{k}"})])
    codes, named, beats = Counter(), Counter(), []
    alone = time.monotonic() + 0.5  # alone first: the shared budget would serve 33, its connection's 16
    while names.poll(max(1, round((alone - time.monotonic()) * 1e3))):
        reply = msgpack.unpackb(names.recv_multipart()[1])
        named["ok" if reply["ok"] else reply["error"]["code"]] += 1
    for sock, frame in flood.items():
        sock.send_multipart([b"", frame])
    poller = zmq.Poller()
    for sock in (*flood, names):
        poller.register(sock, zmq.POLLIN)
    hmi = ctx.socket(zmq.REQ)
    hmi.setsockopt(zmq.RCVTIMEO, 3000)
    hmi.connect(srv.endpoint)
    end = next_beat = time.monotonic() + 1.5
    while (now := time.monotonic()) < end:
        for sock, _ in poller.poll(10):
            reply = msgpack.unpackb(sock.recv_multipart()[1])
            (named if sock is names else codes)["ok" if reply["ok"] else reply["error"]["code"]] += 1
            if sock is not names:
                sock.send_multipart([b"", flood[sock]])
        if now >= next_beat - 1.5:  # the well-behaved client: a heartbeat and an e-stop every 50 ms
            next_beat += 0.05
            for cmd in ("heartbeat", "estop"):
                hmi.send(msgpack.packb({"cmd": cmd, "client": "hmi"}))
                beats.append(msgpack.unpackb(hmi.recv()))
    elapsed = time.monotonic() - t0
    srv.stop()
    for sock in (*flood, names, hmi):
        sock.close(0)
    assert beats and all(r["ok"] for r in beats), [r for r in beats if not r["ok"]][:3]
    heartbeats = len(beats) // 2
    assert 3 * (codes["ok"] + named["ok"]) + heartbeats <= 100 + 100 * elapsed, (codes, named, heartbeats)
    assert 3 * named["ok"] <= 50 + 50 * elapsed  # 200 names, one connection: one connection's budget
    assert set(codes) == set(named) == {"ok", P.BUSY}
    assert codes[P.BUSY] <= len(flood) * (elapsed / 0.2 + 1)  # held: none is refused more often
    assert srv.stats()["budget"]["refused"]["global"] > 0


def test_stop_is_not_held_by_a_reply_nobody_can_take_any_more(blocking):
    """A worker that finishes a request after the receiving thread has stopped drops its reply: a
    PUSH without its peer blocks, and under a flood this held SIGTERM for the 2 s join (then a
    "did not stop" warning)."""
    daemon, srv, ctx = blocking
    sock = dealer(ctx, srv.endpoint)
    send(sock, "get_config", 1)
    assert daemon.blocked["get_config"].wait(3)
    threading.Timer(0.3, daemon.release["get_config"].set).start()  # after the receiving thread ended
    t0 = time.monotonic()
    srv.stop()  # RuntimeError if a worker is still alive after 2 s
    assert time.monotonic() - t0 < 1.5
    sock.close(0)


def test_the_lease_holders_heartbeats_pass_a_flood_of_heartbeats(daemon):
    """Keepalives may spend the whole shared budget, so a flood of heartbeats from other connections
    can empty it; the connection whose requests carry the valid lease token is still served (the
    budget's debt is bounded at one second's worth), another connection's beat is refused."""
    lease = LeaseManager(30.0)
    token = lease.acquire("hmi", None, None)["token"]
    srv = CommandServer(daemon, "tcp://127.0.0.1:*", poll_ms=10, lease=lease,
                        budget=RequestBudget(50.0, 500.0), busy_hold_s=0.0)
    srv.start()
    ctx = zmq.Context()
    holder = dealer(ctx, srv.endpoint)
    beat = msgpack.packb({"cmd": "heartbeat", "client": "hmi", "lease": token})
    holder.send_multipart([b"", beat])
    assert msgpack.unpackb(holder.recv_multipart()[1])["ok"]  # from now on its connection is protected
    flood = [dealer(ctx, srv.endpoint) for _ in range(20)]
    for sock in flood:
        for _ in range(20):
            sock.send_multipart([b"", msgpack.packb({"cmd": "heartbeat", "client": "flood"})])
    codes = Counter("ok" if r["ok"] else r["error"]["code"]
                    for r in (msgpack.unpackb(sock.recv_multipart()[1]) for sock in flood for _ in range(20)))
    assert codes[P.BUSY] >= 400 - 50 - 50 * 5  # 400 beats against a 50 units/s budget (5 s generous)
    for _ in range(50):
        holder.send_multipart([b"", beat])
    assert all(msgpack.unpackb(holder.recv_multipart()[1])["ok"] for _ in range(50))
    outsider = dealer(ctx, srv.endpoint)
    outsider.send_multipart([b"", msgpack.packb({"cmd": "heartbeat", "client": "outsider"})])
    assert msgpack.unpackb(outsider.recv_multipart()[1])["error"]["code"] == P.BUSY
    srv.stop()
    for sock in (holder, *flood, outsider):
        sock.close(0)
    ctx.destroy(linger=0)


# ------------------------------------------------------------------ the e-stop datagram endpoint


class StuckDaemon(FakeDaemon):
    """A FakeDaemon whose `heartbeat` blocks until released: answered by the command server's
    receiving thread itself, so while it blocks, nothing on the command socket is read, e-stops
    included. `estop` blocks too while `hold_estop` is set (a latch the RT loop is slow to take)."""

    def __init__(self):
        super().__init__()
        self.release = threading.Event()
        self.stuck = threading.Event()
        self.hold_estop = threading.Event()
        self.estop_released = threading.Event()

    def handle(self, req):
        if req.cmd == "heartbeat":
            self.stuck.set()
            assert self.release.wait(10)
        if req.cmd == "estop" and self.hold_estop.is_set():
            assert self.estop_released.wait(10)
        return super().handle(req)


@pytest.fixture
def stuck():
    daemon = StuckDaemon()
    srv = CommandServer(daemon, "tcp://127.0.0.1:*", poll_ms=10)
    srv.start()
    datagrams = server_module.EstopDatagramServer(daemon, P.estop_endpoint_for(srv.endpoint))
    datagrams.start()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.settimeout(3.0)
    udp.connect(P.udp_address(datagrams.endpoint))
    ctx = zmq.Context()
    yield daemon, srv, datagrams, udp, ctx
    daemon.release.set()
    daemon.estop_released.set()
    udp.close()
    datagrams.stop()
    srv.stop()
    ctx.destroy(linger=0)


def datagram_call(udp, frame):
    udp.send(frame if isinstance(frame, bytes) else msgpack.packb(frame, use_bin_type=True))
    return msgpack.unpackb(udp.recv(65536), raw=False)


def test_the_estop_datagram_endpoint_sits_on_the_command_ports_number():
    assert P.estop_endpoint_for("tcp://127.0.0.1:5555") == "udp://127.0.0.1:5555"
    assert P.estop_endpoint_for("tcp://[::1]:6000") == "udp://[::1]:6000"
    for none in ("ipc:///tmp/x", "tcp://10.1.2.3:5555", "tcp://127.0.0.1:*"):
        assert P.estop_endpoint_for(none) is None
    beside = server_module.estop_datagram_endpoint
    assert beside("auto", "tcp://127.0.0.1:5555") == "udp://127.0.0.1:5555"
    assert beside("auto", "tcp://0.0.0.0:5555") == "udp://127.0.0.1:5555"  # no CURVE: this machine only
    assert beside("auto", "ipc:///tmp/c") is None
    assert beside("off", "tcp://127.0.0.1:5555") is None
    assert beside("udp://127.0.0.1:7000", "tcp://127.0.0.1:5555") == "udp://127.0.0.1:7000"


def test_an_estop_datagram_is_latched_while_the_command_socket_reads_nothing(stuck):
    """The command server's receiving thread is stuck (a keepalive whose handler blocks): its socket's
    e-stop goes unanswered, the datagram's is latched and answered, with its kernel arrival time."""
    daemon, srv, datagrams, udp, ctx = stuck
    blocker = dealer(ctx, srv.endpoint)
    send(blocker, "heartbeat", 1)
    assert daemon.stuck.wait(3)
    queued = dealer(ctx, srv.endpoint)
    send(queued, "estop", 2)
    assert not queued.poll(200)  # nothing on the command socket is read now, its e-stop included
    sent = time.monotonic()
    reply = datagram_call(udp, {"cmd": "estop", "id": 9, "client": "panel", "args": {"reason": "stuck"}})
    assert reply["ok"] and reply["id"] == 9 and reply["result"]["mode"] == "ESTOP"
    (request,) = [r for r in daemon.handled if r.cmd == "estop"]
    assert request.args == {"reason": "stuck"} and request.client == "panel"
    assert request.peer.startswith("127.0.0.1:")
    assert sent - 1.0 < request.received <= time.monotonic()  # the kernel's stamp, on time.monotonic
    assert datagrams.stats()["estops"] == 1 and srv.stats()["urgent"] == 0
    daemon.release.set()  # the command socket's own e-stop is answered once its thread is free
    assert queued.poll(3000) and msgpack.unpackb(queued.recv_multipart()[1])["ok"]


@pytest.mark.parametrize("frame", [
    {"cmd": "status", "id": 4},
    {"cmd": "enable", "id": 4},
    {"cmd": "reset", "id": 4, "args": {"pose": "rest"}},
    {"cmd": "start", "id": 4, "args": {"task": "circle"}},
    b"\xc1garbage",
    msgpack.packb([1, 2, 3]),
    msgpack.packb("estop"),
    b"",
])
def test_the_estop_datagram_endpoint_refuses_anything_else_in_one_line(stuck, frame):
    daemon, srv, datagrams, udp, _ = stuck
    daemon.mode = S.MODE_ENABLED
    reply = datagram_call(udp, frame)
    assert not reply["ok"] and reply["error"]["code"] == P.BAD_REQUEST
    assert "\n" not in reply["error"]["message"] and "only estop" in reply["error"]["message"]
    assert reply["id"] == (4 if isinstance(frame, dict) else None)
    assert daemon.handled == [] and daemon.mode == S.MODE_ENABLED  # nothing ran, nothing changed
    assert datagrams.stats()["refused"] == {P.BAD_REQUEST: 1}


@pytest.mark.parametrize("frame, code", [
    ({"cmd": "estop", "id": 4, "args": {"reason": 5}}, P.BAD_ARGS),
    ({"cmd": "estop", "id": 4, "bogus": 1}, P.BAD_REQUEST),
    ({"cmd": "estop", "id": 4, "args": {"reason": "x" * 200}, "pad": "y" * 3000}, P.TOO_LARGE),
])
def test_an_estop_datagram_with_a_bad_rest_still_stops_and_says_what_was_wrong(stuck, frame, code):
    daemon, _, datagrams, udp, _ = stuck
    daemon.mode = S.MODE_RUNNING
    reply = datagram_call(udp, frame)
    assert not reply["ok"] and reply["error"]["code"] == code and reply["id"] == 4
    message = reply["error"]["message"]
    assert "latched anyway (mode ESTOP)" in message and "\n" not in message
    (request,) = daemon.handled
    assert request.cmd == "estop" and request.args == {} and daemon.mode == S.MODE_ESTOP
    assert datagrams.stats()["refused"] == {code: 1} and datagrams.stats()["estops"] == 1


def wait_for(predicate, timeout=3.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline
        time.sleep(0.005)


def test_a_garbage_flood_on_the_estop_endpoint_is_dropped_in_the_kernel_and_an_estop_still_latches(
        stuck, monkeypatch):
    """Refusals beyond the error-reply rate are discarded unread; the first such discard puts the
    e-stop-only filter on the socket, so the kernel drops the rest of the flood before it is queued
    (the thread sees none of it) while e-stops pass; after ESTOP_FLOOD_HOLD_S refusals are answered
    again."""
    monkeypatch.setattr(server_module, "ESTOP_FLOOD_HOLD_S", 1.0)
    daemon, _, datagrams, udp, _ = stuck
    flood = 200
    for k in range(flood):
        udp.send(b"\xc1 %d" % k)
    wait_for(lambda: datagrams.stats()["flood_filter_on"])
    time.sleep(0.1)  # what was queued before the filter went on is read (and discarded) meanwhile
    stats = datagrams.stats()
    assert stats["floods"] == 1 and stats["flood_filter_on"]
    answered, seen = stats["refused"][P.BAD_REQUEST], stats["datagrams"]
    assert stats["unanswered"] == seen - answered > 0  # beyond the error-reply rate: discarded unread
    assert answered <= server_module.ESTOP_ERROR_BURST + 10 and seen <= flood  # (+ refills while sending)
    for k in range(100):  # while the filter is on, the kernel drops these: never read, never answered
        udp.send(msgpack.packb({"cmd": "status", "id": k}))
    udp.send(msgpack.packb({"cmd": "estop", "id": 77}))
    replies = []
    while not replies or not replies[-1]["ok"]:
        replies.append(msgpack.unpackb(udp.recv(65536), raw=False))
    assert replies[-1]["id"] == 77 and daemon.mode == S.MODE_ESTOP
    assert len(replies) - 1 == answered  # the replies before it: the flood's first refusals, no status
    assert datagrams.stats()["datagrams"] == seen + 1 and datagrams.stats()["estops"] == 1
    wait_for(lambda: not datagrams.stats()["flood_filter_on"], 1.0 + 1.0)  # the poll's wake-up: 50 ms
    reply = datagram_call(udp, {"cmd": "status", "id": 5})  # off again: refusals answered
    assert reply["id"] == 5 and reply["error"]["code"] == P.BAD_REQUEST


def test_the_estop_only_filter_keeps_estops_and_drops_everything_else():
    """The BPF program alone, on a plain UDP socket: what `estop_arrival_k` counts as an e-stop (a
    fixmap beginning with cmd = "estop") passes; other commands, garbage, short and empty datagrams,
    and an e-stop that is not a map do not."""
    program = server_module.estop_only_filter()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    rx.setsockopt(socket.SOL_SOCKET, server_module.SO_ATTACH_FILTER,
                  bytes(server_module._SockFprog(len(program), program)))
    kept = [msgpack.packb({"cmd": "estop"}),
            msgpack.packb({"cmd": "estop", "id": 3, "args": {"reason": "x"}})]
    dropped = [msgpack.packb({"cmd": "status"}), msgpack.packb({"id": 1, "cmd": "estop"}), b"\xc1garbage",
               b"", b"\x81", msgpack.packb(["estop"]), msgpack.packb({"cmd": "estopX"})[:-1]]
    for frame in dropped + kept:
        tx.sendto(frame, rx.getsockname())
    received = []
    with contextlib.suppress(socket.timeout):
        while True:
            received.append(rx.recv(65536))
    rx.close()
    tx.close()
    assert received == kept


def test_estop_datagrams_waiting_behind_a_slow_latch_are_each_latched_and_answered(stuck):
    daemon, _, datagrams, udp, _ = stuck
    daemon.hold_estop.set()  # the first latch takes long; three more e-stops arrive meanwhile
    udp.send(msgpack.packb({"cmd": "estop", "id": 1}))
    deadline = time.monotonic() + 3
    while not daemon.handled and time.monotonic() < deadline:
        time.sleep(0.005)
    others = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    for k, s in enumerate(others, 2):
        s.settimeout(3.0)
        s.connect(P.udp_address(datagrams.endpoint))
        s.send(msgpack.packb({"cmd": "estop", "id": k, "args": {"reason": f"panel {k}"}}))
    daemon.estop_released.set()
    assert msgpack.unpackb(udp.recv(65536))["id"] == 1
    replies = [msgpack.unpackb(s.recv(65536), raw=False) for s in others]
    for s in others:
        s.close()
    assert [r["id"] for r in replies] == [2, 3, 4] and all(r["ok"] for r in replies)
    assert [r.args.get("reason") for r in daemon.handled] == [None, "panel 2", "panel 3", "panel 4"]
    assert datagrams.stats()["estops"] == 4


def test_a_busy_estop_port_raises_in_the_caller(stuck):
    _, _, datagrams, _, _ = stuck
    again = server_module.EstopDatagramServer(FakeDaemon(), datagrams.endpoint)
    with pytest.raises(server_module.BindError, match="cannot bind udp://127.0.0.1:"):
        again.start()


class FlagWatchingDaemon(FakeDaemon):
    """Records, for each e-stop, whether the cycle's flag was already set when the handler ran."""

    def __init__(self, state):
        super().__init__()
        self.state = state
        self.flag_at_handle = []

    def handle(self, req):
        self.flag_at_handle.append(float(self.state[2]))
        return super().handle(req)


def test_with_the_daemons_flag_the_thread_sets_it_before_python_sees_the_datagram():
    """`EstopFlag`: the compiled wait sets the cycle's flag on a datagram that begins with cmd =
    estop and notes the e-stops taken and the cycle then; an e-stop with `cmd` later in its map
    takes the handler's path (flag not set beforehand); other datagrams never set it."""
    state = np.zeros(8)
    state[5], state[1] = 3.0, 1234.0  # e-stops taken so far, the cycle counter
    daemon = FlagWatchingDaemon(state)
    datagrams = server_module.EstopDatagramServer(daemon, "udp://127.0.0.1:0", poll_s=0.01,
                                                  flag=server_module.EstopFlag(state, 2, 5, 1))
    datagrams.start()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.settimeout(3.0)
    udp.connect(P.udp_address(datagrams.endpoint))
    try:
        assert datagram_call(udp, {"cmd": "status", "id": 1})["error"]["code"] == P.BAD_REQUEST
        assert state[2] == 0.0  # not an e-stop: the flag stays clear
        before = time.monotonic()
        assert datagram_call(udp, {"cmd": "estop", "id": 2})["ok"]
        assert daemon.flag_at_handle == [1.0]
        (request,) = daemon.handled
        taken, cycle, flagged = request.preflagged
        assert (taken, cycle) == (3.0, 1234) and before <= flagged <= time.monotonic()
        assert request.received <= flagged
        state[2] = 0.0
        assert datagram_call(udp, {"id": 3, "cmd": "estop"})["ok"]  # valid, but cmd is not first
        assert daemon.flag_at_handle == [1.0, 0.0] and daemon.handled[1].preflagged is None
    finally:
        udp.close()
        datagrams.stop()


def test_random_datagrams_never_reach_the_handler_unless_their_cmd_is_estop(stuck):
    """Random bytes, maps with every command name, and mutations of a valid e-stop (bytes cut,
    flipped, appended): every datagram is read and counted, the thread survives, and the handler
    sees an e-stop exactly for those whose `cmd` the peek reads as estop."""
    daemon, _, datagrams, udp, _ = stuck
    datagrams._estop_only = None  # every datagram must be read here: no kernel filter in a flood
    rng = np.random.default_rng(14)
    valid = msgpack.packb({"cmd": "estop", "id": 1, "client": "fuzz", "args": {"reason": "r"}})
    frames = [rng.bytes(int(rng.integers(1, 64))) for _ in range(100)]
    frames += [msgpack.packb({"cmd": cmd, "id": k}) for k, cmd in enumerate(P.COMMANDS)]
    for _ in range(150):
        frame = bytearray(valid)
        k = int(rng.integers(0, len(frame)))
        op = rng.integers(0, 3)
        if op == 0:
            frame = frame[:k]
        elif op == 1:
            frame[k] ^= 1 << int(rng.integers(0, 8))
        else:
            frame += rng.bytes(int(rng.integers(1, 16)))
        frames.append(bytes(frame))
    frames = [f for f in frames if f]
    estops = sum(P.peek_request(f)[0] == "estop" for f in frames)
    for frame in frames:
        udp.send(frame)
        time.sleep(0.0005)  # within the socket's queue; the count below needs no datagram lost
    deadline = time.monotonic() + 10
    while datagrams.stats()["datagrams"] < len(frames) and time.monotonic() < deadline:
        time.sleep(0.01)
    stats = datagrams.stats()
    assert stats["datagrams"] == len(frames) and datagrams.running
    first_entry = sum(0x81 <= f[0] <= 0x8F and f[1:11] == b"\xa3cmd\xa5estop" for f in frames)
    # those beginning with cmd = estop always reach the handler; an e-stop with cmd later does while
    # the error-reply rate lets non-e-stop-looking datagrams through
    assert 0 < first_entry <= stats["estops"] <= estops and {r.cmd for r in daemon.handled} == {"estop"}
    assert stats["unanswered"] + sum(stats["refused"].values()) >= len(frames) - estops
