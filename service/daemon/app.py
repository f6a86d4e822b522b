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
* ``supervisor``: 20 Hz; the failsafe verdict (:mod:`service.daemon.failsafe`) -> mission
  transitions; publishes vehicle / mission / health; a row of the flight log
  (:class:`~service.daemon.flightlog.FlightLog`) per telemetry sample.
* ``sequence``: the mission's normal path (connect ... capture, finish), one awaited step after
  another; the supervisor cancels it when a failsafe takes over.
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

from service.daemon import guidance
from service.daemon.calibrate import BoneCalibration
from service.daemon.clock import Clock, sleep
from service.daemon.envelope import SafetyEnvelope, Setpoint
from service.daemon.failsafe import FailsafeMonitor, Inputs
from service.daemon.flightlog import FlightLog
from service.daemon.handoff import PlannerHandoff
from service.daemon.intake import ObservationIntake
from service.daemon.mission import IllegalTransition, Mission, State
from service.daemon.offboard import OFFBOARD_CONFIRM_S, OffboardHandshake  # noqa: F401 (OFFBOARD_CONFIRM_S: re-exported)
from service.daemon.refit import OnlineRefit
from service.daemon.settings import DaemonSettings
from service.daemon.setpoints import Command, SetpointStreamer
from service.daemon.supervisor import Action, decide, watched
from service.daemon.vehicle import VehicleError
from core.skeleton import AVERAGE_BONE_LENGTHS_M

log = logging.getLogger("activemocap.daemon")

