"""The wire protocol between the RT daemon and its clients: commands, replies, telemetry fields.

Everything a client needs to talk to the daemon lives here and imports only msgpack and the standard
library, so the HMI (and any third-party tool) can use it without pulling in numba or numpy. The
daemon side (`rtd.server`, `rt_core.telemetry`) uses the same definitions, so the two cannot
drift apart. The normative description is docs/PROTOCOL.md.

Network input is untrusted: `decode_request` accepts only plain msgpack (no ext types, no object
construction, no duplicate keys, bounded sizes and nesting), checks every field against a per-command
schema and rejects NaN/inf and bool-as-int anywhere. Domain checks that need the robot model (task
parameters: `rt_core.tasks`; gains: `rt_core.control`) belong to the command handler, which runs
them before it changes any state.
"""

from __future__ import annotations

import ipaddress
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack

from wire.state import (
    ANY_MODE,
    MODE_ENABLED,
    MODE_ESTOP,
    MODE_FAULT,
    MODE_FREE_DRIVE,
    MODE_IDLE,
    MODE_RUNNING,
    MODE_STOPPING,
)

PROTOCOL_VERSION = 1

DEFAULT_COMMAND_ENDPOINT = "tcp://127.0.0.1:5555"
DEFAULT_TELEMETRY_ENDPOINT = "tcp://127.0.0.1:5556"
# Where the FPGA-sim process (`itbot fpga`, fpga_sim.process) listens and the `fpga` plant connects:
# stated here, beside the daemon's, so that the light `itbot fpga` parser needs no numba to show it.
DEFAULT_FPGA_ENDPOINT = "tcp://127.0.0.1:5557"
TOPIC_STATE = b"itbot/state"
TOPIC_STATUS = b"itbot/status"

MAX_REQUEST_BYTES = 64 * 1024  # larger request frames get a TOO_LARGE error reply
MAX_TELEMETRY_BYTES = 16 * 1024 * 1024  # client-side bound when decoding telemetry messages
MAX_PARAM_DEPTH = 4  # nesting allowed inside free-form task parameters
MAX_NAME_LEN = 64
MAX_TEXT_LEN = 256
MAX_MESSAGE_LEN = 500  # error messages are truncated to this many characters
GAIN_MAX = 1.0e6  # protocol-level sanity bound; rt_core.control enforces the real limits

# --- error codes (the "code" of an error reply) -------------------------------------------------
BAD_MSGPACK = "BAD_MSGPACK"  # not decodable as plain msgpack (garbage, ext types, trailing bytes, ...)
NOT_A_MAP = "NOT_A_MAP"  # decodable, but the top-level value is not a map
BAD_REQUEST = "BAD_REQUEST"  # a map, but not a request: missing/ill-typed cmd, id, args, unknown keys
UNKNOWN_COMMAND = "UNKNOWN_COMMAND"  # cmd is a string naming no command
BAD_ARGS = "BAD_ARGS"  # args do not match the command's schema, or fail the handler's domain checks
INVALID_STATE = "INVALID_STATE"  # well-formed, but not allowed in the daemon's current mode
REJECTED = "REJECTED"  # refused for another reason (e.g. an active fault still present on reset)
TOO_LARGE = "TOO_LARGE"  # the request frame exceeds the size limit
BUSY = "BUSY"  # the daemon cannot take the command now (e.g. a previous one is still pending)
TIMEOUT = "TIMEOUT"  # the RT loop did not acknowledge the command in time
NOT_CONTROLLER = "NOT_CONTROLLER"  # another client holds the control lease
REVOKED = "REVOKED"  # the client's CURVE key was removed from the allow-list after it connected
RATE_LIMITED = "RATE_LIMITED"  # the client exceeds its request rate
INTERNAL = "INTERNAL"  # a bug on the daemon side; the server keeps serving
ERROR_CODES = frozenset({
    BAD_MSGPACK, NOT_A_MAP, BAD_REQUEST, UNKNOWN_COMMAND, BAD_ARGS, INVALID_STATE, REJECTED, TOO_LARGE,
    BUSY, TIMEOUT, NOT_CONTROLLER, REVOKED, RATE_LIMITED, INTERNAL,
})
BAD_MESSAGE = "BAD_MESSAGE"  # client side only: a reply or telemetry message that breaks the protocol

