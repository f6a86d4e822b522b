"""Calibration mode: bone lengths from a standing subject seen by a circling camera; the calibration file."""

from __future__ import annotations

import json

import numpy as np
import pytest

import config
from service.camera import Intrinsics
from service.fusion.calibration import (
    CalibrationFileError,
    CalibrationWeights,
    calibrate,
    load_calibration,
    save_calibration,
)
from service.observation import InputError
from service.skeleton import PELVIS, bone_lengths
from sim_bridge.motion import load_motion
from sim_bridge.observe import ObservationNoise, ring_cameras, simulate_observations


def _calibration_frames(spec: str, seed: int, noise: ObservationNoise = ObservationNoise()):
    cfg = config.load()
    calib = cfg.section("calibration")
    still = load_motion(spec, num_frames=1, seed=seed).joints_m[0]
    cams = ring_cameras(still[PELVIS], 18, calib["radius_m"], calib["height_m"])
    obs = simulate_observations(np.broadcast_to(still, (18, 15, 3)), cams, Intrinsics(), noise, np.random.default_rng(seed), np.arange(18) * 0.2)
    return still, obs, CalibrationWeights.from_config(calib)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_eighteen_noisy_views_recover_the_bone_lengths_within_1cm(seed):
    still, obs, weights = _calibration_frames("stand", seed)
    result = calibrate(obs, weights)
    err = np.abs(result.bone_lengths_m - bone_lengths(still))
    assert result.converged, result.reason
    assert err.mean() < 0.01
    assert err.max() < 0.025


@pytest.mark.shared_data
def test_calibration_of_a_cmu_subject(cmu_dir):
    still, obs, weights = _calibration_frames(str(cmu_dir / "07_05.amc"), 0)
    result = calibrate(obs, weights)
    assert np.abs(result.bone_lengths_m - bone_lengths(still)).mean() < 0.01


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
