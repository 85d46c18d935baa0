"""DFK + FBC control step: discretisation, agreement with the 8x8 NumPy reference, closed-loop physics
in an ideal-plant harness (rigid-body model integrated by RK4 at 50 us), saturation, configuration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from model.actuation import ACTUATION_CONSTANTS, pack_actuation
from model.arm import (
    forward_dynamics,
    forward_dynamics_k,
    inverse_dynamics,
    mass_matrix,
    pack_model,
    reflected_inertia,
)
from model.jit import njit
from model.params import DEFAULT_PARAMS
from rt_core import dfk
from rt_core.control import (
    FRICTION_EPS,
    K_AD,
    K_BD,
    K_KP,
    K_SIZE,
    K_TAUMAX,
    O_DHAT,
    O_DQHAT,
    O_IREF,
    O_QHAT,
    O_SAT,
    O_SIZE,
    O_TAU,
    O_TAU_RAW,
    O_VT,
    PRESETS,
    S_SIZE,
    S_STEPS,
    S_VT,
    ControllerConfig,
    ControllerConfigError,
    control_step,
    new_controller_state,
    pack_controller,
    preset,
)
from rt_core.reference import ReferenceController, discretise, disturbance_response, extended_model

DT = DEFAULT_PARAMS.timing.rt_dt
SUB = DEFAULT_PARAMS.timing.substeps
RES = DEFAULT_PARAMS.joint1.rad_per_count  # 2 pi / 4800
PLANT = pack_model(DEFAULT_PARAMS, include_rotor=True)


# ------------------------------------------------------------------ ideal-plant closed-loop harness


@njit
def _accel(P, x0, x1, x2, x3, tau1, tau2, d1, d2):
    a1, a2 = forward_dynamics_k(P, x0, x1, x2, x3, tau1, tau2)
    return a1 + d1, a2 + d2


@njit
def _rk4(P, x, tau1, tau2, d1, d2, h):
    """One RK4 step of the rigid body x = [q1, q2, dq1, dq2], torque and extra acceleration held."""
    q1, q2, v1, v2 = x[0], x[1], x[2], x[3]
    a1, a2 = _accel(P, q1, q2, v1, v2, tau1, tau2, d1, d2)
    b1, b2 = _accel(P, q1 + 0.5 * h * v1, q2 + 0.5 * h * v2, v1 + 0.5 * h * a1, v2 + 0.5 * h * a2,
                    tau1, tau2, d1, d2)
    w1, w2 = v1 + 0.5 * h * a1, v2 + 0.5 * h * a2
    c1, c2 = _accel(P, q1 + 0.5 * h * w1, q2 + 0.5 * h * w2, v1 + 0.5 * h * b1, v2 + 0.5 * h * b2,
                    tau1, tau2, d1, d2)
    u1, u2 = v1 + 0.5 * h * b1, v2 + 0.5 * h * b2
    e1, e2 = _accel(P, q1 + h * u1, q2 + h * u2, v1 + h * c1, v2 + h * c2, tau1, tau2, d1, d2)
    y1, y2 = v1 + h * c1, v2 + h * c2
    x[0] = q1 + h / 6.0 * (v1 + 2.0 * w1 + 2.0 * u1 + y1)
    x[1] = q2 + h / 6.0 * (v2 + 2.0 * w2 + 2.0 * u2 + y2)
    x[2] = v1 + h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + e1)
    x[3] = v2 + h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + e2)


@njit
def _closed_loop(K, S, P, x, ref, tau_dist, d_acc, res, measure_dq, qtrue, outs, q, dq):
    """RT cycle k: measure (halls: floor to res; or exact q, dq: scratch), control_step, hold torque
    1 ms."""
    h = DT / tau_dist.shape[1]
    for k in range(ref.shape[0]):
        qtrue[k, 0] = x[0]
        qtrue[k, 1] = x[1]
        for j in range(2):
            q[j] = math.floor(x[j] / res) * res if res > 0.0 else x[j]
            dq[j] = x[2 + j] if measure_dq else math.nan
        control_step(K, S, q, dq, ref[k], True, outs[k])
        for s in range(tau_dist.shape[1]):
            _rk4(P, x, outs[k, O_TAU] + tau_dist[k, s, 0], outs[k, O_TAU + 1] + tau_dist[k, s, 1],
                 d_acc[0], d_acc[1], h)


def run(config, ref, x0, tau_dist=None, d_acc=(0.0, 0.0), res=RES, measure_dq=False, estimate0=None):
    """Closed loop over the reference samples; returns (true q, out records, final S)."""
    n = ref.shape[0]
    td = np.zeros((n, SUB, 2)) if tau_dist is None else tau_dist
    K = pack_controller(config)
    q0, dq0 = (x0[:2], x0[2:]) if estimate0 is None else estimate0
    S = new_controller_state(config, q0, dq0)
    qtrue = np.zeros((n, 2))
    outs = np.zeros((n, O_SIZE))
    _closed_loop(K, S, PLANT, np.array(x0, dtype=float), ref, td, np.asarray(d_acc, dtype=float), res,
                 measure_dq, qtrue, outs, np.zeros(2), np.zeros(2))
    return qtrue, outs, S


def paper_reference(T=20.0):
    t = np.arange(int(round(T / DT))) * DT
    ref = np.stack([0.2 + 2 * np.sin(t), 2 * np.cos(t), -2 * np.sin(t),
                    0.1 + 2 * np.cos(t), -2 * np.sin(t), -2 * np.cos(t)], axis=1)
    return t, ref


def paper_disturbance(t):
    """xi of the paper's S2/S3 per 50 us substep; it loads the robot, so it drives with -xi."""
    ts = (t[:, None] + np.arange(SUB)[None, :] * (DT / SUB))
    xi = np.stack([4 * np.sin(ts) + 0.5 * np.sin(200 * np.pi * ts),
                   np.cos(3 * ts) + 0.5 * np.sin(200 * np.pi * ts)], axis=2)
    return -xi


