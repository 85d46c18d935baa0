"""The patient's hand model (model.interaction): signs, bounds, determinism, kernel vs reference,
and the property the model was rebuilt for: a voluntary intent never acts as a negative damper, so a
hold stays quiet (the replaced velocity relay pumped energy into it)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from model.interaction import (
    INTERACTION,
    INTERACTION_PRESETS,
    InteractionConfig,
    burst_schedule,
    cue_k,
    interaction_force_k,
    interaction_preset,
    pack_interaction,
)

PASSIVE = interaction_preset("simple-task", burst_force_min=0.0, burst_force_max=0.0)
REST = (PASSIVE.rest_x, PASSIVE.rest_y)


def force(config, t, x, y, vx=0.0, vy=0.0):
    return np.array(interaction_force_k(pack_interaction(config), t, x, y, vx, vy))


def reference_force(c, t, x, y, vx, vy):
    """The model written out in plain Python from the config and the drawn schedule."""
    tone = 1.0 + c.tone_depth * math.sin(2 * math.pi * t / c.tone_period)
    p, v = np.array([x, y]), np.array([vx, vy])
    f = -c.stiffness * tone * (p - [c.rest_x, c.rest_y]) - c.damping * tone * v
    tm = t % c.horizon
    for t0, d, amp, tx, ty in burst_schedule(c):
        if t0 <= tm < t0 + d:
            s = (tm - t0) / d
            to_target = np.array([tx, ty]) - p
            reach = math.sqrt(to_target @ to_target + c.capture_radius**2)
            f += amp * 16 * s**2 * (1 - s)**2 * to_target / reach
    if c.capability > 0:  # the cue: minimum jerk out, dwell, back, dwell
        period = 2 * (c.cue_move_time + c.cue_dwell)
        tau = max(t - c.cue_start, 0.0)
        n, phase = divmod(tau, period)
        back = phase >= c.cue_move_time + c.cue_dwell
        u = min((phase - back * (c.cue_move_time + c.cue_dwell)) / c.cue_move_time, 1.0)
        s, ds = 10 * u**3 - 15 * u**4 + 6 * u**5, 30 * u**2 * (1 - u)**2 / c.cue_move_time
        s, ds = (1 - s, -ds) if back else (s, ds)
        rest, span = np.array([c.rest_x, c.rest_y]), np.array([c.target_x - c.rest_x, c.target_y - c.rest_y])
        cap = c.capability * (c.fatigue_floor + (1 - c.fatigue_floor) * math.exp(-n / c.fatigue_repetitions))
        u_vol = cap * (c.cue_stiffness * (rest + s * span - p) + c.cue_damping * (ds * span - v)
                       + c.stiffness * tone * (p - rest) + c.damping * tone * v)
        f += u_vol * min(1.0, cap * c.voluntary_force_max / max(np.hypot(*u_vol), 1e-300))
    speed = np.hypot(*v)
    if speed > c.spasticity_speed:
        f -= c.spasticity_damping * (speed - c.spasticity_speed) * v / speed
    phase = INTERACTION.view(pack_interaction(c)).tremor_phase
    f += c.tremor_amplitude * math.sin(2 * math.pi * c.tremor_frequency * t + phase) * np.array(
        [math.cos(c.tremor_angle), math.sin(c.tremor_angle)])
    norm = np.hypot(*f)
    return f * min(1.0, c.force_limit / norm) if norm > 0 else f


@pytest.mark.parametrize("name", [n for n, c in INTERACTION_PRESETS.items() if c.capability == 0])
def test_at_the_rest_posture_only_an_intent_to_reach_out_pulls(name):
    """Still hand at the rest posture: no force, except while the patient intends the far target,
    then a pull straight toward it (an intent to go home is already fulfilled there)."""
    config = interaction_preset(name, tremor_amplitude=0.0)
    rest = np.array([config.rest_x, config.rest_y])
    out = np.array([config.target_x, config.target_y]) - rest
    reaching = [(t0, t0 + d) for t0, d, _, tx, ty in burst_schedule(config) if (tx, ty) != tuple(rest)]
    I = pack_interaction(config)  # noqa: E741
    for t in np.linspace(0.0, 300.0, 3001):
        f = np.array(interaction_force_k(I, t, *rest, 0.0, 0.0))
        if any(a <= t % config.horizon < b for a, b in reaching):
            assert f @ out >= 0.0 and abs(f[0] * out[1] - f[1] * out[0]) < 1e-12  # along rest -> target
        else:
            np.testing.assert_array_equal(f, 0.0)


def test_none_preset_exerts_nothing_anywhere():
    config = INTERACTION_PRESETS["none"]
    assert np.all(force(config, 3.3, 0.4, 0.5, 0.2, -0.1) == 0.0)


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.15, 0.15), st.floats(-0.15, 0.15), st.floats(0.0, 100.0))
def test_spring_pulls_back_towards_the_rest_posture(dx, dy, t):
    f = force(PASSIVE, t, REST[0] + dx, REST[1] + dy)
    np.testing.assert_allclose(f, -PASSIVE.stiffness * np.array([dx, dy]), atol=1e-12)
    assert f @ [dx, dy] <= 0.0


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))
def test_damper_opposes_velocity(vx, vy):
    f = force(PASSIVE, 1.0, *REST, vx, vy)
    np.testing.assert_allclose(f, -PASSIVE.damping * np.array([vx, vy]), atol=1e-12)


def test_tone_modulates_stiffness():
    c = interaction_preset("repetitive-task", burst_force_max=0.0, burst_force_min=0.0, tremor_amplitude=0.0)
    quarter = c.tone_period / 4
    fx = force(c, quarter, REST[0] + 0.1, REST[1])[0]
    assert fx == pytest.approx(-c.stiffness * (1 + c.tone_depth) * 0.1)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(list(INTERACTION_PRESETS)), st.floats(0.0, 500.0), st.floats(-0.6, 0.6),
       st.floats(0.0, 0.6), st.floats(-2.0, 2.0), st.floats(-2.0, 2.0))
def test_force_never_exceeds_the_limit(name, t, x, y, vx, vy):
    c = INTERACTION_PRESETS[name]
    assert np.hypot(*force(c, t, x, y, vx, vy)) <= c.force_limit * (1 + 1e-12)


def test_intents_within_configured_bounds_and_schedule():
    c = INTERACTION_PRESETS["repetitive-task"]
    bursts = burst_schedule(c)
    assert len(bursts) > 10
    start, duration, amp, tx, ty = bursts.T
    assert np.all((duration >= c.burst_duration_min) & (duration <= c.burst_duration_max))
    assert np.all((amp >= c.burst_force_min) & (amp <= c.burst_force_max))
    gaps = start[1:] - (start[:-1] + duration[:-1])
    assert np.all((gaps >= c.burst_gap_min) & (gaps <= c.burst_gap_max))
    assert start[-1] + duration[-1] <= c.horizon
    home = (tx == c.rest_x) & (ty == c.rest_y)
    far = (tx == c.target_x) & (ty == c.target_y)
    assert np.all(home | far) and home.any() and far.any()
    assert 0.4 < home.mean() < 0.8  # return_fraction 0.6


def test_an_intent_pulls_toward_its_target_whatever_the_hand_does():
    c = interaction_preset("simple-task", stiffness=0.0, damping=0.0)
    t0, d, amp, tx, ty = burst_schedule(c)[0]
    peak = t0 + d / 2
    at = np.array([0.25, 0.30])
    f = force(c, peak, *at)
    to_target = np.array([tx, ty]) - at
    np.testing.assert_allclose(f, amp * to_target / math.sqrt(to_target @ to_target + c.capture_radius**2))
    for v in ((0.0, 0.2), (0.0, -0.2), (0.003, 0.0), (-0.003, 0.0)):  # moving or not: the same pull
        np.testing.assert_allclose(force(c, peak, *at, *v), f, rtol=1e-12)
    np.testing.assert_allclose(force(c, peak, tx, ty), 0.0, atol=1e-12)  # intent fulfilled: no pull
    assert np.all(force(c, t0 - 1e-3, *at) == 0.0)  # between intents
    np.testing.assert_allclose(force(c, t0 + 1e-4, *at), 0.0, atol=1e-5)  # smooth onset, no step


def old_assist_force(a, vx, vy, eps=0.01):
    """The voluntary term this model replaced, a v / sqrt(|v|^2 + eps^2): a relay on the velocity."""
    speed = math.sqrt(vx * vx + vy * vy + eps * eps)
    return np.array([a * vx / speed, a * vy / speed])


@pytest.mark.parametrize("name", ["simple-task", "repetitive-task"])
def test_no_negative_damping_at_rest_while_an_intent_pulls(name):
    """d f / d v at a still handle, in the middle of every intent: the passive damping -b only. The
    replaced relay gave +a / eps there, up to +500 N s/m: a negative damper on the hall chatter."""
    c = INTERACTION_PRESETS[name]
    I = pack_interaction(c)  # noqa: E741
    h = 1e-4  # m/s, below the ~3 mm/s of hall chatter in a hold
    for t0, d, amp, _, _ in burst_schedule(c)[:20]:
        t = t0 + d / 2
        tone = 1 + c.tone_depth * math.sin(2 * math.pi * t / c.tone_period)
        for axis in ((h, 0.0), (0.0, h)):
            df = (np.array(interaction_force_k(I, t, 0.2, 0.3, *axis))
                  - np.array(interaction_force_k(I, t, 0.2, 0.3, -axis[0], -axis[1]))) / (2 * h)
            along = df @ np.array(axis) / h
            assert along == pytest.approx(-c.damping * tone, rel=1e-6, abs=1e-6)  # dissipative
            old = (old_assist_force(amp, *axis) - old_assist_force(amp, -axis[0], -axis[1])) / (2 * h)
            assert old @ np.array(axis) / h > 50.0 * c.damping  # the old term: strongly anti-dissipative


def test_the_intent_field_does_no_work_around_a_closed_path():
    """At each instant the pull is the gradient of a convex potential: a hand that jitters around a
    point gains no energy from it (the relay gained a |v| on every stroke)."""
    c = interaction_preset("simple-task", stiffness=0.0, damping=0.0, tremor_amplitude=0.0)
    t0, d, amp, _, _ = burst_schedule(c)[0]
    I = pack_interaction(c)  # noqa: E741
    theta = np.linspace(0.0, 2 * math.pi, 4001)
    for radius in (0.001, 0.01, 0.05):  # a hall count's chatter to a hand-sized loop
        path = np.column_stack([0.2 + radius * np.cos(theta), 0.3 + radius * np.sin(theta)])
        f = np.array([interaction_force_k(I, t0 + d / 2, x, y, 0.0, 0.0) for x, y in path])
        work = np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(path, axis=0))
        assert abs(work) < 1e-9 * amp
        dt = 1.0 / (theta.size - 1)  # once round per second: 6 mm/s at 1 mm, as hall chatter
        old = sum(old_assist_force(amp, *dp / dt) @ dp for dp in np.diff(path, axis=0))
        assert old > 0.5 * amp * 2 * math.pi * radius  # the relay: about +a per metre travelled


def test_deterministic_with_seed():
    a, b = pack_interaction(INTERACTION_PRESETS["repetitive-task"]), pack_interaction(
        INTERACTION_PRESETS["repetitive-task"])
    np.testing.assert_array_equal(a, b)
    other = pack_interaction(interaction_preset("repetitive-task", seed=7))
    assert not np.array_equal(a, other)


@pytest.mark.parametrize("name", [n for n in INTERACTION_PRESETS if n != "none"])
def test_kernel_matches_plain_python(name):
    c = INTERACTION_PRESETS[name]
    rng = np.random.default_rng(1)
    I = pack_interaction(c)  # noqa: E741
    for t in np.linspace(0.0, 250.0, 700):
        x, y = rng.uniform([-0.2, 0.1], [0.5, 0.5])
        vx, vy = rng.uniform(-0.3, 0.3, 2)
        np.testing.assert_allclose(interaction_force_k(I, t, x, y, vx, vy),
                                   reference_force(c, t, x, y, vx, vy), rtol=1e-12, atol=1e-12)


def test_config_rejects_nonsense():
    for bad in (dict(stiffness=-1.0), dict(damping=math.nan), dict(tone_depth=1.0),
                dict(burst_force_min=3.0, burst_force_max=1.0), dict(force_limit=0.0), dict(seed=-1),
                dict(return_fraction=1.5), dict(capture_radius=0.0),
                dict(burst_duration_min=0.01, burst_gap_min=0.0)):
        with pytest.raises(ValueError, match="interaction"):
            InteractionConfig(**bad)
    for bad in (dict(capability=1.5), dict(fatigue_floor=-0.1), dict(cue_move_time=0.0),
                dict(spasticity_damping=math.inf)):
        with pytest.raises(ValueError, match="interaction"):
            InteractionConfig(**bad)
    with pytest.raises(ValueError, match="valid: none, simple-task, repetitive-task, capable-patient"):
        interaction_preset("angry")
    with pytest.raises(ValueError, match="unknown interaction field 'stifness'"):
        interaction_preset("none", stifness=1.0)


def hold_with_the_patient(**overrides):
    """4 s of holding the simple task's start point (full fidelity: hall feedback, its chatter) with
    the simple-task hand model: log columns and the handle velocity (finite differences of the FK)."""
    from itbot.scenarios import task_start
    from itbot.sim import LOG_F, LOG_Q, LOG_QREF, LOG_T, LOG_TAU, LOG_XY, simulate
    from model.params import DEFAULT_PARAMS
    from rt_core import control, tasks

    q0 = task_start("simple", DEFAULT_PARAMS)
    ref = tasks.build_task("hold", {"duration": 4.0}, DEFAULT_PARAMS, q0).ref_array()
    dist = np.zeros((ref.shape[0], DEFAULT_PARAMS.timing.substeps, 2))
    inter = pack_interaction(interaction_preset("simple-task", **overrides))
    controller = control.preset("tuned", kind="fbc_dfk")
    log = simulate(ref, dist, controller, "full", DEFAULT_PARAMS, inter, q0=q0).log
    t, xy = log[:, LOG_T], log[:, LOG_XY:LOG_XY + 2]
    return {"t": t, "f": log[:, LOG_F:LOG_F + 2], "v": np.gradient(xy, t, axis=0),
            "tau": log[:, LOG_TAU:LOG_TAU + 2],
            "err_deg": np.degrees(log[:, LOG_QREF:LOG_QREF + 2] - log[:, LOG_Q:LOG_Q + 2])}


def test_a_hold_stays_quiet_while_the_patient_pulls():
    """The demo's last second, reproduced: 3 N intents (1 s each, 0.5 s apart) during a hold. The
    patient feeds no energy in, the handle keeps to the hall chatter, the error to about a count and
    the torque ripple to that of a hold without intents. With the replaced relay the same hold
    measured +73 mW, 50 mm/s, joint 2 error 1.1 deg peak to peak, torque 4.7 N m peak to peak
    (docs/TASKS.md)."""
    pulls = hold_with_the_patient(burst_force_min=3.0, burst_force_max=3.0, burst_duration_min=1.0,
                                  burst_duration_max=1.0, burst_gap_min=0.5, burst_gap_max=0.5,
                                  return_fraction=0.0)
    still = hold_with_the_patient(burst_force_min=0.0, burst_force_max=0.0)
    during = (pulls["t"] > 0.5) & (pulls["t"] < 1.5)  # the first intent
    assert np.hypot(*pulls["f"][during].T).max() > 2.5  # it really pulls
    power = np.sum(pulls["f"] * pulls["v"], axis=1)  # W, into the robot
    assert power[during].mean() < 1e-3
    speed_rms = np.sqrt(np.mean(np.sum(pulls["v"][during] ** 2, axis=1)))
    assert speed_rms < 0.010
    assert np.all(np.ptp(pulls["err_deg"][during], axis=0) < 0.15)  # 2 hall counts (0.075 deg each)
    settled = pulls["t"] > 0.1
    assert np.all(np.ptp(pulls["tau"][settled], axis=0) < np.ptp(still["tau"][settled], axis=0) + 1.0)
    tm = pulls["t"][during] - 0.5
    a = 3.0 * 16 * tm**2 * (1 - tm) ** 2  # the same pulse through the replaced formula, same motion
    v = pulls["v"][during]
    old = [old_assist_force(ak, *vk) @ vk for ak, vk in zip(a, v, strict=True)]
    assert np.mean(old) > 1e-3  # positive even on this quiet motion: it would pump energy in


CAPABLE = INTERACTION_PRESETS["capable-patient"]


def _cue(config, t):
    x, y, vx, vy, n = cue_k(pack_interaction(config), t)
    return np.array([x, y]), np.array([vx, vy]), n


def test_a_capable_patient_on_the_cue_carries_their_own_arm():
    """At capability 1 (not tired), a hand exactly on the cue exerts nothing: the voluntary force
    cancels the arm's own tone; off the cue it pulls back with the cue stiffness."""
    fresh = interaction_preset("capable-patient", fatigue_floor=1.0)
    for t in np.linspace(0.0, 20.0, 81):
        p, v, _ = _cue(fresh, t)
        np.testing.assert_allclose(force(fresh, t, *p, *v), 0.0, atol=1e-9)
        off = np.array([0.01, -0.005])
        np.testing.assert_allclose(force(fresh, t, *(p + off), *v), -fresh.cue_stiffness * off, rtol=1e-9)


