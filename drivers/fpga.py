"""`fpga`: the RT side of the FPGA-sim process (`itbot fpga`), over a ZeroMQ DEALER socket.

Socket choice: DEALER to the process's ROUTER. Plain REQ wedges in its send/receive state machine
as soon as one reply is lost (process killed or frozen); REQ with REQ_RELAXED + REQ_CORRELATE
recovers but hides the correlation. DEALER has no state machine: every cycle sends one request
tagged with a sequence number and waits at most `budget_s` for the reply carrying that number;
replies to older requests (which arrive after a freeze) are discarded, so a late sample is never
mistaken for a fresh one. With IMMEDIATE set, a request is refused at once while no process is
connected instead of queueing up for a later one; LINGER 0 makes close() instant.

The wait uses the socket's file descriptor with `select` (microsecond timeout) because zmq_poll
counts in whole milliseconds, too coarse for a 0.5 ms budget. Requests are packed with a fixed
struct (valid msgpack) into a preallocated buffer; only the reply is decoded with msgpack.
"""

from __future__ import annotations

import contextlib
import math
import select
import shutil
import signal
import struct
import subprocess
import tempfile
import time
import weakref
from typing import Any

import msgpack
import numpy as np
import zmq

from drivers import JOINT_ANGLE_BOUND, Option, check_params
from model.actuation import hall_angle, pack_actuation, torque_to_current_k
from model.interaction import INTERACTION_PRESETS
from model.params import ItbotParams, load_params
from rt_core.plant import (
    EFFORT_CURRENT,
    FAULT_NONE,
    FAULT_REJECTED,
    SENS_BRAKE1,
    SENS_COUNT1,
    SENS_EDGE_AGE1,
    SENS_EDGE_Q1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_FRESH,
    SENS_FX,
    SENS_IMEAN1,
    SENS_Q1,
    SENS_STATUS1,
    SENS_T,
    SENS_TRUE_DQ1,
    SENS_TRUE_Q1,
    SENS_VOLT1,
    STATUS_OPERATION_ENABLED,
    Plant,
    PlantError,
    brake_command,
    new_sensors,
)
from wire.protocol import DEFAULT_FPGA_ENDPOINT
from wire.worker import start_itbot

# {"seq": uint64, "i_ref": [float64, float64], "brake": bool} in msgpack, written in place every
# cycle; without the brake field when the caller sends torques only (the process keeps the command).
_REQUEST = struct.Struct(">5sBQ6sBBdBd6sB")
_REQUEST_TORQUE_ONLY = struct.Struct(">5sBQ6sBBdBd")
_REQUEST_HEAD = (b"\x83\xa3seq", 0xCF)
_REQUEST_HEAD_TORQUE_ONLY = (b"\x82\xa3seq", 0xCF)
_REQUEST_MID = (b"\xa5i_ref", 0x92, 0xCB)
_NO_EDGES = (math.nan, math.nan)  # a reply without edge timestamps (an FPGA process that has none)
_REQUEST_BRAKE = b"\xa5brake"
_MSGPACK_TRUE, _MSGPACK_FALSE = 0xC3, 0xC2


def _check_endpoint(value: Any) -> str:
    if not isinstance(value, str) or not value.startswith(("tcp://", "ipc://")):
        raise ValueError("expected a ZeroMQ endpoint such as tcp://127.0.0.1:5557 or ipc:///tmp/fpga.sock")
    return value