def metrics(ref, qtrue):
    e = ref[:, [0, 3]] - qtrue
    mae = np.mean(np.abs(e), axis=0)
    return mae, np.sqrt(np.mean((np.abs(e) - mae) ** 2, axis=0))


def constant_ref(q, n):
    ref = np.zeros((n, 6))
    ref[:, 0], ref[:, 3] = q
    return ref


# ------------------------------------------------------------------ discretisation


def test_chain_is_nilpotent_and_zoh_matches_the_exponential():
    Ae, Be, _ = extended_model()
    assert np.any(np.linalg.matrix_power(Ae, 3)) and not np.any(np.linalg.matrix_power(Ae, 4))
    # exp([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]], by a 30-term series (converges to machine precision)
    aug = np.zeros((10, 10))
    aug[:8, :8], aug[:8, 8:] = Ae, Be
    expm, term = np.eye(10), np.eye(10)
    for k in range(1, 30):
        term = term @ aug * (DT / k)
        expm = expm + term
    Ad, Bd = discretise(Ae, Be, DT)
    np.testing.assert_allclose(Ad, expm[:8, :8], rtol=0, atol=1e-15)
    np.testing.assert_allclose(Bd, expm[:8, 8:], rtol=0, atol=1e-15)
    # the packed per-joint blocks are the same matrices
    K = pack_controller(PRESETS["tuned"])
    ad4 = K[K_AD:K_AD + 16].reshape(4, 4)
    for j in range(2):
        ix = dfk.joint_index(j)
        np.testing.assert_allclose(ad4, Ad[np.ix_(ix, ix)], rtol=1e-15, atol=0)
        np.testing.assert_allclose(K[K_BD:K_BD + 4], Bd[list(ix), j], rtol=1e-15, atol=0)


def test_zoh_matches_fine_integration_of_a_held_input():
    Ae, Be, _ = extended_model()
    Ad, Bd = discretise(Ae, Be, DT)
    rng = np.random.default_rng(1)
    x0, u = rng.normal(size=8), rng.normal(size=2)
    x, n = x0.copy(), 1000
    h = DT / n
    f = lambda x: Ae @ x + Be @ u  # noqa: E731
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(Ad @ x0 + Bd @ u, x, rtol=0, atol=1e-12)  # Ad[0, 3] = T^3/6 ~ 1.7e-10


