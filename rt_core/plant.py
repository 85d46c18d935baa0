"""The plant interface the RT loop needs, whatever is on the other side (dependency inversion).

The RT tier defines this interface and receives a plant; it never chooses a backend. Backends live
in `drivers` (virtual FPGA emulation, FPGA-sim process, CAN drives) and are chosen by name through
`drivers.open_plant`, the way python-can's `BusABC` backends are chosen by `can.Bus(interface=...)`.

One cycle is one `exchange(tau, sensors)`: the actuation vector out (joint torque setpoints and the
holding-brake command, layout `ACT_*`), the latest sensor sample in, written into a preallocated
float64 vector whose layout is fixed here (`SENS_*`). Every backend fills the same slots, so the
controller, the safety checks and the telemetry read one format.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from wire.layout import Field, Layout

# ------------------------------------------------------------------ sensor vector layout (float64)
SENSORS = Layout("sensor sample", (
    Field("q", 2, "rad", "joint angles from the position counts (controller coordinates)"),
    Field("count", 2, "counts", "raw position counts as read (whole numbers)"),
    Field("effort", 2, "A or N*m", "motor current (A, motor sign) or joint torque actual (N m): see "
          "effort_kind"),
    Field("effort_kind", 1, "-", "EFFORT_CURRENT or EFFORT_TORQUE"),
    Field("fx", 1, "N", "handle force sensor, base frame, x"),
    Field("fy", 1, "N", "handle force sensor, base frame, y"),
    Field("status", 2, "-", "drive status word per joint (CiA 402 statusword bits; STATUS_*)"),
    Field("t", 1, "s", "plant timestamp of this sample: virtual time in simulation, drive/bus time on "
          "hardware"),
    Field("fresh", 1, "-", "1.0 if this exchange delivered a new sample, 0.0 if the other slots are the old "
          "ones"),
    Field("fault", 1, "-", "plant fault code (FAULT_*), 0 = none"),
    Field("true_q", 2, "rad", "true joint angles where the plant knows them (simulation); NaN on hardware. "
          "For metrics and tests only: the controller must never read these (nor true_dq)"),
    Field("true_dq", 2, "rad/s", "true joint velocities, as true_q"),
    Field("volt", 2, "V", "mean motor voltage over this sample's period (motor sign); NaN where the plant "
          "has none. With i_mean it gives the motor speed by back-EMF, independent of the counts"),
    Field("i_mean", 2, "A", "mean motor current over the same period (motor sign); NaN where none"),
    Field("brake", 2, "-", "holding brake per joint as the plant knows it: BRAKE_ENGAGED, BRAKE_RELEASED, "
          "or NaN (no feedback: the RT cycle then times the brake by the parameters' delays)"),
    Field("edge_q", 2, "rad", "angle of the last position-count edge in this sample's period (the count "
          "boundary crossed, exact); NaN when none, or where the plant does not timestamp its edges"),
    Field("edge_age", 2, "s", "time from that edge to the sample (timestamped by the FPGA clock); NaN with "
          "it"),
    Field("dq", 2, "rad/s", "measured joint velocity where a plant measures it exactly (the ideal simulated "
          "plant); NaN everywhere else: the cycle hands it to control_step as dq_meas"),
))
SENS_Q1 = SENSORS.offset("q")
SENS_Q2 = SENS_Q1 + 1
SENS_COUNT1 = SENSORS.offset("count")
SENS_COUNT2 = SENS_COUNT1 + 1
SENS_EFFORT1 = SENSORS.offset("effort")
SENS_EFFORT2 = SENS_EFFORT1 + 1
SENS_EFFORT_KIND = SENSORS.offset("effort_kind")
SENS_FX = SENSORS.offset("fx")
SENS_FY = SENSORS.offset("fy")
SENS_STATUS1 = SENSORS.offset("status")
SENS_STATUS2 = SENS_STATUS1 + 1
SENS_T = SENSORS.offset("t")
SENS_FRESH = SENSORS.offset("fresh")
SENS_FAULT = SENSORS.offset("fault")
SENS_TRUE_Q1 = SENSORS.offset("true_q")
SENS_TRUE_Q2 = SENS_TRUE_Q1 + 1
SENS_TRUE_DQ1 = SENSORS.offset("true_dq")
SENS_TRUE_DQ2 = SENS_TRUE_DQ1 + 1
SENS_VOLT1 = SENSORS.offset("volt")
SENS_VOLT2 = SENS_VOLT1 + 1
SENS_IMEAN1 = SENSORS.offset("i_mean")
SENS_IMEAN2 = SENS_IMEAN1 + 1
SENS_BRAKE1 = SENSORS.offset("brake")
SENS_BRAKE2 = SENS_BRAKE1 + 1
SENS_EDGE_Q1 = SENSORS.offset("edge_q")
SENS_EDGE_Q2 = SENS_EDGE_Q1 + 1
SENS_EDGE_AGE1 = SENSORS.offset("edge_age")
SENS_EDGE_AGE2 = SENS_EDGE_AGE1 + 1
SENS_DQ1 = SENSORS.offset("dq")
SENS_DQ2 = SENS_DQ1 + 1
SENS_SIZE = SENSORS.size

SENS_NAMES = SENSORS.slot_names()  # per slot: q1, q2, count1, ... (joint pairs numbered from 1)

BRAKE_RELEASED = 0.0  # SENS_BRAKE*: the brake is open, the joint is free
BRAKE_ENGAGED = 1.0  # SENS_BRAKE*: the brake clamps (or the plant cannot tell it is open)

# ------------------------------------------------------------------ actuation vector layout (float64)
# What `exchange` sends. Backends read the slots they implement; a plant without a brake output
# ignores ACT_BRAKE. A caller may pass only the two torques (float64[2]): the brake command then stays
# as it was (engaged from open(), as spring-applied brakes are with the power off).
ACTUATION = Layout("actuation vector", (
    Field("tau", 2, "N*m", "joint torque setpoints"),
    Field("brake", 1, "-", "holding brakes of both joints: 1.0 = release (energise the coils), 0.0 = engage"),
))
ACT_TAU1 = ACTUATION.offset("tau")
ACT_TAU2 = ACT_TAU1 + 1
ACT_BRAKE = ACTUATION.offset("brake")
ACT_SIZE = ACTUATION.size

EFFORT_CURRENT = 0.0  # SENS_EFFORT* are measured motor currents (A)
EFFORT_TORQUE = 1.0  # SENS_EFFORT* are joint torques actual (N m), e.g. CiA 402 0x6077 scaled

# Status words use CiA 402 statusword bits for every backend, so one safety check fits all.
STATUS_OPERATION_ENABLED = 0x0027  # ready to switch on + switched on + operation enabled + no quick stop
STATUS_SWITCH_ON_DISABLED = 0x0040  # torque off (before open, after close)
STATUS_FAULT = 0x0008  # fault bit

FAULT_NONE = 0.0
FAULT_REJECTED = 1.0  # the plant refused the last setpoint (e.g. FPGA process error reply)
FAULT_DRIVE = 2.0  # a drive reports a fault (status word fault bit, EMCY)
FAULT_SENSOR = 3.0  # a sensor reading is invalid (NaN, out of range)
FAULT_BRAKE = 4.0  # the RT cycle's own finding: a holding brake did not follow its command in time


class PlantError(RuntimeError):
    """A plant that cannot be configured, opened or used: the message says what to change."""


# The arguments of the daemon's inject_fault command a fault may read (wire.protocol's schema).
FAULT_ARGS = ("joint", "counts", "cycles", "force", "stall_us")


@dataclass(frozen=True)
class Fault:
    """One fault a plant can simulate on request (`Plant.FAULTS`): what it does, for `itbot rt
    --list-backends`, get_config and the daemon's refusals, and which inject_fault arguments it reads
    (`uses`) or cannot do without (`needs`)."""

    help: str
    uses: tuple[str, ...] = ()
    needs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = set(self.uses) - set(FAULT_ARGS) or set(self.needs) - set(self.uses)
        if unknown:
            raise ValueError(f"fault arguments {sorted(unknown)}: not among the ones it uses, {FAULT_ARGS}")


# Recovery.state values
RECOVERY_NONE = "none"  # nothing latched in the plant: nothing to recover
RECOVERY_RUNNING = "running"  # the recovery sequence is under way in the exchanges
RECOVERY_DONE = "done"  # the latched fault is cleared: the plant works again (torque still as commanded)
RECOVERY_FAILED = "failed"  # the fault stays latched: `message` names the cause that persists


@dataclass(frozen=True)
class Recovery:
    """Where a plant's recovery from a latched fault stands (`Plant.request_recovery`,
    `Plant.recovery`). Immutable, so that another thread may read the latest one safely."""

    state: str = RECOVERY_NONE
    message: str = ""  # what was recovered, what is under way, or which cause persists
    cycles: int = 0  # exchanges the recovery has taken so far
    max_cycles: int = 0  # exchanges it may take at most before it fails

    @property
    def final(self) -> bool:
        """True once the outcome is known (nothing to do, done or failed)."""
        return self.state != RECOVERY_RUNNING


def new_sensors() -> np.ndarray:
    """A sensor vector before any sample: all NaN, not fresh, no fault."""
    s = np.full(SENS_SIZE, math.nan)
    s[SENS_FRESH] = 0.0
    s[SENS_FAULT] = FAULT_NONE
    return s


def new_actuation() -> np.ndarray:
    """An actuation vector: zero torque, brakes engaged."""
    return np.zeros(ACT_SIZE)


def brake_command(tau: np.ndarray) -> bool | None:
    """The brake command of an actuation vector: True release, False engage, None when `tau` carries
    only the torques (keep the command as it is)."""
    if tau.shape[0] <= ACT_BRAKE:
        return None
    return bool(tau[ACT_BRAKE] > 0.5)


def sensors_dict(sensors: np.ndarray) -> dict[str, float]:
    """Name -> value of a sensor vector, for logs, tests and status (never in the cycle)."""
    return {name: float(sensors[k]) for k, name in enumerate(SENS_NAMES)}


class Plant(ABC):
    """A robot the RT loop can drive: open once, exchange once per cycle, close.

    Backends declare their options in `OPTIONS` (see `drivers.Option`) and are constructed with
    validated keyword arguments only; construction does no I/O. `open()` may block (connect,
    configure, enable). `exchange()` must return within a bounded budget. `close()` is idempotent and
    leaves the robot torque-free. A closed plant cannot be reopened: make a new one.
    """

    kind: str = ""
    OPTIONS: dict[str, Any] = {}
    hall_edges: bool = False
    """True when `exchange` fills SENS_EDGE_Q/AGE (the FPGA's hall-edge timestamps), which a
    controller with measurement = "edges" needs."""
    force_sensor: bool = False
    """True when `exchange` fills the handle force SENS_FX/FY, which force_comp needs."""
    lockstep: bool = False
    """True for a simulation that advances only with `exchange` (virtual time): a stalled loop stalls
    the simulated arm with it, so no drive holds a stale torque meanwhile and the cycle's watchdog
    does not apply unless `[safety] watchdog_on_simulated` asks for it."""

    def __init__(self) -> None:
        self._state = "new"

    @classmethod
    def adopt_controller_params(cls, options: dict[str, Any], params: Any, overridden: bool) -> str:
        """Give the plant the controller's machine parameters (`params`, an ItbotParams) in `options`
        unless they name their own, where the backend takes a `params` option, so that the plant's
        physics and scaling follow the same parameter file as the controller. `overridden`: the file
        changed physical parameters. Returns a warning for the user when the plant cannot follow
        them ("" when it does)."""
        if "params" in cls.OPTIONS and options.get("params") is None:
            options["params"] = params
        return ""

    def check_controller(self, measurement: str, force_comp: bool) -> None:
        """PlantError when a controller needs a measurement this plant does not report."""
        if measurement == "edges" and not self.hall_edges:
            raise PlantError(f"the {self.kind} plant reports no hall-edge timestamps: a controller with "
                             "measurement = \"edges\" (e.g. the smooth-hold preset) cannot run on it; use "
                             "measurement = \"counts\"")
        if force_comp and not self.force_sensor:
            raise PlantError(f"the {self.kind} plant has no handle force sensor: a controller with "
                             "force_comp = true (e.g. the smooth-hold preset) cannot run on it")

    @property
    def is_open(self) -> bool:
        return self._state == "open"

    def open(self) -> None:
        """Connect, configure and enable the drives; a no-op when already open."""
        if self._state == "open":
            return
        if self._state == "closed":
            raise PlantError(f"{self.kind} plant was closed; create a new one with drivers.open_plant")
        self._open()
        self._state = "open"

    def close(self) -> None:
        """Torque off and release resources; safe to call at any time, any number of times."""
        if self._state == "closed":
            return
        try:
            self._close()
        finally:
            self._state = "closed"

    @abstractmethod
    def _open(self) -> None:
        """Backend part of `open()`; raise PlantError with a clear message on failure."""

    @abstractmethod
    def _close(self) -> None:
        """Backend part of `close()`: command zero torque, disable, release. Must not raise."""

    @abstractmethod
    def exchange(self, tau: np.ndarray, sensors: np.ndarray) -> None:
        """Send the actuation vector `tau` (float64[ACT_SIZE]: joint torque setpoints in N m and the
        brake command; or float64[2], torques only) and write the latest sample into `sensors`
        (float64[SENS_SIZE]) in place. If no new sample arrived within the backend's budget,
        set sensors[SENS_FRESH] = 0 and leave the other slots as they were. A backend with holding
        brakes applies `tau[ACT_BRAKE]` and reports each brake in SENS_BRAKE1/2 (a backend that
        cannot tell leaves them NaN). Raises PlantError only when the plant is not open (a
        programming error, not a runtime condition)."""

    can_reposition: bool = False
    """True for simulated plants that can put the arm somewhere else (`reposition`); never hardware."""

    def reposition(self, q: tuple[float, float]) -> None:
        """Simulation only: put the arm at rest at joint angles `q` (rad), brakes engaged. Called
        from the RT thread between two exchanges while the torque is off. Raises PlantError where
        the plant is a real machine (only a person or a motion can move it)."""
        raise PlantError(f"the {self.kind} plant is a real machine: it cannot be repositioned; move the "
                         "arm with the drives (itbot hmi enable --recovery, then itbot hmi home)")

    summary: str = ""
    """One line for `itbot rt --list-backends`: what is on the other side of `exchange`."""

    FAULTS: dict[str, Fault] = {}
    """Faults `inject_fault` can simulate, by name: the backend's own declaration, which the daemon's
    inject_fault command, get_config and `itbot rt --list-backends` read (the daemon adds only its
    own `stall`)."""

    def injectable_faults(self) -> dict[str, Fault]:
        """The faults this plant, as configured, accepts: FAULTS, or fewer where a configuration
        has nothing to break (the CAN plants without their simulated devices)."""
        return self.FAULTS

    def inject_fault(self, fault: str, joint: int | None = None, counts: int = 0,
                     cycles: int | None = None, force: tuple[float, float] | None = None) -> None:
        """Test hook: simulate `fault` (one of `injectable_faults()`) from the next exchange on, on
        joint 0 or 1 (None: both, or joint 0 for per-drive faults); `counts`, `cycles` and `force` (N,
        base frame) as the fault's `uses` say. Called between two exchanges, from the RT thread.
        Raises PlantError when not supported."""
        raise PlantError(f"the {self.kind} plant cannot simulate faults")

    def request_recovery(self) -> Recovery:
        """Start clearing a fault the backend latched itself (drive fault, lost link), for a reset.
        Must not block: the backend works through its recovery in the following exchanges and
        reports the outcome in `recovery()`; it clears the latch only once the cause is gone, and
        never applies torque the loop did not command. Called from the RT thread between two
        exchanges. Default: the backend latches nothing, so there is nothing to recover."""
        return Recovery()

    def recovery(self) -> Recovery:
        """The progress of the last `request_recovery` (RT thread, between exchanges)."""
        return Recovery()

    def stats(self) -> dict[str, float]:
        """Backend counters (timeouts, stale replies, ...) as plain numbers, for status reports."""
        return {}

    def _require_open(self) -> None:
        if self._state != "open":
            raise PlantError(f"{self.kind} plant is {self._state}: call open() before exchange()")

    def __enter__(self) -> Plant:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
