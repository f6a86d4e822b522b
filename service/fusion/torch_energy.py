"""The fusion energy in torch (float64): the obviously-correct reference definition.

Same definition and normalisation as :mod:`service.fusion.energy` (read its docstring); the
numpy version is tested against this one (value and autograd gradient). Differentiate this
one for exact Hessians: ``torch.autograd.functional.hessian(lambda x: energy_torch(x, data, w), X)``.

``poses`` may carry leading batch dimensions (..., F, 15, 3); the result then has shape (...).
Extra views (other cameras, ``WindowData.extra_views``) add their projection and lift terms,
each view against the frame of its slot, in its own camera and intrinsics.
"""

from __future__ import annotations

import numpy as np
import torch

from core.camera import MIN_DEPTH_M
from service.fusion.energy import ANKLES, BONE_EPS_M2, EnergyWeights, difference_matrix, operator_times, term_scales
from service.fusion.window import WindowData
from core.skeleton import BONES, PELVIS

_B1 = torch.as_tensor(BONES[:, 0])
_B2 = torch.as_tensor(BONES[:, 1])


def window_tensors(data: WindowData, dtype=torch.float64) -> dict[str, torch.Tensor]:
    """The window's arrays as torch tensors (keypoints, confidences, lift, camera position/rotation, bones;
    ``view_*`` for the extra views when the window has any)."""
    t = lambda a: torch.tensor(np.array(a), dtype=dtype)  # noqa: E731
    views = data.extra_views
    extra = {} if views is None else {
        "view_slot": torch.as_tensor(np.array(views.slot), dtype=torch.long),
        "view_keypoints_px": t(views.keypoints_px),
        "view_confidence": t(views.confidence),
        "view_lift_world_m": t(views.lift_world_m),
        "view_lift_confidence": t(views.lift_confidence),
        "view_camera_position_m": t(views.camera.position_m),
        "view_camera_rotation": t(views.camera.rotation),
        "view_focal_px": t(views.focal_px),
        "view_centre_px": t(views.centre_px),
    }
    return extra | {
        "keypoints_px": t(data.keypoints_px),
        "confidence": t(data.confidence),
        "lift_world_m": t(data.lift_world_m),
        "lift_confidence": t(data.lift_confidence),
        "camera_position_m": t(data.camera.position_m),
        "camera_rotation": t(data.camera.rotation),
        "bone_lengths_m": t(data.bone_lengths_m),
        "anchor_poses_m": t(data.anchor_poses_m),
        "contact_d_m": t(data.contact_d_m),
        "contact_weight": t(data.contact_weight),
    }


def project_torch(points: torch.Tensor, position: torch.Tensor, rotation: torch.Tensor, intrinsics) -> torch.Tensor:
    """Pixels (..., J, 2) of NED points (..., J, 3) for cameras position (..., 3), R_world_from_camera (..., 3, 3)."""
    rel = points - position[..., None, :]
    pc = torch.einsum("...ji,...kj->...ki", rotation, rel)  # R^T rel
    depth = torch.clamp(pc[..., 2], min=MIN_DEPTH_M)
    u = intrinsics.focal_px * pc[..., 0] / depth + intrinsics.cx_px
    v = intrinsics.focal_px * pc[..., 1] / depth + intrinsics.cy_px
    return torch.stack([u, v], dim=-1)


def _joint_loss(residual: torch.Tensor, threshold: float) -> torch.Tensor:
    """Each joint's squared residual length (..., J), or Huber's loss of the length with a threshold > 0."""
    sq = (residual * residual).sum(-1)
    if threshold <= 0:
        return sq
    norm = torch.sqrt(sq + 1e-300)
    m = norm.clamp(max=threshold)
    return m * (2.0 * norm - m)


def energy_terms_torch(poses: torch.Tensor, data: WindowData, weights: EnergyWeights, tensors=None) -> dict[str, torch.Tensor]:
    """The weighted terms (each of shape (...)) at poses (..., F, 15, 3)."""
    d = tensors if tensors is not None else window_tensors(data, poses.dtype)
    s = term_scales(weights, data.num_frames, data.num_anchor_frames, data.frame_interval_s)
    rp = project_torch(poses, d["camera_position_m"], d["camera_rotation"], data.intrinsics) - d["keypoints_px"]
    e_p = s.projection * (d["confidence"] * _joint_loss(rp, weights.projection_huber_px)).sum((-1, -2))
    rl = (poses - poses[..., PELVIS : PELVIS + 1, :]) - d["lift_world_m"]
    e_l = s.lift * (d["lift_confidence"] * _joint_loss(rl, weights.lift_huber_m)).sum((-1, -2))
    if data.extra_views is not None:
        points = poses[..., d["view_slot"], :, :]  # (..., O, 15, 3)
        rel = points - d["view_camera_position_m"][:, None, :]
        pc = torch.einsum("oji,...okj->...oki", d["view_camera_rotation"], rel)  # R^T rel
        depth = torch.clamp(pc[..., 2], min=MIN_DEPTH_M)
        px = d["view_focal_px"][:, None, None] * pc[..., :2] / depth[..., None] + d["view_centre_px"][:, None, :]
        rp_o = px - d["view_keypoints_px"]
        e_p = e_p + s.projection * (d["view_confidence"] * _joint_loss(rp_o, weights.projection_huber_px)).sum((-1, -2))
        rl_o = (points - points[..., PELVIS : PELVIS + 1, :]) - d["view_lift_world_m"]
        e_l = e_l + s.lift * (d["view_lift_confidence"] * _joint_loss(rl_o, weights.lift_huber_m)).sum((-1, -2))
    anchors = d["anchor_poses_m"].expand(poses.shape[:-3] + d["anchor_poses_m"].shape)
    diff = torch.cat([anchors, poses], dim=-3)
    times = operator_times(data)
    if times is None:
        for _ in range(weights.smoothness_order):
            diff = diff[..., 1:, :, :] - diff[..., :-1, :, :]
    else:  # uneven steps: the divided differences
        op = torch.as_tensor(difference_matrix(len(times), weights.smoothness_order, times), dtype=poses.dtype)
        diff = torch.einsum("rf,...fjc->...rjc", op, diff)
    e_s = s.smoothness * (diff * diff).sum((-1, -2, -3))
    bone = poses[..., _B1, :] - poses[..., _B2, :]
    length = torch.sqrt((bone * bone).sum(-1) + BONE_EPS_M2)
    e_b = s.bone * ((length - d["bone_lengths_m"]) ** 2).sum((-1, -2))
    e_g = torch.zeros_like(e_b)
    if s.ground > 0:
        lower = torch.maximum(poses[..., ANKLES[0], 2], poses[..., ANKLES[1], 2])  # (..., F) the lower ankle's down coordinate
        r = lower - d["contact_d_m"]
        m = r.clamp(min=-weights.ground_huber_m, max=weights.ground_huber_m)
        rho = m * (2.0 * r - m)  # Huber: r^2 below the threshold t, 2 t |r| - t^2 above
        e_g = s.ground * (d["contact_weight"] * rho).sum(-1)
    return {"projection": e_p, "lift": e_l, "smoothness": e_s, "bone": e_b, "ground": e_g}


def energy_torch(poses: torch.Tensor, data: WindowData, weights: EnergyWeights, tensors=None) -> torch.Tensor:
    """E(X) at poses (..., F, 15, 3) float64 -> tensor (...). ``tensors``: a cached :func:`window_tensors`."""
    terms = energy_terms_torch(poses, data, weights, tensors)
    return terms["projection"] + terms["lift"] + terms["smoothness"] + terms["bone"] + terms["ground"]
