"""Fault injection against the real daemon subprocess (docs/RELIABILITY.md has the table).

Faults are injected with the daemon's test facility (`inject_fault`, enabled by `[daemon]
allow_fault_injection = true` in the test's configuration): the RT thread applies it between two
cycles and the reply names the first cycle it affects, so the cycles from the fault to zero torque
are counted exactly from the telemetry. Processes are killed and stopped with real signals. Every
test checks: the expected mode and fault code, zero torque from the latching cycle on, the daemon
still answering, and the telemetry seq stream intact (gap-free) through the fault.

Measured cycle counts are printed (`pytest -s tests/test_faults.py`) and written up in
docs/RELIABILITY.md.
"""

import os
import signal
import subprocess
import sys
import textwrap
import time

import msgpack
import numpy as np
import pytest
import zmq
from daemon_process import (
    FPGA_SAFETY,
    MODE,
    PHYSICS,
    TASK,
    Daemon,
    assert_gap_free,
    children,
    plant_children,
    running,
)

from drivers.can.plant import (
    CAN_FAULT_BUS_OFF,
    CAN_FAULT_EMCY,
    CAN_FAULT_HEARTBEAT,
    CAN_FAULT_TPDO_MISSING,
    CanPlant,
)
from drivers.virtual import VirtualPlant
from hmi.client import Heartbeat
from hmi.recording import check_continuity, read_recording
from rtd.faults import DAEMON_FAULTS

pytestmark = pytest.mark.slow

MISSED = 20  # consecutive missed deadlines that fault (the default; smaller ones trip on this noisy machine)
WATCHDOG = 0.5  # s: this shared machine stalls processes for 0.1 s at times; the watchdog tests set 0.05
SILENCE = 20  # the default: the virtual plant runs in lockstep, it is never starved
FAULT_CONFIG = PHYSICS + f"""
[daemon]
allow_fault_injection = true
[security]
lease_timeout = 1.0
[safety]
missed_deadlines = {MISSED}
watchdog_gap = {{watchdog}}
watchdog_on_simulated = true
silence_cycles = {{silence}}
{{safety}}"""
TORQUE_MODES = (MODE["ENABLED"], MODE["RUNNING"], MODE["STOPPING"])


def fault_config(silence=SILENCE, safety="", watchdog=WATCHDOG, horizontal=True):
    config = FAULT_CONFIG.format(silence=silence, watchdog=watchdog, safety=safety)
    return config if horizontal else config.replace(PHYSICS, "")


MEASURED = {}  # fault -> cycles from the first affected cycle to the first zero-torque FAULT sample


def report(name, cycles, code):
    MEASURED[name] = cycles
    print(f"\n[fault] {name}: {code} after {cycles} cycles")


def inject(d, fault, **args):
    """The first cycle the fault affects."""
    return d.ok("inject_fault", {"fault": fault, **args})["seq"]


def enable(d, task=False):
    d.ok("enable")
    d.wait_mode("ENABLED")
    if task:
        reply = d.call("start", TASK)
        assert reply["ok"] and reply["result"]["mode"] == "RUNNING", (reply, d.status()["fault"])
        time.sleep(0.4)


def recover(d):
    """Clear injected faults, e-stop (any mode) and reset to IDLE (retrying while the cause is still
    going away)."""
    d.ok("inject_fault", {"fault": "none"})
    d.ok("estop", {"reason": "test cleanup"})
    deadline = time.monotonic() + 10
    while d.status()["mode"] != "IDLE":
        reply = d.call("reset")
        assert reply["ok"] or reply["error"]["code"] == "REJECTED", reply
        assert time.monotonic() < deadline, reply
        time.sleep(0.05)
    d.wait_ready()


def check_fault(d, first_seq, code, seq0):
    """Waits for FAULT with `code` (or one of "A|B"); checks the telemetry from `seq0` on: torque modes
    and no fault before `first_seq`, FAULT with zero torque from the latching cycle on, no gap. Returns the
    cycles from `first_seq` to the fault (0: the first affected cycle already has zero torque)."""
    s = d.wait_mode("FAULT", timeout=10)
    assert s["fault"]["code"] in code.split("|"), s["fault"]
    fault_seq = s["fault"]["seq"]
    rows = d.telemetry.until(fault_seq + 50)
    rows = rows[rows[:, 0] >= seq0]
    assert rows[0, 0] == seq0 and np.all(np.diff(rows[:, 0]) == 1)  # data intact up to and through the fault
    before, after = rows[rows[:, 0] < fault_seq], rows[rows[:, 0] >= fault_seq]
    assert np.all(np.isin(before[:, 1], TORQUE_MODES)) and np.all(before[:, 6] == 0)
    assert after[0, 0] == fault_seq and np.all(after[:, 1] == MODE["FAULT"]) and np.all(after[:, 2:4] == 0)
    assert fault_seq >= first_seq
    assert d.status()["running"]  # the daemon is alive and answering
    return int(fault_seq - first_seq)