_NAME_RE = re.compile(r"[a-z][a-z0-9_-]{0,63}")  # task and preset names: "joint-move", "paper-s3"
_KEY_RE = re.compile(r"[a-z][a-z0-9_]{0,63}")  # parameter names: "move_time"
_CLIENT_RE = re.compile(r"[A-Za-z0-9_.:@/-]{1,64}")
_TOP_LEVEL_KEYS = frozenset({"cmd", "id", "args", "client", "lease"})


class ProtocolError(Exception):
    """A request (or reply) that breaks the protocol; `code` is one of the error codes above."""

    def __init__(self, code: str, message: str, id: int | None = None) -> None:
        if code not in ERROR_CODES and code != BAD_MESSAGE:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message[:MAX_MESSAGE_LEN]
        self.id = id


# --- command schemas ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Arg:
    """One argument of a command.

    kind: "name" (lower-case name: letters, digits, "_" and "-"), "text" (free string), "choice"
    (one of `choices`), "int" (an integer in [lo, hi]; not bool, not float), "number" (a finite
    number in [lo, hi], converted to float; not bool), "bool" (true or false),
    "vec2" (list of exactly two numbers in [lo, hi], converted to float),
    "params" (free-form map, checked for plainness and finiteness only; its meaning is the
    handler's business).
    """

    kind: str
    required: bool = False
    lo: float = -math.inf
    hi: float = math.inf
    choices: tuple[str, ...] = ()
    doc: str = ""


@dataclass(frozen=True)
class CommandSpec:
    """A command's arguments and the daemon modes it is expected to be accepted in.

    `modes` is the protocol's expectation, the daemon's state machine is the authority.
    `needs_lease` marks the commands that need the control lease's token while a client holds it
    (docs/PROTOCOL.md section 8); e-stop never does.
    """

    name: str
    doc: str
    modes: tuple[int, ...] = ANY_MODE
    args: Mapping[str, Arg] = field(default_factory=dict)
    require_one_of: tuple[str, ...] = ()
    needs_lease: bool = True