# ------------------------------------------------------------------ compiled step == 8x8 reference


def _random_sequence(rng, n, quantize):
    t = np.arange(n) * DT
    amp, w, ph = rng.uniform(0.05, 1.0, 2), rng.uniform(0.3, 6.0, 2), rng.uniform(0, 2 * np.pi, 2)
    q = rng.uniform(-1, 1, 2) + amp * np.sin(np.outer(t, w) + ph)
    dq = amp * w * np.cos(np.outer(t, w) + ph)
    if quantize:
        q = np.floor(q / RES) * RES
    ra, rw = rng.uniform(0.0, 2.0, 2), rng.uniform(0.2, 3.0, 2)
    ref = np.zeros((n, 6))
    for j in range(2):
        ref[:, 3 * j] = ra[j] * np.sin(rw[j] * t)
        ref[:, 3 * j + 1] = ra[j] * rw[j] * np.cos(rw[j] * t)
        ref[:, 3 * j + 2] = -ra[j] * rw[j] ** 2 * np.sin(rw[j] * t)
    return q, dq, ref


def _compare(config, q, dq, ref, q0, dq0, torque_on=None):
    """Replay inputs through both; every output channel within 1e-9 of its own scale (1 + max |x|).

    The scale matters on long replays only: with d_hat compensation the controller has integral
    action (poles at z = 1), so in an open-loop replay rounding differences random-walk (about
    1e-10 of the channel's range after 20 s); in closed loop the plant feedback removes them.
    """
    K = pack_controller(config)
    S = new_controller_state(config, q0, dq0)
    ctrl = ReferenceController(config, q0=q0, dq0=dq0)
    out = np.zeros(O_SIZE)
    scale = np.ones(O_SIZE)
    saturated = 0
    on = np.ones(q.shape[0], bool) if torque_on is None else torque_on
    for k in range(q.shape[0]):
        control_step(K, S, q[k], dq[k], ref[k], bool(on[k]), out)
        expected = ctrl.step(q[k], dq[k], ref[k], bool(on[k]))
        scale = np.maximum(scale, 1.0 + np.abs(expected))
        bad = np.abs(out - expected) > 1e-9 * scale
        assert not bad.any(), f"step {k}: channels {np.flatnonzero(bad)}: {out[bad]} != {expected[bad]}"
        saturated += int(out[O_SAT] + out[O_SAT + 1] > 0)
    np.testing.assert_allclose(S[dfk.S_X:dfk.S_X + 8], ctrl.x, rtol=1e-9, atol=1e-9 * scale.max())
    P = dfk.covariance_matrix(S)
    assert np.all(np.abs(P - ctrl.P) <= 1e-9 * np.sqrt(np.outer(np.diag(ctrl.P), np.diag(ctrl.P))))
    return saturated


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["fbc", "fbc_dfk"]), measured=st.booleans(),
       saturate=st.booleans(), covariances=st.sampled_from(["tuned", "paper", "random"]),
       friction=st.booleans(), torque_gaps=st.booleans())
def test_compiled_step_equals_numpy_reference(seed, kind, measured, saturate, covariances, friction,
                                              torque_gaps):
    rng = np.random.default_rng(seed)
    n = 400
    q, dq, ref = _random_sequence(rng, n, quantize=not measured)
    if not measured:
        dq[:] = np.nan
    config = preset("tuned", kind=kind).with_changes(friction_comp=friction)
    if covariances == "paper":
        config = config.with_covariances_of(PRESETS["paper"])
    elif covariances == "random":
        config = config.with_changes(p0=tuple(10.0 ** rng.uniform(-7, 4, 8)),
                                     q=tuple(10.0 ** rng.uniform(-12, 3, 8)),
                                     r=tuple(10.0 ** rng.uniform(-7, 1, 2)))
    if saturate:  # stiff gains and a reference far away: the torque limit is hit
        config = config.with_changes(kp=(3000.0, 3000.0), kd=(100.0, 100.0))
        ref[:, [0, 3]] += rng.choice([-2.0, 2.0], 2)
    else:
        config = config.with_changes(kp=tuple(rng.uniform(1, 200, 2)), kd=tuple(rng.uniform(1, 60, 2)))
    torque_on = rng.random(n) > 0.3 if torque_gaps else None  # drives switched off now and then
    saturated = _compare(config, q, dq, ref, q[0], dq[0] if measured else None, torque_on)
    if saturate:
        assert saturated > 0


