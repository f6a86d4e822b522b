"""The learned observation model: its file, its lookup by view, the simulation drawing from it, the planner's weights."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from core.camera import CameraPose, Intrinsics, camera_looking_at, project
from core.observation_model import (DEFAULT_MODEL_FILE, MIRROR, ObservationModel, ObservationModelError,
                                    load_observation_model, view_of)
from core.skeleton import NUM_JOINTS, PELVIS
from sim_bridge.observe import ObservationNoise, simulate_observations


def stand_pose() -> np.ndarray:
    """A standing subject at the origin facing north (its right towards east), pelvis 1 m up."""
    from sim_bridge.motion import load_motion

    joints = load_motion("stand", rate_hz=5.0, position_m=(0.0, 0.0), heading_rad=0.0, num_frames=1).joints_m[0]
    return np.asarray(joints)


def hand_model(**over) -> ObservationModel:
    """2 distance bins (edge 6 m) x 2 elevation bins (edge 0.2 rad) x 4 yaw bins (front, right, back, left): every cell's
    pixel spread is 1 + 100 d + 10 e + y (and its frame miss (that) / 1000), so a cell can be read back from its value."""
    d, e, y = np.meshgrid(np.arange(2), np.arange(2), np.arange(4), indexing="ij")
    code = 1.0 + 100 * d + 10 * e + y
    fields = dict(distance_edges_m=[6.0], elevation_edges_rad=[0.2],
                  yaw_edges_rad=[-math.pi / 4, math.pi / 4, 3 * math.pi / 4, 5 * math.pi / 4],
                  std_2d_px=np.repeat(code[..., None], NUM_JOINTS, axis=-1), joint_miss=np.zeros((2, 2, 4, NUM_JOINTS)),
                  frame_miss=code / 1000.0, swap=np.zeros((2, 2, 4)), confidence=np.ones((2, 2, 4, NUM_JOINTS)),
                  std_3d_m=np.full((2, 2, 4, NUM_JOINTS), 0.05), frames=np.full((2, 2, 4), 10.0), correlation_s=0.3)
    fields.update(over)
    return ObservationModel(**fields)


def camera_at(pose: np.ndarray, bearing_rad: float, distance_m: float, elevation_rad: float) -> np.ndarray:
    pelvis = pose[PELVIS]
    return pelvis + distance_m * np.array([math.cos(elevation_rad) * math.cos(bearing_rad),
                                           math.cos(elevation_rad) * math.sin(bearing_rad), -math.sin(elevation_rad)])


def test_view_of_a_subject_facing_north():
    pose = stand_pose()
    for bearing, yaw in ((0.0, 0.0), (math.pi / 2, math.pi / 2), (math.pi, -math.pi), (-math.pi / 2, -math.pi / 2)):
        d, e, y = view_of(camera_at(pose, bearing, 7.0, 0.3), pose)
        assert float(d) == pytest.approx(7.0)
        assert float(e) == pytest.approx(0.3)
        assert math.cos(float(y) - yaw) == pytest.approx(1.0, abs=1e-3)  # 0 in front, +pi/2 on its right (east)


def test_file_round_trip_and_lookup_on_a_hand_made_table(tmp_path):
    model = hand_model()
    path = tmp_path / "m.json"
    path.write_text(model.to_json({"how": "by hand"}))
    loaded = load_observation_model(path)
    np.testing.assert_array_equal(loaded.std_2d_px, model.std_2d_px)
    assert loaded.correlation_s == 0.3 and loaded.source == str(path)
    pose = stand_pose()
    # (bearing, distance, elevation) -> the cell (d, e, y) it must read
    views = [((0.0, 4.0, 0.0), (0, 0, 0)), ((math.pi / 2, 4.0, 0.0), (0, 0, 1)), ((math.pi, 8.0, 0.0), (1, 0, 2)),
             ((-math.pi / 2, 8.0, 0.5), (1, 1, 3)), ((0.6, 20.0, 1.2), (1, 1, 0)), ((-2.0, 5.9, 0.19), (0, 0, 3))]
    cams = np.array([camera_at(pose, *v) for v, _ in views])
    errors = loaded.lookup(cams, np.broadcast_to(pose, (len(views), NUM_JOINTS, 3)))  # vectorised over the views
    for i, (_, (d, e, y)) in enumerate(views):
        np.testing.assert_array_equal(errors.std_2d_px[i], 1 + 100 * d + 10 * e + y)
        assert errors.frame_miss[i] == pytest.approx((1 + 100 * d + 10 * e + y) / 1000)
    np.testing.assert_allclose(errors.miss, errors.frame_miss[:, None] * np.ones(NUM_JOINTS))


def test_the_shipped_model_loads():
    model = load_observation_model(DEFAULT_MODEL_FILE)
    assert model.frames.sum() > 100
    assert np.all(model.std_2d_px > 0) and np.all(model.miss <= 1)


@pytest.mark.parametrize("edit, field", [
    (lambda b: b.pop("swap"), "swap: missing"),
    (lambda b: b.update(std_2d_px=b["std_2d_px"][:1]), "std_2d_px: expected shape"),
    (lambda b: b.update(frame_miss=[[[1.5] * 4] * 2] * 2), "frame_miss: values must lie in"),
    (lambda b: b.update(distance_edges_m=[6.0, 5.0]), "distance_edges_m"),
    (lambda b: b.update(schema="other"), "schema"),
    (lambda b: b.update(correlation_s=-1), "correlation_s"),
])
def test_a_bad_file_names_the_file_and_the_field(tmp_path, edit, field):
    body = json.loads(hand_model().to_json())
    edit(body)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(body))
    with pytest.raises(ObservationModelError) as info:
        load_observation_model(path)
    assert str(path) in str(info.value) and field in str(info.value)


def test_a_missing_or_unreadable_file_is_a_clear_error(tmp_path):
    with pytest.raises(ObservationModelError, match="no such observation model file"):
        load_observation_model(tmp_path / "none.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(ObservationModelError, match="x.json: not a readable JSON"):
        load_observation_model(tmp_path / "x.json")


def test_learned_simulation_draws_misses_swaps_and_spreads_at_the_tables_rates():
    frame_miss, swap, joint_miss, std = 0.2, 0.3, 0.1, 4.0
    model = hand_model(std_2d_px=np.full((2, 2, 4, NUM_JOINTS), std), frame_miss=np.full((2, 2, 4), frame_miss),
                       swap=np.full((2, 2, 4), swap), joint_miss=np.full((2, 2, 4, NUM_JOINTS), joint_miss),
                       confidence=np.full((2, 2, 4, NUM_JOINTS), 0.8), correlation_s=0.0)
    noise = ObservationNoise(model=model)
    pose = stand_pose()
    n = 3000
    cam = camera_looking_at(camera_at(pose, 0.0, 7.0, 0.1), pose[PELVIS])
    cams = CameraPose(np.broadcast_to(cam.position_m, (n, 3)), np.broadcast_to(cam.rotation, (n, 3, 3)))
    obs = simulate_observations(np.broadcast_to(pose, (n, NUM_JOINTS, 3)), cams, Intrinsics(), noise,
                                np.random.default_rng(3), np.arange(n) * 0.2)
    conf = np.stack([o.confidence for o in obs])
    found = conf.any(axis=1)
    assert 1 - found.mean() == pytest.approx(frame_miss, abs=0.03)
    assert np.all(np.stack([o.lift_confidence for o in obs])[~found] == 0)
    assert (conf[found] == 0).mean() == pytest.approx(joint_miss, abs=0.02)
    assert set(np.unique(conf[found])) == {0.0, 0.8}
    truth = project(pose, cam, Intrinsics())
    kp = np.stack([o.keypoints_px for o in obs])[found]
    err = np.linalg.norm(kp - truth, axis=-1).mean(axis=1)
    err_swapped = np.linalg.norm(kp[:, MIRROR] - truth, axis=-1).mean(axis=1)
    swapped = err_swapped < err
    assert swapped.mean() == pytest.approx(swap, abs=0.04)
    straight = kp[~swapped] - truth
    assert straight.std() == pytest.approx(std, rel=0.05)
    again = simulate_observations(np.broadcast_to(pose, (n, NUM_JOINTS, 3)), cams, Intrinsics(), noise,
                                  np.random.default_rng(3), np.arange(n) * 0.2)
    assert all(np.array_equal(a.keypoints_px, b.keypoints_px) and np.array_equal(a.confidence, b.confidence)
               for a, b in zip(obs, again))


def test_observation_config_picks_the_model():
    import config

    cfg = config.load()
    assert ObservationNoise.from_config(cfg.section("observation")).model is None  # the default stays Gaussian
    learned = ObservationNoise.from_config(config.load(overrides={"observation.model": "learned"}).section("observation"))
    assert learned.model is not None and learned.correlation_s == learned.model.correlation_s
    with pytest.raises(config.ConfigError, match="observation.model"):
        config.load(overrides={"observation.model": "learnt"})
    with pytest.raises(ObservationModelError, match="nowhere.json"):
        ObservationNoise.from_config(config.load(overrides={"observation.model": "learned",
                                                            "observation.model_file": "/nowhere.json"}).section("observation"))


def test_the_default_lockstep_figure_is_unchanged_and_learned_changes_it():
    from dataclasses import replace

    import config
    from activemocap.experiments import flight

    cfg = config.load()
    exp = flight.FlightExperimentSettings.from_config(cfg)
    assert flight.run_episode("walk", "active", 0, exp, cfg).mean_error_m == 0.048280076301549096
    short = replace(exp, frames=12)
    learned = config.load(overrides={"observation.model": "learned"})
    assert (flight.run_episode("walk", "active", 0, short, learned).mean_error_m
            != flight.run_episode("walk", "active", 0, short, cfg).mean_error_m)
