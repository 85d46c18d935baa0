"""The life cycle of background workers: a service thread, shared by the RT tier (command server,
telemetry publisher) and the HMI (heartbeat), so they all start, signal and join their threads alike;
and child processes, each tied to the life of the process that started it: an `itbot` child
(`start_itbot`: the FPGA-sim process the `fpga` plant spawns, the daemon `hmi.launch` and the
benchmarks start) watches its parent through `--parent-pid`, any other Python child (`start_python`:
the benchmarks' bridges, attackers, load and reference loops) through `watch_parent`, an external
program (`start_program`: cyclictest) through the kernel's parent-death signal, so that killing a
parent outright (SIGKILL, no clean-up) leaves nothing running behind it.

Standard library only: `hmi` may import it without pulling in numba, numpy or zmq.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

PARENT_POLL_S = 0.1  # s between two looks at the parent: how late an orphaned child notices



def start_itbot(command: str, args: Sequence[str] = (), *, python: str = sys.executable,
                **popen: Any) -> subprocess.Popen:
    """Start `itbot COMMAND --parent-pid <this process> ARGS...` as a child process.

    It runs as `python -m itbot` with this interpreter (the same installation and virtual
    environment, whether or not the `itbot` script is on PATH), with no stdin, and stops itself
    (torque off) once this process is gone (`--parent-pid`), even when killed without a clean-up.
    `popen`: further subprocess.Popen arguments (output, session)."""
    argv = [python, "-m", "itbot", command, "--parent-pid", str(os.getpid()), *args]
    return subprocess.Popen(argv, stdin=subprocess.DEVNULL, **popen)


def start_python(args: Sequence[str], *, python: str = sys.executable, **popen: Any) -> subprocess.Popen:
    """Start `python -m MODULE ...` or `python -c CODE ...` (`args`) as a child process that stops
    itself (SIGTERM to itself, `watch_parent`) once this process is gone, even when killed without a
    clean-up. The child is the process that runs the module or code (its pid is the one to measure),
    with this interpreter and no stdin unless `popen` says otherwise."""
    if len(args) < 2 or args[0] not in ("-m", "-c"):
        raise ValueError(f"start_python takes ['-m', MODULE, ...] or ['-c', CODE, ...], got {list(args)!r}")
    flag, what, *rest = args
    watch = f"import wire.worker\nwire.worker.watch_parent({os.getpid()})\n"
    run = what if flag == "-c" else (f"import runpy\nrunpy.run_module({what!r}, run_name='__main__', "
                                     "alter_sys=True)")
    popen.setdefault("stdin", subprocess.DEVNULL)
    return subprocess.Popen([python, "-c", watch + run, *rest], **popen)


def start_program(argv: Sequence[str], **popen: Any) -> subprocess.Popen:
    """Start an external program (not Python: it cannot watch its parent) under util-linux's
    `setpriv --pdeathsig TERM` where that is on PATH: setpriv asks the kernel for SIGTERM when the
    thread that started the child ends, then becomes the program (same pid). Call it from a thread
    that lives as long as this process (the main thread). Without setpriv the program starts
    untied: only a program that ends on its own (a bounded run) should be started so."""
    setpriv = shutil.which("setpriv")
    prefix = [setpriv, "--pdeathsig", "TERM"] if setpriv else []
    popen.setdefault("stdin", subprocess.DEVNULL)
    return subprocess.Popen([*prefix, *argv], **popen)


def watch_parent(parent_pid: int, on_gone: Callable[[], None] | None = None,
                 until: Callable[[], bool] = lambda: False) -> threading.Thread:
    """Call `on_gone` (default: SIGTERM to this process) once `parent_pid` is no longer this
    process's parent: it ended, however, and the process was re-parented (to init or a subreaper).
    A daemon thread looks every PARENT_POLL_S (at once first: a parent may die before the child
    starts watching) until the parent is gone or `until()` is true; returned started."""

    def watch() -> None:
        while not until():
            if os.getppid() != parent_pid:
                (on_gone or (lambda: os.kill(os.getpid(), signal.SIGTERM)))()
                return
            time.sleep(PARENT_POLL_S)

    thread = threading.Thread(target=watch, name="itbot-parent-watch", daemon=True)
    thread.start()
    return thread


_PR_SET_NAME = 15
_COMM_LEN = 15  # bytes of a Linux thread name
try:
    _prctl = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux: threads keep the process's name
    _prctl = None


def name_os_thread(name: str) -> None:
    """Give the calling thread `name` in the kernel too (top -H, ps -L, /proc/PID/task/*/comm), so a
    thread's CPU can be told from the others' (`itbot bench hostile`); Python's own thread names are
    invisible there."""
    if _prctl is not None:
        _prctl(_PR_SET_NAME, name.encode()[:_COMM_LEN], 0, 0, 0)


class WorkerThread:
    """One named daemon thread running `target` until `stop()`.

    `target` runs until `stopping` is set, checking it (or waiting on it) in its loop. The thread is
    a daemon so that a stuck one never keeps the process alive; `stop()` still joins it and raises
    if it did not finish in time, so a hung service is noticed rather than leaked. `label` names the
    service in those errors."""

    def __init__(self, target: Callable[[], None], name: str, label: str) -> None:
        self.target = target
        self.name = name
        self.label = label
        self.stopping = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, setup: Callable[[], None] | None = None) -> None:
        """Refuse a second start, run `setup` in the caller's thread (so that, say, a busy port raises
        to the caller and no thread is left behind), then start the thread."""
        if self._thread is not None:
            raise RuntimeError(f"{self.label} already started")
        if setup is not None:
            setup()
        self.stopping.clear()
        self._thread = threading.Thread(target=self._named, name=self.name, daemon=True)
        self._thread.start()

    def _named(self) -> None:
        name_os_thread(self.name)
        self.target()

    def stop(self, timeout: float) -> None:
        """Set `stopping` and wait up to `timeout` s for the thread; RuntimeError if it is still alive
        (it stays `started`, so the owner can tell). A worker never started just gets the flag set."""
        self.stopping.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RuntimeError(f"{self.label} thread did not stop")
            self._thread = None

    @property
    def started(self) -> bool:
        """Started and not stopped since (the thread may have ended on its own)."""
        return self._thread is not None

    @property
    def running(self) -> bool:
        """The thread is alive right now."""
        return self._thread is not None and self._thread.is_alive()
