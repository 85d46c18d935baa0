"""The operator's first hour (issue 13), in virtual time: the default machine (vertical arm, the
`virtual` plant at its rest pose, default safety settings) driven through the compiled cycle exactly
as the daemon drives it, faster than real time. Physics asserted on the plant's true joint angles."""

import numpy as np
import pytest
from closed_loop import Loop

from model.arm import rest_pose
from rt_core import mailbox as MB
from rt_core import state as ST
from rt_core.plant import SENS_TRUE_DQ1
from rt_core.telemetry import T_QREF1, T_QTRUE1
from wire.state import MODE_ENABLED, MODE_ESTOP, MODE_IDLE, MODE_RUNNING

CYCLE = 1e-3  # s: the default RT period


def true_q(loop, first=0):
    return np.array(loop.rows[first:])[:, T_QTRUE1:T_QTRUE1 + 2]


def run_to_end(loop, task="simple"):
    """Enable, run `task` from wherever the arm is and wait until it has ended; returns its largest
    tracking error (rad, true angle against the reference)."""
    table = loop.start(task)
    first = len(loop.rows)
    loop.step(len(table) + 5)
    assert loop.mode == MODE_ENABLED and loop.b.D[ST.D_TASK] == 0.0
    rows = np.array(loop.rows[first:])
    return np.abs(rows[:, T_QTRUE1:T_QTRUE1 + 2] - rows[:, T_QREF1:T_QREF1 + 2]).max()


def estop_mid_task(loop, after_s):
    """Start the simple task, e-stop it `after_s` into the run; returns how far the arm coasted (rad)
    and how far it moved in the 3 s after it came to rest (rad)."""
    loop.start("simple")
    loop.step(int(after_s / CYCLE))
    assert loop.mode == MODE_RUNNING
    at_estop = true_q(loop, -1)[0]
    loop.b.D[ST.D_ESTOP_REQ] = 1.0
    loop.step()
    assert loop.mode == MODE_ESTOP and np.all(loop.b.tau == 0.0)
    while np.abs(loop.b.sens[SENS_TRUE_DQ1:SENS_TRUE_DQ1 + 2]).max() > 0.0:
        loop.step()
    rest = true_q(loop, -1)[0]
    first = len(loop.rows)
    loop.step(3000)
    return np.abs(rest - at_estop).max(), np.abs(true_q(loop, first) - rest).max()


def test_a_fresh_default_machine_survives_three_estops_in_a_row():
    """Done-when of issue 13: on the default (vertical) machine the arm stays put in 10 s of IDLE;
    enable and `simple` succeed; e-stopped mid-task, the arm stays within 5 mrad of where it came
    to rest; reset, enable and `simple` succeed again, three times in a row, no restart."""
    loop = Loop("vertical", "none", q0=None)
    assert np.array_equal(loop.plant.emulation.X[:2], rest_pose())
    loop.step(10_000)
    idle_motion = np.abs(true_q(loop) - true_q(loop)[0]).max()
    assert idle_motion < 1e-3
    errors, coasts, drifts = [run_to_end(loop)], [], []
    for after_s in (2.5, 4.0, 5.5):  # on the way out, at the far dwell, on the way back
        coast, drift = estop_mid_task(loop, after_s)
        coasts.append(coast)
        drifts.append(drift)
        loop.command(MB.CMD_RESET)
        assert loop.mode == MODE_IDLE
        errors.append(run_to_end(loop))  # from wherever the e-stop left the arm: via the approach
    print(f"\n[first hour] IDLE 10 s: {idle_motion:.6f} rad; e-stops coasted "
          f"{', '.join(f'{c:.4f}' for c in coasts)} rad, then moved {max(drifts):.6f} rad in 3 s; "
          f"tracking error of the four runs at most {max(errors):.4f} rad")
    assert max(drifts) < 5e-3
    assert max(errors) < 0.01


SHORT = {"move_time": 1.0, "dwell": 0.2}  # the simple task, quicker: the approach is what is tested
POSES = {  # reachable poses inside the soft limits (elbow up, the simple task's branch), rad
    "handle below the workspace floor": (0.0, 0.6),
    "joint 1 beyond its 85 deg range, inside the soft limit": (1.50, 1.4),
    "arm nearly stretched, handle high on the left": (-0.9, 2.9),
    "arm nearly folded": (0.6, 0.35),
}


