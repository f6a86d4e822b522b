"""The ONNX backend end to end on a small model exported from torch, and the detector's bad-frame handling."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.perception import encode, expected_marker_joints, export_marker_model, marker_image, sigmoid
from perception.backend import BackendError, PoseEstimate, create_backend
from perception.detector import Detector
from perception.joint_maps import COCO_17, HALPE_26
from perception.onnx_backend import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB
from core.camera import CameraPose, Intrinsics
from core.messages import FrameMsg, MessageError

pytest.importorskip("onnxruntime", reason="the onnx extra (onnxruntime) is not installed")
pytest.importorskip("torch", reason="the test model is exported from torch, which is not installed here")

DISCS = {"red": (250.0, 140.0), "green": (330.0, 300.0), "blue": (400.0, 200.0)}
SIMCC_TOLERANCE_PX = 4.0
"""SimCC bins are half a crop pixel; the full-frame crop of 640x480 into 192x256 is 3.3 image px per crop px."""
HEATMAP_TOLERANCE_PX = 10.0
"""Heatmap cells are 4 crop px = 13 image px (full frame); the refinement gets within about a third of a cell."""


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("onnx")
    return {
        "simcc": export_marker_model(root / "simcc.onnx", output="simcc"),
        "heatmap": export_marker_model(root / "heatmap.onnx", output="heatmap"),
        "halpe": export_marker_model(root / "halpe.onnx", output="simcc", num_joints=26),
    }


def _backend(models, kind="simcc", **options):
    options.setdefault("output", "heatmap" if kind == "heatmap" else "simcc")
    return create_backend("onnx", {"model_path": models[kind], **options})


@pytest.mark.parametrize("kind, tolerance", [("simcc", SIMCC_TOLERANCE_PX), ("heatmap", HEATMAP_TOLERANCE_PX)])
def test_keypoints_land_on_the_markers_through_crop_decoding_and_mapping(models, kind, tolerance):
    backend = _backend(models, kind)
    image = marker_image(640, 480, DISCS)
    first = backend.estimate(image)
    expected = expected_marker_joints(COCO_17, DISCS)
    assert np.max(np.linalg.norm(first.keypoints_px - expected, axis=1)) <= tolerance
    # The confidence is sigmoid of the disc's normalised value in each joint's channel (RGB order).
    channel_conf = sigmoid((255.0 - np.array(IMAGENET_MEAN_RGB)) / np.array(IMAGENET_STD_RGB))
    source_conf = np.array([channel_conf[k % 3] for k in range(17)])
    assert np.allclose(first.confidence, COCO_17.map_confidence(source_conf), atol=0.02 if kind == "simcc" else 0.1)
    assert first.lift_m is None
    # The second frame is cropped around the first frame's keypoints: a tighter box, the same answer.
    _, full_matrix = _backend(models, kind).preprocess(image)
    _, tracked_matrix = backend.preprocess(image)
    assert tracked_matrix[0, 0] > 1.5 * full_matrix[0, 0]
    second = backend.estimate(image)
    assert np.max(np.linalg.norm(second.keypoints_px - expected, axis=1)) <= tolerance
    backend.close()


def test_channel_order_and_normalisation_are_applied(models):
    image = marker_image(640, 480, DISCS)
    bgr = _backend(models, channel_order="bgr", mean=(127.5,) * 3, std=(127.5,) * 3).estimate(image)
    # In BGR order channel 0 is blue: joints of channel 0 now sit on the blue disc.
    swapped = {"red": DISCS["blue"], "green": DISCS["green"], "blue": DISCS["red"]}
    expected = expected_marker_joints(COCO_17, swapped)
    assert np.max(np.linalg.norm(bgr.keypoints_px - expected, axis=1)) <= SIMCC_TOLERANCE_PX
    np.testing.assert_allclose(bgr.confidence, sigmoid(1.0), atol=0.02)


def test_halpe_layout(models):
    est = _backend(models, "halpe", layout="halpe26").estimate(marker_image(640, 480, DISCS))
    expected = expected_marker_joints(HALPE_26, DISCS)
    assert np.max(np.linalg.norm(est.keypoints_px - expected, axis=1)) <= SIMCC_TOLERANCE_PX


def test_bad_options_and_mismatched_models_are_named(models, tmp_path):
    with pytest.raises(BackendError, match="model_path"):
        _backend({"simcc": tmp_path / "missing.onnx"})
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(BackendError, match="model_path"):
        _backend({"simcc": tmp_path / "junk.onnx"})
    with pytest.raises(BackendError, match="layout"):
        _backend(models, layout="openpose")
    with pytest.raises(BackendError, match="output"):
        _backend(models, "heatmap", output="simcc")  # one output where simcc needs two
    with pytest.raises(BackendError, match="input_size_wh"):
        _backend(models, input_size_wh=(256, 192))  # the model was exported for 192 x 256
    with pytest.raises(BackendError, match="backend onnx: .*box_pading"):
        _backend(models, box_pading=1.5)
    with pytest.raises(BackendError, match="unknown backend"):
        create_backend("openpose")
    backend = _backend(models, layout="halpe26")  # a 17-joint model declared as 26
    with pytest.raises(BackendError, match="halpe26"):
        backend.estimate(marker_image(64, 48, DISCS))
    with pytest.raises(BackendError, match="image"):
        _backend(models).estimate(np.zeros((10, 10), dtype=np.uint8))


def _frame(image_bytes: bytes, frame_id=3, width=640, height=480, encoding="jpeg") -> FrameMsg:
    camera = CameraPose(np.array([1.0, 2.0, -3.0]), np.eye(3))
    return FrameMsg(frame_id=frame_id, timestamp_s=12.5, encoding=encoding, width_px=width, height_px=height,
                    image=image_bytes, intrinsics=Intrinsics(width, height, 500.0), camera=camera)


def test_detector_makes_the_observation_with_the_frames_metadata(models):
    detector = Detector(_backend(models))
    image = marker_image(640, 480, DISCS)
    obs = detector.detect(_frame(encode(image, "png"), encoding="png"))
    assert (obs.frame_id, obs.timestamp_s, obs.source) == (3, 12.5, "onnx")
    assert obs.intrinsics.focal_px == 500.0 and np.allclose(obs.camera.position_m, [1, 2, -3])
    expected = expected_marker_joints(COCO_17, DISCS)
    assert np.max(np.linalg.norm(obs.keypoints_px - expected, axis=1)) <= SIMCC_TOLERANCE_PX
    assert np.all(obs.confidence > 0.5)
    np.testing.assert_array_equal(obs.lift_confidence, 0.0)  # no 3D from a 2D model: masked out
    assert detector.counters["frame.processed"] == 1 and detector.counters["frame.bad_image"] == 0


class _NobodyBackend:
    name = "nobody"

    def estimate(self, image_bgr):
        return PoseEstimate.nothing(image_bgr.shape[1], image_bgr.shape[0])

    def close(self):
        pass


class _CrashingBackend(_NobodyBackend):
    name = "crashing"

    def estimate(self, image_bgr):
        raise RuntimeError("model fell over")


class _AbsurdBackend(_NobodyBackend):
    name = "absurd"

    def estimate(self, image_bgr):
        return PoseEstimate(np.full((15, 2), 10.0), np.ones(15), np.full((15, 3), 1e6), np.ones(15))


def test_bad_frames_give_zero_confidence_observations_and_are_counted(models):
    detector = Detector(_backend(models))
    jpeg = encode(marker_image(640, 480, DISCS), "jpeg")
    truncated = detector.detect(_frame(jpeg[: len(jpeg) // 3]))
    wrong_size = detector.detect(_frame(jpeg, width=320, height=240))
    garbage = detector.detect(_frame(b"\xff\xd8\xff" + b"\x00" * 100))
    for obs in (truncated, wrong_size, garbage):
        np.testing.assert_array_equal(obs.confidence, 0.0)
        np.testing.assert_array_equal(obs.lift_confidence, 0.0)
        assert np.all(np.isfinite(obs.keypoints_px)) and obs.frame_id == 3
    assert detector.counters["frame.bad_image"] == 3 and detector.counters["frame.processed"] == 3
    # An empty payload never becomes a frame: the message layer refuses it (the node counts it malformed).
    with pytest.raises(MessageError, match="image"):
        _frame(b"")
    nobody = Detector(_NobodyBackend())
    assert not np.any(nobody.detect(_frame(jpeg)).confidence)
    assert nobody.counters["frame.no_person"] == 1
    crashing = Detector(_CrashingBackend())
    assert not np.any(crashing.detect(_frame(jpeg)).confidence)
    assert crashing.counters["frame.backend_error"] == 1
    absurd = Detector(_AbsurdBackend())  # a lift of a thousand kilometres: the message layer refuses it
    assert not np.any(absurd.detect(_frame(jpeg)).confidence)
    assert absurd.counters["frame.backend_error"] == 1 and absurd.counters["frame.processed"] == 1


def test_joints_outside_the_image_are_not_seen():
    class Outside(_NobodyBackend):
        def estimate(self, image_bgr):
            kp = np.tile([100.0, 100.0], (15, 1))
            kp[:5] = [[-20.0, 100.0], [100.0, -1.0], [641.0, 10.0], [10.0, 500.0], [1e9, 1e9]]
            return PoseEstimate(kp, np.ones(15))

    obs = Detector(Outside()).detect(_frame(encode(np.zeros((480, 640, 3), np.uint8))))
    np.testing.assert_array_equal(obs.confidence, [0.0] * 5 + [1.0] * 10)