def test_compiled_step_equals_reference_over_a_closed_loop_run():
    """20 s of the paper's scenario S3 replayed through both implementations."""
    t, ref = paper_reference(20.0)
    x0 = np.array([ref[0, 0], ref[0, 3], ref[0, 1], ref[0, 4]])
    config = PRESETS["paper-s3"]
    qtrue, _, _ = run(config, ref, x0, tau_dist=paper_disturbance(t))
    q = np.floor(qtrue / RES) * RES
    _compare(config, q, np.full_like(q, np.nan), ref, x0[:2], x0[2:])


# ------------------------------------------------------------------ physics of the closed loop


def test_perfect_start_gives_the_inverse_dynamics_torque():
    """Exact model, no disturbance, estimate = true state = reference: tau = M ddq_r + C dq_r + G
    (friction compensation off: this harness's plant has no friction; its term is tested below)."""
    t, ref = paper_reference(2.0)
    x0 = np.array([ref[0, 0], ref[0, 3], ref[0, 1], ref[0, 4]])
    for kind in ("fbc", "fbc_dfk"):
        config = preset("paper-s3", kind=kind).with_changes(friction_comp=False)
        K, S, out = pack_controller(config), new_controller_state(config, x0[:2], x0[2:]), np.zeros(O_SIZE)
        control_step(K, S, x0[:2].copy(), x0[2:].copy(), ref[0], True, out)
        expected = inverse_dynamics(ref[0, [0, 3]], ref[0, [1, 4]], ref[0, [2, 5]], include_rotor=True)
        np.testing.assert_allclose(out[O_TAU:O_TAU + 2], expected, rtol=1e-12, atol=1e-12)
        # and it keeps doing so along the trajectory (the exact-velocity loop tracks closely)
        qtrue, outs, _ = run(config, ref, x0, res=0.0, measure_dq=True)
        tau_id = np.array([inverse_dynamics(r[[0, 3]], r[[1, 4]], r[[2, 5]]) for r in ref[::100]])
        np.testing.assert_allclose(outs[::100, O_TAU:O_TAU + 2], tau_id, rtol=0, atol=0.02)


@pytest.mark.parametrize("kind", ["fbc", "fbc_dfk"])
@pytest.mark.parametrize("kp,kd", [(100.0, 20.0), (10.0, 50.0), (400.0, 20.0)])
def test_tracking_error_obeys_the_designed_error_dynamics(kind, kp, kd):
    """From an offset start e'' + kd e' + kp e = 0 (ideal fidelity: exact q, dq, exact model)."""
    n = 3000
    q_ref = np.array([0.3, -0.5])
    e0 = np.array([0.05, -0.08])
    x0 = np.concatenate([q_ref - e0, [0.0, 0.0]])
    config = preset("tuned", kind=kind).with_changes(kp=(kp, kp), kd=(kd, kd))
    qtrue, _, _ = run(config, constant_ref(q_ref, n), x0, res=0.0, measure_dq=True)
    e = q_ref - qtrue
    t = np.arange(n) * DT
    disc = kd**2 - 4 * kp
    if abs(disc) < 1e-9:  # critically damped
        w = kd / 2
        shape = (1 + w * t) * np.exp(-w * t)
    elif disc > 0:
        s1, s2 = (-kd + math.sqrt(disc)) / 2, (-kd - math.sqrt(disc)) / 2
        shape = (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s2 - s1)
    else:
        sig, wd = -kd / 2, math.sqrt(-disc) / 2
        shape = np.exp(sig * t) * (np.cos(wd * t) - sig / wd * np.sin(wd * t))
    for j in range(2):
        assert np.max(np.abs(e[:, j] - e0[j] * shape)) < 0.02 * abs(e0[j])


