"""The 3D lift of an observation: pelvis-relative joints in the camera frame, from a backend, a lifter, or none.

The daemon's observation always carries ``lift_m`` (15, 3) and ``lift_confidence`` (15,). Where it
comes from (config ``detector.lift``):

* "backend": the backend's own 3D output (MediaPipe's world landmarks); a backend without one
  (a 2D ONNX model) sends zeros with zero lift confidence, which fusion reads as "no lift term".
* "onnx": an :class:`OnnxLifter`, a user-supplied 2D-to-3D network (no weights ship) run on the
  15 detected joints, for 2D-only backends.
* "none": always zeros with zero lift confidence.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from perception.backend import BackendError, PoseEstimate, open_onnx_session
from perception.joint_maps import BLAZEPOSE_33
from core.camera import Intrinsics
from core.skeleton import NUM_JOINTS, PELVIS, relative_to_pelvis

CAMERA_FROM_MEDIAPIPE_WORLD = np.eye(3)
"""Rotation taking MediaPipe world-landmark axes to the camera frame.

MediaPipe's world landmarks are metric, centred between the hips, with x to the image's right,
y down the image and z away from the camera (its image landmarks' convention: smaller z is
nearer), which is the camera frame's axes (x right, y down, z forward). The matrix is kept as a
named constant so that the convention lives in one place.
"""


def lift_from_mediapipe_world(world_m: np.ndarray, visibility: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MediaPipe world landmarks (33, 3) metres and visibilities (33,) -> lift (15, 3) and its confidences (15,).

    The lift is relative to the pelvis (the hips' midpoint), in the camera frame, metres.
    """
    world = np.asarray(world_m, dtype=float)
    camera = world @ CAMERA_FROM_MEDIAPIPE_WORLD.T
    lift = relative_to_pelvis(BLAZEPOSE_33.map_points(camera))
    confidence = np.clip(BLAZEPOSE_33.map_confidence(visibility), 0.0, 1.0)
    return lift, confidence


def observation_lift(estimate: PoseEstimate) -> tuple[np.ndarray, np.ndarray]:
    """The (15, 3) lift and (15,) lift confidence to send for ``estimate``: its own, or zeros masked out."""
    if estimate.lift_m is None:
        return np.zeros((NUM_JOINTS, 3)), np.zeros(NUM_JOINTS)
    return np.array(estimate.lift_m), np.array(estimate.lift_confidence)


LIFT_SOURCES = ("backend", "onnx", "none")
NORMALISATIONS = ("rays", "screen")


class Lifter(Protocol):
    """2D joints (15, 2) px with confidences (15,) and the camera -> lift (15, 3) m and its confidences (15,)."""

    name: str

    def lift(self, keypoints_px: np.ndarray, confidence: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]: ...

    def close(self) -> None: ...


def normalise_keypoints(keypoints_px: np.ndarray, intrinsics: Intrinsics, normalisation: str) -> np.ndarray:
    """Keypoints (..., J, 2) px as a lifting network's input.

    * "rays": ((u - cx) / f, (v - cy) / f), the normalised image coordinates (independent of the
      image size and focal length the network was trained with).
    * "screen": (2u / w - 1, 2v / w - h / w), VideoPose3D's convention (the width maps to [-1, 1]).
    """
    kp = np.asarray(keypoints_px, dtype=float)
    if normalisation == "rays":
        return (kp - (intrinsics.cx_px, intrinsics.cy_px)) / intrinsics.focal_px
    if normalisation == "screen":
        w, h = intrinsics.width_px, intrinsics.height_px
        return kp / w * 2.0 - (1.0, h / w)
    raise BackendError(f"normalisation: expected one of {NORMALISATIONS}, got '{normalisation}'")


class OnnxLifter:
    """A 2D-to-3D lifting network from a user-supplied ONNX file (none ships with activemocap).

    Contract of the model: input (1, 15, 2) float32, the project's 15 joints normalised as
    ``normalisation`` says; output (1, 15, 3), the pose in the camera frame (x right, y down,
    z forward), metres, any origin (the pelvis is subtracted here). A joint the 2D detector did not
    see is fed as detected and gets the 2D confidence (0) as its lift confidence.
    """

    name = "onnx-lifter"

    def __init__(self, model_path: str | Path, *, normalisation: str = "rays", threads: int = 1) -> None:
        if normalisation not in NORMALISATIONS:
            raise BackendError(f"normalisation: expected one of {NORMALISATIONS}, got '{normalisation}'")
        self._session = open_onnx_session(model_path, threads, "lift model_path")
        self._input = self._session.get_inputs()[0].name
        self.normalisation = normalisation

    def lift(self, keypoints_px: np.ndarray, confidence: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        x = normalise_keypoints(keypoints_px, intrinsics, self.normalisation).astype(np.float32)[None]
        out = np.asarray(self._session.run(None, {self._input: x})[0], dtype=float)
        if out.shape not in ((1, NUM_JOINTS, 3), (NUM_JOINTS, 3)):
            raise BackendError(f"lift model output: expected (1, {NUM_JOINTS}, 3), got {out.shape}")
        pose = out.reshape(NUM_JOINTS, 3)
        if not np.all(np.isfinite(pose)):
            raise BackendError("lift model output: NaN or infinite values")
        return pose - pose[PELVIS], np.clip(np.asarray(confidence, dtype=float), 0.0, 1.0)

    def close(self) -> None:
        self._session = None
