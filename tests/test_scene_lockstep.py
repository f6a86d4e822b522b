"""Obstacles in the simulation: the camera loses the joints a tree hides, and a lockstep episode crashes into a
tree the daemon does not know of and keeps its margin from one it does."""

from __future__ import annotations

import asyncio

import numpy as np

import config
from core.camera import Intrinsics, camera_looking_at
from core.scene import Scene
from sim_bridge.observe import ObservationNoise, simulate_observations

# On the daemon's calibration orbit of the default config (radius 7 m around the subject at (7, 0), from home).
TREE = {"north_m": 0.6, "east_m": -3.6, "radius_m": 0.3, "height_m": 8.0}
TREE_SCENE = Scene(cylinders=[[0.6, -3.6, 0.3, 8.0]])


def _standing(n: int) -> np.ndarray:
    joints = np.zeros((n, 15, 3))
    joints[:, :, 0] = 10.0
    joints[:, :, 1] = np.linspace(-0.3, 0.3, 15)
    joints[:, :, 2] = -np.linspace(0.1, 1.7, 15)
    return joints


def test_the_joints_a_tree_hides_get_zero_confidence_and_nothing_else_changes():
    n = 6
    joints = _standing(n)
    positions = np.column_stack([np.zeros(n), np.linspace(-1.0, 1.0, n), np.full(n, -1.5)])
    cameras = camera_looking_at(positions, joints[:, 14])
    tree = Scene(cylinders=[[5.0, 0.0, 0.2, 8.0]])
    noise = ObservationNoise()
    open_field = simulate_observations(joints, cameras, Intrinsics(), noise, np.random.default_rng(1), np.arange(n) * 0.2)
    unchanged = simulate_observations(joints, cameras, Intrinsics(), noise, np.random.default_rng(1), np.arange(n) * 0.2,
                                      scene=Scene())
    among = simulate_observations(joints, cameras, Intrinsics(), noise, np.random.default_rng(1), np.arange(n) * 0.2, scene=tree)
    hidden = tree.sight_blocked(positions[:, None, :], joints)
    assert 0 < hidden.sum() < hidden.size
    for a, b, c, h in zip(open_field, unchanged, among, hidden):
        assert np.array_equal(a.confidence, b.confidence) and np.array_equal(a.keypoints_px, b.keypoints_px)
        assert np.array_equal(c.confidence, np.where(h, 0.0, a.confidence))
        assert np.array_equal(c.keypoints_px, a.keypoints_px)


def _fly(daemon_knows_the_tree: bool):
    from activemocap.lockstep import make_episode, run_episode
    from service.daemon.settings import DaemonSettings

    overrides = {"mission.capture_frames": 5, "daemon.online_refit": False}
    if daemon_knows_the_tree:
        overrides["scene.cylinders"] = [TREE]
    cfg = config.load(overrides=overrides)
    settings = DaemonSettings.from_config(cfg)
    episode = make_episode(cfg, settings, motion="walk", still_s=30.0, seed=0, world_scene=TREE_SCENE)
    track: list[np.ndarray] = []
    episode.sim.on_capture(lambda capture: track.append(np.asarray(capture.vehicle.position_m)))
    result = asyncio.run(run_episode(episode, max_time_s=120.0))
    return result, episode.sim.collision, np.array(track)


def test_a_tree_on_the_calibration_orbit_is_hit_without_the_margin_and_missed_with_it():
    _, collision, track = _fly(daemon_knows_the_tree=False)
    assert collision is not None  # the episode ended there
    assert TREE_SCENE.signed_distance(collision[1]) < 0.3
    result, collision, track = _fly(daemon_knows_the_tree=True)
    assert collision is None and result.outcome == "completed"
    # The margin is 1 m; the vehicle's lag behind its setpoints eats part of it, never down to its body radius.
    assert TREE_SCENE.signed_distance(track).min() > 0.5


