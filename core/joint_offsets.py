"""Where a detector's joints sit on the body against the project's: one offset per joint in the torso's frame.

A detector's landmark and the clip's joint of the same name are not the same point: MediaPipe's head is
the ears' midpoint where a CMU skeleton's head joint lies on the neck's line, its hips and ankles sit on
the skin's outline of the joint, not at its centre. Such a difference moves with the body, so it is one
3-vector per joint in a frame that turns with the torso (:func:`torso_frame`): right, forward, up.
:func:`fit_offsets` finds them by least squares from detections against the truth (the pixel error is the
offset seen through the camera), :func:`offset_pixels` gives the pixel shift a set of offsets makes in a
view. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.files import read_json_file
from core.observation import InputError
from core.skeleton import L_HIP, L_SHOULDER, NECK, NUM_JOINTS, PELVIS, R_HIP, R_SHOULDER

MAX_FIT_ERROR_PX = 40.0
"""Pixel errors beyond this (a wrong limb, a swap left unnoticed) are left out of the fit."""


def torso_frame(joints: np.ndarray) -> np.ndarray:
    """(..., 3, 3) the torso's axes as columns (right, forward, up) of poses ``joints`` (..., 15, 3) in any
    right-handed frame (NED or a camera's): up from the pelvis to the neck, right from the hips' and the
    shoulders' left-to-right vectors made perpendicular to it, forward = up x right."""
    j = np.asarray(joints, dtype=float)
    if j.shape[-2:] != (NUM_JOINTS, 3):
        raise InputError(f"torso_frame: expected joints (..., 15, 3), got {j.shape}")
    up = j[..., NECK, :] - j[..., PELVIS, :]
    up = up / np.maximum(np.linalg.norm(up, axis=-1, keepdims=True), 1e-9)
    right = (j[..., R_HIP, :] - j[..., L_HIP, :]) + (j[..., R_SHOULDER, :] - j[..., L_SHOULDER, :])
    right = right - np.sum(right * up, axis=-1, keepdims=True) * up
    right = right / np.maximum(np.linalg.norm(right, axis=-1, keepdims=True), 1e-9)
    forward = np.cross(up, right)
    return np.stack([right, forward, up], axis=-1)


def offsets_world(joints: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
    """(..., 15, 3) the offsets (15, 3) torso-frame metres turned into the frame of ``joints`` (..., 15, 3)."""
    frame = torso_frame(joints)
    return np.einsum("...ab,jb->...ja", frame, np.asarray(offsets_m, dtype=float))


def projection_jacobians(points_cam_m: np.ndarray, focal_px: float) -> np.ndarray:
    """(..., J, 2, 3) d pixel / d point of points (..., J, 3) in the camera frame (pinhole, depth clamped at 0.1 m)."""
    p = np.asarray(points_cam_m, dtype=float)
    z = np.maximum(p[..., 2], 0.1)
    out = np.zeros(p.shape[:-1] + (2, 3))
    out[..., 0, 0] = focal_px / z
    out[..., 1, 1] = focal_px / z
    out[..., 0, 2] = -focal_px * p[..., 0] / z**2
    out[..., 1, 2] = -focal_px * p[..., 1] / z**2
    return out


def fit_offsets(joints_cam_m: np.ndarray, error_px: np.ndarray, seen: np.ndarray, focal_px: float,
                ridge: float = 1e-6) -> np.ndarray:
    """(15, 3) torso-frame offsets (m) that best explain pixel errors ``error_px`` (N, 15, 2) (detection minus the
    truth's projection) of true joints ``joints_cam_m`` (N, 15, 3) in each frame's camera frame, over the joints
    ``seen`` (N, 15) bool; errors beyond :data:`MAX_FIT_ERROR_PX` left out. Linearised: error = J B d."""
    joints = np.asarray(joints_cam_m, dtype=float)
    err = np.asarray(error_px, dtype=float)
    use = np.asarray(seen, dtype=bool) & (np.linalg.norm(err, axis=-1) < MAX_FIT_ERROR_PX)
    a = projection_jacobians(joints, focal_px) @ torso_frame(joints)[:, None]  # (N, 15, 2, 3)
    out = np.zeros((NUM_JOINTS, 3))
    for j in range(NUM_JOINTS):
        aj, ej = a[use[:, j], j], err[use[:, j], j]
        if len(aj) < 3:
            continue
        normal = np.einsum("nka,nkb->ab", aj, aj) + ridge * np.eye(3)
        out[j] = np.linalg.solve(normal, np.einsum("nka,nk->a", aj, ej))
    return out


def offset_pixels(joints_cam_m: np.ndarray, offsets_m: np.ndarray, focal_px: float) -> np.ndarray:
    """(..., 15, 2) the pixel shift that ``offsets_m`` (15, 3, torso frame) make at joints ``joints_cam_m`` (..., 15, 3)
    in the camera frame: the projection of the shifted joints minus that of the joints."""
    joints = np.asarray(joints_cam_m, dtype=float)
    moved = joints + offsets_world(joints, offsets_m)
    z0, z1 = np.maximum(joints[..., 2:], 0.1), np.maximum(moved[..., 2:], 0.1)
    return focal_px * (moved[..., :2] / z1 - joints[..., :2] / z0)


SCHEMA = "activemocap.joint_offsets"
VERSION = 1
TORSO = (NECK, PELVIS, R_HIP, L_HIP, R_SHOULDER, L_SHOULDER)
"""The joints :func:`torso_frame` is built from: a detection's own frame needs all of them in its lift."""


@dataclass(frozen=True)
class JointOffsets:
    """A detector's joints against the project's, in the torso's frame (right, forward, up), metres.

    ``offsets_m`` (15, 3): where the detector's 2D joint sits relative to the project's joint;
    ``lift_offsets_m`` (15, 3): the same for its lift (after the lift's scale, relative to its pelvis).
    :meth:`correct` takes them off a detection.
    """

    offsets_m: np.ndarray
    lift_offsets_m: np.ndarray

    def __post_init__(self) -> None:
        for name in ("offsets_m", "lift_offsets_m"):
            value = np.array(getattr(self, name), dtype=float)
            if value.shape != (NUM_JOINTS, 3) or not np.all(np.isfinite(value)):
                raise InputError(f"{name}: expected 15 x 3 finite numbers, got shape {value.shape}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def correct(self, keypoints_px: np.ndarray, confidence: np.ndarray, lift_m: np.ndarray,
                lift_confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints (15, 2) px, lift (15, 3) m) of one detection with the offsets taken off, in the torso frame of
        the detection's own lift (camera frame) and at its own scale (pixels per metre of the lift, a weak
        perspective fit of the 2D joints to the lift's x and y). A detection without a lift of the torso, or with
        fewer than four joints in both, is returned as it is."""
        kp = np.asarray(keypoints_px, dtype=float)
        lift = np.asarray(lift_m, dtype=float)
        both = (np.asarray(confidence) > 0) & (np.asarray(lift_confidence) > 0)
        if not np.all(np.asarray(lift_confidence)[list(TORSO)] > 0) or both.sum() < 4:
            return kp, lift
        frame = torso_frame(lift)
        a = lift[both, :2] - lift[both, :2].mean(axis=0)
        b = kp[both] - kp[both].mean(axis=0)
        scale_px_m = float(np.sum(a * b) / max(float(np.sum(a * a)), 1e-12))
        if not (np.isfinite(scale_px_m) and scale_px_m > 0):
            return kp, lift
        shift_px = scale_px_m * (self.offsets_m @ frame.T)[:, :2]
        lifted = lift - self.lift_offsets_m @ frame.T
        return kp - shift_px, lifted - lifted[PELVIS]


def load_joint_offsets(path) -> JointOffsets:
    """The :class:`JointOffsets` of a JSON file (``benchmarks/detector_bias.py --out``; relative: from the working
    directory if there, else the repository root); InputError naming the file and the field otherwise."""
    from core.observation_model import resolve_model_path
    from core.skeleton import JOINT_NAMES

    file = resolve_model_path(path)
    body = read_json_file(file, InputError, "no such joint offsets file (make one: benchmarks/detector_bias.py --out)",
                          "not a readable JSON joint offsets file")
    if not isinstance(body, dict) or body.get("schema") != SCHEMA or body.get("version") != VERSION:
        raise InputError(f"{file}: schema/version: expected {SCHEMA!r} version {VERSION}")
    if body.get("joints") != list(JOINT_NAMES):
        raise InputError(f"{file}: joints: expected the project's 15 joints in order {list(JOINT_NAMES)}")
    try:
        return JointOffsets(body.get("offsets_m"), body.get("lift_offsets_m"))
    except (InputError, TypeError, ValueError) as exc:
        raise InputError(f"{file}: {exc}") from None
