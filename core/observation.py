"""One frame's measurements of the subject: the contract between detectors (or the simulator) and fusion."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.camera import CameraPose, Intrinsics
from core.skeleton import NUM_JOINTS


class InputError(ValueError):
    """An input array is NaN, infinite or wrongly shaped; the message names the field."""


def checked_array(name: str, value, shape: tuple[int | None, ...], *, allow_nan: bool = False) -> np.ndarray:
    """``value`` as a float array of ``shape`` (None = any size), finite unless ``allow_nan``; else InputError naming ``name``."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    bad = np.isinf(arr).any() if allow_nan else not np.isfinite(arr).all()
    if bad:
        raise InputError(f"{name}: contains {'infinite' if allow_nan else 'NaN or infinite'} values")
    return arr


@dataclass(frozen=True)
class Observation:
    """2D joints and a 3D lift of the subject in one camera frame.

    * ``keypoints_px`` (15, 2): pixel coordinates (u right, v down) in the project's joint order.
    * ``confidence`` (15,): in [0, 1]; 0 masks the joint out of the projection term
      (outside the image, behind the camera, not detected). Masked joints still carry finite values.
    * ``lift_m`` (15, 3): the pose relative to the pelvis, in the camera frame (x right, y down,
      z forward), metres, up to scale (fusion rescales it to the calibrated bone lengths).
    * ``lift_confidence`` (15,): in [0, 1]; 0 masks the joint out of the lift term.
    * ``camera``: the camera pose (batch shape ()) when the frame was taken; ``intrinsics`` its pinhole model.
    """

    timestamp_s: float
    keypoints_px: np.ndarray
    confidence: np.ndarray
    lift_m: np.ndarray
    camera: CameraPose
    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    lift_confidence: np.ndarray | None = None
    frame_id: int = 0

    def __post_init__(self) -> None:
        if not np.isfinite(self.timestamp_s):
            raise InputError("timestamp_s: must be finite")
        kp = checked_array("keypoints_px", self.keypoints_px, (NUM_JOINTS, 2))
        conf = checked_array("confidence", self.confidence, (NUM_JOINTS,))
        lift = checked_array("lift_m", self.lift_m, (NUM_JOINTS, 3))
        lift_conf = checked_array(
            "lift_confidence", np.ones(NUM_JOINTS) if self.lift_confidence is None else self.lift_confidence, (NUM_JOINTS,)
        )
        for name, c in (("confidence", conf), ("lift_confidence", lift_conf)):
            if np.any((c < 0) | (c > 1)):
                raise InputError(f"{name}: values must lie in [0, 1]")
        if self.camera.batch_shape != ():
            raise InputError(f"camera: expected a single camera pose, got batch shape {self.camera.batch_shape}")
        for name, arr in (("keypoints_px", kp), ("confidence", conf), ("lift_m", lift), ("lift_confidence", lift_conf)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "timestamp_s", float(self.timestamp_s))
