"""The scene in the recording and the viewer: the obstacles, the joints they hide (apart from those out of
frame) and the chosen views, from a few hand-made frames, and from the daemon's own recording."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from core.camera import Intrinsics, camera_looking_at
from core.messages import (FusedPoseMsg, GroundTruthMsg, Keys, ObservationMsg, PlanMsg, SceneMsg, WindowMsg)
from core.scene import Scene
from service.recording.mcap_file import McapRecorder
from service.recording.views import chosen_view, hidden_joints
from tests.test_recording import check_every_record, read_back

PREFIX = "test/scene"
INTRINSICS = Intrinsics(640, 480, 400.0, 320.0, 240.0)
# A trunk 4 m in front of a camera at the origin looking north at a person 8 m away: every joint hidden.
TRUNK = [4.0, 0.0, 0.6, 8.0]
SCENE = Scene(cylinders=[TRUNK], boxes=[[-5.0, 12.0, 6.0, 3.0, 0.4, 5.0]],
              no_fly=([[-20.0, -20.0], [-15.0, -20.0], [-17.0, -15.0]],))


def _person() -> np.ndarray:
    joints = np.zeros((15, 3))
    joints[:, 0] = 8.0
    joints[:, 1] = np.linspace(-0.25, 0.25, 15)
    joints[:, 2] = -np.linspace(0.1, 1.7, 15)
    return joints


CAMERAS = [camera_looking_at([0.0, 0.0, -1.0], [8.0, 0.0, -1.0]),     # behind the trunk: all 15 occluded
           camera_looking_at([8.0, -6.0, -1.0], [8.0, 0.0, -1.0]),    # from the side: nothing in the way
           camera_looking_at([0.0, 0.0, -1.0], [8.0, 0.0, -5.6])]     # behind the trunk, looking up: the feet out of frame


def _frames(keys: Keys):
    """(key, message) of three frames of a flight among SCENE, each with its truth, observation, fused pose,
    plan (two candidates, the second chosen) and window."""
    out = [(keys.scene, SceneMsg.from_scene(SCENE, 0.0, "test"))]
    person = _person()
    for i, cam in enumerate(CAMERAS):
        t = 0.2 * (i + 1)
        hidden = SCENE.sight_blocked(cam.position_m[None], person)
        out += [
            (keys.observation, ObservationMsg(i, t, np.full((15, 2), 100.0), (~hidden).astype(float), np.zeros((15, 3)),
                                              np.ones(15), INTRINSICS, cam, "test")),
            (keys.ground_truth, GroundTruthMsg(i, t, person, cam, cam.position_m, 0.0, 0.0)),
            (keys.fused_pose, FusedPoseMsg(i, t, person + 0.01)),
            (keys.plan, PlanMsg(i, t, ["a", "b"], np.array([[[1.0, 0.0, -2.0], [2.0, 0.0, -2.0]],
                                                            [[0.0, -1.0, -2.0], [0.0, -3.0, -2.0]]]),
                                np.array([2.0, 1.0]), np.array([True, True]), 1, "active")),
            (keys.window, WindowMsg(i, t, np.array([t, t + 0.2]), np.stack([person, person + 0.1]), 0, np.zeros(3), 0.0)),
        ]
    return out


def test_the_hidden_joints_are_the_occluded_ones_apart_from_those_out_of_frame():
    person = _person()
    behind, side, away = (hidden_joints(SCENE, person, cam, INTRINSICS) for cam in CAMERAS)
    assert behind.occluded.all() and not behind.out_of_frame.any()
    assert not side.occluded.any() and not side.out_of_frame.any()
    assert away.occluded.all() and 0 < away.out_of_frame.sum() < 15
    assert not hidden_joints(None, person, CAMERAS[0], INTRINSICS).occluded.any()
    view = chosen_view(np.array([[[0.0, 0.0, -2.0], [0.0, -3.0, -2.0]]]), 0, person[14])
    assert np.allclose(view.position_m, [0.0, -3.0, -2.0])
    axis = view.rotation[:, 2]  # the optical axis points at the target
    assert np.allclose(axis, (person[14] - view.position_m) / np.linalg.norm(person[14] - view.position_m))
    assert chosen_view(np.zeros((1, 2, 3)), -1, person[14]) is None


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "flight.mcap"
    with McapRecorder(path, PREFIX) as recorder:
        for key, msg in _frames(Keys(PREFIX)):
            recorder.write(key, msg)
    return path


def test_the_recording_shows_the_obstacles_the_occluded_joints_and_the_chosen_view(recorded):
    keys = Keys(PREFIX)
    topics = read_back(recorded)
    decoded = check_every_record(topics)
    assert decoded[keys.scene][0]["cylinders"] == [TRUNK]
    obstacles = decoded[keys.scene + "/obstacles"][0].entities[0]
    assert topics[keys.scene + "/obstacles"][0].name == "foxglove.SceneUpdate"
    (trunk,) = obstacles.cylinders
    assert [trunk.pose.position.x, trunk.pose.position.y, trunk.pose.position.z] == [4.0, 0.0, -4.0]
    assert [trunk.size.x, trunk.size.y, trunk.size.z] == pytest.approx([1.2, 1.2, 8.0])
    (building,) = obstacles.cubes
    assert [building.size.x, building.size.y, building.size.z] == [6.0, 3.0, 5.0]
    assert len(obstacles.lines) == 1 and len(obstacles.lines[0].points) == 6  # the no-fly walls
    # Frame 0: the trunk hides all 15 joints; frame 1: none; frame 2: all, some of them out of frame too.
    occluded = [u.entities[0] for u in decoded[keys.ground_truth + "/occluded"]]
    assert [len(e.spheres) for e in occluded] == [15, 0, 15]
    assert len(occluded[0].lines[0].points) == 30  # camera -> joint, per joint
    marks = [len(a.points[0].points) for a in decoded[keys.ground_truth + "/occluded_annotations"]]
    assert marks[:2] == [15, 0] and 0 < marks[2] < 15
    # The chosen view: a frustum (8 segments) at the end of the chosen path, one per plan.
    views = decoded[keys.window + "/chosen_view"]
    assert len(views) == 3
    points = views[0].entities[0].lines[0].points
    assert len(points) == 16 and [points[0].x, points[0].y, points[0].z] == [0.0, -3.0, -2.0]


def _static_and_temporal(path):
    from rerun.chunk import RrdReader

    static, rows = set(), {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return static, rows


@pytest.mark.optional
def test_view_save_has_the_obstacles_the_occluded_joints_and_the_chosen_views(recorded, tmp_path, capsys):
    pytest.importorskip("rerun")
    from activemocap.cli import main

    out = tmp_path / "scene.rrd"
    assert main(["view", str(recorded), "--save", str(out)]) == 0
    static, rows = _static_and_temporal(out)
    assert {"/world/scene/cylinders", "/world/scene/boxes", "/world/scene/no_fly"} <= static, sorted(static)
    for entity in ("/world/occluded", "/world/occluded/sight", "/world/camera/image/occluded",
                   "/plots/hidden_joints/occluded", "/plots/hidden_joints/out_of_frame"):
        assert rows.get(entity) == 3, (entity, rows.get(entity))
    assert rows.get("/world/chosen_view", 0) >= 3 and rows.get("/world/chosen_views") == 3
    # The same frames in an open field: the counts, nothing drawn.
    bare = tmp_path / "bare.mcap"
    with McapRecorder(bare, PREFIX) as recorder:
        for key, msg in _frames(Keys(PREFIX))[1:]:
            recorder.write(key, msg)
    assert main(["view", str(bare), "--save", str(tmp_path / "bare.rrd")]) == 0
    static, rows = _static_and_temporal(tmp_path / "bare.rrd")
    assert not [e for e in set(rows) | static if e.startswith(("/world/scene", "/world/occluded", "/world/camera/image/occluded"))]
    assert rows.get("/plots/hidden_joints/occluded") == 3 and rows.get("/plots/hidden_joints/out_of_frame") == 3
    assert not [t for t in read_back(bare) if t.endswith(("/occluded", "/occluded_annotations", "/obstacles"))]


def test_the_daemon_publishes_its_scene_into_its_recording(tmp_path):
    """A lockstep capture among two trees with ``daemon.record_mcap``: the scene on its key, its obstacles on Foxglove's."""
    import config
    from activemocap.lockstep import make_episode, run_episode
    from service.daemon.settings import DaemonSettings

    trees = [{"north_m": 20.0, "east_m": 15.0, "radius_m": 0.3, "height_m": 8.0},
             {"north_m": -15.0, "east_m": 10.0, "radius_m": 0.2, "height_m": 6.0}]
    cfg = config.load(overrides={"mission.capture_frames": 2, "mission.calibration": "skip", "daemon.online_refit": False,
                                 "daemon.flight_log_dir": str(tmp_path), "daemon.record_mcap": True,
                                 "zenoh.key_prefix": PREFIX, "scene.cylinders": trees})
    settings = DaemonSettings.from_config(cfg)
    ep = make_episode(cfg, settings, still_s=20.0, flight_log_path=tmp_path / "flight.csv")
    assert asyncio.run(run_episode(ep, max_time_s=100.0)).outcome == "completed"
    keys = Keys(PREFIX)
    decoded = check_every_record(read_back(tmp_path / "flight.mcap"))
    assert len(decoded[keys.scene]) == ep.daemon.outputs.counters()["published.scene"] >= 1
    assert np.allclose(decoded[keys.scene][0]["cylinders"], [[20.0, 15.0, 0.3, 8.0], [-15.0, 10.0, 0.2, 6.0]])
    assert len(decoded[keys.scene + "/obstacles"][-1].entities[0].cylinders) == 2
