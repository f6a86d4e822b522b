"""Exact analytic Hessian of the fusion energy (:mod:`service.fusion.energy`), block by block.

The energy couples frames only through the smoothness term ``a_s |D [anchors; X]|^2`` (D the
difference operator of order 1 or 2 over the fixed anchor frames and the window,
:func:`service.fusion.energy.smoothness_operator`), so its Hessian over a
window of F frames is block banded: a (45, 45) block per frame, and ``K[f, g] I_45`` between
frames f != g with the frame coupling ``K = 2 a_s D_x^T D_x`` (F, F), D_x the window columns of D (``a_t`` are the effective
weights of :func:`service.fusion.energy.term_scales`). Each frame block is the sum of

* projection, per joint (3x3), with ``r = Pi(X) - u`` (pixels) and ``A = dPi/dX`` (2x3)::

      2 a_p c (A^T A + sum_k r_k d2Pi_k/dX2),   d2Pi_k/dX2 = R (d2Pi_k/dp2) R^T

  where p = R^T (X - C) is the point in the camera frame (second derivatives of
  u = f x / z + cx: d2u/dxdz = -f/z^2, d2u/dz2 = 2 f x / z^3; zero where the depth is clamped);
* lift, per non-pelvis joint j: ``2 a_l l_j [[I, -I], [-I, I]]`` on (j, pelvis) (the lift is
  constant in X, so this is exact);
* smoothness on the diagonal: ``K[f, f] I``;
* bone, per bone with v = X_b1 - X_b2, d = sqrt(v.v + eps)::

      H_v = 2 a_b (v v^T / d^2 + (d - L) (I / d - v v^T / d^3)),   [[H_v, -H_v], [-H_v, H_v]]

Extra views (other cameras, ``WindowData.extra_views``) add their own projection blocks (same
formula, their camera and intrinsics) and lift blocks to the frame of their slot: only the
diagonal blocks grow, the frame coupling stays the smoothness's.

All of it is vectorised over frames (and over candidates for the projection Gauss-Newton part
that the planner varies). Variable order is ``X.reshape(-1)``: frame, joint, x/y/z.
"""

from __future__ import annotations

import functools

import numpy as np

from core.camera import MIN_DEPTH_M, CameraPose, Intrinsics, world_to_camera
from service.fusion.energy import (
    BONE_EPS_M2,
    FRAME_VARS,
    EnergyWeights,
    TermScales,
    ANKLES,
    difference_matrix,
    operator_times,
    projection_jacobian,
    term_scales,
)
from service.fusion.window import REFERENCE_FRAME_INTERVAL_S, ExtraViews, WindowData, slot_sum_matrix
from core.skeleton import BONE_INCIDENCE, BONES, NUM_BONES, NUM_JOINTS, PELVIS

__all__ = [
    "projection_gauss_newton_blocks",
    "projection_hessian_blocks",
    "view_projection_hessian_blocks",
    "add_view_blocks",
    "view_lift_confidence",
    "lift_hessian_blocks",
    "bone_hessian_blocks",
    "bone_hessian_blocks_from_vectors",
    "bone_compression_blocks",
    "frame_hessian_blocks",
    "frame_blocks_from_parts",
    "add_ground_hessian",
    "smoothness_coupling",
    "assemble_dense",
    "energy_hessian",
]


_INCIDENCE = BONE_INCIDENCE
_LIFT_PATTERN = np.zeros((NUM_JOINTS, NUM_JOINTS, NUM_JOINTS))  # per joint j: (e_j - e_pelvis)(e_j - e_pelvis)^T
for _j in range(NUM_JOINTS):
    if _j != PELVIS:
        _e = np.zeros(NUM_JOINTS)
        _e[_j], _e[PELVIS] = 1.0, -1.0
        _LIFT_PATTERN[_j] = np.outer(_e, _e)
_LIFT_PATTERN = _LIFT_PATTERN.reshape(NUM_JOINTS, NUM_JOINTS * NUM_JOINTS)
_JOINT_DIAGONAL = np.arange(NUM_JOINTS) * (NUM_JOINTS + 1)  # flat indices of (j, j) in a 15 x 15 matrix
JOINT_BLOCK_INDEX = (
    (np.arange(NUM_JOINTS)[:, None, None] * 3 + np.arange(3)[:, None]) * FRAME_VARS + np.arange(NUM_JOINTS)[:, None, None] * 3 + np.arange(3)
).reshape(-1)
"""Flat indices (135,) into a (45, 45) frame block of each joint's (3, 3) diagonal block, in (joint, row, col) order."""


