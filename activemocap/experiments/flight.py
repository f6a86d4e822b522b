"""The flight experiment (paper section 4, "Simulating Drone Flight", Table 2 and its supplementary tables).

Each episode flies the daemon's own loop in lockstep: :func:`service.daemon.runner.build_daemon`
with ``lockstep=True`` (the real :class:`~service.daemon.app.Daemon`, its inline planner and its
own policy from ``daemon.policy``) on the discrete-event clock :class:`activemocap.lockstep.EventClock`
over :class:`sim_bridge.lockstep.LockstepSim`, commanding the in-process PX4 emulator through
:class:`activemocap.inprocess.InProcessVehicle`. The mission is the real one: arm, take off,
fly to the start viewpoint, calibrate (or load the calibration), capture
``frames`` frames with the policy under test, hold. Nothing of the daemon is re-implemented here;
this module only builds the world, feeds its frames to the daemon's in-memory input, watches the
mission messages the daemon publishes and scores the fused windows against the world's truth.

Timeline of the subject: it stands in the clip's first pose until the daemon enters ``capturing``
(seen on the daemon's own mission output), then the motion plays from its first frame. So every
policy sees the same motion over its capture frames, however long take-off and calibration took.

Calibration (``calibration``): "true" (the default, the paper's protocol of a subject calibrated
once beforehand): the daemon loads a saved calibration holding the subject's true bone lengths
(``mission.calibration = "load"``); "orbit": the daemon's own calibration orbit of ``calibration_s``
while the subject stands still, bones from :func:`service.fusion.calibration.calibrate`.

Metric (the paper's): for every captured frame whose fusion window is full (k past frames
observed), the mean per-joint position error (MPJPE, metres) of the window's middle frame
(``FusionResult.middle_index``) against the world's ground truth at that frame's time; an
episode's error is the mean over those frames.

Seeds vary the observation noise, the random policy and the emulator's wind; the motion and the
start viewpoint stay the same (as in the paper's Table 2, where only the runs differ).

Pure numerics live elsewhere; this module is the experiment's wiring plus its result records.
Heavy imports (torch via fusion) happen inside the functions that need them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from activemocap.experiments.tables import Cell, completeness_line
from activemocap.experiments.tables import markdown_table as _markdown_table
from core.skeleton import PELVIS

log = logging.getLogger("activemocap.eval.flight")

POLICIES = ("active", "rotation-cw", "rotation-ccw", "random", "angle", "active-uniform")
"""Policy names of the experiment; ``active-uniform`` is ``active`` with the uniform candidates (the ablation)."""

PROCEDURAL_MOTIONS = ("walk", "run_circle", "dance", "stand")
CALIBRATIONS = ("orbit", "true")
OBSERVATION_SOURCES = ("simulated", "detector")


class FlightExperimentError(ValueError):
    """A setting of the experiment is wrong, or an episode could not run; the message names it."""


@dataclass(frozen=True)
class FlightExperimentSettings:
    """The experiment's fixed settings (config ``[flight_experiment]``); SI units in the names.

    ``frames``: captured frames per episode; ``rate_hz``: camera rate; ``radius_m``: target
    distance to the subject (candidates' sphere and start viewpoint); ``top_speed_m_s``: the
    candidates' commanded speed; ``past_frames`` / ``future_frames``: the window (k, M);
    ``calibration``: "orbit" (the daemon's calibration orbit of ``calibration_s`` while the subject
    stands still) or "true" (the daemon loads a saved calibration holding the subject's true bone
    lengths); ``online_refit``: the daemon's flight-model refit;
    ``max_episode_s``: simulated time after which an episode is stopped (a stuck mission);
    ``observations``: the daemon's input, "simulated" (the world's noisy ground truth) or "detector"
    (every frame rendered with the skinned human and run through the detector node,
    :class:`activemocap.detector_link.DetectorLink`); ``detector_hybrid``: with the detector, the part of its
    observation replaced by the world's (:mod:`activemocap.experiments.detector_hybrid`, "none" = none), with
    ``detector_offsets_file`` for "unbiased-2d"; ``gimbal``: the vehicle carries a pitch gimbal
    (the emulator's :class:`~sim_bridge.emulator.gimbal.GimbalModel`) that the daemon finds and aims, and
    the world films with its pitch; False: the fixed ``camera.gimbal_pitch_rad``.
    """

    frames: int = 120
    rate_hz: float = 5.0
    radius_m: float = 7.0
    top_speed_m_s: float = 4.0
    past_frames: int = 6
    future_frames: int = 3
    calibration: str = "true"
    calibration_s: float = 4.0
    online_refit: bool = False
    max_episode_s: float = 300.0
    observations: str = "simulated"
    detector_hybrid: str = "none"
    detector_offsets_file: str = ""
    gimbal: bool = False

    def __post_init__(self) -> None:
        if int(self.frames) < 1:
            raise FlightExperimentError(f"flight_experiment.frames: must be >= 1, got {self.frames}")
        if int(self.past_frames) < 1 or int(self.future_frames) < 1:
            raise FlightExperimentError("flight_experiment.past_frames and future_frames: must be >= 1")
        for name in ("rate_hz", "radius_m", "top_speed_m_s", "max_episode_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise FlightExperimentError(f"flight_experiment.{name}: must be finite and > 0, got {value!r}")
        if self.calibration not in CALIBRATIONS:
            raise FlightExperimentError(f"flight_experiment.calibration: {self.calibration!r} is not one of {', '.join(CALIBRATIONS)}")
        if self.observations not in OBSERVATION_SOURCES:
            raise FlightExperimentError(f"flight_experiment.observations: {self.observations!r} is not one of "
                                        f"{', '.join(OBSERVATION_SOURCES)}")
        from activemocap.experiments.detector_hybrid import DETECTOR_HYBRIDS

        if self.detector_hybrid not in DETECTOR_HYBRIDS:
            raise FlightExperimentError(f"flight_experiment.detector_hybrid: {self.detector_hybrid!r} is not one of "
                                        f"{', '.join(DETECTOR_HYBRIDS)}")
        if self.detector_hybrid != "none" and self.observations != "detector":
            raise FlightExperimentError(f"flight_experiment.detector_hybrid = {self.detector_hybrid!r} mixes the detector's "
                                        "observations: it needs observations = \"detector\"")
        if self.detector_hybrid == "unbiased-2d" and not self.detector_offsets_file:
            raise FlightExperimentError('flight_experiment.detector_hybrid = "unbiased-2d" needs flight_experiment.detector_offsets_file')
        if not isinstance(self.gimbal, bool):
            raise FlightExperimentError(f"flight_experiment.gimbal: must be true or false, got {self.gimbal!r}")
        if not (math.isfinite(self.calibration_s) and self.calibration_s >= 0):
            raise FlightExperimentError(f"flight_experiment.calibration_s: must be >= 0, got {self.calibration_s!r}")

    @classmethod
    def from_config(cls, cfg, **arguments) -> "FlightExperimentSettings":
        """From ``[flight_experiment]`` with ``arguments`` (None = not given) over it, via ``Config.resolve``."""
        unknown = sorted(set(arguments) - set(cls.__dataclass_fields__))
        if unknown:
            raise FlightExperimentError(f"flight experiment: unknown setting(s) {unknown}")
        if "flight_experiment" not in cfg:  # a config built without the table: arguments over the built-in defaults
            return cls(**{k: v for k, v in arguments.items() if v is not None})
        return cls(**{name: cfg.resolve(f"flight_experiment.{name}", arguments.get(name)) for name in cls.__dataclass_fields__})


@dataclass(frozen=True)
class EpisodeResult:
    """One episode. Arrays: ``errors_m`` (F,) middle-frame MPJPE per evaluated frame, metres;
    ``drone_m`` (T, 3) and ``pelvis_m`` (T, 3) NED at each capture-phase frame (truth);
    ``chosen`` (T_d,) the chosen candidate's name per decision ("" = none valid, hover); ``scores`` (T_d, C)
    every candidate's uncertainty per decision (inf where invalid), ``candidate_names`` (C,);
    ``camera_errors`` (T_d, 2): per decision, the daemon's camera pose for the frame (from its
    telemetry) against the world's: position error (m) and optical-axis angle (rad)."""

    motion: str
    policy: str
    seed: int
    mean_error_m: float
    errors_m: np.ndarray = field(repr=False)
    frames_captured: int
    frames_evaluated: int
    outcome: str
    drone_m: np.ndarray = field(repr=False)
    pelvis_m: np.ndarray = field(repr=False)
    chosen: tuple[str, ...] = field(repr=False)
    sim_time_s: float
    wall_time_s: float
    counters: dict = field(repr=False, default_factory=dict)
    scores: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    candidate_names: tuple[str, ...] = ()
    camera_errors: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))
    drones: int = 1
    """Team size (:mod:`activemocap.experiments.team_flight`); with several, ``mean_error_m`` is the mean over the
    members of each member's own mean (``member_errors_m``), ``drone_m`` the first member's track."""
    member_errors_m: tuple[float, ...] = ()
    min_separation_m: float = math.inf
    """A team: the smallest true distance between two members in the air, both daemons running, at any capture-phase frame, metres."""
    min_distance_m: float = math.inf
    """A team: the same at any frame, members whose daemon finished (holding or landed) counted, metres."""
    obstacles: int = 0
    """Obstacles in the episode's scene (config ``[scene]``, ``--scene``); 0: an open field."""
    collisions: int = 0
    """1 when the vehicle came within ``scene.body_radius_m`` of an obstacle (the episode then ended, outcome "crashed")."""
    occluded_fraction: float = 0.0
    """Of the capture-phase joint-frames (frames x 15), those an obstacle hid from the camera."""
    min_obstacle_distance_m: float = math.inf
    """The vehicle's smallest distance to an obstacle at any capture-phase frame, metres (inf: none)."""

    def score_spread(self) -> float:
        """Median over decisions of (max - min) / min of the valid candidates' uncertainty: how much the choice matters."""
        spreads = []
        for row in self.scores:
            ok = row[np.isfinite(row)]
            if ok.size >= 2 and ok.min() > 0:
                spreads.append((ok.max() - ok.min()) / ok.min())
        return float(np.median(spreads)) if spreads else 0.0

    def as_json(self) -> dict:
        names, counts = np.unique(np.array(self.chosen, dtype=str), return_counts=True) if self.chosen else ([], [])
        return {
            "motion": self.motion, "policy": self.policy, "seed": self.seed,
            "mean_error_m": self.mean_error_m, "errors_m": [float(x) for x in self.errors_m],
            "frames_captured": self.frames_captured, "frames_evaluated": self.frames_evaluated,
            "outcome": self.outcome, "sim_time_s": self.sim_time_s, "wall_time_s": self.wall_time_s,
            "chosen_counts": {str(n): int(c) for n, c in zip(names, counts)},
            "mean_angular_speed_rad_s": float(angular_speed_rad_s(self.drone_m, self.pelvis_m, 1.0).mean())
            if len(self.drone_m) > 1 else 0.0,
            "trajectory": {"drone_m": self.drone_m.round(4).tolist(), "pelvis_m": self.pelvis_m.round(4).tolist()},
            "score_spread_median": self.score_spread(),
            "camera_position_error_m": float(self.camera_errors[:, 0].mean()) if len(self.camera_errors) else 0.0,
            "camera_axis_error_rad": float(self.camera_errors[:, 1].mean()) if len(self.camera_errors) else 0.0,
            "counters": {k: int(v) for k, v in sorted(self.counters.items())},
            **({"obstacles": self.obstacles, "collisions": self.collisions, "occluded_fraction": self.occluded_fraction,
                "min_obstacle_distance_m": self.min_obstacle_distance_m} if self.obstacles else {}),
            **({"drones": self.drones, "member_errors_m": list(self.member_errors_m),
                "min_separation_m": self.min_separation_m, "min_distance_m": self.min_distance_m} if self.drones > 1 else {}),
        }


