"""The daemon's side of a team: what it tells the other members, what it takes from them, and the one frame change.

Frames. Each PX4 flies in its own local NED frame whose origin is its home; the daemon's telemetry,
fusion, planning and envelope all work in it. The team shares one NED frame, and config
``team.home_ned_m`` says where this drone's home lies in it. :class:`TeamFrame` is the only place
that converts: everything this drone sends to the others (its posed observations, its plan, its
vehicle state) goes out in the team frame, and everything it reads from them comes in through
:class:`TeamLink` and leaves it in the local frame. The rotation between the frames is the
identity (both are NED), so a camera pose changes only its position.

Intake. :meth:`TeamLink.receive` takes every sample of the other members' keys
(``{root}/{member}/team_observation``, ``team_plan``, ``vehicle``) with its receive time; plans and
vehicle states go to :class:`~service.daemon.team.TeamView` (staleness, drop-out), observations
into a bounded buffer that the next capture step takes (:meth:`TeamLink.step_inputs`). Malformed
samples, observations without a camera pose, stamped too far from their arrival (the clocks are
assumed NTP-synchronised) or not newer than the member's last are counted and dropped; nothing
raises into the loop.

Timing (sequential best response): a member plans on the newest plans it holds when its frame
comes, never waiting; members that decide earlier on the same frame (the team's order, by drone
id, in lockstep) have their plan of this frame in it, later ones their plan of the frame before.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from core.camera import CameraPose
from core.messages import Keys, MessageError, ObservationMsg, TeamPlanMsg, VehicleMsg
from service.daemon.capture import TeamStep
from service.daemon.team import TeamView
from service.planning.separation import MemberTracks

MAX_PENDING_VIEWS = 64
"""Other members' observations held between two capture steps (the oldest are dropped first, counted)."""


@dataclass(frozen=True)
class TeamFrame:
    """This drone's home ``home_ned_m`` (3,) NED m in the team's shared frame: team = local + home."""

    home_ned_m: np.ndarray

    def __post_init__(self) -> None:
        home = np.asarray(self.home_ned_m, dtype=float).reshape(-1)
        if home.shape != (3,) or not np.all(np.isfinite(home)):
            raise ValueError(f"team.home_ned_m: expected 3 finite metres, got {self.home_ned_m!r}")
        home.setflags(write=False)
        object.__setattr__(self, "home_ned_m", home)

    def to_team(self, position_m) -> np.ndarray:
        """Local NED positions (..., 3) m -> the team frame."""
        return np.asarray(position_m, dtype=float) + self.home_ned_m

    def to_local(self, position_m) -> np.ndarray:
        """Team-frame positions (..., 3) m -> this drone's local NED frame."""
        return np.asarray(position_m, dtype=float) - self.home_ned_m

    def camera_to_team(self, camera: CameraPose) -> CameraPose:
        return CameraPose(self.to_team(camera.position_m), camera.rotation)

    def camera_to_local(self, camera: CameraPose) -> CameraPose:
        return CameraPose(self.to_local(camera.position_m), camera.rotation)

    def tracks_to_local(self, tracks: MemberTracks) -> MemberTracks:
        if not len(tracks):
            return tracks
        return MemberTracks(tracks.member_ids, tracks.times_s, self.to_local(tracks.positions_m))