@pytest.fixture(scope="module")
def d(tmp_path_factory):
    daemon = Daemon(tmp_path_factory.mktemp("faults"), config=fault_config())
    daemon.wait_ready()
    daemon.telemetry.wait_for(10)
    yield daemon
    if MEASURED:
        print("\n[fault] measured:", MEASURED)
    daemon.terminate()


@pytest.fixture
def idle(d):
    """The shared daemon in IDLE before, and recovered after, each test."""
    assert d.status()["mode"] == "IDLE"
    yield d
    recover(d)


# ------------------------------------------------------------------ sensor and drive faults (virtual plant)


@pytest.mark.parametrize("fault,args,code,task,bound", [
    ("nan", {"joint": 2}, "SENSOR_INVALID", False, 0),
    ("inf", {}, "SENSOR_INVALID", False, 0),
    ("jump", {"joint": 1, "counts": 200}, "INNOVATION", False, 0),
    ("stale", {}, "PLANT_SILENT", True, SILENCE),
    ("drive_fault", {}, "PLANT_FAULT", True, 0),
])
def test_sensor_and_drive_faults_stop_the_torque(idle, fault, args, code, task, bound):
    d = idle
    enable(d, task)
    seq0 = d.status()["seq"]
    first = inject(d, fault, **args)
    cycles = check_fault(d, first, code, seq0)
    assert cycles <= bound
    report(fault, cycles, code)


def freeze_and_measure(d, name, code):
    """Freeze both sensors now; wait for FAULT `code`. Returns the cycles it took and the real arm's
    largest distance from the reference (rad) from the freeze to the fault."""
    seq0 = d.status()["seq"]
    first = inject(d, "freeze")
    cycles = check_fault(d, first, code, seq0)
    rows = d.telemetry.until(first + cycles)
    true_error = np.abs(rows[(rows[:, 0] >= first) & (rows[:, 0] <= first + cycles)][:, 4:6]).max()
    report(name, cycles, code)
    print(f"[fault] {name}: largest |q_true - q_ref| before the fault {true_error:.3f} rad")
    return cycles, true_error


def wait_for_a_move_to_begin(d, speed=0.1, timeout=20.0):
    """Return once the reference speed of a joint rises through `speed` (rad/s): the start of a move,
    with most of its travel ahead (the daemon's clock, not the test's: a loaded machine delays us)."""
    from hmi.telemetry import TelemetrySubscriber

    deadline = time.monotonic() + timeout
    was_moving = True  # a move already under way when we subscribe does not count
    with TelemetrySubscriber(d.tel) as sub:
        while time.monotonic() < deadline:
            msg = sub.recv(100)
            for s in (msg.samples if msg is not None else ()):
                moving = max(abs(s["dq_ref"][0]), abs(s["dq_ref"][1])) > speed
                if moving and not was_moving:
                    return
                was_moving = moving
    raise AssertionError(f"no move began within {timeout} s")


def test_frozen_sensors_mid_task_trip_sensor_stuck_before_the_arm_is_far_off(tmp_path):
    """A stuck sensor mid-move: the DFK explains the missing motion as a growing disturbance (the
    innovation stays small) and the controller pushes the real arm on; SENSOR_STUCK ends it once the
    reference travelled `stuck_travel` (0.02 rad) with a bit-identical reading, or SPEED_MISMATCH once
    the back-EMF speed ran `emf_travel` (0.015 rad) ahead of the estimate, whichever first (measured
    both ways, within 200 cycles), before the real arm is as far from the reference as the
    following-error limit (0.05 rad) allows. Its own daemon: the arm
    coasts on afterwards. docs/RELIABILITY.md §2 has the numbers."""
    d = Daemon(tmp_path, config=fault_config())
    try:
        d.wait_ready()
        enable(d, task=True)
        wait_for_a_move_to_begin(d)  # in a dwell only the back-EMF check could see it (next test)
        # two checks see it: the stuck reading over the reference's travel, and the back-EMF speed
        # running ahead of the estimate (the motors still turn); whichever adds up first latches
        cycles, true_error = freeze_and_measure(d, "freeze", "SENSOR_STUCK|SPEED_MISMATCH")
        assert cycles <= 200 and true_error < 0.05
    finally:
        d.close()


def test_frozen_sensors_at_rest_trip_speed_mismatch_from_the_back_emf(tmp_path):
    """A stuck sensor while holding: no reference travel, so SENSOR_STUCK is blind, and the DFK's
    compensation of its residual disturbance lets the gravity-loaded arm drift; the motor's back-EMF
    (the virtual plant reports the period's mean voltage and current) shows the motion the frozen
    counts hide. Vertical mounting, its own daemon (the arm falls once the torque is off)."""
    d = Daemon(tmp_path, config=fault_config(horizontal=False))
    try:
        d.wait_ready()
        enable(d)
        time.sleep(0.5)  # holding, the estimate settled
        cycles, true_error = freeze_and_measure(d, "freeze at rest", "SPEED_MISMATCH")
        # the held arm is balanced by the gravity feed-forward (the filter starts the hold with no
        # stale disturbance), so it only creeps away from the frozen angle: slow to see, caught still
        assert cycles <= 10_000 and true_error < 0.1
    finally:
        d.close()


