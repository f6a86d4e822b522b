"""Re-acquisition: fly a fixed camera back to a viewpoint that frames the subject it lost; aim a gimbal at it.

The failsafe hovers the drone when no frame showed the subject for T1 (``failsafe.observation_hover_s``).
With a gimbal the drone holds and the gimbal follows the subject carried on (below): the capture aims
it only at its decisions, so a runner lost under the drone left it looking down where the runner had
been (run_circle at 15 Hz, docs/results.md 2026-12-24). With a fixed-pitch camera a subject
that walked under the image's lower edge stays there, since a hovering drone only turns to face it,
and T2 later the failsafe action ends the capture (docs/planning.md, "Framing that survives a stop").
While that hover lasts, :class:`Reacquisition` flies towards the nearest viewpoint on the subject's
bearing from which a drone facing it frames every joint
(:func:`service.planning.framing.reacquisition_point`), for the subject carried on at its last
forecast velocity (:class:`~service.daemon.handoff.SubjectTrack`, at most
:data:`MAX_EXTRAPOLATION_S`), at the start viewpoint's approach speed. The first frame that shows
the subject again resumes the capture; T2 still ends it if none does. Every command goes through
the setpoint streamer and so through the safety envelope.
"""

from __future__ import annotations

import logging

import numpy as np

from core.skeleton import PELVIS
from service.daemon import guidance
from service.daemon.clock import Clock, sleep
from service.daemon.handoff import PlannerHandoff, SubjectTrack
from service.daemon.mission import Mission, State
from service.daemon.settings import DaemonSettings
from service.daemon.setpoints import Command, SetpointStreamer, facing_yaw
from service.planning.framing import reacquisition_point

log = logging.getLogger("activemocap.daemon")

MAX_EXTRAPOLATION_S = 3.0
"""The lost subject is carried on at its forecast velocity for at most this, seconds."""
GRID_STEP_M = 0.25
"""Spacing of the viewpoint grid, horizontally and vertically, metres."""
RATE_HZ = 10.0
"""How often the target and the command are renewed, Hz."""
ENVELOPE_MARGIN_M = 0.5
"""The grid stays this far inside the envelope's distance shell and altitude band, metres."""


def reacquisition_target(settings: DaemonSettings, st, track: SubjectTrack, now_s: float) -> tuple[np.ndarray | None, np.ndarray]:
    """(viewpoint (3,) NED m or None when no viewpoint frames the subject, the subject's pose (15, 3) NED m now).

    The grid: horizontal distances from the envelope's minimum subject distance to its maximum, and
    altitudes between the start viewpoint's and the drone's own (never lower than the lower of the two),
    inside the altitude band.
    """
    s, m = settings.safety, settings.mission
    pose = track.pose_at(now_s, MAX_EXTRAPOLATION_S)
    near, far = s.min_subject_distance_m + ENVELOPE_MARGIN_M, s.max_subject_distance_m - ENVELOPE_MARGIN_M
    distances = np.arange(near, max(near, far) + 1e-9, GRID_STEP_M)
    altitude = st.altitude_m
    low = max(min(altitude, m.start_altitude_m), s.min_altitude_m + ENVELOPE_MARGIN_M)
    high = min(max(altitude, m.start_altitude_m), s.max_altitude_m - ENVELOPE_MARGIN_M)
    altitudes = np.arange(low, max(low, high) + 1e-9, GRID_STEP_M)
    point = reacquisition_point(st.position_m, pose, settings.gimbal_pitch_rad, settings.intrinsics,
                                settings.failsafe.reacquire_margin_px, distances, st.home_m[2] - altitudes,
                                settings.camera_offset_body_m)
    return point, pose


class Reacquisition:
    """While the mission hovers for a lost subject: command the flight back to a framing viewpoint."""

    def __init__(self, settings: DaemonSettings, mission: Mission, vehicle, clock: Clock, streamer: SetpointStreamer,
                 handoff: PlannerHandoff):
        self.s = settings
        self.mission = mission
        self.vehicle = vehicle
        self.clock = clock
        self.streamer = streamer
        self.handoff = handoff
        self.attempts = 0

    def applies(self) -> bool:
        """On with ``failsafe.reacquire``, once a decision saw the subject."""
        return self.s.failsafe.reacquire and self.handoff.subject_track is not None

    def _aim(self, st, pose) -> float:
        """The gimbal pitch (radians) that faces the carried-on pelvis from the drone, within the gimbal's limits."""
        d = pose[PELVIS] - st.position_m
        return float(np.clip(np.arctan2(-d[2], np.hypot(d[0], d[1])), *self.s.gimbal_pitch_limits_rad))

    async def run(self) -> None:
        """Command towards the viewpoint at :data:`RATE_HZ` until the mission leaves HOVER."""
        self.attempts += 1
        announced = False
        while self.mission.state is State.HOVER:
            st, track = self.vehicle.state(), self.handoff.subject_track
            if st is not None and track is not None and self.handoff.gimbal:
                now = self.clock.now_s()  # hold, facing the subject carried on, the gimbal aimed at it
                pose = track.pose_at(now, MAX_EXTRAPOLATION_S)
                self.streamer.command(Command(np.zeros(3), facing_yaw(st.position_m, pose[PELVIS]), now, "reacquire"))
                await self.handoff.aim_gimbal(self._aim(st, pose))
            elif st is not None and track is not None:
                now = self.clock.now_s()
                target, pose = reacquisition_target(self.s, st, track, now)
                if target is None:
                    velocity = np.zeros(3)  # nothing in reach frames it: hold, facing where the subject went
                else:
                    velocity = guidance.approach_velocity(target, st.position_m, self.s.mission)
                    if not announced:
                        log.info("subject lost: flying to (%.1f, %.1f, %.1f) m NED to see it again", *target)
                        announced = True
                self.streamer.command(Command(velocity, facing_yaw(st.position_m, pose[PELVIS]), now, "reacquire"))
            await sleep(self.clock, 1.0 / RATE_HZ)
