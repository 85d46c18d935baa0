"""Figures in the style of the paper (Figs 6-12): joint tracking, error, torque, Cartesian path.

Plain NumPy arrays in, PNG files out (matplotlib's Agg backend, no display needed). Used by the
offline simulator (`itbot sim --plot`, `itbot reproduce`) and, through `plot_recording`, by
`itbot hmi plot` and `itbot demo` on MCAP recordings; imports no numba.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_joint_tracking(path: str | Path, t: np.ndarray, q: np.ndarray, q_ref: np.ndarray,
                        tau: np.ndarray, title: str, err_unit: str = "rad") -> Path:
    """Figs 6-8 and 10/12 style: per joint, reference vs actual, tracking error (in `err_unit`, "rad"
    or "deg": the experiments' errors are fractions of a degree), torque (rows) x joints."""
    fig, ax = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    err = np.degrees(q_ref - q) if err_unit == "deg" else q_ref - q
    for j in range(2):
        ax[0, j].plot(t, q_ref[:, j], "k--", lw=1.2, label="reference")
        ax[0, j].plot(t, q[:, j], "C0", lw=1.0, label="actual")
        ax[0, j].set_ylabel(f"joint {j + 1} (rad)")
        ax[0, j].legend(loc="upper right", fontsize=8)
        ax[1, j].plot(t, err[:, j], "C3", lw=0.8)
        ax[1, j].set_ylabel(f"error {j + 1} ({err_unit})")
        ax[2, j].plot(t, tau[:, j], "C2", lw=0.8)
        ax[2, j].set_ylabel(f"torque {j + 1} (N m)")
        ax[2, j].set_xlabel("time (s)")
        for row in ax[:, j]:
            row.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_cartesian(path: str | Path, t: np.ndarray, xy: np.ndarray, xy_ref: np.ndarray, title: str) -> Path:
    """Figs 9/11 style: path in the plane, x and y over time, and the x/y errors over time (mm)."""
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.5))
    ax[0].plot(xy_ref[:, 0], xy_ref[:, 1], "k--", lw=1.2, label="reference")
    ax[0].plot(xy[:, 0], xy[:, 1], "C0", lw=1.0, label="actual")
    ax[0].set_xlabel("x (m)")
    ax[0].set_ylabel("y (m)")
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].legend(fontsize=8)
    for i, name in enumerate("xy"):
        ax[1].plot(t, xy_ref[:, i], "k--", lw=1.0, label=f"{name} reference" if i == 0 else None)
        ax[1].plot(t, xy[:, i], f"C{i}", lw=0.9, label=f"{name} actual")
    ax[1].set_xlabel("time (s)")
    ax[1].set_ylabel("position (m)")
    ax[1].legend(fontsize=8)
    err_mm = 1e3 * (xy_ref - xy)
    ax[2].plot(t, err_mm[:, 0], lw=0.8, label="x error")
    ax[2].plot(t, err_mm[:, 1], lw=0.8, label="y error")
    ax[2].set_xlabel("time (s)")
    ax[2].set_ylabel("error (mm)")
    ax[2].legend(fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_recording(recording: str | Path, out_dir: str | Path, title: str | None = None,
                   ) -> tuple[list[Path], dict[str, Any]]:
    """Figures (cartesian.png: Figs 9/11, joints.png: Figs 10/12) and metrics.json of an MCAP
    recording; metrics and figures cover the task, i.e. the samples in mode RUNNING (all samples if
    there are none). Returns (figure paths, metrics). Raises ValueError for an unusable recording."""
    from hmi.metrics import tracking_metrics
    from hmi.recording import check_continuity, read_recording
    from rt_core.protocol import MODE_RUNNING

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
                                 f"{title}: joint tracking, error and torque", err_unit="deg")]
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return files, metrics


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
