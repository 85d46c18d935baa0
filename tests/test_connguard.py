"""The connection guard's cap under a flood (rtd.connguard): which connections it cuts, and that
a client connecting during a flood beyond the cap keeps its connection and is answered. Counts and
orders only: the request budget's clock stands still, so what it admits is its arithmetic."""

import time

import msgpack
import zmq
from daemon_process import req_socket
from zmq.utils.monitor import recv_monitor_message

from rtd.connguard import NEW_GRACE_S, ConnectionGuard, _Connection, cut_order
from rtd.security import RequestBudget
from rtd.server import CommandServer
from wire import protocol as P


def test_beyond_the_cap_idle_then_refused_then_young_then_the_newest_go_first():
    now = 100.0
    conns = {
        "half_open": _Connection(1, b"", since=10.0),  # never said anything
        "hmi": _Connection(2, b"", since=5.0, spoke=True),  # there first, within the budget
        "flood_old": _Connection(3, b"", since=20.0, spoke=True, refused=True),
        "flood_new": _Connection(4, b"", since=90.0, spoke=True, refused=True),
        "just_connected": _Connection(5, b"", since=now - NEW_GRACE_S / 2),  # its first request unread
        "newcomer": _Connection(6, b"", since=99.0, spoke=True),  # served, never refused
    }
    order = [next(k for k, c in conns.items() if c is conn) for conn in cut_order(conns.values(), now)]
    assert order == ["half_open", "flood_new", "flood_old", "just_connected", "newcomer", "hmi"]


class Handler:
    def handle(self, req):
        return {"cmd": req.cmd}


def _ask(sock, cmd):
    sock.send(msgpack.packb({"cmd": cmd, "client": "t"}))
    return msgpack.unpackb(sock.recv(), raw=False)


def test_a_client_connecting_during_a_flood_beyond_the_cap_is_answered_and_keeps_its_connection():
    """8 connections (the cap) spend the shared budget and are refused; a 9th connects and sends an
    e-stop: the guard cuts one of the refused connections, not the newcomer, whose e-stop and
    heartbeats (the keepalive reserve) are answered on the connection it opened."""
    cap = 8
    guard = ConnectionGuard(cap)
    budget = RequestBudget(30.0, 30.0, clock=lambda: 0.0)  # 30 units, never refilled: 7 status for all
    srv = CommandServer(Handler(), "tcp://127.0.0.1:*", poll_ms=10, budget=budget, busy_hold_s=0.0,
                        guard=guard)
    srv.start()
    guard.start()
    ctx = zmq.Context()
    socks = []
    try:
        flood = [req_socket(ctx, srv.endpoint, keep=socks) for _ in range(cap)]
        codes = [_ask(sock, "status").get("error", {}).get("code", "ok") for _ in range(2) for sock in flood]
        assert codes.count("ok") == 7 and codes.count(P.BUSY) == 9  # 30 -> 9 units: below 3 + the reserve
        while guard.stats()["refused"].get("commands", 0) < cap:  # the guard's next look marks them all
            time.sleep(0.01)
        newcomer = req_socket(ctx, srv.endpoint, keep=socks)
        monitor = newcomer.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        socks.insert(0, monitor)
        assert _ask(newcomer, "estop")["ok"]
        while guard.stats()["cuts"].get("max_connections", 0) < 1:
            time.sleep(0.01)
        assert all(_ask(newcomer, cmd)["ok"] for cmd in ("heartbeat", "estop", "heartbeat"))
        assert not monitor.poll(0), recv_monitor_message(monitor)  # never cut
    finally:
        for sock in socks:
            sock.close(0)
        guard.stop()
        srv.stop()
        ctx.term()
