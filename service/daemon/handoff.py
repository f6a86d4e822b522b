"""The planner hand-off: what the daemon does with each posed observation.

While calibrating, the observation joins the calibration frames and the calibration-phase fusion
updates the subject estimate. While capturing, it goes to the capture pipeline with the vehicle's
kinematics; a planned decision becomes the streamer's command at once (and the gimbal's pitch),
its control step goes to the refit's step buffer, and the fused pose, the plan and the window are
published. A frame between two control steps is fused and published only: the command stands.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

import numpy as np

from service.daemon.capture import Decision, Kinematics
from service.daemon.mission import State
from service.daemon.setpoints import Command

log = logging.getLogger("activemocap.daemon")

FRAMES_REMEMBERED = 10000
"""Planner timings kept for the latency figures, frames (the oldest are forgotten first)."""


class PlannerUnavailable(RuntimeError):
    """The planner's worker could not start: the flight cannot go on past its take-off."""


@dataclass(frozen=True)
class SubjectTrack:
    """The subject as the newest planned decision saw it: ``pose_m`` (15, 3) NED m at ``time_s`` (s) and
    the forecast pelvis velocity ``velocity_m_s`` (3,) NED m/s."""

    time_s: float
    pose_m: np.ndarray
    velocity_m_s: np.ndarray

    def pose_at(self, time_s: float, max_extrapolation_s: float) -> np.ndarray:
        """The pose (15, 3) carried on horizontally at the forecast velocity to ``time_s``, at most ``max_extrapolation_s`` on."""
        dt = min(max(time_s - self.time_s, 0.0), max_extrapolation_s)
        return self.pose_m + dt * self.velocity_m_s * np.array([1.0, 1.0, 0.0])


