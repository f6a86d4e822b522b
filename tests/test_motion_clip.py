"""MotionClip: validation, read-only arrays, sampling, still prefix, slicing."""

from __future__ import annotations

import numpy as np
import pytest

from core.skeleton import AVERAGE_BONE_LENGTHS_M
from sim_bridge.motion import MotionClip, MotionError, load_motion


@pytest.fixture
def walk() -> MotionClip:
    return load_motion("walk", rate_hz=5.0, num_frames=20, start_time_s=3.0)


def test_fields_and_properties(walk):
    assert walk.num_frames == 20
    assert walk.rate_hz == pytest.approx(5.0)
    assert walk.duration_s == pytest.approx(19 / 5.0)
    assert walk.start_time_s == 3.0
    assert walk.pelvis_m.shape == (20, 3)
    np.testing.assert_array_equal(walk.pelvis_m, walk.joints_m[:, 14])
    np.testing.assert_allclose(walk.bone_lengths_m, AVERAGE_BONE_LENGTHS_M, rtol=1e-12)


def test_arrays_are_read_only_copies():
    times = np.arange(3.0)
    joints = np.zeros((3, 15, 3))
    joints[:, 0, 2] = -1.0
    clip = MotionClip("x", times, joints)
    times[0] = -5.0
    assert clip.times_s[0] == 0.0
    with pytest.raises(ValueError):
        clip.joints_m[0, 0, 0] = 1.0
    with pytest.raises(ValueError):
        clip.times_s[0] = 1.0


@pytest.mark.parametrize(
    "times, joints, field",
    [
        (np.array([0.0, 0.0]), np.zeros((2, 15, 3)), "times_s"),
        (np.array([1.0, 0.0]), np.zeros((2, 15, 3)), "times_s"),
        (np.array([0.0, np.nan]), np.zeros((2, 15, 3)), "times_s"),
        (np.zeros((0,)), np.zeros((0, 15, 3)), "times_s"),
        (np.arange(2.0), np.zeros((2, 14, 3)), "joints_m"),
        (np.arange(2.0), np.full((2, 15, 3), np.inf), "joints_m"),
    ],
)
def test_validation_names_the_field(times, joints, field):
    with pytest.raises(MotionError, match=field):
        MotionClip("bad", times, joints)


def test_empty_name_rejected():
    with pytest.raises(MotionError, match="name"):
        MotionClip("", np.arange(2.0), np.zeros((2, 15, 3)))


def test_pose_at_own_times_is_exact_and_interpolates_between(walk):
    for i, t in enumerate(walk.times_s):
        np.testing.assert_array_equal(walk.pose_at(t), walk.joints_m[i])
    np.testing.assert_array_equal(walk.pose_at(walk.times_s), walk.joints_m)
    mid = 0.5 * (walk.times_s[4] + walk.times_s[5])
    np.testing.assert_allclose(walk.pose_at(mid), 0.5 * (walk.joints_m[4] + walk.joints_m[5]), atol=1e-12)
    assert walk.pose_at(np.array([3.1, 3.3])).shape == (2, 15, 3)


def test_pose_at_outside_range_raises(walk):
    with pytest.raises(MotionError, match="t_s outside"):
        walk.pose_at(2.9)
    with pytest.raises(MotionError, match="t_s outside"):
        walk.pose_at(walk.end_time_s + 0.01)


def test_with_still_prefix(walk):
    clip = walk.with_still_prefix(2.0)
    assert clip.num_frames == walk.num_frames + 10
    assert clip.start_time_s == walk.start_time_s
    np.testing.assert_allclose(np.diff(clip.times_s), 0.2, atol=1e-12)
    for k in range(10):
        np.testing.assert_array_equal(clip.joints_m[k], walk.joints_m[0])
    np.testing.assert_array_equal(clip.joints_m[10:], walk.joints_m)
    np.testing.assert_allclose(clip.times_s[10:], walk.times_s + 2.0)
    assert walk.with_still_prefix(0.0) is walk
    with pytest.raises(MotionError, match="duration_s"):
        walk.with_still_prefix(-1.0)