def projection_gauss_newton_blocks(points_m, camera: CameraPose, intrinsics: Intrinsics, confidence, scale: float) -> np.ndarray:
    """``2 a_p c A^T A`` (..., J, 3, 3) at points (..., J, 3): the projection Hessian where the residual is zero.

    ``camera`` broadcasts against the points' leading dimensions, ``confidence`` is (..., J)
    and ``scale`` the effective projection weight a_p.
    """
    a = projection_jacobian(points_m, camera, intrinsics)  # (..., J, 2, 3)
    c = 2.0 * scale * np.asarray(confidence, dtype=float)
    return c[..., None, None] * np.einsum("...ki,...kj->...ij", a, a)


def projection_hessian_blocks(points_m, camera: CameraPose, intrinsics: Intrinsics, keypoints_px, confidence, scale: float) -> np.ndarray:
    """Exact projection-term Hessian per joint (..., J, 3, 3), residual curvature included.

    Both parts are formed in the camera frame, ``M = a^T a + sum_k r_k d2Pi_k/dp2`` with
    ``a = dPi/dp`` (2x3), and rotated once: ``2 a_p c R M R^T``.
    """
    return _projection_hessian(points_m, camera, intrinsics.focal_px, intrinsics.cx_px, intrinsics.cy_px, keypoints_px, confidence, scale)


def view_projection_hessian_blocks(poses_m, views: ExtraViews, scale: float) -> np.ndarray:
    """:func:`projection_hessian_blocks` (O, 15, 3, 3) of the extra views at poses (F, 15, 3), each view in its
    own camera and intrinsics against the frame of its slot (residual curvature included)."""
    points = np.asarray(poses_m, dtype=float)[views.slot]
    centre = views.centre_px
    return _projection_hessian(points, views.camera, views.focal_px[:, None], centre[:, 0:1], centre[:, 1:2],
                               views.keypoints_px, views.confidence, scale)


def view_lift_confidence(views: ExtraViews, num_frames: int) -> np.ndarray:
    """(F, 15): the extra views' lift confidences summed per frame (the lift Hessian is linear in them)."""
    return views.slot_sum(num_frames) @ views.lift_confidence


def add_view_blocks(blocks: np.ndarray, view_blocks: np.ndarray, slot: np.ndarray) -> np.ndarray:
    """``blocks`` (F, 45, 45) += per-view joint blocks (V, 15, 3, 3) on the diagonal of the frames ``slot`` (V,), in place."""
    n = blocks.shape[0]
    blocks.reshape(n, -1)[:, JOINT_BLOCK_INDEX] += slot_sum_matrix(slot, n) @ view_blocks.reshape(slot.shape[0], -1)
    return blocks


def _projection_hessian(points_m, camera: CameraPose, f, cx, cy, keypoints_px, confidence, scale: float) -> np.ndarray:
    """:func:`projection_hessian_blocks` with the focal length and principal point as numbers or arrays
    broadcasting against (..., J)."""
    points = np.asarray(points_m, dtype=float)
    pc = world_to_camera(points, camera)
    x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
    clamped = z < MIN_DEPTH_M
    zc = np.maximum(z, MIN_DEPTH_M)
    kp = np.asarray(keypoints_px, dtype=float)
    g = f / zc
    ru = g * x + cx - kp[..., 0]
    rv = g * y + cy - kp[..., 1]
    # dPi/dp = [[g, 0, a02], [0, g, a12]]; sum_k r_k d2Pi_k/dp2 has entries at (x,z), (y,z), (z,z). Zero where clamped.
    a02, a12 = -g * x / zc, -g * y / zc
    hxz, hyz = -f * ru / zc**2, -f * rv / zc**2
    hzz = 2.0 * f * (ru * x + rv * y) / zc**3
    if clamped.any():
        a02, a12, hxz, hyz, hzz = (np.where(clamped, 0.0, part) for part in (a02, a12, hxz, hyz, hzz))
    m = np.zeros(points.shape[:-1] + (3, 3))
    m[..., 0, 0] = m[..., 1, 1] = g * g
    m[..., 0, 2] = m[..., 2, 0] = g * a02 + hxz
    m[..., 1, 2] = m[..., 2, 1] = g * a12 + hyz
    m[..., 2, 2] = a02 * a02 + a12 * a12 + hzz
    rot = camera.rotation[..., None, :, :]
    c = 2.0 * scale * np.asarray(confidence, dtype=float)
    return c[..., None, None] * (rot @ m @ np.swapaxes(rot, -1, -2))


