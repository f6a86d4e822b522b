"""Ground contact: where the subject's lower ankle should be, frame by frame (config ``[fusion.ground]``).

A person walks, dances or runs on the ground, and the drone knows where the ground is: PX4's
local NED origin is the take-off point, so the ground under the subject is at down = 0 unless
the user says otherwise. The ray of a foot on a known plane fixes the subject's depth along the
camera ray, which the projection and lift terms leave to the calibrated body size and which is
what the single-camera estimate gets wrong (docs/fusion.md). The energy's ground term
(:mod:`service.fusion.energy`) pulls the lower ankle of each observed frame to
``ground_d_m - ankle_height_m`` with a Huber loss, so a jump or a step pulls with a bounded
force. Switch it off (``enabled = false``) for a subject on stairs, a slope or a stage.

Pure functions of the window's times and poses; no state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.fusion.window import WindowData


@dataclass(frozen=True)
class GroundSettings:
    """The ground under the subject and the subject's ankle height.

    * ``enabled``: add the ground-contact term to the fusion energy.
    * ``ground_d_m``: NED down coordinate of the ground under the subject, metres (0: the
      take-off point's level).
    * ``ankle_height_m``: height of the ankle joint above the ground when the foot is flat, metres.
    """

    enabled: bool = True
    ground_d_m: float = 0.0
    ankle_height_m: float = 0.1

    def __post_init__(self) -> None:
        if not np.isfinite(self.ground_d_m):
            raise ValueError(f"ground settings: ground_d_m must be finite, got {self.ground_d_m!r}")
        if not np.isfinite(self.ankle_height_m) or not 0.0 <= self.ankle_height_m <= 0.5:
            raise ValueError(f"ground settings: ankle_height_m must lie in [0, 0.5] m, got {self.ankle_height_m!r}")

    @classmethod
    def from_config(cls, section: dict) -> "GroundSettings":
        """From the ``[fusion.ground]`` table."""
        return cls(
            enabled=bool(section["enabled"]),
            ground_d_m=float(section["ground_d_m"]),
            ankle_height_m=float(section["ankle_height_m"]),
        )

    @property
    def ankle_d_m(self) -> float:
        """The down coordinate of an ankle of a foot on the ground, metres."""
        return self.ground_d_m - self.ankle_height_m


def with_ground_contact(window: WindowData, settings: GroundSettings) -> WindowData:
    """The window with the ground-contact target on every observed frame (weight 1; future frames 0).

    Without the term enabled the window is returned unchanged.
    """
    if not settings.enabled:
        return window
    weight = window.observed.astype(float)
    return window.with_ground_contact(np.full(window.num_frames, settings.ankle_d_m), weight)