def test_the_cue_is_the_repetitive_task_pace():
    """Out in cue_move_time, back in the next, repetition index +1 per out-and-back."""
    rest, target = np.array([CAPABLE.rest_x, CAPABLE.rest_y]), np.array([CAPABLE.target_x, CAPABLE.target_y])
    np.testing.assert_allclose(_cue(CAPABLE, 0.0)[0], rest)
    np.testing.assert_allclose(_cue(CAPABLE, 2.0)[0], target, atol=1e-12)
    np.testing.assert_allclose(_cue(CAPABLE, 4.0 - 1e-9)[0], rest, atol=1e-9)
    assert [_cue(CAPABLE, t)[2] for t in (1.0, 3.9, 4.1, 12.5)] == [0, 0, 1, 3]
    assert np.hypot(*_cue(CAPABLE, 1.0)[1]) == pytest.approx(1.875 * 0.2 / 2.0)  # min-jerk peak speed


def test_fatigue_lowers_the_voluntary_force_over_the_repetitions():
    weak = INTERACTION_PRESETS["weak-patient"]
    pulls = []
    for rep_index in range(8):
        t = 4.0 * rep_index  # each repetition's start: the cue at rest, at rest
        p, v, _ = _cue(weak, t)
        f = force(weak, t, *(p + [0.02, 0.0]), *v) - force(interaction_preset("weak-patient", capability=0.0),
                                                            t, *(p + [0.02, 0.0]), *v)
        pulls.append(-f[0])
    # the voluntary part: toward the cue, minus the share of the arm's own spring it carries
    expected = [weak.capability * (weak.cue_stiffness - weak.stiffness) * 0.02
                * (weak.fatigue_floor + (1 - weak.fatigue_floor) * math.exp(-n / weak.fatigue_repetitions))
                for n in range(8)]
    np.testing.assert_allclose(pulls, expected, rtol=1e-9)
    assert pulls[-1] < 0.65 * pulls[0]  # floor 0.5: 0.62 after 7 repetitions


