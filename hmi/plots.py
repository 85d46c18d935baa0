"""Figures in the style of the paper (Figs 6-12): joint tracking, error, torque, Cartesian path.

Plain NumPy arrays in, PNG files out (matplotlib's Agg backend, no display needed). Used by the
offline simulator (`itbot sim --plot`, `itbot reproduce`) and by `itbot hmi plot` on recordings;
imports no numba.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_joint_tracking(path: str | Path, t: np.ndarray, q: np.ndarray, q_ref: np.ndarray,
                        tau: np.ndarray, title: str) -> Path:
    """Figs 6-8 style: per joint, reference vs actual, tracking error, torque (rows) x joints."""
    fig, ax = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    err = q_ref - q
    for j in range(2):
        ax[0, j].plot(t, q_ref[:, j], "k--", lw=1.2, label="reference")
        ax[0, j].plot(t, q[:, j], "C0", lw=1.0, label="actual")
        ax[0, j].set_ylabel(f"joint {j + 1} (rad)")
        ax[0, j].legend(loc="upper right", fontsize=8)
        ax[1, j].plot(t, err[:, j], "C3", lw=0.8)
        ax[1, j].set_ylabel(f"error {j + 1} (rad)")
        ax[2, j].plot(t, tau[:, j], "C2", lw=0.8)
        ax[2, j].set_ylabel(f"torque {j + 1} (N m)")
        ax[2, j].set_xlabel("time (s)")
        for row in ax[:, j]:
            row.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_cartesian(path: str | Path, t: np.ndarray, xy: np.ndarray, xy_ref: np.ndarray, title: str) -> Path:
    """Figs 9/11 style: path in the plane and the x/y errors over time (mm)."""
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    ax[0].plot(xy_ref[:, 0], xy_ref[:, 1], "k--", lw=1.2, label="reference")
    ax[0].plot(xy[:, 0], xy[:, 1], "C0", lw=1.0, label="actual")
    ax[0].set_xlabel("x (m)")
    ax[0].set_ylabel("y (m)")
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].legend(fontsize=8)
    err_mm = 1e3 * (xy_ref - xy)
    ax[1].plot(t, err_mm[:, 0], lw=0.8, label="x error")
    ax[1].plot(t, err_mm[:, 1], lw=0.8, label="y error")
    ax[1].set_xlabel("time (s)")
    ax[1].set_ylabel("error (mm)")
    ax[1].legend(fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
