"""The simulated world: the subject's motion placed relative to the vehicle's home, and the camera on the vehicle.

Pure and deterministic: given the episode time and the vehicle's pose, :meth:`World.capture`
returns what the camera sees (the noisy-ground-truth observation of :mod:`sim_bridge.observe`)
and the truth behind it. No clocks, sockets or threads here; :mod:`sim_bridge.bridge` and
:mod:`sim_bridge.lockstep` drive it in real time or in lockstep.

Episode time ``t_s`` starts at 0 with the still phase (the paper's calibration stage: the subject
stands in the clip's first pose for ``still_s``); the motion starts at ``still_s`` and, past its
last frame, the subject holds its last pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from core.camera import CameraPose, Intrinsics, camera_pose_from_drone
from core.messages import GroundTruthMsg
from core.observation import Observation
from core.scene import Scene, SceneError, scene_from_config
from core.skeleton import PELVIS
from sim_bridge.observe import NoiseProcess, ObservationNoise, simulate_observation

GIMBAL_MODES = ("aim", "fixed", "vehicle")
GIMBAL_PITCH_LIMITS_RAD = (-math.pi / 2, 0.5236)
"""Range of the simulated gimbal's pitch, radians (straight down to 30 degrees up)."""


class WorldError(ValueError):
    """A world parameter is wrong; the message names it."""


@dataclass(frozen=True)
class VehiclePose:
    """The vehicle's pose at ``time_s``: ``position_m`` (3,) NED metres, ``yaw_rad`` (0 = north, clockwise),
    ``velocity_m_s`` (3,) NED m/s, and ``gimbal_pitch_rad`` (positive up) when the vehicle carries a
    gimbal that reports its pitch (None otherwise). ``time_s`` is on the clock of whoever measured it."""

    time_s: float
    position_m: np.ndarray
    yaw_rad: float
    velocity_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gimbal_pitch_rad: float | None = None

    def __post_init__(self) -> None:
        pos = np.array(self.position_m, dtype=float)
        vel = np.array(self.velocity_m_s, dtype=float)
        if pos.shape != (3,) or vel.shape != (3,):
            raise WorldError(f"vehicle pose: position_m and velocity_m_s must have shape (3,), got {pos.shape}, {vel.shape}")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and math.isfinite(self.yaw_rad) and math.isfinite(self.time_s)):
            raise WorldError("vehicle pose: time_s, position_m, yaw_rad and velocity_m_s must be finite")
        if self.gimbal_pitch_rad is not None:
            if not math.isfinite(self.gimbal_pitch_rad):
                raise WorldError("vehicle pose: gimbal_pitch_rad must be finite")
            object.__setattr__(self, "gimbal_pitch_rad", float(self.gimbal_pitch_rad))
        pos.setflags(write=False)
        vel.setflags(write=False)
        object.__setattr__(self, "position_m", pos)
        object.__setattr__(self, "velocity_m_s", vel)
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))
        object.__setattr__(self, "time_s", float(self.time_s))


class PoseSource(Protocol):
    """Anything that knows the vehicle's latest pose (the UDP emulator, an external PX4 link)."""

    def latest_pose(self) -> VehiclePose | None:
        """The newest pose, or None before the first one."""


@dataclass(frozen=True)
class Capture:
    """One camera frame of the world: the observation the detector would give, and the truth behind it.

    ``observation.timestamp_s`` and ``ground_truth.timestamp_s`` are the capture time on the
    caller's clock; ``episode_time_s`` is the world's own time (0 = start of the still phase).
    """

    frame_id: int
    episode_time_s: float
    observation: Observation
    ground_truth: GroundTruthMsg
    joints_m: np.ndarray
    camera: CameraPose
    gimbal_pitch_rad: float
    vehicle: VehiclePose


