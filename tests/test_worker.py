"""The shared service-thread life cycle (wire.worker): start once, stop joins, a hung thread is
reported, and the module stays importable by the HMI (standard library only); Python children
started with `start_python` end when their parent is killed outright."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest
from daemon_process import running

from wire.worker import WorkerThread


def test_runs_until_stopped_then_can_start_again():
    ticks = []
    ticked = threading.Event()

    def loop():
        while not worker.stopping.is_set():
            ticks.append(threading.current_thread())
            ticked.set()
            worker.stopping.wait(0.005)

    worker = WorkerThread(loop, "itbot-test-worker", "test worker")
    assert not worker.started and not worker.running
    worker.start()
    assert worker.started and worker.running
    with pytest.raises(RuntimeError, match="test worker already started"):
        worker.start()
    assert ticked.wait(5.0)  # the loop ran at least once (a loaded machine is slow to start a thread)
    worker.stop(2.0)
    assert not worker.started and not worker.running
    assert ticks and ticks[0].name == "itbot-test-worker" and ticks[0].daemon
    worker.start()  # stop clears the started state; the stop flag is cleared on start
    assert worker.running
    worker.stop(2.0)


def test_setup_runs_first_in_the_callers_thread_and_a_failure_starts_nothing():
    calls = []
    worker = WorkerThread(lambda: calls.append("run"), "itbot-test-worker", "test worker")

    def failing_setup():
        calls.append(threading.current_thread() is threading.main_thread())
        raise OSError("address in use")

    with pytest.raises(OSError, match="address in use"):
        worker.start(failing_setup)
    assert calls == [True] and not worker.started
    worker.start(lambda: calls.append("setup"))
    with pytest.raises(RuntimeError, match="test worker already started"):
        worker.start(lambda: calls.append("setup again"))  # refused before its setup runs
    worker.stop(2.0)
    assert calls == [True, "setup", "run"]


def test_a_thread_that_does_not_stop_is_reported_and_stays_started():
    release = threading.Event()
    worker = WorkerThread(release.wait, "itbot-test-worker", "test worker")
    worker.start()
    with pytest.raises(RuntimeError, match="test worker thread did not stop"):
        worker.stop(0.05)
    assert worker.started and worker.running
    release.set()
    worker.stop(2.0)
    assert not worker.started


def test_stop_before_start_only_sets_the_flag():
    worker = WorkerThread(lambda: None, "itbot-test-worker", "test worker")
    worker.stop(0.0)
    assert worker.stopping.is_set() and not worker.started


def test_worker_imports_only_the_standard_library():
    code = ("import sys, wire.worker; "
            "print(sorted({'numba', 'numpy', 'zmq', 'msgpack'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_children_end_when_their_parent_is_killed_outright():
    """A parent starts a `-c` child and a `-m` child with start_python, and `sleep` with
    start_program (where setpriv is installed; each would run a minute), and is SIGKILLed (no
    clean-up runs): every child ends within a few polls. While the parent lives they keep running,
    and the `-m` child gets its own arguments."""
    import json
    import os
    import shutil
    import signal
    import time

    external = "c = start_program(['sleep', '60'])\n" if shutil.which("setpriv") else "c = a\n"
    code = ("import json, subprocess, time\nfrom wire.worker import start_program, start_python\n"
            "a = start_python(['-c', 'import time; time.sleep(60)'])\n"
            "b = start_python(['-m', 'timeit', '-n', '1', 'import time; time.sleep(60)'],"
            " stdout=subprocess.DEVNULL)\n" + external +
            "print(json.dumps([a.pid, b.pid, c.pid]), flush=True)\ntime.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        kids = json.loads(parent.stdout.readline())
        time.sleep(0.5)  # several polls of a live parent
        assert all(running(k) for k in kids)
        with open(f"/proc/{kids[1]}/cmdline") as fh:
            assert "timeit" in fh.read()
    finally:
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
    t0 = time.monotonic()
    while any(running(k) for k in kids) and time.monotonic() - t0 < 10.0:
        time.sleep(0.05)
    assert not any(running(k) for k in kids), f"still running {time.monotonic() - t0:.1f} s after the kill"


def test_start_python_takes_only_a_module_or_code():
    from wire.worker import start_python

    with pytest.raises(ValueError, match="-m"):
        start_python(["script.py"])