def test_slice_frames(walk):
    part = walk.slice_frames(5, start=2)
    np.testing.assert_array_equal(part.joints_m, walk.joints_m[2:7])
    np.testing.assert_array_equal(part.times_s, walk.times_s[2:7])
    assert walk.slice_frames(3).num_frames == 3
    with pytest.raises(MotionError, match="slice_frames"):
        walk.slice_frames(21)
    with pytest.raises(MotionError, match="slice_frames"):
        walk.slice_frames(0)


def test_mirrored_to_plays_back_and_forth_with_real_poses():
    from sim_bridge.motion import load_motion

    clip = load_motion("walk", num_frames=5)
    long = clip.mirrored_to(12)
    assert long.num_frames == 12
    np.testing.assert_allclose(np.diff(long.times_s), 0.2)
    expected = [0, 1, 2, 3, 4, 3, 2, 1, 0, 1, 2, 3]
    np.testing.assert_array_equal(long.joints_m, clip.joints_m[expected])
    assert clip.mirrored_to(3).num_frames == 3


@pytest.mark.shared_data
def test_load_motion_extends_a_short_file_only_when_asked(cmu_dir):
    from sim_bridge.motion import MotionError, load_motion

    with pytest.raises(MotionError, match="exceeds"):
        load_motion(cmu_dir / "09_06.amc", num_frames=120)
    clip = load_motion(cmu_dir / "09_06.amc", num_frames=120, extend="mirror")
    assert clip.num_frames == 120
    assert load_motion(cmu_dir / "09_06.amc", num_frames=120, extend="loop").num_frames == 120
    with pytest.raises(MotionError, match="extend"):
        load_motion("walk", extend="bounce")


def _max_joint_acceleration(clip) -> np.ndarray:
    dt = np.diff(clip.times_s)[0]
    return np.linalg.norm(np.diff(clip.joints_m, 2, axis=0), axis=-1).max(axis=1) / dt**2


@pytest.mark.shared_data
@pytest.mark.parametrize("name", ["07_05.amc", "09_06.amc"])
def test_a_looped_clip_keeps_moving_forwards_without_reversals(cmu_dir, name):
    """Looping continues the root trajectory (the walker keeps walking) and its seams are far
    smoother than the mirror's reversals; bones keep their lengths."""
    from core.skeleton import bone_lengths
    from sim_bridge.motion import load_motion

    native = load_motion(cmu_dir / name, rate_hz=5.0)
    looped = load_motion(cmu_dir / name, rate_hz=5.0, num_frames=120, extend="loop")
    mirrored = load_motion(cmu_dir / name, rate_hz=5.0, num_frames=120, extend="mirror")
    assert looped.num_frames == 120
    np.testing.assert_allclose(np.diff(looped.times_s), 0.2)
    np.testing.assert_allclose(looped.joints_m[: native.num_frames // 3], native.joints_m[: native.num_frames // 3], atol=1e-9)
    pelvis = looped.pelvis_m[:, :2]
    step = pelvis[1:] - pelvis[:-1]
    heading = pelvis[-1] - pelvis[0]
    assert np.linalg.norm(heading) > 3.0 * np.linalg.norm(native.pelvis_m[-1, :2] - native.pelvis_m[0, :2])
    assert np.mean(step @ heading > 0) > 0.95  # no turning back
    assert _max_joint_acceleration(looped).max() < 0.6 * _max_joint_acceleration(mirrored).max()
    lengths = np.array([bone_lengths(p) for p in looped.joints_m])
    np.testing.assert_allclose(lengths, np.broadcast_to(lengths[0], lengths.shape), atol=1e-6)


def test_looping_a_clip_too_short_to_loop_is_refused():
    from sim_bridge.motion import MotionError, load_motion
    from sim_bridge.motion.loop import looped

    clip = load_motion("walk", num_frames=4)
    with pytest.raises(MotionError, match="at least 6 frames"):
        looped(clip, 10.0)
    assert looped(clip, 0.1) is clip
