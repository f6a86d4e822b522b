"""Calibration mode: bone lengths from a standing subject seen by a circling camera; the calibration file."""

from __future__ import annotations

import json

import numpy as np
import pytest

import config
from core.camera import Intrinsics
from service.fusion.calibration import (
    CalibrationFileError,
    CalibrationWeights,
    bone_length_std_m,
    calibrate,
    load_calibration,
    save_calibration,
)
from core.observation import InputError
from core.skeleton import PELVIS, bone_lengths
from sim_bridge.motion import load_motion
from sim_bridge.observe import ObservationNoise, ring_cameras, simulate_observations


def _calibration_frames(spec: str, seed: int, noise: ObservationNoise = ObservationNoise(), radius_m=None, height_m=None):
    cfg = config.load()
    calib = cfg.section("calibration")
    still = load_motion(spec, num_frames=1, seed=seed).joints_m[0]
    radius = calib["radius_m"] if radius_m is None else radius_m
    height = calib["height_m"] if height_m is None else height_m
    cams = ring_cameras(still[PELVIS], 18, radius, height)
    obs = simulate_observations(np.broadcast_to(still, (18, 15, 3)), cams, Intrinsics(), noise, np.random.default_rng(seed), np.arange(18) * 0.2)
    return still, obs, CalibrationWeights.from_config(calib)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_eighteen_noisy_views_recover_every_bone_within_1cm(seed):
    """The default geometry (18 views on a 2 m circle, 0.5 m above the pelvis): predicted std <= 0.4 cm per bone."""
    still, obs, weights = _calibration_frames("stand", seed)
    result = calibrate(obs, weights)
    err = np.abs(result.bone_lengths_m - bone_lengths(still))
    assert result.converged, result.reason
    assert err.max() < 0.01, err


def test_predicted_bone_length_std_matches_the_errors_and_rules_out_4m():
    """The Gauss-Newton covariance predicts the spread of the errors over seeds, and says 18 views at 4 m
    (std up to 0.86 cm) cannot keep all 14 bones within 1 cm, which is why the default circle is 2 m."""
    z = []
    for seed in range(6):
        still, obs, weights = _calibration_frames("stand", seed)
        result = calibrate(obs, weights)
        std = bone_length_std_m(obs, result.pose_m, weights, 3.0)
        assert std.max() < 0.0045
        z.append((result.bone_lengths_m - bone_lengths(still)) / std)
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.7 < rms < 1.3, rms
    still, obs, weights = _calibration_frames("stand", 0, radius_m=4.0, height_m=1.5)
    far = bone_length_std_m(obs, calibrate(obs, weights).pose_m, weights, 3.0)
    assert far.max() > 0.008
    assert np.all(far > 1.7 * std)  # std grows with the distance (2 m -> 4 m: about 2x)


@pytest.mark.shared_data
def test_calibration_of_a_cmu_subject(cmu_dir):
    """CMU subject 07's skeleton is itself asymmetric by up to 1.6 cm (left vs right shin), which the
    symmetry term partly averages away: a bias of about 0.6 cm on top of the noise."""
    still, obs, weights = _calibration_frames(str(cmu_dir / "07_05.amc"), 0)
    result = calibrate(obs, weights)
    err = np.abs(result.bone_lengths_m - bone_lengths(still))
    assert err.mean() < 0.006
    assert err.max() < 0.015


def test_noise_free_views_recover_the_pose_exactly():
    still, obs, weights = _calibration_frames("stand", 0, ObservationNoise(std_2d_px=0.0, std_3d_m=0.0))
    result = calibrate(obs, weights)
    np.testing.assert_allclose(result.pose_m, still, atol=1e-6)


def test_save_and_load_round_trip(tmp_path):
    _, obs, weights = _calibration_frames("stand", 0)
    result = calibrate(obs, weights)
    path = tmp_path / "subject.json"
    save_calibration(path, result)
    loaded = load_calibration(path)
    np.testing.assert_array_equal(loaded.bone_lengths_m, result.bone_lengths_m)
    np.testing.assert_array_equal(loaded.pose_m, result.pose_m)
    assert [p.name for p in tmp_path.iterdir()] == ["subject.json"]  # no temp file left behind


def test_bad_calibration_files_name_the_file_and_field(tmp_path):
    _, obs, weights = _calibration_frames("stand", 0)
    good = tmp_path / "good.json"
    save_calibration(good, calibrate(obs, weights))
    doc = json.loads(good.read_text())
    with pytest.raises(CalibrationFileError, match="missing.json: calibration file not found"):
        load_calibration(tmp_path / "missing.json")
    (tmp_path / "garbage.json").write_text("{not json")
    with pytest.raises(CalibrationFileError, match="garbage.json"):
        load_calibration(tmp_path / "garbage.json")
    for field, value, message in (
        ("bone_lengths_m", doc["bone_lengths_m"][:-1], "bone_lengths_m: expected shape"),
        ("bone_lengths_m", [float("nan")] + doc["bone_lengths_m"][1:], "bone_lengths_m: contains NaN"),
        ("bone_lengths_m", [-1.0] + doc["bone_lengths_m"][1:], "bone_lengths_m: must be positive"),
        ("pose_m", "x", "pose_m: not numeric"),
        ("format", "other", "format"),
    ):
        bad = dict(doc, **{field: value})
        path = tmp_path / f"bad_{field}.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(CalibrationFileError, match=f"bad_{field}.json: {message}"):
            load_calibration(path)


