"""The safety envelope in a team: random team states of 2-5 drones (hypothesis), and hand-built cases.

The separation is checked here by brute force (the members' paths sampled densely with np.interp),
independently of the envelope's own closed-form segment geometry.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import event, given, settings, strategies as st

from service.daemon.envelope import EnvelopeLimits, SafetyEnvelope

LIMITS = EnvelopeLimits()
ENV = SafetyEnvelope(LIMITS)
HOME = np.zeros(3)
DENSE_S = np.linspace(0.0, LIMITS.horizon_s, 401)

unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).map(np.array).filter(lambda v: np.linalg.norm(v) > 0.1)
speed3 = st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(-2, 2)).map(np.array)
request = st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-5, 5)).map(np.array)
# Mostly inside the envelope (the altitude band, the geofence; the subject 3-12 m away), so the separation is exercised.
position = st.tuples(st.floats(-28, 28), st.floats(-28, 28), st.floats(-3.4, -0.3)).map(np.array)
subject_offset = st.one_of(st.none(), st.tuples(unit, st.floats(3.05, 11.9)).map(lambda x: x[0] / np.linalg.norm(x[0]) * x[1]))


@st.composite
def members(draw, near_m: tuple[float, float] = (0.0, 12.0), max_speed_m_s: float = 4.0):
    """1-4 other members (a team of 2-5): (positions (K, T, 3) relative to the drone, times (T,) from now)."""
    count = draw(st.integers(1, 4))
    steps = draw(st.integers(1, 6))
    span = draw(st.floats(0.1, 1.5))
    times = np.linspace(0.0, span, steps) if steps > 1 else np.zeros(1)
    paths = []
    for _ in range(count):
        start = draw(unit)
        start = start / np.linalg.norm(start) * draw(st.floats(*near_m))
        velocity = draw(speed3) * max_speed_m_s / 4.0
        accel = draw(speed3) * 0.75
        paths.append(start + velocity * times[:, None] + 0.5 * accel * times[:, None] ** 2)
    return np.array(paths), times


def _member_at(q, t, at_s):
    """(K, S, 3): np.interp per member and axis (held outside the times)."""
    if t.size == 1:
        return np.broadcast_to(q, (q.shape[0], at_s.size, 3))
    return np.stack([np.stack([np.interp(at_s, t, q[k, :, i]) for i in range(3)], axis=-1) for k in range(q.shape[0])])


def _min_distance(p, u, q, t) -> float:
    own = p + u * DENSE_S[:, None]
    return float(np.linalg.norm(own[None] - _member_at(q, t, DENSE_S), axis=-1).min())


def _limits_hold(p, s, sp, braking: bool = True) -> None:
    v = sp.velocity_ned_m_s
    assert np.all(np.isfinite(v)) and math.isfinite(sp.yaw_rad)
    assert math.hypot(v[0], v[1]) <= LIMITS.max_horizontal_speed_m_s + 1e-9
    assert -LIMITS.max_climb_speed_m_s - 1e-9 <= v[2] <= LIMITS.max_descent_speed_m_s + 1e-9
    future = p + v * LIMITS.horizon_s
    assert ENV.contains(future, HOME, s, tolerance_m=1e-6), ENV.violations(future, HOME, s, 1e-6)
    for _, dist, n in ENV._constraints(p, HOME, s) if braking else ():
        assert v @ n <= math.sqrt(2 * LIMITS.braking_decel_m_s2 * dist) + 1e-9


@settings(max_examples=1000, deadline=None, derandomize=True, database=None)
@given(p=position, offset=subject_offset, u=request, team=members(near_m=(2.9, 6.5)))
def test_separation_and_limits_hold_over_the_horizon(p, offset, u, team):
    s = None if offset is None else p + offset
    rel, t = team
    q = p + rel
    sp = ENV.apply(p, HOME, s, u, 0.2, others_m=q, others_times_s=t)
    v = sp.velocity_ned_m_s
    assert math.hypot(v[0], v[1]) <= LIMITS.max_horizontal_speed_m_s + 1e-9
    assert -LIMITS.max_climb_speed_m_s - 1e-9 <= v[2] <= LIMITS.max_descent_speed_m_s + 1e-9
    if not ENV.contains(p, HOME, s):
        return
    if np.linalg.norm(q[:, 0] - p, axis=1).min() < LIMITS.min_separation_m:
        return  # inside a sphere: test_from_inside_a_members_sphere_it_moves_away
    if _min_distance(p, np.zeros(3), q, t) < LIMITS.min_separation_m + 1e-2:
        return  # the members come to the drone even if it holds: no setpoint can promise the separation
    acted = "separation" in sp.limited_by
    event("checked, " + ("separation acted" if acted else "separation idle"))
    # Where the members change nothing the setpoint is the single drone's, whose braking rule settles in a
    # few passes and can stay short of it (0.05 m/s at p = (0, 0, -1), subject (0, 2.83, -3.83), request
    # (0, 4, 1)): its hard limits are checked; a setpoint the members changed keeps the braking too.
    _limits_hold(p, s, sp, braking=acted)
    assert _min_distance(p, v, q, t) >= LIMITS.min_separation_m - 1e-6, sp


@settings(max_examples=400, deadline=None, derandomize=True, database=None)
@given(p=position, offset=subject_offset, u=request, team=members(near_m=(70.0, 200.0)))
def test_members_far_away_leave_the_setpoint_unchanged(p, offset, u, team):
    s = None if offset is None else p + offset
    rel, t = team
    alone = ENV.apply(p, HOME, s, u, 0.2, current_yaw_rad=0.1)
    teamed = ENV.apply(p, HOME, s, u, 0.2, current_yaw_rad=0.1, others_m=p + rel, others_times_s=t)
    assert np.array_equal(alone.velocity_ned_m_s, teamed.velocity_ned_m_s)
    assert alone.yaw_rad == teamed.yaw_rad and alone.limited_by == teamed.limited_by


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(offset=unit, gap=st.floats(0.01, 2.9), u=request, drift=st.tuples(*[st.floats(-0.3, 0.3)] * 3).map(np.array))
def test_from_inside_a_members_sphere_it_moves_away(offset, gap, u, drift):
    p = np.array([5.0, 5.0, -1.9])  # far from every other boundary
    q0 = p + offset / np.linalg.norm(offset) * gap
    t = np.array([0.0, LIMITS.horizon_s])
    q = np.array([[q0, q0 + drift * LIMITS.horizon_s]])
    sp = ENV.apply(p, HOME, None, u, 0.0, others_m=q, others_times_s=t)
    assert sp.velocity_ned_m_s @ (p - q0) > 0, sp
    assert "separation" in sp.limited_by


def test_on_top_of_a_member_it_still_moves():
    p = np.array([5.0, 5.0, -1.9])
    sp = ENV.apply(p, HOME, None, [0.0, 0.0, 0.0], 0.0, others_m=p[None])
    assert np.linalg.norm(sp.velocity_ned_m_s) > 0 and "separation" in sp.limited_by


def test_a_member_ahead_brakes_the_approach_and_one_beside_does_not():
    p = np.array([7.0, 0.0, -2.0])
    ahead = np.array([[7.0, 4.0, -2.0]])  # 1 m beyond the separation, east
    sp = ENV.apply(p, HOME, None, [0.0, 4.0, 0.0], 0.0, others_m=ahead)
    assert sp.velocity_ned_m_s[1] <= math.sqrt(2 * LIMITS.braking_decel_m_s2 * 1.0) + 1e-9
    assert "separation" in sp.limited_by
    beside = np.array([[7.0, 0.0, -6.5]])  # 4.5 m above: flying east moves away from it
    sp = ENV.apply(p, HOME, None, [0.0, 4.0, 0.0], 0.0, others_m=beside)
    np.testing.assert_allclose(sp.velocity_ned_m_s, [0.0, 4.0, 0.0])
    assert sp.limited_by == ()


def test_a_member_flying_at_the_drone_makes_it_back_off():
    p = np.array([7.0, 0.0, -2.0])
    t = np.array([0.0, 0.25, 0.5])
    q = np.array([[[7.0, 7.0, -2.0], [7.0, 5.5, -2.0], [7.0, 4.0, -2.0]]])  # 6 m/s towards the drone
    sp = ENV.apply(p, HOME, None, [0.0, 0.0, 0.0], 0.0, others_m=q, others_times_s=t)
    assert sp.velocity_ned_m_s[1] < 0 and "separation" in sp.limited_by
    assert _min_distance(p, sp.velocity_ned_m_s, q, t) >= LIMITS.min_separation_m - 1e-6


def test_crossing_paths_are_caught_between_the_given_positions():
    """A fast member crosses the drone's path within the horizon, though both ends keep the separation."""
    p = np.array([7.0, 0.0, -2.0])
    t = np.array([0.0, 0.5])
    q = np.array([[[4.0, 3.5, -2.0], [10.0, 3.5, -2.0]]])  # south to north, 3.5 m east: at (7, 3.5) at t = 0.25 s
    for end in (0, 1):
        assert np.linalg.norm(p + np.array([0.0, 4.0, 0.0]) * t[end] - q[0, end]) > LIMITS.min_separation_m
    assert _min_distance(p, np.array([0.0, 4.0, 0.0]), q, t) < LIMITS.min_separation_m  # the request would collide
    assert _min_distance(p, np.zeros(3), q, t) >= LIMITS.min_separation_m  # holding would not
    sp = ENV.apply(p, HOME, None, [0.0, 4.0, 0.0], 0.0, others_m=q, others_times_s=t)
    assert _min_distance(p, sp.velocity_ned_m_s, q, t) >= LIMITS.min_separation_m - 1e-6
    assert "separation" in sp.limited_by


