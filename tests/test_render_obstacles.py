"""The obstacles in the rendered frames: the solids the occlusion test uses, at the depth a ray march finds, hiding
the subject (human and capsule figure) only when they stand in front of it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.camera import Intrinsics, camera_looking_at, project
from core.scene import Scene
from core.skeleton import PELVIS
from sim_bridge.motion import load_motion
from sim_bridge.render import background, render_frame
from sim_bridge.render_human import HumanScene
from sim_bridge.render_obstacles import obstacle_layer

cv2 = pytest.importorskip("cv2")

K = Intrinsics(320, 240, 250.0)


@pytest.fixture(scope="module")
def walk():
    return load_motion("walk", rate_hz=5.0, position_m=(0.0, 0.0), heading_rad=0.0, seed=1)


@pytest.fixture(scope="module")
def human(walk):
    return HumanScene(walk.joints_m, seed=2, grid=False)


def _view(walk):
    """The walker's joints, a camera 6 m south-west of them 1.5 m up, and a point on the line of sight ``s`` m from the camera."""
    joints = walk.joints_m[7]
    pelvis = joints[PELVIS]
    eye = pelvis + np.array([-6.0 * math.cos(0.6), -6.0 * math.sin(0.6), -0.6])
    camera = camera_looking_at(eye, pelvis)
    direction = (pelvis - eye) / np.linalg.norm(pelvis - eye)
    return joints, camera, lambda s: eye + s * direction


def _trunk(at_m, radius_m: float = 0.7) -> Scene:
    return Scene(cylinders=[[at_m[0], at_m[1], radius_m, 8.0]])


def test_the_layer_is_the_scenes_solids_at_the_depth_a_ray_march_finds():
    camera = camera_looking_at(np.array([0.0, 0.0, -2.0]), np.array([10.0, 3.0, -1.0]))
    scene = Scene(cylinders=[[8.0, 1.0, 0.5, 4.0], [12.0, 5.0, 0.3, 9.0]], boxes=[[15.0, -2.0, 6.0, 3.0, 0.5, 5.0]])
    colour, depth = obstacle_layer(scene, camera, K)
    assert 0.05 < np.isfinite(depth).mean() < 0.9
    rng = np.random.default_rng(0)
    v, u = rng.integers(0, K.height_px, 120), rng.integers(0, K.width_px, 120)
    rays = np.column_stack([(u + 0.5 - K.cx_px) / K.focal_px, (v + 0.5 - K.cy_px) / K.focal_px, np.ones(120)])
    steps = np.arange(0.0, 25.0, 0.004)  # camera-frame depth
    points = camera.position_m + steps[:, None, None] * (rays @ camera.rotation.T)[None]
    inside = scene.signed_distance(points) <= 0.0
    marched = np.where(inside.any(axis=0), steps[np.argmax(inside, axis=0)], np.inf)
    hit = np.isfinite(marched)
    assert hit.sum() > 12 and np.array_equal(hit, np.isfinite(depth[v, u]))
    assert np.allclose(depth[v, u][hit], marched[hit], atol=0.005)
    assert not colour[~np.isfinite(depth)].any()


