"""Security: loopback by default, CURVE with an allow-list, the control lease, per-client rate limits,
key generation (docs/RELIABILITY.md, docs/PROTOCOL.md section 8)."""

import errno
import os
import shutil
import socket
import stat
import subprocess
import sys
import time

import msgpack
import pytest
import zmq
from daemon_process import PHYSICS, Collector, Daemon, free_port, req_socket

from hmi.client import Client, DaemonError, NoDaemonError
from rtd.config import ConfigError, DaemonConfig, SecurityConfig, check_exposure, parse_config
from rtd.security import (
    REFUSED_CONNECTION,
    REFUSED_GLOBAL,
    AllowList,
    LeaseManager,
    RateLimiter,
    RequestBudget,
    SecurityError,
    generate_keys,
    load_server_keys,
    start_authenticator,
)
from rtd.server import CommandServer
from wire import protocol as P
from wire.protocol import NOT_CONTROLLER, REVOKED, ProtocolError


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


# ------------------------------------------------------------------ units


def test_lease_one_holder_renewal_expiry_release_and_key_binding():
    clock = Clock()
    lease = LeaseManager(1.0, clock)
    lease.check(None, None)  # nobody holds it: every command is allowed
    token = lease.acquire("therapist", None, None)["token"]
    with pytest.raises(ProtocolError) as exc:
        lease.check(None, None)
    assert exc.value.code == NOT_CONTROLLER and "therapist" in exc.value.message
    with pytest.raises(ProtocolError):
        lease.acquire("intruder", "forged", None)
    with pytest.raises(ProtocolError):
        lease.release("forged", None)
    lease.check(token, None)
    assert lease.acquire("therapist", token, None)["token"] == token  # acquire again = renew
    clock.t = 0.9
    lease.touch(token, None)  # any request with the token renews
    clock.t = 1.8
    lease.check(token, None)
    assert lease.view(token, None)["yours"] and not lease.view(None, None)["yours"]
    clock.t = 2.95  # 1.05 s after the last renewal: gone
    lease.check(None, None)
    assert lease.snapshot()["holder"] is None and lease.expired == 1
    keyed = lease.acquire("remote", None, "KEY-A")["token"]
    with pytest.raises(ProtocolError):
        lease.check(keyed, "KEY-B")  # a token is bound to the CURVE key that acquired it
    assert lease.release(keyed, "KEY-A")["released"]
    assert not lease.release(None, None)["released"]
    lease.acquire("remote", None, "KEY-A")
    lease.drop_unless(lambda user: user == "KEY-A")  # still allowed: kept
    assert lease.snapshot()["holder"] == "remote"
    lease.drop_unless(lambda user: False)  # its key revoked: control is free at once
    assert lease.snapshot()["holder"] is None and lease.snapshot()["revoked"] == 1
    lease.acquire("local", None, None)
    lease.drop_unless(lambda user: False)  # a lease without a CURVE key is never "revoked"
    assert lease.snapshot()["holder"] == "local"


def test_rate_limiter_bursts_refills_and_keeps_clients_apart():
    clock = Clock()
    limiter = RateLimiter(10.0, 5, clock, max_buckets=3)
    assert [limiter.allow("a") for _ in range(6)] == [True] * 5 + [False]
    assert limiter.allow("b")  # another identity has its own bucket
    clock.t = 0.25  # 2.5 tokens back
    assert [limiter.allow("a") for _ in range(3)] == [True, True, False]
    for k in ("c", "d", "e"):
        limiter.allow(k)
    assert len(limiter._buckets) == 3 and limiter.limited == 2


