"""Where the daemon says the subject is: its fused pose projected into a frame, a box for the zoomed look.

The daemon publishes its fused pose (``{prefix}/fused_pose``, NED metres) every frame it fuses. A frame
carries the camera pose it was taken from, so the node can project the daemon's latest pose into
it: :func:`hint_box` gives the padded box of the projected joints, which
:class:`~perception.zoom.ZoomFallback` searches (enlarged) when the backend has lost the person and
its own last detection is too old. That replaces the blind grid search where the daemon knows
better, e.g. a small person re-acquired after a turn away. Pure numpy, no I/O.
"""

from __future__ import annotations

import numpy as np

from core.camera import project, world_to_camera
from perception.crop import Box, box_from_keypoints

MIN_DEPTH_M = 0.5
"""Joints nearer the camera than this (or behind it) give no box: the projection is not a person's outline."""
PADDING = 1.4
"""The box around the projected joints, grown by this (the fused pose lags and errs by decimetres)."""


def hint_box(joints_m: np.ndarray, camera, intrinsics, *, padding: float = PADDING) -> Box | None:
    """The padded box (pixels) of the joints (15, 3) NED m seen from ``camera`` with ``intrinsics``; None when a
    joint is behind (or within :data:`MIN_DEPTH_M` of) the camera, or the box misses the image."""
    joints = np.asarray(joints_m, dtype=float)
    if camera is None or joints.ndim != 2 or not np.all(np.isfinite(joints)):
        return None
    if np.any(world_to_camera(joints, camera)[:, 2] < MIN_DEPTH_M):
        return None
    uv = project(joints, camera, intrinsics)
    w, h = intrinsics.width_px, intrinsics.height_px
    box = box_from_keypoints(uv, np.ones(len(uv)), w, h, padding=padding, min_confidence=0.5)
    (cu, cv), (bw, bh) = box.center_px, box.size_px
    if (bw, bh) == (float(w), float(h)) or cu + bw / 2 < 0 or cu - bw / 2 > w or cv + bh / 2 < 0 or cv - bh / 2 > h:
        return None
    return box


class SubjectHint:
    """The daemon's latest fused pose (:class:`~core.messages.FusedPoseMsg`), and its box in a frame taken within
    ``max_age_s`` seconds of it (same clock: the frame's timestamp and the daemon's, both the vehicle's)."""

    def __init__(self, max_age_s: float = 1.0) -> None:
        if not (np.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"detector.subject_hint_max_age_s: must be > 0, got {max_age_s}")
        self.max_age_s = float(max_age_s)
        self.latest = None
        self.used = 0
        """Frames given a box."""

    def update(self, msg) -> None:
        """Keep ``msg`` (a FusedPoseMsg) if it is not older than the one held."""
        if self.latest is None or msg.timestamp_s >= self.latest.timestamp_s:
            self.latest = msg

    def box_for(self, frame) -> Box | None:
        """The box of the latest pose in ``frame`` (a :class:`~core.messages.FrameMsg`), or None (no pose, too old,
        no camera pose in the frame, or not in view)."""
        msg = self.latest
        if msg is None or frame.camera is None or abs(frame.timestamp_s - msg.timestamp_s) > self.max_age_s:
            return None
        box = hint_box(msg.joints_m, frame.camera, frame.intrinsics)
        self.used += int(box is not None)
        return box
