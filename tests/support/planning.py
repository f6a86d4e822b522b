"""Random but realistic planning states for the planning tests."""

from __future__ import annotations

import numpy as np

from core.camera import CameraPose, Intrinsics, camera_looking_at, project
from service.fusion.window import WindowData
from service.planning.forecast import forecast_poses
from service.planning.uncertainty import PlanningWindow, planning_window
from core.skeleton import AVERAGE_BONE_LENGTHS_M, PELVIS

_T_POSE = np.array([
    [0.0, 0.0, -1.70], [0.0, 0.0, -1.45], [0.0, 0.18, -1.45], [0.0, 0.45, -1.40], [0.05, 0.70, -1.35],
    [0.0, -0.18, -1.45], [0.0, -0.45, -1.40], [0.05, -0.70, -1.35], [0.0, 0.10, -0.95], [0.03, 0.10, -0.52],
    [0.0, 0.10, -0.10], [0.0, -0.10, -0.95], [0.03, -0.10, -0.52], [0.0, -0.10, -0.10], [0.0, 0.0, -0.95],
])


def random_state(seed: int, k: int, m: int, num_candidates: int, radius_m: float = 7.0) -> tuple[PlanningWindow, CameraPose]:
    """A planning window (k observed + m forecast frames) and candidate cameras (C, m) around the forecast pelvis."""
    rng = np.random.default_rng(seed)
    velocity = rng.normal(size=3) * np.array([0.3, 0.3, 0.0])
    poses = _T_POSE + velocity * np.arange(k)[:, None, None] + rng.normal(scale=0.03, size=(k, 15, 3))
    bearings = rng.uniform(0, 2 * np.pi, k)
    cam_pos = poses[:, PELVIS] + radius_m * np.stack([np.cos(bearings), np.sin(bearings), rng.uniform(-0.3, 0.0, k)], -1)
    cams = camera_looking_at(cam_pos, poses[:, PELVIS])
    intr = Intrinsics()
    kp = project(poses, cams, intr) + rng.normal(scale=3.0, size=(k, 15, 2))
    lift = poses - poses[:, PELVIS : PELVIS + 1] + rng.normal(scale=0.05, size=(k, 15, 3))
    past = WindowData(
        keypoints_px=kp, confidence=rng.uniform(0.5, 1.0, (k, 15)), lift_world_m=lift,
        lift_confidence=np.ones((k, 15)), camera=cams, intrinsics=intr, bone_lengths_m=AVERAGE_BONE_LENGTHS_M,
        observed=np.ones(k, dtype=bool), times_s=0.2 * np.arange(k),
    )
    future = forecast_poses(poses, AVERAGE_BONE_LENGTHS_M, m)
    window = planning_window(past, poses, future)
    ang = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(num_candidates) / num_candidates
    offsets = radius_m * np.stack([np.cos(ang), np.sin(ang), rng.uniform(-0.5, 0.2, num_candidates)], -1)
    positions = future[None, :, PELVIS] + offsets[:, None, :]
    cand = camera_looking_at(positions, np.broadcast_to(future[None, :, PELVIS], positions.shape))
    return window, cand
