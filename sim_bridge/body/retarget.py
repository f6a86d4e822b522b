"""Pose the body mesh from the 15 joints of any motion source, and read the 15 joints back from the posed body.

Every source (CMU ASF/AMC, BVH, procedural) ends as the 15 joints per frame
(:class:`~sim_bridge.motion.MotionClip`), so retargeting works from them alone: each limb bone
of the rig turns to its segment's direction (the least rotation from where its parent carries
it, so the twist follows the parent) and stretches along it to the clip's length; the pelvis
and the chest take the frames of the hips and the shoulders. The six limb joint pairs and the
hips and shoulders are anatomical points on both sides (anny's COCO regressor on the body);
the clip's neck, head and pelvis are conventions of each source (CMU's neck is the top of the
thorax, its head the top of the head bone), so :func:`fit_body` places them on the body where
the clip has them relative to its shoulders and hips. The joints read back from the posed
body (the regressor on the skinned vertices; neck, head and pelvis carried by their bones)
then lie within about a centimetre of the clip's, so ground truth and pixels agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.skeleton import (
    HEAD, L_ANKLE, L_ELBOW, L_HIP, L_KNEE, L_SHOULDER, L_WRIST, NECK, NUM_JOINTS, PELVIS,
    R_ANKLE, R_ELBOW, R_HIP, R_KNEE, R_SHOULDER, R_WRIST,
)

from .asset import BodyAsset
from .skinning import skin

ANATOMICAL = {  # joint -> anny COCO keypoint
    R_SHOULDER: "right_shoulder", R_ELBOW: "right_elbow", R_WRIST: "right_wrist",
    L_SHOULDER: "left_shoulder", L_ELBOW: "left_elbow", L_WRIST: "left_wrist",
    R_HIP: "right_hip", R_KNEE: "right_knee", R_ANKLE: "right_ankle",
    L_HIP: "left_hip", L_KNEE: "left_knee", L_ANKLE: "left_ankle",
}

UP_NED = np.array([0.0, 0.0, -1.0])
_UP_BODY = np.array([0.0, 0.0, 1.0])

# Which transform moves each bone of the cmu_mb rig (MotionBuilder names).
_PELVIS_BONES = ("Hips", "LHipJoint", "RHipJoint")
_SPINE_BONES = ("Spine", "Spine1")
_SIDES = {"Left": (L_SHOULDER, L_ELBOW, L_WRIST, L_HIP, L_KNEE, L_ANKLE, "L"),
          "Right": (R_SHOULDER, R_ELBOW, R_WRIST, R_HIP, R_KNEE, R_ANKLE, "R")}


class RetargetError(ValueError):
    """The clip's joints cannot pose the body (a degenerate frame); the message names the clip."""