_GAIN = dict(lo=0.0, hi=GAIN_MAX)
THERAPY_MODE_NAMES = ("passive", "assist", "resistive", "free")  # rt_core.therapy.THERAPY_MODES + free-drive
COMMANDS: dict[str, CommandSpec] = {c.name: c for c in (
    CommandSpec("status", "daemon mode, faults, controller, task and loop statistics", needs_lease=False),
    CommandSpec("get_config", "parameters, controller configuration, endpoints and limits",
                needs_lease=False),
    CommandSpec("heartbeat", "liveness check; deadman=arm arms the daemon's deadman, which every later "
                "heartbeat refreshes (HEARTBEAT_LOST fault when one is late); with the lease token it renews "
                "the control lease",
                args={"deadman": Arg("choice", choices=("arm", "disarm"),
                                     doc="arm or disarm the deadman (timeout: [safety] heartbeat_timeout)")},
                needs_lease=False),
    CommandSpec("lease", "acquire (or renew) the control lease, returning its token, or release it",
                args={"action": Arg("choice", required=True, choices=("acquire", "release"))},
                needs_lease=False),
    CommandSpec("enable", "enable the drives and hold the current position; the holding brakes open once "
                "the torque is on (the reply waits for that)", (MODE_IDLE,),
                {"recovery": Arg("bool", doc="enable an arm outside its soft joint limits in recovery "
                                 "mode: only motion back towards the range")}),
    CommandSpec("disable", "disable the drives (torque off)", (MODE_ENABLED,)),
    CommandSpec("start", "start a task; its parameters are validated before the mode changes",
                (MODE_ENABLED,),
                {"task": Arg("name", required=True, doc="task name (rt_core.tasks)"),
                 "params": Arg("params", doc="task parameters (rt_core.tasks validates them)"),
                 "therapy": Arg("params", doc="the task's therapy mode, as the therapy command's arguments "
                                "{mode, bound, damping, force} (mode passive, assist or resistive); absent: "
                                "the mode in force")}),
    CommandSpec("free_drive", "free-drive (therapist) mode: on from ENABLED (gravity- and friction-"
                "compensated, low impedance: the arm follows the hand, speed and workspace limits still "
                "enforced), off back to ENABLED holding where the arm is", (MODE_ENABLED, MODE_FREE_DRIVE),
                {"action": Arg("choice", required=True, choices=("on", "off"))}),
    CommandSpec("therapy", "therapy mode: passive tracking, assist-as-needed, resistive, or free "
                "(free-drive, from ENABLED only); passive/assist/resistive switch bumplessly, also while a "
                "task runs (docs/THERAPY.md section 4)",
                (MODE_IDLE, MODE_ENABLED, MODE_RUNNING, MODE_STOPPING, MODE_FREE_DRIVE),
                {"mode": Arg("choice", required=True, choices=THERAPY_MODE_NAMES),
                 "bound": Arg("number", lo=0.0, hi=1.0, doc="assist, resistive: handle error bound, m "
                              "(default and largest: [therapy] bound, bound_max)"),
                 "damping": Arg("number", lo=0.0, hi=1000.0, doc="resistive: viscosity at the handle, N s/m "
                                "(at most [therapy] damping_max)"),
                 "force": Arg("number", lo=0.0, hi=1000.0, doc="resistive: opposing force at the handle, N "
                              "(at most [therapy] force_max)")}),
    CommandSpec("stop", "smooth stop of the running task, then hold (ENABLED)",
                (MODE_RUNNING, MODE_STOPPING)),
    CommandSpec("estop", "emergency stop from any mode; ESTOP until reset", ANY_MODE,
                {"reason": Arg("text", doc="free text for the log")}, needs_lease=False),
    CommandSpec("reset", "clear a fault or e-stop once its cause is gone; ends in IDLE. pose=rest (simulated "
                "plants only) also puts the arm back at its rest pose, and is accepted in IDLE too",
                (MODE_IDLE, MODE_FAULT, MODE_ESTOP),
                {"pose": Arg("choice", choices=("rest",), doc="simulation: reposition the arm at rest")}),
    CommandSpec("home", "move to the rest (home) pose: minimum jerk in joint space, limit-checked; from "
                "outside the limits (recovery mode) only back towards them", (MODE_ENABLED,),
                {"speed": Arg("number", lo=0.01, hi=1.0, doc="peak joint speed, rad/s (default 0.5)")}),
    CommandSpec("move", "move to joint angles q (rad, joint space) or to the handle position xy (m, a "
                "straight line), minimum jerk, speed-limited and limit-checked", (MODE_ENABLED,),
                {"q": Arg("vec2", lo=-4.0, hi=4.0, doc="joint angles, rad"),
                 "xy": Arg("vec2", lo=-1.0, hi=1.0, doc="handle position, m, base frame"),
                 "speed": Arg("number", lo=0.001, hi=1.0, doc="peak speed: rad/s for q (default 0.5), m/s "
                              "for xy (default 0.1, at most 0.25)")},
                require_one_of=("q", "xy")),
    CommandSpec("jog", "a small relative move of one joint (q1, q2: rad) or of the handle along x or y (m), "
                "minimum jerk, speed-limited and limit-checked", (MODE_ENABLED,),
                {"axis": Arg("choice", required=True, choices=("q1", "q2", "x", "y")),
                 "delta": Arg("number", required=True, lo=-0.35, hi=0.35,
                              doc="rad for q1/q2 (at most 0.35), m for x/y (at most 0.1)"),
                 "speed": Arg("number", lo=0.001, hi=1.0, doc="as for move")}),
    CommandSpec("set_gains", "FBC gains per joint (rt_core.control validates them)",
                (MODE_IDLE, MODE_ENABLED, MODE_RUNNING),
                {"kp": Arg("vec2", doc="1/s^2", **_GAIN), "kd": Arg("vec2", doc="1/s", **_GAIN)},
                require_one_of=("kp", "kd")),
    CommandSpec("set_controller", "choose FBC or FBC + DFK, optionally from a preset (rt_core.control)",
                (MODE_IDLE, MODE_ENABLED),
                {"kind": Arg("choice", required=True, choices=("fbc", "fbc_dfk")),
                 "preset": Arg("name", doc="gains and covariances of this preset, e.g. tuned, paper"),
                 "covariances": Arg("name", doc="DFK covariances of another preset")}),
    CommandSpec("inject_fault", "TEST FACILITY, refused unless [daemon] allow_fault_injection = true: break "
                "the plant's sensors or drives, or stall the RT loop, between two cycles",
                args={"fault": Arg("name", required=True, doc="a fault the running plant declares, or the "
                                   "daemon's stall: get_config plant.injectable_faults lists them"),
                      "joint": Arg("int", lo=1, hi=2, doc="joint 1 or 2; absent: both (per-drive faults: 1)"),
                      "counts": Arg("int", lo=-1_000_000, hi=1_000_000, doc="jump: hall counts added"),
                      "cycles": Arg("int", lo=1, hi=100_000, doc="stall, tpdo_*, error_frames: for this many "
                                    "cycles (tpdo_drop without it: for good)"),
                      "stall_us": Arg("int", lo=1, hi=1_000_000, doc="stall: sleep this long per cycle"),
                      "force": Arg("vec2", lo=-100.0, hi=100.0, doc="hand_force: the simulated hand's "
                                   "force on the handle, N, base frame, held until changed ([0, 0]: none)")}),
)}


