"""Forward kinematics of a kinematic tree, onto the 15-joint skeleton, and placement in the NED world.

Every source (ASF/AMC, BVH, procedural) becomes an :class:`ArticulatedMotion`: a tree of
nodes with fixed offsets and per-frame local rotations. Resampling happens there, in angle
space (root position linear, rotations slerp), so bone lengths never change; FK runs once at
the output times, vectorised over frames (the Python loop is over the tree's nodes only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.skeleton import (
    HEAD, L_ANKLE, L_ELBOW, L_HIP, L_KNEE, L_SHOULDER, L_WRIST, NECK, NUM_JOINTS, PELVIS,
    R_ANKLE, R_ELBOW, R_HIP, R_KNEE, R_SHOULDER, R_WRIST,
)

from .errors import MotionError
from .rotations import matrix_to_quaternion, quaternion_to_matrix, slerp

# The 15-joint skeleton as a tree rooted at the pelvis: (child, parent), parents before children.
SKELETON_TREE: tuple[tuple[int, int], ...] = (
    (NECK, PELVIS), (HEAD, NECK),
    (R_SHOULDER, NECK), (R_ELBOW, R_SHOULDER), (R_WRIST, R_ELBOW),
    (L_SHOULDER, NECK), (L_ELBOW, L_SHOULDER), (L_WRIST, L_ELBOW),
    (R_HIP, PELVIS), (R_KNEE, R_HIP), (R_ANKLE, R_KNEE),
    (L_HIP, PELVIS), (L_KNEE, L_HIP), (L_ANKLE, L_KNEE),
)

Y_UP_TO_NED: np.ndarray = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""(3, 3) proper rotation from a Y-up source frame (x, y, z) to NED: north = +z, east = -x, down = -y.

Both CMU formats have the subject's left at +x and its front at +z at rest, so the rest pose faces north.
"""


@dataclass(frozen=True)
class KinematicTree:
    """A tree of N nodes with fixed offsets, in a source frame scaled to metres.

    names: (N,) node names. parents: (N,) parent index (-1 for the one root, index 0), parents first.
    offsets_m: (N, 3) offset of each node from its parent, metres.
    offset_in_own_frame: True (ASF: a bone's tip = parent tip + R_bone @ offset) or
        False (BVH: a joint = parent joint + R_parent @ offset).
    joint_nodes: for each of the 15 joints, the node indices whose mean is that joint.
    to_ned: (3, 3) rotation from the source frame to NED.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets_m: np.ndarray
    offset_in_own_frame: bool
    joint_nodes: tuple[tuple[int, ...], ...]
    to_ned: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.names)
        if self.parents.shape != (n,) or self.offsets_m.shape != (n, 3):
            raise MotionError("kinematic tree: parents (N,) and offsets_m (N, 3) must match names")
        if self.parents[0] != -1 or np.any(self.parents[1:] < 0) or np.any(self.parents[1:] >= np.arange(1, n)):
            raise MotionError("kinematic tree: node 0 must be the root and every parent must come before its children")
        if len(self.joint_nodes) != NUM_JOINTS:
            raise MotionError(f"kinematic tree: joint_nodes must list {NUM_JOINTS} joints")

    @property
    def num_nodes(self) -> int:
        return len(self.names)

    def node_positions(self, root_position_m: np.ndarray, local_rotations: np.ndarray) -> np.ndarray:
        """Node positions (T, N, 3) in the source frame from root positions (T, 3) and local rotations (T, N, 3, 3)."""
        t = root_position_m.shape[0]
        glob = np.empty((t, self.num_nodes, 3, 3))
        pos = np.empty((t, self.num_nodes, 3))
        glob[:, 0] = local_rotations[:, 0]
        pos[:, 0] = root_position_m
        for i in range(1, self.num_nodes):
            p = self.parents[i]
            glob[:, i] = glob[:, p] @ local_rotations[:, i]
            frame = glob[:, i] if self.offset_in_own_frame else glob[:, p]
            pos[:, i] = pos[:, p] + frame @ self.offsets_m[i]
        return pos

    def raw_joints(self, node_positions_m: np.ndarray) -> np.ndarray:
        """(T, 15, 3) joints in NED (before rigidification) from node positions (T, N, 3) in the source frame."""
        joints = np.stack([node_positions_m[:, list(nodes)].mean(axis=1) for nodes in self.joint_nodes], axis=1)
        return joints @ self.to_ned.T

    def rest_bone_lengths_m(self) -> np.ndarray:
        """(15,) length of the bone ending at each joint (0 for the pelvis) in the rest pose (all rotations identity)."""
        rest = self.node_positions(np.zeros((1, 3)), np.broadcast_to(np.eye(3), (1, self.num_nodes, 3, 3)))
        return tree_lengths(self.raw_joints(rest)[0])


def tree_lengths(joints_m: np.ndarray) -> np.ndarray:
    """(15,) length of the bone from each joint's parent in :data:`SKELETON_TREE` (0 for the pelvis) of a pose (15, 3)."""
    lengths = np.zeros(NUM_JOINTS)
    for child, parent in SKELETON_TREE:
        lengths[child] = np.linalg.norm(joints_m[child] - joints_m[parent])
    return lengths


