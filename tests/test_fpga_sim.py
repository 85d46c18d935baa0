"""FPGA tier emulation: current loop, limits, electrics, halls and rigid-body physics (docs/FPGA.md)."""

import math
from dataclasses import replace

import numba
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from numba.core.runtime import _nrt_python, rtsys

import fpga_sim as fs
from model import arm as model
from model.params import DEFAULT_PARAMS

P0 = DEFAULT_PARAMS
# One substep per call, so that a test sees every 50 us sample.
PER_SUBSTEP = replace(P0, timing=replace(P0.timing, rt_dt=P0.timing.fpga_dt))
ZERO2 = np.zeros(2)


def joints(p, **changes):
    """`p` with the same field changes applied to both joints."""
    return replace(p, joint1=replace(p.joint1, **changes), joint2=replace(p.joint2, **changes))


def horizontal(p):
    return replace(p, robot=replace(p.robot, mounting="horizontal"))


def clamped_model(p):
    """Rotor inertia so large that nothing moves: back-EMF ~ 0, the electrics seen alone."""
    P = model.pack_model(p)
    P[model.ARM_MODEL.slice("jr")] = 1e12
    return P


class Rig:
    """The emulator plus its buffers for one parameter set."""

    def __init__(self, p, q0=(0.0, 0.0), dq0=(0.0, 0.0), P=None):
        self.p = p
        self.D = fs.pack_drive(p)
        self.P = model.pack_model(p) if P is None else P
        self.X = fs.new_state(p, q0, dq0)
        self.meas = fs.new_measurement()
        self.tau_dist = np.zeros((p.timing.substeps, 2))

    def step(self, i_ref=ZERO2, f_ext=ZERO2):
        fs.step_period(self.D, self.P, self.X, np.asarray(i_ref, float), self.tau_dist,
                       np.asarray(f_ext, float), self.meas)
        return self.meas

    def run(self, periods, i_ref=ZERO2, f_ext=ZERO2):
        """Measurements of `periods` periods, one row each."""
        return np.array([self.step(i_ref, f_ext).copy() for _ in range(periods)])

    @property
    def q(self):
        return self.X[fs.X_Q1:fs.X_Q2 + 1].copy()

    @property
    def dq(self):
        return self.X[fs.X_DQ1:fs.X_DQ2 + 1].copy()


def test_pack_drive_holds_the_documented_constants():
    D = fs.pack_drive()
    h, f = P0.timing.fpga_dt, P0.amplifier.current_loop_bandwidth
    for k, j in enumerate(P0.joints):
        assert D[fs.DRV_AD1 + k] == pytest.approx(math.exp(-j.resistance * h / j.inductance), rel=1e-15)
        assert D[fs.DRV_KE1 + k] == D[fs.DRV_KT1 + k] == j.kt
        assert D[fs.DRV_RES1 + k] == pytest.approx(2.0 * math.pi / 4800.0, rel=1e-15)
        # Exact discrete pole-zero cancellation: close to the continuous 2 pi f (L, R) at 20 kHz ...
        assert D[fs.DRV_KP1 + k] == pytest.approx(2 * math.pi * f * j.inductance, rel=0.1)
        assert D[fs.DRV_KI1 + k] == pytest.approx(2 * math.pi * f * j.resistance, rel=0.1)
        assert D[fs.DRV_I2T1 + k] == pytest.approx((j.current_limit_peak**2 - j.current_limit_cont**2) * 2.0)
    assert D[fs.DRV_NSUB] == 20 and D[fs.DRV_VBUS] == 24.0
    # ... and converging to it as the substep shrinks.
    fine = replace(P0, timing=replace(P0.timing, fpga_dt=1e-6))
    Df = fs.pack_drive(fine)
    assert Df[fs.DRV_KP1] == pytest.approx(2 * math.pi * f * P0.joint1.inductance, rel=5e-3)
    assert Df[fs.DRV_KI1 + 1] == pytest.approx(2 * math.pi * f * P0.joint2.resistance, rel=5e-3)


