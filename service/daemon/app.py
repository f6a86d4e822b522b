"""The daemon: the asyncio wiring of the mission, the setpoint stream, the observation loop and the failsafes.

Tasks (all on one event loop; the numerical work runs in a worker backend so the loop stays
responsive):

* ``setpoints``: :class:`~service.daemon.setpoints.SetpointStreamer`, 20 Hz velocity + yaw
  through the safety envelope while the mission is in an offboard state.
* ``observations``: :class:`~service.daemon.intake.ObservationIntake`: each observation -> camera
  pose from the vehicle's telemetry at the frame's timestamp -> "subject seen" -> the newest one to ``planner``.
* ``planner``: :class:`~service.daemon.handoff.PlannerHandoff`: calibration frames, or the capture
  pipeline (:class:`~service.daemon.capture.CapturePipeline`, run by a :mod:`service.daemon.worker`
  backend) -> a command for the streamer; publishes the fused pose and the plan.
* ``supervisor``: 20 Hz; the failsafe verdict and its response (:class:`~service.daemon.responses.Responses`:
  hover, the failsafe action, a pilot takeover, the link lost and back); publishes vehicle /
  mission / health; a row of the flight log (:class:`~service.daemon.flightlog.FlightLog`) per
  telemetry sample.
* ``sequence``: :class:`~service.daemon.sequence.MissionSequence`, the mission's normal path
  (armable ... capture, finish) as a table of phases; the responses cancel it when a failsafe takes
  over and start it again at the interrupted phase when the link comes back.
* ``refit``: :class:`~service.daemon.refit.OnlineRefit`, the online flight-model refit, adopting
  parameters only when they predict the held-out latest steps better.

Everything that touches time goes through a :class:`~service.daemon.clock.Clock`, the vehicle
through :class:`~service.daemon.vehicle.VehicleLink` and the numerics through a worker backend,
so a lockstep clock, an in-process vehicle and an inline planner drive this very code
(:mod:`activemocap.lockstep`).
"""

from __future__ import annotations

import asyncio
import gc
import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.daemon import latency
from service.daemon.calibrate import BoneCalibration
from service.daemon.clock import Clock, sleep
from service.daemon.commands import VehicleCommands
from service.daemon.envelope import SafetyEnvelope
from service.daemon.flightlog import FlightLog
from service.daemon.handoff import PlannerHandoff
from service.daemon.intake import ObservationIntake
from service.daemon.mission import Mission, State
from service.daemon.offboard import OffboardHandshake
from service.daemon.refit import OnlineRefit
from service.daemon.responses import Responses
from service.daemon.sequence import MissionSequence
from service.daemon.settings import DaemonSettings
from service.daemon.setpoints import SetpointStreamer
from service.daemon.teamlink import TeamLink
from service.daemon.vehicle import VehicleError

log = logging.getLogger("activemocap.daemon")

PELVIS_HEIGHT_M = 0.95
"""Prior pelvis height above the ground before the subject has been fused, metres."""

TEAM_VEHICLE_INTERVAL_S = 0.2
"""In a team the vehicle state is published this often (the others keep their separation from it
whenever no fresh plan of this drone flies), seconds; alone, every ``daemon.health_interval_s``."""


class StartupError(RuntimeError):
    """The daemon could not start (vehicle unreachable, not armable, take-off refused); exit non-zero."""


@dataclass
class DaemonResult:
    """What a run did: the outcome word, the frames captured, the transitions, the counters."""

    outcome: str
    frames_captured: int
    transitions: list
    counters: dict
    decisions: list = field(default_factory=list, repr=False)
    error: str = ""
    stop_reason: str = ""
    """Why a stop was requested ("signal SIGINT", a harness's limit), or "" when none was."""


def _stopping_table(settings: DaemonSettings, flight_params):
    """Among obstacles: the flight model's stopping distance from 0 to 1.5 times the top speed, for the envelope's
    path check (:func:`flightmodel.braking.stopping_distances`); None in an open field or without a model."""
    if flight_params is None or settings.scene is None or settings.scene.empty:
        return None
    from flightmodel.braking import stopping_distances

    speeds = np.linspace(0.0, 1.5 * max(settings.safety.max_horizontal_speed_m_s, 1.0), 16)
    return speeds, stopping_distances(flight_params, speeds)


