"""The left/right swap test: an observation whose sides fit the forecast better exchanged is exchanged.

A real detector seen from behind or from far away sometimes labels the subject's left limbs as the
right ones (MediaPipe does at 7 m from behind, issue 27). The window's smoothness then pulls the
fused limbs across the body towards the swapped joints for as long as the frame stays in the
window. Before a frame is fused, :func:`swap_test` projects the fuser's forecast of the subject for
that frame into its camera and compares the observation's confident limb joints with it as they
are and with the sides exchanged: when the exchanged labels fit more than ``1 / ratio`` times
better (median pixel distance), the observation's 2D joints, confidences and lift are exchanged.
Pure numpy, no state.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from core.camera import in_front, project
from core.observation import Observation
from core.skeleton import (L_ANKLE, L_ELBOW, L_HIP, L_KNEE, L_SHOULDER, L_WRIST, NUM_JOINTS, R_ANKLE, R_ELBOW, R_HIP,
                           R_KNEE, R_SHOULDER, R_WRIST)

MIRROR = np.arange(NUM_JOINTS)
for _right, _left in ((R_SHOULDER, L_SHOULDER), (R_ELBOW, L_ELBOW), (R_WRIST, L_WRIST), (R_HIP, L_HIP),
                      (R_KNEE, L_KNEE), (R_ANKLE, L_ANKLE)):
    MIRROR[_right], MIRROR[_left] = _left, _right
MIRROR.setflags(write=False)
"""Joint index -> the index of the same joint on the other side (head, neck and pelvis map to themselves)."""
SIDED = np.flatnonzero(MIRROR != np.arange(NUM_JOINTS))
"""The 12 joints that have a side."""
MIN_JOINTS = 4
"""Confident sided joints (with their other side confident too) below which the test does not decide."""


def swapped(observation: Observation) -> Observation:
    """``observation`` with left and right exchanged: 2D joints, confidences, lift and lift confidences."""
    return replace(observation, keypoints_px=observation.keypoints_px[MIRROR], confidence=observation.confidence[MIRROR],
                   lift_m=observation.lift_m[MIRROR], lift_confidence=observation.lift_confidence[MIRROR])


def swap_test(observation: Observation, forecast_m: np.ndarray, ratio: float = 0.5) -> tuple[Observation, bool]:
    """(the observation to fuse, whether it was exchanged) against the forecast pose ``forecast_m`` (15, 3) NED.

    Exchanged when the median pixel distance of the confident sided joints to the forecast's
    projection, with the sides exchanged, is below ``ratio`` times the one as labelled; unchanged when
    fewer than :data:`MIN_JOINTS` qualify or the forecast is not finite or not in front of the camera.
    """
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"fusion.swap_ratio: must be in (0, 1], got {ratio}")
    forecast = np.asarray(forecast_m, dtype=float)
    if forecast.shape != (NUM_JOINTS, 3):
        raise ValueError(f"forecast_m: expected shape (15, 3), got {forecast.shape}")
    if not np.all(np.isfinite(forecast)):
        return observation, False
    expected = project(forecast, observation.camera, observation.intrinsics)
    seen = observation.confidence > 0
    usable = seen & seen[MIRROR] & in_front(forecast, observation.camera) & in_front(forecast[MIRROR], observation.camera)
    joints = SIDED[usable[SIDED]]
    if joints.size < MIN_JOINTS:
        return observation, False
    as_labelled = np.median(np.linalg.norm(observation.keypoints_px[joints] - expected[joints], axis=-1))
    exchanged = np.median(np.linalg.norm(observation.keypoints_px[MIRROR[joints]] - expected[joints], axis=-1))
    if exchanged < ratio * as_labelled:
        return swapped(observation), True
    return observation, False
