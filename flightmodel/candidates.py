"""The 9 flight candidates of ActiveMoCap and where the drone would be along each.

Construction (the px4_sih README's ``random_segments`` one): with D = drone - pelvis,

* side = (0, 0, -1) x D, normalised: the drone's right as it faces the subject;
* down = (D_e, -D_n, 0)/|D| x D, normalised: along the meridian, pointing down;
* for weights (w_side, w_down) of centre, left, right, up, down and the four diagonals,
  g = plane_step_m * (w_down * down + w_side * side) + D, and the target is
  pelvis + radius_m * g/|g|: a point on the sphere of the target radius around the pelvis
  (the offset lies in the plane perpendicular to D, then is pushed back onto the sphere);
* the command is top_speed along the unit vector from the drone to the target
  (centre: ``center_speed_m_s``, near hover, along the radial correction).

``mode="flight_model"`` predicts the next N positions of each command with the flight model;
``mode="uniform"`` is the paper's ablation: drone + direction * uniform_step_m * (1..N), the
same directions at a fixed distance per step. The camera at each predicted position faces
the predicted pelvis (yaw and gimbal pitch, :func:`service.camera.look_at`). Candidates that
leave the altitude band or the geofence at any of their N positions are invalid; if none is
valid the least violating one is kept and the set is ``flagged``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from flightmodel.model import predict
from flightmodel.params import FlightModelParams
from service.camera import look_at

CANDIDATE_NAMES = ("center", "left", "right", "up", "down", "left_up", "left_down", "right_up", "right_down")
_D = 0.7071067811865476
# (w_side, w_down) per candidate: side = drone's right, down = towards the ground along the meridian.
CANDIDATE_WEIGHTS = np.array([(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (-_D, -_D), (-_D, _D), (_D, -_D), (_D, _D)], dtype=float)
MODES = ("flight_model", "uniform")


@dataclass(frozen=True)
class CandidateSettings:
    """Geometry and limits of the candidates; metres, m/s. The geofence is a cylinder around home."""

    radius_m: float = 7.0
    plane_step_m: float = 2.0
    center_speed_m_s: float = 0.1
    steps: int = 3
    uniform_step_m: float = 0.8
    min_altitude_m: float = 0.25
    max_altitude_m: float = 3.5
    ground_d_m: float = 0.0
    home_ne_m: tuple[float, float] = (0.0, 0.0)
    geofence_radius_m: float = 30.0
    geofence_max_altitude_m: float = 10.0
    mode: str = "flight_model"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"candidates: mode must be one of {MODES}, got {self.mode!r}")
        for name in ("radius_m", "plane_step_m", "uniform_step_m", "geofence_radius_m", "geofence_max_altitude_m"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ValueError(f"candidates: {name} must be positive and finite, got {getattr(self, name)}")
        if not 0 <= self.center_speed_m_s:
            raise ValueError(f"candidates: center_speed_m_s must be >= 0, got {self.center_speed_m_s}")
        if not self.min_altitude_m < self.max_altitude_m:
            raise ValueError(f"candidates: min_altitude_m ({self.min_altitude_m}) must be below max_altitude_m ({self.max_altitude_m})")
        if int(self.steps) < 1:
            raise ValueError(f"candidates: steps must be >= 1, got {self.steps}")
        object.__setattr__(self, "home_ne_m", tuple(float(x) for x in self.home_ne_m))

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> "CandidateSettings":
        """From the ``[candidates]`` config table (keys as the fields; home_ne_m a 2-list)."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(section) - known)
        if unknown:
            raise ValueError(f"[candidates]: unknown key(s) {unknown}")
        return cls(**dict(section))


@dataclass(frozen=True)
class CandidateSet:
    """C candidates, N predicted steps each. Arrays read-only.

    names (C,); commanded_velocity_m_s (C, 3); target_m (C, 3): the point on the sphere each
    aims at; positions_m (C, N, 3) predicted NED positions; yaw_rad, pitch_rad (C, N): camera
    heading and gimbal pitch facing the predicted pelvis; valid (C,) bool; violation_m (C,):
    the largest distance outside the altitude band or geofence over the N positions (0 when
    inside); flagged: no candidate was inside, the least violating one is kept as valid.
    """

    names: tuple[str, ...]
    commanded_velocity_m_s: np.ndarray
    target_m: np.ndarray
    positions_m: np.ndarray
    yaw_rad: np.ndarray
    pitch_rad: np.ndarray
    valid: np.ndarray
    violation_m: np.ndarray
    flagged: bool
    mode: str = field(default="flight_model")

    def __post_init__(self) -> None:
        for name in ("commanded_velocity_m_s", "target_m", "positions_m", "yaw_rad", "pitch_rad", "valid", "violation_m"):
            arr = np.array(getattr(self, name))
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


