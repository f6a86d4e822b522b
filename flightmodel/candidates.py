"""The 9 flight candidates of ActiveMoCap and where the drone would be along each.

Construction: steps on the sphere of the target radius R around the pelvis, in the drone's
spherical coordinates about the pelvis (azimuth psi, elevation theta above the pelvis):

* theta is the elevation on the target sphere at the drone's height above the pelvis (a drone
  off the sphere is corrected horizontally, at its height);
* a sideways step of ``plane_step_m`` moves along the circle of constant elevation
  (dpsi = -w_side * plane_step_m / (R cos theta), clamped to 0.5 rad; positive w_side is the
  drone's right as it faces the subject); a vertical step moves along the meridian
  (dtheta = -w_down * plane_step_m / R); the diagonals do both with weights 1/sqrt(2);
* the target is pelvis + R * (cos theta' cos psi', cos theta' sin psi', -sin theta') (NED):
  on the sphere, at the candidate's elevation, so the distance error is corrected too;
* the centre candidate aims at the point of the sphere on the ray pelvis -> drone;
* the sphere's centre moves with the pelvis' forecast *horizontal* displacement over one control
  step (``predicted_pelvis_m[0]``), the angles stay those about the current pelvis: the steps are
  relative to the subject; its vertical bob is not followed (it integrated into the altitude);
* the command has ground speed top_speed and moves the drone *relative to the subject* (the
  subject's forecast horizontal velocity added) straight at the target from where the drone coasts to in
  one control step (its velocity cannot turn at once: steering from the current point lagged,
  and an orbit drifted ~0.6 m outwards); the centre's command is the velocity that reaches its
  target in one control step (capped at ``center_speed_m_s``): it keeps the viewpoint relative
  to a moving subject and corrects the distance.

All candidates thus stay at the target radius: a walking subject does not bring a hovering
drone closer (a closer camera is more accurate, which would bias the policy comparison).

Distance (``radial_step_m`` > 0; 0 = the paper's 9): pixel noise costs depth and joint position
in proportion to the distance, so the distance is a choice that changes the error. Two more
candidates, ``closer`` and ``farther``, aim at the sphere ``radial_step_m`` inside or outside the
current one (within ``[min_radius_m + radial_speed_margin_s * subject speed, max_radius_m]``: a
runner gets more room than a walker, since the drone needs time to back off), at the drone's height above the pelvis
where the new radius allows it; the sphere's radius is an argument (the radius the last choice
flew to), so a drone that moved in stays in. Their ``radius_m`` says which sphere each aims at.

Constant-elevation sideways steps matter: a step in the tangent plane pushed back onto the
sphere (a great circle) loses height above the pelvis at every step, so an orbit of "left"
choices sank towards pelvis height; on the constant-elevation circle it keeps its height,
like the paper's constant-rotation circles.

``mode="flight_model"`` predicts the next N positions of each command with the flight model;
``mode="uniform"`` is the paper's ablation: drone + direction * uniform_step_m * (1..N), the
same directions at a fixed distance per step. The camera at each predicted position faces
the predicted pelvis (yaw and gimbal pitch, :func:`core.camera.look_at`). Candidates that
leave the altitude band or the geofence at any of their N positions are invalid; if none is
valid the least violating one is kept and the set is ``flagged``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from flightmodel.model import predict
from flightmodel.params import FlightModelParams
from core.camera import look_at

CANDIDATE_NAMES = ("center", "left", "right", "up", "down", "left_up", "left_down", "right_up", "right_down")
RADIAL_NAMES = ("closer", "farther")
"""The two distance candidates appended when ``CandidateSettings.radial_step_m`` > 0."""
_D = 0.7071067811865476
# (w_side, w_down) per candidate: side = drone's right, down = towards the ground along the meridian.
CANDIDATE_WEIGHTS = np.array([(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (-_D, -_D), (-_D, _D), (_D, -_D), (_D, _D)], dtype=float)
MODES = ("flight_model", "uniform")


@dataclass(frozen=True)
class CandidateSettings:
    """Geometry and limits of the candidates; metres, m/s. The geofence is a cylinder around home."""

    radius_m: float = 7.0
    plane_step_m: float = 2.0
    center_speed_m_s: float = 4.0
    steps: int = 3
    uniform_step_m: float = 0.8
    min_altitude_m: float = 0.25
    max_altitude_m: float = 3.5
    ground_d_m: float = 0.0
    home_ne_m: tuple[float, float] = (0.0, 0.0)
    geofence_radius_m: float = 30.0
    geofence_max_altitude_m: float = 10.0
    mode: str = "flight_model"
    radial_step_m: float = 0.0
    min_radius_m: float = 4.0
    max_radius_m: float = 9.0
    radial_speed_margin_s: float = 0.5

    @property
    def names(self) -> tuple[str, ...]:
        """The candidates' names in order: the 9 directions, then closer and farther when ``radial_step_m`` > 0."""
        return CANDIDATE_NAMES + (RADIAL_NAMES if self.radial_step_m > 0 else ())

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
        if not (np.isfinite(self.radial_step_m) and self.radial_step_m >= 0):
            raise ValueError(f"candidates: radial_step_m must be >= 0, got {self.radial_step_m}")
        if not 0 < self.min_radius_m <= self.max_radius_m:
            raise ValueError(f"candidates: need 0 < min_radius_m ({self.min_radius_m}) <= max_radius_m ({self.max_radius_m})")
        if not (np.isfinite(self.radial_speed_margin_s) and self.radial_speed_margin_s >= 0):
            raise ValueError(f"candidates: radial_speed_margin_s must be >= 0, got {self.radial_speed_margin_s}")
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
    inside); flagged: no candidate was inside, the least violating one is kept as valid;
    radius_m (C,): the radius of the sphere each aims at (the same for all but closer/farther), metres.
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
    radius_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.radius_m is None:
            object.__setattr__(self, "radius_m", np.full(len(self.names), np.nan))
        for name in ("commanded_velocity_m_s", "target_m", "positions_m", "yaw_rad", "pitch_rad", "valid", "violation_m", "radius_m"):
            arr = np.array(getattr(self, name))
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


