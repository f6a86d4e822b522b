import numpy as np
import pytest

from core.camera import (
    CameraPose,
    Intrinsics,
    backproject,
    camera_looking_at,
    camera_pose_from_drone,
    in_front,
    in_image,
    look_at,
    project,
    rotation_world_from_camera,
    visible,
    world_to_camera,
)


def test_default_intrinsics_are_the_papers_simulator():
    k = Intrinsics()
    assert (k.width_px, k.height_px, k.focal_px, k.cx_px, k.cy_px) == (1024, 576, 512.0, 512.0, 288.0)
    np.testing.assert_allclose(k.matrix, [[512, 0, 512], [0, 512, 288], [0, 0, 1]])


def test_rotation_is_orthonormal_and_axes_follow_conventions():
    rng = np.random.default_rng(0)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    pitch = rng.uniform(-1.2, 0.4, 50)
    r = rotation_world_from_camera(yaw, pitch)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    level_north = rotation_world_from_camera(0.0, 0.0)
    np.testing.assert_allclose(level_north[:, 2], [1, 0, 0], atol=1e-12)  # optical axis north
    np.testing.assert_allclose(level_north[:, 0], [0, 1, 0], atol=1e-12)  # image right = east
    np.testing.assert_allclose(level_north[:, 1], [0, 0, 1], atol=1e-12)  # image down = down
    east = rotation_world_from_camera(np.pi / 2, 0.0)
    np.testing.assert_allclose(east[:, 2], [0, 1, 0], atol=1e-12)
    looking_down = rotation_world_from_camera(0.0, -np.pi / 2)
    np.testing.assert_allclose(looking_down[:, 2], [0, 0, 1], atol=1e-12)


def test_look_at_centres_the_target():
    rng = np.random.default_rng(1)
    positions = rng.normal(size=(9, 3)) * 5 + [7, 0, -2]
    targets = rng.normal(size=(9, 3))
    cams = camera_looking_at(positions, targets)
    px = project(targets[:, None, :], cams, Intrinsics())[:, 0]
    np.testing.assert_allclose(px, np.broadcast_to([512.0, 288.0], px.shape), atol=1e-9)
    yaw, pitch = look_at(np.array([0.0, 0, -10]), np.array([10.0, 0, 0]))
    assert yaw == pytest.approx(0.0) and pitch == pytest.approx(-np.pi / 4)


def test_projection_backprojection_round_trip_over_candidates_and_frames():
    rng = np.random.default_rng(2)
    cams = camera_looking_at(rng.normal(size=(4, 6, 3)) * 3 + [7, 0, -2], np.zeros(3))
    pts = rng.normal(size=(4, 6, 15, 3)) * 0.4
    px = project(pts, cams, Intrinsics())
    assert px.shape == (4, 6, 15, 2)
    depth = world_to_camera(pts, cams)[..., 2]
    np.testing.assert_allclose(backproject(px, depth, cams, Intrinsics()), pts, atol=1e-9)


def test_one_pose_projects_into_many_candidate_cameras():
    cams = camera_looking_at(np.array([[7.0, 0, -1], [0, 7, -1], [-7, 0, -1]]), np.zeros(3))
    pose = np.random.default_rng(3).normal(size=(15, 3)) * 0.3
    assert project(pose, cams, Intrinsics()).shape == (3, 15, 2)


def test_in_front_and_in_image_masks():
    cam = camera_looking_at(np.array([0.0, 0, 0]), np.array([1.0, 0, 0]))
    pts = np.array([[5.0, 0, 0], [-5.0, 0, 0], [5.0, 100.0, 0]])
    assert in_front(pts, cam).tolist() == [True, False, True]
    px = project(pts, cam, Intrinsics())
    assert np.all(np.isfinite(px))
    assert in_image(px, Intrinsics()).tolist()[0] is True
    assert visible(pts, cam, Intrinsics()).tolist() == [True, False, False]


def test_camera_offset_turns_with_yaw():
    cam = camera_pose_from_drone([1.0, 2.0, -3.0], np.pi / 2, -0.2, offset_body_m=(0.1, 0.0, 0.05))
    np.testing.assert_allclose(cam.position_m, [1.0, 2.1, -2.95], atol=1e-12)


def test_bad_camera_inputs_name_the_field():
    with pytest.raises(ValueError, match="position_m"):
        CameraPose(np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        CameraPose(np.array([np.nan, 0, 0]), np.eye(3))
    with pytest.raises(ValueError, match="focal_px"):
        Intrinsics(focal_px=-1.0)


def test_indexing_cuts_whole_read_only_poses_and_refuses_a_cut_through_the_vector():
    cams = camera_looking_at(np.array([[7.0, 0.0, -1.0], [0.0, 7.0, -1.0], [-7.0, 0.0, -1.0]]), np.zeros((3, 3)))
    one = cams[1]
    assert one.batch_shape == () and np.array_equal(one.position_m, cams.position_m[1])
    assert np.array_equal(one.rotation, cams.rotation[1])
    picked = cams[np.array([True, False, True])]
    assert picked.batch_shape == (2,) and not picked.position_m.flags.writeable and not picked.rotation.flags.writeable
    with pytest.raises(IndexError, match="whole poses"):
        cams[:2][..., 0]
