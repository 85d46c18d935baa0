"""The paper's simple task tracked over CAN against the in-process plant, same controller.

Both loops call rt_core.control.control_step with the same reference. Over CAN the sample of an
exchange is taken at the SYNC that latches the new torque, one period older than what the
in-process plant returns (the state after the period). So the in-process plant is run twice: as
is, and with the controller fed the previous sample; the CAN loop must match the delayed one
closely (what remains is the per-mille torque resolution and the short sag while the drives are
enabled) and stay well inside the paper's +-0.4 deg joint error of the simple task.
"""

import numpy as np

from drivers import open_plant
from drivers.can.config import default_can_config
from model.params import DEFAULT_PARAMS
from rt_core.control import O_SIZE, O_TAU, TUNED, control_step, new_controller_state, pack_controller
from rt_core.plant import SENS_FAULT, SENS_FRESH, SENS_Q1, SENS_TRUE_Q1, new_sensors
from rt_core.tasks import build_task
from rt_core.trajectory import REF_Q1, REF_Q2

TASK = {"move_time": 1.5, "dwell": 0.5}
# Heartbeats tolerant of a loaded test machine (a 150 ms stall would fault the default ones): these
# tests compare tracking, not supervision timing.
RELAXED = dict(master_heartbeat_ms=100, drive_heartbeat_ms=100, heartbeat_timeout_ms=1000,
               drive_consumer_ms=1000, recovery_timeout_s=0.5)
PAPER_JOINT_ERROR = np.radians(0.4)
RPC = DEFAULT_PARAMS.joint1.rad_per_count  # one hall count at the joint (1.31 mrad)


def simple_task():
    probe = build_task("simple", TASK, DEFAULT_PARAMS, (0.0, 1.0))
    start = probe.q[next(ph for ph in probe.phases if ph.name == "out").start]
    return start, build_task("simple", TASK, DEFAULT_PARAMS, start).ref_array()  # no approach move


def closed_loop(plant, q0, ref, delayed):
    """True joint angles at t_k = k * dt for every cycle k; `delayed` feeds the controller the
    sample of the previous exchange (the in-process plant returns the state at t_(k+1))."""
    K = pack_controller(TUNED, DEFAULT_PARAMS)
    S = new_controller_state(TUNED, q0)
    out = np.zeros(O_SIZE)
    dq = np.full(2, np.nan)
    s = new_sensors()
    s[SENS_Q1:SENS_Q1 + 2] = s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2] = q0
    seen = s.copy()
    true = np.empty((len(ref), 2))
    act = np.array([0.0, 0.0, 1.0])  # torques, and the holding brakes open: the loop holds torque throughout
    with plant:
        for k in range(len(ref)):
            control_step(K, S, seen[SENS_Q1:SENS_Q1 + 2], dq, ref[k], True, out)
            if delayed:
                seen[:] = s
                true[k] = s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2]
            act[:2] = out[O_TAU:O_TAU + 2]
            plant.exchange(act, s)
            if not delayed:
                seen = s
                true[k] = s[SENS_TRUE_Q1:SENS_TRUE_Q1 + 2]
            assert s[SENS_FRESH] == 1.0 and s[SENS_FAULT] == 0.0
    return true


def test_simple_task_over_can_matches_the_in_process_plant(request):
    q0, ref = simple_task()
    target = ref[:, [REF_Q1, REF_Q2]]
    config = default_can_config().with_changes(channel=request.node.name, **RELAXED)
    can_plant = open_plant("can", virtual_drive=True, config=config, q0=tuple(q0))
    can_q = closed_loop(can_plant, q0, ref, delayed=False)
    free = {"q0": tuple(q0)}  # brakes clamped at the start, released by the loop's command, as on CAN
    delayed_q = closed_loop(open_plant("virtual", **free), q0, ref, delayed=True)
    direct_q = closed_loop(open_plant("virtual", **free), q0, ref, delayed=False)
    err_can = np.abs(can_q - target)[1:]
    err_delayed = np.abs(delayed_q - target)[1:]
    err_direct = np.abs(direct_q[:-1] - target[1:])  # sample k is t_(k+1)
    mae = {"can": err_can.mean(0), "delayed": err_delayed.mean(0), "direct": err_direct.mean(0)}
    print({name: np.round(v * 1e3, 3).tolist() for name, v in mae.items()}, "mrad MAE",
          "max |can - delayed| mrad", np.round(np.abs(can_q - delayed_q).max(0) * 1e3, 3).tolist(),
          "max error mrad can / delayed / direct", [np.round(e.max(0) * 1e3, 3).tolist()
                                                     for e in (err_can, err_delayed, err_direct)])
    assert np.all(np.abs(mae["can"] - mae["delayed"]) < 0.15e-3)  # the same loop, to 0.15 mrad
    gap = np.abs(can_q - delayed_q)
    assert gap.max() < 2e-3  # largest in the first 0.25 s: the sag while the drives were enabled
    # within a hall count after the sag: the CAN setpoints' quantization can move an edge by a period,
    # and then the two loops stand a count apart for a while (0.93 mrad with the per-substep rigid body,
    # 1.05 mrad with the multirate one, docs/FPGA.md)
    assert gap[250:].max() < RPC
    assert err_can.max() < 0.5 * PAPER_JOINT_ERROR
    assert np.all(mae["direct"] <= mae["can"])  # the period of latency costs, it does not help


def test_simple_task_on_zb12a8_amplifiers_matches_the_in_process_plant(request):
    """The ZB12A8 setup (current references through CiA 401 I/O, hall counts from CiA 406 encoders)
    tracks as the in-process plant does, allowing the period of latency the bus adds: the current
    reaches the amplifier with 0.3 mV (0.4 mA) resolution, so the loop is the delayed loop."""
    from drivers.can.zb12 import Zb12Config

    q0, ref = simple_task()
    target = ref[:, [REF_Q1, REF_Q2]]
    config = default_can_config(cls=Zb12Config).with_changes(channel=request.node.name, **RELAXED)
    zb12_q = closed_loop(open_plant("can-zb12", virtual_drive=True, config=config, q0=tuple(q0)), q0, ref,
                         delayed=False)
    delayed_q = closed_loop(open_plant("virtual", q0=tuple(q0)), q0, ref, delayed=True)
    mae_zb12 = np.abs(zb12_q - target)[1:].mean(0)
    mae_delayed = np.abs(delayed_q - target)[1:].mean(0)
    print("MAE mrad zb12", np.round(mae_zb12 * 1e3, 3).tolist(), "delayed virtual",
          np.round(mae_delayed * 1e3, 3).tolist(), "max |zb12 - delayed| mrad",
          np.round(np.abs(zb12_q - delayed_q).max(0) * 1e3, 3).tolist())
    gap = np.abs(zb12_q - delayed_q)
    print("gap mrad: first 0.5 s", np.round(gap[:500].max(0) * 1e3, 3).tolist(), "after",
          np.round(gap[500:].max(0) * 1e3, 3).tolist())
    assert np.all(np.abs(mae_zb12 - mae_delayed) < 0.2e-3)  # the bound: MAE within 0.2 mrad
    # The amplifiers take 2 ms to enable (the arm sags meanwhile) and the hall counts quantise the
    # feedback, so the two paths differ by a transient, then by about one count (1.31 mrad).
    assert gap.max() < 5e-3 and gap[500:].max() < 2 * RPC
    assert np.abs(zb12_q - target)[1:].max() < 0.5 * PAPER_JOINT_ERROR
