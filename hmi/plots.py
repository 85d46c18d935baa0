"""Figures in the style of the paper (Figs 6-12): joint tracking, error, torque, Cartesian path.

Plain NumPy arrays in SI units, PNG files out (matplotlib's Agg backend, no display needed), labels
and display units from `hmi.units` (degrees, millimetres). Used by the offline simulator
(`itbot sim --plot`, `itbot reproduce`) and, through `plot_recording`, by `itbot hmi plot` and
`itbot demo` on MCAP recordings; imports no numba.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hmi import units  # noqa: E402


def finish_figure(fig: plt.Figure, title: str) -> plt.Figure:
    """The house style every figure ends with: a light grid on each axis, the title, a tight layout."""
    for a in fig.axes:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def joint_tracking_figure(t: np.ndarray, q: np.ndarray, q_ref: np.ndarray, tau: np.ndarray,
                          title: str) -> plt.Figure:
    """Figs 6-8 and 10/12 style: per joint (columns), reference vs actual angle, tracking error and
    commanded torque (rows); angles and errors in degrees (hmi.units), from SI inputs."""
    fig, ax = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    angle, error = units.JOINT_ANGLE, units.JOINT_ERROR
    for j, joint in enumerate(units.JOINTS):
        ax[0, j].plot(t, angle.scale * q_ref[:, j], "k--", lw=1.2,
                      label=units.series_label(joint, "reference"))
        ax[0, j].plot(t, angle.scale * q[:, j], "C0", lw=1.0, label=units.series_label(joint, "actual"))
        ax[0, j].set_ylabel(angle.label(f"{joint} "))
        ax[0, j].legend(loc="upper right", fontsize=8)
        ax[1, j].plot(t, error.scale * (q_ref[:, j] - q[:, j]), "C3", lw=0.8)
        ax[1, j].set_ylabel(error.label(f"{joint} "))
        ax[2, j].plot(t, tau[:, j], "C2", lw=0.8)
        ax[2, j].set_ylabel(units.TORQUE.label(f"{joint} "))
        ax[2, j].set_xlabel(units.TIME.label())
    return finish_figure(fig, title)


def cartesian_figure(t: np.ndarray, xy: np.ndarray, xy_ref: np.ndarray, title: str) -> plt.Figure:
    """Figs 9/11 style: handle path in the plane, x and y over time, x and y errors over time, all in
    millimetres (hmi.units), from positions in metres."""
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.5))
    pos, err = units.POSITION, units.CARTESIAN_ERROR
    p, p_ref = pos.scale * xy, pos.scale * xy_ref
    ax[0].plot(p_ref[:, 0], p_ref[:, 1], "k--", lw=1.2, label="reference path")
    ax[0].plot(p[:, 0], p[:, 1], "C0", lw=1.0, label="actual path")
    ax[0].set_xlabel(pos.label("x "))
    ax[0].set_ylabel(pos.label("y "))
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].legend(fontsize=8)
    for i, axis in enumerate(units.AXES):
        ax[1].plot(t, p_ref[:, i], "--", color=f"C{i}", lw=1.0, alpha=0.7,
                   label=units.series_label(axis, "reference"))
        ax[1].plot(t, p[:, i], color=f"C{i}", lw=0.9, label=units.series_label(axis, "actual"))
        ax[2].plot(t, err.scale * (xy_ref[:, i] - xy[:, i]), color=f"C{i}", lw=0.8,
                   label=units.series_label(axis, "error"))
    ax[1].set_ylabel(pos.label())
    ax[2].set_ylabel(err.label())
    for a in ax[1:]:
        a.set_xlabel(units.TIME.label())
        a.legend(fontsize=8)
    return finish_figure(fig, title)


def effort_figure(t: np.ndarray, f_est: np.ndarray, f_sd: np.ndarray, f_true: np.ndarray | None,
                  title: str, true_label: str = "true") -> plt.Figure:
    """The patient's handle force per axis (N, base frame): the estimate from the DFK
    (rt_core.effort) with its +-2 sigma band from the filter covariance and, where known, the true
    force (the simulator's patient model, or a force sensor) and the estimate's error."""
    fig, ax = plt.subplots(2, 2, figsize=(12, 6), sharex=True)
    force = units.FORCE
    for i, axis in enumerate(units.AXES):
        lo, hi = f_est[:, i] - 2.0 * f_sd[:, i], f_est[:, i] + 2.0 * f_sd[:, i]
        ax[0, i].fill_between(t, lo, hi, color="C0", alpha=0.15, lw=0, label="estimate +-2 sigma")
        if f_true is not None:
            ax[0, i].plot(t, f_true[:, i], "k", lw=1.0, label=units.series_label(axis, true_label))
            ax[1, i].plot(t, f_est[:, i] - f_true[:, i], "C3", lw=0.8)
        ax[0, i].plot(t, f_est[:, i], "C0", lw=0.9, label=units.series_label(axis, "estimate"))
        shown = f_est[:, i] if f_true is None else np.concatenate([f_est[:, i], f_true[:, i]])
        shown = shown[np.isfinite(shown)]
        if shown.size:  # the band's start-up width (the filter's prior) would flatten the curves
            a, b = np.percentile(shown, [0.5, 99.5])
            pad = max(1.0, 0.15 * (b - a))
            ax[0, i].set_ylim(a - pad, b + pad)
        ax[0, i].set_ylabel(force.label(f"{axis} "))
        ax[0, i].legend(loc="upper right", fontsize=8)
        ax[1, i].set_ylabel(f"{axis} error, estimate - {true_label} ({force.unit})")
        ax[1, i].set_xlabel(units.TIME.label())
    return finish_figure(fig, title)


def plot_effort(path: str | Path, t: np.ndarray, f_est: np.ndarray, f_sd: np.ndarray,
                f_true: np.ndarray | None, title: str, true_label: str = "true") -> Path:
    """`effort_figure` as a PNG."""
    return _save(effort_figure(t, f_est, f_sd, f_true, title, true_label), path)


def plot_joint_tracking(path: str | Path, t: np.ndarray, q: np.ndarray, q_ref: np.ndarray,
                        tau: np.ndarray, title: str) -> Path:
    """`joint_tracking_figure` as a PNG."""
    return _save(joint_tracking_figure(t, q, q_ref, tau, title), path)


def plot_cartesian(path: str | Path, t: np.ndarray, xy: np.ndarray, xy_ref: np.ndarray, title: str) -> Path:
    """`cartesian_figure` as a PNG."""
    return _save(cartesian_figure(t, xy, xy_ref, title), path)


def taught_figure(t: np.ndarray, measured: np.ndarray, path: np.ndarray, tolerance: tuple[float, float],
                  title: str) -> plt.Figure:
    """A taught motion (`itbot hmi teach --plot`): per joint (columns), the measured samples and the
    conditioned path the replay follows, and the path's distance from each sample against the
    tolerance band it keeps (rows); degrees (hmi.units), from SI inputs."""
    fig, ax = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    angle = units.JOINT_ANGLE
    t = t - t[0]
    for j, joint in enumerate(units.JOINTS):
        ax[0, j].step(t, angle.scale * measured[:, j], "C7", lw=0.8, where="post",
                      label=units.series_label(joint, "measured (samples)"))
        ax[0, j].plot(t, angle.scale * path[:, j], "C0", lw=1.2,
                      label=units.series_label(joint, "replay path"))
        ax[0, j].set_ylabel(angle.label(f"{joint} "))
        ax[0, j].legend(loc="upper right", fontsize=8)
        band = angle.scale * tolerance[j]
        ax[1, j].axhspan(-band, band, color="C2", alpha=0.15, label=f"tolerance ±{band:.4f} {angle.unit}")
        ax[1, j].plot(t, angle.scale * (path[:, j] - measured[:, j]), "C3", lw=0.6,
                      label=units.series_label(joint, "path - sample"))
        ax[1, j].set_ylabel(f"{joint} path - sample ({angle.unit})")
        ax[1, j].set_xlabel(units.TIME.label())
        ax[1, j].legend(loc="upper right", fontsize=8)
    return finish_figure(fig, title)


def plot_taught(path: str | Path, t: np.ndarray, measured: np.ndarray, replay_path: np.ndarray,
                tolerance: tuple[float, float], title: str) -> Path:
    """`taught_figure` as a PNG."""
    return _save(taught_figure(t, measured, replay_path, tolerance, title), path)


def plot_recording(recording: str | Path, out_dir: str | Path, title: str | None = None,
                   ) -> tuple[list[Path], dict[str, Any]]:
    """Figures (cartesian.png: Figs 9/11, joints.png: Figs 10/12) and metrics.json of an MCAP
    recording; metrics and figures cover the task, i.e. the samples in mode RUNNING (all samples if
    there are none). Returns (figure paths, metrics). Raises ValueError for an unusable recording."""
    from hmi.metrics import tracking_metrics
    from hmi.recording import check_continuity, read_recording
    from wire.state import MODE_RUNNING

    rec = read_recording(recording)
    if not rec.samples:
        raise ValueError(f"{recording}: no itbot/state samples" + (f" ({rec.error})" if rec.error else ""))
    running = [s for s in rec.samples if s.get("mode") == MODE_RUNNING]
    part = running or rec.samples
    t = rec.series("t", part)
    t = t - t[0]
    q, q_ref, x, x_ref = (rec.series(k, part) for k in ("q", "q_ref", "x", "x_ref"))
    metrics = tracking_metrics(q, q_ref, x, x_ref)
    metrics.update({"recording": str(recording), "window": "RUNNING" if running else "all samples",
                    "duration_s": float(t[-1]), "continuity": check_continuity(rec),
                    "recording_complete": rec.complete})
    title = title or Path(recording).stem
    out = Path(out_dir)
    files = [plot_cartesian(out / "cartesian.png", t, x, x_ref, f"{title}: Cartesian tracking"),
             plot_joint_tracking(out / "joints.png", t, q, q_ref, rec.series("tau", part),
                                 f"{title}: joint tracking, error and torque")]
    if all("f_patient" in s for s in part):  # recorded by a daemon with the effort estimate
        sensor = rec.series("force", part)
        files.append(plot_effort(out / "effort.png", t, rec.series("f_patient", part),
                                 rec.series("f_patient_sd", part),
                                 sensor if np.any(np.isfinite(sensor) & (sensor != 0.0)) else None,
                                 f"{title}: patient handle force, estimated from the DFK", "force sensor"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return files, metrics


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