def test_constant_disturbance_is_estimated_and_removed():
    """A constant extra acceleration d: fbc settles at e = -d/kp, fbc_dfk estimates d and removes it."""
    n = 4000
    q_ref = np.array([0.2, 0.4])
    d = np.array([3.0, -5.0])
    x0 = np.concatenate([q_ref, [0.0, 0.0]])
    ref = constant_ref(q_ref, n)
    config = PRESETS["tuned"]
    kp = np.array(config.kp)
    qtrue, outs, _ = run(config.with_changes(kind="fbc"), ref, x0, d_acc=d, res=0.0, measure_dq=True)
    np.testing.assert_allclose(q_ref - qtrue[-1], -d / kp, rtol=0.01)
    for measured, res in ((True, 0.0), (False, RES)):
        qtrue, outs, _ = run(config, ref, x0, d_acc=d, res=res, measure_dq=measured)
        # halls: the robot rests within one count, and a sub-count offset e of the estimate shifts
        # the balance d_hat = d + kp e by up to kp * RES (0.13 rad/s^2)
        tol = kp * RES if res else 1e-3 * np.abs(d)
        assert np.all(np.abs(outs[-500:, O_DHAT:O_DHAT + 2].mean(axis=0) - d) < tol)
        # removed: the residual error is a hall count at most, against |d|/kp = 0.03..0.05 rad without it
        assert np.all(np.abs(q_ref - qtrue[-500:]) < (RES if res else 1e-6))


@pytest.mark.parametrize("measured", [True, False])
def test_saturation_limits_torque_and_the_filter_uses_the_applied_input(measured):
    n = 1500
    q_ref = np.array([1.5, -1.5])
    x0 = np.array([0.0, 0.0, 0.0, 0.0])
    config = PRESETS["tuned"].with_changes(kp=(2000.0, 2000.0), kd=(90.0, 90.0))
    qtrue, outs, _ = run(config, constant_ref(q_ref, n), x0, res=0.0 if measured else RES,
                         measure_dq=measured)
    tau_max = ACTUATION_CONSTANTS.view(pack_actuation()).taumax
    assert np.all(np.abs(outs[:, O_TAU:O_TAU + 2]) <= tau_max)
    sat = outs[:, O_SAT:O_SAT + 2] > 0
    assert sat[:50].all() and not sat[-100:].any()
    assert np.all(np.abs(outs[sat[:, 0], O_TAU_RAW]) > tau_max[0])
    # the model is exact, so with the applied flat input in the time update there is nothing to
    # "explain" as disturbance even while saturated; the commanded input would imply d = vt_cmd - vt
    m = np.array([mass_matrix(q) + np.diag(reflected_inertia()) for q in outs[:, O_QHAT:O_QHAT + 2]])
    excess = outs[:, O_TAU_RAW:O_TAU_RAW + 2] - outs[:, O_TAU:O_TAU + 2]
    vt_gap = np.linalg.solve(m, excess[..., None])[..., 0]
    assert np.max(np.abs(vt_gap)) > 1000.0
    assert np.max(np.abs(outs[:, O_DHAT:O_DHAT + 2])) < (1.0 if measured else 0.02 * np.max(np.abs(vt_gap)))
    np.testing.assert_allclose(qtrue[-1], q_ref, atol=2 * RES)


