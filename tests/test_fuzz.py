"""Property-based fuzzing of the command socket of a running daemon subprocess (hypothesis).

Inputs: random msgpack values of every type (ext and timestamps included), request-shaped maps
with wrong shapes and valid-looking pieces, garbage bytes, truncated and padded frames, deep
nesting, oversized frames, a rapid-fire burst, and valid commands in invalid states. For every
input: the daemon answers with a well-formed reply (the one documented exception, a frame above the
1 MiB ZeroMQ limit, gets no reply and costs only that connection); a rejected request changes
nothing (status before and after compared); and over the whole run the 1 kHz telemetry has no gap.
After an accepted state change the harness brings the daemon back to IDLE (estop + reset) so that
nothing moves on its own between two comparisons. The number of inputs is printed at the end and
reported in docs/RELIABILITY.md.
"""

import msgpack
import numpy as np
import pytest
import zmq
from daemon_process import PHYSICS, Daemon, assert_gap_free
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import PLANTS, plant_class
from rtd.faults import DAEMON_FAULTS
from wire.protocol import COMMANDS, ERROR_CODES, MAX_REQUEST_BYTES, decode_reply

pytestmark = pytest.mark.slow

CONFIG = PHYSICS + """
[safety]
missed_deadlines = 100000
watchdog_gap = 2.0
silence_cycles = 100
heartbeat_timeout = 60.0
[daemon]
request_budget = 1000000.0
connection_budget = 1000000.0
[security]
rate_limit = 1000000.0
rate_burst = 1000000
"""
TRIED = {"inputs": 0, "rejected": 0, "accepted": 0, "no_reply": 0}
EXAMPLES = 1500  # per hypothesis test; three of them


class Harness:
    """The daemon, a fuzz REQ socket, and the state fingerprint that a rejected request must keep."""

    def __init__(self, daemon):
        self.d = daemon
        self.fuzz = None
        self.new_socket()
        self.baseline = self.fingerprint()

    def new_socket(self):
        if self.fuzz is not None:
            self.fuzz.close(0)
        self.fuzz = self.d.ctx.socket(zmq.REQ)
        self.fuzz.setsockopt(zmq.LINGER, 0)
        self.fuzz.connect(self.d.cmd)

    def fingerprint(self):
        s = self.d.status()
        return (s["mode"], s["fault"], s["faults_total"], s["estop"]["count"], s["gains"], s["controller"],
                s["controller_label"], s["task"], s["heartbeat"]["armed"], s["lease"]["holder"])

    def send(self, frame, expect_reply=True):
        """One input; returns the decoded reply (None when no reply is expected and none came)."""
        TRIED["inputs"] += 1
        self.fuzz.send(frame)
        if not self.fuzz.poll(5000 if expect_reply else 1500):
            assert not expect_reply, f"no reply to {frame[:80]!r}"
            TRIED["no_reply"] += 1
            self.new_socket()
            return None
        reply = decode_reply(self.fuzz.recv())  # raises on a malformed reply
        if reply.ok:
            TRIED["accepted"] += 1
            self.normalise(reply.result)
        else:
            TRIED["rejected"] += 1
            assert reply.code in ERROR_CODES and reply.code != "INTERNAL", reply
            assert self.fingerprint() == self.baseline, (frame[:200], reply)
        return reply

    def normalise(self, result):
        """After an accepted request: back to IDLE, deadman disarmed, lease released."""
        d = self.d
        if isinstance(result, dict) and isinstance(result.get("token"), str):
            d.call("lease", {"action": "release"}, lease=result["token"])
        if d.status()["heartbeat"]["armed"]:
            d.ok("heartbeat", {"deadman": "disarm"})
        if d.status()["mode"] != "IDLE":
            d.ok("estop")
            d.ok("reset")
            d.wait_mode("IDLE")
        self.baseline = self.fingerprint()


@pytest.fixture(scope="module")
def h(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("fuzz"), config=CONFIG)
    d.wait_ready()
    d.telemetry.wait_for(10)
    harness = Harness(d)
    first = d.status()["seq"]
    yield harness
    last = d.status()["seq"]
    rows = d.telemetry.until(last)
    assert_gap_free(rows[(rows[:, 0] >= first) & (rows[:, 0] <= last)])  # the whole fuzz run, no gap
    s = d.status()
    assert s["telemetry"]["overrun_samples"] == 0 and s["running"]
    print(f"\n[fuzz] inputs tried: {TRIED}; telemetry {last - first} cycles without a gap")
    harness.fuzz.close(0)
    d.terminate()


# ------------------------------------------------------------------ strategies

ints = st.integers(min_value=-(2**63), max_value=2**64 - 1)  # what msgpack can encode
keys = st.none() | st.booleans() | ints | st.floats(allow_nan=False) | st.text(max_size=12) \
    | st.binary(max_size=12)
scalars = keys | st.floats() | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8)) \
    | st.builds(msgpack.Timestamp, st.integers(0, 2**33), st.integers(0, 999_999_999))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(keys, inner, max_size=4), max_leaves=20)