@dataclass(frozen=True)
class Request:
    """A validated request. `args` holds only schema-checked values (numbers as float);
    `peer` (the TCP peer address) and `user` (the CURVE public key, z85, when authenticated) are
    filled in by the server from the transport, never from the message; so is `received`, when the
    server read it (time.monotonic, s), from which the e-stop's latency is counted; `preflagged`
    (e-stop datagrams) when the transport set the cycle's e-stop flag itself: (e-stops taken before,
    the cycle counter then, time.monotonic then)."""

    cmd: str
    args: dict[str, Any]
    id: int | None = None
    client: str | None = None
    lease: str | None = None
    peer: str | None = None
    user: str | None = None
    received: float | None = None
    preflagged: tuple[float, int, float] | None = None


def _kind_name(value: Any) -> str:
    """The msgpack type name of a decoded value, for error messages."""
    if isinstance(value, bytes):
        return "bin"
    if isinstance(value, bool):
        return "bool"
    return {int: "int", float: "float", str: "str", list: "array", dict: "map", type(None): "nil"}.get(
        type(value), type(value).__name__)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _no_duplicate_keys(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    """Map hook: a duplicated key would make two parsers read two different requests."""
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("duplicate map key")
    return out


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"ext type {code} is not allowed")


def _unpack(frame: bytes, max_bytes: int, pairs_hook: bool) -> Any:
    """Plain msgpack only: str as str, bin as bytes, no ext/timestamp types, no trailing bytes."""
    try:
        return msgpack.unpackb(
            frame, raw=False, strict_map_key=True, use_list=True, max_ext_len=0, ext_hook=_refuse_ext,
            max_str_len=max_bytes, max_bin_len=max_bytes, max_array_len=max_bytes, max_map_len=max_bytes,
            object_pairs_hook=_no_duplicate_keys if pairs_hook else None)
    except Exception as exc:  # msgpack reports malformed input through several exception types
        raise ProtocolError(BAD_MSGPACK, f"not plain msgpack: {type(exc).__name__}: {exc}") from None