def test_one_saturated_step_in_detail():
    config = PRESETS["tuned"]
    K, S = pack_controller(config), new_controller_state(config, (0.0, 0.0))
    out = np.zeros(O_SIZE)
    before = S.copy()
    ref = np.array([2.0, 0.0, 0.0, -2.0, 0.0, 0.0])  # kp * 2 rad on ~0.4 kg m^2: > 31 N m
    control_step(K, S, np.zeros(2), np.zeros(2), ref, True, out)
    assert out[O_SAT] == 1.0 and abs(out[O_TAU]) == K[K_TAUMAX]
    vt_cmd = ref[[2, 5]] + K[K_KP:K_KP + 2] * ref[[0, 3]]
    va = np.array(forward_dynamics_k(pack_model(), 0.0, 0.0, 0.0, 0.0, out[O_TAU], out[O_TAU + 1]))
    np.testing.assert_allclose(out[O_VT:O_VT + 2], va, rtol=1e-12)
    assert np.all(np.abs(va) < np.abs(vt_cmd))
    np.testing.assert_array_equal(S[S_VT:S_VT + 2], out[O_VT:O_VT + 2])
    # x- = Ad x+ + Bd vartheta_applied, x+ = x- here (zero innovation)
    Ad, Bd = discretise(*extended_model()[:2], DT)
    np.testing.assert_allclose(S[:8], Ad @ before[:8] + Bd @ va, rtol=1e-12, atol=1e-15)
    assert S[S_STEPS] == 1.0
    np.testing.assert_allclose(out[O_IREF:O_IREF + 2] * [j.torque_per_amp for j in DEFAULT_PARAMS.joints],
                               out[O_TAU:O_TAU + 2])


def test_non_finite_measurement_commands_zero_torque():
    config = PRESETS["tuned"]
    K, S, out = pack_controller(config), new_controller_state(config, (0.0, 0.0)), np.zeros(O_SIZE)
    control_step(K, S, np.array([math.nan, 0.0]), np.full(2, math.nan), np.zeros(6), True, out)
    assert out[O_TAU] == 0.0 and out[O_SAT] == 1.0 and math.isnan(out[O_TAU_RAW])


def test_control_step_does_not_allocate():
    from numba.core.runtime import _nrt_python, rtsys

    t, ref = paper_reference(1.0)
    x0 = np.array([ref[0, 0], ref[0, 3], ref[0, 1], ref[0, 4]])
    run(PRESETS["tuned"], ref[:10], x0)  # compiled and warm
    _nrt_python.memsys_enable_stats()
    try:
        counts = []
        for n in (10, 1000):
            a = rtsys.get_allocation_stats().alloc
            run(PRESETS["tuned"], ref[:n], x0)
            counts.append(rtsys.get_allocation_stats().alloc - a)
    finally:
        _nrt_python.memsys_disable_stats()
    assert counts[0] == counts[1]  # only the harness's own setup allocates, never per cycle


# ------------------------------------------------------------------ the paper's scenarios (ideal plant)


@pytest.fixture(scope="module")
def scenarios():
    t, ref = paper_reference(20.0)
    x0 = np.array([ref[0, 0], ref[0, 3], ref[0, 1], ref[0, 4]])
    xi = paper_disturbance(t)
    hall = dict(res=RES, measure_dq=False)
    result = {}
    for name, config, dist in [("S1", preset("paper-s3", kind="fbc"), None),
                               ("S2", preset("paper-s3", kind="fbc"), xi),
                               ("S3", PRESETS["paper-s3"], xi),
                               ("S3-literal", PRESETS["paper"], xi)]:
        # this harness's plant is frictionless, so the law must not compensate friction
        config = config.with_changes(friction_comp=False)
        qtrue, outs, _ = run(config, ref, x0, tau_dist=dist, **hall)
        result[name] = metrics(ref, qtrue)
    return result


def test_scenario_s3_meets_the_tracking_target_with_margin(scenarios):
    mae, sde = scenarios["S3"]
    assert np.all(mae <= 0.0025), mae  # target 0.005 rad at full fidelity: keep 2x for the real drive
    assert np.all(sde <= 0.0025), sde


def test_scenario_s1_and_the_value_of_disturbance_compensation(scenarios):
    assert np.all(scenarios["S1"][0] <= 0.001), scenarios["S1"]
    assert np.all(scenarios["S2"][0] / scenarios["S3"][0] >= 10.0), (scenarios["S2"], scenarios["S3"])