def test_a_small_jump_is_absorbed_not_a_fault(idle):
    d = idle
    enable(d)
    inject(d, "jump", joint=1, counts=10)  # below innovation_counts = 25
    time.sleep(0.3)
    s = d.status()
    assert s["mode"] == "ENABLED" and s["faults"] == []


def refused(d, fault, **args):
    """The error of an inject_fault that must be refused."""
    reply = d.call("inject_fault", {"fault": fault, **args})
    assert not reply["ok"] and reply["error"]["code"] == "BAD_ARGS", reply
    return reply["error"]["message"]


def test_a_rejected_injection_changes_nothing(idle):
    """The daemon accepts what the running plant declares (VirtualPlant.FAULTS) and its own stall,
    and says so: in get_config, in status, and in the one line refusing anything else."""
    d = idle
    accepted = [*VirtualPlant.FAULTS, *DAEMON_FAULTS]
    offered = d.ok("get_config")["plant"]["injectable_faults"]
    assert list(offered) == accepted and offered["jump"]["needs"] == ["counts"]
    assert d.status()["plant"]["injectable_faults"] == accepted
    assert refused(d, "bus_off") == f"the virtual plant cannot inject 'bus_off'; it accepts: " \
                                    f"{', '.join(accepted)}"
    assert refused(d, "stall") == "inject_fault stall needs stall_us"
    assert refused(d, "hand_force") == "inject_fault hand_force needs force"
    assert refused(d, "stale", counts=3) == "inject_fault stale takes no arguments, not counts"
    assert refused(d, "nan", cycles=3) == "inject_fault nan takes joint, not cycles"
    s = d.status()
    assert s["mode"] == "IDLE" and s["faults"] == [] and s["fault"] is None


def test_injection_is_refused_unless_enabled_in_the_configuration(tmp_path):
    """The facility is off by default: the command exists but is REJECTED."""
    d = Daemon(tmp_path)
    try:
        d.wait_ready()
        reply = d.call("inject_fault", {"fault": "nan"})
        assert reply["error"]["code"] == "REJECTED" and "allow_fault_injection" in reply["error"]["message"]
        assert d.status()["faults"] == []
    finally:
        d.close()


# ------------------------------------------------------------------ deadlines: stalls and CPU hogs


def test_consecutive_stalls_fault_exactly_at_the_limit(idle):
    """The RT loop sleeps 2.5 ms in each of MISSED cycles: MISSED late cycles in a row, so
    DEADLINE_MISSED is latched in the MISSED-th, with zero torque."""
    d = idle
    enable(d)
    seq0 = d.status()["seq"]
    missed0 = d.status()["loop"]["missed"]
    first = inject(d, "stall", stall_us=2500, cycles=MISSED)
    cycles = check_fault(d, first, "DEADLINE_MISSED", seq0)
    assert cycles == MISSED - 1  # latched in the MISSED-th late cycle (0 = the first)
    rows = d.telemetry.until(first + MISSED)
    late = rows[(rows[:, 0] >= first) & (rows[:, 0] < first + MISSED)]
    assert np.all(late[:, 7] > 1000)  # each of them started more than one period late
    assert d.status()["loop"]["missed"] >= missed0 + MISSED
    report("stall", cycles, "DEADLINE_MISSED")


def test_sigstop_of_the_daemon_while_idle_is_one_counted_miss_not_a_fault(idle):
    """SIGSTOP for 0.3 s with the torque off: one cycle starts >= 0.3 s late, the pacer counts it and
    skips the grid slots instead of running a burst; nothing was commanded, so nothing faults."""
    d = idle
    before = d.status()["loop"]
    os.kill(d.proc.pid, signal.SIGSTOP)
    time.sleep(0.3)
    os.kill(d.proc.pid, signal.SIGCONT)
    time.sleep(0.2)
    s = d.status()
    assert s["mode"] == "IDLE" and s["faults"] == []
    assert s["loop"]["missed"] >= before["missed"] + 1 and s["loop"]["skipped"] >= before["skipped"] + 250
    rows = d.telemetry.until(s["seq"])
    assert rows[:, 7].max() >= 299_000  # the late cycle is in the telemetry (stopped <= 1 ms early)
    assert_gap_free(rows)  # seq counts cycles, not grid slots: nothing is lost ...
    skipped = np.diff(rows[:, 9]) - np.diff(rows[:, 0])  # ... and slot shows what was never run
    late = int(np.argmax(rows[:, 7]))
    assert skipped[late - 1] >= 250 and skipped.sum() == rows[-1, 9] - rows[-1, 0] - (rows[0, 9] - rows[0, 0])
    assert skipped[late - 1] == rows[late, 7] // 1000  # whole periods of lateness, as the pacer skips them


