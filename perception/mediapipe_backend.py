"""MediaPipe BlazePose through its legacy ``solutions.pose`` API, fully offline.

The mediapipe 0.10.21 wheel carries pose_detection.tflite and pose_landmark_full.tflite, which is
model_complexity=1; complexities 0 (lite) and 2 (heavy) make mediapipe download their models at
start, which fails offline, so they are refused here. 2D keypoints are the image landmarks times
the image size; the confidence is each landmark's visibility, set to 0 for landmarks that fall
outside the image (BlazePose extrapolates off-frame joints). The 3D lift comes from the world
landmarks (metres, hip-centred): see :func:`perception.lift.lift_from_mediapipe_world`.

mediapipe pins numpy<2 and protobuf<5, so it lives in the detector's own environment
(scripts/setup-detect-env.sh), never in the daemon's.
"""

from __future__ import annotations

import cv2
import numpy as np

from perception.backend import BackendError, PoseEstimate, check_image
from perception.joint_maps import BLAZEPOSE_33
from perception.lift import lift_from_mediapipe_world

OFFLINE_MODEL_COMPLEXITY = 1


class MediaPipeBackend:
    """BlazePose full (33 landmarks) mapped to the 15 joints, with the world landmarks as the lift.

    * ``static_image_mode``: detect the person in every frame (True) or track from the last one (False).
    * ``smooth_landmarks``: MediaPipe's own temporal filter (video mode only).
    * ``min_detection_confidence`` / ``min_tracking_confidence``: MediaPipe's thresholds in [0, 1].
    """

    name = "mediapipe"

    def __init__(
        self,
        *,
        model_complexity: int = OFFLINE_MODEL_COMPLEXITY,
        static_image_mode: bool = False,
        smooth_landmarks: bool = True,
        min_detection_confidence: float = 0.5,
        min_tracking_confidence: float = 0.5,
    ) -> None:
        if model_complexity != OFFLINE_MODEL_COMPLEXITY:
            raise BackendError(
                f"model_complexity: only {OFFLINE_MODEL_COMPLEXITY} runs offline (the wheel ships pose_landmark_full only; "
                f"{model_complexity} would make mediapipe download its model at start)"
            )
        for name, value in (("min_detection_confidence", min_detection_confidence), ("min_tracking_confidence", min_tracking_confidence)):
            if not 0.0 <= value <= 1.0:
                raise BackendError(f"{name}: expected a value in [0, 1], got {value}")
        try:
            from mediapipe.python.solutions import pose as mp_pose
        except ImportError as exc:
            raise BackendError(
                "backend mediapipe needs mediapipe==0.10.21, which lives in the detector's own environment: "
                "run scripts/setup-detect-env.sh and use venv-detect/bin/python -m perception detect"
            ) from exc
        self._pose = mp_pose.Pose(
            static_image_mode=bool(static_image_mode),
            model_complexity=OFFLINE_MODEL_COMPLEXITY,
            smooth_landmarks=bool(smooth_landmarks),
            enable_segmentation=False,
            min_detection_confidence=float(min_detection_confidence),
            min_tracking_confidence=float(min_tracking_confidence),
        )

    def estimate(self, image_bgr: np.ndarray) -> PoseEstimate:
        image = check_image(image_bgr)
        height, width = image.shape[:2]
        result = self._pose.process(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
        if result.pose_landmarks is None:
            return PoseEstimate.nothing(width, height)
        image_lm = np.array([(p.x, p.y, p.visibility) for p in result.pose_landmarks.landmark], dtype=float)
        if image_lm.shape != (BLAZEPOSE_33.num_source_joints, 3) or not np.all(np.isfinite(image_lm)):
            return PoseEstimate.nothing(width, height)
        pixels = image_lm[:, :2] * (width, height)
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] <= width) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= height)
        visibility = np.where(inside, np.clip(image_lm[:, 2], 0.0, 1.0), 0.0)
        keypoints = BLAZEPOSE_33.map_points(pixels)
        confidence = BLAZEPOSE_33.map_confidence(visibility)
        lift = lift_conf = None
        if result.pose_world_landmarks is not None:
            world = np.array([(p.x, p.y, p.z) for p in result.pose_world_landmarks.landmark], dtype=float)
            if world.shape == (BLAZEPOSE_33.num_source_joints, 3) and np.all(np.isfinite(world)):
                lift, lift_conf = lift_from_mediapipe_world(world, np.clip(image_lm[:, 2], 0.0, 1.0))
        return PoseEstimate(keypoints, confidence, lift, lift_conf)

    def close(self) -> None:
        if self._pose is not None:
            self._pose.close()
            self._pose = None
