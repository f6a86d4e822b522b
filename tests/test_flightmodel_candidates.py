"""Flight candidates: on the sphere, in the altitude band, facing the pelvis, flight model vs uniform."""

from __future__ import annotations

import numpy as np
import pytest

from flightmodel.candidates import CANDIDATE_NAMES, CandidateSettings, candidate_targets, flight_candidates
from flightmodel.params import FlightModelParams
from core.camera import camera_looking_at, rotation_world_from_camera

PELVIS = np.array([1.0, -2.0, -1.0])


def _drone_on_sphere(bearing_rad, altitude_m, radius_m=7.0):
    rise = -altitude_m - PELVIS[2]
    horizontal = np.sqrt(radius_m ** 2 - rise ** 2)
    return PELVIS + np.array([horizontal * np.cos(bearing_rad), horizontal * np.sin(bearing_rad), rise])


@pytest.mark.parametrize("bearing", [0.0, 1.0, -2.5])
def test_targets_on_sphere_and_directions_as_named(bearing):
    drone = _drone_on_sphere(bearing, 2.0)
    targets, directions, _ = candidate_targets(drone, PELVIS, CandidateSettings())
    np.testing.assert_allclose(np.linalg.norm(targets - PELVIS, axis=1), 7.0, atol=1e-9)
    np.testing.assert_allclose(targets[0], drone, atol=1e-9)  # on the sphere already: centre = stay
    radial = (drone - PELVIS) / 7.0
    assert np.all(np.abs(directions[1:] @ radial) < 0.2)  # roughly in the tangent plane
    name = dict(zip(CANDIDATE_NAMES, directions))
    assert name["up"][2] < -0.9 and name["down"][2] > 0.9
    # right = the drone's right as it faces the subject: (facing) x (right) points down in NED
    facing = -radial
    assert np.cross(facing, name["right"])[2] > 0.5
    # left and right mirror each other about the meridian plane (radial + vertical)
    np.testing.assert_allclose(name["left"] @ radial, name["right"] @ radial, atol=1e-9)
    meridian_normal = np.cross(radial, [0.0, 0.0, 1.0])
    np.testing.assert_allclose((name["left"] + name["right"]) @ meridian_normal, 0.0, atol=1e-9)


@pytest.mark.parametrize("altitude", [0.5, 2.0, 3.4])
def test_sideways_targets_keep_the_height_and_vertical_ones_the_bearing(altitude):
    drone = _drone_on_sphere(0.7, altitude)
    targets, _, _ = candidate_targets(drone, PELVIS, CandidateSettings())
    name = dict(zip(CANDIDATE_NAMES, targets))
    for side in ("left", "right"):  # constant elevation: an orbit of sideways steps does not sink
        np.testing.assert_allclose(name[side][2], drone[2], atol=1e-9)
        assert np.linalg.norm(name[side] - drone) > 1.5
    for vertical in ("up", "down"):  # along the meridian: the bearing around the subject is kept
        rel, cur = name[vertical] - PELVIS, drone - PELVIS
        np.testing.assert_allclose(np.arctan2(rel[1], rel[0]), np.arctan2(cur[1], cur[0]), atol=1e-9)
    assert name["up"][2] < drone[2] < name["down"][2]


def test_targets_correct_the_distance_to_the_sphere():
    drone = PELVIS + np.array([-7.8, 0.0, -1.0])  # drifted outside the 7 m sphere
    targets, directions, _ = candidate_targets(drone, PELVIS, CandidateSettings())
    np.testing.assert_allclose(np.linalg.norm(targets - PELVIS, axis=1), 7.0, atol=1e-9)
    assert directions[0] @ (PELVIS - drone) > 0  # the centre candidate heads back in


@pytest.mark.parametrize("mode", ["flight_model", "uniform"])
def test_candidates_near_sphere_inside_band_and_facing_pelvis(mode):
    drone = _drone_on_sphere(0.7, 2.0)
    velocity = 1.5 * np.array([-np.sin(0.7), np.cos(0.7), 0.0])  # tangential, as when orbiting
    cands = flight_candidates(drone, velocity, np.zeros(3), PELVIS, FlightModelParams(), mode=mode)
    assert cands.positions_m.shape == (9, 3, 3) and cands.yaw_rad.shape == (9, 3) and cands.valid.shape == (9,)
    assert cands.commanded_velocity_m_s.shape == (9, 3)
    speeds = np.linalg.norm(cands.commanded_velocity_m_s, axis=1)
    np.testing.assert_allclose(speeds[1:], 4.0)
    assert speeds[0] <= 1e-9  # on the sphere around a standing subject: the centre holds the viewpoint
    dist = np.linalg.norm(cands.positions_m - PELVIS, axis=-1)
    assert np.all(np.abs(dist - 7.0) < 0.35)
    alt = -cands.positions_m[..., 2]
    assert np.all(alt[cands.valid] >= 0.25) and np.all(alt[cands.valid] <= 3.5)
    assert not cands.flagged
    cams = camera_looking_at(cands.positions_m, np.broadcast_to(PELVIS, (9, 3, 3)))
    to_pelvis = PELVIS - cands.positions_m
    to_pelvis /= np.linalg.norm(to_pelvis, axis=-1, keepdims=True)
    axis = rotation_world_from_camera(cands.yaw_rad, cands.pitch_rad)[..., :, 2]
    np.testing.assert_allclose(axis, to_pelvis, atol=1e-9)
    assert cams.batch_shape == (9, 3)
    above = cands.positions_m[..., 2] < PELVIS[2]
    assert np.all((cands.pitch_rad < 0) == above)  # looking down where the drone is above the pelvis


