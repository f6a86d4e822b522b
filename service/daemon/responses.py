"""What the daemon does when the normal path is interrupted: a failsafe verdict, the link coming back, a stop.

:meth:`Responses.assess` gathers the failsafe inputs, asks :func:`service.daemon.supervisor.decide`
and carries out its step:

* pilot takeover: cancel the sequence and any action, stop commanding (never fight the pilot);
* link lost: cancel the sequence, stop streaming, wait; when telemetry is fresh again
  (:meth:`Responses.link_back`): on the ground before take-off, start over; on the ground after it,
  done; in the air in OFFBOARD or HOLD, hover, restart offboard and resume the mission sequence at
  the interrupted phase; in any other mode, a pilot has it;
* the failsafe action: hand the vehicle to PX4 (hold, land or return) and finish when it is down;
* hover, and resume the interrupted state when the inputs are fresh again; a hover for a subject
  that no frame showed for T1 also flies a fixed camera back to a viewpoint that frames it
  (:class:`~service.daemon.reacquire.Reacquisition`).

:meth:`Responses.shut_down` is a stop request's path (SIGINT/SIGTERM): offboard stop into Hold,
and land if configured, unless a pilot has control. From the request on (:meth:`Responses.stop`) no
response starts: a stop means land or hold, never a hover or a flight back towards the subject.
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Callable

from service.daemon.clock import Clock
from service.daemon.commands import VehicleCommands
from service.daemon.failsafe import FailsafeMonitor, Inputs
from service.daemon.handoff import PlannerHandoff
from service.daemon.intake import ObservationIntake
from service.daemon.mission import Mission, State
from service.daemon.reacquire import Reacquisition
from service.daemon.sequence import MissionSequence
from service.daemon.settings import DaemonSettings
from service.daemon.supervisor import Action, decide, watched
from service.daemon.vehicle import VehicleError

log = logging.getLogger("activemocap.daemon")

FRESH_TELEMETRY_S = 0.5
"""Telemetry younger than this means the link is back, seconds."""


class Responses:
    """The failsafe responses of one flight (``to``/``publish_mission``: enter / announce a mission state)."""

    def __init__(self, settings: DaemonSettings, mission: Mission, vehicle, clock: Clock, commands: VehicleCommands,
                 sequence: MissionSequence, handoff: PlannerHandoff, intake: ObservationIntake, counters: Counter,
                 to: Callable[[State, str], None], publish_mission: Callable[[str, str, str], None], done: asyncio.Event):
        self.s = settings
        self.mission = mission
        self.vehicle = vehicle
        self.clock = clock
        self.commands = commands
        self.streamer = commands.streamer
        self.sequence = sequence
        self.handoff = handoff
        self.intake = intake
        self.counters = counters
        self.to = to
        self.publish_mission = publish_mission
        self.done = done
        self.monitor = FailsafeMonitor(settings.failsafe)
        self.task: asyncio.Task | None = None
        """The running response (the failsafe action, or the offboard restart after the link came back)."""
        self.reacquisition = Reacquisition(settings, mission, vehicle, clock, self.streamer, handoff)
        self.reacquiring: asyncio.Task | None = None
        self.stopping = False
        """A stop was requested: no response starts any more (:meth:`stop`)."""
        self._link_lost_since = self._link_log_s = 0.0

    def stop(self) -> None:
        """A stop request: cancel the running responses; from now on :meth:`assess` starts none (no hover, no
        re-acquisition towards the subject, no failsafe action): :meth:`shut_down` lands or holds."""
        self.stopping = True
        self.cancel()

    def cancel(self) -> None:
        for task in (self.task, self.reacquiring):
            if task is not None:
                task.cancel()

    # --- the verdict -----------------------------------------------------------------------
    def inputs(self, now: float) -> Inputs:
        """The failsafe inputs now; the observation age counts from the watched phase's start until the first frame."""
        watching_subject, capturing = watched(self.mission)
        st = self.vehicle.state()
        offboard = self.commands.offboard
        last_seen = self.intake.last_seen_s
        return Inputs(
            now_s=now, last_telemetry_s=self.vehicle.last_telemetry_s(),
            flight_mode=st.flight_mode if st is not None else "UNKNOWN",
            streaming_offboard=self.streamer.enabled and offboard.confirmed,
            mode_change_requested=offboard.mode_change_requested,
            last_observation_s=last_seen if last_seen is not None else self._phase_start(),
            last_plan_s=self.handoff.last_plan_s, planner_failed=self.handoff.planner_failed,
            watch_observations=watching_subject, watch_planner=capturing,
        )

    def assess(self, now: float) -> None:
        """The failsafe inputs now -> :func:`~service.daemon.supervisor.decide` -> carry out its step."""
        if self.mission.finished or self.stopping:
            return
        x = self.inputs(now)
        step = decide(self.mission, self.vehicle.state(), x, self.commands.offboard, self.monitor, self.streamer.enabled)
        if step.action is Action.PILOT_TAKEOVER:
            self.pilot_takeover(step.reason)
        elif step.action is Action.LINK_LOST:
            self.link_lost(step.reason)
        elif step.action is Action.LINK_LOST_WAIT:
            self.link_back(now, x)
        elif step.action is Action.FAILSAFE_ACTION:
            self.start_failsafe_action(step.reason)
        elif step.action is Action.HOVER:
            self.streamer.hover_now()
            self.counters["failsafe.hover"] += 1
            self.to(State.HOVER, step.reason)
            # A gimbal is aimed at the subject carried on in any hover: a runner lost under the drone stops the
            # plans (1 s) before the frames count as lost, and the gimbal would stay where the last plan left it.
            if (step.subject_lost or self.handoff.gimbal) and self.reacquisition.applies():
                self.counters["failsafe.reacquire"] += 1
                self.reacquiring = asyncio.create_task(self.reacquisition.run(), name="reacquire")
        elif step.action is Action.RESUME:
            if self.mission.resume_state is State.CAPTURING:
                self.handoff.last_plan_s = now
            self.mission.resume(step.reason, now)
            self.publish_mission("hover", self.mission.state.value, step.reason)

    def _phase_start(self) -> float:
        for t in reversed(self.mission.history):
            if t.target in (State.CALIBRATING, State.CAPTURING):
                return t.time_s
        return self.clock.now_s()

    # --- the responses -----------------------------------------------------------------------
    def pilot_takeover(self, reason: str) -> None:
        self.sequence.cancel()
        self.cancel()
        self.streamer.enabled = False
        self.counters["failsafe.pilot_takeover"] += 1
        self.to(State.PILOT_TAKEOVER, reason + "; the daemon stops commanding")

    def link_lost(self, reason: str) -> None:
        if self.mission.state is not State.HOVER:
            self.sequence.cancel()
        self.streamer.enabled = False
        self.counters["failsafe.link_lost"] += 1
        self.to(State.LINK_LOST, reason + "; waiting for the vehicle to come back")
        self._link_lost_since = self._link_log_s = self.clock.now_s()

    def link_back(self, now: float, x: Inputs) -> None:
        """In LINK_LOST: nothing until the telemetry is fresh; then go on as the vehicle's state allows."""
        if x.last_telemetry_s is None or now - x.last_telemetry_s >= FRESH_TELEMETRY_S:
            if now - self._link_log_s > max(5.0, self.s.vehicle.reconnect_interval_s):
                log.warning("vehicle link still lost after %.0f s; still listening on %s", now - self._link_lost_since,
                            getattr(self.vehicle, "url", "the link"))
                self._link_log_s = now
            return
        st = self.vehicle.state()
        if st is None:
            return
        if not st.in_air and not self.sequence.took_off:
            self.to(State.WAITING_ARMABLE, f"link back; vehicle on the ground ({st.flight_mode}): starting over")
            self.sequence.start()
        elif not st.in_air:
            self.to(State.DONE, f"link back; vehicle on the ground ({st.flight_mode}, {'armed' if st.armed else 'disarmed'}): "
                                "not resuming the flight")
            self.done.set()
        elif st.flight_mode in ("OFFBOARD", "HOLD"):
            self.to(State.HOVER, f"link back; vehicle in the air in {st.flight_mode}: hovering, then resuming")
            self.task = asyncio.create_task(self._resume_after_link(), name="resume")
        else:
            self.to(State.PILOT_TAKEOVER, f"link back; PX4 is in {st.flight_mode}: not interfering")

    async def _resume_after_link(self) -> None:
        self.handoff.last_plan_s = self.intake.last_seen_s = self.clock.now_s()
        try:
            await self.commands.start_offboard()
        except VehicleError as exc:
            log.error("cannot restart offboard after the link came back: %s", exc)
            return
        self.handoff.last_plan_s = self.intake.last_seen_s = self.clock.now_s()
        if not self.sequence.running:
            self.sequence.start(resume=True)  # the sequence was cancelled with the link: the interrupted phase on

    def start_failsafe_action(self, reason: str) -> None:
        self.sequence.cancel()
        action = self.s.failsafe.action
        self.counters["failsafe.action"] += 1
        self.to(State.FAILSAFE_ACTION, f"{reason}: {action}")
        self.task = asyncio.create_task(self._failsafe_action(action), name="failsafe-action")

    async def _failsafe_action(self, action: str) -> None:
        await self.commands.hand_to_px4(action, "failsafe")
        if action == "land":
            await self.commands.wait_landed(120.0)
        elif action == "return":
            await self.commands.wait_landed(180.0)
        if self.mission.state is State.FAILSAFE_ACTION:
            self.to(State.DONE, f"failsafe {action} complete")
            self.done.set()

    async def shut_down(self, reason: str) -> None:
        """A stop request: offboard stop into Hold (and land with ``daemon.stop_action = "land"``), then DONE."""
        self.stopping = True
        self.sequence.cancel()
        self.cancel()
        st = self.vehicle.state()
        airborne = st is not None and st.in_air
        commanding = self.streamer.enabled
        self.streamer.enabled = False
        self.commands.offboard.requested()
        if self.mission.state is State.PILOT_TAKEOVER:
            log.info("stopping without commanding: the pilot has control")
        elif airborne:
            if commanding:
                await self.commands.safe_call(self.vehicle.stop_offboard(), "offboard stop (Hold)")
            if self.s.stop_action == "land":
                await self.commands.safe_call(self.vehicle.land(), "land")
                await self.commands.wait_landed(60.0)
        if not self.mission.finished:
            self.to(State.DONE, f"{reason}: {'landed' if self.s.stop_action == 'land' and airborne else 'holding'}")
