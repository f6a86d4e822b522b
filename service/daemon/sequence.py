"""The mission's normal path as a table of phases, one awaited step per mission state.

``WAITING_ARMABLE -> ARMING -> TAKING_OFF -> TO_START -> (CALIBRATING) -> CAPTURING -> FINISHING -> DONE``:
each phase runs in its state and returns the next state with the reason, which the sequence then
enters. A flight starts at ``WAITING_ARMABLE``; after a link loss the failsafe responses
(:mod:`service.daemon.responses`) start it again at the phase the loss interrupted (the mission's
state after the resumed hover), so a resumed flight runs the very same steps as a fresh one.

The error policy is the sequence's: a failure before the vehicle flies aborts (landing a refused
take-off), a vehicle error in the air hovers and leaves the rest to the failsafes, a transition a
failsafe pre-empted ends the sequence quietly.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable

import numpy as np

from service.daemon import guidance
from service.daemon.calibrate import BoneCalibration
from service.daemon.clock import Clock, sleep
from service.daemon.commands import POLL_S, VehicleCommands
from service.daemon.handoff import PlannerHandoff, PlannerUnavailable
from service.daemon.mission import IllegalTransition, Mission, State
from service.daemon.settings import DaemonSettings
from service.daemon.vehicle import VehicleError

log = logging.getLogger("activemocap.daemon")

Step = tuple[State, str]
"""What a phase returns: the state to enter next and why."""
_GROUND_STATES = (State.WAITING_ARMABLE, State.ARMING, State.TAKING_OFF)
"""Phases whose vehicle error aborts the flight: the vehicle has not flown the mission yet."""


class MissionSequence:
    """Runs the phases from a state on, as one task that a failsafe may cancel and restart.

    ``to(state, reason)`` enters a mission state (and publishes it); ``done`` is set when the
    sequence ends the flight (DONE or ABORTED). ``subject_estimate()``: the pelvis (3,) NED m.
    """

    def __init__(self, settings: DaemonSettings, mission: Mission, vehicle, clock: Clock, commands: VehicleCommands,
                 calibration: BoneCalibration, handoff: PlannerHandoff, subject_estimate: Callable[[], np.ndarray | None],
                 to: Callable[[State, str], None], done: asyncio.Event):
        self.s = settings
        self.mission = mission
        self.vehicle = vehicle
        self.clock = clock
        self.commands = commands
        self.calibration = calibration
        self.handoff = handoff
        self.subject_estimate = subject_estimate
        self.to = to
        self.done = done
        self.took_off = False
        self.takeoff_home_m: np.ndarray | None = None
        """Home (3,) NED m when the vehicle armed: the envelope's reference for the whole flight."""
        self.bone_lengths_m: np.ndarray | None = None
        self.error = ""
        self.task: asyncio.Task | None = None
        self.phases: dict[State, Callable[[], Awaitable[Step]]] = {
            State.WAITING_ARMABLE: self._await_armable,
            State.ARMING: self._arm,
            State.TAKING_OFF: self._take_off,
            State.TO_START: self._fly_to_start,
            State.CALIBRATING: self._calibrate,
            State.CAPTURING: self._capture,
            State.FINISHING: self._finish,
        }

    # --- the task ------------------------------------------------------------------------
    def start(self, resume: bool = False) -> None:
        """Run the phases as a task: from WAITING_ARMABLE, or (``resume``) from the state a resumed hover returns to."""
        self.task = asyncio.create_task(self.run(resume), name="sequence")

    def cancel(self) -> None:
        if self.task is not None:
            self.task.cancel()

    @property
    def running(self) -> bool:
        return self.task is not None and not self.task.done()

    async def run(self, resume: bool = False) -> None:
        """The phases from WAITING_ARMABLE on, or after the current hover from the state it returns to."""
        try:
            if resume:
                while self.mission.state is State.HOVER:
                    await sleep(self.clock, POLL_S)
            state = self.mission.state if resume else State.WAITING_ARMABLE
            while state in self.phases and not self.mission.finished:
                target, reason = await self.phases[state]()
                if self.mission.finished:
                    break
                self.to(target, reason)
                state = target
            if self.mission.finished:
                self.done.set()
        except VehicleError as exc:
            if self.mission.state in _GROUND_STATES and self.mission.can(State.ABORTED):
                await self._abort(exc)
            else:
                log.error("mission step failed: %s; hovering", exc)
                self.commands.streamer.hover_now()
        except IllegalTransition as exc:
            log.info("mission sequence superseded: %s", exc)  # a failsafe moved the mission on; it owns it now
        except (TimeoutError, PlannerUnavailable) as exc:
            await self._abort(exc)
        except Exception:  # noqa: BLE001 - a bug in a step must not leave the drone flying the last command
            log.exception("mission step failed unexpectedly; hovering (the failsafes stay armed)")
            self.commands.streamer.hover_now()

    async def _abort(self, exc: Exception) -> None:
        self.error = str(exc)
        log.error("mission aborted: %s", exc)
        if self.mission.state is State.TAKING_OFF:
            await self.commands.safe_call(self.vehicle.land(), "land after a failed take-off")
        if self.mission.can(State.ABORTED):
            self.to(State.ABORTED, str(exc))
        self.done.set()

    # --- the phases, in mission order ----------------------------------------------------
    async def _await_armable(self) -> Step:
        await self.commands.wait_for(lambda st: st.armable, self.s.vehicle.armable_timeout_s, "the vehicle to report armable")
        return State.ARMING, "vehicle armable"

    async def _arm(self) -> Step:
        await self.vehicle.arm()
        st = self.vehicle.state()
        self.takeoff_home_m = None if st is None else np.array(st.home_m)  # the link moves home on landing
        return State.TAKING_OFF, f"armed; taking off to {self.s.mission.takeoff_altitude_m:.1f} m"

    async def _take_off(self) -> Step:
        m = self.s.mission
        self.took_off = True
        self.commands.offboard.requested()
        await self.vehicle.takeoff(m.takeoff_altitude_m)
        await self.commands.wait_for(lambda st: st.altitude_m >= 0.9 * m.takeoff_altitude_m, m.takeoff_timeout_s,
                                     f"the take-off to reach {0.9 * m.takeoff_altitude_m:.1f} m")
        await self.handoff.planner_started()  # PX4 holds at the take-off altitude meanwhile
        await self.commands.start_offboard()
        return State.TO_START, "take-off done; offboard started"

    async def _fly_to_start(self) -> Step:
        m = self.s.mission
        target = guidance.start_point(self.subject_estimate(), self.vehicle.state().home_m, m)
        reached = await self.commands.guide(
            State.TO_START, lambda st: guidance.approach_velocity(target, st.position_m, m),
            lambda st: np.linalg.norm(target - st.position_m) < m.start_tolerance_m, m.start_timeout_s)
        if not reached:
            log.warning("start viewpoint not reached within %.0f s; going on from here", m.start_timeout_s)
        if m.calibration == "orbit":
            return State.CALIBRATING, f"orbiting {m.calibration_duration_s:.0f} s while the subject stands still"
        self.bone_lengths_m = self.calibration.without_orbit()
        await self.handoff.start_capture(self.bone_lengths_m)
        return State.CAPTURING, "active capture"

    async def _calibrate(self) -> Step:
        """Orbit the subject and fit the bone lengths (:class:`~service.daemon.calibrate.BoneCalibration`)."""
        m = self.s.mission
        self.bone_lengths_m = await self.calibration.by_orbit(
            lambda: self.commands.guide(State.CALIBRATING, lambda st: guidance.orbit_velocity(st, self.subject_estimate(), m),
                                        lambda st: False, m.calibration_duration_s),
            self.handoff.calibration_observations)
        await self.handoff.start_capture(self.bone_lengths_m, self.calibration.still_pose_m)
        return State.CAPTURING, "active capture"

    async def _capture(self) -> Step:
        if not self.handoff.capture_ready:  # resumed after a link loss that came before the pipeline was built
            if self.bone_lengths_m is None:
                self.bone_lengths_m = self.calibration.without_orbit()
            await self.handoff.start_capture(self.bone_lengths_m, self.calibration.still_pose_m)
        self.handoff.last_plan_s = self.clock.now_s()
        target = self.s.mission.capture_frames
        while target == 0 or self.handoff.frames_captured < target:
            await sleep(self.clock, POLL_S)
        return State.FINISHING, f"captured {self.handoff.frames_captured} frames; {self.s.mission.finish_action}"

    async def _finish(self) -> Step:
        action = self.s.mission.finish_action
        await self.commands.hand_to_px4(action, "finish")
        if action in ("land", "return"):
            await self.commands.wait_landed(120.0)
        return State.DONE, f"finished: {action}"
