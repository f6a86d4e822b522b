"""Fitting the observation model: frames drawn from a known table give that table back (no detector needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from activemocap import observation_fit as of
from core.camera import CameraPose, Intrinsics, camera_looking_at, project, world_to_camera
from core.skeleton import NUM_JOINTS, PELVIS
from sim_bridge.observe import ObservationNoise, simulate_observations
from tests.test_observation_model import camera_at, hand_model, stand_pose


def drawn_samples(model, frames_per_view: int = 150, seed: int = 0) -> of.Samples:
    """Frames of a standing subject from views in every cell of ``model`` (4 and 8 m, 0 and 0.3 rad up, 8 bearings)."""
    pose = stand_pose()
    positions = [camera_at(pose, b, d, e) for d in (4.0, 8.0) for e in (0.0, 0.3)
                 for b in np.arange(8) * math.pi / 4 + 0.1]
    pos = np.repeat(np.array(positions), frames_per_view, axis=0)
    cams = camera_looking_at(pos, np.broadcast_to(pose[PELVIS], pos.shape))
    n = len(pos)
    joints = np.broadcast_to(pose, (n, NUM_JOINTS, 3))
    obs = simulate_observations(joints, cams, Intrinsics(), ObservationNoise(model=model), np.random.default_rng(seed),
                                np.arange(n) * 0.2)
    return of.Samples(orbit=np.zeros(n, dtype=int), camera_position_m=pos, joints_m=np.array(joints),
                      truth_px=project(joints, cams, Intrinsics()),
                      truth_lift_m=world_to_camera(joints - pose[PELVIS], CameraPose(np.zeros((n, 3)), cams.rotation)),
                      keypoints_px=np.stack([o.keypoints_px for o in obs]), confidence=np.stack([o.confidence for o in obs]),
                      lift_m=np.stack([o.lift_m for o in obs]), lift_confidence=np.stack([o.lift_confidence for o in obs]),
                      rate_hz=5.0)


def test_fit_recovers_the_table_the_frames_were_drawn_from(tmp_path):
    swap = np.zeros((2, 2, 4))
    swap[:, :, 0], swap[:, :, 2] = 0.2, 0.1  # in front and behind, where a swap shows (from the side both sides overlap)
    model = hand_model(std_2d_px=hand_model().std_2d_px / 20.0, swap=swap, frame_miss=np.full((2, 2, 4), 0.1),
                       confidence=np.full((2, 2, 4, NUM_JOINTS), 0.7), std_3d_m=np.full((2, 2, 4, NUM_JOINTS), 0.04))
    samples = drawn_samples(model)
    path = tmp_path / "s.npz"
    samples.save(path)
    fitted = of.fit(of.Samples.load(path), distance_edges_m=model.distance_edges_m,
                    elevation_edges_rad=model.elevation_edges_rad, yaw_edges_rad=model.yaw_edges_rad, prior_frames=0.0)
    assert fitted.shape == model.shape and np.all(fitted.frames > 200)
    np.testing.assert_allclose(fitted.frame_miss, model.frame_miss, atol=0.05)
    np.testing.assert_allclose(fitted.swap, model.swap, atol=0.06)
    np.testing.assert_allclose(fitted.std_2d_px[..., :PELVIS], model.std_2d_px[..., :PELVIS], rtol=0.15)
    np.testing.assert_allclose(fitted.confidence, 0.7, atol=1e-9)
    np.testing.assert_allclose(np.median(fitted.std_3d_m[..., :PELVIS]), 0.04, rtol=0.1)
    assert fitted.correlation_s < 0.1  # white noise
    assert "front" in of.view_table(fitted)


def test_samples_concatenate_numbers_the_orbits_on():
    model = hand_model()
    a = drawn_samples(model, frames_per_view=2)
    both = of.Samples.concatenate([a, a])
    assert len(both.orbit) == 2 * len(a.orbit) and set(np.unique(both.orbit)) == {0, 1}


@pytest.mark.parametrize("argv, message", [
    (["--out", "m.txt"], "must end in .json"),
    (["--out", "m.json", "--frames", "3"], "--frames"),
    (["--out", "m.json", "--from-samples", "/nowhere.npz"], "no such file"),
])
def test_the_command_refuses_bad_arguments(tmp_path, monkeypatch, capsys, argv, message):
    from activemocap.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["fit", "observation-model", *argv]) == 2
    assert message in capsys.readouterr().err


def test_the_command_refits_saved_samples(tmp_path, capsys):
    from activemocap.cli import main
    from core.observation_model import load_observation_model

    drawn_samples(hand_model(), frames_per_view=20).save(tmp_path / "s.npz")
    out = tmp_path / "m.json"
    assert main(["fit", "observation-model", "--out", str(out), "--from-samples", str(tmp_path / "s.npz")]) == 0
    assert load_observation_model(out).frames.sum() > 0
    assert "found in" in (tmp_path / "m.md").read_text()
