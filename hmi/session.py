"""Session metrics a clinician reads, and the one-page report (PNG + Markdown) of a session.

Input: the telemetry of a session (an MCAP recording, `from_recording`; or an offline simulation,
converted by `itbot.commands.sim`) as SI arrays in a `Session`. Output (`session_metrics`,
`write_report`; definitions and sources in docs/THERAPY.md section 2):

- range of motion per joint (deg) and of the handle per axis (mm), from the estimated angles and
  the measured handle position;
- handle speed (m/s) from the handle position, differentiated after a zero-phase moving average;
  its peak and its mean over the movements;
- movements: the intervals in which the reference moves (or, without a reference, the handle),
  each with its duration, path length, peak and mean speed and smoothness;
- smoothness: SPARC, the spectral arc length of the speed profile (Balasubramanian, Melendez-Calderon,
  Roby-Brami & Burdet, "On the analysis of movement smoothness", J. NeuroEng. Rehabil. 12:112,
  2015; cut-off 10 Hz, amplitude threshold 0.05, zero padding to 2^(ceil(log2 N) + 4)): -1.40 for
  a minimum-jerk reach (of any duration and amplitude), more negative for jerkier
  movements;
- the patient's share of the work: the patient's power on the handle, P = tau_patient . dq_hat
  (= f_patient . v); positive P is work the patient did, negative P work the robot did on the
  patient's arm. The robot's own weight, inertia and friction, which it carries anyway, are not
  counted. Robot share = W_robot / (W_robot + W_patient) per movement: the assistance level.

Imports numpy and matplotlib only (no numba), like the rest of `hmi`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SPEED_SMOOTHING_S = 0.025  # s: moving-average window for the handle speed (applied twice, centred)
MOVE_FRACTION = 0.05  # a movement is where the reference speed exceeds this share of its peak
MIN_MOVE_S = 0.2  # s: shorter intervals are not movements
RETURN_FRACTION = 0.25  # a repetition ends when the reference is back this near its start (of its reach)
SPARC_CUTOFF_HZ = 10.0
SPARC_THRESHOLD = 0.05
SPARC_PADDING = 4


@dataclass
class Session:
    """One session's signals in SI units, one row per RT cycle (NaN where unknown)."""

    t: np.ndarray  # (n,) s
    q: np.ndarray  # (n, 2) rad: the estimated joint angles
    dq: np.ndarray  # (n, 2) rad/s: the estimated joint velocities
    x: np.ndarray  # (n, 2) m: handle position
    x_ref: np.ndarray  # (n, 2) m: handle reference
    tau_patient: np.ndarray  # (n, 2) N m: the patient's torque (rt_core.effort)
    f_patient: np.ndarray  # (n, 2) N: the patient's handle force
    title: str = "session"
    source: str = ""


def from_recording(path: str | Path, title: str | None = None) -> Session:
    """The task part (mode RUNNING; all samples if there is none) of an MCAP recording, read with the
    mcap library's stream reader (`hmi.recording.read_recording`). Raises ValueError when the file
    has no samples or lacks the patient-effort fields (a daemon older than them)."""
    from hmi.recording import read_recording
    from wire.state import MODE_RUNNING

    rec = read_recording(path)
    if not rec.samples:
        raise ValueError(f"{path}: no itbot/state samples" + (f" ({rec.error})" if rec.error else ""))
    running = [s for s in rec.samples if s.get("mode") == MODE_RUNNING]
    part = running or rec.samples
    keys = ("t", "q_hat", "dq_hat", "x", "x_ref", "tau_patient", "f_patient")
    missing = [k for k in keys if k not in part[0]]
    if missing:
        raise ValueError(f"{path}: the samples lack {', '.join(missing)} (recorded by an older daemon?)")
    s = {k: rec.series(k, part) for k in keys}
    return Session(s["t"] - s["t"][0], s["q_hat"], s["dq_hat"], s["x"], s["x_ref"], s["tau_patient"],
                   s["f_patient"], title or Path(path).stem, str(path))


