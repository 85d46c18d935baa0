"""Task tables built in a separate process, so that building one never touches the RT loop's timing.

Why a process: a 900 s task is a 900k-row reference table (43 MB), built and validated with NumPy.
Inside the daemon, with mlockall(MCL_FUTURE), every allocation populates and locks its pages while
its thread holds the GIL (a 43 MB `np.empty` blocked another thread 24-35 ms here), and the large
array operations of the build hold the GIL too: the RT loop was late by 8-13 ms per build on an idle
machine and by up to 269 ms under load, with torque on. The builder process has its own GIL, locks
nothing and runs at a lower priority (nice 5).

The table goes through shared memory, never through a copy in the daemon: at start-up the daemon
creates two anonymous memory files (memfd) of the largest table each (`MAX_DURATION`), maps them
(they are locked with the rest of its memory once it goes real-time) and hands them to the builder,
which maps them too. A build writes into the buffer that does not hold the table the RT cycle runs
from; the daemon stages a view of its first rows.

The builder is `python -m rtd.taskbuild SOCKET_FD TABLE_FD...`: requests and replies are
msgpack maps on a Unix seqpacket socket; it exits when the daemon's end closes (the daemon died).
"""

from __future__ import annotations

import math
import mmap
import os
import select
import socket
import subprocess
import sys
import threading
from dataclasses import asdict, dataclass
from typing import Any

import msgpack
import numpy as np

from model.params import ItbotParams, with_overrides
from rt_core.tasks import build_task, plan_cartesian_move, plan_home, plan_jog, plan_joint_move
from rt_core.trajectory import MAX_DURATION, REF_SIZE, Phase, Trajectory, TrajectoryError
from wire.taskspec import TaskError

BUILD_TIMEOUT_S = 10.0  # longest wait for one build (a 900 s task takes 0.3-1.1 s on this machine)
READY_TIMEOUT_S = 120.0  # longest start of the builder (imports; compiles on a machine without a cache)
MAX_MESSAGE = 1 << 20  # a request (task parameters <= 64 KiB) or reply, in bytes
WARM_UP = (  # approach, Cartesian, joint-space, lifted-limit and positioning paths
    {"kind": "task", "task": "repetitive", "params": {"cycles": 1}, "allow_limits_lifted": True},
    {"kind": "task", "task": "paper-sinusoid", "params": {"duration": 1.0}, "allow_limits_lifted": True},
    {"kind": "home"}, {"kind": "move_xy", "target": (0.15, 0.3)})
WARM_UP_Q = (0.0, 1.0)  # rad: away from the tasks' start points, so the approach move is built too
BUILDER_NICE = 5  # below the daemon (its RT thread runs SCHED_OTHER without privileges), not starved


STOPPED = "the task builder is stopped (the daemon is shutting down)"


class TaskBuildError(RuntimeError):
    """The builder process did not answer in time or died; it is restarted for the next build."""


class BuildRefused(ValueError):
    """The task or its parameters were refused (the builder's TaskError / TrajectoryError message)."""


@dataclass(frozen=True)
class BuiltTask:
    """A validated task: `table` (N, 6) is a view of a shared buffer (rt_core.trajectory REF_*
    columns; writable only so that it has the array type the compiled cycle was built for), valid
    until a later build writes that buffer again, which it never does while the cycle runs from it."""

    table: np.ndarray
    duration: float
    limits_lifted: bool
    phases: tuple[Phase, ...]

    @property
    def samples(self) -> int:
        return self.table.shape[0]


def table_rows(params: ItbotParams) -> int:
    """Rows of the longest table a task may have on this machine (MAX_DURATION, both ends)."""
    return int(math.ceil(MAX_DURATION / params.timing.rt_dt)) + 2