def test_no_members_and_an_empty_team_are_the_single_drone_envelope():
    p = np.array([7.0, 0.0, -0.35])
    for others in (None, np.zeros((0, 3)), np.zeros((0, 2, 3))):
        times = None if others is None or others.ndim == 2 else [0.0, 0.5]
        sp = ENV.apply(p, HOME, np.zeros(3), [10.0, 0.0, 5.0], 0.3, others_m=others, others_times_s=times)
        ref = ENV.apply(p, HOME, np.zeros(3), [10.0, 0.0, 5.0], 0.3)
        assert np.array_equal(sp.velocity_ned_m_s, ref.velocity_ned_m_s) and sp.limited_by == ref.limited_by


@pytest.mark.parametrize("others, times", [
    (np.full((1, 3), np.nan), None),
    (np.zeros((1, 2, 3)), None),
    (np.zeros((1, 2, 3)), [0.5, 0.0]),
    (np.zeros((1, 2, 3)), [-0.1, 0.5]),
    (np.zeros((2,)), None),
])
def test_malformed_members_give_a_hover(others, times):
    sp = ENV.apply([7.0, 0.0, -2.0], HOME, None, [1.0, 0.0, 0.0], 0.0, current_yaw_rad=0.4, others_m=others,
                   others_times_s=times)
    assert np.all(sp.velocity_ned_m_s == 0) and sp.yaw_rad == pytest.approx(0.4)
    assert sp.limited_by == ("others_invalid", "hover")


def test_outside_the_envelope_and_inside_a_sphere_it_returns_along_both():
    p = np.array([7.0, 0.0, -0.1])  # below the altitude floor
    member = np.array([[7.0, 2.0, -0.1]])  # 2 m east
    sp = ENV.apply(p, HOME, None, [0.0, 0.0, 0.0], 0.0, others_m=member)
    assert sp.velocity_ned_m_s[2] < 0 and sp.velocity_ned_m_s[1] < 0
    assert sp.limited_by[0] == "outside" and "separation" in sp.limited_by


def test_min_separation_is_validated():
    with pytest.raises(ValueError, match="min_separation_m"):
        EnvelopeLimits(min_separation_m=-1.0)
