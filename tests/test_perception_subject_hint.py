"""perception/subject_hint.py: the daemon's fused pose projected into a frame, the box the zoomed look searches."""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import Intrinsics, camera_looking_at, project
from core.messages import FrameMsg, FusedPoseMsg
from perception.subject_hint import SubjectHint, hint_box

K = Intrinsics(width_px=640, height_px=480, focal_px=500.0)


def _subject(north_m: float = 7.0) -> np.ndarray:
    rng = np.random.default_rng(3)
    joints = rng.uniform(-0.25, 0.25, (15, 3)) + [north_m, 0.0, -1.0]
    joints[:, 2] = np.linspace(-1.7, 0.0, 15)
    return joints


def _frame(camera, timestamp_s: float = 10.0) -> FrameMsg:
    import cv2

    jpeg = cv2.imencode(".jpg", np.zeros((K.height_px, K.width_px, 3), dtype=np.uint8))[1].tobytes()
    return FrameMsg(frame_id=3, timestamp_s=timestamp_s, encoding="jpeg", width_px=K.width_px, height_px=K.height_px,
                    image=jpeg, intrinsics=K, camera=camera)


def test_the_box_holds_every_projected_joint_with_padding():
    joints = _subject()
    camera = camera_looking_at(np.array([0.0, 0.0, -2.0]), joints.mean(axis=0))
    box = hint_box(joints, camera, K)
    uv = project(joints, camera, K)
    lo = np.asarray(box.center_px) - np.asarray(box.size_px) / 2
    hi = np.asarray(box.center_px) + np.asarray(box.size_px) / 2
    assert np.all(uv > lo) and np.all(uv < hi)
    span = uv.max(axis=0) - uv.min(axis=0)
    np.testing.assert_allclose(box.size_px, 1.4 * span)


def test_no_box_behind_the_camera_outside_the_image_or_without_a_pose():
    joints = _subject()
    away = camera_looking_at(np.array([0.0, 0.0, -2.0]), np.array([-7.0, 0.0, -1.0]))
    assert hint_box(joints, away, K) is None
    aside = camera_looking_at(np.array([0.0, 0.0, -2.0]), np.array([0.0, 7.0, -1.0]))  # the subject 90 deg off axis
    assert hint_box(joints, aside, K) is None
    assert hint_box(joints, None, K) is None
    assert hint_box(np.full((15, 3), np.nan), away, K) is None


def test_the_hint_keeps_the_newest_pose_and_ignores_one_too_far_from_the_frame_time():
    joints = _subject()
    camera = camera_looking_at(np.array([0.0, 0.0, -2.0]), joints.mean(axis=0))
    hint = SubjectHint(max_age_s=1.0)
    assert hint.box_for(_frame(camera)) is None
    hint.update(FusedPoseMsg(frame_id=1, timestamp_s=9.5, joints_m=joints))
    hint.update(FusedPoseMsg(frame_id=0, timestamp_s=9.0, joints_m=joints + 100.0))  # older: not kept
    assert hint.latest.frame_id == 1
    assert hint.box_for(_frame(camera)) is not None and hint.used == 1
    assert hint.box_for(_frame(camera, timestamp_s=11.0)) is None
    assert hint.box_for(_frame(None)) is None
    with pytest.raises(ValueError, match="subject_hint_max_age_s"):
        SubjectHint(max_age_s=0.0)
