"""Therapy modes (rt_core.therapy, docs/THERAPY.md section 4) in the daemon's own compiled cycle
against the emulated robot and the patient model (tests/closed_loop.py): the robot's share of the
work measured with the session report's metric (hmi.session), the error bound, bumpless switches,
bad requests. `pytest -s` prints the figures of docs/THERAPY.md."""

import copy
import math
import os

import numpy as np
import pytest
from closed_loop import Loop

from hmi.session import Session, session_metrics
from model.interaction import interaction_preset, pack_interaction
from rt_core import cycle as C
from rt_core import mailbox as MB
from rt_core import state as ST
from rt_core.control import ControllerConfig
from rt_core.safety import SafetyConfig
from rt_core.tasks import build_task
from rt_core.telemetry import T_Q1, T_QHAT1, T_TAU1
from rt_core.therapy import TH_ASSIST, TH_PASSIVE, TH_RESISTIVE, TH_STEP, THERAPY_MODES, TherapyConfig
from wire.state import MODE_ENABLED, MODE_FREE_DRIVE, MODE_RUNNING, STATE_OFFSETS

CONFIG = TherapyConfig()
BOUND = CONFIG.bound  # 5 mm
REPETITIONS = 5


def _loop(therapy=CONFIG):
    loop = Loop("vertical", "none")
    loop.b = C.RtBuffers(loop.params, ControllerConfig(), SafetyConfig(), therapy=therapy)
    return loop


def _start_with_patient(loop, patient, mode, **settings):
    """Enable, start the repetitive task with its therapy mode, and put the patient on the handle
    with the cue in step with the task's first reach (after its approach); returns the row index of
    that reach."""
    loop.step(200)
    loop.command(MB.CMD_ENABLE)
    loop.step(300)
    q = loop.b.row[T_QHAT1:T_QHAT1 + 2].copy()
    task = build_task("repetitive", {"cycles": REPETITIONS}, loop.params, q)
    serial = loop.b.stage_task(task.ref_array())
    loop.b.stage_therapy(loop.b.therapy.settings(mode, **settings), with_start=True)
    loop.command(MB.CMD_START, serial, 0.0)
    approach = task.phases[1].start
    emulation = loop.plant.emulation  # the hand joins now, its cue timed from here
    emulation.I = pack_interaction(interaction_preset(patient, cue_start=approach * 1e-3))
    emulation.interaction = patient
    emulation.patient_joins()
    return len(loop.rows) + approach


def _field(rows, key, width=2):
    o = STATE_OFFSETS[key]
    return rows[:, o:o + width]


def _session_run(patient, mode):
    loop = _loop()
    first = _start_with_patient(loop, patient, mode)
    while loop.mode == MODE_RUNNING:
        loop.step()
    rows = np.array(loop.rows[first:])
    rows = rows[rows[:, STATE_OFFSETS["mode"]] == MODE_RUNNING]
    s = Session(_field(rows, "t", 1)[:, 0] - rows[0, STATE_OFFSETS["t"]], _field(rows, "q_hat"),
                _field(rows, "dq_hat"), _field(rows, "x"), _field(rows, "x_ref"), _field(rows, "tau_patient"),
                _field(rows, "f_patient"))
    m = session_metrics(s)
    return {"end_mode": loop.mode, "fault": int(loop.b.D[ST.D_FAULT]), "metrics": m,
            "shares": [r["robot_share_pct"] for r in m["per_repetition"]],
            "max_error": float(np.nanmax(rows[:, STATE_OFFSETS["handle_error"]])),
            "assistance": rows[:, STATE_OFFSETS["assistance"]], "therapy": rows[:, STATE_OFFSETS["therapy"]],
            "t": s.t, "error": rows[:, STATE_OFFSETS["handle_error"]]}