def angular_speed_rad_s(drone_m: np.ndarray, pelvis_m: np.ndarray, rate_hz: float) -> np.ndarray:
    """(T-1,) absolute bearing change of the drone around the pelvis per second (drone, pelvis: (T, 3) NED)."""
    rel = np.asarray(drone_m)[:, :2] - np.asarray(pelvis_m)[:, :2]
    bearing = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
    return np.abs(np.diff(bearing)) * rate_hz


def motion_label(spec: str) -> str:
    """A short label for a motion spec: the file stem of a path, else the spec itself."""
    s = str(spec)
    if s.split(":")[0] in PROCEDURAL_MOTIONS:
        return s
    return Path(s.split(":")[0]).stem


class _DeferredClip:
    """A clip that holds its first pose until :meth:`start` sets when the motion begins (episode time, s).

    Gives :class:`sim_bridge.world.World` the duck-typed clip it reads (``pose_at``,
    ``start_time_s``, ``end_time_s``)."""

    def __init__(self, clip) -> None:
        self.clip = clip
        self.started_at_s: float | None = None

    def start(self, t_s: float) -> None:
        if self.started_at_s is None:
            self.started_at_s = float(t_s)

    @property
    def start_time_s(self) -> float:
        return 0.0

    @property
    def end_time_s(self) -> float:
        return 1e9

    def motion_time_s(self, t_s: float) -> float:
        if self.started_at_s is None:
            return self.clip.start_time_s
        return self.clip.start_time_s + max(0.0, float(t_s) - self.started_at_s)

    def pose_at(self, t_s: float) -> np.ndarray:
        t = min(self.motion_time_s(t_s), self.clip.end_time_s)
        return np.asarray(self.clip.pose_at(t))