class World:
    """The subject (a placed :class:`~sim_bridge.motion.MotionClip`) and the camera model.

    ``clip`` times are episode times (start at 0; build it with :func:`world_from_config` or
    ``clip.with_still_prefix``). ``gimbal``: "aim" points the camera's pitch at the subject's
    pelvis (clamped to :data:`GIMBAL_PITCH_LIMITS_RAD`), "fixed" keeps ``fixed_pitch_rad``,
    "vehicle" takes the pitch the vehicle's gimbal reports (``VehiclePose.gimbal_pitch_rad``:
    whoever flies the vehicle aims it; ``fixed_pitch_rad`` while it reports none); the camera's
    yaw is always the vehicle's. ``scene``: obstacles that hide the joints behind them. Observation noise draws from a Generator seeded with
    ``seed``, so an episode with the same vehicle poses is reproduced exactly.
    """

    def __init__(
        self,
        clip,
        *,
        still_s: float = 0.0,
        intrinsics: Intrinsics = Intrinsics(),
        noise: ObservationNoise = ObservationNoise(),
        gimbal: str = "aim",
        fixed_pitch_rad: float = -0.1,
        camera_offset_body_m=(0.0, 0.0, 0.0),
        seed: int = 0,
        source: str = "sim_bridge",
        scene: Scene | None = None,
        body_radius_m: float = 0.3,
    ) -> None:
        if gimbal not in GIMBAL_MODES:
            raise WorldError(f"sim.gimbal: {gimbal!r} is not one of {', '.join(GIMBAL_MODES)}")
        if not math.isfinite(fixed_pitch_rad):
            raise WorldError("camera.gimbal_pitch_rad: must be finite")
        offset = np.asarray(camera_offset_body_m, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise WorldError("camera.offset_body_m: must be 3 finite numbers")
        if not (math.isfinite(still_s) and still_s >= 0):
            raise WorldError(f"sim.still_s: must be >= 0, got {still_s}")
        self.clip = clip
        self.still_s = float(still_s)
        self.intrinsics = intrinsics
        self.noise = noise
        self.gimbal = gimbal
        self.fixed_pitch_rad = float(fixed_pitch_rad)
        self.camera_offset_body_m = offset
        self.source = source
        self.seed = int(seed)
        self.scene = scene if scene is not None and not scene.empty else None
        """The obstacles (:class:`core.scene.Scene`): they hide the joints behind them; None: an open field."""
        self.body_radius_m = float(body_radius_m)
        self._noise = NoiseProcess(np.random.default_rng(seed), noise.correlation_s)

    @property
    def end_time_s(self) -> float:
        """Episode time of the clip's last frame (the subject holds still afterwards)."""
        return float(self.clip.end_time_s)

    def subject_at(self, t_s: float) -> np.ndarray:
        """The subject's joints (15, 3) NED metres at episode time ``t_s`` (clamped to the clip)."""
        t = min(max(float(t_s), self.clip.start_time_s), self.clip.end_time_s)
        return np.asarray(self.clip.pose_at(t))

    def collides(self, position_m) -> bool:
        """The vehicle at ``position_m`` (3,) NED m is within ``body_radius_m`` of an obstacle (it has crashed)."""
        return self.scene is not None and float(self.scene.signed_distance(position_m)) < self.body_radius_m

    def restart_noise(self) -> None:
        """Draw the observation noise from the seed's start again (when the motion starts on a signal, so
        that the frames from then on get the same noise however many frames came before)."""
        self._noise = NoiseProcess(np.random.default_rng(self.seed), self.noise.correlation_s)

    def camera_for(self, vehicle: VehiclePose, joints_m: np.ndarray) -> tuple[CameraPose, float]:
        """The camera pose and gimbal pitch (radians) for the vehicle's pose and the subject's joints (15, 3)."""
        if self.gimbal == "aim":
            # Centre the pelvis vertically: pitch from its depth along the heading (or, when it is
            # behind or beside the camera, from its horizontal distance).
            level = camera_pose_from_drone(vehicle.position_m, vehicle.yaw_rad, 0.0, self.camera_offset_body_m)
            d = joints_m[PELVIS] - level.position_m
            forward = d[0] * math.cos(vehicle.yaw_rad) + d[1] * math.sin(vehicle.yaw_rad)
            reach = forward if forward > 1e-3 else math.hypot(d[0], d[1])
            pitch = float(np.clip(math.atan2(-d[2], reach), *GIMBAL_PITCH_LIMITS_RAD))
        elif self.gimbal == "vehicle" and vehicle.gimbal_pitch_rad is not None:
            pitch = vehicle.gimbal_pitch_rad
        else:
            pitch = self.fixed_pitch_rad
        return camera_pose_from_drone(vehicle.position_m, vehicle.yaw_rad, pitch, self.camera_offset_body_m), pitch

    def capture(self, frame_id: int, episode_time_s: float, vehicle: VehiclePose, timestamp_s: float | None = None) -> Capture:
        """The frame seen at ``episode_time_s`` from ``vehicle``, stamped ``timestamp_s`` (default: the episode time)."""
        stamp = float(episode_time_s if timestamp_s is None else timestamp_s)
        joints = self.subject_at(episode_time_s)
        camera, pitch = self.camera_for(vehicle, joints)
        obs = simulate_observation(joints, camera, self.intrinsics, self.noise, self._noise, stamp, frame_id, self.scene)
        truth = GroundTruthMsg(
            frame_id=frame_id,
            timestamp_s=stamp,
            joints_m=joints,
            camera=camera,
            vehicle_position_m=vehicle.position_m,
            vehicle_yaw_rad=vehicle.yaw_rad,
            gimbal_pitch_rad=pitch,
            motion_time_s=float(episode_time_s) - self.still_s,
            source=self.source,
        )
        return Capture(frame_id, float(episode_time_s), obs, truth, joints, camera, pitch, vehicle)


def load_clip(motion: str, *, rate_hz: float, still_s: float, subject_position_m=(7.0, 0.0),
              subject_heading_rad: float = math.pi, num_frames: int | None = None, seed: int = 0):
    """The motion ``motion`` placed at ``subject_position_m`` (north, east) from home, ``num_frames`` frames of
    ``rate_hz`` long (loaded at :func:`~sim_bridge.motion.sampling_rate`), after a still phase of ``still_s``
    seconds; episode times start at 0."""
    from sim_bridge.motion import load_motion, sampling_rate

    fine_hz, factor = sampling_rate(rate_hz)  # frames are sampled at any phase: keep the motion's curvature
    clip = load_motion(
        motion,
        rate_hz=fine_hz,
        position_m=tuple(float(v) for v in subject_position_m),
        heading_rad=float(subject_heading_rad),
        num_frames=None if num_frames is None else (int(num_frames) - 1) * factor + 1,
        seed=seed,
    )
    if still_s > 0:
        if clip.num_frames < 2:
            raise WorldError(f"sim.motion: {motion!r} has a single frame; a still phase needs at least 2")
        clip = clip.with_still_prefix(still_s)
    return clip


def world_from_config(cfg, *, motion: str | None = None, rate_hz: float | None = None, still_s: float | None = None,
                      seed: int | None = None, gimbal: str | None = None, num_frames: int | None = None) -> World:
    """A World from the ``[sim]``, ``[camera]`` and ``[observation]`` tables, arguments over them."""
    motion = cfg.resolve("sim.motion", motion)
    rate_hz = float(cfg.resolve("sim.rate_hz", rate_hz))
    still_s = float(cfg.resolve("sim.still_s", still_s))
    seed = int(cfg.resolve("sim.seed", seed))
    try:
        scene = scene_from_config(cfg)
    except SceneError as exc:
        raise WorldError(str(exc)) from None
    clip = load_clip(
        motion,
        rate_hz=rate_hz,
        still_s=still_s,
        subject_position_m=cfg.get_key("sim.subject_position_m"),
        subject_heading_rad=cfg.get_key("sim.subject_heading_rad"),
        num_frames=num_frames,
        seed=seed,
    )
    return World(
        clip,
        still_s=still_s,
        intrinsics=Intrinsics.from_config(cfg.section("camera")),
        noise=ObservationNoise.from_config(cfg.section("observation")),
        gimbal=cfg.resolve("sim.gimbal", gimbal),
        fixed_pitch_rad=cfg.get_key("camera.gimbal_pitch_rad"),
        camera_offset_body_m=cfg.get_key("camera.offset_body_m"),
        seed=seed,
        scene=scene,
        body_radius_m=float(cfg.get_key("scene.body_radius_m")),
    )


__all__ = ["GIMBAL_MODES", "GIMBAL_PITCH_LIMITS_RAD", "WorldError", "VehiclePose", "PoseSource", "Capture", "World",
           "load_clip", "world_from_config"]