def _unpack_received(frame: bytes, max_bytes: int) -> Any:
    """What a client received (reply or telemetry): undecodable is the daemon's fault, BAD_MESSAGE."""
    try:
        return _unpack(frame, max_bytes, pairs_hook=False)
    except ProtocolError as exc:
        raise ProtocolError(BAD_MESSAGE, exc.message) from None


def _check_number(name: str, value: Any, lo: float = -math.inf, hi: float = math.inf) -> float:
    if not _is_number(value):
        raise ProtocolError(BAD_ARGS, f"{name}: expected a number, got {_kind_name(value)}")
    x = float(value)
    if not math.isfinite(x):
        raise ProtocolError(BAD_ARGS, f"{name}: not finite ({x})")
    if not lo <= x <= hi:
        raise ProtocolError(BAD_ARGS, f"{name}: {x} outside [{lo}, {hi}]")
    return x


def _check_string(name: str, value: Any, max_len: int) -> str:
    if not isinstance(value, str):
        raise ProtocolError(BAD_ARGS, f"{name}: expected a string, got {_kind_name(value)}")
    if len(value) > max_len:
        raise ProtocolError(BAD_ARGS, f"{name}: longer than {max_len} characters")
    return value


def _check_params(name: str, value: Any, depth: int) -> Any:
    """Free-form values: maps with identifier keys, arrays, finite numbers, bools and strings."""
    if depth > MAX_PARAM_DEPTH:
        raise ProtocolError(BAD_ARGS, f"{name}: nested deeper than {MAX_PARAM_DEPTH}")
    if isinstance(value, bool):
        return value
    if _is_number(value):
        return _check_number(name, value) if isinstance(value, float) else value
    if isinstance(value, str):
        return _check_string(name, value, MAX_TEXT_LEN)
    if isinstance(value, list):
        return [_check_params(f"{name}[{i}]", v, depth + 1) for i, v in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str) or not _KEY_RE.fullmatch(k):
                raise ProtocolError(BAD_ARGS, f"{name}: key {k!r} is not a lower-case identifier")
            out[k] = _check_params(f"{name}.{k}", v, depth + 1)
        return out
    raise ProtocolError(BAD_ARGS, f"{name}: {_kind_name(value)} values are not allowed")


def _check_arg(name: str, value: Any, arg: Arg) -> Any:
    """One argument against its schema; returns the normalised value."""
    if arg.kind == "name":
        if not _NAME_RE.fullmatch(_check_string(name, value, MAX_NAME_LEN)):
            raise ProtocolError(BAD_ARGS, f"{name}: {value!r} is not a lower-case name")
        return value
    if arg.kind == "text":
        return _check_string(name, value, MAX_TEXT_LEN)
    if arg.kind == "choice":
        if _check_string(name, value, MAX_NAME_LEN) not in arg.choices:
            raise ProtocolError(BAD_ARGS, f"{name}: {value!r} not one of {list(arg.choices)}")
        return value
    if arg.kind == "int":
        if not _is_int(value):
            raise ProtocolError(BAD_ARGS, f"{name}: expected an integer, got {_kind_name(value)}")
        if not arg.lo <= value <= arg.hi:
            raise ProtocolError(BAD_ARGS, f"{name}: {value} outside [{arg.lo:g}, {arg.hi:g}]")
        return value
    if arg.kind == "number":
        return _check_number(name, value, arg.lo, arg.hi)
    if arg.kind == "bool":
        if not isinstance(value, bool):
            raise ProtocolError(BAD_ARGS, f"{name}: expected true or false, got {_kind_name(value)}")
        return value
    if arg.kind == "vec2":
        if not isinstance(value, list) or len(value) != 2:
            raise ProtocolError(BAD_ARGS, f"{name}: expected an array of 2 numbers")
        return [_check_number(f"{name}[{i}]", v, arg.lo, arg.hi) for i, v in enumerate(value)]
    if arg.kind == "params":
        if not isinstance(value, dict):
            raise ProtocolError(BAD_ARGS, f"{name}: expected a map, got {_kind_name(value)}")
        return _check_params(name, value, 1)
    raise AssertionError(f"schema bug: unknown kind {arg.kind!r}")