@dataclass(frozen=True)
class PosedBody:
    """The body at one instant: vertices (V, 3) (or the subset asked for) and its 15 joints (15, 3), NED metres;
    bone transforms (B, 3, 4)."""

    vertices_m: np.ndarray
    joints_m: np.ndarray
    transforms: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class FittedBody:
    """One body shape fitted to one clip's joint conventions; :meth:`pose` poses it from 15 joints.

    rest_vertices_m: (V, 3) the shape's rest vertices (asset frame); rest_joints_m: (15, 3) the
    clip's joints placed on the rest body (asset frame).
    """

    asset: BodyAsset = field(repr=False)
    shape: str
    rest_vertices_m: np.ndarray = field(repr=False)
    rest_joints_m: np.ndarray = field(repr=False)
    _regressor: np.ndarray = field(repr=False)
    _regressor_vertices: np.ndarray = field(repr=False)

    def transforms(self, joints_m: np.ndarray) -> np.ndarray:
        """Bone transforms (B, 3, 4), asset rest frame to NED, that put the body on the joints (15, 3) NED."""
        j = np.asarray(joints_m, dtype=float)
        if j.shape != (NUM_JOINTS, 3) or not np.all(np.isfinite(j)):
            raise RetargetError(f"retarget: joints_m must be finite with shape (15, 3), got {j.shape}")
        r = self.rest_joints_m
        a = self.asset
        out = np.empty((a.num_bones, 3, 4))
        p0, p = _pelvis_frame(r), _pelvis_frame(j)
        c0, c = _chest_frame(r), _chest_frame(j)
        if p is None or c is None:
            raise RetargetError("retarget: the hips or the shoulders coincide, or lie along the spine")
        rot_pelvis, rot_chest = p @ p0.T, c @ c0.T
        width = np.linalg.norm(j[L_HIP] - j[R_HIP]) / np.linalg.norm(r[L_HIP] - r[R_HIP])
        pelvis = _affine(rot_pelvis @ _stretch(p0[:, 0], width), r[PELVIS], j[PELVIS])
        for label in _PELVIS_BONES:
            out[a.bone(label)] = pelvis
        mid_hips0, mid_hips = 0.5 * (r[L_HIP] + r[R_HIP]), 0.5 * (j[L_HIP] + j[R_HIP])
        spine_len = np.linalg.norm(0.5 * (j[L_SHOULDER] + j[R_SHOULDER]) - mid_hips)
        spine_len0 = np.linalg.norm(0.5 * (r[L_SHOULDER] + r[R_SHOULDER]) - mid_hips0)
        spine_stretch = _stretch(c0[:, 2], spine_len / spine_len0)
        out[a.bone("LowerBack")] = _affine(_mean_rotation(rot_pelvis, rot_chest) @ spine_stretch, mid_hips0, mid_hips)
        for label in _SPINE_BONES:
            out[a.bone(label)] = _affine(rot_chest @ spine_stretch, mid_hips0, mid_hips)
        neck, rot_neck = _segment(r[NECK], r[HEAD], j[NECK], j[HEAD], rot_chest)
        out[a.bone("Neck")] = out[a.bone("Neck1")] = neck
        out[a.bone("Head")] = _affine(rot_neck, r[HEAD], j[HEAD])
        for side, (sh, el, wr, hip, kn, an, short) in _SIDES.items():
            out[a.bone(side + "Shoulder")], rot_clav = _segment(r[NECK], r[sh], j[NECK], j[sh], rot_chest)
            out[a.bone(side + "Arm")], rot_arm = _segment(r[sh], r[el], j[sh], j[el], rot_clav)
            out[a.bone(side + "ForeArm")], rot_fore = _segment(r[el], r[wr], j[el], j[wr], rot_arm)
            hand = _affine(rot_fore, r[wr], j[wr])
            for label in (side + "Hand", short + "Thumb", side + "FingerBase", side + "HandFinger1"):
                out[a.bone(label)] = hand
            out[a.bone(side + "UpLeg")], rot_thigh = _segment(r[hip], r[kn], j[hip], j[kn], rot_pelvis)
            out[a.bone(side + "Leg")], rot_shin = _segment(r[kn], r[an], j[kn], j[an], rot_thigh)
            foot = _affine(_level_foot(rot_shin), r[an], j[an])
            out[a.bone(side + "Foot")] = out[a.bone(side + "ToeBase")] = foot
        return out

    def pose(self, joints_m: np.ndarray, vertex_index: np.ndarray | None = None) -> PosedBody:
        """The body posed on the joints (15, 3) NED, with its own 15 joints read back from it.

        ``vertex_index`` (V',): skin only these vertices (a render mesh's); the joints are read all the same.
        """
        transforms = self.transforms(joints_m)
        weights = self.asset.skin_weights
        if vertex_index is None:
            vertices = skin(self.rest_vertices_m, weights, transforms)
        else:
            vertices = skin(self.rest_vertices_m[vertex_index], weights[vertex_index], transforms)
        joints = np.empty((NUM_JOINTS, 3))
        used = self._regressor_vertices
        joints[list(ANATOMICAL)] = self._regressor @ skin(self.rest_vertices_m[used], weights[used], transforms)
        for joint, bone in ((PELVIS, "Hips"), (NECK, "Neck"), (HEAD, "Head")):
            t = transforms[self.asset.bone(bone)]
            joints[joint] = t[:, :3] @ self.rest_joints_m[joint] + t[:, 3]
        return PosedBody(vertices, joints, transforms)