def _figure(runs, path):
    """docs/figures/therapy-assist.png: robot share per repetition, assistance and handle error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for (patient, mode), r in runs.items():
        style = dict(color="C0" if patient.startswith("capable") else "C3",
                     ls="-" if mode == "assist" else "--")
        label = f"{patient}, {mode}"
        ax[0].plot(range(1, len(r["shares"]) + 1), r["shares"], "o", label=label, **style)
        if mode == "assist":
            ax[1].plot(r["t"], r["assistance"], lw=0.8, label=label, **style)
            ax[2].plot(r["t"], 1e3 * r["error"], lw=0.8, label=label, **style)
    ax[0].axhline(30.0, color="k", lw=0.6, ls=":")
    ax[0].set_xticks(range(1, REPETITIONS + 1))
    ax[0].set(xlabel="repetition", ylabel="robot share of the work (%)", ylim=(0, 100),
              title="robot's share per repetition")
    ax[1].set(xlabel="time in the task (s)", ylabel="assistance a (-)", ylim=(-0.02, 1.02),
              title="assist-as-needed: assistance level")
    ax[2].axhline(1e3 * BOUND, color="k", lw=0.6, ls=":", label="bound")
    ax[2].set(xlabel="time in the task (s)", ylabel="handle error (mm)", title="handle error")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@pytest.fixture(scope="module")
def runs():
    out = {(p, m): _session_run(p, m) for p in ("capable-patient", "weak-patient")
           for m in ("passive", "assist")}
    print("\npatient          mode     robot share per repetition (%)      max |e| (mm)  mean assistance  "
          "patient / robot work (J)")
    for (p, m), r in out.items():
        print(f"{p:16s} {m:8s} {' '.join(f'{s:5.1f}' for s in r['shares']):34s} {1e3 * r['max_error']:8.2f} "
              f"{np.mean(r['assistance']):12.3f}     {r['metrics']['patient_work_j']:.3f} / "
              f"{r['metrics']['robot_work_j']:.3f}")
    if os.environ.get("ITBOT_THERAPY_FIGURE"):  # the figure of docs/THERAPY.md
        _figure(out, os.environ["ITBOT_THERAPY_FIGURE"])
    return out


def test_assist_as_needed_lets_a_capable_patient_lead_within_the_bound(runs):
    """The capable patient (tiring to 70 %) under assist-as-needed: the robot's share of the work is
    below 30 % in every one of the 5 repetitions and the handle error stays inside the 5 mm bound;
    the same patient under passive tracking is carried: the share climbs to ~50 % as they tire."""
    assist, passive = runs["capable-patient", "assist"], runs["capable-patient", "passive"]
    assert len(assist["shares"]) == REPETITIONS and np.all(assist["therapy"] == TH_ASSIST)
    assert max(assist["shares"]) < 30.0
    assert assist["max_error"] <= BOUND
    assert assist["end_mode"] == MODE_ENABLED and assist["fault"] == 0
    assert passive["shares"][-1] > 40.0 and np.all(passive["assistance"] == 1.0)
    assert assist["metrics"]["patient_work_j"] > 3 * passive["metrics"]["patient_work_j"]


def test_assist_as_needed_completes_the_task_of_a_weak_patient_within_the_bound(runs):
    """The weak patient (a fifth of the movement): the assistance grows to what they need, the task
    ends normally and the error never leaves the bound; they need about twice the capable patient's
    assistance, and the robot does about half the work, as in passive tracking."""
    weak, capable = runs["weak-patient", "assist"], runs["capable-patient", "assist"]
    assert len(weak["shares"]) == REPETITIONS
    assert weak["end_mode"] == MODE_ENABLED and weak["fault"] == 0
    assert weak["max_error"] <= BOUND
    assert np.mean(weak["assistance"]) > 1.5 * np.mean(capable["assistance"])
    assert min(weak["shares"]) > 40.0 and min(runs["weak-patient", "passive"]["shares"]) > 40.0


def _branch(loop):
    """An independent copy of the loop (daemon buffers and the emulated robot) from this cycle on."""
    twin = copy.copy(loop)
    twin.b, twin.plant, twin.rows = copy.deepcopy(loop.b), copy.deepcopy(loop.plant), []
    return twin


def _switch_effects(instant=False):
    """The capable patient's task, passive; at each of SWITCHES the run is branched: one branch
    switches the mode, the other does not. Returns, per switch, the RMS per-cycle torque change of the
    law in the 0.5 s before (N m), the largest per-cycle change of the torque the switch adds,
    tau_switched - tau_unswitched (N m), and over how many cycles: until the two arms are a hall count
    apart (from then on the quantisation noise of the two runs differs and swamps the comparison).
    `instant`: no transfer ramp."""
    loop = _loop()
    first = _start_with_patient(loop, "capable-patient", "passive")
    out = []
    for k, mode in SWITCHES:
        while len(loop.rows) < first + k:
            loop.step()
        tau = np.array(loop.rows[-500:])[:, T_TAU1:T_TAU1 + 2]
        normal = float(np.sqrt(np.mean(np.diff(tau, axis=0) ** 2)))
        twin = _branch(loop)
        if instant:
            loop.b.TH[TH_STEP] = 1.0
        loop.b.stage_therapy(CONFIG.settings(mode))
        loop.command(MB.CMD_THERAPY)
        assert loop.mode == MODE_RUNNING
        twin.step()
        loop.step(299)
        twin.step(299)
        a, b = np.array(loop.rows[-300:]), np.array(twin.rows)
        same = int(np.argmax(np.any(a[:, T_Q1:T_Q1 + 2] != b[:, T_Q1:T_Q1 + 2], axis=1))) or 300
        added = a[:same, T_TAU1:T_TAU1 + 2] - b[:same, T_TAU1:T_TAU1 + 2]
        out.append((normal, float(np.abs(np.diff(np.vstack([np.zeros(2), added]), axis=0)).max()), same))
    return out


SWITCHES = ((2500, "assist"), (6000, "resistive"), (9500, "passive"))


def test_switching_modes_while_running_is_bumpless():
    """At each switch (passive -> assist -> resistive -> passive, mid-task, the patient on the handle)
    the torque the switch adds (against the same run without it) changes per cycle by no more than
    the RMS per-cycle change of the commanded torque in the 0.5 s before: the transfer ramp spreads
    the change over 0.25 s. The same switches without the ramp exceed that bound: the test can tell."""
    effects = _switch_effects()
    print("\nswitch       law's RMS |d tau|/cycle before (N m)   switch: max |d added tau|/cycle (N m), "
          "over cycles   without the ramp")
    instant = _switch_effects(instant=True)
    for (_, mode), (normal, added, same), (_, hard, _) in zip(SWITCHES, effects, instant, strict=True):
        print(f"-> {mode:10s} {normal:20.4f} {added:32.5f} {same:8d} {hard:18.4f}")
    for normal, added, same in effects:
        assert added <= normal and same >= 5
    assert all(hard > normal for normal, hard, _ in instant[1:])  # passive -> assist decays slowly anyway


def test_resistive_mode_makes_the_patient_work_against_the_configured_force():
    """Resistive (5 N s/m and 2 N by default) against assist: the capable patient does more work;
    the robot does (almost) none on them; the error stays within the bound."""
    def run(mode):
        loop = _loop()
        first = _start_with_patient(loop, "capable-patient", mode)
        loop.step(8000)  # two repetitions
        rows = np.array(loop.rows[first:])
        power = np.sum(_field(rows, "tau_patient") * _field(rows, "dq_hat"), axis=1) * 1e-3
        return (np.sum(np.clip(power, 0, None)), np.sum(np.clip(-power, 0, None)),
                np.nanmax(rows[:, STATE_OFFSETS["handle_error"]]), rows[:, STATE_OFFSETS["resistance"]], loop)
    patient_r, robot_r, err_r, weight, loop = run("resistive")
    patient_a, robot_a, err_a, _, _ = run("assist")
    print(f"\nfirst 8 s      patient work (J)  robot work (J)  max |e| (mm)\nassist    {patient_a:15.3f} "
          f"{robot_a:15.3f} {1e3 * err_a:12.2f}\nresistive {patient_r:15.3f} {robot_r:15.3f} "
          f"{1e3 * err_r:12.2f}")
    assert loop.mode == MODE_RUNNING and np.all(weight[500:] == 1.0)
    assert patient_r > 1.5 * patient_a and robot_r < 0.05 * patient_r
    assert err_r <= BOUND  # the resistance gives way as the assistance grows (4.48 mm measured)


def _allocations(mode, switch_to):
    """NRT allocations of 400 closed-loop cycles (plant exchange included) of the weak patient's task
    in `mode`, switching to `switch_to` half-way."""
    from numba.core.runtime import _nrt_python, rtsys

    loop = _loop()
    _start_with_patient(loop, "weak-patient", mode)
    loop.step(1500)
    _nrt_python.memsys_enable_stats()
    try:
        before = rtsys.get_allocation_stats().alloc
        loop.step(200)
        loop.b.stage_therapy(CONFIG.settings(switch_to))
        loop.command(MB.CMD_THERAPY)
        loop.step(199)
        return rtsys.get_allocation_stats().alloc - before
    finally:
        _nrt_python.memsys_disable_stats()


def test_the_therapy_law_does_not_allocate():
    """Assist, then resistive, allocates nothing, as passive tracking (the kernels compile without
    Numba's runtime, model.jit: not even the boxing of the array arguments allocates)."""
    assert _allocations("assist", "resistive") == _allocations("passive", "passive") == 0


def test_passive_mode_hands_the_law_the_task_reference_bit_for_bit():
    loop = _loop()
    _start_with_patient(loop, "weak-patient", "passive")
    for _ in range(300):
        loop.step()
        D = loop.b.D
        assert np.array_equal(D[ST.D_LAW:ST.D_LAW + 6], D[ST.D_REF:ST.D_REF + 6])


def test_a_mode_request_is_refused_where_it_is_not_allowed_and_changes_nothing():
    """The cycle takes CMD_THERAPY in IDLE, ENABLED, RUNNING and STOPPING only; in FREE_DRIVE (and
    FAULT, ESTOP) it answers INVALID_STATE and the mode in force stays."""
    loop = _loop()
    loop.step(200)
    loop.command(MB.CMD_ENABLE)
    loop.step(300)
    loop.command(MB.CMD_FREE_DRIVE_ON)
    assert loop.mode == MODE_FREE_DRIVE
    loop.b.stage_therapy(CONFIG.settings("assist"))
    cid = loop.b.post(MB.CMD_THERAPY)
    loop.step()
    assert loop.b.ack(cid).code == MB.ACK_INVALID_STATE
    assert loop.b.D[ST.D_THERAPY] == TH_PASSIVE and loop.mode == MODE_FREE_DRIVE
    loop.command(MB.CMD_FREE_DRIVE_OFF)
    loop.b.stage_therapy(CONFIG.settings("resistive", damping=10.0, force=1.0))
    loop.command(MB.CMD_THERAPY)
    assert loop.b.D[ST.D_THERAPY] == TH_RESISTIVE
    assert list(loop.b.D[ST.D_THERAPY + 2:ST.D_THERAPY + 4]) == [10, 1]


@pytest.mark.parametrize("request_, message", [
    (("bogus",), "therapy mode 'bogus': unknown; valid: passive, assist, resistive"),
    (("assist", 0.05), r"therapy bound = 0.05: must be in \[0.001, 0.006\] m \(\[therapy\] bound_max\)"),
    (("assist", math.nan), "therapy bound = nan: must be a finite number"),
    (("assist", math.inf), "therapy bound = inf: must be a finite number"),
    (("resistive", None, 25.0),
     r"therapy damping = 25.0: must be in \[0, 20\] N\*s/m \(\[therapy\] damping_max\)"),
    (("resistive", None, None, -1.0), r"therapy force = -1.0: must be in \[0, 5\] N"),
])
def test_bad_settings_are_refused_with_one_line_naming_the_bound(request_, message):
    with pytest.raises(ValueError, match=message) as info:
        CONFIG.settings(*request_)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("fields, message", [
    ({"bound": 0.01}, r"bound = 0.01: must be in \[0, 0.006\] m \(bound_max\)"),
    ({"growth_rate": 0.0}, r"growth_rate = 0.0: must be in \[0.1, 1000\] 1/s"),
    ({"force": 7.0}, r"force = 7.0: must be in \[0, 5\] N \(force_max\)"),
    ({"transfer_time": math.nan}, "transfer_time = nan: must be a finite number"),
])
def test_a_configuration_out_of_range_is_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        TherapyConfig(**fields)


def test_mode_names_are_the_protocols():
    from wire.protocol import COMMANDS

    assert tuple(COMMANDS["therapy"].args["mode"].choices) == (*THERAPY_MODES, "free")


def test_the_daemon_switches_modes_and_refuses_bad_requests_without_changing_the_mode(tmp_path):
    """`itbot rt` end to end (plain msgpack requests, and the `itbot hmi mode` command line): a bad
    mode, a bound beyond [therapy] bound_max, NaN, free-drive while a task runs, free as a task's
    mode: one clear error each, and the mode in force stays."""
    import subprocess
    import sys

    from daemon_process import Daemon

    d = Daemon(tmp_path)
    try:
        d.wait_ready()
        d.ok("enable")
        d.wait_mode("ENABLED")
        assert d.status()["therapy"]["mode"] == "passive"
        assert d.error("therapy", {"mode": "bogus"}) == "BAD_ARGS"
        reply = d.call("therapy", {"mode": "assist", "bound": 0.05})["error"]
        assert reply["code"] == "BAD_ARGS" and "bound_max" in reply["message"]
        assert "\n" not in reply["message"]
        assert d.error("therapy", {"mode": "assist", "bound": math.nan}) == "BAD_ARGS"
        assert d.error("therapy", {"mode": "free", "bound": 0.004}) == "BAD_ARGS"
        assert d.error("start", {"task": "simple", "therapy": {"mode": "free"}}) == "BAD_ARGS"
        too_strong = {"task": "simple", "therapy": {"mode": "assist", "force": 99.0}}
        assert d.error("start", too_strong) == "BAD_ARGS"
        assert d.status()["therapy"]["mode"] == "passive" and d.status()["mode"] == "ENABLED"
        started = d.ok("start", {"task": "simple", "therapy": {"mode": "assist", "bound": 0.004}})
        assert started["mode"] == "RUNNING" and started["therapy"]["mode"] == "assist"
        assert started["therapy"]["bound_m"] == 0.004
        reply = d.call("therapy", {"mode": "free"})["error"]
        assert reply["code"] == "INVALID_STATE" and "RUNNING" in reply["message"]
        assert d.status()["therapy"]["mode"] == "assist"
        hmi = [sys.executable, "-m", "itbot", "hmi", "--endpoint", d.cmd, "mode"]
        r = subprocess.run([*hmi, "resistive", "--bound", "0.05"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "bound_max" in r.stderr and len(r.stderr.strip().splitlines()) == 1
        r = subprocess.run([*hmi, "resistive", "--damping", "10"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "therapy mode resistive" in r.stdout, r.stderr
        assert "10.0 N s/m" in r.stdout
        st = d.status()
        assert st["therapy"]["mode"] == "resistive" and st["mode"] == "RUNNING"
        d.wait_mode("ENABLED", timeout=20.0)
        assert d.ok("therapy", {"mode": "free"})["mode"] == "FREE_DRIVE"
        assert d.status()["therapy"]["mode"] == "free"
        assert d.ok("therapy", {"mode": "passive"})["mode"] in ("ENABLED", "STOPPING")
        assert d.status()["therapy"]["mode"] == "passive"
    finally:
        d.close()


def test_the_command_line_therapy_request_merges_a_spec_files_and_needs_a_mode():
    from argparse import Namespace

    from itbot.commands.hmi import therapy_request

    def args(mode=None, bound=None, damping=None, force=None):
        return Namespace(therapy_mode=mode, bound=bound, damping=damping, force=force)

    assert therapy_request(args()) is None
    assert therapy_request(args(), {"mode": "assist", "bound": 0.003}) == {"mode": "assist", "bound": 0.003}
    assert therapy_request(args("resistive", damping=8.0), {"mode": "assist", "bound": 0.003}) == {
        "mode": "resistive", "bound": 0.003, "damping": 8.0}
    with pytest.raises(ValueError, match="--bound needs --mode"):
        therapy_request(args(bound=0.004))


def test_a_fault_or_an_estop_in_assist_keeps_the_safety_path_of_passive_tracking():
    """A lost heartbeat mid-task in assist (a Category 1 stop: the torque stays on while the arm
    stops) moves the law back to passive at the transfer rate, never in a step, and the stop ends
    with the brakes and the torque off as in passive tracking; an e-stop in assist zeroes the torque
    in the cycle that takes it."""
    from rt_core.safety import F_HEARTBEAT
    from wire.state import MODE_ESTOP, MODE_FAULT

    loop = _loop()
    _start_with_patient(loop, "weak-patient", "assist")
    loop.step(3000)
    assert loop.mode == MODE_RUNNING and loop.b.row[STATE_OFFSETS["assistance"]] < 0.9
    D = loop.b.D
    D[ST.D_HB_ARMED], D[ST.D_HB_DEADLINE] = 1.0, loop.t - 1.0  # the deadman expired
    first = len(loop.rows)
    loop.step(1500)
    rows = np.array(loop.rows[first:])
    assert D[ST.D_FAULT] == F_HEARTBEAT and loop.mode == MODE_FAULT
    a = rows[:, STATE_OFFSETS["assistance"]]
    holding = rows[:, T_TAU1] != 0.0
    ramp = a[1:holding.sum()]  # from the cycle after the latch (that one still ran the task's law)
    assert np.all(np.diff(ramp) >= 0.0) and np.diff(ramp).max() <= 1e-3 / CONFIG.transfer_time + 1e-12
    assert ramp[0] < 0.9 and ramp[-1] == 1.0
    assert not holding[-1] and np.all(rows[-100:, T_TAU1:T_TAU1 + 2] == 0.0)  # braked, torque off

    loop = _loop()
    _start_with_patient(loop, "weak-patient", "assist")
    loop.step(3000)
    loop.b.D[ST.D_ESTOP_REQ] = 1.0
    loop.step()
    assert loop.mode == MODE_ESTOP and np.all(loop.b.tau[:2] == 0.0)


@pytest.mark.parametrize("argv, words", [
    (["--mode", "warp"], "invalid choice: 'warp'"),
    (["--mode", "assist", "--bound", "0.02"], "therapy bound = 0.02: must be in [0.001, 0.006] m"),
    (["--mode", "assist", "--bound", "nan"], "therapy bound = nan: must be a finite number"),
    (["--mode", "resistive", "--damping", "inf"], "therapy damping = inf: must be a finite number"),
    (["--mode", "resistive", "--force", "6"], "therapy force = 6.0: must be in [0, 5] N"),
    (["--bound", "0.004"], "--bound needs --mode"),
    (["--mode", "assist", "--patient", "ghost"], "unknown interaction preset 'ghost'"),
])
def test_sim_refuses_a_bad_therapy_mode_in_one_line(argv, words, tmp_path):
    """`itbot sim --mode ...` with the daemon's own checks (TherapyConfig.settings): one line on
    stderr, exit 2, nothing simulated or written."""
    import subprocess
    import sys

    report = tmp_path / "report"
    proc = subprocess.run([sys.executable, "-m", "itbot", "sim", "--scenario", "repetitive-task", *argv,
                           "--report", str(report)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and words in proc.stderr, proc.stderr
    assert not report.exists()


def test_sim_runs_assist_as_needed_for_a_capable_patient(capsys):
    """`itbot sim --mode assist` runs the mode in the daemon's compiled cycle offline: the capable
    patient leads (the error grows from passive tracking's towards the bound, staying inside it) and
    the robot's share of the work falls, measured with the session report's metric; the report
    names the mode."""
    import json

    from itbot.cli import main

    def run(*mode):
        assert main(["sim", "--scenario", "repetitive-task", "--patient", "capable-patient", "--duration",
                     "6", "--json", *mode]) == 0
        return json.loads(capsys.readouterr().out)

    passive, assist = run(), run("--mode", "assist", "--bound", "0.004")
    assert passive["therapy"]["mode"] == "passive" and passive["therapy"]["assistance"] == 1.0
    assert assist["therapy"]["mode"] == "assist" and assist["therapy"]["bound_m"] == 0.004
    assert assist["therapy"]["assistance"] < 0.9
    assert passive["cart_max_err_mm"] < 1.0 < assist["cart_max_err_mm"] <= 4.0 * 1.005
    assert assist["final_mode"] == "ENABLED" and not assist["faults"]
    assert main(["sim", "--scenario", "repetitive-task", "--patient", "capable-patient", "--duration", "6",
                 "--mode", "assist"]) == 0
    assert "therapy mode: assist, bound 5.0 mm" in capsys.readouterr().out