names = sorted({n for c in COMMANDS.values() for n in c.args})
fault_names = {*DAEMON_FAULTS, *(f for kind in PLANTS for f in plant_class(kind).FAULTS)}
words = sorted({*COMMANDS, *fault_names, "simple", "hold", "joint-move", "tuned", "paper", "fbc",
                "fbc_dfk", "acquire", "release", "arm", "disarm", "Simple", ""})
plausible = st.sampled_from(words) | st.lists(st.floats() | st.integers(-10, 10**7), max_size=3) \
    | st.integers(-5, 10**6) | st.dictionaries(st.from_regex(r"[a-z_]{1,10}", fullmatch=True),
                                             st.floats() | ints | st.text(max_size=5), max_size=3) \
    | values
arguments = st.dictionaries(st.sampled_from(names) | st.text(max_size=8), plausible, max_size=3) | values
requests = st.fixed_dictionaries(
    {"cmd": st.sampled_from(sorted(COMMANDS)) | st.text(max_size=12) | values},
    optional={"args": arguments, "id": ints | values, "lease": st.text(max_size=30) | values, "extra": values,
              "client": st.from_regex(r"[a-z]{1,8}", fullmatch=True) | values})


def pack(obj):
    return msgpack.packb(obj, use_bin_type=True)


FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ------------------------------------------------------------------ properties


@FUZZ
@given(obj=values)
def test_any_msgpack_value_is_answered_and_changes_nothing_if_rejected(h, obj):
    h.send(pack(obj))


@FUZZ
@given(req=requests)
def test_request_shaped_maps_are_answered_and_change_nothing_if_rejected(h, req):
    h.send(pack(req))


@FUZZ
@given(frame=st.binary(max_size=300) | st.builds(lambda r, cut: pack(r)[:cut], requests, st.integers(0, 40))
       | st.builds(lambda r, tail: pack(r) + tail, requests, st.binary(min_size=1, max_size=8)))
def test_garbage_truncated_and_padded_frames_are_answered(h, frame):
    h.send(frame)


def test_deep_nesting_and_large_frames(h):
    for depth in (100, 1000, 30000):
        assert h.send(b"\x91" * depth + b"\xc0").code in ("BAD_MSGPACK", "NOT_A_MAP")  # nested arrays
        assert not h.send(b"\x81\xa1a" * depth + b"\xc0").ok  # nested maps
    assert h.send(pack({"cmd": "status", "args": {"x": "y" * MAX_REQUEST_BYTES}})).code == "TOO_LARGE"
    assert h.send(b"\x00" * (16 * MAX_REQUEST_BYTES + 1), expect_reply=False) is None  # the 1 MiB limit
    assert h.send(pack({"cmd": "status"})).ok  # a new connection is served at once
    assert h.fingerprint() == h.baseline


def test_valid_commands_in_invalid_states_are_refused_and_change_nothing(h):
    d = h.d
    for cmd in ("disable", "stop", "reset"):
        assert h.send(pack({"cmd": cmd})).code == "INVALID_STATE"  # IDLE
    assert h.send(pack({"cmd": "start", "args": {"task": "simple"}})).code == "INVALID_STATE"
    d.wait_ready()
    d.ok("enable")
    d.wait_mode("ENABLED")
    h.baseline = h.fingerprint()
    for cmd, args in (("enable", None), ("reset", None), ("stop", None)):
        assert h.send(pack({"cmd": cmd, **({"args": args} if args else {})})).code == "INVALID_STATE"
    d.ok("estop")
    h.baseline = h.fingerprint()
    for cmd in ("enable", "disable", "stop"):
        assert h.send(pack({"cmd": cmd})).code == "INVALID_STATE"  # ESTOP
    assert h.send(pack({"cmd": "set_controller", "args": {"kind": "fbc"}})).code == "INVALID_STATE"
    assert h.send(pack({"cmd": "inject_fault", "args": {"fault": "nan"}})).code == "REJECTED"  # not enabled
    h.normalise(None)


def test_rapid_fire_burst_is_answered_in_order(h):
    """2000 requests pipelined on a DEALER without waiting for replies: every one is answered, in
    order, and the RT loop keeps its cycle stream (checked by the fixture)."""
    d = h.d
    dealer = d.ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.setsockopt(zmq.SNDHWM, 0)
    dealer.setsockopt(zmq.RCVHWM, 0)
    dealer.connect(d.cmd)
    frames = [pack({"cmd": ("status", "heartbeat", "enablex", "stop")[i % 4], "id": i}) for i in range(2000)]
    for f in frames:
        dealer.send_multipart([b"", f])
    TRIED["inputs"] += len(frames)
    ids = []
    while len(ids) < len(frames):
        assert dealer.poll(10000), f"only {len(ids)} replies"
        empty, raw = dealer.recv_multipart()
        ids.append(decode_reply(raw).id)
    dealer.close(0)
    assert ids == list(range(len(frames)))
    assert h.fingerprint() == h.baseline
    assert np.all(np.diff(d.telemetry.array()[-500:, 0]) == 1)