OFFBOARD_PRESTREAM_S = 1.3
"""Hover setpoints stream this long before asking for OFFBOARD, seconds. PX4 needs only one younger
than COM_OF_LOSS_T; the stream lets the telemetry and the envelope settle on the hover first."""
PELVIS_HEIGHT_M = 0.95
"""Prior pelvis height above the ground before the subject has been fused, metres."""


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

        self.envelope = SafetyEnvelope(settings.safety)
        self.monitor = FailsafeMonitor(settings.failsafe)
        self.mission = Mission(clock.now_s())
        self.streamer = SetpointStreamer(vehicle, clock, self.envelope, settings.loop.setpoint_rate_hz,
                                         settings.loop.plan_hover_s, self.subject_estimate)
        self.counters: Counter[str] = Counter()
        self._warned: set[str] = set()
        # The units of the flight, each with its own state (docs/daemon.md "The units of Daemon").
        self.flight_log = FlightLog(settings.loop, flight_log_path, self._warn_once)
        self.intake = ObservationIntake(settings, vehicle, clock, self.counters, self._warn_once)
        self.handoff = PlannerHandoff(self.mission, planner, vehicle, clock, self.streamer,
                                      params=lambda: self.flight_params,
                                      publish=lambda key, msg: self.outputs.publish(key, msg),
                                      intake=self.intake, flight_log=self.flight_log, counters=self.counters,
                                      warn=self._warn_once, keep_decisions=keep_decisions)
        self.refitter = OnlineRefit(settings.loop, planner, self._warn_once)
        self.calibration = BoneCalibration(settings.mission, settings.calibration_checks, planner, self.counters)
        self.takeoff_home_m: np.ndarray | None = None
        """Home (3,) NED m when the vehicle armed: the envelope's reference for the whole flight."""
        self.bone_lengths_m: np.ndarray | None = None
        self.offboard = OffboardHandshake()
        self._took_off = False
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._done = asyncio.Event()
        self._sequence: asyncio.Task | None = None
        self._action_task: asyncio.Task | None = None
        self.error = ""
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
        """Ask the daemon to stop offboard into Hold (or land) and finish; safe from a signal handler."""
        if not self._stop.is_set():
            log.info("stop requested: %s", reason)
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
            self._sequence = asyncio.create_task(self._mission_sequence(), name="sequence")
            stop_wait = asyncio.create_task(self._stop.wait(), name="stop-wait")
            done_wait = asyncio.create_task(self._done.wait(), name="done-wait")
            await asyncio.wait({stop_wait, done_wait}, return_when=asyncio.FIRST_COMPLETED)
            stop_wait.cancel()
            done_wait.cancel()
            if self._stop.is_set() and not self.mission.finished:
                await self._shutdown_flight(self._stop_reason)
        except StartupError as exc:
            self.error = str(exc)
            if not self.mission.finished:
                self._to(State.ABORTED, str(exc))
            raise
        finally:
            for task in [self._sequence, self._action_task, *tasks]:
                if task is not None and not task.done():
                    task.cancel()
            for task in [self._sequence, self._action_task, *tasks]:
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
                            self.health_counters(), self.decisions if self.keep_decisions else [], self.error)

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
        await self.planner.start()
        if getattr(self.planner, "warm_up_s", 0.0):
            log.info("planner worker ready (warmed up in %.1f s)", self.planner.warm_up_s)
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

    # --- the mission's normal path -------------------------------------------------------------
    async def _mission_sequence(self) -> None:
        m, v = self.s.mission, self.s.vehicle
        try:
            await self._wait_for(lambda st: st.armable, v.armable_timeout_s, "the vehicle to report armable")
            self._to(State.ARMING, "vehicle armable")
            await self.vehicle.arm()
            st = self.vehicle.state()
            self.takeoff_home_m = None if st is None else np.array(st.home_m)  # the link moves home on landing
            self._to(State.TAKING_OFF, f"armed; taking off to {m.takeoff_altitude_m:.1f} m")
            self._took_off = True
            self.offboard.requested()
            await self.vehicle.takeoff(m.takeoff_altitude_m)
            await self._wait_for(lambda st: st.altitude_m >= 0.9 * m.takeoff_altitude_m, m.takeoff_timeout_s,
                                 f"the take-off to reach {0.9 * m.takeoff_altitude_m:.1f} m")
            await self._start_offboard()
            self._to(State.TO_START, "take-off done; offboard started")
            await self._fly_to_start()
            if m.calibration == "orbit":
                self._to(State.CALIBRATING, f"orbiting {m.calibration_duration_s:.0f} s while the subject stands still")
                await self._calibrate_orbit()
            else:
                self.bone_lengths_m = self.calibration.without_orbit()
            await self._build_pipeline()
            self._to(State.CAPTURING, "active capture")
            self.last_plan_s = self.clock.now_s()
            await self._wait_capture_done()
            self._to(State.FINISHING, f"captured {self.frames_captured} frames; {m.finish_action}")
            await self._finish(m.finish_action)
        except VehicleError as exc:
            if self.mission.state in (State.WAITING_ARMABLE, State.ARMING, State.TAKING_OFF) and self.mission.can(State.ABORTED):
                self.error = str(exc)
                log.error("mission aborted: %s", exc)
                if self.mission.state is State.TAKING_OFF:
                    await self._safe_call(self.vehicle.land(), "land after a failed take-off")
                self._to(State.ABORTED, str(exc))
                self._done.set()
            else:
                log.error("mission step failed: %s; hovering", exc)
                self.streamer.hover_now()
        except IllegalTransition as exc:
            # A failsafe moved the mission on while this step ran; the supervisor owns it now.
            log.info("mission sequence superseded: %s", exc)
        except TimeoutError as exc:
            self.error = str(exc)
            log.error("mission aborted: %s", exc)
            if self.mission.state is State.TAKING_OFF:
                await self._safe_call(self.vehicle.land(), "land after a failed take-off")
            if self.mission.can(State.ABORTED):
                self._to(State.ABORTED, str(exc))
            self._done.set()
        except Exception:  # noqa: BLE001 - a bug in a step must not leave the drone flying the last command
            log.exception("mission step failed unexpectedly; hovering (the failsafes stay armed)")
            self.streamer.hover_now()

    async def _wait_for(self, predicate, timeout_s: float, what: str) -> None:
        deadline = self.clock.now_s() + timeout_s
        while True:
            st = self.vehicle.state()
            if st is not None and predicate(st):
                return
            if self.clock.now_s() > deadline:
                raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            await sleep(self.clock, 0.05)

    async def _start_offboard(self) -> None:
        st = self.vehicle.state()
        yaw = st.yaw_rad if st is not None else 0.0
        # PX4 accepts OFFBOARD once a setpoint is younger than COM_OF_LOSS_T; stream hover for a while first.
        self.offboard.begin()
        hover = Command(np.zeros(3), None, self.clock.now_s(), "hover")
        self.streamer.command(hover)
        self.streamer.enabled = True
        t_end = self.clock.now_s() + OFFBOARD_PRESTREAM_S
        while self.clock.now_s() < t_end:
            # Keep our hover fresh, but never overwrite a newer command: after a link loss the
            # capture resumes during this pre-stream, and its planner must steer from the first frame.
            if self.streamer.latest_command is hover:
                hover = Command(np.zeros(3), None, self.clock.now_s(), "hover")
                self.streamer.command(hover)
            await sleep(self.clock, 0.1)
        await self.vehicle.start_offboard(Setpoint.hover(yaw))
        # PX4 acknowledged OFFBOARD; the telemetry's flight mode follows with the next heartbeat (1 Hz).
        # Remember the mode it still shows, so that a change to anything but OFFBOARD counts as PX4
        # leaving offboard even when it happens before the telemetry ever showed OFFBOARD.
        st = self.vehicle.state()
        self.offboard.acknowledged(st.flight_mode if st is not None else None, self.clock.now_s())

    def _in(self, *states: State) -> bool:
        return self.mission.state in states

    async def _guide(self, state: State, velocity_fn, done_fn, timeout_s: float, rate_hz: float = 10.0) -> bool:
        """Command ``velocity_fn(vehicle_state)`` at ``rate_hz`` while in ``state`` (time in HOVER not counted)."""
        spent, dt = 0.0, 1.0 / rate_hz
        while spent < timeout_s:
            if self.mission.state is state:
                st = self.vehicle.state()
                if st is not None:
                    if done_fn(st):
                        return True
                    self.streamer.command(Command(velocity_fn(st), None, self.clock.now_s(), state.value))
                spent += dt
            await sleep(self.clock, dt)
        return False

    async def _fly_to_start(self) -> None:
        m = self.s.mission
        target = guidance.start_point(self.subject_estimate(), self.vehicle.state().home_m, m)
        reached = await self._guide(State.TO_START, lambda st: guidance.approach_velocity(target, st.position_m, m),
                                    lambda st: np.linalg.norm(target - st.position_m) < m.start_tolerance_m, m.start_timeout_s)
        if not reached:
            log.warning("start viewpoint not reached within %.0f s; going on from here", m.start_timeout_s)

    async def _calibrate_orbit(self) -> None:
        """Orbit the subject and fit the bone lengths (:class:`~service.daemon.calibrate.BoneCalibration`)."""
        m = self.s.mission
        self.bone_lengths_m = await self.calibration.by_orbit(
            lambda: self._guide(State.CALIBRATING, lambda st: guidance.orbit_velocity(st, self.subject_estimate(), m),
                                lambda st: False, m.calibration_duration_s),
            self.calibration_observations)

    async def _build_pipeline(self) -> None:
        await self.handoff.start_capture(self.bone_lengths_m)

    async def _wait_capture_done(self) -> None:
        target = self.s.mission.capture_frames
        while target == 0 or self.frames_captured < target:
            await sleep(self.clock, 0.05)

    async def _hand_to_px4(self, action: str, why: str) -> None:
        """Stop streaming setpoints and ask PX4 for ``action`` (hold: offboard stop into Hold, land, return)."""
        self.streamer.enabled = False
        self.offboard.requested()
        if action == "hold":
            await self._safe_call(self.vehicle.stop_offboard(), f"{why}: offboard stop (Hold)")
        elif action == "land":
            await self._safe_call(self.vehicle.land(), f"{why}: land")
        else:
            await self._safe_call(self.vehicle.return_to_launch(), f"{why}: return to launch")

    async def _finish(self, action: str) -> None:
        await self._hand_to_px4(action, "finish")
        if action in ("land", "return"):
            await self._wait_landed(120.0)
        if not self.mission.finished:
            self._to(State.DONE, f"finished: {action}")
        self._done.set()

    async def _wait_landed(self, timeout_s: float) -> bool:
        try:
            await self._wait_for(lambda st: not st.in_air and not st.armed, timeout_s, "touchdown and disarm")
            return True
        except TimeoutError as exc:
            log.warning("%s", exc)
            return False

    async def _safe_call(self, coro, what: str) -> bool:
        try:
            await coro
            return True
        except Exception as exc:  # noqa: BLE001
            log.error("%s failed: %s", what, exc)
            return False

    async def _shutdown_flight(self, reason: str) -> None:
        """SIGINT/SIGTERM: stop offboard into Hold (and land if configured), then DONE."""
        if self._sequence is not None:
            self._sequence.cancel()
        if self._action_task is not None:
            self._action_task.cancel()
        st = self.vehicle.state()
        airborne = st is not None and st.in_air
        commanding = self.streamer.enabled
        self.streamer.enabled = False
        self.offboard.requested()
        if self.mission.state is State.PILOT_TAKEOVER:
            log.info("stopping without commanding: the pilot has control")
        elif airborne:
            if commanding:
                await self._safe_call(self.vehicle.stop_offboard(), "offboard stop (Hold)")
            if self.s.stop_action == "land":
                await self._safe_call(self.vehicle.land(), "land")
                await self._wait_landed(60.0)
        if not self.mission.finished:
            self._to(State.DONE, f"{reason}: {'landed' if self.s.stop_action == 'land' and airborne else 'holding'}")

    # --- supervisor: failsafes, outputs, flight log --------------------------------------
    async def _supervisor(self) -> None:
        period = 0.05
        next_health = 0.0
        last_log_t = -math.inf
        while True:
            now = self.clock.now_s()
            try:
                self._assess(now)
            except Exception as exc:  # noqa: BLE001
                self._warn_once("supervisor.failed", "failsafe assessment failed: %s", exc)
            st = self.vehicle.state()
            if st is not None:
                self.offboard.observe(st.flight_mode, self.streamer.enabled)
                if self.flight_log.writer is not None and st.time_s > last_log_t:
                    sent = self.streamer.sent[-1] if self.streamer.sent and self.streamer.enabled else None
                    self.flight_log.write_row(st, sent, self.mission.state.value, self.offboard.confirmed)
                    last_log_t = st.time_s
                if now >= next_health:
                    self._publish_vehicle(st)
            if now >= next_health:
                self._publish_health(now)
                next_health = now + self.s.loop.health_interval_s
            await sleep(self.clock, period)

    def _assess(self, now: float) -> None:
        """The failsafe inputs now -> :func:`service.daemon.supervisor.decide` -> carry out its step."""
        if self.mission.finished:
            return
        watching_subject, capturing = watched(self.mission)
        st = self.vehicle.state()
        x = Inputs(
            now_s=now, last_telemetry_s=self.vehicle.last_telemetry_s(),
            flight_mode=st.flight_mode if st is not None else "UNKNOWN",
            streaming_offboard=self.streamer.enabled and self.offboard.confirmed,
            mode_change_requested=self.offboard.mode_change_requested,
            last_observation_s=self.last_seen_s if self.last_seen_s is not None else self._phase_start(),
            last_plan_s=self.last_plan_s, planner_failed=self.planner_failed,
            watch_observations=watching_subject, watch_planner=capturing,
        )
        step = decide(self.mission, st, x, self.offboard, self.monitor, self.streamer.enabled)
        if step.action is Action.PILOT_TAKEOVER:
            self._pilot_takeover(step.reason)
        elif step.action is Action.LINK_LOST:
            self._enter_link_lost(step.reason)
        elif step.action is Action.LINK_LOST_WAIT:
            self._handle_link_lost(now, x)
        elif step.action is Action.FAILSAFE_ACTION:
            self._start_failsafe_action(step.reason)
        elif step.action is Action.HOVER:
            self.streamer.hover_now()
            self.counters["failsafe.hover"] += 1
            self._to(State.HOVER, step.reason)
        elif step.action is Action.RESUME:
            if self.mission.resume_state is State.CAPTURING:
                self.last_plan_s = now
            self.mission.resume(step.reason, now)
            self._publish_mission("hover", self.mission.state.value, step.reason)

    def _phase_start(self) -> float:
        """When the current watched phase began (the observation age counts from there until the first frame)."""
        for t in reversed(self.mission.history):
            if t.target in (State.CALIBRATING, State.CAPTURING):
                return t.time_s
        return self.clock.now_s()

    def _enter_link_lost(self, reason: str) -> None:
        if self._sequence is not None and self.mission.state is not State.HOVER:
            self._sequence.cancel()
        self.streamer.enabled = False
        self.counters["failsafe.link_lost"] += 1
        self._to(State.LINK_LOST, reason + "; waiting for the vehicle to come back")
        self._link_lost_since = self.clock.now_s()
        self._link_log_s = self._link_lost_since

    def _handle_link_lost(self, now: float, x: Inputs) -> None:
        fresh = x.last_telemetry_s is not None and now - x.last_telemetry_s < 0.5
        if not fresh:
            if now - self._link_log_s > max(5.0, self.s.vehicle.reconnect_interval_s):
                log.warning("vehicle link still lost after %.0f s; still listening on %s", now - self._link_lost_since,
                            getattr(self.vehicle, "url", "the link"))
                self._link_log_s = now
            return
        st = self.vehicle.state()
        if st is None:
            return
        if not st.in_air and not self._took_off:
            self._to(State.WAITING_ARMABLE, f"link back; vehicle on the ground ({st.flight_mode}): starting over")
            self._sequence = asyncio.create_task(self._mission_sequence(), name="sequence")
        elif not st.in_air:
            self._to(State.DONE, f"link back; vehicle on the ground ({st.flight_mode}, {'armed' if st.armed else 'disarmed'}): "
                                 "not resuming the flight")
            self._done.set()
        elif st.flight_mode in ("OFFBOARD", "HOLD"):
            self._to(State.HOVER, f"link back; vehicle in the air in {st.flight_mode}: hovering, then resuming")
            self._action_task = asyncio.create_task(self._resume_after_link(), name="resume")
        else:
            self._to(State.PILOT_TAKEOVER, f"link back; PX4 is in {st.flight_mode}: not interfering")

    async def _resume_after_link(self) -> None:
        self.last_plan_s = self.last_seen_s = self.clock.now_s()
        try:
            await self._start_offboard()
        except VehicleError as exc:
            log.error("cannot restart offboard after the link came back: %s", exc)
            return
        self.last_plan_s = self.last_seen_s = self.clock.now_s()
        if self._sequence is None or self._sequence.done():
            # The sequence was cancelled with the link: carry on from the interrupted phase.
            self._sequence = asyncio.create_task(self._continue_sequence(), name="sequence")

    async def _continue_sequence(self) -> None:
        while self.mission.state is State.HOVER:
            await sleep(self.clock, 0.05)
        try:
            if self.mission.state is State.TO_START:
                await self._fly_to_start()
                self._to(State.CALIBRATING if self.s.mission.calibration == "orbit" else State.CAPTURING, "start reached")
            if self.mission.state is State.CALIBRATING:
                await self._calibrate_orbit()
                await self._build_pipeline()
                self._to(State.CAPTURING, "active capture")
            if self.mission.state is State.CAPTURING:
                if not self.capture_ready:
                    self.bone_lengths_m = self.bone_lengths_m if self.bone_lengths_m is not None else AVERAGE_BONE_LENGTHS_M.copy()
                    await self._build_pipeline()
                await self._wait_capture_done()
                self._to(State.FINISHING, f"captured {self.frames_captured} frames; {self.s.mission.finish_action}")
                await self._finish(self.s.mission.finish_action)
        except VehicleError as exc:
            log.error("mission step failed after reconnecting: %s", exc)

    def _pilot_takeover(self, reason: str) -> None:
        if self._sequence is not None:
            self._sequence.cancel()
        if self._action_task is not None:
            self._action_task.cancel()
        self.streamer.enabled = False
        self.counters["failsafe.pilot_takeover"] += 1
        self._to(State.PILOT_TAKEOVER, reason + "; the daemon stops commanding")

    def _start_failsafe_action(self, reason: str) -> None:
        if self._sequence is not None:
            self._sequence.cancel()
        action = self.s.failsafe.action
        self.counters["failsafe.action"] += 1
        self._to(State.FAILSAFE_ACTION, f"{reason}: {action}")
        self._action_task = asyncio.create_task(self._failsafe_action(action), name="failsafe-action")

    async def _failsafe_action(self, action: str) -> None:
        await self._hand_to_px4(action, "failsafe")
        if action == "land":
            await self._wait_landed(120.0)
        elif action == "return":
            await self._wait_landed(180.0)
        if self.mission.state is State.FAILSAFE_ACTION:
            self._to(State.DONE, f"failsafe {action} complete")
            self._done.set()

    def _publish_vehicle(self, st) -> None:
        from core.messages import VehicleMsg

        try:
            self.outputs.publish("vehicle", VehicleMsg(timestamp_s=st.time_s, position_m=st.position_m, velocity_m_s=st.velocity_m_s,
                                                       yaw_rad=float(np.arctan2(np.sin(st.yaw_rad), np.cos(st.yaw_rad))),
                                                       flight_mode=st.flight_mode, armed=st.armed))
        except Exception as exc:  # noqa: BLE001
            self._warn_once("publish.vehicle_failed", "cannot publish the vehicle state: %s", exc)

    def frame_to_setpoint_latencies_s(self) -> np.ndarray:
        """Per commanded frame: seconds from the observation's arrival to the first setpoint sent for its command."""
        first_sent: dict[int, float] = {}
        for sent in self.streamer.sent:
            first_sent.setdefault(sent.command_id, sent.time_s)
        out = [first_sent[cid] - self.frame_received_s[fid] for cid, fid in self.command_frames.items()
               if cid in first_sent and fid in self.frame_received_s]
        return np.asarray(out, dtype=float)

    def latency_breakdown_s(self) -> dict[str, np.ndarray]:
        """Per commanded frame, seconds: ``wait`` (arrival -> handed to the planner: the newest-frame
        mailbox, a busy worker), ``handover`` (the worker round trip minus its compute: pickling, IPC,
        scheduling), ``compute`` (the pipeline in the worker), ``send`` (decision back -> first setpoint
        sent) and ``total`` (= :meth:`frame_to_setpoint_latencies_s`)."""
        first_sent: dict[int, float] = {}
        for sent in self.streamer.sent:
            first_sent.setdefault(sent.command_id, sent.time_s)
        rows = []
        for cid, fid in self.command_frames.items():
            if cid in first_sent and fid in self.frame_received_s and fid in self.frame_planner_s:
                received, handed, back, compute = self.frame_received_s[fid], *self.frame_planner_s[fid]
                rows.append((handed - received, back - handed - compute, compute, first_sent[cid] - back, first_sent[cid] - received))
        arr = np.asarray(rows, dtype=float).reshape(-1, 5)
        return dict(zip(("wait", "handover", "compute", "send", "total"), arr.T))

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
        if self.refitter.attempts:
            out["flightmodel.refits"] = self.refitter.attempts
        out["flightmodel.refits_adopted"] = self.refitter.adopted
        return {k: int(v) for k, v in out.items()}

    def _publish_health(self, now: float) -> None:
        from core.messages import HealthMsg

        try:
            self.outputs.publish("health", HealthMsg(timestamp_s=now, source="daemon", counters=self.health_counters()))
        except Exception as exc:  # noqa: BLE001
            self._warn_once("publish.health_failed", "cannot publish health: %s", exc)

    # --- online flight-model refit ---------------------------------------------------------
    async def _refit(self) -> None:
        await self.refitter.run(self.clock, lambda: self.capture_ready, lambda: self.flight_log.steps,
                                lambda: self.flight_params, lambda p: setattr(self, "flight_params", p))