def test_a_task_starts_from_reachable_poses_via_its_approach():
    """From each pose the simple task succeeds: an approach phase first (joint space, slow, inward:
    the handle never goes further outside the workspace than where it started), then the task."""
    from model.arm import forward_kinematics
    from model.params import DEFAULT_PARAMS

    r = DEFAULT_PARAMS.robot
    for what, q0 in POSES.items():
        loop = Loop("vertical", "none", q0=q0)
        table = loop.start("simple", SHORT)
        first = len(loop.rows)
        loop.step(len(table) + 5)
        assert loop.mode == MODE_ENABLED and loop.b.D[ST.D_TASK] == 0.0, what
        q = true_q(loop, first)
        below = np.maximum(r.ws_y_min - np.array([forward_kinematics(x)[1] for x in q[::50]]), 0.0)
        err = np.abs(q - np.array(loop.rows[first:])[:, T_QREF1:T_QREF1 + 2]).max()
        assert below.max() <= max(r.ws_y_min - forward_kinematics(q0)[1], 0.0) + 1e-3, what
        assert err < 0.01, (what, err)


def test_an_arm_outside_its_soft_limits_comes_back_with_the_recovery_commands():
    """Joint 1 at 100 deg (beyond its 87.9 deg soft limit: the arm was pushed there with the drives
    off): enable is refused naming the fix; in recovery mode an outward jog is refused by planning,
    and the cycle itself stops any outward drift at the ratcheting bound; `home` brings it back,
    and recovery mode ends once it is inside."""
    from rt_core.safety import F_JOINT_LIMIT, L_QMAX, L_REC_MARGIN
    from rt_core.tasks import plan_home, plan_jog
    from rt_core.trajectory import TrajectoryError

    q0 = (1.75, 1.0)
    loop = Loop("vertical", "none", q0=q0)
    loop.step(200)
    cid = loop.b.post(MB.CMD_ENABLE)
    loop.step()
    ack = loop.b.ack(cid)
    assert (ack.code, ack.reason, ack.joint) == (MB.ACK_REJECTED, MB.R_OUT_OF_LIMITS, 1)
    loop.command(MB.CMD_ENABLE, 1.0)  # enable --recovery
    assert loop.mode == MODE_ENABLED and loop.b.D[ST.D_RECOVERY] == 1.0
    loop.step(300)
    q_hat = loop.b.out[4:6].copy()
    try:
        plan_jog(q_hat, "q1", 0.05, loop.params)
        raise AssertionError("an outward jog was planned")
    except TrajectoryError as exc:
        assert "further beyond" in str(exc)
    inward = plan_jog(q_hat, "q1", -0.05, loop.params)  # a jog back is fine
    assert inward.q[-1, 0] < q_hat[0]
    traj = plan_home(q_hat, loop.params)
    loop.command(MB.CMD_START, loop.b.stage_task(traj.ref_array()), 0.0)
    first = len(loop.rows)
    bounds = []
    for _ in range(len(traj) + 100):  # a move ends with a short smooth stop (its end speed is ~1e-16)
        loop.step()
        if loop.b.D[ST.D_RECOVERY]:
            bounds.append(loop.b.D[ST.D_QHI])
    assert loop.mode == MODE_ENABLED and loop.b.D[ST.D_RECOVERY] == 0.0
    assert np.all(np.diff(bounds) <= 0.0) and bounds[0] <= q0[0] + loop.b.L[L_REC_MARGIN] + 1e-3
    assert np.abs(true_q(loop, -1)[0] - rest_pose()).max() < 2e-3
    assert true_q(loop, first)[:, 0].max() <= q0[0] + 1e-3  # it never went further out

    # and the cycle enforces it on its own: enabled in recovery, the arm pushed outward trips at the bound
    loop = Loop("vertical", "none", q0=q0)
    loop.step(200)
    loop.command(MB.CMD_ENABLE, 1.0)
    loop.step(100)
    loop.plant.inject_disturbance([40.0, 0.0])  # a hard push outward, beyond what the hold can resist
    for _ in range(2000):
        loop.step()
        if loop.mode != MODE_ENABLED:
            break
    D = loop.b.D
    assert int(D[ST.D_FAULT]) == F_JOINT_LIMIT and D[ST.D_FAULT_VALUE] > loop.b.L[L_QMAX]
    assert D[ST.D_FAULT_VALUE] <= q0[0] + loop.b.L[L_REC_MARGIN] + 0.01


