"""The per-frame capture pipeline, pure: fuse -> forecast -> candidates -> score -> choose -> velocity + yaw.

No I/O, no clock, no globals: :meth:`CapturePipeline.step` takes one observation (its camera
pose already from the vehicle's telemetry) and the vehicle's kinematics at the frame, and
returns a :class:`Decision`. The real-time daemon runs it in a worker thread; a lockstep
experiment calls it directly, so both fly the same code.

Stages:

1. :class:`service.fusion.fuser.PoseFuser` (sliding-window MAP with the calibrated bones).
2. :func:`service.planning.forecast.forecast_poses`: M future poses from the observed MAP poses.
3. :func:`flightmodel.candidates.flight_candidates`: the 9 directions on the sphere of the
   target radius around the pelvis, each rolled out N steps with the flight model.
4. :func:`service.planning.uncertainty.score_candidates`: Hessian-trace uncertainty of the
   window if the next frames were taken from each candidate's predicted cameras.
5. The policy picks one valid candidate (kinematically valid, the forecast subject in view, and
   with ``framing_hold_s`` the framing kept if the drone stopped after it (a fixed camera, or a gimbal
   aimed within its limits): :mod:`service.planning.framing`; in a team, clear of the other members' predicted paths by
   ``min_separation_m``: :mod:`service.planning.separation`; with a scene, its whole predicted path
   ``obstacle_margin_m`` from every obstacle: :mod:`service.planning.obstacles`); its commanded velocity and the yaw
   towards the predicted pelvis are the decision.

Rates: the fuser takes every frame (a detector runs at up to 30 Hz); stages 2-5 run once per
control step of the flight model (``FlightModelParams.dt_s``, 0.2 s: 5 Hz), on the fused window
taken at that step (every r-th frame back from the newest, r = control step / frame interval), so
the forecast frames fall on the candidates' predicted steps and a decision costs what it costs at
5 Hz. The frames in between return the last plan with the new fused pose (``Decision.planned``
False).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from flightmodel.braking import braking_paths
from flightmodel.candidates import CANDIDATE_NAMES, CandidateSettings, flight_candidates
from flightmodel.params import FlightModelParams
from core.camera import camera_pose_from_drone
from service.fusion.fuser import FuserSettings, FusionResult, PoseFuser
from service.fusion.window import WindowData
from core.observation import Observation
from core.scene import Scene
from service.planning.forecast import ForecastSettings, forecast_poses
from service.planning.clearance import closest_approach, subject_carried_on
from service.planning.framing import framed_for_s
from service.planning.obstacles import clear_candidates
from service.planning.separation import MemberTracks, separated_candidates
from service.planning.uncertainty import PlannedViews, UncertaintySettings, planning_window, score_candidates
from core.skeleton import PELVIS

CLEARANCE_TIE_M = 0.25
"""Where no candidate keeps ``planning.subject_clearance_m`` from the forecast subject, those within this
of the best closest approach stay valid, metres."""

# A standing subject (15, 3) relative to the pelvis, NED, facing north-west-ish: only to exercise the code once.
_STANDING_M = np.array([
    [0.0, 0.0, -0.75], [0.0, 0.0, -0.5], [0.0, 0.18, -0.5], [0.02, 0.2, -0.21], [0.04, 0.2, 0.05],
    [0.0, -0.18, -0.5], [0.02, -0.2, -0.21], [0.04, -0.2, 0.05], [0.0, 0.1, 0.0], [0.02, 0.1, 0.43],
    [0.0, 0.1, 0.85], [0.0, -0.1, 0.0], [0.02, -0.1, 0.43], [0.0, -0.1, 0.85], [0.0, 0.0, 0.0],
])


@dataclass(frozen=True)
class Kinematics:
    """The vehicle at the frame: ``position_m``, ``velocity_m_s``, ``prev_accel_m_s2`` (3,) NED; ``yaw_rad``; ``home_m`` (3,)."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    prev_accel_m_s2: np.ndarray
    yaw_rad: float
    home_m: np.ndarray