class FpgaProcessPlant(Plant):
    """A plant in another process. `exchange` never blocks longer than `budget_s` (plus the cost of
    one send and one decode); a missing reply is reported as sensors[SENS_FRESH] = 0."""

    kind = "fpga"
    summary = "the FPGA-sim process (`itbot fpga`, or spawned) over ZeroMQ, one request per RT period"
    can_reposition = True
    lockstep = True  # the FPGA emulation steps in virtual time, one period per request
    hall_edges = force_sensor = True
    OPTIONS = {
        "endpoint": Option(None, f"FPGA-sim endpoint; none: {DEFAULT_FPGA_ENDPOINT}, or a private ipc socket "
                           "in a temporary directory when spawn=true", "endpoint", optional=True,
                           check=_check_endpoint),
        "budget_s": Option(0.5e-3, "longest wait for the reply in one exchange", "number", "s", (0.0, 1.0)),
        "spawn": Option(False, "start `itbot fpga` as a child process and stop it on close", "bool"),
        "config": Option(None, "TOML parameter file for the spawned process (spawn=true only)", "file",
                         optional=True),
        "interaction": Option("none", "patient hand model preset of the spawned process (spawn=true only)",
                              "choice", choices=tuple(INTERACTION_PRESETS)),
        "params": Option(None, "ItbotParams or TOML file for the torque -> current conversion on the RT "
                         "side; none: the spawned process's config, else the defaults (itbot rt: the "
                         "controller's)", "parameters", check=check_params),
        "q0": Option(None, "reset the plant to these joint angles on open; none continues the process's "
                     "current state", "joint pair", "rad", (-JOINT_ANGLE_BOUND, JOINT_ANGLE_BOUND),
                     optional=True),
        "open_timeout_s": Option(120.0, "how long open() waits for the process to answer; a first run "
                                 "compiles the emulation", "number", "s", (0.1, 3600.0)),
    }

    @classmethod
    def adopt_controller_params(cls, options: dict[str, Any], params: Any, overridden: bool) -> str:
        """The spawned process's parameter file (`config`), when given, sets the RT side's conversion
        too; without one the process runs default physics, which parameters changed in the daemon's
        configuration do not reach: say so."""
        if options.get("config"):
            return ""
        super().adopt_controller_params(options, params, overridden)
        if overridden and options.get("spawn"):
            return ("the spawned FPGA process uses default physics; pass --plant-opt config=FILE with the "
                    "same parameter sections to match")
        return ""

    def __init__(self, endpoint: str | None = None, budget_s: float = 0.5e-3, spawn: bool = False,
                 config: str | None = None, interaction: str = "none", params: ItbotParams | None = None,
                 q0: tuple[float, float] | None = None, open_timeout_s: float = 120.0) -> None:
        super().__init__()
        if (config is not None or interaction != "none") and not spawn:
            raise PlantError("fpga plant: options config and interaction apply to a spawned process only "
                             "(spawn=true); otherwise pass --config / --interaction to `itbot fpga`")
        if params is None:
            params = load_params(config)
        self._A = pack_actuation(params)
        self._tmpdir: str | None = None
        # spawn without an endpoint: a private socket, made at open()
        self.endpoint = endpoint or ("" if spawn else DEFAULT_FPGA_ENDPOINT)
        self.budget_ns = int(round(budget_s * 1e9))
        self._spawn, self._config, self._interaction, self._q0 = spawn, config, interaction, q0
        self._open_timeout = open_timeout_s
        self.process: subprocess.Popen | None = None
        self.info: dict[str, Any] = {}
        self._seq = 0
        self._buf = bytearray(_REQUEST.size)
        self._torque_frame = memoryview(self._buf)[:_REQUEST_TORQUE_ONLY.size]
        self._rpc = (math.nan, math.nan)
        self._counters = {"exchanges": 0, "fresh": 0, "timeouts": 0, "send_refused": 0, "stale": 0,
                          "rejected": 0, "bad_replies": 0}
        self._sock: Any = None
        self._ctx: Any = None
        self._finalizer: Any = None

    # ---------------------------------------------------------------- open / close

    def _open(self) -> None:
        torque_to_current_k(self._A, 0.0, 0.0)  # load the compiled conversions before the first cycle
        try:
            if self._spawn:
                self._start_process()
            self._ctx = zmq.Context()
            sock = self._ctx.socket(zmq.DEALER)
            for opt, value in ((zmq.LINGER, 0), (zmq.IMMEDIATE, 1), (zmq.SNDHWM, 100), (zmq.RCVHWM, 100),
                               (zmq.RECONNECT_IVL, 10), (zmq.RECONNECT_IVL_MAX, 200)):
                sock.setsockopt(opt, value)
            try:
                sock.connect(self.endpoint)
            except zmq.ZMQError as exc:
                sock.close()
                raise PlantError(f"fpga plant: cannot connect to {self.endpoint}: {exc}") from None
            self._sock = sock
            self._fd = sock.getsockopt(zmq.FD)
            request = {"cmd": "status"} if self._q0 is None else {"cmd": "reset", "q0": list(self._q0)}
            reply = self._handshake(request)
            rpc = reply["info"]["rad_per_count"]
            self._rpc = (float(rpc[0]), float(rpc[1]))
            self.info = reply["info"]
        except BaseException:
            self._close()
            raise

    def _start_process(self) -> None:
        if not self.endpoint:
            self._tmpdir = tempfile.mkdtemp(prefix="itbot-fpga-")
            self.endpoint = f"ipc://{self._tmpdir}/fpga.sock"
        args = ["--endpoint", self.endpoint, "--interaction", self._interaction]
        if self._config:
            args += ["--config", self._config]
        self.process = start_itbot("fpga", args)
        # No orphans: close() stops the child; so does this finalizer at interpreter exit without
        # close(); if the RT process is killed, the child sees its parent gone (--parent-pid) and exits.
        self._finalizer = weakref.finalize(self, _stop_process, self.process)

    def _handshake(self, request: dict[str, Any]) -> dict[str, Any]:
        """Send `request` until the process answers it (it may still be starting or compiling)."""
        sock = self._sock
        deadline = time.monotonic() + self._open_timeout
        while True:
            if self.process is not None and self.process.poll() is not None:
                raise PlantError(f"fpga plant: the spawned FPGA-sim process exited with code "
                                 f"{self.process.returncode} before answering on {self.endpoint}")
            self._seq += 1
            try:
                sock.send(msgpack.packb({"seq": self._seq, **request}), zmq.NOBLOCK)
            except zmq.Again:  # not connected yet
                time.sleep(0.05)
            else:
                until = time.monotonic() + 0.5
                while (left := until - time.monotonic()) > 0 and sock.poll(left * 1e3):
                    reply = msgpack.unpackb(sock.recv(), raw=False)
                    if isinstance(reply, dict) and reply.get("seq") == self._seq:
                        if not reply.get("ok"):
                            raise PlantError(f"fpga plant: the process refused {request}: "
                                             f"{reply.get('error')}")
                        return reply
            if time.monotonic() > deadline:
                raise PlantError(f"fpga plant: no FPGA-sim process answered on {self.endpoint} within "
                                 f"{self._open_timeout:g} s; start one with `itbot fpga --endpoint "
                                 f"{self.endpoint}` or use spawn=true")

    def reposition(self, q: tuple[float, float]) -> None:
        """Simulation: reset the FPGA-sim process's arm to rest at q (rad), brakes engaged (its
        virtual time restarts at 0). Blocks until the process answers (the torque is off)."""
        self._require_open()
        self._handshake({"cmd": "reset", "q0": [float(q[0]), float(q[1])]})

    def _close(self) -> None:
        """Best effort: command zero current and the brakes engaged for one period, then release
        socket and process."""
        if self._sock is not None:
            if self.is_open:
                with contextlib.suppress(Exception):
                    self.exchange(np.zeros(3), new_sensors())
            self._sock.close(linger=0)
            self._sock = None
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None
        if self._finalizer is not None:
            self._finalizer()
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)

    # ---------------------------------------------------------------- the cycle

    def exchange(self, tau: np.ndarray, sensors: np.ndarray) -> None:
        if self._sock is None:
            self._require_open()
        c = self._counters
        c["exchanges"] += 1
        self._seq += 1
        seq = self._seq
        i1, i2 = torque_to_current_k(self._A, tau[0], tau[1])
        release = brake_command(tau)
        if release is None:
            _REQUEST_TORQUE_ONLY.pack_into(self._buf, 0, *_REQUEST_HEAD_TORQUE_ONLY, seq, *_REQUEST_MID, i1,
                                           0xCB, i2)
            frame = self._torque_frame
        else:
            _REQUEST.pack_into(self._buf, 0, *_REQUEST_HEAD, seq, *_REQUEST_MID, i1, 0xCB, i2, _REQUEST_BRAKE,
                               _MSGPACK_TRUE if release else _MSGPACK_FALSE)
            frame = self._buf
        sensors[SENS_FRESH] = 0.0
        try:
            self._sock.send(frame, zmq.NOBLOCK, copy=True)
        except zmq.Again:  # no process connected (IMMEDIATE) or its queue is full
            c["send_refused"] += 1
            return
        deadline = time.perf_counter_ns() + self.budget_ns
        sock, fd = self._sock, self._fd
        while True:
            while sock.getsockopt(zmq.EVENTS) & zmq.POLLIN:
                try:
                    raw = sock.recv(zmq.NOBLOCK)
                except zmq.Again:
                    break
                if self._accept(raw, seq, sensors):
                    return
            remaining = deadline - time.perf_counter_ns()
            if remaining <= 0:
                c["timeouts"] += 1
                return
            select.select((fd,), (), (), remaining * 1e-9)

    def _accept(self, raw: bytes, seq: int, sensors: np.ndarray) -> bool:
        """Decode one reply; fill `sensors` and return True if it answers request `seq`."""
        c = self._counters
        try:
            r = msgpack.unpackb(raw, raw=False)
            rseq = r["seq"]
            if rseq != seq:
                c["stale" if isinstance(rseq, int) and rseq < seq else "bad_replies"] += 1
                return False
            if not r["ok"]:
                c["rejected"] += 1
                sensors[SENS_FAULT] = FAULT_REJECTED
                return True
            counts, cur, force, q, dq = r["counts"], r["i"], r["f"], r["q"], r["dq"]
            volt, i_mean, brake = r["v"], r["i_mean"], r["brake"]
            edge_q, edge_age = r.get("edge_q", _NO_EDGES), r.get("edge_age", _NO_EDGES)
            for k in (0, 1):
                sensors[SENS_COUNT1 + k] = counts[k]
                sensors[SENS_Q1 + k] = hall_angle(float(counts[k]), self._rpc[k])
                sensors[SENS_EFFORT1 + k] = cur[k]
                sensors[SENS_VOLT1 + k] = volt[k]
                sensors[SENS_IMEAN1 + k] = i_mean[k]
                sensors[SENS_FX + k] = force[k]
                sensors[SENS_STATUS1 + k] = STATUS_OPERATION_ENABLED
                sensors[SENS_TRUE_Q1 + k] = q[k]
                sensors[SENS_TRUE_DQ1 + k] = dq[k]
                sensors[SENS_EDGE_Q1 + k] = edge_q[k]
                sensors[SENS_EDGE_AGE1 + k] = edge_age[k]
                sensors[SENS_BRAKE1 + k] = 1.0 if brake[k] else 0.0
            sensors[SENS_T] = r["t"]
        except (ValueError, TypeError, KeyError, IndexError, msgpack.UnpackException):
            c["bad_replies"] += 1
            return False
        sensors[SENS_EFFORT_KIND] = EFFORT_CURRENT
        sensors[SENS_FAULT] = FAULT_NONE
        sensors[SENS_FRESH] = 1.0
        c["fresh"] += 1
        return True

    def stats(self) -> dict[str, float]:
        """Exchanges, fresh samples, timeouts, refused sends, stale/bad/rejected replies."""
        return dict(self._counters)


def _stop_process(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 5 s; always reaps the child."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
