"""The person box for a top-down network and the affine crop between image and network input.

The box comes from the previous frame's keypoints (their bounding box, padded) when enough of
them were confident, else it is the full frame. It is widened or heightened to the network's
input aspect ratio so the crop does not distort the person.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre (u, v) and size (w, h), pixels."""

    center_px: tuple[float, float]
    size_px: tuple[float, float]


def full_frame_box(width_px: int, height_px: int) -> Box:
    return Box((width_px / 2.0, height_px / 2.0), (float(width_px), float(height_px)))


def box_from_keypoints(
    keypoints_px: np.ndarray,
    confidence: np.ndarray,
    width_px: int,
    height_px: int,
    *,
    padding: float = 1.25,
    min_confidence: float = 0.3,
    min_joints: int = 4,
) -> Box:
    """The padded bounding box of the keypoints (J, 2) whose confidence (J,) reaches ``min_confidence``.

    Falls back to the full frame when fewer than ``min_joints`` qualify or the box is degenerate.
    """
    kp = np.asarray(keypoints_px, dtype=float)
    good = (np.asarray(confidence, dtype=float) >= min_confidence) & np.all(np.isfinite(kp), axis=-1)
    if good.sum() < min_joints:
        return full_frame_box(width_px, height_px)
    lo, hi = kp[good].min(axis=0), kp[good].max(axis=0)
    size = (hi - lo) * padding
    if np.any(size < 1.0):
        return full_frame_box(width_px, height_px)
    center = (lo + hi) / 2.0
    return Box((float(center[0]), float(center[1])), (float(size[0]), float(size[1])))


def fit_aspect(box: Box, aspect_w_over_h: float) -> Box:
    """The smallest box with the same centre that holds ``box`` and has width/height ``aspect_w_over_h``."""
    w, h = box.size_px
    if w / h > aspect_w_over_h:
        h = w / aspect_w_over_h
    else:
        w = h * aspect_w_over_h
    return Box(box.center_px, (w, h))


def crop_matrix(box: Box, output_size_wh: tuple[int, int]) -> np.ndarray:
    """(2, 3) affine matrix taking image pixels to crop pixels: the box fills the ``output_size_wh`` crop."""
    out_w, out_h = output_size_wh
    sx = out_w / box.size_px[0]
    sy = out_h / box.size_px[1]
    cx, cy = box.center_px
    return np.array([[sx, 0.0, out_w / 2.0 - sx * cx], [0.0, sy, out_h / 2.0 - sy * cy]])


def crop_to_image(points_px: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Crop pixels (..., 2) back to image pixels through the inverse of the (2, 3) ``matrix``."""
    a = np.asarray(matrix, dtype=float)
    (p, q), (r, s) = a[:, :2]
    det = p * s - q * r
    if not np.isfinite(det) or abs(det) < 1e-12:
        raise ValueError(f"crop matrix: not invertible (determinant {det})")
    inverse = np.array([[s, -q], [-r, p]]) / det  # closed form: LAPACK's call overhead dwarfs a 2x2
    return (np.asarray(points_px, dtype=float) - a[:, 2]) @ inverse.T