def test_one_stall_beyond_the_watchdog_gap_with_torque_on_faults_in_the_first_cycle_after_it(tmp_path):
    """watchdog_gap 150 ms (the default 50 ms is checked at its bound in tests/test_bounds.py; this
    loaded machine stalls processes for 50-100 ms by itself): an injected 200 ms stall of the RT loop
    (one late cycle, far below missed_deadlines) while RUNNING, then SIGSTOP / SIGCONT of the daemon
    while ENABLED: each latches WATCHDOG in the first cycle after the gap, with zero torque from that
    cycle on."""
    d = Daemon(tmp_path, config=fault_config(watchdog=0.15))
    try:
        d.wait_ready()
        enable(d, task=True)
        seq0 = d.status()["seq"]
        first = inject(d, "stall", stall_us=200_000, cycles=1)
        assert check_fault(d, first, "WATCHDOG", seq0) == 0
        rows = d.telemetry.until(first)
        assert rows[rows[:, 0] == first][0, 8] >= 200_000  # period_us of the latching cycle: the gap
        report("stall 200 ms", 0, "WATCHDOG")
        recover(d)
        enable(d)
        seq0 = d.status()["seq"]
        os.kill(d.proc.pid, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(d.proc.pid, signal.SIGCONT)
        s = d.wait_mode("FAULT", timeout=10)
        assert s["fault"]["code"] == "WATCHDOG" and s["fault"]["value"] >= 0.299, s["fault"]
        rows = d.telemetry.until(s["fault"]["seq"] + 150)
        rows = rows[rows[:, 0] >= seq0]
        assert_gap_free(rows)
        gap = np.flatnonzero(rows[:, 8] >= 299_000)
        assert len(gap) == 1 and rows[gap[0], 0] == s["fault"]["seq"]  # the first cycle after the stop
        assert np.all(rows[gap[0]:, 1] == MODE["FAULT"]) and np.all(rows[gap[0]:, 2:4] == 0)
        assert np.all(np.isin(rows[:gap[0], 1], TORQUE_MODES))
        report("daemon SIGSTOP 0.3 s", 0, "WATCHDOG")
    finally:
        d.terminate()


HOG = "import time\nend = time.monotonic() + {s}\nwhile time.monotonic() < end:\n    pass\n"


def test_cpu_hogs_on_both_cores_are_counted_and_fault_only_at_the_limit(idle):
    """Two busy loops beside the daemon for 3 s: the loop degrades and counts every late cycle; the
    mode is FAULT if and only if MISSED late cycles came in a row with torque on (DEADLINE_MISSED) or
    one gap between two cycles exceeded the watchdog's bound (WATCHDOG), whichever came first."""
    d = idle
    enable(d)
    s0 = d.status()
    hogs = [subprocess.Popen([sys.executable, "-c", HOG.format(s=3.0)]) for _ in range(os.cpu_count() or 2)]
    for h in hogs:
        h.wait(30)
    s1 = d.status()
    rows = d.telemetry.until(s1["seq"])
    window = rows[(rows[:, 0] > s0["seq"]) & (rows[:, 0] < s1["seq"])]
    assert_gap_free(window)
    late = window[:, 7] > 1000
    assert abs((s1["loop"]["missed"] - s0["loop"]["missed"]) - int(late.sum())) <= 2  # snapshot edges
    run = best = 0
    first_trip = None
    torque = np.isin(window[:-1, 1], TORQUE_MODES)  # the mode a cycle starts in is the previous one's
    for is_late, on, period in zip(late[1:], torque, window[1:, 8], strict=True):
        run = run + 1 if is_late and on else 0
        best = max(best, run)
        if first_trip is None and on and period > WATCHDOG * 1e6:
            first_trip = "WATCHDOG"
        if first_trip is None and run >= MISSED:
            first_trip = "DEADLINE_MISSED"
    if first_trip is not None:
        assert s1["mode"] == "FAULT" and s1["fault"]["code"] == first_trip
        fault = window[window[:, 0] >= s1["fault"]["seq"]]
        assert np.all(fault[:, 2:4] == 0)
    else:
        assert s1["mode"] == "ENABLED" and s1["faults"] == []
    print(f"\n[fault] cpu hogs: {int(late.sum())} late cycles of {len(window)}, longest run {best}, "
          f"mode {s1['mode']}")


# ------------------------------------------------------------------ the HMI dies while it holds the lease


HMI = textwrap.dedent("""
    import sys, time
    from hmi.client import Client
    c = Client.connect(sys.argv[1], 2.0, name="doomed-hmi")
    c.acquire_lease()
    beat = c.heartbeat_thread(period=0.1, deadman=True)
    c.enable()
    c.wait_mode(("ENABLED",), 10)
    print("ready", flush=True)
    time.sleep(600)
""")


def test_hmi_killed_while_holding_the_lease_trips_the_deadman_and_frees_the_lease(idle):
    d = idle
    hmi = subprocess.Popen([sys.executable, "-c", HMI, d.cmd], stdout=subprocess.PIPE, text=True)
    try:
        assert hmi.stdout.readline().strip() == "ready"
        s = d.status()
        assert s["mode"] == "ENABLED" and s["lease"]["holder"] == "doomed-hmi" and s["heartbeat"]["armed"]
        assert d.error("disable") == "NOT_CONTROLLER"  # someone else holds the lease
        seq0 = s["seq"]
        hmi.kill()
        hmi.wait(10)
        killed = d.status()["seq"]
        cycles = check_fault(d, killed, "HEARTBEAT_LOST", seq0)
        assert cycles <= 0.5 / 1e-3 + 100  # heartbeat_timeout (0.5 s) plus a beat period and the kill's delay
        report("hmi killed (deadman)", cycles, "HEARTBEAT_LOST")
        deadline = time.monotonic() + 5
        while d.status()["lease"]["holder"] is not None:  # lease_timeout = 1 s without renewal
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        hmi.kill()
        hmi.wait()


def test_a_daemon_frozen_longer_than_the_deadman_always_trips_it(idle):
    """An armed deadman, beats every 0.1 s from another client, the daemon SIGSTOPped for 0.8 s
    (deadman 0.5 s) while IDLE, three times: HEARTBEAT_LOST every time. The beats queued during the
    freeze reach the daemon after its deadline and must not revive it, whichever of its threads runs
    first (before, the beats won that race 1 time in 4)."""
    d = idle
    for _ in range(3):
        with Heartbeat(d.cmd, 0.1, deadman=True):
            time.sleep(0.3)
            assert d.status()["heartbeat"]["armed"]
            os.kill(d.proc.pid, signal.SIGSTOP)
            time.sleep(0.8)
            os.kill(d.proc.pid, signal.SIGCONT)
            s = d.wait_mode("FAULT", timeout=5)
        assert s["fault"]["code"] == "HEARTBEAT_LOST" and s["fault"]["value"] >= 0.75, s["fault"]
        recover(d)


def test_a_lost_heartbeat_mid_move_on_the_vertical_arm_stops_and_holds_with_hold_faults(tmp_path):
    """`[safety] hold_faults = ["HEARTBEAT_LOST"]` through the daemon: the deadman trips mid-move, the
    mode is FAULT (latched, status says holding) with the torque on, the arm stops smoothly and stays
    where it stopped; reset continues into ENABLED at the same place. Vertical mounting: without the
    setting the arm would fall (tests/test_fault_hold.py measures both)."""
    hold = 'hold_faults = ["HEARTBEAT_LOST"]'
    config = fault_config(safety=hold, horizontal=False)
    d = Daemon(tmp_path, config=config)
    try:
        d.wait_ready()
        seq0 = d.status()["seq"]
        enable(d, task=True)
        time.sleep(0.6)  # the deadman trips 0.5 s after arming: in the task's move (from ~1.1 s)
        d.ok("heartbeat", {"deadman": "arm"})
        s = d.wait_mode("FAULT", timeout=10)
        assert s["fault"]["code"] == "HEARTBEAT_LOST" and s["fault"]["holding"] is True
        fault_seq = s["fault"]["seq"]
        rows = d.telemetry.until(fault_seq + 1500)
        rows = rows[rows[:, 0] >= seq0]
        assert rows[0, 0] == seq0 and np.all(np.diff(rows[:, 0]) == 1)
        held = rows[(rows[:, 0] >= fault_seq) & (rows[:, 0] <= fault_seq + 1500)]
        assert np.all(held[:, 1] == MODE["FAULT"]) and np.all(np.abs(held[:, 2:4]).max(axis=1) > 0)
        error = np.abs(held[:, 4:6]).max()  # real arm against the reference: the stop, then the hold
        print(f"\n[fault] heartbeat lost mid-move, held: |q_true - q_ref| at most {error:.4f} rad over 1.5 s")
        assert error < 0.01
        assert d.status()["mode"] == "FAULT" and d.status()["fault"]["holding"]
        reply = d.call("reset")
        assert reply["ok"] and reply["result"]["mode"] in ("STOPPING", "ENABLED"), reply
        s = d.wait_mode("ENABLED")
        assert s["fault"] is None
        d.ok("disable")
    finally:
        d.close()


LAUNCHER = textwrap.dedent("""
    import sys, time
    from hmi.launch import DaemonProcess
    d = DaemonProcess("virtual", ["--config", sys.argv[1]], log_path=sys.argv[2])
    d.start()
    print(d.pid, flush=True)
    time.sleep(600)
""")


def test_a_launcher_killed_outright_cannot_orphan_its_daemon(tmp_path):
    """`itbot demo` and friends start the daemon with --parent-pid: SIGKILL the launcher (no cleanup
    runs) and the daemon, now re-parented, stops itself with torque off; its own child, the task
    builder, ends with it (its socket to the daemon closes)."""
    config, log = tmp_path / "rt.toml", tmp_path / "daemon.log"
    config.write_text(PHYSICS)
    launcher = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(config), str(log)],
                                stdout=subprocess.PIPE, text=True)
    try:
        pid = int(launcher.stdout.readline())
        assert running(pid)
        builders = children(pid)
        assert builders, "the daemon runs its task builder"
        launcher.kill()
        launcher.wait(10)
        deadline = time.monotonic() + 15
        while running(pid) or any(map(running, builders)):
            assert time.monotonic() < deadline, "the orphaned daemon or its task builder keeps running"
            time.sleep(0.05)
        text = log.read_text()
        assert "parent process" in text and "is gone" in text and "torque off" in text.splitlines()[-1], text
    finally:
        launcher.kill()
        launcher.wait()