@dataclass(frozen=True)
class Decision:
    """One frame's result.

    * ``fused``: the fusion window; ``pose_m`` (15, 3) the current fused pose; ``pelvis_m`` (3,);
      ``predicted_pelvis_m`` (N, 3) at the next N control steps.
    * ``candidate_names`` (C,), ``positions_m`` (C, N, 3), ``uncertainty`` (C,), ``valid`` (C,):
      every candidate; ``chosen_index`` (-1: none valid, hover).
    * ``velocity_m_s`` (3,) NED and ``yaw_rad``: the command; ``gimbal_pitch_rad``: to aim at the pelvis.
    * ``timings_ms``: wall time per stage and in all (``total``); ``cpu``: the step's CPU time on its
      thread (single-threaded compute: what the step costs on a core of its own, however loaded the machine).
    """

    frame_id: int
    timestamp_s: float
    fused: FusionResult = field(repr=False)
    pose_m: np.ndarray
    pelvis_m: np.ndarray
    predicted_pelvis_m: np.ndarray
    candidate_names: tuple[str, ...]
    positions_m: np.ndarray
    uncertainty: np.ndarray
    valid: np.ndarray
    chosen_index: int
    velocity_m_s: np.ndarray
    yaw_rad: float
    gimbal_pitch_rad: float
    policy: str
    timings_ms: dict
    planned: bool = True
    """False: a frame between two control steps, fused only (the candidates and the command are the last plan's)."""


@dataclass(frozen=True)
class TeamStep:
    """What a team gives one capture step (small: it travels to the worker with the step), in the local frame.

    * ``views``: the other members' observations that arrived since the last step, each with its own camera.
    * ``tracks``: the other active members' paths (:class:`~service.planning.separation.MemberTracks`; a
      stale plan is a held position), for the candidates' separation and, with ``plan_together``, their
      planned views of the future frames in the decision Hessian.
    * ``parked``: the ids in ``tracks`` of members that have finished (their daemons announced it): kept
      clear of where they were last heard, never counted as cameras in the decision.
    """

    views: tuple[Observation, ...] = ()
    tracks: MemberTracks = field(default_factory=MemberTracks.empty)
    plan_together: bool = False
    parked: tuple[str, ...] = ()


@dataclass(frozen=True)
class PipelineSettings:
    fuser: FuserSettings = FuserSettings()
    forecast: ForecastSettings = ForecastSettings()
    uncertainty: UncertaintySettings = UncertaintySettings()
    candidates: CandidateSettings = CandidateSettings()
    offset_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fixed_pitch_rad: float | None = -0.1
    """Camera pitch of the candidate cameras when there is no gimbal; None: each candidate's aimed pitch."""
    gimbal_pitch_limits_rad: tuple[float, float] = (-1.5708, 0.5236)
    """The gimbal's pitch range (config ``camera.gimbal_pitch_limits_rad``), radians (min, max): an aimed pitch,
    the candidates' and the command's, is clamped to it, so the candidates are scored and framed with the pitch
    the camera will have."""
    clearance_horizon_s: float = 0.0
    """How long after a candidate's last step the ``subject_clearance_m`` still holds, along its braking path (config
    ``planning.clearance_horizon_s``; :mod:`service.planning.clearance`), seconds; 0 = the candidates' own steps only."""
    min_separation_m: float = 3.0
    """From the other team members' predicted paths (config ``team.min_separation_m``); used only when given members."""
    scene: Scene | None = None
    """The obstacles (config ``[scene]``); None or empty: an open field."""
    obstacle_margin_m: float = 1.0
    """From every obstacle along a candidate's path (config ``safety.obstacle_margin_m``); used only with a scene."""

    def __post_init__(self) -> None:
        lo, hi = (float(x) for x in self.gimbal_pitch_limits_rad)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"pipeline: gimbal_pitch_limits_rad must be finite (min, max) with min < max, got {self.gimbal_pitch_limits_rad!r}")
        if not (math.isfinite(self.clearance_horizon_s) and self.clearance_horizon_s >= 0):
            raise ValueError(f"pipeline: clearance_horizon_s must be finite and >= 0, got {self.clearance_horizon_s!r}")

    def with_calibrated_ground(self, still_pose_m) -> tuple["PipelineSettings", str]:
        """The fusion's and the decision's ground contact from a calibration's still pose
        (:meth:`service.fusion.ground.GroundSettings.calibrated`), and the sentence that says what was done."""
        ground, note = self.fuser.ground.calibrated(still_pose_m)
        if ground is self.fuser.ground:
            return self, note
        fuser = dataclasses.replace(self.fuser, ground=ground)
        uncertainty = dataclasses.replace(self.uncertainty, contact_d_m=ground.ankle_d_m)
        return dataclasses.replace(self, fuser=fuser, uncertainty=uncertainty), note


