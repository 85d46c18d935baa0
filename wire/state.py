"""The daemon's mode codes and what an "itbot/state" telemetry sample holds (`STATE_FIELDS`, their
offsets in the RT cycle's telemetry row). Standard library only: the compiled cycle writes rows in
this layout without importing msgpack, and every client reads samples by these names."""

from __future__ import annotations

from dataclasses import dataclass

from wire.layout import Field, Layout

# --- daemon modes (telemetry "mode" carries the code, itbot/status also the name) ----------------
MODE_IDLE = 0  # drives disabled, no torque
MODE_ENABLED = 1  # drives enabled, holding position
MODE_RUNNING = 2  # executing a task
MODE_STOPPING = 3  # smooth stop of a task in progress, ends in ENABLED
MODE_FAULT = 4  # a safety check tripped; torque off until reset
MODE_ESTOP = 5  # emergency stop requested; torque off until reset
MODE_FREE_DRIVE = 6  # free-drive (therapist) mode: gravity- and friction-compensated, moved by hand
MODE_NAMES = {
    MODE_IDLE: "IDLE", MODE_ENABLED: "ENABLED", MODE_RUNNING: "RUNNING", MODE_STOPPING: "STOPPING",
    MODE_FAULT: "FAULT", MODE_ESTOP: "ESTOP", MODE_FREE_DRIVE: "FREE_DRIVE",
}
MODE_CODES = {name: code for code, name in MODE_NAMES.items()}
ANY_MODE = tuple(MODE_NAMES)


@dataclass(frozen=True)
class StateField:
    """One key of an "itbot/state" sample: `width` 1 is a number, 2 a list of two numbers."""

    key: str
    width: int
    unit: str
    doc: str


STATE_FIELDS: tuple[StateField, ...] = (
    StateField("t", 1, "s", "time since daemon start (monotonic clock)"),
    StateField("seq", 1, "-", "cycle counter, +1 per RT cycle; gaps are dropped samples"),
    StateField("mode", 1, "-", "mode code (MODE_NAMES)"),
    StateField("q", 2, "rad", "measured joint angles (what the controller sees)"),
    StateField("q_true", 2, "rad", "true joint angles when the plant knows them (simulation), else NaN"),
    StateField("q_ref", 2, "rad", "reference joint angles"),
    StateField("dq_ref", 2, "rad/s", "reference joint velocities"),
    StateField("ddq_ref", 2, "rad/s^2", "reference joint accelerations"),
    StateField("q_hat", 2, "rad", "estimated joint angles"),
    StateField("dq_hat", 2, "rad/s", "estimated joint velocities"),
    StateField("d_hat", 2, "rad/s^2", "estimated lumped disturbance (DFK), 0 without DFK"),
    StateField("tau", 2, "N*m", "commanded joint torques (after saturation)"),
    StateField("i_ref", 2, "A", "motor current setpoints"),
    StateField("i_meas", 2, "A", "measured motor currents, NaN if the plant has none"),
    StateField("force", 2, "N", "handle force sensor, base frame"),
    StateField("x", 2, "m", "end-effector position from the measured angles, base frame"),
    StateField("x_ref", 2, "m", "end-effector reference position, base frame"),
    StateField("fault", 1, "-", "active fault code, 0 = none (names in itbot/status)"),
    StateField("late_us", 1, "us", "start of this cycle after its deadline"),
    StateField("period_us", 1, "us", "time since the start of the previous cycle"),
    StateField("exec_us", 1, "us", "work time of the previous cycle (read, step, write)"),
    StateField("slot", 1, "-", "scheduled cycle this one ran in (the pacer's grid, 0 = the first): "
                               "slot - seq grows by the cycles skipped after a stall"),
    # the patient-effort estimate (rt_core.effort), in its EF_* order: the cycle writes it as one block
    StateField("tau_patient", 2, "N*m", "estimated patient torque per joint (DFK + model), NaN until the "
               "estimator runs"),
    StateField("tau_patient_sd", 2, "N*m", "its 1-sigma from the filter covariance"),
    StateField("f_patient", 2, "N", "estimated handle force of the patient, base frame; NaN near a "
               "singularity"),
    StateField("f_patient_sd", 2, "N", "its 1-sigma from the filter covariance"),
    # the therapy mode (rt_core.therapy, docs/THERAPY.md section 4)
    StateField("therapy", 1, "-", "therapy mode code in force (0 passive, 1 assist, 2 resistive)"),
    StateField("assistance", 1, "-", "assistance level a: the share of the tracking feedback and disturbance "
               "rejection applied (1 = passive tracking)"),
    StateField("resistance", 1, "-", "weight of the resistive force (0..1, ramps at a switch)"),
    StateField("handle_error", 1, "m", "|x_ref - x_hat|, the handle error the assistance is scheduled on; "
               "NaN where no therapy law runs"),
)
STATE_INT_KEYS = frozenset({"seq", "mode", "fault", "slot", "therapy"})  # sent as msgpack ints
STATE_LAYOUT = Layout("itbot/state sample", (Field(f.key, f.width, f.unit, f.doc) for f in STATE_FIELDS))
STATE_OFFSETS = STATE_LAYOUT.offsets
STATE_WIDTH = STATE_LAYOUT.size