def test_the_request_budget_weighs_requests_per_connection_and_for_all():
    """Units, not counts: a get_config (10) spends what 10 heartbeats do. One connection may take
    its own budget only; 100 connections together the shared one down to the keepalive reserve
    (a quarter), which only heartbeats and leases may spend; the lease holder's keepalives pass an
    empty shared bucket; the e-stop costs nothing, ever."""
    clock = Clock()
    budget = RequestBudget(100.0, 50.0, clock)
    assert [budget.admit(b"a", "get_config") for _ in range(6)] == [None] * 5 + [REFUSED_CONNECTION]
    assert budget.admit(b"a", "heartbeat") == REFUSED_CONNECTION  # its own flood spent its budget
    assert all(budget.admit(b"a", "estop") is None for _ in range(1000))
    # shared: 50 left; other connections' get_config may take it down to 25 + its cost only
    served = [budget.admit(b"c%d" % k, "get_config") for k in range(100)]
    assert served.count(None) == 2 and served.count(REFUSED_GLOBAL) == 98  # 50 -> 30, then below 25 + 10
    assert all(budget.admit(b"hb", "heartbeat") is None for _ in range(30))  # the 30 units left
    assert budget.admit(b"hb", "heartbeat") == REFUSED_GLOBAL  # the reserve is spent too (30 units)
    assert budget.admit(b"holder", "heartbeat", protected=True) is None  # the active client's beat passes
    assert budget.admit(b"holder", "status", protected=True) == REFUSED_GLOBAL  # protection: keepalives only
    clock.t = 1.0  # a second later both buckets are full again (one second's worth)
    assert budget.admit(b"a", "get_config") is None and budget.admit(b"x", "get_config") is None
    assert budget.stats()["refused"] == {"connection": 2, "global": 100}
    with pytest.raises(ValueError):
        RequestBudget(5.0, 50.0)  # below one get_config


def test_non_loopback_endpoints_need_curve_keys(tmp_path):
    with pytest.raises(ConfigError, match="reachable from other hosts.*CURVE"):
        check_exposure(DaemonConfig(command_endpoint="tcp://0.0.0.0:5555"), SecurityConfig())
    with pytest.raises(ConfigError, match="telemetry_endpoint"):
        parse_config({"daemon": {"telemetry_endpoint": "tcp://*:5556"}})
    with pytest.raises(ConfigError, match="go together"):
        parse_config({"security": {"server_secret_key": "k"}})
    curve = SecurityConfig(server_secret_key="s", allowed_clients="d")
    check_exposure(DaemonConfig(command_endpoint="tcp://0.0.0.0:5555"), curve)  # allowed with keys
    check_exposure(DaemonConfig(command_endpoint="ipc:///tmp/x"), SecurityConfig())


def test_key_files_are_checked(tmp_path):
    public, secret = generate_keys(tmp_path, "server")
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600 and stat.S_IMODE(public.stat().st_mode) == 0o644
    with pytest.raises(SecurityError, match="exists already"):
        generate_keys(tmp_path, "server")
    allowed = tmp_path / "allowed"
    with pytest.raises(SecurityError, match="not a directory"):
        load_server_keys(secret, allowed)
    allowed.mkdir()
    with pytest.raises(SecurityError, match="no client public key"):
        load_server_keys(secret, allowed)
    generate_keys(allowed, "client")
    with pytest.raises(SecurityError, match="holds no secret"):
        load_server_keys(public, allowed)
    os.chmod(secret, 0o644)
    with pytest.raises(SecurityError, match="readable by others"):
        load_server_keys(secret, allowed)
    os.chmod(secret, 0o600)
    assert load_server_keys(secret, allowed).allowed.directory == str(allowed)


def test_allow_list_follows_its_directory(tmp_path):
    """Keys added, removed or replaced are seen at the next recheck (not before); a file that is no
    certificate is skipped without locking the others out; a vanished directory admits nobody."""
    clock = Clock()
    folder = tmp_path / "allowed"
    folder.mkdir()
    alice = zmq.auth.load_certificate(generate_keys(folder, "alice")[0])[0].decode()
    bob_pub, _ = generate_keys(tmp_path, "bob")
    bob = zmq.auth.load_certificate(bob_pub)[0].decode()
    allowed = AllowList(folder, recheck_s=0.5, clock=clock)
    assert allowed.permits(alice) and not allowed.permits(bob) and not allowed.permits(None)
    shutil.copy(bob_pub, folder)
    assert not allowed.permits(bob)  # not rechecked yet
    clock.t = 0.5
    assert allowed.permits(bob) and allowed.revocations == 0
    alice_file = (folder / "alice.key").read_bytes()
    (folder / "alice.key").unlink()
    (folder / "junk.key").write_text("not a certificate")
    clock.t = 1.0
    assert not allowed.permits(alice) and allowed.permits(bob)
    assert allowed.snapshot() == {"keys": 1, "revocations": 1, "transient_failures": 0}
    bob_file = folder / "bob.key"
    bob_file.write_bytes(alice_file)  # replaced in place: now it holds alice's key
    os.utime(bob_file, ns=(bob_file.stat().st_atime_ns, bob_file.stat().st_mtime_ns + 10**9))  # the
    # kernel's file clock ticks in ms: a rewrite in the same tick as the copy would look unchanged
    clock.t = 1.5
    assert allowed.permits(alice) and not allowed.permits(bob) and allowed.revocations == 2
    shutil.rmtree(folder)
    clock.t = 2.0
    assert not allowed.permits(alice) and allowed.snapshot()["keys"] == 0
    assert allowed.revocations == 3
    assert allowed.callback("*", alice.encode()) is False  # the ZAP hook asks the same list


