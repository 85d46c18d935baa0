"""Start and stop an RT daemon (`itbot rt`) as a child process on free loopback ports.

Used by `itbot demo` and the end-to-end tests, so both exercise the daemon exactly as a user starts
it. The child gets its own session: a Ctrl-C in the terminal reaches only the caller, which then
shuts down in order (stop the task, disable, SIGTERM, wait) instead of the daemon dying mid-task.
It also gets `--parent-pid` of the caller: if the caller is killed outright (SIGKILL, no cleanup),
the daemon notices within 0.1 s and stops itself, torque off, instead of running on orphaned.
Its output goes to a log file, never to a pipe that could fill up and block it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from hmi.client import Client, DaemonError, is_ready
from wire.worker import start_itbot


def free_tcp_endpoint() -> str:
    """tcp://127.0.0.1:PORT with a port that was free a moment ago (the OS picked it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


class DaemonProcess:
    """`itbot rt --plant PLANT ...` (`wire.worker.start_itbot`) on its own endpoints; a context
    manager."""

    def __init__(self, plant: str = "virtual", extra_args: Sequence[str] = (), *,
                 command_endpoint: str | None = None, telemetry_endpoint: str | None = None,
                 log_path: str | Path | None = None, python: str = sys.executable) -> None:
        self.command_endpoint = command_endpoint or free_tcp_endpoint()
        self.telemetry_endpoint = telemetry_endpoint or free_tcp_endpoint()
        while self.telemetry_endpoint == self.command_endpoint and telemetry_endpoint is None:
            self.telemetry_endpoint = free_tcp_endpoint()  # the OS may hand out a just-freed port again
        self.python = python
        self.args = ["--plant", plant, "--command-endpoint", self.command_endpoint,
                     "--telemetry-endpoint", self.telemetry_endpoint, *extra_args]
        self.log_path = Path(log_path) if log_path else None
        self.proc: subprocess.Popen | None = None
        self._log = None

    def start(self, ready_timeout: float = 300.0, progress: Callable[[float], None] | None = None) -> None:
        """Spawn and wait until its RT loop runs and is ready; `progress(elapsed_s)` is called about every
        5 s while waiting (the first start compiles the Numba kernels). Raises RuntimeError with the
        tail of the daemon's log if it exits or does not answer in time."""
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        sink = self._log or subprocess.DEVNULL
        self.proc = start_itbot("rt", self.args, python=self.python, stdout=sink,
                                stderr=subprocess.STDOUT if self._log else subprocess.DEVNULL,
                                start_new_session=True)
        try:
            self._wait_ready(ready_timeout, progress)
        except BaseException as exc:  # not ready, or Ctrl-C while waiting: never leave it running
            code = self.stop()
            if isinstance(exc, RuntimeError):
                raise RuntimeError(f"{exc} (exit status {code}){self._tail()}") from None
            raise

    def _wait_ready(self, ready_timeout: float, progress: Callable[[float], None] | None) -> None:
        t0 = time.monotonic()
        next_note = t0 + 5.0
        with Client(self.command_endpoint, timeout=0.5) as c:
            while True:
                if self.proc.poll() is not None:
                    raise RuntimeError("the RT daemon exited during start-up")
                try:
                    if is_ready(c.status()):
                        return
                except DaemonError:
                    pass
                now = time.monotonic()
                if now - t0 > ready_timeout:
                    raise RuntimeError(f"the RT daemon was not ready within {ready_timeout:g} s")
                if progress is not None and now >= next_note:
                    next_note = now + 5.0
                    progress(now - t0)
                time.sleep(0.05)  # enable soon after ready: an unpowered vertical arm falls

    def _tail(self, lines: int = 15) -> str:
        """The end of the daemon's log, for error messages."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        text = self.log_path.read_text(errors="replace").splitlines()[-lines:]
        return ("; its log (" + str(self.log_path) + ") ends with:\n  " + "\n  ".join(text)) if text else ""

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGTERM, wait up to `timeout` s, then SIGKILL; returns the exit status (None if never started)."""
        proc, self.proc = self.proc, None
        try:
            if proc is None:
                return None
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)  # its own session: takes any helper it spawned too
                    proc.wait(5.0)
            return proc.returncode
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __enter__(self) -> DaemonProcess:
        if self.proc is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
