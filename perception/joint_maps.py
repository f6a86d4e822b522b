"""One table per backend from its own joint set to the project's 15 joints.

Each of the 15 joints (``core.skeleton.JOINT_NAMES``) is the mean of one or two of the
backend's joints: the pelvis is the midpoint of the hips and the neck the midpoint of the
shoulders where the backend has no such joint, and the head is the midpoint of the ears (the
centre of the skull, which both the frontal and the profile views see; the nose is off-centre).
A mapped joint's confidence is the lowest of its sources', so a midpoint is only as sure as its
least visible end. Left and right are the subject's own, as in every backend listed here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.skeleton import JOINT_NAMES


@dataclass(frozen=True)
class JointMap:
    """A backend's joint names and, for each of the 15 joints, the one or two names it averages."""

    name: str
    source_names: tuple[str, ...]
    table: dict[str, tuple[str, ...]]
    index: np.ndarray = field(init=False, repr=False)
    """(15, 2) source indices per project joint (a single source is repeated)."""

    def __post_init__(self) -> None:
        if set(self.table) != set(JOINT_NAMES):
            missing = sorted(set(JOINT_NAMES) - set(self.table))
            extra = sorted(set(self.table) - set(JOINT_NAMES))
            raise ValueError(f"joint map {self.name}: table must cover the 15 joints (missing {missing}, unknown {extra})")
        if len(set(self.source_names)) != len(self.source_names):
            raise ValueError(f"joint map {self.name}: duplicate source joint names")
        position = {n: i for i, n in enumerate(self.source_names)}
        rows = []
        for joint in JOINT_NAMES:
            sources = self.table[joint]
            if not 1 <= len(sources) <= 2 or any(s not in position for s in sources):
                raise ValueError(f"joint map {self.name}: {joint} needs one or two of the backend's joints, got {sources}")
            rows.append([position[sources[0]], position[sources[-1]]])
        index = np.array(rows, dtype=np.intp)
        index.setflags(write=False)
        object.__setattr__(self, "index", index)

    @property
    def num_source_joints(self) -> int:
        return len(self.source_names)

    def map_points(self, points: np.ndarray) -> np.ndarray:
        """Backend points (..., S, D) to the 15 joints (..., 15, D)."""
        points = np.asarray(points, dtype=float)
        if points.ndim < 2 or points.shape[-2] != self.num_source_joints:
            raise ValueError(f"joint map {self.name}: expected (..., {self.num_source_joints}, D) points, got {points.shape}")
        return points[..., self.index, :].mean(axis=-2)

    def map_confidence(self, confidence: np.ndarray) -> np.ndarray:
        """Backend confidences (..., S) to the 15 joints (..., 15): the least of each joint's sources."""
        confidence = np.asarray(confidence, dtype=float)
        if confidence.shape[-1:] != (self.num_source_joints,):
            raise ValueError(f"joint map {self.name}: expected (..., {self.num_source_joints}) confidences, got {confidence.shape}")
        return confidence[..., self.index].min(axis=-1)


def _limbs(prefix_left: str = "left_", prefix_right: str = "right_") -> dict[str, tuple[str, ...]]:
    table: dict[str, tuple[str, ...]] = {}
    for side, prefix in (("right_", prefix_right), ("left_", prefix_left)):
        for part in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
            table[side + part] = (prefix + part,)
    return table


BLAZEPOSE_33 = JointMap(
    name="blazepose33",
    source_names=(
        "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
        "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right",
        "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
        "left_pinky", "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb",
        "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
        "left_heel", "right_heel", "left_foot_index", "right_foot_index",
    ),
    table={
        "head": ("left_ear", "right_ear"),
        "neck": ("left_shoulder", "right_shoulder"),
        "pelvis": ("left_hip", "right_hip"),
        **_limbs(),
    },
)
"""MediaPipe BlazePose (33 landmarks, ``mediapipe.solutions.pose.PoseLandmark`` order)."""

_COCO_NAMES = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)

COCO_17 = JointMap(
    name="coco17",
    source_names=_COCO_NAMES,
    table={
        "head": ("left_ear", "right_ear"),
        "neck": ("left_shoulder", "right_shoulder"),
        "pelvis": ("left_hip", "right_hip"),
        **_limbs(),
    },
)
"""COCO's 17 keypoints (RTMPose, HRNet, ViTPose body models)."""

HALPE_26 = JointMap(
    name="halpe26",
    source_names=_COCO_NAMES + (
        "head", "neck", "hip", "left_big_toe", "right_big_toe", "left_small_toe", "right_small_toe",
        "left_heel", "right_heel",
    ),
    table={
        "head": ("left_ear", "right_ear"),
        "neck": ("neck",),
        "pelvis": ("hip",),
        **_limbs(),
    },
)
"""Halpe's 26 keypoints (RTMPose body8-halpe26): COCO plus head top, neck, hip centre and feet.

Its head joint is the top of the skull; the ears' midpoint is used instead, as for the other
backends, so that the head-neck bone means the same length whichever backend produced it.
"""

JOINT_MAPS: dict[str, JointMap] = {m.name: m for m in (BLAZEPOSE_33, COCO_17, HALPE_26)}
