"""First-frame initialisation and single-frame baselines.

* :func:`backproject_pose`: the paper's initialisation: the 2D joints back-projected to the one
  camera depth d at which the back-projected bone lengths match reference lengths (an average
  human by default) in the least-squares sense: ``d = sum_b L_b |dr_b| / sum_b |dr_b|^2`` with
  ``dr_b`` the difference of the two joints' normalised rays (z = 1) over the bones whose joints
  are both confident.
* :func:`lift_pose`: the single-frame lift baseline: the scaled lift rotated into NED and
  anchored at the back-projected pelvis.
"""

from __future__ import annotations

import numpy as np

from core.camera import backproject
from service.fusion.window import scaled_world_lift
from core.observation import InputError, Observation
from core.skeleton import AVERAGE_BONE_LENGTHS_M, BONES, PELVIS


def backprojection_depth(observation: Observation, bone_lengths_m=AVERAGE_BONE_LENGTHS_M) -> float:
    """Camera depth (metres) at which the back-projected 2D joints have bone lengths closest to ``bone_lengths_m`` (14,)."""
    intr = observation.intrinsics
    kp = observation.keypoints_px
    rays = np.stack([(kp[:, 0] - intr.cx_px) / intr.focal_px, (kp[:, 1] - intr.cy_px) / intr.focal_px], -1)
    dr = np.linalg.norm(rays[BONES[:, 0]] - rays[BONES[:, 1]], axis=-1)
    use = (observation.confidence[BONES[:, 0]] > 0) & (observation.confidence[BONES[:, 1]] > 0)
    den = float(np.sum(dr[use] ** 2))
    if not use.any() or den < 1e-12:
        raise InputError("confidence: too few confident joints to back-project the first frame (need one whole bone)")
    return float(np.sum(np.asarray(bone_lengths_m)[use] * dr[use]) / den)


def backproject_pose(observation: Observation, bone_lengths_m=AVERAGE_BONE_LENGTHS_M) -> np.ndarray:
    """Pose (15, 3) NED: every 2D joint back-projected to :func:`backprojection_depth`.

    Joints with zero confidence are placed at the pelvis's position if it is confident, else at the
    mean of the confident joints (they carry no information; the caller's energy masks them).
    """
    depth = backprojection_depth(observation, bone_lengths_m)
    pose = backproject(observation.keypoints_px, depth, observation.camera, observation.intrinsics)
    ok = observation.confidence > 0
    fill = pose[PELVIS] if ok[PELVIS] else pose[ok].mean(axis=0)
    return np.where(ok[:, None], pose, fill)


def lift_pose(
    observation: Observation, bone_lengths_m, anchor_bone_lengths_m=AVERAGE_BONE_LENGTHS_M, lift_noise_std_m: float = 0.0
) -> np.ndarray:
    """Single-frame lift baseline (15, 3) NED: the lift scaled to ``bone_lengths_m`` (14,) (:func:`lift_scale`), rotated to NED, placed at the back-projected pelvis."""
    lift, _ = scaled_world_lift(
        observation.lift_m, observation.camera, np.asarray(bone_lengths_m, float), observation.lift_confidence, lift_noise_std_m
    )
    pelvis = backproject_pose(observation, anchor_bone_lengths_m)[PELVIS]
    return lift + pelvis


def anchored_lift_pose(
    observation: Observation, bone_lengths_m, lift_noise_std_m: float = 0.0, iterations: int = 10
) -> np.ndarray:
    """The scaled world lift (15, 3) placed at the pelvis position that best reprojects it onto the 2D joints.

    Starts from :func:`lift_pose` (the pelvis of the back-projection at the average human's
    depth) and refines the translation t (3,) alone by Gauss-Newton on
    ``sum_j c_j |u_j - Pi(t + lift_j)|^2``: a well-conditioned 3-parameter problem that puts the
    subject at the depth its calibrated size implies, before the full energy refines the pose.
    """
    from core.camera import project
    from service.fusion.energy import projection_jacobian

    lift, _ = scaled_world_lift(
        observation.lift_m, observation.camera, np.asarray(bone_lengths_m, float), observation.lift_confidence, lift_noise_std_m
    )
    t = backproject_pose(observation)[PELVIS]
    w = observation.confidence[:, None]
    for _ in range(iterations):
        points = t + lift
        r = np.sqrt(w) * (project(points, observation.camera, observation.intrinsics) - observation.keypoints_px)
        jac = np.sqrt(w)[..., None] * projection_jacobian(points, observation.camera, observation.intrinsics)  # (15, 2, 3)
        jac = jac.reshape(-1, 3)
        h = jac.T @ jac + 1e-9 * np.trace(jac.T @ jac) * np.eye(3)
        step = -np.linalg.solve(h, jac.T @ r.reshape(-1))
        t = t + step
        if np.max(np.abs(step)) < 1e-5:
            break
    if not np.all(np.isfinite(t)):
        return lift + backproject_pose(observation)[PELVIS]
    return lift + t