def _wait_ended(d, timeout=30.0):
    import time

    deadline = time.monotonic() + timeout
    while (st := d.status())["mode"] != "ENABLED" or st["task"] is not None:
        assert time.monotonic() < deadline and st["mode"] in ("ENABLED", "RUNNING", "STOPPING"), st
        time.sleep(0.05)
    return st


@pytest.mark.slow
def test_recovery_commands_and_refusals_that_name_the_fix_on_a_real_daemon(tmp_path):
    """The daemon as a user meets it (a subprocess, its own endpoints): an arm outside its soft
    limits at start-up, what status says, the refusal that names the command, enable --recovery,
    an outward jog refused, home, move (Cartesian), jog, then reset --pose rest in IDLE and after
    an e-stop."""
    from daemon_process import Daemon

    d = Daemon(tmp_path, q0=(1.75, 1.0))
    try:
        st = d.wait_ready()
        ep = f" --endpoint {d.cmd}"
        assert st["mode"] == "IDLE" and st["arm"]["outside"][0]["joint"] == 1
        assert st["brake"]["state"] == "engaged"
        assert st["notices"][0]["level"] == "warn" and "beyond its soft limit" in st["notices"][0]["what"]
        assert st["next"].startswith(f"itbot hmi enable --recovery{ep}, then itbot hmi home{ep}")
        reply = d.call("enable")
        assert reply["error"]["code"] == "REJECTED"
        fix = f"bring it back: itbot hmi enable --recovery{ep}, then itbot hmi home{ep}"
        assert fix in reply["error"]["message"]
        res = d.ok("enable", {"recovery": True})
        assert res["mode"] == "ENABLED" and res["recovery"] and res["brake"] == "released"
        st = d.status()
        assert st["recovery"]["active"] and st["next"] == f"itbot hmi home{ep}"
        reply = d.call("jog", {"axis": "q1", "delta": 0.05})
        assert reply["error"]["code"] == "BAD_ARGS" and "further beyond" in reply["error"]["message"]
        res = d.ok("home")
        assert res["task"] == "home" and res["phases"][0]["name"] == "home"
        assert d.status()["task_phase"] == "home"
        st = _wait_ended(d)
        assert not st["recovery"]["active"] and not st["arm"]["outside"]
        assert np.abs(np.array(st["arm"]["q"]) - rest_pose()).max() < 2e-3
        res = d.ok("move", {"xy": [0.25, 0.30], "speed": 0.15})
        st = _wait_ended(d)
        assert np.abs(np.array(st["arm"]["x"]) - (0.25, 0.30)).max() < 2e-3
        d.ok("jog", {"axis": "y", "delta": 0.02})
        st = _wait_ended(d)
        assert abs(st["arm"]["x"][1] - 0.32) < 2e-3
        assert d.call("move", {"q": [0.3, 1.0], "xy": [0.2, 0.3]})["error"]["code"] == "BAD_ARGS"
        res = d.ok("start", {"task": "simple", "params": SHORT})
        assert [p["name"] for p in res["phases"]][0] == "approach"  # not at the task's first point
        assert d.status()["task_phase"] == "approach"
        d.ok("stop")
        _wait_ended(d)
        assert d.ok("disable")["brake"] == "engaged"  # the torque went once they had clamped
        res = d.ok("reset", {"pose": "rest"})  # simulation: carry the arm back, in IDLE
        assert res["mode"] == "IDLE" and np.allclose(res["repositioned"], rest_pose())
        st = d.status()
        assert st["estimator_ready"] and np.abs(np.array(st["arm"]["q"]) - rest_pose()).max() < 2e-3
        reply = d.call("start", {"task": "simple"})
        assert reply["error"]["code"] == "INVALID_STATE"
        assert reply["error"]["message"].endswith(f"first: itbot hmi enable{ep}")
        d.ok("estop")
        st = d.status()
        assert st["notices"][0]["what"].startswith("E-STOP") and st["next"] == f"itbot hmi reset{ep}"
        assert d.ok("reset", {"pose": "rest"})["mode"] == "IDLE"
        assert d.call("reset")["error"]["message"].endswith("there is nothing to reset")
    finally:
        d.close()


