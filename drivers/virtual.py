"""`virtual`: the FPGA emulation in-process, in lockstep with the RT loop.

Each exchange converts the joint torques into motor current setpoints (model.actuation), advances
the emulation exactly one RT period (substeps x 50 us of virtual time) and reads the sample back, so
the RT loop sees what it would see from the FPGA: hall counts, measured currents, the force sensor.
The hooks `inject_disturbance` and `inject_sensor_fault` let tests break the plant on purpose.

The exchange is one compiled call, `exchange_k`, on arrays the plant owns (`kernel_args`): the
daemon calls it once per cycle through `VirtualPlant.exchange`, the offline simulator
(`itbot.sim`) from inside its compiled loop around the same RT cycle, so both run one plant.
Fidelity "ideal" puts the rigid body alone behind the same exchange: joint torques applied
directly, exact angles and speeds measured (the paper's Simulink setting).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from drivers import JOINT_ANGLE_BOUND, JOINT_SPEED_BOUND, Option, check_params
from fpga_sim.drive import (
    M_BRAKE1,
    M_COUNT1,
    M_DQ1,
    M_EDGE_AGE1,
    M_EDGE_Q1,
    M_FX,
    M_I1,
    M_IMEAN1,
    M_Q1,
    M_T,
    M_VMEAN1,
    MEASUREMENT,
    X_BRAKE_CMD,
)
from fpga_sim.process import FIDELITIES, INTERACTIONS, MAX_CURRENT_REQUEST, Emulation, emulation_period_k
from model.actuation import hall_angle_k, pack_actuation, torque_to_current_k
from model.jit import njit_inline
from model.params import DEFAULT_PARAMS, ItbotParams
from rt_core.plant import (
    ACT_BRAKE,
    EFFORT_CURRENT,
    EFFORT_TORQUE,
    FAULT_DRIVE,
    FAULT_NONE,
    FAULT_REJECTED,
    SENS_BRAKE1,
    SENS_COUNT1,
    SENS_DQ1,
    SENS_EDGE_AGE1,
    SENS_EDGE_Q1,
    SENS_EFFORT1,
    SENS_EFFORT_KIND,
    SENS_FAULT,
    SENS_FRESH,
    SENS_FX,
    SENS_IMEAN1,
    SENS_Q1,
    SENS_STATUS1,
    SENS_T,
    SENS_TRUE_DQ1,
    SENS_TRUE_Q1,
    SENS_VOLT1,
    STATUS_FAULT,
    STATUS_OPERATION_ENABLED,
    STATUS_SWITCH_ON_DISABLED,
    Fault,
    Plant,
    PlantError,
    new_sensors,
)
from wire.layout import Field, Layout

# What `inject_sensor_fault` breaks (joint None: both joints); FAULTS adds the simulated hand.
SENSOR_FAULTS = {
    "none": Fault("clear every injected fault"),
    "freeze": Fault("the joint's counts hold their last value (a stuck sensor)", ("joint",)),
    "nan": Fault("the joint's angle and counts read NaN", ("joint",)),
    "inf": Fault("the joint's angle and counts read +inf (a broken conversion)", ("joint",)),
    "jump": Fault("`counts` hall counts added to the joint's reading for good (missed edges)",
                  uses=("joint", "counts"), needs=("counts",)),
    "stale": Fault("no fresh sample (fresh = 0) while the arm keeps moving"),
    "drive_fault": Fault("the drives report the CiA 402 fault bit, hold no torque and drop their brake "
                         "outputs"),
}

# The plant's own registers V (float64), read by `exchange_k`: the injected faults and the fidelity.
# Per joint, joint 2 at the joint-1 index + 1.
FAULT_REGISTERS = Layout("virtual plant registers V", (
    Field("freeze", 2, "-", "1.0 while the joint's reading is frozen"),
    Field("frozen", 2, "counts", "the reading it is frozen at (rad in the ideal fidelity)"),
    Field("bad", 2, "-", "0.0 = sane, else the non-finite value the joint reports (NaN or inf)"),
    Field("offset", 2, "counts", "added to the joint's reading (\"jump\", like missed hall edges)"),
    Field("stale", 1, "-", "1.0: no fresh sample (the plant keeps moving)"),
    Field("drive_fault", 1, "-", "1.0: the drives report a fault, hold no torque and drop their brake "
          "outputs"),
    Field("ideal", 1, "-", "1.0: the ideal fidelity"),
    Field("status", 1, "-", "the drives' CiA 402 status word while no drive fault is injected"),
))
V_FREEZE = FAULT_REGISTERS.offset("freeze")
V_FROZEN = FAULT_REGISTERS.offset("frozen")
V_BAD = FAULT_REGISTERS.offset("bad")
V_OFFSET = FAULT_REGISTERS.offset("offset")
V_STALE = FAULT_REGISTERS.offset("stale")
V_DRIVE_FAULT = FAULT_REGISTERS.offset("drive_fault")
V_IDEAL = FAULT_REGISTERS.offset("ideal")
V_STATUS = FAULT_REGISTERS.offset("status")
V_SIZE = FAULT_REGISTERS.size


@njit_inline
def exchange_k(V: np.ndarray, A: np.ndarray, D: np.ndarray, P: np.ndarray, X: np.ndarray, I: np.ndarray,  # noqa: E741
               patient: bool, hand_force: np.ndarray, command: np.ndarray, tau_dist: np.ndarray,
               f_ext: np.ndarray, meas: np.ndarray, rpc: np.ndarray, tau: np.ndarray,
               sensors: np.ndarray) -> None:
    """One exchange of the virtual plant: the actuation `tau` (torques, and the brake command if
    present) in, one RT period of the emulation, the sample out in `sensors` (rt_core.plant SENS_*),
    with the injected faults of V applied. A current setpoint beyond MAX_CURRENT_REQUEST (or NaN) is
    refused as the FPGA process refuses it: no fresh sample, FAULT_REJECTED, state unchanged."""
    ideal = V[V_IDEAL] != 0.0
    drive_fault = V[V_DRIVE_FAULT] != 0.0
    if tau.shape[0] > ACT_BRAKE:  # a faulted drive drops its brake output
        X[X_BRAKE_CMD] = 1.0 if tau[ACT_BRAKE] > 0.5 and not drive_fault else 0.0
    if drive_fault:
        command[0] = command[1] = 0.0
    else:
        c1, c2 = (tau[0], tau[1]) if ideal else torque_to_current_k(A, tau[0], tau[1])
        if not (abs(c1) <= MAX_CURRENT_REQUEST and abs(c2) <= MAX_CURRENT_REQUEST):  # NaN too
            sensors[SENS_FRESH] = 0.0
            sensors[SENS_FAULT] = FAULT_REJECTED
            return
        command[0] = c1
        command[1] = c2
    emulation_period_k(ideal, D, P, X, I, patient, hand_force, command, tau_dist, f_ext, meas)
    if V[V_STALE] != 0.0:
        sensors[SENS_FRESH] = 0.0
        return
    status = float(STATUS_FAULT) if drive_fault else V[V_STATUS]
    for k in range(2):
        bad = V[V_BAD + k]
        frozen = V[V_FREEZE + k] != 0.0
        edge_q = meas[M_EDGE_Q1 + k] + V[V_OFFSET + k] * rpc[k]
        edge_age = meas[M_EDGE_AGE1 + k]
        dq = meas[M_DQ1 + k] if ideal else math.nan
        if bad != 0.0:
            count = q = dq = bad
            edge_q = edge_age = math.nan
        elif ideal:
            count = edge_q = edge_age = math.nan  # exact angles: no counts, no edges
            q = V[V_FROZEN + k] if frozen else meas[M_Q1 + k] + V[V_OFFSET + k] * rpc[k]
            if frozen:
                dq = 0.0
        else:
            count = V[V_FROZEN + k] if frozen else meas[M_COUNT1 + k] + V[V_OFFSET + k]
            q = hall_angle_k(count, rpc[k])
            if frozen:
                edge_q = edge_age = math.nan  # a frozen reading has no edges either
        sensors[SENS_COUNT1 + k] = count
        sensors[SENS_Q1 + k] = q
        sensors[SENS_DQ1 + k] = dq
        sensors[SENS_EDGE_Q1 + k] = edge_q
        sensors[SENS_EDGE_AGE1 + k] = edge_age
        sensors[SENS_EFFORT1 + k] = command[k] if ideal else meas[M_I1 + k]
        sensors[SENS_VOLT1 + k] = math.nan if ideal else meas[M_VMEAN1 + k]
        sensors[SENS_IMEAN1 + k] = math.nan if ideal else meas[M_IMEAN1 + k]
        sensors[SENS_FX + k] = meas[M_FX + k]
        sensors[SENS_STATUS1 + k] = status
        sensors[SENS_TRUE_Q1 + k] = meas[M_Q1 + k]
        sensors[SENS_TRUE_DQ1 + k] = meas[M_DQ1 + k]
        sensors[SENS_BRAKE1 + k] = meas[M_BRAKE1 + k]
    sensors[SENS_EFFORT_KIND] = EFFORT_TORQUE if ideal else EFFORT_CURRENT
    sensors[SENS_T] = meas[M_T]
    sensors[SENS_FAULT] = FAULT_DRIVE if drive_fault else FAULT_NONE
    sensors[SENS_FRESH] = 1.0


class VirtualPlant(Plant):
    """The emulated iTbot, advanced one period per `exchange`. Not thread-safe: one RT loop."""

    kind = "virtual"
    summary = "the FPGA emulation in this process, one RT period per exchange (virtual time)"
    lockstep = True
    hall_edges = force_sensor = True
    OPTIONS = {
        "params": Option(None, "machine parameters of the emulated robot: ItbotParams or a TOML file of "
                         "overrides; none: the controller's", "parameters", check=check_params),
        "q0": Option(None, "initial joint angles; none: the rest pose ([robot] rest_x, rest_y)", "joint pair",
                     "rad", (-JOINT_ANGLE_BOUND, JOINT_ANGLE_BOUND), optional=True),
        "dq0": Option((0.0, 0.0), "initial joint velocities", "joint pair", "rad/s",
                      (-JOINT_SPEED_BOUND, JOINT_SPEED_BOUND)),
        "interaction": Option("none", "patient force model preset at the handle", "choice",
                              choices=INTERACTIONS),
        "seed": Option(0, "seed of the measured-current noise (if the params enable noise)", "integer",
                       bounds=(0, 2**32 - 1)),  # Numba's np.random.seed takes a 32-bit seed
        "brakes": Option("engaged", "holding brakes at open: engaged (spring-applied, drives off) or "
                         "released (comparisons with plants without brakes)", "choice",
                         choices=("engaged", "released")),
        "fidelity": Option("full", "full: the FPGA emulation (current loop, motors, gearbox, friction, hall "
                           "counts); ideal: joint torque applied to the rigid body, exact angles and speeds "
                           "measured, brakes a rigid clamp", "choice", choices=FIDELITIES),
    }
    FAULTS = {
        **SENSOR_FAULTS,
        "hand_force": Fault("a simulated hand pushes the handle with `force` [fx, fy] (N, base frame) "
                            "until changed; [0, 0] lets go (free-drive in simulation)",
                            uses=("force",), needs=("force",)),
    }

    can_reposition = True

    def __init__(self, params: ItbotParams | None = None, q0: tuple[float, float] | None = None,
                 dq0: tuple[float, float] = (0.0, 0.0), interaction: str | np.ndarray = "none", seed: int = 0,
                 brakes: str = "engaged", fidelity: str = "full") -> None:
        """`interaction`: a preset name (INTERACTIONS) or a packed `model.interaction` vector."""
        super().__init__()
        self.params = params or DEFAULT_PARAMS
        self._init = (q0, dq0, interaction, seed, brakes == "engaged", fidelity)
        self.hall_edges = fidelity == "full"  # the ideal plant measures exact angles, no edges
        self.emulation: Emulation | None = None
        self._A = pack_actuation(self.params)
        self._V = np.zeros(V_SIZE)
        self._V[V_IDEAL] = 1.0 if fidelity == "ideal" else 0.0
        self._V[V_STATUS] = float(STATUS_SWITCH_ON_DISABLED)

    def _open(self) -> None:
        q0, dq0, interaction, seed, engaged, fidelity = self._init
        try:
            self.emulation = Emulation(self.params, q0, dq0, interaction, seed, brakes_engaged=engaged,
                                       fidelity=fidelity)
        except ValueError as exc:
            raise PlantError(f"virtual plant: {exc}") from None
        scratch = [a.copy() if isinstance(a, np.ndarray) else a for a in self._kernel_args()]
        exchange_k(*scratch, np.zeros(2), new_sensors())  # compile / load now, on copies: state untouched
        self._V[V_STATUS] = float(STATUS_OPERATION_ENABLED)

    def kernel_args(self) -> tuple:
        """The arguments of `exchange_k` before (tau, sensors): this plant's own arrays (not copies),
        so a compiled loop that calls `exchange_k` with them runs this very plant (`itbot.sim`)."""
        self._require_open()
        return self._kernel_args()

    def _kernel_args(self) -> tuple:
        em = self.emulation
        return (self._V, self._A, *em.period_args()[1:], em.rad_per_count)

    def _close(self) -> None:
        if self.emulation is not None:
            self.emulation.i_ref[:] = 0.0
        self._V[V_STATUS] = float(STATUS_SWITCH_ON_DISABLED)

    @property
    def current_setpoint(self) -> np.ndarray:
        """Motor current setpoints (A) of the last period; zero after close()."""
        if self.emulation is None:
            return np.zeros(2)
        return self.emulation.i_ref.copy()

    def reposition(self, q: tuple[float, float]) -> None:
        """Simulation: the arm at rest at q (rad), brakes engaged, injected faults kept."""
        self._require_open()
        try:
            self.emulation.reposition(q)
        except ValueError as exc:
            raise PlantError(f"virtual plant: {exc}") from None

    def inject_hand_force(self, force: ArrayLike | None) -> None:
        """A simulated hand on the handle: `force` (N, base frame, shape (2,)) from the next period
        on, added to the patient model's, until changed; None removes it. Free-drive is moved with it."""
        self._require_open()
        f = np.zeros(2) if force is None else np.asarray(force, dtype=float)
        if f.shape != (2,) or not np.all(np.isfinite(f)):
            raise PlantError(f"hand force must be two finite numbers (N), got {force!r}")
        self.emulation.hand_force[:] = f

    def inject_disturbance(self, tau: ArrayLike | None) -> None:
        """Joint disturbance torque (N m) added from the next period on, until changed: shape (2,)
        held over each period, or (substeps, 2) per substep; None removes it."""
        self._require_open()
        dist = self.emulation.tau_dist
        if tau is None:
            dist[:] = 0.0
            return
        arr = np.asarray(tau, dtype=float)
        if arr.shape not in ((2,), dist.shape) or not np.all(np.isfinite(arr)):
            raise PlantError(f"disturbance must be finite with shape (2,) or {dist.shape}, got {arr.shape}")
        dist[:] = arr

    def inject_sensor_fault(self, mode: str, joint: int | None = None, counts: int = 0) -> None:
        """Break the sensors from the next exchange on (joint None = both joints):
        "freeze" holds the counts at their last value, "nan" reports NaN angles and counts, "jump"
        offsets the counts by `counts` (persistent, like a missed hall edge), "stale" delivers no
        fresh sample (fresh = 0) while the plant keeps moving, "inf" reports +inf angles and counts
        (a broken conversion), "drive_fault" disables the torque and
        reports the CiA 402 fault bit with FAULT_DRIVE, "none" clears every injected fault."""
        self._require_open()
        if mode not in SENSOR_FAULTS:
            raise PlantError(f"unknown sensor fault {mode!r}; valid: {', '.join(SENSOR_FAULTS)}")
        if joint not in (None, 0, 1):
            raise PlantError(f"joint must be 0, 1 or None (both), got {joint!r}")
        joints = (0, 1) if joint is None else (joint,)
        V = self._V
        if mode == "none":
            V[V_FREEZE:V_DRIVE_FAULT + 1] = 0.0
        elif mode == "stale":
            V[V_STALE] = 1.0
        elif mode == "drive_fault":
            V[V_DRIVE_FAULT] = 1.0
        m = MEASUREMENT.view(self.emulation.meas)
        for k in joints:
            if mode == "freeze":
                V[V_FREEZE + k] = 1.0
                if V[V_IDEAL]:
                    V[V_FROZEN + k] = m.q[k] + V[V_OFFSET + k] * self.emulation.rad_per_count[k]
                else:
                    V[V_FROZEN + k] = m.count[k] + V[V_OFFSET + k]
            elif mode in ("nan", "inf"):
                V[V_BAD + k] = np.nan if mode == "nan" else np.inf
            elif mode == "jump":
                V[V_OFFSET + k] += float(counts)

    def inject_fault(self, fault: str, joint: int | None = None, counts: int = 0,
                     cycles: int | None = None, force: tuple[float, float] | None = None) -> None:
        """Plant interface to `inject_hand_force` and `inject_sensor_fault` (`cycles` does not apply:
        faults last until "none")."""
        if fault == "hand_force":
            self.inject_hand_force(force)
        else:
            self.inject_sensor_fault(fault, joint, counts)

    def exchange(self, tau: np.ndarray, sensors: np.ndarray) -> None:
        if self._state != "open":
            self._require_open()
        exchange_k(*self._kernel_args(), tau, sensors)
