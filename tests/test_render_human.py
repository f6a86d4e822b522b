"""The human renderer: pixels where core.camera projects the body, the joints on its silhouette, and the bridge's frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.camera import Intrinsics, backproject, camera_looking_at, project
from core.messages import FrameMsg
from core.skeleton import BONES, HEAD, NECK, PELVIS
from sim_bridge.motion import load_motion
from sim_bridge.render import background
from sim_bridge.render_human import HumanScene, draw_mesh, scene_for_world
from tests.support.bridge import small_world

cv2 = pytest.importorskip("cv2")

K = Intrinsics(640, 480, 500.0)


@pytest.fixture(scope="module")
def walk():
    return load_motion("walk", rate_hz=5.0, position_m=(0.0, 0.0), heading_rad=0.0, seed=1)


@pytest.fixture(scope="module")
def scene(walk):
    return HumanScene(walk.joints_m, seed=2, grid=False)


def _silhouette(image: np.ndarray, camera) -> np.ndarray:
    return np.any(image != background(camera, K), axis=-1)


def test_a_triangle_covers_the_pixels_whose_centres_it_projects_over():
    """The half-pixel convention: pixel (i, j) spans [i, i+1) x [j, j+1), as core.camera.project counts."""
    camera = camera_looking_at(np.array([0.0, 0.0, -2.0]), np.array([10.0, 0.0, -2.0]))
    corners_px = np.array([[100.3, 80.7], [420.2, 130.1], [180.9, 400.4]])
    vertices = backproject(corners_px, 6.0, camera, K)
    assert np.allclose(project(vertices, camera, K), corners_px)
    # Wound so that it faces the camera (outward = towards it).
    faces = np.array([[0, 2, 1]])
    img = np.zeros((K.height_px, K.width_px, 3), dtype=np.uint8)
    assert draw_mesh(img, vertices, faces, np.array([[255.0, 255.0, 255.0]]), camera, K) == 1
    painted = img[..., 0] > 0
    v, u = np.mgrid[0:K.height_px, 0:K.width_px]
    centres = np.stack([u + 0.5, v + 0.5], axis=-1)
    a, b, c = corners_px
    def side(p, q, r):
        return (q[0] - p[0]) * (r[..., 1] - p[1]) - (q[1] - p[1]) * (r[..., 0] - p[0])
    d1, d2, d3 = side(a, b, centres), side(b, c, centres), side(c, a, centres)
    edge = np.minimum.reduce([np.abs(d) / np.linalg.norm(q - p) for d, p, q in ((d1, a, b), (d2, b, c), (d3, c, a))])
    inside = ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))
    clear = edge > 0.75  # OpenCV fills up to 0.75 px out; a half-pixel shift shows on the far edges
    assert np.array_equal(painted[clear], inside[clear])
    assert inside.sum() > 10000
    # Seen from behind it is culled.
    img[:] = 0
    assert draw_mesh(img, vertices, faces[:, ::-1], np.array([[255.0, 255.0, 255.0]]), camera, K) == 0
    assert not img.any()


@pytest.mark.parametrize("bearing_rad,range_m,height_m", [(0.0, 4.0, 1.5), (2.2, 6.0, 3.0), (4.0, 8.0, 1.0)])
def test_the_joints_project_onto_the_body(scene, walk, bearing_rad, range_m, height_m):
    joints = walk.joints_m[7]
    pelvis = joints[PELVIS]
    camera = camera_looking_at(pelvis + [range_m * math.cos(bearing_rad), range_m * math.sin(bearing_rad), -height_m], pelvis)
    image, posed = scene.render_posed(joints, camera, K)
    body = _silhouette(image, camera)
    px = project(posed.joints_m, camera, K)
    def on_body(point):
        i, j = int(point[0]), int(point[1])
        return body[j - 1:j + 2, i - 1:i + 2].any()
    for joint in (PELVIS, NECK, HEAD):
        assert on_body(px[joint]), joint
    # Mid-points of the limbs: an arm or leg may hide another's, but never shows the background there.
    for a, b in BONES:
        assert on_body(0.5 * (px[a] + px[b])), (a, b)
    # The silhouette is the body's: it spans the projected joints, and not much more.
    rows, cols = np.nonzero(body)
    lo, hi = px.min(axis=0), px.max(axis=0)
    height_px = hi[1] - lo[1]
    assert cols.min() > lo[0] - 0.35 * height_px and cols.max() < hi[0] + 0.35 * height_px
    assert lo[1] - 0.2 * height_px < rows.min() < lo[1] + 2 and hi[1] - 2 < rows.max() < hi[1] + 0.2 * height_px


def test_nothing_is_drawn_of_a_subject_behind_the_camera(scene, walk):
    joints = walk.joints_m[0]
    camera = camera_looking_at(joints[PELVIS] + [3.0, 0.0, -1.0], joints[PELVIS] + [6.0, 0.0, -1.0])
    image = scene.render(joints, camera, K)
    assert not _silhouette(image, camera).any()


def test_the_same_seed_renders_the_same_frame(walk):
    joints = walk.joints_m[3]
    camera = camera_looking_at(joints[PELVIS] + [5.0, 1.0, -2.0], joints[PELVIS])
    a = HumanScene(walk.joints_m, seed=4).render(joints, camera, K)
    b = HumanScene(walk.joints_m, seed=4).render(joints, camera, K)
    assert np.array_equal(a, b)
    others = [HumanScene(walk.joints_m, seed=s).render(joints, camera, K) for s in (5, 6, 7)]
    assert any(not np.array_equal(a, o) for o in others)
    with pytest.raises(ValueError, match="joints_m"):
        HumanScene(walk.joints_m, seed=4).render(joints[:3], camera, K)


class _FakePublisher:
    def __init__(self, sent, key):
        self.sent, self.key = sent, key

    def put(self, payload, attachment=None, **_):
        self.sent.append((self.key, payload, attachment))

    def undeclare(self):
        pass


class _FakeSession:
    """Just enough of a Zenoh session for the bridge to publish into a list."""

    def __init__(self):
        self.sent = []

    def declare_publisher(self, key):
        return _FakePublisher(self.sent, key)


def test_the_bridge_publishes_frames_of_the_human_scene():
    from core.messages import Keys
    from sim_bridge.bridge import Bridge
    from sim_bridge.world import VehiclePose

    world = small_world(still_s=0.0, rate_hz=5.0)
    scene = scene_for_world(world)
    session = _FakeSession()
    keys = Keys("test/human")
    bridge = Bridge(session, keys, world, render=True, scene=scene, jpeg_quality=90)
    capture = world.capture(0, 0.4, VehiclePose(time_s=0.4, position_m=np.array([0.0, 0.0, -2.5]), yaw_rad=0.0))
    bridge.publish_capture(capture)
    assert bridge.counters.render_errors == 0 and bridge.counters.rendered == 1
    (payload, attachment), = [(p, a) for k, p, a in session.sent if k == keys.frame]
    frame = FrameMsg.from_sample(payload, attachment)
    assert frame.frame_id == 0 and frame.encoding == "jpeg"
    image = cv2.imdecode(np.frombuffer(frame.image, np.uint8), cv2.IMREAD_COLOR)
    expected = scene.render(capture.joints_m, capture.camera, world.intrinsics)
    assert image.shape == expected.shape == (world.intrinsics.height_px, world.intrinsics.width_px, 3)
    assert np.mean(np.abs(image.astype(int) - expected.astype(int))) < 3.0  # the JPEG of that render
    assert np.mean(np.abs(image.astype(int) - background(capture.camera, world.intrinsics).astype(int))) > 0.5


def test_sim_refuses_an_unknown_render_style():
    from activemocap.cli import main

    assert main(["sim", "--render", "cartoon", "--frames", "1"]) == 2


@pytest.mark.network
@pytest.mark.slow
def test_sim_render_human_publishes_frames_with_the_subject_where_the_truth_projects():
    import os
    import signal
    import subprocess
    import sys

    from core.messages import GroundTruthMsg, Keys
    from core.zenoh_io import BlockingSubscription, close_quietly, open_session
    from tests.support.env import free_tcp_port, free_udp_port

    zenoh_port, mavlink_port = free_tcp_port(), free_udp_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    cmd = [sys.executable, "-m", "activemocap", "sim", "--motion", "walk", "--still", "fixed", "--still-s", "0",
           "--rate-hz", "5", "--render", "human", "--zenoh", endpoint, "--mavlink", f"udpout://127.0.0.1:{mavlink_port}",
           "--key-prefix", "test/human"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    session = None
    try:
        session = open_session(connect=[endpoint])
        keys = Keys("test/human")
        with BlockingSubscription(session, keys.frame, FrameMsg) as frames, \
                BlockingSubscription(session, keys.ground_truth, GroundTruthMsg) as truths:
            got = [frames.get(timeout_s=30.0) for _ in range(2)]
            seen = {}
            for _ in range(10):
                t = truths.get(timeout_s=5.0)
                seen[t.frame_id] = t
                if got[-1].frame_id in seen:
                    break
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20.0)
    finally:
        close_quietly(session)
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "test/human/frame (human)" in out
    frame = got[-1]
    truth = seen[frame.frame_id]
    image = cv2.imdecode(np.frombuffer(frame.image, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (frame.height_px, frame.width_px, 3)
    body = np.abs(image.astype(int) - background(truth.camera, frame.intrinsics).astype(int)).sum(axis=-1) > 40
    u, v = project(truth.joints_m, truth.camera, frame.intrinsics)[PELVIS].astype(int)
    assert body[v - 2:v + 3, u - 2:u + 3].any()
    assert 20 < body.sum() < 0.2 * body.size


def test_motion_blur_spreads_along_the_streak_only():
    from sim_bridge.degrade import motion_blur

    img = np.zeros((41, 41, 3), dtype=np.uint8)
    img[20, 20] = 255
    assert motion_blur(img, np.array([0.4, 0.3])) is img  # under a pixel: unchanged
    out = motion_blur(img, np.array([10.0, 0.0]))
    lit = np.argwhere(out[..., 0] > 0)
    assert set(lit[:, 0]) == {20} and lit[:, 1].min() <= 16 and lit[:, 1].max() >= 24
    assert int(out[..., 0].sum()) == pytest.approx(255, abs=12)  # the light is kept, spread
    down = motion_blur(img, np.array([0.0, -8.0]))
    assert set(np.argwhere(down[..., 0] > 0)[:, 1]) == {20}
    with pytest.raises(ValueError, match="streak_px"):
        motion_blur(img, np.array([np.nan, 1.0]))


def test_sensor_noise_is_seeded_by_frame():
    from sim_bridge.degrade import sensor_noise

    img = np.full((60, 80, 3), 128, dtype=np.uint8)
    assert sensor_noise(img, 0.0, 1, 2) is img
    a, b, c = sensor_noise(img, 5.0, 1, 2), sensor_noise(img, 5.0, 1, 2), sensor_noise(img, 5.0, 1, 3)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    diff = a.astype(float) - 128.0
    assert abs(diff.mean()) < 0.3 and 4.5 < diff.std() < 5.5
    with pytest.raises(ValueError, match="render_noise_std"):
        sensor_noise(img, -1.0, 1, 2)


def test_render_capture_blurs_a_fast_flight_and_is_sharp_by_default():
    from sim_bridge.world import VehiclePose

    world = small_world(still_s=0.0, rate_hz=5.0)
    vehicle = VehiclePose(time_s=1.0, position_m=np.array([1.0, 0.0, -2.0]), yaw_rad=0.0,
                          velocity_m_s=np.array([0.0, 8.0, 0.0]))
    capture = world.capture(3, 1.0, vehicle)
    sharp = scene_for_world(world)
    assert np.array_equal(sharp.render_capture(capture, world), sharp.render(capture.joints_m, capture.camera, world.intrinsics))
    blurred = scene_for_world(world, exposure_s=0.02).render_capture(capture, world)
    plain = sharp.render(capture.joints_m, capture.camera, world.intrinsics)
    assert np.mean(np.abs(blurred.astype(int) - plain.astype(int))) > 0.2
    noisy = scene_for_world(world, noise_std=4.0).render_capture(capture, world)
    assert 3.0 < np.std(noisy.astype(float) - plain.astype(float)) < 5.0
    with pytest.raises(ValueError, match="render_exposure_s"):
        scene_for_world(world, exposure_s=-0.1)


def test_render_keys_are_checked():
    import config

    with pytest.raises(ValueError, match="sim.render_noise_std"):
        config.load(overrides={"sim.render_noise_std": -1.0})
    with pytest.raises(ValueError, match="sim.render_style"):
        config.load(overrides={"sim.render_style": "cartoon"})


def test_render_benchmark_reports_every_renderer():
    from tests.support.benchmarks import load_benchmark

    out = load_benchmark("render").run(frames=2, warmup=0)
    for key in ("human", "human_full_mesh", "capsule"):
        assert out[key]["cpu_ms"]["median"] > 0 and out[key]["wall_ms"]["p90"] >= out[key]["wall_ms"]["median"]
    assert set(out["human_stages"]) == {"pose", "background", "mesh"}
    assert 0 < out["triangles_drawn"] <= out["subject"]["render_triangles"]
    for place in ("park", "street"):
        among = out["among_obstacles"][place]
        assert among["obstacles"] > 0 and among["human"]["cpu_ms"]["median"] > 0 and among["capsule"]["cpu_ms"]["median"] > 0