class _MissionWatch:
    """The daemon's output port (in memory) that also starts the subject's motion when capture begins."""

    def __init__(self, clip: _DeferredClip, clock) -> None:
        from service.daemon.io import MemoryOutputs

        self._out = MemoryOutputs(keep=10)
        self._clip = clip
        self._clock = clock
        self.capturing = False
        self.fused = None
        """The daemon's latest FusedPoseMsg (for the detector's subject hint); None before the first."""

    def publish(self, kind: str, msg) -> None:
        if kind == "mission" and getattr(msg, "state", "") == "capturing":
            self.capturing = True
            self._clip.start(self._clock.now_s())
        if kind == "fused_pose":
            self.fused = msg
        self._out.publish(kind, msg)

    def counters(self) -> dict[str, int]:
        return self._out.counters()

    def close(self) -> None:
        self._out.close()


def load_episode_clip(motion: str, *, num_frames: int, rate_hz: float, subject_position_m, heading_rad: float, seed: int = 0):
    """The motion placed at ``subject_position_m`` (north, east), ``num_frames`` frames of ``rate_hz`` long (files
    looped when short), loaded at :func:`~sim_bridge.motion.sampling_rate`."""
    from sim_bridge.motion import load_motion, sampling_rate

    fine_hz, factor = sampling_rate(rate_hz)  # the camera frames fall at any phase of it: keep the curvature
    try:
        return load_motion(motion, rate_hz=fine_hz, position_m=tuple(float(x) for x in subject_position_m),
                           heading_rad=float(heading_rad), num_frames=(int(num_frames) - 1) * factor + 1,
                           seed=int(seed), extend="loop")
    except (OSError, ValueError) as exc:
        raise FlightExperimentError(f"--motion {motion}: {exc}") from None


def episode_clip_and_config(motion: str, user_cfg, exp: FlightExperimentSettings, policy_name: str, seed: int, tmp: str):
    """(the episode's placed clip, its daemon's config): :func:`episode_config` for ``policy_name``; with the
    true calibration, the clip's bones written into ``tmp`` for the daemon to load and its ankle height set."""
    subject_ne = tuple(float(x) for x in user_cfg.get_key("mission.subject_position_m"))
    # The motion must cover the capture plus the window's lag; a margin costs nothing.
    clip = load_episode_clip(motion, num_frames=int(exp.frames) + 2 * (exp.past_frames + exp.future_frames) + 10,
                             rate_hz=exp.rate_hz, subject_position_m=subject_ne,
                             heading_rad=float(user_cfg.get_key("sim.subject_heading_rad")))
    calibration_file = ""
    if exp.calibration == "true":
        from service.fusion.calibration import Calibration, save_calibration

        calibration_file = str(Path(tmp) / "true_calibration.json")
        save_calibration(calibration_file, Calibration(pose_m=np.asarray(clip.joints_m[0]), bone_lengths_m=clip.bone_lengths_m,
                                                       cost=0.0, num_frames=0, converged=True, iterations=0))
    cfg = episode_config(user_cfg, exp, policy_name, seed, tmp, calibration_file)
    if exp.calibration == "true":  # the subject's true ankle height goes with its true bones
        cfg = cfg.with_overrides({"fusion.ground.ankle_height_m": min(clip.ankle_contact_height_m, 0.5)}, source="flight experiment")
    return clip, cfg


def planning_steps(exp: FlightExperimentSettings) -> int:
    """The candidates' predicted control steps covering the window's future (M frames at the camera rate)."""
    from flightmodel.params import FlightModelParams

    return max(1, int(round(exp.future_frames / exp.rate_hz / FlightModelParams().dt_s)))


