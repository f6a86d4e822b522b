"""Window assembly: prepared frames give the same window as the observations, and slices stay valid."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.fusion import orbit_scene
from service.fusion.window import prepare_frame, window_from_frames, window_from_observations
from core.observation import InputError
from service.planning.planner import last_frames
from core.skeleton import bone_lengths

_FIELDS = ("keypoints_px", "confidence", "lift_world_m", "lift_confidence", "observed", "times_s", "anchor_poses_m")


@pytest.fixture(scope="module")
def scene():
    return orbit_scene("walk", num_frames=6, seed=3)


def test_prepared_frames_give_the_observations_window(scene):
    joints, _, obs = scene
    bones = bone_lengths(joints[0])
    anchors = joints[:2]
    direct = window_from_observations(obs[2:], bones, num_future=2, lift_noise_std_m=0.05, anchor_poses_m=anchors)
    frames = [prepare_frame(o, bones, 0.05) for o in obs[2:]]
    prepared = window_from_frames(frames, num_future=2, anchor_poses_m=anchors)
    for name in _FIELDS:
        np.testing.assert_array_equal(getattr(prepared, name), getattr(direct, name), err_msg=name)
        assert not getattr(prepared, name).flags.writeable, name
    np.testing.assert_array_equal(prepared.camera.position_m, direct.camera.position_m)
    np.testing.assert_array_equal(prepared.camera.rotation, direct.camera.rotation)
    np.testing.assert_array_equal(prepared.bone_lengths_m, bones)


def test_frames_prepared_with_other_bones_are_refused(scene):
    joints, _, obs = scene
    bones = bone_lengths(joints[0])
    frames = [prepare_frame(obs[0], bones), prepare_frame(obs[1], 1.1 * bones)]
    with pytest.raises(InputError, match="bone_lengths_m"):
        window_from_frames(frames)
    with pytest.raises(InputError, match="anchor_poses_m"):
        window_from_frames(frames[:1], anchor_poses_m=np.full((1, 15, 3), np.nan))


def test_last_frames_slices_the_observed_frames_without_anchors(scene):
    joints, _, obs = scene
    data = window_from_observations(obs, bone_lengths(joints[0]), num_future=3, anchor_poses_m=joints[:1])
    poses = np.arange(data.num_frames * 45, dtype=float).reshape(data.num_frames, 15, 3)
    sub, sub_poses = last_frames(data, poses, 4)
    assert sub.num_frames == 4 and sub.num_anchor_frames == 0
    assert sub.observed.all()
    np.testing.assert_array_equal(sub.keypoints_px, data.keypoints_px[2:6])
    np.testing.assert_array_equal(sub.camera.position_m, data.camera.position_m[2:6])
    np.testing.assert_array_equal(sub_poses, poses[2:6])
    assert not sub.keypoints_px.flags.writeable
    whole = window_from_observations(obs[-2:], bone_lengths(joints[0]))
    assert last_frames(whole, poses[:2], 2)[0] is whole  # nothing to drop: the same window
