"""`itbot hmi` against the fake daemon: output, --json, exit status, checks before anything moves."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from test_hmi_client import FakeDaemon, free_endpoint

from hmi.tasks import TaskParamError, check_task, parse_assignments
from itbot.cli import main
from wire import state as S


@pytest.fixture
def fake():
    d = FakeDaemon()
    yield d
    d.close()


def hmi(fake, *argv):
    return main(["hmi", "--endpoint", fake.endpoint, "--telemetry-endpoint", fake.telemetry_endpoint,
                 "--timeout", "1", *argv])


def test_status_text_and_json(fake, capsys):
    assert hmi(fake, "status") == 0
    text = capsys.readouterr().out
    assert "mode        IDLE (code 0)" in text and "late_max_us 12.5" in text
    assert hmi(fake, "status", "--json") == 0  # options after the action work too
    assert json.loads(capsys.readouterr().out)["mode"] == "IDLE"


def test_state_changes_and_exit_status(fake, capsys):
    assert hmi(fake, "disable") == 1  # the daemon refuses: INVALID_STATE
    assert "INVALID_STATE" in capsys.readouterr().err
    assert hmi(fake, "enable") == 0 and "mode ENABLED" in capsys.readouterr().out
    assert hmi(fake, "gains", "--kp", "18", "18", "--kd", "75", "75") == 0
    assert "kp [18.0, 18.0]" in capsys.readouterr().out
    assert hmi(fake, "gains", "--kp", "1", "-1") == 2  # the daemon's BAD_ARGS
    assert hmi(fake, "controller", "fbc", "--preset", "paper", "--json") == 0
    assert json.loads(capsys.readouterr().out) == {"kind": "fbc", "preset": "paper"}
    assert hmi(fake, "run", "simple", "-p", "move_time=2.5", "--param", "elbow=1") == 0
    assert hmi(fake, "stop") == 0
    assert hmi(fake, "estop", "--reason", "test", "--json") == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["mode"] == "ESTOP"
    assert hmi(fake, "reset") == 0 and fake.mode == S.MODE_IDLE
    start = next(r for r in fake.requests if r.cmd == "start")
    assert start.args == {"task": "simple", "params": {"move_time": 2.5, "elbow": "+1"}}  # typed


def test_run_wait_returns_when_the_task_ends(fake, capsys):
    assert hmi(fake, "enable") == 0
    capsys.readouterr()
    assert hmi(fake, "run", "repetitive", "-p", "cycles=2", "--wait", "--json") == 0
    out = json.loads(capsys.readouterr().out)
    assert out["started"]["task"] == "repetitive" and out["final"]["mode"] == "ENABLED"


@pytest.mark.parametrize("params, message", [
    (["--param", "bogus=1"], "unknown parameter 'bogus'; valid: x0, y0"),
    (["--param", "move_time=fast"], "'move_time' = 'fast': must be a number (s)"),
    (["--param", "move_time=0.1"], "must be in [0.5, 60.0] s"),
    (["--param", "move_time=nan"], "must be finite"),
    (["--param", "elbow=2"], "must be one of +1, -1"),
    (["--param", "x1=0.55", "--param", "y1=0.55"], "out of reach"),
    (["--param", "y0=0.05"], "must be in [0.1, 0.55] m"),
    (["--param", "move_time"], "expected NAME=VALUE"),
    (["--param", "dwell=1", "--param", "dwell=2"], "given twice"),
])
def test_invalid_task_parameters_are_refused_before_start(fake, capsys, params, message):
    assert hmi(fake, "enable") == 0
    capsys.readouterr()
    task = "repetitive" if "cycles" in params[-1] else "simple"
    assert hmi(fake, "run", task, *params) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert "start" not in fake.cmds() and fake.mode == S.MODE_ENABLED  # nothing was sent, nothing moved


def test_unknown_task_and_whole_numbers(fake, capsys):
    assert hmi(fake, "run", "dance") == 2 and "unknown task 'dance'; valid: simple, repetitive" in \
        capsys.readouterr().err
    assert hmi(fake, "run", "repetitive", "-p", "cycles=2.5", "--json") == 2
    assert json.loads(capsys.readouterr().out)["error"]["code"] == "BAD_ARGS"
    assert "start" not in fake.cmds()


def test_check_task_offline_catalog_and_parse():
    from rt_core.tasks import task_catalog  # the real catalog (numba is fine in this test process)

    cat = task_catalog()
    got = check_task(cat, "joint-move", {"q1_deg": "30", "q2_deg": "-45"})
    assert got == {"q1_deg": 30.0, "q2_deg": -45.0}
    with pytest.raises(TaskParamError, match=r"must be in \[-85.0, 85.0\] deg"):
        check_task(cat, "joint-move", {"q1_deg": "90"})
    with pytest.raises(TaskParamError, match="out of reach"):
        check_task(cat, "reach", {"x": "0.5", "y": "0.5"}, reach=(0.05, 0.55))
    assert check_task(cat, "repetitive", {"cycles": "3"}) == {"cycles": 3}
    assert parse_assignments(["a=1", " b = x "]) == {"a": "1", "b": "x"}


def test_no_daemon_exits_3_with_a_clear_message(capsys):
    ep = free_endpoint()
    assert main(["hmi", "--endpoint", ep, "--timeout", "0.2", "status"]) == 3
    err = capsys.readouterr().err
    assert "NO_REPLY" in err and ep in err and "itbot rt" in err
    assert main(["hmi", "--endpoint", ep, "--timeout", "0.2", "run", "simple", "--json"]) == 3
    assert json.loads(capsys.readouterr().out)["error"]["code"] == "NO_REPLY"


def test_bad_cli_arguments_exit_2(fake, capsys):
    assert hmi(fake, "--timeout", "0", "status") == 2
    with pytest.raises(SystemExit) as info:
        hmi(fake, "controller", "pid")
    assert info.value.code == 2


def test_tasks_lists_the_daemon_catalog(fake, capsys):
    assert hmi(fake, "tasks") == 0
    text = capsys.readouterr().out
    assert text.startswith("simple") and "-p cycles=" in text and "[1, 100] -" in text


def test_hmi_cli_loads_no_numba(fake):
    code = ("import sys; from itbot.cli import main; "
            f"rc = main(['hmi', '--endpoint', '{fake.endpoint}', 'status', '--json']); "
            "print(rc, 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip().splitlines()[-1] == "0 False"


def test_status_text_says_what_is_happening_and_what_to_type():
    """`itbot hmi status` on a status as the daemon sends it: the brakes, the arm against its limits,
    the task's phase, and a now / next pair per notice (the daemon's, rtd.guidance)."""
    from itbot.commands.hmi import _status_text
    from rtd.guidance import notices

    st = {"mode": "RUNNING", "mode_code": 2, "task": "simple", "task_phase": "approach",
          "brake": {"state": "released"}, "estimator_ready": True,
          "arm": {"q": [0.0, 0.6], "x": [0.087, 0.068], "outside": [], "inside_workspace": False}}
    st["notices"] = notices(st)
    text = _status_text(st)
    assert "brakes      released" in text and "phase       approach" in text
    assert "handle (+0.0870, +0.0680) m, inside the soft limits, outside the workspace box" in text
    assert "now         RUNNING simple: approach from where the arm was to the task's first point" in text
    assert "next        wait, or itbot hmi stop" in text
    assert st["notices"][0]["what"].startswith("RUNNING simple: approach")  # the workspace note waits
    idle = {**st, "mode": "IDLE", "task": None, "task_phase": None, "brake": {"state": "engaged"}}
    first, second = notices(idle)
    assert "outside the workspace box" in first["what"]
    assert first["fix"] == "itbot hmi enable, then itbot hmi home"
    assert second["what"] == "IDLE: drives off, the holding brakes hold the arm"
