"""The safety envelope with obstacles: random states and requests around trees, walls and a no-fly zone (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings, strategies as st

from core.scene import Scene
from service.daemon.envelope import EnvelopeLimits, SafetyEnvelope

LIMITS = EnvelopeLimits(obstacle_margin_m=1.0)
SCENE = Scene(cylinders=[[6.0, 0.0, 0.3, 8.0], [4.0, 4.0, 0.5, 2.0]], boxes=[[-3.0, 6.0, 6.0, 1.0, 0.4, 6.0]],
              no_fly=[[[-6.0, -6.0], [-2.0, -6.0], [-4.0, -2.0]]])
ENV = SafetyEnvelope(LIMITS, SCENE)
OPEN = SafetyEnvelope(LIMITS)
HOME = np.zeros(3)

position = st.tuples(st.floats(-9, 9), st.floats(-9, 9), st.floats(-4, -0.5)).map(np.array)
request = st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(-3, 3)).map(np.array)
subject = st.one_of(st.none(), st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-1.0, 0.0)).map(np.array))


@settings(max_examples=400, deadline=None, derandomize=True, database=None)
@given(p=position, s=subject, u=request)
def test_from_inside_the_whole_path_keeps_the_margin(p, s, u):
    if not ENV.contains(p, HOME, s):
        return
    sp = ENV.apply(p, HOME, s, u, 0.0)
    t = np.linspace(0.0, LIMITS.horizon_s, 201)[:, None]
    path = p + t * sp.velocity_ned_m_s
    assert SCENE.signed_distance(path).min() >= LIMITS.obstacle_margin_m - 1e-6
    assert ENV.contains(path[-1], HOME, s, tolerance_m=1e-6)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(p=position, u=request)
def test_inside_a_margin_every_request_and_a_hover_lead_out(p, u):
    gap = float(SCENE.signed_distance(p))
    if not 0.0 < gap < LIMITS.obstacle_margin_m or not OPEN.contains(p, HOME):
        return
    for req in (u, np.zeros(3)):
        sp = ENV.apply(p, HOME, None, req, 0.0)
        assert "obstacle" in sp.limited_by and "outside" in sp.limited_by
        assert float(SCENE.signed_distance(p + 1e-3 * sp.velocity_ned_m_s)) > gap


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(p=position, s=subject, u=request)
def test_the_braking_distance_holds_towards_each_obstacle(p, s, u):
    if not ENV.contains(p, HOME, s):
        return
    sp = ENV.apply(p, HOME, s, u, 0.0)
    for name, dist, n in ENV._constraints(p, HOME, s):
        assert sp.velocity_ned_m_s @ n <= math.sqrt(2 * LIMITS.braking_decel_m_s2 * dist) + 1e-9, name


def test_far_from_every_obstacle_the_setpoint_is_the_open_fields():
    p, u = np.array([0.0, -8.0, -2.0]), np.array([1.0, -1.0, 0.0])
    assert np.array_equal(ENV.apply(p, HOME, None, u, 0.3).velocity_ned_m_s, OPEN.apply(p, HOME, None, u, 0.3).velocity_ned_m_s)
    assert SafetyEnvelope(LIMITS, Scene()).scene is None


def test_a_path_that_cuts_a_no_fly_corner_is_refused_though_braking_at_the_nearest_point_passes_it():
    """A U-shaped no-fly zone: its nearest point's normal does not bound the path past its other arm, the path check does."""
    zone = Scene(no_fly=[[[0, 0], [6, 0], [6, 6], [4, 6], [4, 2], [2, 2], [2, 6], [0, 6]]])
    limits = EnvelopeLimits(obstacle_margin_m=1.0, horizon_s=1.0, braking_decel_m_s2=20.0)

    class EndOnly(SafetyEnvelope):
        def _path_clear(self, p, u, moving=None):
            return True

    p, u = np.array([3.09, 6.48, -2.0]), np.array([-3.26, 0.63, 0.0])
    t = np.linspace(0.0, 1.0, 401)[:, None]
    braked_only = EndOnly(limits, zone).apply(p, HOME, None, u, 0.0).velocity_ned_m_s
    assert zone.signed_distance(p + t * braked_only).min() < 0.9  # the braking alone lets it into the margin
    sp = SafetyEnvelope(limits, zone).apply(p, HOME, None, u, 0.0)
    assert zone.signed_distance(p + t * sp.velocity_ned_m_s).min() >= 1.0 - 1e-6


def test_candidates_whose_path_passes_a_tree_between_steps_are_not_clear():
    from service.planning.obstacles import clear_candidates

    tree = Scene(cylinders=[[2.0, 0.0, 0.3, 8.0]])
    drone = np.array([0.0, 0.0, -2.0])
    paths = np.array([
        [[0.0, 2.0, -2.0], [0.0, 4.0, -2.0]],   # sideways, away from the tree
        [[4.0, 0.4, -2.0], [6.0, 0.4, -2.0]],   # every step clear by > 1 m, but the first segment passes the tree
        [[1.5, 0.0, -2.0], [1.5, 1.0, -2.0]],   # ends near it
    ])
    assert clear_candidates(paths, tree, 1.0, drone).tolist() == [True, False, False]
    assert clear_candidates(paths, Scene(), 1.0, drone).tolist() == [True, True, True]


