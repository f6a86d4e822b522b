"""The other drones of a team as this daemon knows them: each one's latest state and plan, and where it will be.

Pure: no I/O, no clock. The daemon hands :meth:`TeamView.receive` every sample of the other
members' keys (``{root}/{member}/team_plan``: :class:`~core.messages.TeamPlanMsg`;
``{root}/{member}/vehicle``: :class:`~core.messages.VehicleMsg`) with its receive time, and asks
:meth:`TeamView.tracks` (or :meth:`positions_at`) where the members are and will be:

* a member whose plan was received within ``team.plan_stale_s`` flies it: straight between the
  plan's announced positions (its own position at the plan's timestamp first), holding the last;
* a member whose plan is stale (or that has none, or announced none: M = 0) holds its last known
  position (the newer of its vehicle state and its plan's own position);
* a member heard from none of its keys for ``team.member_timeout_s`` has dropped out and is left out
  until it is heard again;
* a member whose daemon announced that it finished (``{root}/{member}/mission``: :class:`~core.messages.MissionMsg`
  entering ``done`` or ``aborted``) is *parked*: it holds its last known position and never drops
  out, since a drone that hovers or stands where its daemon left it is still there to be kept clear
  of (its daemon has exited and says nothing more); it is no longer a camera (:meth:`finished`), and
  it is a member like the others again once it announces any other state.

Times are on the team's shared clock: the daemons' clocks are assumed NTP-synchronised, and each
sample's timestamp is checked against its receive time (a sample stamped more than
``plan_stale_s`` away from when it arrived says the clocks disagree and is dropped). Malformed
samples, a plan whose ``member_id`` is not the member of its key, keys of no other member and
samples older than the one held are counted (``counters``, for the health message) and dropped:
nothing raises into the caller's loop.

Positions are NED metres in the team's one frame: the members' local NED origins must coincide
(one EKF origin for the team), or the wiring shifts them into one frame before they reach here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.messages import Keys, MessageError, MissionMsg, TeamPlanMsg, VehicleMsg
from service.daemon.settings import TeamSettings
from service.planning.separation import MemberTracks


@dataclass
class _Member:
    """What is known of one other member: receive times on this daemon's clock, positions NED m."""

    heard_s: float = -math.inf
    state: VehicleMsg | None = None
    plan: TeamPlanMsg | None = None
    plan_received_s: float = -math.inf
    active: bool = False
    joined: bool = False
    mission: MissionMsg | None = None

    @property
    def finished(self) -> bool:
        return self.mission is not None and self.mission.state in FINISHED_STATES


FINISHED_STATES = frozenset({"done", "aborted"})
"""Mission states (``service.daemon.mission.State`` values) after which a member's daemon says nothing more."""