@pytest.mark.parametrize("bandwidth", [200.0, 500.0, 1000.0])
def test_current_step_response_is_first_order_at_the_configured_bandwidth(bandwidth):
    p = replace(PER_SUBSTEP, amplifier=replace(PER_SUBSTEP.amplifier, current_loop_bandwidth=bandwidth))
    rig = Rig(p, P=clamped_model(p))
    target = np.array([2.0, 0.5])
    rows = rig.run(200, target)
    t = rows[:, fs.M_T]
    tau = 1.0 / (2.0 * math.pi * bandwidth)
    for k in range(2):
        i = rows[:, fs.M_I1 + k] / target[k]
        np.testing.assert_allclose(i, 1.0 - np.exp(-t / tau), atol=1e-6)
        n = np.argmax(i >= 1.0 - math.exp(-1.0))
        t63 = t[n - 1] + (1.0 - math.exp(-1.0) - i[n - 1]) / (i[n] - i[n - 1]) * (t[n] - t[n - 1])
        assert t63 == pytest.approx(tau, rel=0.02)
        assert i.max() < 1.0 + 1e-6  # no overshoot
    assert not rows[:, fs.M_VSAT1:fs.M_VSAT2 + 1].any()


def test_electrics_follow_the_exact_rl_solution_and_drive_the_joint_with_kt_n_eta():
    """First substep from rest: i(h) and the torque impulse kt N eta * integral of i, analytically."""
    p = horizontal(joints(PER_SUBSTEP, viscous_friction=0.0, coulomb_friction=0.0, direction=-1))
    q0 = np.array([0.2, 0.9])
    rig = Rig(p, q0=q0)
    m = rig.step((-2.0, -0.5))
    h = p.timing.fpga_dt
    torque = np.zeros(2)
    for k, j in enumerate(p.joints):
        x = j.resistance * h / j.inductance
        i_inf = m[fs.M_V1 + k] / j.resistance
        assert m[fs.M_I1 + k] == pytest.approx(i_inf * -math.expm1(-x), rel=1e-12)
        mean = i_inf * (1.0 + math.expm1(-x) / x)
        torque[k] = j.direction * j.kt * j.gear_ratio * j.gear_efficiency * mean
    assert (torque > 0).all()  # direction -1: negative motor current, positive joint torque
    np.testing.assert_allclose(rig.dq, model.forward_dynamics(q0, [0.0, 0.0], torque, p) * h, rtol=1e-12)


def test_anti_windup_recovers_quickly_after_voltage_saturation():
    """At the amplifier's lowest supply, 20 V, the stalled joint-2 motor (4.8 ohm) reaches at most
    4.17 A, below its 4.97 A limit; 50 ms of demanding the limit must not wind the integrator up:
    after the setpoint drops to 0.5 A the current settles within 3 ms."""
    p = replace(PER_SUBSTEP, amplifier=replace(PER_SUBSTEP.amplifier, bus_voltage=20.0))
    rig = Rig(p, P=clamped_model(p))
    peak = p.joint2.current_limit_peak
    rows = rig.run(1000, (0.0, peak))
    assert 20.0 / p.joint2.resistance < peak and rows[-1, fs.M_VSAT2] == 1.0
    assert rows[-1, fs.M_I1 + 1] == pytest.approx(20.0 / p.joint2.resistance, rel=1e-3)
    rows = rig.run(60, (0.0, 0.5))  # 3 ms
    np.testing.assert_allclose(rows[-10:, fs.M_I1 + 1], 0.5, rtol=0.02)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-20.0, 20.0), st.floats(-10.0, 10.0)), min_size=1, max_size=6),
       st.floats(-7.0, 7.0), st.floats(-5.0, 5.0))
@example([(20.0, 10.0), (-20.0, -10.0)], 7.0, 5.0)
def test_applied_voltage_never_exceeds_the_bus(setpoints, dq1, dq2):
    rig = Rig(horizontal(PER_SUBSTEP), dq0=(dq1, dq2))
    vbus = PER_SUBSTEP.amplifier.bus_voltage
    for i_ref in setpoints:
        rows = rig.run(40, i_ref)
        v = np.abs(rows[:, fs.M_V1:fs.M_V2 + 1])
        assert v.max() <= vbus
        np.testing.assert_array_equal(rows[:, fs.M_VSAT1:fs.M_VSAT2 + 1] == 1.0, v == vbus)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-12.0, 12.0), st.floats(-12.0, 12.0)), min_size=1, max_size=5),
       st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.sampled_from([1, -1]))