@pytest.mark.parametrize("style", ["human", "capsule"])
def test_a_trunk_in_front_covers_the_joints_and_one_behind_does_not(human, walk, style):
    joints, camera, along = _view(walk)

    def render(obstacles):
        if style == "human":
            return human.render(joints, camera, K, obstacles)
        return render_frame(joints, camera, K, obstacles=obstacles)

    px = np.floor(project(joints, camera, K)).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < K.width_px) & (px[:, 1] >= 0) & (px[:, 1] < K.height_px)
    assert inside.all()
    bare = render(None)
    assert np.array_equal(bare, render(Scene()))
    # 3 m from the camera, between it and the walker: every joint hidden (the occlusion test says so too),
    # every joint's pixel the trunk's.
    front = _trunk(along(3.0)[:2])
    assert front.sight_blocked(camera.position_m[None], joints).all()
    covered = render(front)
    colour, depth = obstacle_layer(front, camera, K)
    assert np.isfinite(depth[px[:, 1], px[:, 0]]).all()
    assert np.array_equal(covered[px[:, 1], px[:, 0]], colour[px[:, 1], px[:, 0]])
    assert not np.array_equal(covered[px[:, 1], px[:, 0]], bare[px[:, 1], px[:, 0]])
    # 3 m behind the walker: drawn (it shows in the frame) but the body stays in front of it.
    back = _trunk(along(9.0)[:2])
    assert not back.sight_blocked(camera.position_m[None], joints).any()
    behind = render(back)
    assert np.any(behind != bare)
    on_body = np.any(bare[px[:, 1], px[:, 0]] != background(camera, K)[px[:, 1], px[:, 0]], axis=-1)
    assert on_body.sum() >= 12
    assert np.array_equal(behind[px[:, 1], px[:, 0]][on_body], bare[px[:, 1], px[:, 0]][on_body])
    # Without the depth test the same trunk would paint over the body.
    _, back_depth = obstacle_layer(back, camera, K)
    assert np.isfinite(back_depth[px[:, 1], px[:, 0]][on_body]).sum() >= 6


@pytest.mark.parametrize("style", ["human", "capsule"])
def test_the_bridge_frames_draw_its_worlds_obstacles(style):
    """``sim --render human|capsule`` with a scene: the published frame is the render among the world's obstacles."""
    from core.messages import FrameMsg, Keys
    from sim_bridge.bridge import Bridge
    from sim_bridge.render_human import scene_for_world
    from sim_bridge.world import VehiclePose, World
    from tests.support.bridge import small_world
    from tests.test_render_human import _FakeSession

    base = small_world(still_s=0.0, rate_hz=5.0)
    pelvis = base.subject_at(0.4)[PELVIS]
    trunk = Scene(cylinders=[[0.5 * pelvis[0], 0.5 * pelvis[1], 0.6, 8.0]])  # halfway between home and the walker
    world = World(base.clip, still_s=0.0, intrinsics=base.intrinsics, noise=base.noise, scene=trunk)
    human = scene_for_world(world) if style == "human" else None
    session = _FakeSession()
    keys = Keys("test/obstacles")
    bridge = Bridge(session, keys, world, render=True, scene=human, jpeg_quality=95)
    capture = world.capture(0, 0.4, VehiclePose(time_s=0.4, position_m=np.array([0.0, 0.0, -1.5]), yaw_rad=0.0))
    assert not capture.observation.confidence.any()  # the trunk hides every joint
    bridge.publish_capture(capture)
    assert bridge.counters.render_errors == 0 and bridge.counters.rendered == 1
    (payload, attachment), = [(p, a) for k, p, a in session.sent if k == keys.frame]
    image = cv2.imdecode(np.frombuffer(FrameMsg.from_sample(payload, attachment).image, np.uint8), cv2.IMREAD_COLOR)
    colour, depth = obstacle_layer(trunk, capture.camera, world.intrinsics)
    px = np.floor(project(capture.joints_m, capture.camera, world.intrinsics)).astype(int)
    assert np.isfinite(depth[px[:, 1], px[:, 0]]).all()
    assert np.abs(image[px[:, 1], px[:, 0]].astype(int) - colour[px[:, 1], px[:, 0]].astype(int)).max() < 12  # a JPEG of it


def test_casting_only_within_each_obstacles_projected_hull_loses_no_pixel(monkeypatch):
    from core.scene import procedural_scene
    from sim_bridge import render_obstacles

    street = procedural_scene("street", seed=0)
    camera = camera_looking_at(np.array([3.0, 2.0, -2.0]), np.array([-4.0, 0.5, -1.0]))  # obstacles beside and behind
    colour, depth = obstacle_layer(street, camera, K)
    monkeypatch.setattr(render_obstacles, "_hull_mask", lambda hull, box: np.ones((box[3] - box[2], box[1] - box[0]), bool))
    every_colour, every_depth = obstacle_layer(street, camera, K)
    assert 0.05 < np.isfinite(depth).mean() < 0.95
    assert np.array_equal(depth, every_depth) and np.array_equal(colour, every_colour)