def free_drive(loop):
    """The default machine enabled at rest, then in free-drive."""
    from wire.state import MODE_FREE_DRIVE

    loop.step(200)
    loop.command(MB.CMD_ENABLE)
    loop.step(300)
    loop.command(MB.CMD_FREE_DRIVE_ON)
    assert loop.mode == MODE_FREE_DRIVE


def test_free_drive_holds_gravity_yields_to_a_hand_and_keeps_the_limits():
    """Done-when of issue 13: in free-drive the vertical arm does not sag (gravity held within 2 mrad
    at rest), a 5 N push moves the handle, the workspace floor stops a push down, and the speed
    limit holds the arm back under a hard push."""
    from model.arm import forward_kinematics
    from model.params import DEFAULT_PARAMS
    from rt_core.safety import SafetyConfig
    from wire.state import MODE_FREE_DRIVE

    loop = Loop("vertical", "none", q0=None)
    free_drive(loop)
    first = len(loop.rows)
    loop.step(3000)
    sag = np.abs(true_q(loop, first) - true_q(loop, first)[0]).max()
    x0 = forward_kinematics(true_q(loop, -1)[0])
    loop.plant.inject_hand_force([5.0, 0.0])
    loop.step(1000)
    moved = forward_kinematics(true_q(loop, -1)[0]) - x0
    loop.plant.inject_hand_force(None)  # let go: the damping brings it to rest
    loop.step(1500)
    loop.plant.inject_hand_force([0.0, -5.0])  # down onto the workspace floor, for 4 s
    first = len(loop.rows)
    loop.step(4000)
    lowest = min(forward_kinematics(q)[1] for q in true_q(loop, first)[::10])  # the impact
    resting = forward_kinematics(true_q(loop, -1)[0])[1]
    loop.plant.inject_hand_force([0.0, 20.0])  # a hard push up: the speed limit holds it back
    speeds = []
    for _ in range(600):
        loop.step()
        speeds.append(np.abs(loop.b.sens[SENS_TRUE_DQ1:SENS_TRUE_DQ1 + 2]).max())
    loop.plant.inject_hand_force(None)
    loop.step(2000)
    assert loop.mode == MODE_FREE_DRIVE and loop.b.D[ST.D_FAULT] == 0.0
    limit = SafetyConfig().free_drive_speed
    print(f"\n[free-drive] sag at rest over 3 s {sag * 1e3:.3f} mrad; 5 N for 1 s moved the handle "
          f"{np.hypot(*moved) * 1e3:.0f} mm; pushed down with 5 N the handle rests at {resting * 1e3:.1f} "
          f"mm, {lowest * 1e3:.1f} mm at the impact (floor {DEFAULT_PARAMS.robot.ws_y_min * 1e3:.0f} mm); "
          f"20 N up: joint speed at most {max(speeds):.3f} rad/s (limit {limit} rad/s)")
    assert sag < 2e-3
    assert np.hypot(*moved) > 0.02
    floor = DEFAULT_PARAMS.robot.ws_y_min
    assert floor - 0.0015 < resting < floor and lowest > floor - 0.005  # 5 N / 5000 N/m = 1 mm
    assert max(speeds) < limit + 0.4  # a soft limit: a strong damper above it (the hard one is 3 rad/s)
    loop.command(MB.CMD_FREE_DRIVE_OFF)
    loop.step(500)
    assert loop.mode == MODE_ENABLED


