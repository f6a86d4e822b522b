"""The detector node over real Zenoh on loopback: frames in, observations out, newest only, bad frames counted.

Each test opens a hub session (a router listening on a free loopback port, multicast scouting
off), runs the node in its own session connected to the hub, and talks to it through the hub.
The backend is the ONNX backend with the marker model exported from torch (tests/support/perception.py).
"""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime", reason="the onnx extra (onnxruntime) is not installed")
pytest.importorskip("torch", reason="the test model is exported from torch, which is not installed here")

from tests.support.perception import (  # noqa: E402
    Collector,
    encode,
    expected_marker_joints,
    export_marker_model,
    export_ray_lifter,
    marker_image,
)
from perception.backend import PoseEstimate, create_backend  # noqa: E402
from perception.detector import Detector  # noqa: E402
from perception.joint_maps import COCO_17  # noqa: E402
from perception.node import DetectorNode, Ros2FrameSource, ZenohFrameSource  # noqa: E402
from core.camera import CameraPose, Intrinsics  # noqa: E402
from core.messages import FrameMsg, HealthMsg, Keys, ObservationMsg  # noqa: E402
from core.zenoh_io import Publisher, open_session  # noqa: E402

pytestmark = pytest.mark.network

REPO_ROOT = Path(__file__).resolve().parents[1]
BLOBS = {"red": (250.0, 140.0), "green": (330.0, 300.0), "blue": (400.0, 200.0)}
INTRINSICS = Intrinsics(640, 480, 500.0)
KEYS = Keys("activemocap/test_detector")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return export_marker_model(tmp_path_factory.mktemp("onnx") / "simcc.onnx", output="simcc")