def candidate_targets(drone_position_m, pelvis_m, settings: CandidateSettings) -> tuple[np.ndarray, np.ndarray]:
    """Target points (C, 3) on the sphere and unit directions (C, 3) from the drone to them (zero where they coincide)."""
    drone = np.asarray(drone_position_m, dtype=float)
    pelvis = np.asarray(pelvis_m, dtype=float)
    d = drone - pelvis
    dist = float(np.linalg.norm(d))
    if not np.isfinite(dist) or dist < 1e-6:
        raise ValueError("candidates: the drone must not be at the pelvis (direction to the subject undefined)")
    side = np.cross([0.0, 0.0, -1.0], d)
    if np.linalg.norm(side) < 1e-6 * dist:  # straight above or below the subject: any horizontal side will do
        side = np.array([0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    down = np.cross(np.array([d[1], -d[0], 0.0]) / dist, d)
    if np.linalg.norm(down) < 1e-9:
        down = np.cross(side, d)
    down /= np.linalg.norm(down)
    offsets = settings.plane_step_m * (CANDIDATE_WEIGHTS[:, 1:2] * down + CANDIDATE_WEIGHTS[:, 0:1] * side)
    g = offsets + d
    targets = pelvis + settings.radius_m * g / np.linalg.norm(g, axis=1, keepdims=True)
    delta = targets - drone
    norm = np.linalg.norm(delta, axis=1, keepdims=True)
    directions = np.where(norm > 1e-9, delta / np.maximum(norm, 1e-12), 0.0)
    return targets, directions


def flight_candidates(drone_position_m, drone_velocity_m_s, prev_accel_m_s2, pelvis_m, params: FlightModelParams,
                      settings: CandidateSettings | None = None, predicted_pelvis_m=None, mode: str | None = None) -> CandidateSet:
    """The 9 candidates from the current drone state (3,) each and the subject's pelvis (3,), NED.

    predicted_pelvis_m: (N, 3) pelvis at each of the next N steps (e.g. from the pose
    forecast); default: the current pelvis throughout. ``mode`` overrides ``settings.mode``.
    """
    settings = settings or CandidateSettings()
    mode = mode or settings.mode
    if mode not in MODES:
        raise ValueError(f"candidates: mode must be one of {MODES}, got {mode!r}")
    n = int(settings.steps)
    drone = np.asarray(drone_position_m, dtype=float)
    for name, arr in (("drone_position_m", drone), ("drone_velocity_m_s", drone_velocity_m_s),
                      ("prev_accel_m_s2", prev_accel_m_s2), ("pelvis_m", pelvis_m)):
        if np.shape(arr) != (3,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"candidates: {name} must be a finite (3,) array")
    pelvis_future = np.broadcast_to(np.asarray(pelvis_m, float), (n, 3)) if predicted_pelvis_m is None else np.asarray(predicted_pelvis_m, float)
    if pelvis_future.shape != (n, 3) or not np.all(np.isfinite(pelvis_future)):
        raise ValueError(f"candidates: predicted_pelvis_m must be a finite ({n}, 3) array, got shape {pelvis_future.shape}")
    targets, directions = candidate_targets(drone, pelvis_m, settings)
    speeds = np.full(len(CANDIDATE_NAMES), params.top_speed_m_s)
    speeds[0] = settings.center_speed_m_s
    commands = directions * speeds[:, None]
    if mode == "flight_model":
        positions = predict(params, drone, drone_velocity_m_s, prev_accel_m_s2, commands, steps=n).positions_m
    else:
        positions = drone + directions[:, None, :] * settings.uniform_step_m * np.arange(1, n + 1)[None, :, None]
        positions[0] = drone  # the centre candidate: hover where the drone is
    yaw, pitch = look_at(positions, pelvis_future[None, :, :])
    violation = _violation(positions, settings)
    valid = violation <= 0.0
    flagged = not bool(valid.any())
    if flagged:
        valid = np.zeros_like(valid)
        valid[int(np.argmin(violation))] = True
    return CandidateSet(CANDIDATE_NAMES, commands, targets, positions, yaw, pitch, valid, violation, flagged, mode)


def _violation(positions_m: np.ndarray, settings: CandidateSettings) -> np.ndarray:
    """(C,) largest distance (m) outside the altitude band, the geofence radius or its ceiling, over the N positions."""
    altitude = -(positions_m[..., 2] - settings.ground_d_m)
    below = settings.min_altitude_m - altitude
    above = altitude - min(settings.max_altitude_m, settings.geofence_max_altitude_m)
    horizontal = np.hypot(positions_m[..., 0] - settings.home_ne_m[0], positions_m[..., 1] - settings.home_ne_m[1])
    outside = horizontal - settings.geofence_radius_m
    worst = np.max(np.stack([below, above, outside], axis=-1), axis=-1)
    return np.maximum(np.max(worst, axis=-1), 0.0)