def lift_hessian_blocks(lift_confidence, scale: float) -> np.ndarray:
    """Lift-term Hessian (F, 45, 45) per frame from the lift confidences (F, 15) and a_l."""
    lc = 2.0 * scale * np.asarray(lift_confidence, dtype=float)
    lc = np.where(np.arange(NUM_JOINTS) == PELVIS, 0.0, lc)  # the pelvis residual is constant
    n = lc.shape[0]
    h = np.zeros((n, NUM_JOINTS, 3, NUM_JOINTS, 3))
    eye = np.eye(3)
    joints = np.arange(NUM_JOINTS)
    h[:, joints, :, joints, :] += np.swapaxes(lc[..., None, None] * eye, 0, 1)
    h[:, :, :, PELVIS, :] -= lc[..., None, None] * eye
    h[:, PELVIS, :, :, :] -= np.swapaxes(lc[..., None, None] * eye, 1, 2)
    h[:, PELVIS, :, PELVIS, :] += np.sum(lc, axis=-1)[:, None, None] * eye
    return h.reshape(n, FRAME_VARS, FRAME_VARS)


def bone_hessian_blocks(poses_m, bone_lengths_m, scale: float) -> np.ndarray:
    """Bone-term Hessian (F, 45, 45) per frame at poses (F, 15, 3) for calibrated lengths (14,) and a_b."""
    poses = np.asarray(poses_m, dtype=float)
    v = poses[:, BONES[:, 0], :] - poses[:, BONES[:, 1], :]  # (F, 14, 3)
    return bone_hessian_blocks_from_vectors(v, np.sqrt(np.sum(v * v, axis=-1) + BONE_EPS_M2), bone_lengths_m, scale)


def bone_hessian_blocks_from_vectors(bone_vectors_m, lengths_m, bone_lengths_m, scale: float) -> np.ndarray:
    """:func:`bone_hessian_blocks` (F, 45, 45) from the bone vectors (F, 14, 3) and their eps-lengths (F, 14).

    ``H_v = 2 a_b (L / d^3 v v^T + (1 - L / d) I)`` per bone, so the frame block is
    ``W^T diag(2 a_b L / d^3) W + (E^T diag(2 a_b (1 - L / d)) E) kron I_3`` with E the incidence
    (14, 15) and W (14, 45) its rows times the bone vectors: two small matrix products.
    """
    outer, scalar = _bone_parts(np.asarray(bone_vectors_m, dtype=float), np.asarray(lengths_m, dtype=float), bone_lengths_m, scale)
    return _add_kron_eye3(outer, scalar)