def test_eval_flight_among_the_park_trees_reports_collisions_and_occlusion(tmp_path, capsys):
    import json

    from activemocap.cli import main

    import logging

    out = tmp_path / "park"
    levels = {name: logging.getLogger(name).level for name in ("activemocap.daemon", "activemocap.setpoints")}
    assert main(["eval", "flight", "--motion", "walk", "--policies", "active", "--frames", "20", "--scene", "park",
                 "--out", str(out), "--no-progress", "--no-plots"]) == 0
    # It quiets the daemon's loggers for its run only: the docs-commands PX4 test reads their INFO lines afterwards.
    assert {name: logging.getLogger(name).level for name in levels} == levels
    printed = capsys.readouterr().out
    (episode,) = json.loads((out / "results.json").read_text())["episodes"]
    assert episode["obstacles"] == 28 and episode["collisions"] == 0 and episode["outcome"] == "completed"
    assert 0.0 <= episode["occluded_fraction"] < 1.0 and episode["min_obstacle_distance_m"] > 0.3
    assert "### Among obstacles (28 in the scene)" in printed


def test_a_scene_that_is_neither_a_name_nor_a_file_is_a_one_line_error(tmp_path, capsys):
    from activemocap.cli import main

    assert main(["eval", "flight", "--motion", "walk", "--scene", "forest", "--out", str(tmp_path)]) == 2
    assert "--scene: 'forest' is neither a procedural scene (park, street, grove, hedge) nor a scene file" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"boxes": [{"north_m": 1}]}')
    assert main(["eval", "flight", "--motion", "walk", "--scene", str(bad), "--out", str(tmp_path)]) == 2
    assert f"{bad}.boxes[0]: missing" in capsys.readouterr().err


def test_the_emulator_worlds_bridge_films_no_more_from_a_vehicle_that_hit_a_tree():
    import math

    from core.messages import Keys
    from sim_bridge.bridge import Bridge, BridgeCounters, run_bridges
    from sim_bridge.lockstep import HoverVehicle
    from sim_bridge.world import World, load_clip

    clip = load_clip("walk", rate_hz=20.0, still_s=0.0, subject_position_m=(7.0, 0.0), subject_heading_rad=math.pi)

    class StubBridge(Bridge):
        def __init__(self, world):
            self.world, self.keys, self.mission = world, Keys("test/stub"), None
            self.counters, self.motion_started_s, self.captures = BridgeCounters(), None, []

        def publish_capture(self, capture):
            self.captures.append(capture)

        def publish_health(self, now_s, force=False):
            pass

    tree = Scene(cylinders=[[0.0, 0.1, 0.3, 8.0]])
    bridges = [StubBridge(World(clip, noise=ObservationNoise(), gimbal="fixed", scene=tree)) for _ in range(2)]
    vehicles = [HoverVehicle((0.0, 0.0, -2.0)), HoverVehicle((0.0, -5.0, -2.0))]  # in the tree, clear of it
    counters = asyncio.run(run_bridges(list(zip(bridges, vehicles)), rate_hz=20.0, max_frames=4))
    assert counters[0].as_dict()["vehicle.crashed"] == 1 and not bridges[0].captures
    assert "vehicle.crashed" not in counters[1].as_dict() and len(bridges[1].captures) == 4


def test_a_team_among_obstacles_is_refused_not_flown_in_an_open_field(tmp_path, capsys):
    from activemocap.cli import main

    code = main(["eval", "flight", "--motion", "walk", "--drones", "2", "--policies", "coordinated", "--scene", "park",
                 "--frames", "3", "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 2
    assert "team episodes among obstacles are not supported" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_rotation_through_the_grove_stops_short_of_the_trunks_its_lag_would_reach():
    """The envelope keeps the flight model's stopping distance clear and brakes a coasting vehicle: with only the
    horizon's path and a constant-deceleration bound, this orbit (walk, rotation-ccw, seed 1) flew into a trunk
    at 34 s, its vehicle coasting on at 2.4 m/s behind a hover command."""
    from activemocap.experiments import flight

    cfg = config.load().with_overrides({"scene.procedural": "grove"})
    exp = flight.FlightExperimentSettings.from_config(cfg)
    result = flight.run_episode("walk", "rotation-ccw", 1, exp, cfg)
    assert result.outcome == "completed" and result.collisions == 0
    assert result.min_obstacle_distance_m > cfg.get_key("scene.body_radius_m") + 0.1
