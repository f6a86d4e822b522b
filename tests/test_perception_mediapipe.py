"""The MediaPipe BlazePose backend on a real photograph (scikit-image's astronaut, 512 x 512).

Needs the detector's environment (scripts/setup-detect-env.sh): mediapipe 0.10.21 and
scikit-image. Run there as ``venv-detect/bin/python -m pytest tests/test_perception_mediapipe.py``;
elsewhere the tests skip with the reason.

Expected pixel positions were read by eye from the image with a 25-pixel grid over it (u right,
v down): the head centre (the ears' midpoint, under the hair, at eye-to-nose height) about
(225, 118); the shoulder joints under the bulky suit about (95, 265) for the subject's right
(image left) and (320, 265) for the subject's left; the neck (the shoulders' midpoint) about
(208, 265). Tolerances: 25 px for the head (a fifth of the head's 125-px width) and 40 px for the
shoulders and the neck (the suit hides the joints; 40 px is a third of the neck-shoulder distance).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("mediapipe", reason="the mediapipe extra is not installed (run scripts/setup-detect-env.sh)")
skimage_data = pytest.importorskip("skimage.data", reason="scikit-image (the astronaut photograph) is not installed")

from perception.backend import BackendError, create_backend  # noqa: E402
from perception.detector import Detector  # noqa: E402
from core.skeleton import HEAD, L_SHOULDER, NECK, PELVIS, R_SHOULDER  # noqa: E402

pytestmark = pytest.mark.optional

EXPECTED_PX = {HEAD: (225.0, 118.0), NECK: (208.0, 265.0), R_SHOULDER: (95.0, 265.0), L_SHOULDER: (320.0, 265.0)}
TOLERANCE_PX = {HEAD: 25.0, NECK: 40.0, R_SHOULDER: 40.0, L_SHOULDER: 40.0}


@pytest.fixture(scope="module")
def astronaut_bgr() -> np.ndarray:
    return np.ascontiguousarray(skimage_data.astronaut()[..., ::-1])


@pytest.fixture
def backend():
    b = create_backend("mediapipe", {"static_image_mode": True})
    yield b
    b.close()


def test_head_neck_and_shoulders_where_they_are_in_the_photograph(backend, astronaut_bgr):
    est = backend.estimate(astronaut_bgr)
    for joint, (u, v) in EXPECTED_PX.items():
        error = float(np.hypot(*(est.keypoints_px[joint] - (u, v))))
        assert error <= TOLERANCE_PX[joint], f"joint {joint}: {est.keypoints_px[joint]} is {error:.0f} px from ({u}, {v})"
        assert est.confidence[joint] >= 0.5
    # She faces the camera: her right shoulder is on the image's left.
    assert est.keypoints_px[R_SHOULDER, 0] < est.keypoints_px[L_SHOULDER, 0]


def test_world_landmarks_give_a_metric_lift_in_the_camera_frame(backend, astronaut_bgr):
    est = backend.estimate(astronaut_bgr)
    lift = est.lift_m
    assert lift is not None and np.all(np.isfinite(lift))
    np.testing.assert_allclose(lift[PELVIS], 0.0, atol=1e-9)
    assert -0.75 < lift[NECK, 1] < -0.3          # the neck is above the pelvis (camera y points down)
    assert lift[HEAD, 1] < lift[NECK, 1]          # and the head above the neck
    width = np.linalg.norm(lift[L_SHOULDER] - lift[R_SHOULDER])
    assert 0.2 < width < 0.5                      # an adult's shoulder width, metres
    assert lift[R_SHOULDER, 0] < lift[L_SHOULDER, 0]  # camera x to the right, as in the image


def test_no_person_gives_zero_confidences_and_no_lift(backend):
    blank = np.full((480, 640, 3), 128, dtype=np.uint8)
    est = backend.estimate(blank)
    assert not est.found and est.lift_m is None
    np.testing.assert_array_equal(est.confidence, 0.0)


def test_tracking_mode_follows_the_same_image(astronaut_bgr):
    tracker = create_backend("mediapipe", {"static_image_mode": False})
    try:
        frames = [tracker.estimate(astronaut_bgr) for _ in range(3)]
    finally:
        tracker.close()
    assert all(f.confidence[HEAD] > 0.5 for f in frames)
    assert np.max(np.abs(frames[-1].keypoints_px[HEAD] - frames[0].keypoints_px[HEAD])) < 5.0


def test_detector_turns_a_jpeg_frame_into_an_observation(backend, astronaut_bgr):
    import cv2

    from core.messages import FrameMsg

    ok, jpeg = cv2.imencode(".jpg", astronaut_bgr)
    frame = FrameMsg(frame_id=7, timestamp_s=1.25, encoding="jpeg", width_px=512, height_px=512, image=jpeg.tobytes())
    obs = Detector(backend).detect(frame)
    assert (obs.frame_id, obs.timestamp_s, obs.source) == (7, 1.25, "mediapipe")
    assert np.hypot(*(obs.keypoints_px[HEAD] - EXPECTED_PX[HEAD])) <= TOLERANCE_PX[HEAD]
    assert obs.lift_confidence[NECK] > 0.5


def _mediapipe_threads() -> int:
    """Threads of this process that MediaPipe started (its executor names them "mediapipe/<id>")."""
    names = []
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                names.append(f.read().strip())
        except FileNotFoundError:  # a thread that ended while we looked
            pass
    return sum(name.startswith("mediapipe") for name in names)


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc to count threads")
def test_one_thread_means_one_mediapipe_thread(astronaut_bgr):
    """MediaPipe's own default is one executor thread per core (and XNNPACK picks its own count)."""
    tracker = create_backend("mediapipe", {"threads": 1})
    try:
        assert tracker.estimate(astronaut_bgr).confidence[HEAD] > 0.5  # every thread has started and named itself
        assert _mediapipe_threads() == 1
    finally:
        tracker.close()


