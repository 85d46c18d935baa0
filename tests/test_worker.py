"""The shared service-thread life cycle (wire.worker): start once, stop joins, a hung thread is
reported, and the module stays importable by the HMI (standard library only)."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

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
