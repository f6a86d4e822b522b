"""The flight experiment's hybrid observations (activemocap/experiments/detector_hybrid.py) and their settings."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from activemocap.experiments.detector_hybrid import Hybrid, HybridError, hybrid_from_config, load_offsets
from activemocap.experiments.flight import FlightExperimentError, FlightExperimentSettings
from core.camera import Intrinsics, camera_looking_at, project, world_to_camera
from core.joint_offsets import offsets_world
from core.messages import ObservationMsg
from core.observation import Observation
from core.observation_model import MIRROR
from core.skeleton import HEAD, JOINT_NAMES, NUM_JOINTS, PELVIS


def capture_and_detection(offsets_m=None, swap: bool = False):
    """A capture of a walking subject 6 m away (its simulated observation exact, the lift a constant 0.1 m off) and a
    detection of it (the truth's projection, moved by ``offsets_m`` on the body, left and right exchanged if ``swap``)."""
    from sim_bridge.motion import load_motion

    joints = np.asarray(load_motion("walk", rate_hz=5.0, position_m=(0.0, 0.0), heading_rad=0.0, num_frames=1).joints_m[0])
    camera = camera_looking_at(joints[PELVIS] + np.array([6.0 * math.cos(0.4), 6.0 * math.sin(0.4), -1.0]), joints[PELVIS])
    k = Intrinsics()
    rel = world_to_camera(joints, camera) - world_to_camera(joints, camera)[PELVIS]
    sim = Observation(timestamp_s=1.0, keypoints_px=project(joints, camera, k), confidence=np.ones(NUM_JOINTS),
                      lift_m=rel + 0.1, camera=camera, intrinsics=k, lift_confidence=np.ones(NUM_JOINTS))
    seen = joints if offsets_m is None else joints + offsets_world(joints, offsets_m)
    kp = project(seen, camera, k)
    if swap:
        kp = kp[MIRROR]
    detected = ObservationMsg(frame_id=3, timestamp_s=1.0, keypoints_px=kp + 2.0, confidence=np.full(NUM_JOINTS, 0.9),
                              lift_m=rel * 1.1, lift_confidence=np.full(NUM_JOINTS, 0.8), intrinsics=k, camera=camera,
                              source="mediapipe")
    return SimpleNamespace(observation=sim, joints_m=joints, camera=camera), detected


def test_simulated_2d_and_simulated_lift_swap_in_the_worlds_part_only():
    capture, det = capture_and_detection()
    two_d = Hybrid("simulated-2d").mix(det, capture)
    assert np.array_equal(two_d.keypoints_px, capture.observation.keypoints_px)
    assert np.array_equal(two_d.confidence, capture.observation.confidence)
    assert np.array_equal(two_d.lift_m, det.lift_m) and np.array_equal(two_d.lift_confidence, det.lift_confidence)
    lift = Hybrid("simulated-lift").mix(det, capture)
    assert np.array_equal(lift.keypoints_px, det.keypoints_px) and np.array_equal(lift.confidence, det.confidence)
    assert np.array_equal(lift.lift_m, capture.observation.lift_m)
    assert Hybrid("none").mix(det, capture) is det


def test_the_simulated_lift_is_exchanged_where_the_detector_exchanged_left_and_right():
    capture, det = capture_and_detection(swap=True)
    lift = Hybrid("simulated-lift").mix(det, capture)
    assert np.array_equal(lift.lift_m, np.asarray(capture.observation.lift_m)[MIRROR])


def test_a_frame_the_detector_missed_stays_empty_in_every_hybrid():
    capture, det = capture_and_detection()
    import dataclasses

    missed = dataclasses.replace(det, confidence=np.zeros(NUM_JOINTS), lift_confidence=np.zeros(NUM_JOINTS))
    for kind in ("simulated-lift", "simulated-2d", "model-confidence"):
        out = Hybrid(kind).mix(missed, capture)
        assert not np.any(out.confidence > 0) and not np.any(out.lift_confidence > 0)


def test_unbiased_2d_takes_the_body_offsets_off_at_the_true_pose():
    offsets = np.zeros((NUM_JOINTS, 3))
    offsets[HEAD] = (0.0, 0.06, -0.09)
    capture, det = capture_and_detection(offsets)
    truth = project(capture.joints_m, capture.camera, det.intrinsics) + 2.0
    out = Hybrid("unbiased-2d", offsets_m=offsets).mix(det, capture)
    assert np.linalg.norm(det.keypoints_px[HEAD] - truth[HEAD]) > 4.0
    assert np.allclose(out.keypoints_px, truth, atol=1e-6)


def test_model_confidence_weights_each_joint_by_the_learned_spread():
    from tests.test_observation_model import hand_model

    model = hand_model(std_2d_px=np.full((2, 2, 4, NUM_JOINTS), 6.0), std_3d_m=np.full((2, 2, 4, NUM_JOINTS), 0.1))
    capture, det = capture_and_detection()
    out = Hybrid("model-confidence", model=model, sigma_2d_px=3.0, sigma_3d_m=0.05).mix(det, capture)
    assert np.allclose(out.confidence, 0.25) and np.allclose(out.lift_confidence, 0.25)
    assert np.array_equal(out.keypoints_px, det.keypoints_px)


def test_the_settings_refuse_a_hybrid_without_the_detector_or_its_file(tmp_path):
    with pytest.raises(FlightExperimentError, match="detector_hybrid"):
        FlightExperimentSettings(detector_hybrid="simulated-lift")
    with pytest.raises(FlightExperimentError, match="not one of"):
        FlightExperimentSettings(observations="detector", detector_hybrid="oracle")
    with pytest.raises(FlightExperimentError, match="detector_offsets_file"):
        FlightExperimentSettings(observations="detector", detector_hybrid="unbiased-2d")
    assert FlightExperimentSettings(observations="detector", detector_hybrid="simulated-2d").detector_hybrid == "simulated-2d"
    bad = tmp_path / "offsets.json"
    bad.write_text(json.dumps({"joints": list(JOINT_NAMES), "offsets_m": [[0.0]] * NUM_JOINTS}))
    with pytest.raises(HybridError, match="offsets.json"):
        load_offsets(bad)
    with pytest.raises(HybridError, match="detector_offsets_file"):
        hybrid_from_config("unbiased-2d", "", None)


def test_simulated_depth_takes_the_lifts_depth_from_the_world_at_the_detectors_scale():
    import dataclasses

    capture, det = capture_and_detection()
    flat = np.array(det.lift_m)
    flat[:, 2] = 0.0
    out = Hybrid("simulated-depth").mix(dataclasses.replace(det, lift_m=flat), capture)
    rel = np.asarray(capture.observation.lift_m) - np.asarray(capture.observation.lift_m)[PELVIS]
    assert np.allclose(out.lift_m[:, :2], flat[:, :2])
    assert np.allclose(out.lift_m[:, 2], 1.1 * rel[:, 2])
    assert np.array_equal(out.keypoints_px, det.keypoints_px)