def test_the_one_thread_graph_finds_what_solutions_pose_finds(astronaut_bgr):
    """Our graph is the wheel's own with the thread counts set: the estimate ``solutions.pose.Pose`` gives."""
    import cv2
    from mediapipe.python.solutions import pose as mp_pose

    from perception.mediapipe_backend import estimate_from_result

    rgb = cv2.cvtColor(astronaut_bgr, cv2.COLOR_BGR2RGB)
    with mp_pose.Pose(static_image_mode=True, model_complexity=1) as reference:
        expected = estimate_from_result(reference.process(rgb), 512, 512)
    ours = create_backend("mediapipe", {"static_image_mode": True, "threads": 1})
    try:
        est = ours.estimate_rgb(rgb)
    finally:
        ours.close()
    np.testing.assert_allclose(est.keypoints_px, expected.keypoints_px, atol=1e-3)
    np.testing.assert_allclose(est.confidence, expected.confidence, atol=1e-4)
    np.testing.assert_allclose(est.lift_m, expected.lift_m, atol=1e-4)


@pytest.mark.parametrize("threads", [0, -1, 1.5, True])
def test_a_thread_count_that_is_not_a_positive_integer_is_refused(threads):
    with pytest.raises(BackendError, match="threads"):
        create_backend("mediapipe", {"threads": threads})


def test_the_profiler_reports_the_landmark_network(tmp_path, astronaut_bgr):
    from perception.mediapipe_backend import LANDMARK_INFERENCE_NODE, read_profile

    profiled = create_backend("mediapipe", {"profile_dir": str(tmp_path)})
    try:
        for _ in range(3):
            profiled.estimate(astronaut_bgr)
    finally:
        profiled.close()
    landmarks = read_profile(tmp_path)[LANDMARK_INFERENCE_NODE]
    assert landmarks.calls == 3 and 0 < landmarks.median_ms <= landmarks.mean_ms * 3


