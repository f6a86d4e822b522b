"""The 15-joint human skeleton of the paper: joint order, bones, left/right pairs.

Every pose array in the project is ``(..., 15, 3)`` in this joint order, in metres.
"""

from __future__ import annotations

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "head",
    "neck",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "right_hip",
    "right_knee",
    "right_ankle",
    "left_hip",
    "left_knee",
    "left_ankle",
    "pelvis",
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}

HEAD, NECK = 0, 1
R_SHOULDER, R_ELBOW, R_WRIST = 2, 3, 4
L_SHOULDER, L_ELBOW, L_WRIST = 5, 6, 7
R_HIP, R_KNEE, R_ANKLE = 8, 9, 10
L_HIP, L_KNEE, L_ANKLE = 11, 12, 13
PELVIS = 14

BONE_NAMES: tuple[str, ...] = (
    "head-neck",
    "pelvis-neck",
    "neck-right_shoulder",
    "right_shoulder-right_elbow",
    "right_elbow-right_wrist",
    "neck-left_shoulder",
    "left_shoulder-left_elbow",
    "left_elbow-left_wrist",
    "pelvis-right_hip",
    "right_hip-right_knee",
    "right_knee-right_ankle",
    "pelvis-left_hip",
    "left_hip-left_knee",
    "left_knee-left_ankle",
)
BONES: np.ndarray = np.array(
    [[JOINT_INDEX[a], JOINT_INDEX[b]] for a, b in (n.split("-") for n in BONE_NAMES)], dtype=np.intp
)
"""(14, 2) joint indices (parent side first) of each bone."""
NUM_BONES = len(BONE_NAMES)

BONE_INCIDENCE: np.ndarray = np.zeros((NUM_BONES, len(JOINT_NAMES)))
"""(14, 15) bone-joint incidence: +1 at a bone's first joint, -1 at its second, so ``v_b = BONE_INCIDENCE[b] @ X``."""
BONE_INCIDENCE[np.arange(NUM_BONES), BONES[:, 0]] = 1.0
BONE_INCIDENCE[np.arange(NUM_BONES), BONES[:, 1]] = -1.0
BONE_INCIDENCE.setflags(write=False)

SYMMETRIC_BONE_PAIRS: np.ndarray = np.array(
    [[BONE_NAMES.index(left), BONE_NAMES.index(right)] for left, right in (
        ("neck-left_shoulder", "neck-right_shoulder"),
        ("left_shoulder-left_elbow", "right_shoulder-right_elbow"),
        ("left_elbow-left_wrist", "right_elbow-right_wrist"),
        ("pelvis-left_hip", "pelvis-right_hip"),
        ("left_hip-left_knee", "right_hip-right_knee"),
        ("left_knee-left_ankle", "right_knee-right_ankle"),
    )],
    dtype=np.intp,
)
"""(6, 2) bone indices (left, right) whose lengths the symmetry term ties together."""

AVERAGE_BONE_LENGTHS_M: np.ndarray = np.array(
    [0.25, 0.50, 0.18, 0.29, 0.26, 0.18, 0.29, 0.26, 0.10, 0.43, 0.42, 0.10, 0.43, 0.42]
)
"""(14,) bone lengths of an average adult (about 1.75 m tall), for initialisation only."""


def bone_lengths(poses_m: np.ndarray) -> np.ndarray:
    """Bone lengths (..., 14) in metres of poses (..., 15, 3)."""
    poses_m = np.asarray(poses_m, dtype=float)
    return np.linalg.norm(poses_m[..., BONES[:, 0], :] - poses_m[..., BONES[:, 1], :], axis=-1)


def relative_to_pelvis(poses_m: np.ndarray) -> np.ndarray:
    """Poses (..., 15, 3) with the pelvis subtracted (the lift convention)."""
    poses_m = np.asarray(poses_m, dtype=float)
    return poses_m - poses_m[..., PELVIS : PELVIS + 1, :]