_MAX_AZIMUTH_STEP_RAD = 0.5
_MAX_ELEVATION_RAD = 1.4


def candidate_targets(drone_position_m, pelvis_m, settings: CandidateSettings, centre_m=None,
                      radius_m: float | None = None, subject_speed_m_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Target points (C, 3), unit directions (C, 3) from the drone to them (zero where they coincide) and
    the radius (C,) of the sphere each aims at.

    The steps are taken in the drone's spherical coordinates about ``pelvis_m`` (3,); the sphere
    (radius ``radius_m``, default ``settings.radius_m``) is centred on ``centre_m`` (3,) (default: the
    pelvis), e.g. where the pelvis will be one step on, so the centre candidate keeps the drone's
    bearing and elevation relative to a moving subject. ``subject_speed_m_s``: the subject's
    horizontal speed; the closer candidate keeps ``radial_speed_margin_s`` of it in hand above ``min_radius_m``.
    """
    drone = np.asarray(drone_position_m, dtype=float)
    pelvis = np.asarray(pelvis_m, dtype=float)
    centre = pelvis if centre_m is None else np.asarray(centre_m, dtype=float)
    d = drone - pelvis
    dist = float(np.linalg.norm(d))
    if not np.isfinite(dist) or dist < 1e-6:
        raise ValueError("candidates: the drone must not be at the pelvis (direction to the subject undefined)")
    radius = float(settings.radius_m if radius_m is None else radius_m)
    azimuth = float(np.arctan2(d[1], d[0]))
    # The elevation on the target sphere at the drone's height: a drone off the sphere is corrected horizontally.
    elevation = float(np.clip(np.arcsin(np.clip(-d[2] / radius, -1.0, 1.0)), -_MAX_ELEVATION_RAD, _MAX_ELEVATION_RAD))
    w_side, w_down = CANDIDATE_WEIGHTS[:, 0], CANDIDATE_WEIGHTS[:, 1]
    d_azimuth = np.clip(-w_side * settings.plane_step_m / (radius * np.cos(elevation)),
                        -_MAX_AZIMUTH_STEP_RAD, _MAX_AZIMUTH_STEP_RAD)
    new_elevation = np.clip(elevation - w_down * settings.plane_step_m / radius, -_MAX_ELEVATION_RAD, _MAX_ELEVATION_RAD)
    new_azimuth = azimuth + d_azimuth
    radii = np.full(len(CANDIDATE_NAMES), radius)
    if settings.radial_step_m > 0:  # closer and farther: the centre's bearing, the drone's height where the radius allows
        closest = min(settings.min_radius_m + settings.radial_speed_margin_s * float(subject_speed_m_s), settings.max_radius_m)
        radial = np.clip(radius + settings.radial_step_m * np.array([-1.0, 1.0]), closest, settings.max_radius_m)
        radial_elevation = np.clip(np.arcsin(np.clip(-d[2] / radial, -1.0, 1.0)), -_MAX_ELEVATION_RAD, _MAX_ELEVATION_RAD)
        new_azimuth = np.concatenate([new_azimuth, [azimuth, azimuth]])
        new_elevation = np.concatenate([new_elevation, radial_elevation])
        radii = np.concatenate([radii, radial])
    unit = np.stack([np.cos(new_elevation) * np.cos(new_azimuth), np.cos(new_elevation) * np.sin(new_azimuth),
                     -np.sin(new_elevation)], axis=1)
    targets = centre + radii[:, None] * unit
    delta = targets - drone
    norm = np.linalg.norm(delta, axis=1, keepdims=True)
    directions = np.where(norm > 1e-9, delta / np.maximum(norm, 1e-12), 0.0)
    return targets, directions, radii


def flight_candidates(drone_position_m, drone_velocity_m_s, prev_accel_m_s2, pelvis_m, params: FlightModelParams,
                      settings: CandidateSettings | None = None, predicted_pelvis_m=None, mode: str | None = None,
                      radius_m: float | None = None) -> CandidateSet:
    """The 9 (11 with distance) candidates from the current drone state (3,) each and the subject's pelvis (3,), NED.

    predicted_pelvis_m: (N, 3) pelvis at each of the next N steps (e.g. from the pose
    forecast); default: the current pelvis throughout. ``mode`` overrides ``settings.mode``;
    ``radius_m`` the sphere's radius (default ``settings.radius_m``).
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
    # The sphere moves to where the subject will be when the command has acted, horizontally only:
    # following the pelvis' vertical bob (or the forecast's noise in it) would integrate into the altitude.
    shift = (pelvis_future[0] - np.asarray(pelvis_m, float)) * np.array([1.0, 1.0, 0.0])
    subject_velocity = shift / params.dt_s
    targets, _, radii = candidate_targets(drone, pelvis_m, settings, centre_m=np.asarray(pelvis_m, float) + shift, radius_m=radius_m,
                                          subject_speed_m_s=float(np.linalg.norm(subject_velocity)))
    # Steer from where the drone coasts to (relative to the subject) in one control step.
    coast = drone + (np.asarray(drone_velocity_m_s, float) - subject_velocity) * params.dt_s
    delta = targets - coast
    norm = np.linalg.norm(delta, axis=1, keepdims=True)
    directions = np.where(norm > 1e-9, delta / np.maximum(norm, 1e-12), 0.0)
    commands = _with_subject_velocity(directions, subject_velocity, params.top_speed_m_s)
    commands[0] = _clip_norm((targets[0] - drone) / params.dt_s, min(settings.center_speed_m_s, params.top_speed_m_s))
    if mode == "flight_model":
        positions = predict(params, drone, drone_velocity_m_s, prev_accel_m_s2, commands, steps=n).positions_m
    else:
        positions = drone + directions[:, None, :] * settings.uniform_step_m * np.arange(1, n + 1)[None, :, None]
        positions[0] = drone + commands[0] * params.dt_s * np.arange(1, n + 1)[:, None]  # the centre: keep the viewpoint
    yaw, pitch = look_at(positions, pelvis_future[None, :, :])
    violation = _violation(positions, settings)
    valid = violation <= 0.0
    flagged = not bool(valid.any())
    if flagged:
        valid = np.zeros_like(valid)
        valid[int(np.argmin(violation))] = True
    return CandidateSet(settings.names, commands, targets, positions, yaw, pitch, valid, violation, flagged, mode, radii)


def _with_subject_velocity(directions: np.ndarray, subject_velocity_m_s: np.ndarray, speed_m_s: float) -> np.ndarray:
    """Commands (C, 3) of ground speed ``speed_m_s`` whose motion relative to the subject is along each unit direction.

    v = v_subject + s u with |v| = speed: the drone moves along u *relative to the subject*, so a
    walking subject neither closes in on nor runs away from the candidates. Where the subject is
    faster than ``speed`` (no such s >= 0), the command is u at ``speed``.
    """
    u = np.asarray(directions, float)
    vs = np.asarray(subject_velocity_m_s, float)
    along = u @ vs
    disc = along ** 2 - float(vs @ vs) + speed_m_s ** 2
    scale = -along + np.sqrt(np.maximum(disc, 0.0))
    ok = (disc >= 0.0) & (scale >= 0.0) & np.any(u != 0.0, axis=1)
    return np.where(ok[:, None], vs + scale[:, None] * u, u * speed_m_s)


def _clip_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector if norm <= limit else vector * (limit / norm)


def _violation(positions_m: np.ndarray, settings: CandidateSettings) -> np.ndarray:
    """(C,) largest distance (m) outside the altitude band, the geofence radius or its ceiling, over the N positions."""
    altitude = -(positions_m[..., 2] - settings.ground_d_m)
    below = settings.min_altitude_m - altitude
    above = altitude - min(settings.max_altitude_m, settings.geofence_max_altitude_m)
    horizontal = np.hypot(positions_m[..., 0] - settings.home_ne_m[0], positions_m[..., 1] - settings.home_ne_m[1])
    outside = horizontal - settings.geofence_radius_m
    worst = np.max(np.stack([below, above, outside], axis=-1), axis=-1)
    return np.maximum(np.max(worst, axis=-1), 0.0)