# ------------------------------------------------------------------ subscribers


def test_a_stalled_subscriber_and_a_subscriber_flood_cost_the_others_nothing(idle, tmp_path):
    """One SUB that never reads (tiny buffers), 50 SUB sockets connecting and disconnecting in a
    loop, and the MCAP recorder in its own process: the recorder and the test's collector still get
    every sample, the stalled subscriber's own loss is visible to it as a seq gap, and the loop keeps
    cycling without a fault."""
    d = idle
    enable(d)
    out = tmp_path / "rec.mcap"
    recorder = subprocess.Popen([sys.executable, "-m", "itbot", "hmi", "record", str(out), "--duration", "3",
                                 "--telemetry-endpoint", d.tel, "--endpoint", d.cmd],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctx = zmq.Context()
    stalled = ctx.socket(zmq.SUB)
    stalled.setsockopt(zmq.RCVHWM, 2)
    stalled.setsockopt(zmq.RCVBUF, 4096)
    stalled.setsockopt(zmq.SUBSCRIBE, b"itbot/state")
    stalled.connect(d.tel)
    s0 = d.status()
    flood = 0
    end = time.monotonic() + 2.5
    while time.monotonic() < end:
        socks = [ctx.socket(zmq.SUB) for _ in range(50)]
        for sock in socks:
            sock.setsockopt(zmq.SUBSCRIBE, b"")
            sock.connect(d.tel)
        time.sleep(0.05)
        for sock in socks:
            sock.close(0)
        flood += 50
    s1 = d.status()
    assert recorder.wait(30) == 0, recorder.stderr.read()
    seqs = [-1]
    while seqs[-1] < s1["seq"] and stalled.poll(2000):  # what it kept, then the live stream again
        seqs += [sample["seq"] for sample in msgpack.unpackb(stalled.recv_multipart()[1], raw=False)]
    seqs = seqs[1:]
    stalled.close(0)
    ctx.term()
    assert s1["mode"] == "ENABLED" and s1["faults"] == [] and s1["seq"] > s0["seq"] + 1000
    assert s1["telemetry"]["subscribe_events"] >= s0["telemetry"]["subscribe_events"] + flood // 2
    rows = d.telemetry.until(s1["seq"])
    assert_gap_free(rows[(rows[:, 0] >= s0["seq"]) & (rows[:, 0] <= s1["seq"])])
    rec = read_recording(out)
    cont = check_continuity(rec)
    assert cont["gaps"] == 0 and len(rec.samples) > 1000, cont
    assert seqs and np.any(np.diff(seqs) > 1)  # the stalled one lost its own overflow, and can tell


# ------------------------------------------------------------------ the FPGA-sim process frozen


def test_fpga_process_frozen_faults_then_recovers_after_sigcont(tmp_path):
    """SIGSTOP of the FPGA-sim process mid-task: PLANT_SILENT after silence_cycles with zero torque;
    reset is refused while it is stopped and accepted once it runs again (SIGKILL, which cannot
    recover: tests/test_daemon.py::test_fpga_killed_mid_task_faults_with_zero_torque_and_reset_...)."""
    silence = 300  # the FPGA process itself gets starved for 100 ms at times on a loaded machine
    physics = tmp_path / "physics.toml"
    physics.write_text(PHYSICS)
    d = Daemon(tmp_path, "--plant", "fpga", "--plant-opt", "spawn=true", "--plant-opt", f"config={physics}",
               config=fault_config(silence, FPGA_SAFETY))
    try:
        d.wait_ready()
        (fpga,) = plant_children(d.proc.pid)
        enable(d, task=True)
        seq0 = d.status()["seq"]
        os.kill(fpga, signal.SIGSTOP)
        stopped = d.status()["seq"]
        cycles = check_fault(d, stopped, "PLANT_SILENT", seq0)
        assert cycles <= silence + 200
        report("fpga SIGSTOP", cycles, "PLANT_SILENT")
        assert d.error("reset") == "REJECTED"
        os.kill(fpga, signal.SIGCONT)
        deadline = time.monotonic() + 10
        while (reply := d.call("reset"))["ok"] is False:
            assert reply["error"]["code"] == "REJECTED" and time.monotonic() < deadline, reply
            time.sleep(0.05)
        assert reply["result"]["mode"] == "IDLE"
        assert_gap_free(d.telemetry.until(d.status()["seq"]))
    finally:
        d.close()


# ------------------------------------------------------------------ CAN: virtual CiA 402 drives, virtual bus


def can_daemon(tmp_path, heartbeat_ms=1000):
    """The daemon on the virtual CAN bus. Heartbeat timeouts default to 1 s here because this VM
    stalls processes for up to ~0.2 s now and then, which a 150 ms CANopen heartbeat (rightly)
    treats as a lost node; only the heartbeat-loss test keeps the shipped 150 ms."""
    # These tests study the bus, not the loop's timing: the virtual bus's threads share the 2 cores
    # with the loop, and a 20 ms stall of the CI machine (DEADLINE_MISSED at 20) must not end them early.
    config = fault_config().replace(f"missed_deadlines = {MISSED}", "missed_deadlines = 1000")
    can_toml = tmp_path / "can.toml"
    can_toml.write_text(f"drive_consumer_ms = {heartbeat_ms}\nheartbeat_timeout_ms = {heartbeat_ms}\n")
    d = Daemon(tmp_path, "--plant", "can", "--can-interface", "virtual", "--can-channel",
               f"faults-{tmp_path.name}", "--virtual-drive", "--plant-opt", f"config={can_toml}",
               config=config)
    d.wait_ready()
    return d


def test_the_can_plant_offers_its_own_faults_and_refuses_the_virtual_plants(tmp_path):
    """A second backend, a second list: what the CAN plant (virtual drives) declares, plus stall;
    a sensor fault of the virtual plant is refused with that list, and nothing changes."""
    d = can_daemon(tmp_path)
    try:
        accepted = [*CanPlant.FAULTS, *DAEMON_FAULTS]
        assert list(d.ok("get_config")["plant"]["injectable_faults"]) == accepted
        assert refused(d, "nan") == f"the can plant cannot inject 'nan'; it accepts: {', '.join(accepted)}"
        assert refused(d, "bus_off", joint=1) == "inject_fault bus_off takes no arguments, not joint"
        s = d.status()
        assert s["mode"] == "IDLE" and s["faults"] == [] and s["plant"]["injectable_faults"] == accepted
    finally:
        d.close()


def test_can_corrupt_tpdos_and_error_frames_below_the_limits_are_counted_not_faults(tmp_path):
    """Corrupt TPDOs (wrong DLC) in 2 cycles and error frames in 2 cycles stay below the CAN plant's
    limits (3 cycles in a row): counted, stale for the RT loop, no fault; TPDOs lost for good are a
    drive fault (TPDO missing, 3 cycles) and the torque goes off; reset is refused while they stay
    away (the plant's recovery sees no TPDO) and accepted once they are back, without a restart
    (the reset waits for the plant, silent until then, to look alive again)."""
    d = can_daemon(tmp_path)
    try:
        enable(d, task=True)
        inject(d, "tpdo_corrupt", joint=2, cycles=2)
        inject(d, "error_frames", cycles=2)
        time.sleep(0.2)
        s = d.status()
        assert s["mode"] == "RUNNING" and s["faults"] == [], s["fault"]
        assert s["plant"]["bad_frames"] == 2 and s["plant"]["error_frames"] == 2
        seq0 = s["seq"]
        first = inject(d, "tpdo_drop", joint=1)
        cycles = check_fault(d, first, "PLANT_FAULT", seq0)
        assert cycles <= 5 and d.status()["plant"]["fault_code"] == CAN_FAULT["tpdo_drop"]
        report("can tpdo_drop", cycles, "PLANT_FAULT")
        reply = reset_reply(d)
        assert reply["error"]["code"] == "REJECTED" and reply["error"]["message"].endswith(
            "no TPDO from joint1 (node 1)"), reply
        inject(d, "none")
        reply = reset_reply(d)
        assert reply["ok"] and reply["result"]["mode"] == "IDLE", reply
    finally:
        d.close()


CAN_FAULT = {"drive_fault": CAN_FAULT_EMCY, "heartbeat": CAN_FAULT_HEARTBEAT, "bus_off": CAN_FAULT_BUS_OFF,
             "tpdo_drop": CAN_FAULT_TPDO_MISSING, "tpdo_corrupt": CAN_FAULT_TPDO_MISSING}


@pytest.mark.parametrize("fault,bound", [("drive_fault", 5), ("heartbeat", 300), ("tpdo_corrupt", 5),
                                         ("bus_off", 5)])
def test_can_drive_fault_heartbeat_loss_corrupt_tpdos_and_bus_off_mid_task(tmp_path, fault, bound):
    d = can_daemon(tmp_path, heartbeat_ms=150 if fault == "heartbeat" else 1000)
    try:
        enable(d, task=True)
        seq0 = d.status()["seq"]
        uses = CanPlant.FAULTS[fault].uses  # the arguments this fault takes (bus_off: none)
        first = inject(d, fault, **{k: v for k, v in (("joint", 1), ("cycles", 1000)) if k in uses})
        cycles = check_fault(d, first, "PLANT_FAULT", seq0)
        assert cycles <= bound and d.status()["plant"]["fault_code"] == CAN_FAULT[fault]
        report(f"can {fault}", cycles, "PLANT_FAULT")
        if fault == "bus_off":  # not recovered in operation: the reply says so
            inject(d, "none")
            reply = reset_reply(d)
            message = reply["error"]["message"]
            assert reply["error"]["code"] == "REJECTED" and "bus-off" in message, reply
            assert message.endswith("restart the daemon") and d.status()["mode"] == "FAULT"
    finally:
        d.close()


def reset_reply(d, timeout=10.0):
    """The final answer to a reset: retried only while the plant's recovery is still in progress
    (a VM stall can make it outlast the daemon's bounded wait)."""
    deadline = time.monotonic() + timeout
    while not (reply := d.call("reset"))["ok"] and reply["error"]["message"].endswith("; retry"):
        assert time.monotonic() < deadline, reply
        time.sleep(0.05)
    return reply


def recovered_then_runs_a_task(d, fault_seq, expected):
    """Reset once the cause is gone: IDLE with the plant's recovery named, torque zero from the
    fault until the explicit enable that follows, then a whole task and no fault; the cycles from
    the reset request to IDLE are returned."""
    before = d.status()["seq"]
    reply = reset_reply(d)
    assert reply["ok"], reply
    result = reply["result"]
    assert result["mode"] == "IDLE" and result["recovered"].startswith(expected), result
    print(f"\n[fault] reset: {result['recovered']}; IDLE {result['seq'] - before} cycles after the request")
    s = d.wait_ready()  # the filter restarted from the next fresh sample
    assert s["mode"] == "IDLE" and s["faults"] == [] and s["plant"]["fault_code"] == 0
    enabled = d.ok("enable")["seq"]
    d.wait_mode("ENABLED")
    started = d.ok("start", TASK)
    assert started["mode"] == "RUNNING"
    time.sleep(started["duration"])
    done = d.wait_mode("ENABLED", timeout=30)
    assert done["faults"] == [] and done["plant"]["recoveries"] >= 1
    rows = d.telemetry.until(done["seq"])
    rows = rows[rows[:, 0] >= fault_seq]
    assert_gap_free(rows)
    off = rows[rows[:, 0] < enabled]
    assert np.all(off[:, 2:4] == 0) and set(off[:, 1]) == {MODE["FAULT"], MODE["IDLE"]}
    assert np.any(rows[:, 1] == MODE["RUNNING"]) and np.all(rows[rows[:, 0] > result["seq"], 6] == 0)
    return int(result["seq"] - before)


def latch_can_fault(d, fault, joint, plant_code):
    """Mid-task, inject a CAN `fault` on `joint`; FAULT PLANT_FAULT with the plant's `plant_code`.
    Returns the status right after the latch."""
    enable(d, task=True)
    seq0 = d.status()["seq"]
    first = inject(d, fault, joint=joint)
    check_fault(d, first, "PLANT_FAULT", seq0)
    latched = d.status()
    assert latched["plant"]["fault_code"] == plant_code
    return latched


def test_can_drive_fault_mid_task_is_recovered_by_reset_without_a_restart(tmp_path):
    """A drive fault mid-task whose cause persists: FAULT with zero torque; reset is REJECTED with
    the drive's statusword and EMCY and changes nothing; the cause gone (`inject_fault none`), reset
    runs the CiA 402 fault reset and enable through the cyclic RPDOs and answers IDLE; enable and a
    task work again, in the same daemon process."""
    d = can_daemon(tmp_path)
    try:
        pid = d.proc.pid
        latched = latch_can_fault(d, "drive_fault", 2, CAN_FAULT_EMCY)
        reply = reset_reply(d)
        message = reply["error"]["message"]
        assert reply["error"]["code"] == "REJECTED" and message.startswith(
            "'reset' refused: the cause persists: can plant: emergency on joint2 (node 2) not recovered "
            "within 200 cycles: joint2 (node 2) still reports a fault: statusword 0x0218 (FAULT), last EMCY "
            "Code 0x2310, Current"), reply
        s = d.status()
        assert s["mode"] == "FAULT" and (s["fault"]["code"], s["fault"]["seq"]) == (
            latched["fault"]["code"], latched["fault"]["seq"])
        assert s["plant"]["fault_code"] == CAN_FAULT_EMCY and s["plant"]["recovery_failures"] == 1
        inject(d, "none")  # the cause is gone; the drive stays in FAULT until it gets a fault reset
        cycles = recovered_then_runs_a_task(d, latched["fault"]["seq"],
                                            "can plant: recovered from emergency on joint2 (node 2) in ")
        report("can drive_fault reset -> IDLE", cycles, "recovered")
        assert d.proc.poll() is None and d.proc.pid == pid
    finally:
        d.close()


def test_can_lost_heartbeat_that_comes_back_is_recovered_by_reset(tmp_path):
    """A drive's heartbeat lost mid-task (1 s timeout here): reset is REJECTED while it stays away;
    once it is back, reset answers IDLE and a task runs again, without a restart."""
    d = can_daemon(tmp_path)
    try:
        latched = latch_can_fault(d, "heartbeat", 1, CAN_FAULT_HEARTBEAT)
        reply = reset_reply(d)
        assert reply["error"]["code"] == "REJECTED" and reply["error"]["message"].endswith(
            "heartbeat lost on joint1 (node 1) not recovered within 200 cycles: no heartbeat from joint1 "
            "(node 1) within 1000 ms"), reply
        assert d.status()["mode"] == "FAULT"
        inject(d, "none")  # the heartbeat producer runs again
        cycles = recovered_then_runs_a_task(d, latched["fault"]["seq"],
                                            "can plant: recovered from heartbeat lost on joint1 (node 1) in ")
        report("can heartbeat reset -> IDLE", cycles, "recovered")
    finally:
        d.close()