class TaskBuilder:
    """The daemon's side: start the builder process, build tasks through it (`build`), stop it."""

    def __init__(self, params: ItbotParams, timeout_s: float = BUILD_TIMEOUT_S) -> None:
        self.params = params
        self.timeout_s = timeout_s
        self.rows = table_rows(params)
        size = self.rows * REF_SIZE * 8
        self._fds = [os.memfd_create(f"itbot-task-table-{k}", os.MFD_CLOEXEC) for k in range(2)]
        for fd in self._fds:
            os.ftruncate(fd, size)
        self._tables = [np.frombuffer(mmap.mmap(fd, size), dtype=np.float64).reshape(self.rows, REF_SIZE)
                        for fd in self._fds]
        self._sock: socket.socket | None = None
        self._proc: subprocess.Popen | None = None
        self._ready = False
        self._exchange = threading.Lock()  # held by the one build (or start-up wait) in flight
        self._wake_r, self._wake_w = os.pipe2(os.O_CLOEXEC | os.O_NONBLOCK)  # stop() ends any wait
        self._stopped = False
        self.builds = 0
        self.restarts = 0

    def start(self) -> None:
        """Spawn the builder; it imports the task code meanwhile (`wait_ready` waits for that)."""
        if self._stopped:
            raise TaskBuildError(STOPPED)
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            fds = [theirs.fileno(), *self._fds]
            self._proc = subprocess.Popen([sys.executable, "-m", "rtd.taskbuild", *map(str, fds)],
                                          pass_fds=fds, stdin=subprocess.DEVNULL)
        finally:
            theirs.close()
        self._sock = ours
        self._ready = False
        ours.sendall(msgpack.packb({"params": asdict(self.params), "rows": self.rows}))

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Block until the builder has imported the task code (TaskBuildError if it does not), so
        that the first build is as fast as the others."""
        with self._exchange:
            self._wait_ready(timeout_s)

    def _wait_ready(self, timeout_s: float) -> None:
        if self._sock is None:
            self.start()
        if not self._ready:
            self._receive(timeout_s)
            self._ready = True

    def stop(self, timeout_s: float = 1.0) -> None:
        """End the builder at once, a build in flight included (its `build` raises TaskBuildError):
        a SIGTERM must not wait for a 900 s task's build (up to 1 s, more under load) nor for the
        niced process's own exit (0.4 s under load); the builder holds nothing but our buffers. The
        buffers stay mapped while staged tables may still point into them; they go with this object."""
        self._stopped = True
        os.write(self._wake_w, b"x")  # wakes the build's wait for its reply
        if self._exchange.acquire(timeout=timeout_s):
            try:
                self._shutdown_process()
            finally:
                self._exchange.release()
        elif self._proc is not None:  # the build did not let go (it never should): end the process anyway
            self._proc.kill()

    def _shutdown_process(self) -> None:
        """Kill the builder and close our end (called with `_exchange` held)."""
        if self._proc is not None:
            self._proc.kill()  # nothing of its own to lose; SIGTERM made it wait for its own exit
            self._proc.wait()
            self._proc = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def build(self, plan: dict[str, Any], q_start: np.ndarray, active: np.ndarray) -> BuiltTask:
        """Plan and validate a motion from q_start in the builder process, into the buffer that does
        not hold `active` (the table the RT cycle runs from). `plan` is one of the requests `_plan`
        knows: a task ({"kind": "task", "task", "params", "allow_limits_lifted"}) or a positioning move
        (home, move_q, move_xy, jog). BuildRefused for a motion the robot must not make (the message
        names why), TaskBuildError when the builder failed."""
        slot = 1 if np.may_share_memory(self._tables[0], active) else 0
        request = {**plan, "q_start": [float(q) for q in q_start], "slot": slot}
        with self._exchange:
            try:
                self._wait_ready(READY_TIMEOUT_S)
                self._sock.sendall(msgpack.packb(request))
                reply = self._receive(self.timeout_s)
            except (OSError, TaskBuildError, ValueError) as exc:
                self._shutdown_process()
                if self._stopped:
                    raise TaskBuildError(STOPPED) from None
                self.restarts += 1
                raise TaskBuildError(f"the task builder failed ({exc}); it is restarted, retry") from None
        if not reply["ok"]:
            raise BuildRefused(reply["message"])
        rows = reply["rows"]
        if not 1 <= rows <= self.rows:
            raise TaskBuildError(f"the task builder returned {rows} rows (buffer {self.rows})")
        self.builds += 1
        return BuiltTask(self._tables[slot][:rows], reply["duration"], reply["limits_lifted"],
                         tuple(Phase(*ph) for ph in reply["phases"]))

    def _receive(self, timeout_s: float) -> dict[str, Any]:
        ready, _, _ = select.select([self._sock, self._wake_r], [], [], timeout_s)
        if self._stopped:
            raise TaskBuildError("stopped")
        if not ready:
            raise TaskBuildError(f"no answer within {timeout_s:g} s")
        data = self._sock.recv(MAX_MESSAGE)
        if not data:
            raise TaskBuildError("the builder process exited")
        return msgpack.unpackb(data, raw=False)

    def stats(self) -> dict[str, Any]:
        """For status: builds done, builder restarts, whether it runs."""
        alive = self._proc is not None and self._proc.poll() is None
        return {"builds": self.builds, "restarts": self.restarts, "running": alive, "table_rows": self.rows}

    def __del__(self) -> None:
        for fd in (*getattr(self, "_fds", ()), *(getattr(self, name, -1) for name in ("_wake_r", "_wake_w"))):
            if fd >= 0:
                os.close(fd)


# ------------------------------------------------------------------ the builder process


def _plan(req: dict[str, Any], params: ItbotParams) -> Trajectory:
    """The trajectory a build request asks for (TaskError / TrajectoryError when refused)."""
    q = np.array(req.get("q_start", WARM_UP_Q), dtype=float)
    kind, speed = req.get("kind"), req.get("speed")
    if kind == "task":
        return build_task(req["task"], req.get("params"), params, q,
                          allow_limits_lifted=bool(req.get("allow_limits_lifted")))
    if kind == "home":
        return plan_home(q, params, speed)
    if kind == "move_q":
        return plan_joint_move("move", q, req["target"], params, speed)
    if kind == "move_xy":
        return plan_cartesian_move("move", q, req["target"], params, speed)
    if kind == "jog":
        return plan_jog(q, req["axis"], req["delta"], params, speed)
    raise TaskError(f"unknown build request {kind!r}")


def _serve(sock: socket.socket, table_fds: list[int]) -> None:
    """Answer build requests until the daemon closes its end."""
    init = msgpack.unpackb(sock.recv(MAX_MESSAGE), raw=False)
    params = with_overrides(ItbotParams(), init["params"])
    rows = init["rows"]
    size = rows * REF_SIZE * 8
    tables = [np.frombuffer(mmap.mmap(fd, size), dtype=np.float64).reshape(rows, REF_SIZE)
              for fd in table_fds]
    for req in WARM_UP:  # compile (or load) every kernel a build uses before saying ready
        _plan(req, params)
    sock.sendall(msgpack.packb({"ready": True}))
    while True:
        data = sock.recv(MAX_MESSAGE)
        if not data:
            return
        req = msgpack.unpackb(data, raw=False)
        try:
            traj = _plan(req, params)
            if len(traj) > rows:
                raise TrajectoryError(f"{len(traj)} samples exceed the table of {rows} rows")
            traj.ref_array(out=tables[req["slot"]][:len(traj)])
            reply = {"ok": True, "rows": len(traj), "duration": traj.duration,
                     "limits_lifted": traj.limits_lifted,
                     "phases": [[ph.name, ph.space, ph.start, ph.stop, ph.inward] for ph in traj.phases]}
        except (TaskError, TrajectoryError) as exc:
            reply = {"ok": False, "message": str(exc)}
        sock.sendall(msgpack.packb(reply))


def main(argv: list[str]) -> int:
    sock_fd, *table_fds = (int(a) for a in argv)
    os.nice(BUILDER_NICE)
    sock = socket.socket(fileno=sock_fd)
    try:
        _serve(sock, table_fds)
    except (OSError, KeyboardInterrupt):  # the daemon is gone or stops us
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