class PlannerHandoff:
    """``planner``: the worker backend; ``params()``: the flight-model parameters to plan with now;
    ``publish(key, msg)``: the daemon's output port; ``intake``: the :class:`~service.daemon.intake.ObservationIntake`
    (its camera pitch follows the gimbal); ``flight_log``: the :class:`~service.daemon.flightlog.FlightLog`
    (its step buffer gets each control step); ``capture_frames``: the capture's target (``mission.capture_frames``,
    0 = until stopped), past which no frame is captured."""

    def __init__(self, mission, planner, vehicle, clock, streamer, *, params, publish, intake, flight_log, counters, warn,
                 keep_decisions: bool = False, team=None, capture_frames: int = 0):
        self.mission = mission
        self.planner = planner
        self.vehicle = vehicle
        self.clock = clock
        self.streamer = streamer
        self._params = params
        self._publish = publish
        self.intake = intake
        self.flight_log = flight_log
        self.counters = counters
        self._warn = warn
        self.keep_decisions = keep_decisions
        self.capture_frames = capture_frames
        self.team = team
        """A team: a zero-argument callable giving the :class:`~service.daemon.teamlink.TeamLink` up to date
        (its port polled), whose inputs go with each step and which makes this drone's plan for the others."""
        self.gimbal = False
        """Whether a gimbal aims the camera (each decision's pitch is commanded to it)."""
        self.capture_ready = False
        self.calibration_observations: list = []
        self.subject_m: np.ndarray | None = None
        """The newest fused pelvis (3,) NED m, or None before the first fusion."""
        self.subject_track: SubjectTrack | None = None
        """The newest planned decision's pose and forecast velocity (None before the first plan)."""
        self.frames_captured = 0
        self.decisions: list[Decision] = []
        self.last_plan_s: float | None = None
        self.planner_failed = False
        self.command_frames: dict[int, int] = {}
        """Per streamer command id: the frame whose decision it is."""
        self.frame_planner_s: dict[int, tuple[float, float, float]] = {}
        """Per captured frame: (handed to the planner, its decision back, the pipeline's own compute), seconds."""
        self._prev_velocity: tuple[float, np.ndarray] | None = None
        self.stopped = False
        """A stop was requested: observations are no longer fused, counted or flown on."""
        self.planner_start: asyncio.Task | None = None
        """:meth:`start_planner`'s task."""

    def start_planner(self) -> None:
        """Start the planner (a worker process: its imports and warm-up take seconds) in the background, so that
        waiting for armable, the arming and PX4's take-off fly meanwhile; :meth:`planner_started` waits for it."""
        self.planner_start = asyncio.create_task(self._start_planner(), name="planner-start")

    async def _start_planner(self) -> None:
        await self.planner.start()
        if getattr(self.planner, "warm_up_s", 0.0):
            log.info("planner worker ready (warmed up in %.1f s)", self.planner.warm_up_s)

    async def planner_started(self) -> None:
        """Wait until :meth:`start_planner`'s planner is ready (a cancelled caller leaves it starting);
        :class:`PlannerUnavailable` when it could not start."""
        if self.planner_start is None:
            self.start_planner()
        try:
            await asyncio.shield(self.planner_start)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001 - whatever stopped the worker, the flight cannot plan
            raise PlannerUnavailable(f"planner worker did not start: {exc}") from exc

    def stop(self) -> None:
        """No more frames: the capture ends at the stop request (a decision still in the worker is dropped)."""
        self.stopped = True

    async def start_capture(self, bone_lengths_m, still_pose_m=None) -> None:
        """Build the capture pipeline on the calibrated bones (and with an orbit's still pose, its ground
        contact); observations go to it from now on."""
        note = await self.planner.start_capture(bone_lengths_m, still_pose_m)
        if note:
            log.info("%s", note)
        self.capture_ready = True

    def _in_phase(self, phase: State) -> bool:
        state = self.mission.state
        return state is phase or (state is State.HOVER and self.mission.resume_state is phase)

    async def handle(self, obs) -> None:
        if self.stopped:
            return
        if self._in_phase(State.CALIBRATING):
            self.calibration_observations.append(obs)
            try:
                self.subject_m = await self.planner.calibration_fuse(obs)
            except Exception as exc:  # noqa: BLE001
                self._warn("calibration.fuse_failed", "calibration-phase fusion failed: %s", exc)
            return
        if not self.capture_ready or not self._in_phase(State.CAPTURING):
            return
        if self.capture_frames and self.frames_captured >= self.capture_frames:
            return  # the target is reached; the sequence (polling) has not moved on to finishing yet
        kin = self.kinematics(obs.timestamp_s)
        if kin is None:
            return
        handed_s = self.clock.now_s()
        link = self.team() if self.team is not None else None
        try:
            if link is None:
                decision = await self.planner.step(obs, kin, self._params())
            else:
                decision = await self.planner.step(obs, kin, self._params(), link.step_inputs(handed_s))
        except Exception as exc:  # noqa: BLE001 - planner exception: hover and keep running
            self.planner_failed = True
            self._warn("planner.failed", "planner failed on frame %d: %s; hovering", obs.frame_id, exc)
            self.streamer.hover_now()
            return
        if self.stopped:  # the stop came while the worker computed: the frame is after it
            return
        self.planner_failed = False
        if not decision.planned:  # a frame between two control steps: fused only, the command stands
            self._captured(decision)
            self.publish_fused(decision)
            return
        self.last_plan_s = self.clock.now_s()
        self.frame_planner_s[obs.frame_id] = (handed_s, self.last_plan_s, float(decision.timings_ms.get("total", 0.0)) / 1e3)
        if len(self.frame_planner_s) > FRAMES_REMEMBERED:
            self.frame_planner_s.pop(next(iter(self.frame_planner_s)))
        self._captured(decision)
        if self.mission.state is State.CAPTURING:
            self.streamer.command(Command(decision.velocity_m_s, None, self.last_plan_s, "planner"))
            self.command_frames[self.streamer.command_id] = decision.frame_id
            await self.streamer.tick()  # send the new command now, not at the next 50 ms tick
            await self.aim_gimbal(decision.gimbal_pitch_rad)
        self.record_step()
        self.publish_decision(decision)
        if link is not None:
            self.publish_team_plan(link, decision, kin)

    def _captured(self, decision: Decision) -> None:
        self.frames_captured += 1
        self.subject_m = np.array(decision.pelvis_m)
        if decision.planned and len(decision.predicted_pelvis_m):
            velocity = (np.asarray(decision.predicted_pelvis_m[0]) - decision.pelvis_m) / self._params().dt_s
            if np.all(np.isfinite(velocity)) and np.all(np.isfinite(decision.pose_m)):
                self.subject_track = SubjectTrack(decision.timestamp_s, np.array(decision.pose_m), velocity)
        if self.keep_decisions:
            self.decisions.append(decision)

    def kinematics(self, timestamp_s: float) -> Kinematics | None:
        """The vehicle's position, velocity, acceleration (from the previous sample), yaw and home, or None."""
        st = self.vehicle.state()
        if st is None:
            return None
        prev = self._prev_velocity
        accel = np.zeros(3)
        if prev is not None and 0.05 < st.time_s - prev[0] < 1.0:
            accel = (st.velocity_m_s - prev[1]) / (st.time_s - prev[0])
        self._prev_velocity = (st.time_s, st.velocity_m_s.copy())
        return Kinematics(st.position_m, st.velocity_m_s, accel, st.yaw_rad, st.home_m)

    async def aim_gimbal(self, pitch_rad: float) -> None:
        if not self.gimbal:
            return
        try:
            await self.vehicle.set_gimbal_pitch(pitch_rad)
            self.intake.gimbal_pitch_rad = pitch_rad
        except Exception as exc:  # noqa: BLE001
            self._warn("gimbal.failed", "gimbal command failed: %s", exc)

    def record_step(self) -> None:
        st = self.vehicle.state()
        if st is None or self.flight_log.steps is None:
            return
        sp, _ = self.streamer.next_setpoint() or (None, None)
        self.flight_log.record_step(st, sp)

    def publish_fused(self, d: Decision) -> None:
        from core.messages import FusedPoseMsg

        try:
            self._publish("fused_pose", FusedPoseMsg(frame_id=d.frame_id, timestamp_s=d.timestamp_s, joints_m=d.pose_m))
        except Exception as exc:  # noqa: BLE001
            self._warn("publish.failed", "cannot publish frame %d: %s", d.frame_id, exc)

    def publish_team_plan(self, link, d: Decision, kin: Kinematics) -> None:
        """This drone's chosen path for the other members (``team_plan``, in the team frame)."""
        try:
            self._publish("team_plan", link.plan_msg(d, kin.position_m, kin.velocity_m_s, self._params().dt_s))
        except Exception as exc:  # noqa: BLE001
            self._warn("publish.failed", "cannot publish the team plan of frame %d: %s", d.frame_id, exc)

    def publish_decision(self, d: Decision) -> None:
        from core.messages import PlanMsg, WindowMsg

        self.publish_fused(d)
        try:
            self._publish("plan", PlanMsg(frame_id=d.frame_id, timestamp_s=d.timestamp_s, candidate_names=d.candidate_names,
                                          positions_m=d.positions_m, uncertainty=np.clip(d.uncertainty, -1e300, 1e300),
                                          valid=d.valid, chosen_index=d.chosen_index, policy=d.policy))
            self._publish("window", WindowMsg(frame_id=d.frame_id, timestamp_s=d.timestamp_s, times_s=d.fused.times_s,
                                              joints_m=d.fused.poses_m, current_index=d.fused.current_index,
                                              velocity_m_s=d.velocity_m_s, yaw_rad=d.yaw_rad))
        except Exception as exc:  # noqa: BLE001
            self._warn("publish.failed", "cannot publish frame %d: %s", d.frame_id, exc)