def episode_config(cfg, exp: FlightExperimentSettings, policy_name: str, seed: int, flight_log_dir: str,
                   calibration_file: str = ""):
    """The config one episode's daemon reads: the user's, with the experiment's settings over it
    (``calibration_file``: a saved calibration the daemon loads instead of orbiting)."""
    overrides = {
        "fusion.past_window_s": int(exp.past_frames) / float(exp.rate_hz), "fusion.future_window_s": int(exp.future_frames) / float(exp.rate_hz),
        "candidates.steps": planning_steps(exp), "candidates.radius_m": float(exp.radius_m),
        "flightmodel.top_speed_m_s": float(exp.top_speed_m_s), "mission.top_speed_m_s": float(exp.top_speed_m_s),
        "mission.start_radius_m": float(exp.radius_m), "mission.calibration": "load" if calibration_file else "orbit",
        "mission.calibration_file": str(calibration_file),
        "mission.calibration_duration_s": float(exp.calibration_s), "mission.capture_frames": int(exp.frames),
        "mission.finish_action": "hold", "daemon.frame_rate_hz": float(exp.rate_hz),
        "daemon.online_refit": bool(exp.online_refit), "daemon.seed": int(seed),
        "daemon.policy": "active" if policy_name == "active-uniform" else policy_name,
        "daemon.flight_log_dir": str(flight_log_dir), "sim.rate_hz": float(exp.rate_hz),
    }
    if policy_name == "active-uniform":
        overrides["candidates.mode"] = "uniform"
    try:
        return cfg.with_overrides(overrides, source="flight experiment")
    except ValueError as exc:
        raise FlightExperimentError(f"flight experiment settings: {exc}") from None


def recording_name(motion: str, policy_name: str, seed: int) -> str:
    """The file stem of an episode's recording: ``{motion}_{policy}_seed{seed}`` (one naming for every command)."""
    return f"{motion_label(motion)}_{policy_name}_seed{int(seed)}"


def run_episode(motion: str, policy_name: str, seed: int, exp: FlightExperimentSettings, cfg=None,
                record_dir: str | Path | None = None) -> EpisodeResult:
    """One episode of ``motion`` with ``policy_name`` and ``seed`` through the daemon's loop in lockstep.

    ``record_dir``: the daemon records the episode (``daemon.record_mcap``, with the simulation's
    truth) into ``record_dir/{recording_name}.mcap``, its flight log beside it.
    """
    import config as config_mod

    cfg = cfg if cfg is not None else config_mod.load()
    return asyncio.run(_run_episode(motion, policy_name, int(seed), exp, cfg, record_dir))


async def _run_episode(motion: str, policy_name: str, seed: int, exp: FlightExperimentSettings, user_cfg,
                       record_dir: str | Path | None = None) -> EpisodeResult:
    from core.camera import Intrinsics
    from activemocap.inprocess import InProcessVehicle
    from service.daemon.io import MemoryInputs
    from activemocap.lockstep import EventClock, record_capture
    from service.daemon.runner import build_daemon
    from service.daemon.settings import DaemonSettings
    from core.messages import Keys, ObservationMsg
    from sim_bridge.emulator.gimbal import GimbalModel
    from sim_bridge.lockstep import LockstepSim, lockstep_vehicle
    from sim_bridge.observe import ObservationNoise
    from sim_bridge.world import World
    from core.scene import SceneError, scene_from_config

    wall0 = time.perf_counter()
    if policy_name not in POLICIES:
        raise FlightExperimentError(f"--policies: unknown policy {policy_name!r}; choose from {', '.join(POLICIES)}")
    with tempfile.TemporaryDirectory(prefix="activemocap-flight-") as tmp:
        clip, cfg = episode_clip_and_config(motion, user_cfg, exp, policy_name, seed, tmp)
        flight_log_path = Path(tmp) / "flight.csv"
        if record_dir is not None:
            cfg = cfg.with_overrides({"daemon.record_mcap": True}, source="flight experiment --record")
            flight_log_path = Path(record_dir) / f"{recording_name(motion, policy_name, seed)}.csv"
        settings = DaemonSettings.from_config(cfg)
        keys = Keys(settings.zenoh.key_prefix)
        try:
            scene = scene_from_config(cfg)
        except SceneError as exc:
            raise FlightExperimentError(str(exc)) from None
        deferred = _DeferredClip(clip)
        # Without a gimbal the daemon models the fixed camera pitch, so the world films with it; with one, the
        # world films with the pitch the daemon aimed the vehicle's gimbal to (as the emulator's --gimbal vehicle).
        gimbal = GimbalModel(pitch_rad=settings.gimbal_pitch_rad) if exp.gimbal else None
        world = World(deferred, still_s=0.0, intrinsics=Intrinsics.from_config(cfg.section("camera")),
                      noise=ObservationNoise.from_config(cfg.section("observation")),
                      gimbal="vehicle" if exp.gimbal else "fixed",
                      fixed_pitch_rad=settings.gimbal_pitch_rad, camera_offset_body_m=settings.camera_offset_body_m,
                      seed=seed, source="flight_experiment", scene=scene)
        physics_dt_s = float(cfg.get_key("sim.lockstep_physics_dt_s"))
        vehicle = lockstep_vehicle(physics_dt_s, start_position_ned_m=(0.0, 0.0, 0.0), seed=seed)
        sim = LockstepSim(world, vehicle, rate_hz=exp.rate_hz, dt_s=physics_dt_s,
                          body_radius_m=float(cfg.get_key("scene.body_radius_m")), gimbal=gimbal)
        clock = EventClock(sim)
        link = InProcessVehicle(vehicle, clock, history_s=settings.vehicle.history_s, gimbal=gimbal)
        inputs = MemoryInputs()
        outputs = _MissionWatch(deferred, clock)
        detector = None
        hybrid = _episode_hybrid(exp, user_cfg)

        truth: dict[int, np.ndarray] = {}
        true_cameras: dict = {}
        drone_track: list[np.ndarray] = []
        pelvis_track: list[np.ndarray] = []
        occluded = [0, 0]  # joint-frames hidden by an obstacle, joint-frames, over the capture phase

        def on_capture(capture) -> None:
            truth[capture.frame_id] = np.asarray(capture.joints_m)
            true_cameras[capture.frame_id] = capture.camera
            if daemon.recorder is not None:
                record_capture(daemon.recorder, keys, capture, world)
            if outputs.capturing:
                drone_track.append(np.asarray(capture.vehicle.position_m, dtype=float))
                pelvis_track.append(np.asarray(capture.joints_m[PELVIS], dtype=float))
                if world.scene is not None:
                    occluded[0] += int(world.scene.sight_blocked(capture.camera.position_m, capture.joints_m).sum())
                    occluded[1] += len(capture.joints_m)
            if detector is None:
                inputs.put(ObservationMsg.from_observation(capture.observation, source="flight_experiment"))
            else:
                inputs.put(hybrid.mix(detector.observe_capture(capture, world, outputs.fused), capture))

        sim.on_capture(on_capture)
        # The daemon's own policy from daemon.policy and daemon.seed (runner.make_policy), as in a real flight.
        daemon = build_daemon(cfg, settings, link, clock, inputs, outputs, lockstep=True,
                              flight_log_path=flight_log_path, keep_decisions=True)
        try:
            detector = _episode_detector(exp, clip, seed, user_cfg)
            task = asyncio.create_task(daemon.run(), name="daemon")
            await clock.drive(lambda: task.done() or sim.collision is not None, exp.max_episode_s)
            if sim.collision is not None and not task.done():
                daemon.request_stop(f"flight experiment: crashed into an obstacle at {sim.collision[0]:.1f} s")
                await clock.drive(task.done, sim.now_s + 60.0)
            if not task.done():
                daemon.request_stop(f"flight experiment: {exp.max_episode_s:.0f} s of simulated time")
                await clock.drive(task.done, exp.max_episode_s + 60.0)
            if not task.done():
                task.cancel()
            try:
                result = await task
            except asyncio.CancelledError:
                raise FlightExperimentError(f"episode {motion}/{policy_name}/seed {seed}: the daemon did not stop") from None
            except Exception as exc:  # noqa: BLE001 - StartupError and friends: name the episode
                raise FlightExperimentError(f"episode {motion}/{policy_name}/seed {seed}: {exc}") from exc
        finally:
            inputs.close()
            daemon.planner.close()
            if detector is not None:
                detector.close()

    errors = middle_frame_errors(daemon.decisions, truth, exp.rate_hz, exp.past_frames)
    if errors.size == 0:
        raise FlightExperimentError(
            f"episode {motion_label(motion)}/{policy_name}/seed {seed}: no frame with a full window was captured "
            f"(outcome {result.outcome}, {result.frames_captured} frames; {result.error or 'no error reported'})")
    camera_errors = camera_pose_errors(daemon.decisions, true_cameras)
    chosen = tuple(d.candidate_names[d.chosen_index] if d.chosen_index >= 0 else "" for d in daemon.decisions)
    scores = np.array([np.where(d.valid, d.uncertainty, np.inf) for d in daemon.decisions], dtype=float)
    names = tuple(daemon.decisions[0].candidate_names) if daemon.decisions else ()
    drone = np.array(drone_track).reshape(-1, 3)
    clearance = float(np.maximum(scene.signed_distance(drone), 0.0).min()) if len(drone) and not scene.empty else math.inf
    return EpisodeResult(
        motion=motion_label(motion), policy=policy_name, seed=seed, mean_error_m=float(errors.mean()), errors_m=errors,
        frames_captured=int(result.frames_captured), frames_evaluated=int(errors.size),
        outcome="crashed" if sim.collision is not None else str(result.outcome),
        drone_m=drone, pelvis_m=np.array(pelvis_track).reshape(-1, 3), chosen=chosen,
        sim_time_s=float(sim.now_s), wall_time_s=time.perf_counter() - wall0,
        counters={**result.counters, **(detector.counters() if detector is not None else {})},
        scores=scores, candidate_names=names, camera_errors=camera_errors, obstacles=scene.num_obstacles,
        collisions=int(sim.collision is not None), occluded_fraction=occluded[0] / occluded[1] if occluded[1] else 0.0,
        min_obstacle_distance_m=clearance,
    )