def _smooth(v: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average of n samples along axis 0, twice (a triangular window); edges padded
    with the end values so a resting start or end stays at rest."""
    if n < 2:
        return v
    kernel = np.ones(n) / n
    out = v
    for _ in range(2):
        padded = np.concatenate([np.repeat(out[:1], n, axis=0), out, np.repeat(out[-1:], n, axis=0)])
        out = np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="same"), 0, padded)[n:-n]
    return out


def handle_speed(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """|dx/dt| (m/s) of the handle position (n, 2), after the SPEED_SMOOTHING_S moving average (the
    measured position moves in hall-count steps of ~0.4 mm)."""
    if len(t) < 3:
        return np.zeros(len(t))
    dt = float(np.median(np.diff(t)))
    xs = _smooth(np.nan_to_num(x, nan=np.nanmean(x)), max(1, round(SPEED_SMOOTHING_S / dt)))
    return np.hypot(*np.gradient(xs, dt, axis=0).T)


def sparc(speed: np.ndarray, fs: float, cutoff: float = SPARC_CUTOFF_HZ,
          threshold: float = SPARC_THRESHOLD, padding: int = SPARC_PADDING) -> float:
    """Spectral arc length (Balasubramanian et al. 2015) of a speed profile sampled at fs (Hz): the
    negative arc length of its normalised magnitude spectrum over [0, f_c], f_c the last frequency
    below `cutoff` where the spectrum is still above `threshold`; frequencies normalised by f_c."""
    speed = np.asarray(speed, float)
    if speed.size < 4 or not np.all(np.isfinite(speed)) or not np.any(speed):
        return math.nan
    nfft = int(2 ** (math.ceil(math.log2(speed.size)) + padding))
    freq = np.arange(nfft) * fs / nfft
    mag = np.abs(np.fft.fft(speed, nfft))
    mag = mag / mag.max()
    inside = freq <= cutoff
    f_sel, m_sel = freq[inside], mag[inside]
    above = np.nonzero(m_sel >= threshold)[0]
    f_sel, m_sel = f_sel[above[0]:above[-1] + 1], m_sel[above[0]:above[-1] + 1]
    if f_sel.size < 2:
        return 0.0
    df = np.diff(f_sel) / (f_sel[-1] - f_sel[0])
    return -float(np.sum(np.sqrt(df ** 2 + np.diff(m_sel) ** 2)))


def movements(t: np.ndarray, x_ref: np.ndarray, speed: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) sample ranges of the movements: where the reference handle speed (or, when the
    reference does not move, the handle's own) exceeds MOVE_FRACTION of its peak, for at least
    MIN_MOVE_S."""
    ref_speed = handle_speed(t, x_ref) if np.all(np.isfinite(x_ref)) else np.zeros(len(t))
    drive = ref_speed if ref_speed.max(initial=0.0) > 1e-3 else speed
    if drive.max(initial=0.0) <= 0.0:
        return []
    moving = drive > MOVE_FRACTION * drive.max()
    edges = np.flatnonzero(np.diff(np.r_[0, moving.astype(int), 0]))
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)
            if (b - a) * dt >= MIN_MOVE_S]


def _returned(x_ref: np.ndarray, first: int, end: int) -> bool:
    """A repetition ends with a movement that brings the reference back near the first movement's
    start: within RETURN_FRACTION of the farthest the reference got from there so far."""
    if not np.all(np.isfinite(x_ref[[first, end]])):
        return True  # no reference: every movement is its own repetition
    reach = np.nanmax(np.hypot(*(x_ref[first:end + 1] - x_ref[first]).T))
    return bool(reach > 0 and np.hypot(*(x_ref[end] - x_ref[first])) <= RETURN_FRACTION * reach)


def _work(power: np.ndarray, dt: float) -> tuple[float, float]:
    """(patient work, robot work on the patient) in J from the patient's power (W)."""
    p = np.nan_to_num(power)
    return float(np.sum(np.clip(p, 0.0, None)) * dt), float(np.sum(np.clip(-p, 0.0, None)) * dt)


def _share(robot: float, patient: float) -> float:
    total = robot + patient
    return 100.0 * robot / total if total > 0 else math.nan