def test_free_drive_yields_to_a_measured_hand_under_the_hall_edge_estimator():
    """Teaching under `smooth-hold` (hall edges, the handle force sensor as a known input): in
    free-drive the measured push is the intended input, fed into the model, not cancelled (it was:
    the arm moved about 1 mm under 5 N and SENSOR_STUCK latched). A 5 N push for 1 s moves the handle,
    nothing trips, and the edge-timed estimate stays within 1 mrad of the true angle while pushed
    (and within 1.5 mrad in the 1.5 s after the hand lets go, where the arm comes to rest and the
    edges stop: docs/CONTROL.md section 9)."""
    from model.arm import forward_kinematics
    from rt_core.control import preset
    from rt_core.telemetry import T_QHAT1
    from wire.state import MODE_FREE_DRIVE

    loop = Loop("vertical", "none", q0=None, controller=preset("smooth-hold"))
    free_drive(loop)
    loop.step(500)
    x0 = forward_kinematics(true_q(loop, -1)[0])
    first = len(loop.rows)
    loop.plant.inject_hand_force([5.0, 0.0])
    loop.step(1000)
    moved = np.hypot(*(forward_kinematics(true_q(loop, -1)[0]) - x0))
    loop.plant.inject_hand_force(None)
    loop.step(1500)
    rows = np.array(loop.rows[first:])
    error = np.abs(rows[:, T_QHAT1:T_QHAT1 + 2] - rows[:, T_QTRUE1:T_QTRUE1 + 2]).max(axis=1)
    print(f"\n[free-drive, smooth-hold] 5 N for 1 s moved the handle {moved * 1e3:.0f} mm; estimate vs true "
          f"angle: pushed max {error[:1000].max() * 1e3:.2f} mrad, after letting go max "
          f"{error[1000:].max() * 1e3:.2f} mrad")
    assert loop.mode == MODE_FREE_DRIVE and loop.b.D[ST.D_FAULT] == 0.0
    assert moved > 0.05
    assert error[:1000].max() < 1e-3 and error[1000:].max() < 1.5e-3


def teach(loop, seconds=3.0, peak=5.0):
    """Guide the arm in free-drive with a smooth push out and back (a 5 N peak); returns the
    recording's times, measured angles (what `itbot hmi teach` records) and true angles."""
    from rt_core.telemetry import T_Q1, T_T

    free_drive(loop)
    first = len(loop.rows)
    for k in range(int(seconds / CYCLE)):
        s = k * CYCLE / seconds
        push = peak * np.sin(2 * np.pi * s) * (0.5 - 0.5 * np.cos(2 * np.pi * s))
        loop.plant.inject_hand_force([push, 0.0])
        loop.step()
    loop.plant.inject_hand_force(None)
    loop.step(1500)  # the damping brings it to rest
    rows = np.array(loop.rows[first:])
    loop.command(MB.CMD_FREE_DRIVE_OFF)
    return rows[:, T_T], rows[:, T_Q1:T_Q1 + 2], rows[:, T_QTRUE1:T_QTRUE1 + 2]


def replay(loop, spec):
    """Run a taught motion (its task spec) from where the arm is; returns the true angles of its
    replay phase and its reference."""
    from rt_core.tasks import build_task

    if loop.mode == MODE_IDLE:
        loop.step(200)
        loop.command(MB.CMD_ENABLE)
        loop.step(300)
    table = build_task(spec["task"], spec["params"], loop.params, loop.b.out[4:6].copy())
    phase = table.phases[-1]
    assert phase.name == "replay" and table.phases[0].name in ("approach", "replay")  # none if there
    loop.command(MB.CMD_START, loop.b.stage_task(table.ref_array()), 0.0)
    first = len(loop.rows)
    loop.step(len(table) + 100)
    assert loop.mode == MODE_ENABLED
    return true_q(loop, first)[phase.start:phase.stop], table.q[phase.start:phase.stop]