def _episode_hybrid(exp: FlightExperimentSettings, cfg):
    """The episode's :class:`~activemocap.experiments.detector_hybrid.Hybrid` (``detector_hybrid``; "none": the
    detector's observations as they are)."""
    from activemocap.experiments.detector_hybrid import HybridError, hybrid_from_config

    try:
        return hybrid_from_config(exp.detector_hybrid, exp.detector_offsets_file, cfg)
    except (HybridError, ValueError) as exc:
        raise FlightExperimentError(str(exc)) from None


def _episode_detector(exp: FlightExperimentSettings, clip, seed: int, cfg):
    """The episode's :class:`~activemocap.detector_loop.EpisodeDetector` with ``observations = "detector"``, else
    None: the clip's rendered human, the seed's body, a fresh node whose tracker starts from nothing."""
    if exp.observations != "detector":
        return None
    from activemocap.detector_link import DetectorLinkError
    from activemocap.detector_loop import DetectorLoopSettings, EpisodeDetector

    try:
        return EpisodeDetector(clip.joints_m, seed, DetectorLoopSettings.from_config(cfg), name=clip.name)
    except DetectorLinkError as exc:
        raise FlightExperimentError(f"--observations detector: {exc}") from None


def middle_frame_errors(decisions, truth: dict[int, np.ndarray], rate_hz: float, past_frames: int) -> np.ndarray:
    """(F,) MPJPE (m) of each full window's middle frame against ``truth`` (frame id -> (15, 3) joints)."""
    out = []
    for d in decisions:
        fused = d.fused
        if fused.current_index + 1 < past_frames:
            continue
        m = fused.middle_index
        if m > fused.current_index:
            continue
        frame_id = int(round(float(fused.times_s[m]) * rate_hz))
        joints = truth.get(frame_id)
        if joints is None:
            continue
        err = float(np.mean(np.linalg.norm(fused.poses_m[m] - joints, axis=-1)))
        if not math.isfinite(err):
            raise FlightExperimentError(f"frame {frame_id}: the fused middle-frame pose is not finite")
        out.append(err)
    return np.asarray(out, dtype=float)