class Daemon:
    """One flight. ``inputs``/``outputs``: :mod:`service.daemon.io` ports; ``planner``: a
    :mod:`service.daemon.worker` backend (a worker process in real time, inline in lockstep);
    ``flight_params``: the flight model's parameters (replaced when an online refit is adopted).
    """

    def __init__(self, settings: DaemonSettings, vehicle, clock: Clock, inputs, outputs, *, planner, flight_params,
                 flight_log_path: str | Path | None = None, keep_decisions: bool = False, freeze_heap: bool = False):
        self.s = settings
        self.freeze_heap = freeze_heap
        """Real time: after start-up, move every live object out of the garbage collector's generations
        (``gc.freeze``) so a full collection never walks the start-up heap (torch, MAVSDK, Zenoh): one
        such collection stalled the event loop for 106 ms. Undone when :meth:`run` returns."""
        self._heap_frozen = False
        self.vehicle = vehicle
        self.clock = clock
        self.inputs = inputs
        self.outputs = outputs
        self.planner = planner
        self.flight_params = flight_params
        self.keep_decisions = keep_decisions

        self.envelope = SafetyEnvelope(settings.safety, settings.scene, stopping_m=_stopping_table(settings, flight_params))
        self.mission = Mission(clock.now_s())
        self.team = TeamLink(settings) if settings.team.enabled else None
        """A team's link (service.daemon.teamlink): None for a single drone, which then runs exactly as before."""
        self.streamer = SetpointStreamer(vehicle, clock, self.envelope, settings.loop.setpoint_rate_hz,
                                         settings.loop.plan_hover_s, self.subject_estimate,
                                         others=self._team_others if self.team is not None else None)
        self.counters: Counter[str] = Counter()
        self._warned: set[str] = set()
        # The units of the flight, each with its own state (docs/daemon.md "The units of Daemon").
        self.flight_log = FlightLog(settings.loop, flight_log_path, self._warn_once)
        self.intake = ObservationIntake(settings, vehicle, clock, self.counters, self._warn_once,
                                        on_posed=self._share_observation if self.team is not None else None)
        self.handoff = PlannerHandoff(self.mission, planner, vehicle, clock, self.streamer,
                                      params=lambda: self.flight_params,
                                      publish=lambda key, msg: self.outputs.publish(key, msg),
                                      intake=self.intake, flight_log=self.flight_log, counters=self.counters,
                                      warn=self._warn_once, keep_decisions=keep_decisions,
                                      team=self._team_now if self.team is not None else None,
                                      capture_frames=settings.mission.capture_frames)
        self.refitter = OnlineRefit(settings.loop, planner, self._warn_once)
        self.calibration = BoneCalibration(settings.mission, settings.calibration_checks, planner, self.counters)
        self.offboard = OffboardHandshake()
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._done = asyncio.Event()
        commands = VehicleCommands(vehicle, clock, self.streamer, self.offboard, self.mission)
        self.sequence = MissionSequence(settings, self.mission, vehicle, clock, commands, self.calibration, self.handoff,
                                        self.subject_estimate, self._to, self._done)
        self.responses = Responses(settings, self.mission, vehicle, clock, commands, self.sequence, self.handoff,
                                   self.intake, self.counters, self._to, self._publish_mission, self._done)
        self._startup_error = ""
        self.recorder = None
        """With ``daemon.record_mcap``: the flight's MCAP recorder (service.daemon.recording), from the flight log's opening."""

    # --- what the units hold, as the callers (tests, experiments, benchmarks) read it ------
    flight_log_path = property(lambda self: self.flight_log.path)
    frames_captured = property(lambda self: self.handoff.frames_captured)
    decisions = property(lambda self: self.handoff.decisions)
    capture_ready = property(lambda self: self.handoff.capture_ready,
                             lambda self, value: setattr(self.handoff, "capture_ready", value))
    calibration_observations = property(lambda self: self.handoff.calibration_observations)
    command_frames = property(lambda self: self.handoff.command_frames)
    frame_planner_s = property(lambda self: self.handoff.frame_planner_s)
    frame_received_s = property(lambda self: self.intake.frame_received_s)
    planner_failed = property(lambda self: self.handoff.planner_failed)
    last_plan_s = property(lambda self: self.handoff.last_plan_s,
                           lambda self, value: setattr(self.handoff, "last_plan_s", value))
    last_seen_s = property(lambda self: self.intake.last_seen_s,
                           lambda self, value: setattr(self.intake, "last_seen_s", value))
    bone_lengths_m = property(lambda self: self.sequence.bone_lengths_m)
    takeoff_home_m = property(lambda self: self.sequence.takeoff_home_m)
    """Home (3,) NED m when the vehicle armed: the envelope's reference for the whole flight."""
    error = property(lambda self: self._startup_error or self.sequence.error)

    # --- small helpers -------------------------------------------------------------------
    def subject_estimate(self) -> np.ndarray | None:
        """The pelvis estimate (3,) NED m: fused when available, else the configured prior."""
        if self.handoff.subject_m is not None:
            return self.handoff.subject_m
        state = self.vehicle.state()
        if state is None:
            return None
        n, e = self.s.mission.subject_position_m
        return state.home_m + np.array([n, e, -PELVIS_HEIGHT_M])

    # --- the team (service.daemon.teamlink): the port is polled whenever a unit asks ----------
    def _team_now(self) -> TeamLink:
        self.team.poll(self.inputs, self.clock.now_s())
        return self.team

    def _team_others(self, now_s: float):
        return self._team_now().envelope_others(now_s, self.envelope.limits.horizon_s)

    def _share_observation(self, obs) -> None:
        self.outputs.publish("team_observation", self.team.observation_msg(obs))

    def _warn_once(self, kind: str, message: str, *args) -> None:
        self.counters[kind] += 1
        if kind not in self._warned:
            self._warned.add(kind)
            log.warning(message + " (further ones counted as %s)", *args, kind)

    def _to(self, target: State, reason: str) -> None:
        step = self.mission.to(target, reason, self.clock.now_s())
        self._publish_mission(step.source.value, step.target.value, reason)

    def _publish_mission(self, previous: str, state: str, reason: str) -> None:
        from core.messages import MissionMsg

        self.outputs.publish("mission", MissionMsg(timestamp_s=self.clock.now_s(), state=state, previous_state=previous,
                                                   reason=reason[:250]))

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the daemon to stop offboard into Hold (or land) and finish; safe from a signal handler.

        From here on no frame is captured or counted and no failsafe response starts (no hover, no
        re-acquisition towards the subject): a stop means land or hold, and the stop's own path
        (:meth:`~service.daemon.responses.Responses.shut_down`) does that."""
        if self._stop.is_set():
            log.info("stop requested again (%s): already stopping", reason)
            return
        self.handoff.stop()
        self.responses.stop()
        log.info("stop requested: %s; %d frames captured", reason, self.frames_captured)
        self._stop_reason = reason
        self._stop.set()

    # --- run -----------------------------------------------------------------------------
    async def run(self) -> DaemonResult:
        """Fly the mission; returns when DONE or ABORTED. StartupError when the vehicle cannot be reached or armed."""
        tasks: list[asyncio.Task] = []
        try:
            await self._connect()
            tasks = [
                asyncio.create_task(self.streamer.run(), name="setpoints"),
                asyncio.create_task(self.intake.run(self.inputs, self.handoff.handle), name="observations"),
                asyncio.create_task(self._supervisor(), name="supervisor"),
            ]
            if self.s.loop.online_refit:
                tasks.append(asyncio.create_task(self._refit(), name="refit"))
            self.sequence.start()
            stop_wait = asyncio.create_task(self._stop.wait(), name="stop-wait")
            done_wait = asyncio.create_task(self._done.wait(), name="done-wait")
            await asyncio.wait({stop_wait, done_wait}, return_when=asyncio.FIRST_COMPLETED)
            stop_wait.cancel()
            done_wait.cancel()
            if self._stop.is_set() and not self.mission.finished:
                await self.responses.shut_down(self._stop_reason)
        except StartupError as exc:
            self._startup_error = str(exc)
            if not self.mission.finished:
                self._to(State.ABORTED, str(exc))
            raise
        finally:
            every = [self.sequence.task, self.responses.task, self.responses.reacquiring, self.handoff.planner_start, *tasks]
            for task in every:
                if task is not None and not task.done():
                    task.cancel()
            for task in every:
                if task is not None:
                    try:
                        await task
                    except (asyncio.CancelledError, Exception) as exc:  # noqa: BLE001
                        if not isinstance(exc, asyncio.CancelledError):
                            log.error("task %s ended with %s", task.get_name(), exc)
            self.flight_log.close()
            if self.recorder is not None:
                path = self.recorder.close()
                if path is not None:
                    log.info("flight recording: %s", path)
            if self._heap_frozen:
                gc.unfreeze()
                self._heap_frozen = False
        return DaemonResult(self.mission.outcome, self.frames_captured, list(self.mission.history),
                            self.health_counters(), self.decisions if self.keep_decisions else [], self.error,
                            self._stop_reason)

    async def _connect(self) -> None:
        v = self.s.vehicle
        try:
            await self.vehicle.connect(v.connect_timeout_s)
        except VehicleError as exc:
            raise StartupError(str(exc)) from None
        deadline = self.clock.now_s() + v.connect_timeout_s
        while self.vehicle.state() is None:
            if self.clock.now_s() > deadline:
                raise StartupError(f"vehicle: connected, but no position telemetry within {v.connect_timeout_s:.1f} s")
            await sleep(self.clock, 0.05)
        loss_s = await self._offboard_loss_timeout()
        period = 1.0 / self.s.loop.setpoint_rate_hz
        if period > self.s.loop.offboard_loss_fraction * loss_s:
            raise StartupError(f"setpoint period {period:.3f} s is not well inside PX4's COM_OF_LOSS_T = {loss_s:.2f} s "
                               f"(daemon.setpoint_rate_hz, daemon.offboard_loss_fraction)")
        if self.s.vehicle.gimbal == "auto":
            try:
                self.handoff.gimbal = await self.vehicle.has_gimbal()
            except Exception:  # noqa: BLE001
                self.handoff.gimbal = False
        log.info("camera: %s", "gimbal aimed at the pelvis" if self.handoff.gimbal else f"fixed pitch {self.s.gimbal_pitch_rad:.3f} rad")
        if self.handoff.gimbal and hasattr(self.planner, "aim_pitch_at_subject"):
            self.planner.aim_pitch_at_subject()  # the candidates' cameras get the pitch the gimbal will have
        if self.s.loop.detector == "none":
            log.info("no detector configured: raw frames are recorded and counted, not detected; "
                     "the daemon flies on observation messages")
        self.handoff.start_planner()  # ready by the end of the take-off (MissionSequence._take_off waits for it)
        if self.freeze_heap and not self._heap_frozen:
            gc.collect()
            gc.freeze()
            self._heap_frozen = True
        self._open_flight_log()
        self._to(State.WAITING_ARMABLE, f"connected to {getattr(self.vehicle, 'url', 'the vehicle')}")

    async def _offboard_loss_timeout(self) -> float:
        try:
            loss_s = await self.vehicle.get_param_float("COM_OF_LOSS_T")
        except Exception as exc:  # noqa: BLE001
            log.warning("cannot read COM_OF_LOSS_T (%s); assuming PX4's default 1.0 s", exc)
            return 1.0
        if not math.isfinite(loss_s) or loss_s <= 0:
            log.warning("COM_OF_LOSS_T = %r is not usable; assuming 1.0 s", loss_s)
            return 1.0
        log.info("PX4 COM_OF_LOSS_T = %.2f s; setpoints every %.3f s", loss_s, 1.0 / self.s.loop.setpoint_rate_hz)
        return loss_s

    def _open_flight_log(self) -> None:
        path = self.flight_log.open()
        if self.s.loop.record_mcap and self.recorder is None:
            self._open_recorder(path)

    def _open_recorder(self, flight_log_path: Path) -> None:
        from service.daemon.recording import RecordingInputs, RecordingOutputs, open_flight_recorder
        from core.messages import Keys

        keys = Keys(self.s.zenoh.key_prefix)
        try:
            self.recorder = open_flight_recorder(flight_log_path, keys)
        except OSError as exc:
            log.warning("cannot record the flight next to %s: %s", flight_log_path, exc)
            return
        self.inputs = RecordingInputs(self.inputs, self.recorder, keys)
        self.outputs = RecordingOutputs(self.outputs, self.recorder, keys)
        log.info("flight recording (MCAP): %s", self.recorder.path)

    # --- supervisor: failsafes, outputs, flight log --------------------------------------
    async def _supervisor(self) -> None:
        period = 0.05
        next_health = 0.0
        next_vehicle = 0.0  # a team's vehicle state, every TEAM_VEHICLE_INTERVAL_S; alone, with the health
        last_log_t = -math.inf
        while True:
            now = self.clock.now_s()
            try:
                self.responses.assess(now)
            except Exception as exc:  # noqa: BLE001
                self._warn_once("supervisor.failed", "failsafe assessment failed: %s", exc)
            st = self.vehicle.state()
            if st is not None:
                self.offboard.observe(st.flight_mode, self.streamer.enabled)
                if self.flight_log.writer is not None and st.time_s > last_log_t:
                    sent = self.streamer.sent[-1] if self.streamer.sent and self.streamer.enabled else None
                    self.flight_log.write_row(st, sent, self.mission.state.value, self.offboard.confirmed)
                    last_log_t = st.time_s
                if now >= (next_health if self.team is None else next_vehicle):
                    self._publish_vehicle(st)
                    next_vehicle = now + TEAM_VEHICLE_INTERVAL_S
            if now >= next_health:
                self._publish_health(now)
                next_health = now + self.s.loop.health_interval_s
            await sleep(self.clock, period)

    def _publish_vehicle(self, st) -> None:
        from core.messages import VehicleMsg

        try:
            msg = VehicleMsg(timestamp_s=st.time_s, position_m=st.position_m, velocity_m_s=st.velocity_m_s,
                             yaw_rad=float(np.arctan2(np.sin(st.yaw_rad), np.cos(st.yaw_rad))),
                             flight_mode=st.flight_mode, armed=st.armed)
            self.outputs.publish("vehicle", msg if self.team is None else self.team.vehicle_msg(msg))
        except Exception as exc:  # noqa: BLE001
            self._warn_once("publish.vehicle_failed", "cannot publish the vehicle state: %s", exc)

    def frame_to_setpoint_latencies_s(self) -> np.ndarray:
        """Per commanded frame, seconds (:func:`service.daemon.latency.frame_to_setpoint_s`)."""
        return latency.frame_to_setpoint_s(self.streamer.sent, self.command_frames, self.frame_received_s)

    def latency_breakdown_s(self) -> dict[str, np.ndarray]:
        """Per commanded frame, seconds, by stage (:func:`service.daemon.latency.breakdown_s`)."""
        return latency.breakdown_s(self.streamer.sent, self.command_frames, self.frame_received_s, self.frame_planner_s)

    def health_counters(self) -> dict[str, int]:
        out = dict(self.counters)
        out.update(self.inputs.counters())
        out.update(self.outputs.counters())
        out["frames.captured"] = self.frames_captured
        if self.intake.skipped() is not None:
            out["observation.skipped_by_planner"] = self.intake.skipped()
        out["setpoints.sent"] = len(self.streamer.sent)
        out["setpoints.send_errors"] = self.streamer.send_errors
        out["setpoints.limited"] = sum(1 for s in self.streamer.sent if s.setpoint.limited_by)
        if self.team is not None:
            out.update(self.team.counters())
        if self.refitter.attempts:
            out["flightmodel.refits"] = self.refitter.attempts
        out["flightmodel.refits_adopted"] = self.refitter.adopted
        return {k: int(v) for k, v in out.items()}

    def _publish_health(self, now: float) -> None:
        """The health counters and, while the scene has obstacles, the scene (for recorders and viewers that join late)."""
        from core.messages import HealthMsg, SceneMsg

        try:
            self.outputs.publish("health", HealthMsg(timestamp_s=now, source="daemon", counters=self.health_counters()))
        except Exception as exc:  # noqa: BLE001
            self._warn_once("publish.health_failed", "cannot publish health: %s", exc)
        if not self.s.scene.empty:
            try:
                self.outputs.publish("scene", SceneMsg.from_scene(self.s.scene, now, source="daemon"))
            except Exception as exc:  # noqa: BLE001
                self._warn_once("publish.scene_failed", "cannot publish the scene: %s", exc)

    # --- online flight-model refit ---------------------------------------------------------
    async def _refit(self) -> None:
        await self.refitter.run(self.clock, lambda: self.capture_ready, lambda: self.flight_log.steps,
                                lambda: self.flight_params, lambda p: setattr(self, "flight_params", p))
