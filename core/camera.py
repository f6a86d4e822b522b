"""Pinhole camera on the drone: intrinsics, pose from the vehicle state, projection.

Frames and conventions (see docs/conventions.md):

* World: NED, metres. Vehicle body: FRD (forward, right, down); yaw about world down,
  0 = north, positive clockwise seen from above, like PX4.
* Gimbal pitch: rotation about the body's right axis, positive nose-up (aerospace);
  a camera looking down at the subject has a negative pitch.
* Camera (optical) frame: OpenCV's, x right, y down in the image, z along the optical axis.
  ``CameraPose.rotation`` is R_world_from_camera: its columns are the camera axes in NED.

Everything broadcasts over leading dimensions: a batch of cameras ``(..., 3)`` against
points ``(..., J, 3)`` (frames, candidates, or both).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Columns: camera x (right) = body y, camera y (down) = body z, camera z (optical axis) = body x.
_BODY_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

MIN_DEPTH_M = 1e-3
"""Projection divides by max(depth, MIN_DEPTH_M) so it stays finite; use :func:`in_front` to mask."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels. Defaults are the paper's simulator: 1024x576, f = 512, centred."""

    width_px: int = 1024
    height_px: int = 576
    focal_px: float = 512.0
    cx_px: float | None = None
    cy_px: float | None = None

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"intrinsics: width_px and height_px must be positive, got {self.width_px}x{self.height_px}")
        if not np.isfinite(self.focal_px) or self.focal_px <= 0:
            raise ValueError(f"intrinsics: focal_px must be positive and finite, got {self.focal_px}")
        if self.cx_px is None:
            object.__setattr__(self, "cx_px", self.width_px / 2.0)
        if self.cy_px is None:
            object.__setattr__(self, "cy_px", self.height_px / 2.0)
        for name in ("cx_px", "cy_px"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"intrinsics: {name} must be finite")

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) calibration matrix K."""
        return np.array([[self.focal_px, 0.0, self.cx_px], [0.0, self.focal_px, self.cy_px], [0.0, 0.0, 1.0]])

    @classmethod
    def from_config(cls, section: dict) -> "Intrinsics":
        """From the ``[camera]`` config table (width_px, height_px, focal_px, cx_px, cy_px; cx/cy < 0 = centre)."""
        cx = section.get("cx_px", -1.0)
        cy = section.get("cy_px", -1.0)
        return cls(
            width_px=int(section["width_px"]),
            height_px=int(section["height_px"]),
            focal_px=float(section["focal_px"]),
            cx_px=None if cx < 0 else float(cx),
            cy_px=None if cy < 0 else float(cy),
        )


@dataclass(frozen=True)
class CameraPose:
    """Camera position (..., 3) in NED metres and rotation R_world_from_camera (..., 3, 3)."""

    position_m: np.ndarray
    rotation: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        pos = np.array(self.position_m, dtype=float)
        rot = np.array(self.rotation, dtype=float)
        if pos.shape[-1:] != (3,):
            raise ValueError(f"camera pose: position_m must have shape (..., 3), got {pos.shape}")
        if rot.shape[-2:] != (3, 3) or rot.shape[:-2] != pos.shape[:-1]:
            raise ValueError(f"camera pose: rotation must have shape {pos.shape[:-1] + (3, 3)}, got {rot.shape}")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(rot))):
            raise ValueError("camera pose: position_m and rotation must be finite")
        pos.setflags(write=False)
        rot.setflags(write=False)
        object.__setattr__(self, "position_m", pos)
        object.__setattr__(self, "rotation", rot)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.position_m.shape[:-1]

    @property
    def optical_axis(self) -> np.ndarray:
        """(..., 3) unit viewing direction in NED."""
        return self.rotation[..., :, 2]

    @classmethod
    def from_checked(cls, position_m: np.ndarray, rotation: np.ndarray) -> "CameraPose":
        """A pose from float arrays that are already valid (cut or stacked from checked poses), without the checks.

        The arrays are taken over and made read-only in place.
        """
        pose = object.__new__(cls)
        for name, value in (("position_m", position_m), ("rotation", rotation)):
            value.setflags(write=False)
            object.__setattr__(pose, name, value)
        return pose

    def __getitem__(self, index) -> "CameraPose":
        """The poses at ``index`` into the batch dimensions (shapes are checked; the values were when the batch was made)."""
        position, rotation = self.position_m[index], self.rotation[index]
        if position.shape[-1:] != (3,) or rotation.shape != position.shape + (3,):
            raise IndexError(f"camera pose: index {index!r} must select whole poses (batch shape {self.batch_shape})")
        return CameraPose.from_checked(position, rotation)

    @staticmethod
    def stack(poses: "list[CameraPose]") -> "CameraPose":
        return CameraPose(
            np.stack([p.position_m for p in poses]), np.stack([p.rotation for p in poses])
        )


def rotation_world_from_camera(yaw_rad, pitch_rad) -> np.ndarray:
    """R_world_from_camera (..., 3, 3) for a camera with heading ``yaw_rad`` and gimbal pitch ``pitch_rad``."""
    yaw = np.asarray(yaw_rad, dtype=float)
    pitch = np.asarray(pitch_rad, dtype=float)
    yaw, pitch = np.broadcast_arrays(yaw, pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    zeros, ones = np.zeros_like(yaw), np.ones_like(yaw)
    rz = np.stack([np.stack([cy, -sy, zeros], -1), np.stack([sy, cy, zeros], -1), np.stack([zeros, zeros, ones], -1)], -2)
    ry = np.stack([np.stack([cp, zeros, sp], -1), np.stack([zeros, ones, zeros], -1), np.stack([-sp, zeros, cp], -1)], -2)
    return rz @ ry @ _BODY_FROM_CAMERA


def camera_pose_from_drone(drone_position_m, yaw_rad, gimbal_pitch_rad, offset_body_m=(0.0, 0.0, 0.0)) -> CameraPose:
    """Camera pose from the vehicle's NED position (..., 3), yaw (...), gimbal pitch (...) and a body-frame offset (3,).

    The gimbal is taken as stabilised: body roll and pitch do not move the image, and the
    offset turns with the yaw only.
    """
    drone = np.asarray(drone_position_m, dtype=float)
    yaw = np.asarray(yaw_rad, dtype=float)
    pitch = np.broadcast_to(np.asarray(gimbal_pitch_rad, dtype=float), yaw.shape)
    offset = np.asarray(offset_body_m, dtype=float)
    cy, sy = np.cos(yaw), np.sin(yaw)
    offset_ned = np.stack([cy * offset[0] - sy * offset[1], sy * offset[0] + cy * offset[1], np.broadcast_to(offset[2], yaw.shape)], -1)
    position = drone + offset_ned
    rotation = rotation_world_from_camera(yaw, pitch)
    rotation = np.broadcast_to(rotation, position.shape[:-1] + (3, 3))
    return CameraPose(position, rotation)


def look_at(camera_position_m, target_m) -> tuple[np.ndarray, np.ndarray]:
    """Yaw and gimbal pitch (radians) that point the optical axis from ``camera_position_m`` (..., 3) at ``target_m`` (..., 3)."""
    d = np.asarray(target_m, dtype=float) - np.asarray(camera_position_m, dtype=float)
    yaw = np.arctan2(d[..., 1], d[..., 0])
    pitch = np.arctan2(-d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    return yaw, pitch


def camera_looking_at(camera_position_m, target_m) -> CameraPose:
    """A camera at ``camera_position_m`` (..., 3) whose optical axis passes through ``target_m`` (..., 3)."""
    position = np.asarray(camera_position_m, dtype=float)
    yaw, pitch = look_at(position, target_m)
    position = np.broadcast_to(position, yaw.shape + (3,))
    return CameraPose(position, rotation_world_from_camera(yaw, pitch))


def world_to_camera(points_m, camera: CameraPose) -> np.ndarray:
    """Points (..., J, 3) in NED to the camera frame (..., J, 3)."""
    points = np.asarray(points_m, dtype=float)
    rel = points - camera.position_m[..., None, :]
    return rel @ camera.rotation  # row vectors: (R^T rel^T)^T


def camera_to_world(points_cam_m, camera: CameraPose) -> np.ndarray:
    """Points (..., J, 3) in the camera frame to NED (..., J, 3)."""
    points = np.asarray(points_cam_m, dtype=float)
    return np.einsum("...ij,...kj->...ki", camera.rotation, points) + camera.position_m[..., None, :]


def project(points_m, camera: CameraPose, intrinsics: Intrinsics) -> np.ndarray:
    """Pixel coordinates (..., J, 2) (u right, v down) of NED points (..., J, 3).

    Points at or behind the camera are projected with their depth clamped to
    :data:`MIN_DEPTH_M` so the result is finite; mask them with :func:`in_front`.
    """
    pc = world_to_camera(points_m, camera)
    depth = np.maximum(pc[..., 2], MIN_DEPTH_M)
    u = intrinsics.focal_px * pc[..., 0] / depth + intrinsics.cx_px
    v = intrinsics.focal_px * pc[..., 1] / depth + intrinsics.cy_px
    return np.stack([u, v], axis=-1)


def backproject(pixels_px, depth_m, camera: CameraPose, intrinsics: Intrinsics) -> np.ndarray:
    """NED points (..., J, 3) at camera depth ``depth_m`` (broadcast to (..., J)) along the rays of ``pixels_px`` (..., J, 2)."""
    pixels = np.asarray(pixels_px, dtype=float)
    depth = np.broadcast_to(np.asarray(depth_m, dtype=float), pixels.shape[:-1])
    x = (pixels[..., 0] - intrinsics.cx_px) / intrinsics.focal_px * depth
    y = (pixels[..., 1] - intrinsics.cy_px) / intrinsics.focal_px * depth
    return camera_to_world(np.stack([x, y, depth], axis=-1), camera)


def in_front(points_m, camera: CameraPose, min_depth_m: float = 0.1) -> np.ndarray:
    """Boolean (..., J): the point lies at least ``min_depth_m`` in front of the camera."""
    return world_to_camera(points_m, camera)[..., 2] >= min_depth_m


def in_image(pixels_px, intrinsics: Intrinsics, margin_px: float = 0.0) -> np.ndarray:
    """Boolean (..., J): the pixel lies inside the image, at least ``margin_px`` from its border."""
    p = np.asarray(pixels_px, dtype=float)
    return (
        (p[..., 0] >= margin_px)
        & (p[..., 0] <= intrinsics.width_px - margin_px)
        & (p[..., 1] >= margin_px)
        & (p[..., 1] <= intrinsics.height_px - margin_px)
    )


def visible(points_m, camera: CameraPose, intrinsics: Intrinsics, margin_px: float = 0.0) -> np.ndarray:
    """Boolean (..., J): in front of the camera and inside the image."""
    return in_front(points_m, camera) & in_image(project(points_m, camera, intrinsics), intrinsics, margin_px)