def validate_args(cmd: str, args: Any) -> dict[str, Any]:
    """Check `args` against the schema of `cmd`; returns normalised args or raises BAD_ARGS."""
    spec = COMMANDS[cmd]
    if not isinstance(args, dict):
        raise ProtocolError(BAD_ARGS, f"args: expected a map, got {_kind_name(args)}")
    out = {}
    for name, value in args.items():
        if not isinstance(name, str) or name not in spec.args:
            raise ProtocolError(BAD_ARGS, f"{cmd}: unknown argument {name!r} (expected {sorted(spec.args)})")
        out[name] = _check_arg(name, value, spec.args[name])
    missing = [n for n, a in spec.args.items() if a.required and n not in out]
    if missing:
        raise ProtocolError(BAD_ARGS, f"{cmd}: missing argument(s) {missing}")
    if spec.require_one_of and not any(n in out for n in spec.require_one_of):
        raise ProtocolError(BAD_ARGS, f"{cmd}: needs at least one of {list(spec.require_one_of)}")
    return out


def _optional_string(obj: dict, key: str, pattern: re.Pattern[str], req_id: int | None) -> str | None:
    if key not in obj:
        return None
    value = obj[key]
    if not isinstance(value, str) or not pattern.fullmatch(value):
        raise ProtocolError(BAD_REQUEST, f"{key}: expected a string matching {pattern.pattern}", req_id)
    return value


PEEK_KEYS = 8  # top-level keys peek_request looks at (a request has at most five)


def peek_request(frame: bytes) -> tuple[str | None, int | None]:
    """The `cmd` and `id` of a request frame without decoding the rest: C-level skipping over the
    other values, so the receiving thread can route a request (and answer an e-stop first) in
    microseconds whatever the arguments hold. (None, None) where they cannot be read; the full,
    strict `decode_request` still decides what the request is."""
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(1, len(frame)), max_ext_len=0,
                                strict_map_key=False)
    cmd = req_id = None
    try:
        unpacker.feed(frame)
        for _ in range(min(unpacker.read_map_header(), PEEK_KEYS)):
            key = unpacker.unpack()
            if key == "cmd" or key == "id":
                value = unpacker.unpack()
                if key == "cmd" and isinstance(value, str):
                    cmd = value
                elif key == "id" and _is_int(value):
                    req_id = value
            else:
                unpacker.skip()
    except Exception:  # anything malformed: decode_request will say what
        pass
    return cmd, req_id


def decode_request(frame: bytes, max_bytes: int = MAX_REQUEST_BYTES) -> Request:
    """Decode and validate one request frame; raises ProtocolError (carrying the request id when it
    could be read) for anything that is not a valid request."""
    if len(frame) > max_bytes:
        raise ProtocolError(TOO_LARGE, f"request of {len(frame)} bytes exceeds {max_bytes}")
    obj = _unpack(frame, max_bytes, pairs_hook=True)
    if not isinstance(obj, dict):
        raise ProtocolError(NOT_A_MAP, f"request must be a map, got {_kind_name(obj)}")
    req_id = obj.get("id")
    if req_id is not None and not _is_int(req_id):
        raise ProtocolError(BAD_REQUEST, f"id: expected an int, got {_kind_name(req_id)}")
    for key in obj:
        if not isinstance(key, str):
            raise ProtocolError(BAD_REQUEST, f"map keys must be strings, got {_kind_name(key)}", req_id)
        if key not in _TOP_LEVEL_KEYS:
            raise ProtocolError(BAD_REQUEST, f"unknown key {key!r} (allowed: {sorted(_TOP_LEVEL_KEYS)})",
                                req_id)
    cmd = obj.get("cmd")
    if not isinstance(cmd, str):
        raise ProtocolError(BAD_REQUEST, f"cmd: expected a string, got {_kind_name(cmd)}", req_id)
    if cmd not in COMMANDS:
        raise ProtocolError(UNKNOWN_COMMAND, f"unknown command {cmd[:MAX_NAME_LEN]!r}", req_id)
    client = _optional_string(obj, "client", _CLIENT_RE, req_id)
    lease = _optional_string(obj, "lease", _CLIENT_RE, req_id)
    try:
        args = validate_args(cmd, obj.get("args", {}))
    except ProtocolError as exc:
        raise ProtocolError(exc.code, exc.message, req_id) from None
    return Request(cmd=cmd, args=args, id=req_id, client=client, lease=lease)