def session_metrics(s: Session) -> dict[str, Any]:
    """The session's metrics (keys carry their unit) and one entry per movement."""
    dt = float(np.median(np.diff(s.t)))
    speed = handle_speed(s.t, s.x)
    power = np.sum(s.tau_patient * s.dq, axis=1)
    moves = movements(s.t, s.x_ref, speed)
    per_move = []
    repetition = 1
    for k, (a, b) in enumerate(moves):
        patient, robot = _work(power[a:b], dt)
        step = np.diff(s.x[a:b], axis=0)
        per_move.append({
            "movement": k + 1, "repetition": repetition, "start_s": float(s.t[a]),
            "duration_s": (b - a) * dt,
            "path_mm": 1e3 * float(np.nansum(np.hypot(*step.T))) if b - a > 1 else 0.0,
            "peak_speed_m_s": float(speed[a:b].max()), "mean_speed_m_s": float(speed[a:b].mean()),
            "sparc": sparc(speed[a:b], 1.0 / dt),
            "patient_work_j": patient, "robot_work_j": robot, "robot_share_pct": _share(robot, patient),
            "mean_patient_force_n": float(np.nanmean(np.hypot(*s.f_patient[a:b].T))),
        })
        if _returned(s.x_ref, moves[0][0], b - 1):
            repetition += 1
    reps = []
    for r in sorted({p["repetition"] for p in per_move}):
        patient = sum(p["patient_work_j"] for p in per_move if p["repetition"] == r)
        robot = sum(p["robot_work_j"] for p in per_move if p["repetition"] == r)
        reps.append({"repetition": r, "patient_work_j": patient, "robot_work_j": robot,
                     "robot_share_pct": _share(robot, patient)})
    in_moves = np.concatenate([speed[a:b] for a, b in moves]) if moves else speed
    patient, robot = _work(power, dt)
    rom_joint = np.degrees(np.nanmax(s.q, axis=0) - np.nanmin(s.q, axis=0))
    rom_xy = 1e3 * (np.nanmax(s.x, axis=0) - np.nanmin(s.x, axis=0))
    sparcs = np.array([m["sparc"] for m in per_move], float)
    return {
        "title": s.title, "source": s.source, "duration_s": float(s.t[-1] - s.t[0]),
        "rom_joint_deg": rom_joint.tolist(), "rom_handle_mm": rom_xy.tolist(),
        "peak_speed_m_s": float(speed.max()), "mean_speed_m_s": float(in_moves.mean()),
        "movements": len(per_move),
        "sparc_mean": float(np.nanmean(sparcs)) if sparcs.size and np.any(np.isfinite(sparcs)) else math.nan,
        "patient_work_j": patient, "robot_work_j": robot, "robot_share_pct": _share(robot, patient),
        "patient_share_pct": 100.0 - _share(robot, patient) if robot + patient > 0 else math.nan,
        "peak_patient_force_n": float(np.nanmax(np.hypot(*s.f_patient.T))),
        "per_movement": per_move, "per_repetition": reps,
    }


def _figure(s: Session, m: dict[str, Any]) -> Any:
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    from hmi import units
    from hmi.plots import finish_figure  # sets the Agg backend

    speed = handle_speed(s.t, s.x)
    moves = movements(s.t, s.x_ref, speed)
    fig, ax = plt.subplots(2, 3, figsize=(15, 8))
    pos = units.POSITION
    ax[0, 0].plot(pos.scale * s.x_ref[:, 0], pos.scale * s.x_ref[:, 1], "k--", lw=1.0, label="reference path")
    ax[0, 0].plot(pos.scale * s.x[:, 0], pos.scale * s.x[:, 1], "C0", lw=0.9, label="handle path")
    ax[0, 0].set_xlabel(pos.label("x "))
    ax[0, 0].set_ylabel(pos.label("y "))
    ax[0, 0].set_aspect("equal", adjustable="datalim")
    ax[0, 0].legend(fontsize=8)
    ax[0, 0].set_title("path in the plane")
    ax[0, 1].plot(s.t, speed, "C0", lw=0.9)
    for a, b in moves:
        ax[0, 1].axvspan(s.t[a], s.t[b - 1], color="C1", alpha=0.12, lw=0)
    ax[0, 1].set_ylabel("handle speed (m/s)")
    ax[0, 1].set_title("speed (movements shaded)")
    ax[0, 2].plot(s.t, np.hypot(*s.f_patient.T), "C3", lw=0.8)
    ax[0, 2].set_ylabel(f"patient force magnitude ({units.FORCE.unit})")
    ax[0, 2].set_title("patient's handle force (estimated)")
    for a in ax[0, 1:]:
        a.set_xlabel(units.TIME.label())
    idx = [p["movement"] for p in m["per_movement"]]
    ax[1, 0].bar(idx, [p["sparc"] for p in m["per_movement"]], color="C2")
    ax[1, 0].set_ylabel("SPARC (-), closer to 0 = smoother")
    ax[1, 0].set_title("smoothness per movement")
    reps = m["per_repetition"]
    ridx = np.array([r["repetition"] for r in reps])
    ax[1, 1].plot(ridx, [r["robot_share_pct"] for r in reps], "o-", color="C4")
    ax[1, 1].set_ylim(-5, 105)
    ax[1, 1].set_ylabel("robot share of the work (%)")
    ax[1, 1].set_title("assistance level per repetition")
    ax[1, 2].bar(ridx - 0.2, [r["patient_work_j"] for r in reps], 0.4, label="patient")
    ax[1, 2].bar(ridx + 0.2, [r["robot_work_j"] for r in reps], 0.4, label="robot")
    ax[1, 2].set_ylabel("work (J)")
    ax[1, 2].set_title("work on the handle per repetition")
    ax[1, 2].legend(fontsize=8)
    ax[1, 0].set_xlabel("movement (-)")
    for a in ax[1, 1:]:
        a.set_xlabel("repetition (-)")
    for a in ax[1]:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    return finish_figure(fig, f"{s.title}: session report")


