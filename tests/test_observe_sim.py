"""Simulated observations: the noisy-ground-truth protocol, seeded and vectorised."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.fusion import orbit_scene
from core.camera import CameraPose, Intrinsics, camera_looking_at, project, world_to_camera
from core.observation import InputError
from sim_bridge.observe import ObservationNoise, orbit_cameras, simulate_observation, simulate_observations

NO_NOISE = ObservationNoise(std_2d_px=0.0, std_3d_m=0.0)


def test_noise_free_observations_are_the_projection_and_the_camera_frame_lift():
    joints, cams, obs = orbit_scene("walk", num_frames=4, noise=NO_NOISE)
    for i, o in enumerate(obs):
        np.testing.assert_allclose(o.keypoints_px, project(joints[i], cams[i], Intrinsics()), atol=1e-9)
        rel = joints[i] - joints[i, 14]
        np.testing.assert_allclose(o.lift_m, world_to_camera(rel, CameraPose(np.zeros(3), cams[i].rotation)), atol=1e-12)
        assert np.all(o.confidence == 1.0)
        assert o.timestamp_s == pytest.approx(0.2 * i)


def test_same_seed_same_observations_and_another_seed_differs():
    a = orbit_scene("walk", num_frames=3, seed=4)[2]
    b = orbit_scene("walk", num_frames=3, seed=4)[2]
    c = orbit_scene("walk", num_frames=3, seed=5)[2]
    assert all(np.array_equal(x.keypoints_px, y.keypoints_px) and np.array_equal(x.lift_m, y.lift_m) for x, y in zip(a, b))
    assert not np.array_equal(a[0].keypoints_px, c[0].keypoints_px)


def test_noise_statistics_follow_the_per_joint_settings():
    joints, cams, _ = orbit_scene("stand", num_frames=1)
    n = 4000
    std_2d = np.linspace(1.0, 5.0, 15)
    noise = ObservationNoise(mean_2d_px=2.0, std_2d_px=std_2d, mean_3d_m=-0.01, std_3d_m=0.05)
    obs = simulate_observations(np.broadcast_to(joints[0], (n, 15, 3)), CameraPose(np.broadcast_to(cams.position_m[0], (n, 3)),
                                np.broadcast_to(cams.rotation[0], (n, 3, 3))), Intrinsics(), noise, np.random.default_rng(0), np.arange(n) * 0.2)
    err_2d = np.stack([o.keypoints_px for o in obs]) - project(joints[0], cams[0], Intrinsics())
    np.testing.assert_allclose(err_2d.mean(axis=(0, 2)), 2.0, atol=0.25)
    np.testing.assert_allclose(err_2d.std(axis=(0, 2)), std_2d, rtol=0.05)
    clean = world_to_camera(joints[0] - joints[0, 14], CameraPose(np.zeros(3), cams.rotation[0]))
    err_3d = np.stack([o.lift_m for o in obs]) - clean
    assert np.all(err_3d[:, 14] == 0.0)  # the lift is pelvis-relative
    assert err_3d[:, :14].mean() == pytest.approx(-0.01, abs=0.002)
    assert err_3d[:, :14].std() == pytest.approx(0.05, rel=0.03)


def test_joints_behind_the_camera_or_outside_the_image_get_zero_confidence():
    joints, _, _ = orbit_scene("stand", num_frames=1)
    pose = joints[0]
    cam = camera_looking_at(pose[14] + np.array([1.0, 0.0, -1.0]), pose[14])  # 1.4 m away: the head leaves the image
    o = simulate_observation(pose, cam, Intrinsics(), NO_NOISE, np.random.default_rng(0), 0.0)
    px = project(pose, cam, Intrinsics())
    inside = (px[:, 0] >= 0) & (px[:, 0] <= 1024) & (px[:, 1] >= 0) & (px[:, 1] <= 576)
    assert not inside.all() and inside.any()
    np.testing.assert_array_equal(o.confidence, inside.astype(float))
    behind = camera_looking_at(pose[14] + np.array([3.0, 0.0, -1.0]), pose[14] + np.array([6.0, 0.0, -1.0]))
    o = simulate_observation(pose, behind, Intrinsics(), NO_NOISE, np.random.default_rng(0), 0.0)
    assert np.all(o.confidence == 0.0)
    assert np.all(np.isfinite(o.keypoints_px))


def test_single_frame_variant_equals_the_vectorised_one():
    joints, cams, _ = orbit_scene("walk", num_frames=1)
    one = simulate_observation(joints[0], cams[0], Intrinsics(), ObservationNoise(), np.random.default_rng(9), 0.0)
    many = simulate_observations(joints[:1], cams[:1], Intrinsics(), ObservationNoise(), np.random.default_rng(9), [0.0])[0]
    np.testing.assert_array_equal(one.keypoints_px, many.keypoints_px)
    np.testing.assert_array_equal(one.lift_m, many.lift_m)


def test_orbit_cameras_keep_radius_height_and_look_at_the_target():
    targets = np.array([[0.0, 0.0, -1.0], [1.0, 0.5, -1.0], [2.0, 1.0, -1.0]])
    cams = orbit_cameras(targets, [0.0, 0.5, 1.0], 7.0, 1.5, 0.7)
    rel = cams.position_m - targets
    np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), 7.0)
    np.testing.assert_allclose(rel[:, 2], -1.5)
    np.testing.assert_allclose(np.unwrap(np.arctan2(rel[:, 1], rel[:, 0])), [0.0, 0.35, 0.7])
    axis = -rel / np.linalg.norm(rel, axis=1, keepdims=True)
    np.testing.assert_allclose(cams.optical_axis, axis, atol=1e-12)


def test_bad_inputs_raise_input_error_naming_the_field():
    joints, cams, _ = orbit_scene("walk", num_frames=2)
    rng = np.random.default_rng(0)
    bad = joints.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(InputError, match="joints_m"):
        simulate_observations(bad, cams, Intrinsics(), ObservationNoise(), rng, [0.0, 0.2])
    with pytest.raises(InputError, match="joints_m"):
        simulate_observations(joints[:, :14], cams, Intrinsics(), ObservationNoise(), rng, [0.0, 0.2])
    with pytest.raises(InputError, match="cameras"):
        simulate_observations(joints, cams[:1], Intrinsics(), ObservationNoise(), rng, [0.0, 0.2])
    with pytest.raises(InputError, match="times_s"):
        simulate_observations(joints, cams, Intrinsics(), ObservationNoise(), rng, [0.0])
    with pytest.raises(InputError, match="std_2d_px"):
        ObservationNoise(std_2d_px=-1.0)
    with pytest.raises(InputError, match="mean_3d_m"):
        ObservationNoise(mean_3d_m=np.zeros(14))


def test_noise_from_config_uses_per_joint_overrides():
    import config

    section = config.load().section("observation")
    assert ObservationNoise.from_config(section).std_2d_px.tolist() == [3.0] * 15
    section["noise_3d_std_m_per_joint"] = [0.01 * (j + 1) for j in range(15)]
    assert ObservationNoise.from_config(section).std_3d_m[14] == pytest.approx(0.15)


def test_correlated_noise_keeps_its_spread_and_has_the_ar1_correlation():
    """AR(1) noise at 15 Hz with a 0.2 s correlation time: per-frame std as configured, lag-1
    correlation exp(-dt / tau); the stateful process continues the same sequence frame by frame."""
    from sim_bridge.observe import NoiseProcess

    n, dt, tau = 3000, 1.0 / 15.0, 0.2
    joints = np.zeros((n, 15, 3))
    joints[:, :, 0] = 7.0
    joints[:, :, 2] = -np.linspace(0.0, 1.6, 15)
    cams = camera_looking_at(np.zeros((n, 3)), joints[:, 14])
    times = dt * np.arange(n)
    noise = ObservationNoise(std_2d_px=3.0, std_3d_m=0.05, correlation_s=tau)
    obs = simulate_observations(joints, cams, Intrinsics(), noise, np.random.default_rng(0), times)
    err = np.stack([o.keypoints_px for o in obs]) - project(joints, cams, Intrinsics())
    assert np.std(err) == pytest.approx(3.0, rel=0.1)
    e = err.reshape(n, -1)
    lag1 = np.mean(e[1:] * e[:-1]) / np.mean(e * e)
    assert lag1 == pytest.approx(np.exp(-dt / tau), abs=0.03)
    process = NoiseProcess(np.random.default_rng(0), tau)
    frames = np.concatenate([process.draw(times[i : i + 1])[0] for i in range(n)]).reshape(n, -1)  # one call per frame
    assert np.mean(frames[1:] * frames[:-1]) / np.mean(frames * frames) == pytest.approx(np.exp(-dt / tau), abs=0.03)
    white = simulate_observations(joints[:4], cams[:4], Intrinsics(), ObservationNoise(), np.random.default_rng(1), times[:4])
    rng = np.random.default_rng(1)
    expected = project(joints[:4], cams[:4], Intrinsics()) + 3.0 * rng.standard_normal((4, 15, 2))
    np.testing.assert_allclose(np.stack([o.keypoints_px for o in white]), expected, atol=1e-12)
    with pytest.raises(InputError, match="correlation_s"):
        ObservationNoise(correlation_s=-1.0)