def test_calibration_rejects_unusable_input():
    _, obs, weights = _calibration_frames("stand", 0)
    with pytest.raises(InputError, match="at least 2 frames"):
        calibrate(obs[:1], weights)
    hidden = [type(o)(o.timestamp_s, o.keypoints_px, np.where(np.arange(15) == 0, 0.0, o.confidence), o.lift_m, o.camera, o.intrinsics)
              for o in obs]
    with pytest.raises(InputError, match="head"):
        calibrate(hidden, weights)


# --- the checks a calibration must pass (service.fusion.calibration.check_calibration) -------------------


def _checks():
    from service.fusion.calibration import CalibrationChecks

    return CalibrationChecks.from_config(config.load().section("calibration"))


def test_a_still_subject_passes_every_check():
    from service.fusion.calibration import check_calibration

    still, obs, weights = _calibration_frames("stand", 0)
    fused = still + np.random.default_rng(1).normal(0.0, 0.1, (18, 15, 3))  # per-frame fusion noise of ~0.17 m
    report = check_calibration(calibrate(obs, weights), obs, _checks(), fused_poses_m=fused)
    assert report.ok, report.summary()
    assert report.residual_px < 5.0 and report.asymmetry < 0.05 and report.spread_m < 0.2


def test_a_moving_subject_is_refused_by_residual_and_stillness():
    """The subject walks while the camera circles: the still-pose fit cannot explain the 2D joints and
    the fused joints spread over metres; both checks say by how much."""
    from service.fusion.calibration import check_calibration
    from sim_bridge.motion import load_motion

    walk = load_motion("walk", num_frames=18, rate_hz=5.0, seed=0).joints_m
    cams = ring_cameras(walk[0, PELVIS], 18, 7.0, 0.5)
    obs = simulate_observations(walk, cams, Intrinsics(), ObservationNoise(), np.random.default_rng(0), np.arange(18) * 0.2)
    report = check_calibration(calibrate(obs), obs, _checks(), fused_poses_m=walk)
    text = report.summary()
    assert not report.ok
    assert report.residual_px > 50 and "calibration.max_residual_px" in text
    assert report.spread_m > 1.0 and "the subject moved" in text and "calibration.max_spread_m" in text


def test_a_collapsed_fit_is_refused_naming_each_bone():
    """The issue's numbers: bones of 1.5e-05, 2.9e-05 m next to 1.17 m."""
    from service.fusion.calibration import Calibration, check_calibration
    from core.skeleton import AVERAGE_BONE_LENGTHS_M, BONE_NAMES

    still, obs, _ = _calibration_frames("stand", 0)
    pose = np.repeat(still[PELVIS][None], 15, axis=0)
    pose[0] += [0.0, 0.0, -1.17]  # the head 1.17 m above a point-like body
    collapsed = Calibration(pose, bone_lengths(pose), 0.0, len(obs), True, 1)
    report = check_calibration(collapsed, obs, _checks())
    assert not report.ok
    assert f"bone {BONE_NAMES[1]} is 0 m, below its 0.25 m minimum (calibration.bone_min_m)" in report.failures
    assert any("head-neck is 1.17 m, above its 0.45 m maximum" in f for f in report.failures)
    assert any("reprojection residual" in f for f in report.failures)
    assert check_calibration(Calibration(still, AVERAGE_BONE_LENGTHS_M, 0.0, 18, True, 1), obs, _checks()).asymmetry == 0


def test_asymmetric_bones_are_refused_with_the_pair_named():
    """A left forearm 2.2 times the right one (as a mislabelled or swapped joint gives): even after the
    fit's symmetry prior pulls the pair together, it stays far outside calibration.max_asymmetry."""
    from service.fusion.calibration import check_calibration
    from core.skeleton import JOINT_INDEX

    still = load_motion("stand", num_frames=1, seed=0).joints_m[0]
    odd = still.copy()
    elbow, wrist = JOINT_INDEX["left_elbow"], JOINT_INDEX["left_wrist"]
    odd[wrist] = odd[elbow] + 2.2 * (odd[wrist] - odd[elbow])
    cams = ring_cameras(still[PELVIS], 18, 2.0, 0.5)
    obs = simulate_observations(np.broadcast_to(odd, (18, 15, 3)), cams, Intrinsics(), ObservationNoise(),
                                np.random.default_rng(0), np.arange(18) * 0.2)
    report = check_calibration(calibrate(obs), obs, _checks())
    assert report.asymmetry > 0.2
    assert any(f.startswith("left/right bones differ by") and "left_elbow-left_wrist" in f and "right_elbow-right_wrist" in f
               and "calibration.max_asymmetry = 20%" in f for f in report.failures), report.failures


def test_checks_reject_bad_bounds_naming_the_key():
    from service.fusion.calibration import CalibrationChecks

    section = config.load().section("calibration")
    with pytest.raises(ValueError, match="calibration.bone_min_m: expected 14"):
        CalibrationChecks.from_config(dict(section, bone_min_m=[0.1] * 13))
    with pytest.raises(ValueError, match="head-neck minimum 0.5 m is not below its maximum"):
        CalibrationChecks.from_config(dict(section, bone_min_m=[0.5] + section["bone_min_m"][1:]))
    with pytest.raises(config.ConfigError, match="calibration.max_residual_px"):
        config.load(overrides={"calibration.max_residual_px": -1.0})