def _fmt(v: Any, digits: int = 3) -> str:
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def report_markdown(m: dict[str, Any], png_name: str) -> str:
    """The one-page summary as Markdown (every value with its unit), the figure embedded."""
    j, h = m["rom_joint_deg"], m["rom_handle_mm"]
    lines = [f"# Session report: {m['title']}", "",
             f"Source: `{m['source']}`" if m["source"] else "", "", f"![session figure]({png_name})", "",
             "| metric | value | unit |", "|---|---|---|",
             f"| duration | {m['duration_s']:.1f} | s |",
             f"| range of motion, joint 1 / joint 2 | {j[0]:.1f} / {j[1]:.1f} | deg |",
             f"| range of motion of the handle, x / y | {h[0]:.1f} / {h[1]:.1f} | mm |",
             f"| movements | {m['movements']} | - |",
             f"| peak handle speed | {_fmt(m['peak_speed_m_s'])} | m/s |",
             f"| mean handle speed during the movements | {_fmt(m['mean_speed_m_s'])} | m/s |",
             f"| smoothness, mean SPARC | {_fmt(m['sparc_mean'])} | - |",
             f"| patient work / robot work on the patient | {_fmt(m['patient_work_j'])} / "
             f"{_fmt(m['robot_work_j'])} | J |",
             f"| patient's share of the work | {_fmt(m['patient_share_pct'])} | % |",
             f"| peak patient force (estimated) | {_fmt(m['peak_patient_force_n'])} | N |", "",
             "| repetition | patient work (J) | robot work (J) | robot share = assistance level (%) |",
             "|---|---|---|---|"]
    for r in m["per_repetition"]:
        lines.append(f"| {r['repetition']} | {_fmt(r['patient_work_j'])} | {_fmt(r['robot_work_j'])} | "
                     f"{_fmt(r['robot_share_pct'])} |")
    lines += ["", "| movement | repetition | start (s) | duration (s) | path (mm) | peak speed (m/s) "
              "| mean speed (m/s) | SPARC (-) | patient work (J) | robot work (J) | robot share (%) "
              "| mean patient force (N) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in m["per_movement"]:
        lines.append(f"| {p['movement']} | {p['repetition']} | {p['start_s']:.2f} | {p['duration_s']:.2f} | "
                     f"{p['path_mm']:.1f} | "
                     f"{_fmt(p['peak_speed_m_s'])} | {_fmt(p['mean_speed_m_s'])} | {_fmt(p['sparc'])} | "
                     f"{_fmt(p['patient_work_j'])} | {_fmt(p['robot_work_j'])} | "
                     f"{_fmt(p['robot_share_pct'])} | "
                     f"{_fmt(p['mean_patient_force_n'])} |")
    lines += ["", "Definitions (docs/THERAPY.md section 2): SPARC = spectral arc length of the handle speed "
              "(Balasubramanian et al., J. NeuroEng. Rehabil. 12:112, 2015; 10 Hz cut-off, threshold 0.05), "
              "-1.40 for a minimum-jerk reach, lower is jerkier. Work: the integral of the "
              "patient's power on the handle, tau_patient . dq (estimated from the DFK, no force sensor); "
              "positive = the patient's work, negative = the robot's work on the patient's arm; the robot's "
              "own weight, inertia and friction are not counted. Robot share = robot / (robot + patient), "
              "the assistance level.", ""]
    return "\n".join(line for line in lines if line is not None)


def write_report(s: Session, out_dir: str | Path, stem: str = "report") -> tuple[Path, Path, dict[str, Any]]:
    """Write OUT/STEM.png, OUT/STEM.md and OUT/STEM.json; returns (png, md, metrics)."""
    import matplotlib.pyplot as plt

    if len(s.t) < 3:
        raise ValueError(f"{s.title}: {len(s.t)} samples are not a session")
    m = session_metrics(s)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png, md = out / f"{stem}.png", out / f"{stem}.md"
    fig = _figure(s, m)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    md.write_text(report_markdown(m, png.name))
    (out / f"{stem}.json").write_text(json.dumps(m, indent=2, allow_nan=True) + "\n")
    return png, md, m
