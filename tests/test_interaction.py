"""The patient's hand model (rt_core.interaction): signs, bounds, determinism, kernel vs reference."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rt_core.interaction import (
    I_TREMOR_PHASE,
    INTERACTION_PRESETS,
    InteractionConfig,
    burst_schedule,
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
    a = sum(amp * 0.5 * (1 - math.cos(2 * math.pi * (tm - t0) / d))
            for t0, d, amp in burst_schedule(c) if t0 <= tm < t0 + d)
    f += a * v / math.sqrt(vx**2 + vy**2 + c.motion_eps**2)
    phase = pack_interaction(c)[I_TREMOR_PHASE]
    f += c.tremor_amplitude * math.sin(2 * math.pi * c.tremor_frequency * t + phase) * np.array(
        [math.cos(c.tremor_angle), math.sin(c.tremor_angle)])
    norm = np.hypot(*f)
    return f * min(1.0, c.force_limit / norm) if norm > 0 else f


@pytest.mark.parametrize("name", list(INTERACTION_PRESETS))
def test_no_force_at_rest_posture_without_motion(name):
    config = interaction_preset(name, tremor_amplitude=0.0)
    for t in np.linspace(0.0, 300.0, 3001):
        np.testing.assert_array_equal(force(config, t, config.rest_x, config.rest_y), 0.0)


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


def test_bursts_within_configured_bounds_and_schedule():
    c = INTERACTION_PRESETS["repetitive-task"]
    bursts = burst_schedule(c)
    assert len(bursts) > 10
    start, duration, amp = bursts.T
    assert np.all((duration >= c.burst_duration_min) & (duration <= c.burst_duration_max))
    assert np.all((np.abs(amp) >= c.burst_force_min) & (np.abs(amp) <= c.burst_force_max))
    gaps = start[1:] - (start[:-1] + duration[:-1])
    assert np.all((gaps >= c.burst_gap_min) & (gaps <= c.burst_gap_max))
    assert start[-1] + duration[-1] <= c.horizon
    assert (amp < 0).any() and (amp > 0).any()


def test_voluntary_force_acts_along_the_motion():
    c = interaction_preset("simple-task", stiffness=0.0, damping=0.0)
    t0, d, amp = burst_schedule(c)[0]
    f = force(c, t0 + d / 2, 0.3, 0.3, 0.0, 0.2)  # burst peak, moving +y fast
    assert f[0] == 0.0 and f[1] == pytest.approx(amp * 0.2 / math.hypot(0.2, c.motion_eps))
    assert np.all(force(c, t0 - 1e-3, 0.3, 0.3, 0.0, 0.2) == 0.0)  # between bursts


def test_deterministic_with_seed():
    a, b = pack_interaction(INTERACTION_PRESETS["repetitive-task"]), pack_interaction(
        INTERACTION_PRESETS["repetitive-task"])
    np.testing.assert_array_equal(a, b)
    other = pack_interaction(interaction_preset("repetitive-task", seed=7))
    assert not np.array_equal(a, other)


@pytest.mark.parametrize("name", ["simple-task", "repetitive-task"])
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
                dict(resist_fraction=1.5), dict(burst_duration_min=0.01, burst_gap_min=0.0)):
        with pytest.raises(ValueError, match="interaction"):
            InteractionConfig(**bad)
    with pytest.raises(ValueError, match="valid: none, simple-task, repetitive-task"):
        interaction_preset("angry")
    with pytest.raises(ValueError, match="unknown interaction field 'stifness'"):
        interaction_preset("none", stifness=1.0)