@pytest.fixture
def hub(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    session = open_session(listen=[endpoint], mode="router")
    yield session, endpoint
    session.close()


def _frame(frame_id: int, timestamp_s: float, image: bytes | None = None) -> FrameMsg:
    data = image if image is not None else encode(marker_image(640, 480, BLOBS), "jpeg")
    return FrameMsg(frame_id=frame_id, timestamp_s=timestamp_s, encoding="jpeg", width_px=640, height_px=480,
                    image=data, intrinsics=INTRINSICS, camera=CameraPose(np.array([0.0, 0.0, -5.0]), np.eye(3)))


async def _until(predicate, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met in time")
        await asyncio.sleep(0.02)


async def _with_node(endpoint: str, detector: Detector, scenario, source_factory=None, subject_hint=None):
    """Run ``scenario(node)`` while the node runs on its own session connected to ``endpoint``."""
    session = open_session(connect=[endpoint])
    source = (source_factory or (lambda s: ZenohFrameSource(s, KEYS)))(session)
    node = DetectorNode(session, detector, KEYS, source, health_period_s=0.2, subject_hint=subject_hint)
    stop = asyncio.Event()
    task = asyncio.create_task(node.run(stop))
    try:
        await scenario(node)
    finally:
        stop.set()
        await asyncio.wait_for(task, 10.0)
        node.close()
        session.close()


def _warm_up(publish, observations: Collector, timeout_s: float = 10.0):
    """Publish a throw-away frame until the node answers (the subscription takes a moment to reach the hub)."""
    async def run():
        deadline = time.monotonic() + timeout_s
        while not observations.snapshot():
            if time.monotonic() > deadline:
                raise TimeoutError("the detector never answered")
            publish()
            await asyncio.sleep(0.2)
    return run()


def test_observations_arrive_with_the_frames_ids_and_timestamps(hub, model_path):
    hub_session, endpoint = hub
    observations = Collector(hub_session, KEYS.observation, ObservationMsg.from_sample)
    health = Collector(hub_session, KEYS.health, HealthMsg.from_sample)
    frames = Publisher(hub_session, KEYS.frame)
    detector = Detector(create_backend("onnx", {"model_path": model_path}))
    sent = [_frame(i, 100.0 + 0.2 * i) for i in range(1, 6)]

    async def scenario(node):
        await _warm_up(lambda: frames.publish(_frame(999, 0.5)), observations)
        for frame in sent:
            frames.publish(frame)
            await _until(lambda: any(o.frame_id == frame.frame_id for o in observations.snapshot()))
        frames.put(b"\xff\xd8\xff junk", b'{"schema": "activemocap.frame"}')      # metadata incomplete: malformed
        await _until(lambda: any(h.counters.get("frame.malformed", 0) >= 1 for h in health.snapshot()))
        frames.put(b"", _frame(7, 1.0).to_sample()[1])                          # empty payload: malformed
        await _until(lambda: any(h.counters.get("frame.malformed", 0) >= 2 for h in health.snapshot()))
        frames.publish(_frame(6, 101.4, image=encode(marker_image(640, 480, BLOBS))[:500]))  # truncated JPEG
        await _until(lambda: any(o.frame_id == 6 for o in observations.snapshot()))
        await _until(lambda: any(h.counters.get("frame.bad_image", 0) >= 1 for h in health.snapshot()))

    try:
        asyncio.run(_with_node(endpoint, detector, scenario))
    finally:
        observations.close(); health.close(); frames.close()
    by_id = {o.frame_id: o for o in observations.snapshot()}
    expected = expected_marker_joints(COCO_17, BLOBS)
    for frame in sent:
        obs = by_id[frame.frame_id]
        assert obs.timestamp_s == frame.timestamp_s and obs.source == "onnx"
        assert obs.intrinsics == INTRINSICS and np.allclose(obs.camera.position_m, [0, 0, -5])
        assert np.max(np.linalg.norm(obs.keypoints_px - expected, axis=1)) <= 6.0  # JPEG blurs the blobs slightly
    np.testing.assert_array_equal(by_id[6].confidence, 0.0)
    last = health.snapshot()[-1]
    assert last.source == "detector" and last.counters["observation.published"] >= 6


class _SlowBackend:
    """Takes 0.15 s a frame and reports nothing: makes the newest-only mailbox drop frames."""

    name = "slow"

    def estimate(self, image_bgr):
        time.sleep(0.15)
        return PoseEstimate.nothing(image_bgr.shape[1], image_bgr.shape[0])

    def close(self):
        pass


def test_only_the_newest_frame_is_processed_and_drops_are_counted(hub):
    hub_session, endpoint = hub
    observations = Collector(hub_session, KEYS.observation, ObservationMsg.from_sample)
    health = Collector(hub_session, KEYS.health, HealthMsg.from_sample)
    frames = Publisher(hub_session, KEYS.frame)
    burst = [_frame(i, float(i)) for i in range(10, 30)]

    async def scenario(node):
        await _warm_up(lambda: frames.publish(_frame(1, 1.0)), observations)
        for frame in burst:          # 20 frames in about 0.1 s while each takes 0.15 s
            frames.publish(frame)
            await asyncio.sleep(0.005)
        await _until(lambda: any(o.frame_id == burst[-1].frame_id for o in observations.snapshot()))
        await _until(lambda: any(h.counters.get("frame.dropped", 0) > 0 for h in health.snapshot()))

    try:
        asyncio.run(_with_node(endpoint, Detector(_SlowBackend()), scenario))
    finally:
        observations.close(); health.close(); frames.close()
    ids = [o.frame_id for o in observations.snapshot() if o.frame_id >= 10]
    assert ids[-1] == 29 and len(ids) < len(burst) and ids == sorted(ids)
    final = health.snapshot()[-1].counters
    assert final["frame.dropped"] >= len(burst) - len(ids) - 1 and final["frame.no_person"] >= len(ids)


def test_ros2_compressed_images_become_observations(hub, model_path):
    pytest.importorskip("rosbags", reason="the ros2 extra (rosbags) is not installed")
    from perception.ros2 import CompressedImage, encode_compressed_image

    hub_session, endpoint = hub
    ros_key = "0/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/RIHS01_test"
    observations = Collector(hub_session, KEYS.observation, ObservationMsg.from_sample)
    images = Publisher(hub_session, ros_key)
    jpeg = encode(marker_image(640, 480, BLOBS), "jpeg")
    stamps = [1700000000.25 + 0.1 * i for i in range(3)]

    async def scenario(node):
        await _warm_up(lambda: images.put(encode_compressed_image(CompressedImage(1.0, "cam", "jpeg", jpeg))), observations)
        for stamp in stamps:
            images.put(encode_compressed_image(CompressedImage(stamp, "camera_optical", "jpeg", jpeg)))
            await _until(lambda: any(abs(o.timestamp_s - stamp) < 1e-6 for o in observations.snapshot()))

    wildcard = "0/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/*"
    try:
        asyncio.run(_with_node(endpoint, Detector(create_backend("onnx", {"model_path": model_path})), scenario,
                               lambda s: Ros2FrameSource(s, wildcard, INTRINSICS)))
    finally:
        observations.close(); images.close()
    got = [o for o in observations.snapshot() if o.timestamp_s > 1e9]
    assert [o.timestamp_s for o in got] == pytest.approx(stamps, abs=1e-6)
    ids = [o.frame_id for o in got]
    assert ids == sorted(ids) and len(set(ids)) == 3  # counts the samples received
    expected = expected_marker_joints(COCO_17, BLOBS)
    assert all(np.max(np.linalg.norm(o.keypoints_px - expected, axis=1)) <= 6.0 for o in got)
    assert all(o.source == "onnx" and o.intrinsics == INTRINSICS for o in got)


def test_the_detect_command_runs_as_a_separate_process(hub, model_path, tmp_path):
    hub_session, endpoint = hub
    observations = Collector(hub_session, KEYS.observation, ObservationMsg.from_sample)
    frames = Publisher(hub_session, KEYS.frame)
    lifter = export_ray_lifter(tmp_path / "lifter.onnx")
    cfg = tmp_path / "detector.toml"
    cfg.write_text(f'[zenoh]\nkey_prefix = "{KEYS.prefix}"\n[detector]\nhealth_period_s = 0.5\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "perception", "detect", "--zenoh", endpoint, "--backend", "onnx",
         "--model", str(model_path), "--config", str(cfg), "--lift", "onnx", "--lift-model", str(lifter)],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        deadline = time.monotonic() + 30.0
        while not any(o.frame_id == 42 for o in observations.snapshot()):
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "no observation from the detect process"
            frames.publish(_frame(42, 4.2))
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        observations.close(); frames.close()
    assert proc.returncode == 0, out
    assert "lift onnx-lifter" in out and "observations on activemocap/test_detector/observation" in out
    assert re.search(r"detector: stopped: \d+ frames received, \d+ processed, a person found in \d+, "
                     r"[1-9]\d* observations published", out), out  # what it did, at exit
    obs = next(o for o in observations.snapshot() if o.frame_id == 42)
    assert np.all(obs.lift_confidence > 0) and np.any(obs.lift_m != 0)  # the lifter's output went out


def test_the_detect_command_names_a_missing_model():
    proc = subprocess.run([sys.executable, "-m", "perception", "detect", "--backend", "onnx"], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=60, env={**os.environ})
    assert proc.returncode == 2 and "--model PATH" in proc.stderr and "no weights ship" in proc.stderr


class _HintRecorder:
    """A backend that finds nobody and keeps the hint boxes it was handed."""

    name = "hint-recorder"
    takes_hint = True

    def __init__(self):
        self.hints = []

    def estimate(self, image_bgr, hint=None):
        self.hints.append(hint)
        return PoseEstimate.nothing(image_bgr.shape[1], image_bgr.shape[0])

    def close(self):
        pass


def test_the_node_hands_the_daemons_fused_pose_to_the_detector_as_a_box_in_the_frame(hub):
    from core.camera import project
    from core.messages import FusedPoseMsg
    from perception.subject_hint import SubjectHint

    hub_session, endpoint = hub
    observations = Collector(hub_session, KEYS.observation, ObservationMsg.from_sample)
    frames = Publisher(hub_session, KEYS.frame)
    fused = Publisher(hub_session, KEYS.fused_pose)
    backend = _HintRecorder()
    joints = np.stack([np.linspace(-0.3, 0.3, 15), np.linspace(0.2, -0.2, 15), np.zeros(15)], axis=-1)

    async def scenario(node):
        await _warm_up(lambda: frames.publish(_frame(999, 0.5)), observations)
        await asyncio.sleep(0.3)  # the fused-pose subscription reaches the hub
        fused.publish(FusedPoseMsg(frame_id=1, timestamp_s=100.0, joints_m=joints))
        frames.publish(_frame(1, 100.2))
        await _until(lambda: any(o.frame_id == 1 for o in observations.snapshot()))
        frames.publish(_frame(2, 103.0))  # the pose is 3 s old by then: no hint
        await _until(lambda: any(o.frame_id == 2 for o in observations.snapshot()))
        assert node.counters()["frame.hinted"] == 1

    try:
        asyncio.run(_with_node(endpoint, Detector(backend), scenario, subject_hint=SubjectHint(max_age_s=1.0)))
    finally:
        observations.close(); frames.close(); fused.close()
    box = backend.hints[-2]
    uv = project(joints, _frame(1, 0.0).camera, INTRINSICS)
    np.testing.assert_allclose(box.center_px, (uv.min(axis=0) + uv.max(axis=0)) / 2)
    assert backend.hints[-1] is None