# --- encoding -----------------------------------------------------------------------------------
def to_plain(value: Any) -> Any:
    """Copy `value` into plain msgpack types (nil, bool, int, float, str, array, map with str keys).

    Array-likes with `tolist()` (numpy arrays and scalars) are converted; bytes and other objects
    raise TypeError, so bin/ext never reach the wire.
    """
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"map key {k!r} is not a string")
            out[k] = to_plain(v)
        return out
    if hasattr(value, "tolist") and not isinstance(value, (bytes, bytearray)):
        return to_plain(value.tolist())
    raise TypeError(f"{type(value).__name__} is not a plain protocol value")


def encode_request(cmd: str, args: Mapping[str, Any] | None = None, *, id: int | None = None,
                   client: str | None = None, lease: str | None = None) -> bytes:
    """A request frame (client side); the server validates it."""
    msg: dict[str, Any] = {"cmd": cmd}
    if id is not None:
        msg["id"] = id
    if args:
        msg["args"] = to_plain(args)
    if client is not None:
        msg["client"] = client
    if lease is not None:
        msg["lease"] = lease
    return msgpack.packb(msg, use_bin_type=True)


def encode_reply_ok(req_id: int | None, result: Any = None) -> bytes:
    """A success reply; `result` must be plain (see `to_plain`), else TypeError."""
    return msgpack.packb({"ok": True, "id": req_id, "result": to_plain(result)}, use_bin_type=True)


def encode_reply_error(req_id: int | None, code: str, message: str) -> bytes:
    """An error reply with one of ERROR_CODES."""
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}")
    return msgpack.packb({"ok": False, "id": req_id,
                          "error": {"code": code, "message": str(message)[:MAX_MESSAGE_LEN]}},
                         use_bin_type=True)


@dataclass(frozen=True)
class Reply:
    """A decoded reply (client side): `result` when ok, else `code` and `message`."""

    ok: bool
    id: int | None
    result: Any = None
    code: str | None = None
    message: str | None = None

    def unwrap(self) -> Any:
        """The result, or the error raised as ProtocolError."""
        if not self.ok:
            raise ProtocolError(self.code or INTERNAL, self.message or "", self.id)
        return self.result


def decode_reply(frame: bytes, max_bytes: int = MAX_TELEMETRY_BYTES) -> Reply:
    """Decode a reply frame (client side); raises ProtocolError(BAD_MESSAGE) if it breaks the protocol."""
    obj = _unpack_received(frame, max_bytes)
    if not isinstance(obj, dict) or not isinstance(obj.get("ok"), bool) or "id" not in obj:
        raise ProtocolError(BAD_MESSAGE, "reply must be a map with bool 'ok' and 'id'")
    if obj["ok"]:
        return Reply(True, obj["id"], obj.get("result"))
    err = obj.get("error")
    code = err.get("code") if isinstance(err, dict) else None
    if not (isinstance(code, str) and code in ERROR_CODES and isinstance(err.get("message"), str)):
        raise ProtocolError(BAD_MESSAGE, "error reply needs error.code (known) and error.message (string)")
    return Reply(False, obj["id"], None, err["code"], err["message"])


# --- telemetry ------------------------------------------------------------------------------------
def decode_state(payload: bytes, max_bytes: int = MAX_TELEMETRY_BYTES) -> list[dict[str, Any]]:
    """An "itbot/state" payload as its list of samples; each has at least int "seq" and number "t"
    (newer daemons may add keys). Raises ProtocolError(BAD_MESSAGE)."""
    batch = _unpack_received(payload, max_bytes)
    if not isinstance(batch, list):
        raise ProtocolError(BAD_MESSAGE, "itbot/state payload must be an array of samples")
    for sample in batch:
        if not (isinstance(sample, dict) and _is_int(sample.get("seq")) and _is_number(sample.get("t"))):
            raise ProtocolError(BAD_MESSAGE, "each sample must be a map with int 'seq' and number 't'")
    return batch