def test_literal_paper_covariances_are_reproducible_and_poor(scenarios):
    h = disturbance_response(PRESETS["paper"], 1.0)
    assert np.all(np.abs(np.abs(h) - 1.31) < 0.02)
    assert np.all(np.abs(np.degrees(np.angle(h)) + 67.5) < 1.0)
    tuned = disturbance_response(PRESETS["tuned"], 1.0)
    assert np.all(np.abs(tuned - 1.0) < 0.005)
    assert np.all(scenarios["S3-literal"][0] > 20 * scenarios["S3"][0])


# ------------------------------------------------------------------ configuration


def test_presets_hold_the_documented_values():
    paper, exp, tuned, s3 = (PRESETS[k] for k in ("paper", "paper-experiment", "tuned", "paper-s3"))
    assert (paper.kp, paper.kd, exp.kp, exp.kd) == ((10.0, 10.0), (50.0, 50.0), (18.0, 18.0), (75.0, 75.0))
    assert paper.p0 == paper.q == (10.0,) * 8 and paper.r == (10.0, 10.0) and exp.q == paper.q
    assert tuned == ControllerConfig() and tuned.kind == "fbc_dfk"
    assert max(tuned.q) in (tuned.q[5], tuned.q[7])  # process noise on d-dot
    assert (s3.kp, s3.kd, s3.p0, s3.q, s3.r) == (paper.kp, paper.kd, tuned.p0, tuned.q, tuned.r)
    assert preset("paper", covariances="tuned") == s3
    assert preset("paper", kind="fbc").kind == "fbc"
    with pytest.raises(ControllerConfigError, match="nope"):
        preset("nope")
    assert pack_controller(tuned).shape == (K_SIZE,)
    assert new_controller_state(tuned, (0, 0)).shape == (S_SIZE,)


@pytest.mark.parametrize("field,value,fragment", [
    ("kp", (10.0, math.nan), "kp[joint 2] = nan"),
    ("kp", (math.inf, 10.0), "kp[joint 1] = inf"),
    ("kp", (0.0, 10.0), "kp[joint 1] = 0.0: must be > 0"),
    ("kp", (10.0, 2e4), "kp[joint 2] = 20000.0: must be <= 10000"),
    ("kd", (-1.0, 10.0), "kd[joint 1] = -1.0"),
    ("kd", (10.0, 5e3), "kd[joint 2] = 5000.0: must be <= 1000"),
    ("q", (1.0,) * 5 + (-1.0,) + (1.0,) * 2, "q[dd1] = -1.0"),
    ("p0", (1.0,) * 6 + (2e12, 1.0), "p0[d2] = 2000000000000.0: must be <= 1e+12"),
    ("r", (1e-7, math.nan), "r[joint 2] = nan"),
    ("r", (1e-7,), "must have 2 entries"),
    ("kp", ("a", 1.0), "kp = ('a', 1.0)"),
    ("kind", "pid", "kind = 'pid'"),
    ("include_rotor", 1, "include_rotor = 1"),
    ("rest_smoothing", -1.0, "rest_smoothing = -1.0: must be 0 (off)"),
    ("rest_smoothing", math.inf, "rest_smoothing = inf"),
])
def test_invalid_changes_are_rejected_and_change_nothing(field, value, fragment):
    current = PRESETS["tuned"]
    snapshot = (current.kind, current.kp, current.kd, current.p0, current.q, current.r)
    with pytest.raises(ControllerConfigError) as info:
        current = current.with_changes(**{field: value})
    assert fragment in str(info.value) and field in str(info.value)
    assert (current.kind, current.kp, current.kd, current.p0, current.q, current.r) == snapshot
    assert current is PRESETS["tuned"]


def test_valid_changes_are_normalised_and_unknown_fields_rejected():
    c = PRESETS["tuned"].with_changes(kp=[50, 60.0], kd=np.array([10.0, 12.0]))
    assert c.kp == (50.0, 60.0) and c.kd == (10.0, 12.0) and isinstance(c.kd[0], float)
    with pytest.raises(ControllerConfigError, match="no field 'gain'"):
        c.with_changes(gain=1.0)


