"""The world: subject placement and timing, the camera on the vehicle, rendering, pose extrapolation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.support.bridge import small_world
from core.camera import project, world_to_camera
from core.skeleton import PELVIS
from sim_bridge.bridge import MAX_EXTRAPOLATION_S, extrapolate
from sim_bridge.world import VehiclePose, World, WorldError, load_clip

cv2 = pytest.importorskip("cv2")  # imported at collection: its first import edits LD_LIBRARY_PATH


def test_subject_is_placed_from_home_and_still_first():
    world = small_world(still_s=2.0)
    start = world.subject_at(0.0)
    assert np.allclose(start[PELVIS, :2], [7.0, 0.0])
    assert np.all(start[:, 2] <= 1e-9)  # above the ground (NED down <= 0)
    assert np.allclose(world.subject_at(1.9), start)
    assert not np.allclose(world.subject_at(4.0), start)
    assert np.allclose(world.subject_at(world.end_time_s + 100.0), world.subject_at(world.end_time_s))
    assert np.allclose(world.subject_at(-5.0), start)


def test_aimed_gimbal_points_at_the_pelvis_and_yaw_is_the_vehicles():
    world = small_world(still_s=1.0)
    vehicle = VehiclePose(0.0, [0.0, -1.0, -4.0], yaw_rad=0.3)
    cap = world.capture(0, 0.5, vehicle)
    pelvis_cam = world_to_camera(cap.joints_m[PELVIS][None], cap.camera)[0]
    assert abs(pelvis_cam[1]) < 1e-9  # pelvis on the image's horizontal centre line
    axis = cap.camera.optical_axis
    assert math.atan2(axis[1], axis[0]) == pytest.approx(0.3)
    assert cap.gimbal_pitch_rad < 0 and cap.ground_truth.gimbal_pitch_rad == cap.gimbal_pitch_rad
    assert cap.ground_truth.vehicle_yaw_rad == 0.3
    fixed = small_world(still_s=1.0, gimbal="fixed").capture(0, 0.5, vehicle)
    assert fixed.gimbal_pitch_rad == -0.1
    # Straight above the subject the aimed pitch is clamped to straight down.
    above = world.capture(1, 0.5, VehiclePose(0.0, [7.0, 0.0, -10.0], 0.0))
    assert above.gimbal_pitch_rad == pytest.approx(-math.pi / 2)


def test_vehicle_gimbal_mode_takes_the_pitch_the_vehicle_reports():
    world = small_world(still_s=1.0, gimbal="vehicle")
    aimed = world.capture(0, 0.5, VehiclePose(0.0, [0.0, 0.0, -4.0], 0.0, gimbal_pitch_rad=-0.35))
    assert aimed.gimbal_pitch_rad == -0.35 and aimed.ground_truth.gimbal_pitch_rad == -0.35
    axis = aimed.camera.optical_axis
    assert math.atan2(axis[2], math.hypot(axis[0], axis[1])) == pytest.approx(0.35)  # NED down is positive: looking down
    silent = world.capture(1, 0.5, VehiclePose(0.0, [0.0, 0.0, -4.0], 0.0))
    assert silent.gimbal_pitch_rad == world.fixed_pitch_rad
    with pytest.raises(WorldError, match="gimbal_pitch_rad"):
        VehiclePose(0.0, [0.0, 0.0, 0.0], 0.0, gimbal_pitch_rad=math.inf)


def test_observation_is_noisy_truth_and_masks_what_is_not_seen():
    world = small_world(still_s=1.0)
    facing = world.capture(0, 0.0, VehiclePose(0.0, [0.0, 0.0, -2.0], 0.0))
    px = project(facing.joints_m, facing.camera, facing.observation.intrinsics)
    assert facing.observation.confidence.min() == 1.0
    assert np.abs(facing.observation.keypoints_px - px).max() < 20.0
    away = world.capture(1, 0.0, VehiclePose(0.0, [0.0, 0.0, -2.0], math.pi))  # subject behind the camera
    assert away.observation.confidence.max() == 0.0
    assert np.all(np.isfinite(away.observation.keypoints_px))


def test_world_rejects_bad_parameters():
    clip = load_clip("stand", rate_hz=5.0, still_s=0.0)
    with pytest.raises(WorldError, match="sim.gimbal"):
        World(clip, gimbal="wobble")
    with pytest.raises(WorldError, match="still_s"):
        World(clip, still_s=-1.0)
    with pytest.raises(WorldError, match="offset_body_m"):
        World(clip, camera_offset_body_m=(0.0, 0.0))
    with pytest.raises(WorldError, match="vehicle pose"):
        VehiclePose(0.0, [0.0, math.nan, 0.0], 0.0)


def test_extrapolation_is_bounded():
    pose = VehiclePose(10.0, [0.0, 0.0, -3.0], 0.0, velocity_m_s=[2.0, 0.0, 0.0])
    assert np.allclose(extrapolate(pose, 10.1).position_m, [0.2, 0.0, -3.0])
    assert np.allclose(extrapolate(pose, 20.0).position_m, [2.0 * MAX_EXTRAPOLATION_S, 0.0, -3.0])
    assert extrapolate(pose, 9.0) is pose


def test_render_shows_the_subject_where_it_projects():
    from sim_bridge.render import encode_jpeg, render_frame

    world = small_world(still_s=1.0)
    cap = world.capture(0, 0.0, VehiclePose(0.0, [0.0, 0.0, -2.0], 0.0))
    img = render_frame(cap.joints_m, cap.camera, world.intrinsics)
    assert img.shape == (576, 1024, 3) and img.dtype == np.uint8
    bare = render_frame(cap.joints_m + np.array([0.0, 500.0, 0.0]), cap.camera, world.intrinsics, grid=False)
    u, v = np.round(project(cap.joints_m, cap.camera, world.intrinsics)[PELVIS]).astype(int)
    assert np.abs(img[v, u].astype(int) - bare[v, u].astype(int)).sum() > 60  # a figure is drawn at the pelvis
    jpeg = encode_jpeg(img, 80)
    assert jpeg[:3] == b"\xff\xd8\xff"
    decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == img.shape
    # Behind the camera, or the camera inside the subject: still an image, no error.
    away = world.capture(1, 0.0, VehiclePose(0.0, [0.0, 0.0, -2.0], math.pi))
    assert render_frame(away.joints_m, away.camera, world.intrinsics).shape == img.shape
    inside = world.capture(2, 0.0, VehiclePose(0.0, [7.0, 0.0, -1.0], 0.0))
    assert render_frame(inside.joints_m, inside.camera, world.intrinsics).shape == img.shape
