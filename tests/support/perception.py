"""Helpers for the perception tests: a tiny ONNX "marker" pose model exported from torch, and marker images.

The marker model is a real top-down network graph with a known answer: joint k of K looks at
colour channel ``k % 3`` of its (normalised) input, squashes it with a sigmoid, and outputs
either SimCC vectors (the per-column and per-row maxima, repeated ``split_ratio`` times) or
heatmaps (4x4 max pooling). An image with one red, one green and one blue blob therefore
puts every joint on the blob of its channel, with a confidence of sigmoid((255 - mean) / std)
of that channel: the decoding, the crop and its inverse, the channel order and the
normalisation all show in the output.
"""

from __future__ import annotations

import threading
import time
import warnings
from pathlib import Path

import cv2  # noqa: F401 - imported at collection: OpenCV's loader sets LD_LIBRARY_PATH on first import,
import numpy as np  # which the suite's global-state guard would otherwise blame on the first test using it

RGB_CHANNEL_OF_COLOUR = {"red": 0, "green": 1, "blue": 2}
COLOUR_OF_RGB_CHANNEL = {v: k for k, v in RGB_CHANNEL_OF_COLOUR.items()}


def export_marker_model(path: Path, *, output: str, num_joints: int = 17, input_size_wh=(192, 256),
                        split_ratio: int = 2) -> Path:
    """Write the marker model (see the module docstring) to ``path`` as ONNX; needs torch."""
    import torch

    channels = torch.tensor([k % 3 for k in range(num_joints)])

    class MarkerPose(torch.nn.Module):
        def forward(self, x):
            maps = torch.sigmoid(x)[:, channels]  # (1, K, H, W)
            if output == "heatmap":
                return torch.nn.functional.max_pool2d(maps, 4)
            simcc_x = maps.amax(dim=2).repeat_interleave(split_ratio, dim=-1)
            simcc_y = maps.amax(dim=3).repeat_interleave(split_ratio, dim=-1)
            return simcc_x, simcc_y

    width, height = input_size_wh
    names = ["heatmaps"] if output == "heatmap" else ["simcc_x", "simcc_y"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter announces its deprecation
        torch.onnx.export(MarkerPose().eval(), (torch.zeros(1, 3, height, width),), str(path),
                          input_names=["input"], output_names=names, dynamo=False)
    return path


def marker_image(width: int, height: int, blobs: dict[str, tuple[float, float]], sigma_px: float = 8.0) -> np.ndarray:
    """A black (H, W, 3) uint8 BGR image with a Gaussian blob (peak 255) of each colour name at its (u, v) pixel.

    Blobs, not flat discs, so that each has one brightest pixel at its centre.
    """
    v, u = np.mgrid[0:height, 0:width]
    image = np.zeros((height, width, 3), dtype=float)
    for colour, (cu, cv) in blobs.items():
        blob = 255.0 * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2.0 * sigma_px**2))
        image[..., 2 - RGB_CHANNEL_OF_COLOUR[colour]] += blob
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def expected_marker_joints(joint_map, discs: dict[str, tuple[float, float]]) -> np.ndarray:
    """(15, 2) where the marker model should put the project's joints: each source joint on its channel's disc."""
    source = np.array([discs[COLOUR_OF_RGB_CHANNEL[k % 3]] for k in range(joint_map.num_source_joints)], dtype=float)
    return joint_map.map_points(source)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.asarray(x, dtype=float)))


def encode(image_bgr: np.ndarray, encoding: str = "jpeg") -> bytes:
    ok, buf = cv2.imencode(".jpg" if encoding == "jpeg" else ".png", image_bgr)
    assert ok
    return buf.tobytes()


class Collector:
    """Every sample on a key (not newest-only), gathered from Zenoh's thread."""

    def __init__(self, session, key: str, decode) -> None:
        self._lock = threading.Lock()
        self.items: list = []
        self._decode = decode
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        item = self._decode(sample.payload.to_bytes(), attachment)
        with self._lock:
            self.items.append(item)

    def snapshot(self) -> list:
        with self._lock:
            return list(self.items)

    def wait_for(self, predicate, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for item in self.snapshot():
                if predicate(item):
                    return item
            time.sleep(0.02)
        raise TimeoutError(f"no matching sample within {timeout_s} s; got {len(self.snapshot())}")

    def close(self) -> None:
        self._sub.undeclare()


def export_ray_lifter(path: Path, depth_m: float = 3.0) -> Path:
    """Write a lifting model to ``path`` that puts each joint at ``depth_m`` along its ray: (x, y) -> depth * (x, y, 1).

    Fed "rays" normalisation, its output is the exact back-projection of the 2D joints, so the
    test knows the lift it must get; needs torch.
    """
    import torch

    class RayLifter(torch.nn.Module):
        def forward(self, rays):  # (1, 15, 2)
            return depth_m * torch.cat([rays, torch.ones_like(rays[..., :1])], dim=-1)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(RayLifter().eval(), (torch.zeros(1, 15, 2),), str(path), input_names=["keypoints"],
                          output_names=["pose"], dynamo=False)
    return path