@example([(12.0, -12.0)], 3.0, -3.0, -1)  # voltage saturated
def test_period_means_obey_the_electrical_balance_that_gives_the_back_emf_speed(setpoints, dq1, dq2,
                                                                                direction):
    """What the RT side's SPEED_MISMATCH check relies on: over a period of held substep voltages the
    R-L electrics integrate exactly to ke N DIR * (mean substep-start speed) = mean(v) - R mean(i)
    - L (i_end - i_start) / T. Semi-implicit Euler makes the substep-start speeds sum to
    (q_end - q_start) - h (dq_end - dq_start) over h; checked to rounding for any setpoint and speed."""
    p = joints(P0, direction=direction)
    rig = Rig(p, q0=(0.3, 1.0), dq0=(dq1, dq2))
    h, T = p.timing.fpga_dt, p.timing.rt_dt
    for i_ref in setpoints:
        for _ in range(3):
            q, dq, i = rig.q, rig.dq, rig.X[fs.X_I1:fs.X_I2 + 1].copy()
            m = rig.step(i_ref)
            mean_speed = ((rig.q - q) - h * (rig.dq - dq)) / T
            for k, j in enumerate(p.joints):
                emf = j.direction * j.gear_ratio * j.kt * mean_speed[k]
                balance = m[fs.M_VMEAN1 + k] - j.resistance * m[fs.M_IMEAN1 + k] - j.inductance * (
                    m[fs.M_I1 + k] - i[k]) / T
                assert balance == pytest.approx(emf, abs=1e-9)


def test_above_the_no_load_speed_the_full_bus_voltage_cannot_drive_current():
    """At 7 and 5 rad/s the back-EMF (25.8 V, 25.5 V) exceeds the bus: asking for more torque
    saturates the voltage at +24 V and the current still flows backwards (the motor brakes)."""
    rig = Rig(horizontal(PER_SUBSTEP), dq0=(7.0, 5.0))
    rows = rig.run(200, (20.0, 10.0))[10:]
    assert rows[:, fs.M_VSAT1:fs.M_VSAT2 + 1].mean() > 0.9
    assert (rows[:, fs.M_V1:fs.M_V2 + 1] > 23.9).all()
    assert (rows[:, fs.M_I1:fs.M_I2 + 1] < 0.0).all()


def test_current_clamped_at_peak_folds_back_after_peak_time_and_recovers():
    """From cold the peak lasts peak_time, then continuous while the demand persists (I^2 t)."""
    rig = Rig(P0, P=clamped_model(P0))
    j1, j2 = P0.joints
    peak = np.array([j1.current_limit_peak, j2.current_limit_peak])
    cont = np.array([j1.current_limit_cont, j2.current_limit_cont])
    demand = (20.0, -10.0)
    sign = np.sign(demand)
    rig.run(500, ZERO2)  # resting cold banks no extra budget
    rows = rig.run(1990, demand)  # 1.99 s at peak
    np.testing.assert_allclose(rows[-1, fs.M_I1:fs.M_I2 + 1], sign * peak, rtol=1e-6)
    assert rows[:, fs.M_ISAT1:fs.M_ISAT2 + 1].all() and not rows[:, fs.M_FOLD1:fs.M_FOLD2 + 1].any()
    rows = rig.run(30, demand)
    for k in range(2):
        fold_at = rows[np.argmax(rows[:, fs.M_FOLD1 + k]), fs.M_T] - 0.5
        assert fold_at == pytest.approx(P0.amplifier.peak_time, abs=1.01e-3)
    np.testing.assert_allclose(rows[-1, fs.M_I1:fs.M_I2 + 1], sign * cont, rtol=1e-6)
    rows = rig.run(1000, demand)  # stays folded while the demand persists
    assert rows[:, fs.M_FOLD1:fs.M_FOLD2 + 1].all()
    np.testing.assert_allclose(rows[:, fs.M_I1:fs.M_I2 + 1], np.tile(sign * cont, (1000, 1)), rtol=1e-6)
    # 0.1 s at rest cools by ICONT^2 * 0.1 s: that buys (ICONT^2 0.1) / (IPEAK^2 - ICONT^2) s of peak.
    rig.run(100, ZERO2)
    assert not rig.meas[fs.M_FOLD1:fs.M_FOLD2 + 1].any()
    rows = rig.run(100, demand)
    for k in range(2):
        burst = cont[k] ** 2 * 0.1 / (peak[k] ** 2 - cont[k] ** 2)
        fold_at = rows[np.argmax(rows[:, fs.M_FOLD1 + k]), fs.M_T] - rows[0, fs.M_T] + 1e-3
        assert fold_at == pytest.approx(burst, abs=1.01e-3)
        assert np.abs(rows[:, fs.M_I1 + k]).max() > 0.9 * peak[k]  # the peak came back
    np.testing.assert_allclose(rows[-1, fs.M_I1:fs.M_I2 + 1], sign * cont, rtol=1e-6)