def rigidify(raw_joints_m: np.ndarray, lengths_m: np.ndarray, what: str) -> np.ndarray:
    """Joints (T, 15, 3) with each bone of :data:`SKELETON_TREE` set to ``lengths_m`` (15,), keeping its direction.

    A bone that spans several source segments (pelvis-neck over the spine, head-neck over the
    neck) bends with the mocap, so its raw length varies a little; here it keeps the raw
    direction and the rest length, and its children move with it. One-segment bones are unchanged.
    """
    out = np.empty_like(raw_joints_m)
    out[:, PELVIS] = raw_joints_m[:, PELVIS]
    for child, parent in SKELETON_TREE:
        v = raw_joints_m[:, child] - raw_joints_m[:, parent]
        norm = np.linalg.norm(v, axis=-1, keepdims=True)
        if np.any(norm < 1e-9) or lengths_m[child] < 1e-9:
            raise MotionError(f"{what}: the mapped joints {parent} and {child} coincide; the skeleton cannot be mapped")
        out[:, child] = out[:, parent] + lengths_m[child] * v / norm
    return out


@dataclass(frozen=True)
class ArticulatedMotion:
    """A motion in angle space: root positions (T, 3) metres and local rotations (T, N, 3, 3) at times (T,) seconds (from 0)."""

    name: str
    tree: KinematicTree
    times_s: np.ndarray
    root_position_m: np.ndarray
    local_rotations: np.ndarray

    def resampled(self, times_s: np.ndarray) -> "ArticulatedMotion":
        """The motion at new times (K,) within [times_s[0], times_s[-1]]: root linear, rotations slerp."""
        src = self.times_s
        if src.size == 1:
            idx = np.zeros(times_s.size, dtype=int)
            return ArticulatedMotion(self.name, self.tree, times_s, self.root_position_m[idx], self.local_rotations[idx])
        i = np.clip(np.searchsorted(src, times_s, side="right") - 1, 0, src.size - 2)
        w = np.clip((times_s - src[i]) / (src[i + 1] - src[i]), 0.0, 1.0)
        root = self.root_position_m[i] * (1.0 - w[:, None]) + self.root_position_m[i + 1] * w[:, None]
        q = matrix_to_quaternion(self.local_rotations)
        rot = quaternion_to_matrix(slerp(q[i], q[i + 1], w[:, None]))
        exact = w == 0.0
        rot[exact] = self.local_rotations[i[exact]]
        return ArticulatedMotion(self.name, self.tree, times_s, root, rot)

    def joints_ned(self) -> np.ndarray:
        """Rigid 15-joint poses (T, 15, 3) in NED, unplaced (see :func:`rigidify`)."""
        nodes = self.tree.node_positions(self.root_position_m, self.local_rotations)
        return rigidify(self.tree.raw_joints(nodes), self.tree.rest_bone_lengths_m(), self.name)

    def ground_d_m(self) -> float:
        """The ground's d in NED (unplaced): the lowest node (toe tip, foot end) over all frames.

        Take it from the motion at its own rate, so that the ground does not move with the output rate.
        """
        nodes = self.tree.node_positions(self.root_position_m, self.local_rotations)
        return float(np.max((nodes @ self.tree.to_ned.T)[..., 2]))


def facing_yaw_rad(pose_m: np.ndarray) -> float:
    """Yaw (NED, 0 = north) the subject faces in pose (15, 3): perpendicular to its left-to-right hips and shoulders."""
    right = (pose_m[R_HIP] - pose_m[L_HIP]) + (pose_m[R_SHOULDER] - pose_m[L_SHOULDER])
    if np.hypot(right[0], right[1]) < 1e-6:
        raise MotionError("placement: cannot tell which way the subject faces (hips and shoulders are vertical)")
    return float(np.arctan2(right[1], right[0]) - np.pi / 2.0)


def yaw_matrix(yaw_rad: float) -> np.ndarray:
    """(3, 3) rotation about NED down by ``yaw_rad`` (positive clockwise seen from above)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def place(
    joints_m: np.ndarray,
    *,
    ground_d_m: float,
    position_m: tuple[float, float],
    heading_rad: float,
    facing_yaw_rad_at_start: float | None = None,
) -> np.ndarray:
    """Joints (T, 15, 3) turned and moved so frame 0's pelvis is at ``position_m`` (north, east), facing ``heading_rad``, ground at d = 0.

    ``ground_d_m`` is the ground's d in the input; the facing at frame 0 is estimated from the
    hips and shoulders unless given.
    """
    facing = facing_yaw_rad(joints_m[0]) if facing_yaw_rad_at_start is None else facing_yaw_rad_at_start
    rot = yaw_matrix(heading_rad - facing)
    pivot = np.array([joints_m[0, PELVIS, 0], joints_m[0, PELVIS, 1], ground_d_m])
    out = (joints_m - pivot) @ rot.T
    out[..., 0] += position_m[0]
    out[..., 1] += position_m[1]
    return out