def test_flight_model_and_uniform_differ_and_follow_momentum():
    drone = _drone_on_sphere(0.0, 2.0)
    velocity = np.array([0.0, 3.0, 0.0])  # flying east, tangentially
    fm = flight_candidates(drone, velocity, np.zeros(3), PELVIS, FlightModelParams(), mode="flight_model")
    uni = flight_candidates(drone, velocity, np.zeros(3), PELVIS, FlightModelParams(), mode="uniform")
    right = CANDIDATE_NAMES.index("right")  # the drone north of the subject faces south: its right is west
    assert fm.commanded_velocity_m_s[right, 1] < -3.0
    # the flight model keeps the eastward momentum when commanded west; uniform sampling does not
    assert fm.positions_m[right, 0, 1] > drone[1] > uni.positions_m[right, 0, 1]
    np.testing.assert_allclose(np.linalg.norm(np.diff(uni.positions_m[1:], axis=1), axis=-1), 0.8)


def test_altitude_band_drops_candidates_and_flags_when_none_survives():
    drone = _drone_on_sphere(0.3, 3.4)
    cands = flight_candidates(drone, np.zeros(3), np.zeros(3), PELVIS, FlightModelParams())
    up = CANDIDATE_NAMES.index("up")
    assert not cands.valid[up] and cands.violation_m[up] > 0 and cands.valid.any() and not cands.flagged
    # a geofence the drone is already outside of: nothing valid, the least violating one is kept and flagged
    far = CandidateSettings(geofence_radius_m=1.0, home_ne_m=(-20.0, 0.0))
    flagged = flight_candidates(drone, np.zeros(3), np.zeros(3), PELVIS, FlightModelParams(), far)
    assert flagged.flagged and flagged.valid.sum() == 1
    assert flagged.violation_m[flagged.valid][0] == flagged.violation_m.min()


def test_predicted_pelvis_is_faced_and_bad_input_rejected():
    drone = _drone_on_sphere(0.0, 2.0)
    future = PELVIS + np.array([[0.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 1.5, 0.0]])
    cands = flight_candidates(drone, np.zeros(3), np.zeros(3), PELVIS, FlightModelParams(), predicted_pelvis_m=future)
    yaw_to = np.arctan2(future[:, 1] - cands.positions_m[0, :, 1], future[:, 0] - cands.positions_m[0, :, 0])
    np.testing.assert_allclose(cands.yaw_rad[0], yaw_to)
    with pytest.raises(ValueError, match="predicted_pelvis_m"):
        flight_candidates(drone, np.zeros(3), np.zeros(3), PELVIS, FlightModelParams(), predicted_pelvis_m=future[:2])
    with pytest.raises(ValueError, match="mode"):
        flight_candidates(drone, np.zeros(3), np.zeros(3), PELVIS, FlightModelParams(), mode="random")
    with pytest.raises(ValueError, match="pelvis"):
        flight_candidates(PELVIS, np.zeros(3), np.zeros(3), PELVIS, FlightModelParams())


def test_candidates_move_relative_to_a_walking_subject():
    drone = _drone_on_sphere(0.0, 2.0)
    params = FlightModelParams()
    walking = np.array([0.0, 1.0, 0.0])  # east at 1 m/s
    bob = np.array([0.0, 0.0, -0.04])  # the forecast pelvis also rises 4 cm per step
    future = PELVIS + (walking * params.dt_s + bob) * np.arange(1, 4)[:, None]
    cands = flight_candidates(drone, np.zeros(3), np.zeros(3), PELVIS, params, predicted_pelvis_m=future)
    # the sphere moves with the pelvis' horizontal displacement over one control step, not with its bob
    np.testing.assert_allclose(np.linalg.norm(cands.target_m - (PELVIS + walking * params.dt_s), axis=1), 7.0, atol=1e-9)
    for side in ("left", "right"):
        assert cands.target_m[CANDIDATE_NAMES.index(side), 2] == pytest.approx(drone[2], abs=1e-9)
    centre = cands.commanded_velocity_m_s[0]
    np.testing.assert_allclose(centre, walking, atol=0.05)  # holding the viewpoint = following the subject
    moving = cands.commanded_velocity_m_s[1:]
    np.testing.assert_allclose(np.linalg.norm(moving, axis=1), params.top_speed_m_s)
    # relative to the subject, each moves straight at its target (seen from where the drone coasts to)
    coast = drone - walking * params.dt_s
    relative = moving - walking
    np.testing.assert_allclose(np.cross(relative, cands.target_m[1:] - coast), 0.0, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", relative, cands.target_m[1:] - coast) > 0)


def test_steering_leads_a_drone_that_already_orbits():
    drone = _drone_on_sphere(0.0, 2.0)
    radial = (drone - PELVIS) / np.linalg.norm(drone - PELVIS)
    tangent = np.cross([0.0, 0.0, 1.0], radial)
    tangent /= np.linalg.norm(tangent)
    params = FlightModelParams()
    still = flight_candidates(drone, np.zeros(3), np.zeros(3), PELVIS, params)
    orbiting = flight_candidates(drone, 4.0 * tangent, np.zeros(3), PELVIS, params)
    side = max(range(1, 3), key=lambda i: still.commanded_velocity_m_s[i] @ tangent)  # the candidate ahead
    # already moving along the orbit, the command turns further inwards to hold the radius
    assert orbiting.commanded_velocity_m_s[side] @ radial < still.commanded_velocity_m_s[side] @ radial < 0