EXHAUSTED = """
import os, resource, sys
from rtd.security import AllowList
folder = sys.argv[1]
t = [0.0]
allowed = AllowList(folder, recheck_s=0.5, clock=lambda: t[0])
keys = set(allowed.keys)
soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
resource.setrlimit(resource.RLIMIT_NOFILE, (64, hard))
held = []
try:
    while True:
        held.append(os.open(os.devnull, os.O_RDONLY))
except OSError as exc:
    print("exhausted", exc.errno, flush=True)
os.rename(os.path.join(folder, "bob.key"), os.path.join(folder, "bob.key.old"))  # a real change meanwhile
t[0] = 1.0
allowed.refresh()
print("kept", allowed.keys == keys, allowed.revocations, allowed.transient_failures, flush=True)
for fd in held:
    os.close(fd)
t[0] = 2.0
allowed.refresh()
print("after", len(allowed.keys), allowed.revocations, flush=True)
"""


def test_descriptor_exhaustion_never_revokes_a_key(tmp_path):
    """With every descriptor taken (EMFILE, as 1,100 idle connections did to the daemon), the
    allow-list cannot be read: the keys read last stay allowed and the read is retried; once
    descriptors are free again the real change (bob's key removed meanwhile) is seen."""
    folder = tmp_path / "allowed"
    for name in ("alice", "bob"):
        generate_keys(folder, name)
    out = subprocess.run([sys.executable, "-c", EXHAUSTED, str(folder)], capture_output=True, text=True,
                         timeout=60).stdout.split("\n")
    assert out[0] == f"exhausted {errno.EMFILE}"
    assert out[1] == "kept True 0 1"  # nothing revoked, one transient failure counted
    assert out[2] == "after 1 1"  # alice only: bob's removal is a real revocation