def decode_status(payload: bytes, max_bytes: int = MAX_TELEMETRY_BYTES) -> dict[str, Any]:
    """An "itbot/status" payload as its map. Raises ProtocolError(BAD_MESSAGE)."""
    status = _unpack_received(payload, max_bytes)
    if not isinstance(status, dict):
        raise ProtocolError(BAD_MESSAGE, "itbot/status payload must be a map")
    return status


class SeqTracker:
    """Counts received samples, the gaps in their cycle counters (the visible side of drops) and,
    from the samples' `slot`, the scheduled cycles the daemon did not run at all (a stall): "no gap"
    says every cycle that ran arrived, "nothing skipped" that every scheduled cycle ran."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.last_slot: int | None = None
        self.received = 0
        self.missing = 0  # samples skipped over by gaps
        self.gaps = 0  # number of gaps
        self.backwards = 0  # seq not above the last one: duplicate, reorder or daemon restart
        self.skipped = 0  # scheduled cycles that did not run (slot advanced more than seq)
        self.stalls = 0  # samples after which such cycles were skipped
        self.last_skipped = 0  # skipped just before the last sample

    def update(self, seq: int, slot: int | None = None) -> int:
        """Record one sample (its `slot`, if the daemon sends it); returns how many samples are
        missing just before it (`last_skipped`: how many scheduled cycles did not run)."""
        self.received += 1
        gap = 0
        self.last_skipped = 0
        if self.last is not None:
            if seq <= self.last:
                self.backwards += 1
            elif seq > self.last + 1:
                gap = seq - self.last - 1
                self.gaps += 1
                self.missing += gap
            if slot is not None and self.last_slot is not None and seq > self.last:
                skipped = (slot - self.last_slot) - (seq - self.last)
                if skipped > 0:
                    self.last_skipped = skipped
                    self.skipped += skipped
                    self.stalls += 1
        self.last = seq
        self.last_slot = slot
        return gap


ESTOP_DATAGRAM_BYTES = 2048  # the largest e-stop datagram: cmd, id, client name and a reason fit


def estop_endpoint_for(command_endpoint: str) -> str | None:
    """The e-stop datagram endpoint beside the command endpoint tcp://HOST:PORT on a loopback host:
    udp://HOST:PORT, the same port number (TCP and UDP ports are separate spaces), so a client finds
    it from the command endpoint alone. None for any other endpoint: the e-stop then goes on the
    command socket (docs/PROTOCOL.md, "The e-stop datagram")."""
    transport, _, rest = command_endpoint.partition("://")
    port = rest.rpartition(":")[2]
    if transport != "tcp" or not port.isdigit() or not is_local_endpoint(command_endpoint):
        return None
    return f"udp://{rest}"


def udp_address(endpoint: str) -> tuple[str, int]:
    """(host, port) of udp://HOST:PORT (an IPv6 host in brackets); ValueError for anything else."""
    transport, sep, rest = endpoint.partition("://")
    host, colon, port = rest.rpartition(":")
    if not (sep and transport == "udp" and colon and host and port.isdigit() and 0 <= int(port) < 65536):
        raise ValueError(f"{endpoint!r}: an e-stop endpoint is udp://HOST:PORT")
    return host.strip("[]"), int(port)


def is_local_endpoint(endpoint: str) -> bool:
    """True for ipc://, inproc:// and tcp:// on a loopback address: the only endpoints that may be
    bound without CURVE authentication."""
    transport, sep, rest = endpoint.partition("://")
    if not sep:
        return False
    if transport in ("ipc", "inproc"):
        return True
    if transport != "tcp":
        return False
    host = rest.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
