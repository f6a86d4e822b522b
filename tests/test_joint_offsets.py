"""Per-joint torso-frame offsets of a detector's joints (core/joint_offsets.py): fitted, applied, loaded."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from core.camera import Intrinsics, camera_looking_at, project, world_to_camera
from core.joint_offsets import JointOffsets, fit_offsets, load_joint_offsets, offsets_world, torso_frame
from core.observation import InputError
from core.skeleton import HEAD, JOINT_NAMES, NUM_JOINTS, PELVIS


def walk_frames(n: int = 12) -> np.ndarray:
    from sim_bridge.motion import load_motion

    return np.asarray(load_motion("walk", rate_hz=5.0, position_m=(0.0, 0.0), heading_rad=0.3, num_frames=n).joints_m)


def orbit_cameras(joints: np.ndarray, distance_m: float = 6.0):
    n = len(joints)
    bearings = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    pelvis = joints[:, PELVIS]
    offset = distance_m * np.stack([np.cos(bearings) * math.cos(0.2), np.sin(bearings) * math.cos(0.2),
                                    np.full(n, -math.sin(0.2))], axis=-1)
    return camera_looking_at(pelvis + offset, pelvis)


OFFSETS = np.zeros((NUM_JOINTS, 3))
OFFSETS[HEAD] = (0.0, 0.06, -0.09)  # the ears' midpoint: forward of and below a CMU head joint
OFFSETS[PELVIS] = (0.0, 0.03, -0.05)


def test_torso_frame_of_a_subject_facing_north_in_ned():
    joints = walk_frames(1)[0]
    frame = torso_frame(joints)
    right, forward, up = frame[:, 0], frame[:, 1], frame[:, 2]
    assert np.allclose(frame.T @ frame, np.eye(3), atol=1e-9)
    assert up[2] < -0.9  # NED: up is -z
    assert np.linalg.det(frame) == pytest.approx(1.0)
    # heading 0.3 rad from north: forward points that way, right 90 degrees clockwise of it
    assert math.atan2(forward[1], forward[0]) == pytest.approx(0.3, abs=0.25)
    assert math.atan2(right[1], right[0]) == pytest.approx(0.3 + math.pi / 2, abs=0.25)


def test_the_fit_recovers_offsets_seen_through_many_views():
    joints = walk_frames(24)
    cams = orbit_cameras(joints)
    k = Intrinsics()
    detected = project(joints + offsets_world(joints, OFFSETS), cams, k)
    truth = project(joints, cams, k)
    fitted = fit_offsets(world_to_camera(joints, cams), detected - truth, np.ones((24, NUM_JOINTS), bool), k.focal_px)
    assert np.allclose(fitted, OFFSETS, atol=0.01)


def test_correct_takes_the_offsets_off_a_detection_in_its_own_frame_and_scale():
    joints = walk_frames(6)
    cams = orbit_cameras(joints)
    k = Intrinsics()
    lift_offsets = np.zeros((NUM_JOINTS, 3))
    lift_offsets[HEAD] = (0.0, 0.0, 0.05)
    offsets = JointOffsets(OFFSETS, lift_offsets)
    ones = np.ones(NUM_JOINTS)
    for i in range(len(joints)):
        truth_px = project(joints[i], cams[i], k)
        detected_px = project(joints[i] + offsets_world(joints[i], OFFSETS), cams[i], k)
        rel_cam = world_to_camera(joints[i], cams[i]) - world_to_camera(joints[i], cams[i])[PELVIS]
        lift = rel_cam + offsets_world(rel_cam, lift_offsets)
        kp, lifted = offsets.correct(detected_px, ones, lift, ones)
        before = np.linalg.norm(detected_px - truth_px, axis=-1)
        after = np.linalg.norm(kp - truth_px, axis=-1)
        assert before[HEAD] > 4.0 and after[HEAD] < 0.15 * before[HEAD]
        assert after[PELVIS] < 0.15 * before[PELVIS]
        assert np.allclose(lifted, rel_cam, atol=1e-6)


def test_a_detection_without_a_torso_lift_is_left_as_it_is():
    offsets = JointOffsets(OFFSETS, OFFSETS)
    kp = np.full((NUM_JOINTS, 2), 100.0) + np.arange(NUM_JOINTS)[:, None]
    lift = np.zeros((NUM_JOINTS, 3))
    out_kp, out_lift = offsets.correct(kp, np.ones(NUM_JOINTS), lift, np.zeros(NUM_JOINTS))
    assert np.array_equal(out_kp, kp) and np.array_equal(out_lift, lift)


def test_the_file_loads_and_a_bad_one_names_the_file_and_field(tmp_path):
    good = {"schema": "activemocap.joint_offsets", "version": 1, "joints": list(JOINT_NAMES),
            "offsets_m": OFFSETS.tolist(), "lift_offsets_m": np.zeros((NUM_JOINTS, 3)).tolist()}
    path = tmp_path / "offsets.json"
    path.write_text(json.dumps(good))
    assert np.array_equal(load_joint_offsets(path).offsets_m, OFFSETS)
    path.write_text(json.dumps({**good, "offsets_m": [[0.0, 0.0]] * NUM_JOINTS}))
    with pytest.raises(InputError, match="offsets_m"):
        load_joint_offsets(path)
    with pytest.raises(InputError, match="no such joint offsets file"):
        load_joint_offsets(tmp_path / "missing.json")


class _PlacedBackend:
    """Reports one fixed estimate whatever the image."""

    name = "placed"

    def __init__(self, estimate):
        self._estimate = estimate

    def estimate(self, image_bgr):
        return self._estimate

    def close(self):
        pass


def test_the_detector_takes_its_offsets_off_every_observation():
    from core.messages import FrameMsg
    from perception.backend import PoseEstimate
    from perception.detector import Detector
    from sim_bridge.render import encode_jpeg

    joints = walk_frames(1)[0]
    camera = orbit_cameras(walk_frames(4))[1]
    k = Intrinsics()
    truth_px = project(joints, camera, k)
    rel = world_to_camera(joints, camera) - world_to_camera(joints, camera)[PELVIS]
    estimate = PoseEstimate(project(joints + offsets_world(joints, OFFSETS), camera, k), np.ones(NUM_JOINTS),
                            rel, np.ones(NUM_JOINTS))
    frame = FrameMsg(frame_id=1, timestamp_s=0.2, encoding="jpeg", width_px=k.width_px, height_px=k.height_px,
                     image=encode_jpeg(np.zeros((k.height_px, k.width_px, 3), np.uint8), 80), intrinsics=k,
                     camera=camera, source="test")
    plain = Detector(_PlacedBackend(estimate)).detect(frame)
    corrected = Detector(_PlacedBackend(estimate), offsets=JointOffsets(OFFSETS, np.zeros((NUM_JOINTS, 3)))).detect(frame)
    before = np.linalg.norm(plain.keypoints_px[HEAD] - truth_px[HEAD])
    assert before > 4.0 and np.linalg.norm(corrected.keypoints_px[HEAD] - truth_px[HEAD]) < 0.2 * before
    assert np.allclose(corrected.lift_m, plain.lift_m)


def test_the_bias_benchmark_fits_saved_samples_and_writes_a_file_the_node_reads(tmp_path, capsys):
    from activemocap.observation_fit import Samples
    from core.camera import CameraPose
    from tests.support.benchmarks import load_benchmark

    joints = walk_frames(24)
    cams = orbit_cameras(joints)
    k = Intrinsics()
    rel = joints - joints[:, PELVIS : PELVIS + 1]
    truth_lift = world_to_camera(rel, CameraPose(np.zeros((24, 3)), cams.rotation))
    lift_offsets = np.zeros((NUM_JOINTS, 3))
    lift_offsets[HEAD] = (0.0, 0.0, 0.04)
    ones = np.ones((24, NUM_JOINTS))
    samples = Samples(orbit=np.zeros(24, int), camera_position_m=cams.position_m, joints_m=joints,
                      truth_px=project(joints, cams, k), truth_lift_m=truth_lift,
                      keypoints_px=project(joints + offsets_world(joints, OFFSETS), cams, k), confidence=ones,
                      lift_m=truth_lift + offsets_world(truth_lift, lift_offsets), lift_confidence=ones, rate_hz=5.0)
    samples.save(tmp_path / "samples.npz")
    out = tmp_path / "offsets.json"
    assert load_benchmark("detector_bias").main([str(tmp_path / "samples.npz"), "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["train"]["head"]["rms_px"] > 3.0 and report["train"]["head"]["rms_unbiased_px"] < 0.3
    loaded = load_joint_offsets(out)
    assert np.allclose(loaded.offsets_m, OFFSETS, atol=0.01)
    assert np.allclose(loaded.lift_offsets_m[HEAD], lift_offsets[HEAD], atol=0.01)