def observed_window(result: FusionResult, stride: int = 1) -> tuple[WindowData, np.ndarray]:
    """The observed frames of a fusion window and their MAP poses (n, 15, 3): every ``stride``-th frame
    back from the newest (all k with stride 1), with the other members' views of those frames."""
    w = result.window
    k = result.current_index + 1
    sl = slice((k - 1) % stride, k, stride)
    if w.extra_views is not None:
        return w.frames(sl), result.poses_m[sl]
    data = WindowData(
        keypoints_px=w.keypoints_px[sl], confidence=w.confidence[sl], lift_world_m=w.lift_world_m[sl],
        lift_confidence=w.lift_confidence[sl], camera=w.camera[sl], intrinsics=w.intrinsics,
        bone_lengths_m=w.bone_lengths_m, observed=w.observed[sl], times_s=w.times_s[sl],
    )
    return data, result.poses_m[sl]


class CapturePipeline:
    """Holds the fuser, the flight-model parameters and a :mod:`service.planning.policy` policy."""

    def __init__(self, bone_lengths_m, policy, flight_params: FlightModelParams, settings: PipelineSettings = PipelineSettings()):
        self.settings = settings
        self.bone_lengths_m = np.asarray(bone_lengths_m, dtype=float)
        self.fuser = PoseFuser(self.bone_lengths_m, settings.fuser)
        self.policy = policy
        self.flight_params = flight_params
        self._started = False
        self._last_plan: Decision | None = None
        self._radius_m = float(settings.candidates.radius_m)
        """The sphere the drone flies on: the configured radius until a distance candidate moves it."""

    def set_flight_params(self, params: FlightModelParams) -> None:
        self.flight_params = params

    def _choose(self, cands, cameras, valid, scores, drone_m, pelvis_m) -> int:
        """The policy's pick (:mod:`service.planning.policy` contract), or -1 when no candidate is valid."""
        from service.planning.policy import Candidates, DecisionContext, NoValidCandidate, bearing_around

        first = np.asarray(cands.positions_m)[:, 0, :]
        current = float(bearing_around(pelvis_m, drone_m))
        if not self._started:
            self.policy.reset(current)
            self._started = True
        context = DecisionContext(Candidates(first, cameras, valid, bearing_around(pelvis_m, first)), current,
                                  uncertainty=scores)
        try:
            return int(self.policy.choose(context))
        except NoValidCandidate:
            return -1

    def reset(self) -> None:
        """Forget the fused window and the last plan (a new capture)."""
        self.fuser.reset()
        self._last_plan = None
        self._radius_m = float(self.settings.candidates.radius_m)

    def _forecast_velocity(self, past_poses: np.ndarray, future: np.ndarray) -> np.ndarray:
        """The pelvis velocity (3,) NED m/s at the end of the forecast (control steps of dt_s)."""
        track = np.concatenate([past_poses[-1:, PELVIS], future[:, PELVIS]])
        return (track[-1] - track[-2]) / self.flight_params.dt_s

    def _plan_due(self, fused: FusionResult, timestamp_s: float) -> tuple[bool, int]:
        """Whether this frame starts a control step, and the stride that samples the window at that step."""
        frame_dt = fused.window.frame_interval_s if fused.current_index > 0 else self.flight_params.dt_s
        stride = max(1, int(round(self.flight_params.dt_s / frame_dt)))
        last = self._last_plan
        if last is None:
            return True, stride
        elapsed = timestamp_s - last.timestamp_s
        # Plan at every control step; and whenever the clock of the frames jumped back (a vehicle link
        # that came back with another time base): a plan is never carried over a time it did not see.
        return not 0.0 <= elapsed < self.flight_params.dt_s - 0.5 * frame_dt, stride

    def _planned_views(self, tracks: MemberTracks, times_s: np.ndarray, future: np.ndarray, intrinsics) -> PlannedViews | None:
        """The other members' cameras at the future frames ``times_s`` (N,): each at its planned (or held)
        position, facing the forecast pelvis ``future`` (N, 15, 3) with this drone's camera model."""
        if not len(tracks):
            return None
        s = self.settings
        positions = tracks.at(times_s)  # (K, N, 3)
        d = future[None, :, PELVIS] - positions
        yaw = np.arctan2(d[..., 1], d[..., 0])
        pitch = (np.clip(np.arctan2(-d[..., 2], np.hypot(d[..., 0], d[..., 1])), *s.gimbal_pitch_limits_rad)
                 if s.fixed_pitch_rad is None else np.full(yaw.shape, s.fixed_pitch_rad))
        return PlannedViews.from_plans(camera_pose_from_drone(positions, yaw, pitch, s.offset_body_m), intrinsics)

    def step(self, observation: Observation, kin: Kinematics, others: MemberTracks | None = None,
             team: TeamStep | None = None) -> Decision:
        """One frame. ``others``: the other team members' paths on the frames' clock (None or empty: one drone);
        the candidates that would come within ``min_separation_m`` of them are not chosen, even when that
        leaves none (then the drone hovers, and the safety envelope keeps it clear). ``team``: a team's
        inputs (:class:`TeamStep`; its tracks replace ``others``): the others' views go into the fusion,
        and with ``plan_together`` their planned views into every candidate's score."""
        s = self.settings
        t0, cpu0 = time.perf_counter(), time.thread_time()
        planned_tracks = None
        if team is not None:
            others = team.tracks
            if team.views:
                self.fuser.add_views(list(team.views))
            filming = team.tracks.without(team.parked)
            if team.plan_together and len(filming):
                planned_tracks = filming
        fused = self.fuser.update(observation)
        t1 = time.perf_counter()
        due, stride = self._plan_due(fused, observation.timestamp_s)
        if not due:
            last = self._last_plan
            return dataclasses.replace(
                last, frame_id=observation.frame_id, timestamp_s=observation.timestamp_s, fused=fused,
                pose_m=fused.current_pose_m.copy(), pelvis_m=fused.current_pose_m[PELVIS].copy(), planned=False,
                timings_ms={"fuse": 1e3 * (t1 - t0), "forecast": 0.0, "score": 0.0, "choose": 0.0, "total": 1e3 * (t1 - t0),
                            "cpu": 1e3 * (time.thread_time() - cpu0)},
            )
        past, past_poses = observed_window(fused, stride)
        steps = s.candidates.steps
        future = forecast_poses(past_poses, self.bone_lengths_m, steps, s.forecast)
        pelvis = fused.current_pose_m[PELVIS]
        predicted_pelvis = future[:, PELVIS]
        t2 = time.perf_counter()
        cands = flight_candidates(kin.position_m, kin.velocity_m_s, kin.prev_accel_m_s2, pelvis, self.flight_params,
                                  s.candidates, predicted_pelvis_m=predicted_pelvis, radius_m=self._radius_m)
        aimed = np.clip(cands.pitch_rad, *s.gimbal_pitch_limits_rad)  # (C, N): what a gimbal can give
        pitch = aimed if s.fixed_pitch_rad is None else np.full_like(cands.yaw_rad, s.fixed_pitch_rad)
        cameras = camera_pose_from_drone(cands.positions_m, cands.yaw_rad, pitch, s.offset_body_m)
        window = planning_window(past, past_poses, future)
        planned = None
        if planned_tracks is not None:
            planned = self._planned_views(planned_tracks, np.asarray(window.future_times_s), future, window.past.intrinsics)
        scored = (score_candidates(window, cameras, s.uncertainty) if planned is None
                  else score_candidates(window, cameras, s.uncertainty, planned_views=planned))
        valid = np.asarray(cands.valid, bool) & np.asarray(scored.visible, bool)
        if s.uncertainty.framing_hold_s > 0 and valid.any():
            # Those that keep the subject framed longest if the drone stopped after them: all that
            # hold framing_hold_s, or where none does, the ones that come closest.
            framed = framed_for_s(cands.positions_m[:, -1], future[-1], self._forecast_velocity(past_poses, future),
                                  s.fixed_pitch_rad, window.past.intrinsics, s.uncertainty.visibility_margin_px,
                                  s.uncertainty.framing_hold_s, s.offset_body_m, pitch_limits_rad=s.gimbal_pitch_limits_rad)
            valid &= framed >= framed[valid].max()
        if not valid.any():
            valid = np.asarray(cands.valid, bool).copy()
        if s.uncertainty.subject_clearance_m > 0:
            # Keep the forecast subject at a distance, whether it is in view or not, over the candidates'
            # steps and (clearance_horizon_s) the braking path after them: those that keep the clearance,
            # or where none does (a runner closing in faster than any candidate escapes), those within
            # CLEARANCE_TIE_M of the largest closest approach.
            braking = after = None
            if s.clearance_horizon_s > 0:
                braking = braking_paths(self.flight_params, kin.position_m, kin.velocity_m_s, kin.prev_accel_m_s2,
                                        cands.commanded_velocity_m_s, cands.positions_m, s.clearance_horizon_s)
                after = subject_carried_on(predicted_pelvis[-1], self._forecast_velocity(past_poses, future),
                                           braking.shape[1], self.flight_params.dt_s)
            closest = closest_approach(kin.position_m - pelvis, cands.positions_m, predicted_pelvis, braking, after)
            valid &= closest >= min(s.uncertainty.subject_clearance_m, closest[valid].max() - CLEARANCE_TIE_M)
        if not getattr(self.policy, "needs_uncertainty", False):  # the fixed policies fly the paper's fixed sphere
            valid[len(CANDIDATE_NAMES):] = False
        if others is not None and len(others):
            times = observation.timestamp_s + self.flight_params.dt_s * np.arange(1, steps + 1)
            now = others.at([observation.timestamp_s])[:, 0]
            valid &= separated_candidates(cands.positions_m, others.at(times), s.min_separation_m, kin.position_m, now)
        if s.scene is not None and not s.scene.empty:
            valid &= clear_candidates(cands.positions_m, s.scene, s.obstacle_margin_m, kin.position_m)
        t3 = time.perf_counter()
        chosen = self._choose(cands, cameras, valid, np.asarray(scored.scores, float), kin.position_m, pelvis)
        if chosen >= 0:
            self._radius_m = float(cands.radius_m[chosen])
            velocity = np.array(cands.commanded_velocity_m_s[chosen], dtype=float)
            yaw = float(cands.yaw_rad[chosen, 0])
            gimbal = float(aimed[chosen, 0])
        else:
            velocity = np.zeros(3)
            d = pelvis - kin.position_m
            yaw = float(np.arctan2(d[1], d[0]))
            gimbal = float(np.clip(np.arctan2(-d[2], np.hypot(d[0], d[1])), *s.gimbal_pitch_limits_rad))
        t4 = time.perf_counter()
        self._last_plan = Decision(
            frame_id=observation.frame_id, timestamp_s=observation.timestamp_s, fused=fused,
            pose_m=fused.current_pose_m.copy(), pelvis_m=pelvis.copy(), predicted_pelvis_m=predicted_pelvis.copy(),
            candidate_names=tuple(cands.names), positions_m=np.array(cands.positions_m), uncertainty=np.asarray(scored.scores, float),
            valid=valid, chosen_index=chosen, velocity_m_s=velocity, yaw_rad=yaw, gimbal_pitch_rad=gimbal,
            policy=getattr(self.policy, "name", type(self.policy).__name__),
            timings_ms={"fuse": 1e3 * (t1 - t0), "forecast": 1e3 * (t2 - t1), "score": 1e3 * (t3 - t2),
                        "choose": 1e3 * (t4 - t3), "total": 1e3 * (t4 - t0), "cpu": 1e3 * (time.thread_time() - cpu0)},
        )
        return self._last_plan