def _bone_parts(v: np.ndarray, d: np.ndarray, bone_lengths_m, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The bone Hessian's v v^T part (F, 45, 45) and its scalar-per-joint-pair part (F, 15, 15) (see above)."""
    ratio = np.asarray(bone_lengths_m, dtype=float) / d  # L / d, (F, 14)
    n = v.shape[0]
    w = (_INCIDENCE[None, :, :, None] * v[:, :, None, :]).reshape(n, NUM_BONES, FRAME_VARS)
    outer = np.swapaxes(w * (2.0 * scale * ratio / (d * d))[..., None], -1, -2) @ w
    scalar = (_INCIDENCE.T * (2.0 * scale * (1.0 - ratio))[:, None, :]) @ _INCIDENCE
    return outer, scalar


def bone_compression_blocks(poses_m, bone_lengths_m, scale: float) -> np.ndarray:
    """(F, 45, 45): the bone term's negative curvature at poses (F, 15, 3), ``2 a_b (1 - L / d) I_3`` across each
    bone shorter than its calibrated length (d < L), zero for the others. Subtracted from a Hessian it leaves
    the bone term positive semi-definite (each bone's ``2 a_b L / d^3 v v^T`` part and a stretched bone's
    ``(1 - L / d) I`` stay): the planner's first remedy for a Hessian that is not positive definite."""
    poses = np.asarray(poses_m, dtype=float)
    v = _INCIDENCE @ poses
    d = np.sqrt(np.einsum("fbi,fbi->fb", v, v) + BONE_EPS_M2)
    negative = np.minimum(2.0 * scale * (1.0 - np.asarray(bone_lengths_m, dtype=float) / d), 0.0)  # (F, 14)
    scalar = (_INCIDENCE.T * negative[:, None, :]) @ _INCIDENCE  # (F, 15, 15)
    return _add_kron_eye3(np.zeros((poses.shape[0], FRAME_VARS, FRAME_VARS)), scalar)


def _add_kron_eye3(blocks: np.ndarray, scalar: np.ndarray) -> np.ndarray:
    """``blocks`` (F, 45, 45) += ``scalar`` (F, 15, 15) with each entry times I_3, in place (three strided adds: no (F, 45, 45) temporary)."""
    if not blocks.flags.c_contiguous:
        raise ValueError("_add_kron_eye3: blocks must be C-contiguous (a reshape must be a view to add in place)")
    view = blocks.reshape(blocks.shape[0], NUM_JOINTS, 3, NUM_JOINTS, 3)
    for axis in range(3):
        view[:, :, axis, :, axis] += scalar
    return blocks


def frame_hessian_blocks(poses_m, data: WindowData, weights: EnergyWeights, projection_frames=None) -> np.ndarray:
    """Diagonal blocks (F, 45, 45) of the exact Hessian at poses (F, 15, 3), the extra views' terms included.

    ``projection_frames`` (F,) bool selects the frames whose projection term is included
    (default all; an extra view's projection counts where its slot's does); the planner leaves
    the future frames out and adds them per candidate.
    """
    poses = np.asarray(poses_m, dtype=float)
    n = data.num_frames
    dt = data.frame_interval_s
    s: TermScales = term_scales(weights, n, data.num_anchor_frames, dt)
    frames = np.arange(n) if projection_frames is None else np.flatnonzero(np.asarray(projection_frames, dtype=bool))
    proj = projection_hessian_blocks(
        poses[frames], data.camera[frames], data.intrinsics, data.keypoints_px[frames], data.confidence[frames], s.projection
    )
    coupling = smoothness_coupling(weights, n, data.num_anchor_frames, dt, _times_key(data))
    views = data.extra_views
    lift_confidence = data.lift_confidence if views is None else data.lift_confidence + view_lift_confidence(views, n)
    h = frame_blocks_from_parts(poses, data.bone_lengths_m, lift_confidence, np.diag(coupling), s, proj, frames)
    if views is not None:
        projected = np.isin(views.slot, frames)
        if projected.any():
            views = views.select(projected)
            add_view_blocks(h, view_projection_hessian_blocks(poses, views, s.projection), views.slot)
    if s.ground > 0:
        add_ground_hessian(h, poses, data.contact_d_m, data.contact_weight, s.ground, weights.ground_huber_m)
    return h


def add_ground_hessian(blocks: np.ndarray, poses_m: np.ndarray, contact_d_m: np.ndarray, contact_weight: np.ndarray,
                       scale: float, huber_m: float) -> np.ndarray:
    """``blocks`` (F, 45, 45) += the ground-contact term's exact Hessian, in place: ``2 a_g g_f`` on the lower
    ankle's down coordinate where its residual is inside the Huber threshold (the linear part has no curvature)."""
    n = blocks.shape[0]
    d = poses_m[:, ANKLES, 2]
    lower = np.argmax(d, axis=1)
    inside = np.abs(d[np.arange(n), lower] - contact_d_m) <= huber_m
    var = 3 * ANKLES[lower] + 2
    blocks[np.arange(n), var, var] += np.where(inside, 2.0 * scale * contact_weight, 0.0)
    return blocks


def frame_blocks_from_parts(
    poses_m, bone_lengths_m, lift_confidence, coupling_diagonal, scales: TermScales, projection_blocks=None, projection_frames=None
) -> np.ndarray:
    """Diagonal blocks (F, 45, 45) from their parts: bone (poses (F, 15, 3), lengths (14,)), lift (confidences (F, 15)),
    smoothness (``K[f, f]`` (F,)) and the projection blocks (P, 15, 3, 3) of the frames ``projection_frames`` (P,).

    The lift, smoothness and part of the bone terms are scalar per joint pair (times I_3) and are
    summed as (F, 15, 15) matrices before one Kronecker expansion.
    """
    poses = np.asarray(poses_m, dtype=float)
    n = poses.shape[0]
    v = _INCIDENCE @ poses  # (F, 14, 3) bone vectors
    h, scalar = _bone_parts(v, np.sqrt(np.einsum("fbi,fbi->fb", v, v) + BONE_EPS_M2), bone_lengths_m, scales.bone)
    scalar += ((2.0 * scales.lift * np.asarray(lift_confidence, dtype=float)) @ _LIFT_PATTERN).reshape(n, NUM_JOINTS, NUM_JOINTS)
    scalar.reshape(n, -1)[:, _JOINT_DIAGONAL] += np.asarray(coupling_diagonal, dtype=float)[:, None]
    _add_kron_eye3(h, scalar)
    if projection_blocks is not None:
        frames = np.asarray(projection_frames)
        h.reshape(n, -1)[frames[:, None], JOINT_BLOCK_INDEX] += np.asarray(projection_blocks).reshape(frames.size, -1)
    return h


def _times_key(data: WindowData) -> tuple[float, ...] | None:
    """The anchor and window times as a cache key when the steps are uneven (:func:`~service.fusion.energy.operator_times`)."""
    times = operator_times(data)
    return None if times is None else tuple(times.tolist())


@functools.lru_cache(maxsize=32)
def smoothness_coupling(
    weights: EnergyWeights, num_frames: int, num_anchor_frames: int = 0, frame_interval_s: float = REFERENCE_FRAME_INTERVAL_S,
    times_s: tuple[float, ...] | None = None,
) -> np.ndarray:
    """The frame coupling K = 2 a_s D_x^T D_x (F, F): the smoothness Hessian is ``K kron I_45``.

    D runs over the A fixed anchor frames followed by the F window frames; D_x is its window part;
    a_s carries the rate scaling of :func:`service.fusion.energy.term_scales`; ``times_s`` (A + F,):
    the frames' times when their steps are uneven (divided differences), None for even steps.
    Read-only and cached (it depends on the sizes, the frame interval, the times and the weights alone).
    """
    d = difference_matrix(num_anchor_frames + num_frames, weights.smoothness_order, times_s)[:, num_anchor_frames:]
    coupling = 2.0 * term_scales(weights, num_frames, num_anchor_frames, frame_interval_s).smoothness * (d.T @ d)
    coupling.setflags(write=False)
    return coupling


def assemble_dense(blocks: np.ndarray, coupling: np.ndarray) -> np.ndarray:
    """Dense (F*45, F*45) matrix from diagonal blocks (F, 45, 45) and the frame coupling (F, F) off the diagonal.

    The blocks must already contain the diagonal coupling (as :func:`frame_hessian_blocks` does)."""
    n = blocks.shape[0]
    h = np.zeros((n, FRAME_VARS, n, FRAME_VARS))
    idx = np.arange(FRAME_VARS)
    h[:, idx, :, idx] = np.asarray(coupling, dtype=float)  # coupling[f, g] * I_45 for every frame pair
    frames = np.arange(n)
    h[frames, :, frames, :] = blocks  # the diagonal blocks already hold coupling[f, f] * I
    return h.reshape(n * FRAME_VARS, n * FRAME_VARS)


def energy_hessian(poses_m, data: WindowData, weights: EnergyWeights) -> np.ndarray:
    """The exact Hessian d2E/dX2 (F*45, F*45) of :func:`service.fusion.energy.energy` at poses (F, 15, 3)."""
    coupling = smoothness_coupling(weights, data.num_frames, data.num_anchor_frames, data.frame_interval_s, _times_key(data))
    return assemble_dense(frame_hessian_blocks(poses_m, data, weights), coupling)