class TeamView:
    """The latest state and plan of every other member of ``settings.members`` (keys under ``own_keys``' root)."""

    def __init__(self, settings: TeamSettings, own_keys: Keys):
        self.settings = settings
        self._routes: dict[str, tuple[str, str]] = {}
        for member, keys in settings.member_keys(own_keys).items():
            self._routes[keys.team_plan] = (member, "plan")
            self._routes[keys.vehicle] = (member, "vehicle")
            self._routes[keys.mission] = (member, "mission")
        self._members = {member: _Member() for member in settings.others}
        self.counters: dict[str, int] = {}

    @property
    def keys(self) -> tuple[str, ...]:
        """The key expressions to subscribe to: every other member's plan, vehicle state and mission."""
        return tuple(self._routes)

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    # --- intake -----------------------------------------------------------------------------
    def receive(self, key: str, payload, received_s: float) -> bool:
        """Decode and keep one sample of ``key`` received at ``received_s`` (s); False when it was dropped (counted)."""
        route = self._routes.get(key)
        if route is None:
            self._count("team.unknown_key")
            return False
        member, kind = route
        decode, keep = {"plan": (TeamPlanMsg, self.on_plan), "vehicle": (VehicleMsg, self.on_state),
                        "mission": (MissionMsg, self.on_mission)}[kind]
        try:
            msg = decode.decode(payload)
        except MessageError:
            self._count(f"team.{kind}.malformed")
            return False
        return keep(member, msg, received_s)

    def on_plan(self, member_id: str, msg: TeamPlanMsg, received_s: float) -> bool:
        """Keep ``member_id``'s decoded plan; False when dropped (counted)."""
        m = self._checked(member_id, msg, received_s, "plan")
        if m is None:
            return False
        if msg.member_id != member_id:
            self._count("team.plan.wrong_id")
            return False
        if m.plan is not None and msg.timestamp_s <= m.plan.timestamp_s:
            self._count("team.plan.out_of_order")
            return False
        m.plan, m.plan_received_s, m.heard_s = msg, float(received_s), max(m.heard_s, float(received_s))
        self._count("team.plan.received")
        return True

    def on_state(self, member_id: str, msg: VehicleMsg, received_s: float) -> bool:
        """Keep ``member_id``'s decoded vehicle state; False when dropped (counted)."""
        m = self._checked(member_id, msg, received_s, "vehicle")
        if m is None:
            return False
        if m.state is not None and msg.timestamp_s <= m.state.timestamp_s:
            self._count("team.vehicle.out_of_order")
            return False
        m.state, m.heard_s = msg, max(m.heard_s, float(received_s))
        self._count("team.vehicle.received")
        return True

    def on_mission(self, member_id: str, msg: MissionMsg, received_s: float) -> bool:
        """Keep ``member_id``'s latest mission transition (whether it has finished); False when dropped (counted)."""
        m = self._checked(member_id, msg, received_s, "mission")
        if m is None:
            return False
        if m.mission is not None and msg.timestamp_s < m.mission.timestamp_s:
            self._count("team.mission.out_of_order")
            return False
        was = m.finished
        m.mission, m.heard_s = msg, max(m.heard_s, float(received_s))
        if m.finished and not was:
            self._count("team.member.finished")
        return True

    def _checked(self, member_id: str, msg, received_s: float, kind: str) -> _Member | None:
        m = self._members.get(member_id)
        if m is None:
            self._count("team.unknown_member")
            return None
        if not isinstance(msg, {"plan": TeamPlanMsg, "vehicle": VehicleMsg, "mission": MissionMsg}[kind]):
            self._count(f"team.{kind}.malformed")
            return None
        if not math.isfinite(received_s):
            self._count(f"team.{kind}.malformed")
            return None
        if abs(msg.timestamp_s - received_s) > self.settings.plan_stale_s:
            self._count(f"team.{kind}.clock")  # stamped far from its arrival: the clocks disagree, or it is stale
            return None
        return m

    # --- queries ----------------------------------------------------------------------------
    def members(self, now_s: float) -> tuple[str, ...]:
        """The other members heard within ``member_timeout_s`` of ``now_s``, and the parked ones, in the team's order."""
        out = []
        for member, m in self._members.items():
            active = m.finished or now_s - m.heard_s <= self.settings.member_timeout_s
            if active != m.active:
                self._count(("team.member.returned" if m.joined else "team.member.joined") if active
                            else "team.member.dropped_out")
                m.active, m.joined = active, m.joined or active
            if active:
                out.append(member)
        return tuple(out)

    def finished(self, now_s: float) -> tuple[str, ...]:
        """The parked members among :meth:`members` (finished: kept clear of, filming nothing), in the team's order."""
        return tuple(member for member in self.members(now_s) if self._members[member].finished)

    def _last_position(self, m: _Member) -> np.ndarray:
        plan, state = m.plan, m.state
        if state is not None and (plan is None or state.timestamp_s >= plan.timestamp_s):
            return np.array(state.position_m)
        return np.array(plan.position_m)

    def tracks(self, now_s: float) -> MemberTracks:
        """Every active member's path as of ``now_s`` (s): its fresh plan, or its last position held."""
        if not math.isfinite(now_s):
            raise ValueError(f"team: now_s must be finite, got {now_s!r}")
        paths = {}
        for member in self.members(now_s):
            m = self._members[member]
            plan = m.plan
            if plan is None and m.state is None:
                continue  # heard only on its mission key: nowhere known to keep clear of yet
            if (not m.finished and plan is not None and plan.times_s.size
                    and now_s - m.plan_received_s <= self.settings.plan_stale_s):
                newer_state = m.state is not None and m.state.timestamp_s > plan.times_s[-1]
                if not newer_state:  # a state newer than the whole plan says where the member really is
                    paths[member] = (np.concatenate([[plan.timestamp_s], plan.times_s]),
                                     np.concatenate([plan.position_m[None], plan.positions_m]))
                    continue
            paths[member] = (np.array([now_s]), self._last_position(m)[None])
        return MemberTracks.from_paths(paths)

    def positions_at(self, now_s: float, times_s) -> tuple[tuple[str, ...], np.ndarray]:
        """(member ids (K,), positions (K, S, 3) NED m) of the active members at ``times_s`` (S,) s."""
        tracks = self.tracks(now_s)
        return tracks.member_ids, tracks.at(np.asarray(times_s, dtype=float).reshape(-1))

    def current(self, now_s: float) -> tuple[tuple[str, ...], np.ndarray]:
        """(member ids (K,), positions (K, 3) NED m) of the active members at ``now_s``."""
        ids, at = self.positions_at(now_s, [now_s])
        return ids, at[:, 0]


__all__ = ["TeamView"]