def _rt(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "itbot", "rt", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_daemon_refuses_a_non_loopback_endpoint_without_keys_and_binds_nothing():
    port = free_port()
    r = _rt("--command-endpoint", f"tcp://0.0.0.0:{port}")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "reachable from other hosts" in r.stderr and "itbot keys generate" in r.stderr
    with socket.socket() as s:
        s.bind(("0.0.0.0", port))  # nothing was bound


def test_keys_generate_writes_server_client_and_allow_list(tmp_path):
    run = [sys.executable, "-m", "itbot", "keys", "generate", "--dir", str(tmp_path / "k")]
    r = subprocess.run(run, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    k = tmp_path / "k"
    assert sorted(p.name for p in k.iterdir()) == ["allowed_clients", "client.key", "client.key_secret",
                                                   "server.key", "server.key_secret"]
    assert [p.name for p in (k / "allowed_clients").iterdir()] == ["client.key"]
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in k.glob("*.key_secret"))
    assert "server_secret_key" in r.stdout and "--client-key" in r.stdout
    r = subprocess.run([*run, "--name", "alice"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and (k / "allowed_clients" / "alice.key").is_file()
    r = subprocess.run(run, capture_output=True, text=True, timeout=60)  # never overwrites
    assert r.returncode == 2 and "exists already" in r.stderr


# ------------------------------------------------------------------ CURVE end to end


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    k = tmp_path_factory.mktemp("keys")
    generate_keys(k, "server")
    (k / "allowed").mkdir()
    generate_keys(k, "client")
    (k / "allowed" / "client.key").write_bytes((k / "client.key").read_bytes())
    generate_keys(k, "stranger")  # a valid key pair, not in the allow-list
    generate_keys(k, "alice")  # allowed, then revoked, in the revocation test
    return k


def _curve_opts(keys, name):
    from hmi.client import curve_options

    return curve_options(keys / "server.key", keys / f"{name}.key_secret")


def _curve_config(keys, allowed):
    return PHYSICS + (f'[security]\nserver_secret_key = "{keys / "server.key_secret"}"\n'
                      f'allowed_clients = "{allowed}"\n')


@pytest.mark.slow
def test_curve_admits_only_allow_listed_clients(tmp_path, keys):
    """CURVE forced on for a loopback endpoint: the allowed client gets commands and telemetry; an
    unknown key and a plain client get no service at all (no reply, no telemetry)."""
    d = Daemon(tmp_path, config=_curve_config(keys, keys / "allowed"), sockopts=_curve_opts(keys, "client"))
    try:
        d.wait_ready()
        assert d.status()["curve"] is True
        d.telemetry.wait_for(10)  # the allowed subscriber receives telemetry
        with Client(d.cmd, 2.0, server_key=keys / "server.key", client_key=keys / "client.key_secret") as c:
            c.acquire_lease()
            assert c.enable()["mode"] == "ENABLED"
            assert len(c.status()["lease"]["holder"]) > 0
        for opts in (_curve_opts(keys, "stranger"), {}):
            with Client(d.cmd, 1.0, sockopts=opts) as c, pytest.raises(NoDaemonError):
                c.status()
            sub = d.ctx.socket(zmq.SUB)
            for opt, value in opts.items():
                sub.setsockopt(opt, value)
            sub.setsockopt(zmq.SUBSCRIBE, b"")
            sub.connect(d.tel)
            assert not sub.poll(1000)  # not one message
            sub.close(0)
        key_args = ["--server-key", str(keys / "server.key"), "--client-key", str(keys / "client.key_secret")]
        r = subprocess.run([sys.executable, "-m", "itbot", "hmi", "status", "--endpoint", d.cmd, *key_args],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "mode" in r.stdout, r.stderr
    finally:
        d.close()


def _until(predicate, timeout=5.0):
    """Seconds until `predicate()` holds (AssertionError after `timeout`)."""
    start = time.monotonic()
    while not predicate():
        assert time.monotonic() - start < timeout, "condition not reached"
        time.sleep(0.02)
    return time.monotonic() - start


@pytest.mark.slow
def test_a_key_removed_from_the_allow_list_is_revoked_without_a_restart(tmp_path, keys):
    """alice holds the lease, with commands and telemetry connected, when her key file is deleted:
    within the recheck interval her commands get REVOKED but her e-stop is obeyed, her lease ends,
    her telemetry stops (the publisher rebinds, every subscriber authenticates again) while the other
    allowed client keeps both. Putting the file back admits her again."""
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    for name in ("client", "alice"):
        shutil.copy(keys / f"{name}.key", allowed)
    d = Daemon(tmp_path, config=_curve_config(keys, allowed), sockopts=_curve_opts(keys, "client"))
    alice_tel = Collector(d.ctx, d.tel, _curve_opts(keys, "alice"))
    alice = d.ctx.socket(zmq.REQ)
    for opt, value in {**_curve_opts(keys, "alice"), zmq.RCVTIMEO: 5000, zmq.LINGER: 0}.items():
        alice.setsockopt(opt, value)
    alice.connect(d.cmd)

    def alice_call(cmd, args=None):
        alice.send(msgpack.packb({"cmd": cmd, "client": "alice", **({"args": args} if args else {})}))
        return msgpack.unpackb(alice.recv())

    try:
        d.wait_ready()
        alice_tel.start()
        alice_tel.wait_for(100)
        assert alice_call("status")["ok"]
        assert d.status()["allow_list"] == {"keys": 2, "revocations": 0, "transient_failures": 0}
        assert alice_call("lease", {"action": "acquire"})["ok"]  # alice controls the robot
        assert d.error("enable") == NOT_CONTROLLER
        (allowed / "alice.key").unlink()
        delay = _until(lambda: not alice_call("status")["ok"])
        reply = alice_call("enable")
        assert reply["error"]["code"] == REVOKED and "allow-list" in reply["error"]["message"]
        assert delay < 1.5, delay  # recheck interval 0.5 s
        status = d.status()  # the other client is unaffected, and her lease has ended at once
        assert status["allow_list"] == {"keys": 1, "revocations": 1, "transient_failures": 0}
        assert status["mode"] == "IDLE"
        assert status["lease"]["holder"] is None and status["lease"]["revoked"] == 1
        assert d.ok("enable")["mode"] == "ENABLED"
        _until(lambda: d.status()["telemetry"]["rebinds"] == 1)
        seen = d.telemetry.rows[-1][0]
        d.telemetry.until(seen + 500)  # the allowed subscriber reconnected and streams again
        cut = len(alice_tel.rows)
        time.sleep(1.0)
        assert len(alice_tel.rows) == cut  # the revoked one gets nothing more
        assert alice_call("estop")["ok"]
        assert d.wait_mode("ESTOP")["estop"]["count"] == 1
        shutil.copy(keys / "alice.key", allowed)
        _until(lambda: alice_call("status")["ok"])
        again = Collector(d.ctx, d.tel, _curve_opts(keys, "alice"))  # libzmq may stop retrying a
        again.start()  # refused handshake (libzmq#3519): a re-admitted client connects anew
        again.wait_for(500, timeout=10)
        again.stop.set()
        again.join(2)
    finally:
        alice_tel.stop.set()
        alice_tel.join(2)
        alice.close(0)
        d.close()


# ------------------------------------------------------------------ lease and rate limits end to end


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    # the request budget lifted (tested on its own above): the rate limit is what these tests meet
    config = (PHYSICS + "[security]\nlease_timeout = 0.5\nrate_limit = 100.0\nrate_burst = 50\n"
              "[daemon]\nrequest_budget = 1e6\nconnection_budget = 1e6\n")
    d = Daemon(tmp_path_factory.mktemp("lease"), config=config)
    d.wait_ready()
    yield d
    d.terminate()


@pytest.mark.slow
def test_one_controller_at_a_time_and_the_estop_always_works(plain):
    d = plain
    hmi = [sys.executable, "-m", "itbot", "hmi", "--endpoint", d.cmd]
    with Client(d.cmd, 2.0, name="therapist") as a, Client(d.cmd, 2.0, name="intruder") as b:
        a.acquire_lease()
        beat = a.heartbeat_thread(period=0.1)  # renews the lease beyond its 0.5 s timeout
        try:
            a.enable()
            time.sleep(0.8)
            for command in (b.disable, b.acquire_lease, b.release_lease, lambda: b.set_gains(kp=(10, 10))):
                b.lease = "forged" if command == b.release_lease else None
                with pytest.raises(DaemonError) as exc:
                    command()
                assert exc.value.code == NOT_CONTROLLER, command
            b.lease = None
            assert b.status()["lease"]["holder"] == "therapist"
            assert b.get_config()["limits"]["lease_timeout_s"] == 0.5
            r = subprocess.run([*hmi, "disable"], capture_output=True, text=True, timeout=60)
            assert r.returncode == 1 and "NOT_CONTROLLER" in r.stderr and "therapist" in r.stderr
            assert b.estop("from anyone")["mode"] == "ESTOP"  # never needs the lease
            assert a.reset()["mode"] == "IDLE"
        finally:
            beat.stop()
        assert b.status()["lease"]["holder"] == "therapist"  # stopping the heartbeat does not release it
        time.sleep(0.7)  # no renewal for longer than lease_timeout: the lease is gone
        assert b.status()["lease"]["holder"] is None
        assert a.enable()["mode"] == "ENABLED"  # nobody holds a lease: anyone may command
        b.acquire_lease()
        with pytest.raises(DaemonError) as exc:
            a.disable()
        assert exc.value.code == NOT_CONTROLLER
    assert d.status()["lease"]["holder"] is None  # close() gave it back
    r = subprocess.run([*hmi, "status"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_rate_limit_per_client_and_never_for_the_estop(plain):
    """The per-client rate limit (RATE_LIMITED); the request budget is lifted in this daemon."""
    d = plain
    socks = []

    def call(cmd, client="flood", sock_index=0):
        while len(socks) <= sock_index:
            s = d.ctx.socket(zmq.REQ)
            s.setsockopt(zmq.LINGER, 0)
            s.connect(d.cmd)
            socks.append(s)
        req = socks[sock_index]
        req.send(msgpack.packb({"cmd": cmd, "client": client}))
        assert req.poll(5000)
        return msgpack.unpackb(req.recv())

    try:
        codes = [call("status") for _ in range(200)]
        limited = [r["error"]["code"] for r in codes if not r["ok"]]
        rate_limited = limited.count("RATE_LIMITED")
        assert rate_limited > 50 and set(limited) == {"RATE_LIMITED"}, limited
        assert all(call("estop")["ok"] for _ in range(100))  # the e-stop is never limited
        assert call("status", client="someone-else", sock_index=1)["ok"]  # buckets are per client
        time.sleep(0.3)
        assert call("status")["ok"]  # refilled at 100/s
    finally:
        for s in socks:  # an open socket would hold the context's term() at teardown
            s.close(0)
    d.ok("reset")
    assert d.status()["commands"]["by_code"]["RATE_LIMITED"] == rate_limited


class _Echo:
    def handle(self, req):
        return {"cmd": req.cmd}


def _statuses(sock, n):
    """Codes of `n` status requests in turn ("ok" or the error code)."""
    codes = []
    for _ in range(n):
        sock.send(msgpack.packb({"cmd": "status", "client": "t"}))
        reply = msgpack.unpackb(sock.recv(), raw=False)
        codes.append("ok" if reply["ok"] else reply["error"]["code"])
    return codes


def test_with_curve_the_request_budget_is_the_keys_and_a_reconnect_starts_none(tmp_path, keys):
    """With CURVE the request budget is charged to the client's key: a client that spends its budget
    and connects again (a new connection, a new routing identity) finds it still spent, as does a
    second connection of the same key, while another allowed key has its own. Without keys each
    connection has one. The budget's clock stands still (no refill), so the counts are its arithmetic:
    30 units a client, 10 status requests."""
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    for name in ("client", "alice"):
        shutil.copy(keys / f"{name}.key", allowed / f"{name}.key")
    curve = load_server_keys(keys / "server.key_secret", allowed)
    ctx = zmq.Context()
    auth = start_authenticator(ctx, curve)
    servers = {True: CommandServer(_Echo(), "tcp://127.0.0.1:*", context=ctx, curve=curve, poll_ms=10,
                                   budget=RequestBudget(1000.0, 30.0, lambda: 0.0), busy_hold_s=0.0),
               False: CommandServer(_Echo(), "tcp://127.0.0.1:*", context=ctx, poll_ms=10,
                                    budget=RequestBudget(1000.0, 30.0, lambda: 0.0), busy_hold_s=0.0)}
    socks = []

    def connect(srv, name=None):
        return req_socket(ctx, srv.endpoint, _curve_opts(keys, name) if name else None, socks)

    try:
        for srv in servers.values():
            srv.start()
        curved = servers[True]
        assert _statuses(connect(curved, "client"), 11) == ["ok"] * 10 + [P.BUSY]
        again = connect(curved, "client")  # reconnected: a new connection of the same key
        assert _statuses(again, 1) == [P.BUSY]
        again.send(msgpack.packb({"cmd": "estop"}))
        assert msgpack.unpackb(again.recv())["ok"]  # the e-stop is never charged
        assert _statuses(connect(curved, "alice"), 11) == ["ok"] * 10 + [P.BUSY]  # its own budget
        plain = servers[False]
        assert _statuses(connect(plain), 11) == ["ok"] * 10 + [P.BUSY]
        assert _statuses(connect(plain), 1) == ["ok"]  # no keys: a new connection, a new budget
        assert curved.stats()["budget"]["connections"] == 2  # tracked: one bucket per key
    finally:
        for sock in socks:
            sock.close(0)
        for srv in servers.values():
            srv.stop()
        auth.stop()
        ctx.term()
