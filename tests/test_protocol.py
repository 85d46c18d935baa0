"""Wire protocol: strict request decoding (fuzzed), replies, telemetry definitions, import hygiene."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from wire import protocol as P
from wire import state as S

DOC = Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md"

# --- strategies ---------------------------------------------------------------------------------
scalars = (st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20) | st.binary(max_size=20))
keys = st.text(max_size=10) | st.binary(max_size=5)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(keys, inner, max_size=4), max_leaves=25)
cmd_names = st.sampled_from(sorted(P.COMMANDS)) | st.text(max_size=12) | st.binary(max_size=5)
arg_names = st.sampled_from(sorted({a for c in P.COMMANDS.values() for a in c.args})) | keys
numbers = st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=True, allow_infinity=True) | st.booleans()
plausible = (numbers | st.lists(numbers, min_size=2, max_size=2)
             | st.sampled_from(["fbc", "fbc_dfk", "circle"])
             | st.dictionaries(st.sampled_from(["radius", "center", "Bad"]), values, max_size=3) | values)
request_like = st.fixed_dictionaries(
    {"cmd": cmd_names},
    optional={"id": st.integers(-(2**63), 2**64 - 1) | values,
              "args": st.dictionaries(arg_names, plausible, max_size=3) | values,
              "client": st.from_regex(r"[a-z0-9-]{1,8}", fullmatch=True) | values})
odd_keys = st.dictionaries(keys, values, min_size=1, max_size=2)


VALID = [
    {"cmd": "status"},
    {"cmd": "get_config", "id": 1},
    {"cmd": "heartbeat", "id": 2, "client": "hmi-1", "lease": "abc123"},
    {"cmd": "enable", "args": {}},
    {"cmd": "disable"},
    {"cmd": "start", "id": 3, "args": {"task": "circle", "params": {
        "radius": 0.05, "period_s": 4, "center": [0.1, 0.3], "repeat": True, "label": "warm-up",
        "waypoints": [[0.1, 0.3], [0.2, 0.3]], "shape": {"kind": "circle"}}}},
    {"cmd": "start", "args": {"task": "hold"}},
    {"cmd": "stop"},
    {"cmd": "estop", "args": {"reason": "patient pressed button"}},
    {"cmd": "estop"},
    {"cmd": "reset", "id": -5},
    {"cmd": "set_gains", "args": {"kp": [10, 18.0]}},
    {"cmd": "set_gains", "args": {"kp": [10.0, 10.0], "kd": [50.0, 75]}},
    {"cmd": "set_controller", "args": {"kind": "fbc_dfk", "preset": "paper", "covariances": "tuned"}},
    {"cmd": "start", "args": {"task": "joint-move", "params": {"q1_deg": "10", "elbow": "+1", "dwell": 0}}},
    {"cmd": "set_controller", "args": {"kind": "fbc"}},
]


def pack(obj):
    return msgpack.packb(obj, use_bin_type=True)


def decode_or_code(frame):
    """A Request, or the error code; any other exception fails the test."""
    try:
        return P.decode_request(frame)
    except P.ProtocolError as exc:
        assert exc.code in P.ERROR_CODES
        return exc.code


def contains_nonfinite(v):
    if isinstance(v, float):
        return not math.isfinite(v)
    if isinstance(v, list):
        return any(contains_nonfinite(x) for x in v)
    if isinstance(v, dict):
        return any(contains_nonfinite(x) for x in v.values())
    return False


# --- fuzzing ------------------------------------------------------------------------------------
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(values)
def test_any_msgpack_value_gives_request_or_protocol_error(value):
    out = decode_or_code(pack(value))
    if not isinstance(value, dict):
        assert out == P.NOT_A_MAP


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(request_like, st.none() | odd_keys)
def test_request_shaped_maps_are_validated(obj, extra):
    obj = {**(extra or {}), **obj}
    out = decode_or_code(pack(obj))
    if isinstance(out, P.Request):
        assert out.cmd in P.COMMANDS and obj["cmd"] == out.cmd
        assert set(obj) <= {"cmd", "id", "args", "client", "lease"}
        assert not contains_nonfinite(obj.get("args", {})), "non-finite number accepted"
        assert not isinstance(out.id, bool)
        assert out.id == obj.get("id")


def _matches_schema(value, arg):
    if arg.kind == "vec2":
        return len(value) == 2 and all(type(x) is float and arg.lo <= x <= arg.hi for x in value)
    if arg.kind == "choice":
        return value in arg.choices
    if arg.kind == "int":
        return type(value) is int and arg.lo <= value <= arg.hi
    if arg.kind == "number":
        return type(value) is float and math.isfinite(value) and arg.lo <= value <= arg.hi
    if arg.kind == "bool":
        return type(value) is bool
    if arg.kind == "name":
        return isinstance(value, str) and re.fullmatch(r"[a-z][a-z0-9_-]*", value) is not None
    if arg.kind == "text":
        return isinstance(value, str)
    if arg.kind == "params":
        return isinstance(value, dict) and not contains_nonfinite(value)
    raise AssertionError(arg.kind)


GOOD = {  # per argument kind, values that are often (not always) valid, to reach deep into the schema
    "vec2": st.lists(st.floats(-10, 2e6) | st.integers(-10, 2_000_000), min_size=1, max_size=3),
    "choice": st.sampled_from(["fbc", "fbc_dfk", "pid", "FBC", "acquire", "release", "stall", "nan", "rest",
                               "q1", "x", "on"]),
    "int": st.integers(-10, 2_000_000) | st.sampled_from([1, 2, 1.0, True]),
    "number": st.floats(-2.0, 2.0) | st.integers(-2, 2) | st.sampled_from([True, "0.1", math.nan, math.inf]),
    "bool": st.booleans() | st.sampled_from([0, 1, "true", None]),
    "name": st.from_regex(r"[a-z][a-z0-9_-]{0,70}", fullmatch=True) | st.sampled_from(["Circle", "", "-x"]),
    "text": st.text(max_size=300),
    "params": st.dictionaries(st.from_regex(r"[a-z]{1,6}", fullmatch=True) | keys, values, max_size=4),
}


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_every_accepted_argument_matches_its_schema(data):
    cmd = data.draw(st.sampled_from(sorted(P.COMMANDS)))
    spec = P.COMMANDS[cmd]
    args = {}
    for name, arg in spec.args.items():
        if data.draw(st.booleans()):
            args[name] = data.draw(GOOD[arg.kind] | plausible)
    if data.draw(st.booleans()):  # sometimes an argument of another command, or junk
        args.update(data.draw(st.dictionaries(arg_names, plausible, max_size=1)))
    out = decode_or_code(pack({"cmd": cmd, "args": args}))
    if isinstance(out, str):
        assert out == P.BAD_ARGS
        return
    spec = P.COMMANDS[cmd]
    assert set(out.args) == set(args) <= set(spec.args)
    assert all(n in out.args for n, a in spec.args.items() if a.required)
    for name, value in out.args.items():
        assert _matches_schema(value, spec.args[name]), (name, value)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_garbage_bytes_never_raise_anything_else(frame):
    decode_or_code(frame)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(VALID), st.binary(min_size=1, max_size=8))
def test_valid_request_with_trailing_bytes_is_bad_msgpack(obj, tail):
    assert decode_or_code(pack(obj) + tail) == P.BAD_MSGPACK


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(VALID), st.integers(min_value=1))
def test_truncated_valid_request_is_rejected(obj, cut):
    frame = pack(obj)
    assert isinstance(decode_or_code(frame[: max(0, len(frame) - cut)]), str)


def _paths(value, path=()):
    """Every position in a nested value where a scalar could be replaced."""
    yield path
    if isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, (*path, i))
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*path, k))


def _replace(value, path, new):
    if not path:
        return new
    head, rest = path[0], path[1:]
    copy = list(value) if isinstance(value, list) else dict(value)
    copy[head] = _replace(value[head], rest, new)
    return copy


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_nan_or_inf_anywhere_in_args_is_rejected(data):
    obj = data.draw(st.sampled_from([o for o in VALID if o.get("args")]))
    path = data.draw(st.sampled_from(list(_paths(obj["args"]))[1:]))
    bad = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    mutated = dict(obj, args=_replace(obj["args"], path, bad))
    assert decode_or_code(pack(mutated)) in (P.BAD_ARGS, P.BAD_REQUEST)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_bool_never_accepted_where_a_number_is_expected(data):
    obj = data.draw(st.sampled_from([o for o in VALID if o.get("args")]))
    numeric = [p for p in list(_paths(obj["args"]))[1:] if _is_number_at(obj["args"], p)]
    if not numeric:
        return
    path = data.draw(st.sampled_from(numeric))
    mutated = dict(obj, args=_replace(obj["args"], path, data.draw(st.booleans())))
    out = decode_or_code(pack(mutated))
    if isinstance(out, P.Request):  # only free-form task params may hold a bool, and keep it a bool
        assert obj["cmd"] == "start" and path[0] == "params"
    else:
        assert out == P.BAD_ARGS


def _is_number_at(value, path):
    for p in path:
        value = value[p]
    return isinstance(value, (int, float)) and not isinstance(value, bool)


# --- specific cases -----------------------------------------------------------------------------
@pytest.mark.parametrize("obj", VALID)
def test_valid_requests_decode(obj):
    req = P.decode_request(pack(obj))
    assert req.cmd == obj["cmd"] and req.id == obj.get("id")
    assert req.client == obj.get("client") and req.peer is None
    assert set(req.args) == set(obj.get("args", {}))


def test_numbers_are_normalised_to_float():
    req = P.decode_request(pack({"cmd": "set_gains", "args": {"kp": [10, 18]}}))
    assert req.args == {"kp": [10.0, 18.0]} and all(type(x) is float for x in req.args["kp"])


@pytest.mark.parametrize("obj, code", [
    ({"cmd": "status", "id": True}, P.BAD_REQUEST),
    ({"cmd": "status", "id": 1.0}, P.BAD_REQUEST),
    ({"cmd": "status", "id": "7"}, P.BAD_REQUEST),
    ({"cmd": b"status"}, P.BAD_REQUEST),
    ({b"cmd": "status"}, P.BAD_REQUEST),
    ({"id": 1}, P.BAD_REQUEST),
    ({"cmd": "status", "extra": 1}, P.BAD_REQUEST),
    ({"cmd": "status", "args": []}, P.BAD_ARGS),
    ({"cmd": "status", "args": None}, P.BAD_ARGS),
    ({"cmd": "status", "client": b"hmi"}, P.BAD_REQUEST),
    ({"cmd": "status", "client": "has space"}, P.BAD_REQUEST),
    ({"cmd": "launch"}, P.UNKNOWN_COMMAND),
    ({"cmd": "Status"}, P.UNKNOWN_COMMAND),
    ({"cmd": "status", "args": {"verbose": True}}, P.BAD_ARGS),
    ({"cmd": "start"}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": b"circle"}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "Circle"}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "-move"}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "circle", "params": {"move-time": 1}}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "x" * 65}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "circle", "params": [1, 2]}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "circle", "params": {"r": b"\x00"}}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "circle", "params": {"r": None}}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "circle", "params": {"Bad Key": 1}}}, P.BAD_ARGS),
    ({"cmd": "start", "args": {"task": "circle", "params": {"a": [[[[[1]]]]]}}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {"kp": [10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {"kp": [10.0, 10.0, 10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {"kp": [-1.0, 10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {"kp": [1e7, 10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {"kp": [True, 10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {"kp": ["10", 10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {"kd": [math.nan, 10.0]}}, P.BAD_ARGS),
    ({"cmd": "set_gains", "args": {"kd": [10.0, math.inf]}}, P.BAD_ARGS),
    ({"cmd": "set_controller", "args": {"kind": "pid"}}, P.BAD_ARGS),
    ({"cmd": "set_controller", "args": {"kind": b"fbc"}}, P.BAD_ARGS),
    ({"cmd": "estop", "args": {"reason": 3}}, P.BAD_ARGS),
    ({"cmd": "estop", "args": {"reason": "x" * 300}}, P.BAD_ARGS),
])
def test_invalid_requests_get_the_right_code(obj, code):
    assert decode_or_code(pack(obj)) == code


def test_error_carries_the_request_id_when_it_was_readable():
    with pytest.raises(P.ProtocolError) as info:
        P.decode_request(pack({"cmd": "set_gains", "id": 42, "args": {"kp": [math.nan, 1.0]}}))
    assert info.value.code == P.BAD_ARGS and info.value.id == 42
    with pytest.raises(P.ProtocolError) as info:
        P.decode_request(pack({"cmd": "nope", "id": 7}))
    assert info.value.code == P.UNKNOWN_COMMAND and info.value.id == 7


@pytest.mark.parametrize("frame", [
    b"",
    b"\xc1",  # reserved type byte
    pack(msgpack.ExtType(5, b"abc")),
    pack({"cmd": "status", "args": {"x": msgpack.ExtType(1, b"")}}),
    pack({"cmd": "status", "id": msgpack.Timestamp(1, 0)}),
    b"\x81\xa3cmd\xc7\x00\x05",  # zero-length ext as a value
    b"\x82\xa3cmd\xa6status\xa3cmd\xa5estop",  # duplicate key: two parsers could disagree
    b"\x81\xa3cmd\xa2\xff\xfe",  # invalid UTF-8
    b"\x81\x01\xa6status",  # int map key
    b"\xdd\xff\xff\xff\xff",  # array header claiming 4 G elements
    b"\xdf\xff\xff\xff\xff",  # map header claiming 4 G entries
    b"\xdb\xff\xff\xff\xff",  # str header claiming 4 GB
    b"\x91" * 5000 + b"\xc0",  # nesting beyond the unpacker stack
])
def test_malformed_frames_are_bad_msgpack(frame):
    assert decode_or_code(frame) == P.BAD_MSGPACK


def test_deep_nesting_within_msgpack_limits_is_rejected_without_recursion_error():
    frame = b"\x82\xa3cmd\xa5start\xa4args\x82\xa4task\xa1a\xa6params\x81\xa1a" + b"\x91" * 900 + b"\x01"
    assert decode_or_code(frame) == P.BAD_ARGS


def test_oversized_frames_are_too_large_before_decoding():
    big = pack({"cmd": "start", "args": {"task": "a", "params": {"w": [0.0] * 20_000}}})
    assert len(big) > P.MAX_REQUEST_BYTES
    assert decode_or_code(big) == P.TOO_LARGE
    assert decode_or_code(b"\xff" * (P.MAX_REQUEST_BYTES + 1)) == P.TOO_LARGE
    assert P.decode_request(big, max_bytes=len(big)).cmd == "start"


# --- encoding -----------------------------------------------------------------------------------
def test_reply_roundtrip():
    ok = P.decode_reply(P.encode_reply_ok(5, {"mode": "IDLE", "v": (1, 2)}))
    assert ok == P.Reply(True, 5, {"mode": "IDLE", "v": [1, 2]})
    assert ok.unwrap() == {"mode": "IDLE", "v": [1, 2]}
    err = P.decode_reply(P.encode_reply_error(None, P.INVALID_STATE, "not in IDLE"))
    assert (err.ok, err.id, err.code, err.message) == (False, None, P.INVALID_STATE, "not in IDLE")
    with pytest.raises(P.ProtocolError) as info:
        err.unwrap()
    assert info.value.code == P.INVALID_STATE
    raw = msgpack.unpackb(P.encode_reply_ok(None))
    assert raw == {"ok": True, "id": None, "result": None}


def test_encode_request_roundtrips_through_decode():
    frame = P.encode_request("start", {"task": "circle", "params": {"c": (0.1, 0.3)}}, id=9, client="hmi")
    req = P.decode_request(frame)
    assert (req.cmd, req.id, req.client, req.args["params"]["c"]) == ("start", 9, "hmi", [0.1, 0.3])


def test_encoders_refuse_non_plain_values_and_unknown_codes():
    with pytest.raises(TypeError):
        P.encode_reply_ok(1, {"blob": b"\x00"})
    with pytest.raises(TypeError):
        P.encode_reply_ok(1, {1: "int key"})
    with pytest.raises(TypeError):
        P.encode_reply_ok(1, object())
    with pytest.raises(ValueError):
        P.encode_reply_error(1, "WHATEVER", "x")
    with pytest.raises(ValueError):
        P.ProtocolError("WHATEVER", "x")


class _Arrayish:
    def tolist(self):
        return [1.5, 2.5]


def test_to_plain_converts_array_likes():
    assert P.to_plain({"a": _Arrayish(), "b": (1, None, True)}) == {"a": [1.5, 2.5], "b": [1, None, True]}


@pytest.mark.parametrize("frame", [
    b"\xc1", pack([1]), pack({"ok": 1, "id": 1}), pack({"ok": True}),
    pack({"ok": False, "id": 1, "error": {"code": "NOPE", "message": "x"}}),
    pack({"ok": False, "id": 1, "error": {"code": [1], "message": "x"}}),
    pack({"ok": False, "id": 1, "error": "boom"}),
])
def test_decode_reply_rejects_malformed_replies(frame):
    with pytest.raises(P.ProtocolError) as info:
        P.decode_reply(frame)
    assert info.value.code == P.BAD_MESSAGE


# --- telemetry definitions ----------------------------------------------------------------------
def test_state_layout_is_contiguous_and_covers_required_keys():
    required = {"t", "seq", "q", "q_ref", "q_hat", "dq_hat", "d_hat", "tau", "mode"}
    keys = [f.key for f in S.STATE_FIELDS]
    assert required <= set(keys) and len(keys) == len(set(keys))
    offset = 0
    for f in S.STATE_FIELDS:
        assert S.STATE_OFFSETS[f.key] == offset and f.width in (1, 2) and f.unit
        offset += f.width
    assert offset == S.STATE_WIDTH
    assert S.STATE_INT_KEYS <= {f.key for f in S.STATE_FIELDS if f.width == 1}


def test_mode_codes_are_distinct_and_named():
    assert sorted(S.MODE_NAMES) == list(range(len(S.MODE_NAMES)))
    assert {"IDLE", "ENABLED", "RUNNING", "STOPPING", "FAULT", "ESTOP", "FREE_DRIVE"} == set(S.MODE_CODES)
    assert all(set(c.modes) <= set(S.MODE_NAMES) for c in P.COMMANDS.values())
    assert not P.COMMANDS["estop"].needs_lease and P.COMMANDS["estop"].modes == S.ANY_MODE


def test_decode_state_and_status():
    batch = [{"t": 0.001, "seq": 1, "q": [0.0, 0.1]}, {"t": 0.002, "seq": 2}]
    assert P.decode_state(pack(batch)) == batch
    assert P.decode_status(pack({"mode": "IDLE"})) == {"mode": "IDLE"}
    for bad in (pack({"t": 0, "seq": 1}), pack([{"t": 0}]), pack([{"t": 0, "seq": 1.0}]), b"\xc1"):
        with pytest.raises(P.ProtocolError):
            P.decode_state(bad)
    with pytest.raises(P.ProtocolError):
        P.decode_status(pack([1]))


def test_seq_tracker_counts_gaps_and_backwards_steps():
    tr = P.SeqTracker()
    assert [tr.update(s) for s in (0, 1, 2, 5, 6, 10, 10, 3)] == [0, 0, 0, 2, 0, 3, 0, 0]
    assert (tr.received, tr.gaps, tr.missing, tr.backwards, tr.last) == (8, 2, 5, 2, 3)


@pytest.mark.parametrize("endpoint, local", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.0.0.2:*", True), ("tcp://localhost:5555", True),
    ("tcp://[::1]:5555", True), ("ipc:///tmp/itbot", True), ("inproc://x", True),
    ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False), ("tcp://192.168.1.5:5555", False),
    ("tcp://eth0:5555", False), ("pgm://x", False), ("127.0.0.1:5555", False),
])
def test_only_loopback_endpoints_count_as_local(endpoint, local):
    assert P.is_local_endpoint(endpoint) is local


def test_protocol_imports_neither_numba_nor_numpy():
    code = "import sys, wire.protocol; print(sorted({'numba', 'numpy', 'zmq'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "[]"


def test_protocol_doc_covers_every_command_error_code_and_field():
    text = DOC.read_text()
    assert re.search(rf"version\W+{P.PROTOCOL_VERSION}\b", text, re.IGNORECASE)
    for name in [*P.COMMANDS, *P.ERROR_CODES, *S.MODE_CODES, *(f.key for f in S.STATE_FIELDS)]:
        assert f"`{name}`" in text, name


def test_the_seq_tracker_tells_lost_samples_from_cycles_that_never_ran():
    """seq counts executed cycles, slot scheduled ones: a transport loss shows as missing seq with
    slot advancing alike, a stall as slot jumping ahead of a gap-free seq (issue 14: 12,851 of 30,000
    scheduled cycles ran and the recording still showed 0 gaps)."""
    t = P.SeqTracker()
    for seq, slot in ((0, 0), (1, 1), (2, 2), (5, 5), (6, 306), (7, 307), (9, 312)):
        t.update(seq, slot)
    assert (t.missing, t.gaps) == (3, 2)  # 3 and 4 lost, 8 lost
    assert (t.skipped, t.stalls) == (300 + 3, 2)  # slots 6..305 never ran; then of 308..311, three
    assert t.last_skipped == 3  # (the fourth ran seq 8, which was lost in transport)
    old = P.SeqTracker()  # a daemon without slot: only the gaps
    for seq in (0, 1, 4):
        old.update(seq)
    assert (old.missing, old.skipped) == (2, 0)
