"""`itbot tune` (itbot/tune.py): the written preset is the controller the trial measured (the sweep
re-run with it gives the recorded objectives bit for bit, and itbot sim / itbot rt read it), the Pareto
front and the choice, and refusal of bad arguments before anything runs."""

import csv
import math
import subprocess
import sys
from dataclasses import asdict, replace

import pytest

from itbot.sweep import DEFAULT_SPEC, execute
from itbot.tune import BASELINE, Trial, choose, objectives, pareto
from rt_core import control
from rtd.config import load_config


def itbot(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "itbot", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


def test_tune_writes_a_preset_that_is_the_trial_it_reports(tmp_path):
    # 3 trials on 2 plants, 4.2 s of the simple task (its first dwell is 3-4 s): seconds
    r = itbot("tune", "--trials", "3", "--plants", "2", "--duration", "4.2", "--seed", "5", "--workers", "1",
              "--out", "out", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert [row["trial"] for row in rows] == [BASELINE, "0", "1", "2"]
    assert (out / "pareto.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "[tune] trial 2 (3/3)" in r.stderr

    # the preset file is a complete [controller] table that the daemon's config loader accepts ...
    cfg = load_config(out / "preset.toml")
    header = (out / "preset.toml").read_text().splitlines()[0]
    chosen = next(row for row in rows if header.startswith(f"# itbot tune, trial {row['trial']} "))
    assert cfg.controller.kp[0] == float(chosen["kp [1/s^2]"])
    assert cfg.controller.measurement == chosen["measurement"]
    # ... and re-running the tuning's plants with it reproduces the trial's objectives exactly
    spec = replace(DEFAULT_SPEC, seed=5, plants=2, scenarios=("simple-task",), duration=4.2,
                   controllers=(("again", asdict(cfg.controller)),))
    track, hold, _, _ = objectives(execute(spec, workers=1))
    assert repr(track) == chosen["p95 max joint MAE [rad]"] and repr(hold) == chosen[
        "p95 max joint ripple at rest [N m]"]
    # the baseline row is the shipped preset measured on the same plants
    spec = replace(spec, controllers=(("tuned", asdict(control.PRESETS[BASELINE])),))
    assert repr(objectives(execute(spec, workers=1))[0]) == rows[0]["p95 max joint MAE [rad]"]

    # itbot sim reads the same file as its controller
    r = itbot("sim", "--scenario", "simple-task", "--duration", "0.2", "--config", "out/preset.toml",
              "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr


def _trial(n, tracking, hold, faulted=0):
    return Trial(n, control.PRESETS[BASELINE], tracking, hold, faulted, 0)


def test_pareto_front_and_choice():
    base = _trial(-1, 1.0, 3.0)
    trials = [_trial(0, 0.9, 4.0), _trial(1, 1.0, 2.0), _trial(2, 1.1, 1.0), _trial(3, 1.2, 2.5),
              _trial(4, 0.5, 0.5, faulted=1), _trial(5, 1.0, 2.0)]
    assert [t.number for t in pareto(trials)] == [4]  # the faulted trial dominates all: the front is raw
    usable = [t for t in trials if t.usable]
    assert [t.number for t in pareto(usable)] == [0, 1, 5, 2]  # 3 is beaten by 1; 1 and 5 tie
    # no worse than the baseline on both (<= 1.0, <= 3.0), then the smoothest: trial 1 (first of the tie)
    assert choose(trials, base).number == 1
    # none as good on both: the best tracking of those no rougher than the baseline, else of all
    assert choose([_trial(0, 2.0, 0.1), _trial(1, 1.5, 5.0)], base).number == 0
    assert choose([_trial(0, 2.0, 4.0), _trial(1, 1.5, 5.0)], base).number == 1
    assert math.isinf(objectives([{"mae j1 [rad]": math.nan, "mae j2 [rad]": 0.0, "ripple j1 [N m]": 1.0,
                                   "ripple j2 [N m]": 1.0, "faults [-]": 0, "sat j1 [s]": 0.0,
                                   "sat j2 [s]": 0.0}])[0])


@pytest.mark.parametrize("args, needle", [
    (("--trials", "0"), "--trials 0"),
    (("--scenario", "paper-s3"), "no reference rests"),
    (("--scenario", "simple-task", "--duration", "2.0"), "no reference rests"),
    (("--plants", "0"), "--plants 0"),
])
def test_bad_tune_arguments_are_one_line_exit_2_and_nothing_runs(tmp_path, args, needle):
    r = itbot("tune", *args, "--out", "out", cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not (tmp_path / "out").exists()
