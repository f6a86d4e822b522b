"""A top-down 2D pose network from a user-supplied ONNX file, run with onnxruntime.

No weights ship with activemocap: point ``model_path`` at an export of your own (for instance an
RTMPose-m body model exported by MMPose's deploy tools, SimCC output, 256x192 input).

Per frame: the person box (the previous frame's keypoints, padded, or the full frame) is fitted
to the input aspect ratio and cropped with an affine warp; the crop is normalised
(``(pixel - mean) / std`` per channel, in RGB or BGR order) into a (1, 3, H, W) float32 tensor; the
output (SimCC x/y pair or heatmaps) is decoded, taken back to image pixels, and mapped from the
model's joint layout to the 15 joints. This backend has no 3D lift.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from perception.backend import BackendError, PoseEstimate, check_image, open_onnx_session
from perception.crop import box_from_keypoints, crop_matrix, crop_to_image, fit_aspect, full_frame_box
from perception.decoding import DecodingError, decode_heatmaps, decode_simcc
from perception.joint_maps import JOINT_MAPS

OUTPUT_KINDS = ("simcc", "heatmap")
IMAGENET_MEAN_RGB = (123.675, 116.28, 103.53)
IMAGENET_STD_RGB = (58.395, 57.12, 57.375)


class OnnxPoseBackend:
    """Top-down ONNX pose model; see the module docstring for the pipeline.

    * ``input_size_wh``: network input (width, height), pixels (RTMPose body: 192 x 256).
    * ``mean`` / ``std``: per-channel normalisation in ``channel_order`` (pixel values 0..255).
    * ``output``: "simcc" (two outputs, x then y; ``simcc_split_ratio`` bins per pixel) or "heatmap".
    * ``layout``: the model's joint set, a name in ``perception.joint_maps.JOINT_MAPS``.
    * ``box_padding``, ``box_min_confidence``: how the box follows the previous frame's keypoints.
    * ``threads``: onnxruntime intra-op threads (1 = one core).
    """

    name = "onnx"

    def __init__(
        self,
        model_path: str | Path,
        *,
        input_size_wh: Sequence[int] = (192, 256),
        mean: Sequence[float] = IMAGENET_MEAN_RGB,
        std: Sequence[float] = IMAGENET_STD_RGB,
        channel_order: str = "rgb",
        output: str = "simcc",
        simcc_split_ratio: float = 2.0,
        layout: str = "coco17",
        box_padding: float = 1.25,
        box_min_confidence: float = 0.3,
        threads: int = 1,
    ) -> None:
        if output not in OUTPUT_KINDS:
            raise BackendError(f"output: expected one of {OUTPUT_KINDS}, got '{output}'")
        if layout not in JOINT_MAPS:
            raise BackendError(f"layout: expected one of {sorted(JOINT_MAPS)}, got '{layout}'")
        if channel_order not in ("rgb", "bgr"):
            raise BackendError(f"channel_order: expected 'rgb' or 'bgr', got '{channel_order}'")
        size = tuple(int(s) for s in input_size_wh)
        if len(size) != 2 or min(size) < 8:
            raise BackendError(f"input_size_wh: expected (width, height) of at least 8 px, got {tuple(input_size_wh)}")
        mean_arr = np.asarray(mean, dtype=np.float32).reshape(-1)
        std_arr = np.asarray(std, dtype=np.float32).reshape(-1)
        if mean_arr.shape != (3,) or std_arr.shape != (3,) or np.any(std_arr <= 0):
            raise BackendError("mean/std: expected three values each, std positive")
        if not box_padding >= 1.0:
            raise BackendError(f"box_padding: expected >= 1, got {box_padding}")
        self._session = open_onnx_session(model_path, threads, "model_path")
        model_input = self._session.get_inputs()[0]
        self._input_name = model_input.name
        shape = list(model_input.shape)
        if len(shape) != 4 or any(isinstance(d, int) and d != want for d, want in zip(shape[1:], (3, size[1], size[0]))):
            raise BackendError(
                f"input_size_wh: {size[0]}x{size[1]} does not fit the model's input {shape} (expected (1, 3, height, width))"
            )
        self._output_names = [o.name for o in self._session.get_outputs()]
        expected_outputs = 2 if output == "simcc" else 1
        if len(self._output_names) < expected_outputs:
            raise BackendError(f"output: {output} needs {expected_outputs} model outputs, {model_path} has {len(self._output_names)}")
        self.input_size_wh = size
        self._mean = mean_arr
        self._inv_std = (1.0 / std_arr).astype(np.float32)
        self._swap_rb = channel_order == "rgb"
        self.output = output
        self.simcc_split_ratio = float(simcc_split_ratio)
        self.joint_map = JOINT_MAPS[layout]
        self.box_padding = float(box_padding)
        self.box_min_confidence = float(box_min_confidence)
        self._previous: tuple[np.ndarray, np.ndarray, tuple[int, int]] | None = None

    def reset(self) -> None:
        """Forget the previous frame (the next box is the full frame)."""
        self._previous = None

    def _box(self, width: int, height: int):
        if self._previous is not None and self._previous[2] == (width, height):
            box = box_from_keypoints(
                self._previous[0], self._previous[1], width, height,
                padding=self.box_padding, min_confidence=self.box_min_confidence,
            )
        else:
            box = full_frame_box(width, height)
        return fit_aspect(box, self.input_size_wh[0] / self.input_size_wh[1])

    def preprocess(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (1, 3, H, W) float32 input tensor and the (2, 3) image-to-crop matrix for this frame."""
        import cv2

        image = check_image(image_bgr)
        height, width = image.shape[:2]
        matrix = crop_matrix(self._box(width, height), self.input_size_wh)
        crop = cv2.warpAffine(image, matrix, self.input_size_wh, flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
        if self._swap_rb:
            crop = crop[..., ::-1]
        tensor = crop.astype(np.float32)
        tensor -= self._mean
        tensor *= self._inv_std
        return np.ascontiguousarray(tensor.transpose(2, 0, 1)[None]), matrix

    def estimate(self, image_bgr: np.ndarray) -> PoseEstimate:
        tensor, matrix = self.preprocess(image_bgr)
        height, width = image_bgr.shape[:2]
        outputs = self._session.run(self._output_names, {self._input_name: tensor})
        try:
            if self.output == "simcc":
                crop_kp, conf = decode_simcc(outputs[0], outputs[1], self.simcc_split_ratio)
            else:
                crop_kp, conf = decode_heatmaps(outputs[0], self.input_size_wh)
        except DecodingError as exc:
            raise BackendError(f"model output: {exc}") from exc
        if crop_kp.shape[0] != self.joint_map.num_source_joints:
            raise BackendError(
                f"layout: {self.joint_map.name} has {self.joint_map.num_source_joints} joints, the model gives {crop_kp.shape[0]}"
            )
        image_kp = crop_to_image(crop_kp, matrix)
        self._previous = (image_kp, conf, (width, height))
        return PoseEstimate(self.joint_map.map_points(image_kp), self.joint_map.map_confidence(conf))

    def close(self) -> None:
        self._session = None