def fit_body(asset: BodyAsset, shape: str, clip_joints_m: np.ndarray, name: str = "clip") -> FittedBody:
    """The body shape ``shape`` with the clip's neck, head and pelvis conventions, from its joints (T, 15, 3) NED.

    The clip's pelvis is placed relative to its hips (in the hips' frame), its neck relative to
    its shoulders and its head relative to its neck (in the chest's frame), averaged over the
    frames; the body gets the same offsets from its own hips and shoulders.
    """
    clip = np.asarray(clip_joints_m, dtype=float)
    if clip.ndim != 3 or clip.shape[1:] != (NUM_JOINTS, 3) or clip.shape[0] < 1 or not np.all(np.isfinite(clip)):
        raise RetargetError(f"retarget {name}: clip_joints_m must be finite with shape (T, 15, 3), got {clip.shape}")
    rest = asset.rest_vertices[asset.shape_index(shape)]
    rows = [asset.keypoint(k) for k in ANATOMICAL.values()]
    regressor = np.ascontiguousarray(asset.regressor[rows])
    r = np.zeros((NUM_JOINTS, 3))
    r[list(ANATOMICAL)] = regressor @ rest
    pelvis_off, neck_off, head_off = np.zeros(3), np.zeros(3), np.zeros(3)
    for t, joints in enumerate(clip):
        p, c = _pelvis_frame(joints), _chest_frame(joints)
        if p is None or c is None:
            raise RetargetError(f"retarget {name}: frame {t}: the hips or the shoulders coincide, or lie along the spine")
        pelvis_off += p.T @ (joints[PELVIS] - 0.5 * (joints[L_HIP] + joints[R_HIP]))
        neck_off += c.T @ (joints[NECK] - 0.5 * (joints[L_SHOULDER] + joints[R_SHOULDER]))
        head_off += c.T @ (joints[HEAD] - joints[NECK])
    n = len(clip)
    p0, c0 = _pelvis_frame(r), _chest_frame(r)
    r[PELVIS] = 0.5 * (r[L_HIP] + r[R_HIP]) + p0 @ (pelvis_off / n)
    r[NECK] = 0.5 * (r[L_SHOULDER] + r[R_SHOULDER]) + c0 @ (neck_off / n)
    r[HEAD] = r[NECK] + c0 @ (head_off / n)
    used = np.flatnonzero(np.any(regressor != 0.0, axis=0))
    regressor = np.ascontiguousarray(regressor[:, used])
    for value in (r, regressor, used):
        value.setflags(write=False)
    return FittedBody(asset, shape, rest, r, regressor, used)


def _pelvis_frame(j: np.ndarray) -> np.ndarray | None:
    """(3, 3) columns: the hips' left axis, then back (or front, per the frame's handedness), then up along the spine."""
    spine = 0.5 * (j[L_SHOULDER] + j[R_SHOULDER]) - 0.5 * (j[L_HIP] + j[R_HIP])
    return _frame(j[L_HIP] - j[R_HIP], spine, first_is_x=True)


def _chest_frame(j: np.ndarray) -> np.ndarray | None:
    """(3, 3) columns: the shoulders' left axis (made normal to the spine), then the third axis, then up along the spine."""
    spine = 0.5 * (j[L_SHOULDER] + j[R_SHOULDER]) - 0.5 * (j[L_HIP] + j[R_HIP])
    return _frame(j[L_SHOULDER] - j[R_SHOULDER], spine, first_is_x=False)


def _frame(left: np.ndarray, up: np.ndarray, first_is_x: bool) -> np.ndarray | None:
    nl, nu = np.linalg.norm(left), np.linalg.norm(up)
    if nl < 1e-6 or nu < 1e-6:
        return None
    left, up = left / nl, up / nu
    if first_is_x:
        up = up - (up @ left) * left
        n = np.linalg.norm(up)
        if n < 1e-3:
            return None
        up = up / n
    else:
        left = left - (left @ up) * up
        n = np.linalg.norm(left)
        if n < 1e-3:
            return None
        left = left / n
    return np.stack([left, np.cross(up, left), up], axis=1)


def _least_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-9:  # opposite: half a turn about any axis normal to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + (k @ k) / (1.0 + c)


def _stretch(axis: np.ndarray, factor: float) -> np.ndarray:
    """(3, 3) scaling by ``factor`` along unit ``axis``, identity across it."""
    return np.eye(3) + (factor - 1.0) * np.outer(axis, axis)


def _affine(linear: np.ndarray, rest_point: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(3, 4) the transform x -> point + linear (x - rest_point)."""
    return np.concatenate([linear, (point - linear @ rest_point)[:, None]], axis=1)


def _segment(a0, b0, a, b, rot_parent) -> tuple[np.ndarray, np.ndarray]:
    """The transform (3, 4) taking the rest segment a0->b0 onto a->b (turned the least from where the parent's
    rotation carries it, stretched along it), and its rotation (3, 3) for the children."""
    d0, d = b0 - a0, b - a
    n0, n = np.linalg.norm(d0), np.linalg.norm(d)
    if n < 1e-6:
        raise RetargetError("retarget: two joints of a limb coincide")
    u0 = d0 / n0
    rot = _least_rotation(rot_parent @ u0, d / n) @ rot_parent
    return _affine(rot @ _stretch(u0, n / n0), a0, a), rot


def _level_foot(rot_shin: np.ndarray) -> np.ndarray:
    """The foot's rotation: the shin's, tilted back so that the sole stays level (unless the shin is far from upright)."""
    up = rot_shin @ _UP_BODY
    if up @ UP_NED < 0.2:
        return rot_shin
    return _least_rotation(up, UP_NED) @ rot_shin


def _mean_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the rotation halfway between two rotations less than half a turn apart (polar factor of their sum)."""
    u, _, vt = np.linalg.svd(a + b)
    m = u @ vt
    if np.linalg.det(m) < 0:
        u[:, -1] = -u[:, -1]
        m = u @ vt
    return m
