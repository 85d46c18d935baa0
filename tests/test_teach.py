"""Teach-and-replay conditioning (hmi.teach.condition) on a known motion seen through hall counts, and
the refusals of recordings and taught files that must not be replayed. The closed-loop replay of a
motion taught in free-drive is tests/test_first_hour.py."""

import json
import math

import numpy as np
import pytest
from test_hmi_cli import fake, hmi  # noqa: F401 - the fake daemon fixture and the CLI helper
from test_hmi_client import CATALOG

from hmi.teach import TeachError, condition, task_spec
from model.arm import inverse_kinematics
from model.params import DEFAULT_PARAMS as P
from rt_core.tasks import build_task, task_catalog
from rt_core.trajectory import TrajectoryError, spline_joint

RES = P.joint1.rad_per_count  # 1.309 mrad: one hall count
START = inverse_kinematics((0.15, 0.25), 1)


def hand_motion(duration=3.0, rest=0.5, dt=1e-3):
    """A guided motion at rest at both ends (`rest` s still before and after): out and back on joint 1
    with a wobble on joint 2, peaking near 0.4 rad/s, sampled every `dt` s. Returns t, true angles."""
    t = np.arange(0.0, duration + 2 * rest + dt / 2, dt)
    s = np.clip((t - rest) / duration, 0.0, 1.0)
    bump = 0.5 - 0.5 * np.cos(2 * np.pi * s)  # 0 -> 1 -> 0, at rest at both ends
    q = START + np.column_stack([0.25 * bump, 0.06 * np.sin(np.pi * s) ** 2 * np.sin(3 * np.pi * s)])
    return t, q + [0.37 * RES, -0.21 * RES]  # somewhere inside a count at rest, not on an edge


def counts(q):
    """What the hall-count plants report: the centre of the count's bin."""
    return (np.floor(q / RES) + 0.5) * RES


def boxcar(t, q, h=0.02):
    """The mean of the samples within half a step of each waypoint (the reconstruction before this one)."""
    n = int((t[-1] - t[0]) / h + 1e-9) + 1
    return np.array([q[np.abs(t - t[0] - k * h) <= h / 2].mean(axis=0) for k in range(n)])


def test_the_conditioned_path_keeps_to_every_count_and_follows_the_motion_between_its_edges():
    """A motion known exactly, seen through hall counts at 1 kHz with 30 ms of samples lost: the
    replay's reference (the task's own spline through the spec's waypoints) is inside every sample's
    count bin (the stated tolerance: half a count), at rest at both ends, and follows the true motion
    several times closer than the counts or their boxcar mean do where the arm moves."""
    t, truth = hand_motion()
    measured = counts(truth)
    kept = np.ones(t.size, bool)
    kept[1200:1230] = False  # a gap in the telemetry
    spec = task_spec(t[kept], measured[kept], lost=30)
    assert spec["taught"]["tolerance_rad"] == pytest.approx([RES / 2, RES / 2], rel=1e-9)
    ref = build_task("replay", spec["params"], P, spec["params"]["points"][0])
    path = ref.q[ref.phases[-1].start:ref.phases[-1].stop]
    n = min(len(path), t.size)
    outside = np.abs(path[:n] - measured[:n]) - RES / 2
    fit_error = np.abs(path[:n] - truth[:n]).max(axis=1)
    count_error = np.abs(measured[:n] - truth[:n]).max(axis=1)
    mean_error = np.abs(spline_joint(boxcar(t, measured), 0.02, P).q[:n] - truth[:n]).max(axis=1)
    moving = np.abs(np.gradient(truth[:n], t[:n], axis=0)).max(axis=1) > 0.05
    print(f"\n[condition] outside the counts at most {outside[kept[:n]].max() * 1e3:.4f} mrad; against the "
          f"true motion where it moves (> 0.05 rad/s): max {fit_error[moving].max() * 1e3:.3f} mrad, mean "
          f"{fit_error[moving].mean() * 1e3:.3f} (the counts: mean {count_error[moving].mean() * 1e3:.3f}; "
          f"their boxcar mean: max {mean_error[moving].max() * 1e3:.3f}, mean "
          f"{mean_error[moving].mean() * 1e3:.3f}); at rest max {fit_error[~moving].max() * 1e3:.3f} mrad")
    assert outside[kept[:n]].max() < 0.01e-3 and spec["taught"]["outside_tolerance_rad"] < 0.01e-3
    assert np.all(ref.dq[0] == 0.0) and np.all(ref.dq[-1] == 0.0)
    assert fit_error[moving].max() < 0.5e-3 and fit_error[moving].max() < mean_error[moving].max()
    assert fit_error[moving].mean() < 0.5 * mean_error[moving].mean()
    assert fit_error[~moving].max() < 0.5 * RES  # at rest half a count is all the counts say


