"""Hostile clients against the real daemon, each a separate process (`python -m itbot.hostile`): what
they send is bounded and costs the well-behaved clients nothing. Behaviour only, with generous margins;
the figures (RSS growth, telemetry pauses, e-stop latency) are `itbot bench hostile`'s
(docs/RELIABILITY.md section 7)."""

import json
import os
import resource
import signal
import subprocess
import sys
import time

import msgpack
import pytest
import zmq
from daemon_process import Daemon, assert_gap_free, children, plant_children, running

from hmi.client import Client
from itbot.bench_hostile import rss_mb
from wire.protocol import estop_endpoint_for

pytestmark = pytest.mark.slow

CONFIG = """[robot]
mounting = "horizontal"
[safety]
missed_deadlines = 100000
watchdog_gap = 2.0
[daemon]
max_connections = 32
"""
MARGIN_MB = 100.0  # generous: the bench measures a few MB
# SIGTERM to exit: 0.2-0.4 s measured on 2 loaded cores; before the builder was ended first, a build
# in flight held it for the control worker's 2 s join plus the builder's 0.5 s exit wait (2.9 s
# measured), so this bound tells the two apart with room for a loaded CI machine
SIGTERM_BOUND_S = 2.0
BUDGET = 100.0  # units/s, all connections together (a get_config costs 10)
BUDGET_CONFIG = CONFIG.replace("max_connections = 32", f"""request_budget = {BUDGET}
connection_budget = 50.0
busy_hold_s = 0.2""")


@pytest.fixture(scope="module")
def d(tmp_path_factory):
    daemon = Daemon(tmp_path_factory.mktemp("hostile"), config=CONFIG)
    daemon.wait_ready()
    daemon.telemetry.wait_for(10)
    yield daemon
    daemon.terminate()


def attack(*argv):
    proc = subprocess.Popen([sys.executable, "-m", "itbot.hostile", *argv], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def under(d, seconds, *argv):
    """Run an attack for `seconds`; the daemon's largest RSS growth (MB) meanwhile."""
    base = rss_mb(d.proc.pid)
    proc = attack(*argv)
    peak, end = base, time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            peak = max(peak, rss_mb(d.proc.pid))
            time.sleep(0.005)
    finally:
        proc.kill()
        proc.wait()
    return peak - base


def test_a_huge_subscription_and_subscription_floods_are_bounded(d):
    seq0 = d.status()["seq"]
    cuts0 = d.status()["connections"]["cuts"].get("max_received_bytes", 0)
    assert under(d, 1.5, "subscribe-big", d.tel, "16") < MARGIN_MB  # dropped by ZeroMQ unread
    assert under(d, 2.0, "subscribe-flood", d.tel, "200000", "distinct") < MARGIN_MB
    s = d.status()
    assert s["connections"]["cuts"]["max_received_bytes"] > cuts0  # the flooder, cut (again on reconnect)
    assert s["telemetry"]["subscriptions_ignored"] > 0  # topics matching nothing were never registered
    rows = d.telemetry.until(s["seq"])
    assert_gap_free(rows[rows[:, 0] >= seq0])  # the other subscribers lost nothing


def test_a_multipart_request_growing_without_end_is_cut(d):
    cuts0 = d.status()["connections"]["cuts"].get("pending_bytes", 0)
    assert under(d, 4.0, "multipart", d.cmd, "256", "255") < MARGIN_MB
    s = d.status()
    assert s["connections"]["cuts"]["pending_bytes"] > cuts0 and s["running"]


def test_idle_connections_beyond_the_cap_are_cut_and_a_new_client_gets_in(d):
    # 100 stays within ZeroMQ's listen backlog (ZMQ_BACKLOG 100): beyond it the kernel drops SYNs and
    # the attacker's retries come 1, 2, 4, 8 ... s later, so how many arrive within the wait would
    # depend on the machine's load, not on the daemon (`itbot bench hostile` opens 1,100)
    proc = attack("connections", d.cmd, "100")
    try:
        deadline = time.monotonic() + 30.0
        while (s := d.status())["connections"]["cuts"].get("max_connections", 0) < 100 - 32 - 8:
            assert time.monotonic() < deadline, s["connections"]
            time.sleep(0.2)
        # a new connection (the test's own REQ socket was reconnected) is served
        assert s["connections"]["open"]["commands"] <= 32 + 8  # the cap, plus what arrived in the last look
        d._new_req()
        assert d.status()["running"]
        with Client(d.cmd, timeout=5.0) as panel:  # the e-stop datagram needs no connection at all
            assert panel.estop("connections held")["mode"] == "ESTOP"
    finally:
        proc.kill()
        proc.wait()


def test_a_flood_on_the_estop_port_is_refused_and_its_estops_still_latch(d):
    """Garbage and another command's requests sent to the e-stop datagram port as fast as one socket
    sends them: all refused, none executed, and an HMI's e-stop sent meanwhile is latched there."""
    before = d.status()
    floods = [attack("datagram-flood", estop_endpoint_for(d.cmd), kind) for kind in ("garbage", "status")]
    try:
        time.sleep(0.5)
        with Client(d.cmd, timeout=5.0) as panel:
            results = [panel.estop("during a flood") for _ in range(5)]
    finally:
        for proc in floods:
            proc.kill()
            proc.wait()
    after = d.status()
    assert all(r["mode"] == "ESTOP" for r in results) and after["mode"] == "ESTOP"
    datagrams = after["estop_datagrams"]
    assert datagrams["estops"] - before["estop_datagrams"]["estops"] >= 5  # (resends count too)
    assert datagrams["refused"]["BAD_REQUEST"] > 0 and datagrams["unanswered"] > 0  # the rate held
    assert datagrams["floods"] >= 1  # and then the kernel dropped the rest
    assert after["commands"]["urgent"] == before["commands"]["urgent"]  # none fell back to the command socket
    assert after["running"]


def test_too_few_descriptors_for_the_connection_limits_refuses_to_start(tmp_path):
    config = tmp_path / "rt.toml"
    config.write_text(CONFIG)
    r = subprocess.run([sys.executable, "-m", "itbot", "rt", "--config", str(config), "--duration", "1"],
                       capture_output=True, text=True, timeout=120,
                       preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64)))
    lines = [line for line in r.stderr.splitlines() if "error" in line]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "RLIMIT_NOFILE 64" in lines[0] and "ulimit -n" in lines[0]


