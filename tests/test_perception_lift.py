"""The 3D lift: MediaPipe's world frame, the ONNX lifter's normalisation and plumbing, and the lift choice."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.perception import encode
from perception.backend import BackendError, PoseEstimate
from perception.joint_maps import BLAZEPOSE_33
from perception.lift import lift_from_mediapipe_world, normalise_keypoints, observation_lift
from core.camera import Intrinsics
from core.skeleton import JOINT_INDEX, NUM_JOINTS, PELVIS


def test_mediapipe_world_landmarks_become_a_pelvis_relative_camera_frame_lift():
    rng = np.random.default_rng(0)
    world = rng.normal(scale=0.3, size=(33, 3))
    visibility = rng.uniform(size=33)
    lift, conf = lift_from_mediapipe_world(world, visibility)
    src = {n: i for i, n in enumerate(BLAZEPOSE_33.source_names)}
    hips = (world[src["left_hip"]] + world[src["right_hip"]]) / 2
    np.testing.assert_allclose(lift[PELVIS], 0.0, atol=1e-12)
    np.testing.assert_allclose(lift[JOINT_INDEX["left_wrist"]], world[src["left_wrist"]] - hips)
    assert conf[JOINT_INDEX["neck"]] == min(visibility[src["left_shoulder"]], visibility[src["right_shoulder"]])


def test_observation_lift_masks_out_a_backend_without_3d():
    est = PoseEstimate(np.zeros((15, 2)), np.ones(15))
    lift, conf = observation_lift(est)
    assert lift.shape == (15, 3) and not np.any(lift) and not np.any(conf)


def test_normalisations():
    k = Intrinsics(640, 480, 500.0, 300.0, 250.0)
    kp = np.array([[300.0, 250.0], [800.0, 0.0]])
    np.testing.assert_allclose(normalise_keypoints(kp, k, "rays"), [[0.0, 0.0], [1.0, -0.5]])
    np.testing.assert_allclose(normalise_keypoints(np.array([[0.0, 0.0], [640.0, 480.0]]), k, "screen"),
                               [[-1.0, -0.75], [1.0, 0.75]])
    with pytest.raises(BackendError, match="normalisation"):
        normalise_keypoints(kp, k, "pixels")


class _FixedBackend:
    name = "fixed"

    def __init__(self, keypoints):
        self.keypoints = keypoints

    def estimate(self, image_bgr):
        return PoseEstimate(self.keypoints, np.full(NUM_JOINTS, 0.8))

    def close(self):
        pass


def test_onnx_lifter_back_projects_through_the_detector(tmp_path):
    pytest.importorskip("onnxruntime", reason="the onnx extra (onnxruntime) is not installed")
    pytest.importorskip("torch", reason="the test model is exported from torch, which is not installed here")
    from tests.support.perception import export_ray_lifter
    from perception.detector import Detector
    from perception.lift import OnnxLifter
    from core.messages import FrameMsg

    lifter = OnnxLifter(export_ray_lifter(tmp_path / "lifter.onnx", depth_m=3.0))
    rng = np.random.default_rng(1)
    keypoints = rng.uniform([50, 50], [590, 430], size=(NUM_JOINTS, 2))
    intr = Intrinsics(640, 480, 500.0)
    frame = FrameMsg(frame_id=1, timestamp_s=0.0, encoding="png", width_px=640, height_px=480,
                     image=encode(np.zeros((480, 640, 3), np.uint8), "png"), intrinsics=intr)
    obs = Detector(_FixedBackend(keypoints), lifter=lifter).detect(frame)
    rays = (keypoints - (intr.cx_px, intr.cy_px)) / intr.focal_px
    pose = 3.0 * np.concatenate([rays, np.ones((NUM_JOINTS, 1))], axis=1)
    np.testing.assert_allclose(obs.lift_m, pose - pose[PELVIS], atol=1e-5)
    np.testing.assert_allclose(obs.lift_confidence, 0.8)
    # Lift "none": zeros, masked; a missing model file is named.
    none = Detector(_FixedBackend(keypoints), backend_lift=False).detect(frame)
    assert not np.any(none.lift_confidence)
    with pytest.raises(BackendError, match="lift model_path"):
        OnnxLifter(tmp_path / "missing.onnx")


def test_a_failing_lifter_is_counted_not_raised():
    from perception.detector import Detector

    class Broken:
        name = "broken"

        def lift(self, keypoints_px, confidence, intrinsics):
            raise BackendError("lift model output: expected (1, 15, 3), got (1, 17, 3)")

        def close(self):
            pass

    from core.messages import FrameMsg

    png = encode(np.zeros((48, 64, 3), np.uint8), "png")
    frame = FrameMsg(frame_id=2, timestamp_s=0.0, encoding="png", width_px=64, height_px=48, image=png)
    detector = Detector(_FixedBackend(np.full((NUM_JOINTS, 2), 10.0)), lifter=Broken())
    obs = detector.detect(frame)
    assert detector.counters["frame.lift_error"] == 1 and not np.any(obs.lift_confidence)
    np.testing.assert_allclose(obs.confidence, 0.8)  # the 2D part still goes out
