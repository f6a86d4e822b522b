"""Ground contact: where the subject's lower ankle should be, frame by frame (config ``[fusion.ground]``).

A person walks, dances or runs on the ground, and the drone knows where the ground is: PX4's
local NED origin is the take-off point, so the ground under the subject is at down = 0 unless
the user says otherwise. The ray of a foot on a known plane fixes the subject's depth along the
camera ray, which the projection and lift terms leave to the calibrated body size and which is
what the single-camera estimate gets wrong (docs/fusion.md). The energy's ground term
(:mod:`service.fusion.energy`) pulls the lower ankle of each observed frame to
``ground_d_m - ankle_height_m`` with a Huber loss, so a jump or a step pulls with a bounded
force. Switch it off (``enabled = false``) for a subject on stairs, a slope or a stage.

Where that ankle is depends on the subject (the ankle joint's height over the sole, as the
detector places it) and on the vehicle's frame (a local origin a few centimetres off the ground
the subject stands on): neither is known well, and an error in it goes into the depth by the ray
geometry. A calibration orbit measures it: the still pose it triangulates from many views has the
lower ankle where it really is. :meth:`GroundSettings.calibrated` takes that measurement.

Pure functions of the window's times and poses; no state.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from core.skeleton import L_ANKLE, R_ANKLE
from service.fusion.window import WindowData


@dataclass(frozen=True)
class GroundSettings:
    """The ground under the subject and the subject's ankle height.

    * ``enabled``: add the ground-contact term to the fusion energy.
    * ``ground_d_m``: NED down coordinate of the ground under the subject, metres (0: the
      take-off point's level).
    * ``ankle_height_m``: height of the ankle joint above the ground when the foot is flat, metres.
    * ``from_calibration``: take the lower ankle's down coordinate from a calibration orbit's still
      pose (:meth:`calibrated`) instead of ``ground_d_m - ankle_height_m``.
    * ``max_calibration_offset_m``: a measured contact further than this from the configured one is
      not used (the subject on a box, or a calibration that is off), metres.
    * ``calibrated_ankle_d_m``: the measured down coordinate of the lower ankle, metres; None = not measured.
    """

    enabled: bool = True
    ground_d_m: float = 0.0
    ankle_height_m: float = 0.1
    from_calibration: bool = True
    max_calibration_offset_m: float = 0.3
    calibrated_ankle_d_m: float | None = None

    def __post_init__(self) -> None:
        if not np.isfinite(self.ground_d_m):
            raise ValueError(f"ground settings: ground_d_m must be finite, got {self.ground_d_m!r}")
        if not np.isfinite(self.ankle_height_m) or not 0.0 <= self.ankle_height_m <= 0.5:
            raise ValueError(f"ground settings: ankle_height_m must lie in [0, 0.5] m, got {self.ankle_height_m!r}")
        if not np.isfinite(self.max_calibration_offset_m) or self.max_calibration_offset_m < 0:
            raise ValueError(f"ground settings: max_calibration_offset_m must be >= 0, got {self.max_calibration_offset_m!r}")
        if self.calibrated_ankle_d_m is not None and not np.isfinite(self.calibrated_ankle_d_m):
            raise ValueError(f"ground settings: calibrated_ankle_d_m must be finite, got {self.calibrated_ankle_d_m!r}")

    @classmethod
    def from_config(cls, section: dict) -> "GroundSettings":
        """From the ``[fusion.ground]`` table."""
        return cls(
            enabled=bool(section["enabled"]),
            ground_d_m=float(section["ground_d_m"]),
            ankle_height_m=float(section["ankle_height_m"]),
            from_calibration=bool(section["from_calibration"]),
            max_calibration_offset_m=float(section["max_calibration_offset_m"]),
        )

    @property
    def configured_ankle_d_m(self) -> float:
        """The down coordinate of an ankle of a foot on the ground as configured, metres."""
        return self.ground_d_m - self.ankle_height_m

    @property
    def ankle_d_m(self) -> float:
        """The down coordinate of an ankle of a foot on the ground (measured, else configured), metres."""
        return self.configured_ankle_d_m if self.calibrated_ankle_d_m is None else self.calibrated_ankle_d_m

    def calibrated(self, still_pose_m) -> tuple["GroundSettings", str]:
        """These settings with the lower ankle of a calibration orbit's still pose (15, 3) NED as the contact,
        and a sentence saying what was done (empty when the term is off or ``from_calibration`` is false).

        The lower ankle is the one with the larger down coordinate (the foot on the ground). A measurement
        more than ``max_calibration_offset_m`` from the configured contact, or not finite, is not used."""
        if not (self.enabled and self.from_calibration):
            return self, ""
        pose = np.asarray(still_pose_m, dtype=float)
        measured = float(np.max(pose[[R_ANKLE, L_ANKLE], 2])) if pose.shape == (15, 3) else float("nan")
        offset = measured - self.configured_ankle_d_m
        if not np.isfinite(measured) or abs(offset) > self.max_calibration_offset_m:
            return self, (f"ground contact: the calibration's lower ankle at down {measured:.3f} m lies {offset:+.3f} m "
                          f"from the configured {self.configured_ankle_d_m:.3f} m (fusion.ground), more than "
                          f"max_calibration_offset_m = {self.max_calibration_offset_m} m: kept the configured one")
        return replace(self, calibrated_ankle_d_m=measured), (
            f"ground contact from the calibration: lower ankle at down {measured:.3f} m, {offset:+.3f} m from the "
            f"configured {self.configured_ankle_d_m:.3f} m (ground_d_m - ankle_height_m)")


def with_ground_contact(window: WindowData, settings: GroundSettings) -> WindowData:
    """The window with the ground-contact target on every observed frame (weight 1; future frames 0).

    Without the term enabled the window is returned unchanged.
    """
    if not settings.enabled:
        return window
    weight = window.observed.astype(float)
    return window.with_ground_contact(np.full(window.num_frames, settings.ankle_d_m), weight)