@pytest.mark.parametrize("complexity", [0, 2])
def test_complexities_that_would_download_a_model_are_refused(complexity):
    with pytest.raises(BackendError, match="model_complexity: only 1 runs offline"):
        create_backend("mediapipe", {"model_complexity": complexity})


@pytest.mark.network
def test_node_over_zenoh_loopback_with_mediapipe(tcp_port, astronaut_bgr):
    """The detector's own environment end to end: a JPEG frame on Zenoh in, the observation out."""
    import asyncio

    import cv2

    from tests.support.perception import Collector
    from perception.node import DetectorNode, ZenohFrameSource
    from core.messages import FrameMsg, Keys, ObservationMsg
    from core.zenoh_io import Publisher, open_session

    keys = Keys("activemocap/test_mediapipe")
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    hub = open_session(listen=[endpoint], mode="router")
    node_session = open_session(connect=[endpoint])
    observations = Collector(hub, keys.observation, ObservationMsg.from_sample)
    frames = Publisher(hub, keys.frame)
    jpeg = cv2.imencode(".jpg", astronaut_bgr)[1].tobytes()
    backend = create_backend("mediapipe", {"static_image_mode": True})

    async def run():
        node = DetectorNode(node_session, Detector(backend), keys, ZenohFrameSource(node_session, keys))
        stop = asyncio.Event()
        task = asyncio.create_task(node.run(stop))
        try:
            deadline = asyncio.get_running_loop().time() + 20.0
            while not observations.snapshot():
                assert asyncio.get_running_loop().time() < deadline, "no observation from the node"
                frames.publish(FrameMsg(frame_id=11, timestamp_s=3.5, encoding="jpeg", width_px=512, height_px=512, image=jpeg))
                await asyncio.sleep(0.3)
        finally:
            stop.set()
            await asyncio.wait_for(task, 10.0)
            node.close()

    try:
        asyncio.run(run())
    finally:
        observations.close(); frames.close(); backend.close(); node_session.close(); hub.close()
    obs = observations.snapshot()[0]
    assert (obs.frame_id, obs.timestamp_s, obs.source) == (11, 3.5, "mediapipe")
    assert np.hypot(*(obs.keypoints_px[HEAD] - EXPECTED_PX[HEAD])) <= TOLERANCE_PX[HEAD]
    assert obs.lift_confidence[NECK] > 0.5 and obs.lift_m[NECK, 1] < 0


def test_mediapipe_finds_the_rendered_human():
    """sim --render human's frames (docs/rendering.md): an orbit at 4 m, 2 m up, in tracking mode; every
    frame found, the limb joints and the pelvis near the body's own joints projected."""
    import math

    from core.camera import Intrinsics, camera_looking_at, project
    from sim_bridge.motion import load_motion
    from sim_bridge.render_human import HumanScene

    k = Intrinsics(640, 480, 500.0)
    clip = load_motion("walk", rate_hz=5.0, seed=1)
    scene = HumanScene(clip.joints_m, seed=1)
    b = create_backend("mediapipe", {"static_image_mode": False})
    errors = []
    try:
        for frame in range(8):
            joints = clip.joints_m[frame]
            a = 2.0 * math.pi * frame / 8
            camera = camera_looking_at(joints[PELVIS] + [4.0 * math.cos(a), 4.0 * math.sin(a), -2.0], joints[PELVIS])
            image, posed = scene.render_posed(joints, camera, k)
            est = b.estimate(image)
            assert np.all(est.confidence[2:] > 0), f"frame {frame}: no person found"
            truth = project(posed.joints_m, camera, k)
            errors.append(np.linalg.norm(est.keypoints_px - truth, axis=1)[2:])
    finally:
        b.close()
    assert np.median(errors) < 6.0, np.round(np.median(errors, axis=0), 1)