def test_a_recording_that_is_not_a_motion_is_refused_in_one_line():
    t, q = hand_motion(duration=1.0, rest=0.1)
    q = counts(q)
    nan = q.copy()
    nan[100, 1] = math.nan
    back = t.copy()
    back[300] = back[298]
    bad = [(t[:0], q[:0], "0 recorded in free-drive"), (t[:1], q[:1], "1 recorded"),
           (t, q[:-1], "not a recording"), (t, nan, "non-finite"), (back, q, "sample 300 at 0.298000 s"),
           (t[:15], q[:15], "at least one sample time"),
           (np.arange(61_000) * 1e-3, np.zeros((61_000, 2)), "more than the 3000 a task takes"),
           (t[:700], q[:700], "ends moving \\(joint 2 at 0.172 rad/s over 0.10 s"),  # cut mid-motion
           (t[500:], q[500:], "starts moving")]
    for times, angles, message in bad:
        with pytest.raises(TeachError, match=message) as err:
            task_spec(times, angles)
        assert "\n" not in str(err.value)
    with pytest.raises(TeachError, match=r"sample time 0.5 s: must be in \[0.005, 0.1\]"):
        condition(t, q, 0.5)


def test_a_taught_path_outside_the_limits_or_too_fast_is_refused_before_anything_moves():
    _, truth = hand_motion(duration=1.0, rest=0.1)
    points = truth[::20]
    beyond = points + [1.3, 0.0]  # joint 1 past its +85 deg
    low = points + [-1.0, 0.0]  # the handle below the workspace floor
    fast = np.vstack([points[:5], points[5:] + [0.3, 0.0]])  # 0.3 rad in 20 ms: 15 rad/s
    for path, message in ((beyond, "joint 1 position"), (low, "end-effector y"), (fast, "joint 1 velocity")):
        with pytest.raises(TrajectoryError, match=message) as err:
            build_task("replay", {"points": path.tolist()}, P, path[0])
        assert "\n" not in str(err.value)


@pytest.mark.parametrize("content, message", [
    ("", "is not a task spec (JSON)"),
    ("[1, 2]", 'expected {"task": NAME'),
    ('{"task": "replay", "params": {"points": []}}', "must have 2 to 3000 points, got 0"),
    ('{"task": "replay", "params": {"points": [[0.1, NaN], [0.2, 0.3]]}}', "must be two finite numbers"),
    ('{"task": "replay", "params": {"points": [[0.1, 0.2], [0.2, 0.3]], "sample_time": 2}}',
     r"must be in [0.005, 0.1] s"),
])
def test_a_bad_taught_file_gets_one_line_and_starts_nothing(fake, capsys, monkeypatch, tmp_path,  # noqa: F811
                                                            content, message):
    monkeypatch.setitem(CATALOG["tasks"], "replay", task_catalog()["tasks"]["replay"])
    spec = tmp_path / "taught.json"
    spec.write_text(content)
    assert hmi(fake, "enable") == 0
    capsys.readouterr()
    assert hmi(fake, "run", "--spec", str(spec)) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert "start" not in fake.cmds()


def test_the_spec_says_what_it_was_made_of():
    t, truth = hand_motion(duration=1.0, rest=0.2)
    spec = json.loads(json.dumps(task_spec(t, counts(truth), lost=3)))
    assert spec["task"] == "replay" and spec["params"]["sample_time"] == 0.02
    assert len(spec["params"]["points"]) == int((t[-1] - t[0]) / 0.02 + 1e-9) + 1
    taught = spec["taught"]
    assert taught["samples"] == t.size and taught["samples_lost"] == 3
    assert taught["duration_s"] == pytest.approx(1.4)


def test_teach_with_nothing_recorded_says_so_in_one_line_and_writes_nothing(fake, capsys, monkeypatch,  # noqa: F811
                                                                             tmp_path):
    """The daemon never reached free-drive (here: the recording comes back empty): exit 1, one line,
    no file."""
    from hmi import teach

    monkeypatch.setattr(teach, "record_free_drive", lambda client, sub, duration: ([], [], 0))
    out = tmp_path / "taught.json"
    assert hmi(fake, "teach", str(out), "--duration", "0.1") == 1
    err = capsys.readouterr().err
    assert "TEACH_FAILED: not enough samples to teach a motion: 0 recorded" in err
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and "nothing written" in errors[0] and not out.exists()


def test_the_taught_figure_shows_the_samples_and_the_path_in_degrees():
    """`itbot hmi teach --plot`: every axis labelled with its unit (the display convention), the
    path's distance from the samples drawn in degrees inside the tolerance band."""
    import matplotlib.pyplot as plt
    from test_units import assert_labelled, legend_texts

    from hmi.plots import taught_figure

    t, truth = hand_motion(duration=1.0, rest=0.2)
    fit = condition(t, counts(truth))
    fig = taught_figure(fit.t, fit.measured, fit.path, fit.tolerance, "test")
    assert_labelled(fig)
    legends = set(legend_texts(fig))
    assert {"joint 1 measured (samples)", "joint 1 replay path", "joint 2 path - sample"} <= legends
    distance = fig.axes[2].lines[0].get_ydata()  # row-major: joint 1 angle, joint 2 angle, joint 1 distance
    np.testing.assert_allclose(distance, np.degrees(fit.path[:, 0] - fit.measured[:, 0]))
    assert np.abs(distance).max() <= math.degrees(fit.tolerance[0] + fit.outside) + 1e-9
    plt.close(fig)
