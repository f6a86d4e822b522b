"""What the recorder's Foxglove channels and the Rerun view derive from the messages, beyond drawing them: which
joints an obstacle hid from the camera (and which were out of frame), and the camera of the chosen view.

Pure functions over :mod:`core` types, shared by :mod:`service.recording.wellknown` and :mod:`activemocap.viewer`,
so both show the same thing. The occlusion is the simulated camera's own test (:meth:`core.scene.Scene.sight_blocked`
from the camera centre, as :mod:`sim_bridge.observe` drops the joints), out of frame is behind the camera or outside
the image (:func:`core.camera.in_front`, :func:`core.camera.in_image`); a joint can be both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import CameraPose, Intrinsics, camera_looking_at, in_front, in_image, project
from core.scene import Scene
from core.skeleton import NUM_JOINTS, PELVIS


@dataclass(frozen=True)
class HiddenJoints:
    """Of one frame's 15 joints: ``occluded`` (15,) bool, a cylinder or box cuts the line of sight from the camera;
    ``out_of_frame`` (15,) bool, behind the camera or outside the image; ``pixels_px`` (15, 2) their projection."""

    occluded: np.ndarray
    out_of_frame: np.ndarray
    pixels_px: np.ndarray


def hidden_joints(scene: Scene | None, joints_m, camera: CameraPose, intrinsics: Intrinsics | None) -> HiddenJoints:
    """Which of ``joints_m`` (15, 3) NED the camera ``camera`` (batch ()) could not see; no scene: none occluded,
    no ``intrinsics``: none out of frame (only behind the camera)."""
    joints = np.asarray(joints_m, dtype=float).reshape(NUM_JOINTS, 3)
    occluded = (np.zeros(NUM_JOINTS, dtype=bool) if scene is None or scene.empty
                else scene.sight_blocked(np.asarray(camera.position_m)[None, :], joints))
    out = ~in_front(joints, camera)
    pixels = np.zeros((NUM_JOINTS, 2))
    if intrinsics is not None:
        pixels = project(joints, camera, intrinsics)
        out |= ~in_image(pixels, intrinsics)
    return HiddenJoints(occluded=occluded, out_of_frame=out, pixels_px=pixels)


def chosen_view(positions_m, chosen_index: int, target_m) -> CameraPose | None:
    """The chosen candidate's camera at the end of its predicted path (``positions_m`` (C, N, 3) NED), aimed at
    ``target_m`` (3,) (the forecast pelvis then); None when none was chosen or the path is empty."""
    paths = np.asarray(positions_m, dtype=float)
    if chosen_index < 0 or paths.ndim != 3 or paths.shape[1] == 0:
        return None
    end, target = paths[chosen_index, -1], np.asarray(target_m, dtype=float)
    if np.linalg.norm(target - end) < 1e-6:
        return None
    return camera_looking_at(end, target)


def forecast_pelvis(window_joints_m) -> np.ndarray:
    """(3,) the pelvis of a window's last frame (``window_joints_m`` (F, 15, 3)): where the chosen view looks."""
    return np.asarray(window_joints_m, dtype=float)[-1, PELVIS]


def frustum_lines(camera: CameraPose, intrinsics: Intrinsics, depth_m: float) -> np.ndarray:
    """(8, 2, 3) the segments of a camera's viewing pyramid ``depth_m`` deep (apex to the 4 corners, the far
    rectangle): for viewers without a pinhole primitive."""
    k = intrinsics
    corners_px = np.array([[0.0, 0.0], [k.width_px, 0.0], [k.width_px, k.height_px], [0.0, k.height_px]])
    rays = np.column_stack([(corners_px[:, 0] - k.cx_px) / k.focal_px, (corners_px[:, 1] - k.cy_px) / k.focal_px,
                            np.ones(4)]) * depth_m
    far = np.asarray(camera.position_m) + rays @ np.asarray(camera.rotation).T
    apex = np.asarray(camera.position_m)
    return np.array([[apex, c] for c in far] + [[far[i], far[(i + 1) % 4]] for i in range(4)])