angle = st.floats(-math.pi, math.pi, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(angle, angle, st.sampled_from([1, -1]), st.sampled_from([1, -1]))
def test_hall_counts_quantize_exactly(q1, q2, dir1, dir2):
    p = replace(P0, joint1=replace(P0.joint1, direction=dir1), joint2=replace(P0.joint2, direction=dir2))
    m = Rig(p, q0=(q1, q2)).step()
    res = 2.0 * math.pi / 4800.0
    for k, d in enumerate((dir1, dir2)):
        q = m[fs.M_Q1 + k]
        count = m[fs.M_COUNT1 + k]
        assert count == math.floor(d * q / p.joints[k].rad_per_count)
        assert count == int(count)
        reconstructed = d * (count + 0.5) * res
        assert abs(reconstructed - q) <= 0.5 * res + 1e-15


@settings(max_examples=100, deadline=None)
@given(st.integers(-2400, 2400), st.integers(-3, 3), st.sampled_from([0.0, 1e-12, 1e-9, 1e-6, 1e-3]),
       st.sampled_from([1.0, -1.0]), st.sampled_from([1, -1]))
def test_hall_counts_stay_exact_within_rounding_of_an_edge(n, ulps, speed, sign, direction):
    """The substeps decide whether the angle left its bin on a product by 1/RES, and only near an
    edge on the quotient DIR q / RES itself (fpga_sim.kernel.EDGE_NEAR): on an angle that starts
    within a few ulps of a count boundary and creeps across it, or dwells there, the count is
    floor(DIR q / RES) of the true angle after every substep, as the division gives it."""
    p = joints(horizontal(PER_SUBSTEP), direction=direction)
    res = p.joint1.rad_per_count
    q = n * res
    for _ in range(abs(ulps)):
        q = float(np.nextafter(q, math.copysign(math.inf, ulps)))
    rig = Rig(p, q0=(q, -q), dq0=(sign * speed, -sign * speed))
    for _ in range(40):
        m = rig.step()
        for k in range(2):
            assert m[fs.M_COUNT1 + k] == math.floor(direction * m[fs.M_Q1 + k] / res)


def test_hall_resolution_is_4800_counts_per_joint_turn():
    res = 2.0 * math.pi / 4800.0
    for q, expected in ((0.0, 0), (0.5 * res, 0), (-0.5 * res, -1), (2 * math.pi - 0.5 * res, 4799),
                        (1000.5 * res, 1000)):
        rig = Rig(horizontal(P0), q0=(q, -q))
        m = rig.step()
        assert (m[fs.M_COUNT1], m[fs.M_COUNT2]) == (expected, math.floor(-q / res))


def test_back_emf_limits_the_no_load_speed_at_the_bus_voltage():
    p = horizontal(joints(P0, viscous_friction=0.0, coulomb_friction=0.0))
    rig = Rig(p)
    rows = rig.run(1000, (3.0, 1.0))
    last = rows[-1]
    assert last[fs.M_VSAT1] == last[fs.M_VSAT2] == 1.0
    for k, j in enumerate(p.joints):
        omega = j.gear_ratio * last[fs.M_DQ1 + k]
        no_load = (p.amplifier.bus_voltage - j.resistance * last[fs.M_I1 + k]) / j.kt
        assert omega == pytest.approx(no_load, rel=0.02)
        # and it really is the bus that limits: within a few % of V_bus / ke, never far above
        assert omega < 1.03 * p.amplifier.bus_voltage / j.kt
        assert omega > 0.5 * p.amplifier.bus_voltage / j.kt


@pytest.mark.parametrize("direction", [1, -1])
def test_static_holding_current_is_gravity_over_kt_n_eta(direction):
    p = joints(P0, viscous_friction=0.0, coulomb_friction=0.0, direction=direction)
    q0 = np.array([0.6, -0.9])
    G = model.gravity(q0, p)
    hold = np.array([direction * G[k] / (j.kt * j.gear_ratio * j.gear_efficiency)
                     for k, j in enumerate(p.joints)])
    for scale, still in ((1.0, True), (1.02, False)):
        rig = Rig(p, q0=q0)
        # Start at the steady state of the current loop: i = setpoint, integrator = R i.
        rig.X[fs.X_I1:fs.X_I2 + 1] = hold
        rig.X[fs.X_S1:fs.X_S2 + 1] = [j.resistance * hold[k] for k, j in enumerate(p.joints)]
        rows = rig.run(500, scale * hold)
        drift = np.abs(rig.q - q0).max()
        if still:
            assert drift < 1e-9 and np.abs(rows[:, fs.M_DQ1:fs.M_DQ2 + 1]).max() < 1e-8
            np.testing.assert_allclose(rows[-1, fs.M_I1:fs.M_I2 + 1], hold, rtol=1e-9)
        else:
            assert drift > 10 * p.joint1.rad_per_count


def test_free_frictionless_motion_conserves_energy():
    """Semi-implicit Euler at 50 us: O(h) energy error, under 3e-3 J (of 7 J) over 5 s.

    "Zero current" with kt -> 0: the motors neither push nor brake (the PI holding i = 0 against the
    back-EMF would otherwise act as a physical electrical damper)."""
    p = joints(P0, viscous_friction=0.0, coulomb_friction=0.0, kt=1e-12)
    q0, dq0 = (0.3, 1.0), (2.0, -3.0)
    rig = Rig(p, q0=q0, dq0=dq0)
    e0 = model.energy(q0, dq0, p)
    errors = []
    for _ in range(500):
        rig.run(10)
        errors.append(model.energy(rig.q, rig.dq, p) - e0)
    assert np.abs(errors).max() < 3e-3
    assert np.abs(rig.dq).max() > 0.5  # it did move


def test_external_force_enters_as_jacobian_transpose():
    p = horizontal(joints(PER_SUBSTEP, viscous_friction=0.0, coulomb_friction=0.0))
    q0 = np.array([0.4, 1.1])
    f = np.array([15.0, -8.0])
    tau = model.jacobian(q0, p).T @ f
    # One substep from rest, motors idle: the same velocity as the torque J^T f, and M^-1 J^T f h.
    pushed = Rig(p, q0=q0)
    m = pushed.step(f_ext=f)
    np.testing.assert_array_equal(m[[fs.M_FX, fs.M_FY]], f)
    by_torque = Rig(p, q0=q0)
    by_torque.tau_dist[:] = tau
    by_torque.step()
    np.testing.assert_allclose(pushed.dq, by_torque.dq, rtol=1e-13)
    expected = model.forward_dynamics(q0, [0.0, 0.0], tau, p) * p.timing.fpga_dt
    np.testing.assert_allclose(pushed.dq, expected, rtol=1e-13)
    # Over a full period the handle yields to the push: the work f . dx is positive.
    rig = Rig(horizontal(P0), q0=q0)
    rig.step(f_ext=f)
    assert f @ (model.forward_kinematics(rig.q, p) - model.forward_kinematics(q0, p)) > 0.0


def test_coulomb_friction_holds_a_small_load_without_chatter_and_yields_to_a_large_one():
    p = horizontal(P0)
    fc = p.joint1.coulomb_friction
    speeds = {}
    for load in (0.5 * fc, 3.0 * fc):
        rig = Rig(p)
        rig.tau_dist[:, 0] = load
        speeds[load] = rig.run(1000)[:, fs.M_DQ1]
    creep = speeds[0.5 * fc]
    assert np.all(creep >= 0.0) and np.all(np.diff(creep[5:]) > -1e-12)  # no sign flips, no ringing
    assert creep.max() < fs.FRICTION_V_EPS  # regularised: held to a creep below v_eps
    assert speeds[3.0 * fc][-1] > 100 * fs.FRICTION_V_EPS


def test_step_periods_do_not_allocate():
    @numba.njit
    def run(D, P, X, i_ref, tau_dist, f_ext, meas, periods):
        for _ in range(periods):
            fs.step_period(D, P, X, i_ref, tau_dist, f_ext, meas)
            fs.ideal_step_period(P, X, i_ref, tau_dist, f_ext, meas)

    rig = Rig(P0, q0=(0.2, 0.5))
    args = (rig.D, rig.P, rig.X, np.array([1.0, -0.5]), rig.tau_dist, np.array([3.0, 1.0]), rig.meas)
    run(*args, 1)
    was_enabled = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()
    try:
        before = rtsys.get_allocation_stats().alloc
        run(*args, 1)
        one = rtsys.get_allocation_stats().alloc - before  # unboxing the arguments only
        before = rtsys.get_allocation_stats().alloc
        run(*args, 2000)
        many = rtsys.get_allocation_stats().alloc - before
    finally:
        if not was_enabled:
            _nrt_python.memsys_disable_stats()
    assert many == one


def _reference_rk4(p, q, dq, tau, tau_dist, f, h, fine):
    """Classical RK4 in NumPy on the public model API, `fine` steps per substep, torque held."""
    Jr = np.diag(model.reflected_inertia(p))

    def accel(x, torque):
        qq, vv = x[:2], x[2:]
        rhs = torque + model.jacobian(qq, p).T @ f - model.coriolis(qq, vv, p) - model.gravity(qq, p)
        return np.concatenate([vv, np.linalg.solve(model.mass_matrix(qq, p) + Jr, rhs)])

    x = np.concatenate([q, dq])
    dt = h / fine
    for row in tau_dist:
        torque = tau + row
        for _ in range(fine):
            k1 = accel(x, torque)
            k2 = accel(x + 0.5 * dt * k1, torque)
            k3 = accel(x + 0.5 * dt * k2, torque)
            k4 = accel(x + dt * k3, torque)
            x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_ideal_step_matches_an_independent_reference():
    p = P0
    q0, dq0 = np.array([0.3, -1.2]), np.array([1.5, -2.0])
    P = model.pack_model(p)
    X = fs.new_state(p, q0, dq0)
    meas = fs.new_measurement()
    tau = np.array([2.0, -0.7])
    f = np.array([5.0, 3.0])
    rng = np.random.default_rng(1)
    x = np.concatenate([q0, dq0])
    for _ in range(10):
        tau_dist = rng.normal(0.0, 1.0, (p.timing.substeps, 2))
        fs.ideal_step_period(P, X, tau, tau_dist, f, meas)
        x = _reference_rk4(p, x[:2], x[2:], tau, tau_dist, f, p.timing.fpga_dt, fine=4)
        np.testing.assert_allclose(meas[[fs.M_Q1, fs.M_Q2, fs.M_DQ1, fs.M_DQ2]], x, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(X[:4], meas[[fs.M_Q1, fs.M_Q2, fs.M_DQ1, fs.M_DQ2]])
    assert meas[fs.M_T] == pytest.approx(0.01)
    assert np.abs(x[:2] - q0).max() > 0.01  # a non-trivial motion


def test_sense_reports_the_present_state_without_advancing():
    rig = Rig(P0, q0=(0.5, -1.0), dq0=(0.2, 0.1))
    X0 = rig.X.copy()
    m = np.full(fs.M_SIZE, 7.0)
    fs.sense(rig.D, rig.X, m)
    np.testing.assert_array_equal(rig.X, X0)
    res = P0.joint1.rad_per_count
    assert (m[fs.M_COUNT1], m[fs.M_COUNT2]) == (math.floor(0.5 / res), math.floor(-1.0 / res))
    np.testing.assert_array_equal(m[[fs.M_Q1, fs.M_Q2, fs.M_DQ1, fs.M_DQ2]], [0.5, -1.0, 0.2, 0.1])
    edges = [fs.M_EDGE_Q1, fs.M_EDGE_Q2, fs.M_EDGE_AGE1, fs.M_EDGE_AGE2]
    assert np.all(np.isnan(m[edges]))  # no hall edge counted yet
    others = np.ones(fs.M_SIZE, bool)
    others[[fs.M_COUNT1, fs.M_COUNT2, fs.M_Q1, fs.M_Q2, fs.M_DQ1, fs.M_DQ2, *edges]] = False
    np.testing.assert_array_equal(m[others], 0.0)
    # After a period it repeats the step's sample, except what only a period has (voltages, mean
    # currents, flags, force).
    rig.step((1.0, 0.3), f_ext=(2.0, 1.0))
    fs.sense(rig.D, rig.X, m)
    state = np.ones(fs.M_SIZE, bool)
    state[[fs.M_V1, fs.M_V2, fs.M_VSAT1, fs.M_VSAT2, fs.M_ISAT1, fs.M_ISAT2, fs.M_FX, fs.M_FY, fs.M_VMEAN1,
           fs.M_VMEAN2, fs.M_IMEAN1, fs.M_IMEAN2]] = False
    np.testing.assert_array_equal(m[state], rig.meas[state])  # (NaN edge slots compare equal too)
    assert m[fs.M_T] == pytest.approx(1e-3)


def test_current_noise_is_seeded_and_reaches_the_loop():
    p = replace(P0, amplifier=replace(P0.amplifier, current_noise=0.05))
    runs = []
    for _ in range(2):
        fs.seed_noise(7)
        rig = Rig(p, P=clamped_model(p))
        runs.append(rig.run(200, (1.0, 0.5))[:, fs.M_I1])
    np.testing.assert_array_equal(runs[0], runs[1])
    assert 0.02 < np.std(runs[0][50:] - 1.0) < 0.1


def test_bad_shapes_and_states_are_rejected():
    rig = Rig(P0)
    with pytest.raises(ValueError, match="tau_dist"):
        fs.step_period(rig.D, rig.P, rig.X, ZERO2, np.zeros((19, 2)), ZERO2, rig.meas)
    with pytest.raises(ValueError, match="tau_dist"):
        fs.ideal_step_period(rig.P, rig.X, ZERO2, rig.tau_dist, ZERO2, np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        fs.new_state(P0, q0=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        fs.new_state(P0, dq0=(math.nan, 0.0))


def test_hall_edges_are_timestamped_where_the_angle_crosses_them_at_40_mhz():
    """Each period reports its last counted edge: the count boundary it crossed (the exact angle
    there) and its age on the FPGA clock, here checked against the trajectory itself, sampled at
    every substep by running the same motion one substep per period. The arm horizontal and its
    inertia's coupling term b (ARM_MODEL) zero: an inertia that does not depend on the configuration,
    so holding the configuration's terms over a period (docs/FPGA.md "Multirate rigid body") changes
    nothing and the two runs move alike."""
    uncoupled = horizontal(P0)
    fine = replace(uncoupled, timing=replace(P0.timing, rt_dt=P0.timing.fpga_dt))
    P = model.pack_model(uncoupled)
    P[model.P_B] = 0.0
    start = dict(q0=(0.0, 0.0), dq0=(0.9, -0.4))  # on a boundary: an edge in the first substep
    coarse, sub = Rig(uncoupled, P=P, **start), Rig(fine, P=P, **start)
    res, h, tick = P0.joint1.rad_per_count, P0.timing.fpga_dt, 1.0 / P0.timing.fpga_clock
    n = P0.timing.substeps
    seen = 0
    for k in range(40):
        m = coarse.step((0.3, 0.2))
        path = np.array([sub.q] + [sub.step((0.3, 0.2))[fs.M_Q1:fs.M_Q2 + 1].copy() for _ in range(n)])
        for j in range(2):
            age = m[fs.M_EDGE_AGE1 + j]
            counts = np.floor(path[:, j] / res)
            if counts[0] == counts[-1]:
                assert math.isnan(age) and math.isnan(m[fs.M_EDGE_Q1 + j])
                continue
            seen += 1
            last = np.flatnonzero(np.diff(counts))[-1]  # the substep of the period's last edge
            boundary = max(counts[last], counts[last + 1]) * res
            assert m[fs.M_EDGE_Q1 + j] == pytest.approx(boundary, abs=1e-12)
            stamp = (k + 1) * 1e-3 - age  # the edge's FPGA time: a whole number of clock ticks
            assert stamp == pytest.approx(round(stamp / tick) * tick, abs=1e-12)
            frac = (boundary - path[last, j]) / (path[last + 1, j] - path[last, j])
            t_cross = k * 1e-3 + (last + frac) * h
            assert 0.0 <= t_cross - stamp < tick + 1e-12
    assert seen > 30


def test_a_missing_count_offsets_the_counter_for_good_and_a_stuck_one_reads_frozen():
    rig = Rig(horizontal(P0), dq0=(0.5, 0.0))
    res = P0.joint1.rad_per_count
    rig.X[fs.X_MISS1] = 2  # the next two edges of joint 1 are lost
    for _ in range(30):
        m = rig.step()
    assert m[fs.M_COUNT1] == math.floor(rig.q[0] / res) - 2 and rig.X[fs.X_MISS1] == 0
    assert m[fs.M_COUNT2] == math.floor(rig.q[1] / res)
    rig.X[fs.X_HOLD1] = 1.0
    frozen = m[[fs.M_COUNT1, fs.M_EDGE_Q1, fs.M_EDGE_AGE1]].copy()
    for _ in range(20):
        m = rig.step()
        np.testing.assert_array_equal(m[[fs.M_COUNT1, fs.M_EDGE_Q1, fs.M_EDGE_AGE1]], frozen)
    rig.X[fs.X_HOLD1] = 0.0
    m = rig.step()
    assert m[fs.M_COUNT1] == math.floor(rig.q[0] / res) - 2  # live again: the jump to the real count


def test_a_late_setpoint_applies_the_previous_one_for_the_late_substeps():
    """RT jitter: with X_LATE = 10 of 20 substeps, half the period still runs the old current setpoint,
    so the period's mean current is the average of the two step responses."""
    def mean_current(late):
        rig = Rig(P0, P=clamped_model(P0))
        rig.step((0.5, 0.2))  # the previous setpoints
        rig.X[fs.X_LATE] = late
        return rig.step((2.0, 0.8))[fs.M_IMEAN1:fs.M_IMEAN1 + 2]

    on_time, late = mean_current(0), mean_current(10)
    assert np.all(late < on_time - 0.2 * np.array([1.5, 0.6]))
    assert mean_current(19)[0] < late[0]


def test_nominal_period_loop_is_the_general_loop_bit_for_bit():
    """A nominal period (brakes open, no current noise, no setpoint delay, setpoints within the continuous
    current) runs on a substep loop compiled without those cases, the I^2 t integral advanced after it:
    state and measurement must be exactly those of the general loop, over periods that move, cross hall
    edges, carry a disturbance and a handle force, and start with heat in the I^2 t integral."""
    from fpga_sim.drive import DRV_ICONT1
    from fpga_sim.kernel import _substeps_k

    D = fs.pack_drive(P0)
    P = model.pack_model(P0, include_rotor=True)
    X = fs.new_state(P0, q0=(0.3, 1.1), dq0=(1.5, -2.0))
    X[fs.X_I2T1:fs.X_I2T2 + 1] = (50.0, 1e-4)  # the second runs out within a period
    nsub = int(D[fs.DRV_NSUB])
    rng = np.random.default_rng(7)
    icont = min(D[DRV_ICONT1], D[DRV_ICONT1 + 1])
    edges = 0.0
    for k in range(300):
        i_ref = np.array([0.9 * icont * math.sin(0.02 * k), -0.6 * icont * math.cos(0.03 * k)])
        tau_dist = rng.normal(0.0, 0.5, (nsub, 2))
        f_ext = np.array([3.0, -2.0]) if k % 3 == 0 else np.zeros(2)
        X_general, meas, meas_general = X.copy(), fs.new_measurement(), fs.new_measurement()
        fs.step_period(D, P, X, i_ref, tau_dist, f_ext, meas)
        _substeps_k(D, P, X_general, i_ref, tau_dist, f_ext, meas_general, False)
        np.testing.assert_array_equal(X, X_general)
        np.testing.assert_array_equal(meas, meas_general)
        edges += X[fs.X_EDGE_NEW1] + X[fs.X_EDGE_NEW1 + 1]
    assert edges > 50 and 0.0 < X[fs.X_I2T1] < 50.0 and X[fs.X_I2T2] == 0.0
