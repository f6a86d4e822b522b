"""The safety envelope, driven by random planner outputs and vehicle states (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from service.daemon.envelope import EnvelopeLimits, SafetyEnvelope, Setpoint

LIMITS = EnvelopeLimits()
ENV = SafetyEnvelope(LIMITS)
HOME = np.array([0.0, 0.0, 0.0])

finite = st.floats(-50.0, 50.0, allow_nan=False)
anything = st.one_of(finite, st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, math.inf, -math.inf, 1e300]))
vec3 = st.tuples(finite, finite, finite).map(np.array)
wild_vec3 = st.tuples(anything, anything, anything).map(np.array)
# States mostly near the working volume, so the inside case is well exercised.
position = st.tuples(st.floats(-35, 35), st.floats(-35, 35), st.floats(-12, 1)).map(np.array)
subject = st.one_of(st.none(), st.tuples(st.floats(-25, 25), st.floats(-25, 25), st.floats(-1.0, 0.0)).map(np.array))


def _speed_ok(sp: Setpoint) -> bool:
    v = sp.velocity_ned_m_s
    return (
        np.all(np.isfinite(v))
        and math.isfinite(sp.yaw_rad)
        and math.hypot(v[0], v[1]) <= LIMITS.max_horizontal_speed_m_s + 1e-9
        and -LIMITS.max_climb_speed_m_s - 1e-9 <= v[2] <= LIMITS.max_descent_speed_m_s + 1e-9
    )


@settings(max_examples=600, deadline=None, derandomize=True, database=None)
@given(p=position, s=subject, u=wild_vec3, yaw=anything)
def test_speed_limits_always_hold(p, s, u, yaw):
    sp = ENV.apply(p, HOME, s, u, yaw, current_yaw_rad=0.3)
    assert _speed_ok(sp)
    assert -math.pi <= sp.yaw_rad <= math.pi


@settings(max_examples=600, deadline=None, derandomize=True, database=None)
@given(p=position, s=subject, u=vec3, yaw=finite)
def test_from_inside_the_next_position_stays_inside(p, s, u, yaw):
    if not ENV.contains(p, HOME, s):
        return
    sp = ENV.apply(p, HOME, s, u, yaw)
    future = p + sp.velocity_ned_m_s * LIMITS.horizon_s
    assert ENV.contains(future, HOME, s, tolerance_m=1e-6), ENV.violations(future, HOME, s, 1e-6)


@settings(max_examples=400, deadline=None, derandomize=True, database=None)
@given(p=position, s=subject, u=vec3)
def test_from_outside_it_heads_back_inwards(p, s, u):
    bad = ENV.violations(p, HOME, s)
    if not bad:
        return
    sp = ENV.apply(p, HOME, s, u, 0.0)
    assert "outside" in sp.limited_by
    # Moving along the command shrinks the sum of the violations (to first order).
    step = 1e-3
    before = _total_violation(p, s)
    after = _total_violation(p + sp.velocity_ned_m_s * step, s)
    assert after <= before + 1e-9


def _total_violation(p, s):
    return -sum(min(d, 0.0) for _, d, _ in ENV._constraints(p, HOME, s))


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(p=position, s=subject, u=vec3)
def test_braking_distance_on_every_boundary(p, s, u):
    if not ENV.contains(p, HOME, s):
        return
    sp = ENV.apply(p, HOME, s, u, 0.0)
    for _, dist, n in ENV._constraints(p, HOME, s):
        assert sp.velocity_ned_m_s @ n <= math.sqrt(2 * LIMITS.braking_decel_m_s2 * dist) + 1e-9


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_requests_hover_and_keep_yaw(bad):
    p = np.array([7.0, 0.0, -2.0])
    sp = ENV.apply(p, HOME, np.zeros(3), [bad, 0.0, 0.0], 0.1, current_yaw_rad=0.7)
    assert np.all(sp.velocity_ned_m_s == 0) and sp.yaw_rad == pytest.approx(0.7)
    sp = ENV.apply(p, HOME, np.zeros(3), [1.0, 0.0, 0.0], bad, current_yaw_rad=0.7)
    assert np.all(sp.velocity_ned_m_s == 0) and sp.yaw_rad == pytest.approx(0.7)
    sp = ENV.apply([bad, 0.0, -2.0], HOME, None, [1.0, 0.0, 0.0], 0.0, current_yaw_rad=0.7)
    assert np.all(sp.velocity_ned_m_s == 0)


def test_request_inside_passes_unchanged():
    p = np.array([7.0, 0.0, -2.0])
    sp = ENV.apply(p, HOME, np.zeros(3), [0.0, 1.0, 0.0], 3.0)
    np.testing.assert_allclose(sp.velocity_ned_m_s, [0.0, 1.0, 0.0])
    assert sp.limited_by == () and sp.yaw_rad == pytest.approx(3.0)


def test_near_the_floor_descent_is_braked_and_too_fast_is_clipped():
    p = np.array([7.0, 0.0, -0.35])  # 0.35 m up, 0.1 m above the band's floor
    sp = ENV.apply(p, HOME, np.zeros(3), [10.0, 0.0, 5.0], 0.0)
    assert sp.velocity_ned_m_s[2] <= 0.1 / LIMITS.horizon_s + 1e-12
    assert math.hypot(*sp.velocity_ned_m_s[:2]) <= LIMITS.max_horizontal_speed_m_s + 1e-12
    assert "min_altitude" in sp.limited_by and "speed" in sp.limited_by


def test_too_close_to_the_subject_backs_away():
    subject_m = np.array([0.0, 0.0, -1.0])
    p = np.array([2.0, 0.0, -1.0])
    sp = ENV.apply(p, HOME, subject_m, [-3.0, 0.0, 0.0], 0.0)
    assert sp.velocity_ned_m_s[0] > 0 and "min_subject_distance" in sp.limited_by


def test_limits_are_validated():
    with pytest.raises(ValueError, match="min_altitude_m"):
        EnvelopeLimits(min_altitude_m=5.0, max_altitude_m=3.0)
    with pytest.raises(ValueError, match="horizon_s"):
        EnvelopeLimits(horizon_s=0.0)