def camera_pose_errors(decisions, true_cameras: dict) -> np.ndarray:
    """(T_d, 2): for each decision's current frame, |daemon camera - world camera| (m) and the angle between their optical axes (rad)."""
    out = []
    for d in decisions:
        cam = true_cameras.get(d.frame_id)
        if cam is None:
            continue
        w = d.fused.window.camera[d.fused.current_index]
        axis = np.clip(np.dot(w.rotation[:, 2], cam.rotation[:, 2]), -1.0, 1.0)
        out.append((float(np.linalg.norm(w.position_m - cam.position_m)), float(np.arccos(axis))))
    return np.array(out, dtype=float).reshape(-1, 2)


def code_version(root: Path | None = None) -> str:
    """``git describe --always --dirty`` plus a hash of the packages' sources (the tree may be uncommitted)."""
    import hashlib
    import subprocess

    root = root or Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=root, capture_output=True, text=True, timeout=10)
        described = out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        described = "unknown"
    digest = hashlib.sha256()
    for package in ("service", "sim_bridge", "flightmodel", "config"):
        for path in sorted((root / package).rglob("*")):
            if path.suffix in (".py", ".toml") and path.is_file():
                digest.update(str(path.relative_to(root)).encode())
                digest.update(path.read_bytes())
    return f"{described}+src.{digest.hexdigest()[:12]}"


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Set to 1 in the episode workers unless the user set them: the window's small dense solves run
several times faster single-threaded, above all on a shared machine."""


@contextlib.contextmanager
def single_threaded_blas():
    """:data:`BLAS_THREAD_VARIABLES` at 1 unless the user set them, for the worker processes started inside;
    the environment as it was afterwards."""
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARIABLES}
    for k in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _episode_job(job):
    motion, policy, seed, exp, cfg, record_dir, drones = job
    if drones > 1:
        from activemocap.experiments.team_flight import run_team_episode

        return run_team_episode(motion, policy, seed, drones, exp, cfg)
    return run_episode(motion, policy, seed, exp, cfg, record_dir)


def team_combinations(policies, drones) -> list[tuple[int, str]]:
    """The (drones, policy) pairs that fit: the single-drone policies with 1 drone, the team policies with 2 or more."""
    from activemocap.experiments.team_flight import TEAM_POLICIES

    return [(int(n), p) for n in drones for p in policies
            if (int(n) == 1 and p in POLICIES) or (int(n) > 1 and p in TEAM_POLICIES)]


def episode_clip_hash(motion: str, user_cfg, exp: FlightExperimentSettings) -> str:
    """The content hash of the clip an episode of ``motion`` plays (:func:`episode_clip_and_config`'s), for ``--resume``."""
    from activemocap.experiments.sweep import clip_hash

    clip = load_episode_clip(motion, num_frames=int(exp.frames) + 2 * (exp.past_frames + exp.future_frames) + 10,
                             rate_hz=exp.rate_hz, subject_position_m=tuple(user_cfg.get_key("mission.subject_position_m")),
                             heading_rad=float(user_cfg.get_key("sim.subject_heading_rad")))
    return clip_hash(clip.joints_m, clip.times_s)


def plan_episodes(motions, policies, seeds, exp: FlightExperimentSettings, cfg, record_dir=None, drones=(1,)) -> list:
    """The experiment's episodes (:class:`~activemocap.experiments.sweep.Planned`), seed by seed (a cut run has whole
    tables), each keyed by its clip's content, policy, seed, team size and the effective config (``cfg`` and ``exp``)."""
    from dataclasses import asdict

    from activemocap.experiments.sweep import Planned, content_hash, episode_key
    from activemocap.experiments.team_flight import TEAM_POLICIES

    for p in policies:
        if p not in POLICIES + TEAM_POLICIES:
            raise FlightExperimentError(f"--policies: unknown policy {p!r}; choose from {', '.join(POLICIES + TEAM_POLICIES)}")
    if any(int(n) < 1 for n in drones):
        raise FlightExperimentError(f"--drones: every team size must be >= 1, got {list(drones)}")
    pairs = team_combinations(policies, drones)
    if not pairs:
        raise FlightExperimentError("--policies and --drones: no policy fits a team size (single-drone policies fly "
                                    f"with 1 drone; {', '.join(TEAM_POLICIES)} with 2 or more)")
    config_hash = content_hash({"experiment": "flight", "config": cfg.as_dict(), "settings": asdict(exp)})
    clips = {m: episode_clip_hash(m, cfg, exp) for m in dict.fromkeys(motions)}
    record = None if record_dir is None else str(record_dir)
    return [Planned(episode_key(clips[m], p, int(s), config_hash, int(n)),
                    f"{motion_label(m)}/{p}{f'/{n} drones' if n > 1 else ''}/seed {int(s)}",
                    (m, p, int(s), exp, cfg, record, int(n)))
            for s in seeds for m in motions for n, p in pairs]


def run_experiment(motions, policies, seeds, exp: FlightExperimentSettings, cfg=None, progress: bool = True,
                   on_change=None, jobs: int = 1, record_dir: str | Path | None = None,
                   drones=(1,), resume: dict | None = None, executor=None):
    """Every (motion, policy, seed) episode (:func:`plan_episodes`) but those ``resume`` holds (``{key: document}``),
    on ``executor`` (default: ``jobs`` worker processes, fresh interpreters with single-threaded BLAS);
    ``on_change(state)`` after each. Returns the :class:`~activemocap.experiments.sweep.SweepState`; a signal
    raises :class:`~activemocap.experiments.sweep.SweepStopped` with every finished episode kept in ``on_change``.
    ``record_dir``: one MCAP recording per episode there (:func:`run_episode`; single drones only).
    ``drones``: team sizes; the single-drone policies fly with 1, the team ones
    (:data:`~activemocap.experiments.team_flight.TEAM_POLICIES`) with each size of 2 or more."""
    import config as config_mod
    from activemocap.experiments.sweep import LocalExecutor, SweepProgress, run_sweep

    cfg = cfg if cfg is not None else config_mod.load()
    if int(jobs) < 1:
        raise FlightExperimentError(f"--jobs: must be >= 1, got {jobs}")
    planned = plan_episodes(motions, policies, seeds, exp, cfg, record_dir, drones)
    with single_threaded_blas():
        return run_sweep(planned, _episode_job, executor or LocalExecutor(int(jobs)), to_doc=episode_document,
                         from_doc=lambda doc: results_from_json({"episodes": [doc]})[0], on_change=on_change,
                         resume=resume, progress=SweepProgress("flight", enabled=progress))


def episode_document(result: EpisodeResult, key: str) -> dict:
    """An episode's entry in results.json: its key (``--resume``) and :meth:`EpisodeResult.as_json`."""
    return {"key": key, **result.as_json()}


# --- tables --------------------------------------------------------------------------------------

def summarise(results: list[EpisodeResult]) -> dict[str, dict[str, Cell]]:
    """{policy: {motion: Cell}} of the single-drone episodes, plus a ``rotation`` row pooling rotation-cw and
    rotation-ccw (the paper's Table 2) where both ran."""
    from activemocap.experiments.tables import summary_table

    singles = [r for r in results if r.drones == 1]
    both = {"rotation-cw", "rotation-ccw"} <= {r.policy for r in singles}
    entries = [(r.policy, r.motion, r.seed, r.mean_error_m) for r in singles]
    entries += [("rotation", r.motion, r.seed, r.mean_error_m) for r in singles if both and r.policy.startswith("rotation-")]
    return summary_table(entries)


ROW_NAMES = {"active": "Ours (Active)", "rotation": "Constant rotation (CW + CCW)", "rotation-cw": "Constant rotation (CW)",
             "rotation-ccw": "Constant rotation (CCW)", "random": "Random", "angle": "Constant angle",
             "active-uniform": "Active w/o flight model (uniform)"}


def markdown_table(summary: dict[str, dict[str, Cell]], motions: list[str], rows: list[str], title: str) -> str:
    """A markdown table (:func:`activemocap.experiments.tables.markdown_table`): the rows of ``rows`` that ran, the
    motions that ran, a Total over the motions with two or more; "" when none of ``rows`` ran."""
    return _markdown_table(summary, motions, rows, title, ROW_NAMES)


def team_summary(results: list[EpisodeResult]) -> dict[str, dict[str, Cell]]:
    """{row: {motion: Cell}} for the team table: ``active x1`` (the single drone) and ``<team policy> xN``."""
    from activemocap.experiments.tables import summary_table

    return summary_table((f"{r.policy} x{r.drones}", r.motion, r.seed, r.mean_error_m)
                         for r in results if r.drones > 1 or r.policy == "active")


def team_markdown(results: list[EpisodeResult]) -> str:
    """The team table (rows by team size, then policy), or "" without team episodes."""
    from activemocap.experiments.team_flight import TEAM_POLICIES

    teams = [r for r in results if r.drones > 1]
    if not teams:
        return ""
    motions = list(dict.fromkeys(r.motion for r in results))
    sizes = sorted({r.drones for r in teams})
    rows = ["active x1"] + [f"{p} x{n}" for n in sizes for p in TEAM_POLICIES]
    summary = team_summary(results)
    seps = [r.min_separation_m for r in teams]
    near = [r.min_distance_m for r in teams]
    return "\n".join([
        markdown_table(summary, motions, rows, "Teams: N drones, one subject"),
        "Team error: each member's middle-frame MPJPE over its own fused windows, averaged over the episode, then "
        "the mean over the members; `active x1` is the single-drone active policy. Formations fuse every member's "
        "views and fly a fixed orbit; independent members fly the single-drone active policy and share nothing but "
        f"the separation. Smallest true distance between two members in the air, both daemons running, over every "
        f"team episode: {min(seps):.2f} m ({min(near):.2f} m counting members whose daemon had finished).", ""])


def scene_markdown(results: list[EpisodeResult]) -> str:
    """Per policy and motion over the episodes flown among obstacles: the collisions, the episodes, the mean fraction
    of the capture-phase joint-frames an obstacle hid, and the vehicle's smallest distance to an obstacle."""
    rows = ["| Policy | Motion | Episodes | Collisions | Occluded joint-frames | Closest to an obstacle (m) | MPJPE (m) |",
            "|---|---|---|---|---|---|---|"]
    groups: dict[tuple[str, str], list[EpisodeResult]] = {}
    for r in results:
        if r.obstacles and r.drones == 1:
            groups.setdefault((r.policy, r.motion), []).append(r)
    for (policy, motion), group in groups.items():
        rows.append(f"| {policy} | {motion} | {len(group)} | {sum(r.collisions for r in group)} | "
                    f"{np.mean([r.occluded_fraction for r in group]):.3f} | {min(r.min_obstacle_distance_m for r in group):.2f} | "
                    f"{np.mean([r.mean_error_m for r in group]):.3f} |")
    count = max(r.obstacles for r in results)
    return "\n".join([f"### Among obstacles ({count} in the scene)", "", *rows, ""])


def tables_markdown(results: list[EpisodeResult], settings: dict) -> str:
    """The markdown report: Table 2, the CW/CCW table (both directions ran) and the flight-model ablation
    (active-uniform ran), each with the rows and motions that ran; ``settings["episodes_planned"]`` and friends
    (:meth:`~activemocap.experiments.sweep.SweepState.completeness`) say how many of the planned episodes it holds."""
    summary = summarise(results)
    motions = list(dict.fromkeys(r.motion for r in results))
    seeds = sorted({r.seed for r in results})
    ran = {r.policy for r in results if r.drones == 1}
    rotation = ["rotation"] if {"rotation-cw", "rotation-ccw"} <= ran else ["rotation-cw", "rotation-ccw"]
    done = int(settings.get("episodes_finished", len(results)))
    note = completeness_line(done, int(settings.get("episodes_planned", done)), int(settings.get("episodes_failed", 0)),
                             int(settings.get("episodes_resumed", 0)))
    parts = [
        "# Flight experiment (paper Table 2 and supplementary tables)", "",
        *([note, ""] if note else []),
        (f"Middle-frame MPJPE, metres, mean ± std over {len(seeds)} seed(s) ({', '.join(map(str, seeds))}; one seed: "
         f"the mean alone), {len(results)} episodes. " if results else "No episode finished. ") +
        f"{settings.get('frames')} frames at {settings.get('rate_hz')} Hz, radius {settings.get('radius_m')} m, "
        f"top speed {settings.get('top_speed_m_s')} m/s, window k={settings.get('past_frames')} + M={settings.get('future_frames')}; "
        f"code {settings.get('code_version', 'unknown')}.", "",
        markdown_table(summary, motions, ["active", *rotation, "random", "angle"], "Table 2: policies") or None,
        markdown_table(summary, motions, ["active", "rotation-cw", "rotation-ccw"], "Constant rotation by direction")
        if {"rotation-cw", "rotation-ccw"} <= ran else None,
        markdown_table(summary, motions, ["active", "active-uniform"], "Ablation: active with and without the flight model")
        if "active-uniform" in ran else None,
        *([team_markdown(results)] if any(r.drones > 1 for r in results) else []),
        *([scene_markdown(results)] if any(r.obstacles for r in results) else []),
        "Paper (AirSim, noisy ground truth), walk/dance/run: active 0.26/0.22/0.44, constant rotation 0.28/0.21/0.41, "
        "random 0.60/0.44/0.81, constant angle 0.41/0.63/1.26 m; ablation total 0.18 (with) vs 0.45 (without).", "",
    ]
    return "\n".join(p for p in parts if p is not None)


# --- outputs -------------------------------------------------------------------------------------

def settings_record(exp: FlightExperimentSettings, motions, policies, seeds, cfg_source: str, drones=(1,)) -> dict:
    """What results.json records about the run: the settings, the config file and the code version."""
    from dataclasses import asdict

    out = {**asdict(exp), "motions": [str(m) for m in motions], "policies": list(policies), "seeds": [int(s) for s in seeds],
           "config": cfg_source, "code_version": code_version(),
           "metric": "middle-frame MPJPE (m) of each full fusion window, averaged over the episode's frames"}
    if any(int(n) > 1 for n in drones):
        out["drones"] = [int(n) for n in drones]
        out["team_metric"] = ("the mean over the members of each member's episode error (its own fused windows, the metric "
                              "above); member_errors_m lists them")
    return out


def write_outputs(out_dir: str | Path, results: list[EpisodeResult], settings: dict, plots: bool = True, *,
                  docs: list[dict] | None = None, completeness: dict | None = None, failures=()) -> dict[str, Path]:
    """results.json, tables.md and (``plots``) the trajectory PNGs under ``out_dir``, each written atomically.

    ``docs``: the episodes' results.json entries (default :meth:`EpisodeResult.as_json`; those of resumed episodes are
    kept as read); ``completeness``: ``complete`` and the episode counts
    (:meth:`~activemocap.experiments.sweep.SweepState.completeness`; default: complete); ``failures``: the episodes that failed.
    """
    import json

    from flightmodel.params import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    completeness = completeness or {"complete": True, "episodes_finished": len(results), "episodes_planned": len(results),
                                    "episodes_failed": 0, "episodes_resumed": 0}
    settings = {**settings, **completeness}
    summary = summarise(results)
    doc = {
        "complete": bool(completeness["complete"]),
        "settings": settings,
        "episodes": docs if docs is not None else [r.as_json() for r in results],
        "failed": list(failures),
        "summary": {p: {m: {"mean_m": c.mean_m, "std_m": c.std_m, "n": c.n} for m, c in row.items()} for p, row in summary.items()},
    }
    if any(r.drones > 1 for r in results):
        doc["team_summary"] = {p: {m: {"mean_m": c.mean_m, "std_m": c.std_m, "n": c.n} for m, c in row.items()}
                               for p, row in team_summary(results).items()}
    paths = {"results": out / "results.json", "tables": out / "tables.md"}
    atomic_write_text(paths["results"], json.dumps(doc, indent=1) + "\n")
    atomic_write_text(paths["tables"], tables_markdown(results, settings))
    singles = [r for r in results if r.drones == 1]
    if plots and singles:
        from activemocap.experiments.flight_plots import plot_trajectories

        for i, p in enumerate(plot_trajectories(singles, out)):
            paths[f"plot{i}"] = p
    return paths


def results_from_json(doc: dict) -> list[EpisodeResult]:
    """The episodes of a results.json document (``json.load``-ed) as records, to re-tabulate or merge runs."""
    out = []
    for e in doc.get("episodes", []):
        chosen = tuple(name for name, count in e.get("chosen_counts", {}).items() for _ in range(int(count)))
        out.append(EpisodeResult(
            motion=e["motion"], policy=e["policy"], seed=int(e["seed"]), mean_error_m=float(e["mean_error_m"]),
            errors_m=np.asarray(e["errors_m"], dtype=float), frames_captured=int(e["frames_captured"]),
            frames_evaluated=int(e["frames_evaluated"]), outcome=e["outcome"],
            drone_m=np.asarray(e["trajectory"]["drone_m"], dtype=float).reshape(-1, 3),
            pelvis_m=np.asarray(e["trajectory"]["pelvis_m"], dtype=float).reshape(-1, 3), chosen=chosen,
            sim_time_s=float(e["sim_time_s"]), wall_time_s=float(e["wall_time_s"]), counters=dict(e.get("counters", {})),
            drones=int(e.get("drones", 1)), member_errors_m=tuple(float(x) for x in e.get("member_errors_m", ())),
            min_separation_m=float(e.get("min_separation_m", math.inf)),
            min_distance_m=float(e.get("min_distance_m", math.inf)), obstacles=int(e.get("obstacles", 0)),
            collisions=int(e.get("collisions", 0)), occluded_fraction=float(e.get("occluded_fraction", 0.0)),
            min_obstacle_distance_m=float(e.get("min_obstacle_distance_m", math.inf))))
    return out