def test_the_daemon_settings_carry_the_scene_and_check_the_margin():
    import config
    import pytest
    from service.daemon.settings import DaemonSettings

    settings = DaemonSettings.from_config(config.load(overrides={"scene.procedural": "park"}))
    assert settings.scene.num_obstacles > 10 and settings.safety.obstacle_margin_m == 1.0
    assert DaemonSettings.from_config(config.load()).scene.empty
    with pytest.raises(config.ConfigError, match="'safety.obstacle_margin_m' = 0.2 must exceed scene.body_radius_m"):
        DaemonSettings.from_config(config.load(overrides={"scene.procedural": "park", "safety.obstacle_margin_m": 0.2}))
    with pytest.raises(config.ConfigError, match=r"scene.boxes\[0\]: 'width_m' must be > 0"):
        DaemonSettings.from_config(config.load(overrides={"scene.boxes": [
            {"north_m": 1, "east_m": 1, "length_m": 2, "width_m": -1, "height_m": 3}]}))


STOPPING = (np.array([0.0, 1.0, 2.0, 3.0, 4.0]), np.array([0.0, 0.7, 1.8, 2.6, 3.5]))
"""Stopping distances of the order the built-in flight model gives (flightmodel.braking.stopping_distances)."""
TREE = Scene(cylinders=[[6.0, 0.0, 0.3, 8.0]])


def test_near_an_obstacle_the_path_goes_on_by_the_stopping_distance():
    p, u = np.array([1.0, 0.0, -2.0]), np.array([3.0, 0.0, 0.0])
    # The horizon alone ends 1.5 m on, 2.2 m short of the margin: the plain envelope lets it pass.
    assert np.allclose(SafetyEnvelope(LIMITS, TREE).apply(p, HOME, None, u, 0.0).velocity_ned_m_s, u)
    braking = SafetyEnvelope(LIMITS, TREE, stopping_m=STOPPING)
    sp = braking.apply(p, HOME, None, u, 0.0)
    speed = float(np.linalg.norm(sp.velocity_ned_m_s))
    assert speed < 3.0 and "obstacle" in sp.limited_by
    reach = LIMITS.horizon_s * speed + float(np.interp(speed, *STOPPING))
    assert 6.0 - 0.3 - 1.0 - reach >= LIMITS.obstacle_margin_m - 1e-9  # it stops before the margin
    # Away from the tree nothing changes, and the vehicle's own speed counts where it is the faster.
    assert np.allclose(braking.apply(p, HOME, None, -u, 0.0).velocity_ned_m_s, -u)
    slow = np.array([1.0, 0.0, 0.0])
    assert np.allclose(braking.apply(p, HOME, None, slow, 0.0).velocity_ned_m_s, slow)
    assert not np.allclose(braking.apply(p, HOME, None, slow, 0.0, velocity_m_s=[4.0, 0.0, 0.0]).velocity_ned_m_s, slow)


def test_a_vehicle_coasting_at_an_obstacle_is_braked_not_only_told_to_hover():
    p = np.array([3.0, 0.0, -2.0])  # 2.7 m from the trunk's surface, 1.7 m from its margin
    braking = SafetyEnvelope(LIMITS, TREE, stopping_m=STOPPING)
    sp = braking.apply(p, HOME, None, np.zeros(3), 0.0, velocity_m_s=[2.5, 0.0, 0.0])
    assert "braking" in sp.limited_by and sp.velocity_ned_m_s[0] == -LIMITS.return_speed_m_s
    assert braking.apply(p, HOME, None, np.zeros(3), 0.0, velocity_m_s=[0.5, 0.0, 0.0]).limited_by == ()
    aside = braking.apply(p, HOME, None, np.zeros(3), 0.0, velocity_m_s=[0.0, 2.5, 0.0])  # passing by, clear
    assert aside.limited_by == () and np.allclose(aside.velocity_ned_m_s, 0.0)
    assert SafetyEnvelope(LIMITS, TREE).apply(p, HOME, None, np.zeros(3), 0.0, velocity_m_s=[2.5, 0.0, 0.0]).limited_by == ()


def test_the_stopping_table_is_checked_and_the_flight_models_grows_with_speed():
    import pytest

    from flightmodel.braking import stopping_distances
    from flightmodel.params import FlightModelParams

    with pytest.raises(ValueError, match="stopping_m"):
        SafetyEnvelope(LIMITS, TREE, stopping_m=(np.array([1.0, 2.0]), np.array([0.5, 1.0])))
    with pytest.raises(ValueError, match="stopping_m"):
        SafetyEnvelope(LIMITS, TREE, stopping_m=(np.array([0.0, 1.0]), np.array([0.0, np.nan])))
    speeds = np.linspace(0.0, 4.0, 9)
    d = stopping_distances(FlightModelParams(), speeds)
    assert d[0] == 0.0 and np.all(np.diff(d[1:]) > 0)
    assert 1.2 < float(np.interp(2.16, speeds, d)) < 2.5  # PX4 SIH coasts 1.7 m from 2.2 m/s to 0.45 m/s


BRAKING = SafetyEnvelope(LIMITS, SCENE, stopping_m=STOPPING)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(p=position, s=subject, u=request, v=request)
def test_with_the_vehicles_velocity_the_whole_path_still_keeps_the_margin(p, s, u, v):
    if not BRAKING.contains(p, HOME, s):
        return
    sp = BRAKING.apply(p, HOME, s, u, 0.0, velocity_m_s=v)
    t = np.linspace(0.0, LIMITS.horizon_s, 201)[:, None]
    path = p + t * sp.velocity_ned_m_s
    assert SCENE.signed_distance(path).min() >= LIMITS.obstacle_margin_m - 1e-6
    assert BRAKING.contains(path[-1], HOME, s, tolerance_m=1e-6)
