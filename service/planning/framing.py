"""Framing that survives a stop: would the drone still see the subject if it stopped after a candidate?

The candidates' visibility check covers their own forecast (``candidates.steps`` control steps,
0.6 s). A drone can be stopped for longer than that: a link loss freezes it for a few seconds, a
failsafe hovers it. A fixed-pitch camera high above a subject who walks towards it then loses the
subject under the image's lower edge, and nothing brings it back (docs/planning.md "Framing that
survives a stop"; the lost-subject case is in docs/results.md, 2026-12-20). :func:`framed_for_s` asks, for each candidate's last predicted position,
for how long a drone stopped there and turned to face the subject (as the setpoint streamer does while
hovering) would keep every joint in the image while the subject walks on at its forecast
horizontal velocity, up to ``hold_s`` seconds; with a gimbal (``pitch_rad`` None) the camera's pitch
follows the subject's pelvis within the gimbal's limits, so only a subject too close for the image
(or beyond the limits) is lost. Pure numpy, vectorised over candidates and times.

When a subject is lost all the same, :func:`reacquisition_point` says where to fly to see it again:
the nearest viewpoint, on the subject's bearing, from which a drone facing it frames every joint.
"""

from __future__ import annotations

import math

import numpy as np

from core.camera import Intrinsics, camera_pose_from_drone, visible
from core.skeleton import PELVIS


def framed_for_s(
    end_positions_m, last_pose_m, velocity_m_s, pitch_rad: float | None, intrinsics: Intrinsics, margin_px: float,
    hold_s: float, offset_body_m=(0.0, 0.0, 0.0), step_s: float = 0.25,
    pitch_limits_rad: tuple[float, float] = (-math.pi / 2, math.pi / 2),
) -> np.ndarray:
    """(C,) seconds the subject stays framed from each of ``end_positions_m`` (C, 3) NED m: ``hold_s``
    when it never leaves, else the last checked time before it does (0 when it is out at once).

    ``last_pose_m`` (15, 3): the subject's forecast pose at the candidates' last step;
    ``velocity_m_s`` (3,): its forecast velocity (only the horizontal part is carried on: the
    subject stays on the ground); ``pitch_rad``: the fixed camera pitch, or None for a gimbal aimed
    at the pelvis at each time, clamped to ``pitch_limits_rad`` (min, max); ``margin_px``: how far
    inside the border every joint must stay. Checked every ``step_s`` up to ``hold_s`` seconds
    (all 0 when ``hold_s`` is 0).
    """
    end = np.asarray(end_positions_m, dtype=float)
    if end.ndim != 2 or end.shape[1] != 3:
        raise ValueError(f"end_positions_m: expected shape (C, 3), got {end.shape}")
    if not (math.isfinite(hold_s) and hold_s >= 0) or not (math.isfinite(step_s) and step_s > 0):
        raise ValueError(f"hold_s must be >= 0 and step_s > 0, got {hold_s!r}, {step_s!r}")
    if hold_s == 0:
        return np.zeros(end.shape[0])
    pose = np.asarray(last_pose_m, dtype=float)
    v = np.asarray(velocity_m_s, dtype=float) * np.array([1.0, 1.0, 0.0])
    count = max(1, math.ceil(hold_s / step_s))
    times_s = hold_s * np.arange(1, count + 1) / count  # (T,)
    poses = pose[None] + times_s[:, None, None] * v  # (T, 15, 3)
    towards = poses[None, :, PELVIS] - end[:, None]  # (C, T, 3)
    yaw = np.arctan2(towards[..., 1], towards[..., 0])
    if pitch_rad is None:
        pitch_rad = np.clip(np.arctan2(-towards[..., 2], np.hypot(towards[..., 0], towards[..., 1])), *pitch_limits_rad)
    cameras = camera_pose_from_drone(np.broadcast_to(end[:, None], towards.shape), yaw, pitch_rad, offset_body_m)
    joints = np.broadcast_to(poses[None], (end.shape[0],) + poses.shape)
    framed = np.all(visible(joints, cameras, intrinsics, margin_px), axis=2)  # (C, T)
    kept = np.cumprod(framed, axis=1).sum(axis=1)  # checks passed before the first failure
    return np.concatenate([[0.0], times_s])[kept]


def reacquisition_point(
    position_m, pose_m, pitch_rad: float, intrinsics: Intrinsics, margin_px: float, distances_m, down_m,
    offset_body_m=(0.0, 0.0, 0.0),
) -> np.ndarray | None:
    """The viewpoint (3,) NED m nearest to ``position_m`` (3,) from which a drone facing the pelvis of
    ``pose_m`` (15, 3) NED m keeps every joint ``margin_px`` inside the image of its fixed-pitch
    (``pitch_rad``) camera; None when no viewpoint of the grid does. ``position_m`` itself when it
    frames the subject already (a frame lost to the detector, not to the geometry: stay).

    The grid keeps the drone's bearing from the subject (moving along it changes the elevation of
    the view and nothing else): horizontal distances ``distances_m`` (D,) from the pelvis times NED
    down coordinates ``down_m`` (A,) (the caller keeps both inside the safety envelope). A subject
    lost under the image's lower edge gives a point further out or lower; one above the upper edge,
    closer or higher.
    """
    here = np.asarray(position_m, dtype=float)
    pose = np.asarray(pose_m, dtype=float)
    distances, downs = np.asarray(distances_m, dtype=float).ravel(), np.asarray(down_m, dtype=float).ravel()
    if here.shape != (3,) or pose.shape != (15, 3) or not (np.all(np.isfinite(here)) and np.all(np.isfinite(pose))):
        raise ValueError(f"position_m (3,) and pose_m (15, 3) must be finite, got {here.shape} and {pose.shape}")
    if distances.size == 0 or downs.size == 0 or not (np.all(np.isfinite(distances)) and np.all(np.isfinite(downs))):
        raise ValueError("distances_m and down_m: need at least one finite value each")
    pelvis = pose[PELVIS]
    if _framed_from(here[None], pose, pitch_rad, intrinsics, margin_px, offset_body_m)[0]:
        return here.copy()
    away = here[:2] - pelvis[:2]
    norm = float(np.hypot(*away))
    bearing = away / norm if norm > 1e-6 else np.array([1.0, 0.0])
    d, a = np.meshgrid(distances, downs, indexing="ij")  # (D, A)
    points = np.stack([pelvis[0] + d * bearing[0], pelvis[1] + d * bearing[1], a], axis=-1).reshape(-1, 3)
    framed = _framed_from(points, pose, pitch_rad, intrinsics, margin_px, offset_body_m)
    if not framed.any():
        return None
    candidates = points[framed]
    return candidates[np.argmin(np.linalg.norm(candidates - here, axis=1))].copy()


def _framed_from(points_m: np.ndarray, pose_m: np.ndarray, pitch_rad: float, intrinsics: Intrinsics, margin_px: float,
                 offset_body_m) -> np.ndarray:
    """(P,) whether a drone at each of ``points_m`` (P, 3), facing the pelvis, frames every joint of ``pose_m`` (15, 3)."""
    pelvis = pose_m[PELVIS]
    yaw = np.arctan2(pelvis[1] - points_m[:, 1], pelvis[0] - points_m[:, 0])
    cameras = camera_pose_from_drone(points_m, yaw, pitch_rad, offset_body_m)
    return np.all(visible(np.broadcast_to(pose_m, (len(points_m), 15, 3)), cameras, intrinsics, margin_px), axis=1)


__all__ = ["framed_for_s", "reacquisition_point"]
