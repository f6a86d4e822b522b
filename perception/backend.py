"""The pose backend interface: one image in, the 15 joints out, with an optional 3D lift.

A backend is anything with ``name`` and ``estimate(image_bgr) -> PoseEstimate``; it holds its
model between calls (and may track the subject from frame to frame), so one backend instance
serves one camera stream, from one thread at a time. ``close()`` frees the model.
Backends are built by name through :func:`create_backend`, which imports each one lazily so that
an environment without (say) mediapipe can still run the others.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from core.observation import checked_array
from core.skeleton import NUM_JOINTS


class BackendError(RuntimeError):
    """A backend cannot be built or run as configured (missing package, bad option, bad model file)."""


@dataclass(frozen=True)
class PoseEstimate:
    """What a backend found in one image.

    * ``keypoints_px`` (15, 2): pixels (u right, v down) in the project's joint order; finite
      everywhere, also where the confidence is 0.
    * ``confidence`` (15,): in [0, 1]; 0 = not found.
    * ``lift_m`` (15, 3) or None: metric 3D pose relative to the pelvis in the camera frame
      (x right, y down, z forward), metres; None when the backend has no 3D output.
    * ``lift_confidence`` (15,) or None: in [0, 1], with ``lift_m``.
    """

    keypoints_px: np.ndarray
    confidence: np.ndarray
    lift_m: np.ndarray | None = None
    lift_confidence: np.ndarray | None = None

    def __post_init__(self) -> None:
        fields = {
            "keypoints_px": checked_array("keypoints_px", self.keypoints_px, (NUM_JOINTS, 2)),
            "confidence": checked_array("confidence", self.confidence, (NUM_JOINTS,)),
        }
        if (self.lift_m is None) != (self.lift_confidence is None):
            raise ValueError("pose estimate: lift_m and lift_confidence come together or not at all")
        if self.lift_m is not None:
            fields["lift_m"] = checked_array("lift_m", self.lift_m, (NUM_JOINTS, 3))
            fields["lift_confidence"] = checked_array("lift_confidence", self.lift_confidence, (NUM_JOINTS,))
        for name in ("confidence", "lift_confidence"):
            if name in fields and np.any((fields[name] < 0) | (fields[name] > 1)):
                raise ValueError(f"{name}: values must lie in [0, 1]")
        for name, arr in fields.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def found(self) -> bool:
        """Whether any joint was detected."""
        return bool(np.any(self.confidence > 0))

    @classmethod
    def nothing(cls, width_px: int, height_px: int) -> "PoseEstimate":
        """No person found: all joints at the image centre with zero confidence, and no lift."""
        keypoints = np.tile([width_px / 2.0, height_px / 2.0], (NUM_JOINTS, 1))
        return cls(keypoints, np.zeros(NUM_JOINTS))


@runtime_checkable
class PoseBackend(Protocol):
    """Image (H, W, 3) uint8 BGR (OpenCV's order) -> :class:`PoseEstimate` in that image's pixels."""

    name: str

    def estimate(self, image_bgr: np.ndarray) -> PoseEstimate: ...

    def close(self) -> None: ...


BACKENDS: dict[str, str] = {
    "mediapipe": "perception.mediapipe_backend:MediaPipeBackend",
    "onnx": "perception.onnx_backend:OnnxPoseBackend",
}
"""Backend name -> ``module:class``; each class takes its options as keyword arguments."""


def create_backend(name: str, options: dict[str, Any] | None = None) -> PoseBackend:
    """Build the backend ``name`` with keyword ``options``; BackendError names what is wrong."""
    if name not in BACKENDS:
        raise BackendError(f"unknown backend '{name}' (choose from {', '.join(sorted(BACKENDS))})")
    module_name, _, class_name = BACKENDS[name].partition(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    try:
        return cls(**(options or {}))
    except TypeError as exc:  # an unknown or missing option: name it
        raise BackendError(f"backend {name}: {exc}") from None


def check_image(image_bgr: np.ndarray) -> np.ndarray:
    """``image_bgr`` as a C-contiguous (H, W, 3) uint8 array, else BackendError."""
    image = np.asarray(image_bgr)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 1:
        raise BackendError(f"image: expected (H, W, 3) uint8, got {image.shape} {image.dtype}")
    return np.ascontiguousarray(image)


def open_onnx_session(model_path, threads: int, what: str):
    """An onnxruntime CPU session for ``model_path`` on ``threads`` intra-op threads.

    ``what`` names the option in errors ("model_path", "lift model_path"): a missing onnxruntime,
    a missing file or an unreadable model is a :class:`BackendError`, never onnxruntime's own types.
    """
    from pathlib import Path

    try:
        import onnxruntime as ort
    except ImportError as exc:
        raise BackendError(f"{what}: the ONNX backends need onnxruntime: pip install 'activemocap[onnx]'") from exc
    path = Path(model_path)
    if not path.is_file():
        raise BackendError(f"{what}: no ONNX model file at {path}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
        raise BackendError(f"{what}: cannot load {path}: {exc}") from exc