class TeamLink:
    """``settings``: the daemon's :class:`~service.daemon.settings.DaemonSettings` with a team configured."""

    def __init__(self, settings) -> None:
        self.settings = settings.team
        self.frame = TeamFrame(np.array(settings.team.home_ned_m))
        self.view = TeamView(settings.team, Keys(settings.zenoh.key_prefix))
        self._observation_routes = {keys.team_observation: member for member, keys in settings.team_keys.items()}
        self._last_observation_s = {member: -math.inf for member in settings.team.others}
        self._pending: deque = deque()
        self._counts: dict[str, int] = {}

    @property
    def keys(self) -> tuple[str, ...]:
        """Every key to subscribe to: the other members' observations, plans and vehicle states."""
        return tuple(self._observation_routes) + self.view.keys

    def _count(self, name: str, n: int = 1) -> None:
        self._counts[name] = self._counts.get(name, 0) + n

    def counters(self) -> dict[str, int]:
        """For the health message: the team view's counts and the observations'."""
        out = dict(self.view.counters)
        out.update(self._counts)
        return out

    # --- intake -----------------------------------------------------------------------------
    def receive(self, key: str, payload, received_s: float) -> bool:
        """Take one sample of ``key`` received at ``received_s`` (s); False when it was dropped (counted)."""
        member = self._observation_routes.get(key)
        if member is None:
            return self.view.receive(key, payload, received_s)
        try:
            msg = ObservationMsg.decode(payload)
            if msg.camera is None:
                raise MessageError("camera: a team observation must carry its camera pose")
            if not math.isfinite(received_s):
                raise MessageError("received_s: not finite")
            obs = msg.to_observation(self.frame.camera_to_local(msg.camera))
        except ValueError:  # MessageError, and the Observation's own InputError
            self._count("team.observation.malformed")
            return False
        if abs(obs.timestamp_s - received_s) > self.settings.plan_stale_s:
            self._count("team.observation.clock")
            return False
        if obs.timestamp_s <= self._last_observation_s[member]:
            self._count("team.observation.out_of_order")
            return False
        self._last_observation_s[member] = obs.timestamp_s
        if len(self._pending) >= MAX_PENDING_VIEWS:
            self._pending.popleft()
            self._count("team.observation.overflow")
        self._pending.append(obs)
        self._count("team.observation.received")
        return True

    def poll(self, inputs, now_s: float) -> None:
        """Take every team sample the input port holds (``inputs.team_samples()``: (key, payload, received_s))."""
        take = getattr(inputs, "team_samples", None)
        if take is None:
            return
        for key, payload, received_s in take():
            try:
                self.receive(key, payload, received_s)
            except Exception:  # noqa: BLE001 - a team sample never stops the loop
                self._count("team.failed")

    # --- what the daemon's units ask --------------------------------------------------------
    def tracks(self, now_s: float) -> MemberTracks:
        """The other active members' paths as of ``now_s`` (s), in the local frame."""
        return self.frame.tracks_to_local(self.view.tracks(now_s))

    def envelope_others(self, now_s: float, horizon_s: float) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The members over the envelope's horizon, local frame: (positions (K, S, 3) m, offsets (S,) s), or (None, None)."""
        tracks = self.tracks(now_s)
        if not len(tracks):
            return None, None
        return tracks.horizon(now_s, horizon_s)

    def step_inputs(self, now_s: float) -> TeamStep:
        """What the capture step needs now: the others' new observations (when shared), their paths, whether to plan with them."""
        views = tuple(self._pending) if self.settings.shares_views else ()
        self._pending.clear()
        return TeamStep(views=views, tracks=self.tracks(now_s), plan_together=self.settings.plans_together,
                        parked=self.view.finished(now_s))

    # --- what the daemon sends --------------------------------------------------------------
    def observation_msg(self, obs) -> ObservationMsg:
        """This drone's posed observation for the others: its camera pose in the team frame."""
        msg = ObservationMsg.from_observation(obs, source=self.settings.id)
        return ObservationMsg(msg.frame_id, msg.timestamp_s, msg.keypoints_px, msg.confidence, msg.lift_m,
                              msg.lift_confidence, msg.intrinsics, self.frame.camera_to_team(obs.camera), msg.source)

    def plan_msg(self, decision, position_m, velocity_m_s, dt_s: float) -> TeamPlanMsg:
        """This drone's plan of ``decision`` (the chosen candidate's predicted steps every ``dt_s`` s; none: it holds)."""
        if decision.chosen_index >= 0:
            path = np.asarray(decision.positions_m[decision.chosen_index], dtype=float)
        else:
            path = np.zeros((0, 3))
        times = decision.timestamp_s + dt_s * np.arange(1, path.shape[0] + 1)
        return TeamPlanMsg(self.settings.id, decision.timestamp_s, self.frame.to_team(position_m), velocity_m_s, times,
                           self.frame.to_team(path).reshape(-1, 3))

    def vehicle_msg(self, msg: VehicleMsg) -> VehicleMsg:
        """The vehicle message in the team frame (a team's members read each other's)."""
        return VehicleMsg(msg.timestamp_s, self.frame.to_team(msg.position_m), msg.velocity_m_s, msg.yaw_rad,
                          msg.flight_mode, msg.armed)


__all__ = ["MAX_PENDING_VIEWS", "TeamFrame", "TeamLink"]