def test_spasticity_resists_only_fast_movement():
    spastic = INTERACTION_PRESETS["spastic-patient"]
    rest = (spastic.rest_x, spastic.rest_y)
    slow = force(spastic, 0.0, *rest, 0.8 * spastic.spasticity_speed, 0.0)
    np.testing.assert_allclose(slow, [-spastic.damping * 0.8 * spastic.spasticity_speed, 0.0], atol=1e-12)
    for speed in (0.1, 0.2, 0.3):
        f = force(spastic, 0.0, *rest, 0.0, -speed)
        extra = spastic.spasticity_damping * (speed - spastic.spasticity_speed)
        np.testing.assert_allclose(f, [0.0, spastic.damping * speed + extra], atol=1e-12)  # against v


def test_the_patients_differ_as_a_therapist_would_see_it():
    """The repetitive task in passive tracking: the robot does nearly all the work against the
    spastic arm, a capable patient needs far less force from the robot than a weak one."""
    from hmi.session import session_metrics
    from itbot import scenarios
    from itbot.sim import LOG_F, simulate
    from model.params import DEFAULT_PARAMS

    sc = scenarios.SCENARIOS["repetitive-task"]
    ref = scenarios.reference(sc, 8.0, DEFAULT_PARAMS).ref_array()
    dist = np.zeros((ref.shape[0], DEFAULT_PARAMS.timing.substeps, 2))
    runs = {n: simulate(ref, dist, sc.controller(), "full", DEFAULT_PARAMS,
                        pack_interaction(INTERACTION_PRESETS[n]))
            for n in ("capable-patient", "weak-patient", "spastic-patient")}
    rms = {n: np.sqrt(np.mean(np.sum(r.col(LOG_F) ** 2, axis=1))) for n, r in runs.items()}
    assert rms["capable-patient"] < 0.3 * rms["weak-patient"]
    assert session_metrics(runs["spastic-patient"].session())["robot_share_pct"] > 85.0