def test_state_starts_from_the_given_estimate():
    c = PRESETS["tuned"]
    S = new_controller_state(c, (0.1, -0.2), (0.5, 0.0))
    np.testing.assert_array_equal(S[:8], [0.1, 0.5, -0.2, 0.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.diag(dfk.covariance_matrix(S)), c.p0)
    with pytest.raises(ValueError):
        new_controller_state(c, (math.nan, 0.0))
    out = np.zeros(O_SIZE)
    control_step(pack_controller(c), S, np.array([0.1, -0.2]), np.full(2, math.nan), np.zeros(6), True,
                 out)
    assert out[O_QHAT] == pytest.approx(0.1) and out[O_DQHAT] == pytest.approx(0.5)


def test_torque_off_outputs_zero_and_the_filter_predicts_the_free_fall():
    """Drives off: zero torque, and the time update uses the flat input of zero torque, so the
    predicted velocity follows the arm falling under gravity instead of the law's intent."""
    config = preset("tuned")
    q0 = np.array([0.3, 1.0])
    K, S, out = pack_controller(config), new_controller_state(config, q0), np.zeros(O_SIZE)
    control_step(K, S, q0.copy(), np.full(2, math.nan), np.array([1.0, 0, 0, 1.0, 0, 0]), False, out)
    np.testing.assert_array_equal(out[O_TAU:O_TAU + 2], 0.0)
    assert out[O_TAU_RAW] != 0.0 and out[O_SAT] == 0.0
    falling = forward_dynamics(q0, [0.0, 0.0], [0.0, 0.0], include_rotor=True)
    np.testing.assert_allclose(out[O_VT:O_VT + 2], falling, rtol=1e-9)


def test_friction_compensation_can_be_switched_off():
    t, ref = paper_reference(1.0)
    x0 = np.array([ref[500, 0], ref[500, 3], ref[500, 1], ref[500, 4]])
    taus = []
    for comp in (True, False):
        config = preset("paper-s3", kind="fbc").with_changes(friction_comp=comp)
        K, S, out = pack_controller(config), new_controller_state(config, x0[:2], x0[2:]), np.zeros(O_SIZE)
        control_step(K, S, x0[:2].copy(), x0[2:].copy(), ref[500], True, out)
        taus.append(out[O_TAU:O_TAU + 2].copy())
    v = ref[500, [1, 4]]
    expected = [j.viscous_friction * v[i] + j.coulomb_friction * v[i] / math.hypot(v[i], FRICTION_EPS)
                for i, j in enumerate(DEFAULT_PARAMS.joints)]
    np.testing.assert_allclose(taus[0] - taus[1], expected, rtol=1e-9)


def test_gains_are_checked_against_the_real_sampling_period():
    """kd rt_dt <= 1 and sqrt(kp) rt_dt <= 0.1 (KD_MAX and KP_MAX at 1 kHz): the shipped presets pass
    up to the 10 ms the parameters allow; larger gains at a slow period are refused, in the daemon's
    configuration and in a command."""
    from rtd.config import ConfigError, parse_config

    for config in PRESETS.values():
        config.check_period(10e-3)  # every preset
    ControllerConfig(kp=(1e4, 1e4), kd=(1e3, 1e3)).check_period(1e-3)  # the limits themselves at 1 kHz
    with pytest.raises(ControllerConfigError, match=r"kd\[joint 2\] = 101.0: kd x rt_dt must be <= 1"):
        ControllerConfig(kd=(20.0, 101.0)).check_period(10e-3)
    with pytest.raises(ControllerConfigError, match=r"kp\[joint 1\] = 101.0: sqrt\(kp\) x rt_dt"):
        ControllerConfig(kp=(101.0, 100.0)).check_period(10e-3)
    with pytest.raises(ConfigError, match=r"\[controller\] .*kd\[joint 1\] = 200.0"):
        parse_config({"timing": {"rt_dt": 0.01}, "controller": {"kd": [200.0, 20.0]}})
    with pytest.raises(ConfigError, match=r"rt_dt = 0.0001: the daemon needs at least 0.00025 s"):
        parse_config({"timing": {"rt_dt": 1e-4}})