def test_the_telemetry_socket_stays_answering_after_the_attacks(d):
    sub = d.ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"itbot/state")
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(d.tel)
    assert sub.poll(3000)  # a new subscriber is served
    sub.close(0)


def sigterm(d):
    """Seconds from SIGTERM to the daemon's exit (status 0), and no child process left."""
    kids = children(d.proc.pid)
    t0 = time.monotonic()
    d.proc.send_signal(signal.SIGTERM)
    rc = d.proc.wait(30)
    elapsed = time.monotonic() - t0
    d.close()
    assert rc == 0, d.output()
    time.sleep(0.2)
    assert not [pid for pid in kids if running(pid)]
    return elapsed


def test_a_request_flood_is_held_to_the_budget_and_sigterm_still_ends_it_at_once(tmp_path):
    """100 connections, each its own client name, ask for get_config again as soon as answered: at
    most the budget's worth is served (its second's worth plus the refill; a get_config costs 10
    units), the rest is BUSY, held 0.2 s; another client's heartbeats and e-stops all get their
    normal replies meanwhile; SIGTERM during the flood ends the daemon within the bound."""
    d = Daemon(tmp_path, config=BUDGET_CONFIG)
    d.wait_ready()
    assert d.ok("get_config")["limits"]["request_budget"] == BUDGET
    proc = attack("requests", d.cmd, "100", "get_config")
    t0 = time.monotonic()
    replies = []
    with Client(d.cmd, timeout=5.0) as panel:  # its e-stops go as datagrams
        while time.monotonic() < t0 + 3.0:
            for cmd in ("heartbeat", "estop"):
                replies.append(d.call(cmd))
            replies.append({"ok": panel.estop()["mode"] == "ESTOP"})
            time.sleep(0.05)
    datagrams = d.status()["estop_datagrams"]
    assert datagrams["estops"] >= len(replies) // 3 and datagrams["refused"] == {}  # (resends count too)
    exit_s = sigterm(d)
    elapsed = time.monotonic() - t0
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    flood = json.loads(out.split("replies", 1)[1])
    assert all(r["ok"] for r in replies), [r for r in replies if not r["ok"]][:3]
    assert 10 * flood.get("ok", 0) <= BUDGET + BUDGET * elapsed, flood
    assert flood["BUSY"] > 0 and flood["BUSY"] <= 100 * (elapsed / 0.2 + 1), flood
    assert exit_s < SIGTERM_BOUND_S


def test_sigterm_during_a_task_build_ends_the_build_and_the_daemon_at_once(tmp_path):
    """A build that does not end (the builder process stopped with SIGSTOP: a stand-in for a 900 s
    task's build on a loaded machine) does not hold SIGTERM: the daemon kills the builder first."""
    d = Daemon(tmp_path, config=CONFIG)
    d.wait_ready()
    d.ok("enable")
    d.wait_mode("ENABLED")
    builder = set(children(d.proc.pid)) - set(plant_children(d.proc.pid))
    assert len(builder) == 1
    os.kill(builder.pop(), signal.SIGSTOP)
    client = d.ctx.socket(zmq.DEALER)
    client.setsockopt(zmq.LINGER, 0)
    client.connect(d.cmd)
    client.send_multipart([b"", msgpack.packb({"cmd": "home", "id": 1})])
    time.sleep(0.5)
    assert not client.poll(0)  # still building
    client.close(0)
    assert sigterm(d) < SIGTERM_BOUND_S
