"""Procedural motions: constant bone lengths, placement, timing, plausibility, seeds, errors."""

from __future__ import annotations

import numpy as np
import pytest

from core.skeleton import AVERAGE_BONE_LENGTHS_M, HEAD, L_ANKLE, PELVIS, R_ANKLE, bone_lengths
from sim_bridge.motion import DEFAULT_DURATION_S, PROCEDURAL_MOTIONS, MotionError, load_motion
from sim_bridge.motion.kinematics import facing_yaw_rad
from sim_bridge.motion.procedural import ANKLE_HEIGHT_M


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def test_names():
    assert set(PROCEDURAL_MOTIONS) == {"walk", "run_circle", "dance", "stand"}


@pytest.mark.parametrize("name", PROCEDURAL_MOTIONS)
@pytest.mark.parametrize("rate_hz", [5.0, 30.0])
def test_bone_lengths_exactly_constant(name, rate_hz):
    clip = load_motion(name, rate_hz=rate_hz, num_frames=300, seed=3, heading_rad=1.0, position_m=(5.0, -2.0))
    lengths = bone_lengths(clip.joints_m)
    np.testing.assert_allclose(lengths, np.broadcast_to(AVERAGE_BONE_LENGTHS_M, lengths.shape), rtol=1e-9, atol=0)


@pytest.mark.parametrize("name", PROCEDURAL_MOTIONS)
@pytest.mark.parametrize("heading_rad", [0.0, 2.0, -2.5])
def test_placement(name, heading_rad):
    clip = load_motion(name, position_m=(4.0, -7.0), heading_rad=heading_rad, num_frames=40)
    np.testing.assert_allclose(clip.pelvis_m[0, :2], [4.0, -7.0], atol=1e-12)
    assert abs(_wrap(facing_yaw_rad(clip.joints_m[0]) - heading_rad)) < 0.25
    joints = clip.joints_m
    assert np.all(joints[..., 2] < 0), "every joint above the ground"
    lowest_ankle_d = np.max(joints[:, [R_ANKLE, L_ANKLE], 2], axis=1)
    assert np.all(lowest_ankle_d <= -ANKLE_HEIGHT_M + 1e-12)
    assert np.median(lowest_ankle_d) == pytest.approx(-ANKLE_HEIGHT_M, abs=0.02), "feet on the ground"
    assert np.all(joints[:, HEAD, 2] < joints[:, PELVIS, 2]), "upright"


def test_adult_heights():
    clip = load_motion("stand", num_frames=50)
    assert 0.90 <= -clip.pelvis_m[:, 2].mean() <= 1.0
    assert 1.6 <= -clip.joints_m[:, HEAD, 2].mean() <= 1.8


@pytest.mark.parametrize("name", PROCEDURAL_MOTIONS)
def test_times_follow_rate_and_start(name):
    clip = load_motion(name, rate_hz=7.5, start_time_s=12.0, num_frames=30)
    np.testing.assert_allclose(clip.times_s, 12.0 + np.arange(30) / 7.5, rtol=0, atol=1e-12)
    default = load_motion(name)
    assert default.num_frames == int(DEFAULT_DURATION_S * 5.0) + 1
    assert default.rate_hz == pytest.approx(5.0)


def test_rate_does_not_change_the_motion():
    """The same instants at two rates give the same poses (the motion is a function of time)."""
    slow = load_motion("walk", rate_hz=5.0, num_frames=11, seed=4)
    fast = load_motion("walk", rate_hz=20.0, num_frames=41, seed=4)
    np.testing.assert_allclose(fast.joints_m[::4], slow.joints_m, atol=1e-12)


def test_walk_moves_forward_along_heading():
    heading = 0.7
    clip = load_motion("walk", heading_rad=heading, num_frames=51)
    travel = clip.pelvis_m[-1, :2] - clip.pelvis_m[0, :2]
    forward = np.array([np.cos(heading), np.sin(heading)])
    speed = travel @ forward / clip.duration_s
    assert 1.1 <= speed <= 1.5
    assert abs(travel @ np.array([-forward[1], forward[0]])) < 0.1
    # legs alternate: ankles swap which is in front
    ahead = (clip.joints_m[:, R_ANKLE, :2] - clip.joints_m[:, L_ANKLE, :2]) @ forward
    assert ahead.max() > 0.3 and ahead.min() < -0.3


def test_run_circle_radius_speed_and_turn():
    radius = 4.0
    clip = load_motion(f"run_circle:radius_m={radius}", rate_hz=10.0, num_frames=200, heading_rad=0.0)
    start = clip.pelvis_m[0, :2]
    centre = start + radius * np.array([0.0, -1.0])  # turning left from north: the centre is west
    distance = np.linalg.norm(clip.pelvis_m[:, :2] - centre, axis=1)
    assert np.all(np.abs(distance - radius) < 0.15)
    speed = np.linalg.norm(np.diff(clip.pelvis_m[:, :2], axis=0), axis=1).mean() * clip.rate_hz
    assert 2.7 <= speed <= 3.4
    with pytest.raises(MotionError, match="radius_m"):
        load_motion("run_circle:radius_m=0.1")


def test_dance_twirls_in_place():
    clip = load_motion("dance", rate_hz=20.0, num_frames=161)
    yaw = np.unwrap([facing_yaw_rad(p) for p in clip.joints_m])
    assert np.ptp(yaw) > 2 * np.pi - 0.5, "at least one full twirl in 8 s"
    assert np.max(np.linalg.norm(clip.pelvis_m[:, :2] - clip.pelvis_m[0, :2], axis=1)) < 0.3
    assert np.ptp(clip.pelvis_m[:, 2]) > 0.05, "knee bends"
    assert np.max(-clip.joints_m[:, 4, 2]) > 1.8, "arms raised above the head"


def test_stand_barely_moves():
    clip = load_motion("stand", num_frames=100)
    spread = np.max(np.abs(clip.joints_m - clip.joints_m.mean(axis=0)))
    assert spread < 0.04


@pytest.mark.parametrize("name", PROCEDURAL_MOTIONS)
def test_seeds_reproducible_and_different(name):
    a = load_motion(name, num_frames=30, seed=11)
    b = load_motion(name, num_frames=30, seed=11)
    c = load_motion(name, num_frames=30, seed=12)
    np.testing.assert_array_equal(a.joints_m, b.joints_m)
    assert np.max(np.abs(a.joints_m - c.joints_m)) > 1e-3


@pytest.mark.parametrize(
    "spec, kwargs, match",
    [
        ("fly", {}, "fly"),
        ("walk:speed=1", {}, "unknown option"),
        ("walk:speed_m_s", {}, "key=number"),
        ("walk:speed_m_s=nan", {}, "finite"),
        ("walk", {"rate_hz": 0.0}, "rate_hz"),
        ("walk", {"num_frames": 0}, "num_frames"),
        ("walk", {"position_m": (1.0,)}, "position_m"),
        ("walk", {"heading_rad": float("inf")}, "heading_rad"),
        ("walk", {"start_time_s": float("nan")}, "start_time_s"),
    ],
)
def test_bad_specs_and_arguments(spec, kwargs, match):
    with pytest.raises(MotionError, match=match):
        load_motion(spec, **kwargs)


def test_motion_error_is_value_error():
    with pytest.raises(ValueError):
        load_motion("nope")