def warm_up(pipeline: "CapturePipeline", frames: int = 4) -> float:
    """Run ``frames`` synthetic frames through ``pipeline`` (then reset it) so lazy imports and caches
    are paid before the flight, not while the event loop must stream setpoints. Returns the seconds it took."""
    from core.camera import Intrinsics, camera_pose_from_drone, project, world_to_camera
    from core.observation import Observation

    start = time.perf_counter()
    intrinsics = Intrinsics()
    pelvis = np.array([7.0, 0.0, -0.95])
    for k in range(frames):
        drone = np.array([0.0, 0.3 * k, -2.0])
        yaw = float(np.arctan2(pelvis[1] - drone[1], pelvis[0] - drone[0]))
        camera = camera_pose_from_drone(drone, yaw, -0.1)
        joints = pelvis + _STANDING_M + np.array([0.05 * k, 0.0, 0.0])
        obs = Observation(timestamp_s=0.2 * k, keypoints_px=project(joints, camera, intrinsics), confidence=np.ones(15),
                          lift_m=world_to_camera(joints - joints[PELVIS] + camera.position_m, camera), camera=camera,
                          intrinsics=intrinsics, frame_id=k)
        pipeline.step(obs, Kinematics(drone, np.zeros(3), np.zeros(3), yaw, np.zeros(3)))
    pipeline.reset()
    return time.perf_counter() - start