@pytest.mark.parametrize("seconds, peak", [(3.0, 5.0), (3.0, 4.0), (3.0, 6.0), (4.0, 5.0), (2.5, 5.0)])
def test_a_taught_motion_replays_as_it_was_taught(seconds, peak):
    """Teach in free-drive (a hand pushing the handle out and back for `seconds`, `peak` N), turn the
    recording into the replay task spec exactly as `itbot hmi teach` does (hmi.teach), replay it
    twice from two different poses. Measured in true joint angles, the replayed arm against the
    taught arm, sample by sample at the taught timing: within the 1 mrad of issue 13 wherever the
    taught arm moves (at least a count per waypoint step: 1.31 mrad / 20 ms = 0.065 rad/s), within
    1.5 hall counts where it rests or creeps (the counts say only which count the arm is in there,
    in the teaching as in each replay); the conditioned path keeps its tolerance to every sample and
    is within a count of the taught arm (docs/STATE_MACHINE.md "Teach and replay")."""
    from hmi.teach import task_spec
    from model.params import DEFAULT_PARAMS

    rpc = DEFAULT_PARAMS.joint1.rad_per_count
    loop = Loop("vertical", "none", q0=None)
    t, measured, taught = teach(loop, seconds, peak)
    spec = task_spec(t, measured)
    assert spec["task"] == "replay" and len(spec["params"]["points"]) == int((t[-1] - t[0]) / 0.02) + 1
    first, path = replay(loop, spec)  # from where the teaching ended
    loop.command(MB.CMD_DISABLE)
    loop.step(50)
    loop.plant.reposition(rest_pose())
    loop.b.D[ST.D_EST_INIT] = 0.0
    second, _ = replay(loop, spec)  # from the rest pose
    n = min(len(first), len(second), len(taught))
    moving = np.abs(np.gradient(taught[:n], CYCLE, axis=0)).max(axis=1) > rpc / spec["params"]["sample_time"]
    conditioned = np.abs(path[:n] - taught[:n]).max(axis=1)
    tolerance, outside = max(spec["taught"]["tolerance_rad"]), spec["taught"]["outside_tolerance_rad"]
    line = (f"\n[teach] {seconds} s, {peak} N: span {np.ptp(taught, axis=0).max():.3f} rad, moving "
            f"{moving.mean() * 100:.0f} %; path vs taught arm max {conditioned.max() * 1e3:.2f} mean "
            f"{conditioned.mean() * 1e3:.3f} mrad (within {tolerance * 1e3:.3f} + {outside * 1e3:.3f} of the "
            "samples); replayed vs taught arm (mrad, from where the teaching ended / from rest):")
    errors = [np.abs(replayed[:n] - taught[:n]).max(axis=1) for replayed in (first, second)]
    for what, part in (("moving max", lambda e: e[moving].max()), ("resting max", lambda e: e[~moving].max()),
                       ("p98", lambda e: np.percentile(e, 98)), ("mean", np.mean)):
        line += f" {what} {' / '.join(f'{part(e) * 1e3:.2f}' for e in errors)};"
    print(line)
    assert np.ptp(taught, axis=0).max() > 0.1 and moving.mean() > 0.4
    assert outside < 0.01e-3 and conditioned.max() < rpc
    for error in errors:
        assert error[moving].max() < 1e-3 and error[~moving].max() < 1.5 * rpc


@pytest.mark.slow
def test_teach_and_replay_from_the_command_line(tmp_path, capsys):
    """`itbot hmi teach FILE` against a daemon while a simulated hand pushes the handle
    (`inject_fault hand_force`), then `itbot hmi run --spec FILE --wait`: the spec holds the guided
    motion, and the replay runs to its end."""
    import json
    import threading
    import time

    from daemon_process import CONFIG, Daemon

    from itbot.cli import main

    injectable = CONFIG.format(silence=100, extra="") + "[daemon]\nallow_fault_injection = true\n"
    d = Daemon(tmp_path, config=injectable)
    try:
        d.wait_ready()
        d.ok("enable")
        ep = ["--endpoint", d.cmd, "--telemetry-endpoint", d.tel]

        def hand():  # pushes once teaching has put the arm in free-drive, so its 2.4 s fit in the 4 s
            deadline = time.monotonic() + 30.0
            while d.status()["mode"] != "FREE_DRIVE" and time.monotonic() < deadline:
                time.sleep(0.02)
            for force, hold in (([0.0, 0.0], 0.3), ([6.0, 0.0], 1.0), ([-6.0, 0.0], 1.0), ([0.0, 0.0], 0.1)):
                time.sleep(hold)
                assert d.ok("inject_fault", {"fault": "hand_force", "force": force})["fault"] == "hand_force"
                if force[0]:
                    assert d.status()["mode"] == "FREE_DRIVE"

        pusher = threading.Thread(target=hand)
        pusher.start()
        spec_file, figure = tmp_path / "taught.json", tmp_path / "taught.png"
        assert main(["hmi", *ep, "teach", str(spec_file), "--duration", "4.0", "--plot", str(figure)]) == 0
        pusher.join()
        assert f"replay: itbot hmi run --spec {spec_file}" in capsys.readouterr().out
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        spec = json.loads(spec_file.read_text())
        points = np.array(spec["params"]["points"])
        assert spec["task"] == "replay" and 150 < len(points) <= 201  # 4 s at 20 ms
        assert np.ptp(points[:, 0]) > 0.05  # the hand moved it
        assert d.wait_mode("ENABLED")["mode"] == "ENABLED"  # free-drive off: a smooth stop if it still moved
        assert main(["hmi", *ep, "run", "--spec", str(spec_file), "--wait"]) == 0
        assert "replay ended: mode ENABLED" in capsys.readouterr().out
    finally:
        d.close()
